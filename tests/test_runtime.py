"""shipsync.runtime.service: the real-time loop (absolute deadlines, health, stop), with a small fake node."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import pytest
from shipsync.nodes.graph import producer_of
from shipsync.runtime.bus import BusOptions, Reader, Writer, open_session
from shipsync.runtime.service import (
    ROOMY_PERIOD_S,
    LoopOptions,
    StopFlag,
    arm_lead_s,
    default_phase_s,
    input_wait_s,
    percentile,
    run_service,
    same_period_inputs,
)
from shipsync.wire.contract import Measurement

pytestmark = pytest.mark.timeout(60)


class Ticker:
    """A sensor-like node without inputs: records when each tick is stepped, publishes a measurement."""

    service = "sensor-main"
    inputs: tuple[str, ...] = ()
    outputs = ("meas/main",)

    def __init__(self) -> None:
        self.steps: list[tuple[int, int]] = []  # (k, wall ns)

    def step(self, k: int, inbox: Mapping[str, Any]) -> list[tuple[str, Any]]:
        self.steps.append((k, time.time_ns()))
        return [("meas/main", Measurement(k * 0.02, self.service, k + 1, "main", (float(k), 0.0, 0.0)))]


def test_phases_put_the_chain_in_order() -> None:
    period = 0.01
    # the time-triggered roles: sensors first, the helm after them, both within the period
    assert default_phase_s("sensor-main", period) == default_phase_s("sensor-supply", period) == 0.0
    assert 0.0 < default_phase_s("helm", period) < period / 2
    assert 0.0 < default_phase_s("helm", 0.002) < 0.002  # 500 Hz still fits
    for p in (1.0, 0.1, 0.01, 0.005, 0.002, 0.001):  # in time for the main plant's wait
        assert 0.0 < default_phase_s("helm", p) <= min(3e-3, 0.6 * input_wait_s(p)), p
    assert default_phase_s("helm", 0.01) == 3e-3  # with room: after the supply ship's chain
    assert default_phase_s("helm", 0.002) == 0.4e-3  # without: right after the sensors, as before
    # the roles fed within the period step on arrival, never before the period starts ...
    for s in ("observer", "controller", "plant-main", "plant-supply"):
        assert default_phase_s(s, period) == 0.0
    # ... wake ahead of it to wait, and give up waiting before the next tick's wake-up
    for p in (0.1, 0.01, 0.002):
        assert 0.0 < arm_lead_s(p) <= 1e-3 and 0.0 < input_wait_s(p) <= 5e-3
        assert input_wait_s(p) + arm_lead_s(p) <= p
        # with room in the period, staggered down the chain so that their wake-ups (and warm-ups) do
        # not queue on one another; at 500 Hz all at once, as before
        leads = [arm_lead_s(p, s) for s in ("observer", "controller", "plant-main")]
        assert arm_lead_s(p, "plant-supply") == leads[2] and arm_lead_s(p) == leads[0] > 0.0
        if p >= ROOMY_PERIOD_S:
            assert leads[0] > leads[1] > leads[2] > 0.0
        else:
            assert leads[0] == leads[1] == leads[2]
    assert producer_of("cmd/supply") == "controller" and producer_of("cmd/main") == "helm"
    assert same_period_inputs("observer", ("meas/main", "meas/supply")) == ("meas/main", "meas/supply")
    assert same_period_inputs("controller", ("est",)) == ("est",)
    assert same_period_inputs("plant-supply", ("cmd/supply",)) == ("cmd/supply",)
    assert same_period_inputs("sensor-main", ("state/main",)) == ()  # the plant runs later: last period's
    assert same_period_inputs("helm", ("state/main",)) == ()


def test_percentile_nearest_rank() -> None:
    v = [float(i) for i in range(1, 101)]
    assert (percentile(v, 50), percentile(v, 99), percentile(v, 100)) == (50.0, 99.0, 100.0)
    assert percentile([], 99) == 0.0 and percentile([3.0], 1) == 3.0


@pytest.mark.slow
def test_realtime_loop_steps_every_tick_on_absolute_deadlines(free_port: Callable[[], int], tmp_path: Path) -> None:
    port = free_port()
    run = f"rt{port}"
    node = Ticker()
    tick_hz, last = 50.0, 30
    start = time.time() + 0.5
    opts = LoopOptions(clock="realtime", tick_hz=tick_hz, last_tick=last, health_every=10, start_at=start,
                       stats_path=str(tmp_path / "stats.json"))
    got: list[Any] = []
    with open_session(BusOptions(run_id=run, listen=(f"tcp/127.0.0.1:{port}",))) as spy:
        reader = Reader(spy, run, ("meas/main", "health/sensor-main"),
                        handler=lambda s, smp: got.append(reader.decode(s, smp)))
        result: list[int] = []
        t = threading.Thread(target=lambda: result.append(run_service(
            node, BusOptions(run_id=run, connect=(f"tcp/127.0.0.1:{port}",)), opts, log=lambda _l: None)))
        t.start()
        t.join(timeout=20)
        assert not t.is_alive()
        time.sleep(0.2)
    assert result == [0]
    assert [k for k, _ in node.steps] == list(range(last + 1))  # every tick once, in order, none skipped
    phase_ns = default_phase_s(node.service, 1 / tick_hz) * 1e9
    for k, wall in node.steps:  # never before its deadline (absolute: no drift, whatever the overruns)
        assert wall >= start * 1e9 + k * 1e9 / tick_hz + phase_ns - 2e6, k
    meas = [r for r in got if r.suffix == "meas/main"]
    assert [r.k for r in meas] == list(range(last + 1))  # the bus header carries the tick of each put
    assert all(r.epoch_ns == round(start * 1e9) or abs(r.epoch_ns - start * 1e9) < 1e3 for r in meas)
    health = [r.msg for r in got if r.suffix == "health/sensor-main"]
    assert [h.seq for h in health] == [1, 2, 3]  # at k = 9, 19, 29
    assert all(h.service == "sensor-main" and h.rate_hz > 0 for h in health)
    assert health[-1].published == 30 + 2  # 30 measurements and the two healths before it
    stats = json.loads((tmp_path / "stats.json").read_text())
    assert stats["steps"] == last + 1 and stats["service"] == "sensor-main"
    assert stats["jitter_max_ms"] >= stats["jitter_p99_ms"] >= stats["jitter_p50_ms"]


@pytest.mark.slow
def test_waiting_service_stops_at_once_and_says_why(free_port: Callable[[], int]) -> None:
    port = free_port()
    stop = StopFlag()
    opts = LoopOptions(clock="realtime", tick_hz=10.0, last_tick=10)  # no start time: waits for the bus
    result: list[int] = []
    bus = BusOptions(run_id=f"w{port}", listen=(f"tcp/127.0.0.1:{port}",))
    t = threading.Thread(target=lambda: result.append(run_service(Ticker(), bus, opts, stop=stop,
                                                                  log=lambda _l: None)))
    t.start()
    time.sleep(0.5)
    assert t.is_alive()  # still waiting for the run's start
    stop.set(15)
    t.join(timeout=5)
    assert not t.is_alive() and result == [128 + 15]


@pytest.mark.slow
def test_epoch_is_taken_from_any_message(free_port: Callable[[], int], tmp_path: Path) -> None:
    """A service that missed the start announcement learns the tick grid from its inputs' header."""

    class Follower(Ticker):
        service = "observer"
        inputs = ("meas/main",)
        outputs = ("est",)

        def step(self, k: int, inbox: Mapping[str, Any]) -> list[tuple[str, Any]]:
            self.steps.append((k, time.time_ns()))
            return []

    port = free_port()
    run = f"ep{port}"
    node = Follower()
    opts = LoopOptions(clock="realtime", tick_hz=50.0, last_tick=20)
    result: list[int] = []
    with open_session(BusOptions(run_id=run, listen=(f"tcp/127.0.0.1:{port}",))) as hub:
        t = threading.Thread(target=lambda: result.append(run_service(
            node, BusOptions(run_id=run, connect=(f"tcp/127.0.0.1:{port}",)), opts, log=lambda _l: None)))
        t.start()
        w = Writer(hub, run)
        deadline = time.monotonic() + 10
        while not w.publisher("meas/main").matching_status and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.2)
        epoch = w.epoch_ns = time.time_ns() + 500_000_000  # tick 0 a little after this message
        # until it is heard: a put within moments of a new subscription may vanish (see shipsync.runtime.lockstep)
        for i in range(8):  # all before tick 0
            w.publish("meas/main", Measurement(0.0, "sensor-main", i + 1, "main", (0.0, 0.0, 0.0)), 0.0, 0)
            time.sleep(0.05)
        t.join(timeout=20)
    assert result == [0]
    assert [k for k, _ in node.steps] == list(range(21))
    assert node.steps[0][1] >= epoch + default_phase_s("observer", 0.02) * 1e9 - 2e6


