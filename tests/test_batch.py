"""The batch engine against the scalar engine: every logged state (η, ν of both ships every tick) and the
metrics to 1e-9 relative, over the shipped scenarios it covers and over random parameter draws."""

from __future__ import annotations

import math
import random
from dataclasses import replace
from typing import Any

import numpy as np
import pytest
from shipsync.config.scenario import Scenario, load_scenario
from shipsync.engine.batch import BatchUnsupported, check_batch, run_batch, unsupported
from shipsync.engine.sim import run_scenario
from shipsync.wire.contract import ModeKind

REL = 1e-9
METRICS = ("max_error_xy_m", "rms_error_xy_m", "min_separation_m", "steps", "duration_s", "breakaway_ordered_at_s")
# the final errors are differences of positions hundreds of metres large, and come down to micrometres: the
# states' rounding (1e-16 of them) is all of such a difference. They are held to 1e-9 of themselves or of
# 1 (m, deg), whichever is larger
FINAL = ("final_error_xy_m", "final_error_psi_deg", "final_observer_error_m")
# every shipped scenario is fault-free (faults.toml is the fault suite's base run: its faults come from
# the suite, on the command line), so the batch engine covers them all
SUPPORTED = ("paper", "paper-noisy", "station-keeping", "transit", "turn", "approach", "breakaway", "faults")
# the shipped scenarios it refuses, and why: the sea is not batched
UNSUPPORTED = {"sea-state-4": "[waves]", "interaction-close": "[waves]",  # the latter: sea-state-4's sea
               "thruster-failure": "[waves]", "reference-drift": "[references]"}


def test_every_shipped_scenario_is_listed() -> None:
    from pathlib import Path

    import shipsync.scenarios

    names = {p.stem for p in Path(shipsync.scenarios.__file__).parent.glob("*.toml")}
    assert names == set(SUPPORTED) | set(UNSUPPORTED)


@pytest.mark.parametrize("name", sorted(UNSUPPORTED))
def test_unsupported_shipped_scenarios_are_refused(name: str) -> None:
    sc = load_scenario(name)
    why = unsupported(sc)
    assert why is not None and why.startswith(UNSUPPORTED[name])
    with pytest.raises(BatchUnsupported, match="not batched"):
        run_batch([sc.with_overrides(duration_s=5.0)])
    for table, key, value in (("wind", "speed_m_s", 10.0), ("interaction", "enabled", True),
                              ("thrusters", "enabled", True)):
        why = unsupported(load_scenario("transit", {f"{table}.{key}": value}))
        assert why is not None and why.startswith(f"[{table}]")


def scalar(sc: Scenario) -> tuple[dict[str, Any], np.ndarray]:
    rows: list[tuple[float, ...]] = []

    verdicts: set[int] = set()

    def hook(d: Any) -> Any:
        def on(_k: int, _t: float) -> None:
            m, s = d.latest["state/main"], d.latest["state/supply"]
            rows.append((*m.eta, *m.nu, *s.eta, *s.nu))
            verdicts.add(d.latest["safety"].verdict)
        return on

    r = run_scenario(sc, None, mcap=False, on_tick=hook)
    # the monitor's verdicts beside the metrics: a lost station (DEGRADED) is a reason to drop a run too
    return {**r.metrics, "monitor_verdicts": verdicts}, np.array(rows)


def rel_states(batch: np.ndarray, ref: np.ndarray) -> float:
    """Largest |batch − scalar| over every tick and component, relative to that component's largest
    magnitude over the run (a component that passes through zero has no relative error of its own)."""
    scale = np.maximum(np.abs(ref).max(axis=0), 1e-12)
    return float((np.abs(batch - ref) / scale).max())


def rel_metric(a: float, b: float, floor: float = 1e-12) -> float:
    if isinstance(a, float) and math.isnan(a):
        return 0.0 if math.isnan(b) else math.inf
    return abs(a - b) / max(abs(a), abs(b), floor)


def compare(scs: list[Scenario]) -> float:
    br = run_batch(scs, keep_states=True)
    assert br.states is not None
    worst = 0.0
    for b, sc in enumerate(scs):
        m, states = scalar(sc)
        # dropped exactly when the scalar run's safety monitor orders a breakaway or finds the station lost
        if b in br.dropped:
            acted = not math.isnan(m["breakaway_ordered_at_s"]) or ModeKind.DEGRADED in m["monitor_verdicts"]
            assert acted, br.dropped[b]
            continue
        worst = max(worst, rel_states(br.states[:, b, :], states))
        mb = br.metrics[b]
        assert mb is not None
        for k in METRICS:
            worst = max(worst, rel_metric(m[k], mb[k]))
        for k in FINAL:
            worst = max(worst, rel_metric(m[k], mb[k], 1.0))
    assert worst <= REL, worst
    return worst


@pytest.mark.parametrize("name", SUPPORTED)
@pytest.mark.slow
def test_shipped_scenarios_match_the_scalar_engine(name: str) -> None:
    sc = load_scenario(name)
    assert unsupported(sc) is None
    if name != "paper":  # the paper's run in full; the others long enough for every phase that starts early
        sc = sc.with_overrides(duration_s=min(sc.duration_s, 450.0 if name == "breakaway" else 200.0))
    compare([sc])


