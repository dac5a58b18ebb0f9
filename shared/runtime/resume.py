"""Where a restarted plant resumes: the last state of its ship that the run saw, kept outside the plant.

A plant's state dies with its process, so it must be asked of someone who heard it. ``shipsync up``
subscribes to ``state/{ship}`` anyway (for the metrics); it keeps the newest states in a
:class:`StateCache` and answers ``resume/state/{ship}?before=K`` with the newest state of that ship whose
tick is below ``K`` (the contract's protobuf bytes, no bus header). A restarted plant that joins at tick
``K`` asks with :func:`fetch_state` and goes on from that state (see
:meth:`shipsync.nodes.builtin.PlantNode.resume`); :class:`shipsync.engine.sim.WireDelivery` models the
same in one process, so a lockstep run with a plant restart stays bit-identical to ``run_faulted``.

The state asked for is normally tick ``K − 1``'s: the plant put it, acknowledged its tick, and crashed
before putting tick ``K``. It travels to the launcher on its own, so :func:`fetch_state` asks again for a
short while when the answer is older; when a fault kept it off the bus the newest earlier one is used.
"""

from __future__ import annotations

import threading
import time
from typing import Any

from shipsync.wire.contract import SHIPS, ShipState, decode, encode, root

KEEP_TICKS = 64  # states kept per ship: a restart asks for one of the last few ticks
RESUME_KEY = "resume/state/{ship}"


def _tick(stamp: float, dt: float) -> int:
    return round(stamp / dt)


class StateCache:
    """The newest states per ship (bounded), served to restarted plants over a queryable."""

    def __init__(self, session: Any, run_id: str, dt: float) -> None:
        self.dt = dt
        self.lock = threading.Lock()
        self.states: dict[str, dict[int, ShipState]] = {}
        self.prefix = f"{root(run_id)}/{RESUME_KEY.format(ship='')}"
        self.queryable = session.declare_queryable(self.prefix + "*", self._on_query)
        self.answered = 0

    def add(self, st: ShipState) -> None:
        k = _tick(st.stamp, self.dt)
        with self.lock:
            per = self.states.setdefault(st.ship, {})
            per[k] = st
            if len(per) > KEEP_TICKS:
                del per[min(per)]

    def newest_before(self, ship: str, before: int) -> ShipState | None:
        with self.lock:
            ks = [k for k in self.states.get(ship, {}) if k < before]
            return self.states[ship][max(ks)] if ks else None

    def _on_query(self, query: Any) -> None:
        ship = str(query.key_expr)[len(self.prefix):]
        try:
            before = int(dict(p.split("=", 1) for p in str(query.parameters).split(";") if "=" in p)["before"])
        except (KeyError, ValueError):
            before = 1 << 62  # no bound asked for: the newest
        st = self.newest_before(ship, before)
        if st is not None:
            query.reply(query.key_expr, encode(st))
            self.answered += 1

    def close(self) -> None:
        self.queryable.undeclare()


def fetch_state(session: Any, run_id: str, ship: str, before: int, dt: float, *, timeout_s: float = 3.0,
                settle_s: float = 1.0) -> ShipState | None:
    """The newest state of ``ship`` with a tick below ``before`` that the run's launcher holds: tick
    ``before − 1``'s as soon as it is there, else (after ``settle_s`` of asking) the newest older one;
    None when nobody answered within ``timeout_s`` (no launcher on the bus)."""
    selector = f"{root(run_id)}/{RESUME_KEY.format(ship=ship)}?before={before}"
    start = time.monotonic()
    best: ShipState | None = None
    while True:
        for reply in session.get(selector, timeout=1.0):
            ok = getattr(reply, "ok", None)
            if ok is None:
                continue
            st = decode(ShipState.KIND, ok.payload.to_bytes())
            if _tick(st.stamp, dt) < before and (best is None or st.stamp > best.stamp):
                best = st
        waited = time.monotonic() - start
        if best is not None and (_tick(best.stamp, dt) == before - 1 or waited >= settle_s):
            return best
        if waited >= timeout_s:
            return best
        time.sleep(0.05)


class StateKeeper:
    """The state keeper of a run that ``shipsync up`` does not launch (compose, services started by hand):
    it hears the ships' states on the bus, as the launcher does, and serves them to restarted plants through
    a :class:`StateCache`. The clock service runs one with ``--keep-states`` (docker-compose.yml does).

    States are decoded and checked by ``validator`` (a rejected state is never served) on the network
    thread: the cache locks what it shares."""

    def __init__(self, session: Any, run_id: str, dt: float, validator: Any = None) -> None:
        from shipsync.runtime.bus import Reader

        self.cache = StateCache(session, run_id, dt)
        self.reader = Reader(session, run_id, validator=validator, handler=self._on_state)
        for ship in SHIPS:
            self.reader.subscribe(f"state/{ship}")

    def _on_state(self, suffix: str, sample: Any) -> None:
        r = self.reader.decode(suffix, sample)
        if r.msg is not None:
            self.cache.add(r.msg)

    def close(self) -> None:
        self.reader.close()
        self.cache.close()