@pytest.mark.slow
def test_an_overrun_is_counted_with_its_wall_time(free_port: Callable[[], int], tmp_path: Path) -> None:
    """A step that outlasts its period is an overrun, and the stats say when (so that a stall every
    process saw at once can be told from a slow loop)."""

    class Slow(Ticker):
        def step(self, k: int, inbox: Mapping[str, Any]) -> list[tuple[str, Any]]:
            out = super().step(k, inbox)
            if k == 5:
                time.sleep(0.06)  # three 20 ms periods
            return out

    node = Slow()
    opts = LoopOptions(clock="realtime", tick_hz=50.0, last_tick=15, start_at=time.time() + 0.3,
                       stats_path=str(tmp_path / "stats.json"))
    port = free_port()
    assert run_service(node, BusOptions(run_id=f"o{port}", listen=(f"tcp/127.0.0.1:{port}",)), opts,
                       log=lambda _l: None) == 0
    stats = json.loads((tmp_path / "stats.json").read_text())
    slow_at = dict(node.steps)[5]
    assert stats["overruns"] >= 1 and len(stats["overrun_at_ns"]) == stats["overruns"]
    marks = stats["overrun_at_ns"]
    assert any(slow_at + 55e6 < t < slow_at + 200e6 for t in marks), (slow_at, marks)  # the slow step's
    first, last = node.steps[0][1], node.steps[-1][1]
    assert all(first < t < last + 100e6 for t in marks), (first, last, marks)  # others: load, in the run


