"""Logging benchmarks: logger throughput, and reading a 1-hour recording (info, replay --rate 0).

``python -m benchmarks.bench_logging [--messages N] [--hours H] [--quick]`` prints one JSON object:

* ``logger``: a ``shipsync-logger`` process records N messages of about 300 bytes (``Estimate``
  payloads) that one publisher process puts as fast as it can over loopback (``shipsync.runtime.bus.Writer`` with
  congestion control BLOCK). Throughput is the count over the logger's receive-time span (MCAP
  ``log_time``); loss is N minus what the MCAP holds, and the logger's own sequence audit must agree.
  Targets: ≥ 100,000 msg/s, zero loss.
* ``read``: a synthetic recording of H hours at the default rates of a lockstep run (10 Hz tick: both
  ships' state, pose, measurement, command, the estimate, the clock tick and seven acks per tick,
  health at 1 Hz), written in the ``shipsync sim`` layout. Timed: ``shipsync info`` (summary only),
  ``shipsync info --verify`` (every message read, CRCs checked and decoded) and ``shipsync replay
  --rate 0``, once to a subscriber process that counts every message (on a 2-core machine that
  consumer shares the cores with the replay) and once with nobody subscribed. Speed = recorded span /
  wall time of the whole command; target ≥ 500×.
* ``replay_timing``: ``replay --rate 1`` and ``--rate 10`` of a recording whose messages are 2–15 ms
  apart, timed at a subscriber in this process: the error of every inter-message interval against the
  recorded one (target p99 ≤ 2 ms at rate 1) and the total time against recorded span / rate. The
  machine's load per core at the start is reported with it: timing on an overloaded machine says more
  about the machine. When permitted, rate 1 is also measured with the replay and the subscriber under
  SCHED_FIFO (``replay --rt-priority``), which takes the machine's load out of it.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
STEP_TIMEOUT_S = 600  # no single step of this benchmark may hang the whole bench


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _estimate(seq: int) -> bytes:
    from shipsync.wire.contract import Estimate, encode

    v = (1.0 + seq * 1e-3, -2.5, 0.125)
    return encode(Estimate(stamp=seq * 1e-3, source="observer", seq=seq, e=v, eta_s=v, e_hat=v, e_dot_hat=v,
                           eta_s_hat=v, eta_s_dot_hat=v, eta_m_hat=v, eta_m_dot_hat=v, eta_m_ddot_hat=v,
                           meas_age_s=0.05, origin_ns=1_700_000_000_000_000_000 + seq))


_PUBLISHER = r"""
import sys, time
sys.path.insert(0, {root!r})
from benchmarks.bench_logging import _estimate
from shipsync.runtime.bus import AliveWatcher, HEADER, BusOptions, open_session
n, run_id, port = int(sys.argv[1]), sys.argv[2], int(sys.argv[3])
opts = BusOptions(run_id=run_id, connect=(f"tcp/127.0.0.1:{{port}}",), listen=("tcp/127.0.0.1:0",))
payloads = [_estimate(i) for i in range(1, 1001)]
with open_session(opts) as s:
    w = AliveWatcher(s, run_id)
    if w.wait_for(["logger"], 20):
        sys.exit("logger never came up")
    import zenoh
    # batching on (no express): the publisher must not be what limits the rate
    pub = s.declare_publisher(f"shipsync/{{run_id}}/est", congestion_control=zenoh.CongestionControl.BLOCK)
    pack = HEADER.pack
    t0 = time.perf_counter()
    for i in range(1, n + 1):
        pub.put(payloads[i % 1000], attachment=pack(i, i, 0))
    dt = time.perf_counter() - t0
    print(f"{{n / dt:.0f}}", flush=True)
    time.sleep(0.5)
    pub.undeclare()
    w.close()
