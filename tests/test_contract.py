"""The bus contract: key expressions, message round trips, the pose fast path, descriptor sets."""

from __future__ import annotations

import math
import subprocess
import sys
from dataclasses import fields
from pathlib import Path
from typing import Any

import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from hypothesis import given, settings
from hypothesis import strategies as st
from shipsync.nodes.graph import SERVICES
from shipsync.wire import contract
from shipsync.wire.contract import (
    FIELD_NUMBERS,
    MESSAGES,
    POSE_KIND,
    RESERVED,
    SHIPS,
    ContractError,
    KeySeq,
    PoseMsg,
    ShipState,
    _decode_protobuf,
    _fast_decoder,
    _wire_orders,
    decode,
    descriptor_set,
    encode,
    finite,
    key,
    kind_for_suffix,
    numbered,
    pose_msg,
    pose_of_values,
    schema_name,
    suffix_of,
)

SETTINGS = settings(max_examples=100, deadline=None)
f64 = st.floats(allow_nan=False, allow_infinity=False)
i64 = st.integers(-(2**63), 2**63 - 1)
vec3 = st.tuples(f64, f64, f64)
keyseqs = st.lists(st.builds(KeySeq, st.text(max_size=20), i64), max_size=4)
BY_TYPE = {"float": f64, "int": i64, "Nanos": i64, "str": st.text(max_size=30), "bool": st.booleans(), "Vec3": vec3,
           "list[KeySeq]": keyseqs}


def message_of(kind: str) -> st.SearchStrategy[Any]:
    cls = MESSAGES[kind]
    return st.builds(cls, **{f.name: BY_TYPE[str(f.type)] for f in fields(cls)})


@pytest.mark.parametrize("kind", sorted(MESSAGES))
@given(data=st.data())
@SETTINGS
@pytest.mark.slow
def test_encode_decode_round_trip(kind: str, data: st.DataObject) -> None:
    msg = data.draw(message_of(kind))
    back = decode(kind, encode(msg))
    assert type(back) is type(msg)
    assert back == msg
    # bit for bit: float64 end to end (−0.0 included)
    for f in fields(msg):
        a, b = getattr(msg, f.name), getattr(back, f.name)
        if isinstance(a, float):
            assert math.copysign(1.0, a) == math.copysign(1.0, b) and a.hex() == b.hex()
        if isinstance(a, tuple):
            assert [x.hex() for x in a] == [x.hex() for x in b]


def test_every_message_kind_is_covered() -> None:
    assert set(MESSAGES) == {"ShipState", "Measurement", "Estimate", "Command", "Mode", "Health", "Tick", "Ack",
                             "FaultEvent", "Safety", "RefStatus", "ThrusterStatus"}


@given(stamp=st.floats(0.0, 1e9, allow_nan=False), x=f64, y=f64, yaw=st.floats(-1e3, 1e3, allow_nan=False))
@settings(max_examples=300, deadline=None)
def test_hand_written_pose_encoder_equals_protobuf(stamp: float, x: float, y: float, yaw: float) -> None:
    fast = decode(POSE_KIND, encode(PoseMsg(stamp, x, y, yaw)))
    ref = pose_of_values(stamp, x, y, yaw)
    assert fast == ref
    assert 0 <= fast.timestamp.nanos <= 999_999_999
    # and the bytes protobuf itself would write decode the same way
    assert decode(POSE_KIND, ref.SerializeToString()) == fast


def test_pose_of_a_state() -> None:
    st_ = ShipState(12.25, "plant-main", 3, "main", (1.0, 2.0, math.pi / 2), (0.0, 0.0, 0.0))
    p = decode(POSE_KIND, encode(pose_msg(st_)))
    assert (p.timestamp.seconds, p.timestamp.nanos) == (12, 250_000_000)
    assert (p.pose.position.x, p.pose.position.y, p.pose.position.z) == (1.0, 2.0, 0.0)
    assert p.pose.orientation.z == pytest.approx(math.sin(math.pi / 4))
    assert p.frame_id == "world"


