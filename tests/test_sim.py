"""``shipsync sim``: the real console script in a subprocess, its outputs read back independently;
with faults, against the in-process faulted run and against ``shipsync up --clock lockstep``.

``run.mcap`` is read with the ``mcap`` library's reader and decoded with ``mcap-protobuf-support`` from
the descriptor sets stored in the file (no shipsync code involved), and the run's ``state_digest`` is
recomputed from the recorded true states.
"""

from __future__ import annotations

import hashlib
import json
import math
import struct
import subprocess
from collections import defaultdict
from pathlib import Path
from typing import Any

import pytest

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parent.parent
SHIPSYNC = ROOT / ".venv" / "bin" / "shipsync"
PAPER = ROOT / "shared" / "scenarios" / "paper.toml"
KEYS = ("scenario", "seed", "duration_s", "steps", "wall_s", "realtime_factor", "final_error_xy_m",
        "final_error_psi_deg", "max_error_xy_m", "rms_error_xy_m", "min_separation_m",
        "final_observer_error_m", "state_digest", "breakaway_ordered_at_s", "breakaway_ordered_at_s_reason")
SUFFIXES = ("state/main", "state/supply", "pose/main", "pose/supply", "meas/main", "meas/supply", "est",
            "cmd/main", "cmd/supply", "mode", "safety")
DURATION = 60.0


def _strict_json(path: Path) -> dict[str, Any]:
    """``path`` parsed as strict JSON: NaN and Infinity are not JSON, whatever Python's parser accepts."""
    def refuse(name: str) -> Any:
        raise ValueError(f"{path}: {name} is not JSON")

    return json.loads(path.read_text(), parse_constant=refuse)


