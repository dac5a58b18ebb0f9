"""The one naming rule between the bus contract's messages and an FMU's scalar variables.

A message on key ``K`` (``cmd/supply``) becomes the variables ``{K with / → _}.{field}`` for a scalar field
and ``{K}.{field}.{c}`` for a 3-vector, ``c`` in the contract's ``Dof3`` components ``x, y, yaw``
(surge/north, sway/east, yaw)::

    cmd/supply  Command.tau      → cmd_supply.tau.x, cmd_supply.tau.y, cmd_supply.tau.yaw
    state/main  ShipState.stamp  → state_main.stamp
    est         Estimate.corrected → est.corrected

float → Real, int → Integer, bool → Boolean, fields in the dataclass's order. Left out: the string fields
(``source``, ``ship`` and ``Mode.reason``: a key's producer and ship are known from the key) and
``origin_ns`` (a wall-clock latency probe, 64 bits, which an FMI 2.0 Integer cannot hold). ``seq`` doubles
as the "published" flag: 0 until the first message, then it counts up with every message on the key.

Everything here is derived from :mod:`shipsync.wire.contract`'s dataclasses: a field added there gets its
variables without a change here (a float 3-vector named like the existing ones gets their units too).
"""

from __future__ import annotations

import dataclasses
import typing
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import cache
from typing import Any

from shipsync.nodes.graph import producer_of
from shipsync.wire.contract import FIELD_NUMBERS, MESSAGES, Vec3, kind_for_suffix

COMPONENTS: tuple[str, ...] = tuple(FIELD_NUMBERS["Dof3"])  # x, y, yaw: the wire's own names
LEFT_OUT = frozenset({"source", "ship", "reason", "origin_ns"})
FILLED = frozenset({"stamp", "seq"})  # an imported FMU may lack them: k·dt and "every tick" stand in

# SI units (FMI 2.0 BaseUnit exponents) of the unit names used below
UNITS: dict[str, dict[str, int]] = {
    "s": {"s": 1}, "m": {"m": 1}, "rad": {"rad": 1},
    "m/s": {"m": 1, "s": -1}, "rad/s": {"rad": 1, "s": -1},
    "m/s2": {"m": 1, "s": -2}, "rad/s2": {"rad": 1, "s": -2},
    "N": {"kg": 1, "m": 1, "s": -2}, "N.m": {"kg": 1, "m": 2, "s": -2},
}
_POSE, _RATE, _ACCEL, _FORCE = ("m", "m", "rad"), ("m/s", "m/s", "rad/s"), ("m/s2", "m/s2", "rad/s2"), \
    ("N", "N", "N.m")
_WHAT = {"eta": "pose [x, y, ψ] (earth-fixed NED)", "nu": "body velocity [u, v, r]",
         "tau": "applied body force [X, Y, N]", "tau_env": "environmental body force [X, Y, N]",
         "nu_dot": "body acceleration", "tau_cmd": "commanded body force (before saturation)",
         "tau_sat": "", "stamp": "sim time the message stands for", "seq": "message count on the key (0: none yet)",
         "e": "measured synchronization error", "eta_s": "measured supply pose", "mode": "ModeKind"}


@dataclass(frozen=True, slots=True)
class Variable:
    """One scalar of a message: its FMI name and type, and where it sits in the message."""

    name: str          # cmd_supply.tau.x
    key: str           # cmd/supply
    field: str         # tau
    index: int | None  # component of a 3-vector, None for a scalar field
    type: str          # Real, Integer, Boolean
    unit: str          # one of UNITS, "" for none
    description: str
    required: bool     # the message cannot be built without it (a field with no default, not FILLED)


def published(node_outputs: tuple[str, ...]) -> tuple[str, ...]:
    """The outputs an FMU carries: ``pose/{ship}`` is ``state/{ship}`` again, for viewers only, and
    ``thrusters/{ship}`` and ``refs/{ship}`` are several messages a tick, for listeners only."""
    return tuple(o for o in node_outputs if not o.startswith(("pose/", "thrusters/", "refs/")))


def prefix(key: str) -> str:
    """``cmd/supply`` → ``cmd_supply``."""
    return key.replace("/", "_")


def _units(field: str) -> tuple[str, str, str]:
    if field.startswith("tau"):
        return _FORCE
    if "ddot" in field or field == "nu_dot":
        return _ACCEL
    if "dot" in field or field == "nu":
        return _RATE
    return _POSE


@cache
def variables(key: str) -> tuple[Variable, ...]:
    """The scalar variables of the message on ``key``, in the dataclass's field order."""
    kind = kind_for_suffix(key)
    cls = MESSAGES[kind]
    hints = typing.get_type_hints(cls)
    out: list[Variable] = []
    for f in dataclasses.fields(cls):
        if f.name in LEFT_OUT:
            continue
        t = hints[f.name]
        required = (f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
                    and f.name not in FILLED)
        what = _WHAT.get(f.name, f.name.replace("_", " "))
        if t == Vec3:
            for i, (c, u) in enumerate(zip(COMPONENTS, _units(f.name), strict=True)):
                out.append(Variable(f"{prefix(key)}.{f.name}.{c}", key, f.name, i, "Real", u,
                                    f"{kind}.{f.name}[{i}] on {key}: {what}", required))
            continue
        ftype = {float: "Real", int: "Integer", bool: "Boolean"}.get(t)
        if ftype is None:
            raise TypeError(f"{kind}.{f.name}: type {t} has no FMI counterpart (add it to LEFT_OUT or here)")
        unit = "s" if f.name == "stamp" or f.name.endswith("_s") else ""
        out.append(Variable(f"{prefix(key)}.{f.name}", key, f.name, None, ftype, unit,
                            f"{kind}.{f.name} on {key}: {what}", required))
    return tuple(out)


