"""Restarts that lose nothing they need not: a restarted plant resumes from its ship's last state (in
process and over real processes in lockstep, bit for bit the same), and a restarted logger goes on
recording into a new segment of the run (``run.mcap``, ``run-1.mcap`` …), the segments together holding
every message but those of its downtime.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from shipsync.config.scenario import load_scenario
from shipsync.engine.sim import run_faulted
from shipsync.nodes.builtin import PlantNode
from shipsync.ship.plant import saturate
from shipsync.wire.contract import ModeKind, ShipState

REPO = Path(__file__).resolve().parents[1]
FAULTS = REPO / "shared" / "scenarios" / "faults.toml"


def _sc(duration: float = 15.0):  # type: ignore[no-untyped-def]
    return load_scenario(FAULTS).with_overrides(duration_s=duration)


def run_up(out: Path, *argv: str, timeout_s: float = 150.0) -> tuple[int, str]:
    """``shipsync up`` on the faults scenario: (exit code, output); the whole process group is killed by
    its pid should it outlive ``timeout_s``."""
    cmd = [sys.executable, "-m", "shipsync", "up", str(FAULTS), "--viewer", "none", "--out", str(out), *argv]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            process_group=0)
    try:
        text, _ = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        text, _ = proc.communicate()
        return -9, text
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    return proc.returncode, text


# --------------------------------------------------------------------------------------------- plants
def test_a_restarted_plant_goes_on_from_its_last_state_in_process() -> None:
    """No teleport back to the scenario's initial state, so no input gate of the sensors or the helm
    re-anchors; the run after the restart is reproducible and only slightly off the clean one (a held
    command for two ticks, a new bias stream)."""
    sc = _sc(30.0)
    clean = run_faulted(sc, [], keep_series=True)
    a = run_faulted(sc, [], restarts={"plant-supply": 12.0}, keep_series=True)
    b = run_faulted(sc, [], restarts={"plant-supply": 12.0})
    assert a.metrics["state_digest"] == b.metrics["state_digest"] != clean.metrics["state_digest"]
    assert all(not reasons for reasons in a.rejected.values()), a.rejected  # no jump, no restart rejected
    assert a.series is not None and clean.series is not None
    k = round(12.0 / sc.dt)
    (x0, y0, _), (x1, y1, _) = a.series["eta_s"][k - 1], a.series["eta_s"][k]
    u = math.hypot(*sc.supply.nu0[:2]) or 5.0
    assert math.hypot(x1 - x0, y1 - y0) < 2.0 * u * sc.dt  # one step of motion, not a jump
    assert a.metrics["max_error_xy_m"] <= clean.metrics["max_error_xy_m"] + 0.5


def _state(k: int, dt: float, seq: int) -> ShipState:
    return ShipState(k * dt, "plant-supply", seq, "supply", (10.0, 50.0, 0.1), (5.0, 0.1, 0.001),
                     (1e5, 2e4, 1e6), (3e3, -2e3, 1e4))


def test_resume_takes_the_state_and_reseeds_the_bias_from_the_restart_tick() -> None:
    sc = _sc()
    runs = {}
    for k in (60, 60, 61):
        node = PlantNode(sc, "supply", sc.seed)
        node.resume(_state(k - 1, sc.dt, seq=k), k)
        out = node.step(k, {})
        st = out[0][1]
        assert st.seq == k + 1 and st.stamp == k * sc.dt
        assert st.tau == saturate((1e5, 2e4, 1e6), sc.supply.saturation)  # the resumed τ, held
        assert math.hypot(st.eta[0] - 10.0, st.eta[1] - 50.0) < 1.0  # one step from the resumed state
        runs.setdefault(k, []).append(node.plant.bias.b if node.plant.bias is not None else None)
    assert runs[60][0] == runs[60][1]  # the same restart tick: the same stream
    if sc.environment.bias_sigma != (0.0, 0.0, 0.0):
        assert runs[61][0] != runs[60][0]


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_lockstep_plant_restart_equals_the_in_process_model(tmp_path: Path) -> None:
    """``--kill plant-supply@6 --restart on-failure`` over real processes: the restarted plant asks the
    launcher for its ship's last state, resumes at tick 60 from tick 59's, and the run is bit for bit
    ``run_faulted(restarts={"plant-supply": 6})``."""
    out = tmp_path / "run"
    code, text = run_up(out, "--clock", "lockstep", "--duration", "15", "--no-logger",
                        "--kill", "plant-supply@6", "--restart", "on-failure")
    assert code == 0, text[-3000:]
    assert "plant-supply died (killed by SIGKILL); restarting it" in text
    assert "plant-supply: resumed at tick 60 from the state of tick 59 (seq 60)" in text
    ref = run_faulted(_sc(15.0), [], restarts={"plant-supply": 6.0})
    assert json.loads((out / "metrics.json").read_text())["state_digest"] == ref.metrics["state_digest"]


# --------------------------------------------------------------------------------------------- logger
DATA = ("state/", "pose/", "meas/", "est", "cmd/", "mode")


@pytest.mark.slow
@pytest.mark.timeout(200)
def test_a_killed_logger_is_restarted_and_the_segments_hold_all_but_its_downtime(tmp_path: Path) -> None:
    """``--kill logger@5 --restart on-failure`` (lockstep, paced so that the restart falls mid-run): the run
    completes, bit for bit the in-process one; the killed segment is finished in place, the restarted
    logger writes run-1.mcap, which says it continues run.mcap; per channel the two hold every message
    the bus carried but a run of consecutive ones between them (none missing within a segment)."""
    from shipsync.log import mcaplog
    from shipsync.services.logtools import summarize_run

    out = tmp_path / "run"
    code, text = run_up(out, "--clock", "lockstep", "--duration", "20", "--speed", "4",
                        "--kill", "logger@5", "--restart", "on-failure")
    assert code == 0, text[-3000:]
    assert "killing logger at tick 50 as asked (--kill)" in text
    assert "logger died (killed by SIGKILL); restarting it (1 of at most 3); it records into run-1.mcap" in text
    ref = run_faulted(_sc(20.0), [])
    assert json.loads((out / "metrics.json").read_text())["state_digest"] == ref.metrics["state_digest"]
    assert [p.name for p in mcaplog.segments(out)] == ["run.mcap", "run-1.mcap"]
    with mcaplog.open_recording(out / "run-1.mcap") as rec:
        assert rec.run["segment"] == "1" and rec.run["continues"] == "run.mcap"
    r = summarize_run(out, verify=True)
    assert all(seg["verify"]["ok"] for seg in r["segments"])
    assert r["segments"][0]["recovered"] is not None  # killed: finished in place by its successor
    lost = 0
    for key, n in ref.wire.items():
        if not key.startswith(DATA):
            continue
        c = r["channels"][key]
        assert c["segments"] == 2 and c["missing"] == 0, (key, c)
        assert c["count"] + c["lost_between"] == n, (key, c, n)
        lost += c["lost_between"]
    assert 0 < r["channels"]["state/main"]["lost_between"] < 100  # a few seconds of sim time at most
    assert r["lost_between"] >= lost > 0  # the run's total counts the control plane and health too


@pytest.mark.slow
@pytest.mark.timeout(200)
def test_without_restart_a_dead_logger_leaves_the_run_going_and_is_named_at_the_end(tmp_path: Path) -> None:
    out = tmp_path / "run"
    code, text = run_up(out, "--clock", "lockstep", "--duration", "10", "--speed", "4", "--kill", "logger@3")
    assert code == 1, text[-3000:]
    assert "warning: logger died (killed by SIGKILL) and is not restarted (--restart no): the run goes on " \
           "without it; the recording ends in run.mcap" in text
    assert "error: logger died mid-run and was not restarted (--restart no); run.mcap ends there" in text
    ref = run_faulted(_sc(10.0), [])
    assert json.loads((out / "metrics.json").read_text())["state_digest"] == ref.metrics["state_digest"]


def _sim_times(path: Path, entity: str) -> list[float]:
    """The sim_time stamps of an entity's rows in a .rrd, read with Rerun's own chunk reader."""
    import pyarrow as pa
    from rerun.chunk import RrdReader

    out: list[float] = []
    for c in RrdReader(path).stream().to_chunks():
        if not c.is_static and c.entity_path == entity:
            out += [ns / 1e9 for ns in c.to_record_batch().column("sim_time").cast(pa.int64()).to_pylist()]
    return sorted(out)


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_a_killed_viewer_bridge_is_restarted_and_continues_in_run_1_rrd(tmp_path: Path, rerun_verify) -> None:
    """``--viewer save --kill viewer@15 --restart on-failure``: the run completes bit for bit; run.rrd holds
    the run up to the kill, run-1.rrd from the restart to the end, both valid to Rerun's own verifier, each
    without a gap inside, and what is missing between them is the bridge's downtime only (2.4 s of sim time at
    speed 2 on a quiet machine; under 10 s allowed for a loaded one)."""
    from itertools import pairwise

    out = tmp_path / "run"
    code, text = run_up(out, "--viewer", "save", "--clock", "lockstep", "--duration", "30", "--speed", "2",
                        "--kill", "viewer@15", "--restart", "on-failure", timeout_s=200.0)
    assert code == 0, text[-3000:]
    assert "killing viewer at tick 150 as asked (--kill)" in text
    assert "viewer died (killed by SIGKILL); restarting it (1 of at most 3)" in text
    assert json.loads((out / "metrics.json").read_text())["state_digest"] == run_faulted(_sc(30.0), []).metrics[
        "state_digest"]
    for name in ("run.rrd", "run-1.rrd"):
        v = rerun_verify(out / name)
        assert v.returncode == 0, (name, v.stderr[-2000:])
    first, second = (_sim_times(out / n, "/thrust/main/commanded") for n in ("run.rrd", "run-1.rrd"))
    assert first[0] == 0.0 and first[-1] <= 15.0 and math.isclose(second[-1], 30.0)
    for seg in (first, second):  # every tick within a segment (the helm commands every tick)
        assert all(math.isclose(b - a, 0.1, abs_tol=1e-6) for a, b in pairwise(seg)), seg
    assert 0.0 < second[0] - first[-1] < 10.0  # the downtime: kill, restart, the bridge's start-up (Rerun import)


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_a_restarted_sensor_isolates_the_drifting_reference_again_at_once() -> None:
    """A sensor restart empties its vote (a new process), so a reference isolated before it is a candidate
    again: on ``reference-drift`` (dgnss2 drifting at 0.5 m/s from 300 s, isolated at once) a sensor
    restarted 100 s later, dgnss2 then 50 m off, isolates it again within a second and the estimate, the
    synchronization error and the separation are those of the run without the restart."""
    from shipsync.config.scenario import shipped_scenarios

    sc = load_scenario(shipped_scenarios()["reference-drift"]).with_overrides(duration_s=420.0)
    clean = run_faulted(sc, [], keep_series=True)
    restarted = run_faulted(sc, [], restarts={"sensor-supply": 400.0}, keep_series=True)

    def isolated(run):  # type: ignore[no-untyped-def]
        return {n: t for n, status, t, _ in run.votes["sensor-supply"] if status == "isolated"}

    assert set(isolated(clean)) == set(isolated(restarted)) == {"dgnss2"}
    assert 400.0 <= isolated(restarted)["dgnss2"] <= 401.0  # the restarted vote's own isolation
    for run in (clean, restarted):
        assert all(m == ModeKind.SYNCHRONIZED for _, m, _ in run.modes)
    for key in ("max_error_xy_m", "min_separation_m"):
        assert restarted.metrics[key] == pytest.approx(clean.metrics[key], abs=0.05), key
