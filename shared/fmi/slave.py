"""The inside of an exported FMU: a pythonfmu slave that steps one shipsync node, one tick per doStep.

An FMU built by :mod:`shipsync.fmi.export` holds this module's class (``resources/shipsync_NODE.py``
subclasses :class:`NodeSlave`), the scenario (``resources/scenario.toml``, bases merged in) and which node
it is (``resources/shipsync_fmu.json``). It runs in any FMI 2.0 co-simulation master whose process has a
Python with shipsync installed (pythonfmu embeds the interpreter it finds).

Schedule (the same as shipsync's): the outputs after ``fmi2ExitInitializationMode`` are the node's tick 0
(``step(0, {})``); ``fmi2DoStep(t, h)`` is tick ``k = t/h + 1``, read from the inputs as they stand, i.e.
what the other FMUs published at tick k − 1 in a Jacobi master such as libcosim's fixed-step algorithm.
The step must be the scenario's dt. Inputs whose ``seq`` is 0 are "nothing published yet" (absent from
the inbox).
"""

from __future__ import annotations

import base64
import io
import json
import pickle
import types
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any
from xml.etree.ElementTree import Element, SubElement

from pythonfmu import Fmi2Causality, Fmi2Slave
from pythonfmu.enums import Fmi2Initial, Fmi2Status, Fmi2Variability
from pythonfmu.variables import Boolean, Integer, Real
from shipsync.config.scenario import load_scenario
from shipsync.fmi.names import UNITS, Variable, prefix, published, reader, variables, writer
from shipsync.nodes.graph import NODES
from shipsync.nodes.registry import build_node
from shipsync.ship import rk4

CONFIG = "shipsync_fmu.json"
SCENARIO = "scenario.toml"
_KINDS = {"Real": Real, "Integer": Integer, "Boolean": Boolean}
_ZERO = {"Real": 0.0, "Integer": 0, "Boolean": False}


class _Pickler(pickle.Pickler):
    """Pickles the nodes' unrolled RK4 kernels (compiled closures, :func:`shipsync.ship.rk4.build`) as the
    recipe that builds them again."""

    def reducer_override(self, obj: Any) -> Any:
        recipe = getattr(obj, "recipe", None) if isinstance(obj, types.FunctionType) else None
        if recipe is not None:
            return rk4.build, recipe
        return NotImplemented


class _Inbox(Mapping[str, Any]):
    """The node's inbox over the input variables: a key whose ``seq`` is 0 is absent (nothing published
    yet), and a message is made from the values when the node first asks for it in a tick (a plant without
    the ships' interaction never reads the other ship's state). One per slave, cleared every tick, as the
    sim's shared inbox is updated in place."""

    __slots__ = ("_made", "_makers", "_v")

    def __init__(self, v: list[Any], ins: list[tuple[str, int, Callable[[Any], Any]]]) -> None:
        self._v = v
        self._makers = {key: (seq, make) for key, seq, make in ins}
        self._made: dict[str, Any] = {}

    def clear(self) -> None:
        self._made.clear()

    def get(self, key: str, default: Any = None) -> Any:
        msg = self._made.get(key)
        if msg is None:
            at = self._makers.get(key)
            if at is None or self._v[at[0]] <= 0:
                return default
            msg = self._made[key] = at[1](self._v)
        return msg

    def __getitem__(self, key: str) -> Any:
        msg = self.get(key)
        if msg is None:
            raise KeyError(key)
        return msg

    def __contains__(self, key: object) -> bool:
        at = self._makers.get(key) if isinstance(key, str) else None
        return at is not None and self._v[at[0]] > 0

    def __iter__(self) -> Iterator[str]:
        return (key for key in self._makers if key in self)

    def __len__(self) -> int:
        return sum(1 for _ in self)


