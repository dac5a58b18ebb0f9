"""Campaign scaling: one worker against two, side by side, and the cluster's cost per task.

A purpose-built campaign of equal runs (``faults`` with a 0.2 s delay on the estimate link, so every run
takes the wire delivery and the scalar engine: ``--runs`` seeds of ``--duration`` s), or ``--campaign
smoke``, runs on a fresh ``LocalCluster`` (worker processes, one thread each) of 1 and of 2 workers,
interleaved (1, 2, 2, 1, 1, 2, …) so the machine's load weighs on both alike; the cluster's start is not
timed. Per campaign it records the wall time, the workers' CPU time (``run_cpu_s`` of the rows, and each
worker process's own), this process's CPU time (client and scheduler: ``LocalCluster`` runs the
scheduler in this process) and the load average.

Reported: the median wall-clock speed-up, and, because on a shared machine two workers rarely get two
whole cores, the CPU-time view: the speed-up two *free* cores would give, bounded by the busiest worker's
CPU time and by all the CPU time spread over two cores, ``T(1) / T(2)`` with ``T = max(busiest worker,
(workers + client) / 2)``. Then the cost per task of empty tasks on 2 workers (``map`` + ``gather``, and
the campaign's own window of ``submit`` + ``as_completed``), wall and this process's CPU per task.

Prints one JSON object. ``python -m benchmarks.bench_campaign [--runs 32] [--duration 120] [--rounds 3]
[--campaign smoke] [--tiny 2000]``.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path
from typing import Any

from shipsync.campaign.execute import noop
from shipsync.campaign.results import read_results
from shipsync.campaign.runner import dask_client, run_campaign
from shipsync.campaign.spec import Campaign, load_campaign

from benchmarks import emit, log, median

EQUAL = """
name = "equal-runs"
scenario = "faults"
duration_s = {duration}
seed = 7
seeds = {runs}
faults = ["delay,key=est,delay_s=0.2"]
[criteria]
station = "max_error_xy_m < 5"
"""


def _worker_cpu(client: Any) -> dict[str, float]:
    return dict(client.run(time.process_time))


def one(c: Campaign, workers: int, runs_per_task: int | None) -> dict[str, Any]:
    with dask_client(workers=workers) as client, tempfile.TemporaryDirectory() as tmp:
        client.gather(client.map(noop, range(4 * workers), pure=False))  # workers warm: imports done
        load0 = os.getloadavg()[0]
        w0 = _worker_cpu(client)
        c0, t0 = time.process_time(), time.perf_counter()
        s = run_campaign(c, Path(tmp), client, runs_per_task=runs_per_task)
        wall, client_cpu = time.perf_counter() - t0, time.process_time() - c0
        w1 = _worker_cpu(client)
        data = read_results(Path(tmp), columns=["run_id", "status", "run_cpu_s", "run_wall_s"])
    per_worker = [w1[k] - w0[k] for k in w1]
    return {"workers": workers, "wall_s": wall, "runs": s.ran, "failed": s.failed, "tasks": s.tasks,
            "runs_per_task": s.runs_per_task, "task_cost_ms": 1e3 * s.overhead_s,
            "worker_cpu_s": per_worker, "client_cpu_s": client_cpu,
            "run_cpu_s": sum(data["run_cpu_s"]), "run_wall_s": sum(data["run_wall_s"]),
            "load": [load0, os.getloadavg()[0]]}


def tiny(n: int) -> dict[str, Any]:
    """Empty tasks on 2 workers: the cost per task, wall and this process's CPU (scheduler + client)."""
    from distributed import as_completed

    out: dict[str, Any] = {}
    with dask_client(workers=2) as client:
        client.gather(client.map(noop, range(8), pure=False))
        c0, t0 = time.process_time(), time.perf_counter()
        client.gather(client.map(noop, range(n), pure=False, key=[f"t-{i}" for i in range(n)]))
        out["map_gather"] = {"n": n, "wall_ms_per_task": 1e3 * (time.perf_counter() - t0) / n,
                             "client_cpu_ms_per_task": 1e3 * (time.process_time() - c0) / n}
        c0, t0 = time.process_time(), time.perf_counter()
        window, sent = 16, 0
        ac = as_completed([client.submit(noop, i, key=f"s-{i}", pure=False) for i in range(window)])
        sent = window
        for fut in ac:
            fut.release()
            if sent < n:
                ac.add(client.submit(noop, sent, key=f"s-{sent}", pure=False))
                sent += 1
        out["submit_window"] = {"n": n, "window": window,
                                "wall_ms_per_task": 1e3 * (time.perf_counter() - t0) / n,
                                "client_cpu_ms_per_task": 1e3 * (time.process_time() - c0) / n}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--runs", type=int, default=32)
    # 120 s runs (about 0.6 s of CPU each here): a run of 30 s had become so short (0.15 s) that the client's
    # and scheduler's CPU per task (measured below with empty tasks) took a third of the second core
    ap.add_argument("--duration", type=float, default=120.0)
    ap.add_argument("--rounds", type=int, default=3, help="pairs of (1 worker, 2 workers) campaigns")
    ap.add_argument("--campaign", help="a shipped campaign instead of the equal runs (smoke)")
    ap.add_argument("--runs-per-task", type=int)
    ap.add_argument("--tiny", type=int, default=2000, help="empty tasks for the cost per task (0: skip)")
    a = ap.parse_args()
    if a.campaign:
        c = load_campaign(a.campaign)
    else:
        with tempfile.TemporaryDirectory() as tmp:
            p = Path(tmp) / "equal.toml"
            p.write_text(EQUAL.format(duration=a.duration, runs=a.runs), encoding="utf-8")
            c = load_campaign(p)
    results: dict[int, list[dict[str, Any]]] = {1: [], 2: []}
    for r in range(a.rounds):
        for w in ((1, 2) if r % 2 == 0 else (2, 1)):
            got = one(c, w, a.runs_per_task)
            results[w].append(got)
            log(f"round {r}: {w} worker(s): {got['wall_s']:.2f} s, worker CPU {sum(got['worker_cpu_s']):.2f} s, "
                f"client {got['client_cpu_s']:.2f} s, load {got['load'][0]:.1f}")

    def bound(x: dict[str, Any]) -> float:
        return max(max(x["worker_cpu_s"]), (sum(x["worker_cpu_s"]) + x["client_cpu_s"]) / 2)

    w1, w2 = median([x["wall_s"] for x in results[1]]), median([x["wall_s"] for x in results[2]])
    b1, b2 = median([bound(x) for x in results[1]]), median([bound(x) for x in results[2]])
    cpu_per_run = {w: median([sum(x["worker_cpu_s"]) / x["runs"] for x in results[w]]) for w in (1, 2)}
    out: dict[str, Any] = {
        "campaign": c.name, "runs": len(c.runs), "rounds": a.rounds, "per_campaign": results,
        "wall_s_median": {"1": w1, "2": w2}, "speedup_wall": w1 / w2,
        "worker_cpu_s_per_run_median": {str(k): v for k, v in cpu_per_run.items()},
        "cpu_bound_s_median": {"1": b1, "2": b2}, "speedup_on_two_free_cores": b1 / b2,
        "target": 1.8,
    }
    if a.tiny:
        out["tiny_tasks"] = tiny(a.tiny)
    out["load_end"] = os.getloadavg()
    emit(out)


if __name__ == "__main__":
    main()
