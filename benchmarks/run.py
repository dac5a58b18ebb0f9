"""``make bench``: run every benchmark that exists and write ``docs/BENCHMARKS.md``.

Each ``benchmarks/bench_*.py`` runs as its own process (one at a time, with a timeout) and prints one
JSON object; this collects them, names the machine, and lays out every figure next to its target
(meets / misses / not measured). A benchmark that is missing, fails or times out is listed as not
measured with the reason; nothing is filled in.

``python -m benchmarks.run --out docs/BENCHMARKS.md [--quick] [--only sim,dora]``;
``--render results.json`` re-renders a previous run's raw results without measuring again.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import math
import os
import platform
import shlex
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

from benchmarks import ROOT, median

RESULTS = ROOT / "runs" / "bench" / "results.json"


@dataclass(frozen=True, slots=True)
class Bench:
    name: str
    module: str
    title: str
    timeout_s: float
    args: tuple[str, ...] = ()


BENCHES: tuple[Bench, ...] = (
    Bench("sim", "bench_sim", "In one process: `shipsync sim`", 600),
    # the real-time configuration at 100 Hz for the 10 minutes; the defaults for 60 s (reported only)
    Bench("bus", "bench_bus", "The bus limit, lockstep and real time", 1500),
    Bench("dora", "bench_dora", "The peer: dora-rs, and start-up", 900),
    Bench("logging", "bench_logging", "Logging and replay", 600),
    Bench("view", "bench_view", "Viewing a recording", 600),
    Bench("live", "bench_live", "The live view keeps up", 900),
    Bench("memory", "bench_memory", "Memory against run length", 1200),
    Bench("batch", "bench_batch", "Campaign throughput: the batch engine", 1500),
    Bench("foxglove", "bench_foxglove", "What the Foxglove display channels cost `shipsync sim`", 900),
    Bench("campaign", "bench_campaign", "Campaign scaling: 1 and 2 workers", 1500),
    Bench("fmi", "bench_fmi", "FMI: an FMU-backed plant, and the exported system in libcosim", 1200),
    Bench("secure", "bench_secure", "The cost of the secured default", 900),
)
BUDGET_S = 30 * 60


# --------------------------------------------------------------------------------------------
# the machine
# --------------------------------------------------------------------------------------------

def _read(path: str) -> str:
    try:
        return Path(path).read_text(encoding="utf-8", errors="replace")
    except OSError:
        return ""


def _version(dist: str) -> str:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return "not installed"


def machine() -> dict[str, Any]:
    cpu = next((ln.split(":", 1)[1].strip() for ln in _read("/proc/cpuinfo").splitlines()
                if ln.startswith("model name")), platform.processor() or "unknown")
    mem_kb = next((int(ln.split()[1]) for ln in _read("/proc/meminfo").splitlines() if ln.startswith("MemTotal")), 0)
    osname = next((ln.split("=", 1)[1].strip().strip('"') for ln in _read("/etc/os-release").splitlines()
                   if ln.startswith("PRETTY_NAME=")), platform.system())
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count() or 0
    dora_py = ROOT / "benchmarks" / ".venv-dora" / "lib"
    dora_v = "not installed"
    for d in dora_py.glob("python*/site-packages/dora_rs-*.dist-info"):
        dora_v = d.name.removesuffix(".dist-info").split("-")[1]
    pkgs = {d: _version(d) for d in ("shipsync", "eclipse-zenoh", "numpy", "scipy", "protobuf", "mcap",
                                     "rerun-sdk")}
    pkgs["dora-rs (benchmark venv)"] = dora_v
    return {
        "cpu": cpu, "cores": os.cpu_count(), "usable_cores": usable,
        "memory_gib": round(mem_kb / 2**20, 1), "os": f"{osname} ({platform.release()})",
        "python": platform.python_version(), "packages": pkgs, "git": _git(),
    }


def _git() -> str:
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                              timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT,
                               capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return f"{head}{' + uncommitted changes' if dirty else ''}" if head else "unknown"


def loadavg() -> str:
    return " ".join(_read("/proc/loadavg").split()[:3]) or "unknown"


# --------------------------------------------------------------------------------------------
# running
# --------------------------------------------------------------------------------------------

def last_json(text: str) -> Any:
    """The JSON object a benchmark printed: the whole stdout, or else its last line that parses."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        pass
    for line in reversed(text.strip().splitlines()):
        line = line.strip()
        if line.startswith("{"):
            try:
                return json.loads(line)
            except json.JSONDecodeError:
                continue
    raise ValueError("no JSON object on stdout")


def baseline_build(ref: str) -> tuple[str, str]:
    """``ref``'s package installed (no dependencies: this venv's serve both) under ``runs/bench/baseline/``:
    ``(its short hash, the command that runs its shipsync)``. The sim bench interleaves its runs with
    this build's, so a slowdown shows side by side in one run."""
    import tempfile

    def git(*args: str) -> str:
        return subprocess.run(["git", *args], cwd=ROOT, check=True, capture_output=True, text=True).stdout.strip()

    try:
        sha = git("rev-parse", "--short", f"{ref}^{{commit}}")
    except subprocess.CalledProcessError as exc:
        raise SystemExit(f"bench: --baseline {ref}: not a commit of this repository ({exc.stderr.strip()})") from None
    dest = RESULTS.parent / "baseline" / sha
    if not (dest / "shipsync" / "__init__.py").exists():
        with tempfile.TemporaryDirectory() as src:
            archive = subprocess.run(["git", "archive", sha], cwd=ROOT, check=True, capture_output=True).stdout
            subprocess.run(["tar", "-x", "-C", src], input=archive, check=True)
            subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation",
                            "--no-compile", "--target", str(dest), src], check=True, timeout=600)
    return sha, f"env PYTHONPATH={dest} {sys.executable} -P -m shipsync"


def run_bench(b: Bench, quick: bool, extra: tuple[str, ...] = ()) -> dict[str, Any]:
    path = ROOT / "benchmarks" / f"{b.module}.py"
    if not path.exists():
        return {"status": "missing", "reason": f"`benchmarks/{b.module}.py` is not written yet"}
    argv = [sys.executable, "-m", f"benchmarks.{b.module}", *b.args, *extra]
    if quick:
        helptext = subprocess.run([*argv, "--help"], cwd=ROOT, capture_output=True, text=True, timeout=60).stdout
        if "--quick" in helptext:
            argv.append("--quick")
    print(f"bench: {shlex.join(argv[1:])} (timeout {b.timeout_s:g} s, load {loadavg()})", file=sys.stderr,
          flush=True)
    t0 = time.perf_counter()
    try:
        p = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=b.timeout_s)
    except subprocess.TimeoutExpired:
        return {"status": "timeout", "reason": f"did not finish within {b.timeout_s:g} s",
                "wall_s": time.perf_counter() - t0, "command": shlex.join(argv[1:])}
    wall = time.perf_counter() - t0
    base = {"wall_s": wall, "command": shlex.join(argv[1:]), "stderr_tail": p.stderr.strip().splitlines()[-8:]}
    if p.returncode != 0:
        tail = p.stderr.strip().splitlines()[-1:] or ["(no output)"]
        return {**base, "status": "failed", "reason": f"exit code {p.returncode}: {tail[0][:300]}"}
    try:
        data = last_json(p.stdout)
    except ValueError as exc:
        return {**base, "status": "failed", "reason": str(exc)}
    return {**base, "status": "ok", "data": data}


