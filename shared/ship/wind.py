"""Wind: a mean wind with seeded gusts (NPD spectrum) and the loads on the hull (Blendermann 1994).

**Relative wind** (Fossen 2021, Handbook of Marine Craft Hydrodynamics and Motion Control, 2nd ed.,
§10.1): with the true wind speed V_w blowing *toward* the NED direction β_w and the ship's heading ψ and
body velocity (u, v),

.. math:: u_{rw} = u - V_w\\cos(\\beta_w - \\psi),\\quad v_{rw} = v - V_w\\sin(\\beta_w - \\psi),\\quad
   V_{rw} = \\sqrt{u_{rw}^2 + v_{rw}^2},\\quad \\gamma_{rw} = -\\operatorname{atan2}(v_{rw}, u_{rw})

γ_rw = 0 is wind on the bow (head wind), +π/2 wind from port (it pushes the ship to starboard, +y),
−π/2 wind from starboard, ±π from astern.

**Loads** (Blendermann 1994, "Parameter identification of wind loads on ships", J. Wind Eng. Ind.
Aerodyn. 51, 339–351; in the form of Fossen 2021 §10.1.2):

.. math::
   C_X = -\\frac{CD_{l,AF}(\\gamma)\\cos\\gamma}{\\Delta},\\quad C_Y = \\frac{CD_t\\sin\\gamma}{\\Delta},\\quad
   C_N = \\Big[\\frac{s_L}{L_{oa}} - 0.18\\big(|\\gamma| - \\tfrac\\pi2\\big)\\Big]C_Y,

   \\Delta = 1 - \\tfrac\\delta2\\Big(1 - \\frac{CD_l}{CD_t}\\Big)\\sin^2 2\\gamma,\\quad
   CD_l = CD_{l,AF}(\\gamma)\\frac{A_F}{A_L}

with :math:`CD_{l,AF}` the bow value for |γ| ≤ π/2 and the stern value beyond, and

.. math:: X = \\tfrac12\\rho_a V_{rw}^2 C_X A_F,\\quad Y = \\tfrac12\\rho_a V_{rw}^2 C_Y A_L,\\quad
   N = \\tfrac12\\rho_a V_{rw}^2 C_N A_L L_{oa},\\qquad \\rho_a = 1.226\\ \\mathrm{kg/m^3}

(the |γ| makes C_N odd in γ, as C_Y is; Blendermann writes it for 0 ≤ γ ≤ π). Blendermann's coefficients
for an *offshore supply vessel*: CD_t = 0.90, CD_l,AF(0) = 0.55, CD_l,AF(π) = 0.80, δ = 0.55 (κ = 1.2,
for roll, unused in 3 DOF).

**Areas of the paper vessel (assumptions)**: a 76.2 m supply vessel with the accommodation forward:
A_F = 230 m² (B = 18 m × ≈ 12.8 m of freeboard and superstructure), A_L = 520 m² (≈ 2.5 m freeboard over
the length plus a 30 m × 10 m superstructure forward), its centroid s_L = +12 m forward of midship,
L_oa = 80 m.

**Gusts** (NPD / Frøya spectrum, ISO 19901-1:2015 Annex A, wind spectrum; also DNV-RP-C205 §2.3,
"Frøya wind spectrum"): the along-wind
fluctuation at height z of a 1-hour mean U_0 [m/s] at 10 m has the one-sided spectrum

.. math:: S(f) = \\frac{320\\,(U_0/10)^2 (z/10)^{0.45}}{(1 + \\tilde f^{\\,n})^{5/(3n)}},\\quad
   \\tilde f = 172\\,f\\,(z/10)^{2/3}(U_0/10)^{-0.75},\\quad n = 0.468

[m²/s² per Hz, f in Hz], whose variance integrates in closed form (a Beta integral):
:math:`\\sigma^2 = \\frac{a}{b}\\,\\frac{\\Gamma(1/n)\\,\\Gamma(2/(3n))}{n\\,\\Gamma(5/(3n))}` with a, b the
numerator and the factor on f. The realisation is a sum of harmonics on log-spaced bins over
[f_lo, f_hi] (ISO's range of validity 1/600 … 0.5 Hz by default), :math:`A_i = \\sqrt{2S(f_i)\\Delta f_i}`.

Construction is standard library only; :meth:`Wind.speed` (per tick) is a numpy kernel over the component
arrays (numpy is imported when a gusting :class:`Wind` is built), beside the loop :meth:`Wind.speed_ref` it
replaces, held equal to round-off in ``tests/test_wind.py``.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import numpy as np

RHO_AIR = 1.226  # [kg/m³]
Vec3 = tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class WindParams:
    """Projected areas [m²], lengths [m] and Blendermann's coefficients for one ship."""

    A_F: float = 230.0
    A_L: float = 520.0
    L_oa: float = 80.0
    s_L: float = 12.0  # noqa: N815 (Blendermann's symbol)
    CD_t: float = 0.90
    CD_l_bow: float = 0.55
    CD_l_stern: float = 0.80
    delta: float = 0.55
    rho: float = RHO_AIR