class NodeSlave(Fmi2Slave):
    """One node of the graph as an FMI 2.0 co-simulation slave."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        res = Path(self.resources)
        cfg = json.loads((res / CONFIG).read_text(encoding="utf-8"))
        self.node_name: str = cfg["node"]
        self.modelName = cfg["model"]
        self.description = f"shipsync node {self.node_name} ({NODES[self.node_name].role}), scenario {cfg['scenario']}"
        self.sc = load_scenario(res / SCENARIO)
        self.node = self._build()  # its inputs can depend on the scenario (the law)
        self._dt = self.sc.dt  # (not "dt": pythonfmu would make an attribute of the variable's name settable)
        self.k = -1
        self.units: dict[str, str] = {}
        # every variable's value, at self.at[its value reference]: the getters and setters, and get/set below
        self.v: list[Any] = []
        self.at: dict[int, int] = {}  # value reference → index in self.v
        self.register_variable(Integer("seed", causality=Fmi2Causality.parameter, variability=Fmi2Variability.fixed,
                                       description="random seed of the node's streams (the scenario's)",
                                       getter=lambda: self.v[0], setter=lambda x: self.v.__setitem__(0, x)))
        self.at[self.vars[len(self.vars) - 1].value_reference] = 0
        self.v.append(self.sc.seed)
        for name, what in (("dt", "tick (communication step), s"), ("tick_hz", "ticks per second"),
                           ("duration_s", "the scenario's duration (the helm's plan covers it), s")):
            i = len(self.v)
            self.register_variable(Real(name, causality=Fmi2Causality.calculatedParameter,
                                        variability=Fmi2Variability.fixed, initial=Fmi2Initial.calculated,
                                        description=f"{what}; fixed by the scenario the FMU was exported with",
                                        getter=lambda i=i: self.v[i]))
            self.at[self.vars[len(self.vars) - 1].value_reference] = i
            self.v.append(float(getattr(self.sc, name)))
            self.units[name] = {"dt": "s", "duration_s": "s"}.get(name, "")
        # inputs and outputs: registered key by key, field by field (the model description's order), but kept
        # in self.v by direction and type, each run contiguous: the master's usual call (all inputs of a type,
        # or all outputs, in value-reference order) is then one slice of self.v (see get_real/set_real)
        ins = [(key, v) for key in self.node.inputs for v in variables(key)]
        outs = [(key, v) for key in published(self.node.outputs) for v in variables(key)]
        groups = ((Fmi2Causality.input, "in", ins), (Fmi2Causality.output, "out", outs))
        place: dict[tuple[str, str], int] = {}  # (key, variable name) → its index in self.v
        span: dict[tuple[str, str], tuple[int, int]] = {}  # (in|out, type) → its run v[a:b]
        for _, way, group in groups:
            for kind in _KINDS:
                a = len(self.v)
                for key, v in group:
                    if v.type == kind:
                        place[key, v.name] = len(self.v)
                        self.v.append(_ZERO[kind])
                if len(self.v) > a:
                    span[way, kind] = (a, len(self.v))
        self.runs: dict[tuple[str, str], tuple[list[int], int, int]] = {}  # (in|out, type) → its vrs, v[a:b]
        for causality, way, group in groups:
            for key, v in group:
                vr = self._add(v, causality, place[key, v.name])
                self.runs.setdefault((way, v.type), ([], *span[way, v.type]))[0].append(vr)
        # inputs: (key, the position of its seq, the message from the values); outputs: the values from a message
        self.ins: list[tuple[str, int, Callable[[Any], Any]]] = []
        self.outs: dict[str, Callable[[Any, list[Any]], None]] = {}
        for key in self.node.inputs:
            p = {v.name: place[key, v.name] for v in variables(key)}
            self.ins.append((key, p[f"{prefix(key)}.seq"], reader(key, p)))
        self.inbox = _Inbox(self.v, self.ins)
        for key in published(self.node.outputs):
            self.outs[key] = writer(key, {v.name: place[key, v.name] for v in variables(key)})
        self.kinds = {t: frozenset(vr for vr, var in self.vars.items() if isinstance(var, cls))
                      for t, cls in _KINDS.items()}
        self.writable = frozenset(vr for vr, var in self.vars.items() if var.setter is not None)
        self._in_real, self._in_integer, self._in_boolean = (self._run("in", t) for t in _KINDS)
        self._out_real, self._out_integer, self._out_boolean = (self._run("out", t) for t in _KINDS)

    def _build(self) -> Any:
        node = build_node(self.node_name, self.sc)
        # what no FMU variable carries (see names.published) is not made: poses, thruster and reference status
        for flag in ("publish_pose", "publish_status"):
            if hasattr(node, flag):
                setattr(node, flag, False)
        return node

    def _add(self, v: Variable, causality: Fmi2Causality, i: int) -> int:
        """Registers the variable, its value at self.v[i]; returns its value reference."""
        # discrete: a value changes at communication points only, once per tick
        vals = self.v
        kw: dict[str, Any] = {"causality": causality, "description": v.description,
                              "variability": Fmi2Variability.discrete, "getter": lambda: vals[i]}
        if causality == Fmi2Causality.input:
            kw["setter"] = lambda x: vals.__setitem__(i, x)
        else:
            kw["initial"] = Fmi2Initial.calculated
        var = _KINDS[v.type](v.name, **kw)
        self.register_variable(var, nested=False)
        self.at[var.value_reference] = i
        if v.unit:
            self.units[v.name] = v.unit
        return int(var.value_reference)

    # --- get and set: pythonfmu calls these once per type and direction with all the references. The
    # defaults call a getter (a lambda) and isinstance per variable; here the master's usual call, all the
    # inputs or all the outputs of a type in value-reference order, is one slice of self.v, and any other
    # call goes variable by variable with one type check

    def _run(self, way: str, kind: str) -> tuple[list[int] | None, int, int]:
        return self.runs.get((way, kind), (None, 0, 0))

    def _get_each(self, kind: str, vrs: list[int]) -> list[Any]:
        if not self.kinds[kind].issuperset(vrs):
            raise TypeError(f"a value reference of {vrs} is not of type {kind}")
        v, at = self.v, self.at
        return [v[at[vr]] for vr in vrs]

    def _set_each(self, kind: str, vrs: list[int], values: list[Any]) -> None:
        if not self.kinds[kind].issuperset(vrs):
            raise TypeError(f"a value reference of {vrs} is not of type {kind}")
        if not self.writable.issuperset(vrs):
            raise TypeError(f"a value reference of {vrs} cannot be set")
        v, at = self.v, self.at
        for vr, x in zip(vrs, values, strict=True):
            v[at[vr]] = bool(x) if kind == "Boolean" else x

    def get_real(self, vrs: list[int]) -> list[float]:
        run, a, b = self._out_real
        return self.v[a:b] if vrs == run else self._get_each("Real", vrs)

    def get_integer(self, vrs: list[int]) -> list[int]:
        run, a, b = self._out_integer
        return self.v[a:b] if vrs == run else self._get_each("Integer", vrs)

    def get_boolean(self, vrs: list[int]) -> list[bool]:
        run, a, b = self._out_boolean
        return self.v[a:b] if vrs == run else self._get_each("Boolean", vrs)

    def set_real(self, vrs: list[int], values: list[float]) -> None:
        run, a, b = self._in_real
        if vrs == run and len(values) == b - a:
            self.v[a:b] = values
        else:
            self._set_each("Real", vrs, values)

    def set_integer(self, vrs: list[int], values: list[int]) -> None:
        run, a, b = self._in_integer
        if vrs == run and len(values) == b - a:
            self.v[a:b] = values
        else:
            self._set_each("Integer", vrs, values)

    def set_boolean(self, vrs: list[int], values: list[bool]) -> None:
        run, a, b = self._in_boolean
        if vrs == run and len(values) == b - a:
            self.v[a:b] = map(bool, values)
        else:
            self._set_each("Boolean", vrs, values)

    # --- the FMI calls ---------------------------------------------------------------------------------

    def exit_initialization_mode(self) -> None:
        if self.v[0] != self.sc.seed:
            self.sc = self.sc.with_overrides(seed=int(self.v[0]))
            self.node = self._build()
        self.k = 0
        self._publish(self.node.step(0, {}))

    def do_step(self, current_time: float, step_size: float) -> bool:
        if abs(step_size - self._dt) > 1e-9 * self._dt:
            self.log(f"{self.modelName}: communication step {step_size!r} s: this FMU steps the scenario's dt = "
                     f"{self._dt!r} s only", Fmi2Status.error)
            return False
        k = self.k + 1
        if abs(current_time - (k - 1) * self._dt) > 1e-6 * self._dt:
            self.log(f"{self.modelName}: doStep at t = {current_time!r} s, expected {(k - 1) * self._dt!r} s "
                     f"(tick {k}): steps must follow one another from t = 0", Fmi2Status.error)
            return False
        v = self.v
        self.inbox.clear()  # this tick's inputs, each message made when the node first asks for it
        self.k = k
        outs = self.outs
        for key, msg in self.node.step(k, self.inbox):  # (_publish, in line: this runs every tick)
            put = outs.get(key)
            if put is not None:
                put(msg, v)
        return True

    def _publish(self, out: list[tuple[str, Any]]) -> None:
        for key, msg in out:
            put = self.outs.get(key)
            if put is not None:
                put(msg, self.v)

    # --- state save and restore: the whole node, pickled (JSON-safe, so serializable too) --------------

    def _get_fmu_state(self) -> dict[str, Any]:
        buf = io.BytesIO()
        _Pickler(buf).dump((self.node, self.sc, self.k, self.v))
        blob = buf.getvalue()
        return {"shipsync": base64.b64encode(blob).decode("ascii")}

    def _set_fmu_state(self, state: dict[str, Any]) -> None:
        node, sc, k, v = pickle.loads(base64.b64decode(state["shipsync"]))
        self.node, self.sc, self.k = node, sc, k
        self.v[:] = v  # in place: the getters, setters and readers hold this list

    # --- the model description: units, and the initial unknowns pythonfmu leaves out ------------------

    def to_xml(self, model_options: dict[str, str] | None = None) -> Element:
        root = super().to_xml(model_options or {})
        used = sorted({u for u in self.units.values() if u})
        defs = Element("UnitDefinitions")
        for u in used:
            SubElement(SubElement(defs, "Unit", name=u), "BaseUnit", {d: str(e) for d, e in UNITS[u].items()})
        root.insert(list(root).index(root.find("CoSimulation")) + 1, defs)
        initial: list[int] = []
        for i, sv in enumerate(root.find("ModelVariables") or ()):
            name = sv.get("name", "")
            real = sv.find("Real")
            if real is not None and self.units.get(name):
                real.set("unit", self.units[name])
            if sv.get("causality") in ("output", "calculatedParameter"):
                initial.append(i + 1)
        structure = root.find("ModelStructure")
        if structure is not None and initial:
            iu = SubElement(structure, "InitialUnknowns")
            for i in initial:
                SubElement(iu, "Unknown", index=str(i), dependencies="")
        return root