@pytest.mark.parametrize("kind", [*sorted(MESSAGES), POSE_KIND])
def test_descriptor_set_parses_and_describes_the_message(kind: str) -> None:
    fds = descriptor_pb2.FileDescriptorSet()
    fds.ParseFromString(descriptor_set(kind))
    assert len(fds.file) >= 1
    # a fresh pool built only from those bytes knows the type (what an MCAP reader does)
    pool = descriptor_pool.DescriptorPool()
    for fd in fds.file:
        pool.Add(fd)
    desc = pool.FindMessageTypeByName(schema_name(kind))
    if kind != POSE_KIND:
        assert {f.name: f.number for f in desc.fields} == FIELD_NUMBERS[kind]
        cls = message_factory.GetMessageClass(desc)
        sample = MESSAGES[kind](**{f.name: _zero(str(f.type)) for f in fields(MESSAGES[kind])})
        parsed = cls()
        parsed.ParseFromString(encode(sample))  # the bus bytes parse with the stored schema
    else:
        assert {f.name for f in desc.fields} == {"timestamp", "frame_id", "pose"}


def _zero(t: str) -> Any:
    return {"float": 1.5, "int": 7, "Nanos": 1_797_210_434_847_654_627, "str": "x", "bool": True,
            "Vec3": (1.0, 2.0, 3.0), "list[KeySeq]": [KeySeq("a", 1)]}[t]


def test_kind_for_suffix_on_every_key() -> None:
    expect = {}
    for s in SHIPS:
        expect |= {f"state/{s}": "ShipState", f"pose/{s}": POSE_KIND, f"meas/{s}": "Measurement",
                   f"cmd/{s}": "Command"}
    for svc in SERVICES:
        expect |= {f"health/{svc}": "Health", f"clock/ack/{svc}": "Ack", f"faults/{svc}": "FaultEvent"}
    expect |= {"est": "Estimate", "mode": "Mode", "clock/tick": "Tick", "faults": "FaultEvent"}
    for suffix, kind in expect.items():
        assert kind_for_suffix(suffix) == kind, suffix
    for bad in ("alive/observer", "nonsense", "", "status/main"):
        with pytest.raises(ContractError):
            kind_for_suffix(bad)


@given(run=st.text(alphabet=st.characters(blacklist_characters="/*$?#", blacklist_categories=("Cs",)),
                   min_size=1, max_size=20),
       suffix=st.sampled_from(["state/main", "est", "clock/ack/helm", "health/plant-supply"]))
@SETTINGS
def test_key_and_suffix_round_trip(run: str, suffix: str) -> None:
    k = key(run, suffix)
    assert k == f"shipsync/{run}/{suffix}"
    assert suffix_of(run, k) == suffix


@pytest.mark.parametrize("bad", ["", "a/b", "run*", "$x", "what?", "#1"])
def test_bad_run_ids_rejected(bad: str) -> None:
    with pytest.raises(ContractError, match="run id"):
        key(bad, "est")


def test_suffix_of_another_run_is_rejected() -> None:
    with pytest.raises(ContractError, match="not under"):
        suffix_of("a", "shipsync/b/est")


FAST_KINDS = sorted(k for k in MESSAGES if _fast_decoder(k) is not None)


def test_the_fast_path_covers_every_kind_but_the_clocks() -> None:
    assert set(MESSAGES) - set(FAST_KINDS) == {"Tick", "Ack"}  # the two with KeySeq lists


def _outcome(kind: str, payload: bytes, dec: Any) -> bytes | str:
    """What a decoder makes of a payload, comparable bit for bit (NaNs included): our encoding of the
    message, or the error's class."""
    try:
        return encode(dec(kind, payload))
    except ContractError:
        return "ContractError"


@pytest.mark.parametrize("kind", FAST_KINDS)
@given(data=st.data())
@SETTINGS
@pytest.mark.slow
def test_the_fast_path_reads_our_own_layout(kind: str, data: st.DataObject) -> None:
    msg = data.draw(message_of(kind))
    payload = encode(msg)
    assert _fast_decoder(kind)(payload) == msg  # taken, not fallen back from
    assert _decode_protobuf(kind, payload) == msg