def _sim(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(SHIPSYNC), "sim", *args], capture_output=True, text=True, timeout=timeout,
                          cwd=ROOT)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The paper scenario cut to 60 s, its evaluation window moved to 30 s so the window metrics exist."""
    out = tmp_path_factory.mktemp("sim")
    sc = out.parent / f"{out.name}-paper-short.toml"  # beside the output folder: that holds the run alone
    sc.write_text(f'base = "{PAPER}"\n[evaluation]\nstart_s = 30.0\n', encoding="utf-8")
    r = _sim(str(sc), "--duration", str(DURATION), "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert "final_error_xy_m" in r.stdout  # the summary table
    return out


@pytest.mark.timeout(120)
def test_metrics_json_has_every_key(run_dir: Path) -> None:
    m = _strict_json(run_dir / "metrics.json")
    assert tuple(m) == KEYS
    assert m["scenario"] == "paper" and m["seed"] == 1
    assert m["duration_s"] == DURATION and m["steps"] == round(DURATION * 10) + 1
    assert m["wall_s"] > 0 and m["realtime_factor"] == pytest.approx(DURATION / m["wall_s"])
    for k in KEYS[4:KEYS.index("state_digest")]:
        assert isinstance(m[k], float) and math.isfinite(m[k]), k
    # no breakaway in a fault-free run: null, and why
    assert m["breakaway_ordered_at_s"] is None and m["breakaway_ordered_at_s_reason"]
    assert m["final_error_xy_m"] < 45.0  # 60 s in, it is on its way from 45 m off station
    assert m["final_error_xy_m"] <= m["rms_error_xy_m"] <= m["max_error_xy_m"]  # still converging
    assert len(m["state_digest"]) == 64 and int(m["state_digest"], 16) >= 0


@pytest.mark.timeout(120)
def test_report_png_is_a_real_png(run_dir: Path) -> None:
    data = (run_dir / "report.png").read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    # IHDR: width and height of a real figure
    assert data[12:16] == b"IHDR"
    w, h = struct.unpack(">II", data[16:24])
    assert w > 400 and h > 300
    import matplotlib.image

    img = matplotlib.image.imread(str(run_dir / "report.png"))
    assert img.shape[:2] == (h, w) and img.std() > 0.01  # not a blank canvas


def _read_mcap(path: Path) -> tuple[dict[str, Any], dict[str, list[Any]]]:
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    by_topic: dict[str, list[Any]] = defaultdict(list)
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None
        for _schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=True):
            by_topic[channel.topic].append((message.log_time, decoded))
    return {c.topic: c for c in summary.channels.values()}, by_topic


@pytest.mark.timeout(120)
def test_run_mcap_reads_back_independently(run_dir: Path) -> None:
    channels, by_topic = _read_mcap(run_dir / "run.mcap")
    topics = {f"shipsync/sim/{s}" for s in SUFFIXES}
    # one channel per key, and beside them the display channels for Foxglove (tests/test_foxglove.py)
    assert set(channels) == topics | {"/foxglove/tf", "/foxglove/scene"}
    assert len({c.id for c in channels.values()}) == len(channels)
    for s in SUFFIXES:
        assert by_topic[f"shipsync/sim/{s}"], s
    m = json.loads((run_dir / "metrics.json").read_text())
    states_m = by_topic["shipsync/sim/state/main"]
    states_s = by_topic["shipsync/sim/state/supply"]
    assert len(states_m) == len(states_s) == m["steps"]
    # log time is the simulated time of each state
    assert [t for t, _ in states_m] == [round(k * 0.1 * 1e9) for k in range(m["steps"])]
    # the digest, recomputed from the recorded true states (float64 survives protobuf exactly)
    h = hashlib.sha256()
    for (_, a), (_, b) in zip(states_m, states_s, strict=True):
        vals = [a.eta.x, a.eta.y, a.eta.yaw, a.nu.x, a.nu.y, a.nu.yaw,
                b.eta.x, b.eta.y, b.eta.yaw, b.nu.x, b.nu.y, b.nu.yaw]
        h.update(struct.pack("<12d", *vals))
    assert h.hexdigest() == m["state_digest"]
    # and the final error, from the last recorded states (earth-fixed offset (0, 50) in paper.toml)
    (_, a), (_, b) = states_m[-1], states_s[-1]
    assert math.hypot(b.eta.x - a.eta.x, b.eta.y - a.eta.y - 50.0) == pytest.approx(m["final_error_xy_m"])
    # poses are foxglove.PoseInFrame with the ship's yaw as a quaternion about z
    _, pose = by_topic["shipsync/sim/pose/supply"][-1]
    assert pose.frame_id == "world" and pose.pose.position.x == b.eta.x
    assert 2 * math.atan2(pose.pose.orientation.z, pose.pose.orientation.w) == pytest.approx(b.eta.yaw)


@pytest.mark.timeout(120)
def test_seed_override_and_no_outputs(tmp_path: Path) -> None:
    r = _sim(str(PAPER), "--duration", "5", "--seed", "7", "--out", str(tmp_path), "--no-mcap", "--no-report",
             "--quiet")
    assert r.returncode == 0, r.stderr
    assert r.stdout == ""
    m = _strict_json(tmp_path / "metrics.json")
    assert m["seed"] == 7 and m["steps"] == 51
    # 5 s never reach the paper's evaluation window (from 600 s): no figure rather than a fake 0, and why
    for k in ("max_error_xy_m", "rms_error_xy_m"):
        assert m[k] is None and "evaluation window" in m[f"{k}_reason"], k
    assert list(m).index("max_error_xy_m_reason") == list(m).index("max_error_xy_m") + 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["metrics.json"]


@pytest.mark.timeout(120)
@pytest.mark.parametrize(("args", "says"), [
    (("--duration", "-1"), "--duration -1.0: must be a positive number of seconds"),
    (("--duration", "nan"), "--duration nan: must be a positive number of seconds"),
    (("--seed", "-3"), "--seed -3: must be ≥ 0"),
    (("--bogus",), "unrecognized arguments: --bogus"),
    (("--duration", "soon"), "argument --duration: invalid float value: 'soon'"),
    (("--fault", "drop,key=meas/*,p=7"),
     "argument --fault: --fault: drop,key=meas/*,p=7.p: must be a probability in [0, 1] (got 7.0)"),
    (("--fault", "smash,key=est"), "argument --fault: --fault: smash,key=est.kind: must be one of outage, drop, "
                                   "burst, freeze, skew, corrupt, duplicate, conflict, forge, delay, reorder "
                                   "(got 'smash')"),
], ids=["negative-duration", "nan-duration", "negative-seed", "unknown-flag", "non-numeric-duration", "bad-fault",
        "unknown-fault-kind"])
def test_bad_arguments_are_one_error_line_exit_2(tmp_path: Path, args: tuple[str, ...], says: str) -> None:
    r = _sim(str(PAPER), *args, "--out", str(tmp_path / "o"))
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    # argparse puts its usage lines first; the error itself is one line
    assert lines[-1] == f"shipsync sim: error: {says}"
    assert sum("error" in line for line in lines) == 1
    assert not (tmp_path / "o" / "metrics.json").exists()


@pytest.mark.timeout(60)
def test_missing_scenario_argument_is_exit_2() -> None:
    r = _sim()
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip().splitlines()[-1] == "shipsync sim: error: the following arguments are required: scenario"


# --------------------------------------------------------------------------------------------
# metrics.json is strict JSON
# --------------------------------------------------------------------------------------------

@pytest.mark.timeout(60)
def test_metrics_json_has_null_and_a_reason_for_what_is_not_finite(tmp_path: Path) -> None:
    from shipsync.config.scenario import load_scenario
    from shipsync.engine.metrics import json_ready, write_metrics
    from shipsync.engine.sim import simulate

    sc = load_scenario(PAPER).with_overrides(duration_s=0.5)
    m, acc = simulate(sc, None, mcap=False)
    zero = acc.result(0.0)  # a run too short for the clock: an infinite real-time factor
    assert zero["realtime_factor"] == math.inf and math.isnan(zero["max_error_xy_m"])
    write_metrics(tmp_path / "metrics.json", zero)
    got = _strict_json(tmp_path / "metrics.json")
    assert got["realtime_factor"] is None and "wall time was 0 s" in got["realtime_factor_reason"]
    assert got["max_error_xy_m"] is None and "evaluation window" in got["max_error_xy_m_reason"]
    assert list(got)[list(got).index("realtime_factor") + 1] == "realtime_factor_reason"
    finite = {k: v for k, v in zero.items() if not (isinstance(v, float) and not math.isfinite(v))}
    assert {k: got[k] for k in finite} == finite  # the rest as it was
    # nested, and a metric nobody foresaw: a generic reason
    assert json_ready({"a": {"b": math.nan}, "c": [math.inf, 1.0]}) == {
        "a": {"b": None, "b_reason": "not a finite number (nan)"}, "c": [None, 1.0]}
    assert m["wall_s"] > 0 and math.isfinite(m["realtime_factor"])


# --------------------------------------------------------------------------------------------
# faults: the scenario's [[faults]] and --fault, on the engine's wire delivery
# --------------------------------------------------------------------------------------------

FAULTS_TOML = ROOT / "shared" / "scenarios" / "faults.toml"
FAULTED_S = 20.0
FAULT_ARGS = ("delay,key=est,delay_s=0.3,jitter_s=0.2", "corrupt,key=cmd/supply,p=0.2,mode=flip")


@pytest.fixture(scope="module")
def faulted(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """faults.toml with a [[faults]] table of its own (drops on the measurements) and two --fault."""
    out = tmp_path_factory.mktemp("faulted")
    (out / "faulty.toml").write_text(f'base = "{FAULTS_TOML}"\nname = "faulty"\n\n[[faults]]\nkind = "drop"\n'
                                     'key = "meas/*"\np = 0.3\nstart_s = 5.0\n', encoding="utf-8")
    r = _sim(str(out / "faulty.toml"), "--duration", str(FAULTED_S), "--out", str(out / "sim"), "--no-report",
             *(a for f in FAULT_ARGS for a in ("--fault", f)))
    assert r.returncode == 0, r.stderr
    return out


def _read_raw(path: Path) -> tuple[dict[str, int], dict[str, list[Any]]]:
    """Messages per key, and the decoded states and FaultEvents per key (corrupted commands stay bytes)."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    counts: dict[str, int] = defaultdict(int)
    decoded: dict[str, list[Any]] = defaultdict(list)
    factory, decoders = DecoderFactory(), {}
    with path.open("rb") as f:
        for schema, channel, message in make_reader(f, validate_crcs=True).iter_messages(log_time_order=True):
            if not channel.topic.startswith("shipsync/"):  # Foxglove's display channels: not the wire
                continue
            suffix = channel.topic.removeprefix("shipsync/sim/")
            counts[suffix] += 1
            if suffix.startswith(("faults/", "state/")):
                dec = decoders.get(channel.id) or decoders.setdefault(
                    channel.id, factory.decoder_for(channel.message_encoding, schema))
                decoded[suffix].append(dec(message.data))
    return dict(counts), decoded


