"""The sea wired into scenarios, plants and sensors (docs/SEA.md): the keys, off by default, seeded, lockstep.

Tolerances, stated: none. The sea is a pure function of (scenario, seed): digests are compared exactly.
"""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
from shipsync.config.scenario import SCHEMA, SEA, load_scenario
from shipsync.engine.sim import run_scenario
from shipsync.errors import ScenarioError
from shipsync.nodes.registry import build_nodes

REPO = Path(__file__).resolve().parents[1]
SCENARIOS = REPO / "shared" / "scenarios"
PAPER = SCENARIOS / "paper.toml"

# every scenario shipped before the sea was wired, with its digest then (full duration): the sea's keys are
# off by default and the plants' new input (the other ship's state) is read only with [interaction] on
DIGESTS_BEFORE_THE_SEA = {
    "approach": "37d9992452b53a9dd2e1c5f3c192f90be57b8954f67fa12798950c96b1ceb5e9",
    "breakaway": "7a9ff7f83fd7b6709e62107eddfb97db8608826c4c02d6c4af536ab06117b553",
    "faults": "43224327552420de2fa2ee159de5a47c9e44ec2924786c351a95841e598a243e",
    "paper-noisy": "06ae91413d0aa7d113b4dab06ebcc4a3b84bb054413d1774fbde9eb0e1a3499f",
    "paper": "0e2e3a2f86607ff37875914cd39a83c44f77e34f8434ef6b7608118abb1d1377",
    "station-keeping": "2aac32f89888da37ac9da4328e7a60a067f7a32c1dffe5db22a30ae22ede8e6f",
    "transit": "30e77bdf036d632a7d9e35e019b516371d6473047bbe640c11905737404d86aa",
    "turn": "448c54e56455208f59bc959ef6c40b2012472cadb05f91d9e8022b800c99c9c5",
}


def _write(tmp_path: Path, name: str, body: str, base: Path = PAPER) -> Path:
    p = tmp_path / f"{name}.toml"
    p.write_text(f'base = "{base}"\nname = "{name}"\n' + body, encoding="utf-8")
    return p


def digest(sc) -> str:  # type: ignore[no-untyped-def]
    return run_scenario(sc, None, mcap=False).metrics["state_digest"]


