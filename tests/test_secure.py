"""Secured local runs (shipsync.runtime.secure): per-run credentials, the graph's access control, and a
foreign process that tries to command the supply ship during ``shipsync up``.

The forger is this file run as a script (``--forge``): a plain Zenoh client with no credentials that
connects to the run's endpoint and, once in, puts well-formed ``cmd/supply`` commands signed
``source="forger"`` as fast as 500 Hz. Against a default (secured) run it must never get in, the
recording must hold no command of its and the digest must equal ``shipsync sim``; against the same run
with ``--insecure`` it must get through (the control that shows the test can fail).
"""

from __future__ import annotations

import argparse
import json
import os
import stat
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from shipsync.nodes import graph
from shipsync.runtime.bus import HEADER, BusError, open_session
from shipsync.runtime.secure import DICTIONARY, SecureRun, grants
from shipsync.wire import contract

REPO = Path(__file__).resolve().parents[1]
PY = sys.executable
PAPER = str(REPO / "shared" / "scenarios" / "paper.toml")
CMD = contract.CMD.format(ship="supply")
FORGER = "forger"


def _wait_until(pred: Callable[[], bool], timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return
        time.sleep(0.01)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


class Inbox:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.items: list[tuple[str, bytes]] = []

    def __call__(self, sample: Any) -> None:
        with self.lock:
            self.items.append((str(sample.key_expr), sample.payload.to_bytes()))

    def count(self, key: str | None = None, payload: bytes | None = None) -> int:
        with self.lock:
            return sum(1 for k, p in self.items if (key is None or k == key) and (payload is None or p == payload))


# --------------------------------------------------------------------------------------------
# the embedded router on its own: credentials and access control
# --------------------------------------------------------------------------------------------

def _every_key() -> list[str]:
    keys = {s for n in graph.GRAPH for s in n.outputs}
    keys |= {contract.HEALTH.format(service=s) for s in graph.SERVICES}
    keys |= {f"{contract.FAULTS}/{s}" for s in graph.SERVICES}
    keys |= {contract.ACK.format(service=s) for s in graph.SERVICES}
    return sorted(keys)


@pytest.mark.timeout(60)
def test_each_user_may_put_exactly_its_graph_keys() -> None:
    run = f"acl{os.getpid()}"
    allowed = grants(extra={"launcher": (contract.TICK,)})
    keys = _every_key()
    inbox = Inbox()
    with SecureRun(run, allowed) as sr, open_session(sr.client("logger")) as logger, \
            open_session(sr.client("controller")) as ctl:
        sub = logger.declare_subscriber(contract.key(run, "**"), inbox)
        mode = contract.key(run, contract.MODE)
        _wait_until(lambda: (ctl.put(mode, b"sync"), inbox.count(mode, b"sync") > 0)[1], 5, "route")
        for user in allowed:
            with open_session(sr.client(user)) as s:
                for suffix in keys:
                    s.put(contract.key(run, suffix), f"by {user}".encode())
                marker = f"done {user}".encode()  # sent after the user's puts, so they had their chance
                ctl.put(mode, marker)
                _wait_until(lambda m=marker: inbox.count(mode, m) == 1, 5, f"marker after {user}")
                time.sleep(0.05)
        sub.undeclare()
    root = contract.key(run, "")
    for user in allowed:
        got = {k[len(root):] for k, p in inbox.items if p == f"by {user}".encode()}
        want = {s for s in allowed[user] if not s.startswith("alive/")}
        assert got == want, user
    # what the graph says, spelt out once for the command keys
    assert {u for u, s in allowed.items() if CMD in s} == {"controller"}
    assert {u for u, s in allowed.items() if contract.TICK in s} == {"clock", "launcher"}


def test_the_deployment_router_grants_what_the_graph_does() -> None:
    """deploy/router.json5 is written out by hand for zenohd; a local run derives the same rules from the
    graph. They must not drift apart."""
    import zenoh

    conf = zenoh.Config.from_file(str(REPO / "deploy" / "router.json5"))
    rules = {r["id"]: r for r in json.loads(conf.get_json("access_control"))["rules"]}
    for user, suffixes in grants(extra={"launcher": (contract.TICK,)}).items():
        assert set(rules[f"write-{user}"]["key_exprs"]) == {f"shipsync/*/{s}" for s in suffixes}, user


@pytest.mark.timeout(30)
def test_credentials_are_private_fresh_and_removed_at_the_end() -> None:
    import zenoh

    allowed = grants()
    with SecureRun("creds", allowed) as a, SecureRun("creds", allowed) as b:
        for sr in (a, b):
            assert stat.S_IMODE(sr.dir.stat().st_mode) == 0o700
            for f in sr.dir.iterdir():
                assert stat.S_IMODE(f.stat().st_mode) == 0o600, f
            assert sorted(p.name for p in sr.dir.iterdir()) == sorted([*allowed, DICTIONARY])
        pw = {u: a.password_file(u).read_text(encoding="utf-8") for u in allowed}
        assert len(set(pw.values())) == len(pw)  # one per service
        assert all(pw[u] != b.password_file(u).read_text(encoding="utf-8") for u in allowed)  # per run
        # no credentials, or another run's: refused at the handshake
        with pytest.raises(zenoh.ZError):
            zenoh.open(zenoh.Config.from_json5(json.dumps({"mode": "client", "connect": {"endpoints": [a.endpoint]}})))
        wrong = b.client("controller")
        with pytest.raises(BusError, match="cannot open the bus"):
            open_session(type(wrong)(run_id="creds", mode="client", connect=(a.endpoint,), user="controller",
                                     password_file=wrong.password_file)).close()
        with open_session(a.client("controller")) as s:
            assert len(list(s.info.routers_zid())) == 1
        dirs = (a.dir, b.dir)
    assert not any(d.exists() for d in dirs)


# --------------------------------------------------------------------------------------------
# shipsync up against a forger
# --------------------------------------------------------------------------------------------

def forge(endpoint: str, run_id: str, seconds: float, out: Path) -> int:
    """The forger: no credentials; retries the connection until ``seconds`` are up or SIGTERM, then
    writes ``{"refused": n, "puts": n}`` to ``out``."""
    import signal

    import zenoh

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    conf = json.dumps({"mode": "client", "connect": {"endpoints": [endpoint]},
                       "scouting": {"multicast": {"enabled": False}}})
    refused = puts = 0
    deadline = time.monotonic() + seconds
    session = None
    while time.monotonic() < deadline and session is None and not stop.is_set():
        try:
            session = zenoh.open(zenoh.Config.from_json5(conf))
        except zenoh.ZError:
            refused += 1
            time.sleep(0.1)
    if session is not None:
        with session:
            pub = session.declare_publisher(contract.key(run_id, CMD))
            while time.monotonic() < deadline and not stop.is_set():
                puts += 1
                cmd = contract.Command(0.0, FORGER, 10**6 + puts, "supply", (1e5, 0.0, 0.0), (1e5, 0.0, 0.0))
                pub.put(contract.encode(cmd), attachment=HEADER.pack(10**6 + puts, 0, 0))
                time.sleep(0.002)
    out.write_text(json.dumps({"refused": refused, "puts": puts}), encoding="utf-8")
    return 0


def _forged_run(tmp: Path, port: int, *extra: str, duration: float = 120.0) -> dict[str, Any]:
    """``shipsync up`` in lockstep on a known endpoint with the forger knocking on it from the start."""
    endpoint = f"tcp/127.0.0.1:{port}"
    run_id = f"forge{os.getpid()}{len(extra)}"
    out = tmp / ("insecure" if extra else "secured")
    report = tmp / f"{out.name}-forger.json"
    forger = subprocess.Popen([PY, str(Path(__file__)), "--forge", endpoint, run_id, "60", str(report)], cwd=REPO)
    try:
        up = subprocess.run([PY, "-m", "shipsync", "up", PAPER, "--clock", "lockstep", "--duration", repr(duration),
                             "--viewer", "none", "--run-id", run_id, "--listen", endpoint, "--out", str(out), *extra],
                            cwd=REPO, capture_output=True, text=True, timeout=180)
    finally:
        forger.terminate()  # by pid: it stops trying and writes its report
        try:
            forger.wait(timeout=10)
        except subprocess.TimeoutExpired:
            forger.kill()
            forger.wait()
    from shipsync.log import mcaplog

    forged = 0
    controller = 0
    with mcaplog.open_recording(out / "run.mcap") as rec:
        for m in rec.messages(suffixes={CMD}):
            src = contract.decode("Command", m.data).source
            forged += src == FORGER
            controller += src == "controller"
    bus = json.loads((out / "bus.json").read_text(encoding="utf-8"))
    tries = json.loads(report.read_text(encoding="utf-8"))
    return {"code": up.returncode, "err": up.stderr, "forged": forged, "controller": controller, **tries,
            "metrics": json.loads((out / "metrics.json").read_text()) if up.returncode in (0, 3) else {},
            "plant_received": bus["services"].get("plant-supply", {}).get("received")}


@pytest.mark.slow
@pytest.mark.timeout(400)
def test_a_forger_cannot_command_a_secured_run_but_does_an_insecure_one(tmp_path: Path,
                                                                       free_port: Callable[[], int]) -> None:
    from shipsync.config.scenario import load_scenario
    from shipsync.services.sim import simulate

    secured = _forged_run(tmp_path, free_port())
    assert secured["code"] == 0, secured["err"][-3000:]
    assert "per-service login and access control" in secured["err"]
    want = simulate(load_scenario(PAPER).with_overrides(duration_s=120.0), None, mcap=False)[0]
    assert secured["metrics"]["state_digest"] == want["state_digest"]  # bit-identical to one process
    assert secured["refused"] > 0 and secured["puts"] == 0, secured  # it knocked all along, never got in
    assert secured["forged"] == 0 and secured["controller"] == 1201
    # the plant receives the controller's commands, the clock's ticks (1201 and the stop) and the main ship's
    # states (the interaction model's input, one a tick), nothing else
    assert secured["plant_received"] - secured["controller"] == 1202 + 1201, secured

    insecure = _forged_run(tmp_path, free_port(), "--insecure")
    # open, the forged commands reach the plant; it rejects them (wrong source) and the run says so: exit 3
    assert insecure["code"] == 3, insecure["err"][-3000:]
    assert "rejected" in insecure["err"] and "from 'forger'" in insecure["err"]
    # the same forger, now let in: recorded, and at the plant
    assert insecure["puts"] > 0 and insecure["forged"] > 0, insecure
    assert insecure["plant_received"] - insecure["controller"] > 1202 + 1201, insecure
    print(f"secured: forger refused {secured['refused']} times, 0 forged recorded; "
          f"insecure: {insecure['forged']} forged commands recorded, plant received "
          f"{insecure['plant_received']} for {insecure['controller']} of the controller's")


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_up_refuses_an_open_bus_option_without_insecure(tmp_path: Path) -> None:
    for extra in (["--connect", "tcp/127.0.0.1:9"], ["--mode", "peer"], ["--config", str(tmp_path / "z.json5")]):
        p = subprocess.run([PY, "-m", "shipsync", "up", PAPER, "--duration", "1", "--out", str(tmp_path / "o"),
                            *extra], cwd=REPO, capture_output=True, text=True, timeout=30)
        assert p.returncode == 2, (extra, p.stderr)
        assert p.stderr.count("\n") == 1 and "--insecure" in p.stderr, p.stderr


def _main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--forge", nargs=4, metavar=("ENDPOINT", "RUN_ID", "SECONDS", "OUT"), required=True)
    a = ap.parse_args()
    endpoint, run_id, seconds, out = a.forge
    return forge(endpoint, run_id, float(seconds), Path(out))


if __name__ == "__main__":
    sys.exit(_main())
