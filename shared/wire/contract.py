"""The bus contract: key expressions, message types and their wire schemas, in one place.

Every message is a small slotted dataclass in the core (cheap to build in the hot loop) and a protobuf
message on the wire (so that independent MCAP readers decode it from the registered descriptor set).
Floats are float64 end to end, which is what lets a lockstep run over Zenoh equal an in-process run
bit for bit.

Key expressions live under ``shipsync/{run_id}/``; see :func:`key` and ``docs/DESIGN.md``.

Frames: earth-fixed NED (x north, y east, ψ from north, clockwise seen from above), body-fixed
(surge, sway, yaw). Units SI, angles in radians.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, fields
from enum import IntEnum
from functools import cache, lru_cache
from typing import Any, ClassVar

Vec3 = tuple[float, float, float]
ZERO3: Vec3 = (0.0, 0.0, 0.0)
Nanos = int  # a wall-clock time in ns: sfixed64 on the wire (a 9-byte varint costs more to write)

SHIPS: tuple[str, ...] = ("main", "supply")
PREFIX = "shipsync"
PROTO_PACKAGE = "shipsync"


class ContractError(ValueError):
    """A payload that does not decode into the message type its key promises."""


class ModeKind(IntEnum):
    SYNCHRONIZED = 0
    DEGRADED = 1
    BREAKAWAY = 2


# --------------------------------------------------------------------------------------------
# key expressions
# --------------------------------------------------------------------------------------------

def root(run_id: str) -> str:
    """``shipsync/{run_id}``: everything a run publishes lives below it."""
    if not run_id or any(c in run_id for c in "/*$?#"):
        raise ContractError(f"run id {run_id!r}: must be non-empty and contain none of / * $ ? #")
    return f"{PREFIX}/{run_id}"


def key(run_id: str, suffix: str) -> str:
    """Full key expression for a suffix such as ``state/main``."""
    return f"{root(run_id)}/{suffix}"


def suffix_of(run_id: str, full_key: str) -> str:
    """Inverse of :func:`key`."""
    r = root(run_id) + "/"
    if not full_key.startswith(r):
        raise ContractError(f"key {full_key!r} is not under {r!r}")
    return full_key[len(r):]


STATE = "state/{ship}"
POSE = "pose/{ship}"
MEAS = "meas/{ship}"
EST = "est"
CMD = "cmd/{ship}"
MODE = "mode"
SAFETY = "safety"
HEALTH = "health/{service}"
TICK = "clock/tick"
ACK = "clock/ack/{service}"
FAULTS = "faults"  # FaultEvents go on faults/{service}: one sequence per injecting service
ALIVE = "alive/{service}"
REFS = "refs/{ship}"            # one RefStatus per position reference and fix ([references] on)
THRUSTERS = "thrusters/{ship}"  # one ThrusterStatus per thruster and tick ([thrusters] on)



# --------------------------------------------------------------------------------------------
# messages
# --------------------------------------------------------------------------------------------

@dataclass(slots=True)
class ShipState:
    """True state of one ship from its plant: η = [x, y, ψ], ν = [u, v, r], applied body τ."""
    stamp: float
    source: str
    seq: int
    ship: str
    eta: Vec3
    nu: Vec3
    tau: Vec3 = ZERO3
    tau_env: Vec3 = ZERO3
    origin_ns: Nanos = 0  # wall time of the measurement behind the applied τ (latency probe)
    nu_dot: Vec3 = ZERO3  # body acceleration at the end of the step (only law (2) uses it)
    KIND: ClassVar[str] = "ShipState"


@dataclass(slots=True)
class Measurement:
    """Noisy position/heading measurement of one ship; ``stamp`` is when the state was sampled."""
    stamp: float
    source: str
    seq: int
    ship: str
    eta: Vec3
    origin_ns: Nanos = 0  # wall clock when taken
    KIND: ClassVar[str] = "Measurement"


@dataclass(slots=True)
class Estimate:
    """Observer output: (7)–(11) estimates plus the measured quantities they were built from."""
    stamp: float
    source: str
    seq: int
    e: Vec3                 # measured synchronization error η_s − η_station, ψ wrapped
    eta_s: Vec3             # measured supply ship pose
    e_hat: Vec3
    e_dot_hat: Vec3
    eta_s_hat: Vec3
    eta_s_dot_hat: Vec3
    eta_m_hat: Vec3         # estimated station (virtual target) pose
    eta_m_dot_hat: Vec3
    eta_m_ddot_hat: Vec3
    corrected: bool = True  # False: predicted without fresh measurements
    meas_age_s: float = 0.0
    origin_ns: Nanos = 0
    KIND: ClassVar[str] = "Estimate"


@dataclass(slots=True)
class Command:
    """Thrust command in the body frame: as the law asked (``tau_cmd``) and after saturation (``tau``)."""
    stamp: float
    source: str
    seq: int
    ship: str
    tau_cmd: Vec3
    tau: Vec3
    origin_ns: Nanos = 0
    KIND: ClassVar[str] = "Command"


@dataclass(slots=True)
class Mode:
    stamp: float
    source: str
    seq: int
    mode: int  # ModeKind
    reason: str = ""
    KIND: ClassVar[str] = "Mode"


@dataclass(slots=True)
class Safety:
    """The safety monitor's verdict, from the raw measurements of both ships (never the estimates).

    ``verdict`` is a :class:`ModeKind`: SYNCHRONIZED (all clear), DEGRADED (the station is lost: the raw
    station error is beyond its bound) or BREAKAWAY (ordered, latched).
    ``danger`` says whether the separation or time-to-limit rule holds at this fix, ``reason`` why the
    breakaway was ordered. ``time_to_limit_s`` is −1 while the ships are not closing."""
    stamp: float
    source: str
    seq: int
    separation_m: float          # centre to centre, from the newest fixes
    closing_speed_m_s: float     # > 0: the separation shrinks (filtered)
    time_to_limit_s: float       # at that closing speed, until the safety limit; −1: not closing
    verdict: int                 # ModeKind
    danger: bool = False
    reason: str = ""
    eta_main: Vec3 = ZERO3       # the newest measured poses the verdict is based on
    eta_supply: Vec3 = ZERO3
    fix_age_s: float = 0.0       # time since the last pair of fixes that could correct an estimate
    fixes_at_s: float = -1.0     # stamp of the older of the two newest fixes (−1: none yet)
    station_error_m: float = -1.0  # |station(η_m) − η_s| of the newest fixes, horizontal (−1: none yet)
    station_lost_s: float = -1.0   # how long the station has been lost (0: kept; −1: not acquired yet)
    KIND: ClassVar[str] = "Safety"


@dataclass(slots=True)
class Health:
    stamp: float
    source: str
    seq: int
    service: str
    rate_hz: float = 0.0
    jitter_p50_ms: float = 0.0
    jitter_p99_ms: float = 0.0
    jitter_max_ms: float = 0.0
    overruns: int = 0
    stale_inputs: int = 0
    received: int = 0
    rejected: int = 0
    published: int = 0
    latency_p50_ms: float = 0.0
    latency_p99_ms: float = 0.0
    detail: str = ""
    KIND: ClassVar[str] = "Health"


class RefStatusKind(IntEnum):
    """A position reference's standing in the vote (shipsync.ship.references)."""
    HEALTHY = 0
    SUSPECT = 1
    ISOLATED = 2


