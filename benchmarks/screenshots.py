"""The screenshots in docs/screenshots/, regenerated: ``make screenshots`` (``python -m benchmarks.screenshots``).

Both are taken in headless Chromium (:mod:`shipsync.viewer.snapshot`) from the real web viewer:

- ``web_viewer_recording.png``: ``shipsync sim paper`` (the whole 1500 s run), then ``shipsync view
  run.mcap --viewer web``; taken once the viewer's own state says the recording is loaded to its last
  stamp and the time cursor stands there, and the page has stopped changing (all of it streamed in).
- ``web_viewer_live.png``: a live ``shipsync up paper --speed 10 --viewer web``; taken while it runs,
  once the viewer holds ``--live-at`` sim seconds (default 120, the approach done).

Prints one JSON object (what was written, how long each took).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from benchmarks import ROOT, emit, free_port, log, stop

PY = sys.executable
OUT = ROOT / "docs" / "screenshots"
WIDTH, HEIGHT = 1600, 1000


def _url(web: int, grpc: int) -> str:
    return f"http://127.0.0.1:{web}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}%2Fproxy"


def _wait_for(log_path: Path, text: str, proc: subprocess.Popen[bytes], timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while text not in (log_path.read_text() if log_path.exists() else ""):
        if proc.poll() is not None or time.monotonic() > deadline:
            raise RuntimeError(f"no {text!r} ({proc.poll()}): {log_path.read_text()[-2000:]}")
        time.sleep(0.2)


def recording(tmp: Path, out: Path) -> dict[str, Any]:
    from shipsync.viewer.snapshot import ViewerState, snapshot

    sim = tmp / "sim"
    subprocess.run([PY, "-m", "shipsync", "sim", "paper", "--out", str(sim), "--no-report", "--quiet"], cwd=ROOT,
                   check=True)
    web, grpc = free_port(), free_port()
    log_path = tmp / "view.log"
    with log_path.open("w") as f:
        proc = subprocess.Popen([PY, "-m", "shipsync", "view", str(sim / "run.mcap"), "--viewer", "web",
                                 "--web-port", str(web), "--grpc-port", str(grpc)], cwd=ROOT, stdout=f,
                                stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    try:
        _wait_for(log_path, "web viewer:", proc, 120)

        def loaded(st: ViewerState) -> bool:
            return st.at_end("sim_time", 1_500_000_000_000)

        snap = snapshot(_url(web, grpc), width=WIDTH, height=HEIGHT, timeout=900, settle=5.0, until_state=loaded,
                        stable_s=5.0)
    finally:
        stop(proc)
    out.write_bytes(snap.png)
    return {"out": str(out.relative_to(ROOT)), "seconds": round(snap.seconds, 1)}


def live(tmp: Path, out: Path, at_s: float) -> dict[str, Any]:
    from shipsync.viewer.snapshot import ViewerState, snapshot

    web, grpc = free_port(), free_port()
    log_path = tmp / "up.log"
    with log_path.open("w") as f:
        proc = subprocess.Popen([PY, "-m", "shipsync", "up", "paper", "--speed", "10", "--viewer", "web",
                                 "--web-port", str(web), "--grpc-port", str(grpc), "--out", str(tmp / "live"),
                                 "--allow-overruns"], cwd=ROOT, stdout=f, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL)
    try:
        _wait_for(log_path, "web viewer:", proc, 120)

        def far_enough(st: ViewerState) -> bool:
            rng = st.ranges.get("sim_time")
            return rng is not None and rng[1] >= at_s * 1e9

        snap = snapshot(_url(web, grpc), width=WIDTH, height=HEIGHT, timeout=900, settle=2.0, until_state=far_enough)
    finally:
        stop(proc)
    out.write_bytes(snap.png)
    rng = ViewerState.parse(snap.state).ranges.get("sim_time") if snap.state else None
    return {"out": str(out.relative_to(ROOT)), "seconds": round(snap.seconds, 1),
            "sim_time_shown_s": rng[1] / 1e9 if rng else None}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.screenshots", description=__doc__.splitlines()[0])
    p.add_argument("--only", choices=("live", "recording"), default=None)
    p.add_argument("--live-at", type=float, default=120.0, metavar="S", help="sim seconds shown (default 120)")
    a = p.parse_args(argv)
    OUT.mkdir(parents=True, exist_ok=True)
    result: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="shipsync-screens-") as tmp_s:
        tmp = Path(tmp_s)
        if a.only in (None, "recording"):
            log("screenshots: the recording")
            result["recording"] = recording(tmp, OUT / "web_viewer_recording.png")
        if a.only in (None, "live"):
            log("screenshots: the live view")
            result["live"] = live(tmp, OUT / "web_viewer_live.png", a.live_at)
    emit(result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
