"""Tick-stepped components: the same objects run inside ``shipsync sim`` and inside each service.

A node's ``step(k, inbox)`` reads the latest message per input key published at ticks < k and returns
the messages it publishes at tick k as ``(key suffix, message)`` pairs. Nodes never read the wall clock
for anything that feeds the dynamics (``origin_ns`` is a latency probe only), and every random stream is
seeded from the scenario seed and the service name, so a run is a pure function of (scenario, seed).

What each node reads and publishes is declared once, in :mod:`shipsync.nodes.graph`.
"""

from __future__ import annotations

import math
import time
import zlib
from collections import deque
from collections.abc import Mapping
from dataclasses import replace
from typing import Any

from shipsync.config.scenario import Scenario
from shipsync.nodes.graph import NODES
from shipsync.nodes.sea import interaction_for, references_for, thrusters_for, wave_loads, wind_for
from shipsync.ship.control import Gains, full_state_law, sync_law, tracking_law
from shipsync.ship.helm import Helm, Reference, plan_reference
from shipsync.ship.observer import ObserverState, OwnShipObserver, SyncObserver
from shipsync.ship.offset import Offset
from shipsync.ship.plant import GaussMarkovBias, Plant, saturate
from shipsync.ship.sensor import Sensor
from shipsync.ship.slope import SlidingSlope
from shipsync.ship.vessel import Vec3, Vessel, rot, vessel, wrap
from shipsync.wire.contract import (
    Command,
    Estimate,
    Measurement,
    Mode,
    ModeKind,
    PoseMsg,
    Safety,
    ShipState,
)

ZERO: Vec3 = (0.0, 0.0, 0.0)
# the modes the controller's step compares with every tick (an enum member lookup costs ~90 ns, a global ~7)
_DEGRADED, _BREAKAWAY = ModeKind.DEGRADED, ModeKind.BREAKAWAY

# the blind breakaway (ControllerNode): these fractions of the surge and sway thrust limits, ahead and away
BLIND_SURGE_FRACTION = 0.2
BLIND_SWAY_FRACTION = 0.2
MAX_TIME_TO_LIMIT_S = 1.0e6  # the monitor's time to the limit beyond this is reported as −1 (not closing)
BLIND_TURN = math.radians(15.0)  # … and the heading it holds: turned this far away from the main ship


def seed_for(seed: int, service: str) -> int:
    """Independent, stable stream per service (crc32 is stable across processes, unlike hash())."""
    return (int(seed) << 32) ^ zlib.crc32(service.encode())


def reference_for(sc: Scenario) -> Reference:
    m = sc.main
    u0 = math.hypot(m.nu0[0], m.nu0[1])
    return plan_reference(
        m.plan, m.eta0, sc.dt, sc.steps, T_U=m.speed_time_constant_s, a_max=m.max_accel,
        r_max=m.max_turn_rate, omega_t=m.turn_omega, U0=u0,
    )


def gains_for(sc: Scenario, v: Vessel) -> Gains:
    c = sc.controller
    return Gains.pole_placement(v, c.omega_c, c.omega_o)


