"""Scenario files: validation, and what each shipped scenario is there to show.

Validation: every bad file is one :class:`~shipsync.errors.ScenarioError` naming file, key and reason,
whatever it contains (a hypothesis fuzz over the schema), and ``shipsync sim`` turns it into one line on
stderr and exit code 2.

Behaviour (the whole loop of :func:`shipsync.services.sim.simulate`, in process):

- ``paper``: ultimately bounded errors while the main ship manoeuvres, exponential convergence once it
  holds position, observers started from zero;
- ``turn``: the body-fixed offset holds station through a 90° turn, the paper's earth-fixed one does not;
- ``paper-noisy``: errors within a bound derived from the noise, and the seed fixes the run;
- synchronization against the tracking baseline under a current.
"""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from shipsync.config.scenario import (
    BREAKAWAY_MARGIN_FRACTION,
    DERIVED,
    LIMIT_FRACTION,
    PLAN_KEYS,
    SCHEMA,
    TYPED,
    Scenario,
    attribute_name,
    load_scenario,
)
from shipsync.errors import ScenarioError
from shipsync.nodes.builtin import reference_for
from shipsync.ship.control import Gains
from shipsync.ship.helm import PlanPoint
from shipsync.ship.vessel import vessel

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = ROOT / "shared" / "scenarios"
SHIPSYNC = ROOT / ".venv" / "bin" / "shipsync"
SHIPPED = sorted(p.stem for p in SCENARIOS.glob("*.toml"))


def _write(tmp_path: Path, name: str, text: str) -> Path:
    p = tmp_path / f"{name}.toml"
    p.write_text(text, encoding="utf-8")
    return p


def _derived(tmp_path: Path, base: str, name: str, extra: str) -> Path:
    """A scenario laid over a shipped one with ``base =`` (an absolute path: the file lives elsewhere)."""
    return _write(tmp_path, name, f'base = "{SCENARIOS / base}.toml"\nname = "{name}"\n{extra}')


def _run(path: Path, **over: Any) -> tuple[dict[str, Any], Any]:
    from shipsync.services.sim import simulate

    sc = load_scenario(path).with_overrides(**over)
    return simulate(sc, None, mcap=False, keep_series=True)


# ============================================================================== loading
@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_scenarios_load(name: str) -> None:
    sc = load_scenario(SCENARIOS / f"{name}.toml")
    assert sc.name == name
    assert sc.steps == round(sc.duration_s * sc.tick_hz) and sc.sensor_every >= 1
    assert set(TYPED) == set(SCHEMA) - {"", "rates", "sensor"}  # those two: Scenario's fields, sc.sensors


def test_the_paper_scenario_is_the_papers() -> None:
    sc = load_scenario(SCENARIOS / "paper.toml")
    assert sc.offset.frame == "earth" and sc.controller.observer_init == "zero"
    assert sc.controller.law == "sync"
    assert sc.sensors["main"].sigma_pos == sc.sensors["supply"].sigma_pos == 0.0
    assert sc.environment.current_speed == 0.0 and sc.environment.bias_sigma == (0.0, 0.0, 0.0)
    assert sc.main.plan[-1].speed == 0.0  # it ends holding position
    noisy = load_scenario(SCENARIOS / "paper-noisy.toml")
    assert noisy.sensors["supply"].sigma_pos == 0.2 and noisy.main.plan == sc.main.plan  # inherited through base


def test_units_and_overlays(tmp_path: Path) -> None:
    p = _derived(tmp_path, "paper", "over", "[supply]\neta0 = [1.0, 2.0, 90.0]\n[sensor.main]\nsigma_pos_m = 1.5\n")
    sc = load_scenario(p)
    assert sc.supply.eta0 == (1.0, 2.0, math.pi / 2)  # degrees in the file, radians inside
    assert sc.supply.saturation == (1.6e6, 0.8e6, 20.8e6)  # the defaults
    assert sc.sensors["main"].sigma_pos == 1.5 and sc.sensors["supply"].sigma_pos == 0.0
    assert sc.offset.frame == "earth"  # from the base
    assert sc.with_overrides(duration_s=5, seed=9).steps == 50
    assert sc.with_overrides(seed=9).seed == 9 and sc.seed == 1
    assert sc.base == f"{SCENARIOS / 'paper'}.toml" and load_scenario(SCENARIOS / "paper.toml").base == ""


