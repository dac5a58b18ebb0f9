"""Benchmarks of shipsync against its targets and its peers (``make bench``; not part of ``make test``).

Each ``bench_*.py`` module runs on its own (``python -m benchmarks.bench_NAME``) and prints one JSON
object on stdout; :mod:`benchmarks.run` runs them all and writes ``docs/BENCHMARKS.md``. The helpers
here are the few things the benchmarks of this package share.
"""

from __future__ import annotations

import json
import math
import signal
import socket
import statistics
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent


def median(xs: Sequence[float]) -> float:
    return statistics.median(xs) if xs else math.nan


def percentile(xs: Sequence[float], q: float) -> float:
    """Nearest-rank percentile (q in [0, 100]) of unsorted samples; NaN when empty."""
    if not xs:
        return math.nan
    s = sorted(xs)
    i = min(len(s) - 1, max(0, math.ceil(q / 100.0 * len(s)) - 1))
    return s[i]


def free_port() -> int:
    """A TCP port on loopback that nobody listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def emit(result: dict[str, Any]) -> None:
    """Print a benchmark's result as one JSON object (NaN/inf become null: JSON has neither)."""

    def clean(v: Any) -> Any:
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, list | tuple):
            return [clean(x) for x in v]
        return v

    sys.stdout.write(json.dumps(clean(result)) + "\n")
    sys.stdout.flush()


def log(msg: str) -> None:
    """Progress goes to stderr so that stdout stays one JSON object."""
    print(msg, file=sys.stderr, flush=True)


def stop(proc: subprocess.Popen[bytes]) -> None:
    """Stop a run started by a benchmark the way a user would (SIGINT: it finishes its files), by pid;
    killed if it has not ended within a minute."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)
