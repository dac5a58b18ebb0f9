"""The fault layer (shared/engine/faults.py): configuration, each fault kind on a recorded put path, the
in-process faulted loop. Real processes: tests/test_fault_suite.py."""

from __future__ import annotations

import math
import random
from pathlib import Path

import pytest
from shipsync.config.scenario import load_scenario
from shipsync.engine.faults import (
    KINDS,
    Fault,
    FaultLayer,
    corrupt,
    fault_from_table,
    load_faults,
    parse_fault,
)
from shipsync.engine.sim import run_faulted
from shipsync.errors import ScenarioError
from shipsync.wire.contract import Command, FaultEvent, Measurement, ModeKind, decode, encode

ROOT = Path(__file__).resolve().parents[1]
DT = 0.1


class Wire:
    """A put path that records what reaches the bus: (suffix, payload, seq, t, k)."""

    def __init__(self) -> None:
        self.puts: list[tuple[str, bytes, int, float, int]] = []
        self.events: list[FaultEvent] = []

    def __call__(self, suffix: str, payload: bytes, seq: int, t: float, k: int) -> None:
        self.puts.append((suffix, payload, seq, t, k))

    def emit(self, ev: FaultEvent, t: float, k: int) -> None:
        self.events.append(ev)


def meas(k: int, ship: str = "main") -> Measurement:
    return Measurement(k * DT, f"sensor-{ship}", k, ship, (10.0 + k, 50.0 - k, 0.1), 0)


def drive(faults: list[Fault], n: int = 1000, seed: int = 1, keys: tuple[str, ...] = ("meas/main",)
          ) -> tuple[Wire, FaultLayer]:
    """Put n ticks of measurements through a layer, calling its tick hook first as the runtime does."""
    wire = Wire()
    layer = FaultLayer(wire, faults, seed=seed, service="sensor-main", emit=wire.emit, dt=DT)
    for k in range(1, n + 1):
        layer.tick(k * DT, k)
        for key in keys:
            m = meas(k, key.rsplit("/", 1)[1])
            layer(key, encode(m), m.seq, k * DT, k)
    return wire, layer


# --------------------------------------------------------------------------------------------
# configuration
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("text", [
    "outage,key=meas/*,start_s=10,end_s=20",
    "drop,key=meas/supply,p=0.3",
    "burst,key=est,p_enter=0.05,p_exit=0.25,loss_bad=0.9,start_s=5",
    "freeze,key=meas/main,start_s=20,end_s=25",
    "corrupt,key=cmd/supply,p=0.2,mode=flip,flips=3",
    "duplicate,key=*,p=0.1,copies=2",
    "delay,key=est,delay_s=0.5,jitter_s=0.1",
    "reorder,key=meas/*,p=0.2,hold_s=2",
    "skew,key=cmd/supply,skew_s=-30,start_s=10,end_s=20",
    "conflict,key=meas/*,p=0.1,offset_m=20",
    "forge,key=est,p=0.5,copies=3,offset_m=1000",
])
def test_parse_fault_round_trips_through_describe(text: str) -> None:
    f = parse_fault(text)
    assert f.kind == text.split(",")[0]
    assert parse_fault(f.describe()) == f


@pytest.mark.parametrize(("text", "where", "why"), [
    ("smash,key=est", "kind", "must be one of"),
    ("drop,key=est", "p", "required key for a drop fault is missing"),
    ("drop,key=est,p=1.5", "p", "must be a probability"),
    ("drop,key=est,p=0.1,q=3", "q", "unknown key for a drop fault"),
    ("delay,key=est,delay_s=-1", "delay_s", "must be ≥ 0"),
    ("outage,key=meas/*", "", "needs a window"),
    ("drop,key=est,p=0.1,start_s=20,end_s=10", "end_s", "must be after start_s"),
    ("drop,key=bogus/thing,p=0.1", "key", "not a key of the bus contract"),
    ("corrupt,key=est,mode=melt", "mode", "must be one of"),
    ("duplicate,key=est,copies=2.5", "copies", "expected an integer"),
    ("drop,key=est,p", "", "expected param=value"),
    ("skew,key=est", "skew_s", "required key for a skew fault is missing"),
    ("skew,key=est,skew_s=0", "skew_s", "must be a non-zero number of seconds"),
    ("conflict,key=meas/*,offset_m=-5", "offset_m", "must be in (0, 1e6] m"),
    ("forge,key=meas/*,copies=0", "copies", "must be an integer in [1, 10]"),
    ("forge,key=meas/*,p=2", "p", "must be a probability"),
])
def test_bad_fault_strings_name_the_key_and_the_reason(text: str, where: str, why: str) -> None:
    with pytest.raises(ScenarioError) as err:
        parse_fault(text)
    assert err.value.file == "--fault"
    assert err.value.key.endswith(where)
    assert why in err.value.reason


