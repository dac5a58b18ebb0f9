"""A node backed by an FMU: ``--node plant-supply=fmu:PATH.fmu`` (fmpy steps it, one doStep per tick).

Inputs and outputs are matched by the naming rule of :mod:`shipsync.fmi.names`, or through a mapping
(``fmu:PATH.fmu?map=FILE.toml``, or ``map = {…}`` in the scenario's ``[nodes.NAME]``) from the rule's name
to the FMU's: ``"cmd_supply.tau.x" = "X"``. An FMU input the rule names is set from the inbox; one it
lacks is not given (the FMU does not read it). Every required field of each output message (a field with
no default: ``ShipState.eta``, ``.nu``, …) must be an FMU output; ``stamp`` falls back to k·dt, ``seq`` to
"a message every tick", the other fields to their defaults.

Schedule, as for every node: tick 0's outputs are read after initialization; tick k ≥ 1 sets the inputs
from the inbox (published at ticks < k), steps the FMU from (k − 1)·dt by dt and reads the outputs. A
message is published when its ``seq`` output moves (every tick for an FMU without one).
"""

from __future__ import annotations

import ctypes
import shutil
import tempfile
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from shipsync.errors import UserError
from shipsync.fmi.names import Variable, build, gather, published, variables
from shipsync.nodes.registry import NodeContext
from shipsync.wire.contract import pose_msg

_CTYPES: dict[str, Any] = {"Real": ctypes.c_double, "Integer": ctypes.c_int, "Boolean": ctypes.c_int}


class FmuError(UserError):
    """An FMU that does not fit its node, or failed (one line, naming the FMU and the variable)."""


def parse_use(use: str) -> tuple[str, str | None]:
    """``fmu:PATH.fmu?map=FILE.toml`` → (PATH.fmu, FILE.toml or None)."""
    body = use.removeprefix("fmu:")
    path, sep, query = body.partition("?")
    if not sep:
        return path, None
    key, eq, value = query.partition("=")
    if key != "map" or not eq or not value:
        raise FmuError(f"{use}: expected fmu:PATH.fmu or fmu:PATH.fmu?map=FILE.toml")
    return path, value


