"""A campaign on a real ``dask scheduler`` and two ``dask worker`` processes, each worker on a host of its own:
separate network namespaces joined by veth pairs, as the deployment tests build them (as root; skipped
where ``ip netns`` or a bridge is not permitted):

    ns W1 (worker) ── veth ──┐
      169.254.N.2/24         ns S (scheduler, client): bridge 169.254.N.1/24
    ns W2 (worker) ── veth ──┘
      169.254.N.3/24

Link-local addresses, no default route: the workers reach the scheduler (and it them) only over the veth
links, never over 127.0.0.1. The rows must be those of the same campaign on a local cluster, digest for
digest, and both workers must have run some. Every process is stopped by pid, the namespaces deleted.
"""

from __future__ import annotations

import json
import os
import random
import secrets
import shutil
import signal
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from shipsync.campaign.spec import load_campaign

pytestmark = pytest.mark.slow

BIN = Path(sys.executable).parent
PORT = 8786  # inside the scheduler's own namespace nothing else listens

# 16 runs of 12 s: 8 with faults (the scalar engine, one per task at first), 8 without (one batch chunk)
CAMPAIGN = """
name = "netns"
scenario = "faults"
duration_s = 12.0
seed = 5
seeds = 4
faults = ["", "drop,key=meas/*,p=0.3,start_s=2,end_s=6"]

[set]
"environment.current_dir_deg" = 270.0

[grid]
"environment.current_speed" = [0.0, 1.5]

[criteria]
station = "max_error_xy_m < 2"
"""


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check, timeout=10)


