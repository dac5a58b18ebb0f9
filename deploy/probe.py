"""Check a deployment's bus from any host: connect to the router as a user, then publish or listen.

    python deploy/probe.py sub --connect tcp/ROUTER:7447 --user logger --password-file F \\
        --key 'shipsync/fleet/**' --duration 5
    python deploy/probe.py pub --connect tcp/ROUTER:7447 --user controller --password-file F \\
        --key shipsync/fleet/cmd/supply --rate 10 --count 20

``sub`` prints ``ready`` once subscribed, ``pub`` prints ``ready`` once connected; both end with one
JSON line: ``{"sent": n}`` or ``{"received": n, "keys": {...}, "arrivals": [[wall_s, seq], ...]}``.
A publisher's payload is ``{"seq": i, "t": wall_s}``. Credentials may also come from the environment
(``SHIPSYNC_ZENOH_USER``, ``SHIPSYNC_ZENOH_PASSWORD_FILE``), as for the services. Exit 0 on success, 1 when
the router refuses the connection, 2 on bad arguments. SIGTERM/SIGINT end a run early (summary still
printed).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
import time
from pathlib import Path
from types import FrameType
from typing import Any


def client_config(connect: list[str], user: str | None, password_file: Path | None) -> Any:
    """Client-mode ``zenoh.Config``: explicit endpoints, no multicast scouting, optional user/password."""
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if user:
        if password_file is None:
            raise ValueError(f"user {user!r} given without a password file")
        password = password_file.read_text(encoding="utf-8").strip()
        conf.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    return conf


def _run_sub(session: Any, args: argparse.Namespace, stop: threading.Event) -> dict[str, Any]:
    lock = threading.Lock()
    arrivals: list[list[float]] = []
    keys: dict[str, int] = {}

    def on_sample(sample: Any) -> None:
        now = time.time()
        try:
            seq = float(json.loads(sample.payload.to_bytes())["seq"])
        except (ValueError, KeyError, TypeError):
            seq = -1.0  # not a probe payload: counted, not sequenced
        with lock:
            arrivals.append([now, seq])
            k = str(sample.key_expr)
            keys[k] = keys.get(k, 0) + 1

    sub = session.declare_subscriber(args.key, on_sample)
    print("ready", flush=True)
    stop.wait(args.duration)
    sub.undeclare()
    with lock:
        return {"received": len(arrivals), "keys": dict(keys), "arrivals": list(arrivals)}


def _run_pub(session: Any, args: argparse.Namespace, stop: threading.Event) -> dict[str, Any]:
    pub = session.declare_publisher(args.key)
    print("ready", flush=True)
    period = 1.0 / args.rate
    start = time.monotonic()
    sent = 0
    while (args.count is None or sent < args.count) and not stop.is_set():
        if args.duration is not None and time.monotonic() - start >= args.duration:
            break
        pub.put(json.dumps({"seq": sent, "t": time.time()}))
        sent += 1
        stop.wait(max(0.0, start + sent * period - time.monotonic()))  # absolute deadlines, no drift
    pub.undeclare()
    return {"sent": sent}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("action", choices=["pub", "sub"])
    parser.add_argument("--connect", action="append", required=True, metavar="ENDPOINT")
    parser.add_argument("--user", default=os.environ.get("SHIPSYNC_ZENOH_USER"))
    parser.add_argument("--password-file", type=Path,
                        default=os.environ.get("SHIPSYNC_ZENOH_PASSWORD_FILE") or None)
    parser.add_argument("--key", required=True, help="key expression to publish on / subscribe to")
    parser.add_argument("--rate", type=float, default=10.0, help="pub: puts per second")
    parser.add_argument("--count", type=int, help="pub: number of puts (default: until --duration/signal)")
    parser.add_argument("--duration", type=float, help="seconds to run (sub default: until signal)")
    args = parser.parse_args(argv)
    if args.rate <= 0:
        parser.error("--rate must be > 0")

    import zenoh

    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        conf = client_config(args.connect, args.user, args.password_file)
    except (ValueError, OSError) as exc:
        print(f"probe: error: {exc}", file=sys.stderr)
        return 2
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as exc:
        print(f"probe: refused: {' '.join(args.connect)} as {args.user or '(no user)'}: {exc}",
              file=sys.stderr)
        return 1
    with session:
        summary = (_run_sub if args.action == "sub" else _run_pub)(session, args, stop)
    print(json.dumps(summary), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