class Follower(Ticker):
    """An observer-like node with one same-period input: records who stepped it, on which message."""

    service = "observer"
    inputs = ("meas/main",)
    outputs = ("est",)

    def __init__(self, fail_at: int = -1) -> None:
        super().__init__()
        self.fail_at = fail_at
        self.seen: list[tuple[int, int, int, int]] = []  # k, wall ns, thread, input's seq

    def step(self, k: int, inbox: Mapping[str, Any]) -> list[tuple[str, Any]]:
        m = inbox.get("meas/main")
        self.seen.append((k, time.time_ns(), threading.get_ident(), m.seq if m is not None else -1))
        if k == self.fail_at:
            raise RuntimeError(f"step {k} failed")
        return []


LATE_HZ, LATE_LAST, LATE_S, WAIT_S = 5.0, 5, 0.04, 0.08  # the input comes 40 ms after the phase


def feed_late(node: Follower, stats: Path, skipped: int, late_s: float = LATE_S, hz: float = LATE_HZ,
              last: int = LATE_LAST, *, port: int) -> tuple[list[Any], int, dict[int, int], float]:
    """Run ``node`` in real time on a loop thread and put its input ``late_s`` after its phase every tick
    but ``skipped``. Returns (what run_service returned or raised, loop thread id, put times, epoch)."""
    run = f"late{port}"
    start = time.time() + 2.0
    opts = LoopOptions(clock="realtime", tick_hz=hz, last_tick=last, start_at=start, fresh_wait_s=WAIT_S,
                       stats_path=str(stats))
    phase = default_phase_s(node.service, 1 / hz)
    put_at: dict[int, int] = {}
    result: list[Any] = []

    def loop() -> None:
        try:
            result.append(run_service(node, BusOptions(run_id=run, connect=(f"tcp/127.0.0.1:{port}",)), opts,
                                      log=lambda _l: None))
        except RuntimeError as exc:
            result.append(exc)

    with open_session(BusOptions(run_id=run, listen=(f"tcp/127.0.0.1:{port}",))) as hub:
        t = threading.Thread(target=loop)
        t.start()
        w = Writer(hub, run, epoch_ns=round(start * 1e9))
        deadline = time.monotonic() + 10
        while not w.publisher("meas/main").matching_status and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.2)  # routes settle (see shipsync.runtime.lockstep)
        assert time.time() < start, "the service took over 2 s to subscribe"
        for k in range(last + 1):
            time.sleep(max(0.0, start + k / hz + phase + late_s - time.time()))
            if k != skipped and t.is_alive():
                put_at[k] = time.time_ns()
                w.publish("meas/main", Measurement(k / hz, "sensor-main", k + 1, "main", (0.0, 0.0, 0.0)),
                          k / hz, k)
        t.join(timeout=20)
    assert not t.is_alive() and t.ident is not None
    return result, t.ident, put_at, start