@pytest.mark.parametrize(("body", "where", "why"), [
    ("[waves]\nhs_m = -1\n", "waves.hs_m", "≥ 0"),
    ("[waves]\nhs_m = 25\n", "waves.hs_m", "≤ 20"),
    ("[waves]\ntp_s = 0\n", "waves.tp_s", "≥ 2"),
    ("[waves]\ngamma = 0.5\n", "waves.gamma", "≥ 1"),
    ("[waves]\nspreading = -2\n", "waves.spreading", "≥ 0"),
    ("[waves]\ncomponents = 0\n", "waves.components", "≥ 1"),
    ("[waves]\ncomponents = 10.5\n", "waves.components", "expected an integer"),
    ("[waves]\nseed_offset = -1\n", "waves.seed_offset", "≥ 0"),
    ("[waves]\ndirection_deg = \"north\"\n", "waves.direction_deg", "expected a number"),
    ("[waves]\nheight = 2\n", "waves.height", "unknown key"),
    ("[wind]\nspeed_m_s = -3\n", "wind.speed_m_s", "≥ 0"),
    ("[wind]\ngusts = 1\n", "wind.gusts", "expected bool"),
    ("[interaction]\nwater_depth_m = 5\n", "interaction.water_depth_m", "1.5 × the draft"),
    ("[interaction]\nenabled = \"yes\"\n", "interaction.enabled", "expected bool"),
    ("[thrusters]\nenabled = 1\n", "thrusters.enabled", "expected bool"),
    ("[[thrusters.faults]]\nat_s = 1\nthruster = \"bow9\"\nkind = \"lost\"\n", "thrusters.faults[0].thruster",
     "must be one of"),
    ("[[thrusters.faults]]\nat_s = 1\nthruster = \"bow1\"\nkind = \"broken\"\n", "thrusters.faults[0].kind",
     "must be 'lost'"),
    ("[[thrusters.faults]]\nthruster = \"bow1\"\nkind = \"lost\"\n", "thrusters.faults[0].at_s", "missing"),
    ("[[thrusters.faults]]\nat_s = 1\nthruster = \"bow1\"\nkind = \"reduced\"\nvalue = 2\n",
     "thrusters.faults[0].value", "fraction"),
    ("[thrusters]\nfaults = 3\n", "thrusters.faults", "array of tables"),
    ("[references]\nwindow = 1\n", "references.window", "≥ 2"),
    ("[references]\nconfirm = 0\n", "references.confirm", "≥ 1"),
    ("[references]\nsupply = 3\n", "references.supply", "array of tables"),
    ("[[references.supply]]\nsigma_m = 0.3\n", "references.supply[0].name", "missing"),
    ("[[references.supply]]\nname = \"a b\"\n", "references.supply[0].name", "letters, digits"),
    ("[[references.supply]]\nname = \"a\"\nkind = \"lidar\"\n", "references.supply[0].kind", "'dgnss'"),
    ("[[references.supply]]\nname = \"a\"\nsigma_m = -1\n", "references.supply[0].sigma_m", "≥ 0"),
    ("[[references.supply]]\nname = \"a\"\n[[references.supply]]\nname = \"a\"\n", "references.supply[1].name",
     "named twice"),
    ("[[references.main]]\nname = \"l\"\nkind = \"range-bearing\"\n", "references.main[0].kind",
     "[[references.supply]] only"),
    ("[[references.supply]]\nname = \"a\"\nwhat = 1\n", "references.supply[0].what", "unknown key"),
    ("[[references.supply]]\nname = \"a\"\n[[references.faults]]\nship = \"supply\"\nreference = \"b\"\n"
     "kind = \"freeze\"\nat_s = 1\n", "references.faults[0].reference", "not a reference of the supply ship"),
    ("[[references.supply]]\nname = \"a\"\n[[references.faults]]\nship = \"supply\"\nreference = \"a\"\n"
     "kind = \"drift\"\nat_s = 1\n", "references.faults[0].value", "needs value = [x, y]"),
    ("[[references.supply]]\nname = \"a\"\n[[references.faults]]\nship = \"supply\"\nreference = \"a\"\n"
     "kind = \"melt\"\nat_s = 1\n", "references.faults[0].kind", "must be one of"),
    ("[[references.supply]]\nname = \"a\"\n[[references.faults]]\nship = \"supply\"\nreference = \"a\"\n"
     "kind = \"noise\"\nat_s = 1\nfactor = 0\n", "references.faults[0].factor", "> 0"),
    ("[[references.faults]]\nship = \"both\"\nreference = \"a\"\nkind = \"freeze\"\nat_s = 1\n",
     "references.faults[0].ship", "'main' or 'supply'"),
])
def test_bad_sea_keys_are_one_line_errors(tmp_path: Path, body: str, where: str, why: str) -> None:
    p = _write(tmp_path, "bad", body)
    with pytest.raises(ScenarioError) as e:
        load_scenario(p)
    msg = str(e.value)
    assert e.value.file == str(p) and where in msg and why in msg and "\n" not in msg, msg


def test_every_sea_effect_is_off_by_default_and_builds_nothing() -> None:
    assert all(t in SCHEMA for t in SEA)
    sc = load_scenario(PAPER)
    assert sc.waves.hs_m == 0.0 and sc.wind.speed_m_s == 0.0
    assert not sc.interaction.enabled and not sc.thrusters.enabled and sc.thrusters.faults == ()
    assert sc.references.main == sc.references.supply == sc.references.faults == ()
    for name, node in build_nodes(sc).items():
        for attr in ("waves", "wind", "interaction", "thrusters", "refs"):
            assert getattr(node, attr, None) is None, (name, attr)
        assert not getattr(node, "sea", False), name


