"""The lockstep protocol, clock side, and the real-time start announcement.

Lockstep, per tick ``k``:

1. The clock puts ``Tick(k, expect)`` on ``clock/tick``. For ``k = 0``, ``expect`` holds one pseudo
   entry ``alive/{service}`` per service the clock waited for (stepped services and listeners such as the
   logger): a service steps tick 0 only once it sees all their liveliness tokens itself, which
   guarantees their subscriptions reached it and nothing it puts at tick 0 is lost. For ``k > 0``,
   ``expect`` is every ``(key, seq)`` the stepped services acknowledged for tick ``k-1``.
2. Each stepped service waits for the expected entries on the keys it reads (matched through the bus
   header, see :mod:`shipsync.runtime.bus`), steps on what was put at ticks ``< k``, publishes, and puts
   ``Ack(k, puts)`` on ``clock/ack/{service}``.
3. When every stepped service acknowledged ``k``, the clock moves on. After the last tick it puts
   ``Tick(stop=True)`` and every service ends.

One tick therefore costs a tick fan-out plus the slowest step plus an ack fan-in: about one bus round
trip plus the work. Data and acks travel on different links, which is why the expected list exists.

Real time has no clock process in the loop; the start master (the launcher, or ``shipsync-clock
--clock realtime``) waits for every service to be alive and announces the run's epoch, the wall time
of tick 0, with :func:`start_realtime`: at once, and again every few ms until a moment after tick 0.
A put made just after a subscriber appeared can be lost while zenoh settles the route; lockstep waits
that out (``settle_s``) because it may lose nothing, real time repeats the announcement instead, which
costs no start-up time. A service keeps the first epoch it sees (any message's bus header carries it).
Tick 0 falls ``start_delay_s`` = 0.15 s after everyone is alive: a session's open stops waiting for its
links to the peers gossip reports after 50 ms (:data:`shipsync.runtime.bus.SCOUTING_DELAY_MS`), and the links still
opening then keep every process busy for about 0.15 s; at 100 Hz a tick 0 within that time overran in
every service (1–4 overruns each, 10 s runs), one 0.15 s after everyone is alive in none.
"""

from __future__ import annotations

import contextlib
import sys
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

from shipsync.nodes.graph import STEPPED
from shipsync.runtime.bus import AliveWatcher, BusOptions, Reader, Writer, declare_alive, session_scope
from shipsync.runtime.service import LockstepError, Samples, StopFlag, percentile, stop_on_signals
from shipsync.wire.contract import ACK, HEALTH, TICK, Health, KeySeq, Tick, kind_for_suffix, prepare


@dataclass(frozen=True, slots=True)
class ClockOptions:
    last_tick: int                          # ticks 0 … last_tick, then stop
    dt: float
    stepped: tuple[str, ...] = STEPPED      # services that step and acknowledge
    wait_for: tuple[str, ...] = ()          # listeners that must be alive before tick 0
    alive_timeout_s: float = 60.0           # longest wait for everyone to be alive
    ack_timeout_s: float = 30.0             # longest wait for a tick's acknowledgements
    max_speed: float = 0.0                  # lockstep pacing, sim s per wall s (0 = as fast as it goes)
    health_every: int = 10
    start_delay_s: float = 0.15             # real time: epoch = when all are alive + this (see below)
    settle_s: float = 0.2                   # lockstep: after everyone is alive, before tick 0 (see below)
    announce_every_s: float = 0.01          # real time: the start announcement's repeat period …
    announce_after_s: float = 0.2           # … until this long after tick 0
    relevant: frozenset[str] | None = None  # keys stepped services read; other puts are not expected
    rejoin_timeout_s: float = 0.0           # > 0: a stepped service that goes away may come back (a
    #                                         restart) within this long; the clock re-puts its tick


def announce_start(writer: Writer, epoch_ns: int, source: str, seq: int = 0) -> None:
    """Real time: tell every service that tick 0 falls at wall time ``epoch_ns`` (see :mod:`shipsync.runtime.bus`)."""
    writer.epoch_ns = epoch_ns
    writer.control(TICK, Tick(0.0, source, seq, 0), 0)


def start_realtime(writer: Writer, opts: ClockOptions, stop: StopFlag, source: str = "clock") -> int:
    """Real time: announce tick 0 at ``start_delay_s`` from now, and the same epoch again every
    ``announce_every_s`` (next sequence number) until ``announce_after_s`` past it or ``stop``.
    Returns the epoch (Unix ns)."""
    epoch_ns = time.time_ns() + round(opts.start_delay_s * 1e9)
    until_ns = epoch_ns + round(opts.announce_after_s * 1e9)
    seq = 0
    while True:
        announce_start(writer, epoch_ns, source, seq)
        seq += 1
        if time.time_ns() >= until_ns or stop.wait(opts.announce_every_s):
            return epoch_ns


