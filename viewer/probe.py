"""Watch a Rerun gRPC server as a viewer does, and say when each row got there:
``python -m shipsync.viewer.probe rerun+http://127.0.0.1:9876/proxy --out arrivals.jsonl``.

The live view's latency, observed from outside the bridge: this process subscribes to the server's
``MessageProxyService/ReadMessages`` stream (the call the web and native viewers make), stamps every
message with the wall clock on arrival, decodes its Arrow payload and writes one JSON line per data
chunk: ``{"arrival_ns", "entity", "rows", "bytes", "sim_max_s", "sim_min_s", "wall_max_ns"}`` (``sim_*``
from the ``sim_time`` column, absent for static chunks; ``wall_max_ns`` the newest ``wall_time`` of the
chunk, which the live bridge stamps with each message's arrival at its subscriber: arrival minus it is
how far the bridge is behind). Joined with the run's MCAP, where ``publish_time`` is
the wall clock of each message's put (:func:`latencies`), that gives put → visible at the sink, per
row (``benchmarks/bench_live.py``, ``tests/test_live_latency.py``).

Only the protobuf wire format is read (no generated code): ``ReadMessagesResponse.log_msg`` (1) →
``LogMsg.arrow_msg`` (2) → ``ArrowMsg.compression`` (2), ``uncompressed_size`` (3), ``payload`` (5),
as in Rerun's ``sdk_comms.proto`` and ``log_msg.proto``. The payload is an Arrow IPC stream, LZ4 block
compressed when ``compression`` is 2.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any
from urllib.parse import urlparse

READ_MESSAGES = "/rerun.sdk_comms.v1alpha1.MessageProxyService/ReadMessages"
_LZ4 = 2


class ProbeError(RuntimeError):
    """The server cannot be read, or a message is not what the proto says."""


def _varint(buf: bytes, i: int) -> tuple[int, int]:
    shift = value = 0
    while True:
        if i >= len(buf):
            raise ProbeError("truncated varint")
        b = buf[i]
        i += 1
        value |= (b & 0x7F) << shift
        if b < 0x80:
            return value, i
        shift += 7


def fields(buf: bytes) -> Iterator[tuple[int, int | bytes]]:
    """(field number, value) of one protobuf message: an int for varints, bytes for length-delimited."""
    i = 0
    while i < len(buf):
        key, i = _varint(buf, i)
        number, wire = key >> 3, key & 7
        if wire == 0:
            v, i = _varint(buf, i)
            yield number, v
        elif wire == 2:
            n, i = _varint(buf, i)
            yield number, buf[i:i + n]
            i += n
        elif wire == 1:
            i += 8
        elif wire == 5:
            i += 4
        else:
            raise ProbeError(f"protobuf wire type {wire} is not used by these messages")


def _first(buf: bytes, number: int) -> Any:
    return next((v for n, v in fields(buf) if n == number), None)


@dataclass
class Arrival:
    arrival_ns: int
    entity: str
    rows: int
    bytes: int
    sim_min_s: float | None = None
    sim_max_s: float | None = None
    wall_max_ns: int | None = None

    def as_json(self) -> dict[str, Any]:
        return {k: v for k, v in self.__dict__.items() if v is not None}


def decode(response: bytes, arrival_ns: int, timeline: str = "sim_time", wall: str = "wall_time") -> Arrival | None:
    """One ``ReadMessagesResponse`` → its data chunk (None for store infos and blueprint commands)."""
    import pyarrow as pa

    log_msg = _first(response, 1)
    arrow_msg = _first(log_msg, 2) if isinstance(log_msg, bytes) else None
    if not isinstance(arrow_msg, bytes):
        return None
    compression, size, payload = 0, 0, b""
    for n, v in fields(arrow_msg):
        if n == 2 and isinstance(v, int):
            compression = v
        elif n == 3 and isinstance(v, int):
            size = v
        elif n == 5 and isinstance(v, bytes):
            payload = v
    if compression == _LZ4:
        import lz4.block

        payload = lz4.block.decompress(payload, uncompressed_size=size)
    table = pa.ipc.open_stream(payload).read_all()
    meta = {k.decode(): v.decode() for k, v in (table.schema.metadata or {}).items()}
    entity = next((v for k, v in meta.items() if k.endswith("entity_path")), "?")
    out = Arrival(arrival_ns, entity, table.num_rows, len(payload))
    if timeline in table.column_names and table.num_rows:
        t = table.column(timeline).cast(pa.int64()).to_numpy(zero_copy_only=False)
        out.sim_min_s, out.sim_max_s = float(t.min()) / 1e9, float(t.max()) / 1e9
    if wall in table.column_names and table.num_rows:
        out.wall_max_ns = int(table.column(wall).cast(pa.int64()).to_numpy(zero_copy_only=False).max())
    return out


def watch(url: str, sink: IO[str], *, stop: threading.Event | None = None, connect_timeout: float = 10.0) -> int:
    """Read ``url`` (``rerun+http://HOST:PORT/proxy``) until the server goes away or ``stop`` is set,
    writing one JSON line per data chunk to ``sink``. Returns the number of chunks."""
    import grpc  # type: ignore[import-untyped]  # grpcio: the dev extra (grpcio-tools pulls it in)

    u = urlparse(url)
    if u.scheme not in ("rerun+http", "rerun") or not u.hostname or not u.port:
        raise ProbeError(f"{url}: expected rerun+http://HOST:PORT/proxy")
    channel = grpc.insecure_channel(f"{u.hostname}:{u.port}", options=[("grpc.max_receive_message_length", -1)])
    try:
        grpc.channel_ready_future(channel).result(timeout=connect_timeout)
    except grpc.FutureTimeoutError:
        channel.close()
        raise ProbeError(f"{url}: no gRPC server within {connect_timeout:g} s") from None
    call = channel.unary_stream(READ_MESSAGES)(b"")  # raw bytes in and out: no generated stubs
    if stop is not None:
        threading.Thread(target=lambda: (stop.wait(), call.cancel()), daemon=True).start()
    n = 0
    try:
        for response in call:
            arrived = time.time_ns()
            a = decode(response, arrived)
            if a is not None:
                sink.write(json.dumps(a.as_json()) + "\n")
                n += 1
    except grpc.RpcError as exc:
        if exc.code() not in (grpc.StatusCode.CANCELLED, grpc.StatusCode.UNAVAILABLE):
            raise ProbeError(f"{url}: {exc.code().name}: {exc.details()}") from None
    finally:
        sink.flush()
        channel.close()
    return n


def read_arrivals(path: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def put_times(mcap: Path, suffixes: tuple[str, ...]) -> tuple[Any, Any]:
    """(sim stamps [s], wall clock of their put [ns]) of the messages on ``suffixes``, sorted by stamp:
    the logger records the sim time as ``log_time`` and the put's wall clock as ``publish_time``."""
    import numpy as np
    from shipsync.log.mcaplog import open_recording

    t, wall = [], []
    with open_recording(mcap) as rec:
        for m in rec.messages(suffixes=lambda s: s in suffixes):
            t.append(m.log_time_ns / 1e9)
            wall.append(m.publish_time_ns)
    order = np.argsort(t, kind="stable")
    return np.asarray(t)[order], np.asarray(wall, dtype=np.int64)[order]


def latencies(arrivals: list[dict[str, Any]], mcap: Path, entity: str = "/world/main/hull",
              suffix: str = "state/main") -> Any:
    """Put → arrival at the sink [s] of the newest row of every chunk of ``entity``, from the put of
    the message on ``suffix`` that row shows."""
    import numpy as np

    t, wall = put_times(mcap, (suffix,))
    if not len(t):
        raise ProbeError(f"{mcap}: no {suffix} messages")
    out = []
    for a in arrivals:
        if a["entity"] != entity or "sim_max_s" not in a:
            continue
        i = int(np.clip(np.searchsorted(t, a["sim_max_s"] - 1e-6), 0, len(t) - 1))
        out.append((a["arrival_ns"] - int(wall[i])) / 1e9)
    return np.asarray(out, dtype=np.float64)


def bridge_lags(arrivals: list[dict[str, Any]], prefix: str = "/world/") -> Any:
    """Arrival at the sink minus the bridge's receipt of the newest row [s], per chunk under ``prefix``."""
    import numpy as np

    return np.asarray([(a["arrival_ns"] - a["wall_max_ns"]) / 1e9 for a in arrivals
                       if "wall_max_ns" in a and a["entity"].startswith(prefix)], dtype=np.float64)


def cli(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m shipsync.viewer.probe", description=__doc__.splitlines()[0])
    p.add_argument("url", help="the server, rerun+http://HOST:PORT/proxy")
    p.add_argument("--out", type=Path, default=None, help="JSON lines here (default: stdout)")
    a = p.parse_args(argv)
    sink = a.out.open("w", encoding="utf-8") if a.out else sys.stdout
    stop = threading.Event()
    import signal

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        watch(a.url, sink, stop=stop)
    except ProbeError as exc:
        print(f"probe: error: {exc}", file=sys.stderr)
        return 2
    finally:
        if a.out:
            sink.close()
    return 0


if __name__ == "__main__":
    sys.exit(cli())
