"""FMI 2.0: shipsync's nodes exported as FMUs (pythonfmu) and validated (fmpy), the exported system in
libcosim against ``shipsync sim`` message for message, an exported plant and an independent FMU running as
plant-supply (fmpy), broken FMUs stopping a run in one line, and pythonfmu 0.7.0's multi-instance bug
reduced to a reproducer beside the workaround the exported FMUs carry.

Every run that instantiates an FMU is its own process (with a timeout): an FMU runs Python inside the
process, and a crash there must not take the test run down."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
from shipsync.fmi.names import variables

REPO = Path(__file__).resolve().parents[1]
SHIPSYNC = [sys.executable, "-m", "shipsync.services.cli"]
DURATION = "60"


def test_the_naming_rule_comes_from_the_contract() -> None:
    names = [v.name for v in variables("cmd/supply")]
    assert names == ["cmd_supply.stamp", "cmd_supply.seq", "cmd_supply.tau_cmd.x", "cmd_supply.tau_cmd.y",
                     "cmd_supply.tau_cmd.yaw", "cmd_supply.tau.x", "cmd_supply.tau.y", "cmd_supply.tau.yaw"]
    units = {v.name: v.unit for v in variables("state/main")}
    assert units["state_main.eta.yaw"] == "rad" and units["state_main.nu.x"] == "m/s"
    assert units["state_main.tau.yaw"] == "N.m" and units["state_main.nu_dot.yaw"] == "rad/s2"
    assert [v.type for v in variables("est") if v.field == "corrected"] == ["Boolean"]


def test_the_compiled_readers_and_writers_equal_gather_build_and_flatten() -> None:
    """names.reader and names.writer (straight-line code, the hot path on both sides of the FMU boundary)
    against the readable gather + build and flatten, for every key a stepped node reads or publishes, at
    scattered positions, with stamp and seq filled in, and with optional fields left out."""
    import random

    from shipsync.fmi.names import build, flatten, gather, published, reader, writer
    from shipsync.nodes.graph import GRAPH

    keys = sorted({k for n in GRAPH if n.stepped for k in (*n.inputs, *published(n.outputs))})
    assert {"cmd/supply", "state/main", "est", "mode"} <= set(keys)
    rng = random.Random(7)
    for key in keys:
        vs = variables(key)
        slots = rng.sample(range(3 * len(vs)), len(vs))
        pos = {v.name: p for v, p in zip(vs, slots, strict=True)}
        values: list[object] = [None] * (3 * len(vs))
        for i, v in enumerate(vs):
            values[pos[v.name]] = {"Real": 0.25 + i, "Integer": 3 + i, "Boolean": i % 2 == 1}[v.type]
        own = [values[pos[v.name]] for v in vs]
        msg = reader(key, pos)(values)
        assert msg == build(key, gather(key, own)), key
        out: list[object] = [None] * len(values)
        writer(key, pos)(msg, out)
        assert [out[pos[v.name]] for v in vs] == flatten(key, msg) == own, key
        # stamp and seq given by the caller, not by variables
        given = {v.name: p for v, p in zip(vs, slots, strict=True) if v.field not in ("stamp", "seq")}
        rest = [x if v.field not in ("stamp", "seq") else None for v, x in zip(vs, own, strict=True)]
        assert reader(key, given, ("seq", "stamp"))(values, 11, 2.5) == \
            build(key, {**gather(key, rest), "seq": 11, "stamp": 2.5}), key
        # optional fields without variables take their defaults, as build gives them
        part = {v.name: p for v, p in zip(vs, slots, strict=True) if v.required or v.field in ("stamp", "seq")}
        assert reader(key, part)(values) == \
            build(key, gather(key, [x if v.name in part else None for v, x in zip(vs, own, strict=True)])), key


def _run(*args: str, timeout: float = 240) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*SHIPSYNC, *args], capture_output=True, text=True, timeout=timeout, cwd=REPO)


@pytest.fixture(scope="module")
def system(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("system")
    r = _run("fmu", "system", "paper", "--duration", DURATION, "-o", str(out))
    assert r.returncode == 0, r.stderr
    return out


@pytest.mark.slow
def test_every_exported_fmu_validates_and_the_system_follows_the_graph(system: Path) -> None:
    from fmpy import read_model_description
    from fmpy.validation import validate_fmu

    for fmu in sorted(system.glob("*.fmu")):
        assert validate_fmu(str(fmu)) == [], fmu.name
        md = read_model_description(str(fmu))
        assert md.coSimulation.canGetAndSetFMUstate and not md.coSimulation.canHandleVariableCommunicationStepSize
        by = {v.name: v for v in md.modelVariables}
        assert by["dt"].causality == "calculatedParameter" and by["seed"].causality == "parameter"
        assert int(by["seed"].start) == 1
    md = read_model_description(str(system / "plant-supply.fmu"))
    by = {v.name: v for v in md.modelVariables}
    assert by["cmd_supply.tau.x"].causality == "input" and by["cmd_supply.tau.yaw"].unit == "N.m"
    assert by["state_supply.eta.x"].causality == "output" and by["state_supply.nu.yaw"].unit == "rad/s"
    xml = (system / "OspSystemStructure.xml").read_text()
    ssd = (system / "SystemStructure.ssd").read_text()
    # one connection per variable of every input a stepped node of the graph reads (state, meas, est, cmd, …)
    from shipsync.fmi.names import variables
    from shipsync.nodes.graph import GRAPH

    want = sum(len(variables(i)) for n in GRAPH if n.stepped for i in n.inputs)
    assert want > 100 and xml.count("<VariableConnection>") == want
    assert ssd.count("<ssd:Connection ") == want
    assert '<ssd:Connection startElement="controller" startConnector="cmd_supply.tau.x" endElement="plant-supply" ' \
        'endConnector="cmd_supply.tau.x" />' in ssd
    assert '<Variable simulator="controller" name="cmd_supply.tau.x" />' in xml


def _sim(out: Path, *node: str) -> tuple[subprocess.CompletedProcess[str], dict]:
    args = ["sim", "paper", "--duration", DURATION, "--out", str(out), "--no-report", "--quiet"]
    for n in node:
        args += ["--node", n]
    r = _run(*args)
    metrics = json.loads((out / "metrics.json").read_text()) if r.returncode == 0 else {}
    return r, metrics


@pytest.mark.slow
def test_an_exported_plant_as_plant_supply_reproduces_the_native_run(system: Path, tmp_path: Path) -> None:
    r0, native = _sim(tmp_path / "native")
    r1, fmu = _sim(tmp_path / "fmu", f"plant-supply=fmu:{system / 'plant-supply.fmu'}")
    assert r0.returncode == 0 and r1.returncode == 0, r1.stderr
    # the digest hashes both ships' η and ν at every tick as float64: equal means equal to the bit
    assert fmu["state_digest"] == native["state_digest"]
    assert fmu["final_error_xy_m"] == native["final_error_xy_m"]


def _mass_damper(tmp: Path, fail_at: int = 0, drop: str = "", nan_at: int = 0) -> Path:
    from pythonfmu import FmuBuilder

    src = (REPO / "tests" / "fmi" / "mass_damper.py").read_text()
    src = src.replace("FAIL_AT = 0", f"FAIL_AT = {fail_at}").replace("NAN_AT = 0", f"NAN_AT = {nan_at}")
    if drop:  # leave one output out (state_supply.nu.*)
        src = src.replace('(("eta", self.eta), ("nu", self.nu))', '(("eta", self.eta),)')
    name = f"mass_damper_{fail_at}_{nan_at}_{'drop' if drop else 'full'}"
    script = tmp / f"{name}.py"
    script.write_text(src.replace("class MassDamper", f"class {name.title().replace('_', '')}"))
    return Path(FmuBuilder.build_FMU(script, dest=tmp / f"{name}.fmu"))


@pytest.mark.slow
def test_an_independent_fmu_runs_as_plant_supply_and_matches_its_closed_form(tmp_path: Path) -> None:
    fmu = _mass_damper(tmp_path)
    code = f"""