def _typed_objects(sc: Scenario) -> dict[str, list[Any]]:
    """SCHEMA table (``plan``: PLAN_KEYS) → the typed objects that hold its keys."""
    out: dict[str, list[Any]] = {"": [sc], "rates": [sc], "sensor": list(sc.sensors.values())}
    return out | {"plan": [sc.main.plan[0]]} | {name: [getattr(sc, name)] for name in TYPED}


def test_every_schema_key_is_a_typed_attribute_and_back() -> None:
    sc = load_scenario(SCENARIOS / "paper.toml")
    specs = SCHEMA | {"plan": PLAN_KEYS}
    extra = {"": {"path", "text", "sensors", "faults", "nodes", *TYPED}, "main": {"plan"},
             "thrusters": {"faults"}, "references": {"main", "supply", "faults"}}  # not keys of their table
    names = {t: {attribute_name(t, k) for k in spec} for t, spec in specs.items()}
    objs = _typed_objects(sc)
    assert set(objs) == set(specs)
    for table, spec in specs.items():
        for obj in objs[table]:
            assert all(hasattr(obj, attribute_name(table, k)) for k in spec), table
            if table == "rates":
                continue
            fs = dataclasses.fields(obj)
            want = names[table] | extra.get(table, set()) | (names["rates"] if table == "" else set())
            assert {f.name for f in fs} == want, table
            # the defaults are SCHEMA's alone
            assert all(f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING for f in fs)
            with pytest.raises(dataclasses.FrozenInstanceError):
                setattr(obj, fs[0].name, None)


def test_typed_configuration_is_the_schema_defaults_in_si(tmp_path: Path) -> None:
    """A file with only the required keys: every attribute is its SCHEMA default, lists as tuples (an empty
    one None), degrees as radians (the vectors' angles too: their defaults are zero)."""
    sc = load_scenario(_write(tmp_path, "bare", 'name = "bare"\nduration_s = 1\n'))
    objs = _typed_objects(sc)
    for table, spec in SCHEMA.items():
        for key, (_typ, default, _check, _why) in spec.items():
            if key in ("name", "duration_s") or (table, key) in DERIVED:
                continue
            for obj in objs[table]:
                got = getattr(obj, attribute_name(table, key))
                if isinstance(default, list):
                    assert got == (tuple(default) or None), (table, key)
                else:
                    want = math.radians(default) if "_deg" in key else default
                    assert got == want and type(got) is type(want), (table, key)
    assert sc.main.plan == (PlanPoint(0.0, 0.0, 0.0),)
    d = math.hypot(sc.offset.x, sc.offset.y)  # the derived ones: relative to the station's distance
    assert sc.safety.min_separation_m == pytest.approx(LIMIT_FRACTION * d)
    assert sc.safety.breakaway_separation_m == pytest.approx(
        LIMIT_FRACTION * d + BREAKAWAY_MARGIN_FRACTION * (1.0 - LIMIT_FRACTION) * d)


_DEG_KEYS = [(t, k) for t, spec in SCHEMA.items() for k in spec if "_deg" in k]


@pytest.mark.parametrize(("table", "key"), _DEG_KEYS, ids=[f"{t}.{k}" for t, k in _DEG_KEYS])
def test_degrees_in_the_file_are_radians_in_the_typed_configuration(tmp_path: Path, table: str, key: str) -> None:
    sc = load_scenario(_derived(tmp_path, "paper", "deg", f"[{table}]\n{key} = 30\n"))
    name = attribute_name(table, key)
    assert "deg" not in name
    for obj in _typed_objects(sc)[table]:
        assert getattr(obj, name) == math.radians(30.0)


def test_poses_and_rates_in_radians(tmp_path: Path) -> None:
    body = ("[main]\neta0 = [1, 2, 180]\nnu0 = [3, 0, 0.5]\n[sensor.supply]\nbias = [0.5, -0.5, 2]\n"
            "[[main.plan]]\nt = 0\nspeed = 2\nheading_deg = 90\n")
    sc = load_scenario(_derived(tmp_path, "paper", "poses", body))
    assert sc.main.eta0 == (1.0, 2.0, math.pi) and sc.main.nu0 == (3.0, 0.0, math.radians(0.5))
    assert sc.ship("main") is sc.main and sc.ship("supply") is sc.supply
    assert sc.sensors["supply"].bias == (0.5, -0.5, math.radians(2.0)) and sc.sensors["main"].bias == (0, 0, 0)
    assert sc.main.plan == (PlanPoint(0.0, 2.0, math.pi / 2),)


