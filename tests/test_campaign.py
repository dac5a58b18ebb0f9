"""Campaigns: the file, the criteria grammar, overrides; runs on a local cluster and on a real Dask scheduler
with two worker processes on 127.0.0.1, one of them killed mid-campaign; report, rerun, resume; capability."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import pytest
from shipsync.campaign.criteria import parse_criterion
from shipsync.campaign.spec import METRICS, load_campaign
from shipsync.config.scenario import load_scenario, parse_set_option
from shipsync.errors import ScenarioError

BIN = Path(sys.executable).parent
SHIPSYNC = str(BIN / "shipsync")

TINY = """
name = "tiny"
scenario = "faults"
duration_s = 12.0
seed = 3
seeds = 2
faults = ["", "drop,key=meas/*,p=0.3,start_s=2,end_s=6"]

[set]
"environment.current_dir_deg" = 270.0

[grid]
"environment.current_speed" = [0.0, 1.5]

[criteria]
station = "max_error_xy_m < 2"
separation = "min_separation_m > 35"
"""


def _write(tmp_path: Path, text: str, name: str = "c.toml") -> Path:
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def _cli(*args: str, timeout: float = 180.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([SHIPSYNC, *args], capture_output=True, text=True, timeout=timeout)


# ------------------------------------------------------------------------------------------- no processes
def test_criteria_grammar() -> None:
    c = parse_criterion("a", "max_error_xy_m < 5 and not (min_separation_m <= 35 or abs(-breakaway) > 0)", METRICS)
    assert c.check({"max_error_xy_m": 4.0, "min_separation_m": 40.0, "breakaway": False})
    assert not c.check({"max_error_xy_m": 6.0, "min_separation_m": 40.0, "breakaway": False})
    assert not c.check({"max_error_xy_m": 4.0, "min_separation_m": 40.0, "breakaway": True})
    assert not c.check({"max_error_xy_m": float("nan"), "min_separation_m": 40.0, "breakaway": False})
    assert parse_criterion("b", "2 * rms_error_xy_m - 1e-3 < max_error_xy_m / 0.5", METRICS).check(
        {"rms_error_xy_m": 1.0, "max_error_xy_m": 1.0})
    for bad, says in [("__import__('os')", "unexpected"), ("os.system < 1", "unexpected"),
                      ("max_err < 5", "unknown metric"), ("max_error_xy_m", "must compare"),
                      ("1 < max_error_xy_m < 5", "chained"), ("(max_error_xy_m < 5", "expected \\)"), ("", "empty")]:
        with pytest.raises(ScenarioError, match=says):
            parse_criterion("x", bad, METRICS, file="f.toml")


def test_overrides_are_validated_like_the_file() -> None:
    sc = load_scenario("faults", {"environment.current_speed": 0.7, "sensor.main.sigma_pos_m": 0.5})
    assert sc.environment.current_speed == 0.7 and sc.sensors["main"].sigma_pos == 0.5
    assert sc.sensors["supply"].sigma_pos == 0.2  # the other ship keeps the file's [sensor]
    assert "# environment.current_speed=0.7" in sc.text
    assert parse_set_option("controller.law=tracking") == ("controller.law", "tracking")
    for text, says in [("environment.speed=1", "unknown key of \\[environment\\]"), ("nope.x=1", "unknown scenario"),
                       ("environment.current_speed=-1", "must be ≥ 0"), ("controller.omega_c=fast", "expected a num")]:
        with pytest.raises(ScenarioError, match=says):
            parse_set_option(text)


def test_campaign_expands_deterministically(tmp_path: Path) -> None:
    text = TINY + '\n[sample]\nmethod = "lhs"\nn = 3\nranges = { "environment.current_dir_deg" = [0.0, 90.0] }\n'
    a, b = load_campaign(_write(tmp_path, text)), load_campaign(_write(tmp_path, text, "d.toml"))
    assert len(a.runs) == 2 * 3 * 2 * 2 and a.digest == b.digest and a.runs == b.runs
    dirs = sorted({dict(r.params)["environment.current_dir_deg"] for r in a.runs})
    assert len(dirs) == 3 and all(0 <= d <= 90 for d in dirs)
    assert len({r.run_id for r in a.runs}) == len(a.runs)
    assert len(load_campaign("fault-matrix").runs) == 370 and len(load_campaign("smoke").runs) <= 60


def test_auto_chunk_holds_the_scheduler_to_its_share() -> None:
    from shipsync.campaign.runner import MAX_RUNS_PER_TASK, SCHEDULER_FRACTION, TASKS_PER_WORKER, auto_chunk

    nan = float("nan")
    assert auto_chunk(nan, 0.5, 10_000, 2) == auto_chunk(0.005, nan, 10_000, 2) == auto_chunk(0.0, 0.5, 10_000, 2) == 1
    # 3,200 workers, 1 ms a task, runs of 0.5 s: the scheduler would be busy 3200 × 1 ms / 0.5 s = 6.4× over
    n = auto_chunk(0.001, 0.5, 10**7, 3200)
    assert n == 128 and 3200 * 0.001 / (n * 0.5) <= SCHEDULER_FRACTION < 3200 * 0.001 / ((n - 1) * 0.5)
    assert auto_chunk(0.005, 0.5, 10**6, 2) == 1  # here: 2 workers keep a 5 ms scheduler 2 % busy
    assert auto_chunk(0.005, 0.1, 10**6, 2) == 2
    assert auto_chunk(0.001, 0.5, 100_000, 3200) == 100_000 // (TASKS_PER_WORKER * 3200)  # the tail stays spread
    assert auto_chunk(0.01, 0.001, 10**9, 3200) == MAX_RUNS_PER_TASK
    sizes = [auto_chunk(0.002, r, 10**6, 64) for r in (0.05, 0.1, 0.5, 1.0, 5.0)]
    assert sizes == sorted(sizes, reverse=True)  # longer runs, fewer per task


def test_reference_heading_is_the_heading_of_the_judged_window() -> None:
    from shipsync.campaign.capability import reference_heading

    h = reference_heading(load_scenario("station-keeping"))  # holds 30° throughout
    assert h.deg == pytest.approx(30.0) and abs(h.spread_min_deg) < 1e-9 and abs(h.spread_max_deg) < 1e-9
    turn = load_scenario("turn")  # 0° → 90° from 300 s at 0.3 °/s; judged from 300 s
    start, end = reference_heading(turn, 0.0), reference_heading(turn, turn.duration_s)
    assert start.deg == pytest.approx(0.0) and end.deg == pytest.approx(90.0, abs=1e-3)
    mean = reference_heading(turn)
    assert 0.0 < mean.deg < 90.0 and mean.at_s is None
    assert mean.spread_min_deg == pytest.approx(-mean.deg, abs=0.5) and mean.spread_max_deg == pytest.approx(
        90.0 - mean.deg, abs=1e-3)
    paper = load_scenario("paper")  # starts at 0°, on 20° long before its window
    assert reference_heading(paper, 0.0).deg == pytest.approx(0.0)
    assert reference_heading(paper).deg == pytest.approx(20.0, abs=1e-6)


@pytest.mark.parametrize(("edit", "says"), [
    ('name = "tiny"', "unknown key"),  # replaced below by a stray key
    ('"environment.current_speed" = [0.0, 1.5]', "environment.current_sped: unknown key"),
    ('"environment.current_speed" = [0.0, 1.5]', "must be ≥ 0"),
    ('station = "max_error_xy_m < 2"', "unknown metric"),
    ('faults = ["", "drop,key=meas/*,p=0.3,start_s=2,end_s=6"]', "must be a probability"),
    ('scenario = "faults"', "no such scenario"),
])
@pytest.mark.slow
def test_bad_campaign_is_one_line_exit_2(tmp_path: Path, edit: str, says: str) -> None:
    new = {
        "unknown key": 'name = "tiny"\nflavour = 1',
        "environment.current_sped: unknown key": '"environment.current_sped" = [0.0]',
        "must be ≥ 0": '"environment.current_speed" = [0.0, -1.0]',
        "unknown metric": 'station = "max_eror < 3"',
        "must be a probability": 'faults = ["drop,key=meas/*,p=3"]',
        "no such scenario": 'scenario = "nowhere"',
    }[says]
    p = _write(tmp_path, TINY.replace(edit, new))
    with pytest.raises(ScenarioError, match=says):
        load_campaign(p)
    r = _cli("campaign", "run", str(p), "--out", str(tmp_path / "out"), timeout=60)
    assert r.returncode == 2 and says.split(":")[0] in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


# -------------------------------------------------------------------------------------------- processes
def _ids(out: Path) -> Counter[str]:
    import pyarrow.parquet as pq
    from shipsync.campaign.results import RESULTS

    ids: Counter[str] = Counter()
    for part in sorted((out / RESULTS).glob("part-*.parquet")):
        ids.update(pq.read_table(part, columns=["run_id"]).column("run_id").to_pylist())
    return ids


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_local_campaign_report_rerun_and_resume(tmp_path: Path) -> None:
    from shipsync.campaign.results import read_results
    from shipsync.campaign.runner import dask_client, run_campaign

    camp = _write(tmp_path, TINY)
    c = load_campaign(camp)
    out = tmp_path / "out"
    # an interrupted campaign: only half its runs got done
    half = {r.run_id for r in c.runs[::2]}
    with dask_client(workers=1) as client:
        s = run_campaign(c, out, client, only=half)
    assert s.ran == len(half) and set(_ids(out)) == half
    r = _cli("campaign", "run", str(camp), "--out", str(out))
    assert r.returncode == 2 and "--resume" in r.stderr  # never mixed up with results already there
    r = _cli("campaign", "run", str(camp), "--out", str(out), "--resume", "--workers", "2")
    assert r.returncode == 0, r.stderr
    assert f"{len(c.runs) - len(half)} runs" in r.stdout and f"({len(half)} already done)" in r.stdout
    ids = _ids(out)
    assert set(ids) == {x.run_id for x in c.runs} and set(ids.values()) == {1}
    data = read_results(out)
    assert set(data["status"]) == {"ok"}
    fast = [i for i, v in enumerate(data["param.environment.current_speed"]) if v == 0.0]
    assert all(data["pass"][i] for i in fast) and not all(data["pass"])  # 1.5 m/s pushes it off station
    assert data["shipsync_version"][0] and all(cmd.startswith("shipsync sim faults --seed ") for cmd in data["command"])
    # the row's command reproduces the run outside the campaign
    i = data["faults"].index(next(f for f in data["faults"] if f))
    cmd = data["command"][i].split()[2:]
    cmd = [a.strip("'") for a in cmd[: cmd.index("--out")]]
    r = subprocess.run([SHIPSYNC, "sim", *cmd, "--out", str(tmp_path / "sim"), "--quiet", "--no-report", "--no-mcap"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert data["state_digest"][i] in (tmp_path / "sim" / "metrics.json").read_text()
    # rerun: equal digest, with its MCAP
    r = _cli("campaign", "rerun", str(out), data["run_id"][i])
    assert r.returncode == 0 and "equals" in r.stdout, r.stdout + r.stderr
    assert (out / "rerun" / data["run_id"][i] / "run.mcap").stat().st_size > 1000
    r = _cli("campaign", "report", str(out))
    assert r.returncode == 0, r.stderr
    page = (out / "report" / "index.html").read_text()
    for png in ("map.png", "cdf.png"):
        assert (out / "report" / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png in page
    assert "shipsync sim faults" in page
    assert _cli("campaign", "rerun", str(out), "r999999").returncode == 2


def _workers_seen(out: Path) -> set[str]:
    import pyarrow.parquet as pq
    from shipsync.campaign.results import RESULTS

    seen: set[str] = set()
    for part in sorted((out / RESULTS).glob("part-*.parquet")):
        seen.update(w for w in pq.read_table(part, columns=["worker"]).column("worker").to_pylist() if w)
    return seen


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def dask_cluster(tmp_path: Path, request: pytest.FixtureRequest) -> Iterator[tuple[str, list[subprocess.Popen[bytes]]]]:
    """A real ``dask scheduler`` and two ``dask worker`` processes (one thread each, no nanny: a killed
    worker stays dead) on 127.0.0.1; stopped by pid. An indirect parameter gives the scheduler's
    ``distributed.scheduler.allowed-failures`` (default: Dask's, 3)."""
    port = _port()
    addr = f"tcp://127.0.0.1:{port}"
    log = open(tmp_path / "dask.log", "wb")  # noqa: SIM115 - closed at teardown
    env = dict(os.environ)
    if getattr(request, "param", None) is not None:
        env["DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES"] = str(request.param)
    procs = [subprocess.Popen([str(BIN / "dask"), "scheduler", "--host", "127.0.0.1", "--port", str(port),
                               "--no-dashboard"], stdout=log, stderr=log, env=env)]
    workers = []
    try:
        from distributed import Client

        deadline = time.monotonic() + 60
        while True:
            try:
                with socket.create_connection(("127.0.0.1", port), timeout=1):
                    break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.3)
        for _ in range(2):
            w = subprocess.Popen([str(BIN / "dask"), "worker", addr, "--nthreads", "1", "--no-nanny",
                                  "--host", "127.0.0.1", "--no-dashboard"], stdout=log, stderr=log)
            procs.append(w)
            workers.append(w)
        with Client(addr, timeout="30s") as client:
            client.wait_for_workers(2, timeout=60)
        yield addr, workers
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in procs:
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        log.close()


