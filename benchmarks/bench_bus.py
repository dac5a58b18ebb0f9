"""The bus limit: Zenoh ping-pong against the lockstep tick, and the real-time loop at 100 and 500 Hz.

* ``rtt``: two processes, a raw Zenoh put and a callback echo (the floor any protocol on this bus
  pays), configured like the services (peer, loopback, BLOCK + express, direct callbacks that keep
  their thread state). Round trips after a warm-up. ``rtt_plain``: the same with plain direct
  callbacks (a thread state made and destroyed per message), as the services had before.
* ``fanout7``: the same with 7 echo processes answering one put: the lockstep pattern (tick out to
  seven services, seven acks back) without any work or protocol, i.e. its floor on this machine.
* ``core_scaling``: lockstep with the whole run pinned to one CPU against all of them (2 pairs): how
  the tick depends on the number of cores.
* ``fanout_sweep``: the same for 1 … 7 echo processes, once: how the floor grows with the number of
  processes that answer a put, and the CPU a round costs over all of them (``cpu_ms_per_round``).
* ``lockstep``: ``shipsync up --clock lockstep`` on ``paper`` (7 stepped services + clock); the clock's
  tick period (tick put → last acknowledgement). Triples (ping-pong, fan-out, lockstep run) are
  interleaved; each gives the ratios tick / round trip and tick / fan-out floor; medians reported.
* ``realtime``: ``shipsync up --clock realtime`` on ``paper`` at 100 and 500 Hz (a scenario laid over
  ``paper`` with the rates changed): per service the wake-up lateness (period jitter) p50/p99/max and
  overruns; on ``plant-supply`` the measurement → applied thrust latency. Also the launcher's start-up:
  all services alive, and the first step seen.

``realtime`` runs twice at 100 Hz: as a user without privileges gets it (the defaults), and in the
real-time configuration (``--rt-priority 10 --spin-us 200 --keep-cpus-awake``: SCHED_FIFO, the last 200 µs
before each deadline spent spinning rather than in a sleep whose wake-up latency is the jitter, and no CPU
left to halt between steps); 500 Hz in the latter, and 100 Hz in it without ``--keep-cpus-awake`` for as
long as the defaults run, for comparison (``--asleep``: the real-time configuration without it, and no
comparison run).
The lockstep runs' CPU time (all processes) gives ``cpu_floor``: the shortest tick this machine could run.
Beside each real-time run a probe process (``--probe``) wakes every millisecond with the services'
scheduling policy and records the wake-ups over 2 ms late: stalls of the machine. The services' overruns,
grouped into events across services, are matched against them (``stalls``).

``python -m benchmarks.bench_bus [--quick] [--pairs N] [--rt-seconds S] [--rt-defaults-seconds S]
[--rt-priority N]`` prints one JSON object. The same file is the echo process (``--pong``).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from benchmarks import ROOT, emit, free_port, log, median, percentile

PY = sys.executable
PAPER = ROOT / "shared" / "scenarios" / "paper.toml"


# --------------------------------------------------------------------------------------------
# ping-pong
# --------------------------------------------------------------------------------------------

def _keys(run: str, index: int = 0) -> tuple[str, str]:
    return f"shipsync/{run}/bench/ping", f"shipsync/{run}/bench/pong/{index}"


def pong(hub: str, run: str, index: int, kept: bool = True) -> int:
    """Echo every ping back until a payload ``b"stop"``. ``kept``: the callback keeps its thread state
    (:func:`shipsync.runtime.bus.keep_thread_state`), as the services' callbacks do."""
    import zenoh
    from shipsync.runtime.bus import BusOptions, keep_thread_state, zenoh_config

    ping_key, pong_key = _keys(run, index)
    done = threading.Event()
    with zenoh.open(zenoh_config(BusOptions(run_id=run, connect=(hub,)))) as s:
        pub = s.declare_publisher(pong_key, congestion_control=zenoh.CongestionControl.BLOCK, express=True)

        def on(sample: Any) -> None:
            if kept:
                keep_thread_state()
            data = sample.payload.to_bytes()
            if data == b"stop":
                done.set()
            pub.put(data)

        s.declare_subscriber(ping_key, zenoh.handlers.Callback(on, indirect=False))
        token = s.liveliness().declare_token(f"shipsync/{run}/alive/pong{index}")  # held: dropped = undeclared
        done.wait(120)
        token.undeclare()
        time.sleep(0.1)
    return 0


