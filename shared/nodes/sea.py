"""The sea a scenario asks for, built for the nodes: waves, wind, interaction, thrusters and the redundant
position references with their vote (docs/SEA.md).

Every node that needs the sea builds its own copy from the scenario (the plants for the loads, the sensors
for the wave motion): the same scenario and seed give the same realisation in every process, so a
distributed run sees the sea a one-process run sees. The waves are seeded from the scenario seed plus
``[waves] seed_offset``, the gusts from the scenario seed, each on its own stream (:func:`seed_for`), and
both ships are in the same sea and the same wind.

Directions in the scenario are where waves and wind come *from*; the models take where they go *to*.

Within one process the nodes share the realisations (:func:`_wave_field`, :func:`_gusts`: immutable once
built, with memos of the last points evaluated, so the sensor's wave motion and the next tick's drift at
the same state take the cosines once, and the two ships' gusts at one time are summed once); each node
keeps its own :class:`WaveLoads` (its heading's rows). A memo returns the bits a fresh evaluation would,
so a distributed run, where no node shares, takes the same trajectory.
"""

from __future__ import annotations

import functools
import math
import zlib

from shipsync.config.scenario import ReferenceFaultConfig, Scenario
from shipsync.ship.interaction import Interaction, InteractionParams
from shipsync.ship.references import PositionReference, RangeBearingReference, RefFault, Vote, Voter
from shipsync.ship.thrusters import Fault, ThrusterSet, paper_thrusters
from shipsync.ship.vessel import Vec3
from shipsync.ship.waves import DriftCoefficients, Phases, WaveField, WaveLoads
from shipsync.ship.wind import Wind, relative_wind, wind_load
from shipsync.wire.contract import RefStatus, RefStatusKind, ThrusterStatus


def sea_seed(seed: int, stream: str) -> int:
    """A stable stream per model (as :func:`shipsync.nodes.builtin.seed_for` per service)."""
    return (int(seed) << 32) ^ zlib.crc32(f"sea/{stream}".encode())


def wave_loads(sc: Scenario) -> WaveLoads | None:
    """The scenario's sea as one ship feels it, or None without waves (``hs_m`` 0)."""
    w = sc.waves
    if w.hs_m <= 0.0:
        return None
    phases = _wave_field(w.hs_m, w.tp_s, w.gamma, w.direction + math.pi, w.spreading, w.components,
                         sea_seed(sc.seed + w.seed_offset, "waves"))
    return WaveLoads(phases.field, drift=_drift_coefficients(), phases=phases)


@functools.lru_cache(maxsize=4)
def _wave_field(Hs: float, Tp: float, gamma: float, direction: float, spreading: float, n: int,
                seed: int) -> Phases:
    """One realisation (and its phase memo) per process and set of parameters, shared by the nodes."""
    return Phases(WaveField(Hs, Tp, gamma, direction, spreading, n, seed))


@functools.lru_cache(maxsize=1)
def _drift_coefficients() -> DriftCoefficients:
    return DriftCoefficients()


class SteadyWind:
    """The mean wind alone (``[wind] gusts = false``), with :class:`Wind`'s ``load``."""

    def __init__(self, U0: float, direction: float) -> None:
        self.U0, self.direction = U0, direction

    def load(self, t: float, psi: float, u: float, v: float) -> Vec3:
        return wind_load(*relative_wind(self.U0, self.direction, psi, u, v))


def wind_for(sc: Scenario) -> Wind | SteadyWind | None:
    """The scenario's wind, or None without (``speed_m_s`` 0)."""
    w = sc.wind
    if w.speed_m_s <= 0.0:
        return None
    if not w.gusts:
        return SteadyWind(w.speed_m_s, w.direction + math.pi)
    return _gusts(w.speed_m_s, w.direction + math.pi, w.gust_components, sea_seed(sc.seed, "wind"))


@functools.lru_cache(maxsize=4)
def _gusts(U0: float, direction: float, n: int, seed: int) -> Wind:
    """One gusting wind per process and set of parameters, shared by the plants (no per-ship state)."""
    return Wind(U0, direction, n=n, seed=seed)


def interaction_for(sc: Scenario) -> Interaction | None:
    i = sc.interaction
    if not i.enabled:
        return None
    depth = i.water_depth_m if i.water_depth_m > 0.0 else math.inf
    return Interaction(InteractionParams(depth=depth))