# --------------------------------------------------------------------------------------------
# rendering
# --------------------------------------------------------------------------------------------

@dataclass
class Figure:
    what: str
    measured: str
    target: str
    verdict: str  # "meets", "misses", "not measured"
    where: str = ""


@dataclass
class Section:
    title: str
    body: list[str] = field(default_factory=list)
    figures: list[Figure] = field(default_factory=list)


def f3(x: Any, unit: str = "") -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "n/a"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, int):
        s = f"{x:,}"
    elif abs(x) >= 1000:
        s = f"{x:,.0f}"
    elif abs(x) >= 10:
        s = f"{x:.1f}"
    elif abs(x) >= 0.1:
        s = f"{x:.2f}"
    else:
        s = f"{x:.3g}"
    return f"{s} {unit}".rstrip() if unit else s


def verdict(ok: bool | None) -> str:
    return "not measured" if ok is None else ("meets" if ok else "misses")


def table(header: list[str], rows: list[list[str]]) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return [*out, ""]


def num(v: Any) -> float | None:
    return float(v) if isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) else None


def render_sim(d: dict[str, Any]) -> Section:
    s = Section("In one process: `shipsync sim`")
    cmds = d.get("commands", {})
    this, base = cmds.get("this", {}), cmds.get("baseline")
    if this:
        load = d.get("load_before"), d.get("load_after")
        s.body += [
            f"The `shipsync sim` command, {d['repeats']} runs each, interleaved (every command once per round"
            + (", each next to the same run of the baseline build" if base else "")
            + "); real-time factor = simulated seconds / loop wall time, from each run's `metrics.json`; "
            f"load average (1, 5, 15 min) before {load[0]}, after {load[1]}.", "",
        ]
        rows = []
        for label, r in this.items():
            row = [f"`{r['command']}`", f3(r["rtf_median"], "×"), f"≥ {f3(r['target_rtf'], '×')}",
                   f3(r["loop_us_per_tick_median"]), f3(r["process_cpu_median_s"], "s"),
                   ", ".join(f3(x) for x in r["rtf"])]
            if base:
                b = base[label]
                row += [f3(b["rtf_median"], "×"), f3(r["rtf_median"] / b["rtf_median"], "×")]
            rows.append(row)
        s.body += table(["command", "real-time factor (median)", "target", "loop µs per tick",
                         "process CPU", "runs", *(["baseline (median)", "this / baseline"] if base else [])],
                        rows)
        if base:
            s.body += [f"Baseline: {d.get('baseline_command', '')}.", ""]
        for r in this.values():
            s.figures.append(Figure(f"`{r['command']}`, real-time factor (median)", f3(r["rtf_median"], "×"),
                                    f"≥ {f3(r['target_rtf'], '×')}", verdict(r["meets_target"]), "sim"))
    if "shipsync" not in d:  # --only-cli
        return s
    ss, ref, cli = d["shipsync"], d["numpy_reference"], d["cli"]
    reps = d["repeats"]
    s.body += [
        f"`shared/scenarios/paper.toml` ({d['duration_s']:g} s simulated at {d['tick_hz']:g} Hz), "
        f"{reps} runs each, interleaved; the loop of `shipsync.services.sim.simulate` as `shipsync sim` runs it "
        "(real-time factor = simulated seconds / loop wall time).", "",
    ]
    s.body += table(["run", "real-time factor (median)", "µs per tick", "CPU µs per tick", "runs"], [
        ["with MCAP (the default)", f3(ss["rtf_mcap_median"], "×"), f3(ss["us_per_tick_mcap"]),
         f3(ss.get("cpu_us_per_tick_mcap")), ", ".join(f3(x) for x in ss["rtf_mcap"])],
        ["without MCAP (`--no-mcap`)", f3(ss["rtf_no_mcap_median"], "×"), f3(ss["us_per_tick_no_mcap"]),
         f3(ss.get("cpu_us_per_tick_no_mcap")), ", ".join(f3(x) for x in ss["rtf_no_mcap"])],
        ["whole `shipsync sim --quiet --no-report` command", f3(cli["rtf_end_to_end_median"], "×"),
         "", "", f"process wall {f3(cli['process_wall_median_s'], 's')} incl. interpreter start and imports"],
    ])
    s.body += [f"Writing the MCAP costs {f3(ss['mcap_cost_ratio'], '×')} the loop without it "
               f"({f3(ss.get('mcap_bytes'))} bytes written).", ""]
    agree = ref.get("agreement", {})
    worst = max(agree.values()) if agree else None
    s.body += [
        f"**Against the numpy reference** (`benchmarks/bench_sim.py:NumpyLoop`: numpy 3×3 matrices, "
        f"`np.linalg.solve`, (1), (6), (7)–(11), RK4, same tick pipeline), {ref['duration_s']:g} s of "
        f"`paper`, {len(ref['speedup'])} pairs run back to back:", "",
    ]
    s.body += table(["", "real-time factor (median)", "µs per tick"], [
        ["numpy reference", f3(ref["rtf_numpy_median"], "×"), f3(ref["us_per_tick_numpy"])],
        ["shipsync", f3(ref["rtf_shipsync_median"], "×"), ""],
        ["**shipsync / numpy**", f"**{f3(ref['speedup_median'], '×')}**",
         "per pair: " + ", ".join(f3(x) for x in ref["speedup"])],
    ])
    s.body += [f"Same trajectory: the largest difference of final error, final heading error, minimum "
               f"separation and observer error between the two is {f3(worst)} (round-off), so the "
               "reference does the same work.", ""]
    sc = d["scaling"]
    s.body += ["**Scaling** (without MCAP; best of 3 runs, the least disturbed by other work on the machine):", ""]
    s.body += table(["simulated s", "ticks", "wall s", "µs per tick", "real-time factor"], [
        [f3(r["duration_s"]), f3(r["ticks"]), f3(r["wall_s"]), f3(r["us_per_tick"]), f3(r["rtf"], "×")]
        for r in sc["by_length"]])
    s.body += table(["tick rate Hz", "ticks", "wall s", "µs per tick", "real-time factor", "final error m"], [
        [f3(r["tick_hz"]), f3(r["ticks"]), f3(r["wall_s"]), f3(r["us_per_tick"]), f3(r["rtf"], "×"),
         f3(r["final_error_xy_m"])] for r in sc["by_rate"]])
    if "lockstep" in sc:
        s.body += ["Lockstep (`shipsync up --clock lockstep --no-logger --viewer none`, every service its own "
                   "process; best of 3; wall from the start tick to the last acknowledgement):", ""]
        s.body += table(["simulated s", "tick Hz", "ticks", "wall s", "ms per tick", "real-time factor"], [
            [f3(r["duration_s"]), f3(r["tick_hz"]), f3(r["ticks"]), f3(r["wall_s"]), f3(r["ms_per_tick"]),
             f3(r["rtf"], "×")] if "error" not in r else
            [f3(r["duration_s"]), f3(r["tick_hz"]), "failed", r["error"], "", ""] for r in sc["lockstep"]])
    if not this:  # results of a bench without the command runs
        s.figures.append(Figure("`shipsync sim` on paper, real-time factor (default, with MCAP)",
                                f3(ss["rtf_mcap_median"], "×"), "≥ 1,000×",
                                verdict(ss["rtf_mcap_median"] >= 1000), "sim"))
        s.figures.append(Figure("`shipsync sim --no-mcap` on paper, real-time factor",
                                f3(ss["rtf_no_mcap_median"], "×"), "≥ 1,000×",
                                verdict(ss["rtf_no_mcap_median"] >= 1000), "sim"))
    s.figures.append(Figure("shipsync / straightforward numpy, same loop", f3(ref["speedup_median"], "×"),
                            "(context: the issue puts numpy at ~30×)", "info", "sim"))
    return s


