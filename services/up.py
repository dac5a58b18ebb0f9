"""``shipsync up [SCENARIO]``: every service of a run as its own process over Zenoh.

Starts the plants, sensors, observer, controller and helm (and the lockstep clock), plus the logger
(``DIR/run.mcap``) and the live viewer bridge when they are installed; waits until each holds its
liveliness token; streams their output line by line with a ``[service]`` prefix (also kept in
``DIR/logs/``); stops them all on Ctrl-C, SIGTERM or at the end: stepped services first, then the
listeners after a grace period, so that the logger and the viewer get the last messages and flush.
A stepped service that dies stops the run: the launcher names it and exits 1. With ``--restart on-failure``
it is restarted instead (a plant resumes from its ship's last state, :mod:`shipsync.runtime.resume`), and so
is a listener: a restarted logger records into the next segment, ``DIR/run-1.mcap`` … (``shipsync info DIR``
sums them up). A listener that dies without ``--restart`` does not stop the run, which only it observed: the
launcher says so at once, the run goes on unrecorded (or unviewed), and it exits 1 at the end, naming it.
A run that finished but went wrong
quietly exits 3 (:data:`EXIT_DEGRADED`) with a warning: in real time, a service that overran more than
``--max-overruns`` of its steps (default 1 %; ``--allow-overruns`` accepts them), or in a run without
faults, a service that rejected a message.

The launcher itself subscribes to ``state/main``, ``state/supply`` and ``est`` and writes
``DIR/metrics.json`` with the keys of ``shipsync sim`` (states paired by tick ``k = round(stamp/dt)``),
so ``--clock lockstep`` can be checked against ``shipsync sim`` bit for bit (``state_digest``).
``DIR/bus.json`` holds the run's bus statistics (per-service jitter, latency, startup time).

Bus: secured by default (:mod:`shipsync.runtime.secure`): the launcher runs the run's Zenoh router on
loopback, with a fresh password per service and access control from the graph; every child logs in to it
as itself. ``--insecure`` is the open peer-to-peer bus instead; ``--mode client`` goes through a router of
the user's (docs/DEPLOY.md).

Viewer: ``--viewer web`` serves the web viewer on 127.0.0.1 (``--web-port``, ``--grpc-port``; a port in
use is an error before any service starts); the launcher starts that server itself, so the view outlives
the run: once the run is over it keeps serving it until Ctrl-C (and says so). ``spawn``: the native
viewer is its own window and stays open. Both also write ``DIR/run.rrd``, as ``save`` does.

Real time: once everyone is alive the launcher announces the run's epoch (tick 0 a moment later).
Lockstep: the clock waits for everyone, the launcher included, and ticks as fast as the slowest
service acknowledges.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import json
import math
import os
import queue
import secrets
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from shipsync.config.cliargs import add_node_argument, foxglove_rate, nonneg, port
from shipsync.errors import UserError
from shipsync.nodes.graph import GRAPH, LISTENERS, NODES
from shipsync.nodes.registry import check as check_nodes
from shipsync.runtime.bus import (
    DEFAULT_RUN_ID,
    AliveWatcher,
    BusOptions,
    BystanderClock,
    Reader,
    Writer,
    add_bus_arguments,
    bus_options,
    declare_alive,
    open_session,
)
from shipsync.runtime.resume import RESUME_KEY
from shipsync.runtime.secure import SecureRun, grants
from shipsync.runtime.service import CLOCKS, ENV_PARENT, StopFlag, module_argv, stop_on_signals
from shipsync.wire.contract import TICK, Estimate, ModeKind, ShipState, prepare

LAUNCHER = "launcher"  # the liveliness name of shipsync up itself (the clock waits for it)
VIEWER_MODES = ("spawn", "web", "save", "none")
CHECK_S = 0.05  # the launcher looks at signals and deaths at least this often
LISTENER_STOP_S = 30.0  # the logger's and the viewer's time to finish their files after SIGINT
# every stepped node of the dataflow graph, as its own process
_MODULES: dict[str, list[str]] = {n.name: [n.module, *n.args] for n in GRAPH if n.stepped}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenario", nargs="?", default="paper",
                        help="a shipped scenario's name or a TOML file (default: paper)")
    add_node_argument(parser)
    parser.add_argument("--clock", choices=CLOCKS, default="realtime",
                        help="realtime at the scenario's rates, or lockstep as fast as it goes (default realtime)")
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help="simulated seconds (default: the scenario's)")
    parser.add_argument("--seed", type=int, default=None, help="random seed (default: the scenario's)")
    parser.add_argument("--out", type=Path, default=Path("runs/latest"), metavar="DIR",
                        help="output folder: metrics.json, bus.json, logs/, run.mcap (default runs/latest); the files "
                             "of a run already there are moved to DIR/previous/RUN_ID first")
    parser.add_argument("--viewer", choices=VIEWER_MODES, default=None,
                        help="live Rerun view: spawn | web | save (DIR/run.rrd) | none "
                             "(default: spawn with a display, else save)")
    parser.add_argument("--web-port", type=port, default=9090, metavar="PORT",
                        help="--viewer web: the web viewer's HTTP port on 127.0.0.1 (default 9090)")
    parser.add_argument("--grpc-port", type=port, default=9876, metavar="PORT",
                        help="--viewer web|spawn: the viewer's gRPC port on 127.0.0.1 (default 9876)")
    parser.add_argument("--no-logger", action="store_true", help="do not record DIR/run.mcap")
    parser.add_argument("--foxglove-hz", type=foxglove_rate, default=None, metavar="HZ",
                        help="the logger's ship transforms for Foxglove's 3D panel per second of sim time, beside "
                             "the hulls (default 10; 0: neither)")
    parser.add_argument("--speed", type=float, default=None, metavar="X",
                        help="real time: sim seconds per wall second (default 1); "
                             "lockstep: at most X (default: as fast as it goes)")
    parser.add_argument("--max-overruns", type=nonneg("a fraction"), default=0.01, metavar="F",
                        help="real time: exit 3 when a service overran more than this fraction of its steps "
                             "(default 0.01)")
    parser.add_argument("--allow-overruns", action="store_true",
                        help="real time: overruns beyond --max-overruns are a warning only (exit 0)")
    parser.add_argument("--alive-timeout", type=float, default=30.0, metavar="S",
                        help="longest wait for every service to come alive (default 30)")
    parser.add_argument("--rt-priority", type=int, default=0, metavar="N",
                        help="real time: run the stepped services with SCHED_FIFO priority N (default off)")
    parser.add_argument("--spin-us", type=nonneg("microseconds"), default=0.0, metavar="US",
                        help="real time: the stepped services spin the last US µs before each deadline "
                             "(default 0; with --rt-priority, 200 keeps wake-ups within tens of µs)")
    parser.add_argument("--keep-cpus-awake", action="store_true",
                        help="real time: one idle-priority busy loop per CPU (shipsync.services.awake) so that no "
                             "CPU halts between steps; for a machine dedicated to the run")
    g = parser.add_argument_group("faults (docs/FAULTS.md)")
    g.add_argument("--fault", action="append", default=[], type=_fault_arg, metavar="KIND,key=GLOB,...",
                   help="inject a fault, e.g. drop,key=meas/*,p=0.3 (repeatable; given to every stepped "
                        "service, each applies it to the keys it puts)")
    g.add_argument("--kill", action="append", default=[], type=_kill_arg, metavar="SERVICE@T",
                   help="crash SERVICE (SIGKILL) at sim time T, e.g. observer@25 (repeatable); a stepped "
                        "service crashes itself before stepping that tick, a listener (logger, viewer) is "
                        "killed by the launcher once it saw the states of that tick")
    g.add_argument("--restart", choices=RESTART_POLICIES, default="no",
                   help=f"on-failure: restart a service that dies (at most {MAX_RESTARTS} times each; "
                        "lockstep waits for a stepped one; a restarted logger writes the next segment, "
                        "DIR/run-1.mcap …); default no: a stepped service's death ends the run, a "
                        "listener's leaves it unrecorded from then on")
    add_bus_arguments(parser)
    parser.add_argument("--insecure", action="store_true",
                        help="an open peer-to-peer bus, as before runs were secured: no login, no access control; "
                             "needed for --connect, --config and --mode peer|router (docs/DEPLOY.md)")
    parser.set_defaults(run_id=None)


EXIT_DEGRADED = 3  # the run finished, but overran or rejected messages (see the module docstring)
RESTART_POLICIES = ("no", "on-failure")
MAX_RESTARTS = 3
REJOIN_TIMEOUT_S = 30.0


def _fault_arg(text: str) -> str:
    from shipsync.engine.faults import parse_fault
    from shipsync.errors import ScenarioError

    try:
        parse_fault(text)
    except ScenarioError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text



def _kill_arg(text: str) -> tuple[str, float]:
    name, sep, at = text.partition("@")
    if not sep or (name not in _MODULES and name not in LISTENERS):
        raise argparse.ArgumentTypeError(f"{text!r}: expected SERVICE@T with SERVICE one of "
                                         f"{', '.join((*_MODULES, *LISTENERS))}")
    try:
        t = float(at)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: T must be a number of sim seconds") from None
    if not (t >= 0.0 and t != float("inf")):
        raise argparse.ArgumentTypeError(f"{text!r}: T must be a finite time ≥ 0")
    return name, t


# --------------------------------------------------------------------------------------------
# children
# --------------------------------------------------------------------------------------------

@dataclass
class Child:
    name: str
    argv: list[str]
    stepped: bool
    proc: subprocess.Popen[str] | None = None
    log: IO[str] | None = None
    thread: threading.Thread | None = None
    exit_code: int | None = None
    stopping: bool = False
    killed: bool = False  # did not stop on SIGINT/SIGTERM within its grace: SIGKILLed at shutdown
    restarts: int = 0
    restart_argv: list[str] | None = None  # the argv of a restarted process (without --crash-at)
    kill_at_k: int | None = None  # a listener: SIGKILLed by the launcher once it saw this tick's states
    lost: bool = False  # a listener that died mid-run and was not restarted (the run went on without it)

    def poll(self) -> int | None:
        if self.exit_code is None and self.proc is not None:
            self.exit_code = self.proc.poll()
        return self.exit_code


def _describe(code: int) -> str:
    if code < 0:
        with contextlib.suppress(ValueError):
            return f"killed by {signal.Signals(-code).name}"
        return f"killed by signal {-code}"
    if code > 128:
        with contextlib.suppress(ValueError):
            return f"exit {code} ({signal.Signals(code - 128).name})"
    return f"exit {code}"


@dataclass
class Launcher:
    args: argparse.Namespace
    sc: Any
    run_id: str
    out: Path
    children: list[Child] = field(default_factory=list)
    print_lock: threading.Lock = field(default_factory=threading.Lock)
    t0: float = field(default_factory=time.monotonic)
    env: dict[str, str] | None = None  # the children's environment (restarts)

    def say(self, line: str) -> None:
        with self.print_lock:
            print(f"shipsync up: {line}", file=sys.stderr, flush=True)

    def _pump(self, child: Child) -> None:
        assert child.proc is not None and child.proc.stdout is not None
        width = max(len(c.name) for c in self.children)
        for line in child.proc.stdout:
            line = line.rstrip("\n")
            if child.log is not None:
                child.log.write(line + "\n")
                child.log.flush()
            with self.print_lock:
                print(f"[{child.name:<{width}}] {line}", flush=True)

    def start(self, child: Child, env: dict[str, str]) -> None:
        logs = self.out / "logs"
        logs.mkdir(parents=True, exist_ok=True)
        child.log = open(logs / f"{child.name}.log", "w", encoding="utf-8")  # noqa: SIM115 (closed in finish)
        # own process group: a terminal's Ctrl-C reaches the launcher only, which stops the children
        # in order; SHIPSYNC_PARENT_PID makes them exit should the launcher itself be killed
        child.proc = subprocess.Popen(child.argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                      stdin=subprocess.DEVNULL, text=True, bufsize=1, env=env,
                                      process_group=0)
        child.thread = threading.Thread(target=self._pump, args=(child,), daemon=True)

    def restart(self, child: Child, env: dict[str, str]) -> None:
        """Start a dead child again (``--restart on-failure``): same arguments, without the injected
        crash; its log goes on in the same file."""
        if child.log is not None:
            child.log.close()
        child.argv = child.restart_argv or child.argv
        if child.name in LISTENERS:  # the next segment of the recording (run-1.mcap, run-1.rrd …)
            child.argv = [*child.argv, "--segment", str(child.restarts + 1)]
        logs = self.out / "logs"
        child.log = open(logs / f"{child.name}.log", "a", encoding="utf-8")  # noqa: SIM115 (closed in finish)
        child.proc = subprocess.Popen(child.argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                      stdin=subprocess.DEVNULL, text=True, bufsize=1, env=env,
                                      process_group=0)
        child.exit_code = None
        child.restarts += 1
        child.thread = threading.Thread(target=self._pump, args=(child,), daemon=True)
        child.thread.start()

    def stop_children(self, group: list[Child], sig: int, wait_s: float) -> None:
        for c in group:
            if c.proc is not None and c.poll() is None:
                c.stopping = True
                c.killed = c.killed or sig == signal.SIGKILL
                with contextlib.suppress(ProcessLookupError):
                    c.proc.send_signal(sig)
        deadline = time.monotonic() + wait_s
        for c in group:
            if c.proc is None:
                continue
            with contextlib.suppress(subprocess.TimeoutExpired):
                c.proc.wait(timeout=max(0.0, deadline - time.monotonic()))
            c.poll()

    def shutdown(self) -> list[str]:
        """Stop every child; returns what went wrong on the way (a listener's failure, a forced kill)."""
        stepped = [c for c in self.children if c.stepped]
        listeners = [c for c in self.children if not c.stepped]
        self.stop_children(stepped, signal.SIGTERM, 3.0)
        self.stop_children(stepped, signal.SIGKILL, 2.0)
        if any(c.proc is not None and c.poll() is None for c in listeners):
            time.sleep(0.5)  # grace: the last messages reach the logger and the viewer
        # a logger closing a long recording while the viewer writes and compacts its own, two processes on a
        # busy machine, has taken more than 10 s: give the listeners 30 s before anything harsher
        self.stop_children(listeners, signal.SIGINT, LISTENER_STOP_S)
        self.stop_children(listeners, signal.SIGTERM, 3.0)
        self.stop_children(listeners, signal.SIGKILL, 2.0)
        for c in self.children:
            if c.thread is not None and c.thread.is_alive():
                c.thread.join(timeout=2.0)
            if c.log is not None:
                c.log.close()
        problems = []
        for c in self.children:
            if c.lost:
                hint = (f"; {_segment_name(c)} ends there (salvage it with `shipsync recover`)"
                        if c.name == "logger" else "")
                problems.append(f"{c.name} died mid-run and was not restarted (--restart no){hint}")
            elif c.killed:
                hint = "; salvage the log with `shipsync recover`" if c.name == "logger" else ""
                problems.append(f"{c.name} did not stop when asked and was killed{hint}")
            elif not c.stepped and c.exit_code not in (0, None):
                problems.append(f"{c.name} failed on shutdown ({_describe(c.exit_code)}); "
                                f"see {self.out / 'logs' / (c.name + '.log')}")
        return problems


def _segment_name(c: Child) -> str:
    return "run.mcap" if c.restarts == 0 else f"run-{c.restarts}.mcap"


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _secured(args: argparse.Namespace, run_id: str) -> SecureRun | None:
    """The run's embedded router and credentials (shipsync.runtime.secure), unless the run goes through
    a router of the user's (``--mode client``) or is open on purpose (``--insecure``)."""
    if args.insecure or args.mode == "client":
        return None
    open_bus = [f"--{o}" for o, v in (("connect", args.connect), ("config", args.config),
                                      ("mode", args.mode)) if v]
    if open_bus:
        raise UserError(f"{', '.join(open_bus)}: a secured run has its own router; add --insecure for an open "
                        "peer-to-peer bus, or use --mode client --connect ROUTER")
    return SecureRun(run_id, grants(extra={LAUNCHER: (TICK, RESUME_KEY.format(ship="*"))}), listen=args.listen)


def _buses(user: BusOptions, secured: SecureRun | None = None) -> tuple[BusOptions, list[str]]:
    """The launcher's own bus options and the bus arguments its children get."""
    if secured is not None:  # every child a client of the run's router, logged in as itself
        return secured.client(LAUNCHER), secured.child_args()
    if user.mode == "client":
        return user, user.child_args()
    hub = f"tcp/127.0.0.1:{_free_port()}"
    mine = BusOptions(run_id=user.run_id, mode=user.mode, connect=user.connect, listen=(*user.listen, hub),
                      config=user.config, user=user.user, password_file=user.password_file)
    kids = BusOptions(run_id=user.run_id, mode=user.mode, connect=(*user.connect, hub), config=user.config)
    return mine, kids.child_args()


def _module_exists(name: str) -> bool:
    try:
        return importlib.util.find_spec(name) is not None
    except ModuleNotFoundError:
        return False


def byte_compile() -> None:
    """Cache the bytecode of shipsync's own packages (only files changed since the last time).

    The launcher starts about ten Python processes that import the same modules; without cached
    bytecode (a fresh checkout, or ``PYTHONDONTWRITEBYTECODE`` set, which stops each process from
    writing its own) every one of them compiles them again, ~50 ms of CPU each at start-up. A tree
    that cannot be written is simply not cached."""
    import compileall

    for pkg in ("shipsync", "shipsync.services", "shipsync.viewer"):  # three folders (package-dir)
        spec = importlib.util.find_spec(pkg)
        for where in (spec.submodule_search_locations or []) if spec is not None else []:
            compileall.compile_dir(where, maxlevels=1, quiet=2)  # shipsync's subpackages are one level down


def _default_viewer() -> str:
    return "spawn" if os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY") else "save"


def _plan(args: argparse.Namespace, sc: Any, out: Path, bus_args: list[str]) -> list[Child]:
    py = module_argv("")[:-1]
    common = ["--scenario", sc.path, "--duration", repr(sc.duration_s), *(f"--node={n}" for n in args.node)]
    run = [*common, "--clock", args.clock, *bus_args]
    if args.seed is not None:
        run += ["--seed", str(args.seed)]
    if args.clock == "realtime":
        if args.speed is not None:
            run += ["--speed", repr(args.speed)]
        if args.rt_priority:
            run += ["--rt-priority", str(args.rt_priority)]
        if args.spin_us:
            run += ["--spin-us", repr(args.spin_us)]
    stats = out / "stats"
    stats.mkdir(parents=True, exist_ok=True)
    for f in args.fault:
        run += ["--fault", f]
    kills = dict(args.kill)
    absent = {"logger": args.no_logger, "viewer": args.viewer == "none"}
    for name in kills:
        if absent.get(name):
            raise UserError(f"--kill {name}@…: the run has no {name}")
    children = []
    for name, mod in _MODULES.items():
        argv = [*py, *mod, *run, "--stats", str(stats / f"{name}.json")]
        crash = ["--crash-at", repr(kills[name])] if name in kills else []
        children.append(Child(name, argv + crash, True, restart_argv=argv))
    listeners: list[str] = []

    def listener(name: str, argv: list[str]) -> None:
        at = kills.get(name)
        k = None if at is None else max(0, math.ceil(at / sc.dt - 1e-9))
        children.append(Child(name, argv, False, restart_argv=argv, kill_at_k=k))
        listeners.append(name)

    if not args.no_logger and _module_exists(NODES["logger"].module):
        fox = [] if args.foxglove_hz is None else ["--foxglove-hz", str(args.foxglove_hz)]
        listener("logger", [*py, NODES["logger"].module, "--scenario", sc.path, "--out", str(out), *fox, *bus_args])
    viewer = args.viewer or _default_viewer()
    if viewer != "none" and _module_exists(NODES["viewer"].module):
        ports = ["--web-port", str(args.web_port), "--grpc-port", str(args.grpc_port),
                 "--spawn-port", str(args.grpc_port)]
        listener("viewer", [*py, NODES["viewer"].module, "--scenario", sc.path, "--viewer", viewer,
                            "--out", str(out), *ports, *bus_args])
    if args.clock == "lockstep":
        clock = [*py, NODES["clock"].module, *common, *bus_args, "--wait-for", ",".join([LAUNCHER, *listeners]),
                 "--alive-timeout", repr(args.alive_timeout), "--stats", str(stats / "clock.json")]
        if args.speed is not None:
            clock += ["--speed", repr(args.speed)]
        if args.restart == "on-failure":
            clock += ["--rejoin-timeout", repr(REJOIN_TIMEOUT_S)]
        children.append(Child("clock", clock, True))
    return children


# --------------------------------------------------------------------------------------------
# the run
# --------------------------------------------------------------------------------------------

class RunFailedError(Exception):
    """A service died or never came alive; the message names it."""


class StateStream:
    """The run's metrics from the states as they come, in bounded memory (a day-long run holds no state per
    tick): a tick goes into the accumulator, in tick order (the digest hashes in order), once both ships'
    states of it are in; it is given up as lost once it is ``horizon`` ticks behind the newest state, older
    than any state the reader still accepts (``reject_older_than_s`` by its own clock, which is at most a
    tick behind the newest state). Pending are at most that many ticks."""

    def __init__(self, sc: Any) -> None:
        from shipsync.engine.metrics import MetricsAccumulator

        self.sc, self.dt = sc, sc.dt
        self.acc = MetricsAccumulator(sc)
        self.horizon = math.ceil(sc.watchdog.reject_older_than_s / sc.dt) + 2
        self.pending: dict[int, dict[str, ShipState]] = {}
        self.next_k = 0    # the first tick not yet added nor given up
        self.newest = -1
        self.added = 0

    def add(self, st: ShipState) -> int:
        """A state the reader accepted (the newest for its tick wins, as before); returns its tick."""
        k = round(st.stamp / self.dt)
        if k >= self.next_k:
            self.pending.setdefault(k, {})[st.ship] = st
            self.newest = max(self.newest, k)
            self._flush(self.newest - self.horizon)
        return k

    def _flush(self, give_up_to: float) -> None:
        while self.pending or self.next_k <= give_up_to:
            both = self.pending.get(self.next_k)
            if both is not None and len(both) == 2:
                self.acc.add(self.next_k, both["main"], both["supply"])
                self.added += 1
            elif self.next_k > give_up_to:
                return  # may still complete
            self.pending.pop(self.next_k, None)
            self.next_k += 1

    def result(self, est: Estimate | None, wall_s: float, breakaways: list[Any]) -> tuple[dict[str, Any], int]:
        """Everything pending added; the metrics and the ticks without both states."""
        self._flush(max(self.pending, default=-1))
        acc = self.acc
        acc.add_verdicts(None, None)  # the run reports breakaway_ordered_at_s, as shipsync sim does
        for m in sorted(breakaways, key=lambda m: m.stamp):  # the first one, by the controller or the monitor
            acc.add_verdicts(m if m.KIND == "Mode" else None, m if m.KIND == "Safety" else None)
        if est is not None:
            acc.add_estimate(est)
        return acc.result(wall_s), self.sc.steps + 1 - self.added


def _bus_stats(out: Path, children: list[Child]) -> dict[str, Any]:
    stats: dict[str, Any] = {}
    for c in children:
        p = out / "stats" / f"{c.name}.json"
        if p.is_file():
            with contextlib.suppress(ValueError, OSError):
                stats[c.name] = json.loads(p.read_text(encoding="utf-8"))
    return stats


def run(args: argparse.Namespace) -> int:
    from shipsync.config.scenario import load_scenario

    if args.duration is not None and not args.duration > 0:
        raise UserError(f"--duration {args.duration}: must be a positive number of seconds")
    if args.speed is not None and not args.speed > 0:
        raise UserError(f"--speed {args.speed}: must be > 0")
    if args.keep_cpus_awake and args.clock != "realtime":
        raise UserError("--keep-cpus-awake is for --clock realtime (lockstep keeps the CPUs busy anyway)")
    sc = load_scenario(args.scenario).with_overrides(duration_s=args.duration, seed=args.seed, nodes=args.node)
    for name, use in check_nodes(sc).items():
        print(f"shipsync up: {name} runs {use}", file=sys.stderr)
    run_id = args.run_id or f"{sc.name}-{secrets.token_hex(3)}"
    if args.run_id is None and run_id == DEFAULT_RUN_ID:  # pragma: no cover - a scenario named so
        run_id += "-up"
    args.run_id = run_id
    out = args.out
    web = _viewer_ports(args)  # a port in use is an error before anything starts or moves
    from shipsync.log.outputs import set_aside_previous_run

    # a re-used folder never mixes two runs: the earlier one goes to DIR/previous/RUN_ID
    set_aside_previous_run(out, say=lambda line: print(f"shipsync up: {line}", file=sys.stderr))
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"--out {out}: cannot create the folder: {exc.strerror or exc}") from None
    secured = _secured(args, run_id)
    mine, kid_args = _buses(bus_options(args, service=LAUNCHER), secured)
    byte_compile()
    launcher = Launcher(args, sc, run_id, out)
    launcher.children = _plan(args, sc, out, kid_args)
    stop = StopFlag()
    env = dict(os.environ, PYTHONUNBUFFERED="1", **{ENV_PARENT: str(os.getpid())})
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        env.setdefault(var, "1")
    if secured is not None:
        secured.child_env(env)
    launcher.env = env
    code = 0
    awake = keep_cpus_awake(env) if args.keep_cpus_awake else []
    if awake:
        launcher.say(f"keeping {len(awake)} CPUs awake (shipsync.services.awake, SCHED_IDLE)")
    # the router outlives the children and the launcher's own session (entered first, left last)
    with _view_kept(launcher, web, stop), secured or contextlib.nullcontext(), _stopped_after(launcher, awake), \
            stop_on_signals(stop), open_session(mine) as session:
        events: queue.SimpleQueue[Any] = queue.SimpleQueue()
        from shipsync.engine.validate import validator_for  # what is not a real state or estimate is not measured

        # queued with their arrival time: the reader judges stamps by its own clock (BystanderClock)
        reader = Reader(session, run_id, ("state/main", "state/supply", "est", "mode", "safety", TICK),
                        validator=validator_for(sc),
                        handler=lambda suffix, sample: events.put((suffix, sample, time.time_ns())))
        own = BystanderClock(sc.dt, lockstep=args.clock == "lockstep", speed=args.speed or 1.0)
        alive = AliveWatcher(session, run_id)
        from shipsync.runtime.resume import StateCache

        resume = StateCache(session, run_id, sc.dt)  # where a restarted plant finds its ship's last state
        token = declare_alive(session, run_id, LAUNCHER)
        launcher.say(f"run {run_id}: {sc.name}, {args.clock}, {sc.duration_s:g} s, "
                     f"{len(launcher.children)} processes, output {out}")
        launcher.say(f"bus {secured.endpoint}: per-service login and access control" if secured is not None
                     else f"bus through {', '.join(args.connect)}: that router's login and access control"
                     if args.mode == "client" else "bus: open (--insecure): no login, no access control")
        for c in launcher.children:
            launcher.start(c, env)
        for c in launcher.children:
            assert c.thread is not None
            c.thread.start()
        states = StateStream(sc)
        last_est: Estimate | None = None
        breakaways: list[Any] = []  # BREAKAWAY modes and verdicts seen (the first is the run's)
        first_step_s: float | None = None
        alive_s: float | None = None
        run_start = time.monotonic()
        announcer: threading.Thread | None = None
        try:
            _wait_alive(launcher, alive, stop, args.alive_timeout)
            if stop:
                raise KeyboardInterrupt
            alive_s = time.monotonic() - launcher.t0
            launcher.say(f"all {len(launcher.children)} services alive after {alive_s:.2f} s")
            prepare(reader.kinds)  # while the run settles, not on the first state
            run_start = time.monotonic()
            if args.clock == "realtime":
                # the launcher stands in for the clock here, so it signs as the clock; on a thread, so
                # that the first states are timed (and a death noticed) while the announcement repeats
                announcer = threading.Thread(target=_announce, args=(session, run_id, sc.dt, stop),
                                             name="announce-start", daemon=True)
                announcer.start()
            finished_at: float | None = None
            while True:
                # a launcher that lags behind the states (on a busy machine the queue never runs dry)
                # must still see a signal and a death in time
                for suffix, sample, arrival_ns in drain(events, CHECK_S):
                    r = _read(reader, own, suffix, sample, arrival_ns)
                    msg = r.msg
                    if msg is None or suffix == TICK:
                        continue
                    if suffix == "est":
                        if last_est is None or msg.stamp >= last_est.stamp:
                            last_est = msg
                        continue
                    if suffix in ("mode", "safety"):
                        if getattr(msg, "mode", getattr(msg, "verdict", None)) == ModeKind.BREAKAWAY:
                            breakaways.append(msg)
                        continue
                    if first_step_s is None:
                        first_step_s = time.monotonic() - launcher.t0
                    k_msg = states.add(msg)
                    resume.add(msg)
                    _kill_listeners(launcher, k_msg)
                if stop:
                    raise KeyboardInterrupt
                _check_deaths(launcher)
                done = [c for c in launcher.children if c.stepped and c.poll() == 0]
                if len(done) == sum(1 for c in launcher.children if c.stepped):
                    break
                if done and finished_at is None:
                    finished_at = time.monotonic()
                if finished_at is not None and time.monotonic() - finished_at > 10.0:
                    late = [c.name for c in launcher.children if c.stepped and c.poll() is None]
                    raise RunFailedError(f"{', '.join(late)} did not finish within 10 s of the others")
            wall = time.monotonic() - run_start
            time.sleep(0.1)  # the last states in flight
            while True:
                try:
                    suffix, sample, arrival_ns = events.get_nowait()
                except queue.Empty:
                    break
                r = _read(reader, own, suffix, sample, arrival_ns)
                if r.msg is not None and suffix != TICK:
                    if suffix == "est":
                        last_est = r.msg
                    elif suffix in ("mode", "safety"):
                        if getattr(r.msg, "mode", getattr(r.msg, "verdict", None)) == ModeKind.BREAKAWAY:
                            breakaways.append(r.msg)
                    else:
                        states.add(r.msg)
            metrics, lost = states.result(last_est, wall, breakaways)
            from shipsync.engine.metrics import write_metrics

            write_metrics(out / "metrics.json", metrics)
            launcher.say(f"finished in {wall:.2f} s: final error {metrics['final_error_xy_m']:.3f} m, "
                         f"digest {metrics['state_digest'][:16]}…"
                         + (f"; {lost} ticks without both states" if lost else ""))
        except RunFailedError as exc:
            launcher.say(f"error: {exc}")
            code = 1
        except KeyboardInterrupt:
            launcher.say(f"stopping ({'signal ' + signal.Signals(stop.signum).name if stop.signum else 'interrupted'})")
            code = 128 + (stop.signum or signal.SIGINT)
        finally:
            if announcer is not None:
                announcer.join(timeout=1.0)  # ends by itself a moment after tick 0
            for problem in launcher.shutdown():
                launcher.say(f"error: {problem}")
                code = code or 1
            token.undeclare()
            resume.close()
            alive.close()
            reader.close()
            bus = {"run_id": run_id, "clock": args.clock, "alive_s": alive_s, "first_step_s": first_step_s,
                   "awake_pids": [c.proc.pid for c in awake if c.proc is not None],
                   "services": _bus_stats(out, launcher.children),
                   "exit": {c.name: c.exit_code for c in launcher.children}}
            (out / "bus.json").write_text(json.dumps(bus, indent=1) + "\n", encoding="utf-8")
            if code == 0:
                code = _judge(launcher, args, sc, bus["services"])
    return code