"""

_COUNTER = r"""
import sys
sys.path.insert(0, {root!r})
import zenoh
from shipsync.runtime.bus import BusOptions, open_session
run_id, port, expect = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
opts = BusOptions(run_id=run_id, listen=(f"tcp/127.0.0.1:{{port}}",), connect=())
n = 0
with open_session(opts) as s:
    # a Rust-side FIFO drained by one Python loop: the cheapest way for Python to see every sample
    sub = s.declare_subscriber(f"shipsync/{{run_id}}/**", zenoh.handlers.FifoChannel(100_000))
    print("ready", flush=True)
    recv = sub.handler.recv
    while n < expect:
        recv()
        n += 1
    sub.undeclare()
print(n, flush=True)
"""


def bench_logger(n: int, tmp: Path) -> dict[str, Any]:
    from shipsync.log import mcaplog

    port = _free_port()
    run_id = f"bench-{os.getpid()}"
    out = tmp / "logger"
    logger = subprocess.Popen([PY, "-m", "shipsync.services.logger", "--out", str(out), "--run-id", run_id,
                               "--listen", f"tcp/127.0.0.1:{port}", "--health-hz", "0"],
                              cwd=ROOT, stderr=subprocess.PIPE, text=True)
    pub = None
    try:
        assert logger.stderr is not None
        line = logger.stderr.readline()
        if "recording" not in line:
            raise RuntimeError(f"logger did not start: {line!r}")
        pub = subprocess.Popen([PY, "-c", _PUBLISHER.format(root=str(ROOT)), str(n), run_id, str(port)],
                               cwd=ROOT, stdout=subprocess.PIPE, text=True)
        pub_rate = float(pub.communicate(timeout=STEP_TIMEOUT_S)[0].strip() or 0)
        # the logger may still be draining its queue: wait until the count stops growing
        time.sleep(1.0)
        logger.send_signal(signal.SIGTERM)
        logger.wait(timeout=STEP_TIMEOUT_S)
    finally:
        for p in (pub, logger):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
    with mcaplog.open_recording(out / "run.mcap") as rec:
        est = next(c for c in rec.channels.values() if c.suffix == "est")
        # receipt times: the publish time of the sim time base (the log time is the payload's stamp)
        times = [pt for cid, _s, _d, _lt, pt in rec.iter_raw() if cid == est.id]
        audit = (rec.audit() or {}).get("est", {})
    span = (times[-1] - times[0]) / 1e9 if len(times) > 1 else float("nan")
    return {
        "messages": n, "payload_bytes": len(_estimate(1)), "recorded": len(times), "lost": n - len(times),
        "audit_missing": audit.get("missing"), "publisher_msg_per_s": round(pub_rate),
        "logger_msg_per_s": round((len(times) - 1) / span) if span == span and span > 0 else None,
        "target_msg_per_s": 100_000, "file_bytes": (out / "run.mcap").stat().st_size,
    }


def synthetic_recording(path: Path, hours: float) -> int:
    """A lockstep-like recording of ``hours`` at 10 Hz; returns the message count."""
    from shipsync.log.mcaplog import RunWriter
    from shipsync.nodes.graph import STEPPED
    from shipsync.wire import contract as c

    ticks = round(hours * 3600 * 10)
    n = 0
    stepped = STEPPED
    with RunWriter(path, run_id="bench", scenario_name="synthetic", seed=0, writer="shipsync-sim",
                   time_base="sim") as w:
        for k in range(ticks + 1):
            t = k * 0.1
            ns = round(t * 1e9)
            s = k + 1
            msgs: list[tuple[str, Any]] = [("clock/tick", c.Tick(t, "clock", s, k))]
            for ship in c.SHIPS:
                st = c.ShipState(t, f"plant-{ship}", s, ship, (t, 50.0, 0.01), (2.5, 0.0, 0.0))
                msgs += [(f"state/{ship}", st), (f"pose/{ship}", c.pose_of(st)),
                         (f"meas/{ship}", c.Measurement(t, f"sensor-{ship}", s, ship, (t, 50.1, 0.0))),
                         (f"cmd/{ship}", c.Command(t, "helm", s, ship, (1.0, 0.0, 0.0), (1.0, 0.0, 0.0)))]
            v = (0.1, 0.2, 0.0)
            msgs.append(("est", c.Estimate(t, "observer", s, v, v, v, v, v, v, v, v, v)))
            msgs += [(f"clock/ack/{svc}", c.Ack(t, svc, s, k, svc)) for svc in stepped]
            if k % 10 == 0:
                msgs += [(f"health/{svc}", c.Health(t, svc, k // 10 + 1, svc, rate_hz=10.0)) for svc in stepped]
            for suffix, m in msgs:
                kind = c.kind_for_suffix(suffix)
                data = m.SerializeToString() if kind == c.POSE_KIND else c.encode(m)
                w.write(suffix, kind, data, log_time_ns=ns, publish_time_ns=ns,
                        sequence=None if kind == c.POSE_KIND else m.seq)
                n += 1
    return n


def bench_read(hours: float, tmp: Path) -> dict[str, Any]:
    path = tmp / "hour.mcap"
    t0 = time.perf_counter()
    n = synthetic_recording(path, hours)
    write_s = time.perf_counter() - t0
    span = hours * 3600
    res: dict[str, Any] = {"recorded_s": span, "messages": n, "file_bytes": path.stat().st_size,
                           "write_s": round(write_s, 3), "target_x": 500}
    for name, extra in (("info", []), ("info_verify", ["--verify"])):
        t0 = time.perf_counter()
        subprocess.run([PY, "-m", "shipsync", "info", str(path), "--json", *extra], cwd=ROOT, check=True,
                       stdout=subprocess.DEVNULL, timeout=STEP_TIMEOUT_S)
        dt = time.perf_counter() - t0
        res[name] = {"wall_s": round(dt, 3), "speed_x": round(span / dt)}
    port = _free_port()
    run_id = f"bench-replay-{os.getpid()}"
    counter = subprocess.Popen([PY, "-c", _COUNTER.format(root=str(ROOT)), run_id, str(port), str(n)],
                               cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        assert counter.stdout is not None
        counter.stdout.readline()  # subscribed
        t0 = time.perf_counter()
        rp = subprocess.run([PY, "-m", "shipsync", "replay", str(path), "--rate", "0", "--json", "--no-progress",
                             "--run-id", run_id, "--connect", f"tcp/127.0.0.1:{port}"],
                            cwd=ROOT, check=True, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                            timeout=STEP_TIMEOUT_S)
        dt = time.perf_counter() - t0
        got = int(counter.communicate(timeout=STEP_TIMEOUT_S)[0].strip() or 0)
    finally:
        if counter.poll() is None:
            counter.kill()
            counter.wait()
    stats = json.loads(rp.stdout)
    res["replay_rate0"] = {"wall_s": round(dt, 3), "speed_x": round(span / dt), "published": stats["messages"],
                           "received": got, "publish_loop_s": round(stats["wall_s"], 3)}
    # the same with nobody listening: what reading and putting cost, without a consumer on the same cores
    t0 = time.perf_counter()
    rp = subprocess.run([PY, "-m", "shipsync", "replay", str(path), "--rate", "0", "--json", "--no-progress",
                         "--wait", "0", "--run-id", run_id + "-alone", "--listen", f"tcp/127.0.0.1:{_free_port()}"],
                        cwd=ROOT, check=True, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                            timeout=STEP_TIMEOUT_S)
    dt = time.perf_counter() - t0
    res["replay_rate0_no_subscriber"] = {"wall_s": round(dt, 3), "speed_x": round(span / dt),
                                         "publish_loop_s": round(json.loads(rp.stdout)["wall_s"], 3)}
    return res


def _irregular_recording(path: Path, seconds: float) -> list[int]:
    """Two keys at instants 2–15 ms apart (random, seeded); returns the log times in order."""
    import random

    from shipsync.log.mcaplog import RunWriter
    from shipsync.wire import contract as c

    rng = random.Random(7)
    t, k, times = 1_000_000_000, 0, []
    with RunWriter(path, run_id="timing", scenario_name="irregular") as w:
        while t < 1_000_000_000 + seconds * 1e9:
            k += 1
            t += rng.randrange(2_000_000, 15_000_000)
            st = c.ShipState(t / 1e9, "plant-main", k, "main", (k * 1.0, 2.0, 0.1), (1.0, 0.0, 0.0))
            w.write("state/main", "ShipState", c.encode(st), log_time_ns=t, publish_time_ns=t, sequence=k)
            w.write("pose/main", c.POSE_KIND, c.pose_of(st).SerializeToString(), log_time_ns=t, publish_time_ns=t,
                    sequence=None)
            times += [t, t]
    return times


def _can_rt() -> bool:
    """Whether this process may use SCHED_FIFO (root, or CAP_SYS_NICE)."""
    try:
        old = os.sched_getscheduler(0), os.sched_getparam(0)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        os.sched_setscheduler(0, old[0], old[1])
    except (PermissionError, OSError, AttributeError):
        return False
    return True


def bench_replay_timing(tmp: Path, seconds: float) -> dict[str, Any]:
    """``replay --rate 1`` and ``--rate 10`` of an irregular recording, timed at a subscriber."""
    import zenoh
    from shipsync.runtime.bus import BusOptions, open_session

    path = tmp / "irregular.mcap"
    lts = _irregular_recording(path, seconds)
    out: dict[str, Any] = {"messages": len(lts), "recorded_s": round((lts[-1] - lts[0]) / 1e9, 3),
                           "target_p99_ms": 2.0, "load_per_core": round(os.getloadavg()[0] / (os.cpu_count() or 1), 2)}
    runs: list[tuple[str, float, list[str]]] = [("rate_1", 1.0, []), ("rate_10", 10.0, [])]
    if _can_rt():
        runs.append(("rate_1_sched_fifo", 1.0, ["--rt-priority", "10"]))
    for name, rate, extra in runs:
        rt = bool(extra)
        port = _free_port()
        run_id = f"bench-timing-{os.getpid()}-{name.replace('_', '-')}"
        got: list[int] = []

        def on(_s: Any, got: list[int] = got) -> None:
            got.append(time.perf_counter_ns())  # one network thread calls this: no lock needed

        old = os.sched_getscheduler(0), os.sched_getparam(0)
        if rt:  # the subscriber too (its zenoh threads are made at session open and inherit this)
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
        try:
            with open_session(BusOptions(run_id=run_id, listen=(f"tcp/127.0.0.1:{port}",))) as s:
                sub = s.declare_subscriber(f"shipsync/{run_id}/**", zenoh.handlers.Callback(on, indirect=False))
                subprocess.run([PY, "-m", "shipsync", "replay", str(path), "--rate", str(rate), "--no-progress",
                                "--run-id", run_id, "--connect", f"tcp/127.0.0.1:{port}", *extra], cwd=ROOT,
                               check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                               timeout=STEP_TIMEOUT_S)
                time.sleep(0.3)
                sub.undeclare()
        finally:
            if rt:
                os.sched_setscheduler(0, old[0], old[1])
        got.sort()
        if len(got) != len(lts):
            out[name] = {"error": f"received {len(got)} of {len(lts)}"}
            continue
        errs = sorted(abs((got[i] - got[i - 1]) - (lts[i] - lts[i - 1]) / rate) / 1e6 for i in range(1, len(got)))
        took = (got[-1] - got[0]) / 1e9
        out[name] = {
            "interval_error_ms": {"p50": round(errs[len(errs) // 2], 3), "p99": round(errs[int(0.99 * len(errs))], 3),
                                  "max": round(errs[-1], 3)},
            "took_s": round(took, 3), "expected_s": round((lts[-1] - lts[0]) / 1e9 / rate, 3),
        }
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--messages", type=int, default=1_000_000, help="logger benchmark message count")
    ap.add_argument("--hours", type=float, default=1.0, help="synthetic recording length")
    ap.add_argument("--quick", action="store_true", help="100k messages and 0.1 h, for a smoke run")
    args = ap.parse_args(argv)
    if args.quick:
        args.messages, args.hours = 100_000, 0.1
    with tempfile.TemporaryDirectory(prefix="bench-logging-") as d:
        tmp = Path(d)
        out = {"logger": bench_logger(args.messages, tmp), "read": bench_read(args.hours, tmp),
               "replay_timing": bench_replay_timing(tmp, 3.0 if args.quick else 10.0)}
    json.dump(out, sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
