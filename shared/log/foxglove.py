"""What a recording carries for Foxglove's 3D panel: the ships' frames and their hulls.

Beside the bus channels (``shipsync/{run_id}/…``), every ``run.mcap`` written by ``shipsync sim`` or the
logger holds two display channels, encoded as protobuf with the official Foxglove schemas
(``foxglove-schemas-protobuf``; their descriptor sets are the MCAP schemas, so Foxglove needs nothing else):

``/foxglove/tf`` — ``foxglove.FrameTransform``
    ``world → {ship}`` for each ship, from its true state :math:`\\eta = (N, E, \\psi)` on ``state/{ship}``,
    decimated to :data:`TF_HZ` of sim time (a state whose stamp reaches the next multiple of 1/TF_HZ;
    every tick of a 10 Hz scenario), log time = timestamp = the state's stamp. Also ``enu → world``,
    fixed, with each scene (below).
``/foxglove/scene`` — ``foxglove.SceneUpdate``
    One entity per ship, ``hull/{ship}`` in frame ``{ship}`` (``frame_locked``, lifetime 0 = until
    replaced): the hull as a triangle list (the waterline of :class:`shipsync.ship.hull.Hull`, length
    from the scenario's vessel, extruded to the draft) and a label. Written with the first state and
    again every :data:`SCENE_PERIOD_S` of sim time, so that a viewer that seeks finds one before the
    cursor.

Frames (the mapping from the ship math, which is Fossen's NED, to Foxglove, which draws +z up):

- ``world``: the earth-fixed NED frame of the ship math, x north, y east, z down. ``pose/{ship}``
  (``foxglove.PoseInFrame``, frame ``world``) has always used it, so its arrows sit on the hulls.
- ``{ship}`` (``main``, ``supply``): the body frame, x forward, y starboard, z down, origin at the
  midship waterline. ``world → {ship}``: translation :math:`(N, E, 0)`, rotation :math:`\\psi` about
  ``world``'s z (down), i.e. the quaternion :math:`(0, 0, \\sin\\tfrac\\psi2, \\cos\\tfrac\\psi2)`: the same
  numbers as ``pose/{ship}``.
- ``enu``: east, north, up, the frame to display (Foxglove's 3D panel looks down its −z; shown in
  ``world`` the sea would be seen from below, mirrored). ``enu → world`` is the proper rotation
  :math:`R = \\begin{bmatrix}0&1&0\\\\1&0&0\\\\0&0&-1\\end{bmatrix}` (north → +y, east → +x, down → −z),
  the quaternion :math:`(\\tfrac1{\\sqrt2}, \\tfrac1{\\sqrt2}, 0, 0)` (π about the north-east diagonal).
  A ship at :math:`(N, E)` heading ψ is then drawn at :math:`(x, y) = (E, N)`, its bow towards
  :math:`(\\sin\\psi, \\cos\\psi)`.

The transforms are encoded by hand (:func:`encode_transform`, tested to decode as the official class
gives; building the upb message costs ~9 µs, this ~1 µs), the scenes with the official classes.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from functools import cache, lru_cache
from typing import Any

from shipsync.ship.hull import PAPER_HULL, Hull
from shipsync.wire.contract import SHIPS, file_descriptor_set

TF_TOPIC = "/foxglove/tf"
SCENE_TOPIC = "/foxglove/scene"
TRANSFORM_KIND = "foxglove.FrameTransform"
SCENE_KIND = "foxglove.SceneUpdate"
KINDS = (TRANSFORM_KIND, SCENE_KIND)
TOPICS = {TRANSFORM_KIND: TF_TOPIC, SCENE_KIND: SCENE_TOPIC}
WORLD, ENU = "world", "enu"
TF_HZ = 10.0           # ship transforms per second of sim time
SCENE_PERIOD_S = 10.0  # a scene (and ``enu → world``) every this much sim time
HALF_SQRT2 = math.sqrt(0.5)
ENU_TO_WORLD = (HALF_SQRT2, HALF_SQRT2, 0.0, 0.0)  # (x, y, z, w): NED axes in ENU, π about (1, 1, 0)/√2
COLORS: dict[str, tuple[float, float, float]] = {"main": (80 / 255, 150 / 255, 1.0),
                                                   "supply": (1.0, 150 / 255, 40 / 255)}
SMALL_VARINTS = 256  # the timestamps' cache of varints: the recent seconds and every sub-second part
WATERLINE_SEGMENTS = 8  # per curved end of the hull: a coarse mesh is plenty at the panel's scale


@dataclass(frozen=True, slots=True)
class Display:
    """What a writer puts on the display channels: ``(ship, hull)`` of each ship and the rates.
    ``tf_hz`` 0: no display channels at all. Hashable: its scene is built once (:func:`_entities`)."""

    hulls: tuple[tuple[str, Hull], ...] = (("main", PAPER_HULL), ("supply", PAPER_HULL))
    tf_hz: float = TF_HZ
    scene_period_s: float = SCENE_PERIOD_S

    @property
    def enabled(self) -> bool:
        return self.tf_hz > 0.0


def display_of(sc: Any, tf_hz: float = TF_HZ) -> Display:
    """The display of a scenario: each ship's hull is :class:`Hull`'s (beam, draft, form: the stated
    assumptions) with the length of the ship's vessel (``[main] vessel``, ``[supply] vessel``)."""
    from dataclasses import replace

    from shipsync.ship.vessel import PRESETS

    return Display(tuple((ship, replace(PAPER_HULL, L=PRESETS[sc.ship(ship).vessel].L)) for ship in SHIPS),
                   tf_hz=tf_hz)