import math
from shipsync.config.scenario import load_scenario
from shipsync.nodes.registry import build_node
from shipsync.wire.contract import Command
sc = load_scenario("paper").with_overrides(nodes=["plant-supply=fmu:{fmu}"])
node = build_node("plant-supply", sc)
tau = (2.0e4, -1.0e4, 5.0e6)
out = node.step(0, {{}})
for k in range(1, 101):
    out = node.step(k, {{"cmd/supply": Command((k - 1) * sc.dt, "controller", k, "supply", tau, tau)}})
st = dict(out)["state/supply"]
M, D = (6.0e6, 8.0e6, 4.0e9), (1.0e5, 2.0e5, 1.0e8)
t = 100 * sc.dt
for i in range(3):
    a, vinf = D[i] / M[i], tau[i] / D[i]
    assert math.isclose(st.nu[i], vinf * (1 - math.exp(-a * t)), rel_tol=1e-9), (i, st.nu[i])
    eta = (-45.0, 30.0, 0.0)[i] + vinf * (t - (1 - math.exp(-a * t)) / a)
    assert math.isclose(st.eta[i], eta, rel_tol=1e-9, abs_tol=1e-9), (i, st.eta[i], eta)
assert st.stamp == 100 * sc.dt and st.seq == 101 and st.source == "plant-supply"
print("ok")
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "ok" in r.stdout, r.stderr
    r, m = _sim(tmp_path / "run", f"plant-supply=fmu:{fmu}")
    assert r.returncode == 0, r.stderr
    assert m["steps"] == 601 and math.isfinite(m["final_error_xy_m"])


