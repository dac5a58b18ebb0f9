"""Which implementation runs each node of the graph: the built-in ones, or the user's.

A node is one class: ``__init__(self, ctx: NodeContext)`` and ``step(self, k, inbox) -> outputs``
(docs/NODES.md has the whole contract). It is chosen per node or role, without touching the core, by

- ``--node controller=mypkg.pd:PDController`` on ``shipsync sim``, ``up`` and ``replay --rerun``;
- ``[nodes] controller = "mypkg.pd:PDController"`` in a scenario (or ``[nodes.controller]`` with ``use``
  and the node's own parameters);
- the name of an installed plug-in: a distribution that declares the class in the entry-point group
  ``shipsync.nodes`` (``[project.entry-points."shipsync.nodes"] pd = "mypkg.pd:PDController"``) is chosen
  with ``--node controller=pd``.

A node that is not built in runs inside :class:`CheckedNode`: what it returns is checked against the
contract every tick (its declared output keys, the message type of each key, finite floats), and
whatever it raises becomes a :class:`NodeError` naming the node, so a run stops with one line instead of a
traceback, and stops cleanly (the MCAP written so far is closed).
"""

from __future__ import annotations

import importlib
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

from shipsync.config.scenario import NodeChoice, Scenario
from shipsync.errors import UserError
from shipsync.nodes import builtin
from shipsync.nodes.graph import NODES, STEPPED, NodeSpec, nodes_named
from shipsync.wire.contract import ContractError, finite, kind_for_suffix

ENTRY_POINT_GROUP = "shipsync.nodes"
BUILTIN = "builtin"
FMU = "fmu:"
# an FMU-backed node (shipsync.fmi sits above this layer: loaded by name, as a plug-in is)
FMU_NODE = "shipsync.fmi.node:FmuNode"


class NodeError(UserError):
    """A node that cannot be loaded, raised in its step, or broke the contract (one line, naming it)."""


@runtime_checkable
class Node(Protocol):
    """What the engine and the services step (see docs/NODES.md)."""

    service: str
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]

    def step(self, k: int, inbox: Mapping[str, Any]) -> list[tuple[str, Any]]: ...


@dataclass(frozen=True, slots=True)
class NodeContext:
    """What a node is given when it is built."""

    scenario: Scenario   # the whole validated scenario, SI units inside
    spec: NodeSpec       # its place in the graph: name, role, ship, default inputs, outputs
    seed: int            # the run's seed; derive the node's own streams with :func:`seed_for`
    params: Mapping[str, Any] = field(default_factory=dict)  # its table in [nodes.NAME], less ``use``

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def ship(self) -> str | None:
        return self.spec.ship

    @property
    def dt(self) -> float:
        return self.scenario.dt

    def rng_seed(self) -> int:
        """This node's own random stream's seed (stable across processes)."""
        return builtin.seed_for(self.seed, self.name)


NodeFactory = Callable[[NodeContext], Node]


def _builtin(name: str) -> NodeFactory:
    role = NODES[name].role
    makers: dict[str, NodeFactory] = {
        "plant": lambda c: builtin.PlantNode(c.scenario, c.ship or "", c.seed),
        "sensor": lambda c: builtin.SensorNode(c.scenario, c.ship or "", c.seed),
        "observer": lambda c: builtin.ObserverNode(c.scenario, c.seed),
        "controller": lambda c: builtin.ControllerNode(c.scenario, c.seed),
        "helm": lambda c: builtin.HelmNode(c.scenario, c.seed),
        "monitor": lambda c: builtin.MonitorNode(c.scenario, c.seed),
    }
    return makers[role]


def _load(use: str, label: str) -> Any:
    """``package.module:Class``, an entry-point name or ``fmu:PATH`` → the class."""
    if use.startswith(FMU):
        use = FMU_NODE
    if ":" in use:
        module, _, attr = use.partition(":")
        try:
            mod = importlib.import_module(module)
        except ImportError as exc:
            raise NodeError(f"{label}: cannot import {module!r}: {exc}") from None
        obj = getattr(mod, attr, None)
        if obj is None:
            raise NodeError(f"{label}: module {module!r} has no {attr!r}")
        return obj
    found = [ep for ep in metadata.entry_points(group=ENTRY_POINT_GROUP) if ep.name == use]
    if not found:
        known = sorted({ep.name for ep in metadata.entry_points(group=ENTRY_POINT_GROUP)})
        raise NodeError(f"{label}: no installed plug-in {use!r} in entry-point group {ENTRY_POINT_GROUP!r} "
                        f"(installed: {', '.join(known) or 'none'}; or give package.module:Class)")
    try:
        return found[0].load()
    except (ImportError, AttributeError) as exc:
        raise NodeError(f"{label}: plug-in {use!r} ({found[0].value}) does not load: {exc}") from None


def choices(sc: Scenario) -> dict[str, NodeChoice]:
    """The chosen implementation of each stepped node that is not built in (checked against the graph)."""
    out: dict[str, NodeChoice] = {}
    # a role first, then a node of it: [nodes] plant = A with plant-supply = B gives the supply ship B
    for key in sorted(sc.nodes, key=lambda k: k in NODES):
        names = nodes_named(key)
        if not names:
            known = ", ".join(dict.fromkeys((*(NODES[n].role for n in STEPPED), *STEPPED)))
            raise NodeError(f"{sc.nodes[key].where or key}: no stepped node or role {key!r} (known: {known})")
        for name in names:
            out[name] = sc.nodes[key]
    return {n: c for n, c in out.items() if c.use != BUILTIN}