def test_scenario_faults_are_validated_at_load_with_file_and_key(tmp_path: Path) -> None:
    good = tmp_path / "good.toml"
    good.write_text('base = "%s"\nname = "g"\n\n[[faults]]\nkind = "drop"\nkey = "meas/*"\np = 0.2\n'
                    % (ROOT / "shared" / "scenarios" / "faults.toml"))
    sc = load_scenario(good).with_overrides(duration_s=5.0)
    (f,) = load_faults(sc.faults, file=sc.path)
    assert (f.kind, f.key, f.p) == ("drop", "meas/*", 0.2)
    run = run_faulted(sc, [])  # the scenario's own faults act, as they do in the services
    assert {e.kind for e in run.events} == {"drop"} and {e.key for e in run.events} == {"meas/main", "meas/supply"}
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "b"\nduration_s = 10\n\n[[faults]]\nkind = "drop"\nkey = "meas/*"\np = 2\n')
    with pytest.raises(ScenarioError) as err:
        load_scenario(bad)
    assert err.value.file == str(bad)
    assert err.value.key == "faults[0].p"
    assert "probability" in err.value.reason


def test_every_kind_has_a_table_form() -> None:
    for kind in KINDS:
        raw = {"kind": kind, "key": "est", "start_s": 1.0, "end_s": 2.0}
        extra = {"drop": {"p": 0.5}, "burst": {"p_enter": 0.1, "p_exit": 0.5}, "delay": {"delay_s": 0.2},
                 "reorder": {"p": 0.5}, "skew": {"skew_s": 5.0}}.get(kind, {})
        f = fault_from_table({**raw, **extra}, file="x.toml", where="faults[0]")
        assert f.kind == kind and f.where == "x.toml: faults[0]"


# --------------------------------------------------------------------------------------------
# the kinds
# --------------------------------------------------------------------------------------------

def test_outage_loses_exactly_the_window() -> None:
    wire, layer = drive([parse_fault("outage,key=meas/main,start_s=10,end_s=20")], n=300)
    put_ks = {p[4] for p in wire.puts}
    lost = set(range(1, 301)) - put_ks
    assert lost == set(range(100, 200))  # [10 s, 20 s) at 10 Hz
    assert len(wire.events) == 100 and all(e.kind == "outage" and e.key == "meas/main" for e in wire.events)
    assert layer.counts["outage"] == 100


def test_drop_rate_and_determinism() -> None:
    f = [parse_fault("drop,key=meas/*,p=0.3")]
    wire, _ = drive(f, n=4000)
    rate = 1 - len(wire.puts) / 4000
    assert abs(rate - 0.3) < 4 * math.sqrt(0.3 * 0.7 / 4000)  # 4 σ of a binomial
    again, _ = drive(f, n=4000)
    other, _ = drive(f, n=4000, seed=2)
    assert [p[2] for p in again.puts] == [p[2] for p in wire.puts]  # same seed: same losses
    assert [p[2] for p in other.puts] != [p[2] for p in wire.puts]
    # the event stream says which were lost
    lost = {int(e.detail.split()[1]) for e in wire.events}
    assert lost == set(range(1, 4001)) - {p[2] for p in wire.puts}