# --------------------------------------------------------------------------------------------
# the schemas
# --------------------------------------------------------------------------------------------

@cache
def proto_class(kind: str) -> Any:
    """The official generated class of a display kind."""
    if kind == TRANSFORM_KIND:
        from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform

        return FrameTransform
    if kind == SCENE_KIND:
        from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

        return SceneUpdate
    raise KeyError(kind)


@cache
def descriptor_set(kind: str) -> bytes:
    """Serialized ``FileDescriptorSet`` of a display kind (with its dependencies): the MCAP schema data."""
    return file_descriptor_set(proto_class(kind).DESCRIPTOR.file)


# --------------------------------------------------------------------------------------------
# transforms
# --------------------------------------------------------------------------------------------

def _varint(n: int) -> bytes:
    out = bytearray()
    while n > 0x7F:
        out.append((n & 0x7F) | 0x80)
        n >>= 7
    out.append(n)
    return bytes(out)


# the few sub-second parts of the ticks repeat, and each second of a run for its ticks; bounded: an
# unbounded cache kept every second of a run (a day's run: 86 400 entries, ~10 MiB)
_small_varint = lru_cache(maxsize=SMALL_VARINTS)(_varint)
_last_stamp: tuple[int, bytes] = (-1, b"")  # both ships' transforms of a tick share it


def _timestamp(ns: int) -> bytes:
    """Field 1, a ``google.protobuf.Timestamp`` of ``ns`` ≥ 0 (seconds and nanos, zeros left out)."""
    global _last_stamp
    last = _last_stamp  # one tuple, replaced whole: safe if two threads encode
    if last[0] == ns:
        return last[1]
    sec, nanos = divmod(ns, 1_000_000_000)
    body = (b"\x08" + _small_varint(sec) if sec else b"") + (b"\x10" + _small_varint(nanos) if nanos else b"")
    out = b"\x0a" + _SMALL[len(body)] + body  # at most 17 bytes
    _last_stamp = (ns, out)
    return out


_SMALL = [bytes((i,)) for i in range(128)]


@cache
def _frames(parent: str, child: str) -> bytes:
    p, c = parent.encode(), child.encode()
    return b"\x12" + _varint(len(p)) + p + b"\x1a" + _varint(len(c)) + c


# translation (Vector3, 27 bytes) then rotation (Quaternion, 36 bytes): every field written, zeros too
_TR = struct.Struct("<BBBdBdBdBBBdBdBdBd")
_tr_pack = _TR.pack


def encode_transform(ns: int, parent: str, child: str, t: tuple[float, float, float],
                     q: tuple[float, float, float, float]) -> bytes:
    """``foxglove.FrameTransform`` bytes: ``parent → child`` at ``ns``, translation ``t``, rotation ``q``
    (x, y, z, w)."""
    return _timestamp(ns) + _frames(parent, child) + _tr_pack(
        0x22, 27, 0x09, t[0], 0x11, t[1], 0x19, t[2], 0x2A, 36, 0x09, q[0], 0x11, q[1], 0x19, q[2], 0x21, q[3])