def ping_pong(rounds: int, echoes: int = 1, warmup: int = 200, kept: bool = True) -> dict[str, Any]:
    """One put, ``echoes`` processes answer; a round ends with the last answer. With 7 echoes this is
    the lockstep pattern with no work at all (tick fan-out, ack fan-in): the protocol's floor.
    ``kept=False``: plain direct callbacks, which make and destroy a Python thread state per message."""
    import zenoh
    from shipsync.runtime.bus import AliveWatcher, BusOptions, keep_thread_state, zenoh_config

    port = free_port()
    hub = f"tcp/127.0.0.1:{port}"
    run = f"pp{port}"
    ping_key, _ = _keys(run)
    procs = [subprocess.Popen([PY, "-m", "benchmarks.bench_bus", "--pong", "--hub", hub, "--run-id", run,
                               "--index", str(i), *(() if kept else ("--plain",))],
                              cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
             for i in range(echoes)]
    rtts: list[float] = []
    try:
        with zenoh.open(zenoh_config(BusOptions(run_id=run, listen=(hub,)))) as s:
            got = threading.Event()
            lock = threading.Lock()
            count = [0]

            def on(_sample: Any) -> None:
                if kept:
                    keep_thread_state()
                with lock:
                    count[0] += 1
                    if count[0] == echoes:
                        got.set()

            s.declare_subscriber(f"shipsync/{run}/bench/pong/*", zenoh.handlers.Callback(on, indirect=False))
            pub = s.declare_publisher(ping_key, congestion_control=zenoh.CongestionControl.BLOCK, express=True)
            watcher = AliveWatcher(s, run)
            missing = watcher.wait_for([f"pong{i}" for i in range(echoes)], 30.0)
            if missing:
                raise RuntimeError(f"echo processes did not come up: {sorted(missing)}")
            time.sleep(0.3)  # routes settle (see shipsync.runtime.lockstep)
            payload = b"x" * 64
            cpu0 = 0.0
            for i in range(warmup + rounds):
                if i == warmup:
                    cpu0 = time.process_time() + sum(_cpu_s(p.pid) for p in procs)
                with lock:
                    count[0] = 0
                got.clear()
                t0 = time.perf_counter_ns()
                pub.put(payload)
                if not got.wait(2.0):
                    raise RuntimeError(f"round {i} lost")
                if i >= warmup:
                    rtts.append((time.perf_counter_ns() - t0) / 1e6)
            cpu_s = time.process_time() + sum(_cpu_s(p.pid) for p in procs) - cpu0
            pub.put(b"stop")
            watcher.close()
    finally:
        for proc in procs:
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
    return {"echoes": echoes, "kept": kept, "rounds": len(rtts), "p50_ms": percentile(rtts, 50),
            "p99_ms": percentile(rtts, 99), "mean_ms": sum(rtts) / len(rtts),
            # every process's CPU (all its threads, zenoh's included) per measured round
            "cpu_ms_per_round": cpu_s / len(rtts) * 1e3}


def _cpu_s(pid: int) -> float:
    """User + system CPU time of process ``pid`` so far, all threads (``/proc/PID/stat``), s."""
    fields = Path(f"/proc/{pid}/stat").read_text(encoding="ascii").rpartition(")")[2].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def fanout_sweep(rounds: int, rtt_ms: float, most: int = 7) -> list[dict[str, Any]]:
    """:func:`ping_pong` with 1 … ``most`` echo processes: the floor of a put answered by that many
    processes, and its ratio to ``rtt_ms`` (the round trip of the same run)."""
    rows = []
    for n in range(1, most + 1):
        r = ping_pong(rounds, echoes=n)
        rows.append({**r, "over_rtt": r["p50_ms"] / rtt_ms})
    return rows


# --------------------------------------------------------------------------------------------
# shipsync up
# --------------------------------------------------------------------------------------------

def run_up(scenario: Path, clock: str, duration: float, out: Path, extra: list[str] = (),  # type: ignore[assignment]
           cpus: set[int] | None = None) -> dict[str, Any]:
    # real time: overruns are what is measured (bus.json), not a reason to fail the run (exit 3 otherwise)
    rt = ["--allow-overruns"] if clock == "realtime" else []
    cmd = [PY, "-m", "shipsync", "up", str(scenario), "--clock", clock, "--duration", repr(duration),
           "--out", str(out), "--no-logger", "--viewer", "none", *rt, *extra]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    # ``cpus``: the launcher and everything it starts run on those CPUs only (children inherit it)
    pin = None if cpus is None else (lambda: os.sched_setaffinity(0, cpus))
    p = subprocess.run(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                       timeout=duration * 6 + 120, preexec_fn=pin)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd[2:])} exited {p.returncode}: {p.stderr[-1500:]}")
    bus = json.loads((out / "bus.json").read_text(encoding="utf-8"))
    bus["command"] = " ".join(["shipsync", *cmd[4:]])
    # the launcher waits for its children, so their CPU time is in its own children's total
    bus["cpu_s"] = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return bus


