"""Irregular waves: JONSWAP spectrum, directional spreading, a seeded realisation, the first-order
wave-frequency motion it causes and the second-order (mean and slowly varying) drift loads.

Spectrum (DNV-RP-C205, 2010, §3.5.5, JONSWAP in terms of ω = 2π/T):

.. math::
   S_{PM}(\\omega) = \\tfrac{5}{16} H_s^2\\,\\omega_p^4\\,\\omega^{-5}
   \\exp\\!\\big(-\\tfrac54(\\omega/\\omega_p)^{-4}\\big),
   \\qquad
   S_J(\\omega) = A_\\gamma\\,S_{PM}(\\omega)\\,\\gamma^{\\exp(-\\frac{(\\omega-\\omega_p)^2}{2\\sigma^2\\omega_p^2})}

with :math:`\\omega_p = 2\\pi/T_p`, :math:`A_\\gamma = 1 - 0.287\\ln\\gamma` (the approximate normalising
factor of §3.5.5), σ = 0.07 for ω ≤ ω_p and 0.09 above; γ = 1 is Pierson–Moskowitz. Moments
:math:`m_n = \\int_0^\\infty \\omega^n S(\\omega)\\,d\\omega`, :math:`H_s = 4\\sqrt{m_0}`.

Directional spreading (DNV-RP-C205 §3.5.8): :math:`D(\\theta) = \\frac{\\Gamma(1+n/2)}{\\sqrt\\pi\\,
\\Gamma(1/2+n/2)}\\cos^n(\\theta-\\theta_p)` for :math:`|\\theta-\\theta_p| \\le \\pi/2` (n = 2s, so
``spreading=2`` is the cos² law); ``spreading=0`` means long-crested waves.

Realisation (the standard sum of harmonic components, e.g. Faltinsen 1990 §2.5):
:math:`\\zeta(t,x,y) = \\sum_i A_i\\cos(\\omega_i t - k_i(x\\cos\\beta_i + y\\sin\\beta_i) + \\varphi_i)`,
deep water :math:`k_i = \\omega_i^2/g`, phases uniform on [0, 2π), directions drawn from D(θ). Frequencies
either *equal energy* (each component carries m_0/N: :math:`A_i = \\sqrt{2 m_0/N}`) or *equal Δω*
(:math:`A_i = \\sqrt{2 S(\\omega_i)\\Delta\\omega}`), each drawn uniformly inside its bin when ``jitter``
(so the record does not repeat with period 2π/Δω).

Directions are NED: ``direction`` is where the waves travel **to** (rad from north, clockwise), so the
drift force pushes the ship along it. Relative to a ship with heading ψ the wave angle is
:math:`\\beta = \\beta_e - \\psi` (0: following sea, π: head sea, π/2: waves from port to starboard).

Construction is standard library only. The per-tick sums of :class:`WaveLoads` (η_wf and the drift) are
evaluated by numpy kernels over the component arrays (numpy is imported when a :class:`WaveLoads` is built,
so a scenario without waves never loads it); the per-component loops they replace stay beside them as the
reference (``*_ref``), and ``tests/test_waves.py`` holds the two equal to round-off. The ``*_np``
functions are numpy reference forms for tests.
"""

from __future__ import annotations

import math
import random
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from shipsync.ship.hull import PAPER_HULL, Hull

if TYPE_CHECKING:
    import numpy as np

G = 9.81          # [m/s²]
RHO_WATER = 1025.0  # sea water [kg/m³]
Vec3 = tuple[float, float, float]


# ------------------------------------------------------------------------------------------ spectrum
def pierson_moskowitz(omega: float, Hs: float, Tp: float) -> float:
    """:math:`S_{PM}(\\omega)` [m² s] (DNV-RP-C205 §3.5.5, the γ = 1 case of the JONSWAP form)."""
    if omega <= 0.0 or Hs <= 0.0:
        return 0.0
    wp = 2.0 * math.pi / Tp
    x = wp / omega
    return 5.0 / 16.0 * Hs * Hs * wp ** 4 / omega ** 5 * math.exp(-1.25 * x ** 4)


