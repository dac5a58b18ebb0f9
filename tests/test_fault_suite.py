"""The fault-injection suite over real processes: ``shipsync up --clock lockstep`` with faults on every
link, bursts, sensor outages, duplicates and reorders, corrupt bytes, a crash and restart of the observer
and of the controller, and the sea's thruster faults (lost, stuck, reduced) and position reference faults
(jump, drift, bias, noise, freeze) in front of the observer (the cases of benchmarks/fault_table.py, the rows
of docs/FAULTS.md).

Per case: no service dies (a crashed one is restarted); the run is exactly the one-process faulted run
(same state digest: lockstep delays are sim time); the synchronization error stays within the fault-free
run's (the case's own fault-free twin for the sea's rows) plus the case's allowance; the ships never come
closer than the safety separation; a faulty reference is isolated by the vote, and no other; breakaway is
ordered when, and only when, the case must cause it; the MCAP holds every message the logger received,
every message put on the bus, and every injected fault. Envelopes: docs/FAULTS.md, "Envelopes".
"""

from __future__ import annotations

from pathlib import Path

import pytest
from shipsync.wire.contract import ModeKind

from benchmarks.fault_table import CASES, SAFETY_SEPARATION_M, Case, Row, measure, row_from_real, run_real, scenario

pytestmark = pytest.mark.slow

SUITE = [c for c in CASES if c.suite and c.processes]
IN_PROCESS = [c for c in CASES if c.suite and not c.processes]
DATA_KEYS = ("state/", "pose/", "meas/", "est", "cmd/", "mode", "faults/", "refs/", "thrusters/")
BASELINES: dict[str, Row] = {}


def baseline_of(case: Case) -> Row:
    """The fault-free run the case's error envelope is measured against (measured once)."""
    if case.baseline not in BASELINES:
        BASELINES[case.baseline] = measure(next(c for c in CASES if c.name == case.baseline))
    return BASELINES[case.baseline]


@pytest.mark.timeout(240)
@pytest.mark.parametrize("case", SUITE, ids=[c.name for c in SUITE])
def test_fault_case_over_real_processes(case: Case, tmp_path: Path) -> None:
    baseline = baseline_of(case)
    sc = scenario(case)
    out = tmp_path / "run"
    code, text = run_real(case, out, timeout_s=200.0)
    assert code == 0, text[-3000:]
    for k in case.kills:
        assert f"{k.split('@')[0]} died (killed by SIGKILL); restarting it" in text
        assert "rejoined" in text
    ref = measure(case, sc)
    real = row_from_real(case, sc, out)
    # deterministic: the processes computed exactly the one-process faulted run
    assert real.digest == ref.digest
    assert real.faults == ref.faults  # every injected fault is in the MCAP
    assert sum(real.faults.values()) > 0 or not case.faults
    # envelopes
    envelope = baseline.max_error_m + case.allowance_m
    assert real.max_error_m <= envelope, f"max sync error {real.max_error_m:.2f} m > {envelope:.2f} m"
    assert real.min_separation_m >= SAFETY_SEPARATION_M
    rec = real.extra["mcap"]
    if case.isolates:  # the vote isolated the faulty reference, and no other, as in the one-process run
        assert set(rec["isolated"]) == set(ref.extra["isolated"]) == {case.isolates}
        t, _why = ref.extra["isolated"][case.isolates]
        assert rec["isolated"][case.isolates] == t and 15.0 <= t <= 15.0 + 5.0
    else:
        assert not rec["isolated"]
    brk = real.breakaway_s
    if case.must_breakaway:
        assert brk is not None, "no breakaway"
        outage = next(f for f in case.faults if f.startswith("outage"))
        start = float(outage.split("start_s=")[1].split(",")[0])
        after = sc.watchdog.breakaway_after_s
        # the last fix before the outage was taken a tick before it; the watchdog counts its age
        assert brk == pytest.approx(start + after - sc.dt, abs=2 * sc.dt)
        # opening, not closing: the first seconds after the order are blind (no fixes, a gentle 0.2 of the
        # thrust limits away and ahead, docs/FAULTS.md), so the run's 15 s after it open it by about 2.7 m
        assert real.final_separation_m > 50.0 + 2.0
    else:
        assert brk is None, f"breakaway at {brk} s"
        assert real.modes[-1][1] == ModeKind.SYNCHRONIZED  # recovered once the faults stopped
    # the recording: every message the logger received, and every message that reached the bus (the
    # Foxglove display channels beside them are the logger's own, not bus traffic)
    assert rec["messages"] == rec["received"]
    assert rec["display"].get("/foxglove/tf", 0) > 0
    wire = ref.extra["wire"]
    for key, n in wire.items():
        if key.startswith(DATA_KEYS):
            assert rec["counts"].get(key, 0) == n, key
    assert set(rec["counts"]) >= {k for k in wire if k.startswith(DATA_KEYS)}