@pytest.mark.slow
def test_an_fmu_without_a_required_output_is_refused_in_one_line(tmp_path: Path) -> None:
    fmu = _mass_damper(tmp_path, drop="nu")
    r, _ = _sim(tmp_path / "run", f"plant-supply=fmu:{fmu}")
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert fmu.name in lines[0] and "state_supply.nu.x" in lines[0]


@pytest.mark.slow
def test_a_failing_do_step_stops_the_run_cleanly_with_its_mcap_finished(tmp_path: Path) -> None:
    from mcap.reader import make_reader

    fmu = _mass_damper(tmp_path, fail_at=5)
    r, _ = _sim(tmp_path / "run", f"plant-supply=fmu:{fmu}")
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert fmu.name in lines[0] and "step(5)" in lines[0] and "fmi2DoStep" in lines[0]
    with open(tmp_path / "run" / "run.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics.message_count > 0


@pytest.mark.slow
def test_a_non_finite_fmu_output_stops_the_run_in_one_line_naming_the_variable(tmp_path: Path) -> None:
    fmu = _mass_damper(tmp_path, nan_at=7)
    r, _ = _sim(tmp_path / "run", f"plant-supply=fmu:{fmu}")
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert fmu.name in lines[0] and "'state_supply.eta.x' is nan at tick 7" in lines[0], lines[0]


@pytest.mark.slow
def test_the_exported_fmu_answers_one_call_for_all_and_one_call_per_variable_alike(system: Path) -> None:
    """The slave's get/set: all the inputs (or outputs) of a type in value-reference order are one slice of
    its values; any other call goes variable by variable. Both ways give the same values."""
    code = f"""
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave
p = "{system / 'plant-supply.fmu'}"
md = read_model_description(p)
def vrs(causality, kind):
    return [v.valueReference for v in md.modelVariables if v.causality == causality and v.type == kind]
f = FMU2Slave(guid=md.guid, unzipDirectory=extract(p), modelIdentifier=md.coSimulation.modelIdentifier)
f.instantiate(); f.setupExperiment(startTime=0.0); f.enterInitializationMode(); f.exitInitializationMode()
rin, iin, rout, iout = vrs("input", "Real"), vrs("input", "Integer"), vrs("output", "Real"), vrs("output", "Integer")
xs = [1000.0 * (i + 1) for i in range(len(rin))]
f.setReal(rin, xs); f.setInteger(iin, [5] * len(iin))          # one slice each
ok = [f.getReal([vr])[0] for vr in rin] == xs                  # read back one by one
for vr, x in zip(reversed(rin), reversed(xs)):                 # set one by one, backwards
    f.setReal([vr], [x + 1.0])
ok &= f.getReal(rin) == [x + 1.0 for x in xs]
f.doStep(0.0, 0.1)
ok &= f.getReal(rout) == [f.getReal([vr])[0] for vr in rout] and f.getInteger(iout) == [2]  # tick 1: seq 2
ok &= f.getReal(rout[::-1]) == f.getReal(rout)[::-1]
try:
    f.getReal(iout)
    ok = False
except Exception:                                              # an Integer asked for as Real: an error
    pass
print(ok and len(rin) > 20 and len(rout) > 10)
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.stdout.strip().splitlines()[-1:] == ["True"], r.stdout[-2000:] + r.stderr[-2000:]


@pytest.mark.slow
def test_the_exported_fmu_refuses_another_step_size(system: Path) -> None:
    code = f"""
from fmpy import read_model_description, extract
from fmpy.fmi2 import FMU2Slave
p = "{system / 'helm.fmu'}"
md = read_model_description(p)
f = FMU2Slave(guid=md.guid, unzipDirectory=extract(p), modelIdentifier=md.coSimulation.modelIdentifier)
f.instantiate(); f.setupExperiment(startTime=0.0); f.enterInitializationMode(); f.exitInitializationMode()
f.doStep(0.0, 0.1)
try:
    f.doStep(0.1, 0.05)
except Exception as exc:
    print("refused", exc)
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert "refused" in r.stdout, r.stdout + r.stderr
    assert "status 2 (discard)" in r.stdout  # pythonfmu: do_step returned False (the reason goes to the log)


_INSTANCES = """
import gc, sys
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave
p, n = sys.argv[1], int(sys.argv[2])
md = read_model_description(p)
d = extract(p)
keep = []
for i in range(n):
    f = FMU2Slave(guid=md.guid, unzipDirectory=d, modelIdentifier=md.coSimulation.modelIdentifier,
                  instanceName=f"i{i}")
    f.instantiate(loggingOn=True)
    f.setupExperiment(startTime=0.0)
    f.enterInitializationMode()
    f.exitInitializationMode()
    f.doStep(0.0, 0.1)
    keep.append(f)
    gc.collect()
    print("instance", i, flush=True)
"""


@pytest.mark.slow
def test_pythonfmu_findclass_over_releases_the_module_dict_and_one_reference_back_fixes_it(
        system: Path, tmp_path: Path) -> None:
    """pythonfmu 0.7.0's findClass (PySlaveInstance.cpp) ends with ``Py_DECREF(pGlobals)`` on the borrowed
    ``PyModule_GetDict`` of the FMU's module: one reference too many per instance. A script whose class
    body holds no functions (nothing else keeps the dict) loses the dict at the second instance; the
    exported FMUs take one reference back per execution of their module (shipsync.fmi.export)."""
    from pythonfmu import FmuBuilder

    base = REPO / "tests" / "fmi" / "tiny_base.py"
    plain = tmp_path / "plain" / "sub.py"
    fixed = tmp_path / "fixed" / "subfix.py"
    for script, extra in ((plain, ""), (fixed, "ctypes.pythonapi.Py_IncRef(ctypes.py_object(globals()))\n")):
        script.parent.mkdir()
        (script.parent / base.name).write_text(base.read_text())  # the builder imports the script
        script.write_text("import ctypes\n\nfrom tiny_base import TinyBase\n\n" + extra
                          + f"\n\nclass {script.stem.title()}(TinyBase):\n    pass\n")
    fmus = [Path(FmuBuilder.build_FMU(s, dest=s.parent, project_files=[s.parent / base.name]))
            for s in (plain, fixed)]

    def instances(fmu: Path, n: int) -> subprocess.CompletedProcess[str]:
        return subprocess.run([sys.executable, "-c", _INSTANCES, str(fmu), str(n)], capture_output=True,
                              text=True, timeout=120)

    bad = instances(fmus[0], 3)
    if bad.returncode == 0:
        pytest.fail("pythonfmu's findClass no longer over-releases the module dict: the workaround in "
                    "shipsync.fmi.export (and this reproducer) can go")
    made = [ln for ln in bad.stdout.splitlines() if ln.startswith("instance")]
    assert made == ["instance 0"], bad.stdout  # the first instance works, the second not
    # the freed dict shows as "module has no attribute 'Sub'", as another object ("bad argument to internal
    # function") or as a segfault, depending on what reused its memory
    assert "[ctor] findClass" in bad.stdout or bad.returncode < 0, bad.stdout + bad.stderr
    good = instances(fmus[1], 20)
    assert good.returncode == 0, good.stdout + good.stderr
    assert [ln for ln in good.stdout.splitlines() if ln.startswith("instance")][-1] == "instance 19"
    # and the exported FMUs: three instances of one in a process (libcosim's system has one of each, and
    # each FMU's module has its own name, so that alone would not show it)
    own = instances(system / "helm.fmu", 3)
    assert own.returncode == 0, own.stdout[-2000:] + own.stderr[-2000:]


_COSIM = """
import json, sys
from pathlib import Path
from shipsync.config.scenario import load_scenario
from shipsync.fmi.osp import run_system
sc = load_scenario("paper").with_overrides(duration_s=float(sys.argv[2]))
trace = {}
metrics = run_system(sc, Path(sys.argv[1]), trace=trace)
ssp = run_system(sc, Path(sys.argv[1]), ssp=True)  # the same system from SystemStructure.ssd
Path(sys.argv[3]).write_text(json.dumps({"metrics": metrics, "ssp": ssp, "trace": trace}))
"""


@pytest.mark.slow
def test_the_system_in_libcosim_reproduces_sim_message_for_message(system: Path, tmp_path: Path) -> None:
    """All eight exported FMUs in one libcosim execution (fixed step at dt) against ``shipsync sim``'s MCAP:
    every message every node published, every variable, matched by key and seq."""
    from shipsync.fmi.names import flatten, published
    from shipsync.log.mcaplog import read_messages
    from shipsync.nodes.graph import NODES, STEPPED
    from shipsync.wire.contract import decode

    out = tmp_path / "cosim.json"
    r = subprocess.run([sys.executable, "-c", _COSIM, str(system), DURATION, str(out)], capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    got = json.loads(out.read_text())
    r0, native = _sim(tmp_path / "native")
    assert r0.returncode == 0, r0.stderr
    assert got["metrics"]["state_digest"] == native["state_digest"]
    assert got["metrics"]["final_error_xy_m"] == native["final_error_xy_m"]
    assert got["metrics"]["min_separation_m"] == native["min_separation_m"]
    assert got["ssp"]["state_digest"] == native["state_digest"]
    keys = {o for n in STEPPED for o in published(NODES[n].outputs)}
    assert set(got["trace"]) == keys
    logged: dict[tuple[str, int], list] = {}
    for m in read_messages(tmp_path / "native" / "run.mcap"):
        if m.suffix in keys:
            msg = decode(m.kind, m.data)
            logged[(m.suffix, msg.seq)] = flatten(m.suffix, msg)
    compared = worst = 0.0
    for key, rows in got["trace"].items():
        seq = next(i for i, v in enumerate(variables(key)) if v.field == "seq")
        assert len(rows) >= 0.9 * (float(DURATION) * 10) or key == "mode", (key, len(rows))
        for k, values in rows:
            want = logged[(key, values[seq])]
            for v, a, b in zip(variables(key), values, want, strict=True):
                compared += 1
                if v.type == "Real":
                    worst = max(worst, abs(a - b) / max(abs(b), 1e-300))
                else:
                    assert a == b, (key, k, v.name, a, b)
    assert compared > 50_000
    assert worst <= 1e-9, worst  # measured: 0.0, bit for bit


@pytest.mark.slow
def test_the_exported_fmu_state_restores_and_serializes(system: Path) -> None:
    """getFMUstate after 10 ticks, 10 more, back to the state (and through serialize/deserialize), the same
    10 again: the same outputs to the bit."""
    code = f"""
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave
p = "{system / 'plant-supply.fmu'}"
md = read_model_description(p)
refs = [v.valueReference for v in md.modelVariables if v.causality == "output" and v.type == "Real"]
tau = [v.valueReference for v in md.modelVariables if v.name.startswith("cmd_supply.tau.")]
seq = [v.valueReference for v in md.modelVariables if v.name == "cmd_supply.seq"]
f = FMU2Slave(guid=md.guid, unzipDirectory=extract(p), modelIdentifier=md.coSimulation.modelIdentifier)
f.instantiate(); f.setupExperiment(startTime=0.0); f.enterInitializationMode(); f.exitInitializationMode()
def run(k0):
    out = []
    for k in range(k0, k0 + 10):
        f.setReal(tau, [1.0e4 * (k % 3), -2.0e3, 1.0e5]); f.setInteger(seq, [k + 1])
        f.doStep(k * 0.1, 0.1)
        out.append(f.getReal(refs))
    return out
run(0)
state = f.getFMUstate()
a = run(10)
f.setFMUstate(state)
b = run(10)
blob = f.serializeFMUstate(f.getFMUstate())
c = run(20)
f.setFMUstate(f.deSerializeFMUstate(blob))
d = run(20)
print(a == b and c == d and a != c and len(a[0]) == len(refs) > 10)
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.stdout.strip().splitlines()[-1:] == ["True"], r.stdout[-2000:] + r.stderr[-2000:]


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_an_fmu_plant_runs_as_its_own_process_in_up_lockstep_real_time_and_replay_rerun(
        system: Path, tmp_path: Path) -> None:
    """``--node plant-supply=fmu:…`` in ``up``: the plant-supply service steps the FMU in its own process.
    Lockstep gives sim's digest with the same FMU; ``replay --rerun plant-supply`` with it reproduces every
    recorded state; real time keeps the ships apart."""
    node = f"plant-supply=fmu:{system / 'plant-supply.fmu'}"
    r0, sim = _sim(tmp_path / "sim", node)
    assert r0.returncode == 0, r0.stderr
    # (start-up on a loaded machine can take a while: ten processes import shipsync, one loads an FMU)
    up = _run("up", "paper", "--duration", DURATION, "--clock", "lockstep", "--viewer", "none", "--node", node,
              "--alive-timeout", "120", "--out", str(tmp_path / "up"), timeout=300)
    assert up.returncode == 0, up.stderr[-3000:]
    assert f"plant-supply runs fmu:{system / 'plant-supply.fmu'}" in up.stderr
    assert "[plant-supply ] plant-supply: 601 steps" in up.stdout + up.stderr  # the service process's own line
    lock = json.loads((tmp_path / "up" / "metrics.json").read_text())
    assert lock["state_digest"] == sim["state_digest"]
    rr = _run("replay", str(tmp_path / "up" / "run.mcap"), "--rerun", "plant-supply", "--node", node, "--json",
              timeout=200)
    assert rr.returncode == 0, rr.stderr[-3000:]
    report = json.loads(rr.stdout.strip().splitlines()[-1])
    assert set(report["keys"]) == {"state/supply"} and not report["unmatched"]
    st = report["keys"]["state/supply"]
    assert st["compared"] == 601 and st["only_recorded"] == 0 and st["only_fresh"] == 0
    assert all(f["max_abs_diff"] == 0.0 for f in st["fields"].values())
    rt = _run("up", "paper", "--duration", "30", "--clock", "realtime", "--speed", "10", "--viewer", "none",
              "--allow-overruns", "--no-logger", "--node", node, "--alive-timeout", "120",
              "--out", str(tmp_path / "rt"), timeout=240)
    assert rt.returncode == 0, rt.stderr[-3000:]
    assert "plant-supply runs fmu:" in rt.stderr
    metrics = json.loads((tmp_path / "rt" / "metrics.json").read_text())
    assert metrics["steps"] > 250 and metrics["min_separation_m"] > 35.0
