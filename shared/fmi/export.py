"""Export shipsync's nodes as FMI 2.0 co-simulation FMUs (pythonfmu), and a system of them for the Open
Simulation Platform (an ``OspSystemStructure.xml`` wired as :data:`shipsync.nodes.graph.GRAPH`).

The FMU carries the scenario with its bases merged in, so it stands alone (but for a Python with
shipsync installed, which runs it: see :mod:`shipsync.fmi.slave`).
"""

from __future__ import annotations

import json
import math
import tempfile
from collections.abc import Iterable
from pathlib import Path
from typing import Any
from xml.etree.ElementTree import Element, SubElement, indent, register_namespace, tostring

from shipsync.config.scenario import Scenario, merged_table
from shipsync.errors import UserError
from shipsync.fmi.names import published, variables
from shipsync.fmi.slave import CONFIG, SCENARIO
from shipsync.nodes.graph import NODES, PRODUCERS, STEPPED, nodes_named
from shipsync.nodes.registry import build_node

# The FMU's Python module (resources/NAME.py, named after the model identifier so that two FMUs in one
# process do not share a cached module). pythonfmu 0.7.0's native findClass releases a borrowed reference
# to the module's dict once per instance (``Py_DECREF(pGlobals)`` after ``PyModule_GetDict``), which frees
# the dict after a few instances in one process ("module has no attribute", then a segfault): every
# execution of the module (its import, and the re-execution findClass does per instance) takes one
# reference back. Where the wrapper is fixed this keeps one module dict alive that lives anyway.
SCRIPT_BODY = '''"""shipsync node as an FMU (see shipsync.fmi.slave)."""
import ctypes

from shipsync.fmi.slave import NodeSlave

ctypes.pythonapi.Py_IncRef(ctypes.py_object(globals()))  # see shipsync.fmi.export: pythonfmu 0.7's findClass


class ShipsyncNode(NodeSlave):
    pass
'''
OSP_NS = "http://opensimulationplatform.com/MSMI/OSPSystemStructure"
OSP_FILE = "OspSystemStructure.xml"
SSD_FILE = "SystemStructure.ssd"  # SSP 1.0's system structure, the unpacked form of an .ssp beside the FMUs
SSD_NS = "http://ssp-standard.org/SSP1/SystemStructureDescription"
SSC_NS = "http://ssp-standard.org/SSP1/SystemStructureCommon"
OSP_SSP_NS = "http://opensimulationplatform.com/SSP/OSPAnnotations"


class ExportError(UserError):
    """An FMU or a system that cannot be written (one line)."""


def model_identifier(node: str) -> str:
    """``plant-supply`` → ``shipsync_plant_supply`` (the FMU's model identifier and binary's name)."""
    return "shipsync_" + node.replace("-", "_")


def node_for(text: str) -> str:
    """A node of the graph from a node name or a role that names one node (``observer``)."""
    names = nodes_named(text)
    if len(names) == 1:
        return names[0]
    if names:
        raise ExportError(f"{text!r} names {', '.join(names)}: export one of them")
    raise ExportError(f"{text!r}: no stepped node or role (known: {', '.join(STEPPED)})")


# --- a scenario as a self-contained TOML file --------------------------------------------------------

def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)  # round-trips exactly
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)  # a JSON string is a TOML basic string
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(k)} = {_value(x)}" for k, x in v.items()) + "}"
    raise ExportError(f"scenario value {v!r} has no TOML form")


def to_toml(table: dict[str, Any], path: tuple[str, ...] = ()) -> str:
    """A scenario's table (scalars, arrays, tables, arrays of tables) as TOML."""
    head = ".".join(json.dumps(p) for p in path)
    scalars = [(k, v) for k, v in table.items()
               if not isinstance(v, dict) and not (isinstance(v, list) and v and all(isinstance(x, dict) for x in v))]
    lines = [f"{json.dumps(k)} = {_value(v)}" for k, v in scalars]
    out = (f"[{head}]\n" if path and (lines or not table) else "") + "".join(line + "\n" for line in lines)
    for k, v in table.items():
        if isinstance(v, dict):
            out += "\n" + to_toml(v, (*path, k))
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            sub = ".".join(json.dumps(p) for p in (*path, k))
            for item in v:
                body = to_toml(item, ())
                out += f"\n[[{sub}]]\n{body}"
    return out


def scenario_toml(sc: Scenario) -> str:
    """The scenario, bases merged, with its duration, seed and node choices as given (``--duration``,
    ``--seed``, ``--node``): what the FMU's node is built from."""
    raw = merged_table(sc.path)
    raw["duration_s"] = sc.duration_s
    raw["seed"] = sc.seed
    raw.pop("faults", None)  # fault injection belongs to shipsync's runtime, not to a model
    nodes = {name: {"use": c.use, **c.options} for name, c in sc.nodes.items()}
    if nodes:
        raw["nodes"] = nodes
    return to_toml(raw)


# --- one FMU -----------------------------------------------------------------------------------------

