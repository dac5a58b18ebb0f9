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
import json
import pickle
from pathlib import Path
from typing import Any
from xml.etree.ElementTree import Element, SubElement

from pythonfmu import Fmi2Causality, Fmi2Slave
from pythonfmu.enums import Fmi2Initial, Fmi2Status, Fmi2Variability
from pythonfmu.variables import Boolean, Integer, Real
from shipsync.config.scenario import load_scenario
from shipsync.fmi.names import UNITS, Variable, build, flatten, gather, published, variables
from shipsync.nodes.graph import NODES
from shipsync.nodes.registry import build_node

CONFIG = "shipsync_fmu.json"
SCENARIO = "scenario.toml"
_KINDS = {"Real": Real, "Integer": Integer, "Boolean": Boolean}
_ZERO = {"Real": 0.0, "Integer": 0, "Boolean": False}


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
        self.seed = self.sc.seed
        self.dt = self.sc.dt
        self.tick_hz = self.sc.tick_hz
        self.duration_s = self.sc.duration_s
        self.node = build_node(self.node_name, self.sc)  # its inputs can depend on the scenario (the law)
        self.k = -1
        self.units: dict[str, str] = {}
        self.register_variable(Integer("seed", causality=Fmi2Causality.parameter, variability=Fmi2Variability.fixed,
                                       description="random seed of the node's streams (the scenario's)"))
        for name, what in (("dt", "tick (communication step), s"), ("tick_hz", "ticks per second"),
                           ("duration_s", "the scenario's duration (the helm's plan covers it), s")):
            self.register_variable(Real(name, causality=Fmi2Causality.calculatedParameter,
                                        variability=Fmi2Variability.fixed, initial=Fmi2Initial.calculated,
                                        description=f"{what}; fixed by the scenario the FMU was exported with"))
            self.units[name] = {"dt": "s", "duration_s": "s"}.get(name, "")
        self.ins: dict[str, list[Any]] = {}
        self.outs: dict[str, list[Any]] = {}
        for key in self.node.inputs:
            self.ins[key] = self._register(key, Fmi2Causality.input)
        for key in published(self.node.outputs):
            self.outs[key] = self._register(key, Fmi2Causality.output)

    def _register(self, key: str, causality: Fmi2Causality) -> list[Any]:
        vs = variables(key)
        vals: list[Any] = [_ZERO[v.type] for v in vs]
        for i, v in enumerate(vs):
            self._add(v, causality, vals, i)
        return vals

    def _add(self, v: Variable, causality: Fmi2Causality, vals: list[Any], i: int) -> None:
        # discrete: a value changes at communication points only, once per tick
        kw: dict[str, Any] = {"causality": causality, "description": v.description,
                              "variability": Fmi2Variability.discrete, "getter": lambda: vals[i]}
        if causality == Fmi2Causality.input:
            kw["setter"] = lambda x: vals.__setitem__(i, x)
        else:
            kw["initial"] = Fmi2Initial.calculated
        self.register_variable(_KINDS[v.type](v.name, **kw), nested=False)
        if v.unit:
            self.units[v.name] = v.unit

    # --- the FMI calls ---------------------------------------------------------------------------------

    def exit_initialization_mode(self) -> None:
        if self.seed != self.sc.seed:
            self.sc = self.sc.with_overrides(seed=int(self.seed))
            self.node = build_node(self.node_name, self.sc)
        self.k = 0
        self._publish(self.node.step(0, {}))

    def do_step(self, current_time: float, step_size: float) -> bool:
        if abs(step_size - self.dt) > 1e-9 * self.dt:
            self.log(f"{self.modelName}: communication step {step_size!r} s: this FMU steps the scenario's dt = "
                     f"{self.dt!r} s only", Fmi2Status.error)
            return False
        k = self.k + 1
        if abs(current_time - (k - 1) * self.dt) > 1e-6 * self.dt:
            self.log(f"{self.modelName}: doStep at t = {current_time!r} s, expected {(k - 1) * self.dt!r} s "
                     f"(tick {k}): steps must follow one another from t = 0", Fmi2Status.error)
            return False
        inbox: dict[str, Any] = {}
        for key, vals in self.ins.items():
            if vals[1] > 0:  # seq: something was published on the key
                inbox[key] = build(key, gather(key, vals))
        self.k = k
        self._publish(self.node.step(k, inbox))
        return True

    def _publish(self, out: list[tuple[str, Any]]) -> None:
        for key, msg in out:
            vals = self.outs.get(key)
            if vals is not None:
                vals[:] = flatten(key, msg)

    # --- state save and restore: the whole node, pickled (JSON-safe, so serializable too) --------------

    def _get_fmu_state(self) -> dict[str, Any]:
        blob = pickle.dumps((self.node, self.sc, self.k, self.seed, self.ins, self.outs))
        return {"shipsync": base64.b64encode(blob).decode("ascii")}

    def _set_fmu_state(self, state: dict[str, Any]) -> None:
        node, sc, k, seed, ins, outs = pickle.loads(base64.b64decode(state["shipsync"]))
        self.node, self.sc, self.k, self.seed = node, sc, k, seed
        for mine, saved in ((self.ins, ins), (self.outs, outs)):
            for key, vals in mine.items():
                vals[:] = saved[key]  # in place: the variables' getters hold these lists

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
