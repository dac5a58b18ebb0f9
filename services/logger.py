"""Logger: records every message of a run into ``DIR/run.mcap`` (layout: :mod:`shipsync.log.mcaplog`).

Subscribes: ``shipsync/{run_id}/**`` — every key of the run, payload bytes recorded unchanged, with the
bus header's sequence number (audited per channel for gaps, duplicates and late arrivals).
Publishes: ``health/logger`` (1 Hz), liveliness ``alive/logger``.

Samples wait in zenoh's own FIFO (100k deep; when it is full zenoh pushes back on the publishers
rather than dropping); one thread takes them off and writes them at their sim time (``log_time``, the
stamp) with the wall-clock time it took them (``publish_time``), whatever the clock of the run. The open
chunk reaches the disk at least every ``--flush-ms`` (default 50 ms), so a killed logger loses at most
that much (``shipsync recover`` salvages the rest). SIGINT/SIGTERM: stop subscribing, drain the queue,
write the audit summary and the MCAP footer, exit 0. The file is finished before the zenoh session is
closed, and every zenoh teardown step is bounded (3 s), so a teardown that hangs inside zenoh costs at
most the messages still in flight, never the footer.
"""

from __future__ import annotations

import argparse
import contextlib
import signal
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from types import FrameType
from typing import Any

from shipsync.config.cliargs import foxglove_rate
from shipsync.errors import UserError
from shipsync.log import foxglove, mcaplog
from shipsync.runtime.bus import (
    HEADER,
    TEARDOWN_S,
    BusOptions,
    Writer,
    add_bus_arguments,
    bounded,
    bus_options,
    declare_alive,
    open_session,
    teardown,
)
from shipsync.wire.contract import HEALTH, Health, root

SERVICE = "logger"


class StopFlag:
    """Set by a signal handler (install it with ``signal.signal``) or by the caller; remembers why."""

    def __init__(self) -> None:
        self.event = threading.Event()
        self.reason = "clean"

    def __call__(self, signum: int, _frame: FrameType | None) -> None:
        self.reason = f"signal {signal.Signals(signum).name}"
        self.event.set()


def main(opts: BusOptions, out_dir: Path, *, scenario: Path | None = None, flush_ms: float = 50.0,
         health_hz: float = 1.0, stop: StopFlag | None = None,
         on_ready: Callable[[Path], None] | None = None, segment: int = 0,
         foxglove_hz: float = foxglove.TF_HZ) -> int:
    """Record the run ``opts.run_id`` into ``out_dir/run.mcap`` until ``stop`` is set; ``segment`` n > 0 (a
    restarted logger): into ``out_dir/run-n.mcap``, finishing segment n − 1 (killed) in place meanwhile.
    ``foxglove_hz``: the rate of the Foxglove display channels (0: none), hulls from the scenario's vessels
    (without a scenario, the paper vessel's)."""
    stopper = stop or StopFlag()
    text, name, seed, spath = "", "", 0, None
    display = foxglove.Display(tf_hz=foxglove_hz)
    if scenario is not None:
        from shipsync.config.scenario import load_scenario

        sc = load_scenario(scenario)
        text, name, seed, spath = sc.text, sc.name, sc.seed, sc.path
        display = foxglove.display_of(sc, foxglove_hz)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"--out {out_dir}: cannot create directory: {exc.strerror or exc}") from None
    path = mcaplog.segment_path(out_dir, segment)
    extra = {"segment": str(segment)}
    if segment > 0:
        extra["continues"] = mcaplog.segment_path(out_dir, segment - 1).name
    try:
        writer = mcaplog.RunWriter(path, run_id=opts.run_id, scenario_text=text, scenario_name=name, seed=seed,
                                   scenario_path=spath, writer="shipsync-logger", time_base="sim",
                                   flush_interval_s=flush_ms / 1000.0, extra_metadata=extra, display=display)
    except OSError as exc:
        raise UserError(f"{path}: cannot write: {exc.strerror or exc}") from None
    status = "clean"
    rec: _Recorder | None = None
    session = token = bus = None
    try:
        # not a ``with`` block: the file is finished before any zenoh teardown, which is bounded
        session = open_session(opts)
        import zenoh

        # A Rust-side FIFO, drained by one Python thread: a Python callback per sample would make
        # the network thread fight the writer for the GIL (several times slower).
        sub = session.declare_subscriber(root(opts.run_id) + "/**", zenoh.handlers.FifoChannel(QUEUE))
        token = declare_alive(session, opts.run_id, SERVICE)
        bus = Writer(session, opts.run_id)
        rec = _Recorder(writer, sub.handler, len(root(opts.run_id)) + 1)
        rec.start()
        if on_ready is not None:
            on_ready(path)
        if segment > 0:  # recording already: the salvage of the killed segment costs no downtime
            threading.Thread(target=_finish_previous, args=(mcaplog.segment_path(out_dir, segment - 1),),
                             name="logger-finish-previous", daemon=True).start()
        try:
            _housekeeping(rec, stopper.event, bus, health_hz, flush_ms / 1000.0)
        finally:
            drained = _stop_recording(sub, rec)
        if rec.error is not None:
            raise rec.error
        status = stopper.reason if drained else f"{stopper.reason}; {TEARDOWN_NOTE}"
    except BaseException as exc:
        status = f"error {type(exc).__name__}"
        raise
    finally:
        if rec is not None:
            with rec.lock:
                rec.stopped = True  # a recorder still blocked inside zenoh records nothing more
                writer.close(status)
        else:
            writer.close(status)
        teardown(session, token, bus, say=_say)
    return 0