def render_batch(d: dict[str, Any]) -> Section:
    s = Section("Campaign throughput: the batch engine")
    s.body += [
        f"B copies of `shared/scenarios/paper.toml` ({d['duration_s']:g} s at {d['tick_hz']:g} Hz, seeds 1 … B) "
        "through `shipsync.engine.batch.run_batch`, each batch between two scalar runs "
        "(`simulate(sc, None, mcap=False)`) in the same process; throughput = runs × simulated s per CPU "
        "second (one core).", "",
    ]
    s.body += table(["B", "runs·sim-s per CPU-s", "per wall-s", "scalar sim-s per CPU-s", "× scalar per core",
                     "µs per run-tick"], [
        [f3(r["B"]), f3(r["runs_sim_s_per_cpu_s"]), f3(r["runs_sim_s_per_wall_s"]),
         f3(r["scalar_sim_s_per_cpu_s"]), f3(r["speedup_per_core"], "×"), f3(r["us_per_run_tick"])]
        for r in d["batch"]])
    big = [r for r in d["batch"] if r["B"] >= 1000]
    if big:
        low = min(r["speedup_per_core"] for r in big)
        s.figures.append(Figure("batch engine on paper, B ≥ 1000, per core vs the scalar engine", f3(low, "×"),
                                f"≥ {d['target_speedup_per_core']:g}×",
                                verdict(low >= d["target_speedup_per_core"]), "batch"))
    return s


def render_campaign(d: dict[str, Any]) -> Section:
    s = Section("Campaign scaling: 1 and 2 workers")
    s.body += [
        f"`{d['campaign']}` ({d['runs']} runs) on a fresh `LocalCluster` of 1 and of 2 worker processes, "
        f"interleaved, {d['rounds']} of each (medians); the cluster's start not timed. The CPU-time bound is "
        "the speed-up two free cores would give: T = max(busiest worker's CPU, (workers' + client's CPU) / 2).",
        "",
    ]
    s.body += table(["workers", "wall s", "worker CPU s per run", "CPU bound s"], [
        [w, f3(d["wall_s_median"][w]), f3(d["worker_cpu_s_per_run_median"][w]), f3(d["cpu_bound_s_median"][w])]
        for w in ("1", "2")])
    tiny = d.get("tiny_tasks", {})
    for k, v in tiny.items():
        s.body += [f"empty tasks on 2 workers, {k} ({v['n']}): {f3(v['wall_ms_per_task'])} ms a task, "
                   f"{f3(v['client_cpu_ms_per_task'])} ms of the client's and scheduler's CPU a task", ""]
    s.figures.append(Figure("campaign throughput, 2 workers / 1 worker (wall)", f3(d["speedup_wall"], "×"), "≥ 1.8×",
                            verdict(d["speedup_wall"] >= d["target"]), "campaign"))
    s.figures.append(Figure("… on two free cores (CPU-time bound)", f3(d["speedup_on_two_free_cores"], "×"),
                            "(context)", "info", "campaign"))
    return s


def render_fmi(d: dict[str, Any]) -> Section:
    s = Section("FMI: an FMU-backed plant, and the exported system in libcosim")
    s.body += [
        "plant-supply stepped alone, its inbox what a sim gives it (the command and the main ship's state, new "
        f"every tick); the plants side by side in one process, {d['chunks']} chunks of {d['chunk_ticks']} ticks "
        f"each in turn, in {d['rounds']} processes; CPU time of the stepping thread; medians per step, and the "
        "median of the chunk-by-chunk ratios:", "",
    ]
    nat = d["plant_native_us_per_step"]
    s.body += table(["plant-supply", "µs per step", "× built-in"], [
        ["built-in", f3(nat), "1"],
        ["shipsync's plant exported (pythonfmu), via fmpy", f3(d["plant_exported_fmu_us_per_step"]),
         f3(d["exported_fmu_over_native"], "×")],
        ["mass–damper FMU (pythonfmu, tests/fmi), via fmpy", f3(d["plant_mass_damper_fmu_us_per_step"]),
         f3(d["mass_damper_fmu_over_native"], "×")],
        ["floor: the same five FMI calls into a pythonfmu FMU that does nothing", f3(d["bare_pythonfmu_step_us"]),
         f3(d["bare_pythonfmu_step_over_native"], "×")],
    ])
    for name, parts in d.get("where_it_goes_us", {}).items():
        s.body += [f"Each FMI call of the {name.replace('_', '–')} FMU alone (µs): "
                   + ", ".join(f"{label} {f3(x)}" for label, x in parts.items()) + ".", ""]
    sy = d["system"]
    s.body += [f"The {sy['fmus']} exported FMUs of `shipsync fmu system paper` in libcosim (libcosimpy, fixed step "
               f"at dt, {f3(sy['steps'])} steps, {f3(sy['duration_s'])} simulated s) beside `shipsync sim`; "
               f"same state digest: {f3(sy['same_digest'])}.", ""]
    s.body += table(["", "wall s", "real-time factor", "process CPU s", "real-time factor on CPU"], [
        ["libcosim, 8 FMUs", f3(sy["libcosim_wall_s"]), f3(sy["libcosim_realtime_factor"], "×"),
         f3(sy.get("libcosim_cpu_s")), f3(sy.get("libcosim_realtime_factor_cpu"), "×")],
        ["`shipsync sim` (MCAP)", f3(sy["sim_wall_s"]), f3(sy["sim_realtime_factor"], "×"),
         f3(sy.get("sim_cpu_s")), f3(sy.get("sim_realtime_factor_cpu"), "×")],
        ["`shipsync sim --no-mcap`", f3(sy["sim_no_mcap_wall_s"]), f3(sy["sim_no_mcap_realtime_factor"], "×"),
         f3(sy.get("sim_no_mcap_cpu_s")), ""],
    ])
    s.figures.append(Figure("FMU-backed plant (shipsync's own, exported) per step vs the built-in",
                            f3(d["exported_fmu_over_native"], "×"), "≤ 3×",
                            verdict(d["exported_fmu_over_native"] <= d["target_ratio"]), "fmi"))
    s.figures.append(Figure("FMU-backed plant (mass–damper FMU) per step vs the built-in",
                            f3(d["mass_damper_fmu_over_native"], "×"), "≤ 3×",
                            verdict(d["mass_damper_fmu_over_native"] <= d["target_ratio"]), "fmi"))
    s.figures.append(Figure("exported system in libcosim, real-time factor (beside `shipsync sim`)",
                            f"{f3(sy['libcosim_realtime_factor'], '×')} (sim {f3(sy['sim_realtime_factor'], '×')})",
                            "reported; same digest", verdict(bool(sy["same_digest"])), "fmi"))
    return s