def test_directions_are_where_they_come_from() -> None:
    """``direction_deg`` 020 in the file: waves that go to 200 in the models; and the ships' drift with it."""
    sc = load_scenario("sea-state-4")
    plant = build_nodes(sc)["plant-main"]
    assert plant.waves.field.direction == pytest.approx(math.radians(20.0) + math.pi)  # type: ignore[attr-defined]
    assert plant.wind.direction == pytest.approx(math.radians(300.0) + math.pi)  # type: ignore[attr-defined]
    # head seas from 000 on a ship heading 000 push it astern (−x); a wind from 090 pushes it to port (−y)
    head = load_scenario("sea-state-4", {"waves.direction_deg": 0.0, "waves.spreading": 0.0})
    drift = build_nodes(head)["plant-main"].waves.mean_drift(0.0)  # type: ignore[attr-defined]
    assert drift[0] < 0.0 and abs(drift[1]) < 1e-6 * abs(drift[0])
    east = load_scenario("sea-state-4", {"wind.direction_deg": 90.0, "wind.gusts": False})
    assert build_nodes(east)["plant-main"].wind.load(0.0, 0.0, 0.0, 0.0)[1] < 0.0  # type: ignore[attr-defined]


def test_explicitly_off_equals_absent(tmp_path: Path) -> None:
    """Parameters of effects that are off change nothing (the paper's run, 60 s)."""
    off = _write(tmp_path, "off", "[waves]\nhs_m = 0\ntp_s = 12\ndirection_deg = 90\nspreading = 4\n"
                 "[wind]\nspeed_m_s = 0\ndirection_deg = 45\n[interaction]\nenabled = false\nwater_depth_m = 20\n"
                 "[thrusters]\nenabled = false\n")
    a = load_scenario(PAPER).with_overrides(duration_s=60.0)
    b = load_scenario(off).with_overrides(duration_s=60.0)
    assert digest(a) == digest(b)


@pytest.mark.slow
@pytest.mark.timeout(300)
@pytest.mark.parametrize("name", sorted(DIGESTS_BEFORE_THE_SEA))
def test_every_scenario_shipped_before_the_sea_keeps_its_digest(name: str) -> None:
    assert digest(load_scenario(name)) == DIGESTS_BEFORE_THE_SEA[name]


@pytest.mark.slow
def test_waves_are_seeded_from_the_scenario_seed() -> None:
    """Same seed, same run; another seed or another ``seed_offset``, another sea (120 s of sea-state-4)."""
    base = load_scenario("sea-state-4").with_overrides(duration_s=120.0)
    a, b = digest(base), digest(base)
    assert a == b
    assert digest(base.with_overrides(seed=base.seed + 1)) != a
    other_sea = load_scenario("sea-state-4", {"waves.seed_offset": 1}).with_overrides(duration_s=120.0)
    assert digest(other_sea) != a
    # the sea itself: both ships and both sensors see one realisation, fixed by the seed
    nodes = build_nodes(base)
    fields = [nodes[n].waves.field for n in ("plant-main", "plant-supply", "sensor-main", "sensor-supply")]  # type: ignore[attr-defined]
    assert all(f.phase == fields[0].phase and f.omega == fields[0].omega for f in fields)
    again = build_nodes(base.with_overrides(seed=base.seed + 1))["plant-main"].waves.field  # type: ignore[attr-defined]
    assert again.phase != fields[0].phase


@pytest.mark.timeout(60)
def test_nodes_share_the_realisation_and_a_fresh_one_gives_the_same_bits() -> None:
    """The plants and sensors of one process share the wave field (its cosine memo) and the gusts
    (shared/nodes/sea.py); each keeps its own WaveLoads. 30 s of sea-state-4 with the shares dropped before
    every node is built (as in separate processes) has the digest of the run with them shared."""
    from shipsync.nodes import sea

    sc = load_scenario("sea-state-4").with_overrides(duration_s=30.0)
    a, b = sea.wave_loads(sc), sea.wave_loads(sc)
    assert a is not b and a is not None and b is not None and a.phases is b.phases
    assert sea.wind_for(sc) is sea.wind_for(sc)
    shared = run_scenario(sc, None, mcap=False).metrics["state_digest"]

    real = sea._wave_field, sea._gusts

    def fresh_field(*args):  # type: ignore[no-untyped-def]
        return real[0].__wrapped__(*args)

    def fresh_gusts(*args):  # type: ignore[no-untyped-def]
        return real[1].__wrapped__(*args)

    sea._wave_field, sea._gusts = fresh_field, fresh_gusts  # type: ignore[assignment]
    try:
        c, d = sea.wave_loads(sc), sea.wave_loads(sc)
        assert c is not None and d is not None and c.phases is not d.phases
        alone = run_scenario(sc, None, mcap=False).metrics["state_digest"]
    finally:
        sea._wave_field, sea._gusts = real
    assert alone == shared