def test_faults_act_only_on_matching_keys_inside_their_window() -> None:
    f = [parse_fault("drop,key=meas/supply,p=1,start_s=5,end_s=6")]
    wire, _ = drive(f, n=100, keys=("meas/main", "meas/supply"))
    lost = [(s, k) for s in ("meas/main", "meas/supply") for k in range(1, 101)
            if (s, k) not in {(p[0], p[4]) for p in wire.puts}]
    assert lost == [("meas/supply", k) for k in range(50, 60)]


def test_gilbert_elliott_bursts() -> None:
    p_enter, p_exit = 0.02, 0.2
    wire, _ = drive([parse_fault(f"burst,key=meas/main,p_enter={p_enter},p_exit={p_exit}")], n=20000)
    got = {p[2] for p in wire.puts}
    lost = [k not in got for k in range(1, 20001)]
    runs, n = [], 0
    for x in lost:
        if x:
            n += 1
        elif n:
            runs.append(n)
            n = 0
    loss = sum(lost) / len(lost)
    stationary = p_enter / (p_enter + p_exit)  # time in the bad state, which loses everything
    assert abs(loss - stationary) < 0.25 * stationary
    mean_run = sum(runs) / len(runs)
    assert abs(mean_run - 1 / p_exit) < 0.2 / p_exit  # geometric sojourn in the bad state
    # bursty, not independent: an independent drop at that rate would make runs of ~1.1
    assert mean_run > 3


def test_delay_is_sim_time_on_the_tick_grid() -> None:
    wire, _ = drive([parse_fault("delay,key=meas/main,delay_s=0.5,jitter_s=0.25")], n=500)
    lag = [p[4] - p[2] for p in wire.puts]  # release tick − put tick (seq = put tick here)
    assert min(lag) >= 5 and max(lag) <= 8  # ceil((0.5 … 0.75) / 0.1)
    assert len(set(lag)) > 1
    assert all(p[3] == pytest.approx(p[4] * DT) for p in wire.puts)  # released with the release tick
    held = [e for e in wire.events if e.kind == "delay"]
    assert len(held) == 500
    assert all(0.5 <= float(e.detail.split()[3]) <= 0.75 for e in held)


def test_duplicate_and_reorder() -> None:
    wire, _ = drive([parse_fault("duplicate,key=meas/main,p=1,copies=2,start_s=1,end_s=1.3")], n=20)
    seqs = [p[2] for p in wire.puts]
    assert seqs.count(10) == 3 and seqs.count(12) == 3 and seqs.count(13) == 1
    wire, _ = drive([parse_fault("reorder,key=meas/main,p=1,start_s=1,end_s=1.05")], n=20)
    seqs = [p[2] for p in wire.puts]
    assert seqs[8:12] == [9, 11, 10, 12]  # seq 10 held back behind 11
    assert sorted(seqs) == list(range(1, 21))
    # with no next message the held one goes out after hold_s
    wire = Wire()
    layer = FaultLayer(wire, [parse_fault("reorder,key=est,p=1,hold_s=0.3")], seed=1, service="observer")
    layer("est", b"x", 1, 0.0, 0)
    for k in range(1, 4):
        layer.tick(k * DT, k)
        assert (len(wire.puts) == 1) == (k == 3)


def test_corrupt_flips_or_truncates() -> None:
    rng = random.Random(3)
    payload = encode(meas(7))
    for flips in (1, 3):
        out, how = corrupt(payload, rng, "flip", flips)
        diff = sum(bin(a ^ b).count("1") for a, b in zip(payload, out, strict=True))
        assert len(out) == len(payload) and 1 <= diff <= flips and "flipped" in how
    out, how = corrupt(payload, rng, "truncate", 1)
    assert len(out) < len(payload) and payload.startswith(out) and "truncated" in how
    wire, _ = drive([parse_fault("corrupt,key=meas/main,p=0.5,mode=any")], n=400)
    bad = [p for p in wire.puts if p[1] != encode(meas(p[2]))]
    events = [e for e in wire.events if e.kind == "corrupt"]
    assert len(bad) == len(events) and 150 < len(bad) < 250