def render_dora(d: dict[str, Any]) -> Section:
    s = Section("The peer: dora-rs, and start-up")
    hz = d["hz"]
    sm = d.get("summary", {})
    sh, do, ra = sm.get("shipsync", {}), sm.get("dora", {}), sm.get("ratios", {})
    s.body += [
        f"The same seven processes (two plants, two sensors, observer, controller, helm, the very same "
        f"`shipsync.nodes.builtin` components and protobuf payloads) at {hz:g} Hz, once over shipsync's Zenoh services "
        f"and once as dora-rs {d['dora_version']} Python nodes (`dora run`); {d['rounds']} rounds of "
        f"{d['seconds_per_run']:g} s each, alternating; the first {d['warmup_dropped_s']:g} s of every dora "
        "run are dropped (node start-up), shipsync's figures are over the whole run.",
        "Latency: measurement (stamped by the sensor) → the supply ship's plant applies the command. "
        "Period jitter: |Δt − period| between consecutive measurements of the supply ship's sensor; "
        "overruns: gaps > 1.5 periods.", "",
    ]
    if d.get("dora_unavailable"):
        s.body += [f"**dora could not run here:** {d['dora_unavailable']}", ""]
    rows = []
    for label, key in (("latency p50 ms", "latency_p50_ms"), ("latency p99 ms", "latency_p99_ms"),
                       ("period jitter p50 ms", "period_jitter_p50_ms"),
                       ("period jitter p99 ms", "period_jitter_p99_ms"),
                       ("period jitter max ms", "period_jitter_max_ms"), ("overruns per run", "overruns"),
                       ("CPU s per run s, all processes incl. start-up", "cpu_s_per_s")):
        rows.append([label, f3(sh.get(key)), f3(do.get(key))])
    s.body += table(["median over rounds", "shipsync", "dora-rs"], rows)
    s.body += table(["ratio dora / shipsync (median of per-round ratios; > 1: shipsync better)", "value"], [
        [k.replace("dora_over_shipsync_", ""), f3(v)] for k, v in ra.items()])
    per = d.get("per_round", [])
    if per:
        s.body += ["Per round (shipsync services' own lateness p99 vs. their absolute deadlines, and overruns):", ""]
        rows = []
        for i, r in enumerate(per, 1):
            srow = r["shipsync"]
            late = srow.get("lateness_p99_ms", {})
            rows.append([str(i), f3(srow["latency_p50_ms"]), f3(srow["latency_p99_ms"]),
                         f3(max(late.values()) if late else None), f3(sum(srow.get("overruns", {}).values())),
                         f3(r.get("dora", {}).get("latency_p50_ms")), f3(r.get("dora", {}).get("latency_p99_ms")),
                         f3(r.get("dora", {}).get("discarded_events"))])
        s.body += table(["round", "shipsync lat p50", "shipsync lat p99", "worst service lateness p99",
                         "shipsync overruns (all services)", "dora lat p50", "dora lat p99",
                         "dora discarded events"], rows)
    up = d.get("startup")
    if up:
        s.body += [f"**Start-up**, launch → the first control step (the first `cmd/supply` seen by a Zenoh "
                   f"subscriber of the benchmark), {up.get('runs', 0)} runs each:", ""]
        s.body += table(["", "first control step (median)", "all services alive (median)", "runs"], [
            ["`shipsync up` (logger and viewer bridge too)", f3(up.get("shipsync_up_s"), "s"),
             f3(up.get("shipsync_up_alive_s"), "s"), ", ".join(f3(x) for x in up.get("shipsync_up_runs_s", []))],
            ["`shipsync up --no-logger --viewer none`", f3(up.get("shipsync_up_minimal_s"), "s"),
             f3(up.get("shipsync_up_minimal_alive_s"), "s"),
             ", ".join(f3(x) for x in up.get("shipsync_up_minimal_runs_s", []))],
            ["`dora run` (first command applied by the supply ship's plant)", f3(do.get("startup_s"), "s"), "",
             "median of the rounds above"],
        ])
        if up.get("failures"):
            s.body += [f"Start-up runs that failed: {up['failures']}", ""]
    lat_ok = None
    if num(ra.get("dora_over_shipsync_latency_p99")) is not None:
        lat_ok = ra["dora_over_shipsync_latency_p99"] >= 1.0 and ra.get("dora_over_shipsync_latency_p50", 0) >= 1.0
    jit_ok = (ra["dora_over_shipsync_period_jitter_p99"] >= 1.0
              if num(ra.get("dora_over_shipsync_period_jitter_p99")) is not None else None)
    s.figures.append(Figure(f"latency vs dora-rs at {hz:g} Hz (p50, p99)",
                            f"shipsync {f3(sh.get('latency_p50_ms'))} / {f3(sh.get('latency_p99_ms'))} ms, "
                            f"dora {f3(do.get('latency_p50_ms'))} / {f3(do.get('latency_p99_ms'))} ms",
                            "shipsync ≤ dora", verdict(lat_ok), "dora"))
    s.figures.append(Figure(f"period jitter vs dora-rs at {hz:g} Hz (p99)",
                            f"shipsync {f3(sh.get('period_jitter_p99_ms'))} ms, "
                            f"dora {f3(do.get('period_jitter_p99_ms'))} ms",
                            "shipsync ≤ dora", verdict(jit_ok), "dora"))
    s.figures.append(Figure(f"real time {hz:g} Hz, measurement → thrust latency p99 (in the dora rounds)",
                            f3(sh.get("latency_p99_ms"), "ms"), "≤ 2 ms",
                            verdict(sh["latency_p99_ms"] <= 2.0 if num(sh.get("latency_p99_ms")) else None),
                            "dora"))
    if up:
        v = num(up.get("shipsync_up_s"))
        s.figures.append(Figure("`shipsync up` to the first control step", f3(v, "s"), "≤ 1 s",
                                verdict(v <= 1.0 if v is not None else None), "dora"))
        v = num(up.get("shipsync_up_minimal_s"))
        s.figures.append(Figure("`shipsync up --no-logger --viewer none` to the first control step", f3(v, "s"),
                                "≤ 1 s", verdict(v <= 1.0 if v is not None else None), "dora"))
    return s