def ship_transform(ns: int, ship: str, eta: tuple[float, float, float] | Any) -> bytes:
    """``world → ship`` for a ship at η = (N, E, ψ): translation (N, E, 0), ψ about world's z (down)."""
    half = 0.5 * eta[2]
    return _timestamp(ns) + _frames(WORLD, ship) + _tr_pack(
        0x22, 27, 0x09, eta[0], 0x11, eta[1], 0x19, 0.0,
        0x2A, 36, 0x09, 0.0, 0x11, 0.0, 0x19, math.sin(half), 0x21, math.cos(half))


def enu_transform(ns: int) -> bytes:
    """``enu → world``: the fixed rotation that shows the NED world upright (see the module docstring)."""
    return encode_transform(ns, ENU, WORLD, (0.0, 0.0, 0.0), ENU_TO_WORLD)


# --------------------------------------------------------------------------------------------
# the scene
# --------------------------------------------------------------------------------------------

def hull_mesh(hull: Hull, n: int = WATERLINE_SEGMENTS) -> tuple[list[tuple[float, float, float]], list[int]]:
    """The hull as a closed triangle mesh in the body frame (x forward, y starboard, z down): the
    waterline polygon at z = 0 and again at the keel, z = T, joined by the sides. Returns the points and
    the indices (three a triangle), wound counter-clockwise seen from outside (normals outward)."""
    wl = hull.waterline(n)  # convex: stern tip, starboard side, bow tip, port side
    m = len(wl)
    pts = [(x, y, 0.0) for x, y in wl] + [(x, y, hull.T) for x, y in wl]
    idx: list[int] = []
    for i in range(1, m - 1):      # the waterline plane, seen from above (−z): a fan
        idx += [0, i, i + 1]
    for i in range(1, m - 1):      # the bottom, seen from below (+z)
        idx += [m, m + i + 1, m + i]
    for i in range(m):             # the sides
        j = (i + 1) % m
        idx += [i, m + i, j, j, m + i, m + j]
    return pts, idx


def scene_update(ns: int, display: Display) -> bytes:
    """``foxglove.SceneUpdate`` bytes with one entity per ship (:func:`scene_message`) at ``ns``: the
    entities built once, each with its timestamp (field 1, written first) put in front."""
    out = bytearray()
    stamp = _timestamp(ns)
    for rest in _entities(display):
        e = stamp + rest
        out += b"\x12" + _varint(len(e)) + e
    return bytes(out)


@cache
def _entities(display: Display) -> tuple[bytes, ...]:
    """Each entity of :func:`scene_message` serialized without its timestamp."""
    return tuple(e.SerializeToString() for e in scene_message(None, display).entities)


def scene_message(ns: int | None, display: Display) -> Any:
    """The ``foxglove.SceneUpdate`` message (official class) with one entity per ship: its hull and its
    name, in its own frame; timestamp ``ns`` (None: left unset)."""
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    upd = SceneUpdate()
    for ship, hull in display.hulls:
        e = upd.entities.add()
        if ns is not None:
            e.timestamp.seconds, e.timestamp.nanos = divmod(ns, 1_000_000_000)
        e.frame_id = ship
        e.id = f"hull/{ship}"
        e.frame_locked = True  # moves with the ship's frame; lifetime left 0: until replaced
        for k, v in (("length_m", hull.L), ("beam_m", hull.B), ("draft_m", hull.T)):
            kv = e.metadata.add()
            kv.key, kv.value = k, f"{v:g}"
        r, g, b = COLORS.get(ship, (0.7, 0.7, 0.7))
        tri = e.triangles.add()
        tri.pose.orientation.w = 1.0
        tri.color.r, tri.color.g, tri.color.b, tri.color.a = r, g, b, 0.9
        pts, idx = hull_mesh(hull)
        for x, y, z in pts:
            p = tri.points.add()
            p.x, p.y, p.z = x, y, z
        tri.indices.extend(idx)
        txt = e.texts.add()
        txt.pose.position.z = -(hull.T + 4.0)  # above the deck (z is down)
        txt.pose.orientation.w = 1.0
        txt.billboard = True
        txt.font_size = 14.0
        txt.scale_invariant = True
        txt.color.r, txt.color.g, txt.color.b, txt.color.a = r, g, b, 1.0
        txt.text = ship
    return upd
