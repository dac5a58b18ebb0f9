"""Recordings made before today still read: a v1 MCAP decodes to the values its writer put in it.

``tests/data/recordings/`` holds a recording written by an earlier shipsync and, next to it, every message's
value as that shipsync decoded it (see the README there). Today's decoder and an independent reader that
knows only the schemas inside the file must both give exactly those values.
"""

from __future__ import annotations

import dataclasses
import gzip
import hashlib
import json
import math
from pathlib import Path
from typing import Any

import pytest
from google.protobuf import descriptor_pb2
from google.protobuf.json_format import MessageToDict
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from shipsync.wire import contract

pytestmark = pytest.mark.timeout(120)

DATA = Path(__file__).parent / "data" / "recordings"
RECORDINGS = ["v1-lockstep-faults"]
# the files as they were made: a recording that changes is no longer one a user has
SHA256 = {
    "v1-lockstep-faults.mcap": "5376e6552537f6c64efdf22993a650de6e60048c3f68ace2d464ae18f906b043",
    "v1-lockstep-faults.json.gz": "97d29ce91ee6c79b2a03c2886970f0f452f341d8bbb4c912784732cb7e6f2bf0",
}
# the proto3 value of a field the recording does not have: what a field added since then reads as
ZERO = {"float": 0.0, "int": 0, "Nanos": 0, "str": "", "bool": False, "Vec3": (0.0, 0.0, 0.0), "list[KeySeq]": []}


# message kinds the contract gained after the v1 recording was made (it cannot carry them)
ADDED_SINCE_V1 = frozenset({"Safety", "RefStatus", "ThrusterStatus"})

