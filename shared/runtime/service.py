"""The service loop: one stepped node, its Zenoh session, real time or lockstep, health at ``health_hz``.

Real time. Tick ``k`` of a run falls at wall time ``epoch + k·dt/speed``; every service agrees on
``epoch`` (``--start-at``, or the run's start tick on ``clock/tick``, or the header of any message it
receives, see :mod:`shipsync.runtime.bus`), so they agree on ``k`` and on sim time ``t_k = k·dt``. The
sensors and the helm step at ``epoch + k·dt/speed + phase``, an absolute deadline (no drift; phases
from :func:`default_phase_s`: sensors first, the helm after the supply ship's chain). A service fed
within the period (observer ← sensors, controller ← observer, plants ← controller/helm, :func:`same_period_inputs`)
instead wakes :func:`arm_lead_s` ahead of its phase and steps the moment the last of this tick's
inputs arrives, on the zenoh network thread, never before its phase: a measurement reaches the
thrusters after the hops' own delays, with no fixed slot per hop to wait out. If an input does not
come (:func:`input_wait_s`: at most 5 ms past the phase, less at high rates), the loop steps on what
is there. It measures the lateness of every wake-up (jitter), counts overruns (a step that ends
after the next tick's phase; missed ticks are stepped late, never skipped, so the dynamics keep their
time base), and on plants the latency from measurement (``origin_ns`` stamped by the sensor, carried by observer and
controller) to the moment the plant applies the thrust.

Lockstep (see :mod:`shipsync.runtime.lockstep`). The service waits for ``Tick k``, then for every ``(key, seq)``
of the tick's ``expect`` list on the keys it reads, steps on the messages put at ticks ``< k`` only
(later ones are held back), publishes, and acknowledges with the ``(key, seq)`` it put.

Either way the node sees, per input key, the latest decoded message; a payload that does not decode, is
not finite or fails the optional validator is counted as rejected and never reaches it.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import gc
import json
import math
import os
import queue
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from shipsync.config.cliargs import add_node_argument, nonneg
from shipsync.errors import UserError
from shipsync.nodes.graph import NODES, PRODUCERS, slot_of
from shipsync.runtime.bus import (
    AliveWatcher,
    BusOptions,
    Reader,
    Received,
    Validator,
    Writer,
    add_bus_arguments,
    bus_options,
    declare_alive,
    one_receive_thread,
    session_scope,
)
from shipsync.wire.contract import ACK, HEALTH, SHIPS, TICK, Ack, Health, ShipState, Tick, kind_for_suffix, prepare

if TYPE_CHECKING:
    from shipsync.nodes.registry import Node

CLOCKS: tuple[str, ...] = ("realtime", "lockstep")
ENV_PARENT = "SHIPSYNC_PARENT_PID"  # set by ``shipsync up``: exit when that process goes away


def module_argv(module: str) -> list[str]:
    """The command line that starts ``module`` (``shipsync.services.plant``) in this interpreter. ``-P``
    keeps the current directory off ``sys.path``, so a folder of the user's cannot shadow the package."""
    return [sys.executable, "-P", "-m", module]
_WAKE = ("", None)  # queue sentinel: re-check the stop flag


# From this period up (200 Hz and slower) the chain leaves room in the period: the helm steps after it,
# the wake-ups are staggered and warm the receive path. At shorter periods the hops come close enough
# together that the caches stay warm, the CPU is what is short, and the timing is as it was before:
# at 500 Hz the warm-ups tipped a slow host into falling behind for good.
ROOMY_PERIOD_S = 5e-3


def default_phase_s(service: str, period_s: float) -> float:
    """Offset of a service within the real-time period: sensors 0; the helm min(3 ms, 0.3 period) at
    periods of :data:`ROOMY_PERIOD_S` and longer, else min(0.5 ms, period/5). With room, the helm steps
    after the supply ship's chain (measurement → thrust takes 1.5–2.5 ms at 100 Hz on a 2-CPU VM)
    rather than in the middle of it, where its spin and step held a CPU that the observer's receive
    needed; only the main ship's plant waits for its command, well within :func:`input_wait_s`. A
    service fed within the period (observer, controller, plants) has phase 0: it steps as its inputs
    arrive, and never before the period starts."""
    if service not in NODES or NODES[service].role != "helm":
        return 0.0
    return min(3e-3, 0.3 * period_s) if period_s >= ROOMY_PERIOD_S else min(0.5e-3, period_s / 5.0)


def arm_lead_s(period_s: float, service: str = "observer") -> float:
    """How far ahead of its phase a service fed within the period wakes to wait for its inputs:
    L = min(1 ms, period/10); at periods of :data:`ROOMY_PERIOD_S` and longer L for the observer, ¾ L
    for the controller, ½ L for the plants. The wake-up falls while the machine is idle, not in the
    burst of the sensors' steps, and the step itself runs on the arrival of the last input. There the
    wake-up also warms the receive path (:meth:`ServiceLoop.warm`); staggered by place in the chain,
    those warm-ups do not queue behind one another on a small machine, and each falls nearer to its
    input."""
    lead = min(1e-3, period_s / 10.0)
    if period_s < ROOMY_PERIOD_S:
        return lead
    return lead * (1.0 - 0.25 * (max(1, slot_of(service)) - 1))


