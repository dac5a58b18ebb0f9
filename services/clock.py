"""Clock: the lockstep master (and, with ``--clock realtime``, the start master of a real-time run).

Lockstep: waits until every stepped service and every ``--wait-for`` listener holds its liveliness token,
then publishes ``clock/tick`` (``Tick k`` with the ``(key, seq)`` acknowledged for tick ``k-1``) and
advances when every stepped service acknowledged on ``clock/ack/{service}``; ends with ``Tick(stop)``.
Subscribes ``clock/ack/*`` and the liveliness of ``alive/*``; publishes ``clock/tick``,
``health/clock`` (``latency`` fields = tick round time) and the liveliness token ``alive/clock``.

Real time: waits for the same services, announces the run's epoch on ``clock/tick`` and stays until
the run's end.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any

from shipsync.config.cliargs import add_node_argument, nonneg
from shipsync.errors import UserError
from shipsync.nodes.graph import SERVICES, STEPPED
from shipsync.runtime.bus import add_bus_arguments, bus_options, one_receive_thread
from shipsync.runtime.lockstep import Clock, ClockOptions, default_log
from shipsync.runtime.service import (
    CLOCKS,
    LockstepError,
    Samples,
    StopFlag,
    exit_with_parent,
    percentile,
    service_parser,
)


def _names(text: str) -> tuple[str, ...]:
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    for n in names:
        if not n or any(c in n for c in "/*$?#"):
            raise argparse.ArgumentTypeError(f"service name {n!r} is not valid in a key")
    return names




def _inputs_of(sc: Any, stepped: tuple[str, ...]) -> frozenset[str]:
    """The keys the stepped services read: only puts on those need to be waited for."""
    from shipsync.nodes.registry import build_node

    return frozenset(i for s in stepped for i in build_node(s, sc).inputs)


def main(args: argparse.Namespace) -> int:
    from shipsync.config.scenario import load_scenario

    exit_with_parent()
    try:
        sc = load_scenario(args.scenario).with_overrides(duration_s=args.duration, nodes=args.node)
        unknown = [s for s in args.stepped if s not in STEPPED]
        if unknown:
            raise UserError(f"--stepped: unknown service {', '.join(unknown)} (known: {', '.join(STEPPED)})")
        opts = ClockOptions(
            last_tick=sc.steps, dt=sc.dt, stepped=args.stepped, wait_for=args.wait_for,
            alive_timeout_s=args.alive_timeout, ack_timeout_s=args.ack_timeout,
            max_speed=0.0 if args.clock == "lockstep" and args.speed is None else (args.speed or 1.0),
            health_every=max(1, round(sc.tick_hz / sc.health_hz)),
            relevant=_inputs_of(sc, args.stepped) if args.clock == "lockstep" else None,
            rejoin_timeout_s=args.rejoin_timeout,
        )
        one_receive_thread()  # before its session opens
        stop = StopFlag()
        bus = bus_options(args, service="clock")
        keeper = None
        if args.keep_states:  # where no shipsync up is, the clock keeps the states restarted plants resume from
            from shipsync.engine.validate import validator_for
            from shipsync.runtime.resume import StateKeeper

            run_id = bus.run_id

            def keeper(session: Any) -> StateKeeper:
                return StateKeeper(session, run_id, sc.dt, validator_for(sc))

        clock = Clock(bus, opts, stop, default_log, keeper=keeper)
        lockstep = args.clock == "lockstep"
        t0 = time.monotonic()
        code = clock.run_lockstep() if lockstep else clock.run_realtime(sc.duration_s, opts.max_speed)
        if args.stats:
            _write_stats(args.stats, clock.periods_ms, time.monotonic() - t0)
        return 128 + stop.signum if code == 0 and stop.signum is not None else code
    except UserError as exc:
        print(f"shipsync-clock: error: {exc}", file=sys.stderr)
        return 2
    except LockstepError as exc:
        print(f"shipsync-clock: error: {exc}", file=sys.stderr)
        return 1


def _write_stats(path: str, periods_ms: Samples, wall_s: float) -> None:
    p, n = periods_ms.sorted(), len(periods_ms)
    stats = {"service": "clock", "ticks": n, "wall_s": wall_s,
             "tick_p50_ms": percentile(p, 50), "tick_p99_ms": percentile(p, 99),
             "tick_max_ms": periods_ms.max, "tick_mean_ms": periods_ms.total / n if n else 0.0}
    with open(path, "w", encoding="utf-8") as f:
        json.dump(stats, f, indent=1)


def cli(argv: list[str] | None = None) -> int:
    parser = service_parser(__doc__, "shipsync-clock")
    parser.add_argument("--scenario", default="paper", metavar="PATH",
                        help="scenario file: tick rate and duration (default: paper)")
    parser.add_argument("--clock", choices=CLOCKS, default="lockstep", help="default lockstep")
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help="sim seconds (default: the scenario's duration_s)")
    add_node_argument(parser)  # a chosen node may read other keys: the clock waits for puts on those
    parser.add_argument("--speed", type=nonneg(finite=False), default=None, metavar="X",
                        help="lockstep: at most X sim seconds per wall second (default: as fast as it "
                             "goes); real time: the time scale (default 1)")
    parser.add_argument("--wait-for", type=_names, default=(), metavar="A,B",
                        help=f"listeners to wait for before tick 0, e.g. logger,viewer (known: "
                             f"{', '.join(s for s in SERVICES if s not in STEPPED)})")
    parser.add_argument("--stepped", type=_names, default=STEPPED, metavar="A,B",
                        help="the services that step and acknowledge (default: all seven)")
    parser.add_argument("--alive-timeout", type=nonneg(finite=False), default=60.0, metavar="S",
                        help="longest wait for everyone to be alive (default 60)")
    parser.add_argument("--ack-timeout", type=nonneg(finite=False), default=30.0, metavar="S",
                        help="longest wait for one tick's acknowledgements (default 30)")
    parser.add_argument("--rejoin-timeout", type=nonneg(finite=False), default=0.0, metavar="S",
                        help="a stepped service that goes away may rejoin (a restart) within S s; the "
                             "clock waits and puts its tick again (default 0: its loss ends the run)")
    parser.add_argument("--keep-states", action="store_true",
                        help="keep the ships' last states and serve them to a restarted plant, which resumes "
                             "from its ship's last state (shipsync up's launcher does this; compose's clock)")
    parser.add_argument("--stats", default=None, metavar="FILE",
                        help="write the tick period statistics to FILE as JSON at exit")
    add_bus_arguments(parser)
    args = parser.parse_args(argv)
    if args.duration is not None and not args.duration > 0:
        parser.error("--duration must be > 0")
    return main(args)


if __name__ == "__main__":
    sys.exit(cli())