def _judge(launcher: Launcher, args: argparse.Namespace, sc: Any, stats: dict[str, Any]) -> int:
    """:data:`EXIT_DEGRADED` (with a warning per cause) when a finished run overran or rejected messages."""
    from shipsync.engine.faults import scenario_faults

    code = 0
    if args.clock == "realtime":
        for name, s in sorted(stats.items()):
            steps, overruns = s.get("steps") or 0, s.get("overruns") or 0
            if steps and overruns / steps > args.max_overruns:
                launcher.say(f"warning: {name} overran {overruns} of {steps} steps "
                             f"({100 * overruns / steps:.1f} % > {100 * args.max_overruns:g} %): the machine did "
                             "not keep real time" + ("" if args.allow_overruns else
                                                     "; --allow-overruns to accept, or run --clock lockstep"))
                code = code if args.allow_overruns else EXIT_DEGRADED
    if not (args.fault or args.kill or scenario_faults(sc)):  # nothing injected: nothing should be rejected
        for name, s in sorted(stats.items()):
            if s.get("rejected"):
                launcher.say(f"warning: {name} rejected {s['rejected']} messages in a run without faults "
                             f"(last: {s.get('last_reject') or '?'})")
                code = EXIT_DEGRADED
    if code:
        launcher.say(f"exit {code}: the run finished but is not to be trusted as is (see the warnings)")
    return code