@pytest.mark.timeout(120)
def test_sim_with_faults_records_the_wire_and_the_fault_events(faulted: Path) -> None:
    from shipsync.config.scenario import load_scenario
    from shipsync.engine.faults import parse_fault
    from shipsync.engine.sim import run_faulted

    sc = load_scenario(faulted / "faulty.toml").with_overrides(duration_s=FAULTED_S)
    ref = run_faulted(sc, [parse_fault(f) for f in FAULT_ARGS])
    m = _strict_json(faulted / "sim" / "metrics.json")
    assert m["state_digest"] == ref.metrics["state_digest"]  # shipsync sim and run_faulted: one engine
    counts, decoded = _read_raw(faulted / "sim" / "run.mcap")
    assert counts == ref.wire  # exactly what reached the wire, FaultEvents included
    steps = round(FAULTED_S / sc.dt) + 1
    assert counts["state/main"] == counts["state/supply"] == counts["cmd/supply"] == steps  # nothing lost there
    events = [ev for key, evs in decoded.items() if key.startswith("faults/") for ev in evs]
    assert {ev.kind for ev in events} == {"drop", "delay", "corrupt"}  # the [[faults]] table and both --fault
    for key, evs in decoded.items():
        if key.startswith("faults/"):
            assert all(f"faults/{ev.source}" == key for ev in evs)  # as the services put them
            assert [ev.seq for ev in evs] == list(range(1, len(evs) + 1))
    assert sorted((e.source, e.seq, e.key, e.kind, e.detail) for e in events) == sorted(
        (e.source, e.seq, e.key, e.kind, e.detail) for e in ref.events)
    for ship in ("main", "supply"):  # the sensors put from tick 1; every drop is one measurement less
        drops = sum(1 for e in events if e.kind == "drop" and e.key == f"meas/{ship}")
        assert drops > 0 and counts[f"meas/{ship}"] == steps - 1 - drops
    # every estimate is delayed, none lost: those due after the last tick are still held at the end
    delays = [float(e.detail.split()[3]) + e.stamp for e in events if e.kind == "delay"]
    assert len(delays) == counts["est"] + sum(1 for due in delays if due > FAULTED_S + 1e-9) > counts["est"]
    assert decoded["state/main"][-1].stamp == pytest.approx(FAULTED_S)
    # and shipsync info shows them
    r = subprocess.run([str(SHIPSYNC), "info", str(faulted / "sim" / "run.mcap"), "--json"], capture_output=True,
                       text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    info = {c["suffix"]: c for c in json.loads(r.stdout)["channels"]}
    for key, evs in decoded.items():
        if key.startswith("faults/"):
            assert info[key]["count"] == len(evs) and info[key]["kind"] == "FaultEvent"


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_sim_with_faults_equals_lockstep_over_real_processes(faulted: Path) -> None:
    """``shipsync up --clock lockstep`` with the same scenario and --fault strings: the same digest, and its
    logger recorded the very messages and FaultEvents ``shipsync sim`` wrote."""
    import os
    import signal

    out = faulted / "up"
    cmd = [str(SHIPSYNC), "up", str(faulted / "faulty.toml"), "--duration", str(FAULTED_S), "--clock", "lockstep",
           "--viewer", "none", "--out", str(out), *(a for f in FAULT_ARGS for a in ("--fault", f))]
    p = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, process_group=0)
    try:
        text, _ = p.communicate(timeout=200)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
    assert p.returncode == 0, text[-3000:]
    up = _strict_json(out / "metrics.json")
    sim = _strict_json(faulted / "sim" / "metrics.json")
    assert up["state_digest"] == sim["state_digest"]
    sim_counts, sim_dec = _read_raw(faulted / "sim" / "run.mcap")
    from benchmarks.fault_table import read_run

    rec = read_run(out / "run.mcap")
    data = ("state/", "pose/", "meas/", "est", "cmd/", "mode", "faults/")
    assert {k: n for k, n in rec["counts"].items() if k.startswith(data)} == {
        k: n for k, n in sim_counts.items() if k.startswith(data)}
    kinds: dict[str, int] = defaultdict(int)
    for key, evs in sim_dec.items():
        for ev in evs if key.startswith("faults/") else ():
            kinds[ev.kind] += 1
    assert rec["faults"] == kinds