@pytest.mark.slow
def test_sea_state_4_runs_and_keeps_station() -> None:
    m = run_scenario(load_scenario("sea-state-4"), None, mcap=False).metrics
    assert math.isnan(m["breakaway_ordered_at_s"])
    assert m["max_error_xy_m"] < 10.0 and m["min_separation_m"] > 40.0


def test_the_sensors_see_the_wave_motion_and_the_plants_feel_the_loads() -> None:
    sc = load_scenario("sea-state-4").with_overrides(duration_s=30.0)
    calm = load_scenario("sea-state-4", {"waves.motion": False}).with_overrides(duration_s=30.0)
    nodes, cnodes = build_nodes(sc), build_nodes(calm)
    inbox: dict = {}
    cinbox: dict = {}
    for k in range(sc.steps + 1):
        outs = [m for n in nodes.values() for m in n.step(k, inbox)]
        couts = [m for n in cnodes.values() for m in n.step(k, cinbox)]
        inbox.update(outs)
        cinbox.update(couts)
    assert inbox["state/supply"].tau_env != (0.0, 0.0, 0.0)  # drift and wind, in τ_env as applied
    # the main ship steers by its true state: the wave motion its sensor sees is not fed back into it
    st, cst = inbox["state/main"], cinbox["state/main"]
    assert (st.eta, st.nu) == (cst.eta, cst.nu)
    # the same truth, another measurement: η_wf on top of it (≈ a metre in Hs 2.5 m)
    wf = [a - b for a, b in zip(inbox["meas/main"].eta, cinbox["meas/main"].eta, strict=True)]
    assert 1e-3 < math.hypot(wf[0], wf[1]) < 5.0


def test_interaction_pulls_the_ships_together_and_needs_the_other_ship() -> None:
    sc = load_scenario("interaction-close").with_overrides(duration_s=20.0)
    nodes = build_nodes(sc)
    assert nodes["plant-main"].inputs[1] == "state/supply" and nodes["plant-supply"].inputs[1] == "state/main"
    inbox: dict = {}
    for k in range(sc.steps + 1):
        inbox.update(m for n in nodes.values() for m in n.step(k, inbox))
    ps = nodes["plant-supply"]
    f = ps.interaction(ps.plant.eta, ps.plant.nu, inbox["state/main"].eta, inbox["state/main"].nu)  # type: ignore[attr-defined]
    assert f[1] < 0.0  # attraction abeam: the supply ship (to starboard) is pulled to port
    assert digest(sc) != digest(load_scenario("interaction-close", {"interaction.enabled": False})
                                .with_overrides(duration_s=20.0))


def test_thrusters_deliver_what_the_plant_applies_and_a_lost_one_changes_the_run(tmp_path: Path) -> None:
    on = _write(tmp_path, "thr", "[thrusters]\nenabled = true\n", base=SCENARIOS / "sea-state-4.toml")
    lost = _write(tmp_path, "lost", "[thrusters]\nenabled = true\n[[thrusters.faults]]\nat_s = 10\n"
                  'thruster = "bow1"\nkind = "lost"\n', base=SCENARIOS / "sea-state-4.toml")
    sc = load_scenario(on).with_overrides(duration_s=30.0)
    nodes = build_nodes(sc)
    assert nodes["plant-main"].thrusters is None  # type: ignore[attr-defined]
    inbox: dict = {}
    for k in range(sc.steps + 1):
        inbox.update(m for n in nodes.values() for m in n.step(k, inbox))
    ts = nodes["plant-supply"].thrusters.set  # type: ignore[attr-defined]
    assert inbox["state/supply"].tau == ts.delivered_tau() != (0.0, 0.0, 0.0)
    sl = load_scenario(lost).with_overrides(duration_s=30.0)
    r = run_scenario(sl, None, mcap=False)
    plant = r.delivery.nodes[list(r.delivery.names).index("plant-supply")]
    assert plant.thrusters.applied == ["bow1 lost at 10 s"]  # type: ignore[attr-defined]
    assert plant.thrusters.set.by_name["bow1"].force() == (0.0, 0.0)  # type: ignore[attr-defined]
    assert r.metrics["state_digest"] != digest(sc)