class Clock:
    """The lockstep master (``services/clock.py`` is its command-line shell).

    Acknowledgements are handled on the zenoh network thread: the last ack of tick ``k`` sends tick
    ``k+1`` right there, without a thread hop; the main thread paces (``max_speed``) and watches
    timeouts, liveliness and signals.
    """

    def __init__(self, bus: BusOptions, opts: ClockOptions, stop: StopFlag,
                 log: Callable[[str], None], *, keeper: Callable[[Any], Any] | None = None) -> None:
        self.bus, self.opts, self.stop, self.log = bus, opts, stop, log
        self.keeper = keeper  # keeper(session) -> something with close(): served while the clock runs
        self.periods_ms = Samples()  # bounded: a day-long run keeps a systematic sample
        self.lock = threading.Lock()
        self.done = threading.Event()
        self.due = threading.Event()  # paced runs: the main thread sends the next tick
        self.error: BaseException | None = None
        self.k = 0
        self.expect: list[KeySeq] = []
        self.pending: set[str] = set()
        self.puts: dict[str, list[KeySeq]] = {}
        self.sent_ns = 0
        self.window: list[float] = []
        self.window_start = 0.0
        self.health_seq = 0
        self.t_start = 0.0
        self.reader: Reader
        self.writer: Writer
        self.went_down: set[str] = set()  # stepped services whose liveliness token was lost

    def _kept(self, session: Any) -> contextlib.AbstractContextManager[Any]:
        """The keeper on ``session`` for the run (closed after it), or nothing."""
        return contextlib.closing(self.keeper(session)) if self.keeper is not None else contextlib.nullcontext()

    def _on_alive(self, service: str, up: bool) -> None:
        if not up:
            with self.lock:
                self.went_down.add(service)

    def _wait_alive(self, alive: AliveWatcher, want: Iterable[str]) -> None:
        missing = alive.wait_for(want, self.opts.alive_timeout_s, should_stop=lambda: bool(self.stop))
        if missing and not self.stop:
            raise LockstepError(f"clock: not alive after {self.opts.alive_timeout_s:g} s: "
                                f"{', '.join(sorted(missing))}")

    # -- network thread ------------------------------------------------------------------------
    def _on_ack(self, suffix: str, sample: Any) -> None:
        with self.lock:
            if self.done.is_set():
                return
            try:
                a = self.reader.decode(suffix, sample).msg
                if a is None or a.k != self.k or a.service not in self.pending:
                    return
                self.pending.discard(a.service)
                self.puts[a.service] = a.puts
                if not self.pending:
                    self._tick_done()
            except Exception as exc:  # handed to the main thread, which re-raises it
                self.error = exc
                self.done.set()

    def _tick_done(self) -> None:
        """Every stepped service acknowledged tick ``k`` (lock held)."""
        o = self.opts
        k = self.k
        period = (time.monotonic_ns() - self.sent_ns) / 1e6
        self.periods_ms.append(period)
        self.window.append(period)
        keep = o.relevant
        self.expect = [p for s in o.stepped for p in self.puts[s] if keep is None or p.key in keep]
        if (k + 1) % o.health_every == 0:
            self._health(k)
        self.k = k + 1
        if self.k > o.last_tick:
            self._send(Tick(self.k * o.dt, "clock", self.k, self.k, self.expect, stop=True))
            self.done.set()
        elif o.max_speed > 0:
            self.due.set()
        else:
            self._send(Tick(self.k * o.dt, "clock", self.k, self.k, self.expect))

    def _rejoin(self, k: int, pending: set[str], alive: AliveWatcher, away: dict[str, float],
                now: float) -> bool:
        """Restarts (``rejoin_timeout_s`` > 0): a pending service whose token went away is waited for;
        once it is back, tick ``k`` is put again for it (the others ignore a tick they are past).
        Returns True when it re-put the tick."""
        with self.lock:
            down, self.went_down = self.went_down, set()
        here = alive.snapshot()
        for s in sorted((down | (pending - here)) & pending):
            if s not in away:
                away[s] = now
                self.log(f"clock: tick {k}: {s} went away; waiting up to {self.opts.rejoin_timeout_s:g} s "
                         f"for it to rejoin")
        back = sorted(s for s in away if s in here and s not in down)
        for s in back:
            self.log(f"clock: tick {k}: {s} rejoined after {now - away.pop(s):.2f} s")
        late = [s for s, since in away.items() if now - since > self.opts.rejoin_timeout_s]
        if late:
            raise LockstepError(f"clock: tick {k}: {', '.join(late)} went away and did not rejoin within "
                                f"{self.opts.rejoin_timeout_s:g} s")
        if back:
            with self.lock:
                if self.k == k and not self.done.is_set():
                    o = self.opts
                    self.writer.control(TICK, Tick(k * o.dt, "clock", k, k, self.expect), k)
            return True
        return False

    def _send(self, tick: Tick) -> None:
        self.pending = set(self.opts.stepped)
        self.puts = {}
        self.sent_ns = time.monotonic_ns()
        self.writer.control(TICK, tick, tick.k)

    def _health(self, k: int) -> None:
        now = time.monotonic()
        wp = sorted(self.window)
        self.health_seq += 1
        t = k * self.opts.dt
        self.writer.publish(HEALTH.format(service="clock"), Health(
            t, "clock", self.health_seq, "clock", rate_hz=len(wp) / max(now - self.window_start, 1e-9),
            received=self.reader.received, rejected=self.reader.rejected, published=self.writer.published,
            latency_p50_ms=percentile(wp, 50), latency_p99_ms=percentile(wp, 99),
            detail="latency = tick round: tick put to last acknowledgement",
        ), t, k)
        self.writer.take_puts()
        self.window, self.window_start = [], now

    # -- main thread ---------------------------------------------------------------------------
    def run_lockstep(self) -> int:
        o = self.opts
        with session_scope(self.bus, who="shipsync-clock") as session, self._kept(session):
            self.reader = Reader(session, self.bus.run_id, (ACK.format(service="*"),), handler=self._on_ack)
            self.writer = Writer(session, self.bus.run_id, block=True)
            alive = AliveWatcher(session, self.bus.run_id, on_change=self._on_alive)
            token = declare_alive(session, self.bus.run_id, "clock")
            try:
                with stop_on_signals(self.stop):
                    everyone = tuple(dict.fromkeys((*o.stepped, *o.wait_for)))
                    self._wait_alive(alive, everyone)
                    # a subscription is matched a little before zenoh routes data to it: puts made within
                    # tens of ms after a subscriber appears can vanish, so let the routes settle first,
                    # and build the codecs meanwhile (the first tick would pay for them otherwise)
                    settled_at = time.monotonic() + o.settle_s
                    prepare(kind_for_suffix(s) for s in (TICK, ACK, HEALTH))
                    if self.stop or self.stop.wait(max(0.0, settled_at - time.monotonic())):
                        return 0
                    return self._ticks(alive, everyone)
            finally:
                self.done.set()
                token.undeclare()
                self.reader.close()
                alive.close()
                with self.lock:
                    self.writer.close()

    def _ticks(self, alive: AliveWatcher, everyone: tuple[str, ...]) -> int:
        o = self.opts
        self.t_start = self.window_start = time.monotonic()
        with self.lock:
            self._send(Tick(0.0, "clock", 0, 0, [KeySeq(f"alive/{s}", 0) for s in everyone]))
        last_k, last_progress = 0, time.monotonic()
        away: dict[str, float] = {}  # pending services gone, waiting to rejoin: since when
        while not self.done.is_set() and not self.stop:
            if self.due.wait(0.2) and not self.stop:
                self.due.clear()
                wait = self.t_start + self.k * o.dt / o.max_speed - time.monotonic()
                if wait > 0 and self.stop.wait(wait):
                    break
                with self.lock:
                    self._send(Tick(self.k * o.dt, "clock", self.k, self.k, self.expect))
            with self.lock:
                k, pending = self.k, set(self.pending)
            if self.error is not None:
                raise self.error
            now = time.monotonic()
            if k != last_k:
                last_k, last_progress = k, now
                continue
            if o.rejoin_timeout_s > 0:
                if self._rejoin(k, pending, alive, away, now):
                    last_progress = now
                if away:
                    continue
            gone = pending - alive.snapshot()
            if gone and not self.done.is_set():
                raise LockstepError(f"clock: tick {k}: {', '.join(sorted(gone))} went away "
                                    f"(liveliness token lost) before acknowledging")
            if now - last_progress > o.ack_timeout_s:
                raise LockstepError(f"clock: tick {k}: no acknowledgement from "
                                    f"{', '.join(sorted(pending))} within {o.ack_timeout_s:g} s")
        if self.error is not None:
            raise self.error
        wall = time.monotonic() - self.t_start
        p, n = self.periods_ms.sorted(), len(self.periods_ms)
        self.log(f"clock: {n} ticks in {wall:.2f} s ({n / wall if wall > 0 else 0:.0f} ticks/s), "
                 f"tick period p50/p99 {percentile(p, 50):.3f}/{percentile(p, 99):.3f} ms")
        return 0

    def run_realtime(self, duration_s: float, speed: float) -> int:
        """Start master for a real-time run: wait for everyone, announce the epoch, stay until the end."""
        o = self.opts
        with session_scope(self.bus, who="shipsync-clock") as session, self._kept(session):
            writer = Writer(session, self.bus.run_id)
            alive = AliveWatcher(session, self.bus.run_id)
            token = declare_alive(session, self.bus.run_id, "clock")
            try:
                with stop_on_signals(self.stop):
                    self._wait_alive(alive, tuple(dict.fromkeys((*o.stepped, *o.wait_for))))
                    if self.stop:
                        return 0
                    epoch_ns = start_realtime(writer, o, self.stop)
                    self.log(f"clock: real-time run starts at {epoch_ns / 1e9:.3f}")
                    self.stop.wait(max(0.0, (epoch_ns - time.time_ns()) / 1e9) + duration_s / speed + 0.5)
                    return 0
            finally:
                token.undeclare()
                alive.close()
                writer.close()


def default_log(line: str) -> None:
    print(line, file=sys.stderr, flush=True)
