"""The MCAP layout (shipsync.log.mcaplog): written by our fast writer, checked by independent readers.

The mcap library's own readers (seeking and non-seeking, CRC validation on) and its protobuf decoder read
what :class:`RunWriter` writes; Rerun's own converter (the ``rerun`` binary of rerun-sdk) turns the
recorded ``foxglove.PoseInFrame`` messages into poses. The sequence audit is checked against a set model,
recovery against every truncation point of a real file.
"""

from __future__ import annotations

import random
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import NonSeekingReader, SeekingReader
from mcap_protobuf.decoder import DecoderFactory
from shipsync.log import mcaplog
from shipsync.wire import contract as c

RERUN = Path(sys.executable).with_name("rerun")


def _messages(n: int, *, seed: int = 1) -> list[tuple[str, str, bytes, int, int | None]]:
    """(suffix, kind, payload, time_ns, seq) for n ticks of several keys, like a run."""
    rng = random.Random(seed)
    out: list[tuple[str, str, bytes, int, int | None]] = []
    for k in range(1, n + 1):
        t = k * 0.1
        ns = round(t * 1e9)
        for ship in c.SHIPS:
            st_ = c.ShipState(t, f"plant-{ship}", k, ship, (rng.uniform(-500, 500), rng.uniform(-500, 500),
                                                              rng.uniform(-3, 3)), (2.5, 0.1, 0.01))
            out.append((f"state/{ship}", "ShipState", c.encode(st_), ns, k))
            out.append((f"pose/{ship}", c.POSE_KIND, c.pose_of(st_).SerializeToString(), ns, None))
        v = (rng.random(), rng.random(), rng.random())
        out.append(("est", "Estimate", c.encode(c.Estimate(t, "observer", k, v, v, v, v, v, v, v, v, v)), ns, k))
        out.append(("cmd/supply", "Command", c.encode(c.Command(t, "controller", k, "supply", v, v)), ns, k))
        if k % 10 == 0:
            out.append(("faults", "FaultEvent", c.encode(c.FaultEvent(t, "faults", k // 10, "meas/main", "drop")),
                        ns, k // 10))
    return out


def _write(path: Path, msgs: list[tuple[str, str, bytes, int, int | None]], **kw: object) -> None:
    with mcaplog.RunWriter(path, run_id="t1", scenario_text="name = 'x'\nseed = 7\n", scenario_name="x", seed=7,
                           scenario_path="shared/scenarios/x.toml", **kw) as w:  # type: ignore[arg-type]
        for suffix, kind, data, ns, seq in msgs:
            w.write(suffix, kind, data, log_time_ns=ns, publish_time_ns=ns, sequence=seq)


def _by_topic(msgs: list[tuple[str, str, bytes, int, int | None]]) -> dict[str, list[bytes]]:
    out: dict[str, list[bytes]] = {}
    for suffix, _k, data, _t, _s in msgs:
        out.setdefault(f"shipsync/t1/{suffix}", []).append(data)
    return out


def test_mcap_library_reads_every_message_byte_identical_with_crcs(tmp_path: Path) -> None:
    msgs = _messages(300)
    path = tmp_path / "run.mcap"
    _write(path, msgs, chunk_bytes=4096)  # many chunks
    want = _by_topic(msgs)
    # non-seeking: every record in file order, chunk CRCs and the data-section CRC validated
    with path.open("rb") as f:
        got: dict[str, list[bytes]] = {}
        for _s, ch, m in NonSeekingReader(f, validate_crcs=True).iter_messages(log_time_order=False):
            got.setdefault(ch.topic, []).append(m.data)
    assert got == want
    # seeking: through the summary and chunk indexes
    with path.open("rb") as f:
        r = SeekingReader(f, validate_crcs=True)
        summary = r.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == len(msgs)
        assert len(summary.chunk_indexes) > 10
        got = {}
        for _s, ch, m in r.iter_messages():
            got.setdefault(ch.topic, []).append(m.data)
        assert got == want
        schemas = {s.name: s.encoding for s in summary.schemas.values()}
        assert schemas == {"shipsync.ShipState": "protobuf", "foxglove.PoseInFrame": "protobuf",
                           "shipsync.Estimate": "protobuf", "shipsync.Command": "protobuf",
                           "shipsync.FaultEvent": "protobuf"}
        assert len(summary.schemas) == 5  # once per kind, not per channel
        assert all(ch.message_encoding == "protobuf" for ch in summary.channels.values())


def test_message_writer_records_what_write_records(tmp_path: Path) -> None:
    """``shipsync sim``'s closure path (:meth:`RunWriter.message_writer`, size-only chunk cuts plus
    ``tick``) and :meth:`RunWriter.write` give the same messages, log times, sequences and audit; the
    closure's publish time is the wall clock its caller read."""
    msgs = []
    for k in range(1, 400):
        t = k * 0.1
        for ship in c.SHIPS:
            st_ = c.ShipState(t, f"plant-{ship}", k, ship, (k * 1.5, -k * 0.5, 0.01 * k), (2.5, 0.1, 0.01))
            msgs += [(f"state/{ship}", "ShipState", st_, True), (f"pose/{ship}", c.POSE_KIND, c.pose_msg(st_), False)]
    a, b = tmp_path / "write.mcap", tmp_path / "closure.mcap"
    with mcaplog.RunWriter(a, run_id="t1", chunk_bytes=4096) as w:
        for suffix, kind, m, numbered in msgs:
            ns = round(m.stamp * 1e9)
            w.write(suffix, kind, c.encode(m), log_time_ns=ns, publish_time_ns=ns, sequence=m.seq if numbered else None)
        audit_a, received_a = w.audit(), w.received
    wall0 = time.time_ns()
    with mcaplog.RunWriter(b, run_id="t1", chunk_bytes=4096) as w:
        puts = {}
        for suffix, kind, m, numbered in msgs:
            if suffix not in puts:
                puts[suffix] = w.message_writer(suffix, kind, c.encoder_for(kind), numbered=numbered)
            puts[suffix](m, time.time_ns())
            w.tick()
        audit_b, received_b = w.audit(), w.received
    assert audit_a == audit_b and received_a == received_b == len(msgs)
    assert all(v["missing"] == 0 and v["count"] == 399 for v in audit_b.values())

    def read(path: Path) -> list[tuple[str, int, int, int, bytes]]:
        with path.open("rb") as f:
            r = SeekingReader(f, validate_crcs=True)
            return [(ch.topic, m.log_time, m.publish_time, m.sequence, m.data) for _s, ch, m in r.iter_messages()]

    got_a, got_b = read(a), read(b)
    wall1 = time.time_ns()
    assert len(got_a) == len(msgs)
    assert [(t, lt, sq, d) for t, lt, _pt, sq, d in got_a] == [(t, lt, sq, d) for t, lt, _pt, sq, d in got_b]
    assert all(wall0 <= pt <= wall1 for _t, _lt, pt, _sq, _d in got_b)


def test_logger_records_sim_time_as_log_time_and_wall_time_as_publish_time(tmp_path: Path) -> None:
    """The one time base: log time = the message's stamp (sim t = 0 is 0 ns), publish time = when the
    logger took it; a message without a stamp sits at the latest sim time seen."""
    path = tmp_path / "run.mcap"
    m1 = c.encode(c.Measurement(0.2, "sensor-main", 1, "main", (1.0, 2.0, 0.0)))
    m0 = c.encode(c.Measurement(0.1, "sensor-supply", 1, "supply", (1.0, 2.0, 0.0)))
    with mcaplog.RunWriter(path, run_id="t1", writer="shipsync-logger") as w:
        w.record("meas/main", m1, 5_000, 1)
        w.record("meas/supply", m0, 6_000, 1)  # arrives later, stamped earlier
        w.record("meas/main", b"\xff\xff\xff", 7_000, 2)
        w.record("not/in/contract", b"raw", 8_000, None)
    with path.open("rb") as f:
        r = SeekingReader(f, validate_crcs=True)
        meta = {m.name: m.metadata for m in r.iter_metadata()}["shipsync"]
        got = [(ch.topic.split("/", 2)[2], m.log_time, m.publish_time) for _s, ch, m in r.iter_messages()]
    assert (meta["time_base"], meta["time_epoch_ns"]) == ("sim", "0")
    assert got == [("meas/supply", 100_000_000, 6_000), ("meas/main", 200_000_000, 5_000),
                   ("meas/main", 200_000_000, 7_000), ("not/in/contract", 200_000_000, 8_000)]
    with mcaplog.open_recording(path) as rec:
        assert not rec.legacy_wall_time and (rec.start_ns, rec.end_ns) == (100_000_000, 200_000_000)


def test_protobuf_decoder_of_mcap_decodes_from_the_registered_schemas(tmp_path: Path) -> None:
    msgs = _messages(20)
    path = tmp_path / "run.mcap"
    _write(path, msgs)
    with path.open("rb") as f:
        r = SeekingReader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
        seen = 0
        for _s, ch, m, dec in r.iter_decoded_messages():
            suffix = ch.topic.split("/", 2)[2]
            kind = c.kind_for_suffix(suffix)
            if kind == c.POSE_KIND:
                ref = c.proto_class(kind).FromString(m.data)
                assert (dec.pose.position.x, dec.pose.position.y) == (ref.pose.position.x, ref.pose.position.y)
            else:
                ours = c.decode(kind, m.data)
                assert dec.seq == ours.seq and dec.stamp == ours.stamp and dec.source == ours.source
            seen += 1
    assert seen == len(msgs)


def test_metadata_attachment_and_sequences(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    msgs = _messages(30)
    _write(path, msgs, extra_metadata={"note": "hello"})
    with path.open("rb") as f:
        r = SeekingReader(f, validate_crcs=True)
        meta = {m.name: m.metadata for m in r.iter_metadata()}
        att = list(r.iter_attachments())
        seqs: dict[str, list[int]] = {}
        for _s, ch, m in r.iter_messages():
            seqs.setdefault(ch.topic, []).append(m.sequence)
            assert m.log_time == m.publish_time
    run = meta["shipsync"]
    assert (run["run_id"], run["scenario_name"], run["seed"], run["note"]) == ("t1", "x", "7", "hello")
    assert run["version.mcap"] and run["python"]
    assert [(a.name, a.media_type, a.data) for a in att] == [("x.toml", "application/toml",
                                                              b"name = 'x'\nseed = 7\n")]
    # poses carry no seq of their own: numbered 1, 2, ... like the bus does
    assert seqs["shipsync/t1/pose/main"] == list(range(1, 31))
    assert seqs["shipsync/t1/state/main"] == list(range(1, 31))
    audit = meta["shipsync.audit"]
    assert audit["_status"] == "clean" and audit["_received"] == str(len(msgs))
    with mcaplog.open_recording(path) as rec:
        assert rec.audit()["est"]["count"] == 30 and rec.audit()["est"]["missing"] == 0
        assert rec.scenario_text == "name = 'x'\nseed = 7\n"


def test_recording_messages_are_in_log_time_order_even_when_chunks_overlap(tmp_path: Path) -> None:
    rng = random.Random(3)
    path = tmp_path / "shuffled.mcap"
    payloads = []
    with mcaplog.RunWriter(path, run_id="t1", chunk_bytes=512) as w:
        for i in range(2000):
            ns = rng.randrange(0, 10**9) // 1000 * 1000
            data = c.encode(c.Mode(ns / 1e9, "controller", i + 1, 0, f"m{i}"))
            payloads.append((ns, data))
            w.write("mode", "Mode", data, log_time_ns=ns, publish_time_ns=ns, sequence=i + 1)
    with mcaplog.open_recording(path) as rec:
        ours = [(m.log_time_ns, m.data) for m in rec.messages()]
    with path.open("rb") as f:
        theirs = [(m.log_time, m.data) for _s, _c, m in SeekingReader(f).iter_messages(log_time_order=True)]
    assert [t for t, _ in ours] == sorted(t for t, _ in payloads)
    assert ours == theirs


def test_time_window_and_suffix_selection(tmp_path: Path) -> None:
    msgs = _messages(50)
    path = tmp_path / "run.mcap"
    _write(path, msgs, chunk_bytes=2048)
    lo, hi = 1_000_000_000, 2_500_000_000
    with mcaplog.open_recording(path) as rec:
        got = [(m.suffix, m.data) for m in rec.messages(suffixes={"est", "pose/main"}, start_ns=lo, end_ns=hi)]
        got2 = [m.suffix for m in rec.messages(suffixes=lambda s: s.startswith("cmd"))]
    want = [(s, d) for s, _k, d, t, _q in msgs if s in ("est", "pose/main") and lo <= t <= hi]
    assert got == want and len(want) == 2 * 16  # 1.0 s … 2.5 s inclusive at 10 Hz
    assert got2 == ["cmd/supply"] * 50


# --------------------------------------------------------------------------------------------
# the sequence audit
# --------------------------------------------------------------------------------------------

@settings(max_examples=300, deadline=None)
@given(st.lists(st.integers(1, 60), min_size=1, max_size=200))
def test_seq_audit_matches_a_set_model(seqs: list[int]) -> None:
    # no restarts in this model: keep every seq above the first one's restart threshold
    first = seqs[0]
    seqs = [first] + [s for s in seqs[1:] if s > first]
    a = mcaplog.SeqAudit()
    for s in seqs:
        a.add(s)
    distinct = set(seqs)
    assert a.count == len(seqs)
    assert a.duplicates == len(seqs) - len(distinct)
    assert a.missing == (max(seqs) - min(seqs) + 1) - len(distinct)
    assert a.last == max(seqs) and a.first == first


def test_seq_audit_gaps_late_and_restart() -> None:
    a = mcaplog.SeqAudit()
    for s in [1, 2, 3, 7, 5, 8, 8, 9]:
        a.add(s)
    assert (a.missing, a.gaps, a.late, a.duplicates) == (2, 1, 1, 1)  # 4 and 6 never came; 5 came late
    for s in range(10, 30):
        a.add(s)
    for s in [1, 2, 3]:  # a restarted publisher counts from 1 again
        a.add(s)
    assert a.restarts == 1 and a.duplicates == 1 and a.missing == 2


# --------------------------------------------------------------------------------------------
# flushing and recovery
# --------------------------------------------------------------------------------------------

def test_everything_older_than_the_flush_interval_is_on_disk(tmp_path: Path) -> None:
    path = tmp_path / "live.mcap"
    w = mcaplog.RunWriter(path, run_id="t1", flush_interval_s=0.05)
    try:
        msgs = _messages(40)
        for suffix, kind, data, ns, seq in msgs:
            w.write(suffix, kind, data, log_time_ns=ns, publish_time_ns=ns, sequence=seq)
        time.sleep(0.06)
        w.tick()  # what the logger does when idle
        snap = tmp_path / "snapshot.mcap"
        shutil.copyfile(path, snap)  # the file as a SIGKILL would leave it
    finally:
        w.close()
    rep = mcaplog.recover_file(snap, tmp_path / "fixed.mcap")
    assert rep.messages == len(msgs)
    with mcaplog.open_recording(tmp_path / "fixed.mcap") as rec:
        assert [m.data for m in rec.messages()] == [d for _s, _k, d, _t, _q in msgs]


@pytest.mark.slow
def test_recover_salvages_a_prefix_at_every_truncation_point(tmp_path: Path) -> None:
    msgs = _messages(60)
    path = tmp_path / "run.mcap"
    _write(path, msgs, chunk_bytes=1500)
    blob = path.read_bytes()
    order = [(s, d) for s, _k, d, _t, _q in msgs]
    last = -1
    cuts = [*range(200, len(blob), 97), len(blob) - 1, len(blob)]
    for cut in cuts:
        broken = tmp_path / "broken.mcap"
        broken.write_bytes(blob[:cut])
        fixed = tmp_path / "fixed.mcap"
        try:
            rep = mcaplog.recover_file(broken, fixed)
        except mcaplog.McapLogError:
            assert cut < 2000  # only before the first channel is there nothing to salvage
            continue
        with fixed.open("rb") as f:  # readable by the mcap library, CRCs included
            got = [(ch.topic.split("/", 2)[2], m.data) for _s, ch, m in
                   NonSeekingReader(f, validate_crcs=True).iter_messages(log_time_order=False)]
        assert got == order[:len(got)], f"cut at {cut}: not a prefix"
        assert rep.messages == len(got) >= last  # a longer file never salvages less
        last = len(got)
    assert last == len(msgs)


def test_recover_skips_a_chunk_that_fails_its_crc(tmp_path: Path) -> None:
    msgs = _messages(60)
    path = tmp_path / "run.mcap"
    _write(path, msgs, chunk_bytes=1500, compression="")
    with mcaplog.open_recording(path) as rec:
        ci = sorted(rec.summary.chunk_indexes, key=lambda x: x.chunk_start_offset)[3]
        chunk_count = len(rec.summary.chunk_indexes)
    blob = bytearray(path.read_bytes())
    blob[ci.chunk_start_offset + ci.chunk_length - 5] ^= 0xFF  # inside the chunk's message data
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(blob))
    with pytest.raises(mcaplog.McapLogError, match="CRC"), mcaplog.open_recording(bad) as rec:
        list(rec.messages())
    rep = mcaplog.recover_file(bad, tmp_path / "fixed.mcap")
    assert rep.bad_chunks == 1 and rep.chunks == chunk_count
    assert 0 < rep.messages < len(msgs)


# --------------------------------------------------------------------------------------------
# bad input
# --------------------------------------------------------------------------------------------

def test_bad_files_raise_a_user_error_naming_the_file(tmp_path: Path) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"certainly not an mcap file" * 10)
    with pytest.raises(mcaplog.McapLogError, match=r"junk\.mcap: not an MCAP file"):
        mcaplog.open_recording(junk)
    good = tmp_path / "good.mcap"
    _write(good, _messages(5))
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(good.read_bytes()[:-40])
    with pytest.raises(mcaplog.McapLogError, match=r"cut\.mcap: truncated"):
        mcaplog.open_recording(cut)
    with pytest.raises(mcaplog.McapLogError, match="no such file"):
        mcaplog.open_recording(tmp_path / "missing.mcap")
    with pytest.raises(mcaplog.McapLogError, match="is a directory"):
        mcaplog.open_recording(tmp_path)
    with pytest.raises(mcaplog.McapLogError, match="not an MCAP file"):
        mcaplog.recover_file(junk, tmp_path / "out.mcap")
    with pytest.raises(mcaplog.McapLogError, match="output must differ"):
        mcaplog.recover_file(good, good)


def test_undecodable_payloads_and_unknown_keys_are_recorded_and_counted(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    good = c.encode(c.Measurement(0.1, "sensor-main", 1, "main", (1.0, 2.0, 0.0)))
    with mcaplog.RunWriter(path, run_id="t1", writer="shipsync-logger", time_base="wall") as w:
        w.record("meas/main", good, 1000, 1)
        w.record("meas/main", b"\xff\xff\xff", 2000, 2)  # corrupted on the bus
        w.record("not/in/contract", b"raw", 3000, None)
        w.record("meas/main", good, 1500, 4)  # a wall clock step back is clamped
    with path.open("rb") as f:
        recs = [(ch.topic, ch.schema_id, m.data, m.log_time, m.publish_time, m.sequence)
                for _s, ch, m in NonSeekingReader(f, validate_crcs=True).iter_messages(log_time_order=False)]
    assert [r[2] for r in recs] == [good, b"\xff\xff\xff", b"raw", good]
    assert [r[3] for r in recs] == [1000, 2000, 3000, 3000]
    assert recs[0][4] == 100_000_000 and recs[1][4] == 0  # publish time = sim stamp; 0 when unreadable
    assert recs[2][1] == 0  # no schema for a key outside the contract
    with mcaplog.open_recording(path) as rec:
        st_ = rec.audit_status()
        assert (st_["undecodable"], st_["unknown_keys"]) == ("1", "1")
        a = rec.audit()["meas/main"]
        assert (a["count"], a["missing"], a["undecodable"]) == (3, 1, 1)


# --------------------------------------------------------------------------------------------
# Rerun's own converter
# --------------------------------------------------------------------------------------------

@pytest.mark.slow
@pytest.mark.timeout(120)
def test_rerun_mcap_convert_turns_recorded_poses_into_poses(tmp_path: Path) -> None:
    if not RERUN.exists():
        pytest.skip("the rerun binary of rerun-sdk is not installed next to this python")
    from rerun.chunk import RrdReader

    msgs = _messages(25)
    path = tmp_path / "run.mcap"
    _write(path, msgs)
    rrd = tmp_path / "run.rrd"
    res = subprocess.run([str(RERUN), "mcap", "convert", str(path), "-o", str(rrd)], capture_output=True,
                         text=True, timeout=100)
    assert res.returncode == 0, res.stderr
    translations: dict[str, list[list[float]]] = {}
    quats: dict[str, list[list[float]]] = {}
    for ch in RrdReader(rrd).stream():
        if "/pose/" not in ch.entity_path or ch.is_static:
            continue
        rb = ch.to_record_batch()
        if "InstancePoses3D:translations" not in rb.schema.names:
            continue
        ship = ch.entity_path.rsplit("/", 1)[1]
        translations.setdefault(ship, []).extend(r[0] for r in rb.column("InstancePoses3D:translations").to_pylist())
        quats.setdefault(ship, []).extend(r[0] for r in rb.column("InstancePoses3D:quaternions").to_pylist())
    for ship in c.SHIPS:
        want = [c.proto_class(c.POSE_KIND).FromString(d).pose for s, _k, d, _t, _q in msgs if s == f"pose/{ship}"]
        got = translations[ship]
        assert len(got) == len(want) == 25
        for g, w, q in zip(got, want, quats[ship], strict=True):
            assert g == pytest.approx([w.position.x, w.position.y, 0.0], rel=1e-6, abs=1e-3)  # float32
            assert q == pytest.approx([0.0, 0.0, w.orientation.z, w.orientation.w], abs=1e-6)


# --------------------------------------------------------------------------------------------
# the logger's cheap stamp reader agrees with a full decode
# --------------------------------------------------------------------------------------------

_times = st.one_of(st.just(0.0), st.floats(0.0, 1e9, allow_nan=False), st.floats(-1e3, 0.0, allow_nan=False))


@settings(max_examples=300, deadline=None)
@given(stamp=_times, seq=st.integers(0, 2**40), source=st.text(max_size=12),
       kind=st.sampled_from(["ShipState", "Measurement", "Command", "Mode", "Health", "Tick", "Ack", "FaultEvent"]))
def test_peek_stamp_matches_a_full_decode(stamp: float, seq: int, source: str, kind: str) -> None:
    cls = c.MESSAGES[kind]
    if kind in ("ShipState", "Command"):
        msg = cls(stamp, source, seq, "main", (1.0, 2.0, 3.0), (0.0, -1.0, 0.5))
    elif kind == "Measurement":
        msg = cls(stamp, source, seq, "main", (1.0, 2.0, 3.0))
    elif kind in ("Tick", "Ack"):
        msg = cls(stamp, source, seq, 3, *(["observer"] if kind == "Ack" else []))
    elif kind == "Mode":
        msg = cls(stamp, source, seq, 1)
    elif kind == "Health":
        msg = cls(stamp, source, seq, "observer", rate_hz=9.5)
    else:
        msg = cls(stamp, source, seq, "meas/main", "drop")
    data = c.encode(msg)
    full_ns, full_seq = mcaplog.peek_header(kind, data)
    assert mcaplog.peek_stamp(kind, data) == full_ns
    assert full_seq == seq
    if data and data[0] == 0x09:  # a truncated first field is caught
        assert mcaplog.peek_stamp(kind, data[:5]) is None


@settings(max_examples=200, deadline=None)
@given(stamp=st.floats(0.0, 1e9, allow_nan=False), x=st.floats(-1e4, 1e4), psi=st.floats(-4.0, 4.0))
def test_peek_stamp_reads_the_pose_timestamp(stamp: float, x: float, psi: float) -> None:
    data = c.pose_of(c.ShipState(stamp, "plant-main", 1, "main", (x, -x, psi), (0.0, 0.0, 0.0))).SerializeToString()
    assert mcaplog.peek_stamp(c.POSE_KIND, data) == mcaplog.peek_header(c.POSE_KIND, data)[0]
    assert mcaplog.peek_stamp(c.POSE_KIND, b"\x0a\x09\x08") is None