TEARDOWN_NOTE = "zenoh teardown timed out; recorded up to then"


def _finish_previous(prev: Path) -> None:
    """The segment a killed logger left without its footer: finished in place (its complete messages)."""
    try:
        rep = mcaplog.finish_segment(prev)
    except (UserError, OSError) as exc:
        _say(f"could not finish the previous segment {prev}: {exc} (try `shipsync recover`)")
        return
    if rep is not None:
        _say(f"finished the previous segment {prev.name}: {rep.messages} messages salvaged ({rep.reason})")


def _say(line: str) -> None:
    print(f"shipsync-logger: {line}", file=sys.stderr, flush=True)


def _stop_recording(sub: Any, rec: _Recorder) -> bool:
    """Stop subscribing and let the recorder drain the queue; True when both finished in time."""
    ok = bounded(sub.undeclare, TEARDOWN_S, "undeclare")
    if ok:
        rec.join(TEARDOWN_S)  # drains what is queued, then sees the channel closed
    if not ok or rec.is_alive():
        _say(f"{TEARDOWN_NOTE} (subscriber undeclared: {ok}, queue drained: {not rec.is_alive()})")
        return False
    return True


QUEUE = 100_000  # samples buffered between the network and the writer before zenoh pushes back


class _Recorder(threading.Thread):
    """Takes samples off the subscriber's FIFO (blocking, GIL released) and records them."""

    def __init__(self, writer: mcaplog.RunWriter, handler: Any, prefix_len: int) -> None:
        super().__init__(name="logger-recorder", daemon=True)
        self.writer = writer
        self.handler = handler
        self.prefix_len = prefix_len
        self.lock = threading.Lock()
        self.error: BaseException | None = None
        self.stopped = False  # set under ``lock`` once the file is closed
        self._pending: Any = None  # taken off the queue but not yet recorded

    def run(self) -> None:
        import zenoh

        recv, try_recv = self.handler.recv, self.handler.try_recv
        record, lock, now_ns = self.writer.record, self.lock, time.time_ns
        n = self.prefix_len
        size = HEADER.size
        unpack = HEADER.unpack
        try:
            while True:
                sample, self._pending = self._pending, None
                if sample is None:
                    try:
                        sample = recv()
                    except zenoh.ZError:
                        return  # undeclared and drained
                with lock:
                    if self.stopped:
                        return
                    # take whatever else is already queued under one lock
                    for _ in range(1024):
                        seq = None
                        att = sample.attachment
                        if att is not None:
                            raw = att.to_bytes()
                            if len(raw) == size:
                                seq = unpack(raw)[0]
                        record(str(sample.key_expr)[n:], sample.payload.to_bytes(), now_ns(), seq)
                        try:
                            sample = try_recv()
                        except zenoh.ZError:  # closed: the next recv() ends the loop
                            sample = None
                        if sample is None:
                            break
                    else:
                        self._pending = sample
        except BaseException as exc:  # surfaced by main(); the file is still closed properly
            self.error = exc