def _viewer_ports(args: argparse.Namespace) -> bool:
    """Resolve ``--viewer``; UserError when a port it needs is in use. True when the launcher is to serve
    the web viewer itself."""
    args.viewer = args.viewer or _default_viewer()
    if args.viewer not in ("web", "spawn") or not _module_exists(NODES["viewer"].module):
        return False
    from shipsync.viewer.rr_out import ViewerError, check_ports

    try:
        if args.viewer == "web":
            check_ports({"--web-port": args.web_port, "--grpc-port": args.grpc_port})
    except ViewerError as exc:
        raise UserError(str(exc)) from None
    return args.viewer == "web"


@contextlib.contextmanager
def _view_kept(launcher: Launcher, web: bool, stop: StopFlag) -> Iterator[None]:
    """At the end: compact ``DIR/run.rrd`` (:func:`shipsync.viewer.rr_out.optimize_rrd`).
    Web: serve the web viewer from the launcher (started before any service; the bridge streams to it),
    and once the run is over keep serving it until Ctrl-C; an interrupted run stops
    it at once. Spawn: the native viewer is its own window; say so."""
    sink = None
    if web:
        from shipsync.viewer.rr_out import ViewerError, serve_web

        try:
            sink = serve_web(launcher.args.web_port, launcher.args.grpc_port)
        except ViewerError as exc:
            raise UserError(f"--viewer web: {exc}") from None
        for c in launcher.children:
            if c.name == "viewer":
                c.argv += ["--connect-grpc", sink.grpc_url or ""]
        launcher.say(f"web viewer: {sink.url}")
    try:
        yield
        rrd = launcher.out / "run.rrd"
        if rrd.is_file():  # the bridge has finished writing it
            from shipsync.viewer.rr_out import optimize_rrd

            launcher.say(f"{rrd}: {optimize_rrd(rrd)}")
        if sink is not None and not stop:
            launcher.say(f"the run is over; the web viewer keeps showing it at {sink.url} ({rrd} is written); "
                         "Ctrl-C to stop")
            kept = StopFlag()
            with stop_on_signals(kept):
                while not kept.wait(0.5) and sink.server is not None and sink.server.poll() is None:
                    pass
        elif launcher.args.viewer == "spawn" and not stop:
            launcher.say(f"the run is over; the native viewer keeps showing it until you close it ({rrd} is written)")
    finally:
        if sink is not None:
            sink.close()