def render_logging(d: dict[str, Any]) -> Section:
    s = Section("Logging and replay")
    lg, rd = d["logger"], d["read"]
    s.body += table(["logger", "value"], [[k, f3(v)] for k, v in lg.items()])
    rows = [[k, f3(v.get("wall_s"), "s"), f3(v.get("speed_x"), "×")] for k, v in rd.items() if isinstance(v, dict)]
    s.body += [f"Reading a {f3(rd['recorded_s'] / 3600)}-hour recording ({f3(rd['messages'])} messages, "
               f"{f3(rd['file_bytes'])} bytes):", ""]
    s.body += table(["command", "wall", "speed (recorded span / wall)"], rows)
    rate, lost = num(lg.get("logger_msg_per_s")), lg.get("lost")
    s.figures.append(Figure("logger throughput, loss", f"{f3(rate, 'msg/s')}, lost {f3(lost)}",
                            "≥ 100,000 msg/s, zero loss",
                            verdict(None if rate is None else rate >= 100_000 and lost == 0), "logging"))
    hours = f3(rd["recorded_s"] / 3600)
    for name in ("info", "info_verify", "replay_rate0"):
        v = rd.get(name, {})
        x = num(v.get("speed_x"))
        label = {"info": "info", "info_verify": "info --verify", "replay_rate0": "replay --rate 0"}[name]
        s.figures.append(Figure(f"`{label}` on a {hours}-hour recording", f3(x, "×"),
                                "≥ 500×", verdict(None if x is None else x >= 500), "logging"))
    return s


def render_bus(d: dict[str, Any]) -> Section:
    s = Section("The bus limit, lockstep and real time")
    pairs = d["pairs"]
    s.body += [f"Zenoh ping-pong between two processes and a `shipsync up --clock lockstep` run on `paper`, "
               f"{len(pairs)} pairs interleaved; ratio per pair = lockstep tick p50 / round trip p50.", ""]
    s.body += table(["pair", "round trip p50 ms", "round trip p99 ms", "tick p50 ms", "tick p99 ms", "tick / RTT"], [
        [str(i), f3(p["rtt"]["p50_ms"]), f3(p["rtt"]["p99_ms"]), f3(p["lockstep"]["tick_p50_ms"]),
         f3(p["lockstep"]["tick_p99_ms"]), f3(p["ratio_p50"], "×")] for i, p in enumerate(pairs, 1)] + [
        ["**median**", f3(d["rtt_p50_ms"]), f3(d["rtt_p99_ms"]), f3(d["tick_p50_ms"]), f3(d["tick_p99_ms"]),
         f"**{f3(d['tick_over_rtt'], '×')}**"]])
    s.body += [f"Lockstep runs at {f3(d.get('ticks_per_s'))} ticks/s (median); its launches took "
               f"{f3(d.get('startup_alive_s'), 's')} until every service was alive and "
               f"{f3(d.get('startup_first_step_s'), 's')} to the first step seen by the launcher.", ""]
    if d.get("rtt_plain_p50_ms") is not None:
        s.body += [f"The round trip above uses direct callbacks that keep their Python thread state, as the "
                   f"services do (`shipsync.runtime.bus.keep_thread_state`). With plain direct callbacks, which make "
                   f"and "
                   f"destroy a thread state per message (the services before), it took "
                   f"{f3(d['rtt_plain_p50_ms'], 'ms')} p50 and {f3(d['rtt_plain_cpu_ms'], 'ms')} of CPU a round, "
                   f"against {f3(d['rtt_p50_ms'], 'ms')} and {f3(d['rtt_cpu_ms'], 'ms')}; the tick is "
                   f"{f3(d['tick_over_rtt_plain'], '×')} that plain round trip.", ""]
        s.figures.append(Figure("lockstep tick / plain-callback round trip (p50)",
                                f"{f3(d['tick_over_rtt_plain'], '×')} ({f3(d['tick_p50_ms'])} / "
                                f"{f3(d['rtt_plain_p50_ms'])} ms)", "(reported)", "info", "bus"))
    x = num(d.get("tick_over_rtt"))
    s.figures.append(Figure("lockstep tick / Zenoh round trip (p50)",
                            f"{f3(x, '×')} ({f3(d['tick_p50_ms'])} / {f3(d['rtt_p50_ms'])} ms)", "≤ 2×",
                            verdict(None if x is None else x <= 2.0), "bus"))
    cf = d.get("cpu_floor")
    if cf:
        s.body += [f"**Why the tick cannot reach 2× the round trip here**: a lockstep tick costs "
                   f"{f3(cf['cpu_ms_per_tick'], 'ms')} of CPU summed over every process of the run (launcher, "
                   f"clock, seven services; CPU time of long runs minus a {f3(cf['short_ticks'])}-tick run, per "
                   f"extra tick, median over the pairs). Spread perfectly over this machine's {cf['cores']} cores "
                   f"that alone is {f3(cf['floor_tick_ms'], 'ms')} per tick = {f3(cf['floor_over_rtt'], '×')} the "
                   f"round trip, before any waiting: the target needs less work per tick or more cores, not "
                   f"a better protocol. The measured tick is {f3(d['tick_p50_ms'] / cf['floor_tick_ms'], '×')} "
                   f"that floor.", ""]
        s.figures.append(Figure("lockstep CPU floor (CPU per tick / cores) / round trip",
                                f"{f3(cf['floor_over_rtt'], '×')} ({f3(cf['floor_tick_ms'])} ms)", "(reported)",
                                "info", "bus"))
    cs = d.get("core_scaling")
    if cs:
        s.body += [f"**On one core against {cs['cores']}**: the same lockstep run ({f3(cs['duration'])} simulated s, "
                   f"{len(cs['one_core_tick_p50_ms'])} interleaved pair(s)) with every process pinned to one CPU "
                   f"has a tick p50 of {', '.join(f3(x) for x in cs['one_core_tick_p50_ms'])} ms, against "
                   f"{', '.join(f3(x) for x in cs['all_cores_tick_p50_ms'])} ms on all {cs['cores']} cores: "
                   f"{f3(cs['ratio'], '×')} longer"
                   + (", so the tick is set by the CPU it needs, not by waiting on the bus." if cs["ratio"] >= 1.5
                      else ": on this machine the tick is not mainly a matter of CPU."), ""]
        s.figures.append(Figure(f"lockstep tick p50 on one core / on {cs['cores']}", f3(cs["ratio"], "×"),
                                "(reported)", "info", "bus"))
    s.body += _fanout_body(d)
    x7 = num(d.get("fanout7_over_rtt"))
    if x7 is not None:
        s.figures.append(Figure("lockstep pattern with no work (one put, 7 echo processes answer) / round trip",
                                f"{f3(x7, '×')} ({f3(d['fanout7_p50_ms'])} ms)", "(reported)", "info", "bus"))
    for rt in d.get("realtime", {}).values():
        hz = rt["hz"]
        hzs = f"{hz:g}"
        awake = ", CPUs kept awake" if rt.get("keep_cpus_awake") else (
            ", CPUs not kept awake (for comparison)" if rt.get("reference") else "")
        config = (f"real-time configuration: SCHED_FIFO {rt['rt_priority']}, {rt['spin_us']:g} µs deadline spin"
                  f"{awake}" if rt.get("rt_priority") else "defaults, no privileges")
        if "error" in rt:
            s.body += [f"**Real time at {hzs} Hz** ({config}): not run here: {rt['error']}", ""]
            continue
        lat = rt["latency"]
        # the targets are judged on the real-time configuration; the defaults are reported beside it
        gated = hz == 100.0 and bool(rt.get("rt_priority")) and not rt.get("reference")
        label = f"{hzs} Hz ({'real-time configuration' if rt.get('rt_priority') else 'defaults'}" + (
            ", CPUs not kept awake)" if rt.get("reference") else ")")
        s.body += [f"**Real time at {hzs} Hz**, {config}, for {f3(rt['seconds'], 's')} (`{rt['command']}`): wake-up "
                   f"lateness against the absolute deadlines per service; measurement → applied thrust on "
                   f"plant-supply p50 / p99 / max {f3(lat['latency_p50_ms'])} / {f3(lat['latency_p99_ms'])} / "
                   f"{f3(lat['latency_max_ms'])} ms ({f3(lat['latency_n'])} samples)"
                   + (f"; the hypervisor took {f3(rt['steal_ms'], 'ms')} of CPU from this VM during the run "
                      f"(steal time: stalls every service sees at once)" if rt.get("steal_ms") is not None
                      else "") + ".", ""]
        s.body += table(["service", "steps", "jitter p50 ms", "jitter p99 ms", "jitter max ms", "overruns"], [
            [svc, f3(v["steps"]), f3(v["jitter_p50_ms"]), f3(v["jitter_p99_ms"]), f3(v["jitter_max_ms"]),
             f3(v["overruns"])] for svc, v in rt["services"].items()])
        st = rt.get("stalls")
        if st is not None:
            per = st["services_per_event"]
            s.body += [f"Overruns by event (every service's overruns within 50 ms of each other): "
                       f"{f3(rt['overruns_total'])} overruns in {f3(st['overrun_events'])} events"
                       + (f", {f3(median(per))} services per event (median; {max(per)} at most)" if per else "")
                       + f"; {f3(st['events_in_probe_stalls'])} of the events fall in or just after a stall "
                       f"of the probe, a process that does nothing but wake every millisecond with the services' "
                       f"scheduling policy: it saw {f3(st['probe_stalls'])} wake-ups over 2 ms late, the longest "
                       f"{f3(st['probe_stall_max_ms'], 'ms')}.", ""]
        j, lp, ov = num(rt["jitter_p99_ms_worst"]), num(lat["latency_p99_ms"]), rt["overruns_total"]
        s.figures.append(Figure(f"real time {label}, period jitter p99 (worst service)", f3(j, "ms"),
                                "≤ 0.5 ms" if gated else "(reported)",
                                verdict(None if j is None else j <= 0.5) if gated else "info", "bus"))
        s.figures.append(Figure(f"real time {label}, measurement → thrust latency p99", f3(lp, "ms"),
                                "≤ 2 ms" if gated else "(reported)",
                                verdict(None if lp is None else lp <= 2.0) if gated else "info", "bus"))
        s.figures.append(Figure(f"real time {label}, overruns (all services)", f3(ov),
                                "0" if gated else "(reported)", verdict(ov == 0) if gated else "info", "bus"))
    return s