@pytest.mark.slow
@pytest.mark.timeout(240)
@pytest.mark.parametrize("which", ["sea-state-4", "everything"])
def test_lockstep_up_in_a_sea_equals_sim_bit_for_bit(tmp_path: Path, which: str) -> None:
    """``shipsync up --clock lockstep`` in sea-state-4, and with everything on (interaction at 40 m, the
    supply ship's thrusters, one lost): the plants read each other's state of the tick before."""
    path = SCENARIOS / "sea-state-4.toml"
    if which == "everything":
        path = _write(tmp_path, "everything", "[thrusters]\nenabled = true\n[[thrusters.faults]]\nat_s = 20\n"
                      'thruster = "az_port"\nkind = "reduced"\nvalue = 0.5\n',
                      base=SCENARIOS / "interaction-close.toml")
    out = tmp_path / "up"
    p = subprocess.run([sys.executable, "-m", "shipsync", "up", str(path), "--clock", "lockstep", "--duration", "60",
                        "--viewer", "none", "--no-logger", "--insecure", "--out", str(out)],
                       cwd=REPO, capture_output=True, text=True, timeout=200)
    assert p.returncode == 0, p.stderr[-3000:]
    got = json.loads((out / "metrics.json").read_text())["state_digest"]
    assert got == digest(load_scenario(path).with_overrides(duration_s=60.0))


# --------------------------------------------------------------------------------------------
# redundant position references in front of the observer (reference-drift, [references])
# --------------------------------------------------------------------------------------------

def _voted_run(sc):  # type: ignore[no-untyped-def]
    """The run in the engine, with the supply sensor's references and the true station error per tick."""
    r = run_scenario(sc, None, mcap=False, keep_series=True)
    sensor = r.delivery.nodes[list(r.delivery.names).index("sensor-supply")]
    s, off = r.acc.series, sc.station_offset
    err = [(t, math.hypot(*off.error(t, es, em)[:2])) for t, em, es in zip(s["t"], s["eta_m"], s["eta_s"], strict=True)]
    return r, sensor.refs, err  # type: ignore[attr-defined]


@pytest.mark.slow
def test_a_drifting_dgnss_is_isolated_before_the_station_error_exceeds_2_m() -> None:
    """reference-drift: dgnss2 of three drifts at 0.5 m/s from 300 s; the vote isolates it at the time the
    thresholds give (references.drift_isolation_samples, ± 2 fixes of noise), when the true station error
    is still within its fault-free size, and it never reaches 2 m; the other two are never blamed. Without
    the vote (dgnss2 the one reference) the same drift takes the supply ship to the main ship."""
    from shipsync.ship.references import drift_isolation_samples

    sc = load_scenario("reference-drift").with_overrides(duration_s=360.0)
    _r, refs, err = _voted_run(sc)
    st = {ref.name: s for ref, s in zip(refs.refs, refs.voter.states, strict=True)}
    assert st["dgnss1"].status == st["dgnss3"].status == "healthy" and st["dgnss1"].since is None
    assert st["dgnss2"].status == "isolated" and st["dgnss2"].reason == "offset"
    dt = 1.0 / sc.sensor_hz
    n = drift_isolation_samples(0.5 * dt, refs.voter.threshold(1), refs.voter.W, refs.voter.confirm)
    assert abs(st["dgnss2"].since - (300.0 + (n - 1) * dt)) <= 2 * dt + 1e-9
    # (from the drift's start to its isolation, and over the evaluation window, the approach over)
    assert max(e for t, e in err if 300.0 <= t <= st["dgnss2"].since) < 2.0
    assert max(e for t, e in err if t >= sc.evaluation.start_s) < 2.0
    alone = _write_alone(sc)
    m = run_scenario(alone, None, mcap=False).metrics
    # the control check: followed, the drift takes the ship 18 m off in the 60 s to the end (30 m of drift)
    assert m["max_error_xy_m"] > 10.0


