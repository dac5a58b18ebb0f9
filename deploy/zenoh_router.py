"""Run a Zenoh router from Python with a router configuration file (where neither Docker nor zenohd is at hand).

It opens a session in router mode from exactly the file ``zenohd -c FILE`` would read (by default
``deploy/router.json5``, the one docker-compose mounts), optionally overriding the listen endpoints and
the path of the password dictionary, prints ``ready <zid>`` once it listens and runs until SIGTERM or
SIGINT, then closes the session and exits 0.

    python deploy/zenoh_router.py [-c deploy/router.json5] [--listen tcp/127.0.0.1:7447 ...]
                                  [--dictionary deploy/secrets/zenoh_users]
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from pathlib import Path
from types import FrameType
from typing import Any

DEFAULT_CONFIG = Path(__file__).resolve().parent / "router.json5"


def router_config(config: Path, listen: list[str] | None = None, dictionary: Path | None = None) -> Any:
    """``zenoh.Config`` of the file with the given overrides (the rest of the file is used as is)."""
    import zenoh

    conf = zenoh.Config.from_file(str(config))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    if dictionary is not None:
        if not dictionary.is_file():
            raise FileNotFoundError(f"password dictionary {dictionary} does not exist")
        conf.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(dictionary)))
    return conf


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("-c", "--config", type=Path, default=DEFAULT_CONFIG, help="router json5 file")
    parser.add_argument("--listen", action="append", metavar="ENDPOINT",
                        help="listen endpoint, replaces the file's (repeatable)")
    parser.add_argument("--dictionary", type=Path, help="user:password file, replaces the file's path")
    args = parser.parse_args(argv)

    import zenoh

    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        conf = router_config(args.config, args.listen, args.dictionary)
        session = zenoh.open(conf)
    except (zenoh.ZError, OSError) as exc:
        print(f"zenoh_router: error: {args.config}: {exc}", file=sys.stderr)
        return 2
    with session:
        print(f"ready {session.zid()}", flush=True)
        stop.wait()
    return 0


if __name__ == "__main__":
    sys.exit(main())