def export_fmu(sc: Scenario, node: str, out: Path) -> Path:
    """Build ``out`` (an ``.fmu``): the node ``node`` of the scenario as an FMI 2.0 co-simulation FMU."""
    from pythonfmu import FmuBuilder

    if out.suffix != ".fmu":
        raise ExportError(f"-o {out}: the FMU's file name must end in .fmu")
    build_node(node, sc)  # a node that does not build fails here, in one line, not inside pythonfmu
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="shipsync-fmu-") as tmp:
        d = Path(tmp)
        script = d / f"{model_identifier(node)}.py"
        script.write_text(SCRIPT_BODY, encoding="utf-8")
        (d / CONFIG).write_text(json.dumps({"node": node, "model": model_identifier(node), "scenario": sc.name}),
                                encoding="utf-8")
        (d / SCENARIO).write_text(scenario_toml(sc), encoding="utf-8")
        try:
            # the master must step by the scenario's dt: a variable step is refused (canHandle… false)
            return Path(FmuBuilder.build_FMU(script, dest=out, project_files=[d / CONFIG, d / SCENARIO],
                                             canGetAndSetFMUstate=True, canSerializeFMUstate=True,
                                             canHandleVariableCommunicationStepSize=False))
        except (OSError, ValueError, TypeError) as exc:
            raise ExportError(f"{out}: pythonfmu could not build the FMU: {exc}") from None


# --- a system of them for OSP ------------------------------------------------------------------------

def connections(sc: Scenario, nodes: Iterable[str] = STEPPED) -> list[tuple[str, str, str, str]]:
    """(source node, its variable, target node, its variable) for every input of every node: the
    producer of each key (the graph's) to each reader, variable by variable, by the naming rule."""
    out: list[tuple[str, str, str, str]] = []
    for target in nodes:
        for key in build_node(target, sc).inputs:
            source = PRODUCERS.get(key)
            if source is None:
                raise ExportError(f"node {target} reads {key!r}, which no node of the graph publishes")
            if key not in published(NODES[source].outputs):
                continue
            out.extend((source, v.name, target, v.name) for v in variables(key))
    return out


def system_structure(sc: Scenario, fmus: dict[str, str]) -> str:
    """``OspSystemStructure.xml``: every node's FMU stepped at the scenario's dt by libcosim's fixed-step
    (Jacobi) algorithm, connected as the dataflow graph."""
    root = Element("OspSystemStructure", xmlns=OSP_NS, version="0.1")
    SubElement(root, "StartTime").text = "0.0"
    SubElement(root, "BaseStepSize").text = repr(sc.dt)
    SubElement(root, "Algorithm").text = "fixedStep"
    sims = SubElement(root, "Simulators")
    for name, source in fmus.items():
        SubElement(sims, "Simulator", name=name, source=source, stepSize=repr(sc.dt))
    conns = SubElement(root, "Connections")
    for src, sv, dst, dv in connections(sc, list(fmus)):
        c = SubElement(conns, "VariableConnection")
        SubElement(c, "Variable", simulator=src, name=sv)
        SubElement(c, "Variable", simulator=dst, name=dv)
    indent(root)
    return '<?xml version="1.0" encoding="utf-8"?>\n' + tostring(root, encoding="unicode") + "\n"


def ssp_structure(sc: Scenario, fmus: dict[str, str]) -> str:
    """``SystemStructure.ssd`` (SSP 1.0): the same system as :func:`system_structure`, every FMU a component
    with its inputs and outputs as connectors, the same connections, the scenario's duration as the default
    experiment and OSP's annotation for its fixed step (libcosim reads it; other SSP tools ignore it)."""
    d, c = f"{{{SSD_NS}}}", f"{{{SSC_NS}}}"
    register_namespace("ssd", SSD_NS)
    register_namespace("ssc", SSC_NS)
    register_namespace("osp", OSP_SSP_NS)
    root = Element(d + "SystemStructureDescription", version="1.0", name=f"shipsync-{sc.name}")
    system = SubElement(root, d + "System", name=f"shipsync-{sc.name}",
                        description="shipsync's dataflow graph (shipsync.nodes.graph.GRAPH), one FMU per node")
    elements = SubElement(system, d + "Elements")
    for name, source in fmus.items():
        node = build_node(name, sc)
        comp = SubElement(elements, d + "Component", name=name, type="application/x-fmu-sharedlibrary",
                          source=source)
        conns = SubElement(comp, d + "Connectors")
        for kind, keys in (("input", node.inputs), ("output", published(node.outputs))):
            for key in keys:
                for v in variables(key):
                    SubElement(SubElement(conns, d + "Connector", name=v.name, kind=kind), c + v.type)
    wires = SubElement(system, d + "Connections")
    for src, sv, dst, dv in connections(sc, list(fmus)):
        SubElement(wires, d + "Connection", startElement=src, startConnector=sv, endElement=dst, endConnector=dv)
    ann = SubElement(SubElement(root, d + "DefaultExperiment", startTime="0.0", stopTime=repr(sc.duration_s)),
                     d + "Annotations")
    algo = SubElement(SubElement(ann, c + "Annotation", type="com.opensimulationplatform"),
                      f"{{{OSP_SSP_NS}}}Algorithm")
    SubElement(algo, f"{{{OSP_SSP_NS}}}FixedStepAlgorithm", baseStepSize=repr(sc.dt))
    indent(root)
    return '<?xml version="1.0" encoding="utf-8"?>\n' + tostring(root, encoding="unicode") + "\n"


def export_system(sc: Scenario, out: Path) -> Path:
    """Every stepped node's FMU in ``out``, the ``OspSystemStructure.xml`` that connects them and the same
    as SSP (``SystemStructure.ssd``)."""
    out.mkdir(parents=True, exist_ok=True)
    fmus = {}
    for node in STEPPED:
        export_fmu(sc, node, out / f"{node}.fmu")
        fmus[node] = f"{node}.fmu"
    (out / SSD_FILE).write_text(ssp_structure(sc, fmus), encoding="utf-8")
    path = out / OSP_FILE
    path.write_text(system_structure(sc, fmus), encoding="utf-8")
    return path
