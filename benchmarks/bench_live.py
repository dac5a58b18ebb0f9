"""The live view keeps up: ``shipsync up --viewer web`` watched from outside, put → visible.

``python -m benchmarks.bench_live [--speeds 10,1] [--duration S] [--browser] [--quick]`` prints one JSON object.

For each speed, one real-time run of the paper scenario (``shipsync up paper --speed X --viewer web``,
every service its own process on the secured Zenoh bus) with :mod:`shipsync.viewer.probe` subscribed
to the launcher's Rerun gRPC server the way a viewer is. Measured:

- **sink latency**: for every chunk of ``/world/main/hull`` the probe receives, its arrival (wall
  clock) minus the put of the ``state/main`` message its newest row shows (the logger's
  ``publish_time`` of that stamp, within a millisecond of the put): p50 / p99 / max. Target < 1 s.
- **ingest vs bus**: the messages the bridge received per second (its own ``health/viewer``) against
  the messages put on the keys it subscribes to (counted in the MCAP), and whether it received all.
- **bridge lag**: for every data chunk, its arrival at the sink minus the bridge's receipt of its
  newest row (the ``wall_time`` the bridge stamps): how far the bridge itself is behind.
- **chunks**: data chunks per second at the sink (by top-level entity), and rows per chunk.
- with ``--browser``: headless Chromium on the web viewer, polling the viewer's own state once a
  second; latency = now − put of the newest sim time the viewer has. Rendering in software on the
  same cores, this loads the machine it measures.

The whole paper run (1500 s) at ``--speed 10`` takes 150 s; at the default speed 1 the run is cut to
``--duration`` (default 120 s) of sim time.
"""

from __future__ import annotations

import argparse
import contextlib
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from benchmarks import ROOT, emit, free_port, log, percentile
from benchmarks import stop as stop_run

PY = sys.executable
SHOWN = ("state/main", "state/supply", "meas/main", "meas/supply", "est", "cmd/main", "cmd/supply", "mode")


