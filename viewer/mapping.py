"""Bus messages → Rerun entities: the one mapping behind the live bridge and the recording view.

The mapping is pure numpy and never imports rerun: :class:`Mapper` turns decoded contract messages
into :class:`Rows` (an entity path, a Rerun archetype name, a sim-time column and one array per
archetype field) and :func:`statics` lists what is logged once (hull outlines, series styles).
:mod:`shipsync.viewer.rr_out` writes Rows either row by row (live) or with ``send_columns`` (recordings); the
Rows are the same either way, so the live view and the recording view cannot drift apart.

Entity tree (every time on the ``sim_time`` timeline, from message stamps)::

    /world/{main,supply}/hull         outline (static) + Transform3D: the true pose, to scale
    /world/{main,supply}/trail        Points2D: true positions
    /world/{main,supply}/measured     Points2D: sensor measurements
    /world/station                    outline + Transform3D: the supply ship's station (offset target)
    /world/station/label              its name, astern of it (the supply ship's sits amidships)
    /world/main/estimate              ghost outline + Transform3D: the main ship pose the observer implies
                                      (no label of its own: it would lie on the main ship's)
    /world/main/hull/envelope         circles of the safety limit and the breakaway separation
                                      around the main ship (static, with the scenario)
    /errors/e                         true synchronization error η_s − station (needs the offset)
    /errors/e_measured                e as the observer measured it (Estimate.e)
    /errors/markers/{fault,mode}      markers in the error plot where faults / mode changes happen
    /observer/errors/{e,eta_s,eta_m}  ẽ = e − ê, η_s − η̂_s, station − η̂_m
    /observer/{velocity,acceleration}/{estimated,true}   η̂̇_m, η̂̈_m against the true station's
    /thrust/{ship}/{commanded,saturated}                  body-frame thrust, kN and kN·m
    /thrusters/{ship}/{name}/{demand,delivered}           each thruster: F_x, F_y [kN], angle [deg] ([thrusters])
    /environment/{ship}/tau_env       the environment's body force the plant applied (kN, kN·m; when not zero)
    /world/{ship}/references/{name}   Points2D: each position reference's fix, coloured by its vote status
    /references/{ship}/{name}/deviation   its distance from the voted fix [m]; …/status StateChange

Every time series entity above holds three series, one row of three scalars per stamp: x [m], y [m],
ψ [deg] (thrust: surge, sway [kN], yaw [kN·m]); :func:`statics` names and colours them.
    /events/mode/{synchronized,degraded,breakaway}   StateChange lanes, one per mode, from the first
                                      mode message (t = 0): "on" while in that mode, else "off"
    /events/log                       TextLog (mode changes, faults)
    /bus/health/{metric}/{service}    from Health (rate_hz: messages received per *sim* second, from
                                      the received counts and stamps, so lockstep and real time read
                                      alike); /bus/drops/{key}: sequence gaps seen downstream

Map frame: NED as is, x (north) along the 2D view's x axis, y (east) along its y axis, which Rerun
draws downwards: the north-up chart turned 90° clockwise. Heading ψ (clockwise from north) is then
a plain rotation about the view's z axis, and the numbers on the map are the logged η.

True station velocity and acceleration are finite differences of the true station pose over
consecutive state messages, placed at the middle of the interval they span (second-order accurate);
η̇ from ν would be exact for the main ship but not for a time-varying or body-fixed offset.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from shipsync.wire.contract import SHIPS, ModeKind, RefStatusKind

# Hull: the paper's vessel is 76.2 m long; the model data give no beam, 18.8 m is a typical
# beam for a supply vessel of that length (display only).
HULL_LENGTH_M = 76.2
HULL_BEAM_M = 18.8

COLORS: dict[str, tuple[int, int, int]] = {
    "main": (80, 150, 255),
    "supply": (255, 150, 40),
    "station": (255, 210, 120),
    "estimate": (160, 220, 255),
    "measured_main": (170, 200, 255),
    "measured_supply": (255, 200, 150),
}
AXES = ("x", "y", "psi")
AXIS_COLORS = {"x": (230, 80, 80), "y": (80, 200, 120), "psi": (90, 140, 255)}
THRUST_AXES = ("surge", "sway", "yaw")
HEALTH_METRICS = ("rate_hz", "jitter_p99_ms", "latency_p99_ms", "overruns", "stale_inputs", "rejected")
MODE_NAMES = {int(m): m.name.lower() for m in ModeKind}
MODE_COLORS = {"synchronized": (60, 190, 90), "degraded": (240, 180, 40), "breakaway": (230, 60, 60)}

_US = 1_000_000  # stamps are joined on whole microseconds, robust to float noise between publishers


@dataclass(slots=True)
class Rows:
    """N rows of one entity: ``fields[name][i]`` is row i of archetype field ``name`` at ``t[i]``; with
    ``width`` > 1 every row holds that many instances (``fields[name]`` has shape (N, width))."""

    path: str
    archetype: str
    t: np.ndarray
    fields: dict[str, Any]
    width: int = 1

    def __len__(self) -> int:
        return len(self.t)


@dataclass(frozen=True, slots=True)
class Static:
    """Logged once, timeless: ``archetype(**kwargs)`` at ``path``."""

    path: str
    archetype: str
    kwargs: dict[str, Any] = field(default_factory=dict)


def hull_outline(length: float = HULL_LENGTH_M, beam: float = HULL_BEAM_M) -> np.ndarray:
    """Closed hull outline in the body frame (x forward, y starboard), origin amidships, metres."""
    half_l, half_b = 0.5 * length, 0.5 * beam
    shoulder = half_l - 0.22 * length  # where the parallel midbody ends and the bow starts to taper
    bow = [(shoulder + (half_l - shoulder) * math.sin(a), half_b * math.cos(a))
           for a in np.linspace(0.0, 0.5 * math.pi, 9)]
    starboard = [(-half_l, half_b * 0.9), (-half_l + 0.04 * length, half_b), *bow]
    port = [(x, -y) for x, y in reversed(starboard[:-1])]
    pts = np.array([*starboard, *port], dtype=np.float64)
    return np.vstack([pts, pts[:1]])


def wrap(a: np.ndarray) -> np.ndarray:
    """Angles to [−π, π)."""
    return np.mod(a + np.pi, 2.0 * np.pi) - np.pi


def _deg_last(v: np.ndarray) -> np.ndarray:
    """Copy of an (N, 3) array with the heading column in degrees, for display."""
    out = np.array(v, dtype=np.float64)
    out[:, 2] = np.degrees(out[:, 2])
    return out


def _quat_z(psi: np.ndarray) -> np.ndarray:
    half = 0.5 * psi
    z = np.zeros_like(psi)
    return np.column_stack([z, z, np.sin(half), np.cos(half)])


def _pose_rows(path: str, t: np.ndarray, eta: np.ndarray) -> Rows:
    trans = np.column_stack([eta[:, 0], eta[:, 1], np.zeros(len(eta))])
    return Rows(path, "Transform3D", t, {"translation": trans, "quaternion": _quat_z(eta[:, 2])})


def _scalar_rows(path: str, t: np.ndarray, v: np.ndarray) -> list[Rows]:
    """One entity, three series (x, y, ψ or surge, sway, yaw): a row of three scalars per stamp. One
    entity instead of three means a third of the chunks, which is what a live web viewer pays for."""
    return [Rows(path, "Scalars", t, {"scalars": np.asarray(v, dtype=np.float64).reshape(-1, 3)}, width=3)]


# --------------------------------------------------------------------------------------------
# station (the offset target)
# --------------------------------------------------------------------------------------------

class Station:
    """The true station from the scenario's offset (``shipsync.ship.offset.Offset``), vectorized over rows;
    with the scenario's safety separations [m], the envelope drawn around the main ship."""

    def __init__(self, offset: Any, envelope: tuple[float, float] | None = None) -> None:
        self.offset = offset
        self.envelope = envelope  # (safety limit, breakaway separation), centre to centre

    @classmethod
    def of(cls, scenario: Any) -> Station:
        """From a loaded :class:`shipsync.config.scenario.Scenario`."""
        sf = scenario.safety
        return cls(scenario.station_offset, (sf.min_separation_m, sf.breakaway_separation_m))

    def of_main(self, t: np.ndarray, eta_m: np.ndarray) -> np.ndarray:
        st = self.offset.station
        return np.array([st(float(ti), (e[0], e[1], e[2])) for ti, e in zip(t, eta_m, strict=True)],
                        dtype=np.float64).reshape(-1, 3)

    def main_of(self, t: np.ndarray, station: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`of_main`: the main ship pose whose station is ``station``."""
        r = np.array([self.offset.offset_at(float(ti)) for ti in t], dtype=np.float64).reshape(-1, 3)
        psi_m = station[:, 2] - r[:, 2]
        ox, oy = r[:, 0], r[:, 1]
        if self.offset.frame == "body":
            c, s = np.cos(psi_m), np.sin(psi_m)
            ox, oy = c * r[:, 0] - s * r[:, 1], s * r[:, 0] + c * r[:, 1]
        return np.column_stack([station[:, 0] - ox, station[:, 1] - oy, psi_m])


# --------------------------------------------------------------------------------------------
# incremental helpers: the same code handles one message (live) or a whole recording (view)
# --------------------------------------------------------------------------------------------

class _Join:
    """Inner join of several row streams on their stamp; rows wait until every stream has the stamp."""

    MAX_PENDING = 100_000  # rows per stream (hours of ticks): bounded memory if a partner never shows up

    def __init__(self, names: Sequence[str], keep_s: float = 30.0) -> None:
        self.keys: dict[str, np.ndarray] = {n: np.zeros(0, np.int64) for n in names}
        self.data: dict[str, np.ndarray] = {}
        self.keep_us = int(keep_s * _US)

    def add(self, name: str, t: np.ndarray, data: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]] | None:
        k = np.rint(np.asarray(t) * _US).astype(np.int64)
        if name in self.data:
            k = np.concatenate([self.keys[name], k])
            data = np.concatenate([self.data[name], data])
        # a duplicated stamp (duplicate or replayed message) keeps its last value
        _, idx = np.unique(k[::-1], return_index=True)
        idx = len(k) - 1 - idx
        self.keys[name], self.data[name] = k[idx], data[idx]
        if any(n not in self.data for n in self.keys):
            return None
        common = self.keys[name]
        for n in self.keys:
            common = np.intersect1d(common, self.keys[n], assume_unique=True)
        out: dict[str, np.ndarray] = {}
        newest = {n: int(v[-1]) if len(v) else None for n, v in self.keys.items()}
        for n in self.keys:
            hit = np.isin(self.keys[n], common, assume_unique=True)
            out[n] = self.data[n][hit]
            # matched rows leave; an unmatched row waits until every other stream is well past its
            # stamp (each key arrives in order, so its partner was lost), and only the newest
            # MAX_PENDING wait at all
            others = [v for m, v in newest.items() if m != n]
            horizon = min((v for v in others if v is not None), default=None) if None not in others else None
            stay = ~hit
            if horizon is not None:
                stay &= self.keys[n] >= horizon - self.keep_us
            waiting = np.flatnonzero(stay)
            if len(waiting) > self.MAX_PENDING:
                stay[waiting[: -self.MAX_PENDING]] = False
            self.keys[n], self.data[n] = self.keys[n][stay], self.data[n][stay]
        if not len(common):
            return None
        return common.astype(np.float64) / _US, out


class _Diff:
    """Finite differences of a pose stream across calls: velocity at interval midpoints, then
    acceleration at the midpoints of those (heading differences wrapped)."""

    def __init__(self) -> None:
        self.t = np.zeros(0)
        self.p = np.zeros((0, 3))

    def add(self, t: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        n_old = len(self.t)
        ta = np.concatenate([self.t, t])
        pa = np.concatenate([self.p, p])
        # out-of-order or repeated stamps carry no derivative (only new samples can be dropped here)
        ok = ta > np.maximum.accumulate(np.concatenate([[-np.inf], ta[:-1]]))
        ta, pa = ta[ok], pa[ok]
        dp = np.diff(pa, axis=0)
        dp[:, 2] = wrap(dp[:, 2])
        dt = np.diff(ta)
        v = dp / dt[:, None]
        tv = 0.5 * (ta[1:] + ta[:-1])
        a = np.diff(v, axis=0) / np.diff(tv)[:, None]
        ta_mid = 0.5 * (tv[1:] + tv[:-1])
        # the interval between the two carried samples was reported last time; every acceleration
        # here involves at least one new sample (at most two samples are carried)
        new_v = slice(max(n_old - 1, 0), None)
        self.t, self.p = ta[-2:], pa[-2:]
        return tv[new_v], v[new_v], ta_mid, a


class _Gaps:
    """Cumulative forward sequence gaps of one key (what was lost before this reader saw it).

    A sequence number at or below the last one is a duplicate or a late (reordered) message and counts
    nothing; one far below it (more than ``RESTART`` back) is a restarted publisher counting afresh.
    """

    RESTART = 100

    def __init__(self) -> None:
        self.last: int | None = None
        self.total = 0

    def add(self, t: np.ndarray, seq: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        ts, totals = [], []
        for ti, s in zip(t.tolist(), seq.tolist(), strict=True):
            if self.last is None:
                self.last = s
                ts.append(ti)  # a zero at the start, so that the plot starts when the key does
                totals.append(self.total)
            elif s > self.last:
                if s > self.last + 1:
                    self.total += s - self.last - 1
                    ts.append(ti)
                    totals.append(self.total)
                self.last = s
            elif s < self.last - self.RESTART:
                self.last = s
        if not ts:
            return None
        return np.array(ts, dtype=np.float64), np.array(totals, dtype=np.float64)


def _path_part(name: str) -> str:
    return name.replace("/", "_").replace(" ", "_") or "_"


# --------------------------------------------------------------------------------------------
# the mapper
# --------------------------------------------------------------------------------------------

def _vec(msgs: Sequence[Any], name: str) -> np.ndarray:
    return np.array([getattr(m, name) for m in msgs], dtype=np.float64).reshape(-1, 3)


def _col(msgs: Sequence[Any], name: str, dtype: Any = np.float64) -> np.ndarray:
    return np.array([getattr(m, name) for m in msgs], dtype=dtype)


class Mapper:
    """Stateful message → :class:`Rows` mapping. Feed messages of one key in order with :meth:`add`
    (one at a time or all at once); rows that join several keys come out once every part is in."""

    def __init__(self, station: Station | None = None) -> None:
        self.station = station
        self._truth = _Join(("state/main", "state/supply"))
        self._obs = _Join(("est", "truth"))
        self._diff = _Diff()
        self._gaps: dict[str, _Gaps] = {}
        self._mode: int | None = None
        self.ref_status: dict[tuple[str, str], str] = {}  # (ship, reference) → its last status
        self._received: dict[str, tuple[float, int]] = {}  # per service: (stamp, received) of its last Health
        self.ignored = 0

    # ---------------------------------------------------------------- statics
    def statics(self) -> list[Static]:
        out = statics()
        if self.station is None:  # without the offset these would sit, unmoved, at the origin
            out = [s for s in out if not s.path.startswith(("/world/station", "/world/main/estimate"))]
        elif self.station.envelope is not None:
            out += envelope_statics(*self.station.envelope)
        return out

    # ---------------------------------------------------------------- feeding
    def add(self, suffix: str, msgs: Sequence[Any]) -> list[Rows]:
        """Rows for messages received on key ``suffix`` (in arrival order)."""
        if not msgs:
            return []
        head = suffix.split("/", 1)[0]
        handler = _HANDLERS.get(head)
        if handler is None:
            self.ignored += len(msgs)
            return []
        ignored = self.ignored
        out: list[Rows] = handler(self, suffix, msgs)
        if self.ignored == ignored and head in ("state", "meas", "est", "cmd", "mode", "faults", "refs"):
            out += self._seq_gaps(suffix, msgs)
        return out

    def _seq_gaps(self, suffix: str, msgs: Sequence[Any]) -> list[Rows]:
        g = self._gaps.setdefault(suffix, _Gaps())
        r = g.add(_col(msgs, "stamp"), _col(msgs, "seq", np.int64))
        return [] if r is None else [Rows(f"/bus/drops/{suffix}", "Scalars", r[0], {"scalars": r[1]})]

    def _state(self, suffix: str, msgs: Sequence[Any]) -> list[Rows]:
        ship = suffix.split("/", 1)[1] if "/" in suffix else ""
        if ship not in SHIPS:
            self.ignored += len(msgs)
            return []
        t = _col(msgs, "stamp")
        eta = _vec(msgs, "eta")
        out = [
            _pose_rows(f"/world/{ship}/hull", t, eta),
            Rows(f"/world/{ship}/trail", "Points2D", t, {"positions": eta[:, :2]}),
            *_environment_rows(ship, t, msgs),
        ]
        if self.station is None:
            return out
        if ship == "main":
            st = self.station.of_main(t, eta)
            out.append(_pose_rows("/world/station", t, st))
            tv, v, ta, a = self._diff.add(t, st)
            if len(tv):
                out += _scalar_rows("/observer/velocity/true", tv, _deg_last(v))
            if len(ta):
                out += _scalar_rows("/observer/acceleration/true", ta, _deg_last(a))
            joined = self._truth.add("state/main", t, st)
        else:
            joined = self._truth.add("state/supply", t, eta)
        if joined is None:
            return out
        tj, parts = joined
        st, eta_s = parts["state/main"], parts["state/supply"]
        e = eta_s - st
        e[:, 2] = wrap(e[:, 2])
        out += _scalar_rows("/errors/e", tj, _deg_last(e))
        out += self._observer(self._obs.add("truth", tj, np.hstack([st, eta_s, e])))
        return out

    def _meas(self, suffix: str, msgs: Sequence[Any]) -> list[Rows]:
        ship = suffix.split("/", 1)[1] if "/" in suffix else ""
        if ship not in SHIPS:
            self.ignored += len(msgs)
            return []
        eta = _vec(msgs, "eta")
        return [Rows(f"/world/{ship}/measured", "Points2D", _col(msgs, "stamp"), {"positions": eta[:, :2]})]

    def _est(self, suffix: str, msgs: Sequence[Any]) -> list[Rows]:
        t = _col(msgs, "stamp")
        out = _scalar_rows("/errors/e_measured", t, _deg_last(_vec(msgs, "e")))
        out += _scalar_rows("/observer/velocity/estimated", t, _deg_last(_vec(msgs, "eta_m_dot_hat")))
        out += _scalar_rows("/observer/acceleration/estimated", t, _deg_last(_vec(msgs, "eta_m_ddot_hat")))
        eta_s_hat = _vec(msgs, "eta_s_hat")
        if self.station is not None:
            eta_m_hat = _vec(msgs, "eta_m_hat")
            out.append(_pose_rows("/world/main/estimate", t, self.station.main_of(t, eta_m_hat)))
            est = np.hstack([_vec(msgs, "e_hat"), eta_s_hat, eta_m_hat])
            out += self._observer(self._obs.add("est", t, est))
        return out

    def _observer(self, joined: tuple[np.ndarray, dict[str, np.ndarray]] | None) -> list[Rows]:
        if joined is None:
            return []
        t, parts = joined
        truth, est = parts["truth"], parts["est"]
        st, eta_s, e = truth[:, 0:3], truth[:, 3:6], truth[:, 6:9]
        e_hat, eta_s_hat, eta_m_hat = est[:, 0:3], est[:, 3:6], est[:, 6:9]
        out: list[Rows] = []
        for name, err in (("e", e - e_hat), ("eta_s", eta_s - eta_s_hat), ("eta_m", st - eta_m_hat)):
            err[:, 2] = wrap(err[:, 2])
            out += _scalar_rows(f"/observer/errors/{name}", t, _deg_last(err))
        return out

    def _cmd(self, suffix: str, msgs: Sequence[Any]) -> list[Rows]:
        ship = suffix.split("/", 1)[1] if "/" in suffix else ""
        if ship not in SHIPS:
            self.ignored += len(msgs)
            return []
        t = _col(msgs, "stamp")
        out = _scalar_rows(f"/thrust/{ship}/commanded", t, _vec(msgs, "tau_cmd") / 1e3)
        out += _scalar_rows(f"/thrust/{ship}/saturated", t, _vec(msgs, "tau") / 1e3)
        return out

    def _mode_msgs(self, suffix: str, msgs: Sequence[Any]) -> list[Rows]:
        t, names, texts, levels = [], [], [], []
        for m in msgs:
            if m.mode == self._mode:
                continue
            name = MODE_NAMES.get(int(m.mode), f"mode {m.mode}")
            before = "start" if self._mode is None else MODE_NAMES.get(self._mode, str(self._mode))
            self._mode = int(m.mode)
            t.append(m.stamp)
            names.append(name)
            texts.append(f"mode {before} → {name}" + (f": {m.reason}" if m.reason else ""))
            levels.append("INFO" if name == "synchronized" else ("WARN" if name == "degraded" else "ERROR"))
        if not t:
            return []
        ta = np.array(t, dtype=np.float64)
        lanes = [Rows(f"/events/mode/{lane}", "StateChange", ta,
                      {"state": ["on" if n == lane else "off" for n in names]}) for lane in MODE_COLORS]
        return [
            *lanes,
            Rows("/events/log", "TextLog", ta, {"text": texts, "level": levels}),
            Rows("/errors/markers/mode", "Scalars", ta, {"scalars": np.zeros(len(ta))}),
        ]

    def _faults(self, suffix: str, msgs: Sequence[Any]) -> list[Rows]:
        t = _col(msgs, "stamp")
        texts = [f"fault {m.kind} on {m.key}" + (f": {m.detail}" if m.detail else "") for m in msgs]
        return [
            Rows("/events/log", "TextLog", t, {"text": texts, "level": ["WARN"] * len(msgs)}),
            Rows("/errors/markers/fault", "Scalars", t, {"scalars": np.zeros(len(t))}),
        ]

    def _health(self, suffix: str, msgs: Sequence[Any]) -> list[Rows]:
        service = _path_part(suffix.split("/", 1)[1] if "/" in suffix else msgs[0].service)
        t = _col(msgs, "stamp")
        out = [Rows(f"/bus/health/{m}/{service}", "Scalars", t, {"scalars": _col(msgs, m)})
               for m in HEALTH_METRICS if m != "rate_hz"]
        # the rate in sim time: messages received between two health reports over their stamps (the
        # services' own rate_hz is per wall second, thousands of Hz in a lockstep run)
        rt, rate = [], []
        last = self._received.get(service)
        for m in msgs:
            if last is not None and m.stamp > last[0] and m.received >= last[1]:
                rt.append(m.stamp)
                rate.append((m.received - last[1]) / (m.stamp - last[0]))
            if last is None or m.stamp > last[0]:
                last = (m.stamp, m.received)
        if last is not None:
            self._received[service] = last
        if rt:
            out.append(Rows(f"/bus/health/rate_hz/{service}", "Scalars", np.asarray(rt), {"scalars": np.asarray(rate)}))
        return out


# --------------------------------------------------------------------------------------------
# the sea (docs/SEA.md): environment forces, thrusters, position references and their vote
# --------------------------------------------------------------------------------------------

REF_STATUS_NAMES = {int(k): k.name.lower() for k in RefStatusKind}
REF_STATUS_COLORS = {"healthy": (60, 190, 90), "suspect": (240, 180, 40), "isolated": (230, 60, 60)}


def _environment_rows(ship: str, t: np.ndarray, msgs: Sequence[Any]) -> list[Rows]:
    """τ_env as the plant applied it (bias, wave drift, wind, interaction), only when there is one."""
    tau = _vec(msgs, "tau_env")
    if not tau.any():
        return []
    return _scalar_rows(f"/environment/{ship}/tau_env", t, tau / 1e3)


def _thruster_rows(mapper: Mapper, suffix: str, msgs: Sequence[Any]) -> list[Rows]:
    """Each thruster's demand and delivery: F_x, F_y [kN] and the azimuth angle [deg]."""
    ship = suffix.split("/", 1)[1] if "/" in suffix else ""
    if ship not in SHIPS:
        mapper.ignored += len(msgs)
        return []
    out: list[Rows] = []
    for name in dict.fromkeys(m.name for m in msgs):
        mine = [m for m in msgs if m.name == name]
        t = _col(mine, "stamp")
        for what in ("demand", "delivered"):
            v = _vec(mine, what)
            v[:, :2] /= 1e3
            out += _scalar_rows(f"/thrusters/{ship}/{_path_part(name)}/{what}", t, _deg_last(v))
    return out


def _reference_rows(mapper: Mapper, suffix: str, msgs: Sequence[Any]) -> list[Rows]:
    """Each reference's fix on the map (coloured by its status), its distance from the voted fix, and its
    status as a state timeline, with a log line when it changes."""
    ship = suffix.split("/", 1)[1] if "/" in suffix else ""
    if ship not in SHIPS:
        mapper.ignored += len(msgs)
        return []
    out: list[Rows] = []
    last = mapper.ref_status
    for name in dict.fromkeys(m.name for m in msgs):
        mine = [m for m in msgs if m.name == name]
        part = _path_part(name)
        t = _col(mine, "stamp")
        names = [REF_STATUS_NAMES.get(int(m.status), f"status {m.status}") for m in mine]
        out.append(Rows(f"/world/{ship}/references/{part}", "Points2D", t,
                        {"positions": _vec(mine, "fix")[:, :2],
                         "colors": np.array([REF_STATUS_COLORS.get(n, (128, 128, 128)) for n in names],
                                            dtype=np.uint8)}))
        dev = _col(mine, "deviation_m")
        keep = dev >= 0.0
        if keep.any():
            out.append(Rows(f"/references/{ship}/{part}/deviation", "Scalars", t[keep], {"scalars": dev[keep]}))
        tc, states, texts, levels = [], [], [], []
        for m, n in zip(mine, names, strict=True):
            key = (ship, name)
            if last.get(key) == n:
                continue
            last[key] = n
            tc.append(m.stamp)
            states.append(n)
            texts.append(f"reference {ship}/{name}: {n}" + (f" ({m.reason})" if m.reason else ""))
            levels.append({"healthy": "INFO", "suspect": "WARN"}.get(n, "ERROR"))
        if tc:
            ta = np.array(tc, dtype=np.float64)
            out.append(Rows(f"/references/{ship}/{part}/status", "StateChange", ta, {"state": states}))
            out.append(Rows("/events/log", "TextLog", ta, {"text": texts, "level": levels}))
    return out


def sea_statics() -> list[Static]:
    """Names and colours of the thruster series (the paper vessel's set) and the reference states."""
    from shipsync.ship.thrusters import paper_thrusters

    out: list[Static] = []
    for spec in paper_thrusters():
        for what, lighten, width in (("demand", 0.55, 1.0), ("delivered", 0.0, 2.0)):
            out.append(Static(f"/thrusters/supply/{spec.name}/{what}", "SeriesLines",
                              {"colors": [_lighter(AXIS_COLORS[a], lighten) for a in AXES],
                               "names": [f"{spec.name} F_x {what} [kN]", f"{spec.name} F_y {what} [kN]",
                                         f"{spec.name} angle {what} [deg]"], "widths": [width] * 3}))
    for ship in SHIPS:
        out.append(Static(f"/environment/{ship}/tau_env", "SeriesLines",
                          {"colors": [AXIS_COLORS[a] for a in AXES], "widths": [1.5] * 3,
                           "names": [f"{ship} τ_env {a} [{u}]" for a, u in
                                     zip(THRUST_AXES, ("kN", "kN", "kN·m"), strict=True)]}))
    return out


_HANDLERS = {
    "state": Mapper._state, "meas": Mapper._meas, "est": Mapper._est, "cmd": Mapper._cmd,
    "mode": Mapper._mode_msgs, "faults": Mapper._faults, "health": Mapper._health,
    "thrusters": _thruster_rows, "refs": _reference_rows,
}
# keys the viewer decodes; the rest (poses duplicate states, lockstep ticks/acks) are skipped unread
WANTED_HEADS = frozenset(_HANDLERS)


def wanted(suffix: str) -> bool:
    return suffix.split("/", 1)[0] in WANTED_HEADS


# --------------------------------------------------------------------------------------------
# static data
# --------------------------------------------------------------------------------------------

def _lighter(c: tuple[int, int, int], f: float = 0.55) -> tuple[int, int, int]:
    return (round(c[0] + (255 - c[0]) * f), round(c[1] + (255 - c[1]) * f), round(c[2] + (255 - c[2]) * f))


def statics() -> list[Static]:
    """Everything that does not change with time: outlines, colours and names of every series."""
    hull = hull_outline()
    out: list[Static] = []
    for ship in SHIPS:
        c = COLORS[ship]
        out.append(Static(f"/world/{ship}/hull", "LineStrips2D",
                          {"strips": [hull], "colors": [c], "radii": [0.8], "labels": [ship], "draw_order": 30.0}))
        out.append(Static(f"/world/{ship}/trail", "Points2D",
                          {"colors": [c], "radii": [0.6], "draw_order": 10.0}))
        out.append(Static(f"/world/{ship}/measured", "Points2D",
                          {"colors": [COLORS[f"measured_{ship}"]], "radii": [1.2], "draw_order": 20.0}))
    out.append(Static("/world/station", "LineStrips2D",
                      {"strips": [hull, np.array([[-6.0, 0.0], [6.0, 0.0]]), np.array([[0.0, -6.0], [0.0, 6.0]])],
                       "colors": [(*COLORS["station"], 150)], "radii": [0.4], "draw_order": 15.0}))
    # on station the supply ship's label (amidships) would lie on the station's: this one sits astern
    out.append(Static("/world/station/label", "Points2D",
                      {"positions": [(-0.5 * HULL_LENGTH_M - 12.0, 0.0)], "colors": [COLORS["station"]],
                       "radii": [0.1], "labels": ["station"], "show_labels": True, "draw_order": 15.0}))
    out.append(Static("/world/main/estimate", "LineStrips2D",
                      {"strips": [hull], "colors": [(*COLORS["estimate"], 140)], "radii": [0.5], "draw_order": 25.0}))
    units = {"x": "m", "y": "m", "ψ": "deg"}
    axis_c = [AXIS_COLORS[a] for a in AXES]
    labels = ("x", "y", "ψ")

    def three(path: str, names: Sequence[str], lighten: float = 0.0, width: float = 1.5) -> Static:
        return Static(path, "SeriesLines", {"colors": [_lighter(c, lighten) for c in axis_c],
                                            "names": list(names), "widths": [width] * 3})

    out.append(three("/errors/e", [f"e {a} [{units[a]}]" for a in labels], 0.0, 2.0))
    out.append(three("/errors/e_measured", [f"e measured {a} [{units[a]}]" for a in labels], 0.55, 1.0))
    for name, label, f in (("e", "ẽ", 0.0), ("eta_s", "η̃_s", 0.35), ("eta_m", "η̃_m", 0.6)):
        out.append(three(f"/observer/errors/{name}", [f"{label} {a} [{units[a]}]" for a in labels], f))
    for q, u in (("velocity", "/s"), ("acceleration", "/s²")):
        out.append(three(f"/observer/{q}/true", [f"true {a} [{units[a]}{u}]" for a in labels], 0.0, 2.0))
        out.append(three(f"/observer/{q}/estimated", [f"estimated {a} [{units[a]}{u}]" for a in labels], 0.55))
    thrust_units = ("kN", "kN", "kN·m")
    for ship in SHIPS:
        out.append(three(f"/thrust/{ship}/commanded",
                         [f"{a} commanded [{u}]" for a, u in zip(THRUST_AXES, thrust_units, strict=True)], 0.55))
        out.append(three(f"/thrust/{ship}/saturated",
                         [f"{a} saturated [{u}]" for a, u in zip(THRUST_AXES, thrust_units, strict=True)], 0.0, 2.0))
    out.append(Static("/errors/markers/fault", "SeriesPoints",
                      {"colors": [(230, 60, 60)], "markers": ["cross"], "marker_sizes": [6.0], "names": ["fault"]}))
    out.append(Static("/errors/markers/mode", "SeriesPoints",
                      {"colors": [(240, 180, 40)], "markers": ["diamond"], "marker_sizes": [7.0],
                       "names": ["mode change"]}))
    for lane, c in MODE_COLORS.items():
        out.append(Static(f"/events/mode/{lane}", "StateConfiguration",
                          {"values": ["on", "off"], "labels": [lane.upper(), " "],
                           "colors": [c, (225, 225, 225)]}))
    return out + sea_statics()


def envelope_statics(limit_m: float, breakaway_m: float) -> list[Static]:
    """The safety envelope around the main ship (in its frame): the limit and the breakaway separation
    as circles, named on the port bow and the port quarter, clear of each other and of the ships' labels."""
    a = np.linspace(0.0, 2.0 * math.pi, 97)

    def circle(r: float) -> np.ndarray:
        return np.column_stack([r * np.cos(a), r * np.sin(a)])

    red, amber = (230, 60, 60), (240, 180, 40)
    return [
        Static("/world/main/hull/envelope", "LineStrips2D",
               {"strips": [circle(limit_m), circle(breakaway_m)], "colors": [(*red, 170), (*amber, 150)],
                "radii": [0.35], "draw_order": 5.0}),
        Static("/world/main/hull/envelope/labels", "Points2D",
               {"positions": [(limit_m * math.cos(-0.25 * math.pi), limit_m * math.sin(-0.25 * math.pi)),
                              (breakaway_m * math.cos(-0.75 * math.pi), breakaway_m * math.sin(-0.75 * math.pi))],
                "colors": [red, amber], "radii": [0.1],
                "labels": [f"safety limit {limit_m:g} m", f"breakaway {breakaway_m:g} m"], "show_labels": True,
                "draw_order": 5.0}),
    ]