@pytest.mark.slow
def test_a_late_input_is_stepped_on_as_it_arrives(free_port: Callable[[], int], tmp_path: Path) -> None:
    """At its phase a service with a same-period input waits for it; the step then runs on the zenoh
    thread the moment it arrives (not after waking the loop), and if it never comes the loop steps on
    what it has once the wait runs out."""
    node, skipped = Follower(), 3  # no measurement at tick 3
    result, loop_id, put_at, start = feed_late(node, tmp_path / "stats.json", skipped, port=free_port())
    phase = default_phase_s(node.service, 1 / LATE_HZ)
    assert result == [0]
    assert [s[0] for s in node.seen] == list(range(LATE_LAST + 1))
    for k, wall, thread, seq in node.seen:
        if k == skipped:  # the loop itself, after the whole wait, on the last tick's measurement
            assert thread == loop_id and seq == k
            assert wall >= (start + k / LATE_HZ + phase + WAIT_S) * 1e9 - 2e6
        else:  # the network thread, on this tick's measurement, once it is there
            assert thread != loop_id and seq == k + 1 and wall >= put_at[k], k
    stats = json.loads((tmp_path / "stats.json").read_text())
    assert stats["input_wait_p50_ms"] >= LATE_S * 1e3 - 2


@pytest.mark.slow
def test_a_service_fed_within_the_period_never_steps_before_its_phase(free_port: Callable[[], int],
                                                                      tmp_path: Path) -> None:
    """It wakes ahead of its phase to wait for its input; an input that is in before the phase (a
    sender's clock a little ahead) is stepped on at the phase, not at once on arrival."""
    period = 1 / LATE_HZ
    node = Follower()
    early = 0.7 * arm_lead_s(period, node.service)  # after the wake-up, before the phase
    result, _, put_at, start = feed_late(node, tmp_path / "stats.json", skipped=-1, late_s=-early, port=free_port())
    phase = default_phase_s(node.service, period)
    assert result == [0]
    assert [s[0] for s in node.seen] == list(range(LATE_LAST + 1))
    for k, wall, _thread, seq in node.seen:
        assert seq == k + 1 and wall >= put_at[k], k  # on this tick's measurement
        assert wall >= (start + k * period + phase) * 1e9 - 1e5, (k, (wall - put_at[k]) / 1e6)