@dataclass
class Net:
    tag: str
    octet: int
    logs: Path
    procs: list[subprocess.Popen[str]] = field(default_factory=list)

    def ns(self, host: str) -> str:
        return f"{self.tag}-{host}"

    def addr(self, host: str) -> str:
        return f"169.254.{self.octet}.{ {'s': 1, 'w1': 2, 'w2': 3}[host] }"

    @property
    def scheduler(self) -> str:
        return f"tcp://{self.addr('s')}:{PORT}"

    def spawn(self, host: str, argv: list[str], *, log: str | None = None) -> subprocess.Popen[str]:
        """``argv`` in a host's namespace (``ip netns exec`` execs it: the pid is the command's), its
        output piped or written to ``logs/log``."""
        cmd = ["ip", "netns", "exec", self.ns(host), *argv]
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        if log is None:
            p = subprocess.Popen(cmd, text=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
        else:
            with open(self.logs / log, "w", encoding="utf-8") as f:
                p = subprocess.Popen(cmd, text=True, stdout=f, stderr=subprocess.STDOUT, env=env)
        self.procs.append(p)
        return p


@pytest.fixture
def net(tmp_path: Path) -> Iterator[Net]:
    if os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip("needs root and iproute2 to create network namespaces")
    net = Net("sc" + secrets.token_hex(3), random.randint(1, 254), tmp_path)
    made: list[str] = []
    try:
        try:
            for h in ("s", "w1", "w2"):
                _ip("netns", "add", net.ns(h))
                made.append(net.ns(h))
            _ip("-n", net.ns("s"), "link", "add", "br0", "type", "bridge")
        except subprocess.CalledProcessError as exc:
            pytest.skip(f"network namespaces or a bridge not permitted here: {exc.stderr.strip()}")
        s = net.ns("s")
        _ip("-n", s, "addr", "add", f"{net.addr('s')}/24", "dev", "br0")
        _ip("-n", s, "link", "set", "br0", "up")
        for h in ("w1", "w2"):
            here, there = f"{net.tag}{h}", f"{net.tag}{h}s"
            _ip("link", "add", here, "netns", net.ns(h), "type", "veth", "peer", "name", there, "netns", s)
            _ip("-n", net.ns(h), "addr", "add", f"{net.addr(h)}/24", "dev", here)
            _ip("-n", net.ns(h), "link", "set", here, "up")
            _ip("-n", s, "link", "set", there, "master", "br0")
            _ip("-n", s, "link", "set", there, "up")
        for ns in made:
            _ip("-n", ns, "link", "set", "lo", "up")
            routes = _ip("-n", ns, "route", "show").stdout
            assert "default" not in routes, f"namespace {ns} must have no default route: {routes}"
        yield net
    finally:
        for p in reversed(net.procs):  # the client and workers before their scheduler
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in reversed(net.procs):
            try:
                p.communicate(timeout=15)
            except subprocess.TimeoutExpired:
                p.kill()
                p.communicate()
        for ns in made:
            _ip("netns", "del", ns, check=False)


# run in the scheduler's namespace: wait for both workers, say where the scheduler sees them
WAIT_FOR_WORKERS = """
import json, sys
from distributed import Client
with Client(sys.argv[1], timeout="60s") as c:
    c.wait_for_workers(2, timeout=90)
    print(json.dumps(sorted(c.scheduler_info()["workers"])))
"""

REACH = """
import socket, sys
try:
    socket.create_connection((sys.argv[1], int(sys.argv[2])), timeout=2).close()
    print("reached")
except OSError as e:
    print("unreachable", e.errno)
"""


@pytest.mark.timeout(300)
def test_campaign_on_workers_in_other_namespaces_equals_the_local_run(net: Net, tmp_path: Path) -> None:
    from shipsync.campaign.results import read_results

    dask, py = str(BIN / "dask"), sys.executable
    net.spawn("s", [dask, "scheduler", "--host", net.addr("s"), "--port", str(PORT), "--no-dashboard"],
              log="scheduler.log")
    workers = {h: net.spawn(h, [dask, "worker", net.scheduler, "--nthreads", "1", "--no-nanny", "--host",
                                net.addr(h), "--no-dashboard"], log=f"{h}.log") for h in ("w1", "w2")}
    ready = net.spawn("s", [py, "-c", WAIT_FOR_WORKERS, net.scheduler])
    out, err = ready.communicate(timeout=150)
    logs = {f.name: f.read_text()[-1500:] for f in tmp_path.glob("*.log")}
    assert ready.returncode == 0, (err[-2000:], logs)
    seen = json.loads(out.strip().splitlines()[-1])
    assert {a.rsplit(":", 1)[0] for a in seen} == {f"tcp://{net.addr('w1')}", f"tcp://{net.addr('w2')}"}, seen
    # the scheduler is on the veth link only: a worker's own loopback has nothing on its port
    probe = net.spawn("w1", [py, "-c", REACH, "127.0.0.1", str(PORT)])
    assert probe.communicate(timeout=20)[0].startswith("unreachable")
    probe = net.spawn("w1", [py, "-c", REACH, net.addr("s"), str(PORT)])
    assert probe.communicate(timeout=20)[0].startswith("reached")

    camp = tmp_path / "netns.toml"
    camp.write_text(CAMPAIGN, encoding="utf-8")
    c = load_campaign(camp)
    far, near = tmp_path / "far", tmp_path / "near"
    run = net.spawn("s", [str(BIN / "shipsync"), "campaign", "run", str(camp), "--out", str(far),
                          "--scheduler", net.scheduler])
    out, err = run.communicate(timeout=200)
    assert run.returncode == 0, (out[-2000:], err[-2000:])
    # the same campaign on a local cluster of this namespace
    r = subprocess.run([str(BIN / "shipsync"), "campaign", "run", str(camp), "--out", str(near), "--workers", "1"],
                       capture_output=True, text=True, timeout=200)
    assert r.returncode == 0, r.stderr[-2000:]

    a, b = read_results(far), read_results(near)
    ids = [x.run_id for x in c.runs]
    assert sorted(a["run_id"]) == sorted(b["run_id"]) == ids  # every run, once
    rows = {name: {rid: {k: v[i] for k, v in d.items()} for i, rid in enumerate(d["run_id"])}
            for name, d in (("far", a), ("near", b))}
    for rid in ids:
        x, y = rows["far"][rid], rows["near"][rid]
        assert x["status"] == y["status"] == "ok", (x["error"], y["error"])
        assert x["state_digest"] == y["state_digest"] and x["engine"] == y["engine"], rid
        for k in ("max_error_xy_m", "rms_error_xy_m", "min_separation_m", "pass"):
            assert x[k] == y[k], (rid, k)
    assert {"batch", "scalar"} <= set(a["engine"])  # both engines took part
    # both worker processes ran some: a row's worker is host:pid, the pid that of the command in its namespace
    pids = {int(w.rsplit(":", 1)[1]) for w in a["worker"]}
    assert pids == {workers["w1"].pid, workers["w2"].pid}, (pids, {h: w.pid for h, w in workers.items()})