@pytest.mark.parametrize("kind", FAST_KINDS)
@given(data=st.data())
@settings(max_examples=300, deadline=None)
@pytest.mark.slow
def test_decode_agrees_with_the_protobuf_runtime_on_any_bytes(kind: str, data: st.DataObject) -> None:
    """Flipped, cut, inserted and appended bytes: the fast path either declines or gives what the
    protobuf parse gives, and a payload protobuf refuses is refused."""
    payload = bytearray(encode(data.draw(message_of(kind))))
    for _ in range(data.draw(st.integers(1, 3))):
        op = data.draw(st.sampled_from(["flip", "cut", "insert", "append"]))
        at = data.draw(st.integers(0, max(0, len(payload) - 1)))
        if op == "flip" and payload:
            payload[at] ^= 1 << data.draw(st.integers(0, 7))
        elif op == "cut":
            del payload[at:]
        elif op == "insert":
            payload[at:at] = data.draw(st.binary(min_size=1, max_size=4))
        else:
            payload += data.draw(st.binary(min_size=1, max_size=12))
    raw = bytes(payload)
    assert _outcome(kind, raw, decode) == _outcome(kind, raw, _decode_protobuf)


@pytest.mark.parametrize("kind", FAST_KINDS)
def test_decode_agrees_with_the_protobuf_runtime_on_every_one_byte_change(kind: str) -> None:
    """Every byte of a message set to values that matter to a varint, a tag or a boolean."""
    cls = MESSAGES[kind]
    sample = {"float": 1.5, "int": 300, "Nanos": 7, "str": "plant-main", "bool": True, "Vec3": (1.0, -2.0, 3.0)}
    payload = encode(cls(**{f.name: sample[str(f.type)] for f in fields(cls)}))
    for at, old in enumerate(payload):
        for new in {0, 1, 2, 0x7F, 0x80, 0xFF, old ^ 0x01, old ^ 0x80} - {old}:
            raw = payload[:at] + bytes((new,)) + payload[at + 1:]
            assert _outcome(kind, raw, decode) == _outcome(kind, raw, _decode_protobuf), (at, new)


@pytest.mark.parametrize("kind", FAST_KINDS)
@given(data=st.data())
@SETTINGS
@pytest.mark.slow
def test_a_payload_of_another_writer_decodes_through_the_fallback(kind: str, data: st.DataObject) -> None:
    """The protobuf runtime leaves zero fields out (proto3), so its bytes are not our layout."""
    from shipsync.wire.contract import proto_class

    msg = data.draw(message_of(kind))
    p = proto_class(kind)()
    for f in fields(msg):
        v = getattr(msg, f.name)
        if isinstance(v, tuple):
            sub = getattr(p, f.name)
            sub.x, sub.y, sub.yaw = v
        else:
            setattr(p, f.name, v)
    assert decode(kind, p.SerializeToString()) == msg
    assert decode(kind, memoryview(encode(msg))) == msg  # a log reader's buffer


def test_decode_garbage_is_a_contract_error() -> None:
    good = encode(ShipState(1.0, "plant-main", 1, "main", (1.0, 2.0, 3.0), (4.0, 5.0, 6.0)))
    with pytest.raises(ContractError, match="ShipState"):
        decode("ShipState", good[:-3])
    with pytest.raises(ContractError):
        decode("Estimate", b"\xff\xff\xff\xff")


def test_finite() -> None:
    ok = ShipState(1.0, "s", 1, "main", (1.0, 2.0, 3.0), (4.0, 5.0, 6.0))
    assert finite(ok)
    assert not finite(ShipState(math.nan, "s", 1, "main", (1.0, 2.0, 3.0), (4.0, 5.0, 6.0)))
    assert not finite(ShipState(1.0, "s", 1, "main", (1.0, math.inf, 3.0), (4.0, 5.0, 6.0)))


