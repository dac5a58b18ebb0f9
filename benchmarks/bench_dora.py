"""The peer: shipsync's real-time chain against the same chain as dora-rs Python nodes, in one run.

Both sides run the very same components (:mod:`shipsync.nodes.builtin`: two plants, two sensors, the observer, the
controller and the main ship's helm, seven processes each), the same protobuf payloads and the same
rate; only the middleware and its scheduling differ:

- **shipsync**: the seven services over Zenoh, real-time clock, phase-aligned absolute deadlines
  (sensor, then observer/helm, controller, plant a fraction of a millisecond apart), started with a
  common ``--start-at``; each writes its own statistics (``--stats``).
- **dora**: a ``dora run`` dataflow. The sensors and the main ship's plant are driven by the dataflow's
  timer (``dora/timer/millis/P``); observer, controller, helm and the supply ship's plant step when their
  input arrives (the dora way to get a short chain: timers cannot be phased).

Measured the same way on both sides, from wall-clock stamps taken inside the processes:

- latency: measurement (``origin_ns`` stamped by the sensor) → the supply ship's plant applies the
  command (shipsync: the plant's own statistics; dora: the plant node, same code path and definition);
- period jitter: |Δt − P| between consecutive measurements of the supply ship's sensor, and overruns
  (Δt > 1.5 P: a tick lost or late by half a period);
- start-up: launch → the first command applied by the supply ship's plant (dora), and shipsync's
  services → first ``cmd/supply`` (from a Zenoh subscriber).

Rounds alternate shipsync and dora so that machine noise hits both alike; the ratios are per round.
dora-rs and dora-rs-cli are installed into ``benchmarks/.venv-dora`` (created here, never into the
project's environment). ``python -m benchmarks.bench_dora [--rounds N] [--seconds S] [--hz F]``.
The same file is the dora node program (``--dora-node SERVICE``), run by dora in that venv.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from importlib import metadata
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
VENV = HERE / ".venv-dora"
DORA_VERSION = "1.1.0"
WARMUP_S = 2.0  # samples of the first seconds are dropped on both sides (imports, first connections)
PAPER = ROOT / "shared" / "scenarios" / "paper.toml"

# service -> (trigger input, {input id: (source node, output id)}); output ids are key suffixes with _
CHAIN: dict[str, tuple[str, dict[str, tuple[str, str]]]] = {
    "plant-main": ("tick", {"cmd_main": ("helm", "cmd_main")}),
    "plant-supply": ("cmd_supply", {"cmd_supply": ("controller", "cmd_supply")}),
    "sensor-main": ("tick", {"state_main": ("plant-main", "state_main")}),
    "sensor-supply": ("tick", {"state_supply": ("plant-supply", "state_supply")}),
    "observer": ("meas_supply", {"meas_main": ("sensor-main", "meas_main"),
                                 "meas_supply": ("sensor-supply", "meas_supply")}),
    "controller": ("est", {"est": ("observer", "est")}),
    "helm": ("state_main", {"state_main": ("plant-main", "state_main")}),
}
OUTPUTS: dict[str, tuple[str, ...]] = {
    "plant-main": ("state_main", "pose_main"), "plant-supply": ("state_supply", "pose_supply"),
    "sensor-main": ("meas_main",), "sensor-supply": ("meas_supply",), "observer": ("est",),
    "controller": ("cmd_supply", "mode"), "helm": ("cmd_main",),
}


# as `shipsync up` does for its children; the same for both sides
CHILD_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# --------------------------------------------------------------------------------------------
# the dora node (runs inside the dora venv, started by `dora run`)
# --------------------------------------------------------------------------------------------

def dora_node(service: str, scenario: str, stats: str) -> int:
    import pyarrow as pa
    from dora import Node

    sys.path.insert(0, str(ROOT))
    from shipsync.config.scenario import load_scenario
    from shipsync.nodes.registry import build_node
    from shipsync.wire.contract import ShipState, decode, encode, kind_for_suffix

    sc = load_scenario(scenario)
    node = build_node(service, sc)
    trigger, inputs = CHAIN[service]
    kinds = {i: kind_for_suffix(i.replace("_", "/", 1)) for i in inputs}
    dora = Node()
    inbox: dict[str, Any] = {}
    k = 0
    latency: list[tuple[int, float]] = []
    meas_ns: list[tuple[int, int]] = []
    first_cmd_ns = 0
    last_origin = 0
    step_ns: list[int] = []
    send_ns = 0
    is_plant_supply = service == "plant-supply"
    for ev in dora:
        if ev["type"] == "STOP":
            break
        if ev["type"] != "INPUT":
            continue
        iid = ev["id"]
        go = iid == trigger
        if iid == "tick":
            # the supply ship's plant steps on commands; its timer only bootstraps the chain
            if is_plant_supply:
                go = "cmd/supply" not in inbox
                if not go:
                    continue
        else:
            inbox[iid.replace("_", "/", 1)] = decode(kinds[iid], ev["value"][0].as_py())
            if is_plant_supply and not first_cmd_ns:
                first_cmd_ns = time.time_ns()
        if not go:
            continue
        applied = time.time_ns()
        for suffix, msg in node.step(k, inbox):
            if is_plant_supply and isinstance(msg, ShipState) and msg.origin_ns and msg.origin_ns != last_origin:
                last_origin = msg.origin_ns
                latency.append((applied, (applied - msg.origin_ns) / 1e6))
            if suffix.startswith("meas/"):
                meas_ns.append((msg.seq, msg.origin_ns))
            data = pa.array([encode(msg)])
            t_send = time.perf_counter_ns()
            dora.send_output(suffix.replace("/", "_"), data)
            send_ns += time.perf_counter_ns() - t_send
        step_ns.append(time.time_ns() - applied)
        k += 1
    with open(stats, "w", encoding="utf-8") as f:
        json.dump({"service": service, "steps": k, "latency": latency, "meas_ns": meas_ns,
                   "first_cmd_ns": first_cmd_ns, "step_us_mean": 1e-3 * sum(step_ns) / max(1, len(step_ns)),
                   "send_us_mean": 1e-3 * send_ns / max(1, len(step_ns))}, f)
    return 0


# --------------------------------------------------------------------------------------------
# the dora venv and dataflow
# --------------------------------------------------------------------------------------------

class DoraUnavailableError(RuntimeError):
    """dora cannot be installed or run here; the message says what was tried."""


def ensure_venv() -> Path:
    """``benchmarks/.venv-dora`` with dora-rs, dora-rs-cli and the core's own numpy/protobuf versions."""
    py = VENV / "bin" / "python"
    dora = VENV / "bin" / "dora"
    want = [f"dora-rs=={DORA_VERSION}", f"dora-rs-cli=={DORA_VERSION}",
            f"numpy=={metadata.version('numpy')}", f"protobuf=={metadata.version('protobuf')}"]
    stamp = VENV / ".bench-installed"
    if py.exists() and dora.exists() and stamp.exists() and stamp.read_text() == "\n".join(want):
        return VENV
    try:
        if not py.exists():
            subprocess.run([sys.executable, "-m", "venv", str(VENV)], check=True, capture_output=True, timeout=300)
            (VENV / ".gitignore").write_text("*\n")  # keep the venv out of git and out of ruff
        _log(f"bench_dora: installing {' '.join(want)} into {VENV}")
        subprocess.run([str(py), "-m", "pip", "install", "-q", *want], check=True, capture_output=True,
                       text=True, timeout=900)
    except subprocess.CalledProcessError as exc:
        raise DoraUnavailableError(f"pip install {' '.join(want)} into {VENV}: exit {exc.returncode}: "
                              f"{(exc.stderr or '').strip().splitlines()[-1:]}") from None
    except subprocess.TimeoutExpired:
        raise DoraUnavailableError(f"pip install {' '.join(want)}: timed out") from None
    except OSError as exc:
        raise DoraUnavailableError(f"creating {VENV}: {exc}") from None
    stamp.write_text("\n".join(want))
    return VENV


