"""FMI: the cost of an FMU-backed plant per step against the built-in one (target ≤ 3×), for shipsync's
own plant exported (pythonfmu) and for the mass–damper of tests/fmi; and the exported system of every node
in OSP's libcosim (libcosimpy) against ``shipsync sim``, real-time factor and the same digest. Prints one
JSON object.

The plants run side by side in one process: a chunk of ticks of each in turn (the order rotating), CPU time
of the stepping thread per chunk, in ``--rounds`` processes; reported are the medians per step and the
median of the chunk-by-chunk ratios (each FMU chunk over the native chunk run beside it), so a change of
load hits them alike. Beside them, the floor: the same five FMI calls per tick into a pythonfmu FMU that
does nothing (benchmarks/fmi/bare.py), and each FMI call of the exported plant alone.
``python -m benchmarks.bench_fmi [--chunk N] [--chunks C] [--rounds R] [--duration S] [--quick]``
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
from pathlib import Path

from benchmarks import ROOT, median

_STEP = """
import ctypes, json, statistics, sys, tempfile, time
from shipsync.config.scenario import load_scenario
from shipsync.nodes.registry import build_node
from shipsync.wire.contract import Command, ShipState
chunk, chunks, bare = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
plants = json.loads(sys.argv[4])  # name -> --node choices
tau = (1.0e4, 2.0e3, 1.0e5)
nodes, ks = {}, {}
for name, choice in plants.items():
    sc = load_scenario("paper").with_overrides(duration_s=(chunks + 2) * chunk * 0.1 + 100, nodes=choice)
    nodes[name] = build_node("plant-supply", sc)
    nodes[name].step(0, {})  # the FMU loads at step 0
    ks[name] = 0
dt = sc.dt
def run(name, m):
    # what the plant's inbox holds in a sim: tick k - 1's command and the main ship's state, new every tick
    node, k = nodes[name], ks[name]
    for _ in range(m):
        k += 1
        t = (k - 1) * dt
        main = ShipState(t, "plant-main", k, "main", (0.1 * t, 30.0, 0.01), (0.1, 0.0, 0.0), tau, (0.0, 0.0, 0.0))
        node.step(k, {"cmd/supply": Command(t, "controller", k, "supply", tau, tau), "state/main": main})
    ks[name] = k
for name in nodes:
    run(name, 200)  # warm-up: caches fill
# side by side: one chunk of each plant in turn (the order rotating), CPU time of this thread per chunk
us = {name: [] for name in nodes}
names = list(nodes)
for c in range(chunks):
    for name in names[c % len(names):] + names[:c % len(names)]:
        t = time.thread_time()
        run(name, chunk)
        us[name].append((time.thread_time() - t) / chunk * 1e6)
out = {"us": us}
def each(call, n=chunk):
    t = time.thread_time()
    for _ in range(n):
        call()
    return (time.thread_time() - t) / n * 1e6
fmu = nodes["exported"].node  # where an FMU-backed step goes: each FMI call alone, as many times
c, parts = fmu._comp, {}
for b in fmu._in_blocks:
    parts[f"fmi2Set{b.kind} ({b.n})"] = each(lambda b=b: fmu._set[b.kind](c, b.refs, b.count, b.vals))
def do():
    k = ks["exported"] = ks["exported"] + 1
    fmu._t.value = (k - 1) * dt
    fmu._do(c, fmu._t, fmu._h, fmu._true)
parts["fmi2DoStep"] = each(do)
for b in fmu._out_blocks:
    parts[f"fmi2Get{b.kind} ({b.n})"] = each(lambda b=b: fmu._get[b.kind](c, b.refs, b.count, b.vals))
out["parts"] = parts
# the floor: the same five calls into a pythonfmu FMU whose every call does nothing
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave
md = read_model_description(bare)
f = FMU2Slave(guid=md.guid, unzipDirectory=extract(bare, tempfile.mkdtemp()),
              modelIdentifier=md.coSimulation.modelIdentifier, instanceName="bare")
f.instantiate(); f.setupExperiment(startTime=0.0); f.enterInitializationMode(); f.exitInitializationMode()
lib, comp = ctypes.PyDLL(f.dll._name), ctypes.c_void_p(f.component)
vr = {v.name: (ctypes.c_uint * 1)(v.valueReference) for v in md.modelVariables}
one, x, i = ctypes.c_size_t(1), (ctypes.c_double * 1)(), (ctypes.c_int * 1)()
t, h = ctypes.c_double(), ctypes.c_double(dt)
tick = [0]
def bare_step():
    lib.fmi2SetReal(comp, vr["x"], one, x)
    lib.fmi2SetInteger(comp, vr["i"], one, i)
    t.value = tick[0] * dt
    tick[0] += 1
    lib.fmi2DoStep(comp, t, h, ctypes.c_int(1))
    lib.fmi2GetReal(comp, vr["y"], one, x)
    lib.fmi2GetInteger(comp, vr["j"], one, i)
