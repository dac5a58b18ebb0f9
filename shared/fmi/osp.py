"""Run an exported system (``shipsync fmu system``) in OSP's libcosim, through libcosimpy.

libcosim's fixed-step algorithm is a Jacobi scheme: every simulator steps from t to t + h on the inputs it
holds, then every connection copies its source's output to its target's input; after
``fmi2ExitInitializationMode`` the outputs are copied once before the first step. That is shipsync's
schedule exactly (at tick k every node reads what the others published at tick k − 1), so the system
reproduces ``shipsync sim`` bit for bit: this module feeds the plants' states into the same metrics
(``state_digest`` included) to show it.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from shipsync.config.scenario import Scenario
from shipsync.engine.metrics import MetricsAccumulator
from shipsync.errors import UserError
from shipsync.fmi.export import OSP_FILE, SSD_FILE
from shipsync.fmi.names import build, gather, published, variables
from shipsync.nodes.graph import NODES, STEPPED
from shipsync.nodes.registry import build_node


class CosimError(UserError):
    """libcosim refused the system or failed a step (one line)."""


def _last_error() -> str:
    from libcosimpy._internal import get_last_error_message

    return str(get_last_error_message())


class _Probe:
    """One key's variables on one simulator, read from libcosim's last-value observer by type."""

    def __init__(self, key: str, node: str, idx: int, refs: dict[str, int]) -> None:
        self.key, self.node, self.idx = key, node, idx
        vs = variables(key)
        missing = [v.name for v in vs if v.name not in refs]
        if missing:
            raise CosimError(f"{node}.fmu: no variable {missing[0]!r}")
        self.n = len(vs)
        self.groups = [(kind, [i for i, v in enumerate(vs) if v.type == kind],
                        [refs[v.name] for v in vs if v.type == kind]) for kind in ("Real", "Integer", "Boolean")]
        self.groups = [g for g in self.groups if g[1]]
        self.seq = next(i for i, v in enumerate(vs) if v.field == "seq")

    def read(self, obs: Any) -> list[Any]:
        vals: list[Any] = [None] * self.n
        for kind, pos, refs in self.groups:
            got = {"Real": obs.last_real_values, "Integer": obs.last_integer_values,
                   "Boolean": obs.last_boolean_values}[kind](self.idx, refs)
            for i, x in zip(pos, got, strict=True):
                vals[i] = bool(x) if kind == "Boolean" else x
        return vals


def run_system(sc: Scenario, folder: Path, *, steps: int | None = None,
               trace: dict[str, list[tuple[int, list[Any]]]] | None = None, ssp: bool = False) -> dict[str, Any]:
    """Step the system in ``folder`` for the scenario's ticks (or ``steps``); the metrics of ``shipsync sim``
    computed from the plants' states as libcosim's observer reads them after every step.

    ``trace``, when given, receives every message every simulator published from tick 1 on, key → [(tick,
    the values of :func:`variables`)], a message being a new ``seq`` (tick 0 is the scenario's initial
    condition, before libcosim's first observation). Reading all of them costs time: the real-time factor
    is measured without it. ``ssp``: load the system from its SSP form (``SystemStructure.ssd``, whose
    OSP annotation gives libcosim the fixed step) instead of ``OspSystemStructure.xml``."""
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimObserver import CosimObserver

    structure = folder / (SSD_FILE if ssp else OSP_FILE)
    if not structure.is_file():
        raise CosimError(f"{folder}: no {structure.name} (write one with: shipsync fmu system SCENARIO -o {folder})")
    log_output_level(CosimLogLevel.WARNING)
    try:
        ex = (CosimExecution.from_ssp_file(str(folder)) if ssp else
              CosimExecution.from_osp_config_file(str(folder)))
    except AssertionError as exc:
        raise CosimError(f"{structure}: libcosim refused it: {exc}: {_last_error()}") from None
    obs = CosimObserver.create_last_value()
    ex.add_observer(obs)

    def probe(key: str, node: str) -> _Probe:
        idx = ex.slave_index_from_instance_name(node)
        if idx is None:
            raise CosimError(f"{structure}: no simulator {node!r}")
        refs = {(v.name.decode() if isinstance(v.name, bytes) else v.name): v.reference
                for v in ex.slave_variables(idx)}
        return _Probe(key, node, idx, refs)

    metric = [probe("state/main", "plant-main"), probe("state/supply", "plant-supply"), probe("est", "observer")]
    traced: list[_Probe] = []
    if trace is not None:
        for node in STEPPED:
            if ex.slave_index_from_instance_name(node) is None:
                continue
            traced.extend(probe(key, node) for key in published(NODES[node].outputs))
    last: dict[str, Any] = {}
    acc = MetricsAccumulator(sc)
    n = sc.steps if steps is None else steps

    def read(k: int) -> None:
        msgs: dict[str, Any] = {}
        for p in metric:
            f = gather(p.key, p.read(obs))
            if f.get("seq", 0) > 0:
                msgs[p.key] = build(p.key, f)
        acc.add(k, msgs["state/main"], msgs["state/supply"])
        if "est" in msgs:
            acc.add_estimate(msgs["est"])
        if trace is not None:
            for p in traced:
                vals = p.read(obs)
                s = vals[p.seq]
                if s > 0 and s != last.get(p.key):
                    last[p.key] = s
                    trace.setdefault(p.key, []).append((k, vals))

    # Tick 0 is the initial condition: libcosim initializes inside its first step and its observers sample
    # after it, so the plants' tick-0 states come from the scenario (the built-in plants' step(0), no inputs).
    first = {p.key: dict(build_node(p.node, sc).step(0, {}))[p.key] for p in metric[:2]}
    acc.add(0, first["state/main"], first["state/supply"])
    t0 = time.perf_counter()
    for k in range(1, n + 1):
        if not ex.step(1):
            raise CosimError(f"{structure}: libcosim failed the step to t = {k * sc.dt:g} s: {_last_error()}")
        read(k)
    return acc.result(time.perf_counter() - t0)