def load_map(raw: Any, where: str) -> dict[str, str]:
    """A mapping table, or a TOML file of one (``[map]`` or top level): the rule's name → the FMU's."""
    if isinstance(raw, str):
        try:
            data = tomllib.loads(Path(raw).read_text(encoding="utf-8"))
        except (OSError, tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
            raise FmuError(f"{where}: map file {raw}: {exc}") from None
        raw = data.get("map", data)
    if not isinstance(raw, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in raw.items()):
        raise FmuError(f"{where}: map must be a table of variable names to variable names")
    return dict(raw)


class _Group:
    """The FMU's variables of one type on one key, as ctypes arrays made once (the hot path)."""

    def __init__(self, kind: str, refs: list[int]) -> None:
        self.kind, self.n = kind, len(refs)
        self.refs = (ctypes.c_uint * self.n)(*refs)
        self.vals = (_CTYPES[kind] * self.n)()


class FmuNode:
    """Any node of the graph, computed by an FMI 2.0 co-simulation FMU."""

    def __init__(self, ctx: NodeContext) -> None:
        from fmpy import read_model_description

        params = dict(ctx.params)
        path = Path(str(params.pop("fmu")))
        self.name = path.name
        self.label = f"{self.name}"
        where = f"node {ctx.name} ({path})"
        mapping = load_map(params.pop("map", {}) or {}, where)
        self.service, self.dt, self.spec = ctx.name, ctx.dt, ctx.spec
        if not path.is_file():
            raise FmuError(f"{where}: no such FMU file")
        try:
            md = read_model_description(str(path), validate=False)
        except Exception as exc:  # fmpy raises bare Exceptions for a broken archive or XML
            raise FmuError(f"{self.name}: not a readable FMU: {exc}") from None
        if not md.fmiVersion.startswith("2.") or md.coSimulation is None:
            kind = "co-simulation" if md.coSimulation else "model exchange"
            raise FmuError(f"{self.name}: FMI {md.fmiVersion} {kind}"
                           " FMU: only FMI 2.0 co-simulation FMUs are supported")
        self.md, self.path = md, path
        by_name = {v.name: v for v in md.modelVariables}
        unknown = [k for k, v in mapping.items() if v not in by_name]
        if unknown:
            raise FmuError(f"{self.name}: map names {mapping[unknown[0]]!r} (for {unknown[0]}), "
                           "not a variable of the FMU")
        self.inputs = tuple(params.pop("inputs", ctx.spec.inputs))
        self.outputs = tuple(ctx.spec.outputs)
        self.params = params  # the rest: start values of the FMU's parameters, by the FMU's names
        for p in params:
            if p not in by_name or by_name[p].causality != "parameter":
                raise FmuError(f"{self.name}: no parameter {p!r} (given in [nodes.{ctx.name}])")

        def fmu_var(v: Variable) -> Any:
            return by_name.get(mapping.get(v.name, v.name))

        # inputs: (key, seq variable or None, groups of (Variable, FMU ref) by type)
        self._in: list[tuple[str, list[tuple[Variable, Any]]]] = []
        for key in self.inputs:
            pairs = [(v, fv) for v in variables(key) if (fv := fmu_var(v)) is not None]
            for v, fv in pairs:
                if fv.causality != "input":
                    raise FmuError(f"{self.name}: variable {fv.name!r} (for {v.name}) is {fv.causality}, not an input")
            self._in.append((key, pairs))
        self._out: list[tuple[str, list[tuple[Variable, Any]]]] = []
        for key in published(self.outputs):
            pairs = []
            for v in variables(key):
                fv = fmu_var(v)
                if fv is None:
                    if v.required:
                        raise FmuError(f"{self.name}: no output {mapping.get(v.name, v.name)!r} for {key} "
                                       f"({v.description.split(':')[0]}); map one with ?map=FILE.toml")
                    continue
                if fv.causality != "output":
                    raise FmuError(f"{self.name}: variable {fv.name!r} (for {v.name}) is {fv.causality}, not an output")
                if fv.type != v.type:
                    raise FmuError(f"{self.name}: output {fv.name!r} is {fv.type}, {v.name} needs {v.type}")
                pairs.append((v, fv))
            self._out.append((key, pairs))
        self.publish_pose = any(o.startswith("pose/") for o in self.outputs)
        self.fmu: Any = None
        self.k = -1
        self.seq: dict[str, int] = {}
        self.last: dict[str, int] = {}
        self.messages: list[str] = []

    # --- life cycle --------------------------------------------------------------------------------------

    def _start(self) -> None:
        from fmpy import extract
        from fmpy.fmi2 import FMU2Slave, defaultCallbacks, fmi2CallbackFunctions, fmi2CallbackLoggerTYPE

        self._dir = extract(str(self.path), tempfile.mkdtemp(prefix="shipsync-fmu-"))
        md = self.md
        try:
            self.fmu = FMU2Slave(guid=md.guid, unzipDirectory=self._dir,
                                 modelIdentifier=md.coSimulation.modelIdentifier, instanceName=self.service)
        except Exception as exc:
            raise FmuError(f"{self.name}: cannot load the FMU's binary: {exc}") from None

        def log(component: Any, instance: bytes, status: int, category: bytes, message: bytes) -> None:
            if status >= 3:  # error, fatal: kept for the one line that reports the failure
                self.messages.append(message.decode("utf-8", "replace").strip().splitlines()[-1:][0]
                                     if message.strip() else "")

        cb = fmi2CallbackFunctions()
        cb.logger = fmi2CallbackLoggerTYPE(log)
        cb.allocateMemory, cb.freeMemory = defaultCallbacks.allocateMemory, defaultCallbacks.freeMemory
        self._callbacks = cb
        try:
            from fmpy.logging import addLoggerProxy

            addLoggerProxy(ctypes.byref(cb))  # formats the FMU's printf-style messages
        except Exception:
            pass
        self._call("instantiate", lambda: self.fmu.instantiate(callbacks=cb))
        self._call("setupExperiment", lambda: self.fmu.setupExperiment(startTime=0.0))
        by_name = {v.name: v for v in md.modelVariables}
        for p, value in self.params.items():
            v = by_name[p]
            setter = {"Real": self.fmu.setReal, "Integer": self.fmu.setInteger,
                      "Boolean": self.fmu.setBoolean, "String": self.fmu.setString}[v.type]
            self._call(f"set {p}", lambda s=setter, v=v, x=value: s([v.valueReference], [x]))
        self._call("enterInitializationMode", self.fmu.enterInitializationMode)
        self._call("exitInitializationMode", self.fmu.exitInitializationMode)
        dll = self.fmu.dll
        comp = self.fmu.component
        self._comp = comp
        self._set = {t: getattr(dll, f"fmi2Set{t}") for t in ("Real", "Integer", "Boolean")}
        self._get = {t: getattr(dll, f"fmi2Get{t}") for t in ("Real", "Integer", "Boolean")}
        self._do = dll.fmi2DoStep
        self._do.argtypes = [ctypes.c_void_p, ctypes.c_double, ctypes.c_double, ctypes.c_int]
        for f in (*self._set.values(), *self._get.values()):
            f.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_size_t, ctypes.c_void_p]
        self._ins = [(key, *self._groups(pairs)) for key, pairs in self._in]
        self._outs = [(key, *self._groups(pairs)) for key, pairs in self._out]

    @staticmethod
    def _groups(pairs: list[tuple[Variable, Any]]) -> tuple[list[tuple[_Group, list[int]]], tuple[Variable, ...],
                                                            int | None]:
        """Per FMI type: (the ctypes arrays, the positions of their variables among the key's); the key's
        variables (:func:`variables`); the position of ``seq`` (None: the FMU has none)."""
        full = variables(pairs[0][0].key) if pairs else ()
        pos = {v.name: i for i, v in enumerate(full)}
        groups = []
        for kind in ("Real", "Integer", "Boolean"):
            mine = [(pos[v.name], fv.valueReference) for v, fv in pairs if v.type == kind]
            if mine:
                groups.append((_Group(kind, [r for _, r in mine]), [i for i, _ in mine]))
        seq = next((pos[v.name] for v, _ in pairs if v.field == "seq"), None)
        return groups, full, seq

    def _call(self, what: str, fn: Any) -> Any:
        try:
            return fn()
        except Exception as exc:
            raise FmuError(f"{self.name}: {what} failed{self._why(exc)}") from None

    def _why(self, exc: Exception | None = None) -> str:
        msg = next((m for m in reversed(self.messages) if m), "")
        if msg:
            return f": {msg}"
        return f": {exc}" if exc is not None else ""

    def close(self) -> None:
        if getattr(self, "fmu", None) is not None:  # (a constructor that failed made none)
            fmu, self.fmu = self.fmu, None
            try:
                fmu.terminate()
                fmu.freeInstance()
            except Exception:
                pass
            shutil.rmtree(self._dir, ignore_errors=True)

    def __del__(self) -> None:
        self.close()

    # --- a tick ----------------------------------------------------------------------------------------

    def step(self, k: int, inbox: Mapping[str, Any]) -> list[tuple[str, Any]]:
        if self.fmu is None:
            self._start()
        else:
            comp = self._comp
            for key, groups, order, seq in self._ins:
                msg = inbox.get(key)
                if msg is None and seq is None:
                    continue
                for g, idx in groups:
                    vals = g.vals
                    for j, i in enumerate(idx):
                        v = order[i]
                        if msg is None:  # nothing published yet: seq 0 says so, the rest stays
                            if v.field == "seq":
                                vals[j] = 0
                            continue
                        x = getattr(msg, v.field)
                        vals[j] = x if v.index is None else x[v.index]
                    if self._set[g.kind](comp, g.refs, g.n, g.vals) > 1:
                        raise FmuError(f"{self.name}: fmi2Set{g.kind} of {key} at tick {k} failed{self._why()}")
            status = self._do(comp, (k - 1) * self.dt, self.dt, 1)
            if status > 1:
                raise FmuError(f"{self.name}: fmi2DoStep at t = {(k - 1) * self.dt:g} s (tick {k}) failed "
                               f"with status {status}{self._why()}")
        self.k = k
        out: list[tuple[str, Any]] = []
        comp = self._comp
        for key, groups, order, seq in self._outs:
            values: list[Any] = [None] * len(order)
            for g, idx in groups:
                if self._get[g.kind](comp, g.refs, g.n, g.vals) > 1:
                    raise FmuError(f"{self.name}: fmi2Get{g.kind} of {key} at tick {k} failed{self._why()}")
                vals = g.vals
                for j, i in enumerate(idx):
                    values[i] = bool(vals[j]) if g.kind == "Boolean" else vals[j]
            if seq is not None:
                s = values[seq]
                if s <= 0 or s == self.last.get(key):
                    continue  # nothing new on the key this tick
                self.last[key] = s
            else:
                s = self.seq[key] = self.seq.get(key, 0) + 1
            fields = gather(key, values)
            fields.setdefault("stamp", k * self.dt)
            fields["seq"] = s
            msg = build(key, fields)
            out.append((key, msg))
            if self.publish_pose and key.startswith("state/"):
                out.append((f"pose/{key.partition('/')[2]}", pose_msg(msg)))
        return out