def jonswap(omega: float, Hs: float, Tp: float, gamma: float = 3.3) -> float:
    """:math:`S_J(\\omega; H_s, T_p, \\gamma)` [m² s], DNV-RP-C205 §3.5.5 (see the module docstring)."""
    spm = pierson_moskowitz(omega, Hs, Tp)
    if gamma == 1.0 or spm == 0.0:
        return spm
    wp = 2.0 * math.pi / Tp
    sigma = 0.07 if omega <= wp else 0.09
    d = (omega - wp) / (sigma * wp)
    return (1.0 - 0.287 * math.log(gamma)) * spm * gamma ** math.exp(-0.5 * d * d)


def jonswap_np(omega: np.ndarray, Hs: float, Tp: float, gamma: float = 3.3) -> np.ndarray:
    """Vectorised reference form of :func:`jonswap`."""
    import numpy as np

    w = np.asarray(omega, dtype=float)
    wp = 2.0 * np.pi / Tp
    with np.errstate(divide="ignore", over="ignore", invalid="ignore"):
        spm = np.where(w > 0, 5.0 / 16.0 * Hs**2 * wp**4 / w**5 * np.exp(-1.25 * (wp / w) ** 4), 0.0)
    sigma = np.where(w <= wp, 0.07, 0.09)
    return (1.0 - 0.287 * np.log(gamma)) * spm * gamma ** np.exp(-0.5 * ((w - wp) / (sigma * wp)) ** 2)


def _simpson(f: Callable[[float], float], a: float, b: float, n: int) -> float:
    n += n % 2
    h = (b - a) / n
    s = f(a) + f(b)
    for i in range(1, n):
        s += (4.0 if i % 2 else 2.0) * f(a + i * h)
    return s * h / 3.0


def spectral_moment(k: int, Hs: float, Tp: float, gamma: float = 3.3, *, steps: int = 6000) -> float:
    """:math:`m_k = \\int_0^\\infty \\omega^k S_J(\\omega)\\,d\\omega` by Simpson's rule on
    [0.25 ω_p, 20 ω_p] plus the analytic tail of :math:`A_\\gamma\\frac5{16}H_s^2\\omega_p^4\\omega^{-5}`
    beyond (k < 4; below 0.25 ω_p the spectrum is below e^{-300} of its peak)."""
    if Hs <= 0.0:
        return 0.0
    wp = 2.0 * math.pi / Tp
    a, b = 0.25 * wp, 20.0 * wp
    body = _simpson(lambda w: w ** k * jonswap(w, Hs, Tp, gamma), a, b, steps)
    ag = 1.0 - 0.287 * math.log(gamma) if gamma != 1.0 else 1.0
    tail = ag * 5.0 / 16.0 * Hs * Hs * wp ** 4 * b ** (k - 4) / (4 - k) if k < 4 else 0.0
    return body + tail


def spectral_moments(Hs: float, Tp: float, gamma: float = 3.3) -> tuple[float, float, float]:
    """(m0, m1, m2): :math:`H_{m0} = 4\\sqrt{m_0}`, mean period :math:`T_1 = 2\\pi m_0/m_1`, zero-crossing
    period :math:`T_z = 2\\pi\\sqrt{m_0/m_2}` (DNV-RP-C205 §3.5.3)."""
    return (spectral_moment(0, Hs, Tp, gamma), spectral_moment(1, Hs, Tp, gamma),
            spectral_moment(2, Hs, Tp, gamma))


def spreading_density(theta: float, n: float) -> float:
    """:math:`D(\\theta)` of DNV-RP-C205 §3.5.8 about θ_p = 0 [1/rad]; integrates to 1 over (−π/2, π/2)."""
    if abs(theta) > 0.5 * math.pi:
        return 0.0
    c = math.gamma(1.0 + 0.5 * n) / (math.sqrt(math.pi) * math.gamma(0.5 + 0.5 * n))
    return c * math.cos(theta) ** n


# ------------------------------------------------------------------------------------------ Bessel
_EULER = 0.5772156649015329


def bessel_i1(x: float) -> float:
    """Modified Bessel function :math:`I_1(x)` by its power series (Abramowitz & Stegun 9.6.10)."""
    q, term, s, k = 0.25 * x * x, 0.5 * x, 0.0, 0
    while True:
        s += term
        k += 1
        term *= q / (k * (k + 1))
        if term < 1e-17 * s:
            return s + term