def check(sc: Scenario) -> dict[str, str]:
    """Every chosen implementation loads (before any process starts): node name → what runs it."""
    chosen = choices(sc)
    for name, c in chosen.items():
        _load(c.use, f"node {name} ({c.use})")
    return {name: c.use for name, c in chosen.items()}


def build_node(name: str, sc: Scenario, seed: int | None = None) -> Node:
    """The node behind a name of the graph, as the scenario (and ``--node``) chose it, seeded with the
    scenario's (or the given) seed."""
    spec = NODES.get(name)
    if spec is None or not spec.stepped:
        raise KeyError(f"unknown stepped node {name!r} (known: {', '.join(STEPPED)})")
    s = sc.seed if seed is None else seed
    choice = choices(sc).get(name)
    if choice is None:
        return _builtin(name)(NodeContext(sc, spec, s))
    label = f"node {name} ({choice.use})"
    cls = _load(choice.use, label)
    params = choice.options
    if choice.use.startswith(FMU):  # fmu:PATH[?map=FILE]: the FMU and its map are the node's parameters
        path, _, mapping = choice.use.removeprefix(FMU).partition("?map=")
        params = {**params, "fmu": path, **({"map": mapping} if mapping else {})}
        label = f"node {name} ({Path(path).name})"
    try:
        node = cls(NodeContext(sc, spec, s, params))
    except UserError:
        raise
    except Exception as exc:  # the user's constructor: any failure is reported as theirs, in one line
        raise NodeError(f"{label}: construction failed: {type(exc).__name__}: {exc}") from None
    # an FMU's node is shipsync's own (shipsync.fmi.node): it builds each message from the contract's own class
    # for its key and checks the FMU's floats itself, so of the checks only the exceptions' are left here
    return CheckedNode(node, spec, label, outputs_checked=choice.use.startswith(FMU))


def build_nodes(sc: Scenario, seed: int | None = None) -> dict[str, Node]:
    """Every stepped node of the graph, in :data:`~shipsync.nodes.graph.STEPPED` order."""
    return {name: build_node(name, sc, seed) for name in STEPPED}


class CheckedNode:
    """A user's node, held to the contract: its step's exceptions and every output are checked."""

    def __init__(self, node: Any, spec: NodeSpec, label: str, outputs_checked: bool = False) -> None:
        self.node, self.label = node, label
        self.outputs_checked = outputs_checked  # the node's outputs fit the contract by construction
        if not callable(getattr(node, "step", None)):
            raise NodeError(f"{label}: has no step(k, inbox) method")
        self.service = spec.name
        self.outputs = tuple(getattr(node, "outputs", spec.outputs))
        self.inputs = tuple(getattr(node, "inputs", spec.inputs))
        extra = [o for o in self.outputs if o not in spec.outputs]
        if extra:
            raise NodeError(f"{label}: declares outputs {extra} that the graph gives to another node "
                            f"(this node publishes {list(spec.outputs)})")
        for s in self.inputs:
            try:
                kind_for_suffix(s)
            except ContractError:
                raise NodeError(f"{label}: input {s!r} is not a key of the bus contract") from None
        self._kinds = {o: kind_for_suffix(o) for o in self.outputs}

    def __getattr__(self, name: str) -> Any:  # status, mode, … of the node itself
        return getattr(self.node, name)

    def step(self, k: int, inbox: Mapping[str, Any]) -> list[tuple[str, Any]]:
        try:
            out = self.node.step(k, inbox)
        except Exception as exc:  # the user's step: reported in one line, naming the node and the tick
            raise NodeError(f"{self.label}: step({k}) raised {type(exc).__name__}: {exc}") from None
        if self.outputs_checked:
            return out
        if not isinstance(out, list | tuple):
            raise NodeError(f"{self.label}: step({k}) returned {type(out).__name__}, expected a list of "
                            "(key, message) pairs")
        for item in out:
            if not (isinstance(item, tuple) and len(item) == 2 and isinstance(item[0], str)):
                raise NodeError(f"{self.label}: step({k}) returned {item!r:.80}, expected (key, message) pairs")
            suffix, msg = item
            want = self._kinds.get(suffix)
            if want is None:
                raise NodeError(f"{self.label}: step({k}) published on {suffix!r}, not one of its outputs "
                                f"{list(self.outputs)}")
            if getattr(msg, "KIND", None) != want:
                raise NodeError(f"{self.label}: step({k}) put a {type(msg).__name__} on {suffix}, expected {want}")
            if not finite(msg):
                bad = [f for f in getattr(msg, "__slots__", ()) if _non_finite(getattr(msg, f, 0.0))]
                raise NodeError(f"{self.label}: step({k}) put a non-finite value on {suffix} "
                                f"({', '.join(bad) or 'a field'})")
        return list(out)


def _non_finite(v: Any) -> bool:
    if isinstance(v, float):
        return not math.isfinite(v)
    if isinstance(v, tuple):
        return any(isinstance(c, float) and not math.isfinite(c) for c in v)
    return False
