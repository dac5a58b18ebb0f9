"""Random fault combinations on every link, and the safety invariant on each (in one process, lockstep's
semantics): whatever the network, the clocks or the services do, the ships never close below the safety
limit, a breakaway ordered is a breakaway that opens the separation, and the controller never claims
SYNCHRONIZED while the true station error has been beyond ``safety.station_error_m`` (+ 1 m) for the
monitor's whole window, once the station was kept (after a restart of the monitor: kept again; after a
frozen position sensor, from its end).

Each example draws up to four faults: drops, outages, delays up to several seconds, stamp skews, bursts,
duplicates with other content (conflicts), forged fixes, freezes and corruption, on any key of the graph,
over random windows, plus possibly the restart of any stepped service. hypothesis shrinks a failing draw to
the fault strings that reproduce it with ``shipsync sim faults --fault …``.
"""

from __future__ import annotations

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from shipsync.config.scenario import load_scenario
from shipsync.engine.faults import parse_fault
from shipsync.engine.sim import run_faulted
from shipsync.nodes.graph import GRAPH, STEPPED
from shipsync.wire.contract import ModeKind

DURATION_S = 60.0
KEYS = sorted({o for n in GRAPH if n.stepped for o in n.outputs if not o.startswith("pose/")})


def _window(draw: st.DrawFn) -> str:
    start = draw(st.floats(5.0, 40.0))
    length = draw(st.floats(1.0, 20.0))
    return f"start_s={start:.1f},end_s={start + length:.1f}"


@st.composite
def fault(draw: st.DrawFn) -> str:
    key = draw(st.sampled_from(KEYS))
    kind = draw(st.sampled_from(("drop", "outage", "delay", "skew", "burst", "conflict", "forge", "freeze",
                                 "corrupt", "duplicate", "reorder")))
    w = _window(draw)
    params = {
        "drop": f"p={draw(st.floats(0.1, 0.9)):.2f}",
        "outage": "",
        "delay": f"delay_s={draw(st.floats(0.1, 4.0)):.2f},jitter_s={draw(st.floats(0.0, 1.0)):.2f}",
        "skew": f"skew_s={draw(st.sampled_from((-3.0, -1.0, -0.3, 0.3, 1.0, 3.0)))}",
        "burst": f"p_enter={draw(st.floats(0.05, 0.5)):.2f},p_exit={draw(st.floats(0.1, 0.9)):.2f}",
        "conflict": f"p={draw(st.floats(0.1, 1.0)):.2f},offset_m={draw(st.floats(2.0, 80.0)):.1f}",
        "forge": f"p={draw(st.floats(0.1, 1.0)):.2f},copies={draw(st.integers(1, 3))},"
                 f"offset_m={draw(st.sampled_from((5.0, 8.0, 30.0, 1000.0)))}",
        "freeze": "",
        "corrupt": f"p={draw(st.floats(0.1, 1.0)):.2f}",
        "duplicate": f"p={draw(st.floats(0.1, 1.0)):.2f}",
        "reorder": f"p={draw(st.floats(0.1, 1.0)):.2f}",
    }[kind]
    return ",".join(p for p in (kind, f"key={key}", params, w) if p)


@pytest.mark.slow
@pytest.mark.timeout(900)
@settings(max_examples=40, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(faults=st.lists(fault(), min_size=1, max_size=4),
       restart=st.one_of(st.none(), st.tuples(st.sampled_from(STEPPED), st.floats(5.0, 50.0))))
def test_no_fault_combination_brings_the_ships_below_the_safety_limit(
        faults: list[str], restart: tuple[str, float] | None, unbacked_synchronized) -> None:
    sc = load_scenario("faults").with_overrides(duration_s=DURATION_S)
    limit = sc.safety.min_separation_m
    parsed = [parse_fault(f) for f in faults]
    run = run_faulted(sc, parsed, keep_series=True,
                      restarts=None if restart is None else {restart[0]: restart[1]})
    command = " ".join(f"--fault {f}" for f in faults)
    assert run.metrics["min_separation_m"] >= limit, (
        f"separation {run.metrics['min_separation_m']:.1f} m < {limit:g} m with {command}, restart {restart}, "
        f"modes {run.modes}")
    if any(m == ModeKind.BREAKAWAY for _, m, _ in run.modes):
        t_brk = next(t for t, m, _ in run.modes if m == ModeKind.BREAKAWAY)
        s = run.series
        assert s is not None
        sep = [((es[0] - em[0]) ** 2 + (es[1] - em[1]) ** 2) ** 0.5
               for t, em, es in zip(s["t"], s["eta_m"], s["eta_s"], strict=True) if t >= t_brk]
        assert min(sep) >= limit, f"closer than {limit:g} m after the breakaway with {command}"
    # the invariant is judged from the monitor's (re)start, and from the end of a frozen position sensor: a
    # fix that still ticks but does not move lies to the monitor as to the observer (a redundant
    # reference is what tells); the monitor sees it within its window once it ends
    since = restart[1] if restart is not None and restart[0] == "monitor" else 0.0
    judged_from = max((f.end_s for f in parsed if f.kind == "freeze" and f.key.startswith("meas/")), default=0.0)
    unbacked = unbacked_synchronized(run, sc, since, judged_from)
    assert not unbacked, (f"SYNCHRONIZED {len(unbacked)} ticks off station (first {unbacked[0][0]:.1f} s, "
                          f"{unbacked[0][1]:.1f} m) with {command}, restart {restart}, modes {run.modes}")