def bessel_k1(x: float) -> float:
    """:math:`K_1(x)`, x > 0: the series A&S 9.6.11 for x ≤ 8, the asymptotic expansion A&S 9.7.2
    above (relative error below 1e-7 either side)."""
    if x > 8.0:
        # 1 + sum_k prod_{j<=k} (4 - (2j-1)^2) / (j 8x), summed until the terms stop decreasing
        s, term, j = 1.0, 1.0, 1
        while j < 40:
            nxt = term * (4.0 - (2 * j - 1) ** 2) / (j * 8.0 * x)
            if abs(nxt) >= abs(term) or abs(nxt) < 1e-17:
                break
            s += nxt
            term, j = nxt, j + 1
        return math.sqrt(math.pi / (2.0 * x)) * math.exp(-x) * s
    q = 0.25 * x * x
    # sum_k [psi(k+1) + psi(k+2)] q^k / (k! (k+1)!), psi(m+1) = -gamma_E + H_m
    term, s, hk, k = 1.0, 0.0, 0.0, 0
    while True:
        s += (2.0 * (hk - _EULER) + 1.0 / (k + 1)) * term
        k += 1
        hk += 1.0 / k
        term *= q / (k * (k + 1))
        if term < 1e-18:
            break
    return 1.0 / x + math.log(0.5 * x) * bessel_i1(x) - 0.25 * x * s


def reflection_squared(kT: float) -> float:
    """:math:`|R|^2 = 1 - |T|^2` of a fixed thin vertical barrier of draft T in deep water, Ursell (1947):
    :math:`|T| = K_1(kT)/\\sqrt{K_1^2(kT) + \\pi^2 I_1^2(kT)}`. 0 for long waves, → 1 for short ones."""
    if kT <= 0.0:
        return 0.0
    if kT > 20.0:
        return 1.0
    k1, i1 = bessel_k1(kT), bessel_i1(kT)
    p = math.pi * math.pi * i1 * i1
    return p / (k1 * k1 + p)


# --------------------------------------------------------------------------------- drift coefficients
class DriftCoefficients:
    """Mean drift force per unit wave amplitude squared, :math:`D(\\omega, \\beta) = [D_x, D_y, D_N]`
    [N/m², N/m², N·m/m²] for a regular wave of amplitude A: :math:`\\bar F = A^2 D(\\omega,\\beta)`.

    **Assumed parametrisation** (no hydrodynamic database exists for the paper vessel): Faltinsen's
    (1990, ch. 5, "mean wave (drift) forces") short-wave asymptote for a wall-sided body,
    :math:`\\bar F = \\tfrac12\\rho g A^2\\int_{L_1}\\sin^2(\\theta+\\beta)\\,n\\,dl` over the illuminated
    part :math:`L_1` of the waterline, written here with the outward normal n of each waterline segment and
    the propagation unit vector :math:`\\hat k`: :math:`dF = \\tfrac12\\rho g A^2 (\\hat k\\cdot n)^2 (-n)\\,dl`
    where :math:`\\hat k\\cdot n < 0`, moment :math:`dN = x\\,dF_y - y\\,dF_x`. It is scaled to finite
    wave length by the 2-D reflection coefficient :math:`|R|^2(kT)` of a fixed vertical barrier of the
    ship's draft (Ursell 1947, :func:`reflection_squared`), which takes it to 0 for long waves.
    Ship motions are neglected (fixed-body reflection), which overestimates the drift near the roll/heave
    resonances and is adequate in the wave periods of interest (5–15 s).

    :math:`D(\\omega,\\beta) = |R|^2(\\omega^2 T/g)\\,W(\\beta)` with W tabulated at construction every
    ``dbeta`` (linear interpolation; periodic)."""

    def __init__(self, hull: Hull = PAPER_HULL, *, rho: float = RHO_WATER, g: float = G,
                 n_table: int = 360, n_hull: int = 48) -> None:
        self.hull, self.rho, self.g = hull, rho, g
        pts = hull.waterline(n_hull)
        segs = []
        for i in range(len(pts)):
            (x0, y0), (x1, y1) = pts[i], pts[(i + 1) % len(pts)]
            dx, dy = x1 - x0, y1 - y0
            ln = math.hypot(dx, dy)
            if ln == 0.0:
                continue
            nx, ny = dy / ln, -dx / ln
            mx, my = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
            if nx * mx + ny * my < 0.0:  # outward: away from the (interior) origin
                nx, ny = -nx, -ny
            segs.append((mx, my, nx, ny, ln))
        self._segs = segs
        self.n_table = n_table
        self.dbeta = 2.0 * math.pi / n_table
        self._W = [self.wall(i * self.dbeta) for i in range(n_table)]

    def wall(self, beta: float) -> Vec3:
        """:math:`W(\\beta)`: the short-wave asymptote per unit amplitude² (exact polygon sum)."""
        kx, ky = math.cos(beta), math.sin(beta)
        fx = fy = fn = 0.0
        q = 0.5 * self.rho * self.g
        for mx, my, nx, ny, ln in self._segs:
            c = kx * nx + ky * ny
            if c < 0.0:
                w = q * c * c * ln
                dfx, dfy = -w * nx, -w * ny
                fx += dfx
                fy += dfy
                fn += mx * dfy - my * dfx
        return (fx, fy, fn)

    def W(self, beta: float) -> Vec3:
        """Interpolated :meth:`wall`."""
        u = (beta % (2.0 * math.pi)) / self.dbeta
        i = int(u)
        f = u - i
        a, b = self._W[i % self.n_table], self._W[(i + 1) % self.n_table]
        return (a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1]), a[2] + f * (b[2] - a[2]))

    def __call__(self, omega: float, beta: float) -> Vec3:
        r = reflection_squared(omega * omega * self.hull.T / self.g)
        w = self.W(beta)
        return (r * w[0], r * w[1], r * w[2])

    def mean_drift_spectral(self, Hs: float, Tp: float, gamma: float, beta: float,
                            *, steps: int = 4000) -> Vec3:
        """Long-crested mean drift :math:`\\bar F = 2\\int_0^\\infty S(\\omega)\\,D(\\omega,\\beta)\\,d\\omega`
        (Faltinsen 1990 ch. 5), Simpson's rule on [0.25 ω_p, 20 ω_p]."""
        if Hs <= 0.0:
            return (0.0, 0.0, 0.0)
        wp = 2.0 * math.pi / Tp
        w = self.W(beta)
        g, T = self.g, self.hull.T
        r = _simpson(lambda om: 2.0 * jonswap(om, Hs, Tp, gamma) * reflection_squared(om * om * T / g),
                     0.25 * wp, 20.0 * wp, steps)
        return (r * w[0], r * w[1], r * w[2])