def keep_cpus_awake(env: dict[str, str]) -> list[Child]:
    """One :mod:`shipsync.services.awake` process per CPU this process may run on (no log, no liveliness)."""
    kids = []
    for cpu in sorted(os.sched_getaffinity(0)):
        argv = [*module_argv("shipsync.services.awake"), "--cpu", str(cpu)]
        kids.append(Child(f"awake-{cpu}", argv, False, proc=subprocess.Popen(
            argv, env=env, stdin=subprocess.DEVNULL, text=True, process_group=0)))
    return kids


@contextlib.contextmanager
def _stopped_after(launcher: Launcher, group: list[Child]) -> Iterator[None]:
    """Stop ``group`` by pid (SIGTERM, then SIGKILL) however the block ends."""
    try:
        yield
    finally:
        launcher.stop_children(group, signal.SIGTERM, 2.0)
        launcher.stop_children(group, signal.SIGKILL, 2.0)


def _announce(session: Any, run_id: str, dt: float, stop: StopFlag) -> None:
    """Real time: announce the start (repeatedly, see :func:`shipsync.runtime.lockstep.start_realtime`)."""
    from shipsync.runtime.lockstep import ClockOptions, start_realtime

    writer = Writer(session, run_id)
    try:
        start_realtime(writer, ClockOptions(last_tick=0, dt=dt), stop)
    finally:
        writer.close()