def input_wait_s(period_s: float) -> float:
    """The longest wait past its phase for this tick's same-period inputs: min(5 ms, period − 2 leads),
    so that it ends a lead before the next tick's wake-up (:func:`arm_lead_s`); then the service steps
    on what is there. At 500 Hz that is 1.6 ms, all but the last 0.4 ms of the period."""
    return min(5e-3, period_s - 2.0 * arm_lead_s(period_s))


def same_period_inputs(service: str, inputs: tuple[str, ...]) -> tuple[str, ...]:
    """Inputs produced earlier in the same real-time period (observer ← sensors, controller ← observer,
    plants ← controller/helm): at its phase a service waits briefly for this tick's message on them."""
    me = slot_of(service)
    return tuple(s for s in inputs if (p := PRODUCERS.get(s)) is not None and NODES[p].stepped and slot_of(p) < me)


@dataclass(frozen=True, slots=True)
class LoopOptions:
    clock: str = "realtime"
    tick_hz: float = 10.0
    last_tick: int = 100            # ticks k = 0 … last_tick (real time; lockstep stops on Tick.stop)
    health_every: int = 10          # ticks between Health messages
    speed: float = 1.0              # real time: sim seconds per wall second
    start_at: float | None = None   # real time: wall time (Unix s) of tick 0; None = from the bus
    phase_s: float | None = None    # None = default_phase_s
    stale_after_s: float = 1.0      # an input older than this (sim time) counts as stale
    tick_timeout_s: float = 30.0    # lockstep: longest wait for a tick's expected messages
    start_timeout_s: float = 0.0    # real time: longest wait for the start (0 = forever)
    stats_path: str | None = None   # write the whole run's statistics here as JSON at exit
    rt_priority: int = 0            # > 0: SCHED_FIFO priority for the process (needs privileges)
    spin_s: float = 0.0             # real time: stay awake (spinning) this long before each deadline
    sensor_every: int = 1           # sensor period in ticks (measurements are waited for on those ticks)
    fresh_wait_s: float | None = None  # real time: longest wait for this tick's input; None = default
    settle_s: float = 0.2           # lockstep: tick 0 waits this long after this service saw everyone alive

    @property
    def dt(self) -> float:
        return 1.0 / self.tick_hz


# --------------------------------------------------------------------------------------------
# statistics
# --------------------------------------------------------------------------------------------

def percentile(sorted_values: list[float], q: float) -> float:
    """Nearest-rank percentile of an already sorted list (0.0 when empty)."""
    if not sorted_values:
        return 0.0
    i = min(len(sorted_values) - 1, max(0, math.ceil(q / 100.0 * len(sorted_values)) - 1))
    return sorted_values[i]


MAX_MARKS = 10_000  # overrun times kept per run
MAX_SAMPLES = 100_000  # values kept per statistic of a run: a longer run keeps a systematic sample


class Samples:
    """A run's values of one statistic in bounded memory: past ``cap`` values it keeps every other one
    and from then on takes every other new one (every 2nd, 4th, … value: a systematic sample, whose
    percentiles stand for the run's), as the metrics series does; the count, sum and max stay exact."""

    __slots__ = ("cap", "max", "n", "stride", "total", "values")

    def __init__(self, cap: int = MAX_SAMPLES) -> None:
        self.cap = cap
        self.values: list[float] = []
        self.stride = 1
        self.n = 0
        self.total = 0.0
        self.max = 0.0

    def append(self, x: float) -> None:
        self.n += 1
        self.total += x
        if self.n == 1 or x > self.max:
            self.max = x
        if (self.n - 1) % self.stride:
            return
        v = self.values
        if len(v) >= self.cap:  # full: halve what is kept, and the rate of taking
            del v[1::2]
            self.stride *= 2
            if (self.n - 1) % self.stride:
                return
        v.append(x)

    def __len__(self) -> int:
        return self.n

    def sorted(self) -> list[float]:
        return sorted(self.values)


@dataclass
class Stats:
    """Jitter (wake lateness), overruns and latency: per health window and over the whole run."""

    lateness_ms: Samples = field(default_factory=Samples)
    latency_ms: Samples = field(default_factory=Samples)
    input_wait_ms: Samples = field(default_factory=Samples)
    window_lateness: list[float] = field(default_factory=list)
    window_latency: list[float] = field(default_factory=list)
    steps: int = 0
    overruns: int = 0
    warmups: int = 0
    overrun_at_ns: list[int] = field(default_factory=list)  # wall times (Unix ns), the first MAX_MARKS
    window_steps: int = 0
    window_start_ns: int = 0
    started_ns: int = 0

    def step(self, lateness_ms: float | None) -> None:
        self.steps += 1
        self.window_steps += 1
        if lateness_ms is not None:
            self.lateness_ms.append(lateness_ms)
            self.window_lateness.append(lateness_ms)

    def overrun(self) -> None:
        """A step that ended after the next deadline; when, so that stalls every process saw at once can
        be told from the loop's own (benchmarks.bench_bus matches them across services)."""
        self.overruns += 1
        if len(self.overrun_at_ns) < MAX_MARKS:
            self.overrun_at_ns.append(time.time_ns())

    def latency(self, ms: float) -> None:
        self.latency_ms.append(ms)
        self.window_latency.append(ms)

    def take_window(self, now_ns: int) -> tuple[float, list[float], list[float]]:
        span = (now_ns - self.window_start_ns) / 1e9 if self.window_start_ns else 0.0
        rate = self.window_steps / span if span > 0 else 0.0
        lat, late = sorted(self.window_latency), sorted(self.window_lateness)
        self.window_latency, self.window_lateness = [], []
        self.window_steps, self.window_start_ns = 0, now_ns
        return rate, late, lat

    def summary(self) -> dict[str, Any]:
        late, lat, wait = self.lateness_ms.sorted(), self.latency_ms.sorted(), self.input_wait_ms.sorted()
        return {
            "input_wait_p50_ms": percentile(wait, 50), "input_wait_p99_ms": percentile(wait, 99),
            "steps": self.steps, "overruns": self.overruns, "overrun_at_ns": self.overrun_at_ns,
            "warmups": self.warmups,
            "jitter_p50_ms": percentile(late, 50), "jitter_p99_ms": percentile(late, 99),
            "jitter_max_ms": self.lateness_ms.max,
            "latency_n": len(self.latency_ms), "latency_p50_ms": percentile(lat, 50),
            "latency_p99_ms": percentile(lat, 99), "latency_max_ms": self.latency_ms.max,
        }


