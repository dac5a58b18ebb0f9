"""Validation of incoming messages: what a service refuses to step on, and why (all of it counted).

:class:`InputValidator` is the ``validator`` of a :class:`shipsync.runtime.bus.Reader`: called with every decoded,
finite message, its key suffix, the tick of its put (from the bus header; ``-1`` when unknown) and the
**receiver's own clock** ``now_s`` (sim time), it returns ``None`` to accept or a one-line reason to
reject. The sender's clock is never trusted: a stamp is judged against ``now_s``. It checks, in order:

* **source** — the message comes from the one service that publishes its key (``meas/main`` from
  ``sensor-main``, ``cmd/supply`` from ``controller``, …) and names the right ship: this is what catches
  a payload of another schema, or an empty one, that protobuf decodes into defaults;
* **range** — stamps ≥ 0 on the tick grid; positions, angles, speeds, forces within physical bounds far
  beyond any ship (:class:`Limits`), measured headings wrapped, modes known;
* **time**, by the receiver's clock — a stamp more than one period plus ``clock_tolerance_s`` beyond
  ``now_s`` is from the future (a wrong clock or a forged stamp) and changes no state; one older than
  ``stale_s`` is stale. While a key is distrusted (after a conflict, below) the period's allowance is
  withdrawn: a message must be at least as old by the receiver's clock (less the tolerance) as the last
  ones accepted before the conflict were (median; its publisher's usual lag: a sensor's fix is a tick
  old), so the copies a forger stamps ahead to pre-empt the genuine ones are refused. Only another
  conflict extends the distrust (a refusal does not: a misjudged lag must not lock the genuine stream out
  for good), so a persistent forger gets one message in per ``reanchor_s``, caught a tick later;
* **order**, per key and source — the same (stamp, seq) with the same content again is a duplicate; a
  *different* message with a stamp already accepted from that publisher is a **conflict** (one message per
  publisher per tick): both are flagged, the one accepted is withdrawn with whatever was accepted after
  it (:meth:`take_withdrawn`; the receiver drops what it has not stepped on, else goes back to the
  message before them: it keeps predicting) and the key is distrusted for ``reanchor_s``. The last
  :data:`RECENT` accepted stamps are remembered, so a forged copy accepted a tick before the genuine
  one is caught when that arrives. An older stamp than the last accepted is out
  of order (it would move the node's input back in time) — unless the publisher's clock jumped back (a
  restart with a wrong clock): at least :data:`REANCHOR_MIN` consecutive such messages over at least
  ``reanchor_s`` of receiver time, with stamps advancing as the receiver's clock does (within one period
  plus the tolerance), re-anchor the publisher's timeline. A clock ahead of the receiver's is never
  re-anchored (it would make stale data look fresh). A newer stamp with a lower seq is a publisher
  restart and is accepted;
* **jump**, per key and source, on measured positions and headings only (``meas/*``, ``state/*`` and the
  measured ``e``/``eta_s`` of ``est``; never on estimates, whose transients are legitimate): a position
  that moved more than ``gate_m`` plus :data:`MAX_SPEED` × the time since the last accepted one, or a
  heading more than 0.5 rad plus :data:`MAX_YAW_RATE` × that time, is a corrupted value. The reference
  moves to the new position only on evidence over time, not a count of messages: rejected fixes that
  agree among themselves (each within the gate of the one before at plausible speed, and the last of the
  first) for at least ``reanchor_s`` of receiver time *and* of stamps, at least :data:`REANCHOR_MIN` of
  them, with no fix accepted in between. A burst of forged fixes within one period spans no receiver
  time: it is never evidence. Each re-anchoring (position or clock) is an event (:attr:`events`, counted
  in :attr:`reanchored`, in :meth:`summary`).
  Commands are checked against the receiving ship's own thrust limits.

Without ``now_s`` (a receiver with no clock of its own: the lockstep tick itself) a stamp is judged
against the put tick of the header, with no period's allowance. The launcher's reader, which steps no
ticks, has a clock of its own (:class:`shipsync.runtime.bus.BystanderClock`).
In lockstep a service validates a message when it steps on it, with ``now_s`` the tick before that step
(the tick it was put at), exactly as :func:`shipsync.engine.faults.run_faulted` does, so a lockstep run
rejects exactly the same messages every time. :meth:`InputValidator.check_payload` runs the whole receive
path (size, decode, finite, the checks above) on raw bytes.

Comparing a message with the last accepted one (for duplicate/conflict) uses the decoded dataclasses'
equality, not a checksum: it only happens on a repeated stamp, and costs about a microsecond then
(benchmarks: ``tests/test_validate.py::test_conflict_check_costs_little``); the hot path pays nothing.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

from shipsync.nodes.graph import producer_of
from shipsync.wire.contract import POSE_KIND, ContractError, ModeKind, RefStatusKind, decode, finite, kind_for_suffix

REASONS: tuple[str, ...] = (
    "oversize", "undecodable", "non-finite", "source", "range", "future", "stale", "duplicate", "conflict",
    "out-of-order", "jump",
)
# one message per publisher per tick (a conflict otherwise)
DATA_KINDS = frozenset({"ShipState", "Measurement", "Estimate", "Command", "Safety"})
REANCHOR_MIN = 3         # messages: the least evidence for a new reference, besides its span of time
MAX_EVENTS = 32          # re-anchoring events kept (the count is exact)
RECENT = 8               # accepted messages remembered per (key, publisher): a forger's reach is a period or two
MAX_PAYLOAD = 64 * 1024  # the largest legitimate message (a Tick's expect list) is a few kB
MAX_SPEED = 25.0         # m/s (50 knots): no ship moves faster between two fixes
MAX_YAW_RATE = 0.5       # rad/s
HEADING_GATE = 0.5       # rad


@dataclass(frozen=True, slots=True)
class Limits:
    """Plausibility bounds, deliberately loose: they stop garbage, never a real ship."""

    position_m: float = 1.0e7      # |x|, |y| (the Earth's size)
    angle_rad: float = 1.0e6       # unwrapped headings and estimates
    speed_m_s: float = 1.0e4       # velocities and estimated velocities
    yaw_rate: float = 1.0e2        # rad/s
    accel: float = 1.0e5           # m/s², rad/s²
    force: float = 1.0e12          # N, N·m
    age_s: float = 1.0e7           # Estimate.meas_age_s
    stamp_s: float = 1.0e9         # sim time (30 years)


class _Key:
    """What a validator remembers of one (key, publisher): the newest accepted stamp and seq, and the last
    :data:`RECENT` accepted messages by stamp (for duplicates, conflicts and withdrawals), each with the jump
    gate's reference it set (measured kinds), so a withdrawal can put the reference back."""

    __slots__ = ("base", "clock", "distrust_until", "lag", "recent", "seq", "stamp")

    def __init__(self) -> None:
        self.stamp, self.seq = -math.inf, -1
        # stamp -> [seq, message (None: withdrawn), age when accepted, the pose reference it set (or None)]
        self.recent: dict[float, list[Any]] = {}
        self.base: Any = None   # the pose reference of the newest kept message no longer in ``recent``
        self.distrust_until = -math.inf
        self.lag = 0.0          # while distrusted: the least age a message must have (its publisher's usual)
        self.clock: tuple[float, float, float, int] | None = None  # clock evidence: now0, stamp0, stamp, n

    def accept(self, stamp: float, seq: int, msg: Any, age: float, ref: Any = None) -> None:
        r = self.recent
        if stamp < self.stamp:  # the publisher's clock re-anchored back: its old timeline is gone
            self.base = self.ref_before(math.inf)
            r.clear()
        self.stamp, self.seq, self.clock = stamp, seq, None
        r[stamp] = [seq, msg, age, ref]
        if len(r) > RECENT:
            old = r.pop(next(iter(r)))
            if old[1] is not None and old[3] is not None:
                self.base = old[3]

    def withdraw_from(self, stamp: float) -> tuple[list[Any], Any]:
        """Withdraw every message accepted at ``stamp`` or later; returns them and the newest one before
        (None if none is remembered). The distrust lag becomes the median age of those before."""
        gone = [e[1] for t, e in self.recent.items() if t >= stamp and e[1] is not None]
        for t, e in self.recent.items():
            if t >= stamp:
                e[1] = None
        kept = sorted((t, e) for t, e in self.recent.items() if t < stamp and e[1] is not None)
        ages = sorted(e[2] for _t, e in kept)
        self.lag = max(ages[len(ages) // 2], 0.0) if ages else 0.0
        return gone, (kept[-1][1][1] if kept else None)

    def ref_before(self, stamp: float) -> Any:
        """The pose reference set by the newest message still standing before ``stamp`` (None: never one)."""
        kept = [e[3] for t, e in sorted(self.recent.items()) if t < stamp and e[1] is not None and e[3] is not None]
        return kept[-1] if kept else self.base

    def __eq__(self, other: object) -> bool:  # for snapshots of a validator's state (tests)
        return isinstance(other, _Key) and all(getattr(self, a) == getattr(other, a) for a in self.__slots__)

    __hash__ = None  # type: ignore[assignment]


def wrap(a: float) -> float:
    """Angle wrapped to (−π, π] (as shipsync.ship.vessel.wrap, without importing numpy with it)."""
    a = math.fmod(a + math.pi, 2.0 * math.pi)
    if a <= 0.0:
        a += 2.0 * math.pi
    return a - math.pi


def _within(v: tuple[float, float, float], lin: float, ang: float) -> bool:
    return abs(v[0]) <= lin and abs(v[1]) <= lin and abs(v[2]) <= ang


@lru_cache(maxsize=256)
def expected_source(suffix: str) -> str | None:
    """The node that publishes a key, from the dataflow graph (None: no node publishes it, or its schema
    has no source field)."""
    try:
        if kind_for_suffix(suffix) == POSE_KIND:
            return None
    except ContractError:
        return None
    return producer_of(suffix)



class InputValidator:
    """Stateful validator for one receiving service; see the module docstring.

    ``counts`` holds the rejections per reason (:data:`REASONS`), ``accepted``, ``restarts`` and
    ``reanchored`` (with :attr:`events`) the rest.
    """

    def __init__(self, dt: float, *, stale_s: float = 5.0, gate_m: float = 10.0, limits: Limits | None = None,
                 saturation: dict[str, tuple[float, float, float]] | None = None, tolerance_s: float = 0.005,
                 reanchor_s: float = 1.0) -> None:
        self.dt = dt
        self.stale_s = stale_s
        self.gate_m = gate_m
        self.tolerance_s = tolerance_s
        self.reanchor_s = reanchor_s
        self.lim = limits or Limits()
        self.sat = saturation or {}  # ship -> thrust limits, for commands
        self.counts: dict[str, int] = dict.fromkeys(REASONS, 0)
        self.accepted = 0
        self.restarts = 0
        self.reanchored = 0
        self.last_reason = ""
        self.events: list[str] = []        # the latest re-anchorings, for health and the summary
        self.withdrawn: list[tuple[str, Any, Any]] = []  # see take_withdrawn
        self._last: dict[tuple[str, str], _Key] = {}
        self._pose: dict[tuple[str, str], tuple[float, tuple[tuple[float, float, float], ...], float]] = {}
        self._track: dict[tuple[str, str], list[tuple[float, float, tuple[tuple[float, float, float], ...]]]] = {}
        self._checks: dict[str, Callable[[str, Any], str | None]] = {
            "ShipState": self._state, "Measurement": self._meas, "Estimate": self._est,
            "Command": self._cmd, "Mode": self._mode, "Tick": self._tick, "Ack": self._ack,
            "Safety": self._safety, "RefStatus": self._refs, "ThrusterStatus": self._thruster,
        }

    @property
    def rejected(self) -> int:
        return sum(self.counts.values())

    def _reject(self, reason: str, why: str) -> str:
        self.counts[reason] += 1
        self.last_reason = f"{reason}: {why}"
        return self.last_reason

    # -- per-kind ranges -----------------------------------------------------------------------
    def _state(self, suffix: str, m: Any) -> str | None:
        L = self.lim
        if m.ship != suffix.partition("/")[2]:
            return f"ship {m.ship!r} on {suffix}"
        if not _within(m.eta, L.position_m, L.angle_rad):
            return "eta out of range"
        if not _within(m.nu, L.speed_m_s, L.yaw_rate):
            return "nu out of range"
        if not (_within(m.tau, L.force, L.force) and _within(m.tau_env, L.force, L.force)):
            return "tau out of range"
        if not _within(m.nu_dot, L.accel, L.accel):
            return "nu_dot out of range"
        return None

    def _meas(self, suffix: str, m: Any) -> str | None:
        L = self.lim
        if m.ship != suffix.partition("/")[2]:
            return f"ship {m.ship!r} on {suffix}"
        if not _within(m.eta, L.position_m, math.pi + 1e-9):
            return "eta out of range (measured headings are wrapped)"
        return None

    def _est(self, suffix: str, m: Any) -> str | None:
        L = self.lim
        for name in ("e", "eta_s", "e_hat", "eta_s_hat", "eta_m_hat"):
            if not _within(getattr(m, name), L.position_m, L.angle_rad):
                return f"{name} out of range"
        for name in ("e_dot_hat", "eta_s_dot_hat", "eta_m_dot_hat"):
            if not _within(getattr(m, name), L.speed_m_s, L.yaw_rate):
                return f"{name} out of range"
        if not _within(m.eta_m_ddot_hat, L.accel, L.accel):
            return "eta_m_ddot_hat out of range"
        if not -1.0 <= m.meas_age_s <= L.age_s:
            return "meas_age_s out of range"
        return None

    def _cmd(self, suffix: str, m: Any) -> str | None:
        L = self.lim
        if m.ship != suffix.partition("/")[2]:
            return f"ship {m.ship!r} on {suffix}"
        if not (_within(m.tau, L.force, L.force) and _within(m.tau_cmd, L.force, L.force)):
            return "tau out of range"
        sat = self.sat.get(m.ship)
        if sat is not None and any(abs(v) > lim * (1.0 + 1e-9) for v, lim in zip(m.tau, sat, strict=True)):
            return "tau beyond the ship's thrust limits"
        return None

    def _mode(self, suffix: str, m: Any) -> str | None:
        if m.mode not in tuple(ModeKind):
            return f"unknown mode {m.mode}"
        return None

    def _safety(self, suffix: str, m: Any) -> str | None:
        """The monitor's verdict: distances and poses on Earth, speeds of ships, ages of a run (−1: none)."""
        L = self.lim
        if m.verdict not in tuple(ModeKind):
            return f"unknown verdict {m.verdict}"
        if not -1.0 <= m.separation_m <= L.position_m or abs(m.closing_speed_m_s) > L.speed_m_s:
            return "separation or closing speed out of range"
        if not -1.0 <= m.station_error_m <= L.position_m:
            return "station_error_m out of range"
        for name in ("time_to_limit_s", "fix_age_s", "fixes_at_s", "station_lost_s"):
            if not -1.0 <= getattr(m, name) <= L.age_s:
                return f"{name} out of range"
        for name in ("eta_main", "eta_supply"):
            if not _within(getattr(m, name), L.position_m, math.pi + 1e-9):
                return f"{name} out of range (measured headings are wrapped)"
        return None

    def _refs(self, suffix: str, m: Any) -> str | None:
        """A reference's vote: its ship's key, a known status, a fix on Earth, times of a run (−1: none)."""
        L = self.lim
        if m.ship != suffix.partition("/")[2]:
            return f"ship {m.ship!r} on {suffix}"
        if m.status not in tuple(RefStatusKind) or not 0 <= m.index < 1000 or not 0 <= m.active < 1000:
            return f"status {m.status}, index {m.index} or active {m.active} out of range"
        if not _within(m.fix, L.position_m, 0.0) or not -1.0 <= m.deviation_m <= L.position_m:
            return "fix out of range"
        if not -1.0 <= m.isolated_at_s <= L.stamp_s:
            return "isolated_at_s out of range"
        return None

    def _thruster(self, suffix: str, m: Any) -> str | None:
        L = self.lim
        if m.ship != suffix.partition("/")[2]:
            return f"ship {m.ship!r} on {suffix}"
        if not (_within(m.demand, L.force, L.angle_rad) and _within(m.delivered, L.force, L.angle_rad)):
            return "thrust out of range"
        return None

    def _tick(self, suffix: str, m: Any) -> str | None:
        if not 0 <= m.k <= self.lim.stamp_s / self.dt or abs(m.stamp - m.k * self.dt) > 1e-6 * max(1.0, m.stamp):
            return f"tick {m.k} stamped {m.stamp!r}"
        return None

    def _ack(self, suffix: str, m: Any) -> str | None:
        if m.service != suffix.rpartition("/")[2]:
            return f"ack from {m.service!r} on {suffix}"
        return None

    # -- the validator -------------------------------------------------------------------------
    def __call__(self, suffix: str, msg: Any, k: int = -1, now_s: float | None = None) -> str | None:
        kind = getattr(msg, "KIND", POSE_KIND)
        if kind == POSE_KIND:  # no header fields of our own: decoding and finiteness are all there is
            self.accepted += 1
            return None
        want = expected_source(suffix)
        if want is not None and msg.source != want:
            return self._reject("source", f"{suffix} from {msg.source[:40]!r}, expected {want!r}")
        check = self._checks.get(kind)
        why = check(suffix, msg) if check is not None else None
        if why:
            return self._reject("range", why)
        stamp, seq = msg.stamp, msg.seq
        if not 0.0 <= stamp <= self.lim.stamp_s:
            return self._reject("range", f"stamp {stamp!r} s")
        n = stamp / self.dt
        eps = 1e-6 * max(1.0, n) * self.dt
        if abs(n - round(n)) > 1e-6 * max(1.0, n):
            return self._reject("range", f"stamp {stamp!r} is not on the {self.dt:g} s tick grid")
        if seq < 0:
            return self._reject("range", f"seq {seq}")
        src = (suffix, msg.source)
        st = self._last.get(src)
        # the receiver's clock; without one, the put tick of the header, with no period's allowance
        now, ahead = (now_s, self.dt + self.tolerance_s) if now_s is not None else (
            (k * self.dt, 0.0) if k >= 0 else (None, 0.0))
        if now is not None:
            distrusted = st is not None and now < st.distrust_until
            if distrusted:  # no allowance: at least as old as its publisher's messages were before
                ahead = self.tolerance_s - st.lag  # type: ignore[union-attr]
            if stamp > now + ahead + eps:
                # (a refusal does not extend the distrust: were the lag misjudged, that would lock the
                # genuine stream out for good; only another conflict does)
                return self._reject("future", f"stamp {stamp:.3f} s at {now:.3f} s by the receiver's clock"
                                    + (" (ahead of its publisher's usual, distrusted after a conflict)"
                                       if distrusted else ""))
            if stamp < now - self.stale_s - eps:
                return self._reject("stale", f"stamp {stamp:.3f} s at {now:.3f} s by the receiver's clock")
        clock_jump = False
        if st is not None:
            seen = st.recent.get(stamp) if kind in DATA_KINDS else None
            if seen is not None:
                if seq == seen[0] and seen[1] is not None and msg == seen[1]:
                    return self._reject("duplicate", f"seq {seq} at {stamp:.3f} s again")
                return self._conflict(suffix, src, st, msg, stamp, now)
            if kind not in DATA_KINDS and stamp == st.stamp and seq == st.seq:
                return self._reject("duplicate", f"seq {seq} at {stamp:.3f} s again")
            if stamp < st.stamp:
                if now is None or not self._clock_evidence(st, stamp, now):
                    return self._reject("out-of-order", f"stamp {stamp:.3f} s after {st.stamp:.3f} s")
                clock_jump = True
        poses = _MEASURED.get(kind)
        if poses is not None:
            pose = tuple(getattr(msg, name) for name in poses)
            taken = stamp - msg.meas_age_s if kind == "Estimate" else stamp  # when it was measured
            t_rx = now if now is not None else taken
            ref = self._pose.get(src)
            if ref is not None:
                # time between the fixes by their stamps (bounded by the receiver's clock); after a clock
                # re-anchoring those belong to two timelines: the receiver's time since the reference
                span = taken - ref[0] if taken >= ref[0] else max(t_rx - ref[2], 0.0)
                why = self._jump(ref[1], pose, span, poses)
                if why:
                    if not self._pose_evidence(src, t_rx, taken, pose, poses):
                        return self._reject("jump", f"{suffix}: {why}")
                    self._event(f"{suffix}: position reference moved ({why}; consistent for "
                                f"≥ {self.reanchor_s:g} s)", t_rx)
            self._track.pop(src, None)
            ref = self._pose[src] = (taken, pose, t_rx)
        else:
            ref = None
        if st is None:
            st = self._last[src] = _Key()
        elif seq < st.seq and stamp > st.stamp:
            self.restarts += 1
        if clock_jump:
            self._event(f"{suffix}: {msg.source}'s clock re-anchored from {st.stamp:.3f} s back to "
                        f"{stamp:.3f} s", now if now is not None else stamp)
        st.accept(stamp, seq, msg, now - stamp if now is not None else 0.0, ref)
        self.accepted += 1
        return None

    def _conflict(self, suffix: str, src: tuple[str, str], st: _Key, msg: Any, stamp: float,
                  now: float | None) -> str:
        """A second, different message for a (publisher, stamp) already accepted: that one is withdrawn, and
        what was accepted after it (a forger pre-empting several ticks), and the key distrusted."""
        gone, before = st.withdraw_from(stamp)
        self.withdrawn.extend((suffix, m, before) for m in gone)
        if src in self._pose:  # a withdrawn fix is no reference for the jump gate: back to the one before it
            self._track.pop(src, None)
            ref = st.ref_before(stamp)
            if ref is None:
                del self._pose[src]
            else:
                self._pose[src] = ref
        st.distrust_until = (now if now is not None else st.stamp) + self.reanchor_s
        return self._reject("conflict", f"two different messages from {src[1]} for {stamp:.3f} s "
                            f"(seq {st.recent[stamp][0]} and {msg.seq}): both withdrawn")

    def take_withdrawn(self) -> list[tuple[str, Any, Any]]:
        """The accepted messages a conflict withdrew since the last call: ``(suffix, message, the newest message
        accepted before them on that key, or None)``. The receiver drops a withdrawn message it has not
        stepped on yet, and puts the one before it back in its inbox if it has (if there is one)."""
        out, self.withdrawn = self.withdrawn, []
        return out

    def _event(self, text: str, t: float) -> None:
        self.reanchored += 1
        self.events.append(f"{t:.1f} s: {text}")
        del self.events[:-MAX_EVENTS]

    def _clock_evidence(self, st: _Key, stamp: float, now: float) -> bool:
        """An older stamp than the last accepted: does it continue a consistent run of them (stamps advancing
        with the receiver's clock) that now spans enough receiver time to re-anchor the publisher's clock?"""
        c = st.clock
        if c is not None and stamp > c[2] and abs((stamp - c[1]) - (now - c[0])) <= self.dt + self.tolerance_s:
            c = (c[0], c[1], stamp, c[3] + 1)
        else:
            c = (now, stamp, stamp, 1)
        st.clock = c
        return c[3] >= REANCHOR_MIN and now - c[0] >= self.reanchor_s - 1e-9

    def _pose_evidence(self, src: tuple[str, str], t_rx: float, taken: float,
                       pose: tuple[tuple[float, float, float], ...], names: tuple[str, ...]) -> bool:
        """A jumped fix: does it continue a track of rejected fixes that agree among themselves at plausible
        speed, long enough (receiver time and stamps) to become the new reference?"""
        track = self._track.setdefault(src, [])
        if track:
            _t, k0, p0 = track[-1]
            if taken <= k0 or self._jump(p0, pose, taken - k0, names) or self._jump(
                    track[0][2], pose, taken - track[0][1], names):
                track.clear()
        track.append((t_rx, taken, pose))
        first = track[0]
        return (len(track) >= REANCHOR_MIN and t_rx - first[0] >= self.reanchor_s - 1e-9
                and taken - first[1] >= self.reanchor_s - 1e-9)

    def warm(self, suffix: str, msg: Any) -> None:
        """The stateless checks of :meth:`__call__` (source, ranges) on a message, without counting or
        remembering it: run ahead of the period to bring that code back into cache."""
        kind = getattr(msg, "KIND", POSE_KIND)
        if kind != POSE_KIND:
            expected_source(suffix)
            check = self._checks.get(kind)
            if check is not None:
                check(suffix, msg)

    def _jump(self, ref: tuple[tuple[float, float, float], ...], now: tuple[tuple[float, float, float], ...],
              dt: float, names: tuple[str, ...]) -> str:
        lin = self.gate_m + MAX_SPEED * dt
        ang = HEADING_GATE + MAX_YAW_RATE * dt
        for name, a, b in zip(names, ref, now, strict=True):
            d = math.hypot(b[0] - a[0], b[1] - a[1])
            if d > lin:
                return f"{name} moved {d:.1f} m in {dt:.2f} s"
            if abs(wrap(b[2] - a[2])) > ang:
                return f"{name} heading moved {abs(wrap(b[2] - a[2])):.2f} rad in {dt:.2f} s"
        return ""

    def check_payload(self, suffix: str, payload: bytes, k: int = -1, now_s: float | None = None) -> tuple[Any, str]:
        """The whole receive path on raw bytes: (message, "") or (None, reason)."""
        if len(payload) > MAX_PAYLOAD:
            return None, self._reject("oversize", f"{len(payload)} bytes on {suffix}")
        kind = kind_for_suffix(suffix)
        try:
            msg = decode(kind, payload)
        except ContractError as exc:
            return None, self._reject("undecodable", str(exc))
        if kind != POSE_KIND and not finite(msg):
            return None, self._reject("non-finite", f"non-finite value in {kind} on {suffix}")
        why = self(suffix, msg, k, now_s)
        return (None, why) if why else (msg, "")

    def summary(self) -> str:
        """One line for a health message: what was rejected, by reason."""
        parts = [f"{r} {n}" for r, n in self.counts.items() if n]
        text = f"rejected {self.rejected}" + (f" ({', '.join(parts)})" if parts else "")
        text += f", {self.restarts} publisher restart(s)" if self.restarts else ""
        return text + (f", {self.reanchored} re-anchored (last: {self.events[-1]})" if self.reanchored else "")


_MEASURED: dict[str, tuple[str, ...]] = {"Measurement": ("eta",), "ShipState": ("eta",), "Estimate": ("e", "eta_s")}


def validator_for(sc: Any) -> InputValidator:
    """The validator of a service of scenario ``sc``: its tick grid, ``[watchdog]`` staleness and gate, the
    ships' thrust limits."""
    w = sc.watchdog
    sat = {ship: sc.ship(ship).saturation for ship in ("main", "supply")}
    return InputValidator(sc.dt, stale_s=w.reject_older_than_s, gate_m=w.gate_m, saturation=sat,
                          tolerance_s=w.clock_tolerance_s, reanchor_s=w.reanchor_s)
