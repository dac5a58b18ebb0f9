"""``shipsync replay RUN.mcap``: put a recording back on the bus.

Publishes: every selected recorded message under ``shipsync/{run_id}/{suffix}``, ``run_id`` fresh unless
``--run-id`` is given, payload bytes unchanged, with the bus header carrying the recorded sequence
number. Timing follows the recorded ``log_time`` (the sim time, :mod:`shipsync.log.mcaplog`) divided by
``--rate`` (0 = as fast as possible): ``--rate 2`` plays two sim seconds per wall second, whatever the
clock of the recorded run.

Selection: ``--start``/``--end`` are sim seconds (the run's own time: ``--start 10`` begins at sim
t = 10 s), both inclusive. A recording of the old layout (wall-clock log times, ``time_base = wall``)
is played on its wall timeline, ``--start``/``--end`` then counting from its first message;
``--topics``/``--exclude`` are regular expressions searched (``re.search``) in the key suffix
(``state/main``, ``clock/ack/observer`` …); a message is replayed when it matches ``--topics`` (or
there is none) and does not match ``--exclude``.

Keys, when stdin is a terminal: space pauses and resumes, ``q`` stops. A progress bar is drawn when
stderr is a terminal.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import select
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any

from shipsync.config.cliargs import add_node_argument, nonneg
from shipsync.errors import UserError
from shipsync.log import mcaplog


def _regex(text: str) -> re.Pattern[str]:
    try:
        return re.compile(text)
    except re.error as exc:
        raise argparse.ArgumentTypeError(f"invalid regular expression {text!r}: {exc}") from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from shipsync.runtime.bus import add_bus_arguments

    parser.add_argument("path", type=Path, metavar="RUN.mcap", help="recording to replay")
    add_node_argument(parser)
    parser.add_argument("--rate", type=nonneg("a rate", hint=" (0 = as fast as possible)"), default=1.0,
                        help="speed factor; 0 = as fast as possible (default 1)")
    parser.add_argument("--start", type=nonneg("a number of seconds"), default=None, metavar="S",
                        help="begin at sim time S seconds (inclusive)")
    parser.add_argument("--end", type=nonneg("a number of seconds"), default=None, metavar="S",
                        help="end at sim time S seconds (inclusive)")
    parser.add_argument("--loop", action="store_true", help="start over at the end, until interrupted")
    parser.add_argument("--topics", type=_regex, default=None, metavar="REGEX",
                        help="replay only key suffixes matching REGEX (re.search)")
    parser.add_argument("--exclude", type=_regex, default=None, metavar="REGEX",
                        help="leave out key suffixes matching REGEX (re.search)")
    parser.add_argument("--wait", type=nonneg("a number of seconds"), default=1.0, metavar="S",
                        help="wait up to S seconds for a subscriber before starting (default 1)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar even on a terminal")
    parser.add_argument("--no-keys", action="store_true", help="no keyboard control even on a terminal")
    parser.add_argument("--json", action="store_true", help="print the replay statistics as JSON on stdout")
    parser.add_argument("--rt-priority", type=int, default=0, metavar="N",
                        help="publish with SCHED_FIFO priority N: keeps --rate timing on a loaded machine "
                             "(needs privileges; default off)")
    parser.add_argument("--rerun", default=None, metavar="SERVICES",
                        help="regression replay: feed the recorded inputs to fresh SERVICES "
                             "(comma-separated: observer, controller, plant-main, plant-supply) in lockstep and "
                             "compare their outputs")
    parser.add_argument("--tolerance", type=nonneg(finite=False), default=None, metavar="X",
                        help="with --rerun: exit 1 when a field differs by more than X or a message is unmatched")
    parser.add_argument("--insecure", action="store_true",
                        help="with --rerun: an open meeting point for the fresh services instead of a router "
                             "with per-run credentials and access control (docs/DEPLOY.md)")
    add_bus_arguments(parser)
    parser.set_defaults(run_id=None)  # a fresh run id unless one is given


# --------------------------------------------------------------------------------------------
# selection and timing
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class Selection:
    start_s: float | None = None
    end_s: float | None = None
    topics: re.Pattern[str] | None = None
    exclude: re.Pattern[str] | None = None

    def wants(self, suffix: str) -> bool:
        if self.topics is not None and not self.topics.search(suffix):
            return False
        return not (self.exclude is not None and self.exclude.search(suffix))

    def window(self, rec: mcaplog.Recording) -> tuple[int, int]:
        """Absolute inclusive log-time window ``[lo, hi]`` in ns: log time is sim time (epoch 0), except in
        a recording of the old layout, whose wall-clock window counts from its first message."""
        base = rec.start_ns if rec.legacy_wall_time else 0
        lo = base + round(self.start_s * 1e9) if self.start_s is not None else rec.start_ns
        hi = base + round(self.end_s * 1e9) if self.end_s is not None else rec.end_ns
        return max(lo, rec.start_ns), hi


@dataclass
class ReplayStats:
    run_id: str = ""
    messages: int = 0
    loops: int = 0
    wall_s: float = 0.0
    span_s: float = 0.0
    rate: float = 1.0
    stopped: str = "end"
    lateness_ns: list[int] = field(default_factory=list, repr=False)

    def as_dict(self) -> dict[str, Any]:
        late = sorted(self.lateness_ns)

        def q(p: float) -> float:
            return late[min(len(late) - 1, int(p * len(late)))] / 1e6 if late else 0.0

        return {
            "run_id": self.run_id, "messages": self.messages, "loops": self.loops, "wall_s": self.wall_s,
            "span_s": self.span_s, "rate": self.rate, "stopped": self.stopped,
            "speed_x": self.span_s / self.wall_s if self.wall_s > 0 else 0.0,
            "lateness_ms": {"p50": q(0.5), "p99": q(0.99), "max": q(1.0)} if late else None,
        }


class Control:
    """Pause/resume/stop shared between the player, the keyboard and signal handlers."""

    def __init__(self) -> None:
        self.stop = threading.Event()
        self.reason = "end"
        self._running = threading.Event()
        self._running.set()

    @property
    def paused(self) -> bool:
        return not self._running.is_set()

    def toggle(self) -> None:
        if self._running.is_set():
            self._running.clear()
        else:
            self._running.set()

    def halt(self, reason: str) -> None:
        self.reason = reason
        self.stop.set()
        self._running.set()

    def wait_running(self) -> int:
        """Block while paused; returns the ns spent paused."""
        if self._running.is_set():
            return 0
        t0 = time.perf_counter_ns()
        while not self._running.wait(0.05):
            pass
        return time.perf_counter_ns() - t0


def play(rec: mcaplog.Recording, put: Callable[[int, int, bytes], None], *, rate: float,
         selection: Selection, loop: bool = False, control: Control | None = None,
         progress: Callable[[float], None] | None = None) -> ReplayStats:
    """Publish the selected messages through ``put(channel_id, seq, data)`` on the recorded timeline."""
    ctl = control or Control()
    stats = ReplayStats(rate=rate)
    lo, hi = selection.window(rec)
    clock = time.perf_counter_ns
    t_start = clock()
    last_progress = 0
    while not ctl.stop.is_set():
        base_lt: int | None = None
        wall0 = 0
        n = 0
        for cid, seq, data, lt, _pt in rec.ordered(suffixes=selection.wants, start_ns=lo, end_ns=hi):
            if base_lt is None:
                base_lt, wall0 = lt, clock()
            if rate > 0:
                if ctl.paused:
                    wall0 += ctl.wait_running()
                target = wall0 + int((lt - base_lt) / rate)
                wall0 += _wait_until(target, ctl)
                target = wall0 + int((lt - base_lt) / rate)
                if ctl.stop.is_set():
                    break
                put(cid, seq, data)
                stats.lateness_ns.append(clock() - target)
            else:
                put(cid, seq, data)
            n += 1
            if rate == 0 and n & 255:  # as fast as possible: look at the keyboard and the clock now and then
                continue
            if ctl.paused:
                wall0 += ctl.wait_running()
            if ctl.stop.is_set():
                break
            if progress is not None:
                now = clock()
                if now - last_progress > 100_000_000:
                    last_progress = now
                    progress((lt - lo) / 1e9)
        stats.messages += n
        if base_lt is not None:
            stats.span_s = max(stats.span_s, (lt - base_lt) / 1e9)
        stats.loops += 1
        if not loop or base_lt is None:
            break
    stats.wall_s = (clock() - t_start) / 1e9
    if ctl.stop.is_set():
        stats.stopped = ctl.reason
    return stats


SPIN_NS = 1_000_000  # time.sleep overshoots by up to ~1 ms; the rest is a spin


def _wait_until(target_ns: int, ctl: Control) -> int:
    """Sleep, then spin for the last millisecond, until ``target_ns``; returns ns spent paused."""
    clock = time.perf_counter_ns
    paused = 0
    while True:
        d = target_ns + paused - clock()
        if d <= 0 or ctl.stop.is_set():
            return paused
        if ctl.paused:
            paused += ctl.wait_running()
            continue
        if d > SPIN_NS:
            time.sleep(min(d - SPIN_NS, 50_000_000) / 1e9)


# --------------------------------------------------------------------------------------------
# terminal
# --------------------------------------------------------------------------------------------

class Keys:
    """Space pauses/resumes, ``q`` stops; only when stdin is a terminal (cbreak mode, restored on exit)."""

    def __init__(self, ctl: Control, enabled: bool) -> None:
        self.ctl = ctl
        self.enabled = enabled and sys.stdin.isatty()
        self._old: Any = None
        self._thread: threading.Thread | None = None
        self._done = threading.Event()

    def __enter__(self) -> Keys:
        if not self.enabled:
            return self
        import termios
        import tty

        fd = sys.stdin.fileno()
        self._old = termios.tcgetattr(fd)
        tty.setcbreak(fd)
        self._thread = threading.Thread(target=self._read, args=(fd,), daemon=True)
        self._thread.start()
        print("replay: space pauses/resumes, q stops", file=sys.stderr)
        return self

    def _read(self, fd: int) -> None:
        while not self._done.is_set() and not self.ctl.stop.is_set():
            ready, _, _ = select.select([fd], [], [], 0.1)
            if not ready:
                continue
            ch = os.read(fd, 1)
            if ch in (b" ", b"p"):
                self.ctl.toggle()
                print("replay: paused" if self.ctl.paused else "replay: resumed", file=sys.stderr)
            elif ch in (b"q", b"\x1b") or not ch:
                self.ctl.halt("quit")

    def __exit__(self, *_exc: object) -> None:
        self._done.set()
        if self._thread is not None:
            self._thread.join(1.0)
        if self._old is not None:
            import termios

            termios.tcsetattr(sys.stdin.fileno(), termios.TCSADRAIN, self._old)


@contextlib.contextmanager
def _progress_bar(enabled: bool, total_s: float) -> Iterator[Callable[[float], None] | None]:
    if not (enabled and sys.stderr.isatty()):
        yield None
        return
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    cols = (TextColumn("replay"), BarColumn(), TextColumn("{task.completed:.1f}/{task.total:.1f} s"),
            TimeElapsedColumn())
    with Progress(*cols, console=Console(stderr=True), transient=True) as prog:
        task = prog.add_task("replay", total=max(total_s, 1e-9))
        yield lambda t: prog.update(task, completed=min(t, total_s))


# --------------------------------------------------------------------------------------------
# command
# --------------------------------------------------------------------------------------------

def run(args: argparse.Namespace) -> int:
    selection = Selection(args.start, args.end, args.topics, args.exclude)
    if args.start is not None and args.end is not None and args.end < args.start:
        raise UserError(f"--end {args.end} is before --start {args.start}")
    if args.rerun is not None:
        return _regression(args, selection, _services(args.rerun))
    from shipsync.runtime.bus import HEADER, bus_options, open_session
    from shipsync.runtime.service import tune_process
    from shipsync.wire.contract import key

    tune_process(args.rt_priority)  # 1 µs timer slack (sleeps end when asked); SCHED_FIFO if asked
    if args.run_id is None:
        args.run_id = mcaplog.fresh_run_id("replay")
    opts = bus_options(args, service="replay")
    ctl = Control()

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        ctl.halt(f"signal {signal.Signals(signum).name}")

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        with mcaplog.open_recording(args.path) as rec:
            lo, hi = selection.window(rec)
            chans = {cid: c for cid, c in rec.channels.items() if cid in rec.channel_ids(selection.wants)}
            print(f"replay: {args.path} → {opts.run_id and 'shipsync/' + opts.run_id}/** "
                  f"({len(chans)} of {len(rec.channels)} channels, {max(0, hi - lo) / 1e9:.3f} s of recording, "
                  f"rate {args.rate:g}{', loop' if args.loop else ''})", file=sys.stderr, flush=True)
            with open_session(opts) as session:
                import zenoh

                # express (no batching) keeps the recorded timing; as fast as possible wants batching
                pubs = {cid: session.declare_publisher(key(opts.run_id, c.suffix),
                                                       congestion_control=zenoh.CongestionControl.BLOCK,
                                                       express=args.rate > 0)
                        for cid, c in chans.items()}
                _tell_how_to_watch(opts, args.rate)
                if not _wait_for_subscriber(list(pubs.values()), args.wait, ctl) and not ctl.stop.is_set():
                    print(f"replay: warning: no subscriber on shipsync/{opts.run_id}/** after {args.wait:g} s; "
                          "publishing anyway (nobody may see it)", file=sys.stderr, flush=True)
                pack = HEADER.pack

                def put(cid: int, seq: int, data: bytes) -> None:
                    pubs[cid].put(data, attachment=pack(seq, -1, 0))

                with Keys(ctl, not args.no_keys), _progress_bar(not args.no_progress, (hi - lo) / 1e9) as bar:
                    stats = play(rec, put, rate=args.rate, selection=selection, loop=args.loop, control=ctl,
                                 progress=bar)
                stats.run_id = opts.run_id
                time.sleep(0.2)  # let zenoh hand the tail to the network before the session closes
                for p in pubs.values():
                    p.undeclare()
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    d = stats.as_dict()
    late = d["lateness_ms"]
    print(f"replay: {stats.messages} messages in {stats.wall_s:.3f} s ({stats.stopped})"
          + (f", lateness p50 {late['p50']:.3f} ms p99 {late['p99']:.3f} ms" if late else ""),
          file=sys.stderr)
    if args.json:
        json.dump(d, sys.stdout)
        sys.stdout.write("\n")
    return 0


RERUNNABLE: tuple[str, ...] = ("observer", "controller", "plant-main", "plant-supply")


def _services(text: str) -> list[str]:
    names = [s.strip() for s in text.split(",") if s.strip()]
    unknown = [s for s in names if s not in RERUNNABLE]
    if not names or unknown:
        raise UserError(f"--rerun {text!r}: unknown service {', '.join(unknown) or '(none)'}; "
                        f"choose from {', '.join(RERUNNABLE)}")
    return names


def _regression(args: argparse.Namespace, selection: Selection, services: list[str]) -> int:
    """``--rerun``: see :class:`Regression`."""
    if any(v is not None for v in (args.start, args.end, args.topics, args.exclude)) or args.loop:
        raise UserError("--rerun replays the whole recording; --start, --end, --topics, --exclude and --loop "
                        "do not apply")
    import tempfile

    with mcaplog.open_recording(args.path) as rec, tempfile.TemporaryDirectory(prefix="shipsync-rerun-") as tmp:
        reg = Regression(rec, services, Path(tmp), args)
        report = reg.run()
    _print_regression(report, sys.stderr if args.json else sys.stdout)
    if args.json:
        json.dump(report, sys.stdout)
        sys.stdout.write("\n")
    worst = max((f["max_abs_diff"] for k in report["keys"].values() for f in k["fields"].values()), default=0.0)
    if args.tolerance is not None and (worst > args.tolerance or report["unmatched"]):
        return 1
    return 0


# fields that are not a function of the inputs: wall-clock latency probes and the message's own identity
_NOT_COMPARED = frozenset({"origin_ns", "source", "seq"})


def _diff(a: Any, b: Any) -> float:
    if isinstance(a, tuple):
        return max((_diff(x, y) for x, y in zip(a, b, strict=True)), default=0.0)
    if isinstance(a, float) and isinstance(b, float):
        if a == b or (a != a and b != b):  # equal, or both NaN
            return 0.0
        d = abs(a - b)
        return d if d == d else float("inf")
    if isinstance(a, int) and isinstance(b, int):  # ints and bools
        return float(abs(int(a) - int(b)))
    return 0.0 if a == b else 1.0  # strings, lists: equal or not


class Regression:
    """Regression replay: fresh service processes fed with a recording's inputs, in lockstep.

    The recorded inputs of the re-run services (those no re-run service produces: ``meas/*`` for the
    observer; ``est`` for the controller alone; ``cmd/*`` and the other ship's ``state/*`` for a plant) are
    put back at the tick they were put originally: exactly, from the recorded ``clock/ack/*`` when the
    recording is of a lockstep run; otherwise by the nodes' timing (a measurement is put one tick after
    the state it samples, every other message at the tick of its stamp; see ``shared/nodes/builtin.py``).
    This process is the lockstep clock and acknowledges its own puts like a stepped service. The fresh
    outputs are compared with the recorded ones message by message (matched by seq), field by field;
    identical code gives exactly 0.
    """

    SELF = "replay"

    def __init__(self, rec: mcaplog.Recording, services: list[str], tmp: Path, args: argparse.Namespace) -> None:
        from shipsync.fmi.names import published
        from shipsync.nodes.registry import build_node
        from shipsync.wire import contract as c

        self.rec, self.services, self.tmp, self.args = rec, services, tmp, args
        self.secured: Any = None  # the private run's router (shipsync.runtime.secure), unless --insecure
        self.sc, self.scenario_path = self._scenario()
        self.dt = self.sc.dt
        nodes = {s: build_node(s, self.sc) for s in services}
        produced = {o for n in nodes.values() for o in n.outputs}
        self.feed_keys = sorted({i for n in nodes.values() for i in n.inputs} - produced)
        # compared: a node's own outputs, not those for viewers and listeners only (pose/*, thrusters/*, refs/*)
        self.out_keys = sorted(published(tuple(produced)))
        have = {ch.suffix for ch in rec.channels.values()}
        lacking = [k for k in (*self.feed_keys, *self.out_keys) if k not in have]
        if lacking:
            raise UserError(f"{rec.path}: no {', '.join(lacking)} recorded; cannot re-run {', '.join(services)}")
        acked = self._ack_ticks()
        self.exact = acked is not None
        self.feed: dict[int, list[tuple[str, bytes, int]]] = {}
        self.recorded: dict[str, dict[int, Any]] = {k: {} for k in self.out_keys}
        last = 0
        for cid, seq, data, _lt, _pt in rec.ordered(suffixes=set(self.feed_keys) | set(self.out_keys)):
            ch = rec.channels[cid]
            try:
                msg = c.decode(ch.kind, data)
            except c.ContractError:
                continue  # a corrupted recording's bad payload: nothing to feed or compare
            if ch.suffix in self.recorded:
                self.recorded[ch.suffix][seq] = msg
                last = max(last, round(msg.stamp / self.dt))
                continue
            k = acked.get((ch.suffix, seq)) if acked is not None else None
            if k is None:
                k = round(msg.stamp / self.dt) + (1 if ch.suffix.startswith("meas/") else 0)
            self.feed.setdefault(k, []).append((ch.suffix, data, seq))
        self.last_tick = last

    def _scenario(self) -> tuple[Any, Path]:
        from shipsync.config.scenario import load_scenario

        run = self.rec.run
        text = self.rec.scenario_text
        if not text:
            raise UserError(f"{self.rec.path}: the recording carries no scenario; cannot re-run services")
        orig = Path(run.get("scenario_path", ""))
        if orig.is_file() and orig.read_text(encoding="utf-8") == text:
            path = orig  # the original file (it may include others by relative path)
        else:
            path = self.tmp / f"{run.get('scenario_name') or 'scenario'}.toml"
            path.write_text(text, encoding="utf-8")
        seed = int(run.get("seed", "0") or 0)
        return load_scenario(path).with_overrides(seed=seed, nodes=self.args.node), path

    def _ack_ticks(self) -> dict[tuple[str, int], int] | None:
        """``(key, seq) -> tick`` from the recorded acknowledgements of a lockstep run, if any."""
        from shipsync.wire import contract as c

        acks = {ch.suffix for ch in self.rec.channels.values() if ch.suffix.startswith("clock/ack/")}
        if not acks:
            return None
        out: dict[tuple[str, int], int] = {}
        for m in self.rec.messages(suffixes=acks):
            try:
                a = c.decode("Ack", m.data)
            except c.ContractError:
                continue
            for p in a.puts:
                out[(p.key, p.seq)] = a.k
        return out

    # -- the run -------------------------------------------------------------------------------
    def run(self) -> dict[str, Any]:
        import queue
        import socket

        from shipsync.runtime.bus import (
            AliveWatcher,
            BusOptions,
            Reader,
            Writer,
            bus_options,
            declare_alive,
            open_session,
        )
        from shipsync.wire.contract import ACK, TICK, KeySeq, Tick

        args = self.args
        run_id = args.run_id or mcaplog.fresh_run_id("rerun")
        if args.connect or args.listen or args.config:
            opts = bus_options(args, service=self.SELF)
            opts = BusOptions(run_id=run_id, mode=opts.mode, connect=opts.connect, listen=opts.listen,
                              config=opts.config, user=opts.user, password_file=opts.password_file)
            child_bus = opts.child_args()
        elif not args.insecure:
            # a private run as shipsync up makes it: the fresh services and this process log in to a router
            # of their own; this process may put the recorded inputs and the ticks, each service its outputs
            from shipsync.nodes.graph import NODES
            from shipsync.runtime.secure import SecureRun, grants

            self.secured = SecureRun(run_id, grants([NODES[s] for s in self.services],
                                                    extra={self.SELF: (*self.feed_keys, TICK)}))
            opts = self.secured.client(self.SELF)
            child_bus = self.secured.child_args()
        else:  # a private meeting point: the fresh services find this process and nobody else
            with socket.socket() as sock:
                sock.bind(("127.0.0.1", 0))
                port = sock.getsockname()[1]
            hub = f"tcp/127.0.0.1:{port}"
            opts = BusOptions(run_id=run_id, listen=(hub,))
            child_bus = ["--run-id", run_id, "--connect", hub]
        print(f"replay --rerun {','.join(self.services)}: {self.rec.path} ticks 0…{self.last_tick} as run "
              f"{run_id} ({'ticks from the recorded acknowledgements' if self.exact else 'ticks from the stamps'})",
              file=sys.stderr, flush=True)
        acks: queue.SimpleQueue[Any] = queue.SimpleQueue()
        with self.secured or contextlib.nullcontext(), open_session(opts) as session:
            ack_reader = Reader(session, run_id, (ACK.format(service="*"),),
                                handler=lambda suffix, sample: acks.put((suffix, sample)))
            out_reader = Reader(session, run_id, self.out_keys)
            writer = Writer(session, run_id, block=True)
            alive = AliveWatcher(session, run_id)
            token = declare_alive(session, run_id, self.SELF)
            children = self._start(child_bus)
            try:
                missing = alive.wait_for(self.services, 60.0, should_stop=lambda: self._dead(children) is not None)
                dead = self._dead(children)
                if dead or missing:
                    raise UserError(f"--rerun: {dead or ', '.join(sorted(missing))} did not come up"
                                    f"{self._tail(children)}")
                expect: list[KeySeq] = [KeySeq(f"alive/{s}", 0) for s in (*self.services, self.SELF)]
                t0 = time.perf_counter()
                for k in range(self.last_tick + 1):
                    for suffix, data, seq in self.feed.get(k, ()):
                        writer.raw_put(suffix, data, seq, k * self.dt, k)
                    mine = writer.take_puts()
                    t = Tick(k * self.dt, "clock", k, k, expect)  # this process is the run's clock

                    def send(t: Tick = t) -> None:
                        writer.control(TICK, t, t.k)

                    send()
                    expect = mine + self._acks(acks, ack_reader, k, children, send)
                writer.control(TICK, Tick((self.last_tick + 1) * self.dt, "clock", self.last_tick + 1,
                                          self.last_tick + 1, expect, stop=True), self.last_tick + 1)
                wall = time.perf_counter() - t0
                fresh = self._collect(out_reader)
            finally:
                token.undeclare()
                ack_reader.close()
                out_reader.close()
                alive.close()
                writer.close()
                self._stop(children)
        return self._compare(fresh, run_id, wall)

    def _start(self, child_bus: list[str]) -> dict[str, subprocess.Popen[str]]:
        from shipsync.nodes.graph import NODES
        from shipsync.runtime.service import ENV_PARENT, module_argv

        env = dict(os.environ, PYTHONUNBUFFERED="1", **{ENV_PARENT: str(os.getpid())})
        if self.secured is not None:
            self.secured.child_env(env)
        duration = (self.last_tick + 1) * self.dt
        out: dict[str, subprocess.Popen[str]] = {}
        for s in self.services:
            argv = [*module_argv(NODES[s].module), *NODES[s].args, "--clock", "lockstep", "--scenario",
                    str(self.scenario_path), "--seed", str(self.sc.seed), "--duration", repr(duration), *child_bus,
                    *(f"--node={n}" for n in self.args.node)]
            log = (self.tmp / f"{s}.log").open("w", encoding="utf-8")
            out[s] = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, text=True, env=env)
        return out

    def _dead(self, children: dict[str, subprocess.Popen[str]]) -> str | None:
        for name, p in children.items():
            if p.poll() is not None:
                return f"{name} (exit {p.returncode})"
        return None

    def _tail(self, children: dict[str, subprocess.Popen[str]]) -> str:
        parts = []
        for name in children:
            lines = (self.tmp / f"{name}.log").read_text(encoding="utf-8", errors="replace").strip().splitlines()
            if lines:
                parts.append(f"{name}: {lines[-1]}")
        return ("; " + "; ".join(parts)) if parts else ""

    def _acks(self, acks: Any, reader: Any, k: int, children: dict[str, subprocess.Popen[str]],
              tick: Callable[[], None]) -> list[Any]:
        import queue

        pending = set(self.services)
        puts: list[Any] = []
        deadline = time.monotonic() + 30.0
        resend = time.monotonic() + 1.0
        while pending:
            try:
                suffix, sample = acks.get(timeout=0.2)
            except queue.Empty:
                dead = self._dead(children)
                if dead:
                    raise UserError(f"--rerun: {dead} died at tick {k}{self._tail(children)}") from None
                if time.monotonic() > deadline:
                    raise UserError(f"--rerun: tick {k}: no acknowledgement from {', '.join(sorted(pending))} "
                                    f"within 30 s{self._tail(children)}") from None
                if time.monotonic() > resend:  # a tick lost on the way (a late subscription) is put again
                    resend = time.monotonic() + 1.0
                    tick()
                continue
            a = reader.decode(suffix, sample).msg
            if a is not None and a.k == k and a.service in pending:
                pending.discard(a.service)
                puts += a.puts
        return puts

    def _collect(self, reader: Any) -> dict[str, dict[int, Any]]:
        """The fresh outputs, once every acknowledged one has arrived (data and acks use different links)."""
        import queue

        want = {k: {s for s in self.recorded[k]} for k in self.out_keys}
        got: dict[str, dict[int, Any]] = {k: {} for k in self.out_keys}
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            try:
                suffix, sample = reader.events.get(timeout=0.1)
            except queue.Empty:
                if all(want[k] <= set(got[k]) for k in want):
                    break
                continue
            r = reader.decode(suffix, sample)
            if r.msg is not None:
                got[suffix][r.msg.seq] = r.msg
        return got

    def _stop(self, children: dict[str, subprocess.Popen[str]]) -> None:
        deadline = time.monotonic() + 10.0
        for p in children.values():
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.wait(max(0.1, deadline - time.monotonic()))
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(5)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()

    def _compare(self, fresh: dict[str, dict[int, Any]], run_id: str, wall: float) -> dict[str, Any]:
        from dataclasses import fields

        keys: dict[str, Any] = {}
        unmatched = 0
        for key in self.out_keys:
            rec, new = self.recorded[key], fresh[key]
            both = sorted(set(rec) & set(new))
            per: dict[str, dict[str, Any]] = {}
            for seq in both:
                a, b = rec[seq], new[seq]
                for f in fields(a):
                    if f.name in _NOT_COMPARED:
                        continue
                    d = _diff(getattr(a, f.name), getattr(b, f.name))
                    cur = per.setdefault(f.name, {"max_abs_diff": 0.0, "at_seq": None})
                    if d > cur["max_abs_diff"]:
                        cur["max_abs_diff"], cur["at_seq"] = d, seq
            only_rec, only_new = len(set(rec) - set(new)), len(set(new) - set(rec))
            unmatched += only_rec + only_new
            keys[key] = {"compared": len(both), "only_recorded": only_rec, "only_fresh": only_new,
                         "fields": {n: {"max_abs_diff": v["max_abs_diff"], "at_seq": v["at_seq"]}
                                    for n, v in per.items()}}
        return {"recording": str(self.rec.path), "services": self.services, "run_id": run_id,
                "ticks": self.last_tick + 1, "exact_ticks": self.exact, "wall_s": wall, "fed": self.feed_keys,
                "keys": keys, "unmatched": unmatched}


def _print_regression(r: dict[str, Any], to: Any) -> None:
    def p(line: str) -> None:
        print(line, file=to)

    p(f"re-ran {', '.join(r['services'])} on {r['recording']}: {r['ticks']} ticks in {r['wall_s']:.2f} s, "
      f"fed {', '.join(r['fed'])}")
    for key, k in r["keys"].items():
        extra = ""
        if k["only_recorded"] or k["only_fresh"]:
            extra = f" ({k['only_recorded']} only recorded, {k['only_fresh']} only fresh)"
        p(f"{key}: {k['compared']} messages compared{extra}")
        for name, f in k["fields"].items():
            where = f"  (seq {f['at_seq']})" if f["at_seq"] is not None else ""
            p(f"  {name:<16} max |Δ| = {f['max_abs_diff']:.6g}{where}")


def _tell_how_to_watch(opts: Any, rate: float) -> None:
    """The run id, and the viewer command that shows it (printed before publishing starts)."""
    import shlex

    print(f"replay: run id {opts.run_id}; watch it live with: shipsync-viewer {shlex.join(opts.child_args())} "
          "--viewer web" + ("" if rate > 0 else " (started first: --rate 0 is over in moments)"),
          file=sys.stderr, flush=True)


def _wait_for_subscriber(pubs: list[Any], timeout: float, ctl: Control) -> bool:
    """True once a subscriber matches one of ``pubs``; False after ``timeout`` (or a stop)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and not ctl.stop.is_set():
        if any(p.matching_status for p in pubs):
            # the subscriber is known; give the rest of its declarations a moment to arrive
            time.sleep(0.05)
            return True
        time.sleep(0.01)
    return any(p.matching_status for p in pubs)