@pytest.mark.parametrize("kind", sorted(MESSAGES))
@given(data=st.data())
@SETTINGS
@pytest.mark.slow
def test_finite_finds_any_non_finite_float(float_fields: Any, kind: str, data: st.DataObject) -> None:
    msg = data.draw(message_of(kind))
    assert finite(msg)
    slots = float_fields(msg)
    if not slots:
        return
    name, i = data.draw(st.sampled_from(slots))
    bad = data.draw(st.sampled_from([math.nan, math.inf, -math.inf]))
    if i is None:
        setattr(msg, name, bad)
    else:
        v = list(getattr(msg, name))
        v[i] = bad
        setattr(msg, name, tuple(v))
    assert not finite(msg)


@pytest.mark.slow
def test_prepare_builds_the_codecs_before_the_first_message() -> None:
    """In a fresh interpreter, importing the contract leaves the protobuf runtime unloaded; ``prepare``
    loads it and builds every codec of the kinds it is given, and nothing of the kinds it is not."""
    code = (
        "import sys\n"
        "import shipsync.wire.contract as c\n"
        "assert 'google.protobuf' not in sys.modules, 'imported eagerly'\n"
        "c.prepare(['ShipState', 'Tick', c.POSE_KIND])\n"
        "assert 'google.protobuf' in sys.modules\n"
        "print(c._encoder.cache_info().currsize, c._decoder.cache_info().currsize,\n"
        "      c._fast_decoder.cache_info().currsize, c.proto_class.cache_info().currsize)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    # encoders and decoders of ShipState and Tick (the pose has its own hand-written encoder), the
    # classes of all three
    assert out.stdout.split() == ["2", "2", "2", "3"]


def test_prepare_rejects_a_kind_outside_the_contract() -> None:
    from shipsync.wire.contract import prepare

    with pytest.raises(ContractError, match="'Bogus' is not part of the bus contract"):
        prepare(["ShipState", "Bogus"])


# --------------------------------------------------------------------------------------------
# the versioned schema: explicit field numbers, the checked-in .proto
# --------------------------------------------------------------------------------------------

PROTO = Path(contract.__file__).with_name("shipsync.proto")


def _compile_proto(tmp_path: Path) -> descriptor_pb2.FileDescriptorProto:
    """The checked-in shipsync.proto compiled by protoc (the one grpcio-tools bundles), not by our code."""
    pytest.importorskip("grpc_tools", reason="grpcio-tools (the dev extra) compiles shipsync.proto")
    out = tmp_path / "shipsync.pb"
    subprocess.run([sys.executable, "-m", "grpc_tools.protoc", f"--proto_path={PROTO.parent}",
                    f"--descriptor_set_out={out}", PROTO.name], check=True, timeout=60, capture_output=True)
    fds = descriptor_pb2.FileDescriptorSet.FromString(out.read_bytes())
    assert [f.name for f in fds.file] == ["shipsync.proto"]
    return fds.file[0]


def _fields_of(m: descriptor_pb2.DescriptorProto) -> list[tuple[Any, ...]]:
    return [(f.name, f.number, f.type, f.label, f.type_name, f.HasField("oneof_index")) for f in m.field]


def test_the_checked_in_proto_is_the_runtime_schema(tmp_path: Path) -> None:
    compiled = _compile_proto(tmp_path)
    _, runtime = contract._pool()
    assert (compiled.package, compiled.syntax) == (runtime.package, runtime.syntax) == ("shipsync", "proto3")
    assert list(compiled.dependency) == list(runtime.dependency) == []
    assert [m.name for m in compiled.message_type] == [m.name for m in runtime.message_type]
    assert [m.name for m in runtime.message_type] == ["Dof3", "KeySeq", *MESSAGES]
    assert not compiled.enum_type and not runtime.enum_type
    for want, got in zip(compiled.message_type, runtime.message_type, strict=True):
        assert _fields_of(got) == _fields_of(want), want.name
        assert [(r.start, r.end) for r in got.reserved_range] == [(r.start, r.end) for r in want.reserved_range]
        assert list(got.reserved_name) == list(want.reserved_name), want.name
        assert not want.nested_type and not want.enum_type and not want.oneof_decl, want.name


def test_every_field_has_one_wire_number() -> None:
    names = {"Dof3": ["x", "y", "yaw"], "KeySeq": [f.name for f in fields(KeySeq)]}
    names.update((kind, [f.name for f in fields(cls)]) for kind, cls in MESSAGES.items())
    assert set(FIELD_NUMBERS) == set(names)
    for message, field_names in names.items():
        numbers = FIELD_NUMBERS[message]
        assert set(numbers) == set(field_names), message
        assert len(set(numbers.values())) == len(numbers), message
        assert not set(numbers.values()) & set(RESERVED.get(message, ())), message
        # the logger reads stamps without a parse (mcaplog.peek_stamp): they must stay field 1
        if message in MESSAGES:
            assert (numbers["stamp"], numbers["source"], numbers["seq"]) == (1, 2, 3), message


def test_a_field_without_a_number_or_sharing_one_is_an_error(monkeypatch: pytest.MonkeyPatch) -> None:
    shipstate = [f.name for f in fields(ShipState)]
    table = FIELD_NUMBERS["ShipState"]
    assert numbered("ShipState", shipstate, table)[:3] == ((1, "stamp"), (2, "source"), (3, "seq"))
    with pytest.raises(ContractError, match=r"^ShipState: field\(s\) draft have no wire number in FIELD_NUMBERS$"):
        numbered("ShipState", [*shipstate, "draft"], table)
    with pytest.raises(ContractError, match=r"^ShipState: fields tau and tau_env share wire number 7$"):
        numbered("ShipState", shipstate, {**table, "tau_env": 7})
    with pytest.raises(ContractError, match="numbers nu_dot, which are not fields"):
        numbered("ShipState", [n for n in shipstate if n != "nu_dot"], table)
    with pytest.raises(ContractError, match=r"^ShipState\.nu_dot: wire number 10 is reserved"):
        numbered("ShipState", shipstate, table, reserved=(10,))
    for bad in (0, -1, 19_000, 1 << 29, 2.0):
        with pytest.raises(ContractError, match="is not a valid protobuf field number"):
            numbered("ShipState", shipstate, {**table, "nu_dot": bad})
    # the import-time check of the whole table names the message
    monkeypatch.setitem(FIELD_NUMBERS, "Mode", {"stamp": 1, "source": 2, "seq": 3, "mode": 4, "reason": 4})
    with pytest.raises(ContractError, match=r"^Mode: fields mode and reason share wire number 4$"):
        _wire_orders()
    monkeypatch.delitem(FIELD_NUMBERS, "Mode")
    with pytest.raises(ContractError, match=r"^Mode: no entry in FIELD_NUMBERS$"):
        _wire_orders()


def _wire_numbers(payload: bytes) -> list[int]:
    """The field numbers of a protobuf payload's top-level fields, in the order they were written."""
    out: list[int] = []
    i = 0
    while i < len(payload):
        tag, i = _read_varint(payload, i)
        out.append(tag >> 3)
        wire = tag & 7
        if wire == 0:
            _, i = _read_varint(payload, i)
        elif wire == 1:
            i += 8
        elif wire == 2:
            n, i = _read_varint(payload, i)
            i += n
        else:
            raise AssertionError(f"wire type {wire} in our own payload")
    assert i == len(payload)
    return out


def _read_varint(b: bytes, i: int) -> tuple[int, int]:
    v = shift = 0
    while True:
        c = b[i]
        i += 1
        v |= (c & 0x7F) << shift
        if c < 0x80:
            return v, i
        shift += 7


@pytest.mark.parametrize("kind", sorted(MESSAGES))
def test_fields_go_out_by_their_declared_numbers_in_increasing_order(kind: str) -> None:
    cls = MESSAGES[kind]
    sample = cls(**{f.name: _zero(str(f.type)) for f in fields(cls)})  # no zeros: every field is written
    assert _wire_numbers(encode(sample)) == sorted(FIELD_NUMBERS[kind].values())