def _write_alone(sc):  # type: ignore[no-untyped-def]
    refs = dataclasses.replace(sc.references, supply=tuple(r for r in sc.references.supply if r.name == "dgnss2"))
    return dataclasses.replace(sc, references=refs)


FAULT_BODIES = {  # one fault on one of the supply ship's references, from 20 s (a 5 m jump for 10 s, …)
    "jump": ('reference = "dgnss1"\nkind = "jump"\nvalue = [5.0, 0.0]\nduration_s = 10.0\n', "step", 5.0),
    "bias": ('reference = "dgnss3"\nkind = "bias"\nvalue = [0.0, -4.0]\n', "step", 4.0),
    "drift": ('reference = "dgnss2"\nkind = "drift"\nvalue = [0.3, 0.4]\n', "drift", 0.5),
    "noise": ('reference = "dgnss1"\nkind = "noise"\nfactor = 10.0\n', "noise", 10.0),
    "freeze": ('reference = "dgnss2"\nkind = "freeze"\n', "freeze", 0.0),
    "laser drift": ('reference = "laser"\nkind = "drift"\nvalue = [0.0, 0.5]\n', "drift", 0.5),
}


@pytest.mark.slow
@pytest.mark.parametrize("case", sorted(FAULT_BODIES))
def test_each_reference_fault_kind_is_isolated_within_the_stated_time(tmp_path: Path, case: str) -> None:
    """Three DGNSS (σ 0.3 m) and a range–bearing laser (σ_ρ 0.1 m, σ_β 0.1°) on the supply ship at 10 Hz, one
    fault from 20 s; the faulty one alone is isolated, within the time of references' module docstring:
    a step J at sample ⌈W T_m/J⌉ + c − 1 (± 2 fixes: the thresholds are met by noisy means), a drift at
    j* + c (± 4: with four references the median follows the drifting one part of the way until it is
    the outermost), a freeze at n_freeze + c − 1 exactly, a tenfold noise within W + c fixes. The true
    station error stays within 0.5 m of the fault-free run's."""
    from shipsync.ship.references import drift_isolation_samples, step_isolation_samples

    body, what, size = FAULT_BODIES[case]
    laser = '[[references.supply]]\nname = "laser"\nkind = "range-bearing"\n'
    p = _write(tmp_path, case.replace(" ", "-"), "[[references.faults]]\nship = \"supply\"\nat_s = 20.0\n" + body
               + "".join(f'[[references.supply]]\nname = "dgnss{i}"\nsigma_m = 0.3\n' for i in (1, 2, 3)) + laser,
               base=SCENARIOS / "reference-drift.toml")
    sc = load_scenario(p).with_overrides(duration_s=40.0)
    _r, refs, err = _voted_run(sc)
    faulty = sc.references.faults[0].reference
    v, dt = refs.voter, 1.0 / sc.sensor_hz
    i = [ref.name for ref in refs.refs].index(faulty)
    for ref, st in zip(refs.refs, v.states, strict=True):
        assert (st.status == "isolated") == (ref.name == faulty), (ref.name, st)
    got = round((v.states[i].since - 20.0) / dt) + 1  # the fix it was isolated at, the first after 20 s being 1
    if what == "step":
        want, slack = step_isolation_samples(size, v.threshold(i), v.W, v.confirm), 2
    elif what == "drift":
        want, slack = drift_isolation_samples(size * dt, v.threshold(i), v.W, v.confirm), 4
    elif what == "freeze":
        want, slack = v.n_freeze + v.confirm - 1, 0
    else:
        want, slack = v.W + v.confirm, v.W + v.confirm  # within W + c
        assert got <= want
    assert abs(got - want) <= slack, (got, want)
    free = load_scenario(p, {"references.k": 6.0}).with_overrides(duration_s=40.0)
    free = dataclasses.replace(free, references=dataclasses.replace(free.references, faults=()))
    _r, _refs, err0 = _voted_run(free)
    assert max(abs(a[1] - b[1]) for a, b in zip(err, err0, strict=True)) < 0.5


@pytest.mark.slow
def test_no_reference_is_blamed_in_a_fault_free_run() -> None:
    sc = load_scenario("reference-drift").with_overrides(duration_s=290.0)
    _r, refs, _err = _voted_run(sc)
    assert all(s.status != "isolated" for s in refs.voter.states)