@dataclass(slots=True)
class RefStatus:
    """One position reference's fix and its standing in the vote in front of the observer, per fix.

    The voted fix is on ``meas/{ship}``; this says how it came about: the reference's own fix (x, y; the
    third component 0), its distance from the voted position, its status (:class:`RefStatusKind`) and
    why (``offset``, ``noise``, ``frozen``, ``disagree``), and when it was isolated (−1: not)."""
    stamp: float
    source: str
    seq: int
    ship: str
    name: str
    kind: str                 # dgnss | range-bearing
    index: int                # its place among the ship's references
    status: int               # RefStatusKind
    reason: str = ""
    fix: Vec3 = ZERO3         # [x m, y m, 0]
    deviation_m: float = 0.0  # |fix − voted position| (−1: no vote)
    isolated_at_s: float = -1.0
    active: int = 0           # references still voting
    disagreement: bool = False  # two left and they disagree (neither can be blamed)
    KIND: ClassVar[str] = "RefStatus"


@dataclass(slots=True)
class ThrusterStatus:
    """One thruster of a ship, per tick: what the allocation demands and what it delivers, body frame.

    ``demand`` and ``delivered`` are [F_x N, F_y N, azimuth angle rad]; ``fault`` is "" or the fault's
    kind (``lost``, ``stuck``, ``reduced``) with its value."""
    stamp: float
    source: str
    seq: int
    ship: str
    name: str
    demand: Vec3 = ZERO3
    delivered: Vec3 = ZERO3
    fault: str = ""
    KIND: ClassVar[str] = "ThrusterStatus"


@dataclass(slots=True)
class KeySeq:
    key: str   # suffix below the run root
    seq: int


@dataclass(slots=True)
class Tick:
    """Lockstep tick k; ``expect`` lists the (key, seq) put during tick k−1 that must arrive first."""
    stamp: float
    source: str
    seq: int
    k: int
    expect: list[KeySeq] = field(default_factory=list)
    stop: bool = False
    KIND: ClassVar[str] = "Tick"


@dataclass(slots=True)
class Ack:
    stamp: float
    source: str
    seq: int
    k: int
    service: str
    puts: list[KeySeq] = field(default_factory=list)
    KIND: ClassVar[str] = "Ack"


@dataclass(slots=True)
class FaultEvent:
    stamp: float
    source: str
    seq: int
    key: str
    kind: str
    detail: str = ""
    KIND: ClassVar[str] = "FaultEvent"


