"""The batch engine: B fault-free runs stepped at once, every quantity an array over the runs.

It computes what :func:`shipsync.engine.sim.run_scenario` computes for each run (the same schedule: at
tick k every node reads what was published at ticks < k; the sensors every ``sensor_every`` ticks), with
the kernels of :mod:`shipsync.ship` written out on numpy arrays of shape (B,) in the same order of
operations, so that a run's numbers agree with the scalar engine's to rounding (numpy's sin, cos, exp
and hypot may differ from the C library's in the last bit; the tests hold every logged state and metric
to 1e-9 relative). The random streams are the scalar engine's: each run's sensor noise and plant bias
come from the Mersenne Twister state of ``random.Random(seed_for(seed, service))``, drawn in blocks
through numpy's MT19937 and turned into Gaussians with ``random.gauss``'s own Box–Muller pairing.

Covered (:func:`unsupported` says why not, and a caller falls back to the scalar engine):

- law ``sync`` (6) with the observers (7)–(11), ``observer_init`` ``zero``, ``first-fix`` or ``fit``;
- the main ship's helm (autopilot and DP) on its planned reference, per run;
- the plants' RK4 with current and Gauss–Markov bias, saturation; sensors with noise, bias and waves;
- station offsets in either frame, with approach and scheduled breakaway;
- the watchdog and the safety monitor as far as a fault-free run needs them. Their timing does not
  depend on the states (every run of a batch sees the same stamps), so the built-in controller's and
  monitor's own mode logic is stepped once per tick on the batch's stamps; a batch whose modes would
  leave the covered set (a watchdog breakaway, a blind breakaway) is refused with
  :class:`BatchUnsupported`. The monitor's separation and closing speed are computed per run: a run in
  which the monitor would see danger (and so order a breakaway) is dropped from the batch
  (:attr:`BatchResult.dropped`, with the reason), to be run by the scalar engine; so is a run whose
  station the monitor would find lost (its raw station error, judged per run as the monitor does).

Not covered: per-message bus faults and restarts, user nodes (``[nodes]``), laws ``full-state`` and
``tracking``, the sea (``[waves]``, ``[wind]``, ``[interaction]``, ``[thrusters]``, all off by default).
Every run of a batch must share the tick and sensor rates, the duration, the observer's start,
``controller.max_meas_age_s``, ``[watchdog]``, ``[safety]``'s closing window and the scheduled breakaway
time; everything else (seeds, vessels, gains, offsets, current, bias, noise, plans, initial states,
saturation, evaluation window) may differ from run to run.
"""

from __future__ import annotations

import hashlib
import math
import random
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cache
from types import SimpleNamespace
from typing import Any

import numpy as np
from shipsync.config.scenario import Scenario
from shipsync.errors import UserError
from shipsync.nodes.builtin import ControllerNode, MonitorNode, gains_for, reference_for, seed_for
from shipsync.ship.helm import Helm
from shipsync.ship.vessel import vessel as _vessel_by_name
from shipsync.wire.contract import ModeKind

vessel = cache(_vessel_by_name)  # one model per preset (a batch of thousands builds a handful)

PI = math.pi
TWO_PI = 2.0 * math.pi
A = Any  # an array of shape (B,) or a float (a parameter the same in every run)
V3 = tuple[Any, Any, Any]


class BatchUnsupported(UserError):  # noqa: N818 (it says what the caller does next: not batched)
    """A scenario, or a batch of them, that the batch engine does not cover (run it on the scalar engine)."""


# --------------------------------------------------------------------------------------------
# what is covered
# --------------------------------------------------------------------------------------------

def unsupported(sc: Scenario) -> str | None:
    """Why the batch engine cannot run ``sc`` on its own (None: it can)."""
    if sc.faults:
        return "per-message bus faults ([[faults]]): the wire engine runs them"
    if any(ch.use != "builtin" for ch in sc.nodes.values()):
        return "user nodes ([nodes]): only the built-in nodes are batched"
    if sc.waves.hs_m > 0.0 and (sc.waves.drift or sc.waves.motion):
        return "[waves] (hs_m > 0): wave drift and wave motion are not batched"
    if sc.wind.speed_m_s > 0.0:
        return "[wind] (speed_m_s > 0): wind loads are not batched"
    if sc.interaction.enabled:
        return "[interaction]: the ship-ship interaction (each plant reading the other's state) is not batched"
    if sc.thrusters.enabled:
        return "[thrusters]: thrust allocation is not batched"
    if sc.references.main or sc.references.supply:
        return "[references]: the position references' vote is not batched"
    if sc.controller.law != "sync":
        return f"controller.law = {sc.controller.law!r}: only law (6), 'sync', is batched"
    if sc.controller.observer_init not in ("zero", "first-fix", "fit"):
        return f"controller.observer_init = {sc.controller.observer_init!r}"
    return None


def batch_key(sc: Scenario) -> tuple[Any, ...]:
    """What every run of one batch must share (the timing of every node, hence of every mode)."""
    return (sc.dt, sc.steps, sc.sensor_every, sc.controller.observer_init, sc.controller.max_meas_age_s,
            sc.watchdog, sc.safety.closing_window_s, sc.safety.monitor, sc.breakaway.at_s, sc.tick_hz,
            sc.health_hz, sc.sensor_hz, sc.safety.station_window_s)


def check_batch(scs: Sequence[Scenario]) -> None:
    """Raise :class:`BatchUnsupported` unless the batch engine can run ``scs`` together."""
    if not scs:
        raise BatchUnsupported("an empty batch")
    for i, sc in enumerate(scs):
        why = unsupported(sc)
        if why:
            raise BatchUnsupported(f"run {i} ({sc.name}): {why}")
    k0 = batch_key(scs[0])
    for i, sc in enumerate(scs[1:], 1):
        if batch_key(sc) != k0:
            raise BatchUnsupported(f"run {i} ({sc.name}): its rates, duration, observer start, watchdog, "
                                   "safety window or breakaway time differ from run 0's")


# --------------------------------------------------------------------------------------------
# array helpers
# --------------------------------------------------------------------------------------------

def _col(values: Sequence[float]) -> A:
    """A per-run parameter: a float when every run has the same (cheaper), else an array."""
    v0 = values[0]
    if all(v == v0 for v in values):
        return float(v0)
    return np.array(values, dtype=float)


def _cols(rows: Sequence[Sequence[float]]) -> tuple[A, ...]:
    return tuple(_col([r[j] for r in rows]) for j in range(len(rows[0])))


def _wrap(a: A) -> A:
    """:func:`shipsync.ship.vessel.wrap` elementwise, the same bits: fmod(a + π, 2π) is a + π itself when
    that is in (0, 2π) (fmod is exact), so fmod, costly, runs only when some angle is outside."""
    y = a + PI
    inside = (y > 0.0) & (y < TWO_PI)
    if not inside.all():
        f = np.fmod(y, TWO_PI)
        y = np.where(inside, y, np.where(f <= 0.0, f + TWO_PI, f))
    return y - PI