@pytest.mark.slow
def test_the_receive_path_is_warmed_at_each_wake_up_only_at_low_rates(free_port: Callable[[], int],
                                                                      tmp_path: Path) -> None:
    """Every wake-up after the first input warms the receive path at 5 Hz; at 250 Hz (a 4 ms period)
    none does, since there the CPU is short and the caches stay warm."""
    result, _, _, _ = feed_late(Follower(), tmp_path / "slow.json", skipped=-1, port=free_port())
    stats = json.loads((tmp_path / "slow.json").read_text())
    assert result == [0] and stats["steps"] == LATE_LAST + 1
    assert stats["warmups"] == LATE_LAST  # all but tick 0's, before any sample had come
    result, _, _, _ = feed_late(Follower(), tmp_path / "fast.json", skipped=-1, late_s=0.0, hz=250.0, last=50,
                                port=free_port())
    stats = json.loads((tmp_path / "fast.json").read_text())
    assert result == [0] and stats["steps"] == 51 and stats["warmups"] == 0


@pytest.mark.slow
def test_a_step_that_fails_on_the_network_thread_ends_the_service(free_port: Callable[[], int], tmp_path: Path) -> None:
    """An exception in a step the network thread ran is not lost in zenoh's callback: the loop raises it
    and the service stops there, as it would for a step of its own."""
    node = Follower(fail_at=2)
    result, loop_id, _, _ = feed_late(node, tmp_path / "stats.json", skipped=-1, port=free_port())
    assert len(result) == 1 and isinstance(result[0], RuntimeError) and str(result[0]) == "step 2 failed"
    assert [s[0] for s in node.seen] == [0, 1, 2]  # tick 2 was not stepped again, nor anything after
    assert node.seen[2][2] != loop_id


def test_tick_0_settles_from_when_the_tokens_appeared_not_from_its_own_arrival() -> None:
    """Tick 0 waits ``settle_s`` after this service saw the last expected token appear, and is stepped
    when that ends (a timer, not the main thread's 0.2 s poll); a tick 0 that comes later than that
    (the clock settles for as long before putting it) is stepped at once."""
    from types import SimpleNamespace

    from shipsync.runtime.service import ServiceLoop
    from shipsync.wire.contract import KeySeq, Tick

    settle = 0.5
    loop = ServiceLoop(Ticker(), BusOptions(run_id="settle"), LoopOptions(clock="lockstep", settle_s=settle),
                       StopFlag(), lambda _l: None)
    loop.alive = SimpleNamespace(alive={"helm", "clock"})  # type: ignore[assignment]
    tick0 = Tick(0.0, "clock", 1, 0, [KeySeq("alive/helm", 0), KeySeq("alive/clock", 0)])
    advanced: list[float] = []
    loop._advance = lambda: advanced.append(time.monotonic())  # type: ignore[method-assign]
    loop._on_alive("clock", True)
    loop._on_alive("helm", True)  # the last one: the settling counts from here
    assert not advanced  # no tick yet: nothing to step
    loop.ticks[0] = tick0
    assert loop._missing(tick0) == ["settling"]
    until = loop.settle_until
    assert until is not None and until - time.monotonic() <= settle
    deadline = time.monotonic() + settle + 2.0
    while not advanced and time.monotonic() < deadline:
        time.sleep(0.01)
    assert advanced and advanced[0] >= until  # stepped by the timer, once the settle was over
    assert loop._missing(tick0) == [] and loop.settle_until is None
    # tokens seen longer ago than settle_s: tick 0 goes at once
    loop._on_alive("helm", False)
    loop._on_alive("helm", True)  # a token that vanished and came back restarts the count ...
    assert loop._missing(tick0) == ["settling"]
    loop.alive_since = {s: t - settle - 0.01 for s, t in loop.alive_since.items()}
    assert loop._missing(tick0) == []  # ... which is over once settle_s has passed since
    loop.alive.alive.discard("clock")
    assert loop._missing(tick0) == ["alive/clock"]  # one still missing is named