# --------------------------------------------------------------------------------------------
# process plumbing
# --------------------------------------------------------------------------------------------

class StopFlag:
    """Set by SIGTERM/SIGINT (or by hand); wakes the loop through its event queue."""

    def __init__(self, events: queue.SimpleQueue[Any] | None = None) -> None:
        self._event = threading.Event()
        self.events = events
        self.signum: int | None = None

    def set(self, signum: int | None = None) -> None:
        self.signum = signum if self.signum is None else self.signum
        self._event.set()
        if self.events is not None:
            self.events.put(_WAKE)

    def __bool__(self) -> bool:
        return self._event.is_set()

    def wait(self, timeout: float) -> bool:
        return self._event.wait(timeout)


@contextlib.contextmanager
def stop_on_signals(stop: StopFlag) -> Iterator[StopFlag]:
    """Route SIGTERM and SIGINT to ``stop`` while inside (main thread only; elsewhere a no-op)."""
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return
    old = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}
    for s in old:
        signal.signal(s, lambda signum, _frame: stop.set(signum))
    try:
        yield stop
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def _libc() -> Any:
    try:
        return ctypes.CDLL(None, use_errno=True)
    except OSError:
        return None


def exit_with_parent() -> None:
    """When started by ``shipsync up`` (``$SHIPSYNC_PARENT_PID``), get SIGTERM if the launcher dies,
    so that a killed launcher never leaves orphans behind. Linux only; elsewhere a no-op."""
    want = os.environ.get(ENV_PARENT)
    libc = _libc()
    if not want or libc is None or not sys.platform.startswith("linux"):
        return
    libc.prctl(1, int(signal.SIGTERM), 0, 0, 0)  # PR_SET_PDEATHSIG
    if str(os.getppid()) != want:  # the launcher died before we asked
        os.kill(os.getpid(), signal.SIGTERM)


def tune_process(rt_priority: int = 0) -> None:
    """Tighter sleeps (1 µs timer slack instead of 50 µs), one zenoh receive thread
    (:func:`shipsync.runtime.bus.one_receive_thread`) and, if asked, SCHED_FIFO. Call before the zenoh session
    opens, so its threads are made that way."""
    libc = _libc()
    if libc is not None and sys.platform.startswith("linux"):
        libc.prctl(29, 1, 0, 0, 0)  # PR_SET_TIMERSLACK, 1 ns
    one_receive_thread()
    # a deadline wake-up needs the GIL, which a zenoh callback may hold: ask for it back after
    # 0.1 ms rather than the default 5 ms
    sys.setswitchinterval(1e-4)
    if rt_priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt_priority))
        except (PermissionError, AttributeError, OSError) as exc:
            raise UserError(f"--rt-priority {rt_priority}: {exc}") from None


# --------------------------------------------------------------------------------------------
# the loop
# --------------------------------------------------------------------------------------------