@dataclass(slots=True)
class PoseMsg:
    """A ship pose for ``pose/{ship}``, encoded as ``foxglove.PoseInFrame`` (frame ``world``, yaw about z)."""
    stamp: float
    x: float
    y: float
    yaw: float
    KIND: ClassVar[str] = "foxglove.PoseInFrame"

    def SerializeToString(self) -> bytes:  # protobuf-message look-alike, for code that expects one
        return encode(self)


MESSAGES: dict[str, type] = {
    c.KIND: c for c in (ShipState, Measurement, Estimate, Command, Mode, Health, Tick, Ack, FaultEvent, Safety,
                        RefStatus, ThrusterStatus)
}
POSE_KIND = "foxglove.PoseInFrame"


def kind_for_suffix(suffix: str) -> str:
    """Which message type a key suffix carries (the one table of the contract)."""
    head = suffix.split("/", 1)[0]
    table = {
        "state": "ShipState", "pose": POSE_KIND, "meas": "Measurement", "est": "Estimate",
        "cmd": "Command", "mode": "Mode", "health": "Health", "faults": "FaultEvent", "safety": "Safety",
        "refs": "RefStatus", "thrusters": "ThrusterStatus",
    }
    if head == "clock":
        return "Tick" if suffix == TICK else "Ack"
    try:
        return table[head]
    except KeyError:
        raise ContractError(f"key suffix {suffix!r} is not part of the bus contract") from None


# --------------------------------------------------------------------------------------------
# wire field numbers: the versioned part of the schema
# --------------------------------------------------------------------------------------------

# The protobuf field number of every field, per message: the one place they are declared (the types come
# from the dataclass annotations; shipsync.proto, checked in next to this file, must say the same, which a
# test checks). Recordings live for ever, so: never renumber a field or reuse a number; a new field takes a
# new number (its place in the dataclass does not matter); a removed field's number goes to RESERVED.
# Every message keeps stamp = 1 (the logger reads it without a parse), source = 2, seq = 3.
FIELD_NUMBERS: dict[str, dict[str, int]] = {
    "Dof3": {"x": 1, "y": 2, "yaw": 3},  # a Vec3, in tuple order
    "KeySeq": {"key": 1, "seq": 2},
    "ShipState": {"stamp": 1, "source": 2, "seq": 3, "ship": 4, "eta": 5, "nu": 6, "tau": 7, "tau_env": 8,
                  "origin_ns": 9, "nu_dot": 10},
    "Measurement": {"stamp": 1, "source": 2, "seq": 3, "ship": 4, "eta": 5, "origin_ns": 6},
    "Estimate": {"stamp": 1, "source": 2, "seq": 3, "e": 4, "eta_s": 5, "e_hat": 6, "e_dot_hat": 7,
                 "eta_s_hat": 8, "eta_s_dot_hat": 9, "eta_m_hat": 10, "eta_m_dot_hat": 11, "eta_m_ddot_hat": 12,
                 "corrected": 13, "meas_age_s": 14, "origin_ns": 15},
    "Command": {"stamp": 1, "source": 2, "seq": 3, "ship": 4, "tau_cmd": 5, "tau": 6, "origin_ns": 7},
    "Mode": {"stamp": 1, "source": 2, "seq": 3, "mode": 4, "reason": 5},
    "Health": {"stamp": 1, "source": 2, "seq": 3, "service": 4, "rate_hz": 5, "jitter_p50_ms": 6,
               "jitter_p99_ms": 7, "jitter_max_ms": 8, "overruns": 9, "stale_inputs": 10, "received": 11,
               "rejected": 12, "published": 13, "latency_p50_ms": 14, "latency_p99_ms": 15, "detail": 16},
    "Tick": {"stamp": 1, "source": 2, "seq": 3, "k": 4, "expect": 5, "stop": 6},
    "Ack": {"stamp": 1, "source": 2, "seq": 3, "k": 4, "service": 5, "puts": 6},
    "FaultEvent": {"stamp": 1, "source": 2, "seq": 3, "key": 4, "kind": 5, "detail": 6},
    "Safety": {"stamp": 1, "source": 2, "seq": 3, "separation_m": 4, "closing_speed_m_s": 5, "time_to_limit_s": 6,
               "verdict": 7, "danger": 8, "reason": 9, "eta_main": 10, "eta_supply": 11, "fix_age_s": 12,
               "fixes_at_s": 13, "station_error_m": 14, "station_lost_s": 15},
    "RefStatus": {"stamp": 1, "source": 2, "seq": 3, "ship": 4, "name": 5, "kind": 6, "index": 7, "status": 8,
                  "reason": 9, "fix": 10, "deviation_m": 11, "isolated_at_s": 12, "active": 13, "disagreement": 14},
    "ThrusterStatus": {"stamp": 1, "source": 2, "seq": 3, "ship": 4, "name": 5, "demand": 6, "delivered": 7,
                       "fault": 8},
}
# numbers of removed fields, per message (written as `reserved` in shipsync.proto): never to be used again
RESERVED: dict[str, tuple[int, ...]] = {}

