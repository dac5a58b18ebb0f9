"""The dataflow graph (shipsync.nodes.graph): the one table, and what is derived from it agrees with it."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml
from shipsync.config.scenario import load_scenario
from shipsync.engine.validate import expected_source
from shipsync.nodes.graph import GRAPH, NODES, PRODUCERS, STEPPED, nodes_named, producer_of, slot_of
from shipsync.nodes.registry import build_nodes
from shipsync.runtime.service import same_period_inputs
from shipsync.wire.contract import SHIPS, kind_for_suffix

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.timeout(60)


def test_every_key_a_node_publishes_has_one_producer_and_is_in_the_contract() -> None:
    outs = [o for n in GRAPH for o in n.outputs]
    assert len(outs) == len(set(outs))
    for o in outs:
        kind_for_suffix(o)  # raises for a key outside the contract
    # the loop of the paper, written out by hand
    assert PRODUCERS == {
        "state/main": "plant-main", "pose/main": "plant-main", "state/supply": "plant-supply",
        "pose/supply": "plant-supply", "meas/main": "sensor-main", "meas/supply": "sensor-supply",
        "est": "observer", "cmd/supply": "controller", "mode": "controller", "cmd/main": "helm",
        "safety": "monitor", "clock/tick": "clock",
        # for listeners, with [thrusters] / [references] on
        "thrusters/main": "plant-main", "thrusters/supply": "plant-supply", "refs/main": "sensor-main",
        "refs/supply": "sensor-supply",
    }


def test_every_input_is_produced_by_a_stepped_node() -> None:
    for n in GRAPH:
        if n.stepped:
            for i in n.inputs:
                assert NODES[PRODUCERS[i]].stepped, (n.name, i)


def test_stepped_set_roles_and_per_ship_nodes() -> None:
    assert STEPPED == ("plant-main", "plant-supply", "sensor-main", "sensor-supply", "observer", "controller",
                       "helm", "monitor")
    assert nodes_named("plant") == tuple(f"plant-{s}" for s in SHIPS)
    assert nodes_named("plant-supply") == ("plant-supply",)
    assert nodes_named("logger") == () and nodes_named("nope") == ()


def test_producers_of_framework_keys() -> None:
    assert producer_of("health/observer") == "observer" and producer_of("faults/helm") == "helm"
    assert producer_of("clock/ack/plant-main") == "plant-main" and producer_of("clock/tick") == "clock"
    assert producer_of("health/") is None and producer_of("bogus/x") is None


def test_input_validation_expects_the_graph_producers() -> None:
    for suffix, name in PRODUCERS.items():
        want = None if suffix.startswith("pose/") else name  # a foxglove pose has no source field
        assert expected_source(suffix) == want


def test_real_time_chain_follows_the_slots() -> None:
    """A node waits within the period only for inputs from a lower slot: the sensors feed the observer,
    it the controller, that the supply ship's plant; the helm and the sensors read last period's states."""
    assert [slot_of(n) for n in ("sensor-main", "observer", "controller", "plant-supply")] == [0, 1, 2, 3]
    for n in GRAPH:
        if n.stepped:
            waits = same_period_inputs(n.name, n.inputs)
            assert waits == tuple(i for i in n.inputs if slot_of(PRODUCERS[i]) < n.slot), n.name
    assert same_period_inputs("helm", NODES["helm"].inputs) == ()


@pytest.mark.parametrize("scenario", ["paper", "turn", "transit"])
def test_built_in_nodes_read_and_publish_what_the_graph_says(scenario: str) -> None:
    nodes = build_nodes(load_scenario(scenario))
    assert tuple(nodes) == STEPPED
    for name, node in nodes.items():
        assert node.service == name
        assert tuple(node.outputs) == NODES[name].outputs
        assert tuple(node.inputs) == NODES[name].inputs


def test_docker_compose_runs_exactly_the_graph() -> None:
    """Every node of the graph is a compose service started by its console script with its own arguments,
    and compose runs nothing else (but the router): a node added to the graph and not to compose fails."""
    compose = yaml.safe_load((REPO / "docker-compose.yml").read_text(encoding="utf-8"))
    ours = {n: s for n, s in compose["services"].items() if "build" in s}
    assert set(ours) == set(NODES)
    for name, svc in ours.items():
        spec = NODES[name]
        cmd = svc["command"]
        assert cmd[0] == spec.script, name
        assert cmd[1:1 + len(spec.args)] == list(spec.args), name
