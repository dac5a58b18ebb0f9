"""Redundant position references (DGNSS, HPR, laser, …) with faults, and the voting in front of the observer.

**A reference** measures the horizontal position (x, y) [m, NED] with a constant bias b and seeded white
noise σ, :math:`p_k = p(t_k) + b + \\sigma w_k`, plus any of these faults from a start time t_0:

- ``jump``: an offset ``value`` (dx, dy) [m] for ``duration`` s, then back (a glitch, e.g. a cycle slip);
- ``drift``: an offset growing at ``value`` (vx, vy) [m/s] from t_0;
- ``bias``: a permanent step ``value`` (dx, dy) [m];
- ``noise``: σ multiplied by ``value[0]``;
- ``freeze``: the output held at its last value before t_0.

**Voting** (in the spirit of the DP class rules' "three independent position references" and the
median/consistency tests used by DP systems, e.g. IMCA M 103; the statistics below are this module's own,
stated in full): with the *active* (not isolated) references' component-wise median :math:`\\hat p_k`
and the deviations :math:`e_{i,k} = p_{i,k} - \\hat p_k`, over a sliding window of W samples,

- offset test (jump, bias step, drift): :math:`|\\bar e_i| > b_{tol} + k\\,\\sigma_i/\\sqrt W`;
  with white noise :math:`\\sqrt W|\\bar e_i|/\\sigma_e` is Rayleigh, and :math:`\\sigma_e^2 \\le \\sigma^2`
  (for three equal references :math:`E[e^2] = 0.78\\sigma^2` from the normal order statistics), so the
  per-sample false-alarm probability is at most :math:`e^{-k^2/2}` even with b_tol = 0;
- noise test: :math:`\\mathrm{med}_{W-1}|e_{i,k} - e_{i,k-1}|^2\\,/\\,(4\\sigma_i^2\\ln 2) > k_{var}`, the
  median of the squared successive differences in the window: about 1 when healthy (|Δe|² is
  :math:`2\\sigma_\\Delta^2\\chi^2_2/2`, exponential with median :math:`4\\sigma_e^2\\ln 2`), blind to a
  step or a drift (one difference, or a constant shift of vΔt), so it names a noise increase; with
  k_var = 9 a healthy sample trips it only if 5 of 9 exponentials exceed 6.2 times their mean, p ≈ 4·10⁻¹²;
- freeze test: ``n_freeze`` successive samples exactly equal (a live reference with noise never repeats).

A reference is *suspect* while any test trips and is *isolated* (latched, with the time and the reasons)
after ``confirm`` successive suspect samples. With 3 or more active references the offending one is
isolated; with **2 a disagreement is detected but cannot be attributed** (both are marked suspect with
reason ``disagree``, neither isolated; the freeze test, a self-check, still isolates); with 1 nothing is
checked. The voted position is the median of the active references (3 or more), the inverse-variance
mean of 2, or the one left.

**Isolation times** (noise-free reasoning, sample interval Δt, T_m = b_tol + kσ/√W, c = ``confirm``;
counting the first sample at or after t_0 as sample 1, isolation at sample n, i.e. t_0 + (n − 1)Δt):

- step offset J (jump, bias) with |J| > T_m: :math:`n = \\lceil W T_m/|J|\\rceil + c - 1`;
- drift v (sample j ≥ 0 after t_0 is offset by j v Δt): the window mean after sample j is
  :math:`v\\Delta t\\,j(j+1)/(2W)` for j < W and :math:`v\\Delta t\\,(j - (W-1)/2)` after; with j* the
  first to pass T_m, :math:`n = j^* + c`;
- freeze: the n_freeze-th repeat trips the test, :math:`n = n_{freeze} + c - 1`;
- noise ×f (f² ≫ k_var): within W + c samples.

With the defaults (W = 10, k = 6, b_tol = 1 m, k_var = 9, c = 3) and σ = 0.3 m, T_m = 1.57 m: a 5 m jump is isolated at
sample 6 (5 s after it at 1 Hz), a 0.5 m/s drift at sample 11 (10 s, when it is 5 m off; the median has not
followed it, so the voted position stays within the healthy references' noise).

Standard library only; seeded (``random.Random``).
"""

