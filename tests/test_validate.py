"""Incoming message validation (shared/engine/validate.py): every reason to reject, and no false alarm on
any shipped scenario."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from shipsync.config.scenario import load_scenario
from shipsync.engine.sim import run_faulted
from shipsync.engine.validate import MAX_PAYLOAD, InputValidator, expected_source, validator_for
from shipsync.wire.contract import Ack, Command, Estimate, Measurement, Mode, ShipState, Tick, encode

ROOT = Path(__file__).resolve().parents[1]
DT = 0.1
SAT = {"main": (1.6e6, 0.8e6, 20.8e6), "supply": (1.6e6, 0.8e6, 20.8e6)}


def v() -> InputValidator:
    return InputValidator(DT, stale_s=5.0, gate_m=10.0, saturation=SAT)  # type: ignore[arg-type]


def meas(k: int, x: float = 10.0, ship: str = "supply", seq: int | None = None) -> Measurement:
    return Measurement(k * DT, f"sensor-{ship}", k if seq is None else seq, ship, (x + 0.2 * k, 50.0, 0.1))


def est(k: int) -> Estimate:
    z = (0.0, 0.0, 0.0)
    return Estimate(k * DT, "observer", k, (0.1, 0.0, 0.0), (5.0, 50.0, 0.0), z, z, z, z, z, z, z, True, 0.2)


@pytest.mark.parametrize("scenario", sorted(p.name for p in (ROOT / "shared" / "scenarios").glob("*.toml")))
@pytest.mark.slow
def test_no_message_of_a_fault_free_run_is_rejected(scenario: str) -> None:
    """The whole receive path (encode → decode → validate) in front of every node: nothing rejected,
    the trajectory identical to the one-process sim (which has no validation)."""
    from shipsync.services.sim import simulate

    sc = load_scenario(ROOT / "shared" / "scenarios" / scenario)
    # long enough for the main ship's manoeuvres; the breakaway scenario into its breakaway
    sc = sc.with_overrides(duration_s=min(sc.duration_s, 450.0 if scenario == "breakaway.toml" else 120.0))
    run = run_faulted(sc, [])
    assert {s: r for s, r in run.rejected.items() if r} == {}
    assert run.metrics["state_digest"] == simulate(sc, None, mcap=False)[0]["state_digest"]


def test_sources_and_ships_must_match_the_key() -> None:
    val = v()
    assert val("meas/supply", meas(1), 1) is None
    assert "source" in (val("meas/supply", replace(meas(2), source="sensor-main"), 2) or "")
    assert "ship" in (val("meas/supply", replace(meas(3), ship="main"), 3) or "")
    assert "source" in (val("meas/supply", Measurement(0.0, "", 0, "", (0.0, 0.0, 0.0)), 1) or "")  # empty
    assert val.counts["source"] == 2 and val.counts["range"] == 1
    assert [expected_source(s) for s in ("state/main", "cmd/main", "cmd/supply", "est", "mode", "clock/tick",
                                         "clock/ack/helm", "health/logger", "faults/observer", "pose/main")] == [
        "plant-main", "helm", "controller", "observer", "controller", "clock", "helm", "logger", "observer", None]


@pytest.mark.parametrize(("msg", "what"), [
    (meas(1, x=2e7), "eta"),
    (replace(meas(1), eta=(1.0, 2.0, 4.0)), "wrapped"),          # measured headings are in (−π, π]
    (replace(meas(1), stamp=0.1234), "grid"),
    (replace(meas(1), stamp=-0.1), "stamp"),
    (replace(meas(1), stamp=1.7e308), "stamp"),                  # beyond any run (and /dt would overflow)
    (replace(meas(1), seq=-4), "seq"),
])
def test_out_of_range(msg: Measurement, what: str) -> None:
    val = v()
    assert what in (val("meas/supply", msg, 1) or "")
    assert val.counts["range"] == 1


def test_per_kind_ranges() -> None:
    val = v()
    z = (0.0, 0.0, 0.0)
    st = ShipState(1.0, "plant-main", 1, "main", (1.0, 2.0, 3.0), (2.0, 0.0, 0.0))
    assert val("state/main", st, 10) is None
    assert "nu" in (val("state/main", replace(st, stamp=1.1, seq=2, nu=(1e5, 0.0, 0.0)), 11) or "")
    cmd = Command(1.0, "controller", 1, "supply", z, (1.0e6, 0.0, 0.0))
    assert val("cmd/supply", cmd, 10) is None
    assert "thrust limits" in (val("cmd/supply", replace(cmd, stamp=1.1, seq=2, tau=(2.0e6, 0.0, 0.0)), 11) or "")
    assert "range" in (val("est", replace(est(1), eta_m_dot_hat=(1e9, 0.0, 0.0)), 1) or "")
    assert "mode" in (val("mode", Mode(1.0, "controller", 1, 7), 10) or "")
    assert val("mode", Mode(1.0, "controller", 1, 2, "breakaway"), 10) is None
    assert "tick" in (val("clock/tick", Tick(0.3, "clock", 2, 2), 2) or "")  # stamp is not k·dt
    assert val("clock/tick", Tick(0.2, "clock", 2, 2), 2) is None
    assert "ack" in (val("clock/ack/helm", Ack(0.2, "helm", 2, 2, "observer"), 2) or "")


def test_stamps_against_the_put_tick() -> None:
    val = v()
    assert "future" in (val("meas/supply", meas(30), 20) or "")         # stamped after its put
    assert "stale" in (val("meas/supply", meas(10), 70) or "")          # 6 s in a queue
    assert val("meas/supply", meas(10), 40) is None                     # 3 s late: usable
    assert val("meas/supply", meas(11), -1) is None                     # no header: no time checks
    assert val.counts["future"] == 1 and val.counts["stale"] == 1


def test_duplicates_out_of_order_and_restarts() -> None:
    val = v()
    assert val("meas/supply", meas(5), 5) is None
    assert "duplicate" in (val("meas/supply", meas(5), 5) or "")
    assert "out-of-order" in (val("meas/supply", meas(4), 6) or "")
    assert val("meas/supply", replace(meas(6), seq=5), 6) is None       # same seq, new stamp: a repeat sample
    assert val("meas/supply", meas(7, seq=1), 7) is None                # lower seq, newer stamp: a restart
    assert val.restarts == 1
    assert val.counts["duplicate"] == 1 and val.counts["out-of-order"] == 1
    # another source on another key has its own order
    assert val("meas/main", meas(1, ship="main"), 1) is None


def test_measured_positions_may_not_jump_and_a_burst_of_jumps_is_no_evidence() -> None:
    val = v()
    assert val("meas/supply", meas(1), 1) is None
    # 0.1 s later, 20 m away: no ship does that (gate 10 m + 25 m/s · 0.1 s)
    assert "jump" in (val("meas/supply", meas(2, x=30.0), 2) or "")
    assert "jump" in (val("meas/supply", meas(3, x=30.0), 3) or "")
    assert "jump" in (val("meas/supply", meas(4, x=30.0), 4) or "")  # a count of jumps is no evidence
    assert val.reanchored == 0 and val.counts["jump"] == 3
    assert val("meas/supply", meas(5), 5) is None                      # the reference stays
    # after a 10 s gap the same jump is plausible
    assert val("meas/supply", meas(105, x=230.0), 105) is None
    # headings too
    m = meas(106, x=230.0)
    assert "heading" in (val("meas/supply", replace(m, eta=(m.eta[0], m.eta[1], 1.5)), 106) or "")
    # estimates: only the measured e / eta_s are gated, with the time of the measurement behind them
    assert val("est", est(1), 1) is None
    assert "jump" in (val("est", replace(est(2), e=(30.0, 0.0, 0.0)), 2) or "")
    late = replace(est(3), e=(30.0, 0.0, 0.0), meas_age_s=-0.8)  # measured 1.1 s after the last: plausible
    assert val("est", late, 3) is None


def _state(val: InputValidator) -> tuple[Any, ...]:
    return (val.accepted, val.restarts, val.reanchored, dict(val._last), dict(val._pose),
            {k: list(t) for k, t in val._track.items()}, list(val.withdrawn))


def test_a_future_stamp_is_rejected_by_the_receivers_clock_and_changes_nothing() -> None:
    val = v()
    assert val("meas/supply", meas(10), 10, now_s=1.0) is None
    before = _state(val)
    # well formed, plausible position, put "at" tick 500 by its header: the receiver's clock says 1.0 s
    assert "future" in (val("meas/supply", meas(500, x=-90.0), 500, now_s=1.0) or "")
    assert _state(val) == before and val.counts["future"] == 1
    # the genuine message right after it is accepted (the future one moved nothing)
    assert val("meas/supply", meas(11), 11, now_s=1.1) is None
    # one period of allowance (+ the tolerance) for a sender a phase ahead; two periods are the future
    assert val("meas/supply", meas(13), 13, now_s=1.2) is None
    assert "future" in (val("meas/supply", meas(15), 15, now_s=1.3) or "")
    # stale by the receiver's clock, whatever the header says
    assert "stale" in (val("meas/supply", meas(14), 200, now_s=7.0) or "")
    # the header cannot vouch for a stamp: stamped now+3 s, "put" then — still the future
    assert "future" in (val("cmd/supply", Command(4.5, "controller", 1, "supply", (0.0,) * 3, (0.0,) * 3), 45,
                            now_s=1.5) or "")


def test_a_clock_that_jumped_back_is_reanchored_only_on_sustained_consistent_evidence() -> None:
    val = v()
    for k in range(1, 101):  # 10 s of a healthy publisher
        assert val("meas/supply", meas(k), k, now_s=k * DT) is None
    # restarted with its clock 3 s behind (seq from 1): its stamps are older than the last accepted
    reasons = []
    for i in range(1, 21):
        now_k = 100 + i
        m = replace(meas(now_k), stamp=round((now_k - 30) * DT, 9), seq=i)
        reasons.append(val("meas/supply", m, now_k, now_s=now_k * DT))
    # evidence: ≥ REANCHOR_MIN messages over ≥ reanchor_s (1 s) of receiver time, stamps advancing with it
    first = next(i for i, r in enumerate(reasons) if r is None)
    assert first == 10 and all("out-of-order" in r for r in reasons[:first])
    assert all(r is None for r in reasons[first:])
    assert val.reanchored == 1 and "clock re-anchored" in val.events[-1] and "re-anchored" in val.summary()
    # a clock ahead is never re-anchored: 10 s of messages stamped 3 s ahead are all the future
    val2 = v()
    assert val2("meas/supply", meas(1), 1, now_s=0.1) is None
    for k in range(2, 102):
        assert "future" in (val2("meas/supply", meas(k + 30), k + 30, now_s=k * DT) or "")
    assert val2("meas/supply", meas(102), 102, now_s=10.2) is None  # and never locked out the genuine stream


def test_erratic_old_stamps_are_no_evidence() -> None:
    val = v()
    for k in range(1, 101):
        assert val("meas/supply", meas(k), k, now_s=k * DT) is None
    for i in range(1, 21):  # 2 s of old stamps that do not advance with the receiver's clock
        now_k = 100 + i
        m = replace(meas(now_k), stamp=round((71 + (i * 7) % 19) * DT, 9), seq=i)  # older than the last 8
        assert "out-of-order" in (val("meas/supply", m, now_k, now_s=now_k * DT) or "")
    assert val.reanchored == 0


@pytest.mark.parametrize("now", [True, False])
def test_three_forged_1km_fixes_within_2ms_are_rejected_and_the_reference_stays(now: bool) -> None:
    val = v()
    for k in range(1, 11):
        assert val("meas/supply", meas(k), k, now_s=k * DT if now else None) is None
    t = 1.0 if now else None
    # within one period: stamped at the genuine's tick (other seqs) or one ahead, 1 km off
    forged = [replace(meas(10, x=1010.0), seq=11 + i) for i in range(3)]
    forged += [replace(meas(11, x=1010.0), seq=11 + i) for i in range(3)]
    for m in forged:
        assert val("meas/supply", m, 10, now_s=t) is not None
    assert val.reanchored == 0
    assert val("meas/supply", meas(11), 11, now_s=1.1 if now else None) is None  # the reference stayed
    assert val._pose[("meas/supply", "sensor-supply")][1][0][0] == pytest.approx(12.2)


def test_a_real_reference_shift_sustained_over_the_span_is_accepted_and_logged() -> None:
    val = v()
    for k in range(1, 101):
        assert val("meas/supply", meas(k), k, now_s=k * DT) is None
    # 2 s without fixes, then the sensor comes back 1 km off (a new datum) and stays there
    got = {k: val("meas/supply", meas(k, x=1010.0), k, now_s=k * DT) for k in range(121, 141)}
    accepted = [k for k, r in got.items() if r is None]
    assert accepted[0] == 131 and accepted == list(range(131, 141))  # after reanchor_s = 1 s of receiver time
    assert all("jump" in (got[k] or "") for k in range(121, 131))
    assert val.reanchored == 1 and "position reference moved" in val.events[-1]
    assert "1 re-anchored" in val.summary()
    # an accepted fix in between (the reference confirmed) starts the evidence over
    val2 = v()
    for k in range(1, 101):
        val2("meas/supply", meas(k), k, now_s=k * DT)
    for k in range(101, 141):
        m = meas(k, x=1010.0) if k % 5 else meas(k)
        assert (val2("meas/supply", m, k, now_s=k * DT) is None) == (k % 5 == 0)
    assert val2.reanchored == 0


def test_one_message_per_publisher_per_tick() -> None:
    val = v()
    a = meas(5)
    assert val("meas/supply", meas(4), 4, now_s=0.4) is None
    assert val("meas/supply", a, 5, now_s=0.5) is None
    assert "duplicate" in (val("meas/supply", meas(5), 5, now_s=0.5) or "")  # an identical copy
    other = replace(a, eta=(a.eta[0] + 3.0, a.eta[1], a.eta[2]))
    assert "conflict" in (val("meas/supply", other, 5, now_s=0.5) or "")     # same (stamp, seq), other content
    assert val.counts["conflict"] == 1 and val.counts["duplicate"] == 1
    # the one accepted is withdrawn: the receiver drops it, or goes back to the one before it
    assert val.take_withdrawn() == [("meas/supply", a, meas(4))] and val.take_withdrawn() == []
    # the same stamp with another seq is a conflict too, and nothing more to withdraw
    assert "conflict" in (val("meas/supply", replace(a, seq=9), 5, now_s=0.5) or "")
    assert val.take_withdrawn() == []
    # distrusted for reanchor_s: no period's allowance, a message as old as its publisher's usual (here 0)
    assert "future" in (val("meas/supply", meas(7), 6, now_s=0.6) or "")
    assert val("meas/supply", meas(6), 6, now_s=0.6) is None                 # genuine: stamped at the clock
    assert "future" in (val("meas/supply", meas(8), 7, now_s=0.7) or "")
    assert val("meas/supply", meas(7), 7, now_s=0.7) is None
    assert val("meas/supply", meas(17), 16, now_s=1.6) is None               # trusted again 1 s after it
    # other kinds keep first come: the tick re-put with the same (stamp, seq) is a duplicate
    assert val("clock/tick", Tick(0.2, "clock", 2, 2), 2) is None
    assert "duplicate" in (val("clock/tick", Tick(0.2, "clock", 2, 2, True), 2) or "")


def test_conflict_check_costs_little() -> None:
    """Duplicates and conflicts compare the decoded messages (no checksum): only on a repeated stamp."""
    import time

    a, b = est(5), est(5)
    n = 20000
    t0 = time.perf_counter()
    for _ in range(n):
        _ = a == b
    per = (time.perf_counter() - t0) / n
    assert per < 50e-6, f"{per * 1e6:.1f} µs per comparison"


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.integers(-5, 60), st.integers(0, 40), st.integers(0, 60), st.floats(-2000, 2000),
                          st.sampled_from(["meas/supply", "cmd/supply"])), max_size=60))
def test_never_accepts_a_stamp_beyond_now_plus_tolerance(msgs: list[tuple[int, int, int, float, str]]) -> None:
    val = v()
    for now_k, ahead, seq, dx, key in sorted(msgs, key=lambda m: m[0]):
        now_k = max(now_k, 0)
        stamp = round((now_k + ahead - 5) * DT, 9)
        if stamp < 0:
            continue
        m = (replace(meas(now_k, x=dx), stamp=stamp, seq=seq) if key == "meas/supply" else
             Command(stamp, "controller", seq, "supply", (0.0,) * 3, (dx * 100, 0.0, 0.0)))
        if val(key, m, now_k, now_s=now_k * DT) is None:
            assert stamp <= now_k * DT + DT + val.tolerance_s + 1e-9


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.integers(0, 30), st.integers(-40, 2), st.integers(0, 40), st.floats(-2000, 2000),
                          st.floats(-3.1, 3.1)), max_size=80))
# found by this test: a conflict withdrew a fix, which stayed the jump gate's reference (a heading 1.9 rad
# off the genuine stream), so the genuine fixes were refused as jumps for longer than the grace
@example([(1, -1, 0, 0.0, 1.0), (22, 1, 0, 0.0, 2.0), (24, -1, 0, 0.0, 0.0)])
def test_genuine_in_order_traffic_is_never_locked_out(adversary: list[tuple[int, int, int, float, float]]) -> None:
    """Whatever came before (forged, skewed, conflicting, jumped messages with the genuine source), a
    genuine stream is accepted within reanchor_s plus two periods, and from then on every message."""
    val = v()
    for now_k, ahead, seq, x, psi in sorted(adversary, key=lambda m: m[0]):
        stamp = round((now_k + ahead) * DT, 9)
        if stamp >= 0:
            val("meas/supply", Measurement(stamp, "sensor-supply", seq, "supply", (x, 50.0, psi)), now_k,
                now_s=now_k * DT)
            val("cmd/supply", Command(stamp, "controller", seq, "supply", (0.0,) * 3, (x * 100, 0.0, 0.0)), now_k,
                now_s=now_k * DT)
    grace = round(val.reanchor_s / DT) + 2
    for i, k in enumerate(range(31, 31 + grace + 40)):
        ok_m = val("meas/supply", meas(k, seq=k), k, now_s=k * DT) is None
        ok_c = val("cmd/supply", Command(k * DT, "controller", k, "supply", (0.0,) * 3, (1.0, 0.0, 0.0)), k,
                   now_s=k * DT) is None
        if i >= grace:
            assert ok_m and ok_c, (i, val.last_reason)


def test_check_payload_runs_the_whole_receive_path() -> None:
    val = v()
    good = encode(meas(1))
    assert val.check_payload("meas/supply", good, 1)[0] == meas(1)
    assert val.check_payload("meas/supply", b"\xff" * 7, 2) == (None, val.last_reason)
    assert val.counts["undecodable"] == 1
    nan = encode(replace(meas(2), eta=(math.nan, 0.0, 0.0)))
    assert val.check_payload("meas/supply", nan, 2)[0] is None and val.counts["non-finite"] == 1
    assert val.check_payload("meas/supply", good + b"\x00" * MAX_PAYLOAD, 2)[0] is None
    assert val.counts["oversize"] == 1
    assert val.rejected == 3 and val.accepted == 1
    assert "rejected 3" in val.summary() and "oversize 1" in val.summary()


def test_validator_for_takes_the_scenario_settings(tmp_path: Path) -> None:
    p = tmp_path / "w.toml"
    p.write_text('name = "w"\nduration_s = 10\n[rates]\ntick_hz = 20\nsensor_hz = 10\n'
                 '[watchdog]\nreject_older_than_s = 2.0\ngate_m = 3.0\n[supply]\nsaturation = [1e5, 1e5, 1e6]\n')
    val = validator_for(load_scenario(p))
    assert (val.dt, val.stale_s, val.gate_m, val.tolerance_s, val.reanchor_s) == (0.05, 2.0, 3.0, 0.005, 1.0)
    assert val.sat["supply"] == (1e5, 1e5, 1e6)