@pytest.mark.slow
@pytest.mark.timeout(400)
@pytest.mark.parametrize(("dask_cluster", "per_task"), [(None, None), (0, 3)], indirect=["dask_cluster"],
                         ids=["auto-chunks-retried", "3-per-task-failed-then-resumed"])
def test_worker_killed_mid_campaign_loses_no_run(tmp_path: Path,
                                                 dask_cluster: tuple[str, list[subprocess.Popen[bytes]]],
                                                 per_task: int | None) -> None:
    """A worker killed mid-campaign: its chunks go to the other worker (Dask's 3 allowed failures), or,
    with none allowed, their runs are each written as failed, and ``--resume`` runs them again."""
    from shipsync.campaign.results import read_results

    addr, workers = dask_cluster
    # runs of about a second each (faults: the wire delivery), so the kill lands mid-campaign
    camp = _write(tmp_path, TINY.replace("duration_s = 12.0", "duration_s = 40.0").replace("seeds = 2", "seeds = 10")
                  .replace('faults = ["",', 'faults = ["delay,key=est,delay_s=0.2",'))
    c = load_campaign(camp)
    out = tmp_path / "out"
    chunking = ["--runs-per-task", str(per_task)] if per_task else []
    run = subprocess.Popen([SHIPSYNC, "campaign", "run", str(camp), "--out", str(out), "--scheduler", addr, *chunking],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 180
        while len(_workers_seen(out)) < 2 and time.monotonic() < deadline and run.poll() is None:
            time.sleep(0.2)  # both workers have written results: the campaign is under way on both
        assert run.poll() is None, "the campaign ended before the kill"
        os.kill(workers[0].pid, signal.SIGKILL)
        stdout, stderr = run.communicate(timeout=300)
    finally:
        if run.poll() is None:
            run.kill()
            run.wait()
    assert run.returncode == 0, stderr
    if per_task:
        assert f"up to {per_task} runs with faults per task" in stdout, stdout
    ids = _ids(out)
    assert set(ids) == {r.run_id for r in c.runs} and set(ids.values()) == {1}, ids
    data = read_results(out)
    assert all(s == "ok" or (s == "failed" and e) for s, e in zip(data["status"], data["error"], strict=True))
    assert len({w for w in data["worker"] if w}) >= 2  # both workers ran some
    assert workers[0].poll() is not None and workers[1].poll() is None
    failed = {r for r, s in zip(data["run_id"], data["status"], strict=True) if s == "failed"}
    if not per_task:
        assert not failed  # retried on the other worker
        return
    # none allowed: the chunks the dead worker held are failed, whole, with the reason
    chunks = [{r.run_id for r in c.runs[i:i + per_task]} for i in range(0, len(c.runs), per_task)]
    assert failed and all(ch <= failed or not ch & failed for ch in chunks), failed
    assert all("KilledWorker" in e for e, s in zip(data["error"], data["status"], strict=True) if s == "failed")
    r = _cli("campaign", "run", str(camp), "--out", str(out), "--scheduler", addr, "--resume", "--no-retry")
    assert r.returncode == 0 and "0 runs" in r.stdout, r.stdout + r.stderr  # kept as they were
    r = _cli("campaign", "run", str(camp), "--out", str(out), "--scheduler", addr, "--resume", timeout=300)
    assert r.returncode == 0 and f"{len(failed)} runs" in r.stdout, r.stdout + r.stderr
    assert f"{len(failed)} failed runs run again" in r.stdout, r.stdout
    again = read_results(out)
    assert set(again["run_id"]) == {x.run_id for x in c.runs} and set(again["status"]) == {"ok"}
    assert sum(_ids(out).values()) == len(c.runs) + len(failed)  # the failed rows stay, superseded


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_capability_tiny(tmp_path: Path, dask_cluster: tuple[str, list[subprocess.Popen[bytes]]]) -> None:
    import pyarrow.parquet as pq

    addr, _ = dask_cluster
    out = tmp_path / "cap"
    args = ("capability", "faults", "--step-deg", "90", "--duration", "20", "--max-speed", "2", "--tol", "0.5",
            "--scheduler", addr, "--out", str(out), "--quiet")
    r = _cli(*args)
    assert r.returncode == 0, r.stderr
    t = pq.read_table(out / "capability.parquet").to_pydict()
    assert t["rel_dir_deg"] == [0.0, 90.0, 180.0, 270.0] and t["case"] == ["scenario"] * 4
    # relative to the main ship's heading over the judged window (5–20 s: 0°, its turn starts at 20 s)
    assert t["heading_deg"] == [0.0] * 4 and t["dir_deg"] == t["rel_dir_deg"]
    assert t["sweep"] == ["current"] * 4 and t["dir_key"] == ["environment.current_dir_deg"] * 4
    assert all(0.0 <= v <= 2.0 for v in t["capability"]) and t["unit"] == ["m/s"] * 4
    assert any(not a for a in t["at_least"])  # somewhere the current wins before 2 m/s
    assert (out / "capability.png").read_bytes()[:4] == b"\x89PNG"
    assert (out / "capability.csv").read_text().startswith('"case","sweep","key"')
    assert _cli(*args[:-3], "--out", str(tmp_path / "cap2"), "--quiet").returncode == 0
    assert pq.read_table(tmp_path / "cap2" / "capability.parquet").to_pydict() == t  # same call, same polar
    # the wave height swept instead, the waves' direction (where they come from) rotated
    r = _cli("capability", "faults", "--sweep", "hs", "--step-deg", "180", "--duration", "20", "--max", "20",
             "--tol", "5", "--scheduler", addr, "--out", str(tmp_path / "hs"))
    assert r.returncode == 0 and "0.0°" in r.stdout and " m\n" in r.stdout, r.stdout + r.stderr
    t = pq.read_table(tmp_path / "hs" / "capability.parquet").to_pydict()
    assert t["sweep"] == ["hs"] * 2 and t["key"] == ["waves.hs_m"] * 2 and t["dir_key"] == ["waves.direction_deg"] * 2
    assert t["dir_deg"] == [0.0, 180.0] and all(0.0 < v <= 20.0 for v in t["capability"]) and t["unit"] == ["m"] * 2
    for bad in (("--criterion", "max_error_xy_m <"), ("--sweep", "hs", "--max", "30"),
                ("--sweep", "wind", "--max", "10", "--tol", "10")):
        r = _cli("capability", "faults", *bad, "--out", str(out))
        assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, (bad, r.stderr)
    assert _cli("capability", "faults", "--sweep", "sun", "--out", str(out)).returncode == 2  # argparse's usage


@pytest.mark.slow
@pytest.mark.timeout(400)
def test_capability_with_a_lost_thruster(tmp_path: Path,
                                         dask_cluster: tuple[str, list[subprocess.Popen[bytes]]]) -> None:
    import pyarrow.parquet as pq
    from shipsync.campaign.execute import execute_run
    from shipsync.campaign.spec import RunSpec

    addr, _ = dask_cluster
    out = tmp_path / "cap"
    r = _cli("capability", "faults", "--step-deg", "180", "--duration", "20", "--max-speed", "2", "--tol", "1",
             "--lost-thruster", "bow1", "--scheduler", addr, "--out", str(out), timeout=360)
    assert r.returncode == 0, r.stderr
    assert "all thrusters:" in r.stdout and "bow1 lost:" in r.stdout
    t = pq.read_table(out / "capability.parquet").to_pydict()
    assert t["case"] == ["all thrusters"] * 2 + ["bow1 lost"] * 2 and t["rel_dir_deg"] == [0.0, 180.0] * 2
    assert all(0.0 <= v <= 2.0 for v in t["capability"]) and all(n >= 1 for n in t["runs"])
    assert (out / "capability.png").read_bytes()[:4] == b"\x89PNG"
    intact, lost = out / "faults-thrusters.toml", out / "faults-thrusters-bow1-lost.toml"
    a, b = load_scenario(intact).thrusters, load_scenario(lost).thrusters
    assert a.enabled and not a.faults and b.enabled
    assert [(f.thruster, f.kind, f.at_s) for f in b.faults] == [("bow1", "lost", 0.0)]
    # the variants are other runs: no thrusters, all thrusters, one lost give three different states
    ov = (("environment.current_speed", 1.0), ("environment.current_dir_deg", 90.0))
    digests = {execute_run(RunSpec(f"x{i}", str(s), 11, 8.0, ov, (), ov))["state_digest"]
               for i, s in enumerate(("faults", intact, lost))}
    assert len(digests) == 3
    assert _cli("capability", "faults", "--lost-thruster", "bow9", "--out", str(out)).returncode == 2
