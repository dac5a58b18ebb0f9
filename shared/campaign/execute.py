"""One run of a campaign, as a worker computes it: a plain function of its :class:`RunSpec`.

The run is :func:`shipsync.engine.sim.run_scenario` of the base scenario with the run's overrides, seed,
duration and faults, no MCAP; the row it returns has every metric, the run's wall time and the worker.
:func:`command` is the ``shipsync sim`` line that reproduces it (same ``state_digest``).

A chunk of runs (:func:`execute_chunk`) puts the runs without faults that can share a batch through the
batch engine (:mod:`shipsync.engine.batch`), many runs at once: their metrics are the scalar engine's to
1e-9 relative, not to the bit, so such a row says ``engine = "batch"`` and its ``state_digest`` is the
SHA-256 of the batch engine's own states (``shipsync campaign rerun`` compares the metrics instead).
Every other run, and any the batch engine gives back, runs on its own as before.
"""

from __future__ import annotations

import math
import os
import shlex
import socket
import subprocess
import time
from collections.abc import Sequence
from functools import cache
from pathlib import Path
from typing import Any

from shipsync.campaign.criteria import Criterion
from shipsync.campaign.spec import RunSpec
from shipsync.config.scenario import Scenario, format_override, load_scenario
from shipsync.engine.faults import parse_fault
from shipsync.engine.sim import SimRun, WireDelivery, run_scenario
from shipsync.wire.contract import ModeKind

# metric columns of a row and their Parquet types
METRIC_COLUMNS: dict[str, str] = {
    "duration_s": "float64", "steps": "int64", "realtime_factor": "float64", "final_error_xy_m": "float64",
    "final_error_psi_deg": "float64", "max_error_xy_m": "float64", "rms_error_xy_m": "float64",
    "min_separation_m": "float64", "final_observer_error_m": "float64", "faults_injected": "int64",
    "predicted_ticks": "int64", "breakaway": "bool", "state_digest": "string", "engine": "string",
}
# runs of a chunk that can share a batch: fewer than this run one by one (a small batch is no faster)
MIN_BATCH = 8


def scenario_for(spec: RunSpec) -> Scenario:
    sc = load_scenario(spec.scenario, dict(spec.overrides))
    return sc.with_overrides(duration_s=spec.duration_s, seed=spec.seed)


def simulate_run(spec: RunSpec, out: Path | None = None) -> SimRun:
    """The run itself; with ``out``, its MCAP is written there (``out/run.mcap``)."""
    sc = scenario_for(spec)
    return run_scenario(sc, out, faults=[parse_fault(f) for f in spec.faults], mcap=out is not None)


def _metrics(r: SimRun) -> dict[str, Any]:
    m = {k: r.metrics.get(k) for k in METRIC_COLUMNS if k in r.metrics}
    d = r.delivery
    m["faults_injected"] = len(d.events) if isinstance(d, WireDelivery) else 0
    m["predicted_ticks"] = d.predicted if isinstance(d, WireDelivery) else 0
    ctl = d.nodes[d.names.index("controller")]
    m["breakaway"] = int(getattr(ctl, "mode", ModeKind.SYNCHRONIZED)) == int(ModeKind.BREAKAWAY)
    m["engine"] = "scalar"
    return m


def execute_run(spec: RunSpec, criteria: Sequence[Criterion] = ()) -> dict[str, Any]:
    """Run ``spec``; a run that raises is a row with ``status = "error"`` and the message, not a lost run."""
    t0, c0 = time.perf_counter(), time.process_time()
    row: dict[str, Any] = {"run_id": spec.run_id, "status": "ok", "error": ""}
    try:
        row.update(_metrics(simulate_run(spec)))
    except Exception as exc:  # a bad plug-in, a diverging run: reported in its row, the campaign goes on
        row.update(status="error", error=f"{type(exc).__name__}: {exc}"[:500])
    row["run_wall_s"] = time.perf_counter() - t0
    row["run_cpu_s"] = time.process_time() - c0  # the worker's CPU time: the run's cost whatever the load
    row["worker"] = f"{socket.gethostname()}:{os.getpid()}"
    judge(row, criteria)
    return row


