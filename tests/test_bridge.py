"""The live bridge, as its own process on a real Zenoh bus (127.0.0.1 only): fed by a lockstep
``shipsync up`` run and by ``shipsync replay``; saved .rrd checked with Rerun's own tools; web mode over
HTTP and in a real headless Chromium."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
SHIPSYNC = [str(BIN / "shipsync")]
SCENARIO = REPO / "shared" / "scenarios" / "paper.toml"
PY = sys.executable
SHOWN = ("state/main", "state/supply", "meas/main", "meas/supply", "est", "cmd/main", "cmd/supply")


class Procs:
    """Processes a test started; all killed by pid at the end."""

    def __init__(self) -> None:
        self.procs: list[subprocess.Popen[str]] = []

    def start(self, argv: list[str], log: Path) -> subprocess.Popen[str]:
        f = log.open("w")
        p = subprocess.Popen(argv, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, text=True,
                             cwd=REPO)
        f.close()
        self.procs.append(p)
        return p

    def kill_all(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    p.kill()
                p.wait(timeout=10)


@pytest.fixture
def procs() -> Iterator[Procs]:
    ps = Procs()
    try:
        yield ps
    finally:
        ps.kill_all()


def wait_for_line(log: Path, text: str, proc: subprocess.Popen[str], timeout: float = 30.0) -> str:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        content = log.read_text() if log.exists() else ""
        for line in content.splitlines():
            if text in line:
                return line
        if proc.poll() is not None:
            raise AssertionError(f"process exited ({proc.returncode}) before {text!r}:\n{content}")
        time.sleep(0.05)
    raise AssertionError(f"no {text!r} within {timeout} s:\n{log.read_text() if log.exists() else ''}")


def start_bridge(procs: Procs, tmp: Path, run_id: str, port: int, *extra: str) -> tuple[subprocess.Popen[str], Path]:
    log = tmp / f"bridge-{run_id}.log"
    p = procs.start([PY, "-m", "shipsync.viewer.bridge", "--run-id", run_id, "--listen", f"tcp/127.0.0.1:{port}",
                     "--scenario", str(SCENARIO), *extra], log)
    wait_for_line(log, f"shipsync-viewer: run {run_id}:", p)
    return p, log


def replay(recording: Path, run_id: str, port: int, *extra: str) -> list[str]:
    return [*SHIPSYNC, "replay", str(recording), "--run-id", run_id, "--connect", f"tcp/127.0.0.1:{port}",
            "--no-progress", "--no-keys", "--wait", "10", *extra]


def stop(p: subprocess.Popen[str], sig: int = signal.SIGTERM, timeout: float = 10.0) -> float:
    t0 = time.monotonic()
    p.send_signal(sig)
    p.wait(timeout=timeout)
    return time.monotonic() - t0


def listeners(port: int) -> set[str]:
    """Local addresses listening on ``port`` (IPv4), from /proc/net/tcp."""
    out = set()
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        local, state = line.split()[1], line.split()[3]
        addr, p = local.split(":")
        if state == "0A" and int(p, 16) == port:
            out.add(socket.inet_ntoa(bytes.fromhex(addr)[::-1]))
    return out


def near(png: bytes, color: tuple[int, int, int], tol: int = 25) -> int:
    """How many pixels of a PNG are within ``tol`` of ``color`` in every channel."""
    import io

    import numpy as np
    from PIL import Image

    px = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.int16).reshape(-1, 3)
    return int((np.abs(px - np.array(color)) <= tol).all(axis=1).sum())


def ships_drawn(png: bytes) -> bool:
    """Both hulls on screen: pixels in the hull colours of both ships (none of the viewer's own UI is)."""
    from shipsync.viewer.mapping import COLORS

    return near(png, COLORS["supply"]) > 200 and near(png, COLORS["main"]) > 200


@pytest.fixture(scope="module")
def recording(sim_recording: Any, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return sim_recording(tmp_path_factory.mktemp("sim"), duration=30.0)


# --------------------------------------------------------------------------------------------

@pytest.mark.timeout(120)
def test_lockstep_run_with_viewer_save(blueprint_view_names: Any, mcap_messages: Any, rerun_verify: Any,
                                       rrd_summary: Any, tmp_path: Path) -> None:
    """``shipsync up --clock lockstep --viewer save``: the .rrd holds every shown message the logger
    recorded, on sim_time (and wall_time), with the blueprint."""
    out = tmp_path / "run"
    p = subprocess.run([*SHIPSYNC, "up", str(SCENARIO), "--clock", "lockstep", "--duration", "10",
                        "--viewer", "save", "--out", str(out)], capture_output=True, text=True, timeout=100,
                       cwd=REPO)
    assert p.returncode == 0, p.stdout + p.stderr
    rrd = out / "run.rrd"
    assert f"open it with: rerun {rrd}" in p.stdout
    v = rerun_verify(rrd)
    assert v.returncode == 0, v.stderr
    counts, _ = mcap_messages(out / "run.mcap")
    s = rrd_summary(rrd)
    assert s.timelines == {"sim_time", "wall_time"}
    assert s.rows["/world/main/hull"] == counts["state/main"] == 101
    assert s.rows["/world/supply/trail"] == counts["state/supply"]
    assert s.rows["/world/supply/measured"] == counts["meas/supply"]
    assert s.rows["/observer/velocity/estimated"] == counts["est"]
    assert s.rows["/thrust/supply/commanded"] == counts["cmd/supply"]
    assert s.rows["/errors/e"] == counts["state/main"]
    assert s.rows["/events/mode/synchronized"] == s.rows["/events/mode/breakaway"] >= 1  # lanes from t = 0
    for service in ("plant-main", "plant-supply", "sensor-main", "sensor-supply", "observer", "controller",
                    "helm", "clock"):
        assert s.rows[f"/bus/health/jitter_p99_ms/{service}"] == counts[f"health/{service}"] > 1, service
        # the rate per sim second needs two reports
        assert s.rows[f"/bus/health/rate_hz/{service}"] == counts[f"health/{service}"] - 1, service
    assert s.view_names == blueprint_view_names()


@pytest.mark.timeout(90)
def test_bridge_fed_by_replay_stops_cleanly_on_sigterm(free_port: Callable[[], int], mcap_messages: Any,
                                                       rerun_verify: Any, rrd_summary: Any, tmp_path: Path,
                                                       procs: Procs, recording: Path) -> None:
    run_id = f"vb-{os.getpid()}-{time.monotonic_ns() % 10**6}"
    port = free_port()
    bridge, log = start_bridge(procs, tmp_path, run_id, port, "--viewer", "save", "--out", str(tmp_path))
    up = time.monotonic()
    r = subprocess.run(replay(recording, run_id, port, "--rate", "0"), capture_output=True, text=True,
                       timeout=60, cwd=REPO)
    assert r.returncode == 0, r.stderr
    time.sleep(max(0.5, 2.5 - (time.monotonic() - up)))  # the last batch, and a health message (1 Hz)
    assert stop(bridge) < 5.0
    assert bridge.returncode == 0, log.read_text()
    assert "wrote" in log.read_text()
    rrd = tmp_path / "run.rrd"
    assert rerun_verify(rrd).returncode == 0
    counts, _ = mcap_messages(recording)
    s = rrd_summary(rrd)
    for suffix, path in (("state/main", "/world/main/hull"), ("state/supply", "/world/supply/hull"),
                         ("meas/main", "/world/main/measured"), ("est", "/world/main/estimate"),
                         ("cmd/supply", "/thrust/supply/saturated")):
        assert s.rows[path] == counts[suffix], path
    assert s.rows["/bus/health/jitter_p99_ms/viewer"] >= 1  # its own health, heard back on the bus


@pytest.mark.timeout(60)
def test_sigint_before_any_data_still_leaves_a_valid_file(free_port: Callable[[], int], rerun_verify: Any,
                                                          rrd_summary: Any, tmp_path: Path, procs: Procs) -> None:
    bridge, log = start_bridge(procs, tmp_path, f"vq-{os.getpid()}", free_port(), "--viewer", "save",
                               "--out", str(tmp_path))
    assert stop(bridge, signal.SIGINT) < 5.0
    assert bridge.returncode == 0, log.read_text()
    assert rerun_verify(tmp_path / "run.rrd").returncode == 0
    assert rrd_summary(tmp_path / "run.rrd").blueprints == 1


@pytest.mark.timeout(60)
def test_web_mode_serves_on_loopback_only(free_port: Callable[[], int], tmp_path: Path, procs: Procs) -> None:
    web, grpc = free_port(), free_port()
    bridge, log = start_bridge(procs, tmp_path, f"vw-{os.getpid()}", free_port(), "--viewer", "web",
                               "--web-port", str(web), "--grpc-port", str(grpc))
    line = wait_for_line(log, "web viewer at", bridge)
    url = line.split("web viewer at ", 1)[1].strip()
    assert url.startswith(f"http://127.0.0.1:{web}/?url=")
    with urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=10) as resp:
        assert resp.status == 200
        assert b"<html" in resp.read(4096).lower()
    assert listeners(web) == {"127.0.0.1"} and listeners(grpc) == {"127.0.0.1"}
    assert stop(bridge) < 8.0
    assert bridge.returncode == 0, log.read_text()
    time.sleep(0.2)
    assert listeners(web) == set() and listeners(grpc) == set()  # its server went with it


@pytest.mark.timeout(180)
def test_headless_chromium_shows_a_live_run(free_port: Callable[[], int], tmp_path: Path, procs: Procs,
                                            recording: Path) -> None:
    from shipsync.viewer.snapshot import find_chromium, snapshot

    if find_chromium() is None:
        pytest.skip("chromium is not installed (Debian: apt-get install chromium)")
    run_id = f"vc-{os.getpid()}"
    port, web, grpc = free_port(), free_port(), free_port()
    bridge, log = start_bridge(procs, tmp_path, run_id, port, "--viewer", "web", "--web-port", str(web),
                               "--grpc-port", str(grpc))
    url = wait_for_line(log, "web viewer at", bridge).split("web viewer at ", 1)[1].strip()
    # a live run: the recording republished at 2× real time for as long as the browser needs
    pub = procs.start(replay(recording, run_id, port, "--rate", "2", "--loop"), tmp_path / "replay.log")
    wait_for_line(tmp_path / "replay.log", "replay:", pub)
    snap = snapshot(url, width=1600, height=1000, timeout=150, settle=3.0, until=ships_drawn)
    (tmp_path / "web.png").write_bytes(snap.png)
    assert snap.title == "Rerun Viewer"
    assert not snap.exceptions, snap.exceptions
    assert ships_drawn(snap.png)
    assert stop(pub) < 10.0
    assert stop(bridge) < 10.0


def test_help_and_bad_arguments(tmp_path: Path) -> None:
    def bridge(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([PY, "-m", "shipsync.viewer.bridge", *args], capture_output=True, text=True, timeout=30,
                              cwd=REPO)

    p = bridge("--help")
    assert p.returncode == 0 and "--viewer" in p.stdout and "--run-id" in p.stdout
    assert subprocess.run([str(BIN / "shipsync-viewer"), "--help"], capture_output=True, timeout=30).returncode == 0
    assert bridge("--viewer", "teleport").returncode == 2
    assert bridge("--batch-ms", "0").returncode == 2
    assert bridge("--web-port", "70000").returncode == 2
    p = bridge("--scenario", str(tmp_path / "missing.toml"), "--viewer", "none")
    assert p.returncode == 2
    assert p.stderr.startswith("shipsync-viewer: error: ") and p.stderr.count("\n") == 1, p.stderr
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    p = subprocess.run([PY, "-m", "shipsync.viewer.bridge", "--viewer", "spawn"], capture_output=True, text=True,
                       timeout=30, cwd=REPO, env=env)
    assert p.returncode == 2 and "no display" in p.stderr and p.stderr.count("\n") == 1, p.stderr


def test_the_bridge_module_loads_without_numpy_or_rerun() -> None:
    """The bridge declares itself alive before it loads numpy and rerun (the longest start-up of any
    process): its module and the sink helpers it needs by then must not pull them in."""
    code = ("import sys\nimport shipsync.viewer.bridge, shipsync.viewer.rr_out\n"
            "print(sorted(m for m in ('numpy', 'rerun', 'shipsync.viewer.mapping') if m in sys.modules))\n")
    p = subprocess.run([PY, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip() == "[]"