def _fanout_body(d: dict[str, Any]) -> list[str]:
    """The lockstep pattern stripped of all work: one put answered by N echo processes."""
    sweep = d.get("fanout_sweep")
    if not sweep:
        return []
    within = [r["echoes"] for r in sweep if r["over_rtt"] <= 2.0]
    xs, ys = [r["echoes"] for r in sweep[1:]], [r["p50_ms"] for r in sweep[1:]]
    mx, my = sum(xs) / len(xs), sum(ys) / len(ys)
    slope = (sum((x - mx) * (y - my) for x, y in zip(xs, ys, strict=True))
             / max(sum((x - mx) ** 2 for x in xs), 1e-12))
    body = [f"**The pattern's own floor**: one put answered by N processes that echo it at once (no decoding, "
            f"no work, one answer each where a lockstep service puts its data and an ack). With 7 echoes, as in "
            f"lockstep, it took {f3(d.get('fanout7_p50_ms'), 'ms')} p50 = {f3(d.get('fanout7_over_rtt'), '×')} "
            f"the round trip (median over the pairs); the lockstep tick is {f3(d.get('tick_over_fanout7'), '×')} "
            f"that. In the sweep below, once in this run, each echo process past the first adds "
            f"{f3(slope, 'ms')} (least-squares slope); "
            + (f"2× the round trip holds for at most {max(within)} echo processes." if within else
               "no number of echo processes stays within 2× the round trip."), ""]
    last = sweep[-1]
    cores = (d.get("cpu_floor") or {}).get("cores")
    if "cpu_ms_per_round" in last and cores:
        per_core = last["cpu_ms_per_round"] / cores
        # CPU spread perfectly over the cores close to the round itself: the round is waiting for CPU
        bound = per_core >= 0.75 * last["p50_ms"]
        body += [f"A round with {last['echoes']} echoes costs {f3(last['cpu_ms_per_round'], 'ms')} of CPU over "
                 f"all the processes (zenoh's threads included), {f3(per_core, 'ms')} per core on {cores} cores "
                 f"against the sweep's {f3(last['p50_ms'], 'ms')} round (p50): "
                 + ("the bare pattern is bound by CPU here, and a lockstep tick, which adds the data messages and "
                    "the work, cannot be shorter." if bound else "the bare pattern is not bound by CPU here."), ""]
    body += table(["echo processes", "p50 ms", "p99 ms", "p50 / round trip", "CPU per round ms"], [
        [str(r["echoes"]), f3(r["p50_ms"]), f3(r["p99_ms"]), f3(r["over_rtt"], "×"),
         f3(r.get("cpu_ms_per_round"))] for r in sweep])
    return body


def render_view(d: dict[str, Any]) -> Section:
    s = Section("Viewing a recording")
    rec, ip, rw = d["recording"], d.get("in_process", {}), d.get("row_wise_baseline", {})
    hours = rec["recorded_s"] / 3600
    s.body += [f"`{d['command']}`: a {f3(hours)}-hour recording ({f3(rec.get('messages'))} messages, "
               f"{f3(rec.get('file_bytes'))} bytes; {f3(rec.get('shown_messages'))} of them shown), "
               f"{len(d['wall_s'])} runs of the whole command:", ""]
    s.body += table(["", "value"], [
        ["wall, median", f3(d["wall_median_s"], "s")],
        ["wall, runs", ", ".join(f3(x) for x in d["wall_s"])],
        ["speed (recorded span / wall)", f3(d["speed_x"], "×")],
        [".rrd written", f3(d.get("rrd_bytes"), "bytes")],
        ["in process: reading + decoding", f3(ip.get("read_s"), "s")],
        ["in process: mapping + `send_columns`", f3(ip.get("map_send_s"), "s")],
        ["row by row (`rec.log`), for scale", f"{f3(rw.get('speed_x'), '×')} on the first "
         f"{f3(rw.get('recorded_s'), 's')} ({f3(rw.get('us_per_row'), 'µs')} per row)"],
    ])
    x = num(d.get("speed_x"))
    s.figures.append(Figure(f"`shipsync view` on a {f3(hours)}-hour recording", f3(x, "×"), "≥ 200×",
                            verdict(None if x is None else x >= 200), "view"))
    return s


