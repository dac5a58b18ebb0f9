"""The Foxglove display channels (:mod:`shipsync.log.foxglove`): frames and hulls for Foxglove's 3D panel.

Read back with the mcap library and the schemas embedded in the file (mcap-protobuf-support), and with the
official ``foxglove_schemas_protobuf`` classes, then checked against the ships' recorded true states: the
transform of every tick is the state's pose under the documented mapping (NED world, body x forward /
y starboard / z down, ``enu → world`` to show it upright), and a point of the hull lands where the ship
math puts it. Both writers: ``shipsync sim`` in process and the logger of a real ``up --clock lockstep``.
"""

from __future__ import annotations

import math
import subprocess
import sys
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

import pytest
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from shipsync.config.scenario import load_scenario
from shipsync.engine.sim import run_scenario
from shipsync.log import foxglove as fx
from shipsync.log import mcaplog
from shipsync.services.replay import Selection, play
from shipsync.ship.hull import PAPER_HULL, Hull
from shipsync.ship.vessel import PRESETS

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
PAPER = REPO / "shared" / "scenarios" / "paper.toml"
SHIPS = ("main", "supply")

Vec = tuple[float, float, float]
Quat = tuple[float, float, float, float]


def _rotate(q: Quat, v: Vec) -> Vec:
    """v rotated by the unit quaternion q = (x, y, z, w): v + 2w (u × v) + 2 u × (u × v)."""
    x, y, z, w = q

    def cross(a: Vec, b: Vec) -> Vec:
        return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])

    u = (x, y, z)
    t = cross(u, v)
    tt = cross(u, t)
    return (v[0] + 2 * (w * t[0] + tt[0]), v[1] + 2 * (w * t[1] + tt[1]), v[2] + 2 * (w * t[2] + tt[2]))


def _apply(tf: Any, p: Vec) -> Vec:
    """A point of the child frame in the parent frame: R p + t (the transform is the child's pose)."""
    r = tf.rotation
    v = _rotate((r.x, r.y, r.z, r.w), p)
    return (v[0] + tf.translation.x, v[1] + tf.translation.y, v[2] + tf.translation.z)