def test_freeze_repeats_the_last_value_with_fresh_stamps() -> None:
    wire, _ = drive([parse_fault("freeze,key=meas/main,start_s=2,end_s=3")], n=40)
    got = {p[2]: decode("Measurement", p[1]) for p in wire.puts}
    frozen = meas(19).eta
    for k in range(20, 30):
        m = got[k]
        assert m.eta == frozen and m.seq == k and m.stamp == pytest.approx(k * DT)
    assert got[30].eta == meas(30).eta and got[19].eta == frozen
    # a command freezes the same way (another schema)
    wire = Wire()
    layer = FaultLayer(wire, [parse_fault("freeze,key=cmd/supply,start_s=0.2")], seed=1, service="controller")
    for k in range(5):
        c = Command(k * DT, "controller", k + 1, "supply", (k, 0.0, 0.0), (float(k), 0.0, 0.0))
        layer("cmd/supply", encode(c), c.seq, k * DT, k)
    taus = [decode("Command", p[1]).tau[0] for p in wire.puts]
    assert taus == [0.0, 1.0, 1.0, 1.0, 1.0]


def test_skew_shifts_stamps_on_the_grid_inside_its_window() -> None:
    wire, layer = drive([parse_fault("skew,key=meas/main,skew_s=-3.04,start_s=4,end_s=5")], n=60)
    got = {p[2]: decode("Measurement", p[1]) for p in wire.puts}
    for k in range(1, 61):
        want = (k - 30) * DT if 40 <= k < 50 else k * DT  # -3.04 s is 30 whole ticks: the stamp stays on the grid
        assert got[k].stamp == want and got[k].eta == meas(k).eta and got[k].seq == k
    assert layer.counts["skew"] == 10 and all(e.kind == "skew" for e in wire.events)


def test_conflict_puts_a_second_message_with_the_same_stamp_and_seq() -> None:
    wire, layer = drive([parse_fault("conflict,key=meas/main,p=1,offset_m=20,start_s=1,end_s=1.25")], n=20)
    seqs = [p[2] for p in wire.puts]
    assert seqs.count(10) == seqs.count(11) == seqs.count(12) == 2 and seqs.count(13) == 1
    a, b = (decode("Measurement", p[1]) for p in wire.puts if p[2] == 10)
    assert a == meas(10) and (b.stamp, b.seq, b.source) == (a.stamp, a.seq, a.source)
    assert b.eta == (a.eta[0] + 20.0, a.eta[1], a.eta[2])
    # a command's thrust is reversed
    wire = Wire()
    layer = FaultLayer(wire, [parse_fault("conflict,key=cmd/supply")], seed=1, service="controller", dt=DT)
    c = Command(0.5, "controller", 5, "supply", (1.0, 2.0, 3.0), (1.0, 2.0, 3.0))
    layer("cmd/supply", encode(c), 5, 0.5, 5)
    assert decode("Command", wire.puts[1][1]).tau == (-1.0, -2.0, -3.0)


def test_forge_puts_copies_stamped_ahead_with_the_keys_source() -> None:
    wire, layer = drive([parse_fault("forge,key=meas/main,copies=3,offset_m=1000,start_s=1,end_s=1.05")], n=20)
    at10 = [p for p in wire.puts if p[4] == 10]
    ms = [decode("Measurement", p[1]) for p in at10]
    assert ms[0] == meas(10) and len(ms) == 4
    for i, m in enumerate(ms[1:], 1):  # copy i: i ticks ahead, seq + i, 1 km off, the sensor's name
        assert (m.stamp, m.seq, m.source) == ((10 + i) * DT, 10 + i, "sensor-main")
        assert m.eta == (meas(10).eta[0] + 1000.0, meas(10).eta[1], meas(10).eta[2])
    assert layer.counts["forge"] == 1 and "3 forged" in wire.events[0].detail
    # the same seed, the same forgeries (each decision from the fault's own stream)
    again, _ = drive([parse_fault("forge,key=meas/main,p=0.3,start_s=1")], n=200)
    twice, _ = drive([parse_fault("forge,key=meas/main,p=0.3,start_s=1")], n=200)
    assert again.puts == twice.puts and 30 < len(again.puts) - 200 < 90


# --------------------------------------------------------------------------------------------
# the faulted loop in one process
# --------------------------------------------------------------------------------------------