PAPER_WIND = WindParams()  # Blendermann's offshore supply vessel, the areas assumed for the paper vessel


def relative_wind(V_w: float, beta_w: float, psi: float, u: float, v: float) -> tuple[float, float]:
    """(V_rw [m/s], γ_rw [rad]) from the true wind (speed, direction it blows toward) and the ship's state
    (Fossen 2021 §10.1)."""
    d = beta_w - psi
    u_rw = u - V_w * math.cos(d)
    v_rw = v - V_w * math.sin(d)
    return math.hypot(u_rw, v_rw), -math.atan2(v_rw, u_rw)


def wind_coefficients(gamma: float, p: WindParams = PAPER_WIND) -> Vec3:
    """Blendermann's (C_X, C_Y, C_N) at the angle of attack γ (any angle; wrapped to (−π, π])."""
    g = math.atan2(math.sin(gamma), math.cos(gamma))
    cdl_af = p.CD_l_bow if abs(g) <= 0.5 * math.pi else p.CD_l_stern
    cdl = cdl_af * p.A_F / p.A_L
    s2 = math.sin(2.0 * g)
    den = 1.0 - 0.5 * p.delta * (1.0 - cdl / p.CD_t) * s2 * s2
    cx = -cdl_af * math.cos(g) / den
    cy = p.CD_t * math.sin(g) / den
    cn = (p.s_L / p.L_oa - 0.18 * (abs(g) - 0.5 * math.pi)) * cy
    return (cx, cy, cn)


def wind_load(V_rw: float, gamma_rw: float, p: WindParams = PAPER_WIND) -> Vec3:
    """(X, Y, N) [N, N, N·m] in the body frame from the relative wind."""
    q = 0.5 * p.rho * V_rw * V_rw
    if q == 0.0:
        return (0.0, 0.0, 0.0)
    cx, cy, cn = wind_coefficients(gamma_rw, p)
    return (q * cx * p.A_F, q * cy * p.A_L, q * cn * p.A_L * p.L_oa)


NPD_N = 0.468


def npd_spectrum(f: float, U0: float, z: float = 10.0) -> float:
    """NPD (Frøya) gust spectrum S(f) [m²/s²/Hz] (ISO 19901-1 Annex A)."""
    if U0 <= 0.0 or f < 0.0:
        return 0.0
    a = 320.0 * (U0 / 10.0) ** 2 * (z / 10.0) ** 0.45
    ft = 172.0 * f * (z / 10.0) ** (2.0 / 3.0) * (U0 / 10.0) ** -0.75
    return a / (1.0 + ft ** NPD_N) ** (5.0 / (3.0 * NPD_N))