def test_what_is_not_covered_is_refused() -> None:
    sc = load_scenario("faults").with_overrides(duration_s=10.0)
    cases = {
        "[[faults]]": replace(sc, faults=({"kind": "drop", "key": "meas/supply"},)),
        "user nodes": sc.with_overrides(nodes=["controller=mypkg.pd:PD"]),
        "'tracking'": load_scenario("faults", {"controller.law": "tracking"}),
        "'full-state'": load_scenario("faults", {"controller.law": "full-state"}),
    }
    for what, bad in cases.items():
        why = unsupported(bad)
        assert why is not None and what in why
        with pytest.raises(BatchUnsupported, match="run 0"):
            run_batch([sc, bad][1:])


def draws(n: int, seed: int) -> list[Scenario]:
    rng = random.Random(seed)
    out = []
    for _ in range(n):
        base = rng.choice(["station-keeping", "transit", "paper-noisy", "turn"])
        over: dict[str, Any] = {
            "environment.current_speed": rng.uniform(0.0, 1.0),
            "environment.current_dir_deg": rng.uniform(-180.0, 180.0),
            "offset.x": rng.uniform(-20.0, 20.0),
            "offset.y": rng.uniform(40.0, 70.0),
            "controller.omega_c": rng.uniform(0.03, 0.08),
            "controller.omega_o": rng.uniform(0.2, 0.5),
            "sensor.sigma_pos_m": rng.choice([0.0, rng.uniform(0.0, 0.5)]),
            "environment.bias_sigma": rng.choice([[0.0, 0.0, 0.0], [rng.uniform(0, 3e4), 2e4, 2e5]]),
        }
        sc = load_scenario(base, over).with_overrides(duration_s=60.0, seed=rng.randrange(1 << 20))
        out.append(sc)
    return out


@pytest.mark.slow
def test_random_draws_in_one_batch_match_the_scalar_engine() -> None:
    """Mixed draws cannot share a batch (rates and observer starts differ): one batch per shared timing."""
    groups: dict[Any, list[Scenario]] = {}
    for sc in draws(12, 2026):
        groups.setdefault(sc.controller.observer_init, []).append(sc)
    for scs in groups.values():
        check_batch(scs)
        compare(scs)


def test_mixed_timing_is_refused() -> None:
    a = load_scenario("paper").with_overrides(duration_s=10.0)
    with pytest.raises(BatchUnsupported, match="differ"):
        check_batch([a, a.with_overrides(duration_s=20.0)])


def test_a_run_the_safety_monitor_would_break_away_is_dropped() -> None:
    near = load_scenario("transit", {"supply.eta0": [0.0, 20.0, 45.0]}).with_overrides(duration_s=30.0)
    ok = load_scenario("transit").with_overrides(duration_s=30.0)
    assert not math.isnan(run_scenario(near, None, mcap=False).metrics["breakaway_ordered_at_s"])
    r = run_batch([ok, near])
    assert list(r.dropped) == [1] and "safety monitor" in r.dropped[1]
    assert r.metrics[1] is None and r.metrics[0] is not None


@pytest.mark.slow
def test_digest_is_the_batch_states_sha256() -> None:
    import hashlib
    import struct

    sc = load_scenario("transit").with_overrides(duration_s=70.0)  # 701 ticks: blocks and a remainder
    full = run_batch([sc, sc.with_overrides(seed=9)], keep_states=True, digest=True)
    rolling = run_batch([sc, sc.with_overrides(seed=9)], digest=True)
    assert full.states is not None
    for b in range(2):
        h = hashlib.sha256()
        for row in full.states[:, b, :]:
            h.update(struct.pack("<12d", *row))
        m, r = full.metrics[b], rolling.metrics[b]
        assert m is not None and r is not None
        assert m["state_digest"] == r["state_digest"] == h.hexdigest()


@pytest.mark.slow
def test_mixed_batches_match_the_scalar_engine(monkeypatch: pytest.MonkeyPatch) -> None:
    """One batch of different plans (autopilot beside DP), approaches beside none, wave motion, bias on
    some runs only; then again with the references integrated on the arrays instead of tabled."""
    from shipsync.engine import batch

    waves = {"sensor.wave_amp_m": 0.5, "sensor.wave_psi_amp_deg": 0.3, "sensor.wave_period_s": 7.0}
    scs = [
        load_scenario("approach", waves),
        load_scenario("turn"),
        load_scenario("transit", {"environment.bias_sigma": [2.0e4, 2.0e4, 2.0e5], "offset.frame": "earth"}),
        load_scenario("station-keeping", {"controller.observer_init": "fit"}),
        load_scenario("paper-noisy", {"controller.observer_init": "fit", **waves}),
    ]
    scs = [sc.with_overrides(duration_s=80.0) for sc in scs]
    check_batch(scs)
    compare(scs)
    monkeypatch.setattr(batch._References, "TABLE_ROWS", 0)
    compare(scs)


@pytest.mark.parametrize(("name", "over"), [
    ("station-keeping", {"rates.sensor_hz": 5.0}),
    ("transit", {"rates.sensor_hz": 2.0, "rates.tick_hz": 20.0}),
    # fixes older than max_meas_age_s between two: the observer predicts, the watchdog degrades
    ("paper", {"rates.sensor_hz": 1.0, "controller.max_meas_age_s": 0.5}),
])
@pytest.mark.slow
def test_slower_sensors_match_the_scalar_engine(name: str, over: dict[str, Any]) -> None:
    sc = load_scenario(name, over).with_overrides(duration_s=90.0)
    assert sc.sensor_every > 1
    compare([sc, sc.with_overrides(seed=77)])