def render_live(d: dict[str, Any]) -> Section:
    s = Section("The live view keeps up")
    s.body += [f"`{d['command']}` (load at start {d.get('load_at_start')}): put → visible at the Rerun gRPC server "
               "(a second process reading it as a viewer does), per chunk of the main hull; bridge lag = sink "
               "arrival − the bridge's receipt of the newest row.", ""]
    rows = []
    for r in d["runs"]:
        lat, lag = r["sink_latency_s"], r.get("bridge_lag_s", {})
        rows.append([f"{f3(r['speed'])}× ({f3(r['sim_s'], 's')} sim in {f3(r['wall_s'], 's')})",
                     f"{f3(lat['p50'], 's')} / {f3(lat['p99'], 's')} / {f3(lat['max'], 's')}",
                     f"{f3(lag.get('p50'), 's')} / {f3(lag.get('max'), 's')}",
                     f"{f3(r.get('bridge_msgs_per_s'))} of {f3(r['bus_msgs_per_s'])} "
                     f"({r.get('bridge_received_of_bus')})",
                     f"{f3(r['chunks_per_s'])} ({f3(r['rows_per_chunk'])} rows each)"])
    s.body += table(["speed", "put → sink p50 / p99 / max", "bridge lag p50 / max", "bridge msg/s of bus msg/s",
                     "chunks/s at the sink"], rows)
    for r in d["runs"]:
        mx = num(r["sink_latency_s"].get("max"))
        s.figures.append(Figure(f"live view at {f3(r['speed'])}×, put → sink max", f3(mx, "s"), "< 1 s",
                                verdict(None if mx is None else mx < 1.0), "live"))
    return s


def render_memory(d: dict[str, Any]) -> Section:
    s = Section("Memory against run length")
    runs = d["runs"]
    s.body += [f"`shipsync sim {d['scenario']} --duration D --quiet --no-report` (MCAP written), each run its own "
               "process: its maximum resident set (`ru_maxrss`) and its RSS sampled every 0.5 s.", ""]
    s.body += table(["simulated", "wall s", "max RSS MiB", "RSS at ¼ / ½ / ¾ of the run, MiB", "MCAP MiB"], [
        [f"{f3(r['duration_s'] / 3600)} h", f3(r["wall_s"]), f3(r["max_rss_mib"]),
         " / ".join(f3(x) for x in r["rss_quartiles_mib"]), f3(r["mcap_mib"])] for r in runs])
    s.body += [f"{f3(d['duration_ratio'], '×')} the ticks: {f3(d['growth_mib'], 'MiB')} more memory.", ""]
    long = runs[-1]
    s.figures.append(Figure(f"`shipsync sim` max RSS, {f3(long['duration_s'] / 3600)} h vs "
                            f"{f3(runs[0]['duration_s'] / 3600)} h", f"{f3(long['max_rss_mib'])} vs "
                            f"{f3(runs[0]['max_rss_mib'])} MiB", "flat (≤ +10 %)", verdict(d.get("flat")), "memory"))
    return s


def render_foxglove(d: dict[str, Any]) -> Section:
    s = Section("What the Foxglove display channels cost `shipsync sim`")
    cpu, size = d["cpu_us_per_tick"], d["mcap_bytes"]
    s.body += [f"`shipsync sim paper` in process, {d['pairs']} interleaved pairs of {f3(d['ticks'])} ticks, with "
               f"the display channels at {f3(d['tf_hz'])} Hz of sim time and without (`--foxglove-hz 0`); CPU time "
               f"(`time.process_time`) a tick; load average {f3(d['loadavg_start'][0])} at the start:", ""]
    s.body += table(["", "with", "without"], [
        ["CPU µs a tick, median", f3(cpu["with"]), f3(cpu["without"])],
        ["run.mcap bytes", f3(size.get("on")), f3(size.get("off"))],
        [f"the two state puts of a tick alone ({d['writer']['pairs']} pairs), CPU µs a tick, median",
         f3(d["writer"]["cpu_us_per_tick_with"]), f3(d["writer"]["cpu_us_per_tick_without"])],
    ])
    extra, base = num(cpu["pairwise_diff_median"]), num(cpu["without"])
    frac = None if extra is None or not base else extra / base
    s.figures.append(Figure("Foxglove display channels, extra CPU a tick of `shipsync sim paper` (pairwise median)",
                            f"{f3(extra, 'µs')} ({f3(None if frac is None else 100 * frac)} %)", "≤ 5 % of a tick",
                            verdict(None if frac is None else frac <= 0.05), "foxglove"))
    return s


def render_secure(d: dict[str, Any]) -> Section:
    s = Section("The cost of the secured default")
    s.body += [f"`shipsync up` open (`--insecure`, peer to peer) against secured (the default: an embedded "
               f"router with per-run logins and the graph's ACL), {d['pairs']} side-by-side pairs, alternating "
               f"which goes first: lockstep for {f3(d['lockstep_duration'])} sim s, real time at "
               f"{f3(d['rt_hz'])} Hz for {f3(d['rt_seconds'])} s. Medians over the pairs.", ""]
    sm = d["summary"]
    s.body += table(["", "lockstep tick p50 / p99 ms", "all alive s", "real-time latency p50 / p99 ms",
                     "real-time jitter p50 ms"], [
        [v, f"{f3(x['tick_p50_ms'])} / {f3(x['tick_p99_ms'])}", f3(x["alive_s"]),
         f"{f3(x['rt_latency_p50_ms'])} / {f3(x['rt_latency_p99_ms'])}", f3(x["rt_jitter_p50_ms"])]
        for v, x in sm.items()])
    for what, key in (("lockstep tick p50, secured / open", "tick_p50_ratio"),
                      ("real-time latency p50, secured / open", "rt_latency_p50_ratio")):
        x = num(d.get(key))
        s.figures.append(Figure(what, f3(x, "×"), "≤ 2×", verdict(None if x is None else x <= 2.0), "secure"))
    return s


def render_generic(title: str, d: Any) -> Section:
    s = Section(title)
    flat: list[list[str]] = []

    def walk(prefix: str, v: Any) -> None:
        if isinstance(v, dict):
            for k, x in v.items():
                walk(f"{prefix}.{k}" if prefix else str(k), x)
        elif isinstance(v, list) and v and all(num(x) is not None for x in v):
            flat.append([prefix, f"{len(v)} values, median {f3(sorted(v)[len(v) // 2])}"])
        elif isinstance(v, list):
            for i, x in enumerate(v[:20]):
                walk(f"{prefix}[{i}]", x)
        else:
            flat.append([prefix, f3(v) if num(v) is not None or isinstance(v, bool) else str(v)])

    walk("", d)
    s.body += ["(raw figures as the benchmark printed them)", ""]
    s.body += table(["figure", "value"], flat[:200])
    return s


