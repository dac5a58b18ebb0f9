"""``shipsync campaign run|report|rerun``: many runs of a scenario on a Dask cluster (:mod:`shipsync.campaign`).

- ``run CAMPAIGN --out DIR``: every run of the campaign (a shipped one by name, or a file), one Parquet
  row each in ``DIR/results/``; ``--scheduler tcp://HOST:8786`` uses an existing cluster, otherwise a
  local one over this machine's cores; ``--resume`` continues an interrupted campaign and runs again the
  runs that failed (``--no-retry``: not those); ``--runs-per-task N`` fixes the chunk size (default: automatic).
- ``report DIR``: ``DIR/report/`` with the plots and ``index.html``.
- ``rerun DIR RUN``: one run again, with its MCAP; checks that its state digest equals the campaign's.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from shipsync.errors import UserError


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="action", required=True, metavar="ACTION")
    r = sub.add_parser("run", help="run a campaign")
    r.add_argument("campaign", help="a shipped campaign's name (smoke, fault-matrix) or a campaign TOML file")
    r.add_argument("--out", type=Path, help="results folder (default: runs/campaign-<name>)")
    r.add_argument("--scheduler", metavar="tcp://HOST:8786", help="an existing Dask scheduler (default: a "
                   "local cluster)")
    r.add_argument("--workers", type=int, help="local cluster: worker processes (default: the cores)")
    r.add_argument("--resume", action="store_true", help="continue the campaign in --out where it stopped, running "
                   "again the runs that failed (a lost worker) or raised")
    r.add_argument("--no-retry", action="store_true", help="with --resume: keep the failed runs' rows, run only "
                   "the missing ones")
    r.add_argument("--runs-per-task", type=int, metavar="N", help="runs per Dask task (default: automatic, from "
                   "the measured per-run cost and per-task overhead; the runs without faults in large batches)")
    r.add_argument("--dry-run", action="store_true", help="list the runs' commands, run nothing")
    r.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    rep = sub.add_parser("report", help="plots and an HTML page of a campaign's results")
    rep.add_argument("dir", type=Path)
    rep.add_argument("--x", help="swept key on the map's x axis (default: the first swept key)")
    rep.add_argument("--y", help="swept key on the map's y axis (default: the second)")
    rep.add_argument("--worst", type=int, default=10, help="worst runs listed (default 10)")
    rr = sub.add_parser("rerun", help="run one run of a campaign again, with its MCAP")
    rr.add_argument("dir", type=Path)
    rr.add_argument("run", help="the run id (r000012)")
    rr.add_argument("--out", type=Path, help="where run.mcap goes (default: DIR/rerun/RUN)")


def run(args: argparse.Namespace) -> int:
    return {"run": _run, "report": _report, "rerun": _rerun}[args.action](args)


def _run(args: argparse.Namespace) -> int:
    from shipsync.campaign.execute import command
    from shipsync.campaign.runner import dask_client, run_campaign
    from shipsync.campaign.spec import load_campaign

    c = load_campaign(args.campaign)
    if args.workers is not None and args.workers < 1:
        raise UserError(f"--workers {args.workers}: must be ≥ 1")
    if args.runs_per_task is not None and args.runs_per_task < 1:
        raise UserError(f"--runs-per-task {args.runs_per_task}: must be ≥ 1")
    if args.no_retry and not args.resume:
        raise UserError("--no-retry: only with --resume")
    if args.dry_run:
        for spec in c.runs:
            print(spec.run_id, command(spec, f"runs/{c.name}"))
        return 0
    out = args.out or Path("runs") / f"campaign-{c.name}"
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"--out {out}: cannot create the folder: {exc.strerror}") from None
    show = not args.quiet and sys.stderr.isatty()
    with dask_client(args.scheduler, args.workers) as client:
        if show:
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                TextColumn,
                TimeElapsedColumn,
                TimeRemainingColumn,
            )

            with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                          TextColumn("ETA"), TimeRemainingColumn(), transient=False) as bar:
                task = bar.add_task(c.name, total=len(c.runs))

                def progress(done: int, total: int, passed: int, failed: int) -> None:
                    bar.update(task, completed=done, description=f"{c.name}: {passed} passed, {failed} failed")

                s = run_campaign(c, out, client, resume=args.resume, retry=not args.no_retry,
                                 runs_per_task=args.runs_per_task, on_progress=progress)
        else:
            s = run_campaign(c, out, client, resume=args.resume, retry=not args.no_retry,
                             runs_per_task=args.runs_per_task)
    if not args.quiet:
        print(f"{c.name}: {s.ran} runs in {s.wall_s:.1f} s on {s.workers} workers "
              f"({s.skipped} already done), {s.passed} passed, {s.ran - s.passed - s.failed} did not, "
              f"{s.failed} failed to run; results in {out}/results")
        over = f" ({1e3 * s.overhead_s:.1f} ms per empty task" if s.overhead_s == s.overhead_s else ""
        over += (f", {s.run_s:.3f} s per run)" if s.run_s == s.run_s else ")") if over else ""
        print(f"{s.tasks} tasks, up to {s.runs_per_task} runs with faults per task{over}"
              + (f"; {s.retried} failed runs run again" if s.retried else ""))
    if s.interrupted:
        print(f"interrupted: shipsync campaign run {args.campaign} --out {out} --resume continues", file=sys.stderr)
        return 130
    return 0


def _report(args: argparse.Namespace) -> int:
    from shipsync.campaign.report import write_report

    page = write_report(args.dir, x=args.x, y=args.y, worst=args.worst)
    print(f"wrote {page}")
    return 0


def _rerun(args: argparse.Namespace) -> int:
    from shipsync.campaign.execute import simulate_run
    from shipsync.campaign.results import read_results
    from shipsync.campaign.spec import RunSpec

    compared = ("max_error_xy_m", "rms_error_xy_m", "min_separation_m")
    data = read_results(args.dir, columns=["run_id", "spec", "state_digest", "status", "engine", *compared])
    try:
        i = data["run_id"].index(args.run)
    except ValueError:
        raise UserError(f"{args.dir}: no run {args.run!r} in the results") from None
    spec = RunSpec.from_json(data["spec"][i])
    out = args.out or args.dir / "rerun" / args.run
    out.mkdir(parents=True, exist_ok=True)
    r = simulate_run(spec, out)
    from shipsync.engine.metrics import write_metrics

    write_metrics(out / "metrics.json", r.metrics)
    if data["engine"][i] == "batch":  # the batch engine's numbers agree to 1e-9 relative, not to the bit
        import math

        def same(a: float | None, b: float) -> bool:
            if a is None or b != b:
                return a is None and b != b
            return abs(a - b) <= 1e-9 * max(abs(a), abs(b), 1e-12)

        ok = all(same(data[k][i], r.metrics[k]) for k in compared) and not math.isnan(r.metrics["steps"])
        print(f"{args.run}: {', '.join(compared)} {'equal' if ok else 'DIFFER from'} the campaign's (batch engine, "
              f"to 1e-9 relative); wrote {out}/run.mcap, {out}/metrics.json")
        return 0 if ok else 1
    want, got = data["state_digest"][i], r.metrics["state_digest"]
    print(f"{args.run}: state digest {got[:16]}… {'equals' if got == want else 'DIFFERS from'} the campaign's"
          f"{'' if got == want else f' ({str(want)[:16]}…)'}; wrote {out}/run.mcap, {out}/metrics.json")
    return 0 if got == want else 1