def _read(reader: Reader, own: BystanderClock, suffix: str, sample: Any, arrival_ns: int) -> Any:
    """Decode a queued sample and validate it by the launcher's own clock (a tick, by its header: it is the
    clock; once accepted it moves lockstep's clock on)."""
    r = reader.decode(suffix, sample, validate=False)
    if suffix == TICK:
        r = reader.screen(r, None)
        if r.msg is not None:
            own.saw_tick(r.msg)
        return r
    return reader.screen(r, own.now_s(r, arrival_ns))


def drain(events: queue.SimpleQueue[Any], budget_s: float) -> Iterator[Any]:
    """The queued events, as they come, for at most ``budget_s`` (less when the queue runs dry)."""
    until = time.monotonic() + budget_s
    while (left := until - time.monotonic()) > 0:
        try:
            yield events.get(timeout=left)
        except queue.Empty:
            return


def _kill_listeners(launcher: Launcher, k: int) -> None:
    """``--kill logger@T``: a listener steps no ticks, so the launcher kills it (by pid) on the first state
    it sees of tick ``ceil(T/dt)`` or later."""
    for c in launcher.children:
        if c.kill_at_k is not None and k >= c.kill_at_k and c.proc is not None and c.poll() is None:
            c.kill_at_k = None
            launcher.say(f"killing {c.name} at tick {k} as asked (--kill)")
            with contextlib.suppress(ProcessLookupError):
                c.proc.send_signal(signal.SIGKILL)


