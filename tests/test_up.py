"""``shipsync up``: every service a real process on 127.0.0.1, in lockstep and in real time.

Tolerances, stated:
* lockstep equals ``shipsync sim`` exactly (``state_digest`` and every metric but the wall time);
* real time, 20 s at the default rates: every 10 Hz topic within 2 % of rate × duration; 1 Hz health
  within one message, since 2 % of 20 is less than one (``mode`` is 1 Hz plus one per mode change, so
  only its heartbeat is checked); the supply ship converges as in
  one process: final position error within 5 % of ``shipsync sim``'s and separation within 2 m (real time
  differs from lockstep by design: a measurement reaches the thrusters within its own period instead of
  one tick per hop, so the trajectories are close, not equal).
"""

from __future__ import annotations

import json
import math
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import psutil
import pytest
from shipsync.config.scenario import load_scenario
from shipsync.engine.metrics import json_ready
from shipsync.nodes.registry import build_nodes
from shipsync.runtime.bus import BusOptions, open_session
from shipsync.services.sim import simulate

REPO = Path(__file__).resolve().parents[1]
PY = sys.executable
PAPER = str(REPO / "shared" / "scenarios" / "paper.toml")
STEPPED = ("plant-main", "plant-supply", "sensor-main", "sensor-supply", "observer", "controller", "helm")
QUIET = ["--no-logger", "--viewer", "none"]


def up(*argv: str) -> list[str]:
    return [PY, "-m", "shipsync", "up", PAPER, *argv]


def sim_metrics(duration: float) -> dict[str, Any]:
    return simulate(load_scenario(PAPER).with_overrides(duration_s=duration), None, mcap=False)[0]


def sim_counts(duration: float) -> Counter[str]:
    """How many messages each key carries when the same nodes step in one process."""
    sc = load_scenario(PAPER).with_overrides(duration_s=duration)
    nodes = build_nodes(sc).values()
    inbox: dict[str, Any] = {}
    counts: Counter[str] = Counter()
    for k in range(sc.steps + 1):
        outs = [m for n in nodes for m in n.step(k, inbox)]
        inbox.update(outs)
        counts.update(suffix for suffix, _ in outs)
    return counts


def same(a: Any, b: Any) -> bool:
    return a == b or (isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b))


class Spy:
    """A plain zenoh subscriber on ``shipsync/**`` that counts samples per key."""

    def __init__(self, session: Any) -> None:
        self.counts: Counter[str] = Counter()
        self.lock = threading.Lock()
        self.sub = session.declare_subscriber("shipsync/**", self._on)

    def _on(self, sample: Any) -> None:
        with self.lock:
            self.counts[str(sample.key_expr)] += 1

    def snapshot(self) -> Counter[str]:
        with self.lock:
            return Counter(self.counts)