def dataflow_yaml(scenario: Path, stats_dir: Path, period_ms: int) -> str:
    py_node = str(Path(__file__).resolve())
    lines = ["nodes:"]
    for service, (_trigger, inputs) in CHAIN.items():
        lines += [f"  - id: {service}", f"    path: {py_node}",
                  f"    args: --dora-node {service} --scenario {scenario} --stats {stats_dir / service}.json",
                  "    inputs:"]
        if service in ("plant-main", "sensor-main", "sensor-supply"):
            lines.append(f"      tick: dora/timer/millis/{period_ms}")
        if service == "plant-supply":
            lines.append("      tick: dora/timer/millis/100")
        for iid, (src, out) in inputs.items():
            lines.append(f"      {iid}: {src}/{out}")
        lines.append("    outputs:")
        lines += [f"      - {o}" for o in OUTPUTS[service]]
    return "\n".join(lines) + "\n"


def _children_cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def run_dora(venv: Path, scenario: Path, seconds: float, hz: float, work: Path) -> dict[str, Any]:
    stats = work / "dora-stats"
    stats.mkdir(parents=True, exist_ok=True)
    for f in stats.glob("*.json"):
        f.unlink()
    period_ms = round(1000.0 / hz)
    df = work / "dataflow.yml"
    df.write_text(dataflow_yaml(scenario, stats, period_ms))
    env = dict(os.environ, PATH=f"{venv / 'bin'}:{os.environ.get('PATH', '')}", PYTHONPATH=str(ROOT),
               VIRTUAL_ENV=str(venv), **CHILD_ENV)
    log = work / "dora.log"
    cpu0 = _children_cpu_s()
    t_launch = time.time_ns()
    with open(log, "wb") as out:
        p = subprocess.Popen([str(venv / "bin" / "dora"), "run", str(df), "--stop-after", f"{seconds:g}s",
                              "--log-level", "warn"], cwd=work, env=env, stdout=out, stderr=subprocess.STDOUT)
        try:
            rc = p.wait(timeout=seconds + 60)
        except subprocess.TimeoutExpired:
            p.terminate()
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
            raise DoraUnavailableError(f"dora run did not stop within {seconds + 60:g} s (log {log})") from None
    cpu = _children_cpu_s() - cpu0
    res: dict[str, Any] = {}
    for f in stats.glob("*.json"):
        res[f.stem] = json.loads(f.read_text())
    if rc != 0 or "plant-supply" not in res or "sensor-supply" not in res:
        tail = log.read_text(errors="replace").strip().splitlines()[-5:]
        raise DoraUnavailableError(f"dora run exited {rc}, node statistics {sorted(res)}: {' | '.join(tail)}")
    ps, ss = res["plant-supply"], res["sensor-supply"]
    t0 = min(t for _, t in ss["meas_ns"]) if ss["meas_ns"] else t_launch
    skip = t0 + WARMUP_S * 1e9
    lat = [ms for t, ms in ps["latency"] if t >= skip]
    meas = [(q, t) for q, t in ss["meas_ns"] if t >= skip]
    return {
        "latency_ms": lat, "meas_ns": meas,
        "latency_all_ms": [ms for _, ms in ps["latency"]],
        "startup_s": (ps["first_cmd_ns"] - t_launch) / 1e9 if ps["first_cmd_ns"] else math.nan,
        "steps": {s: r["steps"] for s, r in res.items()},
        "step_us_mean": {s: r["step_us_mean"] for s, r in res.items()},
        "send_us_mean": {s: r["send_us_mean"] for s, r in res.items()},
        "discarded_events": log.read_text(errors="replace").count("Discarding event"),
        "cpu_s": cpu,
    }