# ------------------------------------------------------------------------------------------ realisation
def _sinc(u: float) -> float:
    return 1.0 - u * u / 6.0 if abs(u) < 1e-4 else math.sin(u) / u


def _q(u: float) -> float:
    """:math:`(\\sin u - u\\cos u)/u^2` (≈ u/3 near 0): the first moment of a cosine over a length."""
    return u / 3.0 - u ** 3 / 30.0 if abs(u) < 1e-3 else (math.sin(u) - u * math.cos(u)) / (u * u)


class WaveField:
    """A seeded realisation of a JONSWAP sea (see the module docstring for the formulas).

    ``WaveField(Hs, Tp, gamma, direction, spreading, n, seed)``; ``method`` is ``"equal_energy"`` (the
    default) or ``"equal_dw"``. All components are computed at construction (standard library only);
    :meth:`elevation` is a loop over n tuples. The components are public, read-only tuples: ``omega``,
    ``amp``, ``k``, ``beta`` (earth-fixed travel direction), ``phase``.
    """

    def __init__(self, Hs: float, Tp: float, gamma: float = 3.3, direction: float = 0.0,
                 spreading: float = 0.0, n: int = 100, seed: int = 0, *, method: str = "equal_energy",
                 jitter: bool = True, omega_range: tuple[float, float] | None = None, g: float = G) -> None:
        if n < 1 or Tp <= 0.0 or Hs < 0.0 or gamma < 1.0:
            raise ValueError("need n >= 1, Tp > 0, Hs >= 0, gamma >= 1")
        self.Hs, self.Tp, self.gamma, self.direction, self.spreading = Hs, Tp, gamma, direction, spreading
        self.n, self.seed, self.method, self.g = n, seed, method, g
        rng = random.Random(seed)
        wp = 2.0 * math.pi / Tp
        if method == "equal_energy":
            lo, hi = omega_range or (0.25 * wp, 20.0 * wp)
            omega, amp = self._equal_energy(lo, hi, rng, jitter)
        elif method == "equal_dw":
            lo, hi = omega_range or (0.6 * wp, 5.0 * wp)
            dw = (hi - lo) / n
            omega = [lo + (i + (rng.random() if jitter else 0.5)) * dw for i in range(n)]
            amp = [math.sqrt(2.0 * jonswap(w, Hs, Tp, gamma) * dw) for w in omega]
        else:
            raise ValueError(f"unknown method {method!r}")
        phase = [rng.uniform(0.0, 2.0 * math.pi) for _ in range(n)]
        beta = [direction + d for d in self._directions(rng)]
        self.omega, self.amp, self.phase, self.beta = tuple(omega), tuple(amp), tuple(phase), tuple(beta)
        self.k = tuple(w * w / g for w in omega)
        self._kx = tuple(k * math.cos(b) for k, b in zip(self.k, beta, strict=True))
        self._ky = tuple(k * math.sin(b) for k, b in zip(self.k, beta, strict=True))
        self._comp = tuple(zip(self.amp, self.omega, self._kx, self._ky, self.phase, strict=True))

    def _equal_energy(self, lo: float, hi: float, rng: random.Random,
                      jitter: bool) -> tuple[list[float], list[float]]:
        """Frequencies at the energy quantiles (i + u)/n of the cumulative spectrum, amplitudes √(2 E/n)."""
        Hs, Tp, gamma = self.Hs, self.Tp, self.gamma
        m = 8000
        h = (hi - lo) / m
        grid = [lo + i * h for i in range(m + 1)]
        s = [jonswap(w, Hs, Tp, gamma) for w in grid]
        cum = [0.0]
        for i in range(m):
            cum.append(cum[-1] + 0.5 * h * (s[i] + s[i + 1]))
        total = cum[-1]
        n = self.n
        omega, j = [], 0
        for i in range(n):
            target = (i + (rng.random() if jitter else 0.5)) / n * total
            while j < m - 1 and cum[j + 1] < target:
                j += 1
            span = cum[j + 1] - cum[j]
            f = (target - cum[j]) / span if span > 0.0 else 0.0
            omega.append(grid[j] + f * h)
        return omega, [math.sqrt(2.0 * total / n)] * n

    def _directions(self, rng: random.Random) -> list[float]:
        """Offsets from the mean direction drawn from D(θ) by its tabulated inverse CDF (0 if long-crested)."""
        if self.spreading <= 0.0:
            return [0.0] * self.n
        m = 720
        th = [-0.5 * math.pi + math.pi * i / m for i in range(m + 1)]
        d = [spreading_density(t, self.spreading) for t in th]
        cum = [0.0]
        for i in range(m):
            cum.append(cum[-1] + 0.5 * (d[i] + d[i + 1]) * math.pi / m)
        out = []
        for _ in range(self.n):
            u = rng.random() * cum[-1]
            lo, hi = 0, m
            while hi - lo > 1:
                mid = (lo + hi) // 2
                if cum[mid] < u:
                    lo = mid
                else:
                    hi = mid
            span = cum[hi] - cum[lo]
            f = (u - cum[lo]) / span if span > 0.0 else 0.0
            out.append(th[lo] + f * (th[hi] - th[lo]))
        return out

    @property
    def m0(self) -> float:
        """Variance of the realisation, :math:`\\sum_i A_i^2/2` (≈ the spectrum's m_0)."""
        return 0.5 * sum(a * a for a in self.amp)

    def elevation(self, t: float, x: float = 0.0, y: float = 0.0) -> float:
        """:math:`\\zeta(t, x, y)` [m] at sim time t [s] and NED position (x, y) [m]."""
        cos = math.cos
        return sum(a * cos(w * t - kx * x - ky * y + p) for a, w, kx, ky, p in self._comp)

    def elevation_np(self, t: np.ndarray, x: float = 0.0, y: float = 0.0) -> np.ndarray:
        """Reference form of :meth:`elevation` on an array of times."""
        import numpy as np

        t = np.asarray(t, dtype=float)[..., None]
        a, w, kx, ky, p = (np.array(v) for v in zip(*self._comp, strict=True))
        return (a * np.cos(w * t - kx * x - ky * y + p)).sum(axis=-1)

    def phases(self, t: float, x: float, y: float) -> list[float]:
        """Component phases :math:`\\theta_i = \\omega_i t - k_i\\cdot(x, y) + \\varphi_i` at a point."""
        return [w * t - kx * x - ky * y + p for _, w, kx, ky, p in self._comp]