def test_the_vote_feeds_the_observer_and_says_so_on_the_bus() -> None:
    """meas/supply is the voted fix (the median of the three fixes, the sensor's heading); refs/supply carries
    one RefStatus per reference and fix; without [references] nothing changes on meas/supply's path."""
    sc = load_scenario("reference-drift").with_overrides(duration_s=3.0)
    nodes = build_nodes(sc)
    sensor = nodes["sensor-supply"]
    assert sensor.refs is not None and nodes["sensor-main"].refs is None  # type: ignore[attr-defined]
    assert sensor.inputs == ("state/supply",)  # no range–bearing: it does not read the main ship
    inbox: dict = {}
    seen: list = []
    for k in range(sc.steps + 1):
        outs = [m for n in nodes.values() for m in n.step(k, inbox)]
        seen += [m for key, m in outs if key == "refs/supply"]
        inbox.update(outs)
    fixes = sensor.refs.fixes  # type: ignore[attr-defined]
    meas = inbox["meas/supply"]
    assert meas.eta[0] == sorted(f[0] for f in fixes)[1] and meas.eta[1] == sorted(f[1] for f in fixes)[1]
    assert [m.name for m in seen[-3:]] == ["dgnss1", "dgnss2", "dgnss3"] and seen[-1].stamp == meas.stamp
    assert all(m.status == 0 and m.isolated_at_s == -1.0 and m.active == 3 for m in seen)
    assert len(seen) == 3 * sc.steps and [m.seq for m in seen] == list(range(1, len(seen) + 1))