_MAX_FIELD_NUMBER = (1 << 29) - 1
_PROTOBUF_RESERVED = range(19000, 20000)  # kept by protobuf for itself


def numbered(message: str, names: Iterable[str], numbers: dict[str, int],
             reserved: Iterable[int] = ()) -> tuple[tuple[int, str], ...]:
    """``(number, field name)`` of a message's fields in wire order (by number), checking the table.

    Raises :class:`ContractError` for a field without a number, a number without a field, a number used
    twice or reserved, or one protobuf does not allow."""
    names = list(names)
    missing = [n for n in names if n not in numbers]
    if missing:
        raise ContractError(f"{message}: field(s) {', '.join(missing)} have no wire number in FIELD_NUMBERS")
    stale = [n for n in numbers if n not in names]
    if stale:
        raise ContractError(f"{message}: FIELD_NUMBERS numbers {', '.join(stale)}, which are not fields "
                            "(a removed field's number goes to RESERVED)")
    taken: dict[int, str] = {}
    gone = set(reserved)
    for name in names:
        n = numbers[name]
        if type(n) is not int or not 1 <= n <= _MAX_FIELD_NUMBER or n in _PROTOBUF_RESERVED:
            raise ContractError(f"{message}.{name}: {n!r} is not a valid protobuf field number")
        if n in taken:
            raise ContractError(f"{message}: fields {taken[n]} and {name} share wire number {n}")
        if n in gone:
            raise ContractError(f"{message}.{name}: wire number {n} is reserved (a removed field's)")
        taken[n] = name
    return tuple(sorted(taken.items()))


def _wire_orders() -> dict[str, tuple[tuple[int, str], ...]]:
    unknown = set(FIELD_NUMBERS) - {"Dof3", "KeySeq", *MESSAGES}
    if unknown:
        raise ContractError(f"FIELD_NUMBERS: {', '.join(sorted(unknown))} are not messages of the contract")
    tables: dict[str, Iterable[str]] = {"Dof3": ("x", "y", "yaw"), "KeySeq": [f.name for f in fields(KeySeq)]}
    tables.update((kind, [f.name for f in fields(cls)]) for kind, cls in MESSAGES.items())
    out = {}
    for message, names in tables.items():
        if message not in FIELD_NUMBERS:
            raise ContractError(f"{message}: no entry in FIELD_NUMBERS")
        out[message] = numbered(message, names, FIELD_NUMBERS[message], RESERVED.get(message, ()))
    return out


# checked at import: a table that does not fit the dataclasses must never write a byte
_WIRE_ORDER = _wire_orders()
# Dof3 components in wire order as (one-byte tag of a double, index in the Vec3): the fixed-size
# sub-message the encoder packs and the fast decoder reads
_DOF3 = tuple((n << 3 | 1, ("x", "y", "yaw").index(name)) for n, name in _WIRE_ORDER["Dof3"])
_DOF3_LEN = 9 * len(_DOF3)
if any(tag >= 0x80 for tag, _ in _DOF3):
    raise ContractError("Dof3: field numbers above 15 would break its fixed-size layout")


# --------------------------------------------------------------------------------------------
# protobuf schemas: types from the dataclasses, numbers from FIELD_NUMBERS
# --------------------------------------------------------------------------------------------

def _field_kind(annotation: str) -> str:
    return {
        "float": "double", "int": "int64", "str": "string", "bool": "bool", "Nanos": "sfixed64",
        "Vec3": "Dof3", "list[KeySeq]": "KeySeq[]",
    }[annotation]


@cache
def _specs(kind: str) -> tuple[tuple[int, str, str], ...]:
    """``(number, name, field kind)`` of a message kind's fields in wire order: how every codec walks them."""
    types = {f.name: _field_kind(str(f.type)) for f in fields(MESSAGES[kind])}
    return tuple((n, name, types[name]) for n, name in _WIRE_ORDER[kind])


@cache
def _pool() -> Any:
    from google.protobuf import descriptor_pb2, descriptor_pool

    F = descriptor_pb2.FieldDescriptorProto
    scalar_types = {
        "double": F.TYPE_DOUBLE, "int64": F.TYPE_INT64, "string": F.TYPE_STRING, "bool": F.TYPE_BOOL,
        "sfixed64": F.TYPE_SFIXED64,
    }
    fdp = descriptor_pb2.FileDescriptorProto(name="shipsync.proto", package=PROTO_PACKAGE, syntax="proto3")

    def add(name: str, spec: Iterable[tuple[int, str, str]]) -> None:
        m = fdp.message_type.add(name=name)
        for number in sorted(RESERVED.get(name, ())):
            m.reserved_range.add(start=number, end=number + 1)
        for number, fname, kind in spec:
            f = m.field.add(name=fname, number=number)
            if kind == "Dof3":
                f.type, f.type_name, f.label = F.TYPE_MESSAGE, f".{PROTO_PACKAGE}.Dof3", F.LABEL_OPTIONAL
            elif kind == "KeySeq[]":
                f.type, f.type_name, f.label = F.TYPE_MESSAGE, f".{PROTO_PACKAGE}.KeySeq", F.LABEL_REPEATED
            else:
                f.type, f.label = scalar_types[kind], F.LABEL_OPTIONAL

    add("Dof3", [(n, name, "double") for n, name in _WIRE_ORDER["Dof3"]])
    keyseq = {f.name: _field_kind(str(f.type)) for f in fields(KeySeq)}
    add("KeySeq", [(n, name, keyseq[name]) for n, name in _WIRE_ORDER["KeySeq"]])
    for kind in MESSAGES:
        add(kind, _specs(kind))
    pool = descriptor_pool.DescriptorPool()
    pool.Add(fdp)
    return pool, fdp