BAD: list[tuple[str, str, str, str]] = [
    # (id, file body laid over paper.toml, key named in the error, words of the reason)
    ("unknown-key", "[rates]\ntick_hzz = 10\n", "rates.tick_hzz", "unknown key"),
    ("unknown-top-key", "bogus = 1\n", "bogus", "unknown key"),
    ("unknown-table", "[bogus]\na = 1\n", "bogus", "unknown table"),
    ("wrong-type", '[rates]\ntick_hz = "fast"\n', "rates.tick_hz", "expected a number"),
    ("bool-for-int", "seed = true\n", "seed", "expected an integer"),
    ("negative-rate", "[rates]\nsensor_hz = -5\n", "rates.sensor_hz", "must be > 0"),
    ("zero-duration", "duration_s = 0\n", "duration_s", "must be > 0"),
    ("negative-sigma", "[sensor.supply]\nsigma_pos_m = -1\n", "sensor.supply.sigma_pos_m", "≥ 0"),
    ("short-vector", "[supply]\neta0 = [1, 2]\n", "supply.eta0", "list of 3 numbers"),
    ("nan", "[offset]\ny = nan\n", "offset.y", "finite"),
    ("huge-int", "[offset]\ny = " + "9" * 400 + "\n", "offset.y", "too large"),
    ("bad-choice", '[controller]\nlaw = "magic"\n', "controller.law", "'sync'"),
    ("rate-ratio", "[rates]\ntick_hz = 10\nsensor_hz = 3\n", "rates.sensor_hz", "whole multiple"),
    ("plan-missing-key", "[[main.plan]]\nt = 5\nspeed = 1\n", "main.plan[0].heading_deg", "missing"),
    ("plan-not-array", "[main]\nplan = 3\n", "main.plan", "array of tables"),
    ("table-as-scalar", "rates = 5\n", "rates", "expected a table"),
    ("sensor-ship-scalar", "[sensor]\nmain = 3\n", "sensor.main", "expected a table"),
    ("missing-base", 'base = "nowhere.toml"\n', "base", "no such scenario file"),
    ("empty-breakaway-to", "[breakaway]\nto = []\n", "breakaway.to", "final offset"),
]


@pytest.mark.parametrize(("body", "key", "reason"), [b[1:] for b in BAD], ids=[b[0] for b in BAD])
def test_bad_scenario_names_file_key_and_reason(tmp_path: Path, body: str, key: str, reason: str) -> None:
    if body.startswith("base ="):
        p = _write(tmp_path, "bad", body + 'name = "bad"\nduration_s = 1\n')
    else:
        p = _derived(tmp_path, "paper", "bad", body)
    with pytest.raises(ScenarioError) as exc:
        load_scenario(p)
    err = exc.value
    assert err.file == str(p) and err.key == key and reason in err.reason
    assert str(err).startswith(f"{p}: {key}: ") and "\n" not in str(err)


def test_missing_file_and_bad_toml(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="no such scenario file"):
        load_scenario(tmp_path / "absent.toml")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(_write(tmp_path, "broken", "name = 'x'\n[main\n"))
    (tmp_path / "bin.toml").write_bytes(b"\xff\xfe\x00")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(tmp_path / "bin.toml")


# values of every TOML type, to lay on any key of the schema
toml_values = st.one_of(
    st.integers(-(10**30), 10**30), st.floats(allow_nan=True, allow_infinity=True), st.booleans(),
    st.text(alphabet="abcxyz ", max_size=5), st.lists(st.floats(-1e3, 1e3), max_size=4),
    st.lists(st.integers(-5, 5), max_size=4), st.just([1, "a"]),
)


def _toml(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, str):
        return '"' + v + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    return str(v)


schema_keys = [(t, k) for t, spec in SCHEMA.items() for k in spec if k != "base"]


@given(items=st.lists(st.tuples(st.sampled_from(schema_keys), toml_values), min_size=1, max_size=4,
                      unique_by=lambda kv: kv[0]))
@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
def test_fuzz_any_value_on_any_key_loads_or_is_one_scenario_error(tmp_path: Path, items) -> None:
    top = [f"{k} = {_toml(v)}" for (t, k), v in items if t == ""]
    tables: dict[str, list[str]] = {}
    for (t, k), v in items:
        if t:
            tables.setdefault(t, []).append(f"{k} = {_toml(v)}")
    body = "\n".join(top) + "\n" + "".join(f"[{t}]\n" + "\n".join(lines) + "\n" for t, lines in tables.items())
    text = f'base = "{SCENARIOS / "paper"}.toml"\n' + body
    p = tmp_path / "fuzz.toml"
    p.write_text(text, encoding="utf-8")
    try:
        tomllib.loads(text)
    except tomllib.TOMLDecodeError:
        return  # duplicate keys etc.: not a schema question
    try:
        sc = load_scenario(p)
    except ScenarioError as exc:
        assert exc.file == str(p) and "\n" not in str(exc)
        return
    assert sc.steps >= 0 and sc.dt > 0 and sc.station_offset.frame in ("body", "earth")