class Thrusters:
    """The supply ship's thrusters with the scenario's faults, applied from their times on."""

    def __init__(self, sc: Scenario) -> None:
        self.set = ThrusterSet(paper_thrusters())
        self.pending = list(sc.thrusters.faults)
        self.applied: list[str] = []
        self.seq = 0  # of the ThrusterStatus messages

    def faults_until(self, t: float) -> None:
        while self.pending and self.pending[0].at_s <= t + 1e-9:
            f = self.pending.pop(0)
            self.set.set_fault(f.thruster, Fault(f.kind, f.value))
            self.applied.append(f"{f.thruster} {f.kind} at {f.at_s:g} s")

    def deliver(self, tau: Vec3, h: float) -> Vec3:
        """Allocate τ, step the thrusters over h, and return the τ they deliver."""
        self.set.allocate(tau)
        return self.set.step(h)

    def status(self, stamp: float, source: str, ship: str) -> list[ThrusterStatus]:
        """Each thruster's demand (the allocation's command) and delivery, [F_x, F_y, angle], with its fault."""
        out = []
        for t in self.set.thrusters:
            self.seq += 1
            a, f = t.angle_cmd, t.f_cmd
            if t.spec.kind == "tunnel":
                demand = (0.0, f, a)
            elif t.spec.kind == "main":
                demand = (f, 0.0, a)
            else:
                demand = (f * math.cos(a), f * math.sin(a), a)
            fx, fy = t.force()
            fl = t.fault
            fault = "" if fl is None else fl.kind if fl.kind == "lost" else f"{fl.kind} {fl.value:g}"
            out.append(ThrusterStatus(stamp, source, self.seq, ship, t.spec.name, demand, (fx, fy, t.angle), fault))
        return out


def thrusters_for(sc: Scenario, ship: str) -> Thrusters | None:
    return Thrusters(sc) if sc.thrusters.enabled and ship == "supply" else None


_STATUS = {"healthy": int(RefStatusKind.HEALTHY), "suspect": int(RefStatusKind.SUSPECT),
           "isolated": int(RefStatusKind.ISOLATED)}


class References:
    """One ship's position references and their vote, at the sensor's rate (docs/SEA.md).

    Every reference measures the same point, the ship's true position plus the first-order wave motion; a
    range–bearing one measures the main ship's from the supply ship. The faults are the scenario's, from
    their times on; the random streams are per reference, seeded from (seed, ship, name)."""

    def __init__(self, sc: Scenario, ship: str, seed: int) -> None:
        cfg = sc.references
        self.ship = ship
        rho0 = math.hypot(sc.offset.x, sc.offset.y)
        self.refs: list[PositionReference] = []
        self.kinds: list[str] = []
        for r in cfg.of(ship):
            faults = tuple(_ref_fault(f) for f in cfg.faults if f.ship == ship and f.reference == r.name)
            rs = sea_seed(seed, f"reference/{ship}/{r.name}")
            if r.kind == "range-bearing":
                self.refs.append(RangeBearingReference(r.name, r.sigma_range_m, r.sigma_bearing, rho0, faults, rs))
            else:
                self.refs.append(PositionReference(r.name, r.sigma_m, r.bias or (0.0, 0.0), faults, rs))
            self.kinds.append(r.kind)
        self.relative = "range-bearing" in self.kinds
        self.voter = Voter([r.sigma for r in self.refs], window=cfg.window, k=cfg.k, bias_tol=cfg.bias_tol_m,
                           k_var=cfg.k_var, n_freeze=cfg.freeze_samples, confirm=cfg.confirm)
        self.seq = 0
        self.last: Vote | None = None
        self.fixes: list[tuple[float, float]] = []

    def vote(self, t: float, x: float, y: float, psi: float, main: tuple[float, float] | None) -> Vote:
        """Every reference's fix of the point (x, y) at t (``main``: the main ship's position, for a
        range–bearing reference; without it, that one repeats its last fix), then the vote."""
        fixes = []
        for ref, kind in zip(self.refs, self.kinds, strict=True):
            if kind == "range-bearing" and isinstance(ref, RangeBearingReference):
                # without the main ship's position (none received yet) the laser repeats its last fix (before
                # its first: the point itself, once, noise-free)
                fixes.append(ref.measure_relative(t, x, y, psi, *main) if main is not None else ref.last or (x, y))
            else:
                fixes.append(ref.measure(t, x, y))
        self.fixes = fixes
        self.last = v = self.voter.update(t, fixes)
        return v

    def status(self, stamp: float, source: str) -> list[RefStatus]:
        """The last vote, one message per reference."""
        v = self.last
        out: list[RefStatus] = []
        if v is None:
            return out
        p = v.position
        for i, (ref, kind, (st, why), fix) in enumerate(zip(self.refs, self.kinds, v.states, self.fixes,
                                                            strict=True)):
            self.seq += 1
            dev = math.hypot(fix[0] - p[0], fix[1] - p[1]) if p is not None else -1.0
            since = self.voter.states[i].since
            out.append(RefStatus(stamp, source, self.seq, self.ship, ref.name, kind, i, _STATUS[st], why,
                                 (fix[0], fix[1], 0.0), dev, -1.0 if since is None else since, v.active,
                                 v.disagreement))
        return out


def _ref_fault(f: ReferenceFaultConfig) -> RefFault:
    value = (f.factor, 0.0) if f.kind == "noise" else f.value or (0.0, 0.0)
    return RefFault(f.kind, f.at_s, value, f.duration_s if f.kind == "jump" and f.duration_s > 0.0 else math.inf)


def references_for(sc: Scenario, ship: str, seed: int) -> References | None:
    return References(sc, ship, seed) if sc.references.of(ship) else None