@pytest.mark.slow
def test_the_launchers_reader_judges_stamps_by_its_own_clock(free_port: Callable[[], int]) -> None:
    """A state whose stamp and header tick agree with each other but lie 3 s ahead (a publisher with a
    wrong clock) is refused by the launcher's reader, which judges by the ticks it read (lockstep) or by
    when the sample arrived (real time); judged by the header, as before, it was accepted."""
    import queue as queue_mod

    from shipsync.config.scenario import load_scenario
    from shipsync.engine.validate import validator_for
    from shipsync.runtime.bus import BystanderClock
    from shipsync.services.up import _read
    from shipsync.wire.contract import TICK, ShipState, Tick

    sc = load_scenario("faults")
    dt, z = sc.dt, (0.0, 0.0, 0.0)
    port = free_port()
    run = f"own{port}"
    with open_session(BusOptions(run_id=run, listen=(f"tcp/127.0.0.1:{port}",))) as hub, \
            open_session(BusOptions(run_id=run, connect=(f"tcp/127.0.0.1:{port}",))) as mine:
        for lockstep in (True, False):
            # the launcher's reader, and one as it was (judging by the header), each with its own validator
            queues: list[queue_mod.SimpleQueue[Any]] = [queue_mod.SimpleQueue(), queue_mod.SimpleQueue()]
            readers = [Reader(mine, run, ("state/main", TICK), validator=validator_for(sc),
                              handler=lambda s, smp, ev=q: ev.put((s, smp, time.time_ns()))) for q in queues]
            w = Writer(hub, run)
            deadline = time.monotonic() + 10
            while not w.publisher("state/main").matching_status and time.monotonic() < deadline:
                time.sleep(0.01)
            time.sleep(0.2)
            w.epoch_ns = time.time_ns() - round(10 * dt * 1e9)  # the run began 10 ticks ago
            own = BystanderClock(dt, lockstep=lockstep)

            def state(k: int, seq: int) -> ShipState:
                return ShipState(k * dt, "plant-main", seq, "main", (2.0 * k * dt, 0.0, 0.0), z, z, z)

            w.control(TICK, Tick(10 * dt, "clock", 1, 10), 10)
            w.publish("state/main", state(10, 1), 10 * dt, 10)                  # genuine, tick 10
            w.publish("state/main", state(40, 2), 40 * dt, 40)                  # 3 s ahead, header too
            got: list[list[tuple[str, bool]]] = [[], []]
            deadline = time.monotonic() + 5
            while min(len(g) for g in got) < 3 and time.monotonic() < deadline:
                for i, (q, rd) in enumerate(zip(queues, readers, strict=True)):
                    try:
                        suffix, sample, arrival = q.get(timeout=0.1)
                    except queue_mod.Empty:
                        continue
                    r = (_read(rd, own, suffix, sample, arrival) if i == 0 else
                         rd.decode(suffix, sample, None))
                    got[i].append((suffix, r.msg is not None))
            for rd in readers:
                rd.close()
            w.close()
            assert got[1] == [(TICK, True), ("state/main", True), ("state/main", True)], (lockstep, got)
            assert got[0] == [(TICK, True), ("state/main", True), ("state/main", False)], (lockstep, got)
            assert "future" in readers[0].last_reject


def test_samples_stay_bounded_with_exact_count_sum_max_and_representative_percentiles() -> None:
    from shipsync.runtime.service import Samples

    s = Samples(cap=1000)
    values = [float((i * 7919) % 10007) for i in range(1_000_000)]  # a permutation-like spread, 0…10006
    for x in values:
        s.append(x)
    assert len(s) == 1_000_000 and s.total == sum(values) and s.max == max(values)
    assert 500 <= len(s.values) <= 1000  # bounded however long the run
    kept = s.sorted()
    exact = sorted(values)
    for q in (50, 99):
        assert abs(percentile(kept, q) - percentile(exact, q)) <= 0.02 * exact[-1]