# cos and sin of ψ + δ from those of ψ, for the small δ of an RK4 stage: the series of cos δ and sin δ to
# δ⁹ (exact to rounding while |δ| ≤ SHIFT_MAX) and the addition formulas; beyond it, cos and sin afresh
SHIFT_MAX = 0.05
# the plants' cos ψ, sin ψ are shifted from one step to the next, computed afresh every ANCHOR steps
ANCHOR = 32


def _cs_shift(c: A, s: A, psi: A, d: A) -> tuple[A, A]:
    m = float(np.max(np.abs(d)))
    if m > SHIFT_MAX:
        a = psi + d
        return np.cos(a), np.sin(a)
    d2 = d * d
    # as few terms as the largest δ needs: the first one left out is below 1e-20 (relative to 1 and to δ)
    if m <= 1e-5:
        cd = 1.0 + d2 * -0.5
        sd = d * (1.0 + d2 * (-1.0 / 6.0))
    elif m <= 2e-3:
        cd = 1.0 + d2 * (-0.5 + d2 * (1.0 / 24.0))
        sd = d * (1.0 + d2 * (-1.0 / 6.0 + d2 * (1.0 / 120.0)))
    else:
        cd = 1.0 + d2 * (-0.5 + d2 * (1.0 / 24.0 + d2 * (-1.0 / 720.0 + d2 * (1.0 / 40320.0))))
        sd = d * (1.0 + d2 * (-1.0 / 6.0 + d2 * (1.0 / 120.0 + d2 * (-1.0 / 5040.0 + d2 * (1.0 / 362880.0)))))
    return c * cd - s * sd, s * cd + c * sd


def _clip(x: A, lo: A, hi: A) -> A:
    return np.minimum(np.maximum(x, lo), hi)


def _sat(t: V3, lim: V3) -> V3:
    return (_clip(t[0], -lim[0], lim[0]), _clip(t[1], -lim[1], lim[1]), _clip(t[2], -lim[2], lim[2]))


def _smoothstep(x: A) -> A:
    x = _clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


@dataclass
class _Vessels:
    """A vessel's SI matrices per run, row-major entries as columns."""

    M: tuple[A, ...]
    D: tuple[A, ...]
    Minv: tuple[A, ...]
    A: tuple[A, ...]

    @staticmethod
    def of(names: Sequence[str]) -> _Vessels:
        vs = [vessel(n) for n in names]
        return _Vessels(_cols([v.M for v in vs]), _cols([v.D for v in vs]), _cols([v.Minv for v in vs]),
                        _cols([v.A for v in vs]))


def _cd(P: _Vessels, c: A, s: A, w: V3, v: V3) -> V3:
    """``Vessel.cd``: C_η(ψ, w) v + D_η v, the same operations in the same order."""
    d0, d1, d2, d3, d4, d5, d6, d7, d8 = P.D
    a0, a1, a2, a3, a4, a5, a6, a7, a8 = P.A
    w0, w1, w2 = w
    v0, v1, v2 = v
    xb0, xb1 = c * w0 + s * w1, -s * w0 + c * w1
    yb0, yb1 = c * v0 + s * v1, -s * v0 + c * v1
    ax0, ax1, ax2 = _lin3(a0, xb0, a1, xb1, a2, w2), _lin3(a3, xb0, a4, xb1, a5, w2), _lin3(a6, xb0, a7, xb1, a8, w2)
    ay0, ay1, ay2 = _lin3(a0, yb0, a1, yb1, a2, v2), _lin3(a3, yb0, a4, yb1, a5, v2), _lin3(a6, yb0, a7, yb1, a8, v2)
    b0 = 0.5 * (ay0 * w2 + ax0 * v2)
    b1 = 0.5 * (ay1 * w2 + ax1 * v2)
    b2 = 0.5 * (ay2 * w2 + ax2 * v2 - (ax0 * yb0 + ax1 * yb1 + ax2 * v2))
    z0 = _lin3(d0, yb0, d1, yb1, d2, v2)
    z1 = _lin3(d3, yb0, d4, yb1, d5, v2)
    z2 = _lin3(d6, yb0, d7, yb1, d8, v2)
    return (c * b0 - s * b1 + (c * z0 - s * z1), s * b0 + c * b1 + (s * z0 + c * z1), b2 + z2)


def _mcd(P: _Vessels, c: A, s: A, a: V3, w: V3, v: V3) -> V3:
    """``Vessel.mcd``: M_η a + C_η(ψ, w) v + D_η v."""
    m0, m1, m2, m3, m4, m5, m6, m7, m8 = P.M
    ab0, ab1, ab2 = c * a[0] + s * a[1], -s * a[0] + c * a[1], a[2]
    y0 = _lin3(m0, ab0, m1, ab1, m2, ab2)
    y1 = _lin3(m3, ab0, m4, ab1, m5, ab2)
    y2 = _lin3(m6, ab0, m7, ab1, m8, ab2)
    q = _cd(P, c, s, w, v)
    return (c * y0 - s * y1 + q[0], s * y0 + c * y1 + q[1], y2 + q[2])


def _lin3(c0: A, x0: A, c1: A, x1: A, c2: A, x2: A) -> A:
    """c0 x0 + c1 x1 + c2 x2 left to right, without the terms whose coefficient is the float 0 (the zeros of
    M, D, M⁻¹ and A of a vessel whose surge is decoupled): ±0 added to a sum leaves it as it is, so the
    value is the same but for the sign of an exact zero."""
    acc: A = None
    for c, x in ((c0, x0), (c1, x1), (c2, x2)):
        if isinstance(c, float) and c == 0.0:
            continue
        term = c * x
        acc = term if acc is None else acc + term
    return 0.0 if acc is None else acc


def _rk4(x: A, w: float, k1: A, k2: A, k3: A, k4: A) -> A:
    return x + w * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


# --------------------------------------------------------------------------------------------
# the random streams, as random.Random draws them
# --------------------------------------------------------------------------------------------

class _Stream:
    """One run's ``random.Random(seed)``: its Mersenne Twister state handed to numpy's MT19937 (whose
    ``random_sample`` is ``random.random``'s 53-bit double), Gaussians paired as ``random.gauss`` pairs
    them (cos of the first of a pair, then the cached sin)."""

    def __init__(self, seed: int) -> None:
        st = random.Random(seed).getstate()[1]
        self.rs = np.random.RandomState()
        self.rs.set_state(("MT19937", np.array(st[:624], dtype=np.uint32), int(st[624]), 0, 0.0))
        self.cached: float | None = None

    def uniform(self, n: int) -> np.ndarray:
        return self.rs.random_sample(n)

    def gauss(self, n: int) -> np.ndarray:
        out = np.empty(n)
        i = 0
        if self.cached is not None and n:
            out[0], self.cached, i = self.cached, None, 1
        m = n - i
        if m <= 0:
            return out
        pairs = (m + 1) // 2
        u = self.rs.random_sample(2 * pairs)
        x2pi = u[0::2] * TWO_PI
        g2rad = np.sqrt(-2.0 * np.log(1.0 - u[1::2]))
        z = np.empty(2 * pairs)
        z[0::2] = np.cos(x2pi) * g2rad
        z[1::2] = np.sin(x2pi) * g2rad
        out[i:] = z[:m]
        if m % 2:
            self.cached = float(z[-1])
        return out


