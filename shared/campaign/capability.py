"""Station-keeping capability: per environment direction, the largest current speed, wind speed or
significant wave height (whichever is swept, the others as the scenario has them) at which the supply ship
still keeps station (a criterion on the run's metrics), found by bisection, like a DP capability plot.

Directions are every ``step_deg`` relative to the main ship's heading *at the time the station keeping is
judged* (:func:`reference_heading`): the circular mean of its planned heading over the evaluation window
(``[evaluation] start_s`` to the end), or its planned heading at ``heading_at`` seconds. The swept
quantity stays earth-fixed over the run, as at sea, and its direction key is ``heading + direction``
(:data:`SWEEPS`: the current's ``environment.current_dir_deg``, where it sets towards; the wind's
``wind.direction_deg`` and the waves' ``waves.direction_deg``, where they come from, as the scenario file
has them), so each run is a plain ``shipsync sim`` of the scenario with two ``--set`` overrides. A main
ship that turns inside the window sees the relative direction change by the turn; :func:`reference_heading`
reports that spread beside the polar.

Each bisection step is one batch of runs on the cluster, one per direction still open; the runs use the
scenario's seed (the same wave and gust realisation, scaled), so the same call gives the same polar. It
assumes that what fails at one value fails at every higher one.

:func:`thruster_cases` writes the scenario variants for "with one thruster lost": ``[thrusters]`` enabled,
all working, and the same with a thruster ``lost`` from the start.
"""

from __future__ import annotations

import math
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from shipsync.campaign.criteria import Criterion
from shipsync.campaign.execute import execute_run
from shipsync.campaign.spec import RunSpec
from shipsync.config.scenario import THRUSTER_NAMES, Scenario, load_scenario, scenario_path
from shipsync.nodes.builtin import reference_for


@dataclass(frozen=True)
class Sweep:
    """What the capability sweeps: the scenario key of a magnitude and the key of its direction (degrees,
    earth frame, in that key's own sense), with the default range and bisection tolerance."""

    name: str
    key: str
    dir_key: str
    quantity: str     # in words, for the plot
    unit: str
    sense: str        # what the direction key says: "sets towards" or "comes from"
    max_value: float  # default highest value tried
    tol: float        # default bisection tolerance, in ``unit``


SWEEPS: dict[str, Sweep] = {s.name: s for s in (
    Sweep("current", "environment.current_speed", "environment.current_dir_deg", "current speed", "m/s",
          "sets towards", 3.0, 0.05),
    Sweep("wind", "wind.speed_m_s", "wind.direction_deg", "wind speed", "m/s", "comes from", 40.0, 0.5),
    Sweep("hs", "waves.hs_m", "waves.direction_deg", "significant wave height", "m", "comes from", 10.0, 0.1),
)}


@dataclass(frozen=True)
class Heading:
    """The main ship's heading the directions are relative to, and how far its planned heading strays from
    it over the evaluation window (degrees)."""

    deg: float
    spread_min_deg: float
    spread_max_deg: float
    at_s: float | None  # None: the circular mean over the window


def reference_heading(sc: Scenario, at_s: float | None = None) -> Heading:
    """The main ship's planned heading (the helm's reference, :func:`~shipsync.nodes.builtin.reference_for`)
    at ``at_s``, or by default its circular mean over the evaluation window; and the least and largest
    deviation of the planned heading from it over the window (0 for a ship on a straight course)."""
    ref = reference_for(sc)
    k0 = min(sc.steps, max(0, round(sc.evaluation.start_s / sc.dt)))
    stride = max(1, round(1.0 / sc.dt))  # the plan's heading once a second is plenty: it turns at ≤ r_max
    ks = sorted({*range(k0, sc.steps + 1, stride), sc.steps})
    psis = [ref.sample(k)[0][2] for k in ks]
    if at_s is not None:
        psi0 = ref.sample(min(sc.steps, max(0, round(at_s / sc.dt))))[0][2]
    else:
        psi0 = math.atan2(sum(math.sin(p) for p in psis), sum(math.cos(p) for p in psis))
    dev = [math.degrees(math.remainder(p - psi0, math.tau)) for p in psis]
    return Heading(math.degrees(psi0) % 360.0, min(dev), max(dev), at_s)


