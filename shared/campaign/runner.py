"""A campaign's runs on a Dask cluster: an in-process ``LocalCluster`` over this machine's cores, or an
existing scheduler (``tcp://HOST:8786``: dask-jobqueue, dask-kubernetes, hand-started workers).

A task is a chunk of runs (:func:`~shipsync.campaign.execute.execute_chunk`). The runs without faults go
in large chunks, which the batch engine steps together where it can. The runs with faults go one per task
at first; from then on each chunk is sized from what the campaign has measured (:func:`auto_chunk`: the
cluster's cost per task, from a burst of empty tasks at the start, against the runs' cost so far), so that
short runs on a big cluster do not leave it waiting on the scheduler; ``runs_per_task`` fixes the size.
At most a window of tasks is in flight at a time, so a 100,000-run campaign does not put 100,000 tasks on
the scheduler at once.

A worker that dies takes its task, the whole chunk, with it: the scheduler gives the chunk to another
worker, up to its ``distributed.scheduler.allowed-failures``; the runs of a chunk that still cannot finish
are each written with ``status = "failed"`` and the reason. Every run of the campaign ends in exactly one
row; ``--resume`` runs the failed ones again (``retry``).
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from shipsync.campaign.execute import MIN_BATCH, code_version, command, execute_chunk, judge, noop
from shipsync.campaign.results import ResultStore
from shipsync.campaign.spec import Campaign, RunSpec
from shipsync.errors import UserError


@dataclass
class CampaignSummary:
    total: int
    skipped: int      # already in the results (--resume)
    ran: int
    passed: int
    failed: int       # status failed or error
    wall_s: float
    workers: int
    interrupted: bool = False
    tasks: int = 0
    runs_per_task: int = 1          # the largest chunk of runs with faults sent as one task
    overhead_s: float = math.nan    # the cluster's measured cost per task (empty tasks, one after another)
    run_s: float = math.nan         # the measured mean run time of the runs with faults, when chunks were sized
    retried: int = 0                # runs that had failed before, run again (--resume)


# auto_chunk: the scheduler busy with the tasks at most this fraction of the time, ...
SCHEDULER_FRACTION = 0.05
# ... at least this many tasks per worker left (the tail stays balanced, a lost worker loses little) ...
TASKS_PER_WORKER = 4
# ... and never more runs than this in one task
MAX_RUNS_PER_TASK = 200
PROBE_TASKS = 40  # empty tasks that measure the cluster's cost per task


def auto_chunk(task_s: float, run_s: float, remaining: int, workers: int) -> int:
    """Runs per task for ``workers`` busy on runs of ``run_s`` each, when the cluster handles tasks one after
    another at ``task_s`` each (the scheduler, the round trip and serialization of an empty task): the
    workers then ask for ``workers / (n run_s)`` tasks a second, which keeps the scheduler busy a fraction
    ``workers task_s / (n run_s)`` of the time; n is the least that holds it to :data:`SCHEDULER_FRACTION`,
    while the ``remaining`` runs still make :data:`TASKS_PER_WORKER` tasks for each worker, and at most
    :data:`MAX_RUNS_PER_TASK`; 1 when nothing is measured."""
    if not (math.isfinite(task_s) and math.isfinite(run_s)) or task_s <= 0 or run_s <= 0:
        return 1
    want = math.ceil(workers * task_s / (SCHEDULER_FRACTION * run_s))
    spread = remaining // (TASKS_PER_WORKER * max(1, workers))
    return max(1, min(want, spread, MAX_RUNS_PER_TASK))


def task_cost(client: Any, n: int = PROBE_TASKS) -> float:
    """Seconds per task of ``n`` empty tasks submitted at once and gathered: the cluster's throughput
    limit per task (scheduler, network round trips, serialization), as a campaign's tasks see it."""
    def burst(k: int) -> None:
        client.gather(client.map(noop, range(k), pure=False, key=[f"probe-{time.time_ns():x}-{i}" for i in range(k)]))

    burst(max(1, worker_count(client)))  # warm: the workers import the module first
    t0 = time.perf_counter()
    burst(n)
    return (time.perf_counter() - t0) / n


@contextmanager
def dask_client(scheduler: str | None = None, workers: int | None = None) -> Iterator[Any]:
    """A client of ``scheduler``, or of a LocalCluster of ``workers`` processes (one thread each: the runs
    are pure Python, the GIL would serialize threads) on 127.0.0.1."""
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise UserError("campaigns need Dask: pip install 'shipsync[campaign]'") from None
    if scheduler:
        try:
            client = Client(scheduler, timeout="20s")
        except OSError as exc:
            raise UserError(f"--scheduler {scheduler}: cannot connect: {exc}") from None
        try:
            yield client
        finally:
            client.close()
        return
    n = workers or os.cpu_count() or 1
    # no dashboard; the scheduler's small HTTP server on a free port (by default it wants 8787, and warns
    # when another cluster has it)
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                           dashboard_address="127.0.0.1:0", scheduler_kwargs={"dashboard": False}, silence_logs=40)
    client = Client(cluster)
    try:
        yield client
    finally:
        client.close()
        cluster.close()


def worker_count(client: Any) -> int:
    return sum(w.get("nthreads", 1) for w in client.scheduler_info().get("workers", {}).values())


def base_row(c: Campaign, spec: RunSpec, version: tuple[str, str]) -> dict[str, Any]:
    """The columns of a row that come from the campaign, not from the run."""
    row: dict[str, Any] = {"run_id": spec.run_id, "scenario": spec.scenario, "seed": spec.seed,
                           "faults": " ; ".join(spec.faults)}
    row.update({f"param.{k}": list(v) if isinstance(v, tuple) else v for k, v in spec.params})
    row.update(shipsync_version=version[0], git_commit=version[1], command=command(spec, f"runs/{c.name}"),
               spec=spec.to_json())
    return row