class ServiceLoop:
    """One node on the bus. Use :func:`run_service`; this class holds the state the two clocks share.

    Samples are handled on the zenoh network thread (decode, hold or apply, and in lockstep the step
    itself), under :attr:`lock`; the main thread sleeps, keeps the real-time deadlines and watches for
    signals and timeouts.
    """

    def __init__(self, node: Node, bus: BusOptions, opts: LoopOptions, stop: StopFlag,
                 log: Callable[[str], None], *, validator: Validator | None = None,
                 wrap_writer: Callable[[Writer], object] | None = None) -> None:
        self.node, self.bus, self.opts, self.stop, self.log = node, bus, opts, stop, log
        self.validator, self.wrap_writer = validator, wrap_writer
        self.service = node.service
        self.inputs = tuple(node.inputs)
        self.lockstep = opts.clock == "lockstep"
        self.dt = opts.dt
        self.lock = threading.RLock()
        self.arrival = threading.Condition(self.lock)  # real time: an input arrived
        self.done = threading.Event()
        self.error: BaseException | None = None
        self.inbox: dict[str, Any] = {}
        self.inbox_k: dict[str, int] = {}
        self.last_sample: dict[str, Any] = {}  # real time: the last accepted sample per input, to warm on
        self.stats = Stats()
        self.health_seq = 0
        self.reanchors_told = 0
        self.last_origin = 0
        self.is_plant = self.service.startswith("plant-")
        # real time
        self.k = 0
        self.epoch_ns = 0
        self.started = threading.Event()
        self.awaiting: list[str] = []  # inputs of tick ``k`` the loop waits for: the network thread steps k
        self.stepped_k = -1            # once they are all in
        self.not_before_ns = 0         # ... but not before this (monotonic): the tick's phase
        self.step_began_ns = 0         # when the last step of either thread began (end of the input wait)
        # lockstep
        self.ticks: dict[int, Tick] = {}
        self.held: list[Received] = []
        self.arrived: set[tuple[str, int, int]] = set()
        self.waiting: tuple[int, float, list[str]] | None = None  # tick, since (monotonic), missing
        self.seen_tick = False
        # lockstep: when this service saw each token appear (monotonic), and the end of tick 0's settling
        # (a timer steps tick 0 then)
        self.alive_since: dict[str, float] = {}
        self.settle_until: float | None = None
        self.rejoin_k = -1  # the tick a restarted service joined at
        # a plant that joins a run in progress resumes from its ship's last state (shipsync.runtime.resume):
        # the main thread fetches it (a query's replies come on the network thread) before the first step
        spec = NODES.get(self.service)
        self.resume_ship = spec.ship if spec is not None and spec.role == "plant" and hasattr(node, "resume") else None
        self.resume_k: int | None = None  # lockstep: the rejoin tick, while its state is being fetched
        self.session: Any = None
        self.alive: AliveWatcher | None = None
        self.reader: Reader
        self.writer: Writer

    def attach(self, session: Any) -> None:
        """Declare the subscriptions and the publisher side (before the liveliness token)."""
        self.session = session
        handler = self._on_lockstep if self.lockstep else self._on_realtime
        self.reader = Reader(session, self.bus.run_id, (*self.inputs, TICK), handler=handler,
                             validator=self.validator)
        self.writer = Writer(session, self.bus.run_id)
        if self.wrap_writer is not None:  # e.g. a fault-injection layer around the put path
            self.wrap_writer(self.writer)
        if self.lockstep:
            self.alive = AliveWatcher(session, self.bus.run_id, on_change=self._on_alive)

    def prepare(self) -> None:
        """Build the codecs of every message this service reads and puts (:func:`shipsync.wire.contract.prepare`):
        called once it is alive, in the settling before tick 0, where the CPU is idle."""
        suffixes = (*self.inputs, *self.node.outputs, TICK, ACK, HEALTH)
        prepare({kind_for_suffix(x) for x in suffixes})

    def detach(self) -> None:
        """Undeclare everything; a step in flight on the network thread finishes first."""
        self.done.set()
        self.reader.close()
        if self.alive is not None:
            self.alive.close()
        with self.lock:
            self.writer.close()

    # -- shared pieces -------------------------------------------------------------------------
    def _apply(self, r: Received, k_now: int) -> None:
        if r.msg is None:
            return
        self.inbox[r.suffix] = r.msg
        self.inbox_k[r.suffix] = r.k if r.k >= 0 else k_now

    def _take_back(self, batch: list[Received]) -> list[Received]:
        """What the validator withdrew (a conflict, see shipsync.engine.validate): out of ``batch`` if not
        applied yet, else the message before it back in the inbox (if known). Returns the rest of ``batch``."""
        take = getattr(self.validator, "take_withdrawn", None)
        for suffix, bad, before in take() if take is not None else ():
            batch = [r for r in batch if r.msg is not bad]
            if before is not None and self.inbox.get(suffix) is bad:
                self.inbox[suffix] = before
        return batch

    def _now_s(self) -> float:
        """Real time: this service's sim clock (from the wall clock and the run's epoch; the tick in hand
        before the epoch is known), by which the validator judges stamps."""
        t = self.k * self.dt
        if self.epoch_ns:
            t = max(t, (time.time_ns() - self.epoch_ns) * 1e-9 * self.opts.speed)
        return t

    def _step(self, k: int) -> None:
        """Step the node on the inbox and publish its outputs for tick ``k`` (lock held)."""
        applied_ns = time.time_ns()
        outs = self.node.step(k, self.inbox)
        t = k * self.dt
        w = self.writer
        w.begin_tick(t, k)
        for suffix, msg in outs:
            if (self.is_plant and not self.lockstep and isinstance(msg, ShipState)
                    and msg.origin_ns and msg.origin_ns != self.last_origin):
                # measurement → applied thrust, once per measurement behind the command
                self.last_origin = msg.origin_ns
                self.stats.latency((applied_ns - msg.origin_ns) / 1e6)
            w.publish(suffix, msg, t, k)
        if (k + 1) % self.opts.health_every == 0:
            self._health(k)

    def _stale(self, k: int) -> int:
        limit = self.opts.stale_after_s / self.dt
        return sum(1 for s in self.inputs if s not in self.inbox_k or k - self.inbox_k[s] > limit)

    def _health(self, k: int) -> None:
        rate, late, lat = self.stats.take_window(time.monotonic_ns())
        self.health_seq += 1
        r, w = self.reader, self.writer
        h = Health(
            stamp=k * self.dt, source=self.service, seq=self.health_seq, service=self.service,
            rate_hz=rate, jitter_p50_ms=percentile(late, 50), jitter_p99_ms=percentile(late, 99),
            jitter_max_ms=late[-1] if late else 0.0, overruns=self.stats.overruns,
            stale_inputs=self._stale(k), received=r.received, rejected=r.rejected,
            published=w.published, latency_p50_ms=percentile(lat, 50),
            latency_p99_ms=percentile(lat, 99),
            detail=getattr(self.node, "status", "") or self._reanchor_news() or r.last_reject,  # a node's alarm first
        )
        w.publish(HEALTH.format(service=self.service), h, k * self.dt, k)

    def _reanchor_news(self) -> str:
        """The validator's latest re-anchoring (a new reference position or publisher clock), if there was
        one since the last health message."""
        n = getattr(self.validator, "reanchored", 0)
        if n == self.reanchors_told:
            return ""
        self.reanchors_told = n
        return f"re-anchored ({n} so far): {self.validator.events[-1]}"  # type: ignore[union-attr]

    def _finish(self) -> None:
        s = self.stats.summary()
        wall = (time.monotonic_ns() - self.stats.started_ns) / 1e9 if self.stats.started_ns else 0.0
        s.update(service=self.service, clock=self.opts.clock, wall_s=wall,
                 rate_hz=s["steps"] / wall if wall > 0 else 0.0, received=self.reader.received,
                 rejected=self.reader.rejected, last_reject=self.reader.last_reject,
                 published=self.writer.published, rt_priority=self.opts.rt_priority,
                 spin_us=self.opts.spin_s * 1e6)
        line = (f"{self.service}: {s['steps']} steps in {wall:.2f} s, overruns {s['overruns']}, "
                f"rejected {s['rejected']}")
        summary = getattr(self.validator, "summary", None)
        if s["rejected"] and summary is not None:
            line += f" [{summary()}]"  # by reason, and any re-anchoring
        if not self.lockstep:
            line += (f", jitter p50/p99/max {s['jitter_p50_ms']:.3f}/{s['jitter_p99_ms']:.3f}/"
                     f"{s['jitter_max_ms']:.3f} ms")
        if s["latency_n"]:
            line += f", latency p50/p99 {s['latency_p50_ms']:.3f}/{s['latency_p99_ms']:.3f} ms"
        self.log(line)
        if self.opts.stats_path:
            with open(self.opts.stats_path, "w", encoding="utf-8") as f:
                json.dump(s, f, indent=1)

    # -- real time -----------------------------------------------------------------------------
    def _on_realtime(self, suffix: str, sample: Any) -> None:
        with self.lock:
            r = self.reader.decode(suffix, sample, self._now_s())
            if not self.epoch_ns and r.epoch_ns:
                self.epoch_ns = r.epoch_ns
                self.started.set()
            if suffix != TICK and r.msg is not None:
                self.last_sample[suffix] = sample
                self._apply(r, self.k)
                self._take_back([])
                k = self.k
                if (self.awaiting and all(self.inbox_k.get(s, -1) >= k for s in self.awaiting)
                        and time.monotonic_ns() >= self.not_before_ns):
                    # the last awaited input: step right here rather than wake the main thread to do it
                    # (one thread wake-up less per late hop, a tenth of a millisecond on a busy machine)
                    self.awaiting = []
                    try:
                        self._step_realtime(k)
                    except Exception as exc:  # handed to the loop, which re-raises it
                        self.error, self.stepped_k = exc, k
                self.arrival.notify_all()

    def warm(self) -> None:
        """Run the receive path once more on the last sample of each input, for the caches only.

        At 100 Hz every hop of the chain finds its code and data evicted by the other processes: a
        decode that takes 3 µs hot takes 45 µs then. Done at the wake-up, in the idle lead before the
        period, it is paid off the chain (:meth:`shipsync.runtime.bus.Reader.warm` counts and changes nothing).
        Only at periods of :data:`ROOMY_PERIOD_S` and longer."""
        with self.lock:
            for suffix, sample in self.last_sample.items():
                self.reader.warm(suffix, sample)
            self.stats.warmups += bool(self.last_sample)

    def _step_realtime(self, k: int) -> None:
        """Step tick ``k`` (lock held; main thread or network thread, whichever has the inputs first)."""
        self.k, self.step_began_ns = k, time.monotonic_ns()
        self._step(k)
        self.writer.take_puts()
        self.stepped_k = k

    def run_realtime(self) -> int:
        o = self.opts
        if o.start_at is not None:
            self.epoch_ns = int(o.start_at * 1e9)
        waited_from = time.monotonic()
        while not self.epoch_ns:  # the start tick, or any message that carries the run's epoch
            if self.stop:
                return 0
            if o.start_timeout_s and time.monotonic() - waited_from > o.start_timeout_s:
                raise UserError(f"no start of run {self.bus.run_id!r} seen on the bus within "
                                f"{o.start_timeout_s:g} s")
            self.started.wait(0.2)
        self.writer.epoch_ns = self.epoch_ns
        period_ns = round(self.dt / o.speed * 1e9)
        phase_s = default_phase_s(self.service, self.dt / o.speed) if o.phase_s is None else o.phase_s
        # deadlines on the monotonic clock, anchored once to the wall-clock epoch
        mono_epoch = self.epoch_ns - time.time_ns() + time.monotonic_ns() + round(phase_s * 1e9)
        behind = time.monotonic_ns() - mono_epoch
        # a little late (the start announcement was slow): catch up from tick 0; a service that joins a
        # run in progress (a restart) starts at the current tick instead
        k = 0 if behind < 1e9 else math.ceil(behind / period_ns)
        if k > 0 and self.resume_ship is not None:
            self._resume(k)
        # an input produced earlier in the period is waited for (briefly) so that a slow hop costs its
        # own delay, not a whole period; measurements only on the ticks the sensors sample
        fresh = same_period_inputs(self.service, self.inputs)
        wait_s = input_wait_s(period_ns / 1e9) if o.fresh_wait_s is None else o.fresh_wait_s
        wait_ns = round(wait_s * 1e9)
        # fed within the period: wake ahead of the phase and step on arrival; the spin is for the
        # services that step at their deadline (on the others it only takes a CPU from the chain)
        lead_ns = round(arm_lead_s(period_ns / 1e9, self.service) * 1e9) if fresh and wait_ns else 0
        spin_ns = 0 if lead_ns else round(o.spin_s * 1e9)
        warm = bool(lead_ns) and period_ns >= round(ROOMY_PERIOD_S * 1e9)
        every = max(1, o.sensor_every)
        stats, stop, arrival, inbox_k = self.stats, self.stop, self.arrival, self.inbox_k
        stats.started_ns = stats.window_start_ns = time.monotonic_ns()
        while k <= o.last_tick and not stop:
            phase_at = mono_epoch + k * period_ns  # the step: not before this
            deadline = phase_at - lead_ns          # the wake-up
            left = deadline - spin_ns - time.monotonic_ns()
            if left > 0 and stop.wait(left / 1e9):
                break
            while (woke := time.monotonic_ns()) < deadline:
                pass  # the last ``spin_ns`` spent awake: a sleep's wake-up is late by its own latency
            if warm:
                self.warm()
            with arrival:
                need = [s for s in fresh if k % every == 0 or not s.startswith("meas/")] if wait_ns else []
                until = phase_at + wait_ns if need else phase_at
                # the network thread steps when the last one is in (after the phase); the loop steps
                # if they were all in before the phase, when it comes, or when the wait runs out
                self.k, self.awaiting, self.not_before_ns = k, need, phase_at
                while self.stepped_k < k:
                    now = time.monotonic_ns()
                    ready = all(inbox_k.get(s, -1) >= k for s in need)
                    if now >= until or (ready and now >= phase_at):
                        break
                    arrival.wait(((phase_at if ready else until) - now) / 1e9)
                self.awaiting = []
                if self.error is not None:
                    raise self.error
                if self.stepped_k < k:
                    self._step_realtime(k)
                if need:
                    stats.input_wait_ms.append((self.step_began_ns - phase_at) / 1e6)
            stats.step((woke - deadline) / 1e6)
            if time.monotonic_ns() > phase_at + period_ns:  # past the next tick's phase
                stats.overrun()
            k += 1
        self._finish()
        return 0

    # -- lockstep ------------------------------------------------------------------------------
    def _on_lockstep(self, suffix: str, sample: Any) -> None:
        with self.lock:
            if self.done.is_set():
                return
            try:
                # the tick is this service's clock: judged by its header; the rest when it is stepped on
                r = self.reader.decode(suffix, sample, validate=suffix == TICK)
                if suffix == TICK:
                    if r.msg is not None and not self.seen_tick and r.msg.k > self.k:
                        # the first tick seen is past 0: a restarted service joining a run in progress
                        # (the clock re-puts the tick it waits on); it steps from there on what it gets
                        self.k = self.rejoin_k = r.msg.k
                        if self.resume_ship is not None:
                            self.resume_k = r.msg.k
                    if r.msg is not None:
                        self.seen_tick = True
                    if r.msg is not None and r.msg.k >= self.k:
                        self.ticks[r.msg.k] = r.msg
                else:
                    if r.seq >= 0:
                        self.arrived.add((suffix, r.seq, r.k))
                    self.held.append(r)
                self._advance()
            except Exception as exc:  # handed to the main thread, which re-raises it
                self.error = exc
                self.done.set()

    def _on_alive(self, service: str, up: bool) -> None:
        with self.lock:
            if up:
                self.alive_since[service] = time.monotonic()
            else:
                self.alive_since.pop(service, None)
        self._advance_off_sample()

    def _advance_off_sample(self) -> None:
        """Step what is ready when no sample came in (a token appeared, a settle ended)."""
        with self.lock:
            if self.done.is_set() or not self.ticks:
                return
            try:
                self._advance()
            except Exception as exc:  # handed to the main thread, which re-raises it
                self.error = exc
                self.done.set()

    def _advance(self) -> None:
        """Step every tick that is ready (lock held)."""
        while not self.done.is_set() and self.resume_k is None:
            tick = self.ticks.get(self.k)
            if tick is None:
                return
            if tick.stop:
                self.done.set()
                return
            missing = self._missing(tick)
            if missing:
                if self.waiting is None or self.waiting[0] != tick.k:
                    self.waiting = (tick.k, time.monotonic(), missing)
                else:
                    self.waiting = (tick.k, self.waiting[1], missing)
                return
            self.waiting = None
            k = tick.k
            del self.ticks[k]
            keep: list[Received] = []
            batch: list[Received] = []
            now_s = (k - 1) * self.dt  # by this service's clock: the tick it stepped last, as run_faulted
            for r in self.held:
                if r.k < k:
                    if r.k > self.rejoin_k or self.rejoin_k < 0:
                        batch.append(self.reader.screen(r, now_s))
                else:
                    keep.append(r)  # put at tick k by a faster service: not for this step
            for r in self._take_back(batch):
                self._apply(r, k)
            self.held = keep
            self.arrived = {a for a in self.arrived if a[2] >= k}
            self._step(k)
            self.stats.step(None)
            puts = self.writer.take_puts()
            self.writer.control(ACK.format(service=self.service),
                                Ack(k * self.dt, self.service, k, k, self.service, puts), k)
            self.k = k + 1

    def _missing(self, tick: Tick) -> list[str]:
        if self.rejoin_k >= 0 and tick.k <= self.rejoin_k + 1:
            # a restarted service subscribed while the others stepped tick rejoin_k: what they put up to
            # then may or may not have reached it, so it waits for none of it (and steps on none of it)
            return []
        out: list[str] = []
        prev = tick.k - 1
        alive = self.alive.alive if self.alive is not None else set()
        inputs = self.inputs
        tokens = False
        for e in tick.expect:
            if e.key.startswith("alive/"):
                tokens = True
                if e.key[6:] not in alive:
                    out.append(e.key)
            elif e.key in inputs and (e.key, e.seq, prev) not in self.arrived:
                out.append(f"{e.key}#{e.seq}")
        if tokens and not out:
            # zenoh routes data to a new subscriber a little after it reports the match: give the
            # subscriptions behind the tokens time to settle, counted from when this service saw the last
            # of them appear. The clock settled for as long before it put tick 0, so this wait is
            # usually over already (it used to start at tick 0's arrival: a second settling in a row)
            now = time.monotonic()
            seen = max(self.alive_since.get(e.key[6:], now) for e in tick.expect if e.key.startswith("alive/"))
            until = seen + self.opts.settle_s
            if now < until:
                out.append("settling")
                if until != self.settle_until:
                    # nothing else wakes up at its end: the main thread sleeps a fifth of a second
                    # between checks, which put up to 0.2 s on tick 0 (3 launches in 4)
                    timer = threading.Timer(until - now + 0.001, self._advance_off_sample)
                    timer.daemon = True
                    timer.start()
            self.settle_until = until if now < until else None
        return out

    def _resume(self, k: int) -> None:
        """A plant joining at tick ``k``: go on from its ship's newest state before ``k``. Started by
        ``shipsync up`` (whose launcher keeps the states) and no state to be had, that is an error, never a
        silent start from the scenario's initial state; started by hand or by compose (no launcher) the
        plant asks the bus all the same (the clock keeps the states with ``--keep-states``, as compose runs it)
        and, when nobody answers, starts from the initial state, as it always did there, and says so."""
        from shipsync.runtime.resume import fetch_state

        assert self.resume_ship is not None
        st = fetch_state(self.session, self.bus.run_id, self.resume_ship, k, self.dt)
        if st is None and os.environ.get(ENV_PARENT) is None:
            self.log(f"{self.service}: joining the run at tick {k} with no state keeper on the bus: starting "
                     "from the scenario's initial state")
            return
        if st is None:
            raise LockstepError(f"{self.service}: joining the run at tick {k}: no state of {self.resume_ship} "
                                f"to resume from (is the run's launcher, shipsync up, on the bus?)")
        self.node.resume(st, k)  # type: ignore[attr-defined]
        self.log(f"{self.service}: resumed at tick {k} from the state of tick {round(st.stamp / self.dt)} "
                 f"(seq {st.seq})")

    def run_lockstep(self) -> int:
        self.stats.started_ns = self.stats.window_start_ns = time.monotonic_ns()
        with self.lock:
            self._advance()  # a tick may have arrived before the main thread got here
        while not self.done.wait(0.05 if self.resume_ship is not None and not self.seen_tick else 0.2):
            if self.stop:
                break
            if self.resume_k is not None:
                self._resume(self.resume_k)
                with self.lock:
                    self.resume_k = None
                    self._advance()
            with self.lock:
                if self.waiting is not None:
                    self._advance()  # time-based conditions (settling) are not woken by a message
                w = self.waiting
            if w is not None and time.monotonic() - w[1] > self.opts.tick_timeout_s:
                raise LockstepError(f"{self.service}: tick {w[0]}: still missing {', '.join(w[2][:5])} "
                                    f"after {self.opts.tick_timeout_s:g} s")
        self.done.set()
        if self.error is not None:
            raise self.error
        self._finish()
        return 0


