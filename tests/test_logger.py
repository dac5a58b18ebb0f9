"""The logger service: real processes on loopback, MCAP read back with the mcap library (CRCs on).

A publisher process (this file run as a script) puts contract messages through the bus put path
(``shipsync.runtime.bus.Writer``, so each carries the bus header) and writes down every payload it put, with its
wall-clock put time; the logger's MCAP must hold exactly those bytes, in order, per channel.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable


class Proc:
    """A child process whose stderr is collected line by line in the background."""

    def __init__(self, args: list[str], **kw: object) -> None:
        self.p = subprocess.Popen(args, cwd=ROOT, stderr=subprocess.PIPE, text=True, **kw)  # type: ignore[call-overload]
        self.lines: list[str] = []
        self._cv = threading.Condition()
        self._t = threading.Thread(target=self._pump, daemon=True)
        self._t.start()

    def _pump(self) -> None:
        assert self.p.stderr is not None
        for line in self.p.stderr:
            with self._cv:
                self.lines.append(line)
                self._cv.notify_all()

    def wait_line(self, pattern: str, timeout: float) -> str:
        rx = re.compile(pattern)
        deadline = time.monotonic() + timeout
        with self._cv:
            while True:
                for line in self.lines:
                    if rx.search(line):
                        return line
                left = deadline - time.monotonic()
                if left <= 0 or (self.p.poll() is not None and not self._t.is_alive()):
                    raise AssertionError(f"no line matching {pattern!r}; stderr: {''.join(self.lines)[-2000:]}")
                self._cv.wait(min(left, 0.1))

    def stop(self) -> None:
        if self.p.poll() is None:
            self.p.kill()
        self.p.wait(10)
        self._t.join(5)

    @property
    def stderr(self) -> str:
        self._t.join(5)
        return "".join(self.lines)


@pytest.fixture
def procs() -> Iterator[list[Proc]]:
    started: list[Proc] = []
    try:
        yield started
    finally:
        for p in started:
            p.stop()


def _logger(procs: list[Proc], out: Path, port: int, run_id: str, *extra: str) -> Proc:
    lg = Proc([PY, "-m", "shipsync.services.logger", "--out", str(out), "--run-id", run_id,
               "--listen", f"tcp/127.0.0.1:{port}", *extra])
    procs.append(lg)
    lg.wait_line(r"recording shipsync/", 20)
    return lg


def _publisher(procs: list[Proc], port: int, run_id: str, record: Path, *, ticks: int, hz: float) -> Proc:
    pub = Proc([PY, str(Path(__file__)), "--connect", f"tcp/127.0.0.1:{port}", "--run-id", run_id,
                "--ticks", str(ticks), "--hz", str(hz), "--record", str(record)], stdout=subprocess.PIPE)
    procs.append(pub)
    return pub


def _published(record: Path) -> list[dict[str, object]]:
    return [json.loads(line) for line in record.read_text().splitlines()]


def _read_mcap(path: Path) -> dict[str, list[tuple[bytes, int, int]]]:
    from mcap.reader import NonSeekingReader

    out: dict[str, list[tuple[bytes, int, int]]] = {}
    with path.open("rb") as f:
        for _s, ch, m in NonSeekingReader(f, validate_crcs=True).iter_messages(log_time_order=False):
            out.setdefault(ch.topic, []).append((m.data, m.sequence, m.log_time))
    return out


@pytest.mark.timeout(90)
def test_every_published_message_is_recorded_byte_identical_in_order(free_port: Callable[[], int], tmp_path: Path,
                                                                     procs: list[Proc]) -> None:
    port, run_id = free_port(), f"log-{os.getpid()}-a"
    scenario = ROOT / "shared" / "scenarios" / "paper.toml"
    lg = _logger(procs, tmp_path, port, run_id, "--scenario", str(scenario))
    record = tmp_path / "published.jsonl"
    pub = _publisher(procs, port, run_id, record, ticks=3000, hz=0)  # as fast as it goes
    assert pub.p.wait(60) == 0, pub.stderr
    time.sleep(0.5)
    lg.p.send_signal(signal.SIGTERM)
    assert lg.p.wait(15) == 0, lg.stderr
    published = _published(record)
    want: dict[str, list[tuple[bytes, int]]] = {}
    for m in published:
        want.setdefault(f"shipsync/{run_id}/{m['suffix']}", []).append((bytes.fromhex(str(m["data"])), int(m["seq"])))  # type: ignore[call-overload]
    got = _read_mcap(tmp_path / "run.mcap")
    for topic, msgs in want.items():
        assert [(d, s) for d, s, _t in got[topic]] == msgs, topic
    assert sum(len(v) for v in want.values()) == len(published) > 3000 * 5
    # the logger's own health is recorded too, and its Foxglove display of the states; nothing else
    assert set(got) - set(want) == {f"shipsync/{run_id}/health/logger", "/foxglove/tf", "/foxglove/scene"}

    from shipsync.log import mcaplog

    with mcaplog.open_recording(tmp_path / "run.mcap") as rec:
        assert rec.run["scenario_name"] == "paper" and rec.run["writer"] == "shipsync-logger"
        assert rec.scenario_text == scenario.read_text()
        st = rec.audit_status()
        assert st["status"] == "signal SIGTERM"
        assert int(st["undecodable"]) == sum(1 for m in published if m["suffix"] == "meas/supply")
        assert int(st["unknown_keys"]) == 0
        audit = rec.audit()
        assert audit is not None
        est_seqs = [int(m["seq"]) for m in published if m["suffix"] == "est"]  # type: ignore[call-overload]
        skipped = est_seqs[-1] - est_seqs[0] + 1 - len(est_seqs)
        assert skipped == 30 and audit["est"]["missing"] == skipped and audit["est"]["gaps"] == skipped
        assert all(a["missing"] == 0 and a["duplicates"] == 0 for s, a in audit.items() if s != "est"), audit
        assert audit["faults"]["count"] == 3000 // 50  # the fault records are recorded like any key


@pytest.mark.timeout(180)
def test_a_lockstep_run_is_recorded_completely_and_equals_the_sim(tmp_path: Path) -> None:
    """Under ``shipsync up --clock lockstep`` the acknowledgements list every (key, seq) put; all are in the MCAP,
    in order, and equal to what ``shipsync sim`` writes, bit for bit once the wall-clock latency probe
    (``origin_ns``) is set aside."""
    from dataclasses import replace

    from mcap.reader import SeekingReader
    from shipsync.wire import contract as c

    up = subprocess.run([PY, "-m", "shipsync", "up", "shared/scenarios/paper.toml", "--clock", "lockstep", "--duration",
                         "10", "--out", str(tmp_path / "up"), "--viewer", "none"], cwd=ROOT, capture_output=True,
                        text=True, timeout=120)
    assert up.returncode == 0, up.stderr[-3000:]
    sim = subprocess.run([PY, "-m", "shipsync", "sim", "shared/scenarios/paper.toml", "--duration", "10", "--out",
                          str(tmp_path / "sim"), "--no-report", "--quiet"], cwd=ROOT, capture_output=True, text=True,
                         timeout=120)
    assert sim.returncode == 0, sim.stderr

    def read(path: Path) -> dict[str, list[tuple[int, bytes]]]:
        out: dict[str, list[tuple[int, bytes]]] = {}
        with path.open("rb") as f:
            for _s, ch, m in SeekingReader(f, validate_crcs=True).iter_messages(log_time_order=False):
                if ch.topic.startswith("shipsync/"):  # the bus keys (the display channels: tests/test_foxglove.py)
                    out.setdefault(ch.topic.split("/", 2)[2], []).append((m.sequence, m.data))
        return out

    live, ref = read(tmp_path / "up" / "run.mcap"), read(tmp_path / "sim" / "run.mcap")
    acked: dict[str, set[int]] = {}
    for suffix, msgs in live.items():
        if suffix.startswith("clock/ack/"):
            for _q, data in msgs:
                for p in c.decode("Ack", data).puts:
                    acked.setdefault(p.key, set()).add(p.seq)
    assert set(acked) >= {"state/main", "pose/supply", "meas/main", "est", "cmd/supply", "mode"}
    for key, seqs in acked.items():
        got = [q for q, _d in live[key]]
        assert got == sorted(seqs), f"{key}: recorded {len(got)}, acknowledged {len(seqs)}, or out of order"

    def canon(suffix: str, data: bytes) -> bytes:
        kind = c.kind_for_suffix(suffix)
        if kind == c.POSE_KIND:
            return data
        m = c.decode(kind, data)
        return c.encode(replace(m, origin_ns=0) if hasattr(m, "origin_ns") else m)

    for key, msgs in ref.items():
        assert [(q, canon(key, d)) for q, d in live[key]] == [(q, canon(key, d)) for q, d in msgs], key
    assert live["pose/main"] == ref["pose/main"]  # no wall-clock field at all: the very same bytes


@pytest.mark.timeout(90)
def test_sigkilled_logger_loses_at_most_100ms_after_recover(free_port: Callable[[], int], tmp_path: Path,
                                                            procs: list[Proc]) -> None:
    port, run_id = free_port(), f"log-{os.getpid()}-k"
    lg = _logger(procs, tmp_path, port, run_id)
    record = tmp_path / "published.jsonl"
    pub = _publisher(procs, port, run_id, record, ticks=800, hz=200)  # 4 s in real time
    pub.wait_line("publishing", 20)
    time.sleep(1.5)
    kill_ns = time.time_ns()
    lg.p.send_signal(signal.SIGKILL)
    lg.p.wait(10)
    assert pub.p.wait(30) == 0, pub.stderr
    broken = tmp_path / "run.mcap"
    fixed = tmp_path / "fixed.mcap"
    res = subprocess.run([PY, "-m", "shipsync", "recover", str(broken), "-o", str(fixed)], cwd=ROOT,
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    info = subprocess.run([PY, "-m", "shipsync", "info", str(fixed), "--json", "--verify"], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)
    assert info.returncode == 0, info.stderr
    summary = json.loads(info.stdout)
    got = _read_mcap(fixed)
    published = _published(record)
    by_topic: dict[str, list[dict[str, object]]] = {}
    for m in published:
        by_topic.setdefault(f"shipsync/{run_id}/{m['suffix']}", []).append(m)
    n_salvaged = 0
    for topic, msgs in by_topic.items():
        rec = got.get(topic, [])
        # a prefix, byte for byte ...
        assert [d for d, _s, _t in rec] == [bytes.fromhex(str(m["data"])) for m in msgs[:len(rec)]], topic
        # ... that holds everything put more than 100 ms before the kill
        old = [m for m in msgs if int(m["t_ns"]) < kill_ns - 100_000_000]  # type: ignore[call-overload]
        assert len(rec) >= len(old), f"{topic}: {len(old) - len(rec)} messages older than 100 ms lost"
        n_salvaged += len(rec)
    assert 0 < n_salvaged < len(published)  # the kill really was mid-run
    last_ns = max(t for v in got.values() for _d, _s, t in v)
    print(f"salvaged {n_salvaged} of {len(published)}; newest salvaged message received "
          f"{(kill_ns - last_ns) / 1e6:.1f} ms before the kill")
    assert summary["messages"] == n_salvaged + len(got.get(f"shipsync/{run_id}/health/logger", []))
    assert summary["verify"]["ok"] and summary["recovered"]["bad_chunks"] == "0"


@pytest.mark.timeout(60)
def test_sigint_when_idle_exits_promptly_with_a_finished_file(free_port: Callable[[], int], tmp_path: Path,
                                                              procs: list[Proc]) -> None:
    port, run_id = free_port(), f"log-{os.getpid()}-i"
    lg = _logger(procs, tmp_path, port, run_id)
    t0 = time.monotonic()
    lg.p.send_signal(signal.SIGINT)
    assert lg.p.wait(10) == 0, lg.stderr
    assert time.monotonic() - t0 < 5
    from shipsync.log import mcaplog

    with mcaplog.open_recording(tmp_path / "run.mcap") as rec:
        assert rec.audit_status()["status"] == "signal SIGINT"
        assert rec.run["run_id"] == run_id


@pytest.mark.timeout(60)
def test_help_and_bad_arguments(free_port: Callable[[], int], tmp_path: Path) -> None:
    ok = subprocess.run([PY, "-m", "shipsync.services.logger", "--help"], cwd=ROOT, capture_output=True, text=True,
                        timeout=30)
    assert ok.returncode == 0 and "--flush-ms" in ok.stdout and "--run-id" in ok.stdout
    not_a_dir = tmp_path / "file"
    not_a_dir.write_text("x")
    for args, needle in ((["--flush-ms", "500"], "--flush-ms"),
                         (["--scenario", str(tmp_path / "nope.toml")], "nope.toml"),
                         (["--out", str(not_a_dir)], "file"),
                         (["--run-id", "a/b"], "run id")):
        res = subprocess.run([PY, "-m", "shipsync.services.logger", "--listen", f"tcp/127.0.0.1:{free_port()}", *args],
                             cwd=ROOT, capture_output=True, text=True, timeout=30)
        assert res.returncode == 2, (args, res.stderr)
        assert "Traceback" not in res.stderr and needle in res.stderr, (args, res.stderr)


# --------------------------------------------------------------------------------------------
# the publisher process
# --------------------------------------------------------------------------------------------

def _publish_main() -> int:
    sys.path.insert(0, str(ROOT))
    from shipsync.runtime.bus import AliveWatcher, Writer, add_bus_arguments, bus_options, open_session
    from shipsync.wire import contract as c

    ap = argparse.ArgumentParser()
    add_bus_arguments(ap)
    ap.add_argument("--ticks", type=int, required=True)
    ap.add_argument("--hz", type=float, required=True)
    ap.add_argument("--record", type=Path, required=True)
    a = ap.parse_args()
    opts = bus_options(a)
    log: list[str] = []
    with open_session(opts) as session:
        watcher = AliveWatcher(session, opts.run_id)
        if watcher.wait_for(["logger"], 20):
            print("logger not alive", file=sys.stderr)
            return 1
        w = Writer(session, opts.run_id, block=True)
        raw = w.raw_put

        def logged(suffix: str, payload: bytes, seq: int, t: float, k: int) -> None:
            log.append(json.dumps({"suffix": suffix, "seq": seq, "data": payload.hex(), "t_ns": time.time_ns()}))
            raw(suffix, payload, seq, t, k)

        w.put_path = logged
        print("publishing", file=sys.stderr, flush=True)
        t0 = time.perf_counter()
        for k in range(1, a.ticks + 1):
            t = k * 0.005
            st = c.ShipState(t, "plant-main", k, "main", (2.5 * t, 0.5 * k, 0.001 * k), (2.5, 0.0, 0.0))
            v = (0.01 * k, -0.02 * k, 0.0)
            w.publish("state/main", st, t, k)
            w.publish("pose/main", c.pose_of(st), t, k)
            w.publish("meas/main", c.Measurement(t, "sensor-main", k, "main", (1.0, 2.0, 0.1), time.time_ns()), t, k)
            # est skips a seq every 100 ticks: what a lossy bus looks like to the logger's audit
            w.publish("est", c.Estimate(t, "observer", k + k // 100, v, v, v, v, v, v, v, v, v), t, k)
            w.publish("cmd/supply", c.Command(t, "controller", k, "supply", v, v), t, k)
            if k % 50 == 0:  # a corrupted payload, as the fault layer makes them, and its fault record
                w.put_path("meas/supply", b"\x0a\xff\xff\xff\xff", k // 50, t, k)
                w.publish("faults", c.FaultEvent(t, "faults", k // 50, "meas/supply", "corrupt", "5 bytes"), t, k)
            if a.hz > 0:
                delay = t0 + k / a.hz - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
        time.sleep(0.2)
        w.close()
        watcher.close()
    a.record.write_text("\n".join(log) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(_publish_main())