SAFETY_SEPARATION_M = 35.0  # centre to centre, for the 50 m station of the faults scenario (docs/FAULTS.md)
WINDOW = "start_s=10,end_s=40"
ATTACKS = {
    "skew-ahead": f"skew,skew_s=3,{WINDOW}",
    "skew-behind": f"skew,skew_s=-3,{WINDOW}",
    "skew-one-tick-ahead": f"skew,skew_s=0.1,{WINDOW}",
    "conflict": f"conflict,p=0.3,offset_m=50,{WINDOW}",
    "conflict-in-gate-all": f"conflict,p=1,offset_m=8,{WINDOW}",
    "forge-1km": f"forge,p=1,copies=3,offset_m=1000,{WINDOW}",
    "forge-in-gate": f"forge,p=1,copies=1,offset_m=8,{WINDOW}",
}


@pytest.mark.timeout(120)
@pytest.mark.parametrize("key", ["meas/*", "est", "cmd/supply"])
@pytest.mark.parametrize("attack", list(ATTACKS))
@pytest.mark.slow
def test_new_fault_kinds_never_bring_the_ships_together(attack: str, key: str) -> None:
    """Each new fault kind on each link of the faults scenario (45 s, faults from 10 s to 40 s): the ships
    stay further apart than the safety separation, and what the attack needs rejecting is rejected."""
    sc = load_scenario(ROOT / "shared" / "scenarios" / "faults.toml").with_overrides(duration_s=45.0)
    kind, rest = ATTACKS[attack].split(",", 1)
    run = run_faulted(sc, [parse_fault(f"{kind},key={key},{rest}")])
    assert run.metrics["min_separation_m"] >= SAFETY_SEPARATION_M, run.metrics["min_separation_m"]
    assert run.events and all(e.kind == kind for e in run.events)
    receiver = {"meas/*": "observer", "est": "controller", "cmd/supply": "plant-supply"}[key]
    if attack == "skew-ahead":  # never accepted: the stale stream is as good as lost
        assert run.rejected[receiver]["future"] == len(run.events)
    if attack.startswith("conflict"):
        assert run.rejected[receiver]["conflict"] == len(run.events)
    if attack == "skew-ahead" and key != "cmd/supply":  # the controller sees it: degraded, then breakaway
        assert [m[1] for m in run.modes] == [int(ModeKind.SYNCHRONIZED), int(ModeKind.DEGRADED),
                                             int(ModeKind.BREAKAWAY)]
    if attack == "skew-ahead" and key == "cmd/supply":  # the plant ramps its thrust down
        assert run.alarms["plant-supply"] == 1


def test_withdrawn_messages_are_taken_back_from_the_inbox() -> None:
    from shipsync.engine.faults import withdraw

    a, b, c = meas(1), meas(2), meas(3)
    pending = [("meas/main", c, 3)]
    inbox = {"meas/main": b}
    withdraw(pending, inbox, [("meas/main", c, a), ("meas/main", b, a)])
    assert pending == [] and inbox == {"meas/main": a}
    withdraw(pending, inbox, [("meas/main", a, None)])  # nothing before it known: the inbox stays
    assert inbox == {"meas/main": a}

def test_fault_free_faulted_loop_equals_the_one_process_sim() -> None:
    from shipsync.services.sim import simulate

    sc = load_scenario(ROOT / "shared" / "scenarios" / "faults.toml").with_overrides(duration_s=20.0)
    ref, _ = simulate(sc, None, mcap=False)
    run = run_faulted(sc, [])
    assert run.metrics["state_digest"] == ref["state_digest"]
    assert run.events == [] and all(not v for v in run.rejected.values())