@cache
def proto_class(kind: str) -> Any:
    """The generated protobuf class for a message kind (``ShipState``, … or ``foxglove.PoseInFrame``)."""
    if kind == POSE_KIND:
        from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame

        return PoseInFrame
    from google.protobuf import message_factory

    pool, _ = _pool()
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(f"{PROTO_PACKAGE}.{kind}"))


@cache
def descriptor_set(kind: str) -> bytes:
    """Serialized ``FileDescriptorSet`` for a kind: the MCAP schema data (encoding ``protobuf``)."""
    return file_descriptor_set(proto_class(kind).DESCRIPTOR.file)


def file_descriptor_set(file: Any) -> bytes:
    """Serialized ``FileDescriptorSet`` of a protobuf file descriptor with all its dependencies, each once,
    dependencies first (what an MCAP protobuf schema holds)."""
    from google.protobuf import descriptor_pb2

    fds = descriptor_pb2.FileDescriptorSet()
    seen: set[str] = set()

    def visit(fd: Any) -> None:
        if fd.name in seen:
            return
        seen.add(fd.name)
        for dep in fd.dependencies:
            visit(dep)
        fd.CopyToProto(fds.file.add())

    visit(file)
    return fds.SerializeToString()


def schema_name(kind: str) -> str:
    return kind if kind == POSE_KIND else f"{PROTO_PACKAGE}.{kind}"


# Pose: position (x, y, z), then orientation (x, y, z, w); one pack, fields and lengths as integers
_POSE = struct.Struct("<BBBdBdBdBBBdBdBdBd")
_POSE_HEAD = b"\x12\x05world\x1a" + bytes((_POSE.size,))  # frame_id, then the Pose's tag and length
_pose_pack = _POSE.pack


def _varint(n: int) -> bytes:
    out = bytearray()
    while n > 0x7F:
        out.append((n & 0x7F) | 0x80)
        n >>= 7
    out.append(n)
    return bytes(out)


def _pose_time(stamp: float) -> bytes:
    """The ``google.protobuf.Timestamp`` field of a pose."""
    sec = math.floor(stamp)  # an int
    ns = round((stamp - sec) * 1e9)
    ts = b"\x08" + _int64(sec) + b"\x10" + _nanos(ns if ns < 999_999_999 else 999_999_999)
    return b"\x0a" + _SMALL[len(ts)] + ts  # at most 17 bytes


_last_pose_time: tuple[float, bytes] = (math.nan, b"")  # both ships' poses of a tick share it


def _encode_pose(p: PoseMsg) -> bytes:
    """``foxglove.PoseInFrame`` by hand: it is on the hot path twice a tick, and the upb message build
    costs ~9 µs; the bytes decode identically (tests compare with :func:`pose_of_values`)."""
    global _last_pose_time
    stamp, half = p.stamp, 0.5 * p.yaw
    last = _last_pose_time  # one tuple, replaced whole: safe if two threads encode poses
    if stamp == last[0]:
        head = last[1]
    else:
        head = _pose_time(stamp)
        _last_pose_time = (stamp, head)
    return head + _POSE_HEAD + _pose_pack(0x0A, 27, 0x09, p.x, 0x11, p.y, 0x19, 0.0,
                                          0x12, 36, 0x09, 0.0, 0x11, 0.0, 0x19, math.sin(half), 0x21, math.cos(half))


def _tag(number: int, wire: int) -> bytes:
    return _varint(number << 3 | wire)


_SMALL = [bytes((i,)) for i in range(128)]
_U16 = struct.Struct("<H").pack  # a two-byte varint, low byte first


def _int64(v: int) -> bytes:
    if 0 <= v < 128:
        return _SMALL[v]
    if 0 < v < 16384:  # seq numbers of a run: two bytes, without the loop
        return _U16(v & 0x7F | 0x80 | v >> 7 << 8)
    return _varint(v + (1 << 64) if v < 0 else v)


TEXT_CACHE = 4096  # strings kept encoded (:func:`_text`)
_nanos = cache(_varint)  # the sub-second part of tick stamps takes few distinct values