@pytest.mark.slow
@pytest.mark.timeout(400)
@pytest.mark.parametrize(("name", "duration"), [("reference-drift", 310.0), ("thruster-failure", 460.0)])
def test_lockstep_up_equals_sim_through_a_reference_or_thruster_fault(tmp_path: Path, name: str,
                                                                       duration: float) -> None:
    """``shipsync up --clock lockstep`` past the fault (dgnss2 isolated at ≈ 304 s; bow1 lost at 450 s), the
    logger on: the same digest as ``sim``, and the MCAP (read with the mcap library's own protobuf decoder)
    holds every reference's vote and every thruster's status as the one-process run put them."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    out = tmp_path / "up"
    p = subprocess.run([sys.executable, "-m", "shipsync", "up", name, "--clock", "lockstep", "--duration",
                        f"{duration:g}", "--viewer", "none", "--insecure", "--out", str(out)],
                       cwd=REPO, capture_output=True, text=True, timeout=380)
    assert p.returncode == 0, p.stderr[-3000:]
    sc = load_scenario(name).with_overrides(duration_s=duration)
    (tmp_path / "sim").mkdir()
    ref = run_scenario(sc, tmp_path / "sim")
    assert json.loads((out / "metrics.json").read_text())["state_digest"] == ref.metrics["state_digest"]

    def read(path: Path) -> dict[str, list[tuple[float, str, int, str]]]:
        got: dict[str, list[tuple[float, str, int, str]]] = {}
        with open(path, "rb") as f:
            for _s, ch, _m, msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
                key = ch.topic.split("/", 2)[2]
                if key.startswith(("refs/", "thrusters/")):
                    got.setdefault(key, []).append((msg.stamp, msg.name, getattr(msg, "status", 0),
                                                    getattr(msg, "fault", "")))
        return got

    real, sim = read(out / "run.mcap"), read(tmp_path / "sim" / "run.mcap")
    assert real == sim and real
    if name == "reference-drift":
        iso = [(t, n) for t, n, s, _ in real["refs/supply"] if s == 2]
        assert iso and {n for _, n in iso} == {"dgnss2"} and 303.0 < iso[0][0] < 305.0
    else:
        lost = [t for t, n, _, f in real["thrusters/supply"] if n == "bow1" and f == "lost"]
        assert lost and lost[0] == pytest.approx(450.0, abs=0.15)


@pytest.mark.slow
@pytest.mark.timeout(200)
def test_real_time_the_vote_isolates_the_drifting_reference(tmp_path: Path) -> None:
    """Real time (``--speed 5``): the drift from 20 s is isolated at the time the one-process run isolates
    it (the vote sees the same fixes of the same states: a real-time run differs only where a message is
    late, which the sensor, one fix per state, does not see); no breakaway, the ships stay apart."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    p = _write(tmp_path, "rt-drift", '[[references.faults]]\nship = "supply"\nreference = "dgnss2"\n'
               'kind = "drift"\nat_s = 20.0\nvalue = [0.0, 0.5]\n'
               + "".join(f'[[references.supply]]\nname = "dgnss{i}"\nsigma_m = 0.3\n' for i in (1, 2, 3)),
               base=SCENARIOS / "reference-drift.toml")
    out = tmp_path / "rt"
    r = subprocess.run([sys.executable, "-m", "shipsync", "up", str(p), "--duration", "40", "--speed", "5",
                        "--viewer", "none", "--allow-overruns", "--alive-timeout", "120", "--out", str(out)],
                       cwd=REPO, capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, (r.stdout + r.stderr)[-3000:]
    sc = load_scenario(p).with_overrides(duration_s=40.0)
    _r, refs, _err = _voted_run(sc)
    want = refs.voter.states[1].since
    iso = []
    with open(out / "run.mcap", "rb") as f:
        for _s, ch, _m, msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            if ch.topic.endswith("/refs/supply") and msg.status == 2:
                iso.append((msg.name, msg.isolated_at_s))
    assert iso and {n for n, _ in iso} == {"dgnss2"}
    assert iso[0][1] == pytest.approx(want, abs=0.35)
    m = json.loads((out / "metrics.json").read_text())
    assert m["min_separation_m"] > 40.0 and m["breakaway_ordered_at_s"] is None


@pytest.mark.slow
@pytest.mark.timeout(200)
def test_real_time_a_lost_thruster_delivers_nothing_from_its_time(tmp_path: Path) -> None:
    """Real time (``--speed 5``) on thrusters, bow1 lost at 5 s: the MCAP's ThrusterStatus says so from the
    tick after 5 s, bow1 delivers nothing from then on while the others still work, and the plant applied
    what the thrusters delivered (state τ = the sum of their forces and moments)."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory
    from shipsync.ship.thrusters import paper_thrusters

    p = _write(tmp_path, "rt-lost", "[thrusters]\nenabled = true\n[[thrusters.faults]]\nat_s = 5.0\n"
               'thruster = "bow1"\nkind = "lost"\n', base=SCENARIOS / "transit.toml")
    out = tmp_path / "rt"
    r = subprocess.run([sys.executable, "-m", "shipsync", "up", str(p), "--duration", "12", "--speed", "5",
                        "--viewer", "none", "--allow-overruns", "--alive-timeout", "120", "--out", str(out)],
                       cwd=REPO, capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, (r.stdout + r.stderr)[-3000:]
    status: dict[float, dict[str, tuple[float, float, str]]] = {}
    tau: dict[float, tuple[float, float, float]] = {}
    with open(out / "run.mcap", "rb") as f:
        for _s, ch, _m, msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            if ch.topic.endswith("/thrusters/supply"):
                status.setdefault(round(msg.stamp, 3), {})[msg.name] = (msg.delivered.x, msg.delivered.y, msg.fault)
            elif ch.topic.endswith("/state/supply"):
                tau[round(msg.stamp, 3)] = (msg.tau.x, msg.tau.y, msg.tau.yaw)
    full = {t: s for t, s in status.items() if len(s) == 4}
    assert len(full) > 100
    lost = sorted(t for t, s in full.items() if s["bow1"][2] == "lost")
    assert lost and lost[0] == pytest.approx(5.1, abs=1e-6) and all(t in lost for t in full if t > 5.1)
    assert all(full[t]["bow1"][:2] == (0.0, 0.0) for t in lost)
    assert any(abs(full[t]["bow2"][1]) > 0.0 for t in lost)
    pos = {s.name: (s.x, s.y) for s in paper_thrusters()}
    for t, s in full.items():
        x = sum(v[0] for v in s.values())
        y = sum(v[1] for v in s.values())
        n = sum(pos[k][0] * v[1] - pos[k][1] * v[0] for k, v in s.items())
        assert tau[t] == pytest.approx((x, y, n), rel=1e-9, abs=1e-6)