class Phases:
    """The cosines and sines of a :class:`WaveField`'s component phases at a point, as numpy arrays, for the
    tick kernels of :class:`WaveLoads`.

    :math:`\\theta_i = \\omega_i t - k_{x,i} x - k_{y,i} y + \\varphi_i` is formed element by element in the
    order :meth:`WaveField.phases` and the reference loops use, so the phases are those loops' to the bit.
    The last ``keep`` points are remembered: the sensor's wave motion at tick k and the plant's drift at
    tick k + 1 are evaluated at the same (t, x, y) (the state of tick k), and one :class:`Phases` shared by
    the nodes of a process serves both (a memo of a pure function: the same bits whether it hits or not)."""

    def __init__(self, field: WaveField, *, keep: int = 4) -> None:
        import numpy  # the tick kernels; only a sea with waves loads it (see the module docstring)

        self.field, self.keep = field, keep
        self._np: Any = numpy
        self._w, self._kx, self._ky, self._ph = (numpy.array(v, dtype=float) for v in
                                                 (field.omega, field._kx, field._ky, field.phase))
        # the last points, oldest first: a tuple replaced whole (safe should nodes run in threads)
        self._recent: tuple[tuple[tuple[float, float, float], tuple[np.ndarray, np.ndarray]], ...] = ()

    def cos_sin(self, t: float, x: float, y: float) -> tuple[np.ndarray, np.ndarray]:
        """(cos θ, sin θ) at sim time t [s] and NED position (x, y) [m]; treat the arrays as read-only."""
        key = (t, x, y)
        recent = self._recent
        for k, hit in recent:
            if k == key:
                return hit
        th = self._w * t - self._kx * x - self._ky * y + self._ph
        np_ = self._np
        out = (np_.cos(th), np_.sin(th))
        self._recent = (*recent[1 - self.keep:], (key, out)) if self.keep > 1 else ((key, out),)
        return out