@pytest.mark.timeout(120)
@pytest.mark.slow
@pytest.mark.parametrize(("body", "key"), [
    ("[rates]\ntick_hzz = 10\n", "rates.tick_hzz"),
    ('[rates]\ntick_hz = "fast"\n', "rates.tick_hz"),
    ("[rates]\nsensor_hz = -5\n", "rates.sensor_hz"),
    ("[sensor]\nmain = 3\n", "sensor.main"),
], ids=["unknown-key", "wrong-type", "negative-rate", "sensor-ship-scalar"])
def test_cli_bad_scenario_is_one_line_exit_2(tmp_path: Path, body: str, key: str) -> None:
    p = _derived(tmp_path, "paper", "bad", body)
    r = subprocess.run([str(SHIPSYNC), "sim", str(p), "--out", str(tmp_path / "out"), "--quiet"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr
    assert lines[0].startswith(f"shipsync sim: error: {p}: {key}: ")
    assert not (tmp_path / "out" / "metrics.json").exists()


@pytest.mark.slow
def test_cli_missing_scenario_file_is_one_line_exit_2(tmp_path: Path) -> None:
    r = subprocess.run([str(SHIPSYNC), "sim", str(tmp_path / "absent.toml"), "--out", str(tmp_path / "o")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert r.stderr.strip() == f"shipsync sim: error: {tmp_path / 'absent.toml'}: no such scenario file"


# ============================================================================== paper
V = vessel("paper")


@pytest.fixture(scope="module")
def paper_run() -> tuple[dict[str, Any], Any]:
    return _run(SCENARIOS / "paper.toml")


def _exy(acc: Any) -> tuple[np.ndarray, np.ndarray]:
    e = np.array(acc.series["e"])
    return np.array(acc.series["t"]), np.hypot(e[:, 0], e[:, 1])


@pytest.mark.timeout(120)
@pytest.mark.slow
def test_paper_bounded_while_manoeuvring_then_exponential(paper_run) -> None:
    """Theorem 1 on the paper's run.

    While the main ship manoeuvres (accelerates, turns 20°, stops) the errors are ultimately bounded: once
    |e| has come down from the initial 45 m it stays below a_max/ω_c² = 0.02/0.05² = 8 m, the steady lag a
    PD loop at ω_c would show under the main ship's largest acceleration (a_max = 0.02 m/s² in speed,
    U·r ≤ 2 m/s · 0.5°/s = 0.017 m/s² in the turn) without the observer's acceleration feedforward.

    Once the main ship holds position (its planned speed below 1 cm/s) |e| falls on a straight line in
    log scale: a least-squares fit of log|e| against t, from the hold until |e| reaches 1 mm (ten times the
    ~0.1 mm floor left by the main ship's DP still creeping to a halt), has a negative slope, at least
    half the slowest closed-loop rate (≈ 0.0098 /s, from the linearised M ë + (D + K_d)ė + K_p e = 0), and
    R² ≥ 0.98. The run ends with final_error_xy_m ≤ 0.01 m.
    """
    metrics, acc = paper_run
    t, exy = _exy(acc)
    sc = load_scenario(SCENARIOS / "paper.toml")
    ref = reference_for(sc)
    speed = np.array([math.hypot(v[0], v[1]) for v in ref.eta_dot])
    moving = np.nonzero(speed > 0.01)[0]
    t_hold = (moving[-1] + 1) * sc.dt
    assert 400.0 < t_hold < 700.0
    g = Gains.pole_placement(V, 0.05, 0.3)
    bound = 0.02 / 0.05**2
    assert exy[0] == pytest.approx(math.hypot(40.0, 20.0))  # starts off station
    inside = np.nonzero(exy < bound)[0][0]
    manoeuvre = (t >= t[inside]) & (t <= t_hold)
    assert t[inside] < 100.0
    assert exy[manoeuvre].max() < bound
    # the bound is not just the tail of the start: the stop at 350 s pushes |e| up again, by > 4×
    assert exy[(t >= 300.0) & (t <= t_hold)].max() > 4.0 * exy[t >= 150.0][0]
    # exponential decay after the hold
    end = t_hold + np.nonzero(exy[t >= t_hold] < 1e-3)[0][0] * sc.dt
    w = (t >= t_hold) & (t <= end)
    assert end - t_hold > 150.0  # a window long enough to call it a line
    y = np.log(exy[w])
    (slope, _), res, *_ = np.polyfit(t[w], y, 1, full=True)
    r2 = 1.0 - float(res[0]) / float(np.sum((y - y.mean()) ** 2))
    Mi = np.linalg.inv(V.M_np)
    A = np.block([[np.zeros((3, 3)), np.eye(3)], [-Mi @ np.diag(g.Kp), -Mi @ (V.D_np + np.diag(g.Kd))]])
    slowest = float(min(-np.linalg.eigvals(A).real))
    assert slope < -0.5 * slowest, f"slope {slope:.4g}/s"
    assert r2 >= 0.98, f"R² {r2:.4f}"
    assert metrics["final_error_xy_m"] <= 0.01
    assert metrics["final_error_xy_m"] == pytest.approx(exy[-1])


def test_paper_observers_converge_from_zero(paper_run) -> None:
    """observer_init = "zero": the first estimate of the station is ~50 m off (η̂ starts at 0, the station
    is at (0, 50)); at the end |η̂_m − η_m| and |η̂_s − η_s| are below a millimetre."""
    metrics, acc = paper_run
    obs = [o for o in acc.series["obs_err"] if not math.isnan(o[0])]
    assert math.hypot(obs[0][0], obs[0][1]) > 40.0 and abs(obs[0][2]) > 30.0
    assert metrics["final_observer_error_m"] < 1e-3
    assert math.hypot(obs[-1][0], obs[-1][1]) < 1e-3 and abs(obs[-1][2]) < 1e-3


# ============================================================================== turn
def _body_frame_deviation(acc: Any, offset: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """Where the supply ship is in the main ship's body frame, against where it should be (abeam)."""
    t = np.array(acc.series["t"])
    em, es = np.array(acc.series["eta_m"]), np.array(acc.series["eta_s"])
    dx, dy = es[:, 0] - em[:, 0], es[:, 1] - em[:, 1]
    c, s = np.cos(em[:, 2]), np.sin(em[:, 2])
    bx, by = c * dx + s * dy, -s * dx + c * dy
    return t, np.hypot(bx - offset[0], by - offset[1])


@pytest.mark.timeout(120)
@pytest.mark.slow
def test_turn_body_offset_holds_station_earth_offset_does_not(tmp_path: Path) -> None:
    """The main ship turns 90° to starboard at U = 2.5 m/s, r ≤ 0.3°/s, with the supply ship 50 m abeam.

    Bound: through the turn (from its start at 300 s to the end) the supply ship stays within
    a_c/ω_c² of the abeam point, measured in the main ship's body frame, where a_c = r²(U/r − 50 m) ≈
    0.0117 m/s² is the centripetal acceleration of the station on the inside of the turn (≈ 4.7 m,
    under 10 % of the separation). With the paper's earth-fixed offset the station stays due east of the
    main ship, i.e. dead ahead after the turn: |(50, 0) − (0, 50)| ≈ 70 m from abeam.
    """
    sc = load_scenario(SCENARIOS / "turn.toml")
    r = sc.main.max_turn_rate
    a_c = r * r * (2.5 / r - 50.0)
    bound = a_c / 0.05**2
    runs = {}
    for frame in ("body", "earth"):
        metrics, acc = _run(_derived(tmp_path, "turn", f"turn-{frame}", f'[offset]\nframe = "{frame}"\n'))
        t, dev = _body_frame_deviation(acc, (0.0, 50.0))
        psi_m = np.array(acc.series["eta_m"])[:, 2]
        runs[frame] = (t, dev, psi_m, metrics)
    t, dev, psi_m, metrics = runs["body"]
    assert math.degrees(psi_m[-1]) == pytest.approx(90.0, abs=2.0)  # it really turned
    turn = t >= 300.0
    assert dev[turn].max() < bound, f"{dev[turn].max():.2f} m from abeam (bound {bound:.2f} m)"
    assert dev[-1] < 0.5
    t, dev_e, _, metrics_e = runs["earth"]
    assert dev_e[-1] > 60.0 and dev_e[turn].max() > 10 * bound
    # it is the offset, not the controller: each run follows its own station equally well
    assert metrics_e["final_error_xy_m"] < 1.0


# ============================================================================== paper-noisy
def _noise_gain() -> tuple[float, float]:
    """Predicted RMS of |e_xy| (and of e_ψ) under white measurement noise, for the linearised loop.

    Linearised about the paper's final pose (main ship at rest, ψ = 20°, velocities zero so C_η drops
    out), the supply ship under law (6) with observers (7)–(11) is x' = A x + B n with x = (e, ė, ê, ê̇,
    η̂_s − η_st, η̂̇_s) and n = (n_m, n_s) the main and supply ship measurement noise: the measured error is
    e + n_s − n_m, the measured pose η_s + n_s. Samples of variance σ² every h = 0.1 s act, on a loop this
    slow, as white noise of spectral density σ²h; the stationary covariance P solves A P + P Aᵀ + B S Bᵀ = 0.
    """
    from scipy.linalg import solve_continuous_lyapunov

    g = Gains.pole_placement(V, 0.05, 0.3)
    psi = math.radians(20.0)
    M = V.M_eta_np(psi)
    Mi, D = np.linalg.inv(M), V.D_eta_np(psi)
    Kp, Kd, L1, L2 = (np.diag(x) for x in (g.Kp, g.Kd, g.L1, g.L2))
    A, B = np.zeros((18, 18)), np.zeros((18, 6))
    E, ED, EH, EDH, PH, PDH = (slice(3 * i, 3 * i + 3) for i in range(6))
    NM, NS = slice(0, 3), slice(3, 6)
    eye = np.eye(3)
    # (7), (8): ê' = ê̇ + L1 ẽ ; ê̇' = −M⁻¹[(D + K_d)ê̇ + K_p ê] + L2 ẽ, ẽ = e + n_s − n_m − ê
    A[EH, EDH] += eye
    A[EH, E] += L1
    A[EH, EH] -= L1
    B[EH, NS] += L1
    B[EH, NM] -= L1
    A[EDH, EDH] -= Mi @ (D + Kd)
    A[EDH, EH] -= Mi @ Kp + L2
    A[EDH, E] += L2
    B[EDH, NS] += L2
    B[EDH, NM] -= L2
    # (9), (10): p̂' = p̂̇ + L1 η̃ ; p̂̇' = −M⁻¹[(D + K_d)ê̇ + K_p(e + n_s − n_m)] + L2 η̃, η̃ = e + n_s − p̂
    A[PH, PDH] += eye
    A[PH, E] += L1
    A[PH, PH] -= L1
    B[PH, NS] += L1
    A[PDH, EDH] -= Mi @ (D + Kd)
    A[PDH, E] += -Mi @ Kp + L2
    A[PDH, PH] -= L2
    B[PDH, NS] += -Mi @ Kp + L2
    B[PDH, NM] += Mi @ Kp
    # (6) with (11): τ = M η̂̈_m + D(p̂̇ − ê̇) − K_d ê̇ − K_p(e + n_s − n_m),
    #   η̂̈_m = −(M⁻¹K_p + L2)ẽ + L2 η̃ ; plant M ë = τ − D ė (the main ship at rest)
    G = Mi @ Kp + L2
    A[E, ED] += eye
    A[ED, ED] -= Mi @ D
    for blk, m in ((E, -M @ G + M @ L2 - Kp), (EH, M @ G), (PH, -M @ L2), (PDH, D), (EDH, -D - Kd)):
        A[ED, blk] += Mi @ m
    for blk, m in ((NS, -M @ G + M @ L2 - Kp), (NM, M @ G + Kp)):
        B[ED, blk] += Mi @ m
    assert np.linalg.eigvals(A).real.max() < 0
    sp, spsi, h = 0.2, math.radians(0.1), 0.1
    S = np.diag([sp**2, sp**2, spsi**2] * 2) * h
    P = solve_continuous_lyapunov(A, -B @ S @ B.T)
    return math.sqrt(P[0, 0] + P[1, 1]), math.sqrt(P[2, 2])


@pytest.mark.timeout(120)
@pytest.mark.slow
def test_paper_noisy_errors_within_the_noise_bound(paper_run) -> None:
    """σ_pos = 0.2 m, σ_ψ = 0.1° on both ships at 10 Hz.

    The linear analysis of :func:`_noise_gain` gives σ_xy ≈ 0.037 m for the stationary |e_xy|: a closed-loop
    noise gain of ≈ 0.18 on σ_pos (the loop, at ω_c = 0.05 rad/s, averages ~10 Hz noise). Bound: over the
    evaluation window (t ≥ 600 s) the RMS of the noise's share of e (noisy run minus the noise-free run:
    the main ship, helmed from its own true state, moves identically in both) lies within [0.7, 1.5] σ_xy
    (the analysis leaves out the loop's 2–3 tick pipeline delay), and max |e_xy| of the noisy run stays
    below the noise-free run's max plus 4 σ_xy (for a 2-D Gaussian, P(|e| > 4σ_xy) = e⁻¹⁶ per
    independent sample, and the window holds ~100 of them).
    """
    sigma_xy, _ = _noise_gain()
    assert 0.02 < sigma_xy < 0.06  # the figure the docstring quotes
    clean_metrics, clean = paper_run
    metrics, acc = _run(SCENARIOS / "paper-noisy.toml")
    t = np.array(acc.series["t"])
    d = np.array(acc.series["e"]) - np.array(clean.series["e"])
    w = t >= 600.0
    rms = math.sqrt(float(np.mean(d[w, 0] ** 2 + d[w, 1] ** 2)))
    assert 0.7 * sigma_xy <= rms <= 1.5 * sigma_xy, f"rms {rms:.4f} m against σ_xy {sigma_xy:.4f} m"
    bound = clean_metrics["max_error_xy_m"] + 4.0 * sigma_xy
    assert metrics["max_error_xy_m"] <= bound
    assert metrics["rms_error_xy_m"] <= clean_metrics["rms_error_xy_m"] + 1.5 * sigma_xy
    assert metrics["max_error_xy_m"] > clean_metrics["max_error_xy_m"]  # the noise does show


def test_paper_noisy_seed_fixes_the_run() -> None:
    m1, _ = _run(SCENARIOS / "paper-noisy.toml", duration_s=30.0)
    m2, _ = _run(SCENARIOS / "paper-noisy.toml", duration_s=30.0)
    m3, _ = _run(SCENARIOS / "paper-noisy.toml", duration_s=30.0, seed=2)
    assert m1["seed"] == 1 and m3["seed"] == 2
    assert m1["state_digest"] == m2["state_digest"]
    assert m1["state_digest"] != m3["state_digest"]
    assert len(m1["state_digest"]) == 64 and int(m1["state_digest"], 16) >= 0


# ============================================================================== sync vs tracking
CURRENT = "[environment]\ncurrent_speed = 0.5\ncurrent_dir_deg = 100.0\n"


@pytest.mark.timeout(120)
@pytest.mark.slow
def test_sync_beats_tracking_when_a_current_sets_the_main_ship_off_its_plan(tmp_path: Path) -> None:
    """The paper's argument. Under way the main ship's autopilot steers heading and speed only, so a
    0.5 m/s current 55° off the bow sets it off its planned track at about the current's cross
    component (~0.4 m/s). Tracking the plan plus the offset then leaves the supply ship further behind
    every second; synchronizing with the main ship as it really moves keeps the relative error at the
    steady offset the current's force makes against K_p (neither law has integral action). In calm
    water both are within half a metre."""
    res = {}
    for env, extra in (("calm", ""), ("current", CURRENT)):
        for law in ("sync", "tracking"):
            p = _derived(tmp_path, "transit", f"transit-{env}-{law}", f'[controller]\nlaw = "{law}"\n{extra}')
            res[env, law], _ = _run(p, duration_s=600.0)
    assert res["calm", "sync"]["max_error_xy_m"] < 0.5 and res["calm", "tracking"]["max_error_xy_m"] < 0.5
    sync, track = res["current", "sync"], res["current", "tracking"]
    assert sync["max_error_xy_m"] < 20.0
    assert track["max_error_xy_m"] > 5.0 * sync["max_error_xy_m"]
    assert track["rms_error_xy_m"] > 5.0 * sync["rms_error_xy_m"]


@pytest.mark.timeout(120)
@pytest.mark.slow
def test_sync_steady_offset_in_a_current_is_the_observer_equilibrium(tmp_path: Path) -> None:
    """Why the sync law sits ~10 m off station in the station-keeping current (and law (2) only ~7 m).

    With e constant (main ship on DP, current constant, no noise) the observers (7)–(10) cannot reach
    zero error: their model is the undisturbed loop, in which a constant e is no equilibrium. They settle
    at ê̇ = −L₁ẽ, η̂̇_s = −L₁η̃_s with M⁻¹K_p e = [L₂ + M⁻¹K_p + M⁻¹(D + K_d)L₁]ẽ and
    L₂η̃_s = M⁻¹[(D + K_d)ê̇ + K_p e] (C_η drops out, second order in these small rates), and law (6),
    τ = D(η̂̇_s − ê̇) − K_d ê̇ − K_p e, balances the current force on a ship at rest over ground. Solving that
    for e here and running the loop give the same offset."""
    from scipy.optimize import fsolve
    from shipsync.ship.vessel import J

    g = Gains.pole_placement(V, 0.05, 0.3)
    Kp, Kd, L1, L2 = (np.diag(x) for x in (g.Kp, g.Kd, g.L1, g.L2))
    psi_st = math.radians(30.0)
    vc = 0.5 * np.array([math.cos(math.radians(100.0)), math.sin(math.radians(100.0)), 0.0])

    def residual(e: np.ndarray) -> np.ndarray:
        psi = psi_st + e[2]
        nu_r = -J(psi).T @ vc
        force = -J(psi) @ (V.D_np @ nu_r + V.C_np(nu_r) @ nu_r)
        Mi, D = np.linalg.inv(V.M_eta_np(psi)), V.D_eta_np(psi)
        et = np.linalg.solve(L2 + Mi @ Kp + Mi @ (D + Kd) @ L1, Mi @ Kp @ e)
        edh = -L1 @ et
        pt = np.linalg.solve(L2, Mi @ ((D + Kd) @ edh + Kp @ e))
        return force + D @ (-L1 @ (pt - et)) - Kd @ edh - Kp @ e

    e = fsolve(residual, np.zeros(3), xtol=1e-12)
    p = _derived(tmp_path, "station-keeping", "sk-current",
                 "duration_s = 1500.0\n[sensor]\nsigma_pos_m = 0.0\nsigma_psi_deg = 0.0\n"
                 "[environment]\nbias_sigma = [0.0, 0.0, 0.0]\n")
    sc = load_scenario(p)
    assert sc.environment.current_speed == 0.5 and sc.environment.current_dir == math.radians(100.0)
    metrics, _ = _run(p)
    assert math.hypot(e[0], e[1]) > 9.0
    assert metrics["final_error_xy_m"] == pytest.approx(math.hypot(e[0], e[1]), rel=1e-3)
    assert metrics["final_error_psi_deg"] == pytest.approx(abs(math.degrees(e[2])), rel=1e-3)


if __name__ == "__main__":  # pragma: no cover - print the noise figure quoted above
    print(_noise_gain(), file=sys.stderr)


@pytest.mark.parametrize(("text", "where", "why"), [
    ('duration_s = 1e9\n', "duration_s", "1e+10 ticks: a run may have at most 1e+08"),
    ('duration_s = 100\n[rates]\ntick_hz = 1e6\nsensor_hz = 10\n', "rates.tick_hz", "must be > 0 and ≤ 10000"),
    ('duration_s = 100\n[rates]\nhealth_hz = 20000\n', "rates.health_hz", "must be > 0 and ≤ 10000"),
    ('duration_s = 1\n' + '[[main.plan]]\nt = 0\nspeed = 1\nheading_deg = 0\n' * 10_001, "main.plan",
     "10001 points: at most 10000"),
    ('duration_s = 1\n' + '[[faults]]\nkind = "drop"\np = 0.1\n' * 1_001, "faults", "1001 tables: at most 1000"),
    ('duration_s = 1\n[[faults]]\nkind = "drop"\np = 0.1\nkey = "' + "m" * 300 + '"\n', "faults[0].key",
     "at most 256 characters"),
])
def test_bounds_are_one_line_errors(tmp_path: Path, text: str, where: str, why: str) -> None:
    with pytest.raises(ScenarioError) as err:
        load_scenario(_write(tmp_path, "bounds", 'name = "b"\n' + text))
    assert err.value.key == where and why in err.value.reason and "\n" not in str(err.value)
    assert len(str(err.value)) < 400  # a huge value is not echoed back whole


def test_a_huge_file_is_refused_before_it_is_parsed(tmp_path: Path) -> None:
    f = tmp_path / "huge.toml"
    f.write_text('name = "x"\nduration_s = 1\n# ' + "x" * (1 << 20) + "\n")
    with pytest.raises(ScenarioError, match="a scenario file may have at most 1048576"):
        load_scenario(f)


def test_duration_override_is_bounded_too() -> None:
    with pytest.raises(ScenarioError, match=r"--duration: 1e\+12 s at 10 Hz"):
        load_scenario("paper").with_overrides(duration_s=1e12)


def test_a_long_fault_string_is_refused_without_compiling_it() -> None:
    from shipsync.config.faults import parse_fault

    with pytest.raises(ScenarioError, match="1009 characters: at most 1000"):
        parse_fault("drop,p=0.1" + ",x=1" * 249 + "," + "k" * 2)
