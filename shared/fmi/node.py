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
import math
import shutil
import struct
import tempfile
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from shipsync.errors import UserError
from shipsync.fmi.names import Variable, flatten, prefix, published, reader, variables, writer
from shipsync.nodes.registry import NodeContext
from shipsync.wire.contract import finite, pose_msg

_CTYPES: dict[str, Any] = {"Real": ctypes.c_double, "Integer": ctypes.c_int, "Boolean": ctypes.c_int}
_CODES = {"Real": "d", "Integer": "i", "Boolean": "i"}  # the same as struct codes (native order and size)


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


class _Block:
    """All the FMU's variables of one type in one direction, as one ctypes array of value references and one
    of values, made once: one fmi2Set/fmi2Get call per type and tick (each call is a C → Python round trip
    in a Python FMU)."""

    def __init__(self, kind: str, refs: list[int], at: int) -> None:
        self.kind, self.n = kind, len(refs)
        self.refs = (ctypes.c_uint * self.n)(*refs)
        self.count = ctypes.c_size_t(self.n)
        self.struct = struct.Struct(f"{self.n}{_CODES[kind]}")  # packs and unpacks vals at C speed (2× a slice)
        self.vals = (_CTYPES[kind] * self.n)()
        self.at, self.end = at, at + self.n  # its place in the flat list of its direction
        self.sent: list[Any] | None = None  # the values last given to the FMU (inputs)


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
        # The hot calls go through a handle of their own on the FMU's library, with no argtypes: every argument
        # is made a ctypes object of its C type once (the component, each block's arrays and count), which
        # halves ctypes' cost of a call (~1.1 → ~0.5 µs). A Python FMU takes the GIL inside every call
        # (PyGILState_Ensure), so ctypes' release of it around the call is a hand-over for nothing: its
        # library is loaded as a PyDLL, called holding the GIL. A native FMU's calls let other threads run.
        python_fmu = (md.generationTool or "").startswith("PythonFMU")
        dll = (ctypes.PyDLL if python_fmu else ctypes.CDLL)(self.fmu.dll._name)
        self._comp = ctypes.c_void_p(self.fmu.component)
        self._set = {t: getattr(dll, f"fmi2Set{t}") for t in ("Real", "Integer", "Boolean")}
        self._get = {t: getattr(dll, f"fmi2Get{t}") for t in ("Real", "Integer", "Boolean")}
        self._do = dll.fmi2DoStep
        for f in (self._do, *self._set.values(), *self._get.values()):
            f.argtypes, f.restype = None, ctypes.c_int
        # fmi2DoStep's currentCommunicationPoint, communicationStepSize and noSetFMUStatePriorToCurrentPoint
        self._t, self._h, self._true = ctypes.c_double(0.0), ctypes.c_double(self.dt), ctypes.c_int(1)
        # per FMI type one block of inputs and one of outputs (refs in value-reference order, the order a
        # master usually sends: an FMU may take that call fastest), the blocks one after the other in one flat
        # list each way: inputs written into it by a writer per key, outputs read from it by a reader per key
        self._in_blocks, ins = self._layout(self._in)
        self._out_blocks, outs = self._layout(self._out)
        self._stage: list[Any] = [0] * sum(blk.n for blk in self._in_blocks)
        self._ins: list[tuple[str, Any, int | None]] = []  # key, its writer into the stage, the position of its seq
        for key, pos in ins:
            self._ins.append((key, writer(key, pos), pos.get(f"{prefix(key)}.seq")))
        self._flat: list[Any] = [0] * sum(blk.n for blk in self._out_blocks)
        # key, its reader, seq's position, stamp's scale, the key of its pose (state/* only)
        self._outs: list[tuple[str, Any, int | None, float, str | None]] = []
        for key, pos in outs:
            seq = pos.get(f"{prefix(key)}.seq")
            filled = tuple(f for f in ("seq", "stamp") if f"{prefix(key)}.{f}" not in pos)
            # the reader's arguments after the values: seq when the FMU has none, stamp (k·dt) when it has none
            pose = f"pose/{key.partition('/')[2]}" if key.startswith("state/") else None
            self._outs.append((key, reader(key, pos, filled), seq, self.dt if "stamp" in filled else 0.0, pose))

    @staticmethod
    def _layout(pairs_by_key: list[tuple[str, list[tuple[Variable, Any]]]]) -> tuple[
            list[_Block], list[tuple[str, dict[str, int]]]]:
        """The blocks (one per FMI type present, refs ascending, placed one after the other in a flat list)
        and, per key, each variable's position in that flat list."""
        by_kind: dict[str, list[tuple[int, str, str]]] = {"Real": [], "Integer": [], "Boolean": []}
        for key, pairs in pairs_by_key:
            for v, fv in pairs:
                by_kind[v.type].append((fv.valueReference, key, v.name))
        blocks: list[_Block] = []
        pos: dict[str, dict[str, int]] = {key: {} for key, _ in pairs_by_key}
        at = 0
        for kind, entries in by_kind.items():
            if not entries:
                continue
            entries.sort()
            blocks.append(_Block(kind, [vr for vr, _, _ in entries], at))
            for j, (_, key, name) in enumerate(entries):
                pos[key][name] = at + j
            at += len(entries)
        return blocks, list(pos.items())

    def _refuse_non_finite(self, k: int, out: list[tuple[str, Any]]) -> None:
        """A NaN or infinite output in a message published at tick k: one line naming the FMU's variable (the
        bus carries finite floats only). An FMU output no message published this tick is not looked at."""
        for key, msg in out:
            if key.startswith("pose/") or finite(msg):
                continue
            names = {v.name: fv.name for k2, pairs in self._out if k2 == key for v, fv in pairs}
            for v, x in zip(variables(key), flatten(key, msg), strict=True):
                if isinstance(x, float) and not math.isfinite(x):
                    raise FmuError(f"{self.name}: output {names.get(v.name, v.name)!r} is {x} at tick {k} "
                                   f"({v.description.split(':')[0]}); the bus carries finite floats only")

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
            comp, stage = self._comp, self._stage
            for key, put, seq in self._ins:
                msg = inbox.get(key)
                if msg is not None:
                    put(msg, stage)
                elif seq is not None:  # nothing published yet: seq 0 says so, the rest stays
                    stage[seq] = 0
            for blk in self._in_blocks:
                now = stage[blk.at:blk.end]
                if now == blk.sent:  # an FMU's input keeps its value: one unchanged since the last call stays
                    continue
                blk.struct.pack_into(blk.vals, 0, *now)
                blk.sent = now
                if self._set[blk.kind](comp, blk.refs, blk.count, blk.vals) > 1:
                    blk.sent = None
                    raise FmuError(f"{self.name}: fmi2Set{blk.kind} of {', '.join(self.inputs)} at tick {k} "
                                   f"failed{self._why()}")
            self._t.value = (k - 1) * self.dt  # (one c_double, set: cheaper than a new one per call)
            status = self._do(comp, self._t, self._h, self._true)
            if status > 1:
                raise FmuError(f"{self.name}: fmi2DoStep at t = {(k - 1) * self.dt:g} s (tick {k}) failed "
                               f"with status {status}{self._why()}")
        self.k = k
        comp, flat = self._comp, self._flat
        ok = True
        for blk in self._out_blocks:
            if self._get[blk.kind](comp, blk.refs, blk.count, blk.vals) > 1:
                raise FmuError(f"{self.name}: fmi2Get{blk.kind} of {', '.join(self.outputs)} at tick {k} "
                               f"failed{self._why()}")
            got = flat[blk.at:blk.end] = blk.struct.unpack_from(blk.vals)
            if blk.kind == "Real":
                ok = math.isfinite(sum(got))  # NaN and ±inf carry through a sum (as does an overflow: looked at)
        out: list[tuple[str, Any]] = []
        for key, make, at_seq, stamp_dt, pose_key in self._outs:
            if at_seq is not None:
                s = flat[at_seq]
                if s <= 0 or s == self.last.get(key):
                    continue  # nothing new on the key this tick
                self.last[key] = s
                msg = make(flat, k * stamp_dt) if stamp_dt else make(flat)
            else:
                s = self.seq[key] = self.seq.get(key, 0) + 1
                msg = make(flat, s, k * stamp_dt) if stamp_dt else make(flat, s)
            out.append((key, msg))
            if pose_key is not None and self.publish_pose:
                out.append((pose_key, pose_msg(msg)))
        if not ok:
            self._refuse_non_finite(k, out)
        return out