from __future__ import annotations

import math
import random
from collections import deque
from dataclasses import dataclass, field

Vec2 = tuple[float, float]
FAULT_KINDS = ("jump", "drift", "bias", "noise", "freeze")


@dataclass(frozen=True, slots=True)
class RefFault:
    kind: str
    t0: float
    value: Vec2 = (0.0, 0.0)
    duration: float = math.inf

    def __post_init__(self) -> None:
        if self.kind not in FAULT_KINDS:
            raise ValueError(f"fault kind must be one of {FAULT_KINDS}")


class PositionReference:
    """One position reference: ``measure(t, x, y)`` → (x, y) with bias, noise and faults."""

    def __init__(self, name: str, sigma: float, bias: Vec2 = (0.0, 0.0), faults: tuple[RefFault, ...] = (),
                 seed: int = 0) -> None:
        self.name, self.sigma, self.bias, self.faults = name, sigma, bias, faults
        self._rng = random.Random(seed)
        self._last: Vec2 | None = None

    @property
    def last(self) -> Vec2 | None:
        """The last fix given (None before the first)."""
        return self._last

    def _faulted(self, t: float) -> tuple[float, float, float, bool]:
        """(bias x, bias y, noise factor, frozen) at t: the constant bias and every fault begun by then."""
        bx, by = self.bias
        s = 1.0
        frozen = False
        for f in self.faults:
            if t < f.t0:
                continue
            if f.kind == "bias" or (f.kind == "jump" and t < f.t0 + f.duration):
                bx, by = bx + f.value[0], by + f.value[1]
            elif f.kind == "drift":
                bx, by = bx + f.value[0] * (t - f.t0), by + f.value[1] * (t - f.t0)
            elif f.kind == "noise":
                s *= f.value[0]
            elif f.kind == "freeze":
                frozen = True
        return bx, by, s, frozen

    def measure(self, t: float, x: float, y: float) -> Vec2:
        bx, by, f, frozen = self._faulted(t)
        s = self.sigma * f
        g = self._rng.gauss
        nx, ny = g(0.0, 1.0), g(0.0, 1.0)  # drawn always: the stream does not depend on the faults
        if frozen and self._last is not None:
            return self._last
        p = (x + bx + s * nx, y + by + s * ny)
        self._last = p
        return p


class RangeBearingReference(PositionReference):
    """A relative reference on the supply ship (a laser or microwave range–bearing sensor aimed at the main
    ship, as used alongside): range ρ and bearing β (in the own body frame) to the main ship's reference
    point, with noise σ_ρ [m] and σ_β [rad], turned into an own-ship position with the main ship's
    position as its own reference system gives it over the link (taken as exact here) and the own heading:

    .. math:: \\rho = |p_m - p|,\\ \\beta = \\operatorname{atan2}(y_m - y, x_m - x) - \\psi,\\qquad
       \\hat p = p_m - (\\rho + \\sigma_\\rho w_1)\\,[\\cos, \\sin](\\beta + \\sigma_\\beta w_2 + \\psi)

    Its faults act on that position as a DGNSS's do (offsets in NED metres; ``noise`` scales σ_ρ and σ_β).
    For the vote it counts with the per-axis σ of its position error at the nominal range ρ_0,
    :math:`\\sqrt{(\\sigma_\\rho^2 + \\rho_0^2\\sigma_\\beta^2)/2}` (:meth:`sigma_at`)."""

    def __init__(self, name: str, sigma_range: float, sigma_bearing: float, rho0: float,
                 faults: tuple[RefFault, ...] = (), seed: int = 0) -> None:
        super().__init__(name, self.sigma_at(sigma_range, sigma_bearing, rho0), (0.0, 0.0), faults, seed)
        self.sigma_range, self.sigma_bearing = sigma_range, sigma_bearing

    @staticmethod
    def sigma_at(sigma_range: float, sigma_bearing: float, rho: float) -> float:
        return math.sqrt(0.5 * (sigma_range ** 2 + (rho * sigma_bearing) ** 2))

    def measure_relative(self, t: float, x: float, y: float, psi: float, xm: float, ym: float) -> Vec2:
        bx, by, f, frozen = self._faulted(t)
        g = self._rng.gauss
        n1, n2 = g(0.0, 1.0), g(0.0, 1.0)
        if frozen and self._last is not None:
            return self._last
        rho = math.hypot(xm - x, ym - y) + f * self.sigma_range * n1
        a = math.atan2(ym - y, xm - x) + f * self.sigma_bearing * n2  # β + ψ: the bearing in NED
        p = (xm - rho * math.cos(a) + bx, ym - rho * math.sin(a) + by)
        self._last = p
        return p