out["bare_us"] = statistics.median(each(bare_step) for _ in range(chunks))
print(json.dumps(out))
"""

_COSIM = """
import json, sys
from pathlib import Path
from shipsync.config.scenario import load_scenario
from shipsync.fmi.osp import run_system
sc = load_scenario("paper").with_overrides(duration_s=float(sys.argv[2]))
print(json.dumps(run_system(sc, Path(sys.argv[1]))))
"""


def _children_cpu_s() -> float:
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def _py(code: str, *args: str, timeout: float = 900) -> str:
    r = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, timeout=timeout)
    if r.returncode != 0:
        raise SystemExit(f"bench_fmi: {' '.join(args)}: exit {r.returncode}: {r.stderr.strip()[-2000:]}")
    return r.stdout.strip().splitlines()[-1]


def _sim(duration: float, out: Path, *extra: str) -> dict:
    """``shipsync sim``'s metrics, with the CPU seconds of its process (start-up included) as ``cpu_s``."""
    cpu = _children_cpu_s()
    subprocess.run([sys.executable, "-m", "shipsync.services.cli", "sim", "paper", "--duration", repr(duration),
                    "--out", str(out), "--no-report", "--quiet", *extra], check=True, timeout=900,
                   capture_output=True)
    return {**json.loads((out / "metrics.json").read_text()), "cpu_s": _children_cpu_s() - cpu}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--chunk", type=int, default=500, help="ticks of one plant in one go")
    ap.add_argument("--chunks", type=int, default=8, help="chunks of each plant in one process, side by side")
    ap.add_argument("--rounds", type=int, default=3, help="processes")
    ap.add_argument("--duration", type=float, default=None, help="simulated s of the libcosim run "
                    "(default: the paper scenario's)")
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args()
    chunk, chunks, rounds = (300, 3, 1) if a.quick else (a.chunk, a.chunks, a.rounds)
    from pythonfmu import FmuBuilder
    from shipsync.config.scenario import load_scenario
    from shipsync.fmi.export import export_fmu, export_system

    paper = load_scenario("paper")
    duration = (120.0 if a.quick else paper.duration_s) if a.duration is None else a.duration
    load = [os.getloadavg()[0]]
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        own = export_fmu(paper.with_overrides(duration_s=600), "plant-supply", d / "plant.fmu")
        md = Path(FmuBuilder.build_FMU(ROOT / "tests" / "fmi" / "mass_damper.py", dest=d / "md.fmu"))
        bare = Path(FmuBuilder.build_FMU(ROOT / "benchmarks" / "fmi" / "bare.py", dest=d / "bare.fmu"))
        plants = {"native": [], "exported": [f"plant-supply=fmu:{own}"], "mass_damper": [f"plant-supply=fmu:{md}"]}
        us: dict[str, list[float]] = {name: [] for name in plants}
        ratios: dict[str, list[float]] = {name: [] for name in plants if name != "native"}
        parts: dict[str, list[float]] = {}
        bare_us: list[float] = []
        for _ in range(rounds):
            got = json.loads(_py(_STEP, str(chunk), str(chunks), str(bare), json.dumps(plants)))
            for name, xs in got["us"].items():
                us[name] += xs
                if name != "native":  # each chunk against the native chunk run beside it
                    ratios[name] += [x / n for x, n in zip(xs, got["us"]["native"], strict=True)]
            for label, x in got["parts"].items():
                parts.setdefault(label, []).append(x)
            bare_us.append(got["bare_us"])
        load.append(os.getloadavg()[0])
        # the whole system in libcosim, beside sim (with its MCAP, and without, which is like for like)
        export_system(paper.with_overrides(duration_s=duration), d / "system")
        fmus = len(list((d / "system").glob("*.fmu")))
        cpu = _children_cpu_s()
        cosim = json.loads(_py(_COSIM, str(d / "system"), repr(duration)))
        cosim["cpu_s"] = _children_cpu_s() - cpu
        sim = _sim(duration, d / "sim")
        sim_bare = _sim(duration, d / "sim-bare", "--no-mcap")
        load.append(os.getloadavg()[0])
    nat, own_us, md_us = (median(us[n]) for n in plants)
    print(json.dumps({
        "chunk_ticks": chunk, "chunks": chunks, "rounds": rounds, "loadavg_1min": load,
        "plant_native_us_per_step": nat,
        "plant_exported_fmu_us_per_step": own_us,
        "plant_mass_damper_fmu_us_per_step": md_us,
        "samples_us": us,
        "where_it_goes_us": {"exported": {label: median(xs) for label, xs in parts.items()}},
        # five FMI calls (set Real, set Integer, doStep, get Real, get Integer) into an FMU that does nothing
        "bare_pythonfmu_step_us": median(bare_us),
        "bare_pythonfmu_step_over_native": median(bare_us) / nat,
        # the medians of the chunk-by-chunk ratios (each FMU chunk over the native chunk beside it)
        "exported_fmu_over_native": median(ratios["exported"]),
        "mass_damper_fmu_over_native": median(ratios["mass_damper"]),
        "exported_fmu_over_native_of_medians": own_us / nat,
        "target_ratio": 3.0,
        "system": {
            "duration_s": duration, "steps": cosim["steps"], "fmus": fmus,
            "libcosim_wall_s": cosim["wall_s"], "libcosim_realtime_factor": cosim["realtime_factor"],
            "sim_wall_s": sim["wall_s"], "sim_realtime_factor": sim["realtime_factor"],
            "sim_no_mcap_wall_s": sim_bare["wall_s"], "sim_no_mcap_realtime_factor": sim_bare["realtime_factor"],
            # CPU seconds of each whole process (interpreter start-up and, for libcosim, loading 8 FMUs included):
            # what the run costs whatever else the machine is doing
            "libcosim_cpu_s": cosim["cpu_s"], "sim_cpu_s": sim["cpu_s"], "sim_no_mcap_cpu_s": sim_bare["cpu_s"],
            "libcosim_realtime_factor_cpu": duration / cosim["cpu_s"],
            "sim_realtime_factor_cpu": duration / sim["cpu_s"],
            "same_digest": cosim["state_digest"] == sim["state_digest"] == sim_bare["state_digest"],
            "final_error_xy_m": [cosim["final_error_xy_m"], sim["final_error_xy_m"]],
        },
    }, indent=2))


if __name__ == "__main__":
    main()