@lru_cache(maxsize=TEXT_CACHE)
def _text(v: str) -> bytes:
    """Length-prefixed UTF-8; cached, since sources and ship names repeat on every message. Bounded: a
    fault event's detail names its seq (each text once), and an unbounded cache kept every one of a run."""
    b = v.encode()
    return _varint(len(b)) + b


@cache
def _encoder(kind: str) -> Any:
    """A straight-line protobuf encoder for one kind, generated from its dataclass fields.

    Doubles, booleans, fixed64 times and the Dof3 sub-messages are packed by one ``struct`` call per run
    of fixed fields, their tags as integer fields (``s`` fields pack several times slower; a run of tags
    alone is a constant); integers are varints (seq numbers' one or two bytes in line), strings
    length-delimited; lists of KeySeq (the clock's few
    messages) go through the protobuf runtime. Every field is written, zeros included (valid proto3, which
    every parser accepts): about 3× cheaper than building a upb message, the hot cost of a tick; tests
    check that the protobuf runtime decodes the same values."""
    fmt: list[str] = []
    vals: list[str] = []
    parts: list[str] = []
    scope: dict[str, Any] = {"_int64": _int64, "_text": _text, "_SMALL": _SMALL, "_U16": _U16,
                             "cls": proto_class(kind)}
    const = bytearray()  # the open run's bytes while it holds tags only
    run = {"tags_only": True}

    def flush() -> None:
        if run["tags_only"]:
            if const:  # tags alone: a constant, not a pack call
                name = f"_T{len(scope)}"
                scope[name] = bytes(const)
                parts.append(name)
        else:  # at most 30 arguments a call: CPython passes a longer call's through a list, at twice the cost
            for i in range(0, len(fmt), 30):
                name = f"_P{len(scope)}"
                scope[name] = struct.Struct("<" + "".join(fmt[i:i + 30])).pack
                parts.append(f"{name}({', '.join(vals[i:i + 30])})")
        fmt.clear()
        vals.clear()
        const.clear()
        run["tags_only"] = True

    def tag(number: int, wire: int, extra: bytes = b"") -> None:
        # as integers ("H", "B"), never "Ns": struct packs an "s" field several times slower
        t = _tag(number, wire) + extra
        const.extend(t)
        for i in range(0, len(t) - 1, 2):
            fmt.append("H")
            vals.append(str(int.from_bytes(t[i:i + 2], "little")))
        if len(t) % 2:
            fmt.append("B")
            vals.append(str(t[-1]))

    def value(code: str, expr: str) -> None:
        fmt.append(code)
        vals.append(expr)
        run["tags_only"] = False

    specs = _specs(kind)  # by number: the tags go out in increasing order, as the fast decoder reads them
    if any(k == "KeySeq[]" for _, _, k in specs):
        lines = ["def enc(m):", "    p = cls()"]
        for _, name, k in specs:
            if k == "Dof3":
                lines.append(f"    s = p.{name}; s.x, s.y, s.yaw = m.{name}")
            elif k == "KeySeq[]":
                lines.append(f"    r = p.{name}")
                lines.append(f"    for i in m.{name}: r.add(key=i.key, seq=i.seq)")
            else:
                lines.append(f"    p.{name} = m.{name}")
        lines.append("    return p.SerializeToString()")
    else:
        for n, name, k in specs:
            if k == "double":
                tag(n, 1)
                value("d", f"m.{name}")
            elif k == "sfixed64":
                tag(n, 1)
                value("q", f"m.{name}")
            elif k == "bool":
                tag(n, 0)
                value("?", f"m.{name}")
            elif k == "Dof3":
                tag(n, 2, bytes((_DOF3_LEN,)))
                for t, i in _DOF3:
                    value("B", str(t))
                    value("d", f"m.{name}[{i}]")
            else:
                tag(n, 0 if k == "int64" else 2)
                flush()
                if k == "int64":  # _int64 in line for the one- and two-byte varints (seq numbers)
                    parts.append(f"(_SMALL[v] if 0 <= (v := m.{name}) < 128 else "
                                 "_U16(v & 0x7F | 0x80 | v >> 7 << 8) if 0 < v < 16384 else _int64(v))")
                else:
                    parts.append(f"_text(m.{name})")
        flush()
        lines = ["def enc(m):", f"    return b''.join(({', '.join(parts)},))"]
    exec("\n".join(lines), scope)  # source built from our own dataclass field names
    return scope["enc"]


def encode(msg: Any) -> bytes:
    """Dataclass message → protobuf bytes."""
    if msg.KIND == POSE_KIND:
        return _encode_pose(msg)
    return _encoder(msg.KIND)(msg)


def encoder_for(kind: str) -> Callable[[Any], bytes]:
    """The function :func:`encode` calls for messages of ``kind`` (a hot loop keeps it per key)."""
    return _encode_pose if kind == POSE_KIND else _encoder(kind)