class WaveLoads:
    """What a :class:`WaveField` does to one ship: first-order wave-frequency motion η_wf and the
    second-order drift loads (mean and slowly varying, Newman's approximation).

    **Wave-frequency motion** (an assumed closed-form RAO for the paper vessel). In surge, sway and yaw a
    ship has no restoring force, so its wave-frequency response is inertia-dominated; in waves long
    compared with the hull it moves with the water (Morison-type long-wave force
    :math:`(\\rho\\nabla + A)\\dot u_{water}` on a body of mass :math:`\\rho\\nabla` and added mass A gives the
    fluid particle's motion, Faltinsen 1990 ch. 3 long-wave approximation). Here the hull (a box
    L × B × T) follows the water-particle displacement averaged over its volume,
    :math:`\\xi = A e^{kz}\\sin\\theta\\,\\hat k` (linear deep-water wave theory), which gives for one
    component with relative angle β, :math:`a = k\\cos\\beta`, :math:`b = k\\sin\\beta` and the phase θ_0 at
    the ship's origin

    .. math::
       \\xi_1 = A\\cos\\beta\\,F_z\\,\\mathrm{si}(aL/2)\\,\\mathrm{si}(bB/2)\\sin\\theta_0,\\quad
       \\xi_2 = A\\sin\\beta\\,F_z\\,\\mathrm{si}(aL/2)\\,\\mathrm{si}(bB/2)\\sin\\theta_0,

       \\xi_6 = -A F_z\\,\\frac{6\\,[L\\sin\\beta\\,q(aL/2)\\,\\mathrm{si}(bB/2) - B\\cos\\beta\\,
       \\mathrm{si}(aL/2)\\,q(bB/2)]}{L^2 + B^2}\\cos\\theta_0

    with :math:`\\mathrm{si}(u) = \\sin u/u`, :math:`q(u) = (\\sin u - u\\cos u)/u^2`,
    :math:`F_z = (1 - e^{-kT})/(kT)` (the draft average of :math:`e^{kz}`) and ξ_6 the rotation that best fits
    the displacement field (:math:`\\int(x\\xi_y - y\\xi_x)dV/\\int(x^2+y^2)dV`). Long waves: |RAO| → 1 in
    surge (head/following) and sway (beam), yaw → :math:`kA\\sin\\beta\\cos\\beta(L^2-B^2)/(L^2+B^2)`;
    short waves average out. η_wf is returned in NED, (ξ_1, ξ_2) rotated by ψ.

    **Drift loads** (Newman 1974): with :math:`D_i = D(\\omega_i, \\beta_i - \\psi)` from
    :class:`DriftCoefficients` and :math:`D_{ij} \\approx \\tfrac12(D_i + D_j)`,

    .. math:: F(t) = \\sum_i\\sum_j A_iA_j D_{ij}\\cos(\\theta_i - \\theta_j)
       = \\mathrm{Re}\\Big[\\sum_i A_i D_i e^{\\mathrm j\\theta_i}
       \\;\\overline{\\sum_j A_j e^{\\mathrm j\\theta_j}}\\Big]

    (difference frequencies only; two sums of n terms per DOF instead of n²). Its mean is
    :math:`\\sum_i A_i^2 D_i \\approx 2\\int S D\\,d\\omega`. When all D_i ≥ 0 the often quoted square
    form :math:`2(\\sum_i A_i\\sqrt{D_i}\\cos\\theta_i)^2` (which takes :math:`D_{ij} = \\sqrt{D_iD_j}` and
    adds the sum-frequency terms) has the same mean; :meth:`drift_np` is the double sum, for tests.
    Body frame, on the ship at (x, y, ψ).

    The per-component RAO amplitudes and drift coefficients depend on the heading; they are recomputed
    only when ψ moved more than ``heading_tol`` (rad) since the last time (station keeping: rarely).

    **Kernels.** :meth:`eta_wf` and :meth:`drift` (the tick path) take cos θ_i and sin θ_i as numpy arrays
    from :class:`Phases` (the loops' phases to the bit; ``phases`` may be one shared with other nodes), and
    the sums as matrix–vector products with the per-heading rows cached by :meth:`_update`:
    ``[r_1; r_2] @ sin θ`` and ``r_6 @ cos θ`` for η_wf, ``[A; A D_x; A D_y; A D_N] @ cos θ`` and ``@ sin θ``
    for the drift (its eight sums). :meth:`eta_wf_ref` and :meth:`drift_ref` are the
    per-component loops, the reference; the two differ only in the summation order and in numpy's against
    libm's cosine (an n-term sum reordered moves by at most ~n ε Σ|terms|).
    """

    def __init__(self, field: WaveField, hull: Hull = PAPER_HULL, *, drift: DriftCoefficients | None = None,
                 heading_tol: float = math.radians(1.0), phases: Phases | None = None) -> None:
        if phases is not None and phases.field is not field:
            raise ValueError("phases belong to another wave field")
        self.phases = phases if phases is not None else Phases(field)
        numpy = self.phases._np
        self.field, self.hull = field, hull
        self.coef = drift if drift is not None else DriftCoefficients(hull)
        self.heading_tol = heading_tol
        self._psi: float | None = None
        self._rao: tuple[tuple[float, float, float], ...] = ()
        self._drift: tuple[tuple[float, float, float], ...] = ()
        self._rao_comp: tuple[tuple[float, ...], ...] = ()
        self._drift_comp: tuple[tuple[float, ...], ...] = ()
        # the kernels' rows for the heading (set by _update)
        self._np: Any = numpy
        self._rao12: np.ndarray = numpy.zeros((2, field.n))
        self._rao6: np.ndarray = numpy.zeros(field.n)
        self._drift_rows: np.ndarray = numpy.zeros((4, field.n))

    def _update(self, psi: float) -> None:
        if self._psi is not None and abs(psi - self._psi) <= self.heading_tol:
            return
        f, h = self.field, self.hull
        L, B, T = h.L, h.B, h.T
        rao, drift = [], []
        for A, w, k, be in zip(f.amp, f.omega, f.k, f.beta, strict=True):
            b = be - psi
            cb, sb = math.cos(b), math.sin(b)
            kT = k * T
            fz = (1.0 - math.exp(-kT)) / kT if kT > 1e-9 else 1.0
            ua, ub = 0.5 * k * cb * L, 0.5 * k * sb * B
            sa, sbb = _sinc(ua), _sinc(ub)
            common = A * fz * sa * sbb
            yaw = -A * fz * 6.0 * (L * sb * _q(ua) * sbb - B * cb * sa * _q(ub)) / (L * L + B * B)
            rao.append((common * cb, common * sb, yaw))
            d = self.coef(w, b)
            drift.append((A * d[0], A * d[1], A * d[2]))
        self._psi, self._rao, self._drift = psi, tuple(rao), tuple(drift)
        # per component, what the per-tick sums need, in one flat tuple (the hot loops below)
        self._rao_comp = tuple((w, kx, ky, ph, *r) for (_a, w, kx, ky, ph), r in zip(f._comp, rao, strict=True))
        self._drift_comp = tuple((a, w, kx, ky, ph, *d) for (a, w, kx, ky, ph), d in zip(f._comp, drift, strict=True))
        np_ = self._np
        self._rao12 = np_.array([[r[0] for r in rao], [r[1] for r in rao]])
        self._rao6 = np_.array([r[2] for r in rao])
        self._drift_rows = np_.array([f.amp, *([d[j] for d in drift] for j in range(3))])

    def eta_wf(self, t: float, x: float, y: float, psi: float) -> Vec3:
        """First-order wave-frequency motion [m, m, rad] in NED at the ship's low-frequency pose (the numpy
        kernel of :meth:`eta_wf_ref`)."""
        self._update(psi)
        ct, st = self.phases.cos_sin(t, x, y)
        s1, s2 = (self._rao12 @ st).tolist()
        s6 = float(self._rao6 @ ct)
        c, s = math.cos(psi), math.sin(psi)
        return (c * s1 - s * s2, s * s1 + c * s2, s6)

    def drift(self, t: float, x: float, y: float, psi: float) -> Vec3:
        """Mean + slowly varying drift load (X, Y, N) [N, N, N·m] in the body frame (Newman; the numpy kernel
        of :meth:`drift_ref`)."""
        self._update(psi)
        ct, st = self.phases.cos_sin(t, x, y)
        qc, c0, c1, c2 = (self._drift_rows @ ct).tolist()
        qs, s0, s1, s2 = (self._drift_rows @ st).tolist()
        return (c0 * qc + s0 * qs, c1 * qc + s1 * qs, c2 * qc + s2 * qs)

    def eta_wf_ref(self, t: float, x: float, y: float, psi: float) -> Vec3:
        """:meth:`eta_wf` as the per-component loop (the reference)."""
        self._update(psi)
        s1 = s2 = s6 = 0.0
        sin, cos = math.sin, math.cos
        for w, kx, ky, ph, r1, r2, r6 in self._rao_comp:
            th = w * t - kx * x - ky * y + ph  # the phase as WaveField.phases has it
            st = sin(th)
            s1 += r1 * st
            s2 += r2 * st
            s6 += r6 * cos(th)
        c, s = cos(psi), sin(psi)
        return (c * s1 - s * s2, s * s1 + c * s2, s6)

    def drift_ref(self, t: float, x: float, y: float, psi: float) -> Vec3:
        """:meth:`drift` as the per-component loop (the reference)."""
        self._update(psi)
        qc = qs = c0 = c1 = c2 = s0 = s1 = s2 = 0.0
        sin, cos = math.sin, math.cos
        for A, w, kx, ky, ph, d0, d1, d2 in self._drift_comp:
            th = w * t - kx * x - ky * y + ph  # the phase as WaveField.phases has it
            c, s = cos(th), sin(th)
            qc += A * c
            qs += A * s
            c0 += d0 * c
            c1 += d1 * c
            c2 += d2 * c
            s0 += d0 * s
            s1 += d1 * s
            s2 += d2 * s
        return (c0 * qc + s0 * qs, c1 * qc + s1 * qs, c2 * qc + s2 * qs)

    def mean_drift(self, psi: float) -> Vec3:
        """:math:`\\sum_i A_i^2 D(\\omega_i, \\beta_i - \\psi)`, the time average of :meth:`drift`."""
        self._update(psi)
        out = [0.0, 0.0, 0.0]
        for A, d in zip(self.field.amp, self._drift, strict=True):
            for j in range(3):
                out[j] += A * d[j]
        return (out[0], out[1], out[2])

    def drift_np(self, t: float, x: float, y: float, psi: float) -> np.ndarray:
        """The double sum :math:`\\sum_{ij} A_iA_j\\tfrac12(D_i + D_j)\\cos(\\theta_i-\\theta_j)` (reference)."""
        import numpy as np

        self._update(psi)
        a = np.array(self.field.amp)
        d = np.array(self._drift) / a[:, None]
        th = np.array(self.field.phases(t, x, y))
        c = np.cos(th[:, None] - th[None, :]) * np.outer(a, a)
        return np.array([(c * 0.5 * (d[:, j][:, None] + d[:, j][None, :])).sum() for j in range(3)])
