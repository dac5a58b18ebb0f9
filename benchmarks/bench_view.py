"""``shipsync view`` on a 1-hour recording: real-time factor, and where the time goes.

``python -m benchmarks.bench_view [--hours H] [--repeats N] [--quick]`` prints one JSON object.

The recording: ``shipsync sim shared/scenarios/paper.toml`` for H hours (real dynamics at 10 Hz: both ships'
state and pose, measurements, commands, the estimate, the mode), rewritten with what a live lockstep
run's logger adds on top, so the view meets the full message mix: the clock tick and seven acks per
tick and a health message per service at 1 Hz.

Timed, N times (median): the whole command ``shipsync view hour.mcap --save out.rrd`` as its own process
(start-up, reading, decoding, mapping, ``send_columns``, writing the .rrd). Speed = recorded sim span /
wall time; target ≥ 200×. In-process, once: the split between reading + decoding and mapping + sending.
For scale, the same mapping sent row by row (``rec.log`` with ``set_time``, what a naive live bridge
would do) on the first ten minutes, extrapolated per message.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from benchmarks import ROOT, emit, log

PY = sys.executable
SCENARIO = ROOT / "shared" / "scenarios" / "paper.toml"


def make_recording(path: Path, hours: float, tmp: Path) -> dict[str, Any]:
    """The sim run, rewritten with the lockstep control plane and health added."""
    from shipsync.log.mcaplog import RunWriter, open_recording
    from shipsync.nodes.graph import STEPPED
    from shipsync.wire import contract as c

    sim_dir = tmp / "sim"
    subprocess.run([PY, "-m", "shipsync", "sim", str(SCENARIO), "--duration", str(hours * 3600), "--out",
                    str(sim_dir), "--no-report", "--quiet"], cwd=ROOT, check=True)
    n = 0
    with open_recording(sim_dir / "run.mcap") as src:
        sc_text = src.scenario_text
        with RunWriter(path, run_id="bench-view", scenario_text=sc_text, scenario_name="paper",
                       scenario_path=SCENARIO, writer="shipsync-sim", time_base="sim") as w:
            last_k = -1
            chans = src.channels
            for cid, seq, data, log_ns, pub_ns in src.ordered():
                suffix, kind = chans[cid].suffix, chans[cid].kind
                k = round(log_ns / 1e8)
                if k != last_k:  # a new tick: what the clock, the acks and the health add
                    last_k = k
                    t, s = k * 0.1, k + 1
                    extra: list[tuple[str, Any]] = [("clock/tick", c.Tick(t, "clock", s, k))]
                    extra += [(f"clock/ack/{svc}", c.Ack(t, svc, s, k, svc)) for svc in STEPPED]
                    if k % 10 == 0:
                        extra += [(f"health/{svc}", c.Health(t, svc, k // 10 + 1, svc, rate_hz=10.0,
                                                             jitter_p99_ms=0.3, latency_p99_ms=1.1))
                                  for svc in (*STEPPED, "clock", "logger")]
                    for key, msg in extra:
                        w.write(key, c.kind_for_suffix(key), c.encode(msg), log_time_ns=log_ns,
                                publish_time_ns=log_ns, sequence=msg.seq)
                        n += 1
                w.write(suffix, kind, data, log_time_ns=log_ns, publish_time_ns=pub_ns, sequence=seq)
                n += 1
    return {"messages": n, "file_bytes": path.stat().st_size}


def time_command(path: Path, out: Path) -> float:
    out.unlink(missing_ok=True)  # view never replaces an existing file without --force: each run writes anew
    t0 = time.perf_counter()
    p = subprocess.run([PY, "-m", "shipsync", "view", str(path), "--save", str(out)], cwd=ROOT,
                       stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise SystemExit(f"bench_view: shipsync view exited {p.returncode}: {p.stderr.strip()[-500:]}")
    return wall


def split(path: Path, out: Path) -> dict[str, Any]:
    """In-process: reading + decoding, then mapping + sending."""
    from shipsync.viewer import rr_out, view
    from shipsync.viewer.blueprint import build_blueprint

    rec = rr_out.new_recording()
    rr_out.attach(rec, "save", build_blueprint(), out=out)
    t0 = time.perf_counter()
    stats = view.load(path, rec)
    rec.flush()
    rec.disconnect()
    stats["total_s"] = time.perf_counter() - t0
    return stats


def row_wise(path: Path, out: Path, seconds: float) -> dict[str, Any]:
    """The same rows logged one at a time (``rec.log``), on the first ``seconds`` of the recording."""
    import numpy as np
    import rerun as rr
    from shipsync.log.mcaplog import open_recording
    from shipsync.viewer import rr_out
    from shipsync.viewer.mapping import Mapper, wanted
    from shipsync.viewer.view import _station_from
    from shipsync.wire.contract import decode

    rec = rr_out.new_recording()
    rec.save(out)
    with open_recording(path) as src:
        station, _ = _station_from(src, None)
        msgs = [(m.suffix, decode(m.kind, m.data)) for m in src.messages(suffixes=wanted,
                                                                            end_ns=round(seconds * 1e9))]
    mapper = Mapper(station)
    rr_out.log_statics(rec, mapper.statics())
    t0 = time.perf_counter()
    rows = 0
    for suffix, msg in msgs:
        for r in mapper.add(suffix, [msg]):
            cls = getattr(rr, r.archetype)
            for i in range(len(r)):
                rec.set_time(rr_out.TIMELINE, duration=np.timedelta64(round(float(r.t[i]) * 1e9), "ns"))
                rec.log(r.path, cls.from_fields(**{k: v[i] for k, v in r.fields.items()}))
                rows += 1
    rec.flush()
    rec.disconnect()
    dt = time.perf_counter() - t0
    return {"recorded_s": seconds, "messages": len(msgs), "rows": rows, "map_log_s": round(dt, 3),
            "speed_x": round(seconds / dt, 1), "us_per_row": round(dt / max(rows, 1) * 1e6, 1)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.bench_view", description=__doc__.splitlines()[0])
    p.add_argument("--hours", type=float, default=1.0)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--quick", action="store_true", help="5 minutes of recording, one repeat")
    a = p.parse_args(argv)
    hours, repeats = (5 / 60, 1) if a.quick else (a.hours, a.repeats)
    with tempfile.TemporaryDirectory(prefix="bench-view-") as tmp_s:
        tmp = Path(tmp_s)
        path = tmp / "hour.mcap"
        log(f"bench_view: writing a {hours * 60:g}-minute recording")
        t0 = time.perf_counter()
        rec_info = make_recording(path, hours, tmp)
        rec_info["write_s"] = round(time.perf_counter() - t0, 1)
        span = hours * 3600
        walls = []
        for i in range(repeats):
            walls.append(time_command(path, tmp / "out.rrd"))
            log(f"bench_view: run {i + 1}/{repeats}: {walls[-1]:.2f} s ({span / walls[-1]:.0f}× real time)")
        rrd_bytes = (tmp / "out.rrd").stat().st_size
        parts = split(path, tmp / "split.rrd")
        rows = row_wise(path, tmp / "rows.rrd", min(600.0, span))
    wall = statistics.median(walls)
    emit({
        "recording": {"recorded_s": span, **rec_info, "shown_messages": parts["messages"]},
        "command": f"shipsync view RUN.mcap --save out.rrd ({hours:g} h recording)",
        "wall_s": [round(w, 3) for w in walls], "wall_median_s": round(wall, 3),
        "speed_x": round(span / wall), "target_x": 200, "meets_target": span / wall >= 200,
        "rrd_bytes": rrd_bytes,
        "in_process": {k: round(v, 3) if isinstance(v, float) else v for k, v in parts.items()
                       if k in ("read_s", "map_send_s", "total_s", "rows", "messages")},
        "row_wise_baseline": rows,
    })
    return 0


if __name__ == "__main__":
    sys.exit(main())