def _housekeeping(rec: _Recorder, stop: threading.Event, bus: Writer, health_hz: float, flush_s: float) -> None:
    """Flush the open chunk when idle and publish health, until ``stop``."""
    writer = rec.writer
    period = 1.0 / health_hz if health_hz > 0 else float("inf")
    next_health = time.monotonic() + period
    seq = 0
    last_count, last_t = 0, time.monotonic()
    while not stop.wait(min(flush_s / 2, 0.02)):
        if not rec.is_alive():
            break
        with rec.lock:
            writer.tick()
        now = time.monotonic()
        if now < next_health:
            continue
        next_health += period * max(1, int((now - next_health) / period) + 1)
        seq += 1
        with rec.lock:
            received, undecodable, unknown = writer.received, writer.undecodable, writer.unknown_keys
            missing, stamp = writer.missing_total(), writer.last_stamp_ns / 1e9
        rate = (received - last_count) / max(now - last_t, 1e-9)
        last_count, last_t = received, now
        h = Health(stamp=stamp, source=SERVICE, seq=seq, service=SERVICE, rate_hz=rate, received=received,
                   rejected=undecodable, published=seq,
                   detail=f"unknown_keys={unknown} missing={missing}")
        import zenoh

        with contextlib.suppress(zenoh.ZError):  # health is best effort; never stop recording for it
            bus.publish(HEALTH.format(service=SERVICE), h, h.stamp, 0)


def cli(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="shipsync-logger", description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=None, metavar="DIR",
                        help="directory for run.mcap (default runs/RUN_ID)")
    parser.add_argument("--scenario", type=Path, default=None, metavar="FILE",
                        help="scenario of the run: its text, name and seed go into the metadata")
    parser.add_argument("--flush-ms", type=float, default=50.0, metavar="MS",
                        help="longest time a message waits in memory before it is on disk (default 50)")
    parser.add_argument("--health-hz", type=float, default=1.0, help="health message rate (default 1)")
    parser.add_argument("--segment", type=int, default=0, metavar="N",
                        help="a restarted logger: write DIR/run-N.mcap, continuing segment N-1 (default 0: "
                             "DIR/run.mcap)")
    parser.add_argument("--foxglove-hz", type=foxglove_rate, default=foxglove.TF_HZ, metavar="HZ",
                        help="ship transforms for Foxglove's 3D panel per second of sim time, on /foxglove/tf "
                             f"beside the hulls on /foxglove/scene (default {foxglove.TF_HZ:g}; 0: neither)")
    add_bus_arguments(parser)
    args = parser.parse_args(argv)
    if not 1.0 <= args.flush_ms <= 100.0:
        parser.error(f"--flush-ms {args.flush_ms}: must be within [1, 100]")
    from shipsync.runtime.service import exit_with_parent

    exit_with_parent()  # started by ``shipsync up``: a SIGTERM (and a finished file) if the launcher dies
    opts = bus_options(args, service=SERVICE)
    stop = StopFlag()
    signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGTERM, stop)

    def ready(path: Path) -> None:
        print(f"shipsync-logger: recording {root(opts.run_id)}/** into {path}", file=sys.stderr, flush=True)

    try:
        return main(opts, args.out or Path("runs") / opts.run_id, scenario=args.scenario,
                    flush_ms=args.flush_ms, health_hz=args.health_hz, stop=stop, on_ready=ready,
                    segment=max(0, args.segment), foxglove_hz=args.foxglove_hz)
    except UserError as exc:
        print(f"shipsync-logger: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(cli())