def thruster_cases(scenario: str, lost: str, folder: Path) -> list[tuple[str, str]]:
    """(label, scenario file) for the capability with thrusters: ``[thrusters]`` enabled with all working,
    and with ``lost`` lost from the start, each a file in ``folder`` whose ``base`` is ``scenario`` (the
    workers of a cluster need ``folder`` at the same path)."""
    if lost not in THRUSTER_NAMES:
        raise ValueError(f"unknown thruster {lost!r}")
    base = scenario_path(scenario).resolve()
    sc = load_scenario(scenario)
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for label, fault in (("all thrusters", ""), (f"{lost} lost", f'\n[[thrusters.faults]]\nat_s = 0.0\n'
                                                              f'thruster = "{lost}"\nkind = "lost"\n')):
        name = f"{sc.name}-thrusters" + (f"-{lost}-lost" if fault else "")
        path = folder / f"{name}.toml"
        path.write_text(f"# the capability's variant of {base}\nbase = {str(base)!r}\nname = {name!r}\n\n"
                        f"[thrusters]\nenabled = true\n{fault}", encoding="utf-8")
        load_scenario(path)  # valid, or a one-line error now rather than on every worker
        out.append((label, str(path)))
    return out


@dataclass
class Direction:
    rel_deg: float            # relative to the main ship's heading
    dir_deg: float            # as the sweep's direction key (earth frame)
    lo: float                 # largest value known to pass
    hi: float                 # smallest value known to fail (x_max when none failed)
    capped: bool = False      # passed at x_max: the capability is at least that
    runs: int = 0

    @property
    def capability(self) -> float:
        return self.lo


def capability(client: Any, scenario: str, criterion: Criterion, *, sweep: Sweep | str = "current",
               step_deg: float = 15.0, x_max: float | None = None, tol: float | None = None,
               duration_s: float | None = None, seed: int | None = None, heading: Heading | None = None,
               on_step: Callable[[int, int], None] | None = None) -> list[Direction]:
    """The capability polar of ``scenario`` (a shipped name or a file) for ``sweep`` (:data:`SWEEPS`:
    ``current``, ``wind`` or ``hs``), bisected between 0 and ``x_max`` to ``tol`` (defaults: the sweep's),
    relative to ``heading`` (default: :func:`reference_heading` of the scenario with ``duration_s``). Raises
    :class:`~shipsync.errors.ScenarioError` when ``x_max`` is beyond what the scenario key allows."""
    sw = SWEEPS[sweep] if isinstance(sweep, str) else sweep
    x_max = sw.max_value if x_max is None else x_max
    tol = sw.tol if tol is None else tol
    load_scenario(scenario, {sw.key: float(x_max), sw.dir_key: 0.0})  # x_max allowed, or one line now
    sc = load_scenario(scenario)
    if duration_s is not None:
        sc = sc.with_overrides(duration_s=duration_s)
    heading_deg = (heading or reference_heading(sc)).deg
    seed = sc.seed if seed is None else seed
    n = max(1, round(360.0 / step_deg))
    dirs = [Direction(i * step_deg, (heading_deg + i * step_deg) % 360.0, 0.0, x_max) for i in range(n)]
    counter = [0]
    call = uuid.uuid4().hex  # the task keys of this call alone: id() of a list may recur, keys live on

    def batch(points: Sequence[tuple[Direction, float]]) -> list[bool]:
        specs = []
        for d, v in points:
            counter[0] += 1
            ov = ((sw.key, float(v)), (sw.dir_key, d.dir_deg))
            specs.append(RunSpec(f"c{counter[0]:06d}", scenario, seed, duration_s, ov, (), ov))
            d.runs += 1
        futs = client.map(execute_run, specs, criteria=[criterion], pure=False,
                          key=[f"capability-{s.run_id}-{call}" for s in specs])
        return [bool(r["pass"]) for r in client.gather(futs)]

    steps = 1 + max(0, math.ceil(math.log2(x_max / tol))) if tol > 0 else 1
    # first batch: does it hold at x_max (then the capability is at least x_max)?
    for d, ok in zip(dirs, batch([(d, x_max) for d in dirs]), strict=True):
        if ok:
            d.lo, d.capped = x_max, True
    if on_step is not None:
        on_step(1, steps)
    step = 1
    while True:
        open_ = [d for d in dirs if not d.capped and d.hi - d.lo > tol]
        if not open_:
            break
        mids = [(d, 0.5 * (d.lo + d.hi)) for d in open_]
        for (d, v), ok in zip(mids, batch(mids), strict=True):
            if ok:
                d.lo = v
            else:
                d.hi = v
        step += 1
        if on_step is not None:
            on_step(step, steps)
    return dirs
