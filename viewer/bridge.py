"""Viewer bridge: streams a live run into Rerun (``python -m shipsync.viewer.bridge``, ``shipsync-viewer``).

Subscribes: ``state/{main,supply}``, ``meas/{main,supply}``, ``est``, ``cmd/{main,supply}``, ``mode``,
``faults``, ``health/{service}`` of the run.
Publishes: ``health/viewer`` (1 Hz), liveliness ``alive/viewer`` (declared once the sink and the
subscriptions are up, so a clock started with ``--wait-for viewer`` loses nothing).

Sinks (``--viewer``): ``spawn`` the native viewer, ``web`` the web viewer served on 127.0.0.1 (its URL
is printed; with ``--connect-grpc URL``, a server already running, which ``shipsync up`` starts so that
it outlives the run), ``save`` ``DIR/run.rrd``, ``none`` (subscribe and count only). Spawn and web write
``DIR/run.rrd`` as well, so a watched run is always kept. Default: spawn where a display exists ($DISPLAY
or $WAYLAND_DISPLAY), else save.

Time: ``sim_time`` from the message stamps; ``wall_time`` is when the bridge received the data (sim
data is never placed by wall clock). The zenoh callbacks only queue; one thread decodes, maps with
:class:`shipsync.viewer.mapping.Mapper` (the same mapping as ``shipsync view``) and sends column-wise
(``send_columns``): row by row (``log``) costs about 0.1 ms a row (``benchmarks/bench_view.py``), and a
lockstep run far faster than real time would outrun it.

Chunks: a viewer pays per chunk, so rows wait in :class:`Columns`, one column set per entity, and each
entity goes out as one chunk when its oldest row has waited its hold: ``--batch-ms`` (default 250 ms)
for what moves on screen (map, errors, thrust, modes), three times that, at most 0.75 s, for the bus
health and drops, tens of entities that change once a sim second. A row reaches the viewer at most
the hold after it arrived, plus the time to send (``benchmarks/bench_live.py`` measures put → sink).
SIGINT/SIGTERM: stop subscribing, map what is queued, flush the .rrd, exit 0.
"""

from __future__ import annotations

import argparse
import contextlib
import queue
import sys
import time
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from shipsync.config.cliargs import port
from shipsync.errors import UserError
from shipsync.nodes.graph import SERVICES
from shipsync.runtime.bus import (
    TEARDOWN_S,
    BusOptions,
    Reader,
    Writer,
    add_bus_arguments,
    bounded,
    bus_options,
    declare_alive,
    open_session,
    teardown,
)
from shipsync.runtime.service import StopFlag, exit_with_parent, stop_on_signals
from shipsync.viewer.rr_out import MODES, Sink, ViewerError, default_mode, has_display
from shipsync.wire.contract import HEALTH, Health

if TYPE_CHECKING:
    import numpy as np

SERVICE = "viewer"
SUBSCRIBED: tuple[str, ...] = (
    "state/main", "state/supply", "meas/main", "meas/supply", "est", "cmd/main", "cmd/supply", "mode",
    *(f"faults/{s}" for s in SERVICES),  # each service puts its injected faults on faults/{service}
    *(HEALTH.format(service=s) for s in SERVICES),
)


@dataclass
class BridgeOptions:
    viewer: str = "save"
    out: Path = Path(".")
    scenario: Path | None = None
    web_port: int = 9090
    grpc_port: int = 9876
    spawn_port: int = 9876
    connect_grpc: str | None = None
    batch_ms: float = 250.0
    health_hz: float = 1.0
    rrd_name: str = "run.rrd"  # save mode; a restarted bridge (--segment N) saves run-N.rrd


SLOW_PREFIXES = ("/bus/",)  # entities held longer (health and drops: many of them, slow)


class Columns:
    """Rows waiting to be sent, per entity: :meth:`add` appends, :meth:`due` takes every entity whose
    oldest waiting row arrived at least its hold ago (all of them with ``flush_all``), concatenated
    into one :class:`~shipsync.viewer.mapping.Rows` per entity (one chunk)."""

    def __init__(self, hold_s: float, slow_hold_s: float) -> None:
        self.hold_s, self.slow_hold_s = hold_s, slow_hold_s
        self.waiting: dict[str, tuple[float, list[Any]]] = {}

    def add(self, rows: list[Any], now: float) -> None:
        for r in rows:
            if not len(r):
                continue
            self.waiting.setdefault(r.path, (now, []))[1].append(r)

    def due(self, now: float, *, flush_all: bool = False) -> list[Any]:
        out = []
        for path, (since, parts) in list(self.waiting.items()):
            hold = self.slow_hold_s if path.startswith(SLOW_PREFIXES) else self.hold_s
            if flush_all or now - since >= hold:
                del self.waiting[path]
                out.append(_concat(parts))
        return out

    def next_due(self) -> float | None:
        """When the next entity falls due (monotonic s), None when nothing waits."""
        return min((since + (self.slow_hold_s if p.startswith(SLOW_PREFIXES) else self.hold_s)
                    for p, (since, _) in self.waiting.items()), default=None)