@cache
def _decoder(kind: str) -> Any:
    """Parsed protobuf message → dataclass, one straight-line function per kind (generated like
    :func:`_encoder`): the fields in declaration order, Dof3 sub-messages as tuples, KeySeq lists as
    lists. Decoding a state, an estimate or a tick took 5.3–8.8 µs with it against 6.7–11.1 µs walking
    ``dataclasses.fields`` per message; most of what is left is the protobuf parse and attribute reads."""
    args: list[str] = []
    for f in fields(MESSAGES[kind]):
        k = _field_kind(str(f.type))
        if k == "Dof3":
            args.append(f"(p.{f.name}.x, p.{f.name}.y, p.{f.name}.yaw)")
        elif k == "KeySeq[]":
            args.append(f"[KeySeq(i.key, i.seq) for i in p.{f.name}]")
        else:
            args.append(f"p.{f.name}")
    scope: dict[str, Any] = {"DC": MESSAGES[kind], "KeySeq": KeySeq}
    exec(f"def dec(p):\n    return DC({', '.join(args)})", scope)  # from our own field names
    return scope["dec"]


def _varint_at(b: bytes, i: int) -> tuple[int, int]:
    """A varint of two or more bytes at ``b[i]``, as protobuf reads an ``int64``: (value, next index).
    Raises IndexError past the end; more than ten bytes is not a varint (ValueError)."""
    v = shift = 0
    for j in range(i, i + 10):
        c = b[j]
        v |= (c & 0x7F) << shift
        if c < 0x80:
            v &= (1 << 64) - 1
            return (v - (1 << 64) if v >> 63 else v), j + 1
        shift += 7
    raise ValueError("varint longer than ten bytes")


@cache
def _fast_decoder(kind: str) -> Any:
    """Protobuf bytes → dataclass for the layout :func:`_encoder` writes, without the protobuf runtime.

    Our encoder writes every field, in field-number order, zeros included, so a message of ``kind`` is a fixed
    sequence of runs: fixed-size fields (doubles, sfixed64 times, booleans, Dof3 sub-messages) whose tag
    bytes come out of one ``struct`` call (compared with the expected tuple) and their values out of a
    second, and between the runs varints and strings read in line. Anything else (fields omitted or
    repeated, unknown fields, a string over 127 bytes, a boolean that is not 0 or 1, …) returns None and
    goes to the protobuf parse, which is the reference: the two agree on every payload the fast path
    accepts (tests check it on fuzzed bytes and on every one-byte change of a message). Hot, it takes
    about half the time of the parse and the attribute reads; on a cold hop a fifth less. Kinds with
    KeySeq lists (the clock's) have no fast path.
    """
    specs = _specs(kind)
    if any(k == "KeySeq[]" for _, _, k in specs):
        return None
    scope: dict[str, Any] = {"DC": MESSAGES[kind], "_varint_at": _varint_at}
    lines = ["def dec(b):", "    i = 0"]
    run: dict[str, Any] = {"fmt": "", "tags": "", "want": (), "names": [], "post": []}
    args: dict[str, str] = {}  # field name → expression; the dataclass takes them in its own order
    counter = [0]

    def const(value: Any) -> str:
        counter[0] += 1
        name = f"_C{counter[0]}"
        scope[name] = value
        return name

    def fixed(tag: bytes, fmt: str, size: int, names: list[str]) -> None:
        run["fmt"] += f"{len(tag)}x{fmt}"
        run["tags"] += f"{len(tag)}B{size}x"
        run["want"] += tuple(tag)
        run["names"] += names

    def flush() -> None:
        if not run["fmt"]:
            return
        values, tags = struct.Struct("<" + run["fmt"]), struct.Struct("<" + run["tags"])
        lines.append(f"    if {const(tags)}.unpack_from(b, i) != {const(run['want'])}:")
        lines.append("        return None")
        lines.append(f"    {', '.join(run['names'])}, = {const(values)}.unpack_from(b, i)")
        lines.extend(run["post"])
        lines.append(f"    i += {values.size}")
        run.update(fmt="", tags="", want=(), names=[], post=[])

    for number, name, k in specs:
        tag = _tag(number, {"double": 1, "sfixed64": 1, "bool": 0, "int64": 0}.get(k, 2))
        if k == "double":
            fixed(tag, "d", 8, [name])
            args[name] = name
        elif k == "sfixed64":
            fixed(tag, "q", 8, [name])
            args[name] = name
        elif k == "bool":
            fixed(tag, "B", 1, [name])
            run["post"].append(f"    if {name} > 1:\n        return None")
            args[name] = f"{name} == 1"
        elif k == "Dof3":
            names = [f"{name}_{i}" for _, i in _DOF3]  # wire order; the tuple is x, y, yaw
            run["fmt"] += f"{len(tag) + 1}x" + "1xd" * len(_DOF3)  # tag, length, then each double's tag
            run["tags"] += f"{len(tag) + 1}B" + "B8x" * len(_DOF3)
            run["want"] += (*tag, _DOF3_LEN, *(t for t, _ in _DOF3))
            run["names"] += names
            args[name] = f"({', '.join(f'{name}_{i}' for i in range(3))})"
        else:  # a varint or a string: read in line
            flush()
            t = const(tag)
            lines.append(f"    if not b.startswith({t}, i):")
            lines.append("        return None")
            lines.append(f"    c = b[i + {len(tag)}]")
            if k == "int64":
                lines.append("    if c < 0x80:")
                lines.append(f"        {name}, i = c, i + {len(tag) + 1}")
                lines.append("    else:")
                lines.append(f"        {name}, i = _varint_at(b, i + {len(tag)})")
            else:
                lines.append("    if c >= 0x80:")
                lines.append("        return None")
                lines.append(f"    i += {len(tag) + 1}")
                lines.append(f"    {name} = b[i:i + c].decode()")
                lines.append("    i += c")
            args[name] = name
    flush()
    lines.append("    if i != len(b):")
    lines.append("        return None")
    lines.append(f"    return DC({', '.join(args[f.name] for f in fields(MESSAGES[kind]))})")
    exec("\n".join(lines), scope)  # source built from our own dataclass field names
    return scope["dec"]


