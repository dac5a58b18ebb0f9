"""The dataflow graph: which nodes a run has, what each reads and publishes, and how each is started.

This table is the one place that says it. The stepped set, the producer of every key, the sources the
input validation expects, the real-time chain order, the launcher's process list and the services of
``docker-compose.yml`` (checked by a test) are all derived from :data:`GRAPH`.

| node           | role       | reads                     | publishes                 | slot |
|----------------|------------|---------------------------|---------------------------|------|
| plant-{ship}   | plant      | cmd/{ship}, state/{other} | state/{ship}, pose/{ship}, thrusters/{ship} | 3 |
| sensor-{ship}  | sensor     | state/{ship}              | meas/{ship}, refs/{ship}  | 0    |
| observer       | observer   | meas/main, meas/supply    | est                       | 1    |
| controller     | controller | est, safety               | cmd/supply, mode          | 2    |
| helm           | helm       | state/main                | cmd/main                  | 1    |
| monitor        | monitor    | meas/main, meas/supply    | safety                    | 1    |
| clock          | clock      | clock/ack/*               | clock/tick                |      |
| logger, viewer | listeners  | everything of the run     | (health only)             |      |

``slot`` is a node's place in a real-time period: a node waits within the period for inputs produced by
nodes of a lower slot (the observer for this period's measurements, the controller for the estimate made
from them and the safety monitor's verdict on them, the plants for the commands). The monitor sits beside
the control path: it reads the raw measurements, never the estimates, and the controller obeys its
breakaway. A plant reads the other ship's state for the ship–ship interaction (``[interaction]``; it
ignores it otherwise): of the same slot, never waited for within a period, so at tick k it has the other's
state of tick k − 1, in real time as in lockstep and in one process. ``thrusters/{ship}`` (each thruster's
demand and delivery, ``[thrusters]``) and ``refs/{ship}`` (each position reference's fix and vote,
``[references]``; the supply ship's sensor then also reads ``state/main`` for a range–bearing reference, of
the tick before as the plants do) are put only with those effects on, for the listeners. Every node also publishes
``health/{name}`` and, where it injects faults, ``faults/{name}``.

The inputs listed are the built-in implementation's; an implementation chosen with ``--node`` declares its
own (any keys of the contract), and the controller's law may change them (see
:mod:`shipsync.nodes.builtin`). The outputs are the node's in every implementation: each key has exactly one
producer.
"""

from __future__ import annotations

from dataclasses import dataclass

from shipsync.wire.contract import SHIPS


@dataclass(frozen=True, slots=True)
class NodeSpec:
    """One node of the graph."""

    name: str                      # the service name on the bus: alive/{name}, health/{name}
    role: str                      # what it is; the console script is shipsync-{role}
    module: str                    # the module that runs it as its own process (python -m MODULE)
    args: tuple[str, ...] = ()     # that module's arguments for this instance
    inputs: tuple[str, ...] = ()   # key suffixes the built-in implementation reads
    outputs: tuple[str, ...] = ()  # key suffixes it publishes (besides health/{name} and faults/{name})
    stepped: bool = True           # stepped every tick (and acknowledges it in lockstep); else it listens
    slot: int = 0                  # place in the real-time chain (see the module docstring)
    ship: str | None = None        # the ship it belongs to, for per-ship nodes

    @property
    def script(self) -> str:
        """The console script that starts it (docker-compose.yml uses these)."""
        return f"shipsync-{self.role if self.role != 'listener' else self.name}"


def _per_ship() -> tuple[NodeSpec, ...]:
    out: list[NodeSpec] = []
    for ship in SHIPS:
        other = next(s for s in SHIPS if s != ship)
        out.append(NodeSpec(f"plant-{ship}", "plant", "shipsync.services.plant", ("--ship", ship),
                            (f"cmd/{ship}", f"state/{other}"), (f"state/{ship}", f"pose/{ship}", f"thrusters/{ship}"),
                            slot=3, ship=ship))
    for ship in SHIPS:
        out.append(NodeSpec(f"sensor-{ship}", "sensor", "shipsync.services.sensor", ("--ship", ship),
                            (f"state/{ship}",), (f"meas/{ship}", f"refs/{ship}"), slot=0, ship=ship))
    return tuple(out)


GRAPH: tuple[NodeSpec, ...] = (
    *_per_ship(),
    NodeSpec("observer", "observer", "shipsync.services.observer", (), ("meas/main", "meas/supply"), ("est",),
             slot=1),
    NodeSpec("controller", "controller", "shipsync.services.controller", (), ("est", "safety"),
             ("cmd/supply", "mode"), slot=2, ship="supply"),
    NodeSpec("helm", "helm", "shipsync.services.helm", (), ("state/main",), ("cmd/main",), slot=1, ship="main"),
    NodeSpec("monitor", "monitor", "shipsync.services.monitor", (), ("meas/main", "meas/supply"), ("safety",),
             slot=1),
    NodeSpec("clock", "clock", "shipsync.services.clock", (), ("clock/ack/*",), ("clock/tick",), stepped=False),
    NodeSpec("logger", "listener", "shipsync.services.logger", (), ("**",), (), stepped=False),
    NodeSpec("viewer", "listener", "shipsync.viewer.bridge", (), ("**",), (), stepped=False),
)

NODES: dict[str, NodeSpec] = {n.name: n for n in GRAPH}
# the nodes the clock steps, in the order an in-process run steps them (the order does not change what
# they compute: at tick k every node reads what was published at ticks < k)
STEPPED: tuple[str, ...] = tuple(n.name for n in GRAPH if n.stepped)
SERVICES: tuple[str, ...] = tuple(n.name for n in GRAPH)
LISTENERS: tuple[str, ...] = tuple(n.name for n in GRAPH if n.role == "listener")
ROLES: tuple[str, ...] = tuple(dict.fromkeys(n.role for n in GRAPH if n.stepped))
PRODUCERS: dict[str, str] = {out: n.name for n in GRAPH for out in n.outputs}


def producer_of(suffix: str) -> str | None:
    """The node that publishes a key: the graph's outputs, then each node's own ``health/{name}``,
    ``faults/{name}`` and ``clock/ack/{name}`` (None for a key no node publishes)."""
    p = PRODUCERS.get(suffix)
    if p is not None:
        return p
    head, _, rest = suffix.partition("/")
    if head in ("health", "faults"):
        return rest or None
    if head == "clock" and rest.startswith("ack/"):
        return rest.removeprefix("ack/") or None
    return None


def slot_of(name: str) -> int:
    """A node's place in the real-time chain (0 for names outside the graph)."""
    n = NODES.get(name)
    return n.slot if n is not None else 0


def nodes_named(text: str) -> tuple[str, ...]:
    """The stepped nodes a ``--node`` key names: a node (``plant-supply``) or a role (``plant``: both)."""
    if text in NODES and NODES[text].stepped:
        return (text,)
    return tuple(n.name for n in GRAPH if n.stepped and n.role == text)


def _check(graph: tuple[NodeSpec, ...]) -> None:
    names = [n.name for n in graph]
    if len(set(names)) != len(names):
        raise ValueError(f"the graph names a node twice: {names}")
    outs = [o for n in graph for o in n.outputs]
    if len(set(outs)) != len(outs):
        raise ValueError(f"a key has two producers in the graph: {outs}")


_check(GRAPH)