def _concat(parts: list[Any]) -> Any:
    """Rows of one entity, several batches → one Rows (time order is the viewer's business: it sorts)."""
    import numpy as np

    first = parts[0]
    if len(parts) == 1:
        return first
    fields: dict[str, Any] = {}
    for k, v in first.fields.items():
        vs = [p.fields[k] for p in parts]
        if isinstance(v, list):
            fields[k] = [x for part in vs for x in part]
        else:
            fields[k] = np.concatenate([np.asarray(x) for x in vs])
    return type(first)(first.path, first.archetype, np.concatenate([p.t for p in parts]), fields, first.width)


@dataclass
class Counts:
    received: int = 0
    rejected: int = 0
    rows: int = 0
    batches: int = 0
    last_stamp: float = 0.0
    last_reject: str = ""


def _station(scenario: Path | None) -> Any:
    if scenario is None:
        return None
    from shipsync.config.scenario import load_scenario
    from shipsync.viewer.mapping import Station

    return Station.of(load_scenario(scenario))


class Bridge:
    """Received samples → Rerun. Separate from the zenoh session so it can be driven directly."""

    def __init__(self, rec: Any, station: Any, *, hold_s: float = 0.25, slow_hold_s: float = 0.75) -> None:
        from shipsync.viewer.mapping import Mapper

        self.rec = rec
        self.mapper = Mapper(station)
        self.counts = Counts()
        self.columns = Columns(hold_s, slow_hold_s)
        self._wall: list[tuple[float, int]] = []  # (sim stamp, arrival ns) of the rows waiting, for wall_time
        if rec is not None:
            from shipsync.viewer import rr_out

            rr_out.log_statics(rec, self.mapper.statics())

    def process(self, received: list[Any], *, now: float | None = None, flush_all: bool = False) -> int:
        """Map one batch of :class:`shipsync.runtime.bus.Received` (arrival order) and send every entity
        that is due (all of them with ``flush_all``). Returns rows sent."""
        self.map(received, time.monotonic() if now is None else now)
        return self.flush(now, flush_all=flush_all)

    def map(self, received: list[Any], now: float) -> None:
        """Map a batch that began arriving at ``now`` (monotonic s); its rows wait in :attr:`columns`."""
        by_key: dict[str, list[Any]] = defaultdict(list)
        stamps, arrivals = [], []
        for r in received:
            self.counts.received += 1
            if r.msg is None:
                self.counts.rejected += 1
                self.counts.last_reject = r.reason
                continue
            by_key[r.suffix].append(r.msg)
            stamps.append(r.msg.stamp)
            arrivals.append(r.arrival_ns)
        if not stamps:
            return
        self.counts.last_stamp = max(self.counts.last_stamp, max(stamps))
        self.counts.batches += 1
        if self.rec is None:
            return
        self._wall += zip(stamps, arrivals, strict=True)
        for suffix, msgs in by_key.items():
            self.columns.add(self.mapper.add(suffix, msgs), now)

    def flush(self, now: float | None = None, *, flush_all: bool = False) -> int:
        """Send every entity that is due, one chunk each. Returns rows sent."""
        if self.rec is None:
            return 0
        rows = self.columns.due(time.monotonic() if now is None else now, flush_all=flush_all)
        if not rows:
            return 0
        import numpy as np
        from shipsync.viewer import rr_out

        # wall_time of a row: when the data for that sim time arrived (interpolated over what arrived)
        pairs = sorted(self._wall)
        xs = np.fromiter((p[0] for p in pairs), dtype=np.float64, count=len(pairs))
        ys = np.fromiter((p[1] for p in pairs), dtype=np.float64, count=len(pairs))
        if not self.columns.waiting:
            self._wall = []
        elif len(self._wall) > 100_000:  # long holds never happen (≤ 1 s), but keep it bounded
            self._wall = self._wall[-50_000:]

        def wall_of(t: np.ndarray) -> np.ndarray:
            return np.interp(t, xs, ys).astype(np.int64)

        n = rr_out.send_rows(self.rec, rows, wall_of=wall_of)
        self.counts.rows += n
        return n