def test_faulted_loop_is_deterministic_and_faults_change_the_run() -> None:
    sc = load_scenario(ROOT / "shared" / "scenarios" / "faults.toml").with_overrides(duration_s=20.0)
    f = [parse_fault("drop,key=meas/*,p=0.3,start_s=5"), parse_fault("delay,key=est,delay_s=0.3,jitter_s=0.2")]
    a, b = run_faulted(sc, f), run_faulted(sc, f)
    assert a.metrics["state_digest"] == b.metrics["state_digest"]
    assert [(e.key, e.kind, e.detail) for e in a.events] == [(e.key, e.kind, e.detail) for e in b.events]
    assert a.metrics["state_digest"] != run_faulted(sc, []).metrics["state_digest"]
    c = run_faulted(sc, f, seed=99)
    assert c.metrics["state_digest"] != a.metrics["state_digest"]
    # what reached the bus: the sensors' puts less what was dropped
    drops = {k: sum(1 for e in a.events if e.kind == "drop" and e.key == k) for k in ("meas/main", "meas/supply")}
    assert all(a.wire[k] == sc.steps - drops[k] for k in drops)  # sensors put from tick 1


def test_simulate_runs_faults_on_the_same_engine_as_run_faulted(tmp_path: Path) -> None:
    """``simulate`` (what ``shipsync sim`` runs) with faults, from ``faults=`` or from the scenario's
    ``[[faults]]``, is the faulted run; without any it takes the direct delivery, and lands on the same
    trajectory as the wire delivery does without faults."""
    from shipsync.engine.sim import DirectDelivery, WireDelivery, run_scenario, simulate

    base = ROOT / "shared" / "scenarios" / "faults.toml"
    sc = load_scenario(base).with_overrides(duration_s=15.0)
    f = [parse_fault("drop,key=meas/*,p=0.3,start_s=5"), parse_fault("reorder,key=est,p=0.2,hold_s=0.5")]
    faulted = run_faulted(sc, f)
    assert simulate(sc, None, mcap=False, faults=f)[0]["state_digest"] == faulted.metrics["state_digest"]
    table = tmp_path / "t.toml"
    table.write_text(f'base = "{base}"\nname = "t"\n\n[[faults]]\nkind = "drop"\nkey = "meas/*"\np = 0.3\n'
                     'start_s = 5.0\n\n[[faults]]\nkind = "reorder"\nkey = "est"\np = 0.2\nhold_s = 0.5\n')
    from_table = run_scenario(load_scenario(table).with_overrides(duration_s=15.0), mcap=False)
    assert isinstance(from_table.delivery, WireDelivery)
    assert from_table.metrics["state_digest"] == faulted.metrics["state_digest"]
    assert [(e.key, e.kind, e.detail) for e in from_table.delivery.events] == [
        (e.key, e.kind, e.detail) for e in faulted.events]
    clean = run_scenario(sc, mcap=False)
    assert isinstance(clean.delivery, DirectDelivery)
    assert clean.metrics["state_digest"] == run_faulted(sc, []).metrics["state_digest"] != faulted.metrics[
        "state_digest"]


def test_a_restart_on_the_engine_starts_the_service_over() -> None:
    """A restarted observer is a fresh node with nothing received: it re-acquires (no estimate for its
    first second of fixes, as at the start) and the controller's information ages meanwhile."""
    sc = load_scenario(ROOT / "shared" / "scenarios" / "faults.toml").with_overrides(duration_s=15.0)
    clean = run_faulted(sc, [])
    a = run_faulted(sc, [], restarts={"observer": 5.0})
    b = run_faulted(sc, [], restarts={"observer": 5.0})
    assert a.metrics["state_digest"] == b.metrics["state_digest"] != clean.metrics["state_digest"]
    assert a.wire["est"] < clean.wire["est"]  # the estimates it did not make while re-acquiring
    assert a.max_info_age_s > clean.max_info_age_s + 0.5


