"""Memory against run length: the maximum resident set of ``shipsync sim paper`` for 1 h and for 24 h of
simulated time (MCAP written, no figure), and the resident set sampled along each run: flat when nothing
grows with the duration (the helm's reference, the report series, the Foxglove timestamps' cache and the
audits are bounded; the MCAP chunk indexes, ~250 bytes a chunk, grow by design; the file itself grows on disk,
not in memory).

Each run is its own process: ``os.wait4`` gives that child's own ``ru_maxrss``; psutil samples its RSS
every half second. ``--quick``: 10 min and 1 h.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import psutil

from benchmarks import ROOT, emit, log

PAPER = ROOT / "shared" / "scenarios" / "paper.toml"
SAMPLE_S = 0.5


def sim_memory(duration_s: float) -> dict[str, Any]:
    """One ``shipsync sim paper --duration D --quiet --no-report`` process: its max RSS and RSS samples."""
    exe = Path(sys.executable).with_name("shipsync")
    with tempfile.TemporaryDirectory(prefix="bench-memory-") as d:
        t0 = time.perf_counter()
        proc = subprocess.Popen([str(exe), "sim", str(PAPER), "--duration", f"{duration_s:g}", "--out", d,
                                 "--quiet", "--no-report"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        samples: list[tuple[float, int]] = []
        ps = psutil.Process(proc.pid)
        while True:  # wait4, not poll(): it reaps the child with its own rusage (ru_maxrss, KiB on Linux)
            pid, status, ru = os.wait4(proc.pid, os.WNOHANG)
            if pid:
                break
            with contextlib.suppress(psutil.NoSuchProcess):  # exited between wait4 and here
                samples.append((time.perf_counter() - t0, ps.memory_info().rss))
            time.sleep(SAMPLE_S)
        proc.returncode = status = os.waitstatus_to_exitcode(status)
        maxrss_kb = ru.ru_maxrss
        wall = time.perf_counter() - t0
        mcap = Path(d) / "run.mcap"
        size = mcap.stat().st_size if mcap.is_file() else 0
    rss = [r for _, r in samples]
    peak = max(rss) if rss else 0
    quarter = [rss[min(len(rss) - 1, len(rss) * q // 4)] for q in (1, 2, 3)] if rss else []
    return {"duration_s": duration_s, "wall_s": wall, "exit": status,
            "max_rss_mib": (maxrss_kb * 1024 if maxrss_kb else peak) / 2**20,
            "sampled_peak_mib": peak / 2**20, "rss_quartiles_mib": [r / 2**20 for r in quarter],
            "mcap_mib": size / 2**20, "samples": len(rss)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="10 min against 1 h instead of 1 h against 24 h")
    a = p.parse_args(argv)
    short, long = (600.0, 3600.0) if a.quick else (3600.0, 86400.0)
    runs = []
    for d in (short, long):
        log(f"bench_memory: shipsync sim paper --duration {d:g}")
        runs.append(sim_memory(d))
    s, lg = runs
    growth = lg["max_rss_mib"] - s["max_rss_mib"]
    emit({"benchmark": "memory", "scenario": str(PAPER.relative_to(ROOT)), "runs": runs,
          "growth_mib": growth, "duration_ratio": long / short,
          # flat: 24× the ticks costs less than 10 % (or 10 MiB) more memory
          "flat": growth <= max(10.0, 0.1 * s["max_rss_mib"])})
    return 0


if __name__ == "__main__":
    sys.exit(main())