def _drain(reader: Reader, limit: int) -> list[Any]:
    out: list[Any] = []
    get = reader.events.get
    while len(out) < limit:
        try:
            item = get(block=False)
        except queue.Empty:
            break
        if item[1] is not None:  # StopFlag's wake-up is (suffix "", None)
            out.append(reader.decode(*item))
    return out


def _say(line: str) -> None:
    print(f"shipsync-viewer: {line}", file=sys.stderr, flush=True)


def main(bus: BusOptions, opts: BridgeOptions, *, stop: StopFlag | None = None,
         on_ready: Callable[[Sink], None] | None = None) -> int:
    """Stream run ``bus.run_id`` into the viewer sink until ``stop`` is set."""
    from shipsync.viewer import rr_out
    from shipsync.viewer.blueprint import build_blueprint

    if opts.viewer not in MODES:
        raise UserError(f"--viewer {opts.viewer!r}: expected one of {', '.join(MODES)}")
    rec, sink = None, Sink("none")
    stopper = stop if stop is not None else StopFlag()
    session = reader = writer = token = None
    try:
        # not a ``with`` block: the recording is finished before any zenoh teardown, which is bounded
        session = open_session(bus)
        reader = Reader(session, bus.run_id, SUBSCRIBED)
        stopper.events = reader.events
        writer = Writer(session, bus.run_id)
        # alive as soon as subscribed (what arrives from here on waits in the reader's queue): the rerun
        # import below is the longest start-up of any process, and the run need not wait for it
        token = declare_alive(session, bus.run_id, SERVICE)
        if opts.viewer != "none":
            rec = rr_out.new_recording(f"{bus.run_id}-{time.time_ns()}", name=f"shipsync {bus.run_id}")
            try:
                sink = rr_out.attach(rec, opts.viewer, build_blueprint(), out=opts.out / opts.rrd_name,
                                     web_port=opts.web_port, grpc_port=opts.grpc_port,
                                     spawn_port=opts.spawn_port, grpc_url=opts.connect_grpc,
                                     also_save=opts.out / "run.rrd" if opts.viewer in ("web", "spawn") else None)
            except (ViewerError, OSError) as exc:
                raise UserError(f"--viewer {opts.viewer}: {exc}") from None
        bridge = Bridge(rec, _station(opts.scenario), hold_s=opts.batch_ms / 1000.0,
                        slow_hold_s=min(0.75, 3 * opts.batch_ms / 1000.0))
        if on_ready is not None:
            on_ready(sink)
        try:
            _loop(bridge, reader, writer, stopper, opts)
        finally:
            # what arrived before the subscriptions went away is still shown
            if not bounded(reader.close, TEARDOWN_S, "subscribers"):
                _say(f"undeclaring the subscribers took over {TEARDOWN_S:g} s; showing what arrived")
            while batch := _drain(reader, 1 << 16):
                bridge.process(batch)
            bridge.flush(flush_all=True)
    finally:
        if rec is not None:
            # bounded: a viewer that stopped reading must not keep the bridge from exiting
            try:
                rec.flush(timeout_sec=10.0)
            except RuntimeError as exc:
                _say(f"warning: not everything reached the viewer: {exc}")
            rec.disconnect()
        sink.close()
        teardown(session, token, writer, say=_say)
    return 0


