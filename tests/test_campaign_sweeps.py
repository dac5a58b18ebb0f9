"""The capability polar for each swept quantity (current speed, wind speed, significant wave height): finite
and positive, the direction key rotated with the relative direction, and never larger when the criterion
is tightened. On an in-process Dask cluster (one worker thread), coarse directions, four bisection steps."""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Any

import pytest
from shipsync.campaign.capability import SWEEPS, capability, reference_heading
from shipsync.campaign.criteria import parse_criterion
from shipsync.campaign.spec import METRICS
from shipsync.config.scenario import load_scenario
from shipsync.errors import ScenarioError

# sweep: (highest value tried, tolerance): 1 + log2(max / tol) = 4 batches of 4 runs of 20 s of `faults`
CASES = {"current": (2.0, 0.25), "wind": (60.0, 7.5), "hs": (20.0, 2.5)}
LOOSE, TIGHT = "max_error_xy_m < 5 and min_separation_m > 35", "max_error_xy_m < 3.5 and min_separation_m > 35"


@pytest.fixture(scope="module")
def client() -> Iterator[Any]:
    from distributed import Client, LocalCluster

    with LocalCluster(processes=False, n_workers=1, threads_per_worker=1, dashboard_address=None) as cluster, \
            Client(cluster) as c:
        yield c


def test_every_sweep_is_a_scenario_key_pair() -> None:
    assert set(SWEEPS) == {"current", "wind", "hs"}
    for sw in SWEEPS.values():
        sc = load_scenario("faults", {sw.key: sw.max_value, sw.dir_key: 123.0})  # both keys, the default allowed
        assert f"# {sw.key}={sw.max_value!r}" in sc.text and f"# {sw.dir_key}=123.0" in sc.text
        assert 0 < sw.tol < sw.max_value


@pytest.mark.slow
@pytest.mark.timeout(120)
@pytest.mark.parametrize("sweep", list(CASES))
def test_capability_per_sweep_is_positive_and_shrinks_with_a_tighter_criterion(client: Any, sweep: str) -> None:
    x_max, tol = CASES[sweep]
    polars = {}
    for text in (LOOSE, TIGHT):
        crit = parse_criterion("station", text, METRICS)
        polars[text] = capability(client, "faults", crit, sweep=sweep, step_deg=90.0, x_max=x_max, tol=tol,
                                  duration_s=20.0)
    loose, tight = polars[LOOSE], polars[TIGHT]
    # judged over 5–20 s the main ship holds 0°: the direction key is the relative direction
    assert [d.rel_deg for d in loose] == [d.dir_deg for d in loose] == [0.0, 90.0, 180.0, 270.0]
    for d in loose + tight:
        assert math.isfinite(d.capability) and 0.0 < d.capability <= x_max
        assert d.capped or d.hi - d.lo <= tol + 1e-12  # bisected to the tolerance, or held at x_max
    assert any(not d.capped for d in loose)  # somewhere the swept quantity wins before x_max
    # the same runs judged more strictly: never a larger capability, and somewhere a smaller one
    assert all(t.capability <= lo.capability for t, lo in zip(tight, loose, strict=True))
    assert any(t.capability < lo.capability for t, lo in zip(tight, loose, strict=True))


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_the_direction_key_is_rotated_from_the_heading(client: Any) -> None:
    """``faults`` turns 0° → 10° from 20 s: relative to its planned heading at 40 s, the waves' direction key
    (where they come from) is that heading + the relative direction."""
    heading = reference_heading(load_scenario("faults"), 40.0)
    h = heading.deg
    assert 1.0 < h < 10.0
    crit = parse_criterion("station", "max_error_xy_m < 1000", METRICS)
    dirs = capability(client, "faults", crit, sweep="hs", step_deg=120.0, x_max=2.0, tol=1.0, duration_s=10.0,
                      heading=heading)
    assert [d.rel_deg for d in dirs] == [0.0, 120.0, 240.0]
    assert [d.dir_deg for d in dirs] == pytest.approx([h, h + 120.0, h + 240.0])
    assert all(d.capped and d.runs == 1 for d in dirs)  # a criterion nothing fails: one batch, at x_max


def test_a_sweep_beyond_its_key_is_a_scenario_error(client: Any) -> None:
    crit = parse_criterion("station", LOOSE, METRICS)
    with pytest.raises(ScenarioError, match=r"waves\.hs_m: must be ≥ 0 and ≤ 20"):
        capability(client, "faults", crit, sweep="hs", x_max=25.0)
