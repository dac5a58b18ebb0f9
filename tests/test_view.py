"""``shipsync view``: a real recording (from ``shipsync sim``) into a .rrd, checked with Rerun's own tools
(``rerun rrd verify`` and ``rerun.chunk.RrdReader``) against the MCAP read by the mcap library's own
reader with its protobuf decoder (no shipsync code on the checking side)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
SHIPSYNC = [str(BIN / "shipsync")]
SCENARIO = REPO / "shared" / "scenarios" / "paper.toml"

pytestmark = [pytest.mark.slow, pytest.mark.timeout(120)]


# --------------------------------------------------------------------------------------------
# helpers (those shared with test_bridge and test_blueprint are fixtures in conftest.py)
# --------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def recording(sim_recording: Any, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return sim_recording(tmp_path_factory.mktemp("sim"))


def _view(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*SHIPSYNC, "view", *args], capture_output=True, text=True, timeout=90, env=env)


# --------------------------------------------------------------------------------------------
# tests
# --------------------------------------------------------------------------------------------

def test_view_saves_the_run_with_the_blueprint(blueprint_view_names: Any, mcap_messages: Any, rerun_verify: Any,
                                               rrd_summary: Any, recording: Path, tmp_path: Path) -> None:
    out = tmp_path / "view.rrd"
    p = _view(str(recording), "--save", str(out))
    assert p.returncode == 0, p.stderr
    assert "station: " in p.stdout and f"open it with: rerun {out}" in p.stdout
    v = rerun_verify(out)
    assert v.returncode == 0, v.stderr

    counts, decoded = mcap_messages(recording)
    s = rrd_summary(out, columns_of=("/world/main/hull",))
    assert s.timelines == {"sim_time"}  # a recording has no wall-clock timeline
    assert s.rows["/world/main/hull"] == s.rows["/world/main/trail"] == counts["state/main"]
    assert s.rows["/world/supply/hull"] == counts["state/supply"]
    assert s.rows["/world/main/measured"] == counts["meas/main"]
    assert s.rows["/observer/velocity/estimated"] == counts["est"]
    assert s.rows["/thrust/supply/saturated"] == counts["cmd/supply"]
    # the scenario in the recording gives the station, the true errors and the ghost hull
    assert s.rows["/world/station"] == counts["state/main"]
    assert s.rows["/errors/e"] == counts["state/main"]
    assert s.rows["/world/main/estimate"] == counts["est"]
    assert {"/world/main/hull", "/world/station", "/events/mode/degraded", "/world/main/hull/envelope"} <= s.static
    # poses and (in lockstep) clock messages are not shown
    assert not any(p.startswith(("/pose", "/clock")) for p in s.rows)

    # the hull is where the plant says, in sim time
    hull = s.columns["/world/main/hull"]
    tcol = next(k for k in hull if k == "sim_time")
    trans = next(k for k in hull if k.endswith("translation"))
    got = {round(t.total_seconds() * 1e9) if hasattr(t, "total_seconds") else int(t): v[0]
           for t, v in zip(hull[tcol], hull[trans], strict=True)}
    for m in decoded["state/main"][:: max(1, len(decoded["state/main"]) // 20)]:
        x, y, _ = got[round(m.stamp * 1e9)]
        assert (x, y) == pytest.approx((m.eta.x, m.eta.y), abs=1e-3)

    assert s.blueprints == 1
    assert s.view_names == blueprint_view_names()


def test_view_without_a_display_saves_beside_the_recording(rerun_verify: Any, recording: Path, tmp_path: Path) -> None:
    rec = tmp_path / "run.mcap"
    rec.write_bytes(recording.read_bytes())
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    p = _view(str(rec), env=env)
    assert p.returncode == 0, p.stderr
    assert (tmp_path / "run.rrd").is_file()
    assert f"open it with: rerun {tmp_path / 'run.rrd'}" in p.stdout
    assert rerun_verify(tmp_path / "run.rrd").returncode == 0


def test_view_takes_the_scenario_from_the_command_line(rrd_summary: Any, sim_recording: Any, tmp_path: Path) -> None:
    """A recording without its scenario still shows the ships; --scenario adds the station."""
    rec = sim_recording(tmp_path / "sim", duration=5.0)
    moved = tmp_path / "elsewhere.mcap"
    moved.write_bytes(rec.read_bytes())
    p = _view(str(moved), "--save", str(tmp_path / "a.rrd"), "--scenario", str(SCENARIO))
    assert p.returncode == 0, p.stderr
    assert f"station: {SCENARIO}" in p.stdout
    assert rrd_summary(tmp_path / "a.rrd").rows["/world/station"] > 0


@pytest.mark.parametrize("content", [b"", b"not an mcap file at all", b"\x89MCAP0\r\n" + b"\0" * 40])
def test_bad_recordings_are_one_line_errors(tmp_path: Path, content: bytes) -> None:
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(content)
    p = _view(str(bad), "--save", str(tmp_path / "x.rrd"))
    assert p.returncode == 2
    assert p.stderr.startswith("shipsync view: error: ") and p.stderr.count("\n") == 1, p.stderr
    assert "Traceback" not in p.stderr


def test_missing_recording_and_bad_arguments(tmp_path: Path, recording: Path) -> None:
    p = _view(str(tmp_path / "nope.mcap"))
    assert p.returncode == 2 and "no such recording" in p.stderr
    p = _view(str(tmp_path / "nope.mcap"), "--viewer", "teleport")
    assert p.returncode == 2 and "invalid choice" in p.stderr
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    p = _view(str(recording), "--viewer", "spawn", env=env)
    assert p.returncode == 2 and "no display" in p.stderr and p.stderr.count("\n") == 1, p.stderr


def test_save_refuses_to_overwrite_the_recording(recording: Path, tmp_path: Path) -> None:
    rec = tmp_path / "run.mcap"
    rec.write_bytes(recording.read_bytes())
    p = _view(str(rec), "--save", str(rec))
    assert p.returncode == 2 and "overwrite" in p.stderr
    assert rec.read_bytes() == recording.read_bytes()


def test_importing_the_viewer_does_not_import_rerun() -> None:
    code = ("import sys, shipsync.viewer.view, shipsync.viewer.bridge, shipsync.viewer.blueprint; "
            "import shipsync.viewer.mapping, shipsync.viewer.rr_out; "
            "sys.exit('rerun' in sys.modules or 'zenoh' in sys.modules)")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=30, cwd=REPO)
    assert p.returncode == 0, p.stderr


@pytest.mark.slow
def test_view_shows_each_thruster_and_each_reference_with_its_vote(rerun_verify: Any, rrd_summary: Any,
                                                                   mcap_messages: Any, sim_recording: Any,
                                                                   tmp_path: Path) -> None:
    """A sea recording (three DGNSS voted, one drifting from 2 s; thrusters, bow1 lost at 5 s) into a real
    .rrd, read back with Rerun's chunk reader: a row per thruster message for demand and delivery, a fix per
    reference message, and the drifting reference's status changes (healthy → … → isolated) as states."""
    scen = tmp_path / "sea.toml"
    scen.write_text('base = "reference-drift"\nname = "sea-view"\n[thrusters]\nenabled = true\n'
                    '[[thrusters.faults]]\nat_s = 5.0\nthruster = "bow1"\nkind = "lost"\n'
                    '[[references.faults]]\nship = "supply"\nreference = "dgnss2"\nkind = "drift"\nat_s = 2.0\n'
                    'value = [0.0, 1.0]\n', encoding="utf-8")
    rec = sim_recording(tmp_path / "run", duration=10.0, scenario=scen)
    out = tmp_path / "sea.rrd"
    p = _view(str(rec), "--save", str(out))
    assert p.returncode == 0, p.stderr
    assert rerun_verify(out).returncode == 0
    counts, _ = mcap_messages(rec)
    s = rrd_summary(out, columns_of=("/references/supply/dgnss2/status",))
    per_thruster = counts["thrusters/supply"] // 4
    assert per_thruster == counts["state/supply"]
    for name in ("bow1", "bow2", "az_port", "az_stbd"):
        assert s.rows[f"/thrusters/supply/{name}/demand"] == s.rows[f"/thrusters/supply/{name}/delivered"] \
            == per_thruster
    assert sum(s.rows[f"/world/supply/references/dgnss{i}"] for i in (1, 2, 3)) == counts["refs/supply"]
    states = [v for v in s.columns["/references/supply/dgnss2/status"].get(
        next(k for k in s.columns["/references/supply/dgnss2/status"] if k.endswith("state")), []) if v]
    flat = [x[0] if isinstance(x, list) else x for x in states]
    assert flat[0] == "healthy" and flat[-1] == "isolated"
    assert s.rows["/references/supply/dgnss1/status"] == 1  # healthy throughout: one state