def run_campaign(c: Campaign, out: Path, client: Any, *, resume: bool = False, retry: bool = True,
                 on_progress: Callable[[int, int, int, int], None] | None = None,
                 window: int | None = None, only: set[str] | None = None,
                 chunk: int | None = None, runs_per_task: int | None = None) -> CampaignSummary:
    """Run every run of ``c`` not yet in ``out``'s results (``resume``; with ``retry`` the runs whose row
    says ``failed`` or ``error`` are run again, their new row superseding the old). ``on_progress(done,
    total, passed, failed)`` after every finished run. Ctrl-C: what finished is written, then
    KeyboardInterrupt returns as ``interrupted``. ``chunk``: runs without faults per task (default: enough
    for two tasks a worker, at least :data:`~shipsync.campaign.execute.MIN_BATCH`, at most 1000).
    ``runs_per_task``: runs per task for all runs (default: :func:`auto_chunk` for the runs with faults)."""
    from distributed import as_completed

    if runs_per_task is not None and runs_per_task < 1:
        raise UserError(f"--runs-per-task {runs_per_task}: must be ≥ 1")
    store = ResultStore(out, c, resume=resume)
    done, bad = store.done(retry=retry) if resume else (set(), set())
    todo = [r for r in c.runs if r.run_id not in done and (only is None or r.run_id in only)]
    version = code_version()
    nworkers = max(1, worker_count(client))
    window = window or max(16, 4 * nworkers)
    criteria = c.criteria
    summary = CampaignSummary(len(c.runs), len(done), 0, 0, 0, 0.0, nworkers,
                              retried=sum(r.run_id in bad for r in todo))
    t0 = time.perf_counter()
    clean = [r for r in todo if not r.faults]
    faulted = [r for r in todo if r.faults]
    if runs_per_task is not None:
        chunk = runs_per_task
    elif chunk is None:
        chunk = max(MIN_BATCH, min(1000, len(clean) // (2 * nworkers)))
    # the runs with faults finished so far: worker-seconds, count
    ran = {"s": 0.0, "n": 0}
    if runs_per_task is None and len(faulted) > TASKS_PER_WORKER * nworkers:
        summary.overhead_s = task_cost(client)

    def faulted_tasks() -> Iterator[list[RunSpec]]:
        i = 0
        while i < len(faulted):
            n = 1  # until a run per worker is measured
            if runs_per_task is not None:
                n = runs_per_task
            elif ran["n"] >= nworkers:
                summary.run_s = ran["s"] / ran["n"]
                n = auto_chunk(summary.overhead_s, summary.run_s, len(faulted) - i, nworkers)
            summary.runs_per_task = max(summary.runs_per_task, n)
            yield faulted[i:i + n]
            i += n

    def tasks() -> Iterator[list[RunSpec]]:
        yield from faulted_tasks()
        yield from (clean[i:i + chunk] for i in range(0, len(clean), chunk))

    queue = tasks()
    by_key: dict[str, list[RunSpec]] = {}
    live: dict[str, Any] = {}
    tag = c.digest[:10]
    attempt = f"{time.time_ns() & 0xFFFFFF:06x}"  # a resumed campaign's retries are new keys

    def submit(specs: list[RunSpec]) -> Any:
        # a key of its own per campaign, attempt and run; pure=False: never served from another client's cache
        key = f"run-{tag}-{attempt}-{specs[0].run_id}" + (f"-{specs[-1].run_id}" if len(specs) > 1 else "")
        fut = client.submit(execute_chunk, specs, criteria, key=key, pure=False)
        by_key[fut.key] = specs
        live[fut.key] = fut
        summary.tasks += 1
        return fut

    ac = as_completed([submit(s) for s in _take(queue, window)], with_results=False)
    finished = len(done)
    if on_progress is not None:
        on_progress(finished, len(c.runs), 0, 0)
    try:
        for fut in ac:
            specs = by_key.pop(fut.key)
            live.pop(fut.key, None)
            try:
                results: list[dict[str, Any] | None] = list(fut.result())
                error = ""
            except Exception as exc:  # the task itself never raises: this is a lost worker (KilledWorker)
                results, error = [None] * len(specs), f"{type(exc).__name__}: {exc}"[:500]
            fut.release()
            if specs[0].faults and error == "":
                ran["s"] += sum(float(r["run_wall_s"]) for r in results if r is not None)
                ran["n"] += len(specs)
            for spec, res in zip(specs, results, strict=True):
                row = base_row(c, spec, version)
                if res is None:
                    row.update(status="failed", error=error)
                    judge(row, criteria)
                else:
                    row.update(res)
                store.add(row)
                summary.ran += 1
                summary.passed += bool(row["pass"])
                summary.failed += row["status"] != "ok"
                finished += 1
                if on_progress is not None:
                    on_progress(finished, len(c.runs), summary.passed, summary.failed)
            nxt = next(queue, None)
            if nxt is not None:
                ac.add(submit(nxt))
    except KeyboardInterrupt:
        summary.interrupted = True
        client.cancel(list(live.values()), force=True)
    finally:
        store.flush()
        summary.wall_s = time.perf_counter() - t0
    return summary


def _take(it: Iterator[Any], n: int) -> list[Any]:
    out = []
    for _ in range(n):
        x = next(it, None)
        if x is None:
            break
        out.append(x)
    return out