# --------------------------------------------------------------------------------------------
# shipsync's chain
# --------------------------------------------------------------------------------------------

SERVICES: tuple[tuple[str, list[str]], ...] = (
    ("plant-main", ["shipsync.services.plant", "--ship", "main"]),
    ("plant-supply", ["shipsync.services.plant", "--ship", "supply"]),
    ("sensor-main", ["shipsync.services.sensor", "--ship", "main"]),
    ("sensor-supply", ["shipsync.services.sensor", "--ship", "supply"]),
    ("observer", ["shipsync.services.observer"]), ("controller", ["shipsync.services.controller"]),
    ("helm", ["shipsync.services.helm"]),
)


def run_shipsync(scenario: Path, seconds: float, work: Path, lead_s: float = 6.0) -> dict[str, Any]:
    """The seven stepped services on a private loopback bus, tick 0 at a common ``--start-at``."""
    import zenoh
    from shipsync.runtime.bus import BusOptions, open_session
    from shipsync.wire.contract import decode, key

    from benchmarks import free_port

    stats = work / "shipsync-stats"
    stats.mkdir(parents=True, exist_ok=True)
    for f in stats.glob("*.json"):
        f.unlink()
    port = free_port()
    run_id = f"bench-dora-{os.getpid()}-{port}"
    hub = f"tcp/127.0.0.1:{port}"
    meas: list[tuple[int, int]] = []
    first_cmd = [0]

    def on_meas(sample: Any) -> None:
        m = decode("Measurement", sample.payload.to_bytes())
        meas.append((m.seq, m.origin_ns))

    def on_cmd(sample: Any) -> None:
        if not first_cmd[0]:
            first_cmd[0] = time.time_ns()

    procs: list[subprocess.Popen[bytes]] = []
    logs = []
    with open_session(BusOptions(run_id=run_id, listen=(hub,))) as session:
        subs = [session.declare_subscriber(key(run_id, "meas/supply"), zenoh.handlers.Callback(on_meas)),
                session.declare_subscriber(key(run_id, "cmd/supply"), zenoh.handlers.Callback(on_cmd))]
        cpu0 = _children_cpu_s()
        t_launch = time.time_ns()
        start_at = time.time() + lead_s
        try:
            for name, argv in SERVICES:
                lf = open(work / f"{name}.log", "wb")  # noqa: SIM115 - closed in finally
                logs.append(lf)
                procs.append(subprocess.Popen(
                    [sys.executable, "-m", *argv, "--scenario", str(scenario), "--clock", "realtime",
                     "--duration", f"{seconds:g}", "--start-at", f"{start_at:.6f}",
                     "--stats", str(stats / f"{name}.json"), "--run-id", run_id, "--connect", hub],
                    cwd=ROOT, stdout=lf, stderr=subprocess.STDOUT, env=dict(os.environ, **CHILD_ENV)))
            deadline = time.monotonic() + lead_s + seconds + 30
            for p in procs:
                p.wait(timeout=max(1.0, deadline - time.monotonic()))
        finally:
            for p in procs:
                if p.poll() is None:
                    p.terminate()
            for p in procs:
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
            for lf in logs:
                lf.close()
            for s in subs:
                s.undeclare()
    cpu = _children_cpu_s() - cpu0
    res = {}
    for (name, _), proc in zip(SERVICES, procs, strict=True):
        f = stats / f"{name}.json"
        if not f.exists():
            tail = (work / f"{name}.log").read_text(errors="replace").strip().splitlines()[-3:]
            raise RuntimeError(f"shipsync {name} wrote no statistics (exit {proc.returncode}): {tail}")
        res[name] = json.loads(f.read_text())
    t0 = start_at * 1e9
    skip = t0 + WARMUP_S * 1e9
    return {
        "meas_ns": sorted((q, t) for q, t in meas if t >= skip),
        "stats": res,
        "first_cmd_after_tick0_s": (first_cmd[0] - t0) / 1e9 if first_cmd[0] else math.nan,
        "launch_to_tick0_s": (t0 - t_launch) / 1e9,
        "cpu_s": cpu,
    }