def lockstep_once(duration: float, tmp: Path, i: int, cpus: set[int] | None = None) -> dict[str, Any]:
    bus = run_up(PAPER, "lockstep", duration, tmp / f"ls{i}", cpus=cpus)
    c = bus["services"]["clock"]
    return {"ticks": c["ticks"], "tick_p50_ms": c["tick_p50_ms"], "tick_p99_ms": c["tick_p99_ms"],
            "tick_mean_ms": c["tick_mean_ms"], "ticks_per_s": c["ticks"] / c["wall_s"],
            "alive_s": bus.get("alive_s"), "first_step_s": bus.get("first_step_s"), "command": bus["command"],
            "cpu_s": bus["cpu_s"]}


def cpu_floor(long_runs: list[dict[str, Any]], short: dict[str, Any], rtt_ms: float) -> dict[str, Any]:
    """CPU per lockstep tick over every process of the run (launcher, clock, seven services), from the
    difference between long runs and a short one (start-up and shut-down cancel out). Spread perfectly
    over the machine's cores that is the shortest tick this machine can run, whatever the protocol."""
    cores = len(os.sched_getaffinity(0))
    per_tick = [(r["cpu_s"] - short["cpu_s"]) / (r["ticks"] - short["ticks"]) * 1e3 for r in long_runs]
    cpu_ms = median(per_tick)
    return {"cpu_ms_per_tick": cpu_ms, "cores": cores, "floor_tick_ms": cpu_ms / cores,
            "floor_over_rtt": cpu_ms / cores / rtt_ms, "short_ticks": short["ticks"],
            "per_pair_cpu_ms": per_tick}


def core_scaling(duration: float, tmp: Path, reps: int = 2) -> dict[str, Any] | None:
    """Lockstep tick p50 with the whole run on one CPU against all of this process's CPUs, ``reps``
    interleaved pairs: a tick bound by CPU shortens with every core added (ratio ≈ cores), one bound by
    waiting on the bus would not. None on a one-CPU machine."""
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) < 2:
        return None
    one, every = [], []
    for i in range(reps):
        one.append(lockstep_once(duration, tmp, 200 + i, cpus={cpus[0]})["tick_p50_ms"])
        every.append(lockstep_once(duration, tmp, 300 + i, cpus=set(cpus))["tick_p50_ms"])
    return {"cores": len(cpus), "duration": duration, "one_core_tick_p50_ms": one, "all_cores_tick_p50_ms": every,
            "ratio": median(one) / median(every)}