class LockstepError(RuntimeError):
    """The lockstep protocol cannot go on (a message that was acknowledged never arrived)."""


def run_service(node: Node, bus: BusOptions, opts: LoopOptions, *, stop: StopFlag | None = None,
                log: Callable[[str], None] | None = None, validator: Validator | None = None,
                wrap_writer: Callable[[Writer], object] | None = None) -> int:
    """Run ``node`` as a service until the run ends or ``stop`` is set; returns the exit code
    (0, or 128 + signal when a signal stopped it).

    ``validator`` screens every decoded input (see :class:`shipsync.runtime.bus.Reader`); ``wrap_writer`` gets
    the :class:`~shipsync.runtime.bus.Writer` before the first put, to wrap its ``put_path``."""
    if opts.clock not in CLOCKS:
        raise UserError(f"clock {opts.clock!r}: expected one of {', '.join(CLOCKS)}")
    say = log or (lambda line: print(line, file=sys.stderr, flush=True))
    tune_process(opts.rt_priority)
    stop = stop if stop is not None else StopFlag()
    loop = ServiceLoop(node, bus, opts, stop, say, validator=validator, wrap_writer=wrap_writer)
    with session_scope(bus, who=f"shipsync-{node.service}") as session:
        loop.attach(session)
        gc.freeze()  # everything built so far is permanent: keeps collections short in the loop
        token = declare_alive(session, bus.run_id, node.service)
        loop.prepare()
        try:
            with stop_on_signals(stop):
                code = loop.run_lockstep() if loop.lockstep else loop.run_realtime()
        finally:
            token.undeclare()
            loop.detach()
    # stopped by a signal: the shell convention 128 + signal, so a launcher can tell it from the end
    return 128 + stop.signum if code == 0 and stop.signum is not None else code