def _decode_protobuf(kind: str, payload: bytes) -> Any:
    """The reference decode: the protobuf runtime's parse, then the fields into the dataclass."""
    p = proto_class(kind)()
    try:
        p.ParseFromString(bytes(payload))
    except Exception as exc:  # protobuf raises DecodeError and, on some inputs, other errors
        raise ContractError(f"{kind}: payload of {len(payload)} bytes does not decode: {exc}") from None
    if kind == POSE_KIND:
        return p
    return _decoder(kind)(p)


def prepare(kinds: Iterable[str]) -> None:
    """Build the cached encoder and decoders of each kind now, and with the first of them the protobuf
    runtime's import and descriptor pool (about 35 ms of CPU, against microseconds per message after):
    a service calls it while the run settles, so that its first tick does not pay for it.
    Raises :class:`ContractError` for a kind that is not in the contract."""
    for kind in kinds:
        if kind != POSE_KIND and kind not in MESSAGES:
            raise ContractError(f"message kind {kind!r} is not part of the bus contract")
        proto_class(kind)
        encoder_for(kind)
        if kind != POSE_KIND:
            _decoder(kind)
            _fast_decoder(kind)


def decode(kind: str, payload: bytes) -> Any:
    """Protobuf bytes → dataclass message. Raises :class:`ContractError` naming what is wrong.

    Our own layout is read by :func:`_fast_decoder`; every other payload, including every malformed one,
    by the protobuf runtime."""
    fast = _fast_decoder(kind) if kind != POSE_KIND else None
    if fast is not None:
        if type(payload) is not bytes:  # a memoryview or bytearray from a log reader
            payload = bytes(payload)
        try:
            msg = fast(payload)
        except (IndexError, ValueError, struct.error):  # UnicodeDecodeError is a ValueError
            msg = None
        if msg is not None:
            return msg
    return _decode_protobuf(kind, payload)


def pose_msg(state: ShipState) -> PoseMsg:
    """The pose to publish on ``pose/{ship}`` for a ship state."""
    return PoseMsg(state.stamp, state.eta[0], state.eta[1], state.eta[2])


def pose_of(state: ShipState) -> Any:
    """``foxglove.PoseInFrame`` protobuf message for a ship state (position (x, y, 0), yaw ψ about z)."""
    return pose_of_values(state.stamp, state.eta[0], state.eta[1], state.eta[2])


def pose_of_values(stamp: float, x: float, y: float, yaw: float) -> Any:
    cls = proto_class(POSE_KIND)
    p = cls()
    sec = math.floor(stamp)
    p.timestamp.seconds = int(sec)
    p.timestamp.nanos = min(round((stamp - sec) * 1e9), 999_999_999)
    p.frame_id = "world"
    p.pose.position.x, p.pose.position.y, p.pose.position.z = x, y, 0.0
    half = 0.5 * yaw
    p.pose.orientation.x, p.pose.orientation.y = 0.0, 0.0
    p.pose.orientation.z, p.pose.orientation.w = math.sin(half), math.cos(half)
    return p


@cache
def _finite_check(cls: type) -> Any:
    """``m → bool``: every float field and every component of a Vec3 field finite (straight-line)."""
    terms: list[str] = []
    for f in fields(cls):
        t = str(f.type)
        if t == "float":
            terms.append(f"isfinite(m.{f.name})")
        elif t == "Vec3":
            terms += [f"isfinite(m.{f.name}[{i}])" for i in range(3)]
    scope: dict[str, Any] = {"isfinite": math.isfinite}
    exec(f"def fin(m):\n    return {' and '.join(terms) or 'True'}", scope)  # from our own field names
    return scope["fin"]


def finite(msg: Any) -> bool:
    """True when every float in a message is finite (NaN/inf are rejected at the bus edge)."""
    return bool(_finite_check(type(msg))(msg))  # type: ignore[arg-type]  # a class is hashable