def startup_run(minimal: bool, work: Path) -> dict[str, Any]:
    """``shipsync up`` launched → the first ``cmd/supply`` seen by a Zenoh subscriber of our own."""
    import re

    import zenoh
    from shipsync.runtime.bus import BusOptions, open_session
    from shipsync.wire.contract import key

    from benchmarks import free_port

    port = free_port()
    run_id = f"bench-up-{os.getpid()}-{port}"
    out = work / f"up-{run_id}"
    first = [0]

    def on_cmd(_sample: Any) -> None:
        if not first[0]:
            first[0] = time.time_ns()

    argv = [str(Path(sys.executable).with_name("shipsync")), "up", str(PAPER), "--clock", "realtime",
            "--duration", "1", "--run-id", run_id, "--connect", f"tcp/127.0.0.1:{port}", "--out", str(out),
            "--insecure"]  # an open peer-to-peer bus that the benchmark's subscriber can join (secured: a router)
    if minimal:
        argv += ["--no-logger", "--viewer", "none"]
    with open_session(BusOptions(run_id=run_id, listen=(f"tcp/127.0.0.1:{port}",))) as session:
        sub = session.declare_subscriber(key(run_id, "cmd/supply"), zenoh.handlers.Callback(on_cmd))
        t0 = time.time_ns()
        p = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        try:
            _, err = p.communicate(timeout=120)
        except subprocess.TimeoutExpired:
            p.terminate()
            try:
                _, err = p.communicate(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                _, err = p.communicate()
        sub.undeclare()
    alive = re.search(r"services alive after ([0-9.]+) s", err or "")
    bus = {}
    with_bus = out / "bus.json"
    if with_bus.is_file():
        bus = json.loads(with_bus.read_text())
    shutil.rmtree(out, ignore_errors=True)
    return {"exit": p.returncode, "first_cmd_s": (first[0] - t0) / 1e9 if first[0] else math.nan,
            "alive_s": float(alive.group(1)) if alive else math.nan,
            "launcher_first_step_s": bus.get("first_step_s"),
            "error": "" if p.returncode == 0 else (err or "").strip().splitlines()[-1:]}


# --------------------------------------------------------------------------------------------
# figures
# --------------------------------------------------------------------------------------------

def period_jitter(stamps: list[tuple[int, int]], period_s: float) -> dict[str, float]:
    """|Δt − P| between measurements with consecutive sequence numbers (a sample the listener missed
    is a gap in the sequence, not a long period); overruns: Δt > 1.5 P."""
    from benchmarks import percentile

    s = sorted(stamps)
    P = period_s * 1e3
    d = [(b[1] - a[1]) / 1e6 for a, b in itertools.pairwise(s) if b[0] == a[0] + 1]
    jit = [abs(x - P) for x in d]
    return {"n": len(d), "p50_ms": percentile(jit, 50), "p99_ms": percentile(jit, 99),
            "max_ms": max(jit) if jit else math.nan, "overruns": sum(1 for x in d if x > 1.5 * P),
            "gaps": sum(1 for a, b in itertools.pairwise(s) if b[0] != a[0] + 1)}


def dist(xs: list[float]) -> dict[str, float]:
    from benchmarks import percentile

    return {"n": len(xs), "p50_ms": percentile(xs, 50), "p99_ms": percentile(xs, 99),
            "max_ms": max(xs) if xs else math.nan}


def rate_scenario(hz: float, work: Path) -> Path:
    p = work / f"paper-{hz:g}hz.toml"
    p.write_text(f'base = "{PAPER}"\n\n[rates]\ntick_hz = {hz:g}\nsensor_hz = {hz:g}\n')
    return p


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rounds", type=int, default=5, help="alternating shipsync/dora rounds (default 5)")
    p.add_argument("--seconds", type=float, default=20.0, help="real-time seconds per run (default 20)")
    p.add_argument("--hz", type=float, default=100.0, help="tick rate of both chains (default 100)")
    p.add_argument("--startup-runs", type=int, default=5, help="`shipsync up` start-up runs per variant")
    p.add_argument("--quick", action="store_true", help="one round of 6 s (a smoke check)")
    p.add_argument("--dora-node", help=argparse.SUPPRESS)
    p.add_argument("--scenario", help=argparse.SUPPRESS)
    p.add_argument("--stats", help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.dora_node:
        return dora_node(a.dora_node, a.scenario, a.stats)

    sys.path.insert(0, str(ROOT))
    from benchmarks import emit, median

    rounds, seconds = (1, 10.0) if a.quick else (max(1, a.rounds), a.seconds)
    out: dict[str, Any] = {"benchmark": "dora", "hz": a.hz, "seconds_per_run": seconds, "rounds": rounds,
                           "warmup_dropped_s": WARMUP_S, "dora_version": DORA_VERSION}
    work = Path(tempfile.mkdtemp(prefix="bench-dora-"))
    try:
        try:
            venv = ensure_venv()
        except DoraUnavailableError as exc:
            out["dora_unavailable"] = str(exc)
            venv = None
        scenario = rate_scenario(a.hz, work)
        per_round: list[dict[str, Any]] = []
        for r in range(rounds):
            _log(f"bench_dora: round {r + 1}/{rounds}: shipsync chain, {seconds:g} s at {a.hz:g} Hz")
            s = run_shipsync(scenario, seconds, work)
            ps = s["stats"]["plant-supply"]
            row: dict[str, Any] = {
                "shipsync": {
                    "latency_p50_ms": ps["latency_p50_ms"], "latency_p99_ms": ps["latency_p99_ms"],
                    "latency_max_ms": ps["latency_max_ms"], "latency_n": ps["latency_n"],
                    "period_jitter": period_jitter(s["meas_ns"], 1.0 / a.hz),
                    "lateness_p99_ms": {n: st["jitter_p99_ms"] for n, st in s["stats"].items()},
                    "overruns": {n: st["overruns"] for n, st in s["stats"].items()},
                    "first_cmd_after_tick0_s": s["first_cmd_after_tick0_s"],
                    "cpu_s_per_s": s["cpu_s"] / seconds,
                }}
            if venv is not None and "dora_unavailable" not in out:
                _log(f"bench_dora: round {r + 1}/{rounds}: dora chain, {seconds:g} s at {a.hz:g} Hz")
                try:
                    d = run_dora(venv, scenario, seconds, a.hz, work)
                except DoraUnavailableError as exc:
                    out["dora_unavailable"] = str(exc)
                else:
                    lat = dist(d["latency_ms"])
                    row["dora"] = {"latency_p50_ms": lat["p50_ms"], "latency_p99_ms": lat["p99_ms"],
                                   "latency_max_ms": lat["max_ms"], "latency_n": lat["n"],
                                   "latency_all_p99_ms": dist(d["latency_all_ms"])["p99_ms"],
                                   "period_jitter": period_jitter(d["meas_ns"], 1.0 / a.hz),
                                   "startup_s": d["startup_s"], "steps": d["steps"],
                                   "discarded_events": d["discarded_events"], "step_us_mean": d["step_us_mean"],
                                   "send_us_mean": d["send_us_mean"],
                                   "cpu_s_per_s": d["cpu_s"] / seconds}
            per_round.append(row)
        out["per_round"] = per_round

        n_up = 1 if a.quick else max(1, a.startup_runs)
        _log(f"bench_dora: start-up, shipsync up × {n_up} (default listeners, and without logger/viewer)")
        full, bare = [], []
        for _ in range(n_up):
            full.append(startup_run(False, work))
            bare.append(startup_run(True, work))

        def good(rs: list[dict[str, Any]], k: str) -> list[float]:
            return [r[k] for r in rs if r["exit"] == 0 and isinstance(r[k], float) and math.isfinite(r[k])]

        out["startup"] = {
            "runs": n_up,
            "shipsync_up_s": median(good(full, "first_cmd_s")),
            "shipsync_up_runs_s": good(full, "first_cmd_s"),
            "shipsync_up_alive_s": median(good(full, "alive_s")),
            "shipsync_up_minimal_s": median(good(bare, "first_cmd_s")),
            "shipsync_up_minimal_runs_s": good(bare, "first_cmd_s"),
            "shipsync_up_minimal_alive_s": median(good(bare, "alive_s")),
            "failures": [r["error"] for r in full + bare if r["exit"] != 0],
            "note": "default: `shipsync up paper.toml` with the logger and the viewer bridge (save, no display); "
                    "minimal: `--no-logger --viewer none` (the seven stepped services only).",
        }

        def med(side: str, *path: str) -> float:
            vals = []
            for row in per_round:
                v: Any = row.get(side)
                for k in path:
                    v = v.get(k) if isinstance(v, dict) else None
                if isinstance(v, int | float) and math.isfinite(v):
                    vals.append(float(v))
            return median(vals)

        summary: dict[str, Any] = {}
        for side in ("shipsync", "dora"):
            summary[side] = {
                "latency_p50_ms": med(side, "latency_p50_ms"), "latency_p99_ms": med(side, "latency_p99_ms"),
                "period_jitter_p50_ms": med(side, "period_jitter", "p50_ms"),
                "period_jitter_p99_ms": med(side, "period_jitter", "p99_ms"),
                "period_jitter_max_ms": med(side, "period_jitter", "max_ms"),
                "overruns": med(side, "period_jitter", "overruns"),
                "cpu_s_per_s": med(side, "cpu_s_per_s"),
            }
        summary["dora"]["startup_s"] = med("dora", "startup_s")
        ratios: dict[str, float] = {}
        for name, path in (("latency_p50", ("latency_p50_ms",)), ("latency_p99", ("latency_p99_ms",)),
                           ("period_jitter_p99", ("period_jitter", "p99_ms"))):
            rs = []
            for row in per_round:
                if "dora" not in row:
                    continue
                sv: Any = row["shipsync"]
                dv: Any = row["dora"]
                for k in path:
                    sv, dv = sv[k], dv[k]
                if sv and dv and math.isfinite(sv) and math.isfinite(dv):
                    rs.append(dv / sv)
            ratios[f"dora_over_shipsync_{name}"] = median(rs)  # > 1: shipsync is better
        summary["ratios"] = ratios
        out["summary"] = summary
    finally:
        shutil.rmtree(work, ignore_errors=True)
    emit(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
