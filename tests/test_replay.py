"""``shipsync replay``: a real replay process publishing to a real zenoh subscriber in this test process.

What should arrive is computed with the mcap library's own reader; timing is measured where it matters,
at the subscriber.
"""

from __future__ import annotations

import json
import os
import random
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from types import TracebackType
from typing import Any

import pytest
from mcap.reader import SeekingReader
from shipsync.log import mcaplog
from shipsync.wire import contract as c

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable


class Sub:
    """A zenoh session in this process, listening on a free loopback port, recording every sample."""

    def __init__(self, pattern: str, port: int) -> None:
        self.port = port
        self.pattern = pattern
        self.got: list[tuple[int, str, bytes, int]] = []
        self.lock = threading.Lock()

    def __enter__(self) -> Sub:
        import zenoh
        from shipsync.runtime.bus import HEADER

        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{self.port}"]))
        self.session = zenoh.open(conf)

        def on(sample: Any) -> None:
            t = time.perf_counter_ns()
            att = sample.attachment
            seq = HEADER.unpack(att.to_bytes())[0] if att is not None else -1
            with self.lock:
                self.got.append((t, str(sample.key_expr), sample.payload.to_bytes(), seq))

        self.sub = self.session.declare_subscriber(self.pattern, zenoh.handlers.Callback(on, indirect=False))
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None) -> None:
        self.sub.undeclare()
        self.session.close()

    def wait_count(self, n: int, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while len(self.got) < n and time.monotonic() < deadline:
            time.sleep(0.02)


def _replay(path: Path, sub: Sub, *args: str, run_id: str | None = "rp",
            timeout: float = 60) -> subprocess.CompletedProcess[str]:
    rid = ["--run-id", run_id] if run_id else []
    return subprocess.run([PY, "-m", "shipsync", "replay", str(path), "--json", "--connect",
                           f"tcp/127.0.0.1:{sub.port}", *rid, *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout)


@pytest.fixture(scope="module")
def irregular(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """2.5 s of messages at irregular intervals (2–15 ms), two keys per instant, sim layout."""
    path = tmp_path_factory.mktemp("rec") / "irregular.mcap"
    rng = random.Random(11)
    t = 1_000_000_000
    with mcaplog.RunWriter(path, run_id="orig", scenario_name="irregular") as w:
        k = 0
        while t < 3_500_000_000:
            k += 1
            t += rng.randrange(2_000_000, 15_000_000)
            st = c.ShipState(t / 1e9, "plant-main", k, "main", (k * 1.0, 2.0, 0.1), (1.0, 0.0, 0.0))
            w.write("state/main", "ShipState", c.encode(st), log_time_ns=t, publish_time_ns=t, sequence=k)
            w.write("pose/main", c.POSE_KIND, c.pose_of(st).SerializeToString(), log_time_ns=t, publish_time_ns=t,
                    sequence=None)
    return path


@pytest.fixture(scope="module")
def sim_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sim")
    res = subprocess.run([PY, "-m", "shipsync", "sim", "shared/scenarios/paper.toml", "--duration", "12", "--out",
                          str(out), "--no-report", "--quiet"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    return out / "run.mcap"


def _expected(path: Path, *, start: float | None = None, end: float | None = None, topics: str | None = None,
              exclude: str | None = None) -> list[tuple[str, bytes, int]]:
    """(suffix, payload, sequence) in log-time order, by the mcap library, with replay's documented rules."""
    with path.open("rb") as f:
        r = SeekingReader(f, validate_crcs=True)
        summary = r.get_summary()
        assert summary is not None and summary.statistics is not None
        t0 = summary.statistics.message_start_time
        out = []
        for _s, ch, m in r.iter_messages(log_time_order=True):
            if not ch.topic.startswith("shipsync/"):  # a display channel (/foxglove/…): no bus key, not replayed
                continue
            suffix = ch.topic.split("/", 2)[2]
            rel = m.log_time - t0
            if start is not None and rel < round(start * 1e9):
                continue
            if end is not None and rel > round(end * 1e9):
                continue
            if topics is not None and not re.search(topics, suffix):
                continue
            if exclude is not None and re.search(exclude, suffix):
                continue
            out.append((suffix, m.data, m.sequence))
    return out


def _per_key(msgs: list[tuple[str, bytes, int]]) -> dict[str, list[tuple[bytes, int]]]:
    out: dict[str, list[tuple[bytes, int]]] = {}
    for s, d, q in msgs:
        out.setdefault(s, []).append((d, q))
    return out


def _interval_errors(arrivals: list[int], log_times: list[int], rate: float) -> list[float]:
    return sorted(abs((arrivals[i] - arrivals[i - 1]) - (log_times[i] - log_times[i - 1]) / rate) / 1e6
                  for i in range(1, len(arrivals)))


@pytest.mark.timeout(60)
def test_rate_1_reproduces_inter_message_timing(free_port: Callable[[], int], irregular: Path) -> None:
    with mcaplog.open_recording(irregular) as rec:
        lts = [m.log_time_ns for m in rec.messages()]
    want = _expected(irregular)
    p99s = []
    for attempt in range(2):  # one host stall in 2.5 s moves the p99; a replay that paces badly fails twice
        with Sub(f"shipsync/rp1{attempt}/**", free_port()) as sub:
            res = _replay(irregular, sub, "--rate", "1", run_id=f"rp1{attempt}")
            sub.wait_count(len(want), 5)
        assert res.returncode == 0, res.stderr
        got = sorted(sub.got)
        assert [(k.split("/", 2)[2], d, q) for _t, k, d, q in got] == want  # every message, in order, with its seq
        errs = _interval_errors([t for t, *_ in got], lts, 1.0)
        p99s.append(errs[int(0.99 * len(errs))])
        span = (got[-1][0] - got[0][0]) / 1e9
        assert span == pytest.approx((lts[-1] - lts[0]) / 1e9, abs=0.02)
        if p99s[-1] <= 2.0:
            break
    load = os.getloadavg()[0] / (os.cpu_count() or 1)
    if min(p99s) > 2.0 and load > 1.0:
        pytest.skip(f"machine overloaded (load {load:.1f} per core): interval error p99 {p99s} ms not judged")
    assert min(p99s) <= 2.0, f"inter-message interval error p99 {p99s} ms in two attempts (last p50 " \
                             f"{errs[len(errs) // 2]:.3f} ms)"


@pytest.mark.timeout(60)
def test_rate_10_takes_a_tenth_of_the_time(free_port: Callable[[], int], irregular: Path) -> None:
    """Paced at ten times the recorded speed: never ahead of the schedule (a bug whatever the load), the
    typical interval a tenth of the recorded one, and no lateness piling up (absolute deadlines)."""
    with mcaplog.open_recording(irregular) as rec:
        span = (rec.end_ns - rec.start_ns) / 1e9
        n = rec.message_count
        lts = [m.log_time_ns for m in rec.messages()]
    with Sub("shipsync/rp10/**", free_port()) as sub:
        res = _replay(irregular, sub, "--rate", "10", run_id="rp10")
        sub.wait_count(n, 5)
    assert res.returncode == 0, res.stderr
    got = sorted(sub.got)
    assert len(got) == n
    took = (got[-1][0] - got[0][0]) / 1e9
    assert took >= span / 10 - 0.02, (took, span)  # at 11× or faster this fails
    assert took <= span / 10 + 0.1, (took, span)  # room for a late wake-up or two under load, not for a drift
    errs = _interval_errors([t for t, *_ in got], lts, 10.0)
    assert errs[len(errs) // 2] <= 1.0, f"median interval error {errs[len(errs) // 2]:.3f} ms"
    assert json.loads(res.stdout)["speed_x"] == pytest.approx(10, rel=0.1)


@pytest.mark.timeout(120)
@pytest.mark.parametrize("flags, sel", [
    (["--start", "2.5", "--end", "6"], {"start": 2.5, "end": 6.0}),
    (["--topics", "^state/"], {"topics": "^state/"}),
    (["--exclude", "pose|meas"], {"exclude": "pose|meas"}),
    (["--topics", "cmd|est", "--exclude", "main", "--start", "3", "--end", "3.6"],
     {"topics": "cmd|est", "exclude": "main", "start": 3.0, "end": 3.6}),
])
def test_selection_flags_pick_exactly_the_right_messages(free_port: Callable[[], int], sim_run: Path, flags: list[str],
                                                         sel: dict[str, Any]) -> None:
    want = _expected(sim_run, **sel)
    assert len(want) > 0
    with Sub("shipsync/rps/**", free_port()) as sub:
        res = _replay(sim_run, sub, "--rate", "0", *flags, run_id="rps")
        sub.wait_count(len(want), 5)
        time.sleep(0.2)  # nothing more may come
    assert res.returncode == 0, res.stderr
    got = [(k.split("/", 2)[2], d, q) for _t, k, d, q in sorted(sub.got)]
    assert _per_key(got) == _per_key(want)
    assert json.loads(res.stdout)["messages"] == len(want)


@pytest.mark.timeout(60)
def test_a_fresh_run_id_unless_one_is_given(free_port: Callable[[], int], irregular: Path) -> None:
    with Sub("shipsync/**", free_port()) as sub:
        res = _replay(irregular, sub, "--rate", "0", "--topics", "state", run_id=None)
        sub.wait_count(100, 5)
    assert res.returncode == 0, res.stderr
    rid = json.loads(res.stdout)["run_id"]
    assert rid.startswith("replay-") and rid != "orig"
    assert {k.split("/")[1] for _t, k, _d, _q in sub.got} == {rid}
    assert f"shipsync/{rid}/**" in res.stderr


@pytest.mark.timeout(60)
def test_loop_repeats_until_interrupted(free_port: Callable[[], int], irregular: Path) -> None:
    with mcaplog.open_recording(irregular) as rec:
        n = rec.message_count
    with Sub("shipsync/rpl/**", free_port()) as sub:
        p = subprocess.Popen([PY, "-m", "shipsync", "replay", str(irregular), "--rate", "0", "--loop", "--json",
                              "--run-id", "rpl", "--connect", f"tcp/127.0.0.1:{sub.port}"], cwd=ROOT,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            sub.wait_count(3 * n, 20)
            p.send_signal(signal.SIGINT)
            out, err = p.communicate(timeout=20)
        finally:
            if p.poll() is None:
                p.kill()
                p.wait()
    assert p.returncode == 0, err
    stats = json.loads(out)
    assert stats["loops"] >= 3 and stats["stopped"] == "signal SIGINT"
    first = [d for _t, _k, d, _q in sorted(sub.got)[:n]]
    second = [d for _t, _k, d, _q in sorted(sub.got)[n:2 * n]]
    assert first == second  # each loop is the recording again


@pytest.mark.timeout(60)
def test_space_pauses_and_resumes_on_a_terminal(free_port: Callable[[], int], irregular: Path) -> None:
    import pty

    master, slave = pty.openpty()
    with Sub("shipsync/rpk/**", free_port()) as sub:
        p = subprocess.Popen([PY, "-m", "shipsync", "replay", str(irregular), "--rate", "1", "--json",
                              "--run-id", "rpk", "--connect", f"tcp/127.0.0.1:{sub.port}"], cwd=ROOT,
                             stdin=slave, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        os.close(slave)
        try:
            sub.wait_count(50, 10)
            os.write(master, b" ")
            time.sleep(0.8)
            paused_at = len(sub.got)
            time.sleep(0.4)
            still = len(sub.got)
            os.write(master, b" ")
            out, err = p.communicate(timeout=20)
        finally:
            os.close(master)
            if p.poll() is None:
                p.kill()
                p.wait()
    assert p.returncode == 0, err
    assert "paused" in err and "resumed" in err
    assert still == paused_at  # nothing was published while paused
    stats = json.loads(out)
    assert stats["wall_s"] >= stats["span_s"] + 1.0  # the pause shifted the rest of the timeline
    assert stats["messages"] == len(sub.got)


@pytest.mark.timeout(120)
def test_bad_inputs_exit_2_with_no_traceback(free_port: Callable[[], int], tmp_path: Path, irregular: Path) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_text("not mcap\n" * 30)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(irregular.read_bytes()[:3000])
    cases = [
        ([str(junk)], "not an MCAP file"),
        ([str(cut)], "truncated"),
        ([str(tmp_path / "none.mcap")], "no such file"),
        ([str(irregular), "--topics", "state/("], "invalid regular expression"),
        ([str(irregular), "--exclude", "*"], "invalid regular expression"),
        ([str(irregular), "--rate", "-1"], "rate"),
        ([str(irregular), "--rate", "fast"], "rate"),
        ([str(irregular), "--start", "3", "--end", "1"], "before --start"),
        ([str(irregular), "--rerun", "observer,navigator"], "navigator"),
        ([str(irregular), "--run-id", "a*b"], "run id"),
    ]
    for args, needle in cases:
        res = subprocess.run([PY, "-m", "shipsync", "replay", *args, "--connect",
                              f"tcp/127.0.0.1:{free_port()}", "--wait", "0"], cwd=ROOT, capture_output=True,
                             text=True, timeout=30)
        assert res.returncode == 2, (args, res.stderr)
        assert needle in res.stderr and "Traceback" not in res.stderr, (args, res.stderr)


# --------------------------------------------------------------------------------------------
# regression replay
# --------------------------------------------------------------------------------------------

def _rerun(path: Path, services: str, *extra: str) -> tuple[int, dict[str, Any], str]:
    res = subprocess.run([PY, "-m", "shipsync", "replay", str(path), "--rerun", services, "--json", *extra],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    report = json.loads(res.stdout.strip().splitlines()[-1]) if res.stdout.strip() else {}
    return res.returncode, report, res.stderr


def _recorded_count(path: Path, suffix: str) -> int:
    with mcaplog.open_recording(path) as rec:
        return sum(ch.count for ch in rec.channels.values() if ch.suffix == suffix)


def _worst(report: dict[str, Any]) -> float:
    return max(f["max_abs_diff"] for k in report["keys"].values() for f in k["fields"].values())


@pytest.mark.timeout(180)
def test_rerun_of_a_lockstep_run_reproduces_it_exactly(tmp_path: Path) -> None:
    out = tmp_path / "up"
    up = subprocess.run([PY, "-m", "shipsync", "up", "shared/scenarios/paper.toml", "--clock", "lockstep", "--duration",
                         "15", "--out", str(out), "--viewer", "none"], cwd=ROOT, capture_output=True, text=True,
                        timeout=120)
    assert up.returncode == 0, up.stderr[-3000:]
    code, report, err = _rerun(out / "run.mcap", "observer,controller", "--tolerance", "0")
    assert code == 0, err
    # the re-run services' inputs that none of them produces: the fixes, and the monitor's verdicts
    assert report["exact_ticks"] and report["fed"] == ["meas/main", "meas/supply", "safety"]
    assert report["unmatched"] == 0
    for key in ("est", "cmd/supply", "mode"):
        k = report["keys"][key]
        assert k["compared"] == _recorded_count(out / "run.mcap", key) > 0, key
        assert k["fields"] and all(f["max_abs_diff"] == 0.0 for f in k["fields"].values()), (key, k)
    assert "e_hat" in report["keys"]["est"]["fields"] and "tau" in report["keys"]["cmd/supply"]["fields"]


@pytest.mark.timeout(180)
def test_rerun_judges_a_changed_observer_against_the_recording(sim_run: Path, tmp_path: Path) -> None:
    # the same code: exactly 0, for the observer alone and for the controller fed with the recorded estimates
    code, report, err = _rerun(sim_run, "observer")
    assert code == 0 and _worst(report) == 0.0 and report["keys"]["est"]["compared"] > 100, err
    assert not report["exact_ticks"]  # a sim recording: ticks from the stamps
    code, report, err = _rerun(sim_run, "controller", "--tolerance", "0")
    assert code == 0 and report["fed"] == ["est", "safety"] and _worst(report) == 0.0, err
    # yesterday's log, today's observer gain: the difference shows, field by field
    changed = tmp_path / "changed.mcap"
    with mcaplog.open_recording(sim_run) as rec:
        text = rec.scenario_text
        assert "omega_o = 0.3\n" in text
        with mcaplog.RunWriter(changed, run_id="sim", scenario_text=text.replace("omega_o = 0.3\n", "omega_o = 0.31\n"),
                               scenario_name="paper", seed=int(rec.run["seed"])) as w:
            for cid, seq, data, lt, pt in rec.ordered():
                ch = rec.channels[cid]
                w.write(ch.suffix, ch.kind, data, log_time_ns=lt, publish_time_ns=pt, sequence=seq)
    code, report, err = _rerun(changed, "observer", "--tolerance", "0")
    assert code == 1, err
    fields = report["keys"]["est"]["fields"]
    assert fields["e_hat"]["max_abs_diff"] > 1e-6 and fields["eta_m_hat"]["max_abs_diff"] > 1e-6
    assert fields["e"]["max_abs_diff"] == 0.0  # measured, not estimated: the same inputs went in