def _read(path: Path) -> dict[str, list[tuple[int, Any]]]:
    """Per topic, (log_time, message) in log-time order, decoded with the schemas embedded in the file."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    out: dict[str, list[tuple[int, Any]]] = defaultdict(list)
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _s, ch, m, proto in reader.iter_decoded_messages(log_time_order=True):
            out[ch.topic].append((m.log_time, proto))
    return out


def _raw(path: Path, topic: str) -> list[tuple[int, int, bytes]]:
    from mcap.reader import make_reader

    with path.open("rb") as f:
        return [(m.log_time, m.sequence, m.data)
                for _s, ch, m in make_reader(f, validate_crcs=True).iter_messages(log_time_order=True)
                if ch.topic == topic]


def _check_against_states(path: Path, run_id: str, *, tf_hz: float = fx.TF_HZ, dt: float = 0.1) -> int:
    """Every display message of a recording against its true states; returns the transforms checked."""
    by = _read(path)
    states = {ship: {lt: st for lt, st in by[f"shipsync/{run_id}/state/{ship}"]} for ship in SHIPS}
    period = round(1e9 / tf_hz)
    tfs = by[fx.TF_TOPIC]
    enu = [(lt, tf) for lt, tf in tfs if tf.child_frame_id == fx.WORLD]
    scenes = by[fx.SCENE_TOPIC]
    # enu → world with every scene, both at the scene periods' first states
    assert [lt for lt, _ in enu] == [lt for lt, _ in scenes] == sorted({lt for lt, _ in scenes})
    assert scenes[0][0] == min(states["main"])
    assert all(lt % round(fx.SCENE_PERIOD_S * 1e9) == 0 for lt, _ in scenes)
    _lt, e = enu[0]
    assert e.parent_frame_id == fx.ENU
    # the mapping: north → +y, east → +x, down → −z
    for ned, want in (((1.0, 0.0, 0.0), (0.0, 1.0, 0.0)), ((0.0, 1.0, 0.0), (1.0, 0.0, 0.0)),
                      ((0.0, 0.0, 1.0), (0.0, 0.0, -1.0))):
        assert _apply(e, ned) == pytest.approx(want, abs=1e-15)
    n = 0
    for ship in SHIPS:
        mine = [(lt, tf) for lt, tf in tfs if tf.child_frame_id == ship]
        # decimated: the states on the 1/tf_hz grid, none other
        want_times = sorted(lt for lt in states[ship] if lt % period == 0)
        assert [lt for lt, _ in mine] == want_times
        if period <= round(dt * 1e9):  # as fast as the ticks: every state
            assert len(want_times) == len(states[ship])
        else:
            assert 0 < len(want_times) < len(states[ship])
        for lt, tf in mine:
            st = states[ship][lt]
            N, E, psi = st.eta.x, st.eta.y, st.eta.yaw
            assert tf.timestamp.seconds * 1_000_000_000 + tf.timestamp.nanos == lt == round(st.stamp * 1e9)
            assert tf.parent_frame_id == fx.WORLD
            # world → ship is the state's pose: (N, E, 0), ψ about world's z (down); exactly its bits
            assert (tf.translation.x, tf.translation.y, tf.translation.z) == (N, E, 0.0)
            assert (tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w) == \
                (0.0, 0.0, math.sin(psi / 2), math.cos(psi / 2))
            # shown in enu: the ship at (E, N), its bow 38.1 m ahead along (sin ψ, cos ψ), starboard to the
            # right of the bow, the keel below the waterline
            for body, want in (((0.0, 0.0, 0.0), (E, N, 0.0)),
                               ((38.1, 0.0, 0.0), (E + 38.1 * math.sin(psi), N + 38.1 * math.cos(psi), 0.0)),
                               ((0.0, 9.0, 0.0), (E + 9.0 * math.cos(psi), N - 9.0 * math.sin(psi), 0.0)),
                               ((0.0, 0.0, 6.0), (E, N, -6.0))):
                assert _apply(e, _apply(tf, body)) == pytest.approx(want, abs=1e-9)
            n += 1
    sc = load_scenario(PAPER)
    for lt, upd in scenes:
        assert [en.frame_id for en in upd.entities] == list(SHIPS)
        for en in upd.entities:
            assert en.timestamp.seconds * 1_000_000_000 + en.timestamp.nanos == lt
            assert en.id == f"hull/{en.frame_id}" and en.frame_locked
            assert (en.lifetime.seconds, en.lifetime.nanos) == (0, 0)  # until replaced
            (tri,) = en.triangles
            xs, ys, zs = ([p.x for p in tri.points], [p.y for p in tri.points], [p.z for p in tri.points])
            length = PRESETS[sc.ship(en.frame_id).vessel].L
            assert (min(xs), max(xs)) == pytest.approx((-length / 2, length / 2))
            assert (min(ys), max(ys)) == pytest.approx((-PAPER_HULL.B / 2, PAPER_HULL.B / 2))
            assert (min(zs), max(zs)) == (0.0, PAPER_HULL.T)
            assert len(tri.indices) % 3 == 0 and max(tri.indices) == len(tri.points) - 1
            assert [t.text for t in en.texts] == [en.frame_id]
    return n


# --------------------------------------------------------------------------------------------
# encoding
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("ns, eta", [
    (0, (0.0, 0.0, 0.0)), (100_000_000, (1.5, -2.25, 0.3)), (1_234_500_000_000, (-1e4, 3e3, -3.0)),
    (1_000_000_000, (7.0, 8.0, math.pi)), (999_999_999, (1e-300, -0.0, -math.pi / 2)),
])
def test_a_hand_encoded_transform_decodes_as_the_official_class_builds_it(ns: int, eta: Vec) -> None:
    got = FrameTransform.FromString(fx.ship_transform(ns, "supply", eta))
    want = FrameTransform(parent_frame_id="world", child_frame_id="supply")
    want.timestamp.seconds, want.timestamp.nanos = divmod(ns, 1_000_000_000)
    want.translation.x, want.translation.y = eta[0], eta[1]
    want.rotation.z, want.rotation.w = math.sin(eta[2] / 2), math.cos(eta[2] / 2)
    assert got == want
    assert FrameTransform.FromString(fx.enu_transform(ns)).rotation.x == math.sqrt(0.5)


def test_the_scene_bytes_are_the_official_message_with_its_timestamps() -> None:
    d = fx.Display()
    for ns in (0, 10_000_000_000, 1_234_567_891_011):
        assert fx.scene_update(ns, d) == fx.scene_message(ns, d).SerializeToString()
        upd = SceneUpdate.FromString(fx.scene_update(ns, d))
        assert {e.timestamp.seconds * 1_000_000_000 + e.timestamp.nanos for e in upd.entities} == {ns}


@pytest.mark.parametrize("hull", [PAPER_HULL, Hull(L=120.0, B=22.0, T=8.0)])
def test_the_hull_mesh_is_closed_and_faces_outward(hull: Hull) -> None:
    pts, idx = fx.hull_mesh(hull)
    tris = [tuple(idx[i:i + 3]) for i in range(0, len(idx), 3)]
    # closed and consistently wound: every directed edge once, its reverse once
    edges = Counter((t[i], t[(i + 1) % 3]) for t in tris for i in range(3))
    assert all(n == 1 and edges[(b, a)] == 1 for (a, b), n in edges.items())
    centre = (0.0, 0.0, hull.T / 2)  # inside: the waterline is convex and symmetric about x
    for a, b, cc in tris:
        pa, pb, pc = pts[a], pts[b], pts[cc]
        u = [pb[k] - pa[k] for k in range(3)]
        v = [pc[k] - pa[k] for k in range(3)]
        normal = (u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0])
        mid = [(pa[k] + pb[k] + pc[k]) / 3 - centre[k] for k in range(3)]
        assert sum(normal[k] * mid[k] for k in range(3)) > 0
    xs = [p[0] for p in pts]
    assert (min(xs), max(xs)) == pytest.approx((-hull.L / 2, hull.L / 2))
    assert max(abs(p[1]) for p in pts) == pytest.approx(hull.B / 2)


# --------------------------------------------------------------------------------------------
# what shipsync sim writes
# --------------------------------------------------------------------------------------------

def _sim(out: Path, duration: float = 25.0, hz: float | None = None) -> Path:
    sc = load_scenario(PAPER).with_overrides(duration_s=duration)
    out.mkdir(parents=True, exist_ok=True)
    run_scenario(sc, out, foxglove_hz=hz)
    return out / "run.mcap"


@pytest.mark.timeout(60)
def test_sim_transforms_and_hulls_are_the_true_states_mapped(tmp_path: Path) -> None:
    path = _sim(tmp_path / "on")
    assert _check_against_states(path, "sim") == 2 * 251  # every tick of both ships (10 Hz scenario)
    with mcaplog.open_recording(path) as rec:
        assert rec.run["foxglove_tf_hz"] == "10"
        shown = {ch.suffix: ch for ch in rec.channels.values() if not ch.bus}
        assert {s: (ch.kind, ch.schema_name, ch.count) for s, ch in shown.items()} == {
            fx.TF_TOPIC: (fx.TRANSFORM_KIND, fx.TRANSFORM_KIND, 2 * 251 + 3),
            fx.SCENE_TOPIC: (fx.SCENE_KIND, fx.SCENE_KIND, 3)}


@pytest.mark.timeout(60)
def test_a_lower_rate_takes_the_states_on_its_grid(tmp_path: Path) -> None:
    assert _check_against_states(_sim(tmp_path / "r2", 12.0, 2.0), "sim", tf_hz=2.0) == 2 * 25


@pytest.mark.timeout(60)
def test_the_bus_channels_are_the_same_with_or_without_the_display(tmp_path: Path) -> None:
    """The display adds two channels and nothing else: every bus message, log time and sequence as without
    it; readers that select by predicate (replay, the viewer) and the audit never see them."""
    on, off = _sim(tmp_path / "on", 12.0), _sim(tmp_path / "off", 12.0, 0.0)

    def bus(path: Path) -> dict[str, list[tuple[int, int, Any]]]:
        """(log time, sequence, message) per topic; the wall-clock ``origin_ns`` (differs run to run) cleared."""
        from mcap.reader import make_reader
        from mcap_protobuf.decoder import DecoderFactory

        out: dict[str, list[tuple[int, int, Any]]] = defaultdict(list)
        with path.open("rb") as f:
            for _s, ch, m, proto in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
                    log_time_order=True):
                if "origin_ns" in proto.DESCRIPTOR.fields_by_name:
                    proto.ClearField("origin_ns")
                out[ch.topic].append((m.log_time, m.sequence, proto.SerializeToString(deterministic=True)))
        return out

    a, b = bus(on), bus(off)
    assert set(a) - set(b) == {fx.TF_TOPIC, fx.SCENE_TOPIC} and set(b) <= set(a)
    assert {t: a[t] for t in b} == b
    with mcaplog.open_recording(on) as rec, mcaplog.open_recording(off) as rec0:
        assert "foxglove_tf_hz" not in rec0.run
        assert {m.suffix for m in rec.messages()} == {m.suffix for m in rec0.messages()}
        assert sum(1 for _ in rec.messages(suffixes=lambda s: True)) == rec0.message_count
        assert set(rec.audit() or {}) == set(rec0.audit() or {})
        assert rec.audit_status()["received"] == rec0.audit_status()["received"]
        assert len(list(rec.messages(suffixes=[fx.TF_TOPIC]))) == 2 * 121 + 2  # when named, they are read
        put: list[int] = []
        play(rec, lambda cid, _seq, _data: put.append(cid), rate=0, selection=Selection())
        assert len(put) == rec0.message_count and all(rec.channels[cid].bus for cid in put)


@pytest.mark.timeout(60)
def test_a_salvaged_recording_keeps_the_display_out_of_its_audit(tmp_path: Path) -> None:
    path = _sim(tmp_path / "on", 12.0)
    fixed = tmp_path / "fixed.mcap"
    rep = mcaplog.recover_file(path, fixed)
    assert rep.per_channel[fx.TF_TOPIC] == 2 * 121 + 2
    assert _raw(fixed, fx.TF_TOPIC) == _raw(path, fx.TF_TOPIC)
    with mcaplog.open_recording(path) as a, mcaplog.open_recording(fixed) as b:
        assert b.audit() == a.audit()
        assert (b.audit_status()["received"], b.audit_status()["undecodable"]) == \
            (a.audit_status()["received"], "0")


@pytest.mark.timeout(60)
def test_a_faulted_sim_shows_what_reached_the_wire(tmp_path: Path) -> None:
    """With faults the sim records through :meth:`RunWriter.record` (the logger's path): the transforms
    follow the states that reached the wire."""
    from shipsync.engine.faults import parse_fault

    sc = load_scenario(PAPER).with_overrides(duration_s=12.0)
    out = tmp_path / "f"
    out.mkdir()
    run_scenario(sc, out, faults=[parse_fault("drop,key=state/supply,p=0.3")])
    by = _read(out / "run.mcap")
    got = [lt for lt, tf in by[fx.TF_TOPIC] if tf.child_frame_id == "supply"]
    assert got == [lt for lt, _ in by["shipsync/sim/state/supply"]] and 0 < len(got) < 121
    _check_against_states(out / "run.mcap", "sim")


# --------------------------------------------------------------------------------------------
# what the logger of a real run writes
# --------------------------------------------------------------------------------------------

@pytest.mark.slow
@pytest.mark.timeout(180)
def test_the_logger_of_a_lockstep_run_writes_the_same_display(tmp_path: Path) -> None:
    """``shipsync up --clock lockstep``: the logger's transforms and hulls are its recorded states mapped,
    and the very bytes, at the very log times, that ``shipsync sim`` writes for the same run."""
    out = tmp_path / "up"
    p = subprocess.run([str(BIN / "shipsync"), "up", str(PAPER), "--clock", "lockstep", "--duration", "3",
                        "--out", str(out), "--viewer", "none"], capture_output=True, text=True, timeout=150)
    assert p.returncode == 0, p.stderr[-2000:]
    with mcaplog.open_recording(out / "run.mcap") as rec:
        run_id = rec.run_id
        assert rec.run["writer"] == "shipsync-logger" and rec.run["foxglove_tf_hz"] == "10"
    assert _check_against_states(out / "run.mcap", run_id) == 2 * 31
    sim = _sim(tmp_path / "sim", 3.0)
    for topic in (fx.TF_TOPIC, fx.SCENE_TOPIC):
        assert sorted(_raw(out / "run.mcap", topic)) == sorted(_raw(sim, topic))


@pytest.mark.parametrize("value", ["-1", "0.001", "nan", "fast"])
def test_a_bad_rate_is_a_usage_error(value: str, capsys: pytest.CaptureFixture[str]) -> None:
    from shipsync.services.cli import main as cli

    with pytest.raises(SystemExit) as exc:
        cli(["sim", "paper", "--foxglove-hz", value])
    assert exc.value.code == 2 and "--foxglove-hz" in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_up_passes_the_rate_to_its_logger(tmp_path: Path) -> None:
    """``up --foxglove-hz 0``: the logger writes no display channels (and the bus channels as ever)."""
    out = tmp_path / "up"
    p = subprocess.run([str(BIN / "shipsync"), "up", str(PAPER), "--clock", "lockstep", "--duration", "1",
                        "--out", str(out), "--viewer", "none", "--foxglove-hz", "0"],
                       capture_output=True, text=True, timeout=150)
    assert p.returncode == 0, p.stderr[-2000:]
    with mcaplog.open_recording(out / "run.mcap") as rec:
        assert "foxglove_tf_hz" not in rec.run
        assert all(ch.bus for ch in rec.channels.values())
        assert {"state/main", "state/supply", "pose/main"} <= {ch.suffix for ch in rec.channels.values()}