class PlantNode:
    def __init__(self, sc: Scenario, ship: str, seed: int) -> None:
        t = sc.ship(ship)
        env = sc.environment
        beta = env.current_dir
        current = (env.current_speed * math.cos(beta), env.current_speed * math.sin(beta), 0.0)
        bias = GaussMarkovBias(env.bias_sigma, env.bias_time_constant_s)
        self.ship, self.dt = ship, sc.dt
        self.service = f"plant-{ship}"
        self.inputs, self.outputs = NODES[self.service].inputs, NODES[self.service].outputs
        self.thrusters = thrusters_for(sc, ship)
        self.plant = Plant(vessel(t.vessel), t.eta0, t.nu0, saturation=t.saturation,
                           current=current, bias=bias,
                           want_nu_dot=sc.controller.law == "full-state", thrusters=self.thrusters)
        # the sea's loads on this ship (None: off); the interaction reads the other ship's state (inputs[1])
        self.waves = wave_loads(sc) if sc.waves.drift else None
        self.wind = wind_for(sc)
        self.interaction = interaction_for(sc)
        self.current = current
        self.sea = self.waves is not None or self.wind is not None or self.interaction is not None
        self.plant.reset(seed_for(seed, self.service))
        self.seed = seed
        self.seq = 0
        self.publish_pose = True
        self.held: tuple[Vec3, float] | None = None  # resumed: (τ applied last, its stamp) until a command comes
        w = sc.watchdog
        self.hold_s, self.ramp_s = w.cmd_hold_s, w.cmd_ramp_s
        self.status = ""   # the alarm, while there is one (goes into the service's health)
        self.alarms = 0    # times the stale-command alarm was raised
        self._cmd: Any = None       # the command in hand, and when this plant first stepped on it
        self._cmd_since = 0.0

    def _stale_command(self, k: int, tau: Vec3, stamp: float) -> Vec3:
        """Watchdog: a command older than ``cmd_hold_s`` at the start of the step is ramped to zero over
        ``cmd_ramp_s`` (a thruster must not push on for ever on a lost link), with an alarm.

        Its age is the older of its stamp and this plant's own time of receipt: a stamp ahead of the
        plant's clock (a wrong or forged clock) cannot keep a stale command alive."""
        age = (k - 1) * self.dt - min(stamp, self._cmd_since)
        if age <= self.hold_s + 1e-9:
            if self.status:
                self.status = ""
            return tau
        f = max(0.0, 1.0 - (age - self.hold_s) / self.ramp_s)
        if not self.status:
            self.alarms += 1
        self.status = f"ALARM: command {age:.1f} s old, thrust ramped to {100.0 * f:.0f} %"
        return (f * tau[0], f * tau[1], f * tau[2])

    def resume(self, st: ShipState, k: int) -> None:
        """A restarted plant joining the run at tick ``k`` goes on from ``st``, the newest state of its ship
        the run saw (tick ``k − 1``'s, unless a fault kept it off the bus), never from the initial state.

        It takes η, ν, ν̇ and the applied τ from it, and holds that τ as a command stamped ``st.stamp`` until
        a command reaches it (the stale-command watchdog ramps it down should none come). The earth-fixed
        bias goes on from ``J(ψ) τ_env`` (τ_env was rotated with the heading a step earlier: off by one
        step's yaw, ~1e-3 rad), its random stream re-seeded from (seed, service, k), so a restart is
        reproducible and does not replay the stream of the start. The sequence numbers go on too."""
        p = self.plant
        p.eta, p.nu, p.nu_dot, p.t = st.eta, st.nu, st.nu_dot, st.stamp
        p.tau, p.tau_env = st.tau, st.tau_env
        if p.bias is not None:
            c, s = math.cos(st.eta[2]), math.sin(st.eta[2])
            p.bias.b = rot(c, s, st.tau_env)
            p.bias.reseed(seed_for(self.seed, f"{self.service}@{k}"))
        self.seq = st.seq
        self.held = (st.tau, st.stamp)
        self._cmd_since = st.stamp  # the held thrust is as old as the state it came with

    def _sea_load(self, k: int, inbox: Mapping[str, Any]) -> Vec3:
        """Wave drift, wind and the other ship's interaction on this one, body frame, at the start of the
        step (tick k − 1: this ship's state and the other's as put at k − 1), held over it."""
        p = self.plant
        t = (k - 1) * self.dt
        (x, y, psi), (u, v, _r) = p.eta, p.nu
        X = Y = N = 0.0
        if self.waves is not None:
            X, Y, N = self.waves.drift(t, x, y, psi)
        if self.wind is not None:
            w = self.wind.load(t, psi, u, v)
            X, Y, N = X + w[0], Y + w[1], N + w[2]
        if self.interaction is not None:
            other = inbox.get(self.inputs[1])
            if other is not None:
                vc = self.current  # speeds through the water
                own_u = u - (math.cos(psi) * vc[0] + math.sin(psi) * vc[1])
                op = other.eta[2]
                oth_u = other.nu[0] - (math.cos(op) * vc[0] + math.sin(op) * vc[1])
                f = self.interaction(p.eta, (own_u, v, p.nu[2]), other.eta, (oth_u, *other.nu[1:]))
                X, Y, N = X + f[0], Y + f[1], N + f[2]
        return (X, Y, N)

    def step(self, k: int, inbox: Mapping[str, Any]) -> list[tuple[str, Any]]:
        origin = 0
        p = self.plant
        if k > 0:
            cmd = inbox.get(self.inputs[0])
            if cmd is None:
                tau = ZERO
                if self.held is not None:  # a restarted plant's thrust from its last state, ageing
                    tau = self._stale_command(k, *self.held)
            else:
                self.held = None
                tau, origin = cmd.tau, cmd.origin_ns
                if cmd is not self._cmd:  # received since the last step (put at tick k-1 at the latest)
                    self._cmd, self._cmd_since = cmd, (k - 1) * self.dt
                # _stale_command returns a fresh command as it is (with no alarm to clear): skip the call then
                if (k - 1) * self.dt - min(cmd.stamp, self._cmd_since) > self.hold_s + 1e-9 or self.status:
                    tau = self._stale_command(k, tau, cmd.stamp)
            if self.thrusters is not None:
                self.thrusters.faults_until((k - 1) * self.dt)
            p.step(tau, self.dt, self._sea_load(k, inbox) if self.sea else None)
        self.seq += 1
        eta = p.eta
        st = ShipState(k * self.dt, self.service, self.seq, self.ship, eta, p.nu, p.tau, p.tau_env, origin, p.nu_dot)
        if self.thrusters is not None and self.publish_pose:  # each thruster's demand and delivery, for listeners
            return [(self.outputs[0], st), (self.outputs[1], PoseMsg(st.stamp, eta[0], eta[1], eta[2])),
                    *((self.outputs[2], m) for m in self.thrusters.status(st.stamp, self.service, self.ship))]
        if self.publish_pose:  # pose_msg(st), built in line
            return [(self.outputs[0], st), (self.outputs[1], PoseMsg(st.stamp, eta[0], eta[1], eta[2]))]
        return [(self.outputs[0], st)]