def strict(v: Any) -> Any:
    """A value in a form where equal means equal: tuples and lists alike, every leaf tagged with its type
    (``True == 1`` and ``0.0 == -0.0`` otherwise), floats by repr (exact, and NaN equal to itself)."""
    if isinstance(v, dict):
        return {k: strict(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [strict(x) for x in v]
    if isinstance(v, float):
        return ("float", repr(v))
    return (type(v).__name__, v)


def recorded(name: str) -> list[dict[str, Any]]:
    with gzip.open(DATA / f"{name}.json.gz", "rt", encoding="utf-8") as f:
        return json.load(f)


def messages(name: str, *, decoded: bool = False) -> list[tuple[Any, Any, Any, Any]]:
    """``(schema, channel, message, decoded protobuf or None)`` of every message, in file order."""
    with open(DATA / f"{name}.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        if decoded:
            return list(reader.iter_decoded_messages(log_time_order=False))
        return [(s, c, m, None) for s, c, m in reader.iter_messages(log_time_order=False)]


def by_schema(m: Any) -> dict[str, Any]:
    """A protobuf message of a shipsync.* schema in the recorded form, walking only its own descriptor:
    Dof3 as [x, y, yaw], repeated messages as lists of dicts, scalars as they are."""
    out: dict[str, Any] = {}
    for fd in m.DESCRIPTOR.fields:
        v = getattr(m, fd.name)
        if fd.message_type is None:
            out[fd.name] = v
        elif fd.message_type.full_name == "shipsync.Dof3":
            out[fd.name] = [v.x, v.y, v.yaw]
        elif _repeated(fd):
            out[fd.name] = [by_schema(i) for i in v]
        else:
            out[fd.name] = by_schema(v)
    return out


def _repeated(fd: Any) -> bool:
    # protobuf 7 dropped FieldDescriptor.label; older releases lack is_repeated
    return bool(fd.is_repeated) if hasattr(fd, "is_repeated") else fd.label == fd.LABEL_REPEATED


def pose_dict(p: Any) -> dict[str, Any]:
    return MessageToDict(p, preserving_proto_field_name=True)


def test_the_recordings_are_the_originals() -> None:
    assert {p.name for p in DATA.iterdir() if p.name != "README.md"} == set(SHA256)
    for file, digest in SHA256.items():
        assert hashlib.sha256((DATA / file).read_bytes()).hexdigest() == digest, f"{file} was regenerated"


@pytest.mark.parametrize("name", RECORDINGS)
def test_the_recording_is_what_its_values_describe(name: str) -> None:
    rows, msgs = recorded(name), messages(name)
    assert len(msgs) == len(rows) > 0
    kinds = {r["kind"] for r in rows}
    # every kind of the contract when it was made (v1: all but those added since, listed here)
    assert kinds == {*contract.MESSAGES, contract.POSE_KIND} - ADDED_SINCE_V1
    for row, (schema, channel, message, _) in zip(rows, msgs, strict=True):
        assert (channel.topic, message.log_time) == (row["topic"], row["log_time"])
        suffix = channel.metadata["suffix"]
        assert channel.topic.endswith("/" + suffix)
        assert contract.kind_for_suffix(suffix) == channel.metadata["kind"] == row["kind"]
        assert schema.name == contract.schema_name(row["kind"])
        assert (schema.encoding, channel.message_encoding) == ("protobuf", "protobuf")


@pytest.mark.parametrize("name", RECORDINGS)
def test_todays_decoder_reads_every_message_to_the_recorded_value(name: str) -> None:
    for i, (row, (_s, channel, message, _)) in enumerate(zip(recorded(name), messages(name), strict=True)):
        kind = contract.kind_for_suffix(channel.metadata["suffix"])
        got = contract.decode(kind, message.data)
        where = f"message {i} ({kind} on {channel.topic})"
        if kind == contract.POSE_KIND:
            assert strict(pose_dict(got)) == strict(row["value"]), where
            continue
        assert type(got) is contract.MESSAGES[kind], where
        value = dataclasses.asdict(got)
        for f in dataclasses.fields(got):
            if f.name in row["value"]:
                assert strict(value[f.name]) == strict(row["value"][f.name]), f"{where}: {f.name}"
            else:  # a field added after the recording was made reads as its proto3 zero
                assert strict(value[f.name]) == strict(ZERO[str(f.type)]), f"{where}: {f.name}"
        assert set(row["value"]) <= set(value), f"{where}: fields gone from the dataclass"
        assert contract.finite(got) == all(math.isfinite(x) for x in _floats(row["value"])), where


def _floats(v: Any) -> list[float]:
    if isinstance(v, dict):
        return [x for i in v.values() for x in _floats(i)]
    if isinstance(v, list):
        return [x for i in v for x in _floats(i)]
    return [v] if isinstance(v, float) else []


@pytest.mark.parametrize("name", RECORDINGS)
def test_a_reader_with_only_the_embedded_schemas_reads_the_same_values(name: str) -> None:
    for i, (row, (schema, channel, _m, proto)) in enumerate(
            zip(recorded(name), messages(name, decoded=True), strict=True)):
        where = f"message {i} ({schema.name} on {channel.topic})"
        assert proto.DESCRIPTOR.full_name == schema.name, where
        got = pose_dict(proto) if schema.name == contract.POSE_KIND else by_schema(proto)
        assert strict(got) == strict(row["value"]), where


@pytest.mark.parametrize("name", RECORDINGS)
def test_todays_schema_keeps_every_field_of_the_recorded_schemas(name: str) -> None:
    """The compatibility rules on real data: each field of a schema in the file is still there, with its
    number, type, label and type name (today's schema may only have added fields)."""
    _, today = contract._pool()
    now = {m.name: {f.number: f for f in m.field} for m in today.message_type}
    with open(DATA / f"{name}.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    seen = set()
    for schema in summary.schemas.values():
        if not schema.name.startswith(contract.PROTO_PACKAGE + "."):
            continue
        fds = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
        (file,) = [fd for fd in fds.file if fd.package == contract.PROTO_PACKAGE]
        for m in file.message_type:
            seen.add(m.name)
            for f in m.field:
                g = now[m.name].get(f.number)
                assert g is not None, f"{m.name}.{f.name} = {f.number} is gone"
                assert (g.name, g.type, g.label, g.type_name) == (f.name, f.type, f.label, f.type_name), \
                    f"{m.name}.{f.name} = {f.number} changed"
    assert seen == {"Dof3", "KeySeq", *contract.MESSAGES} - ADDED_SINCE_V1