@pytest.mark.timeout(60)
@pytest.mark.parametrize("case", IN_PROCESS, ids=[c.name for c in IN_PROCESS])
def test_sea_fault_case_in_one_process(case: Case) -> None:
    """The sea's rows not run over processes (one thruster and one reference row are, above): the same
    envelopes on the one-process faulted run, which lockstep reproduces bit for bit."""
    baseline = baseline_of(case)
    row = measure(case, scenario(case))
    assert sum(row.faults.values()) > 0 or not case.faults
    envelope = baseline.max_error_m + case.allowance_m
    assert row.max_error_m <= envelope, f"max sync error {row.max_error_m:.2f} m > {envelope:.2f} m"
    assert row.min_separation_m >= SAFETY_SEPARATION_M
    if case.isolates:
        assert set(row.extra["isolated"]) == {case.isolates}
        t, _why = row.extra["isolated"][case.isolates]
        assert 15.0 <= t <= 15.0 + 5.0
    else:
        assert not row.extra["isolated"]
    assert row.breakaway_s is None, f"breakaway at {row.breakaway_s} s"
    assert row.modes[-1][1] == ModeKind.SYNCHRONIZED


@pytest.mark.timeout(120)
def test_real_time_crash_and_restart_of_the_observer(tmp_path: Path) -> None:
    """Real time: the observer crashes at 3 s; the launcher restarts it; it joins the run in progress at
    the current tick, re-acquires from its first second of fixes (no a priori knowledge), and the run
    goes on: the controller degrades while it has no fresh estimate and recovers; the logger records
    straight through."""
    import subprocess
    import sys

    from shipsync.config.scenario import load_scenario
    from shipsync.engine.sim import run_faulted

    from benchmarks.fault_table import ROOT, SCENARIO, errors, read_run

    out = tmp_path / "rt"
    r = subprocess.run([sys.executable, "-m", "shipsync", "up", str(SCENARIO), "--duration", "10",
                        "--viewer", "none", "--out", str(out), "--kill", "observer@3", "--restart", "on-failure"],
                       cwd=ROOT, capture_output=True, text=True, timeout=100)
    assert r.returncode == 0, (r.stdout + r.stderr)[-3000:]
    assert "observer died (killed by SIGKILL); restarting it" in r.stderr
    sc = load_scenario(SCENARIO).with_overrides(duration_s=10.0)
    rec = read_run(out / "run.mcap", sc.dt)
    assert rec["messages"] == rec["received"]
    modes = [m for _, m, _ in rec["modes"]]
    assert ModeKind.DEGRADED in modes and modes[-1] == ModeKind.SYNCHRONIZED and ModeKind.BREAKAWAY not in modes
    # the plants never stopped: a state for every tick
    assert all(len(rec["states"][s]) == sc.steps + 1 for s in ("main", "supply"))
    ks = sorted(rec["states"]["main"])
    t = [k * sc.dt for k in ks]
    mx, _, sep, _ = errors(sc, t, [rec["states"]["main"][k] for k in ks], [rec["states"]["supply"][k] for k in ks],
                           None)
    ref = run_faulted(sc, [], keep_series=True)
    assert ref.series is not None
    base, _, _, _ = errors(sc, ref.series["t"], ref.series["eta_m"], ref.series["eta_s"], None)
    assert mx <= base + 1.0  # RESTART_ALLOWANCE_M: a second or two without estimates, commands held
    assert sep >= SAFETY_SEPARATION_M


@pytest.mark.timeout(120)
def test_faults_from_the_scenario_file_act_in_the_services(tmp_path: Path) -> None:
    import json
    import subprocess
    import sys

    from shipsync.config.scenario import load_scenario
    from shipsync.engine.sim import run_faulted

    from benchmarks.fault_table import ROOT, SCENARIO

    path = tmp_path / "faulty.toml"
    path.write_text(f'base = "{SCENARIO}"\nname = "faulty"\nduration_s = 15.0\n\n'
                    '[[faults]]\nkind = "drop"\nkey = "meas/*"\np = 0.3\nstart_s = 2.0\n\n'
                    '[[faults]]\nkind = "delay"\nkey = "est"\ndelay_s = 0.3\njitter_s = 0.2\n')
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "shipsync", "up", str(path), "--clock", "lockstep", "--viewer",
                        "none", "--no-logger", "--out", str(out)], cwd=ROOT, capture_output=True, text=True,
                       timeout=100)
    assert r.returncode == 0, (r.stdout + r.stderr)[-3000:]
    ref = run_faulted(load_scenario(path), [])
    assert len(ref.events) > 100
    assert json.loads((out / "metrics.json").read_text())["state_digest"] == ref.metrics["state_digest"]