def _check_deaths(launcher: Launcher, *, running: bool = True) -> None:
    for c in launcher.children:
        code = c.poll()
        if code is not None and code != 0 and not c.stopping and not c.lost:
            restartable = c.name in _MODULES or c.name in LISTENERS
            if (launcher.args.restart == "on-failure" and restartable and c.restarts < MAX_RESTARTS
                    and launcher.env is not None):
                what = f"; it records into run-{c.restarts + 1}.mcap" if c.name == "logger" else ""
                launcher.say(f"{c.name} died ({_describe(code)}); restarting it "
                             f"({c.restarts + 1} of at most {MAX_RESTARTS}){what}")
                launcher.restart(c, launcher.env)
                continue
            if c.name in LISTENERS and running:
                # a listener only observes: the run goes on without it, and the launcher exits 1 at the end
                c.lost = True
                why = ("--restart no" if launcher.args.restart == "no" else f"restarted {c.restarts} times already")
                launcher.say(f"warning: {c.name} died ({_describe(code)}) and is not restarted ({why}): the run "
                             f"goes on without it" + (f"; the recording ends in {_segment_name(c)}"
                                                      if c.name == "logger" else ""))
                continue
            raise RunFailedError(f"{c.name} died ({_describe(code)}) {time.monotonic() - launcher.t0:.1f} s "
                            f"after launch; see {launcher.out / 'logs' / (c.name + '.log')}")


def _wait_alive(launcher: Launcher, alive: AliveWatcher, stop: StopFlag, timeout: float) -> None:
    """Until every child holds its liveliness token (one that already finished counts as alive)."""
    want = [c.name for c in launcher.children]
    deadline = time.monotonic() + timeout
    while True:
        _check_deaths(launcher, running=False)  # a listener that cannot start fails the run
        missing = sorted(set(want) - alive.snapshot() - {c.name for c in launcher.children if c.poll() == 0})
        if not missing or stop:
            return
        if time.monotonic() > deadline:
            raise RunFailedError(f"not alive after {timeout:g} s: {', '.join(missing)}")
        alive.wait_for(want, 0.05)
