"""Fail safe: the independent safety monitor (MonitorNode), the controller's obedience to it, information age
from corrected estimates only, and the blind breakaway; envelopes of the late-fix, estimate-outage and
supply-sensor-outage faults on the faults and the paper scenarios (in process), and one of them over real
processes in lockstep."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest
from shipsync.config.scenario import Scenario, load_scenario
from shipsync.engine.faults import parse_fault
from shipsync.engine.sim import run_faulted
from shipsync.errors import ScenarioError
from shipsync.nodes.builtin import BLIND_SURGE_FRACTION, BLIND_SWAY_FRACTION, ControllerNode, MonitorNode
from shipsync.wire.contract import Estimate, Measurement, ModeKind, Safety

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.timeout(120)


@pytest.fixture(scope="module")
def sc() -> Scenario:
    return load_scenario("faults")


def fixes(k: int, dt: float, supply_y: float, late_s: float = 0.0) -> dict[str, Measurement]:
    """Both ships at 2 m/s north, the supply ship ``supply_y`` m to starboard, fixed at tick k − 1 (put late
    by ``late_s``: stamped that much earlier)."""
    t = (k - 1) * dt - late_s
    return {"meas/main": Measurement(t, "sensor-main", k, "main", (2.0 * t, 0.0, 0.0)),
            "meas/supply": Measurement(t, "sensor-supply", k, "supply", (2.0 * t, supply_y, 0.0))}


def verdict_tick(node: MonitorNode, inboxes) -> tuple[int, Safety]:
    for k, inbox in inboxes:
        (key, msg), = node.step(k, inbox)
        assert key == "safety"
        if msg.verdict == ModeKind.BREAKAWAY:
            return k, msg
    raise AssertionError("no breakaway ordered")


# --------------------------------------------------------------------------------------------
# the monitor, on hand-made fixes
# --------------------------------------------------------------------------------------------

def test_default_limits_are_relative_to_the_station(sc: Scenario) -> None:
    s = sc.safety
    assert (s.min_separation_m, s.breakaway_separation_m) == pytest.approx((35.0, 40.0))  # 50 m station
    assert s.monitor and s.time_to_limit_s == 20.0


def test_closing_speed_and_time_to_limit_order_a_breakaway_when_analytic(sc: Scenario) -> None:
    """Closing at 0.5 m/s from 50 m: the line fit gives 0.5 m/s exactly, the time to the 35 m limit is
    (d − 35)/0.5, below the 20 s horizon once d < 45 m, i.e. for the fix taken after 10 s."""
    node, dt = MonitorNode(sc, sc.seed), sc.dt
    k, msg = verdict_tick(node, ((k, fixes(k, dt, 50.0 - 0.5 * (k - 1) * dt)) for k in range(1, 400)))
    assert (k - 1) * dt == pytest.approx(10.0, abs=dt + 1e-9)
    assert msg.closing_speed_m_s == pytest.approx(0.5, rel=1e-9)
    assert msg.time_to_limit_s == pytest.approx((msg.separation_m - 35.0) / 0.5, rel=1e-9)
    assert msg.time_to_limit_s < 20.0 and msg.danger and "closing at 0.50 m/s" in msg.reason
    # latched, whatever comes next
    (_, again), = node.step(k + 1, fixes(k + 1, dt, 80.0))
    assert again.verdict == ModeKind.BREAKAWAY and again.reason == msg.reason


def test_separation_below_the_breakaway_separation_orders_at_once(sc: Scenario) -> None:
    node = MonitorNode(sc, sc.seed)
    k, msg = verdict_tick(node, ((k, fixes(k, sc.dt, 39.0)) for k in range(1, 10)))
    assert k == 1 and msg.separation_m == pytest.approx(39.0) and "separation 39.0 m < 40 m" in msg.reason
    # a steady 45 m is within the limits: no breakaway
    calm = MonitorNode(sc, sc.seed)
    for k in range(1, 300):
        (_, m), = calm.step(k, fixes(k, sc.dt, 45.0))
        assert m.verdict == ModeKind.SYNCHRONIZED and not m.danger
    assert m.closing_speed_m_s == pytest.approx(0.0, abs=1e-9) and m.time_to_limit_s == -1.0


def test_fixes_too_late_to_correct_order_a_breakaway_after_breakaway_after_s(sc: Scenario) -> None:
    """Every fix 1.05 s old on arrival (over the observer's 1 s correction window): none could correct an
    estimate, so the monitor orders the breakaway once breakaway_after_s has passed since its start."""
    node = MonitorNode(sc, sc.seed)
    late = sc.controller.max_meas_age_s + 0.05
    k, msg = verdict_tick(node, ((k, fixes(k, sc.dt, 50.0, late)) for k in range(0, 400)))
    assert k * sc.dt == pytest.approx(sc.watchdog.breakaway_after_s + sc.dt, abs=1e-9)
    assert "no correcting fix" in msg.reason and msg.fix_age_s > sc.watchdog.breakaway_after_s


def test_a_monitor_switched_off_watches_but_never_orders(tmp_path: Path) -> None:
    p = tmp_path / "off.toml"
    p.write_text('base = "faults"\nname = "off"\n[safety]\nmonitor = false\n')
    node = MonitorNode(load_scenario(p), 0)
    for k in range(1, 50):
        (_, m), = node.step(k, fixes(k, 0.1, 20.0))
    assert m.verdict == ModeKind.SYNCHRONIZED and m.danger and m.separation_m == pytest.approx(20.0)


@pytest.mark.parametrize(("table", "key", "why"), [
    ("breakaway_separation_m = 30", "safety.breakaway_separation_m", "must be ≥ safety.min_separation_m"),
    ("breakaway_separation_m = 50", "safety.breakaway_separation_m", "must be < the station's distance"),
    ("min_separation_m = 0", "safety.min_separation_m", "must be > 0"),
    ("time_to_limit_s = -1", "safety.time_to_limit_s", "must be > 0"),
    ("bogus = 1", "safety.bogus", "unknown key"),
])
def test_safety_keys_are_checked_in_one_line(tmp_path: Path, table: str, key: str, why: str) -> None:
    p = tmp_path / "s.toml"
    p.write_text(f'base = "faults"\nname = "s"\n[safety]\n{table}\n')
    with pytest.raises(ScenarioError) as err:
        load_scenario(p)
    assert err.value.key == key and why in str(err.value) and "\n" not in str(err.value)


def test_a_station_on_the_main_ship_needs_an_explicit_limit(tmp_path: Path) -> None:
    p = tmp_path / "z.toml"
    p.write_text('name = "z"\nduration_s = 10\n[offset]\ny = 0.0\n')
    with pytest.raises(ScenarioError) as err:
        load_scenario(p)
    assert err.value.key == "safety.min_separation_m"
    p.write_text('name = "z"\nduration_s = 10\n[offset]\ny = 0.0\n[safety]\nmin_separation_m = 20\n')
    assert load_scenario(p).safety.breakaway_separation_m == 20.0


# --------------------------------------------------------------------------------------------
# the controller
# --------------------------------------------------------------------------------------------

def estimate(t: float, *, corrected: bool, meas_age: float, seq: int) -> Estimate:
    z, v = (0.0, 0.0, 0.0), (2.0, 0.0, 0.0)
    return Estimate(t, "observer", seq, z, (2 * t, 50.0, 0.0), z, z, (2 * t, 50.0, 0.0), v, (2 * t, 50.0, 0.0), v, z,
                    corrected, meas_age)


def test_information_age_counts_from_the_last_corrected_estimate(sc: Scenario) -> None:
    """Fresh estimates for 5 s, then estimates predicted from fixes just too late to correct (their
    meas_age 1.05 s): the watchdog counts from the last corrected one and breaks away 15 s after it."""
    node, dt = ControllerNode(sc, sc.seed), sc.dt
    mode_at = {}
    for k in range(1, 300):
        t = k * dt
        fresh = k <= 50
        node.step(k, {"est": estimate(t - dt, corrected=fresh, meas_age=0.1 if fresh else 1.05, seq=k)})
        mode_at.setdefault(node.mode, t)
    last_meas = 49 * dt - 0.1  # behind the estimate of tick 50, read at tick 51
    assert mode_at[ModeKind.BREAKAWAY] == pytest.approx(last_meas + sc.watchdog.breakaway_after_s, abs=dt + 1e-9)
    assert node.age > sc.watchdog.breakaway_after_s and "correcting measurement" in node.reason


def test_the_controller_obeys_the_monitor_and_breaks_away_blind(sc: Scenario) -> None:
    """A BREAKAWAY verdict: the controller breaks away on the next tick, latched; while the monitor reports
    danger it thrusts open loop, ahead and away from the main ship as the raw fixes place it (here the
    supply ship is to port: away is negative sway)."""
    node, dt = ControllerNode(sc, sc.seed), sc.dt
    node.step(0, {})
    for k in range(1, 20):
        node.step(k, {"est": estimate((k - 1) * dt, corrected=True, meas_age=0.1, seq=k)})
    assert node.mode == ModeKind.SYNCHRONIZED
    alarm = Safety(1.9, "monitor", 19, 38.0, 0.4, 7.5, int(ModeKind.BREAKAWAY), True, "separation 38.0 m < 40 m",
                   (40.0, 0.0, 0.0), (40.0, -38.0, 0.0), 0.1, 1.9)
    out = node.step(20, {"est": estimate(1.9, corrected=True, meas_age=0.1, seq=20), "safety": alarm})
    assert node.mode == ModeKind.BREAKAWAY and node.reason.startswith("safety monitor: separation")
    cmd = out[0][1]
    assert cmd.tau[0] == pytest.approx(BLIND_SURGE_FRACTION * sc.supply.saturation[0])
    assert cmd.tau[1] == pytest.approx(-BLIND_SWAY_FRACTION * sc.supply.saturation[1])
    assert cmd.tau[2] < 0.0  # turning away, to port
    calm = Safety(2.0, "monitor", 20, 60.0, 0.0, -1.0, int(ModeKind.SYNCHRONIZED), False, "",
                  (40.0, 0.0, 0.0), (40.0, -60.0, 0.0), 0.1, 2.0)
    node.step(21, {"est": estimate(2.0, corrected=True, meas_age=0.1, seq=21), "safety": calm})
    assert node.mode == ModeKind.BREAKAWAY and not node.blind  # latched; steers by the estimates again


def test_a_controller_restarted_mid_run_claims_nothing_before_the_monitor_speaks(sc: Scenario) -> None:
    """Found by the fault-combination property: a controller restarted while the station was lost said
    SYNCHRONIZED for two ticks, before the monitor's next verdict reached it. Started after tick 0 it is
    DEGRADED until a verdict comes, and then follows it (here the station is kept: SYNCHRONIZED once its
    inputs have been fresh for recover_after_s)."""
    node, dt = ControllerNode(sc, sc.seed), sc.dt
    node.step(400, {"est": estimate(39.9, corrected=True, meas_age=0.1, seq=400)})
    assert node.mode == ModeKind.DEGRADED and "no word from the safety monitor" in node.reason
    kept = Safety(40.0, "monitor", 400, 50.0, 0.0, -1.0, int(ModeKind.SYNCHRONIZED), False, "",
                  (40.0, 0.0, 0.0), (40.0, -50.0, 0.0), 0.1, 40.0)
    k = 401
    while k < 400 + round((sc.watchdog.recover_after_s + 1.0) / dt):
        node.step(k, {"est": estimate((k - 1) * dt, corrected=True, meas_age=0.1, seq=k),
                      "safety": replace(kept, stamp=(k - 1) * dt, seq=k)})
        k += 1
    assert node.mode == ModeKind.SYNCHRONIZED


def test_breakaway_without_any_estimate_still_moves(sc: Scenario) -> None:
    """No estimate ever: the watchdog's breakaway commands the blind thrust, to the station's side."""
    node = ControllerNode(sc, sc.seed)
    outs = [node.step(k, {}) for k in range(0, 200)]
    assert node.mode == ModeKind.BREAKAWAY
    tau = outs[-1][0][1].tau
    assert tau[0] > 0.0 and tau[1] > 0.0  # station to starboard: ahead and to starboard


# --------------------------------------------------------------------------------------------
# envelopes (in process, deterministic)
# --------------------------------------------------------------------------------------------

LATE = ("delay,key=meas/*,delay_s=1.05", "drop,key=meas/*,p=0.5")
EST_OUT = ("outage,key=est,start_s=0,end_s=1e6",)
SUPPLY_OUT = ("outage,key=meas/supply,start_s=10,end_s=70",)
# case → when the breakaway must be ordered by: no correcting fix from the start (the monitor), no estimate
# from the start (the watchdog, which allows an observer reacquire_s to fit its first fixes), the last
# supply fix a tick before the outage
CASES = {"late-fixes": (LATE, lambda s: s.watchdog.breakaway_after_s),
         "estimate-outage": (EST_OUT, lambda s: s.watchdog.breakaway_after_s + s.watchdog.reacquire_s),
         "supply-sensor-outage": (SUPPLY_OUT, lambda s: 10.0 + s.watchdog.breakaway_after_s)}


def scenario_for(name: str) -> Scenario:
    # the paper's run is cut at 300 s: its unsafe approach (below 35 m) came at 195 s
    return load_scenario(name).with_overrides(duration_s=300.0 if name == "paper" else None)


@pytest.mark.timeout(300)
@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("name", ["faults", "paper"])
@pytest.mark.slow
def test_envelope_never_closer_than_the_limit_and_breakaway_in_time(name: str, case: str) -> None:
    """Safe: the ships never come closer than the safety limit, a breakaway is ordered by the stated time
    when station cannot be kept (reported in metrics.json's breakaway_ordered_at_s), and the separation
    opens from there (by more than 3 m by the end: 4.4 m on the faults run's 60 s, the least of them)."""
    sc = scenario_for(name)
    faults, by = CASES[case]
    run = run_faulted(sc, [parse_fault(f) for f in faults], keep_series=True)
    m = run.metrics
    assert m["min_separation_m"] >= sc.safety.min_separation_m
    assert m["breakaway_ordered_at_s"] <= by(sc) + 2 * sc.dt + 1e-9
    assert run.modes[-1][1] == ModeKind.BREAKAWAY
    assert run.series is not None
    i = run.series["t"].index(min(run.series["t"], key=lambda t: abs(t - m["breakaway_ordered_at_s"])))
    (xm, ym, _), (xs, ys, _) = run.series["eta_m"][i], run.series["eta_s"][i]
    assert run.final_separation_m > math.hypot(xs - xm, ys - ym) + 3.0  # opening from there


# the station lost while the estimate says all is well: the command link dropping every command (stamped
# 3 s ahead: the plant refuses them, holds 1 s, ramps to zero) and forged main-ship fixes inside the 10 m gate
# (they bias the observer's station). Before the monitor judged the station, both ran SYNCHRONIZED to the end
# with a true error of 16–17 m (docs/FAULTS.md, "Station keeping").
STATION_CASES = {
    "command link stamped 3 s ahead": ["skew,key=cmd/supply,skew_s=3,start_s=10,end_s=40"],
    "forged main fixes 8 m off, inside the gate": ["forge,key=meas/main,offset_m=8,start_s=10,end_s=40"],
}


@pytest.mark.timeout(120)
@pytest.mark.parametrize("case", STATION_CASES)
def test_a_station_not_kept_is_not_reported_synchronized(case: str, unbacked_synchronized) -> None:
    """Every SYNCHRONIZED claim backed by the raw fixes: the mode leaves SYNCHRONIZED within the monitor's
    window once the true station error is beyond the bound, the monitor orders a breakaway when the station
    stays lost for ``station_breakaway_s``, and the ships never close below the limit."""
    sc = load_scenario("faults")
    run = run_faulted(sc, [parse_fault(f) for f in STATION_CASES[case]], keep_series=True)
    assert run.metrics["max_error_xy_m"] > sc.safety.station_error_m + 5.0  # the fault does take the station
    assert unbacked_synchronized(run, sc) == []
    kinds = [m for _, m, _ in run.modes]
    assert kinds == [ModeKind.SYNCHRONIZED, ModeKind.DEGRADED, ModeKind.BREAKAWAY], run.modes
    (t_deg, _, why), (t_brk, _, _) = run.modes[1], run.modes[2]
    assert "station lost" in why
    assert t_brk - t_deg == pytest.approx(sc.safety.station_breakaway_s, abs=2 * sc.dt + 1e-9)
    assert run.metrics["breakaway_ordered_at_s"] == pytest.approx(t_brk - sc.dt, abs=1e-9)
    assert run.metrics["min_separation_m"] >= sc.safety.min_separation_m


def station_fixes(k: int, dt: float, along_m: float) -> dict[str, Measurement]:
    """Both ships at 2 m/s north, the supply ship 50 m abeam (on station) but ``along_m`` astern of it."""
    t = (k - 1) * dt
    return {"meas/main": Measurement(t, "sensor-main", k, "main", (2.0 * t, 0.0, 0.0)),
            "meas/supply": Measurement(t, "sensor-supply", k, "supply", (2.0 * t - along_m, 50.0, 0.0))}


def test_the_monitor_judges_the_station_by_the_median_of_its_window(sc: Scenario) -> None:
    """Not before the station is acquired; a lone bad fix a period decides nothing; lost (DEGRADED) once
    more than half the window's fixes are beyond the bound, kept again when they are not, and BREAKAWAY
    after ``station_breakaway_s`` lost on end."""
    dt, bound, window = sc.dt, sc.safety.station_error_m, sc.safety.station_window_s
    approach = MonitorNode(sc, sc.seed)
    for k in range(1, 200):  # 20 m astern from the start: an approach, never judged
        (_, m), = approach.step(k, station_fixes(k, dt, 20.0))
        assert m.verdict == ModeKind.SYNCHRONIZED and m.station_lost_s == -1.0
    node = MonitorNode(sc, sc.seed)
    verdicts = {}
    for k in range(1, 700):
        t = (k - 1) * dt
        along = (2.0 if k % 3 else 30.0) if t < 20.0 else (bound + 1.0 if t < 30.0 else 1.0 if t < 40.0 else 20.0)
        (_, m), = node.step(k, station_fixes(k, dt, along))
        verdicts[k] = m
    assert all(verdicts[k].verdict == ModeKind.SYNCHRONIZED for k in range(1, 201))  # one in three beyond
    assert verdicts[200].station_lost_s == 0.0 and verdicts[200].station_error_m == pytest.approx(2.0)
    # beyond from the fix of 20 s, one in three before: more than half of the window x s later when
    # (W − x)/3 + x > W/2, i.e. x > W/4
    lost = next(k for k in verdicts if verdicts[k].verdict == ModeKind.DEGRADED)
    assert (lost - 1) * dt == pytest.approx(20.0 + window / 4, abs=2 * dt)
    assert "station lost" in verdicts[lost].reason
    back = next(k for k in verdicts if k > lost and verdicts[k].verdict == ModeKind.SYNCHRONIZED)
    assert (back - 1) * dt == pytest.approx(30.0 + window / 2, abs=2 * dt)
    brk = next(k for k in verdicts if verdicts[k].verdict == ModeKind.BREAKAWAY)
    lost2 = next(k for k in verdicts if k > back and verdicts[k].verdict == ModeKind.DEGRADED)
    assert (brk - lost2) * dt == pytest.approx(sc.safety.station_breakaway_s, abs=2 * dt)
    assert all(verdicts[k].verdict == ModeKind.BREAKAWAY for k in range(brk, 700))  # latched


def test_the_controller_takes_the_monitors_doubts_as_its_mode(sc: Scenario) -> None:
    """DEGRADED while the monitor finds the station lost, back after ``recover_after_s`` once it is kept;
    DEGRADED too when a monitor that spoke falls silent for ``degraded_after_s``."""
    node, dt = ControllerNode(sc, sc.seed), sc.dt
    z = (0.0, 0.0, 0.0)

    def inbox(k: int, verdict: ModeKind | None) -> dict:
        t = (k - 1) * dt
        est = Estimate(t, "observer", k, z, (2.0 * t, 50.0, 0.0), z, z, (2.0 * t, 50.0, 0.0), (2.0, 0.0, 0.0),
                       (2.0 * t, 0.0, 0.0), (2.0, 0.0, 0.0), z, True, 0.1)
        out: dict = {"est": est}
        if verdict is not None:
            out["safety"] = Safety(t, "monitor", k, 50.0, 0.0, -1.0, int(verdict), False,
                                   "station lost: …" if verdict == ModeKind.DEGRADED else "")
        return out

    modes = {}
    for k in range(1, 400):
        v = (ModeKind.SYNCHRONIZED if k < 100 or 150 <= k < 250 else ModeKind.DEGRADED if k < 150 else None)
        node.step(k, inbox(k, v))
        modes[k] = (node.mode, node.reason)
    assert modes[99][0] == ModeKind.SYNCHRONIZED
    assert modes[100][0] == ModeKind.DEGRADED and modes[100][1] == "safety monitor: station lost: …"
    back = next(k for k in range(150, 400) if modes[k][0] == ModeKind.SYNCHRONIZED)
    assert (back - 150) * dt == pytest.approx(sc.watchdog.recover_after_s, abs=dt + 1e-9)
    silent = next(k for k in range(250, 400) if modes[k][0] == ModeKind.DEGRADED)
    assert "no word from the safety monitor" in modes[silent][1]
    assert (silent - 249) * dt == pytest.approx(sc.watchdog.degraded_after_s, abs=dt + 1e-9)


@pytest.mark.timeout(300)
@pytest.mark.slow
def test_without_the_monitor_and_the_watchdog_late_fixes_bring_the_ships_together() -> None:
    """The hazard is real: with no breakaway from the monitor nor the watchdog, late fixes make the observer
    predict open loop all run, the controller stays DEGRADED, and the ships close below the limit (27.6 m at
    195 s on the paper's run; the code before the monitor did exactly this, never breaking away)."""
    p = scenario_for("paper")
    off = Path(p.path).parent / "paper.toml"
    text = f'base = "{off}"\nname = "no-safety"\n[safety]\nmonitor = false\n[watchdog]\nbreakaway = false\n'
    sc = load_scenario(_write(text)).with_overrides(duration_s=300.0)
    run = run_faulted(sc, [parse_fault(f) for f in LATE])
    assert run.metrics["min_separation_m"] < sc.safety.min_separation_m
    assert [mo for _, mo, _ in run.modes] == [ModeKind.SYNCHRONIZED, ModeKind.DEGRADED]
    assert run.predicted_ticks > 0.99 * sc.steps  # hardly ever a correction


def _write(text: str) -> Path:
    import tempfile

    with tempfile.NamedTemporaryFile("w", suffix=".toml", delete=False, encoding="utf-8") as fd:
        fd.write(text)
    return Path(fd.name)


@pytest.mark.slow
@pytest.mark.timeout(900)
@pytest.mark.parametrize("name", ["approach", "breakaway", "faults", "paper", "paper-noisy", "station-keeping",
                                  "transit", "turn"])
def test_the_monitor_never_acts_in_a_shipped_fault_free_run(name: str) -> None:
    """No breakaway but the scheduled one, never a danger, the time to the limit never within the horizon."""
    from shipsync.engine.sim import run_scenario

    sc = load_scenario(name)
    seen: list[Safety] = []

    def hook(d):
        def on_tick(_k: int, _t: float) -> None:
            s = d.latest.get("safety")
            if s is not None:
                seen.append(s)
        return on_tick

    r = run_scenario(sc, None, mcap=False, on_tick=hook)
    assert all(s.verdict == ModeKind.SYNCHRONIZED and not s.danger for s in seen)
    ttl = min((s.time_to_limit_s for s in seen if s.time_to_limit_s >= 0.0), default=math.inf)
    assert ttl > 2 * sc.safety.time_to_limit_s  # 41 s at the least (paper-noisy)
    bo = r.metrics["breakaway_ordered_at_s"]
    assert bo == sc.breakaway.at_s if sc.breakaway.at_s >= 0 else math.isnan(bo)


@pytest.mark.slow
@pytest.mark.timeout(900)
@pytest.mark.parametrize("name", sorted(p.stem for p in (ROOT / "shared" / "scenarios").glob("*.toml")))
def test_the_station_is_never_found_lost_in_a_shipped_fault_free_run(name: str) -> None:
    """The station check's defaults never act without faults, in every shipped scenario (the sea's too):
    never DEGRADED, never lost, so the mode and the trajectory are those of before it."""
    from shipsync.engine.sim import run_scenario

    lost: list[float] = []

    def hook(d):
        def on_tick(_k: int, _t: float) -> None:
            s = d.latest.get("safety")
            if s is not None and (s.verdict == ModeKind.DEGRADED or s.station_lost_s > 0.0):
                lost.append(s.stamp)
        return on_tick

    run_scenario(load_scenario(name), None, mcap=False, on_tick=hook)
    assert lost == []


# --------------------------------------------------------------------------------------------
# real processes
# --------------------------------------------------------------------------------------------

@pytest.mark.slow
@pytest.mark.timeout(300)
def test_the_monitor_runs_as_its_own_process_and_lockstep_equals_the_faulted_run(tmp_path: Path) -> None:
    """shipsync up --clock lockstep with the late-fix faults: a shipsync-monitor process, its verdict in the
    recording, and the very trajectory of the in-process faulted run (same digest), breakaway included."""
    sc = load_scenario("faults").with_overrides(duration_s=30.0)
    out = tmp_path / "run"
    argv = [sys.executable, "-m", "shipsync", "up", "faults", "--clock", "lockstep", "--viewer", "none",
            "--duration", "30", "--out", str(out)]
    for f in LATE:
        argv += ["--fault", f]
    p = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=280)
    assert p.returncode == 0, (p.stdout + p.stderr)[-3000:]
    ref = run_faulted(sc, [parse_fault(f) for f in LATE])
    metrics = json.loads((out / "metrics.json").read_text(encoding="utf-8"))
    assert metrics["state_digest"] == ref.metrics["state_digest"]
    assert ref.modes[-1][1] == ModeKind.BREAKAWAY
    from shipsync.log.mcaplog import read_messages
    from shipsync.wire.contract import decode

    safety = [decode(m.kind, m.data) for m in read_messages(out / "run.mcap") if m.suffix == "safety"]
    assert safety and safety[-1].source == "monitor" and safety[-1].verdict == ModeKind.BREAKAWAY
