"""``shipsync capability SCENARIO``: the station-keeping capability polar (:mod:`shipsync.campaign.capability`).

For each direction every ``--step-deg`` relative to the main ship's heading over the evaluation window (its
circular mean, or at ``--heading-at S``), the largest current speed, wind speed or significant wave height
(``--sweep current|wind|hs``, the others as the scenario has them) at which the run meets ``--criterion``,
by bisection on a Dask cluster (local, or ``--scheduler``). ``--lost-thruster NAME``: the same with the
supply ship's thrusters modelled, all working and with NAME lost, both on one polar. Writes
``OUT/capability.png`` (polar), ``OUT/capability.csv`` and ``OUT/capability.parquet``.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

from shipsync.campaign.capability import SWEEPS
from shipsync.config.scenario import THRUSTER_NAMES
from shipsync.errors import ScenarioError, UserError

if TYPE_CHECKING:
    from shipsync.campaign.capability import Sweep

DEFAULT_CRITERION = "max_error_xy_m < 5 and min_separation_m > 35"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", help="a shipped scenario's name or a TOML file")
    p.add_argument("--criterion", default=DEFAULT_CRITERION, help=f"station kept when (default: {DEFAULT_CRITERION})")
    p.add_argument("--step-deg", type=float, default=15.0, help="direction step (default 15°)")
    p.add_argument("--sweep", choices=tuple(SWEEPS), default="current",
                   help="what is swept, its direction key rotated: " + "; ".join(
                       f"{s.name}: {s.key} ({s.dir_key}, where it {s.sense})" for s in SWEEPS.values())
                   + " (default current)")
    p.add_argument("--max", "--max-speed", dest="max_value", type=float, metavar="X",
                   help="highest value tried, in the sweep's unit (default: " + ", ".join(
                       f"{s.name} {s.max_value:g} {s.unit}" for s in SWEEPS.values()) + ")")
    p.add_argument("--tol", type=float, help="bisection tolerance, in the sweep's unit (default: " + ", ".join(
        f"{s.name} {s.tol:g} {s.unit}" for s in SWEEPS.values()) + ")")
    p.add_argument("--duration", type=float, help="simulated seconds of each run (default: the scenario's)")
    p.add_argument("--seed", type=int, help="the runs' seed (default: the scenario's)")
    p.add_argument("--heading-at", type=float, metavar="S", help="directions relative to the main ship's planned "
                   "heading at S seconds (default: its circular mean over the evaluation window)")
    p.add_argument("--lost-thruster", choices=THRUSTER_NAMES, help="with the thrusters modelled ([thrusters] "
                   "enabled): the polar with all working and with this one lost from the start")
    p.add_argument("--scheduler", metavar="tcp://HOST:8786", help="an existing Dask scheduler")
    p.add_argument("--workers", type=int, help="local cluster: worker processes (default: the cores)")
    p.add_argument("--out", type=Path, help="output folder (default: runs/capability-<scenario>)")
    p.add_argument("--quiet", action="store_true")


def run(args: argparse.Namespace) -> int:
    from shipsync.campaign.capability import Direction, capability, reference_heading, thruster_cases
    from shipsync.campaign.criteria import parse_criterion
    from shipsync.campaign.runner import dask_client
    from shipsync.campaign.spec import METRICS
    from shipsync.config.scenario import load_scenario

    sc = load_scenario(args.scenario)
    crit = parse_criterion("station", args.criterion, METRICS, file="--criterion", where="station")
    if not (0 < args.step_deg <= 360 and math.isfinite(args.step_deg)):
        raise UserError(f"--step-deg {args.step_deg}: must be in (0, 360]")
    sw = SWEEPS[args.sweep]
    x_max = sw.max_value if args.max_value is None else args.max_value
    tol = sw.tol if args.tol is None else args.tol
    if not (x_max > 0 and math.isfinite(x_max)):
        raise UserError(f"--max {x_max}: must be > 0")
    try:
        load_scenario(args.scenario, {sw.key: x_max})
    except ScenarioError as exc:
        raise UserError(f"--max {x_max:g}: {sw.key} {exc.reason}") from None
    if not (0 < tol < x_max):
        raise UserError(f"--tol {tol}: must be > 0 and < --max ({x_max:g} {sw.unit})")
    if args.duration is not None and not (args.duration > 0 and math.isfinite(args.duration)):
        raise UserError(f"--duration {args.duration}: must be a positive number of seconds")
    if args.seed is not None and args.seed < 0:
        raise UserError(f"--seed {args.seed}: must be ≥ 0")
    if args.heading_at is not None and not (args.heading_at >= 0 and math.isfinite(args.heading_at)):
        raise UserError(f"--heading-at {args.heading_at}: must be a time ≥ 0 in seconds")
    out = args.out or Path("runs") / (f"capability-{sc.name}" + ("" if sw.name == "current" else f"-{sw.name}"))
    out.mkdir(parents=True, exist_ok=True)
    if args.duration is not None:
        sc = sc.with_overrides(duration_s=args.duration)
    if args.heading_at is not None and args.heading_at > sc.duration_s:
        raise UserError(f"--heading-at {args.heading_at}: after the run's end ({sc.duration_s:g} s)")
    heading = reference_heading(sc, args.heading_at)
    cases = [("", args.scenario)]
    if args.lost_thruster:
        cases = thruster_cases(args.scenario, args.lost_thruster, out)
    results: list[tuple[str, list[Direction]]] = []
    with dask_client(args.scheduler, args.workers) as client:
        for label, scenario in cases:
            name = label or sc.name

            def step(k: int, n: int, name: str = name) -> None:
                print(f"{name}: bisection step {k}/{n}")

            dirs = capability(client, scenario, crit, sweep=sw, step_deg=args.step_deg, x_max=x_max, tol=tol,
                              duration_s=args.duration, seed=args.seed, heading=heading,
                              on_step=None if args.quiet else step)
            results.append((label, dirs))
    rows: dict[str, list[Any]] = {k: [] for k in ("case", "sweep", "key", "unit", "rel_dir_deg", "dir_key", "dir_deg",
                                                   "capability", "fails_at", "at_least", "runs", "heading_deg")}
    for label, dirs in results:
        for d in dirs:
            for k, v in (("case", label or "scenario"), ("sweep", sw.name), ("key", sw.key), ("unit", sw.unit),
                         ("rel_dir_deg", d.rel_deg), ("dir_key", sw.dir_key), ("dir_deg", d.dir_deg),
                         ("capability", d.capability), ("fails_at", None if d.capped else d.hi),
                         ("at_least", d.capped), ("runs", d.runs), ("heading_deg", heading.deg)):
                rows[k].append(v)
    import pyarrow as pa
    import pyarrow.csv as pcsv
    import pyarrow.parquet as pq

    table = pa.table(rows)
    pq.write_table(table, out / "capability.parquet")
    pcsv.write_csv(table, out / "capability.csv")
    _polar(results, sc.name, args.criterion, sw, x_max, heading, out / "capability.png")
    if not args.quiet:
        when = "its circular mean over the evaluation window" if heading.at_s is None else f"at {heading.at_s:g} s"
        print(f"relative to the main ship's planned heading {heading.deg:.1f}° ({when}); over the window it "
              f"strays {heading.spread_min_deg:+.1f}° … {heading.spread_max_deg:+.1f}° from it")
        for label, dirs in results:
            for d in dirs:
                print(f"{label + ': ' if label else ''}{d.rel_deg:6.1f}°  {'≥' if d.capped else ' '}"
                      f"{d.capability:.3f} {sw.unit}")
        print(f"wrote {out}/capability.png, capability.csv, capability.parquet")
    return 0


def _polar(results: list[tuple[str, list[Any]]], name: str, criterion: str, sw: Sweep, x_max: float,
           heading: Any, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(6.5, 6.8))
    ax: Any = fig.add_subplot(projection="polar")  # a PolarAxes (matplotlib types it as Axes)
    ax.set_theta_zero_location("N")   # the bow up, angles clockwise, as a DP capability plot
    ax.set_theta_direction(-1)
    for (label, dirs), color in zip(results, ("tab:blue", "tab:red", "tab:green"), strict=False):
        th = [math.radians(d.rel_deg) for d in dirs] + [math.radians(dirs[0].rel_deg)]
        r = [d.capability for d in dirs] + [dirs[0].capability]
        ax.plot(th, r, "o-", color=color, label=label or None)
        ax.fill(th, r, alpha=0.15, color=color)
    if any(label for label, _ in results):
        ax.legend(loc="lower left", bbox_to_anchor=(-0.12, -0.12), fontsize=8)
    ax.set_rlim(0, x_max)
    when = "mean over the evaluation window" if heading.at_s is None else f"at {heading.at_s:g} s"
    ax.set_title(f"{name}: {sw.quantity} [{sw.unit}] kept within\n{criterion}\n(direction it {sw.sense}, relative "
                 f"to the main ship's heading {heading.deg:.0f}°, {when})", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