RENDERERS: dict[str, Callable[[dict[str, Any]], Section]] = {
    "sim": render_sim, "bus": render_bus, "dora": render_dora, "logging": render_logging, "view": render_view,
    "memory": render_memory, "batch": render_batch, "foxglove": render_foxglove, "campaign": render_campaign,
    "live": render_live, "fmi": render_fmi, "secure": render_secure,
}
# figures each benchmark is expected to give, listed as not measured when it does not
EXPECTED: dict[str, list[tuple[str, str]]] = {
    "sim": [("`shipsync sim paper`, real-time factor (median)", "≥ 1,000×"),
            ("`shipsync sim sea-state-4`, real-time factor (median)", "≥ 500×")],
    "bus": [("lockstep tick / Zenoh round trip", "≤ 2×"),
            ("real time 100 Hz, period jitter p99", "≤ 0.5 ms"),
            ("real time 100 Hz, measurement → thrust latency p99", "≤ 2 ms"),
            ("real time 100 Hz, overruns", "0")],
    "dora": [("latency and jitter vs dora-rs", "shipsync ≤ dora"),
             ("`shipsync up` to the first control step", "≤ 1 s")],
    "logging": [("logger throughput, loss", "≥ 100,000 msg/s, zero loss"),
                ("`info` / `replay --rate 0` on a 1-hour recording", "≥ 500×")],
    "view": [("`shipsync view` on a 1-hour recording", "≥ 200×")],
    "live": [("live view, put → sink, at 10× and 1×", "< 1 s")],
    "memory": [("`shipsync sim` max RSS, 24 h vs 1 h", "flat (≤ +10 %)")],
    "batch": [("batch engine on paper, B ≥ 1000, per core vs the scalar engine", "≥ 50×")],
    "campaign": [("campaign throughput, 2 workers / 1 worker (wall)", "≥ 1.8×")],
    "fmi": [("FMU-backed plant (shipsync's own, exported) per step vs the built-in", "≤ 3×"),
            ("exported system in libcosim, real-time factor (beside `shipsync sim`)", "reported; same digest")],
    "secure": [("lockstep tick p50, secured / open", "≤ 2×"), ("real-time latency p50, secured / open", "≤ 2×")],
}


def render(results: dict[str, Any]) -> str:
    m = results["machine"]
    sections: list[Section] = []
    for b in BENCHES:
        r = results["benches"].get(b.name, {"status": "skipped", "reason": "not run (--only)"})
        if r["status"] == "ok":
            try:
                sec = RENDERERS[b.name](r["data"]) if b.name in RENDERERS else render_generic(b.title, r["data"])
            except (KeyError, TypeError, ValueError, AttributeError) as exc:
                sec = render_generic(b.title, r["data"])
                sec.body.insert(0, f"(the report does not know this output's layout: {type(exc).__name__} {exc})")
            sec.title = b.title
            sec.body.append(f"Command: `{r['command']}`, {f3(r['wall_s'], 's')} wall.")
            sec.body.append("")
            if not sec.figures:
                sec.figures = [Figure(w, "see below", t, "not measured", b.name) for w, t in EXPECTED.get(b.name, [])]
                for f in sec.figures:
                    f.measured = "not extracted: see the section"
        else:
            sec = Section(b.title, [f"**Not measured**: {r['reason']}.", ""])
            if r.get("stderr_tail"):
                sec.body += ["```", *r["stderr_tail"], "```", ""]
            sec.figures = [Figure(w, "—", t, "not measured", b.name) for w, t in EXPECTED.get(b.name, [])]
        sections.append(sec)

    lines = [
        "# Benchmarks", "",
        "Generated by `make bench` (`python -m benchmarks.run --out docs/BENCHMARKS.md --baseline REF`); do not edit",
        "by hand.",
        "The machine is shared and noisy: absolute times drift from run to run, so every comparison is a ratio",
        "of two things measured side by side in the same run. Medians over the runs stated in each section.", "",
        "## Machine", "",
        f"- date: {results['date']}",
        f"- command: `{results['command']}` ({f3(results['wall_s'], 's')} in all"
        f"{'' if results['wall_s'] <= BUDGET_S else ', over the 30-minute budget'})",
        f"- CPU: {m['cpu']}, {m['cores']} cores ({m['usable_cores']} usable), {m['memory_gib']} GiB memory",
        f"- OS: {m['os']}; Python {m['python']}",
        "- packages: " + ", ".join(f"{k} {v}" for k, v in m["packages"].items()),
        f"- source: {m['git']}",
        f"- load average at start / end: {results['load_start']} / {results['load_end']} "
        "(other work on the machine shows here)", "",
        "## Targets", "",
    ]
    rows = [[f.what, f.measured, f.target, f"**{f.verdict}**" if f.verdict in ("meets", "misses") else f.verdict]
            for sec in sections for f in sec.figures]
    lines += table(["figure", "measured", "target", "verdict"], rows)
    for sec in sections:
        lines += [f"## {sec.title}", "", *sec.body]
    return "\n".join(lines).rstrip() + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=ROOT / "docs" / "BENCHMARKS.md", help="the Markdown report")
    p.add_argument("--quick", action="store_true", help="pass --quick to every benchmark that takes it")
    p.add_argument("--only", default="", help="comma-separated benchmark names (default: all)")
    p.add_argument("--render", type=Path, help="re-render from a previous run's results.json, measure nothing")
    p.add_argument("--results", type=Path, default=RESULTS, help=f"where to keep the raw results (default {RESULTS})")
    p.add_argument("--baseline", default="", metavar="REF",
                   help="a git commit (e.g. HEAD~1) whose `shipsync sim` runs are interleaved with this build's")
    a = p.parse_args(argv)
    if a.render:
        results = json.loads(a.render.read_text())
    else:
        only = {x.strip() for x in a.only.split(",") if x.strip()}
        unknown = only - {b.name for b in BENCHES}
        if unknown:
            p.error(f"--only: unknown benchmark(s) {', '.join(sorted(unknown))}")
        cmd = "python -m benchmarks.run " + shlex.join(argv if argv is not None else sys.argv[1:])
        results = {"date": dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC"), "command": cmd.strip(),
                   "machine": machine(), "load_start": loadavg(), "benches": {}}
        sim_extra: tuple[str, ...] = ()
        if a.baseline:
            sha, base_cmd = baseline_build(a.baseline)
            results["baseline"] = {"ref": a.baseline, "commit": sha, "command": base_cmd}
            sim_extra = ("--baseline", base_cmd)
        t0 = time.perf_counter()
        for b in BENCHES:
            if only and b.name not in only:
                continue
            results["benches"][b.name] = r = run_bench(b, a.quick, sim_extra if b.name == "sim" else ())
            if sim_extra and b.name == "sim" and r["status"] == "ok":  # named by its commit, not its paths
                r["data"]["baseline_command"] = (f"shipsync sim of commit {results['baseline']['commit']} "
                                                 f"(--baseline {a.baseline}), with this venv's dependencies")
                r["command"] = r["command"].replace(sim_extra[1], "<baseline>")
            print(f"bench: {b.name}: {results['benches'][b.name]['status']}", file=sys.stderr, flush=True)
        results["wall_s"] = time.perf_counter() - t0
        results["load_end"] = loadavg()
        results["machine"]["packages"]["dora-rs (benchmark venv)"] = machine()["packages"]["dora-rs (benchmark venv)"]
        a.results.parent.mkdir(parents=True, exist_ok=True)
        a.results.write_text(json.dumps(results, indent=1) + "\n")
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(render(results), encoding="utf-8")
    print(f"wrote {a.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
