"""The sliding least-squares slope (shipsync.ship.slope): the O(1) window against its two-pass reference."""

from __future__ import annotations

import math
import random

import pytest
from shipsync.config.scenario import load_scenario
from shipsync.engine.sim import run_scenario
from shipsync.nodes.builtin import MonitorNode
from shipsync.ship.slope import SlidingSlope, window_slope

TOL = 1e-9  # |Δb| ≤ TOL (1 + |b|), the tolerance shipsync.ship.slope documents


def test_reference_is_the_least_squares_slope_of_a_line() -> None:
    """d = 3 − 0.5 t exactly on any set of times: slope −0.5 (to round-off)."""
    ts = [0.1 * k + 0.03 * (k % 3) for k in range(40)]
    assert window_slope([(t, 3.0 - 0.5 * t) for t in ts]) == pytest.approx(-0.5, rel=1e-12)


@pytest.mark.parametrize("seed", range(20))
def test_sliding_slope_equals_the_reference_over_random_windows(seed: int) -> None:
    """Samples at irregular times (gaps, bursts), separations of any size and noise, a window of any
    length: after every sample the sliding sums give the slope of the window's samples."""
    rng = random.Random(seed)
    window = rng.choice((0.5, 5.0, 30.0))
    t = rng.uniform(-100.0, 1e5)
    d0, v, noise = rng.uniform(1.0, 1e4), rng.uniform(-5.0, 5.0), rng.choice((0.0, 0.01, 3.0))
    s = SlidingSlope()
    worst = 0.0
    for _ in range(2000):
        t += rng.choice((0.1, 0.1, 0.1, 0.2, 1.0, rng.uniform(1e-3, 2.0)))
        s.append(t, d0 + v * t * 1e-4 + noise * rng.gauss(0.0, 1.0))
        s.drop_before(t - window)
        xs = list(s.samples)
        assert xs[0][0] >= t - window and xs[-1][0] == t  # the window holds what it should
        if len(xs) >= 3:
            b = window_slope(xs)
            worst = max(worst, abs(s.slope() - b) / (1.0 + abs(b)))
    assert worst <= TOL


def test_a_constant_separation_has_zero_slope_exactly() -> None:
    s = SlidingSlope()
    for k in range(200):
        s.append(0.1 * k, 45.0)
        s.drop_before(0.1 * k - 5.0)
    assert s.slope() == 0.0 and len(s) in (50, 51) and s.span() == pytest.approx(5.0, abs=0.11)


def test_the_monitor_reports_the_reference_closing_speed_every_tick() -> None:
    """On a shipped scenario with noisy fixes, the monitor's closing speed at every tick equals minus the
    reference slope of the separations it holds."""
    sc = load_scenario("paper-noisy").with_overrides(duration_s=120.0)
    worst = [0.0, 0]

    def hook(d):  # type: ignore[no-untyped-def]
        mon = d.nodes[d.names.index("monitor")]
        assert isinstance(mon, MonitorNode)

        def on_tick(_k: int, _t: float) -> None:
            xs = list(mon._samples.samples)
            if len(xs) >= 3 and xs[-1][0] - xs[0][0] >= 0.5 * mon.window - 1e-9:
                ref = -window_slope(xs)
                worst[0] = max(worst[0], abs(mon.closing - ref) / (1.0 + abs(ref)))
                worst[1] += 1
        return on_tick

    run_scenario(sc, None, mcap=False, on_tick=hook)
    assert worst[1] > 1000 and worst[0] <= TOL
    assert math.isfinite(worst[0])
