"""Watching and keeping runs: no command loses an earlier output, and every recording has one time base.

* ``view --save`` and ``recover -o`` replace an existing file only with ``--force`` and only once they
  succeeded (a failure leaves it byte for byte as it was, and no temporary file behind);
* ``sim --out`` / ``up --out`` move the run already in the folder to ``DIR/previous/RUN_ID`` (a folder of
  other files is refused, untouched);
* log time = sim time (epoch 0), publish time = wall clock: ``sim`` and ``up --clock lockstep`` of one
  scenario give the same log times message for message; ``info`` shows the sim span; ``replay``'s
  window is in sim seconds; the old wall-clock recordings still read.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import pytest
from shipsync.log import mcaplog
from shipsync.services.cli import main as cli
from shipsync.services.replay import Selection
from shipsync.wire import contract as c

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
PAPER = str(REPO / "shared" / "scenarios" / "paper.toml")
V1 = REPO / "tests" / "data" / "recordings" / "v1-lockstep-faults.mcap"


def _sim(out: Path, duration: float = 3.0) -> Path:
    assert cli(["sim", PAPER, "--duration", str(duration), "--out", str(out), "--no-report", "--quiet"]) == 0
    return out / "run.mcap"


def _listing(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


def _log_times(path: Path) -> dict[str, list[tuple[int, int]]]:
    """Per key suffix, (log_time, sequence) of every message, read with the mcap library."""
    from mcap.reader import make_reader

    out: dict[str, list[tuple[int, int]]] = defaultdict(list)
    with path.open("rb") as f:
        for _s, ch, m in make_reader(f, validate_crcs=True).iter_messages(log_time_order=True):
            out[ch.topic.split("/", 2)[2]].append((m.log_time, m.sequence))
    return {k: sorted(v) for k, v in out.items()}


# --------------------------------------------------------------------------------------------
# single output files
# --------------------------------------------------------------------------------------------

def test_view_save_of_a_bad_recording_leaves_the_existing_file_as_it_was(tmp_path: Path,
                                                                          capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "text.mcap").write_text("not a recording\n")
    keep = tmp_path / "keep.rrd"
    keep.write_bytes(b"precious")
    for force in ([], ["--force"]):
        assert cli(["view", str(tmp_path / "text.mcap"), "--save", str(keep), *force]) == 2
        assert keep.read_bytes() == b"precious"
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"shipsync view: error: {tmp_path / 'text.mcap'}: not an MCAP file (bad magic)"] * 2
    assert _listing(tmp_path) == ["keep.rrd", "text.mcap"]  # no temporary file left behind


@pytest.mark.slow
def test_view_save_replaces_an_existing_file_only_with_force(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                             rerun_verify: object) -> None:
    run = _sim(tmp_path / "run")
    keep = tmp_path / "keep.rrd"
    keep.write_bytes(b"precious")
    assert cli(["view", str(run), "--save", str(keep)]) == 2
    assert "exists; add --force" in capsys.readouterr().err and keep.read_bytes() == b"precious"
    assert cli(["view", str(run), "--save", str(keep), "--force"]) == 0
    assert keep.read_bytes()[:4] == b"RRF2"
    assert rerun_verify(keep).returncode == 0  # type: ignore[operator]
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def test_recover_replaces_an_existing_output_only_with_force_and_only_on_success(tmp_path: Path) -> None:
    good = _sim(tmp_path / "run")
    out = tmp_path / "fixed.mcap"
    out.write_bytes(b"precious")
    (tmp_path / "text.mcap").write_text("not a recording\n")
    assert cli(["recover", str(good), "-o", str(out)]) == 2
    assert cli(["recover", str(tmp_path / "text.mcap"), "-o", str(out), "--force"]) == 2
    assert out.read_bytes() == b"precious"
    assert cli(["recover", str(good), "-o", str(out), "--force"]) == 0
    with mcaplog.open_recording(out) as rec:
        assert rec.message_count > 0
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


# --------------------------------------------------------------------------------------------
# run folders
# --------------------------------------------------------------------------------------------

def test_a_reused_sim_out_folder_moves_the_earlier_runs_aside(tmp_path: Path) -> None:
    out = tmp_path / "o"
    _sim(out)
    first = (out / "metrics.json").read_bytes()
    _sim(out)
    _sim(out)
    assert _listing(out) == ["metrics.json", "previous", "previous/sim", "previous/sim-2",
                             "previous/sim-2/metrics.json", "previous/sim-2/run.mcap",
                             "previous/sim/metrics.json", "previous/sim/run.mcap", "run.mcap"]
    assert (out / "previous" / "sim" / "metrics.json").read_bytes() == first


def test_an_out_folder_of_other_files_is_refused_untouched(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "notes.txt").write_text("mine")
    assert cli(["sim", PAPER, "--duration", "1", "--out", str(tmp_path), "--quiet"]) == 2
    assert capsys.readouterr().err.strip() == (f"shipsync sim: error: --out {tmp_path}: holds files that are not a "
                                               "shipsync run; choose another folder")
    assert _listing(tmp_path) == ["notes.txt"]


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_up_lockstep_twice_in_one_folder_keeps_both_and_logs_the_sims_times(tmp_path: Path) -> None:
    """``make run`` twice in a row: the second run moves the first aside (by its run id); and every
    message of the lockstep run's MCAP has the log time (and sequence) of ``shipsync sim``'s."""
    out = tmp_path / "latest"
    argv = [str(BIN / "shipsync"), "up", PAPER, "--clock", "lockstep", "--duration", "3", "--out", str(out),
            "--viewer", "none"]
    ids = []
    for _ in range(2):
        p = subprocess.run(argv, capture_output=True, text=True, timeout=100)
        assert p.returncode == 0, p.stderr[-2000:]
        ids.append(json.loads((out / "bus.json").read_text())["run_id"])
    assert ids[0] != ids[1]
    assert sorted(x.name for x in (out / "previous").iterdir()) == [ids[0]]
    with mcaplog.open_recording(out / "previous" / ids[0] / "run.mcap") as rec:
        assert rec.run_id == ids[0]
    sim = _log_times(_sim(tmp_path / "sim", 3.0))
    up = _log_times(out / "run.mcap")
    assert {k: up.get(k) for k in sim} == sim
    assert set(sim) >= {"state/main", "state/supply", "meas/main", "est", "cmd/supply", "mode"}
    with mcaplog.open_recording(out / "run.mcap") as rec:
        assert (rec.run["time_base"], rec.run["time_epoch_ns"]) == ("sim", "0")
        # publish time: the wall clock when the logger took each message
        pts = [pt for _cid, _seq, _d, _lt, pt in rec.ordered()]
    assert all(abs(pt - time.time_ns()) < 300e9 for pt in pts)


# --------------------------------------------------------------------------------------------
# one time base
# --------------------------------------------------------------------------------------------

def _synthetic(path: Path) -> None:
    with mcaplog.RunWriter(path, run_id="t1", writer="shipsync-logger") as w:
        for k in range(101):  # sim 0 … 10 s
            st = c.ShipState(k * 0.1, "plant-main", k + 1, "main", (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
            w.record("state/main", c.encode(st), time.time_ns(), k + 1)


def test_info_shows_the_sim_span_and_replay_windows_are_sim_seconds(tmp_path: Path,
                                                                    capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "run.mcap"
    _synthetic(path)
    assert cli(["info", str(path), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert (s["sim_start_s"], s["sim_end_s"], s["log_time"]) == (0.0, 10.0, "sim time, epoch 0")
    assert cli(["info", str(path)]) == 0
    assert "sim time    0.000 s → 10.000 s   span 10.000 s" in capsys.readouterr().out
    with mcaplog.open_recording(path) as rec:
        assert Selection(2.0, 5.0).window(rec) == (2_000_000_000, 5_000_000_000)
        stamps = [c.decode("ShipState", m.data).stamp for m in rec.messages(start_ns=2_000_000_000,
                                                                            end_ns=5_000_000_000)]
    assert stamps[0] == pytest.approx(2.0) and stamps[-1] == pytest.approx(5.0) and len(stamps) == 31


def test_an_old_wall_clock_recording_is_still_summarised_and_windowed(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli(["info", str(V1), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["run"]["time_base"] == "wall" and s["log_time"] == "wall clock (old layout)"
    assert (s["sim_start_s"], s["sim_end_s"]) == pytest.approx((0.1, 4.1))
    with mcaplog.open_recording(V1) as rec:
        assert rec.legacy_wall_time
        lo, hi = Selection(1.0, 2.0).window(rec)  # counted from the first message, as before
        assert (lo - rec.start_ns, hi - rec.start_ns) == (1_000_000_000, 2_000_000_000)


# --------------------------------------------------------------------------------------------
# saying when it went wrong
# --------------------------------------------------------------------------------------------

def _judged(capsys: pytest.CaptureFixture[str], stats: dict[str, dict[str, object]], *argv: str) -> tuple[int, str]:
    import argparse

    from shipsync.config.scenario import load_scenario
    from shipsync.services import up

    parser = argparse.ArgumentParser()
    up.add_arguments(parser)
    args = parser.parse_args([PAPER, *argv])
    sc = load_scenario(PAPER)
    code = up._judge(up.Launcher(args, sc, "r", Path(".")), args, sc, stats)
    return code, capsys.readouterr().err


def test_a_finished_run_that_overran_or_rejected_exits_3(capsys: pytest.CaptureFixture[str]) -> None:
    from shipsync.services.up import EXIT_DEGRADED

    clean = {"observer": {"steps": 1000, "overruns": 10, "rejected": 0}}
    assert _judged(capsys, clean) == (0, "")  # 1 % is the threshold, not over it
    over = {"observer": {"steps": 1000, "overruns": 11, "rejected": 0}}
    code, err = _judged(capsys, over)
    assert code == EXIT_DEGRADED == 3 and "warning: observer overran 11 of 1000 steps (1.1 % > 1 %)" in err
    code, err = _judged(capsys, over, "--allow-overruns")
    assert code == 0 and "observer overran" in err  # still said
    assert _judged(capsys, over, "--clock", "lockstep")[0] == 0  # lockstep cannot overrun real time
    rejected = {"helm": {"steps": 10, "overruns": 0, "rejected": 2, "last_reject": "not finite"}}
    code, err = _judged(capsys, rejected, "--allow-overruns")
    assert code == 3 and "helm rejected 2 messages in a run without faults (last: not finite)" in err
    assert _judged(capsys, rejected, "--fault", "drop,key=meas/*,p=0.3")[0] == 0  # faults: rejections expected


# --------------------------------------------------------------------------------------------
# the view outlives the run
# --------------------------------------------------------------------------------------------

def _line(log: Path, text: str, proc: subprocess.Popen[str], timeout: float) -> str:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for line in log.read_text().splitlines():
            if text in line:
                return line
        if proc.poll() is not None:
            raise AssertionError(f"exited ({proc.returncode}) before {text!r}:\n{log.read_text()[-3000:]}")
        time.sleep(0.1)
    raise AssertionError(f"no {text!r} within {timeout} s:\n{log.read_text()[-3000:]}")


def _chunks(rrd: Path) -> int:
    """``num_chunks`` as Rerun's own ``rerun rrd stats`` counts them."""
    p = subprocess.run([str(BIN / "rerun"), "rrd", "stats", str(rrd)], capture_output=True, text=True, timeout=60)
    line = next(x for x in p.stdout.splitlines() if x.startswith("num_chunks"))
    return int("".join(ch for ch in line.split("=", 1)[1] if ch.isdigit()))