class SensorNode:
    def __init__(self, sc: Scenario, ship: str, seed: int) -> None:
        self.ship = ship
        self.service = f"sensor-{ship}"
        self.inputs, self.outputs = NODES[self.service].inputs, NODES[self.service].outputs
        self.every = sc.sensor_every
        self.sensor = Sensor(sc.sensors[ship])
        self.sensor.reset(seed_for(seed, self.service))
        self.waves = wave_loads(sc) if sc.waves.motion else None  # first-order wave motion, on top of η
        # redundant position references and their vote ([references]; None: the sensor's own position)
        self.refs = references_for(sc, ship, seed)
        if self.refs is not None and self.refs.relative:  # a range–bearing one needs the main ship's position
            self.inputs = (*self.inputs, "state/main")
        self.publish_status = True  # each reference's vote on refs/{ship}, for listeners
        self.seq = 0
        self.last_stamp = -math.inf

    def step(self, k: int, inbox: Mapping[str, Any]) -> list[tuple[str, Any]]:
        st = inbox.get(self.inputs[0])
        # one fix per epoch: a state seen again (late or lost on its way, in real time or under faults) is not
        # measured twice, as a receiver does not give two different fixes for one epoch (receivers flag that)
        if st is None or k % self.every or st.stamp <= self.last_stamp:
            return []
        self.last_stamp = st.stamp
        self.seq += 1
        eta = st.eta
        if self.waves is not None:
            wf = self.waves.eta_wf(st.stamp, eta[0], eta[1], eta[2])
            eta = (eta[0] + wf[0], eta[1] + wf[1], eta[2] + wf[2])
        y = self.sensor.measure(st.stamp, eta)
        if self.refs is not None:
            return self._voted(st.stamp, eta, y, inbox)
        return [(self.outputs[0], Measurement(st.stamp, self.service, self.seq, self.ship, y, time.time_ns()))]

    def _voted(self, stamp: float, eta: Vec3, y: Vec3, inbox: Mapping[str, Any]) -> list[tuple[str, Any]]:
        """Every reference measures the antenna's position (η + η_wf), the vote gives the fix; the heading is
        the sensor's (its gyro). With every reference isolated there is no fix: the observer predicts, the
        controller degrades and the watchdog breaks away as on any loss of measurements."""
        refs = self.refs
        assert refs is not None
        main = None
        if refs.relative:
            sm = inbox.get("state/main")
            main = None if sm is None else (sm.eta[0], sm.eta[1])
        v = refs.vote(stamp, eta[0], eta[1], eta[2], main)
        out: list[tuple[str, Any]] = []
        if v.position is None:
            self.seq -= 1  # nothing published: no gap in the sequence
        else:
            out.append((self.outputs[0], Measurement(stamp, self.service, self.seq, self.ship,
                                                     (v.position[0], v.position[1], y[2]), time.time_ns())))
        if self.publish_status:
            out.extend((self.outputs[1], m) for m in refs.status(stamp, self.service))
        return out


