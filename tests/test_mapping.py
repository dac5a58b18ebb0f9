"""The message → Rerun mapping shared by the live bridge and the recording view (no rerun needed)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from shipsync.ship.offset import Offset
from shipsync.viewer.mapping import HULL_LENGTH_M, Mapper, Station, hull_outline, statics, wanted, wrap
from shipsync.wire.contract import Estimate, FaultEvent, Health, Mode, ShipState

pytestmark = pytest.mark.timeout(60)

BODY = Offset(frame="body", r=(-10.0, 50.0, math.radians(5.0)), approach_from=(-200.0, 60.0),
              approach_start=5.0, approach_duration=20.0)


def _states(n: int, dt: float = 0.1) -> list[tuple[str, object]]:
    """A turning main ship and a supply ship converging on its station; estimates that lag the truth."""
    out: list[tuple[str, object]] = []
    st = Station(BODY)
    for k in range(n):
        t = k * dt
        eta_m = (3.0 * t, 0.4 * t * t, 0.02 * t)
        station = st.of_main(np.array([t]), np.array([eta_m]))[0]
        eta_s = (station[0] - 20 * math.exp(-t), station[1] + 5 * math.exp(-t), station[2] + 0.1 * math.exp(-t))
        out.append(("state/main", ShipState(t, "plant-main", k + 1, "main", eta_m, (3.0, 0.0, 0.02))))
        out.append(("state/supply", ShipState(t, "plant-supply", k + 1, "supply", eta_s, (3.0, 0.0, 0.02))))
        if k:
            e = tuple(a - b for a, b in zip(eta_s, station, strict=True))
            eta_s_hat = tuple(v + 0.5 for v in eta_s)
            e_hat = tuple(0.9 * v for v in e)
            eta_m_hat = tuple(a - b for a, b in zip(eta_s_hat, e_hat, strict=True))
            out.append(("est", Estimate(t, "observer", k, e, eta_s, e_hat, (0.0, 0.0, 0.0), eta_s_hat,
                                        (3.0, 0.0, 0.0), eta_m_hat, (3.0, 0.8 * t, 0.02), (0.0, 0.8, 0.0))))
        if k % 10 == 0:
            out.append(("health/observer", Health(t, "observer", k // 10 + 1, "observer", rate_hz=10.0)))
    return out


def _rows_by_path(rows: list) -> dict[str, tuple[np.ndarray, dict]]:
    """Concatenate rows per entity path, sorted by time."""
    acc: dict[str, list] = {}
    for r in rows:
        acc.setdefault(r.path, []).append(r)
    out = {}
    for path, rs in acc.items():
        t = np.concatenate([r.t for r in rs])
        order = np.argsort(t, kind="stable")
        fields = {}
        for name in rs[0].fields:
            vals = [np.asarray(r.fields[name]) for r in rs]
            fields[name] = np.concatenate(vals)[order]
        out[path] = (t[order], fields)
    return out


def test_hull_is_to_scale_and_closed() -> None:
    h = hull_outline()
    assert h[:, 0].max() - h[:, 0].min() == pytest.approx(HULL_LENGTH_M)
    assert np.allclose(h[0], h[-1])
    assert h[:, 0].argmax() not in (0, len(h) - 1)  # the bow is a point ahead, not a corner of a box


def test_station_inverse_recovers_the_main_ship_pose() -> None:
    st = Station(BODY)
    t = np.array([0.0, 7.0, 15.0, 40.0])
    eta_m = np.array([[0.0, 0.0, 0.0], [10.0, -3.0, 0.7], [50.0, 20.0, -2.5], [-1.0, 2.0, 3.1]])
    station = st.of_main(t, eta_m)
    for ti, em, s in zip(t, eta_m, station, strict=True):
        assert s == pytest.approx(BODY.station(float(ti), tuple(em)))
    assert st.main_of(t, station) == pytest.approx(eta_m)


def test_one_message_at_a_time_equals_all_at_once() -> None:
    """The live bridge feeds messages one by one (or in small batches), the view all of a key at once:
    the rows that come out are the same."""
    msgs = _states(60)
    live = Mapper(Station(BODY))
    rows_live = [r for suffix, m in msgs for r in live.add(suffix, [m])]
    batch = Mapper(Station(BODY))
    by_key: dict[str, list] = {}
    for suffix, m in msgs:
        by_key.setdefault(suffix, []).append(m)
    rows_batch = [r for suffix in ("est", "state/supply", "health/observer", "state/main")
                  for r in batch.add(suffix, by_key[suffix])]
    a, b = _rows_by_path(rows_live), _rows_by_path(rows_batch)
    assert set(a) == set(b)
    for path in a:
        assert np.array_equal(a[path][0], b[path][0]), path
        for name in a[path][1]:
            assert np.allclose(a[path][1][name], b[path][1][name]), (path, name)
    # everything joinable was joined: one sync error row per tick, one observer error row per estimate
    assert len(a["/errors/e"][0]) == 60
    assert len(a["/observer/errors/eta_m"][0]) == 59


def test_true_errors_and_observer_errors() -> None:
    m = Mapper(Station(BODY))
    out = []
    msgs = _states(30)
    for suffix, msg in msgs:
        out += m.add(suffix, [msg])
    rows = _rows_by_path(out)
    t, f = rows["/errors/e"]  # x [m], y [m], ψ [deg]
    assert f["scalars"][:, 0] == pytest.approx(-20 * np.exp(-t))
    assert f["scalars"][:, 1] == pytest.approx(5 * np.exp(-t))
    assert f["scalars"][:, 2] == pytest.approx(np.degrees(0.1 * np.exp(-t)))
    t, f = rows["/observer/errors/eta_s"]
    assert f["scalars"] == pytest.approx(np.full((len(t), 3), -0.5) * [1, 1, math.degrees(1)])  # η_s − η̂_s
    t, f = rows["/observer/errors/e"]
    assert f["scalars"][:, 0] == pytest.approx(-2 * np.exp(-t))   # e − ê = 0.1 e
    # the ghost hull is the main ship pose whose station (by the scenario's own offset) is η̂_m
    t, f = rows["/world/main/estimate"]
    est = [msg for suffix, msg in msgs if suffix == "est"]
    for ti, tr, q, e in zip(t, f["translation"], f["quaternion"], est, strict=True):
        pose = (tr[0], tr[1], 2 * math.atan2(q[2], q[3]))
        assert BODY.station(float(ti), pose) == pytest.approx(e.eta_m_hat)


def test_true_station_velocity_and_acceleration() -> None:
    """Finite differences placed at interval midpoints: exact for a quadratic path, heading wrapped."""
    m = Mapper(Station(Offset(frame="earth", r=(0.0, 50.0, 0.0))))
    msgs = []
    for k in range(50):
        t = 0.1 * k
        psi = wrap(np.array([3.0 + 0.2 * t]))[0]  # crosses ±π
        msgs.append(ShipState(t, "plant-main", k + 1, "main", (1.0 * t + 0.05 * t * t, -2.0 * t, float(psi)),
                              (0.0, 0.0, 0.0)))
    rows = _rows_by_path(m.add("state/main", msgs[:20]) + m.add("state/main", msgs[20:21])
                         + m.add("state/main", msgs[21:]))
    t, f = rows["/observer/velocity/true"]
    assert np.allclose(t, 0.05 + 0.1 * np.arange(49))
    assert f["scalars"][:, 0] == pytest.approx(1.0 + 0.1 * t)
    assert f["scalars"][:, 1] == pytest.approx(-2.0)
    assert f["scalars"][:, 2] == pytest.approx(math.degrees(0.2))
    t, f = rows["/observer/acceleration/true"]
    assert len(t) == 48
    assert f["scalars"][:, 0] == pytest.approx(0.1)
    assert f["scalars"][:, 1:] == pytest.approx(0.0, abs=1e-9)


def test_sequence_gaps_become_drops() -> None:
    m = Mapper(None)
    # a gap of 2, a duplicate, a reordered one, a gap of 3, a restarted publisher, a gap of 1
    seqs = [1, 2, 3, 6, 7, 7, 5, *range(8, 250), 253, 1, 2, 4]
    rows = []
    for i, s in enumerate(seqs):
        rows += m.add("state/main", [ShipState(0.1 * i, "plant-main", s, "main", (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))])
    drops = _rows_by_path(rows)["/bus/drops/state/main"][1]["scalars"]
    assert list(drops) == [0.0, 2.0, 5.0, 6.0]


def test_modes_and_faults_are_events() -> None:
    m = Mapper(None)
    rows = m.add("mode", [Mode(0.0, "controller", 1, 0), Mode(1.0, "controller", 2, 0),
                          Mode(2.0, "controller", 3, 1, "stale est"), Mode(3.0, "controller", 4, 2)])
    rows += m.add("faults", [FaultEvent(2.5, "faults", 1, "meas/main", "drop", "p=0.3")])
    by = _rows_by_path(rows)
    # one lane per mode, each from the first mode message: "on" while in that mode
    assert list(by["/events/mode/synchronized"][0]) == [0.0, 2.0, 3.0]
    assert list(by["/events/mode/synchronized"][1]["state"]) == ["on", "off", "off"]
    assert list(by["/events/mode/degraded"][1]["state"]) == ["off", "on", "off"]
    assert list(by["/events/mode/breakaway"][1]["state"]) == ["off", "off", "on"]
    assert len(by["/errors/markers/mode"][0]) == 3
    texts = list(by["/events/log"][1]["text"])
    assert "mode synchronized → degraded: stale est" in texts
    assert "fault drop on meas/main: p=0.3" in texts


def test_without_a_scenario_no_station_is_invented() -> None:
    m = Mapper(None)
    rows = []
    for suffix, msg in _states(5):
        rows += m.add(suffix, [msg])
    paths = {r.path for r in rows}
    assert "/world/main/hull" in paths and "/errors/e_measured" in paths
    assert not any(p.startswith(("/world/station", "/observer/errors")) or p == "/errors/e" for p in paths)
    assert "/world/station" not in {s.path for s in m.statics()}


def test_unknown_keys_are_skipped() -> None:
    assert not wanted("pose/main") and not wanted("clock/tick") and wanted("state/main")
    m = Mapper(None)
    assert m.add("state/ghost", [ShipState(0.0, "x", 1, "ghost", (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))]) == []
    assert m.ignored == 1


def test_statics_name_every_series() -> None:
    by_path = {s.path: s for s in statics()}
    for path in ("/errors/e", "/errors/e_measured", "/observer/errors/eta_m", "/observer/velocity/true",
                 "/observer/acceleration/estimated", "/thrust/supply/commanded", "/thrust/main/saturated"):
        style = by_path[path]
        assert style.archetype == "SeriesLines"
        assert len(style.kwargs["names"]) == len(style.kwargs["colors"]) == 3, path
    assert by_path["/errors/e"].kwargs["names"] == ["e x [m]", "e y [m]", "e ψ [deg]"]
    assert {"/world/main/hull", "/world/supply/hull", "/world/station", "/events/mode/synchronized",
            "/events/mode/degraded", "/events/mode/breakaway"} <= set(by_path)
    # one label per place: the ghost estimate has none, the station's sits apart from the hulls'
    assert "labels" not in by_path["/world/main/estimate"].kwargs
    assert "labels" not in by_path["/world/station"].kwargs
    assert by_path["/world/station/label"].kwargs["positions"][0][0] < -0.5 * 76.2


def test_bus_rates_are_per_sim_second() -> None:
    """Health's rate_hz is per wall second (thousands of Hz in lockstep); the view shows messages
    received per sim second, from the received counts over the stamps."""
    m = Mapper(None)
    hs = [Health(float(t), "observer", t + 1, "observer", rate_hz=4000.0, received=30 * t) for t in range(4)]
    by = _rows_by_path(m.add("health/observer", hs[:2]) + m.add("health/observer", hs[2:]))
    t, f = by["/bus/health/rate_hz/observer"]
    assert list(t) == [1.0, 2.0, 3.0] and list(f["scalars"]) == [30.0, 30.0, 30.0]


def test_the_envelope_comes_with_the_scenario() -> None:
    from shipsync.config.scenario import load_scenario

    sc = load_scenario(Path(__file__).resolve().parents[1] / "shared" / "scenarios" / "paper.toml")
    by = {s.path: s for s in Mapper(Station.of(sc)).statics()}
    radii = [float(np.hypot(*strip[0])) for strip in by["/world/main/hull/envelope"].kwargs["strips"]]
    assert radii == pytest.approx([sc.safety.min_separation_m, sc.safety.breakaway_separation_m])
    assert "/world/main/hull/envelope" not in {s.path for s in Mapper(Station(sc.station_offset)).statics()}
