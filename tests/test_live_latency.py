"""The live bridge keeps up: a replay at 20× real time into a web-mode bridge, watched from a second
process's view of the bridge's Rerun gRPC server (:mod:`shipsync.viewer.probe`, the call a viewer
makes). Every row reaches the server, and no chunk arrives long after the bridge received its newest
row: a bridge that falls behind the bus piles up a backlog and this lag grows with the run."""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
SCENARIO = REPO / "shared" / "scenarios" / "paper.toml"


def _wait_line(log: Path, text: str, proc: subprocess.Popen[bytes], timeout: float) -> str:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for line in (log.read_text() if log.exists() else "").splitlines():
            if text in line:
                return line
        if proc.poll() is not None:
            raise AssertionError(f"exited ({proc.returncode}) before {text!r}: {log.read_text()[-2000:]}")
        time.sleep(0.05)
    raise AssertionError(f"no {text!r} within {timeout} s: {log.read_text()[-2000:]}")


@pytest.mark.timeout(240)
def test_the_bridge_keeps_up_with_a_replay_at_20x(free_port: Callable[[], int], mcap_messages: Any,
                                                  sim_recording: Any, tmp_path: Path) -> None:
    import numpy as np
    from shipsync.viewer.probe import bridge_lags, read_arrivals, watch

    recording = sim_recording(tmp_path / "sim", duration=120.0)
    counts, _ = mcap_messages(recording)
    run_id = f"lat-{os.getpid()}"
    bus, web, grpc = free_port(), free_port(), free_port()
    log = tmp_path / "bridge.log"
    with log.open("w") as f:
        bridge = subprocess.Popen([sys.executable, "-m", "shipsync.viewer.bridge", "--run-id", run_id, "--listen",
                                   f"tcp/127.0.0.1:{bus}", "--scenario", str(SCENARIO), "--viewer", "web",
                                   "--web-port", str(web), "--grpc-port", str(grpc), "--out", str(tmp_path)],
                                  cwd=REPO, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    stop = threading.Event()
    arrivals = tmp_path / "arrivals.jsonl"
    try:
        _wait_line(log, f"shipsync-viewer: run {run_id}:", bridge, 60)
        sink = arrivals.open("w")
        probe = threading.Thread(target=watch, args=(f"rerun+http://127.0.0.1:{grpc}/proxy", sink),
                                 kwargs={"stop": stop}, daemon=True)
        probe.start()
        r = subprocess.run([str(BIN / "shipsync"), "replay", str(recording), "--run-id", run_id, "--connect",
                            f"tcp/127.0.0.1:{bus}", "--no-progress", "--no-keys", "--wait", "10", "--rate", "20"],
                           capture_output=True, text=True, timeout=120, cwd=REPO)
        assert r.returncode == 0, r.stderr
        time.sleep(3.0)  # the last hold, then the send
    finally:
        stop.set()
        with contextlib.suppress(NameError):
            probe.join(timeout=20)
        bridge.terminate()
        bridge.wait(timeout=30)
    a = read_arrivals(arrivals)
    hull = [x for x in a if x["entity"] == "/world/main/hull" and "sim_max_s" in x]
    assert sum(x["rows"] for x in hull) == counts["state/main"]  # every row got there
    assert len(hull) >= 10  # in many chunks as the run went by, not in one at the end
    lag = bridge_lags(a)
    assert len(lag) >= 10 * 4
    # 6 s of replay: a bridge at half the bus rate would end seconds behind
    assert float(np.max(lag)) < 2.0, np.percentile(lag, [50, 90, 100])
    n = len(lag) // 4
    assert float(np.median(lag[-n:])) < float(np.median(lag[:n])) + 0.5, "the lag grows: the bridge falls behind"