class ObserverNode:
    """(7)–(11) on the measured η_s and e = η_s − station(η_m)."""

    service = "observer"
    inputs = NODES[service].inputs
    outputs = NODES[service].outputs

    def __init__(self, sc: Scenario, seed: int) -> None:
        v = vessel(sc.supply.vessel)
        self.obs = SyncObserver(v, gains_for(sc, v))
        self.offset = sc.station_offset
        self.dt = sc.dt
        self.max_age = sc.controller.max_meas_age_s
        self.init_from_fix = sc.controller.observer_init == "first-fix"
        self.seq = 0
        self.init = sc.controller.observer_init
        self.fit_s = sc.watchdog.reacquire_s
        self._fixes: list[tuple[float, Vec3, Vec3]] = []
        self.first_k: int | None = None  # > 0: joined a run in progress (a restart)
        self.status = ""

    def _fit(self, ms: Measurement, e: Vec3) -> bool:
        """Collect fixes; once they span ``reacquire_s``, start the observer from a least-squares line
        through them: positions and velocities from measurements alone, no a priori knowledge."""
        fx = self._fixes
        if not fx or ms.stamp > fx[-1][0]:
            fx.append((ms.stamp, ms.eta, e))
        if len(fx) < 3 or fx[-1][0] - fx[0][0] < self.fit_s - 1e-9:
            self.status = f"re-acquiring: {len(fx)} fixes over {fx[-1][0] - fx[0][0]:.1f} s"
            return False
        ts = [f[0] for f in fx]
        tm = sum(ts) / len(ts)
        stt = sum((ti - tm) ** 2 for ti in ts)

        def line(pts: list[Vec3]) -> tuple[Vec3, Vec3]:
            pos, vel = [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
            for d in range(3):
                ys = [p[d] for p in pts]
                if d == 2:  # unwrap headings along the window
                    for i in range(1, len(ys)):
                        ys[i] = ys[i - 1] + wrap(ys[i] - ys[i - 1])
                ym = sum(ys) / len(ys)
                slope = sum((ti - tm) * (yi - ym) for ti, yi in zip(ts, ys, strict=True)) / stt
                pos[d], vel[d] = ym + slope * (ts[-1] - tm), slope
            return (pos[0], pos[1], pos[2]), (vel[0], vel[1], vel[2])

        (ps, vs), (pe, ve) = line([f[1] for f in fx]), line([f[2] for f in fx])
        self.obs.x = ObserverState(e_hat=pe, e_dot_hat=ve, eta_s_hat=ps, eta_s_dot_hat=vs)
        fx.clear()
        return True

    def step(self, k: int, inbox: Mapping[str, Any]) -> list[tuple[str, Any]]:
        if self.first_k is None:
            self.first_k = k
        mm, ms = inbox.get("meas/main"), inbox.get("meas/supply")
        if mm is None or ms is None:
            return []
        t = k * self.dt
        age = t - min(mm.stamp, ms.stamp)
        correct = age <= self.max_age
        # without fresh measurements: predict, do not correct, and say so (Estimate.corrected)
        self.status = "" if correct else f"predicting: newest measurements {age:.1f} s old"
        e = self.offset.error(mm.stamp, ms.eta, mm.eta)
        ob = self.obs
        if self.seq == 0:
            # A restarted observer knows nothing of the run so far. Starting it from zero far from the origin
            # would make a velocity transient of ω_o·|η| (hundreds of m/s), and from the first fix with zero
            # velocities a surge of the full speed: it fits its first fixes instead.
            init = "fit" if self.first_k > 0 else self.init
            if init == "fit" and not (correct and self._fit(ms, e)):
                return []
            if init == "first-fix":
                ob.initialize(ms.eta, e)
        x = ob.update(ms.eta, e, self.dt, correct)
        self.seq += 1
        eh, edh, ph, pdh = x.e_hat, x.e_dot_hat, x.eta_s_hat, x.eta_s_dot_hat
        return [("est", Estimate(
            t, self.service, self.seq, e, ms.eta, eh, edh, ph, pdh,
            (ph[0] - eh[0], ph[1] - eh[1], ph[2] - eh[2]),  # ob.eta_m_hat and ob.eta_m_dot_hat (11), in line
            (pdh[0] - edh[0], pdh[1] - edh[1], pdh[2] - edh[2]),
            ob.eta_m_ddot_hat, correct, age, max(mm.origin_ns, ms.origin_ns),
        ))]


class MonitorNode:
    """The independent safety monitor, beside the control path: raw measurements in, a verdict out.

    From the newest fixes of both ships (``meas/main``, ``meas/supply``; never the estimates) it computes
    the separation, centre to centre, and the closing speed, the slope of a least-squares line through the
    separations of the last ``[safety] closing_window_s`` (noise and waves average out over it). It orders
    BREAKAWAY (``safety`` verdict, latched) when

    - the separation falls below ``breakaway_separation_m`` (default: a third of the way from the safety
      limit ``min_separation_m`` back to the station), or
    - the time to reach the limit at the current closing speed falls below ``time_to_limit_s``, or
    - no pair of fixes that could correct an estimate (both at most ``controller.max_meas_age_s`` old, the
      observer's own test) has arrived for ``watchdog.breakaway_after_s``: whatever the controller steers
      by is a prediction by then.

    It also judges whether the station is kept, from the same raw fixes (:meth:`_station_sample`,
    :meth:`_station_verdict`): the raw station error ``|station(η_m) − η_s|`` of every new fix pair, over
    the last ``station_window_s``. The station is *lost* while more than half of those errors exceed
    ``station_error_m`` (their median does: a lone forged or noisy fix cannot decide it either way), judged
    once the window spans half its length; it is *acquired* at the first window that is not lost (an
    approach is not judged before). While it is lost the verdict is DEGRADED, which the controller takes
    as its mode: a SYNCHRONIZED claim is backed by raw measurements, not by the estimate the controller
    steers by (a command link that drops every command, or fixes that bias the observer, leave the
    estimate on station and the ship off it). Lost for ``station_breakaway_s`` on end: BREAKAWAY.

    It publishes every tick (``Safety``), so that the controller obeys it within a tick. ``[safety]
    monitor = false`` keeps it watching and publishing, without ever ordering anything."""

    service = "monitor"
    inputs = NODES[service].inputs
    outputs = NODES[service].outputs

    def __init__(self, sc: Scenario, seed: int) -> None:
        s = sc.safety
        self.enabled = s.monitor
        self.limit, self.brk_sep = s.min_separation_m, s.breakaway_separation_m
        self.horizon, self.window = s.time_to_limit_s, s.closing_window_s
        self.max_age = sc.controller.max_meas_age_s
        self.breakaway_after = sc.watchdog.breakaway_after_s
        self.dt = sc.dt
        self.seq = 0
        self.first_k: int | None = None
        self.last_fresh: float | None = None       # when the last fix pair that could correct arrived
        self._seen: tuple[float, float] = (-math.inf, -math.inf)  # stamps of the newest fixes used
        self._samples = SlidingSlope()                            # (t, separation) within the window
        self.separation = -1.0
        self.closing = 0.0
        self.ordered_at = -1.0
        self.verdict = ModeKind.SYNCHRONIZED
        self.reason = ""
        self.status = ""
        # station keeping on the raw fixes (_station_sample, _station_verdict)
        self.offset = sc.station_offset
        self.station_bound, self.station_window = s.station_error_m, s.station_window_s
        self.station_breakaway = s.station_breakaway_s
        self.watch_station = True  # False: not judged here (the batch engine judges it per run)
        self._station: deque[tuple[float, bool]] = deque()  # (fix time, error beyond the bound) in the window
        self._beyond = 0          # how many of them are beyond
        self.station_error = -1.0  # of the newest fix pair (−1: none yet)
        self.acquired = False
        self.lost_since: float | None = None  # fix time the station was found lost at (None: kept)

    def _closing_speed(self) -> float:
        """−d(separation)/dt over the window; 0 until it spans half the window. The slope is kept up to date
        as fixes come and go (:class:`SlidingSlope`; :func:`window_slope` is its two-pass reference)."""
        xs = self._samples
        if len(xs) < 3 or xs.span() < 0.5 * self.window - 1e-9:
            return 0.0
        return -xs.slope()

    def step(self, k: int, inbox: Mapping[str, Any]) -> list[tuple[str, Any]]:
        t = k * self.dt
        if self.first_k is None:
            self.first_k = k
        mm, ms = inbox.get("meas/main"), inbox.get("meas/supply")
        danger = False
        if mm is not None and ms is not None:
            if t - min(mm.stamp, ms.stamp) <= self.max_age:
                self.last_fresh = t
            stamps = (mm.stamp, ms.stamp)
            if stamps != self._seen:  # a new fix: a new separation sample, at the newer fix's time
                self._seen = stamps
                ts = max(stamps)
                self.separation = math.hypot(ms.eta[0] - mm.eta[0], ms.eta[1] - mm.eta[1])
                xs = self._samples
                if not xs or ts > xs.samples[-1][0]:
                    xs.append(ts, self.separation)
                    xs.drop_before(ts - self.window - 1e-9)
                    self.closing = self._closing_speed()
                    self._station_sample(ts, mm, ms, t)
        ttl = -1.0
        if self.separation >= 0.0:
            gap = self.separation - self.limit
            ttl = 0.0 if gap <= 0.0 else (gap / self.closing if self.closing > 0.0 else -1.0)
            if ttl > MAX_TIME_TO_LIMIT_S:  # closing by micrometres a second: not closing, for any run
                ttl = -1.0
            danger = self.separation < self.brk_sep or 0.0 <= ttl < self.horizon
        since = self.last_fresh if self.last_fresh is not None else self.first_k * self.dt
        fix_age = t - since
        if self.enabled and self.verdict != ModeKind.BREAKAWAY:
            why = ""
            if self.separation >= 0.0 and self.separation < self.brk_sep:
                why = f"separation {self.separation:.1f} m < {self.brk_sep:g} m"
            elif danger:
                why = (f"closing at {self.closing:.2f} m/s: {ttl:.1f} s to the {self.limit:g} m limit "
                       f"(< {self.horizon:g} s)")
            elif fix_age > self.breakaway_after:
                why = f"no correcting fix for {fix_age:.1f} s (> {self.breakaway_after:g} s)"
            if why:
                self.verdict, self.reason, self.ordered_at = ModeKind.BREAKAWAY, why, t
                self.status = f"BREAKAWAY ordered at {t:.1f} s: {why}"
        if self.enabled and self.watch_station and self.verdict != ModeKind.BREAKAWAY:
            self._station_verdict(t)
        self.seq += 1
        return [("safety", Safety(
            t, self.service, self.seq, self.separation, self.closing, ttl, int(self.verdict), danger,
            self.reason, mm.eta if mm is not None else ZERO, ms.eta if ms is not None else ZERO, fix_age,
            min(mm.stamp, ms.stamp) if mm is not None and ms is not None else -1.0,
            self.station_error, self.station_lost_s(t),
        ))]

    def _station_sample(self, ts: float, mm: Measurement, ms: Measurement, t: float) -> None:
        """A new fix pair's raw station error into the window, and the station's state: lost while more
        than half of the window's errors are beyond the bound, judged once it spans half the window. A pair
        with a fix too old to correct an estimate (``max_meas_age_s``: one ship's fixes stopped, or are
        refused) backs nothing: it counts as beyond."""
        e = self.offset.error(mm.stamp, ms.eta, mm.eta)
        self.station_error = err = math.hypot(e[0], e[1])
        q, beyond = self._station, err > self.station_bound or t - min(mm.stamp, ms.stamp) > self.max_age
        q.append((ts, beyond))
        self._beyond += beyond
        while q[0][0] < ts - self.station_window - 1e-9:
            self._beyond -= q.popleft()[1]
        if len(q) < 3 or ts - q[0][0] < 0.5 * self.station_window - 1e-9:
            return  # too little to judge: the state stands
        lost = 2 * self._beyond > len(q)
        if not self.acquired:
            self.acquired = not lost
        elif lost and self.lost_since is None:
            self.lost_since = ts
        elif not lost:
            self.lost_since = None

    def station_lost_s(self, t: float) -> float:
        """How long the station has been lost at ``t`` (0: kept; −1: not acquired yet)."""
        if not self.acquired:
            return -1.0
        return 0.0 if self.lost_since is None else max(0.0, t - self.lost_since)

    def _station_verdict(self, t: float) -> None:
        """DEGRADED while the station is lost, SYNCHRONIZED again once it is kept; BREAKAWAY (latched) when
        it has been lost for ``station_breakaway_s``."""
        lost_s = self.station_lost_s(t)
        if lost_s <= 0.0 and self.lost_since is None:
            if self.verdict == ModeKind.DEGRADED:
                self.verdict, self.reason, self.status = ModeKind.SYNCHRONIZED, "", ""
            return
        why = (f"station lost: raw station error beyond {self.station_bound:g} m over most of "
               f"{self.station_window:g} s for {lost_s:.1f} s (newest {self.station_error:.1f} m)")
        if lost_s >= self.station_breakaway - 1e-9:
            self.verdict, self.reason, self.ordered_at = ModeKind.BREAKAWAY, why, t
            self.status = f"BREAKAWAY ordered at {t:.1f} s: {why}"
        else:
            self.verdict, self.reason, self.status = ModeKind.DEGRADED, why, f"DEGRADED: {why}"


class ControllerNode:
    """Law (6) by default; (2) with everything measured; or the tracking baseline.

    Watchdog and breakaway (:meth:`_watch`): the information age is the time since the measurement behind
    the last estimate that the observer *corrected* with it (an estimate predicted open loop does not make
    it younger), and the safety monitor's BREAKAWAY (``safety``) is obeyed at once, latched.

    Blind breakaway: in BREAKAWAY, while there is no estimate, or the information is older than
    ``degraded_after_s`` (the estimates are predictions), or the monitor reports danger now (separation or
    time to the limit), the estimates are not trusted. The controller then commands a fixed open-loop
    thrust in the supply ship's body frame: ``BLIND_SURGE_FRACTION`` (0.2) of the surge limit ahead and
    ``BLIND_SWAY_FRACTION`` (0.2) of the sway limit away from the main ship, the side taken from the
    newest raw fixes the monitor reported (the main ship's position in the supply ship's frame), or, with
    none, from the station's side (``[offset] y``), and a yaw moment that holds the main ship's measured
    heading turned ``BLIND_TURN`` (15°) away from it (it opens out and follows the main ship's turns; the
    law's yaw gains on the raw heading and its rate over ≥ 1 s; no moment unless the monitor's fixes are
    recent: no older than ``reject_older_than_s``). Larger fractions were tried: with more sway thrust or
    more speed the yaw hold loses the ship, which turns circles back towards the main ship. Otherwise a
    breakaway steers for the breakaway offset with the law, as a scheduled one does.
    """

    service = "controller"
    outputs = NODES[service].outputs

    def __init__(self, sc: Scenario, seed: int) -> None:
        t = sc.supply
        self.v = vessel(t.vessel)
        self.g = gains_for(sc, self.v)
        self.sat: Vec3 = t.saturation
        self.law = sc.controller.law
        self.offset: Offset = sc.station_offset
        self.dt = sc.dt
        self.breakaway_at = sc.breakaway.at_s
        self.mode_every = max(1, round(sc.tick_hz / sc.health_hz))
        self.mode = ModeKind.SYNCHRONIZED
        self.inputs = {  # the graph's (est, safety) for law (6); what the other laws need instead
            "sync": NODES[self.service].inputs, "full-state": ("state/main", "state/supply", "safety"),
            "tracking": ("meas/supply", "safety"),
        }[self.law]
        if self.law == "tracking":
            self.ref = reference_for(sc)
            self.own = OwnShipObserver(self.v, self.g)
        self.last_tau: Vec3 = ZERO
        self.seq = 0
        self.mode_seq = 0
        # watchdog (see _watch): never less than a sensor period plus the three-tick pipeline
        w = sc.watchdog
        self.degraded_after = max(w.degraded_after_s, 1.0 / sc.sensor_hz + 3.0 * sc.dt + 1e-9)
        self.recover_after = w.recover_after_s
        self.reacquire_s = w.reacquire_s
        self.breakaway_after = w.breakaway_after_s if w.breakaway else math.inf
        self.nominal: Offset = self.offset  # what the observer's estimates are relative to
        self.reason = ""
        self.status = ""
        self.first_k: int | None = None
        self.fresh_since: float | None = None
        self.last_est: tuple[float, int] = (-math.inf, 0)  # (stamp, seq) of the newest estimate
        self.corrected_at: float | None = None  # stamp of the measurement behind the last corrected estimate
        self.age = 0.0
        self.mode_changes = 0
        self.blind = False  # breaking away open loop this tick (see the class docstring)
        self._psi: tuple[float, float] | None = None  # (stamp, heading) of the fix behind the rate estimate
        self._rate = 0.0
        self.steer_age = w.reject_older_than_s  # the blind breakaway steers by fixes no older than this
        self.side = 1.0 if self.offset.r[1] >= 0.0 else -1.0  # the station's side, until a fix says better
        self.safety_at: float | None = None  # stamp of the newest safety verdict (None: none yet)
        self.heed_monitor = sc.safety.monitor

    def _info_age(self, t: float, inbox: Mapping[str, Any]) -> float | None:
        """Age of the newest measurement behind what the law would use now (None: nothing yet). For law (6),
        of the newest one that corrected an estimate: predicting open loop on late fixes is no fresher
        than predicting on none."""
        if self.law == "sync":
            est = inbox.get("est")
            if est is not None and est.corrected:
                at = est.stamp - max(est.meas_age_s, 0.0)
                if self.corrected_at is None or at > self.corrected_at:
                    self.corrected_at = at
            return None if self.corrected_at is None else t - self.corrected_at
        if self.law == "full-state":
            sm, ss = inbox.get("state/main"), inbox.get("state/supply")
            return None if sm is None or ss is None else t - min(sm.stamp, ss.stamp)
        meas = inbox.get("meas/supply")
        return None if meas is None else t - meas.stamp

    def _watch(self, t: float, inbox: Mapping[str, Any]) -> None:
        """SYNCHRONIZED → DEGRADED when the newest measurement behind the estimate is older than
        ``degraded_after_s`` (the observer is predicting, or the estimates stopped coming), back after
        ``recover_after_s`` of fresh ones; → BREAKAWAY (latched) past ``breakaway_after_s``: open the
        separation and clear ahead, as the replenishment manuals prescribe when station cannot be kept."""
        age = self._info_age(t, inbox)
        if age is None:  # nothing received yet: the silence counts from this controller's start, less the
            # time an observer takes to fit its first fixes
            age = max(0.0, t - (self.first_k or 0) * self.dt - self.reacquire_s)
        est = inbox.get("est") if self.law == "sync" else None
        restarted = False
        if est is not None and est.stamp > self.last_est[0]:
            restarted = est.seq < self.last_est[1]  # a newer estimate with a lower seq: a new observer
            self.last_est = (est.stamp, est.seq)
        self.age = age
        if self.mode == _BREAKAWAY:
            return
        safety = inbox.get("safety")
        if safety is not None and safety.verdict == ModeKind.BREAKAWAY:
            self._breakaway(t, f"safety monitor: {safety.reason}")
        elif age > self.breakaway_after:
            self._breakaway(t, f"watchdog: newest correcting measurement {age:.1f} s old "
                               f"(> {self.breakaway_after:g} s), breakaway")
        elif age > self.degraded_after or restarted:
            why = ("observer restarted, re-acquiring" if restarted else
                   f"newest measurement {age:.1f} s old (> {self.degraded_after:g} s)")
            self.fresh_since = t if restarted else None
            self._set(ModeKind.DEGRADED, why)
        elif (why := self._monitor_doubts(t, safety)):
            self.fresh_since = None
            self._set(ModeKind.DEGRADED, why)
        elif self.mode == _DEGRADED:
            if self.fresh_since is None:
                self.fresh_since = t
            if t - self.fresh_since >= self.recover_after - 1e-9:
                self._set(ModeKind.SYNCHRONIZED, "inputs fresh again")

    def _monitor_doubts(self, t: float, safety: Safety | None) -> str:
        """Why SYNCHRONIZED cannot be claimed on the safety monitor's word ("" when it can): it finds the
        station lost (its raw station error), or, having spoken, it has been silent for ``degraded_after_s``
        (a claim it cannot back)."""
        if safety is not None and (self.safety_at is None or safety.stamp > self.safety_at):
            self.safety_at = safety.stamp
        if self.safety_at is not None and t - self.safety_at > self.degraded_after:
            return f"no word from the safety monitor for {t - self.safety_at:.1f} s"
        if self.safety_at is None and self.first_k and self.heed_monitor:
            # a controller (re)started mid-run: nothing backs a claim until the monitor's first verdict
            return "restarted: no word from the safety monitor yet"
        if safety is not None and safety.verdict == _DEGRADED:
            return f"safety monitor: {safety.reason}"
        return ""

    def _set(self, mode: ModeKind, reason: str) -> None:
        if mode != self.mode:
            self.mode_changes += 1
        self.mode, self.reason = mode, reason
        self.status = "" if mode == ModeKind.SYNCHRONIZED else f"{mode.name}: {reason}"

    def _breakaway(self, t: float, reason: str) -> None:
        """From now on steer for the breakaway offset (the scheduled one starts here instead), blind while
        there is nothing fresh to steer by (see the class docstring)."""
        at = self.nominal.breakaway_at
        self.offset = replace(self.nominal, breakaway_at=t if at < 0.0 or at > t else at)
        self._set(ModeKind.BREAKAWAY, reason)

    def _blind_tau(self, t: float, inbox: Mapping[str, Any]) -> Vec3:
        """The blind breakaway's thrust: ahead, and away from the main ship as the newest raw fixes place it,
        holding the supply ship's heading of the moment (a sway thrust alone would turn it in circles)."""
        safety = inbox.get("safety")
        n = 0.0
        if safety is not None and safety.separation_m > 0.0:
            (xm, ym, psi_m), (xs, ys, psi) = safety.eta_main, safety.eta_supply
            # the main ship's side in the supply ship's body frame: away is the other one
            lateral = -math.sin(psi) * (xm - xs) + math.cos(psi) * (ym - ys)
            if lateral != 0.0:
                self.side = -1.0 if lateral > 0.0 else 1.0
            if t - safety.fixes_at_s <= self.steer_age:  # a heading hold on recent fixes only
                # the main ship's heading turned away: it opens out, and follows the main ship's turns
                hold = psi_m + self.side * BLIND_TURN
                # the yaw rate from measured headings at least a second apart (their noise averages out)
                if self._psi is None:
                    self._psi = (t, psi)
                elif t - self._psi[0] >= 1.0 - 1e-9:
                    self._rate = wrap(psi - self._psi[1]) / (t - self._psi[0])
                    self._psi = (t, psi)
                n = -self.g.Kp[2] * wrap(psi - hold) - self.g.Kd[2] * self._rate
        return (BLIND_SURGE_FRACTION * self.sat[0], self.side * BLIND_SWAY_FRACTION * self.sat[1], n)

    def _shift(self, t: float, est: Estimate) -> tuple[Vec3, Vec3, Vec3]:
        """Δ = station(breakaway offset) − station(the observer's offset), with its first two time
        derivatives (central differences, the main ship's heading extrapolated with its estimated rate)."""
        op = self.nominal.r[2]
        psi, r, dr = est.eta_m_hat[2] - op, est.eta_m_dot_hat[2], est.eta_m_ddot_hat[2]
        h = 0.05

        def delta(tau: float) -> tuple[float, float]:
            pose = (0.0, 0.0, psi + r * tau + 0.5 * dr * tau * tau)
            a, b = self.offset.station(t + tau, pose), self.nominal.station(t + tau, pose)
            return a[0] - b[0], a[1] - b[1]

        d0, dp, dm = delta(0.0), delta(h), delta(-h)
        return ((d0[0], d0[1], 0.0), ((dp[0] - dm[0]) / (2 * h), (dp[1] - dm[1]) / (2 * h), 0.0),
                ((dp[0] - 2 * d0[0] + dm[0]) / (h * h), (dp[1] - 2 * d0[1] + dm[1]) / (h * h), 0.0))

    def _law(self, k: int, inbox: Mapping[str, Any]) -> tuple[Vec3, int] | None:
        if self.law == "sync":
            est = inbox.get("est")
            if est is None:
                return None
            e, edh, emd, emdd = est.e, est.e_dot_hat, est.eta_m_dot_hat, est.eta_m_ddot_hat
            if self.offset is not self.nominal:  # watchdog breakaway: the estimates are on the old station
                d, dd, ddd = self._shift(k * self.dt, est)
                e = (e[0] - d[0], e[1] - d[1], e[2])
                edh = (edh[0] - dd[0], edh[1] - dd[1], edh[2])
                emd = (emd[0] + dd[0], emd[1] + dd[1], emd[2])
                emdd = (emdd[0] + ddd[0], emdd[1] + ddd[1], emdd[2])
            return sync_law(self.v, est.eta_s, e, edh, est.eta_s_dot_hat, emd, emdd, self.g), est.origin_ns
        if self.law == "full-state":
            sm, ss = inbox.get("state/main"), inbox.get("state/supply")
            if sm is None or ss is None:
                return None
            c, s = math.cos(sm.eta[2]), math.sin(sm.eta[2])
            # station motion from the main ship's measured motion (η̈ = J(ν̇ + S(r)ν))
            st_dot, st_ddot = self._station_rates(sm, c, s)
            e = self.offset.error(sm.stamp, ss.eta, sm.eta)
            cs, sn = math.cos(ss.eta[2]), math.sin(ss.eta[2])
            return full_state_law(self.v, ss.eta, rot(cs, sn, ss.nu), st_dot, st_ddot, e, self.g), 0
        meas = inbox.get("meas/supply")
        if meas is None:
            return None
        x = self.own.update(meas.eta, self.last_tau, self.dt)
        eta_d, eta_d_dot, eta_d_ddot = self._planned_station(meas.stamp)
        return tracking_law(self.v, meas.eta, x[1], eta_d, eta_d_dot, eta_d_ddot, self.g), meas.origin_ns

    def _station_rates(self, sm: ShipState, c: float, s: float) -> tuple[Vec3, Vec3]:
        u, v, r = sm.nu
        du, dv, dr = sm.nu_dot
        vel = rot(c, s, sm.nu)
        acc = rot(c, s, (du - r * v, dv + r * u, dr))
        if self.offset.frame == "body":
            ox, oy, _ = self.offset.offset_at(sm.stamp)
            # d/dt J r = r J S o ;  d²/dt² = ṙ J S o − r² J o
            jo = rot(c, s, (ox, oy, 0.0))
            jso = (-jo[1], jo[0], 0.0)
            vel = (vel[0] + r * jso[0], vel[1] + r * jso[1], vel[2])
            acc = (acc[0] + dr * jso[0] - r * r * jo[0], acc[1] + dr * jso[1] - r * r * jo[1], acc[2])
        return vel, acc

    def _planned_station(self, t: float) -> tuple[Vec3, Vec3, Vec3]:
        eta, vel, acc = self.ref.at(t)
        st = self.offset.station(t, eta)
        if self.offset.frame != "body":
            return st, vel, acc
        c, s = math.cos(eta[2]), math.sin(eta[2])
        ox, oy, _ = self.offset.offset_at(t)
        r, dr = vel[2], acc[2]
        jo = rot(c, s, (ox, oy, 0.0))
        jso = (-jo[1], jo[0], 0.0)
        return (st, (vel[0] + r * jso[0], vel[1] + r * jso[1], vel[2]),
                (acc[0] + dr * jso[0] - r * r * jo[0], acc[1] + dr * jso[1] - r * r * jo[1], acc[2]))

    def step(self, k: int, inbox: Mapping[str, Any]) -> list[tuple[str, Any]]:
        t = k * self.dt
        if self.first_k is None:
            self.first_k = k
        before = self.mode
        self._watch(t, inbox)
        if self.mode != _BREAKAWAY and 0.0 <= self.breakaway_at <= t:
            self._set(ModeKind.BREAKAWAY, "scheduled breakaway")
        res = self._law(k, inbox)
        if self.mode == ModeKind.BREAKAWAY:
            safety = inbox.get("safety")
            self.blind = (res is None or (self.law == "sync" and self.age > self.degraded_after)
                          or (safety is not None and safety.danger))
            if self.blind:
                res = (self._blind_tau(t, inbox), res[1] if res is not None else 0)
            else:
                self._psi = None  # a later blind spell measures its yaw rate afresh
        if res is None and self.first_k > 0:
            # a restarted controller with nothing to go on stays silent: the plant holds the last command
            # (and ramps it down if this lasts), which beats a zero command from nowhere
            return []
        tau_cmd, origin = res if res is not None else (ZERO, 0)
        tau = saturate(tau_cmd, self.sat)
        self.last_tau = tau
        self.seq += 1
        out: list[tuple[str, Any]] = [
            ("cmd/supply", Command(t, self.service, self.seq, "supply", tau_cmd, tau, origin)),
        ]
        if self.mode != before or k % self.mode_every == 0:
            self.mode_seq += 1
            out.append(("mode", Mode(t, self.service, self.mode_seq, int(self.mode), self.reason)))
        return out


class HelmNode:
    service = "helm"
    inputs = NODES[service].inputs
    outputs = NODES[service].outputs

    def __init__(self, sc: Scenario, seed: int) -> None:
        m = sc.main
        self.helm = Helm(vessel(m.vessel), reference_for(sc), m.helm_omega, m.helm_integral, m.saturation)
        self.dt = sc.dt
        self.seq = 0

    def step(self, k: int, inbox: Mapping[str, Any]) -> list[tuple[str, Any]]:
        st = inbox.get("state/main")
        if st is None:
            tau_cmd = tau = ZERO
        else:
            tau_cmd, tau = self.helm.step(st.stamp, st.eta, st.nu, self.dt)
        self.seq += 1
        return [("cmd/main", Command(k * self.dt, self.service, self.seq, "main", tau_cmd, tau))]