# --------------------------------------------------------------------------------------------
# command line shared by the services
# --------------------------------------------------------------------------------------------

def add_run_arguments(parser: argparse.ArgumentParser, *, default_clock: str = "realtime") -> None:
    """Arguments every stepped service (and the clock) takes, bus arguments included."""
    parser.add_argument("--scenario", default="paper", metavar="PATH",
                        help="scenario file (default: paper)")
    parser.add_argument("--clock", choices=CLOCKS, default=default_clock,
                        help=f"real time at the scenario's rates, or lockstep ticks (default {default_clock})")
    parser.add_argument("--duration", type=_positive, default=None, metavar="S",
                        help="sim seconds to run (default: the scenario's duration_s)")
    parser.add_argument("--seed", type=int, default=None, help="override the scenario's seed")
    g = parser.add_argument_group("real time")
    g.add_argument("--start-at", type=float, default=None, metavar="UNIX_S",
                   help="wall time of tick 0 (default: the run's start announced on the bus)")
    g.add_argument("--speed", type=_positive, default=1.0, metavar="X",
                   help="sim seconds per wall second (default 1)")
    g.add_argument("--phase-ms", type=float, default=None, metavar="MS",
                   help="offset within the period (default: by role: sensors 0, the helm after them; "
                        "the services fed within the period step as their inputs arrive, not before it)")
    g.add_argument("--rt-priority", type=int, default=0, metavar="N",
                   help="run with SCHED_FIFO priority N (needs privileges; default off)")
    g.add_argument("--spin-us", type=nonneg("microseconds"), default=0.0, metavar="US",
                   help="sleep until US µs before each deadline and spin the rest: wake-ups on time to "
                        "a few µs instead of the sleep's latency, for US µs of CPU a period; services "
                        "that step on an input's arrival do not spin (default 0)")
    parser.add_argument("--stats", default=None, metavar="FILE",
                        help="write the run's step/jitter/latency statistics to FILE as JSON at exit")
    from shipsync.engine.faults import add_fault_arguments

    add_node_argument(parser)
    add_fault_arguments(parser)
    add_bus_arguments(parser)


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (v > 0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"{text!r}: must be a finite number > 0")
    return v