class _Noise:
    """Per run, ``per`` Gaussians a use (a sensor's fix, a plant's step), laid out in blocks of ``block``
    uses as (block, B) arrays, one per slot; runs without a stream (``per`` 0) get zeros."""

    def __init__(self, seeds: Sequence[int], per: Sequence[int], slots: Sequence[Sequence[int]],
                 block: int, first: Sequence[int] = ()) -> None:
        self.streams = [(_Stream(s) if p else None) for s, p in zip(seeds, per, strict=True)]
        self.per, self.slots, self.block = list(per), [list(x) for x in slots], block
        self.B = len(seeds)
        self.pos = block
        self.buf: list[np.ndarray] = []
        self.active = any(self.per)

    def next(self) -> list[Any]:
        """The next use's 3 slot values per run (zeros if no run draws)."""
        if not self.active:
            return [0.0, 0.0, 0.0]
        if self.pos == self.block:
            self._fill()
        p = self.pos
        self.pos += 1
        return [b[p] for b in self.buf]

    def _fill(self) -> None:
        n = self.block
        buf = [np.zeros((n, self.B)) for _ in range(3)]
        for b, st in enumerate(self.streams):
            if st is None:
                continue
            per = self.per[b]
            g = st.gauss(n * per).reshape(n, per)
            for j, slot in enumerate(self.slots[b]):
                buf[slot][:, b] = g[:, j]
        self.buf, self.pos = buf, 0


# --------------------------------------------------------------------------------------------
# per-run configuration
# --------------------------------------------------------------------------------------------

@dataclass
class _Offsets:
    body: Any
    r: V3
    approach: bool
    ax: A
    ay: A
    app_on: Any
    a_start: A
    a_dur: A
    bat: A
    b_to: tuple[A, A]
    b_dur: A

    @staticmethod
    def of(scs: Sequence[Scenario]) -> _Offsets:
        offs = [sc.station_offset for sc in scs]
        body = np.array([o.frame == "body" for o in offs])
        app_on = np.array([o.approach_from is not None for o in offs])
        return _Offsets(
            body=bool(body[0]) if body.all() or not body.any() else body,
            r=_cols([o.r for o in offs]),
            approach=bool(app_on.any()),
            ax=_col([o.approach_from[0] if o.approach_from else 0.0 for o in offs]),
            ay=_col([o.approach_from[1] if o.approach_from else 0.0 for o in offs]),
            app_on=bool(app_on[0]) if app_on.all() or not app_on.any() else app_on,
            a_start=_col([o.approach_start for o in offs]), a_dur=_col([o.approach_duration for o in offs]),
            bat=offs[0].breakaway_at,  # shared by the batch (check_batch)
            b_to=_cols([o.breakaway_to for o in offs]),
            b_dur=_col([o.breakaway_duration for o in offs]),
        )

    def offset_at(self, t: float) -> V3:
        x, y, p = self.r
        if self.approach:
            w = _smoothstep((t - self.a_start) / self.a_dur)
            xa = self.ax + w * (x - self.ax)
            ya = self.ay + w * (y - self.ay)
            x, y = np.where(self.app_on, xa, x), np.where(self.app_on, ya, y)
        if 0.0 <= self.bat <= t:
            w = _smoothstep((t - self.bat) / self.b_dur)
            x = x + w * (self.b_to[0] - x)
            y = y + w * (self.b_to[1] - y)
        return (x, y, p)

    def station(self, t: float, em: V3, cs: tuple[A, A] | None = None) -> V3:
        ox, oy, op = self.offset_at(t)
        if self.body is not False:
            c, s = cs if cs is not None else (np.cos(em[2]), np.sin(em[2]))
            bx, by = c * ox - s * oy, s * ox + c * oy
            if self.body is True:
                ox, oy = bx, by
            else:
                ox, oy = np.where(self.body, bx, ox), np.where(self.body, by, oy)
        return (em[0] + ox, em[1] + oy, em[2] + op)

    def error(self, t: float, es: V3, em: V3, cs: tuple[A, A] | None = None) -> V3:
        st = self.station(t, em, cs)
        return (es[0] - st[0], es[1] - st[1], _wrap(es[2] - st[2]))


class _References:
    """The main ships' planned references (:class:`shipsync.ship.helm.Reference`), integrated on the tick
    grid over the distinct plans of the batch (G of them), gathered to the runs."""

    TABLE_ROWS = 400_000  # up to this many samples (ticks × distinct plans) are tabled at the start

    def __init__(self, scs: Sequence[Scenario]) -> None:
        keys: dict[Any, int] = {}
        index, first = [], []
        for i, sc in enumerate(scs):
            m = sc.main
            u0 = math.hypot(m.nu0[0], m.nu0[1])
            key = (m.plan, m.eta0, m.speed_time_constant_s, m.max_accel, m.max_turn_rate, m.turn_omega, u0)
            if key not in keys:
                keys[key] = len(keys)
                first.append(i)
            index.append(keys[key])
        ks = list(keys)
        self.G = len(ks)
        steps = scs[0].steps
        self.table: np.ndarray | None = None
        if self.G * (steps + 1) <= self.TABLE_ROWS:
            # the scalar engine's own Reference, sampled once: per tick η_d, η̇_d, η̈_d, cos ψ_d, sin ψ_d
            self.table = np.empty((steps + 1, 11, self.G))
            for g, i in enumerate(first):
                r = reference_for(scs[i])
                col = self.table[:, :, g]
                for k in range(steps + 1):
                    e, v, a = r.sample(k)
                    col[k] = (*e, *v, *a, math.cos(e[2]), math.sin(e[2]))
        self.idx = np.array(index) if self.G > 1 else None
        self.dt = scs[0].dt
        P = max(len(k[0]) for k in ks)
        self.n = np.array([len(k[0]) for k in ks])
        self.pt = np.full((self.G, P + 1), np.inf)
        self.sp = np.zeros((self.G, P + 1))
        self.hd = np.zeros((self.G, P + 1))
        for g, k in enumerate(ks):
            for j, pp in enumerate(k[0]):
                self.pt[g, j], self.sp[g, j], self.hd[g, j] = pp.t, pp.speed, pp.heading
        self.T_U, self.a_max, self.r_max, self.omega_t = (np.array([k[j] for k in ks]) for j in range(2, 6))
        self.x = np.array([k[1][0] for k in ks], dtype=float)
        self.y = np.array([k[1][1] for k in ks], dtype=float)
        self.psi = np.array([k[1][2] for k in ks], dtype=float)
        self.U = np.array([k[6] for k in ks], dtype=float)
        self.r = np.zeros(self.G)
        self.i = np.zeros(self.G, dtype=int)
        self.rows = np.arange(self.G)

    def step(self, k: int) -> tuple[tuple[V3, V3, V3], tuple[A, A]]:
        """The sample at tick k (k = 0, 1, … in turn) with cos, sin of its heading, then the integrator
        one tick on."""
        if self.table is not None:
            row = self.table[k]
            v = row[:, 0].tolist() if self.idx is None else list(row[:, self.idx])
            return ((v[0], v[1], v[2]), (v[3], v[4], v[5]), (v[6], v[7], v[8])), (v[9], v[10])
        dt, t = self.dt, k * self.dt
        i = self.i
        while True:
            adv = (i + 1 < self.n) & (self.pt[self.rows, np.minimum(i + 1, self.pt.shape[1] - 1)] <= t)
            if not adv.any():
                break
            i = i + adv
        self.i = i
        Uc, psic = self.sp[self.rows, i], self.hd[self.rows, i]
        x, y, psi, U, r = self.x, self.y, self.psi, self.U, self.r
        Udot = _clip((Uc - U) / self.T_U, -self.a_max, self.a_max)
        rdot = self.omega_t**2 * _wrap(psic - psi) - 2.0 * self.omega_t * r
        U_next = np.maximum(U + dt * Udot, 0.0)
        r_next = _clip(r + dt * rdot, -self.r_max, self.r_max)
        Udot, rdot = (U_next - U) / dt, (r_next - r) / dt
        c, s = np.cos(psi), np.sin(psi)
        out = ((x, y, psi), (U * c, U * s, r), (Udot * c - U * r * s, Udot * s + U * r * c, rdot))
        self.x, self.y, self.psi = x + dt * U * c, y + dt * U * s, psi + dt * r
        self.U, self.r = U_next, r_next
        if self.idx is None:
            return out, (c, s)
        ix = self.idx
        return (tuple(tuple(a[ix] for a in v) for v in out), (c[ix], s[ix]))  # type: ignore[return-value]