@dataclass(slots=True)
class RefState:
    status: str = "healthy"          # healthy | suspect | isolated
    since: float | None = None       # time isolated
    reason: str = ""
    run: int = 0                     # successive suspect samples


@dataclass(frozen=True, slots=True)
class Vote:
    position: Vec2 | None
    states: tuple[tuple[str, str], ...]   # (status, reason) per reference
    active: int
    disagreement: bool = False


@dataclass(slots=True)
class _Window:
    e: deque[Vec2] = field(default_factory=deque)
    sx: float = 0.0
    sy: float = 0.0
    last: Vec2 | None = None
    repeats: int = 0
    d2: deque[float] = field(default_factory=deque)


class Voter:
    """Median voting with offset/noise/freeze tests over a sliding window (module docstring)."""

    def __init__(self, sigmas: tuple[float, ...] | list[float], *, window: int = 10, k: float = 6.0,
                 bias_tol: float = 1.0, k_var: float = 9.0, n_freeze: int = 5, confirm: int = 3) -> None:
        if window < 2:
            raise ValueError("window must be at least 2 samples")
        self.sigmas = tuple(sigmas)
        self.W, self.k, self.bias_tol, self.k_var = window, k, bias_tol, k_var
        self.n_freeze, self.confirm = n_freeze, confirm
        self.states = [RefState() for _ in self.sigmas]
        self._win = [_Window() for _ in self.sigmas]
        self._pair = _Window()
        self._scale = list(self.sigmas)

    def threshold(self, i: int) -> float:
        """T_m of reference i [m]."""
        return self.bias_tol + self.k * self._scale[i] / math.sqrt(self.W)

    def _rescale(self, active: list[int]) -> None:
        """The σ each test divides by: σ_i, but no less than the median σ of the active references. A
        deviation from the median carries the median's noise too: a reference much more precise than the
        others (a laser beside DGNSS) would otherwise fail the noise test on their noise. Equal σ: σ_i."""
        med = _median(sorted(self.sigmas[i] for i in active))
        for i in active:
            self._scale[i] = max(self.sigmas[i], med)

    @staticmethod
    def _push(w: _Window, e: Vec2, W: int) -> None:
        if w.e:
            p = w.e[-1]
            w.d2.append((e[0] - p[0]) ** 2 + (e[1] - p[1]) ** 2)
            if len(w.d2) > W - 1:
                w.d2.popleft()
        w.e.append(e)
        w.sx += e[0]
        w.sy += e[1]
        if len(w.e) > W:
            o = w.e.popleft()
            w.sx -= o[0]
            w.sy -= o[1]

    def _tests(self, i: int) -> list[str]:
        w, n = self._win[i], len(self._win[i].e)
        out = []
        mx, my = w.sx / n, w.sy / n
        if math.hypot(mx, my) > self.threshold(i):
            out.append("offset")
        if len(w.d2) >= self.W - 1 and \
                _median(sorted(w.d2)) / (4.0 * math.log(2.0) * self._scale[i] ** 2) > self.k_var:
            out.append("noise")
        return out

    def _mark(self, t: float, i: int, reasons: list[str], can_isolate: bool) -> None:
        st = self.states[i]
        if st.status == "isolated":
            return
        if reasons:
            st.run += 1
            st.reason = "+".join(reasons)
            if can_isolate and st.run >= self.confirm:
                st.status, st.since = "isolated", t
            else:
                st.status = "suspect"
        else:
            st.status, st.reason, st.run = "healthy", "", 0

    def update(self, t: float, meas: list[Vec2] | tuple[Vec2, ...]) -> Vote:
        """One sample of every reference (same order as ``sigmas``) at time t → the vote."""
        # freeze self-check, whatever the number of references
        frozen = []
        for w, p in zip(self._win, meas, strict=True):
            w.repeats = w.repeats + 1 if w.last == p else 0
            w.last = p
            frozen.append(w.repeats >= self.n_freeze)
        active = [i for i, s in enumerate(self.states) if s.status != "isolated"]
        disagreement = False
        if len(active) >= 3:
            self._rescale(active)
            xs = sorted(meas[i][0] for i in active)
            ys = sorted(meas[i][1] for i in active)
            med = (_median(xs), _median(ys))
            for i in active:
                self._push(self._win[i], (meas[i][0] - med[0], meas[i][1] - med[1]), self.W)
                self._mark(t, i, ["frozen"] * frozen[i] + self._tests(i), True)
        elif len(active) == 2:
            a, b = active
            d = (meas[a][0] - meas[b][0], meas[a][1] - meas[b][1])
            self._push(self._pair, d, self.W)
            n = len(self._pair.e)
            m = math.hypot(self._pair.sx / n, self._pair.sy / n)
            s = math.hypot(self.sigmas[a], self.sigmas[b])
            disagreement = m > self.bias_tol + self.k * s / math.sqrt(self.W)
            for i in active:
                if frozen[i]:
                    self._mark(t, i, ["frozen"], True)
                else:
                    self._mark(t, i, ["disagree"] if disagreement else [], False)
        elif len(active) == 1 and frozen[active[0]]:
            self._mark(t, active[0], ["frozen"], True)
        active = [i for i, s in enumerate(self.states) if s.status != "isolated"]
        return Vote(self._voted(meas, active), tuple((s.status, s.reason) for s in self.states), len(active),
                    disagreement)

    def _voted(self, meas: list[Vec2] | tuple[Vec2, ...], active: list[int]) -> Vec2 | None:
        if len(active) >= 3:
            return (_median(sorted(meas[i][0] for i in active)), _median(sorted(meas[i][1] for i in active)))
        if len(active) == 2:
            a, b = active
            wa, wb = 1.0 / self.sigmas[a] ** 2, 1.0 / self.sigmas[b] ** 2
            return ((wa * meas[a][0] + wb * meas[b][0]) / (wa + wb), (wa * meas[a][1] + wb * meas[b][1]) / (wa + wb))
        if len(active) == 1:
            return meas[active[0]]
        return None


def _median(v: list[float]) -> float:
    n = len(v)
    return v[n // 2] if n % 2 else 0.5 * (v[n // 2 - 1] + v[n // 2])


def step_isolation_samples(J: float, T_m: float, W: int, confirm: int) -> int:
    """n of a step offset |J| > T_m: isolated at its n-th sample (module docstring)."""
    return math.ceil(W * T_m / abs(J)) + confirm - 1


def drift_isolation_samples(v_dt: float, T_m: float, W: int, confirm: int) -> int:
    """n of a drift of v·Δt per sample: isolated at its n-th sample (module docstring)."""
    j = 0
    while True:
        m = v_dt * (j * (j + 1) / (2 * W) if j < W else j - (W - 1) / 2)
        if m > T_m:
            return j + confirm
        j += 1