def execute_chunk(specs: Sequence[RunSpec], criteria: Sequence[Criterion] = (),
                  min_batch: int = MIN_BATCH) -> list[dict[str, Any]]:
    """Rows of ``specs``, in their order: the runs without faults that the batch engine covers, grouped by
    what a batch must share, through it when a group has at least ``min_batch`` of them; the rest (and a
    run the batch engine drops or a group it refuses) through :func:`execute_run`."""
    from shipsync.engine.batch import BatchUnsupported, batch_key, run_batch, unsupported

    rows: list[dict[str, Any] | None] = [None] * len(specs)
    groups: dict[Any, list[tuple[int, Scenario]]] = {}
    for i, spec in enumerate(specs):
        if spec.faults:
            continue
        try:
            sc = scenario_for(spec)
        except Exception:  # reported in the run's own row
            continue
        if unsupported(sc) is None:
            groups.setdefault(batch_key(sc), []).append((i, sc))
    worker = f"{socket.gethostname()}:{os.getpid()}"
    for members in groups.values():
        if len(members) < min_batch:
            continue
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            r = run_batch([sc for _, sc in members], digest=True)
        except BatchUnsupported:
            continue
        wall = (time.perf_counter() - t0) / len(members)
        cpu = (time.process_time() - c0) / len(members)
        for (i, _sc), m in zip(members, r.metrics, strict=True):
            if m is None:
                continue
            row: dict[str, Any] = {"run_id": specs[i].run_id, "status": "ok", "error": ""}
            row.update({k: m.get(k) for k in METRIC_COLUMNS if k in m})
            row.update(faults_injected=0, predicted_ticks=0, breakaway=r.breakaway, engine="batch",
                       run_wall_s=wall, run_cpu_s=cpu, worker=worker)
            judge(row, criteria)
            rows[i] = row
    return [row if row is not None else execute_run(spec, criteria)
            for spec, row in zip(specs, rows, strict=True)]


def noop(i: int) -> int:
    """An empty task: the campaign measures the cluster's cost per task with a burst of them."""
    return i


def judge(row: dict[str, Any], criteria: Sequence[Criterion]) -> None:
    """``pass.<name>`` per criterion and ``pass`` (all of them, and the run finished)."""
    ok = row.get("status") == "ok"
    for c in criteria:
        row[f"pass.{c.name}"] = ok and c.check(row)
    row["pass"] = ok and all(row[f"pass.{c.name}"] for c in criteria)


def command(spec: RunSpec, out: str = "runs/campaign") -> str:
    """The ``shipsync sim`` line that reproduces ``spec`` (without the campaign)."""
    parts = ["shipsync", "sim", spec.scenario, "--seed", str(spec.seed)]
    if spec.duration_s is not None:
        parts += ["--duration", f"{spec.duration_s!r}"]
    for k, v in spec.overrides:
        parts += ["--set", format_override(k, v)]
    for f in spec.faults:
        parts += ["--fault", f]
    parts += ["--out", f"{out}/{spec.run_id}"]
    return shlex.join(parts)


@cache
def code_version() -> tuple[str, str]:
    """(shipsync.__version__, the git commit of the source tree, ``-dirty`` when it has changes; "" if none)."""
    import shipsync

    here = Path(shipsync.__file__).resolve().parent
    try:
        commit = subprocess.run(["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True, text=True,
                                timeout=10).stdout.strip()
        if commit:
            dirty = subprocess.run(["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no"],
                                   capture_output=True, text=True, timeout=10).stdout.strip()
            commit += "-dirty" if dirty else ""
    except (OSError, subprocess.SubprocessError):
        commit = ""
    return shipsync.__version__, commit


def finite(x: Any) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)