def _listening(port: int, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return True
        time.sleep(0.05)
    return False


def _browser(url: str, stop: threading.Event, samples: list[tuple[int, int]]) -> None:
    """Poll the web viewer's state once a second: (wall ns, newest sim_time ns it holds)."""
    from shipsync.viewer.snapshot import SnapshotError, ViewerState, snapshot

    def record(st: ViewerState) -> bool:
        rng = st.ranges.get("sim_time")
        if rng is not None:
            samples.append((time.time_ns(), rng[1]))
        return stop.is_set()

    with contextlib.suppress(SnapshotError):
        snapshot(url, timeout=3600, settle=0.0, min_drawn=0.0, until_state=record)


def one_run(speed: float, duration: float | None, tmp: Path, browser: bool) -> dict[str, Any]:
    from shipsync.log.mcaplog import open_recording
    from shipsync.viewer.probe import bridge_lags, latencies, put_times, read_arrivals, watch
    from shipsync.wire.contract import decode

    out = tmp / f"speed-{speed:g}"
    web, grpc = free_port(), free_port()
    argv = [PY, "-m", "shipsync", "up", "paper", "--speed", repr(speed), "--viewer", "web", "--web-port", str(web),
            "--grpc-port", str(grpc), "--out", str(out)]
    if duration is not None:
        argv += ["--duration", repr(duration)]
    up_log = tmp / f"up-{speed:g}.log"
    arrivals = tmp / f"arrivals-{speed:g}.jsonl"
    stop = threading.Event()
    with up_log.open("w") as f:
        proc = subprocess.Popen(argv, cwd=ROOT, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    samples: list[tuple[int, int]] = []
    threads = []
    try:
        if not _listening(grpc, 60):
            raise RuntimeError(f"no Rerun server on {grpc}: {up_log.read_text()[-2000:]}")
        sink = arrivals.open("w")
        threads.append(threading.Thread(target=lambda: watch(f"rerun+http://127.0.0.1:{grpc}/proxy", sink,
                                                             stop=stop), daemon=True))
        if browser:
            url = f"http://127.0.0.1:{web}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}%2Fproxy"
            threads.append(threading.Thread(target=_browser, args=(url, stop, samples), daemon=True))
        for t in threads:
            t.start()
        deadline = time.monotonic() + (1500.0 if duration is None else duration) / speed + 300
        while "the run is over" not in up_log.read_text():
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"up ended ({proc.poll()}) before the run did: {up_log.read_text()[-2000:]}")
            time.sleep(0.5)
        time.sleep(2.0)  # the last batch reaches the probe and the browser
    finally:
        stop.set()
        for t in threads:
            t.join(timeout=30)
        stop_run(proc)
    a = read_arrivals(arrivals)
    mcap = out / "run.mcap"
    lat = latencies(a, mcap).tolist()
    lag = bridge_lags(a, "/").tolist()
    groups: dict[str, int] = {}
    for x in a:
        if "sim_max_s" in x:
            g = "/" + x["entity"].strip("/").split("/")[0]
            groups[g] = groups.get(g, 0) + 1
    data = [x for x in a if "sim_max_s" in x]
    span_s = (data[-1]["arrival_ns"] - data[0]["arrival_ns"]) / 1e9 if len(data) > 1 else float("nan")
    # the bus: what was put on the keys the bridge subscribes to (the logger heard all of it)
    shown = 0
    health: list[tuple[int, int]] = []
    with open_recording(mcap) as rec:
        for m in rec.messages():
            if m.suffix in SHOWN or m.suffix.startswith(("health/", "faults/")):
                shown += 1
            if m.suffix == "health/viewer":
                health.append((m.publish_time_ns, decode(m.kind, m.data).received))
    t_put, wall_put = put_times(mcap, ("state/main",))
    run_wall_s = (int(wall_put[-1]) - int(wall_put[0])) / 1e9
    result: dict[str, Any] = {
        "speed": speed, "sim_s": round(float(t_put[-1] - t_put[0]), 1), "wall_s": round(run_wall_s, 1),
        "sink_latency_s": {"n": len(lat), "p50": percentile(lat, 50), "p99": percentile(lat, 99),
                           "max": max(lat) if lat else None},
        "meets_target": bool(lat) and max(lat) < 1.0,
        "bridge_lag_s": {"n": len(lag), "p50": percentile(lag, 50), "p99": percentile(lag, 99),
                         "max": max(lag) if lag else None},
        "chunks_by_group": groups,
        "bus_msgs_per_s": round(shown / run_wall_s, 1),
        "chunks_per_s": round(len(data) / span_s, 1), "rows_per_chunk": round(sum(x["rows"] for x in data)
                                                                              / max(len(data), 1), 1),
    }
    if len(health) >= 2:
        (w0, r0), (w1, r1) = health[0], health[-1]
        result["bridge_msgs_per_s"] = round((r1 - r0) / ((w1 - w0) / 1e9), 1)
        result["bridge_received_of_bus"] = f"{r1} of {shown}"
    if browser:
        import numpy as np

        br = []
        for wall_ns, sim_ns in samples:
            i = int(np.clip(np.searchsorted(t_put, sim_ns / 1e9 - 1e-6), 0, len(t_put) - 1))
            if t_put[0] <= sim_ns / 1e9 <= t_put[-1]:
                br.append((wall_ns - int(wall_put[i])) / 1e9)
        result["browser_latency_s"] = {"n": len(br), "p50": percentile(br, 50), "p99": percentile(br, 99),
                                       "max": max(br) if br else None}
    return result


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.bench_live", description=__doc__.splitlines()[0])
    p.add_argument("--speeds", default="10,1", help="comma-separated real-time speeds (default 10,1)")
    p.add_argument("--duration", type=float, default=120.0,
                   help="sim seconds of the runs below speed 10 (default 120; speed ≥ 10 runs the whole scenario)")
    p.add_argument("--browser", action="store_true", help="also measure in headless Chromium")
    p.add_argument("--quick", action="store_true", help="speed 10 for 300 sim s only")
    a = p.parse_args(argv)
    speeds = [10.0] if a.quick else [float(s) for s in a.speeds.split(",")]
    with open("/proc/loadavg") as f:
        load = f.read().split()[:3]
    runs = []
    with tempfile.TemporaryDirectory(prefix="bench-live-") as tmp:
        for speed in speeds:
            duration = 300.0 if a.quick else (None if speed >= 10 else a.duration)
            log(f"bench_live: speed {speed:g}, {'the whole run' if duration is None else f'{duration:g} s'}")
            runs.append(one_run(speed, duration, Path(tmp), a.browser))
            log(f"bench_live: {runs[-1]}")
    emit({"command": "shipsync up paper --speed X --viewer web, probed on its gRPC server",
          "load_at_start": " ".join(load), "runs": runs, "target_latency_s": 1.0,
          "meets_target": all(r["meets_target"] for r in runs)})
    return 0


if __name__ == "__main__":
    sys.exit(main())