def kill_tree(p: subprocess.Popen[Any]) -> None:
    """SIGTERM the launcher (it stops its children), then SIGKILL whatever is left, by pid."""
    try:
        kids = psutil.Process(p.pid).children(recursive=True)
    except psutil.NoSuchProcess:
        kids = []
    if p.poll() is None:
        p.send_signal(signal.SIGTERM)
        try:
            p.wait(timeout=20)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
    for k in kids:
        if k.is_running():
            k.kill()


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_lockstep_up_equals_sim_bit_for_bit(tmp_path: Path) -> None:
    out = tmp_path / "up"
    p = subprocess.Popen(up("--clock", "lockstep", "--duration", "120", "--out", str(out), *QUIET),
                         cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        _, err = p.communicate(timeout=200)
    finally:
        kill_tree(p)
    assert p.returncode == 0, err[-3000:]
    got = json.loads((out / "metrics.json").read_text())
    want = json_ready(sim_metrics(120.0))  # as written: 120 s end before the evaluation window, null and why
    assert got["state_digest"] == want["state_digest"]
    assert set(got) == set(want)
    for k in set(want) - {"wall_s", "realtime_factor"}:
        assert same(got[k], want[k]), (k, got[k], want[k])
    bus = json.loads((out / "bus.json").read_text())
    assert all(bus["services"][s]["steps"] == 1201 for s in STEPPED)
    assert all(code == 0 for code in bus["exit"].values()), bus["exit"]


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_a_killed_service_is_detected_named_and_the_rest_stopped(tmp_path: Path) -> None:
    p = subprocess.Popen(up("--clock", "realtime", "--duration", "120", "--out", str(tmp_path), *QUIET),
                         cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    lines: queue.SimpleQueue[tuple[float, str]] = queue.SimpleQueue()

    def pump() -> None:
        assert p.stderr is not None
        for line in p.stderr:
            lines.put((time.monotonic(), line))

    threading.Thread(target=pump, daemon=True).start()

    def wait_line(needle: str, timeout: float) -> tuple[float, str]:
        deadline = time.monotonic() + timeout
        seen = []
        while time.monotonic() < deadline:
            try:
                t, line = lines.get(timeout=0.1)
            except queue.Empty:
                continue
            seen.append(line)
            if needle in line:
                return t, line
        raise AssertionError(f"no {needle!r} from the launcher: {''.join(seen)[-2000:]}")

    try:
        wait_line("services alive", 60)
        time.sleep(1.5)  # running
        kids = {c.pid: c for c in psutil.Process(p.pid).children()}
        observer = [c for c in kids.values() if "shipsync.services.observer" in c.cmdline()]
        assert len(observer) == 1
        t_kill = time.monotonic()
        observer[0].kill()
        t_seen, line = wait_line("died", 10)
        assert "observer" in line and "SIGKILL" in line
        assert t_seen - t_kill < 1.0, f"detected {t_seen - t_kill:.2f} s after the kill"
        p.wait(timeout=30)
        assert p.returncode == 1
        assert not any(c.is_running() and c.status() != psutil.STATUS_ZOMBIE for c in kids.values())
    finally:
        kill_tree(p)


def test_drain_ends_within_its_budget_while_the_queue_never_runs_dry() -> None:
    """The launcher's loop over arrived states hands back to its signal and death checks every
    ``CHECK_S`` even when states arrive faster than it decodes them."""
    from shipsync.services.up import drain

    q: queue.SimpleQueue[int] = queue.SimpleQueue()
    feeding = threading.Event()
    stop = threading.Event()

    def feed() -> None:
        i = 0
        while not stop.is_set():
            q.put(i)
            i += 1
            feeding.set()
            time.sleep(0)

    t = threading.Thread(target=feed, daemon=True)
    t.start()
    try:
        assert feeding.wait(5.0)
        got = list(drain(q, 0.05))  # the feeder never pauses that long: only the budget ends it
        assert got and got == list(range(got[0], got[0] + len(got)))
        assert t.is_alive()  # it ended on its budget, not because the feeder stopped
    finally:
        stop.set()
        t.join(5.0)
    list(drain(q, 0.2))  # the rest; then a queue that runs dry: every queued event, in order, then the end
    for i in range(3):
        q.put(100 + i)
    assert list(drain(q, 0.2)) == [100, 101, 102]


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_two_run_ids_on_one_bus_do_not_mix(free_port: Callable[[], int], tmp_path: Path) -> None:
    port = free_port()
    hub = f"tcp/127.0.0.1:{port}"
    duration = 30.0
    procs: dict[str, subprocess.Popen[str]] = {}
    with open_session(BusOptions(run_id="spy", listen=(hub,))) as session:
        spy = Spy(session)
        try:
            for run in ("isoA", "isoB"):
                procs[run] = subprocess.Popen(
                    up("--clock", "lockstep", "--duration", str(duration), "--run-id", run, "--insecure",
                       "--connect", hub, "--out", str(tmp_path / run), *QUIET),
                    cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
            errs = {run: p.communicate(timeout=150)[1] for run, p in procs.items()}
        finally:
            for p in procs.values():
                kill_tree(p)
        time.sleep(0.3)
        counts = spy.snapshot()
    want = sim_metrics(duration)["state_digest"]
    expected = sim_counts(duration)
    for run, p in procs.items():
        assert p.returncode == 0, errs[run][-3000:]
        assert json.loads((tmp_path / run / "metrics.json").read_text())["state_digest"] == want, run
        for key, n in expected.items():  # exactly what one process publishes: nothing lost, doubled, mixed
            assert counts[f"shipsync/{run}/{key}"] == n, (run, key, counts[f"shipsync/{run}/{key}"], n)
        assert counts[f"shipsync/{run}/clock/tick"] == round(duration * 10) + 2  # ticks 0…300 and the stop
    assert {k.split("/")[1] for k in counts} == {"isoA", "isoB"}  # nothing anywhere else (no "default")


# --------------------------------------------------------------------------------------------
# one 20 s real-time run, several checks
# --------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def realtime_run(free_port: Callable[[], int], tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    out = tmp_path_factory.mktemp("rt")
    port = free_port()
    hub = f"tcp/127.0.0.1:{port}"
    run = f"rt{os.getpid()}"
    with open_session(BusOptions(run_id="spy", listen=(hub,))) as session:
        spy = Spy(session)
        # --spin-us, --keep-cpus-awake: every real-time figure below is judged with both on
        # --insecure: the spy joins as a plain peer (a secured run would refuse it)
        p = subprocess.Popen(up("--clock", "realtime", "--duration", "20", "--run-id", run, "--insecure",
                                "--connect", hub, "--out", str(out), "--spin-us", "150", "--keep-cpus-awake",
                                "--allow-overruns", *QUIET),
                             cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        try:
            _, err = p.communicate(timeout=120)
        finally:
            kill_tree(p)
        time.sleep(0.3)
        counts = spy.snapshot()
    prefix = f"shipsync/{run}/"
    yield {
        "code": p.returncode, "err": err, "out": out,
        "counts": {k[len(prefix):]: n for k, n in counts.items() if k.startswith(prefix)},
        "metrics": json.loads((out / "metrics.json").read_text()) if p.returncode == 0 else {},
        "bus": json.loads((out / "bus.json").read_text()),
    }


@pytest.mark.slow
@pytest.mark.timeout(200)
def test_realtime_message_counts_match_the_rates(realtime_run: dict[str, Any]) -> None:
    assert realtime_run["code"] == 0, realtime_run["err"][-3000:]
    counts = realtime_run["counts"]
    duration, tick_hz, sensor_hz, health_hz = 20.0, 10.0, 10.0, 1.0
    for key in ("state/main", "state/supply", "pose/main", "pose/supply", "cmd/main", "cmd/supply", "est"):
        assert abs(counts.get(key, 0) - tick_hz * duration) <= 0.02 * tick_hz * duration, (key, counts.get(key))
    for key in ("meas/main", "meas/supply"):
        assert abs(counts.get(key, 0) - sensor_hz * duration) <= 0.02 * sensor_hz * duration, (key, counts.get(key))
    for key in [f"health/{s}" for s in STEPPED]:
        assert abs(counts.get(key, 0) - health_hz * duration) <= 1, (key, counts.get(key))
    # mode: a 1 Hz heartbeat plus one message per mode change (start-up without an estimate is one)
    assert counts.get("mode", 0) >= health_hz * duration - 1, counts.get("mode")


@pytest.mark.slow
@pytest.mark.timeout(200)
def test_realtime_supply_ship_converges_as_in_one_process(realtime_run: dict[str, Any]) -> None:
    assert realtime_run["code"] == 0, realtime_run["err"][-3000:]
    got, want = realtime_run["metrics"], sim_metrics(20.0)
    assert got["steps"] == want["steps"] == 201
    assert abs(got["final_error_xy_m"] - want["final_error_xy_m"]) <= 0.05 * want["final_error_xy_m"]
    assert abs(got["min_separation_m"] - want["min_separation_m"]) <= 2.0
    assert got["final_error_xy_m"] < 0.8 * math.hypot(40.0, 20.0)  # it closes in from 45 m off station
    services = realtime_run["bus"]["services"]
    for s in STEPPED:
        assert services[s]["steps"] == 201 and services[s]["rejected"] == 0, (s, services[s])
        assert services[s]["spin_us"] == 150.0 and services[s]["rt_priority"] == 0, (s, services[s])
    # the services fed within the period warm their receive path at every wake-up but the first ticks'
    for s in ("observer", "controller", "plant-main", "plant-supply"):
        assert services[s]["steps"] - 3 <= services[s]["warmups"] <= services[s]["steps"], (s, services[s])
    for s in ("sensor-main", "sensor-supply", "helm"):  # step at their deadline: nothing to warm ahead of
        assert services[s]["warmups"] == 0, (s, services[s])


@pytest.mark.slow
@pytest.mark.timeout(200)
def test_the_cpus_are_kept_awake_for_the_run_and_released_after(realtime_run: dict[str, Any]) -> None:
    assert realtime_run["code"] == 0, realtime_run["err"][-3000:]
    pids = realtime_run["bus"]["awake_pids"]
    assert len(pids) == len(os.sched_getaffinity(0)) and len(set(pids)) == len(pids)
    assert f"keeping {len(pids)} CPUs awake" in realtime_run["err"]
    for pid in pids:  # stopped by the launcher, not left spinning
        assert not psutil.pid_exists(pid) or psutil.Process(pid).status() == psutil.STATUS_ZOMBIE, pid


@pytest.mark.slow
def test_keep_cpus_awake_is_refused_in_lockstep(tmp_path: Path) -> None:
    p = subprocess.run(up("--clock", "lockstep", "--keep-cpus-awake", "--out", str(tmp_path), *QUIET), cwd=REPO,
                       capture_output=True, text=True, timeout=30)
    assert p.returncode == 2 and "--keep-cpus-awake" in p.stderr and "realtime" in p.stderr, p.stderr
    assert "keeping" not in p.stderr  # refused before any process was started


@pytest.mark.slow
def test_spin_us_must_be_a_non_negative_number() -> None:
    p = subprocess.run(up("--spin-us", "-5", "--clock", "realtime"), cwd=REPO, capture_output=True, text=True,
                       timeout=30)
    assert p.returncode == 2 and "--spin-us" in p.stderr and "'-5'" in p.stderr, p.stderr


@pytest.mark.slow
@pytest.mark.timeout(200)
def test_realtime_measurement_reaches_the_thrusters_within_its_period(realtime_run: dict[str, Any]) -> None:
    """The phase chain works: measurement → observer → controller → plant inside one 100 ms period, not
    one period per hop (which would put the median near 300 ms). Speed itself is a benchmark."""
    assert realtime_run["code"] == 0, realtime_run["err"][-3000:]
    plant = realtime_run["bus"]["services"]["plant-supply"]
    assert plant["latency_n"] >= 150  # one per measurement that reached the thrusters
    assert 0.0 < plant["latency_p50_ms"] < 100.0
    assert realtime_run["bus"]["first_step_s"] is not None


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_a_listener_that_will_not_stop_is_killed_and_reported(tmp_path: Path) -> None:
    """A logger that ignores SIGINT and SIGTERM is SIGKILLed at shutdown, and the launcher says so (its
    file may lack the footer), instead of reporting a clean run."""
    from shipsync.services.up import Child, Launcher

    stubborn = ("import signal, time\n"
                "signal.signal(signal.SIGINT, signal.SIG_IGN)\n"
                "signal.signal(signal.SIGTERM, signal.SIG_IGN)\n"
                "print('ready', flush=True)\n"
                "time.sleep(60)\n")
    launcher = Launcher(args=None, sc=None, run_id="stubborn", out=tmp_path)
    logger = Child(name="logger", argv=[sys.executable, "-c", stubborn], stepped=False)
    quitter = Child(name="viewer", argv=[sys.executable, "-c", "import time; time.sleep(60)"], stepped=False)
    launcher.children = [logger, quitter]
    for c in launcher.children:
        launcher.start(c, dict(os.environ))
        assert c.thread is not None
        c.thread.start()
    try:
        assert logger.proc is not None and logger.proc.stdout is not None
        problems = launcher.shutdown()
    finally:
        for c in launcher.children:
            if c.proc is not None and c.proc.poll() is None:
                c.proc.kill()
                c.proc.wait(5)
    assert logger.exit_code == -signal.SIGKILL and logger.killed
    assert quitter.exit_code == -signal.SIGINT and not quitter.killed  # stopped by the first signal
    assert any(p.startswith("logger did not stop when asked and was killed") and "shipsync recover" in p
               for p in problems), problems
    assert any(p.startswith("viewer failed on shutdown") for p in problems), problems


def test_byte_compile_caches_every_module_of_the_project_fresh() -> None:
    """Before it starts ten interpreters the launcher caches the bytecode of the package (shared/ with its
    subpackages, services/, viewer/; with PYTHONDONTWRITEBYTECODE no process would, and each would compile
    every module)."""
    import importlib.util

    from shipsync.services.up import byte_compile

    root = Path(__file__).parent.parent
    sources = [p for pkg in ("shared", "services", "viewer") for p in (root / pkg).rglob("*.py")]
    assert len(sources) > 40
    for src in sources:  # whatever an earlier import cached goes: what is there next is byte_compile's
        Path(importlib.util.cache_from_source(str(src))).unlink(missing_ok=True)
    byte_compile()
    for src in sources:
        cached = Path(importlib.util.cache_from_source(str(src)))
        assert cached.is_file(), src
        # a timestamp pyc records the source's mtime and size: it is the current source's
        header = cached.read_bytes()[8:16]
        st = src.stat()
        assert int.from_bytes(header[:4], "little") == int(st.st_mtime) & 0xFFFFFFFF, src
        assert int.from_bytes(header[4:], "little") == st.st_size & 0xFFFFFFFF, src


def test_the_launchers_state_stream_equals_the_whole_run_in_bounded_memory() -> None:
    """States out of order, one tick with a ship missing, late ones within the reader's horizon: the same
    digest and metrics as the states gathered per tick for the whole run, never more than the horizon
    pending."""
    import random as random_mod

    from shipsync.config.scenario import load_scenario
    from shipsync.engine.metrics import MetricsAccumulator
    from shipsync.engine.sim import run_scenario
    from shipsync.services.up import StateStream

    sc = load_scenario("faults").with_overrides(duration_s=30.0)
    got: list[object] = []

    def hook(d: object) -> object:
        def on(_k: int, _t: float) -> None:
            got.extend([d.latest["state/main"], d.latest["state/supply"]])  # type: ignore[attr-defined]
        return on

    run_scenario(sc, None, mcap=False, on_tick=hook)
    rng = random_mod.Random(3)
    arrivals = [m for m in got if not (m.ship == "supply" and round(m.stamp / sc.dt) == 100)]  # type: ignore[attr-defined]
    for i in range(len(arrivals) - 1):  # neighbours swapped, some held back up to 3 s
        if rng.random() < 0.3:
            arrivals[i], arrivals[i + 1] = arrivals[i + 1], arrivals[i]
    for i in sorted(rng.sample(range(len(arrivals) - 60), 20), reverse=True):  # 20 held back 3 s (30 ticks)
        arrivals.insert(i + 60, arrivals.pop(i))
    stream, most = StateStream(sc), 0
    for m in arrivals:
        stream.add(m)  # type: ignore[arg-type]
        most = max(most, len(stream.pending))
    metrics, lost = stream.result(None, 1.0, [])
    ref = MetricsAccumulator(sc)
    ref.add_verdicts(None, None)
    states = {"main": {}, "supply": {}}
    for m in arrivals:
        states[m.ship][round(m.stamp / sc.dt)] = m  # type: ignore[attr-defined]
    ks = sorted(set(states["main"]) & set(states["supply"]))
    for k in ks:
        ref.add(k, states["main"][k], states["supply"][k])
    assert metrics == ref.result(1.0) and lost == sc.steps + 1 - len(ks) == 1
    assert most <= stream.horizon + 1