def _near(png: bytes, color: tuple[int, int, int], tol: int = 25) -> int:
    import io

    import numpy as np
    from PIL import Image

    px = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.int16)
    return int((np.abs(px - np.asarray(color, dtype=np.int16)) <= tol).all(axis=2).sum())


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_up_web_serves_the_run_after_it_ends_until_ctrl_c(free_port: object, tmp_path: Path,
                                                          rerun_verify: object) -> None:
    import signal
    import socket
    import urllib.request

    web, grpc = free_port(), free_port()  # type: ignore[operator]
    argv = [str(BIN / "shipsync"), "up", PAPER, "--clock", "lockstep", "--duration", "5", "--speed", "5",
            "--out", str(tmp_path / "o"), "--viewer", "web", "--web-port", str(web), "--grpc-port", str(grpc)]
    with socket.socket() as taken:  # a port in use: one line, exit 2, nothing started, no folder
        taken.bind(("127.0.0.1", grpc))
        taken.listen()
        p = subprocess.run(argv, capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and p.stderr.strip().splitlines() == [
        f"shipsync up: error: --grpc-port {grpc}: 127.0.0.1:{grpc} is in use (another viewer?); choose another port"]
    assert not (tmp_path / "o").exists()
    log = tmp_path / "up.log"
    with log.open("w") as f:
        proc = subprocess.Popen(argv, stdout=f, stderr=subprocess.STDOUT, text=True)
    try:
        _line(log, "the run is over; the web viewer keeps showing it", proc, 150)
        t_end = time.monotonic()
        url = _line(log, "web viewer: http", proc, 1).split("web viewer: ", 1)[1].strip()
        time.sleep(1.0)
        assert proc.poll() is None  # still serving
        with urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=10) as resp:
            assert resp.status == 200
        rrd = tmp_path / "o" / "run.rrd"
        assert rerun_verify(rrd).returncode == 0  # type: ignore[operator]
        # compacted at the end: no more than twice the chunks and bytes of ``view --save`` of the same MCAP
        saved = tmp_path / "view.rrd"
        assert cli(["view", str(tmp_path / "o" / "run.mcap"), "--save", str(saved)]) == 0
        assert _chunks(rrd) <= 2 * _chunks(saved) and rrd.stat().st_size <= 2 * saved.stat().st_size
        from shipsync.viewer.mapping import COLORS
        from shipsync.viewer.snapshot import find_chromium, snapshot

        if find_chromium() is not None:  # the finished run, whole, in the browser
            def drawn(png: bytes) -> bool:
                return _near(png, COLORS["supply"]) > 200 and _near(png, COLORS["main"]) > 200

            # opens fully: the viewer's own state says the sim_time timeline runs to the run's last stamp
            # and the time cursor stands there (it follows the data until the end)
            from shipsync.log.mcaplog import open_recording
            from shipsync.viewer.mapping import wanted
            from shipsync.viewer.snapshot import ViewerState

            with open_recording(tmp_path / "o" / "run.mcap") as r:  # the last stamp of anything shown
                end_ns = max(m.log_time_ns for m in r.messages(suffixes=wanted))
            assert end_ns >= 5_000_000_000

            def at_end(st: ViewerState) -> bool:
                return st.at_end("sim_time", end_ns)

            snap = snapshot(url, width=1600, height=1000, timeout=150, settle=3.0, until=drawn, until_state=at_end)
            (tmp_path / "after-the-run.png").write_bytes(snap.png)
            assert drawn(snap.png) and not snap.exceptions, snap.exceptions
            assert snap.state is not None
            st = ViewerState.parse(snap.state)
            assert st.ranges["sim_time"][1] == end_ns and st.cursor == ("sim_time", end_ns), (st.ranges, st.cursor)
        assert time.monotonic() - t_end > 1.0 and proc.poll() is None
    finally:
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=20) == 0, log.read_text()[-3000:]
    with socket.socket() as s:  # its server went with it
        s.bind(("127.0.0.1", web))
    clock = next(line for line in log.read_text().splitlines() if "ticks in" in line)
    assert float(clock.split("ticks in ")[1].split(" s")[0]) >= 1.0  # --speed 5: 5 sim s take ≥ 1 s