def npd_variance(U0: float, z: float = 10.0) -> float:
    """:math:`\\int_0^\\infty S(f)\\,df` in closed form (module docstring) [m²/s²]."""
    if U0 <= 0.0:
        return 0.0
    n = NPD_N
    a = 320.0 * (U0 / 10.0) ** 2 * (z / 10.0) ** 0.45
    b = 172.0 * (z / 10.0) ** (2.0 / 3.0) * (U0 / 10.0) ** -0.75
    return a / b * math.gamma(1.0 / n) * math.gamma(2.0 / (3.0 * n)) / (n * math.gamma(5.0 / (3.0 * n)))


class Wind:
    """Mean wind plus NPD gusts along it: ``speed(t)`` [m/s] at sim time t, ``direction`` (NED, toward).

    ``Wind(U0, direction, z=10, n=100, seed=0)``; the components (``freq`` [Hz], ``amp``, ``phase``) are
    drawn at construction. The mean at height z is U0 (the reference height is the default; a profile is
    the caller's choice)."""

    def __init__(self, U0: float, direction: float = 0.0, *, z: float = 10.0, n: int = 100, seed: int = 0,
                 f_range: tuple[float, float] = (1.0 / 600.0, 0.5), jitter: bool = True) -> None:
        self.U0, self.direction, self.z, self.n, self.seed = U0, direction, z, n, seed
        rng = random.Random(seed)
        lo, hi = f_range
        r = (hi / lo) ** (1.0 / n)
        freq, amp = [], []
        for i in range(n):
            f0, f1 = lo * r ** i, lo * r ** (i + 1)
            f = f0 + (rng.random() if jitter else 0.5) * (f1 - f0)
            freq.append(f)
            amp.append(math.sqrt(2.0 * npd_spectrum(f, U0, z) * (f1 - f0)))
        self.freq, self.amp = tuple(freq), tuple(amp)
        self.phase = tuple(rng.uniform(0.0, 2.0 * math.pi) for _ in range(n))
        self._comp = tuple(zip(self.amp, tuple(2.0 * math.pi * f for f in freq), self.phase, strict=True))
        import numpy  # the tick kernel; only gusts load it

        self._np: Any = numpy
        self._a, self._w, self._p = (numpy.array([c[i] for c in self._comp], dtype=float) for i in range(3))
        self._last = (math.nan, U0)  # the last (t, speed(t)); nan equals no t

    @property
    def gust_variance(self) -> float:
        """Σ A_i²/2, the variance of :meth:`speed` about U0."""
        return 0.5 * sum(a * a for a in self.amp)

    def speed(self, t: float) -> float:
        """:math:`U_0 + \\sum_i A_i\\cos(2\\pi f_i t + \\varphi_i)` [m/s]: the phases element by element as
        :meth:`speed_ref` forms them (the same bits), the sum as one dot product; the last t is remembered
        (both ships' plants ask at the same tick)."""
        last = self._last  # one tuple, replaced whole: safe should nodes run in threads
        if t == last[0]:  # the other ship's plant at the same tick (a memo: the same bits)
            return last[1]
        v = self.U0 + float(self._a @ self._np.cos(self._w * t + self._p))
        self._last = (t, v)
        return v

    def speed_ref(self, t: float) -> float:
        """:meth:`speed` as the per-component loop (the reference)."""
        cos = math.cos
        return self.U0 + sum(a * cos(w * t + p) for a, w, p in self._comp)

    def speed_np(self, t: np.ndarray) -> np.ndarray:
        import numpy as np

        t = np.asarray(t, dtype=float)[..., None]
        a, w, p = (np.array(v) for v in zip(*self._comp, strict=True))
        return self.U0 + (a * np.cos(w * t + p)).sum(axis=-1)

    def load(self, t: float, psi: float, u: float, v: float, p: WindParams = PAPER_WIND) -> Vec3:
        """Body-frame wind load on a ship at heading ψ with body velocity (u, v), at time t."""
        V_rw, g = relative_wind(self.speed(t), self.direction, psi, u, v)
        return wind_load(V_rw, g, p)