def _loop(bridge: Bridge, reader: Reader, writer: Writer, stop: StopFlag, opts: BridgeOptions) -> None:
    batch_s = opts.batch_ms / 1000.0
    period = 1.0 / opts.health_hz if opts.health_hz > 0 else float("inf")
    next_health = time.monotonic() + period
    seq, last_received, last_t = 0, 0, time.monotonic()
    while not stop:
        try:
            first = reader.events.get(timeout=min(batch_s, 0.1))
        except queue.Empty:
            first = None
        if first is not None and first[1] is not None:
            # collect for up to one batch window, then take whatever else is queued
            t_first = time.monotonic()  # the batch's rows have waited since about now
            deadline = t_first + batch_s
            items = [reader.decode(*first)]
            while not stop and (left := deadline - time.monotonic()) > 0:
                try:
                    item = reader.events.get(timeout=left)
                except queue.Empty:
                    break
                if item[1] is not None:
                    items.append(reader.decode(*item))
            items += _drain(reader, 1 << 16)
            bridge.map(items, t_first)
            bridge.flush()
        else:
            bridge.flush()  # quiet: what waits still goes out on time
        now = time.monotonic()
        if now >= next_health:
            next_health += period * max(1, int((now - next_health) / period) + 1)
            seq += 1
            c = bridge.counts
            rate = (c.received - last_received) / max(now - last_t, 1e-9)
            last_received, last_t = c.received, now
            h = Health(stamp=c.last_stamp, source=SERVICE, seq=seq, service=SERVICE, rate_hz=rate,
                       received=c.received, rejected=c.rejected, published=c.rows,
                       detail=f"queued={reader.events.qsize()} batches={c.batches} viewer={opts.viewer}")
            with contextlib.suppress(Exception):  # health is best effort; never stop viewing for it
                writer.publish(HEALTH.format(service=SERVICE), h, h.stamp, 0)



def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="shipsync-viewer", description=__doc__.splitlines()[0])
    p.add_argument("--viewer", choices=MODES, default=None,
                   help="spawn | web | save | none (default: spawn with a display, else save)")
    p.add_argument("--out", type=Path, default=Path("."), metavar="DIR", help="save mode: writes DIR/run.rrd")
    p.add_argument("--scenario", type=Path, default=None, metavar="PATH",
                   help="the run's scenario: gives the station (offset target), the true synchronization "
                        "and observer errors, and the estimated main ship hull")
    p.add_argument("--web-port", type=port, default=9090, help="web mode: HTTP port (default 9090)")
    p.add_argument("--grpc-port", type=port, default=9876, help="web mode: gRPC port (default 9876)")
    p.add_argument("--spawn-port", type=port, default=9876, help="spawn mode: native viewer port (default 9876)")
    p.add_argument("--connect-grpc", default=None, metavar="URL",
                   help="web mode: stream to this Rerun server (rerun+http://…/proxy) instead of starting one")
    p.add_argument("--batch-ms", type=float, default=250.0, metavar="MS",
                   help="longest a row of the map and the plots waits before it is sent to the viewer (default "
                        "250; the bus health waits 3×, at most 0.75 s): one chunk per entity each time, and a web "
                        "viewer pays per chunk")
    p.add_argument("--segment", type=int, default=0, metavar="N",
                   help="a restarted bridge: save DIR/run-N.rrd instead of DIR/run.rrd (default 0)")
    add_bus_arguments(p)
    return p


def cli(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not 1.0 <= args.batch_ms <= 1000.0:
        parser.error(f"--batch-ms {args.batch_ms}: must be within [1, 1000]")
    mode = args.viewer or default_mode()
    if mode == "spawn" and not has_display():
        print("shipsync-viewer: error: --viewer spawn: no display ($DISPLAY, $WAYLAND_DISPLAY) for the native "
              "viewer; use --viewer web or --viewer save", file=sys.stderr)
        return 2
    opts = BridgeOptions(viewer=mode, out=args.out, scenario=args.scenario, web_port=args.web_port,
                         grpc_port=args.grpc_port, spawn_port=args.spawn_port, connect_grpc=args.connect_grpc,
                         batch_ms=args.batch_ms, rrd_name="run.rrd" if args.segment <= 0 else f"run-{args.segment}.rrd")
    bus = bus_options(args, service=SERVICE)
    exit_with_parent()

    def ready(sink: Sink) -> None:
        where = {"web": f"web viewer at {sink.url or sink.grpc_url}", "save": f"saving to {sink.path}",
                 "spawn": "streaming to the native viewer", "none": "no viewer (counting only)"}[sink.mode]
        print(f"shipsync-viewer: run {bus.run_id}: {where}", file=sys.stderr, flush=True)

    stop = StopFlag()
    try:
        with stop_on_signals(stop):
            rc = main(bus, opts, stop=stop, on_ready=ready)
    except UserError as exc:
        print(f"shipsync-viewer: error: {exc}", file=sys.stderr)
        return 2
    if mode in ("save", "web", "spawn"):
        print(f"shipsync-viewer: wrote {opts.out / opts.rrd_name}; open it with: rerun {opts.out / opts.rrd_name}",
              file=sys.stderr, flush=True)
    return rc


if __name__ == "__main__":
    sys.exit(cli())