# --------------------------------------------------------------------------------------------
# the result
# --------------------------------------------------------------------------------------------

@dataclass
class BatchResult:
    """Per run: ``metrics`` (the keys of :func:`shipsync.engine.sim.run_scenario`'s, ``state_digest`` over
    the batch's own numbers, or "" without ``digest``), None for a dropped run; ``dropped`` maps a run's
    index to why it left the batch (run it on the scalar engine); ``states`` (``keep_states``): an array
    (steps + 1, B, 12) of η_m, ν_m, η_s, ν_s per tick, the rows of ``state_digest``; ``breakaway``: the
    controller's final mode was BREAKAWAY."""

    metrics: list[dict[str, Any] | None]
    dropped: dict[int, str]
    wall_s: float
    breakaway: bool = False
    states: np.ndarray | None = None
    extra: dict[str, Any] = field(default_factory=dict)


# --------------------------------------------------------------------------------------------
# the engine
# --------------------------------------------------------------------------------------------

def run_batch(scs: Sequence[Scenario], *, keep_states: bool = False, digest: bool = False,
              block: int | None = None) -> BatchResult:
    """Run every scenario of ``scs`` (fault-free; see the module docstring) at once."""
    check_batch(scs)
    sc0 = scs[0]
    B = len(scs)
    dt, steps, every = sc0.dt, sc0.steps, sc0.sensor_every
    seeds = [sc.seed for sc in scs]
    # ---------------------------------------------------------------- parameters
    Vm = _Vessels.of([sc.main.vessel for sc in scs])
    Vs = _Vessels.of([sc.supply.vessel for sc in scs])
    gains = [gains_for(sc, vessel(sc.supply.vessel)) for sc in scs]
    Kp, Kd = _cols([g.Kp for g in gains]), _cols([g.Kd for g in gains])
    L1, L2 = _cols([g.L1 for g in gains]), _cols([g.L2 for g in gains])
    sat_m = _cols([sc.main.saturation for sc in scs])
    sat_s = _cols([sc.supply.saturation for sc in scs])
    helms = [Helm(vessel(sc.main.vessel), None, sc.main.helm_omega, sc.main.helm_integral,  # type: ignore[arg-type]
                  sc.main.saturation) for sc in scs]
    hKp, hKd, hKi = _cols([h.Kp for h in helms]), _cols([h.Kd for h in helms]), _cols([h.Ki for h in helms])
    him = _cols([h.i_max for h in helms])
    dp_speed = Helm.dp_speed
    cur: list[tuple[A, A]] = []
    for sc in scs:
        env = sc.environment
        beta = env.current_dir
        cur.append((env.current_speed * math.cos(beta), env.current_speed * math.sin(beta)))
    vcx, vcy = _cols(cur)
    bsig = _cols([sc.environment.bias_sigma for sc in scs])
    bT = _col([sc.environment.bias_time_constant_s for sc in scs])
    has_bias = [sc.environment.bias_sigma != (0.0, 0.0, 0.0) for sc in scs]
    off = _Offsets.of(scs)
    ref = _References(scs)
    eval_start = _col([sc.evaluation.start_s for sc in scs])
    if block is None:
        block = int(min(1024, max(32, 2_000_000 // max(1, B * 3))))

    # sensors: bias, noise σ, waves; their streams (9 wave phases drawn first, as Sensor.reset does)
    sens: dict[str, dict[str, Any]] = {}
    for ship in ("main", "supply"):
        specs = [sc.sensors[ship] for sc in scs]
        sseeds = [seed_for(s, f"sensor-{ship}") for s in seeds]
        per, slots = [], []
        for sp in specs:
            sl = ([0, 1] if sp.sigma_pos > 0.0 else []) + ([2] if sp.sigma_psi > 0.0 else [])
            per.append(len(sl))
            slots.append(sl)
        noise = _Noise(sseeds, per, slots, block)
        waves = any(sp.wave_amp > 0.0 or sp.wave_psi_amp > 0.0 for sp in specs)
        ph = None
        if waves:  # the phases: the first 9 draws of the stream (then the Gaussians)
            rows = []
            for b, sd in enumerate(sseeds):
                st = noise.streams[b] or _Stream(sd)
                rows.append(tuple(0.0 + (TWO_PI - 0.0) * u for u in st.uniform(9)))
            ph = _cols(rows)
        else:
            for stream in noise.streams:
                if stream is not None:
                    stream.uniform(9)
        sens[ship] = dict(
            noise=noise, bias=_cols([sp.bias for sp in specs]), sp=_col([sp.sigma_pos for sp in specs]),
            sq=_col([sp.sigma_psi for sp in specs]), waves=waves, ph=ph,
            amp=_col([sp.wave_amp for sp in specs]), pamp=_col([sp.wave_psi_amp for sp in specs]),
            w=_col([2.0 * math.pi / sp.wave_period for sp in specs]),
        )
    # plant biases: 3 Gaussians at reset (the stationary start), 3 a step
    # both ships' plants are stepped as one: arrays of 2B, the main ships then the supply ships
    B2 = 2 * B

    def both(a: A, b: A) -> A:
        if not isinstance(a, np.ndarray) and not isinstance(b, np.ndarray) and a == b:
            return a
        return np.concatenate([np.broadcast_to(a, (B,)), np.broadcast_to(b, (B,))])

    pseeds = [seed_for(s, "plant-main") for s in seeds] + [seed_for(s, "plant-supply") for s in seeds]
    bias_noise = _Noise(pseeds, [3 if hb else 0 for hb in has_bias] * 2, [[0, 1, 2]] * B2, block)
    bsig = tuple(both(x, x) for x in bsig)
    bias_b: list[Any] = [0.0, 0.0, 0.0]
    if bias_noise.active:
        g0 = np.zeros((3, B2))
        for b, stream in enumerate(bias_noise.streams):
            if stream is not None:
                g0[:, b] = stream.gauss(3)
        bias_b = [bsig[j] * g0[j] for j in range(3)]
    bT = both(bT, bT)
    PM = tuple(both(a, b) for a, b in zip(Vm.M, Vs.M, strict=True))
    PD = tuple(both(a, b) for a, b in zip(Vm.D, Vs.D, strict=True))
    PI_ = tuple(both(a, b) for a, b in zip(Vm.Minv, Vs.Minv, strict=True))
    vcx, vcy = both(vcx, vcx), both(vcy, vcy)
    bias_a = np.exp(-dt / np.asarray(bT)) if isinstance(bT, np.ndarray) else math.exp(-dt / bT)
    bias_q = np.sqrt(1.0 - bias_a * bias_a) if isinstance(bias_a, np.ndarray) else math.sqrt(1.0 - bias_a * bias_a)
    bias_on = any(has_bias)

    # ---------------------------------------------------------------- the state
    def vec(rows: Sequence[Sequence[float]]) -> V3:
        return tuple(np.array([r[j] for r in rows], dtype=float) for j in range(3))  # type: ignore[return-value]

    # the plants' state: rows η (3) then ν (3), columns the main ships then the supply ships
    X = np.array([[*sc.main.eta0, *sc.main.nu0] for sc in scs] + [[*sc.supply.eta0, *sc.supply.nu0] for sc in scs],
                 dtype=float).T.copy()
    Kst = [np.empty((6, B2)) for _ in range(4)]
    TAU = np.zeros((3, B2))
    eta: dict[str, V3] = {}
    nu: dict[str, V3] = {}
    cs: dict[str, tuple[A, A]] = {}
    CS: tuple[A, A] = (np.cos(X[2]), np.sin(X[2]))

    def views() -> None:
        for ship, sl in (("main", slice(0, B)), ("supply", slice(B, B2))):
            eta[ship] = (X[0, sl], X[1, sl], X[2, sl])
            nu[ship] = (X[3, sl], X[4, sl], X[5, sl])
            cs[ship] = (CS[0][sl], CS[1][sl])

    views()
    z3 = np.zeros(B)
    ZERO3: V3 = (z3, z3, z3)
    cmd = {"main": ZERO3, "supply": ZERO3}
    meas: dict[str, V3] | None = None
    meas_stamp = 0.0
    meas_e: Any = None
    meas_cs: Any = None
    est: Any = None
    est_meta: Any = None
    est_new: Any = None
    est_meta_new: Any = None
    # observer
    init = sc0.controller.observer_init
    max_age = sc0.controller.max_meas_age_s
    ob_seq = 0
    xo = np.zeros((4, 3, B))
    fixes: list[tuple[float, Any, Any]] = []
    fit_s = sc0.watchdog.reacquire_s
    # helm
    hz: V3 = ZERO3
    hdp: Any = True  # DP (Helm.dp starts so), for every run or per run
    # the run-independent mode logic: the built-in nodes themselves, on the batch's stamps
    ctl = ControllerNode(sc0, sc0.seed)
    mon = MonitorNode(sc0, sc0.seed)
    mon.watch_station = False  # the stand-ins are far from station: the station is judged per run below
    far_m = SimpleNamespace(stamp=0.0, eta=(0.0, 0.0, 0.0), origin_ns=0)
    far_s = SimpleNamespace(stamp=0.0, eta=(1e12, 0.0, 0.0), origin_ns=0)
    safety_msg: Any = None
    breakaway_at = math.nan
    # the monitor's per-run separation samples (a ring) and its limits
    sfl = scs
    lim = _col([sc.safety.min_separation_m for sc in sfl])
    brk = _col([sc.safety.breakaway_separation_m for sc in sfl])
    hor = _col([sc.safety.time_to_limit_s for sc in sfl])
    window = sc0.safety.closing_window_s
    cap = int(window / (every * dt)) + 4
    ring = np.zeros((cap, B))
    ring_t: list[float] = []
    n_samples = 0
    sep = np.full(B, -1.0)
    alive = np.ones(B, dtype=bool)
    dropped: dict[int, str] = {}
    # the monitor's station judgement per run (MonitorNode._station_sample): beyond-the-bound flags in a window
    st_bound = _col([sc.safety.station_error_m for sc in sfl])
    st_window = sc0.safety.station_window_s
    st_q: deque[tuple[float, Any]] = deque()
    st_beyond = np.zeros(B, dtype=np.int64)
    st_acquired = np.zeros(B, dtype=bool)
    # metrics
    max_xy = np.zeros(B)
    sq = np.zeros(B)
    n_eval = np.zeros(B, dtype=np.int64)
    min_sep = np.full(B, np.inf)
    hblock = 256  # ticks hashed at a time; without keep_states only these are held
    nrows = steps + 1 if keep_states else hblock
    states = np.empty((nrows, B, 12)) if (keep_states or digest) else None
    hashers = [hashlib.sha256() for _ in range(B)] if digest else None
    sm_, ss_ = sens["main"], sens["supply"]

    def measure(S: dict[str, Any], t_meas: float, e3: V3) -> V3:
        g = S["noise"].next()
        bx, by, bp = S["bias"]
        x = e3[0] + bx
        y = e3[1] + by
        p = e3[2] + bp
        x = x + S["sp"] * g[0]
        y = y + S["sp"] * g[1]
        p = p + S["sq"] * g[2]
        if S["waves"]:
            ph, w = S["ph"], S["w"]
            wave = [0.0, 0.0, 0.0]
            for j, f in enumerate((0.8, 1.0, 1.25)):
                for d in range(3):
                    wave[d] = wave[d] + np.sin(f * w * t_meas + ph[3 * j + d]) / 3.0
            x = x + S["amp"] * wave[0]
            y = y + S["amp"] * wave[1]
            p = p + S["pamp"] * wave[2]
        return (x, y, _wrap(p))

    m0, m4, m5 = PM[0], PM[4], PM[5]
    plant_steps = 0
    pd0, pd1, pd2, pd3, pd4, pd5, pd6, pd7, pd8 = PD
    pi0, pi1, pi2, pi3, pi4, pi5, pi6, pi7, pi8 = PI_

    def body_rhs(c: A, s: A, n: np.ndarray, tau: V3, out: np.ndarray) -> np.ndarray:
        """``Vessel.body_rhs`` of both ships (η̇ rows 0–2, ν̇ rows 3–5 of ``out``) from ν (rows of n)."""
        n0, n1, r = n[0], n[1], n[2]
        u, v = n0 - (c * vcx + s * vcy), n1 - (-s * vcx + c * vcy)
        a = m4 * v + m5 * r
        b = m0 * u
        f0 = tau[0] - -a * r - _lin3(pd0, u, pd1, v, pd2, r)
        f1 = tau[1] - b * r - _lin3(pd3, u, pd4, v, pd5, r)
        f2 = tau[2] - (a * u - b * v) - _lin3(pd6, u, pd7, v, pd8, r)
        np.subtract(c * n0, s * n1, out=out[0])
        np.add(s * n0, c * n1, out=out[1])
        out[2] = r
        out[3] = _lin3(pi0, f0, pi1, f1, pi2, f2)
        out[4] = _lin3(pi3, f0, pi4, f1, pi5, f2)
        out[5] = _lin3(pi6, f0, pi7, f1, pi8, f2)
        return out

    def plant_step() -> None:
        """Plant.step of both ships on TAU (the saturated commands), RK4 on the stacked state."""
        nonlocal X, CS, bias_b
        c, s = CS
        if bias_on:
            g = bias_noise.next()
            b = bias_b = [bias_a * bias_b[j] + bias_q * bsig[j] * g[j] for j in range(3)]
            total = (TAU[0] + (c * b[0] + s * b[1]), TAU[1] + (-s * b[0] + c * b[1]), TAU[2] + b[2])
        else:
            total = (TAU[0], TAU[1], TAU[2])
        h = 0.5 * dt
        e2, n = X[2], X[3:]
        # only the heading of a stage's η enters the right-hand side (through its cos and sin)
        k1 = body_rhs(c, s, n, total, Kst[0])
        k2 = body_rhs(*_cs_shift(c, s, e2, h * k1[2]), n + h * k1[3:], total, Kst[1])
        k3 = body_rhs(*_cs_shift(c, s, e2, h * k2[2]), n + h * k2[3:], total, Kst[2])
        k4 = body_rhs(*_cs_shift(c, s, e2, dt * k3[2]), n + dt * k3[3:], total, Kst[3])
        X_old = X
        X = X + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        nonlocal plant_steps
        plant_steps += 1
        # the step's turn is small: shifted from the last (exact to a few ulps), anchored anew now and then
        CS = ((np.cos(X[2]), np.sin(X[2])) if plant_steps % ANCHOR == 0
              else _cs_shift(c, s, X_old[2], X[2] - X_old[2]))
        views()

    i0, i1, i2, i3, i4, i5, i6, i7, i8 = Vs.Minv
    kp0, kp1, kp2 = Kp
    kd0, kd1, kd2 = Kd

    def stack3(cols: Sequence[A]) -> np.ndarray:
        """Per-component parameters as (3, 1) (shared) or (3, B) (per run), to broadcast over (…, 3, B)."""
        if not any(isinstance(x, np.ndarray) for x in cols):
            return np.array(cols, dtype=float).reshape(3, 1)
        return np.array([np.broadcast_to(x, (B,)) for x in cols])

    Kp3, Kd3, L1s, L2s = stack3(Kp), stack3(Kd), stack3(L1), stack3(L2)
    EHE = np.empty((2, 3, B))  # [ê of the stage; e measured]
    YM = np.empty((2, 3, B))   # [e; η_s] measured
    KO = [np.empty((4, 3, B)) for _ in range(4)]

    def obs_rhs(c: A, s: A, ns: A, x: np.ndarray, correct: bool, out: np.ndarray) -> np.ndarray:
        """``fused_rhs`` (7)–(10) on the stacked state x = [ê, ê̇, η̂_s, η̂̇_s] (4, 3, B): the same operations
        per element, the pairs (ê, e) and (e − ê, η_s − η̂_s) stacked."""
        eh, edh, pdh = x[0], x[1], x[3]
        Qs = np.array(_cd(Vs, c, s, pdh, edh))
        Qs += Kd3 * edh
        EHE[0] = eh
        UW = Qs + Kp3 * EHE  # [Q + K_p ê; Q + K_p e]
        u0, u1, u2 = UW[:, 0], UW[:, 1], UW[:, 2]
        ub0, ub1 = c * u0 + s * u1, ns * u0 + c * u1
        z0, z1, z2 = _lin3(i0, ub0, i1, ub1, i2, u2), _lin3(i3, ub0, i4, ub1, i5, u2), _lin3(i6, ub0, i7, ub1, i8, u2)
        vel = out[1::2]  # the rates of ê̇ and η̂̇_s
        np.negative(c * z0 - s * z1, out=vel[:, 0])
        np.negative(s * z0 + c * z1, out=vel[:, 1])
        np.negative(z2, out=vel[:, 2])
        if not correct:
            out[0::2] = x[1::2]
            return out
        til = YM - x[0::2]  # [e − ê; η_s − η̂_s]
        til[:, 2] = _wrap(til[:, 2])
        np.add(x[1::2], L1s * til, out=out[0::2])
        vel += L2s * til
        return out

    def fit(ms_eta: V3, e: V3) -> bool:
        """ObserverNode._fit on arrays (sums in the same order)."""
        nonlocal xo
        fx = fixes
        if not fx or meas_stamp > fx[-1][0]:
            fx.append((meas_stamp, ms_eta, e))
        if len(fx) < 3 or fx[-1][0] - fx[0][0] < fit_s - 1e-9:
            return False
        ts = [f[0] for f in fx]
        tm = sum(ts) / len(ts)
        stt = sum((ti - tm) ** 2 for ti in ts)

        def line(j: int) -> tuple[V3, V3]:
            pos: list[Any] = [z3, z3, z3]
            vel: list[Any] = [z3, z3, z3]
            for d in range(3):
                ys: list[Any] = [f[j][d] for f in fx]  # type: ignore[index]
                if d == 2:
                    for i in range(1, len(ys)):
                        ys[i] = ys[i - 1] + _wrap(ys[i] - ys[i - 1])
                ym = sum(ys) / len(ys)
                slope = sum((ti - tm) * (yi - ym) for ti, yi in zip(ts, ys, strict=True)) / stt
                pos[d], vel[d] = ym + slope * (ts[-1] - tm), slope
            return (pos[0], pos[1], pos[2]), (vel[0], vel[1], vel[2])

        (ps, vs), (pe, ve) = line(1), line(2)
        xo = np.array([pe, ve, ps, vs])
        fx.clear()
        return True

    t0 = time.perf_counter()
    for k in range(steps + 1):
        t = k * dt
        # ---------------- controller: law (6) on the estimate of tick < k
        if ctl.first_k is None:
            ctl.first_k = k
        inbox: dict[str, Any] = {}
        if est_meta is not None:
            inbox["est"] = est_meta
        if safety_msg is not None:
            inbox["safety"] = safety_msg
        before = ctl.mode
        ctl._watch(t, inbox)
        if ctl.mode != ModeKind.BREAKAWAY and 0.0 <= ctl.breakaway_at <= t:
            ctl._set(ModeKind.BREAKAWAY, "scheduled breakaway")
        if ctl.offset is not ctl.nominal:
            raise BatchUnsupported(f"t = {t:g} s: {ctl.reason} (a watchdog breakaway is not batched)")
        if ctl.mode == ModeKind.BREAKAWAY:
            if est is None or ctl.age > ctl.degraded_after:
                raise BatchUnsupported(f"t = {t:g} s: a blind breakaway is not batched")
            if ctl.mode != before and breakaway_at != breakaway_at:
                breakaway_at = t
        if est is not None:
            c, s = est["cs"]
            mcd = _mcd(Vs, c, s, est["emdd"], est["esd"], est["emd"])
            e, edh = est["e"], est["edh"]
            te = (mcd[0] - kd0 * edh[0] - kp0 * e[0], mcd[1] - kd1 * edh[1] - kp1 * e[1],
                  mcd[2] - kd2 * edh[2] - kp2 * e[2])
            cmd_s_new = _sat((c * te[0] + s * te[1], -s * te[0] + c * te[1], te[2]), sat_s)
        else:
            cmd_s_new = ZERO3
        # ---------------- observer (7)–(11) and monitor on the measurements of tick < k
        if meas is not None:
            age = t - meas_stamp
            correct = age <= max_age
            es_m = meas["supply"]
            e = meas_e
            ok = True
            if ob_seq == 0:
                if init == "fit":
                    ok = correct and fit(es_m, e)
                elif init == "first-fix":
                    xo = np.array([e, ZERO3, es_m, ZERO3])
            if ok:
                c, s = meas_cs
                ns = -s
                h = 0.5 * dt
                x0 = xo
                k1 = obs_rhs(c, s, ns, x0, correct, KO[0])
                k2 = obs_rhs(c, s, ns, x0 + h * k1, correct, KO[1])
                k3 = obs_rhs(c, s, ns, x0 + h * k2, correct, KO[2])
                k4 = obs_rhs(c, s, ns, x0 + dt * k3, correct, KO[3])
                bef = x0[3] - x0[1]
                xo = x0 + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
                emd = xo[3] - xo[1]
                emdd = (emd - bef) / dt if correct else np.zeros((3, B))
                ob_seq += 1
                est_new = dict(e=e, edh=xo[1], esd=xo[3], emd=emd, emdd=emdd, cs=meas_cs, x=xo)
                est_meta_new = SimpleNamespace(stamp=t, corrected=correct, meas_age_s=age, seq=ob_seq)
            else:
                est_new, est_meta_new = est, est_meta
            # the monitor: the shared logic on far-apart stand-ins, the separations per run
            far_m.stamp = far_s.stamp = meas_stamp
            safety_msg = mon.step(k, {"meas/main": far_m, "meas/supply": far_s})[0][1]
            if not ring_t or meas_stamp > ring_t[-1]:
                mm_, ms_ = meas["main"], meas["supply"]
                sep = np.hypot(ms_[0] - mm_[0], ms_[1] - mm_[1])
                ring[n_samples % cap] = sep
                n_samples += 1
                ring_t.append(meas_stamp)
                while ring_t[0] < meas_stamp - window - 1e-9:
                    del ring_t[0]
                n = len(ring_t)
                closing: Any = 0.0
                if n >= 3 and ring_t[-1] - ring_t[0] >= 0.5 * window - 1e-9:
                    tm = sum(ring_t) / n
                    stt = sum((ti - tm) ** 2 for ti in ring_t)
                    wts = np.zeros(cap)
                    for j, ti in enumerate(ring_t):
                        wts[(n_samples - n + j) % cap] = (ti - tm) / stt
                    closing = -(wts @ ring)
                gap = sep - lim
                pos_c = np.asarray(closing) > 0.0
                ttl_hit = pos_c & (gap / np.where(pos_c, closing, 1.0) < hor)
                danger = (sep < brk) | (gap <= 0.0) | ttl_hit
                bad = danger & alive
                if bad.any():
                    for bi in np.flatnonzero(bad):
                        dropped[int(bi)] = (f"t = {t:g} s: the safety monitor sees danger (separation "
                                           f"{float(np.asarray(sep)[bi]):.2f} m): it would order a breakaway")
                    alive &= ~danger
                if sc0.safety.monitor:
                    exy = np.hypot(meas_e[0], meas_e[1])
                    flags = (exy > st_bound) | (t - meas_stamp > max_age)  # a stale pair backs nothing
                    st_q.append((meas_stamp, flags))
                    st_beyond += flags
                    while st_q[0][0] < meas_stamp - st_window - 1e-9:
                        st_beyond -= st_q.popleft()[1]
                    if len(st_q) >= 3 and meas_stamp - st_q[0][0] >= 0.5 * st_window - 1e-9:
                        lost = 2 * st_beyond > len(st_q)
                        gone = lost & st_acquired & alive
                        for bi in np.flatnonzero(gone):
                            dropped[int(bi)] = (f"t = {t:g} s: the safety monitor finds the station lost (raw "
                                               f"station error {float(np.asarray(exy)[bi]):.2f} m): the mode "
                                               "would change")
                        alive &= ~gone
                        st_acquired |= ~lost
        else:
            est_new, est_meta_new = est, est_meta
            safety_msg = mon.step(k, {})[0][1]
        # ---------------- sensors on the states of tick k − 1
        if k >= 1 and k % every == 0:
            ts_ = (k - 1) * dt
            meas = {"main": measure(sm_, ts_, eta["main"]), "supply": measure(ss_, ts_, eta["supply"])}
            meas_stamp = ts_
            ms_e = meas["supply"]
            c, s = cs["supply"]  # of the true heading measured: the fix's differs by its noise, bias, waves
            meas_cs = _cs_shift(c, s, eta["supply"][2], ms_e[2] - eta["supply"][2])
            meas_e = off.error(ts_, ms_e, meas["main"])
            for j in range(3):
                YM[0, j] = EHE[1, j] = meas_e[j]
                YM[1, j] = ms_e[j]
        # ---------------- helm on the main ship's state of tick k − 1
        if k >= 1:
            j = min(max(round(((k - 1) * dt) / dt), 0), steps)
            if j != k - 1:
                raise BatchUnsupported(f"tick {k}: the helm would read the reference at tick {j}")
            (ed, vd, ad), (cdd, sdd) = ref.step(k - 1)
            em, nm = eta["main"], nu["main"]
            U_d = np.hypot(vd[0], vd[1])
            dpv = U_d < dp_speed
            dp: Any
            if isinstance(dpv, np.ndarray) or isinstance(hdp, np.ndarray):  # per run
                dp = np.broadcast_to(dpv, (B,))
                changed = dp != hdp
                if changed.any():  # the integral restarts at a change of mode
                    hz = tuple(np.where(changed, 0.0, zz) for zz in hz)  # type: ignore[assignment]
                hdp = dp
                all_dp, no_dp = bool(dp.all()), not dp.any()
            else:  # one reference for the batch: one mode
                dp = bool(dpv)
                if dp != hdp:
                    hz = ZERO3
                hdp = all_dp = dp
                no_dp = not dp
            M, D = Vm.M, Vm.D
            e_psi = _wrap(em[2] - ed[2])
            if not all_dp:  # the autopilot
                u_dot_d = ad[0] * cdd + ad[1] * sdd
                r_d, r_dot_d = vd[2], ad[2]
                zpsi = _clip(hz[2] + dt * e_psi, -him[2], him[2])
                Xf = M[0] * u_dot_d + D[0] * U_d - hKd[0] * (nm[0] - U_d)
                Nf = (M[8] * r_dot_d + D[8] * r_d - hKp[2] * e_psi - hKd[2] * (nm[2] - r_d)
                      - hKi[2] * zpsi)
            if not no_dp:  # DP
                c, s = cs["main"]
                edot = (c * nm[0] - s * nm[1], s * nm[0] + c * nm[1], nm[2])
                ee = (em[0] - ed[0], em[1] - ed[1], e_psi)
                ed_ = (edot[0] - vd[0], edot[1] - vd[1], edot[2] - vd[2])
                zdp = tuple(_clip(hz[j] + dt * ee[j], -him[j], him[j]) for j in range(3))
                mcd = _mcd(Vm, c, s, ad, edot, vd)
                te = tuple(mcd[j] - hKd[j] * ed_[j] - hKp[j] * ee[j] - hKi[j] * zdp[j] for j in range(3))
                tdp = (c * te[0] + s * te[1], -s * te[0] + c * te[1], te[2])
            if all_dp:
                tau_m, hz = tdp, zdp
            elif no_dp:
                tau_m, hz = (Xf, z3, Nf), (z3, z3, zpsi)
            else:
                tau_m = (np.where(dp, tdp[0], Xf), np.where(dp, tdp[1], z3), np.where(dp, tdp[2], Nf))
                hz = (np.where(dp, zdp[0], 0.0), np.where(dp, zdp[1], 0.0), np.where(dp, zdp[2], zpsi))
            cmd_m_new = _sat(tau_m, sat_m)
        else:
            cmd_m_new = ZERO3
        # ---------------- plants on the commands of tick k − 1 (the stale-command watchdog never acts:
        # a command is put every tick, so its age at the plant is 0)
        if k >= 1:
            cm, cs_ = cmd["main"], cmd["supply"]
            for j in range(3):
                TAU[j, :B] = cm[j]
                TAU[j, B:] = cs_[j]
            plant_step()
        cmd = {"main": cmd_m_new, "supply": cmd_s_new}
        est, est_meta = est_new, est_meta_new
        # ---------------- metrics on the states of tick k
        em, es = eta["main"], eta["supply"]
        ox, oy, _ = off.offset_at(t)
        if off.body is not False:
            c, s = cs["main"]
            bx, by = c * ox - s * oy, s * ox + c * oy
            if off.body is True:
                ox, oy = bx, by
            else:
                ox, oy = np.where(off.body, bx, ox), np.where(off.body, by, oy)
        exy = np.hypot(es[0] - (em[0] + ox), es[1] - (em[1] + oy))
        inw = t >= eval_start
        if inw is True or (inw is not False and np.any(inw)):
            if inw is True:
                np.maximum(max_xy, exy, out=max_xy)
                sq += exy * exy
                n_eval += 1
            else:
                max_xy = np.where(inw, np.maximum(max_xy, exy), max_xy)
                sq = np.where(inw, sq + exy * exy, sq)
                n_eval += inw
        np.minimum(min_sep, np.hypot(es[0] - em[0], es[1] - em[1]), out=min_sep)
        if states is not None:
            row = states[k % nrows]
            nm, ns = nu["main"], nu["supply"]
            for j, a in enumerate((*em, *nm, *es, *ns)):
                row[:, j] = a
            if hashers is not None and (k + 1) % hblock == 0:
                _hash(hashers, states[(k + 1 - hblock) % nrows:(k + 1 - hblock) % nrows + hblock])
    wall = time.perf_counter() - t0
    if hashers is not None and states is not None and (steps + 1) % hblock:
        start = ((steps + 1) - (steps + 1) % hblock) % nrows
        _hash(hashers, states[start:start + (steps + 1) % hblock])

    # ---------------------------------------------------------------- the metrics
    t = steps * dt
    em, es = eta["main"], eta["supply"]
    fe = off.error(t, es, em)
    stn = off.station(t, em)
    fxy = np.hypot(fe[0], fe[1])
    fpsi = np.degrees(np.abs(fe[2]))
    if est is not None:
        xo_ = est["x"]
        emh = (xo_[2][0] - xo_[0][0], xo_[2][1] - xo_[0][1])
        fobs = np.hypot(emh[0] - stn[0], emh[1] - stn[1])
    else:
        fobs = np.full(B, math.nan)
    duration = steps * dt
    fxy, fpsi, fobs = (np.broadcast_to(x, (B,)) for x in (fxy, fpsi, fobs))
    out: list[dict[str, Any] | None] = []
    for b, sc in enumerate(scs):
        if not alive[b]:
            out.append(None)
            continue
        ne = int(n_eval[b])
        out.append({
            "scenario": sc.name, "seed": sc.seed, "duration_s": duration, "steps": steps + 1,
            "wall_s": wall / B, "realtime_factor": duration * B / wall if wall > 0 else math.inf,
            "final_error_xy_m": float(fxy[b]), "final_error_psi_deg": float(fpsi[b]),
            "max_error_xy_m": float(max_xy[b]) if ne else math.nan,
            "rms_error_xy_m": math.sqrt(float(sq[b]) / ne) if ne else math.nan,
            "min_separation_m": float(min_sep[b]),
            "final_observer_error_m": float(fobs[b]),
            "state_digest": hashers[b].hexdigest() if hashers is not None else "",
            "breakaway_ordered_at_s": breakaway_at,
        })
    return BatchResult(out, dropped, wall, ctl.mode == ModeKind.BREAKAWAY,
                       states if keep_states else None)


def _hash(hashers: list[Any], rows: np.ndarray) -> None:
    """The runs' digests over these ticks: per run, its rows as little-endian float64, tick after tick."""
    per_run = np.ascontiguousarray(rows.transpose(1, 0, 2), dtype="<f8")
    for b, h in enumerate(hashers):
        h.update(per_run[b].tobytes())
