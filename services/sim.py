"""``shipsync sim SCENARIO``: the whole loop in one process, as fast as it goes (:mod:`shipsync.engine.sim`).

The nodes are stepped in the order the distributed lockstep run uses, so ``shipsync up --clock lockstep``
reproduces this run bit for bit (same ``state_digest``), faults included: the scenario's ``[[faults]]``
and ``--fault`` (as given to ``shipsync up``) run on the engine's wire delivery, as in the services.
Writes ``DIR/run.mcap`` (the logger's layout: with faults, what reached the wire and the FaultEvents on
``faults/{service}``), ``DIR/metrics.json`` and ``DIR/report.png``.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from shipsync.config.cliargs import add_node_argument, foxglove_rate
from shipsync.config.scenario import load_scenario, parse_set_option
from shipsync.engine.faults import Fault, parse_fault
from shipsync.engine.metrics import write_metrics
from shipsync.engine.sim import SIM_RUN_ID, SimRun, WireDelivery, run_scenario, simulate
from shipsync.errors import ScenarioError, UserError

__all__ = ["SIM_RUN_ID", "add_arguments", "run", "simulate"]


def _fault(text: str) -> Fault:
    try:
        return parse_fault(text)
    except ScenarioError as exc:  # argparse makes it the one-line usage error, exit 2
        raise argparse.ArgumentTypeError(str(exc)) from None


def _set(text: str) -> tuple[str, object]:
    try:
        return parse_set_option(text)
    except ScenarioError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", help="a shipped scenario's name (shipsync scenarios lists them) or a TOML file")
    p.add_argument("--duration", type=float, help="simulated seconds (default: the scenario's)")
    p.add_argument("--seed", type=int, help="random seed (default: the scenario's)")
    p.add_argument("--out", type=Path, help="output folder (default: runs/sim-<scenario>); the files of a run "
                   "already there are moved to DIR/previous/RUN_ID first")
    p.add_argument("--fault", action="append", default=[], type=_fault, metavar="KIND,key=GLOB,...",
                   help="inject a fault, e.g. drop,key=meas/*,p=0.3 (repeatable; as shipsync up --fault: "
                        "after the scenario's [[faults]], in every service that puts a matching key)")
    p.add_argument("--set", action="append", default=[], type=_set, metavar="KEY=VALUE", dest="overrides",
                   help="override a scenario key, e.g. environment.current_speed=0.5 (repeatable; VALUE in TOML)")
    p.add_argument("--no-mcap", action="store_true", help="do not write run.mcap")
    p.add_argument("--foxglove-hz", type=foxglove_rate, default=None, metavar="HZ",
                   help="ship transforms for Foxglove's 3D panel per second of sim time in run.mcap, beside the "
                        "hulls (default 10; 0: neither)")
    p.add_argument("--no-report", action="store_true", help="do not draw report.png")
    p.add_argument("--quiet", action="store_true", help="no progress bar or summary table")
    add_node_argument(p)


def _table(metrics: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"shipsync sim — {metrics['scenario']}", show_header=True)
    t.add_column("metric")
    t.add_column("value", justify="right")
    for k, v in metrics.items():
        t.add_row(k, f"{v:.6g}" if isinstance(v, float) else str(v))
    Console(stderr=False).print(t)


def run(args: argparse.Namespace) -> int:
    sc = load_scenario(args.scenario, dict(args.overrides))
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise UserError(f"--duration {args.duration}: must be a positive number of seconds")
    if args.seed is not None and args.seed < 0:
        raise UserError(f"--seed {args.seed}: must be ≥ 0")
    sc = sc.with_overrides(duration_s=args.duration, seed=args.seed, nodes=args.node)
    out = args.out or Path("runs") / f"sim-{sc.name}"
    from shipsync.log.outputs import set_aside_previous_run

    # a re-used folder never mixes two runs: the earlier one goes to DIR/previous/RUN_ID
    set_aside_previous_run(out, say=lambda line: print(f"shipsync sim: {line}", file=sys.stderr))
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"--out {out}: cannot create the folder: {exc.strerror}") from None

    def go(progress: Callable[[int, int], None] | None = None) -> SimRun:
        return run_scenario(sc, out, faults=args.fault, mcap=not args.no_mcap, keep_series=not args.no_report,
                       progress=progress, foxglove_hz=args.foxglove_hz)

    if sys.stderr.isatty() and not args.quiet:
        from rich.progress import Progress

        with Progress(transient=True) as bar:
            task = bar.add_task(f"sim {sc.name}", total=sc.steps)
            r = go(lambda k, n: bar.update(task, completed=k))
    else:
        r = go()
    write_metrics(out / "metrics.json", r.metrics)
    if not args.no_report:
        from shipsync.engine.report import draw_report

        draw_report(r.acc, out / "report.png")
    if not args.quiet:
        _table(r.metrics)
        if isinstance(r.delivery, WireDelivery):
            print(f"{len(r.delivery.events)} faults injected")
        print(f"wrote {out}/metrics.json" + ("" if args.no_mcap else f", {out}/run.mcap")
              + ("" if args.no_report else f", {out}/report.png"))
    return 0
