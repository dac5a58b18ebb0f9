"""FMI: the cost of an FMU-backed plant per step against the built-in one (target ≤ 3×), for shipsync's
own plant exported (pythonfmu) and for the mass–damper of tests/fmi; and the exported system of every node
in OSP's libcosim (libcosimpy) against ``shipsync sim``, real-time factor and the same digest. Prints one
JSON object.

Every measurement is its own process; the three plants alternate round by round (A/B/C, ``--rounds``) and
the medians are reported, so a change of load hits them alike.
``python -m benchmarks.bench_fmi [--ticks N] [--rounds R] [--duration S] [--quick]``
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
import json, sys, time
from shipsync.config.scenario import load_scenario
from shipsync.nodes.registry import build_node
from shipsync.wire.contract import Command
n = int(sys.argv[1])
sc = load_scenario("paper").with_overrides(duration_s=600, nodes=sys.argv[2:])
node = build_node("plant-supply", sc)
tau = (1.0e4, 2.0e3, 1.0e5)
node.step(0, {})
k = 0
def run(m):
    global k
    for _ in range(m):
        k += 1
        node.step(k, {"cmd/supply": Command((k - 1) * sc.dt, "controller", k, "supply", tau, tau)})
run(200)  # warm-up (the FMU loads at step 0, caches fill)
# CPU time of this thread: what the step costs, not what other processes on the machine take from it
t = time.thread_time()
run(n)
out = {"us": (time.thread_time() - t) / n * 1e6}
fmu = getattr(node, "node", node)
if hasattr(fmu, "_comp"):  # where an FMU-backed step goes: each FMI call alone, the same number of times
    c = fmu._comp
    def each(label, call):
        t = time.thread_time()
        for _ in range(n):
            call()
        out[label] = (time.thread_time() - t) / n * 1e6
    for b in fmu._in_blocks:
        each(f"fmi2Set{b.kind} ({b.n})", lambda b=b: fmu._set[b.kind](c, b.refs, b.n, b.vals))
    for b in fmu._out_blocks:
        each(f"fmi2Get{b.kind} ({b.n})", lambda b=b: fmu._get[b.kind](c, b.refs, b.n, b.vals))
    def do():
        global k
        k += 1
        fmu._do(c, (k - 1) * sc.dt, sc.dt, 1)
    each("fmi2DoStep (with its inputs unchanged)", do)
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
    ap.add_argument("--ticks", type=int, default=3000)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--duration", type=float, default=None, help="simulated s of the libcosim run "
                    "(default: the paper scenario's)")
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args()
    ticks, rounds = (600, 2) if a.quick else (a.ticks, a.rounds)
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
        plants = {"native": (), "exported": (f"plant-supply=fmu:{own}",), "mass_damper": (f"plant-supply=fmu:{md}",)}
        us: dict[str, list[float]] = {name: [] for name in plants}
        parts: dict[str, dict[str, list[float]]] = {name: {} for name in plants}
        for _ in range(rounds):
            for name, node in plants.items():
                got = json.loads(_py(_STEP, str(ticks), *node))
                us[name].append(got.pop("us"))
                for label, x in got.items():
                    parts[name].setdefault(label, []).append(x)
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
        "ticks": ticks, "rounds": rounds, "loadavg_1min": load,
        "plant_native_us_per_step": nat,
        "plant_exported_fmu_us_per_step": own_us,
        "plant_mass_damper_fmu_us_per_step": md_us,
        "samples_us": us,
        "where_it_goes_us": {name: {label: median(xs) for label, xs in p.items()} for name, p in parts.items() if p},
        "exported_fmu_over_native": own_us / nat,
        "mass_damper_fmu_over_native": md_us / nat,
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