def service_parser(description: str | None, prog: str) -> argparse.ArgumentParser:
    doc = (description or "").strip()
    first, _, rest = doc.partition("\n")
    return argparse.ArgumentParser(prog=prog, description=first, epilog=rest.strip() or None,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)


def loop_options(args: argparse.Namespace, sc: Any) -> LoopOptions:
    return LoopOptions(
        clock=args.clock, tick_hz=sc.tick_hz, last_tick=sc.steps,
        health_every=max(1, round(sc.tick_hz / sc.health_hz)), speed=args.speed, start_at=args.start_at,
        sensor_every=sc.sensor_every,
        phase_s=None if args.phase_ms is None else args.phase_ms / 1e3, stats_path=args.stats,
        rt_priority=args.rt_priority, spin_s=args.spin_us / 1e6,
    )


def quiet_math_threads() -> None:
    """One BLAS/OpenMP thread per process (set before numpy loads): the nodes do 3×3 algebra, and idle
    BLAS workers spinning on a small machine shared by ten processes only steal the CPU."""
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")


def serve(service: str, args: argparse.Namespace) -> int:
    """Load the scenario, build the service's node and run it; user errors → one line, exit 2."""
    from shipsync.config.scenario import load_scenario
    from shipsync.nodes.registry import build_node

    prog = f"shipsync-{service.split('-', 1)[0]}"
    exit_with_parent()
    quiet_math_threads()
    try:
        sc = load_scenario(args.scenario).with_overrides(duration_s=args.duration, seed=args.seed,
                                                         nodes=args.node)
        node = build_node(service, sc)
        # fault injection and input validation (shared/engine/faults.py, shared/engine/validate.py)
        from shipsync.engine.faults import crash_at, install, scenario_faults
        from shipsync.engine.validate import validator_for

        faults = scenario_faults(sc, getattr(args, "fault", ()))
        if getattr(args, "crash_at", None) is not None:
            node = crash_at(node, args.crash_at, sc.dt)
        return run_service(node, bus_options(args, service=service), loop_options(args, sc),
                           validator=validator_for(sc),
                           wrap_writer=lambda w: install(w, faults, seed=sc.seed, service=service, dt=sc.dt))
    except UserError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    except LockstepError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 1


def ship_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--ship", choices=SHIPS, required=True, help="which ship")