def flatten(key: str, msg: Any) -> list[Any]:
    """A message → the values of :func:`variables` (same order)."""
    vals: list[Any] = []
    for v in variables(key):
        x = getattr(msg, v.field)
        vals.append(x if v.index is None else x[v.index])
    return vals


def build(key: str, values: dict[str, Any]) -> Any:
    """Field name → value (3-vectors as tuples) → the message on ``key``, its producer and ship filled in
    from the key."""
    cls = MESSAGES[kind_for_suffix(key)]
    names = {f.name for f in dataclasses.fields(cls)}
    kw = dict(values)
    if "source" in names:
        kw["source"] = producer_of(key) or ""
    if "ship" in names:
        kw["ship"] = key.partition("/")[2]
    return cls(**kw)


def gather(key: str, values: Sequence[Any]) -> dict[str, Any]:
    """The values of :func:`variables` → field name → value, 3-vectors as tuples (fields absent from
    ``values``' ``None`` entries are left out)."""
    out: dict[str, Any] = {}
    vec: dict[str, list[Any]] = {}
    for v, x in zip(variables(key), values, strict=True):
        if x is None:
            continue
        if v.index is None:
            out[v.field] = x
        else:
            vec.setdefault(v.field, [0.0, 0.0, 0.0])[v.index] = x
    out.update((f, (c[0], c[1], c[2])) for f, c in vec.items())
    return out


# --- the hot path: a key's variables at fixed positions of one flat value list ----------------------
# reader and writer are gather + build and flatten with the layout worked out once, as straight-line
# functions compiled from the contract's own field names (tests/test_fmi.py shows them equal to those)

def _compiled(name: str, source: str, scope: dict[str, Any]) -> Any:
    exec(source, scope)  # the source is made from the contract's field names and integer positions only
    fn = scope[name]
    fn.source = source  # what it runs, for reading and for the test
    return fn


def reader(key: str, positions: dict[str, int], filled: tuple[str, ...] = ()) -> Callable[..., Any]:
    """A function ``(values, *filled) → message on key``, taking each variable named in ``positions``
    (name → index into ``values``) and the fields ``filled`` (``stamp``, ``seq``) from its further
    arguments; :func:`gather` + :func:`build` in one call, e.g. for ``cmd/supply`` at 0…7::

        def make(values):
            return Command(values[0], 'controller', values[1], 'supply', (values[2], values[3], values[4]), …)
    """
    cls = MESSAGES[kind_for_suffix(key)]
    names = {f.name for f in dataclasses.fields(cls)}
    fixed: dict[str, Any] = {}
    if "source" in names:
        fixed["source"] = producer_of(key) or ""
    if "ship" in names:
        fixed["ship"] = key.partition("/")[2]
    terms: dict[str, str] = {}
    vectors: dict[str, list[int]] = {}
    for v in variables(key):
        p = positions.get(v.name)
        if p is None or v.field in filled:
            continue
        if v.index is None:
            terms[v.field] = f"bool(values[{p}])" if v.type == "Boolean" else f"values[{p}]"
        else:
            vectors.setdefault(v.field, [-1, -1, -1])[v.index] = p
    for f, (a, b, c) in vectors.items():
        if -1 in (a, b, c):
            raise ValueError(f"{key}: a 3-vector needs all of its components")
        terms[f] = f"(values[{a}], values[{b}], values[{c}])"
    unknown = [f for f in filled if f not in names]
    if unknown:
        raise ValueError(f"{key}: {cls.__name__} has no field {unknown[0]!r}")
    terms.update((f, f) for f in filled)
    terms.update((f, repr(x)) for f, x in fixed.items())
    # positional, in the dataclass's order (a class called with keywords builds a dict of them per call): a
    # field before the last one given that has no variable takes its default (origin_ns)
    fields = dataclasses.fields(cls)
    last = max(i for i, fld in enumerate(fields) if fld.name in terms)
    scope: dict[str, Any] = {"cls": cls}
    given: list[str] = []
    for fld in fields[:last + 1]:
        if fld.name in terms:
            given.append(terms[fld.name])
        elif fld.default is not dataclasses.MISSING:
            scope[f"_default_{fld.name}"] = fld.default
            given.append(f"_default_{fld.name}")
        elif fld.default_factory is not dataclasses.MISSING:
            scope[f"_factory_{fld.name}"] = fld.default_factory
            given.append(f"_factory_{fld.name}()")
        else:
            raise ValueError(f"{key}: no variable for {cls.__name__}.{fld.name}, which has no default")
    args = ", ".join(("values", *filled))
    return _compiled("make", f"def make({args}):\n    return cls({', '.join(given)})\n", scope)


def writer(key: str, positions: dict[str, int]) -> Callable[[Any, list[Any]], None]:
    """A function ``(message, values)`` that writes the message's variables named in ``positions`` (name →
    index) into ``values``; :func:`flatten` in one call."""
    lines: list[str] = []
    vec_read: set[str] = set()
    for v in variables(key):
        p = positions.get(v.name)
        if p is None:
            continue
        if v.index is None:
            lines.append(f"values[{p}] = msg.{v.field}")
            continue
        if v.field not in vec_read:
            vec_read.add(v.field)
            lines.append(f"_{v.field} = msg.{v.field}")
        lines.append(f"values[{p}] = _{v.field}[{v.index}]")
    body = "".join(f"    {line}\n" for line in lines) or "    pass\n"
    return _compiled("put", f"def put(msg, values):\n{body}", {})