@pytest.mark.timeout(60)
@pytest.mark.parametrize(("args", "why"), [
    (["--fault", "drop,key=meas/*,p=7"], "must be a probability"),
    (["--fault", "smash"], "must be one of"),
    (["--kill", "nobody@3"], "expected SERVICE@T"),
    (["--kill", "observer@soon"], "T must be a number"),
    (["--restart", "always"], "invalid choice"),
])
@pytest.mark.slow
def test_bad_fault_arguments_are_one_line_errors(args: list[str], why: str) -> None:
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "shipsync", "up", "shared/scenarios/faults.toml", *args],
                       cwd=ROOT, capture_output=True, text=True, timeout=50)
    assert r.returncode == 2
    assert why in r.stderr and "Traceback" not in r.stderr
    r = subprocess.run([sys.executable, "-m", "shipsync.services.observer", *args[:2]], cwd=ROOT, capture_output=True,
                       text=True, timeout=50)
    assert r.returncode == 2 and "Traceback" not in r.stderr


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_new_fault_kinds_in_lockstep_processes_equal_the_one_process_run(tmp_path: Path) -> None:
    """Forged fixes inside the gate (accepted, then withdrawn by a conflict), conflicting commands and a
    clock that jumps back, over real processes: the same state digest as run_faulted (the receivers judge
    by the tick they step, in both)."""
    import json

    from benchmarks.fault_table import Case, measure, run_real

    case = Case("clock, conflict and forgery attacks", (
        "forge,key=meas/*,p=0.5,copies=2,offset_m=8,start_s=10,end_s=30",
        "conflict,key=cmd/supply,p=0.3,offset_m=50,start_s=10,end_s=30",
        "skew,key=est,skew_s=-2,start_s=15,end_s=30"))
    code, text = run_real(case, tmp_path / "run", timeout_s=250.0)
    assert code == 0, text[-3000:]
    real = json.loads((tmp_path / "run" / "metrics.json").read_text())
    ref = measure(case)
    assert real["state_digest"] == ref.digest
    assert ref.faults.get("forge") and ref.faults.get("conflict") and ref.faults.get("skew")


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_conflict_in_real_time_is_flagged_and_the_observer_keeps_predicting(tmp_path: Path) -> None:
    """Over real Zenoh in real time: for 4 s every supply fix is followed by a different message with the
    same (stamp, seq) from the same publisher, 50 m off. Both are flagged (every copy refused by both
    receivers of meas/supply, most as conflicts), the observer keeps predicting from what it had rather than
    take either (its estimate never pulled towards the copy), and every conflict is recorded in the MCAP."""
    import json
    import os
    import signal
    import subprocess
    import sys

    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "shipsync", "up", "faults", "--duration", "14", "--speed", "2",
           "--viewer", "none", "--allow-overruns", "--out", str(out),
           "--fault", "conflict,key=meas/supply,p=1,offset_m=50,start_s=5,end_s=9"]
    proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            process_group=0)
    try:
        text, _ = proc.communicate(timeout=240)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 0, text[-3000:]
    events, est, states = [], [], {}
    with (out / "run.mcap").open("rb") as f:
        for _s, channel, _m, msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            suffix = channel.topic.split("/", 2)[2]
            if suffix == "faults/sensor-supply":
                events.append(msg)
            elif suffix == "est":
                est.append(msg)
            elif suffix == "state/supply":
                states[round(msg.stamp * 10)] = msg
    conflicts = [e for e in events if e.kind == "conflict"]
    assert 30 <= len(conflicts) <= 41, len(conflicts)  # 10 Hz fixes over 4 s (real time may miss a tick)
    import re

    for service in ("observer", "monitor"):
        stats = json.loads((out / "stats" / f"{service}.json").read_text())
        # every copy refused: as a conflict, or, once the key is distrusted or the reference stands, as a
        # jump or as younger than its publisher's fixes were ("future"); never taken (below)
        assert stats["rejected"] >= len(conflicts), (service, stats)
        log = (out / "logs" / f"{service}.log").read_text()
        flagged = int(re.search(r"conflict (\d+)", log).group(1))  # type: ignore[union-attr]
        assert flagged >= len(conflicts) // 2, log[-500:]
    # neither message wins: the estimate never takes the copy (50 m off), it keeps on the genuine fixes it
    # stepped on before the copy came and predicts from there; within metres of the truth all along
    inside = [e for e in est if 5.5 <= e.stamp <= 9.0]
    assert len(inside) >= 30
    worst = max(math.hypot(e.eta_s_hat.x - states[round(e.stamp * 10)].eta.x,
                           e.eta_s_hat.y - states[round(e.stamp * 10)].eta.y)
                for e in est if round(e.stamp * 10) in states)
    assert worst < 5.0, worst
    assert all(e.corrected for e in est if e.stamp >= 12.0)  # correcting again after the window