def rated_scenario(tmp: Path, hz: float) -> Path:
    p = tmp / f"paper-{hz:g}hz.toml"
    p.write_text(f'base = "{PAPER}"\nname = "paper-{hz:g}hz"\n\n[rates]\ntick_hz = {hz!r}\nsensor_hz = {hz!r}\n',
                 encoding="utf-8")
    return p


def steal_ms() -> float | None:
    """CPU time the hypervisor took from this VM so far (``steal`` in /proc/stat), ms; None if unknown."""
    try:
        fields = Path("/proc/stat").read_text(encoding="ascii").splitlines()[0].split()
        return int(fields[8]) * 1000.0 / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


STALL_MS = 2.0  # a probe wake-up this late is a stall of the machine (its sleeps wake within ~0.3 ms)


def probe(seconds: float, rt_priority: int, out: str) -> int:
    """A process that does nothing but wake every millisecond on absolute deadlines, with the services'
    scheduling policy: its wake-ups later than :data:`STALL_MS` are stalls of the machine (hypervisor,
    kernel), which no loop of shipsync's could have caused. Writes ``{"stalls": [[start_ns, end_ns]],
    "wakeups": n}`` (wall clock) to ``out``."""
    from shipsync.runtime.service import tune_process

    tune_process(rt_priority)
    period = 1_000_000
    t0 = time.monotonic_ns()
    end = t0 + round(seconds * 1e9)
    stalls: list[list[int]] = []
    k = wakeups = 0
    while (deadline := t0 + (k + 1) * period) < end:
        left = deadline - time.monotonic_ns()
        if left > 0:
            time.sleep(left / 1e9)
        woke = time.monotonic_ns()
        wakeups += 1
        if woke - deadline > STALL_MS * 1e6:
            now = time.time_ns()
            stalls.append([now - (woke - deadline), now])
        k = max(k + 1, (woke - t0) // period)  # deadlines missed in a stall are skipped, not made up
    Path(out).write_text(json.dumps({"stalls": stalls, "wakeups": wakeups}), encoding="utf-8")
    return 0


def stall_events(services: dict[str, Any], stalls: list[list[int]], period_s: float) -> dict[str, Any]:
    """Every service's overruns (wall times) grouped into events (marks within 50 ms of each other), and
    the events that fall in or just after a stall the probe saw (up to two periods + 5 ms after its end,
    the time a service takes to finish the late step and catch up)."""
    marks = sorted((t, name) for name, v in services.items() for t in v.get("overrun_at_ns", []))
    events: list[list[tuple[int, str]]] = []
    for t, name in marks:
        if events and t - events[-1][-1][0] < 50e6:
            events[-1].append((t, name))
        else:
            events.append([(t, name)])
    tail = 2 * period_s * 1e9 + 5e6
    seen = [ev for ev in events if any(a <= ev[0][0] <= b + tail for a, b in stalls)]
    return {"overrun_events": len(events),
            "services_per_event": [len({n for _, n in ev}) for ev in events],
            "events_in_probe_stalls": len(seen),
            "probe_stalls": len(stalls),
            "probe_stall_max_ms": max(((b - a) / 1e6 for a, b in stalls), default=0.0)}


def realtime_once(hz: float, seconds: float, tmp: Path, rt_priority: int, spin_us: float,
                  awake: bool = False) -> dict[str, Any]:
    extra = ["--rt-priority", str(rt_priority)] if rt_priority else []
    extra += ["--spin-us", f"{spin_us:g}"] if spin_us else []
    extra += ["--keep-cpus-awake"] if awake else []
    s0 = steal_ms()
    probe_out = tmp / f"probe-{hz:g}-{rt_priority}.json"
    # the probe outlasts the run (start-up and shut-down take a second or two)
    watcher = subprocess.Popen([PY, "-m", "benchmarks.bench_bus", "--probe", "--seconds", repr(seconds + 4.0),
                                "--rt-priority", str(rt_priority), "--out", str(probe_out)], cwd=ROOT)
    try:
        bus = run_up(rated_scenario(tmp, hz), "realtime", seconds,
                     tmp / f"rt{hz:g}-{rt_priority}-{spin_us:g}-{int(awake)}", extra)
    finally:
        watcher.wait(timeout=seconds + 60)
    s1 = steal_ms()
    stalls = json.loads(probe_out.read_text(encoding="utf-8"))["stalls"] if watcher.returncode == 0 else []
    services = bus["services"]
    per = {s: {k: v[k] for k in ("steps", "jitter_p50_ms", "jitter_p99_ms", "jitter_max_ms", "overruns",
                                 "input_wait_p50_ms", "input_wait_p99_ms")}
           for s, v in services.items() if "jitter_p99_ms" in v}
    plant = services["plant-supply"]
    return {
        "hz": hz, "seconds": seconds, "services": per,
        "jitter_p99_ms_worst": max(v["jitter_p99_ms"] for v in per.values()),
        "jitter_p50_ms_median": median([v["jitter_p50_ms"] for v in per.values()]),
        "jitter_max_ms_worst": max(v["jitter_max_ms"] for v in per.values()),
        "overruns_total": sum(v["overruns"] for v in per.values()),
        "latency": {k: plant[k] for k in ("latency_n", "latency_p50_ms", "latency_p99_ms", "latency_max_ms")},
        "rt_priority": rt_priority, "spin_us": spin_us, "keep_cpus_awake": awake, "command": bus["command"],
        # machine-wide stalls (every service overruns in the same period) show up here, not in shipsync
        "steal_ms": None if s0 is None or s1 is None else s1 - s0,
        "stalls": stall_events(services, stalls, 1.0 / hz) if watcher.returncode == 0 else None,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a smoke run of a minute or so")
    ap.add_argument("--pairs", type=int, default=5, help="interleaved (ping-pong, lockstep) pairs (default 5)")
    ap.add_argument("--rounds", type=int, default=2000, help="round trips per ping-pong (default 2000)")
    ap.add_argument("--lockstep-duration", type=float, default=120.0, help="sim seconds per lockstep run")
    ap.add_argument("--rt-seconds", type=float, default=600.0,
                    help="real time at 100 Hz, real-time configuration, seconds (default 600: the issue's 10 min)")
    ap.add_argument("--rt-defaults-seconds", type=float, default=60.0,
                    help="real time at 100 Hz with the defaults (no privileges), seconds (default 60)")
    ap.add_argument("--rt500-seconds", type=float, default=60.0, help="real time at 500 Hz, seconds (default 60)")
    ap.add_argument("--rt-priority", type=int, default=10,
                    help="real-time configuration: SCHED_FIFO priority of the services (default 10)")
    ap.add_argument("--spin-us", type=float, default=200.0,
                    help="real-time configuration: deadline spin of the services, µs (default 200)")
    ap.add_argument("--asleep", action="store_true",
                    help="real-time configuration without --keep-cpus-awake (default: with it)")
    ap.add_argument("--pong", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--plain", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--probe", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--seconds", type=float, default=0.0, help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    ap.add_argument("--hub", help=argparse.SUPPRESS)
    ap.add_argument("--run-id", help=argparse.SUPPRESS)
    ap.add_argument("--index", type=int, default=0, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.pong:
        return pong(a.hub, a.run_id, a.index, kept=not a.plain)
    if a.probe:
        return probe(a.seconds, a.rt_priority, a.out)
    if a.quick:
        a.pairs, a.rounds, a.lockstep_duration, a.rt_seconds, a.rt500_seconds = 1, 500, 30.0, 10.0, 5.0
        a.rt_defaults_seconds = 10.0
    result: dict[str, Any] = {"pairs": []}
    with tempfile.TemporaryDirectory(prefix="bench-bus-") as d:
        tmp = Path(d)
        for i in range(a.pairs):
            log(f"bench_bus: pair {i + 1}/{a.pairs}: ping-pong, then lockstep {a.lockstep_duration:g} s")
            rtt = ping_pong(a.rounds)
            plain = ping_pong(a.rounds, kept=False)
            fan = ping_pong(a.rounds // 2, echoes=7)
            ls = lockstep_once(a.lockstep_duration, tmp, i)
            result["pairs"].append({"rtt": rtt, "rtt_plain": plain, "fanout7": fan, "lockstep": ls,
                                    "ratio_p50": ls["tick_p50_ms"] / rtt["p50_ms"],
                                    "ratio_plain_p50": ls["tick_p50_ms"] / plain["p50_ms"],
                                    "fanout7_over_rtt": fan["p50_ms"] / rtt["p50_ms"],
                                    "tick_over_fanout7": ls["tick_p50_ms"] / fan["p50_ms"]})
        pairs = result["pairs"]
        result["rtt_p50_ms"] = median([p["rtt"]["p50_ms"] for p in pairs])
        result["rtt_p99_ms"] = median([p["rtt"]["p99_ms"] for p in pairs])
        result["rtt_plain_p50_ms"] = median([p["rtt_plain"]["p50_ms"] for p in pairs])
        result["rtt_plain_cpu_ms"] = median([p["rtt_plain"]["cpu_ms_per_round"] for p in pairs])
        result["rtt_cpu_ms"] = median([p["rtt"]["cpu_ms_per_round"] for p in pairs])
        result["tick_over_rtt_plain"] = median([p["ratio_plain_p50"] for p in pairs])
        result["tick_p50_ms"] = median([p["lockstep"]["tick_p50_ms"] for p in pairs])
        result["tick_p99_ms"] = median([p["lockstep"]["tick_p99_ms"] for p in pairs])
        result["ticks_per_s"] = median([p["lockstep"]["ticks_per_s"] for p in pairs])
        result["tick_over_rtt"] = median([p["ratio_p50"] for p in pairs])
        result["fanout7_p50_ms"] = median([p["fanout7"]["p50_ms"] for p in pairs])
        result["fanout7_over_rtt"] = median([p["fanout7_over_rtt"] for p in pairs])
        result["tick_over_fanout7"] = median([p["tick_over_fanout7"] for p in pairs])
        log("bench_bus: the fan-out floor for 1 … 7 echo processes")
        result["fanout_sweep"] = fanout_sweep(a.rounds // 2, result["rtt_p50_ms"])
        log("bench_bus: a short lockstep run (10 s) for the CPU floor")
        short = lockstep_once(10.0, tmp, 99)
        result["cpu_floor"] = cpu_floor([p["lockstep"] for p in pairs], short, result["rtt_p50_ms"])
        log("bench_bus: lockstep on one core against all of them")
        result["core_scaling"] = core_scaling(a.lockstep_duration / 2, tmp, 1 if a.quick else 2)
        result["startup_alive_s"] = median([p["lockstep"]["alive_s"] for p in pairs])
        result["startup_first_step_s"] = median([p["lockstep"]["first_step_s"] for p in pairs])
        result["realtime"] = {}
        # the default (no privileges) and the real-time configuration a control deployment would use
        # ... and, beside it for one minute, the same without the CPUs kept awake (what that part buys)
        rt = (a.rt_priority, a.spin_us, not a.asleep)
        runs = [("100hz", 100.0, a.rt_defaults_seconds, (0, 0.0, False)), ("100hz-rt", 100.0, a.rt_seconds, rt),
                ("500hz-rt", 500.0, a.rt500_seconds, rt)]
        if not a.asleep:
            runs.insert(2, ("100hz-rt-asleep", 100.0, a.rt_defaults_seconds, (a.rt_priority, a.spin_us, False)))
        for name, hz, secs, (prio, spin, awake) in runs:
            log(f"bench_bus: real time at {hz:g} Hz for {secs:g} s (rt priority {prio}, spin {spin:g} µs, "
                f"CPUs kept awake: {awake})")
            try:
                result["realtime"][name] = realtime_once(hz, secs, tmp, prio, spin, awake)
                result["realtime"][name]["reference"] = name == "100hz-rt-asleep"
            except RuntimeError as exc:  # SCHED_FIFO refused (no privileges): say so in the report
                result["realtime"][name] = {"hz": hz, "rt_priority": prio, "spin_us": spin, "error": str(exc)}
    emit(result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
