"""``shipsync info`` and ``shipsync recover`` on real recordings (from ``shipsync sim``), as a user runs them.

Expected counts come from the mcap library's own reader, not from shipsync's.
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest
from mcap.reader import NonSeekingReader, SeekingReader

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable


def _shipsync(*args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run([PY, "-m", "shipsync", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout)


@pytest.fixture(scope="module")
def sim_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sim")
    res = _shipsync("sim", "paper", "--duration", "30", "--out", str(out), "--no-report", "--quiet",
                    timeout=120)
    assert res.returncode == 0, res.stderr
    return out / "run.mcap"


def _counts(path: Path) -> Counter[str]:
    with path.open("rb") as f:
        # a bus key's suffix; a display channel (/foxglove/…) goes by its topic
        return Counter(ch.topic.split("/", 2)[2] if ch.topic.startswith("shipsync/") else ch.topic for _s, ch, _m in
                       NonSeekingReader(f, validate_crcs=True).iter_messages(log_time_order=False))


@pytest.mark.timeout(120)
def test_info_json_and_table_agree_with_the_mcap_library(sim_run: Path) -> None:
    res = _shipsync("info", str(sim_run), "--json", "--verify")
    assert res.returncode == 0, res.stderr
    s = json.loads(res.stdout)
    want = _counts(sim_run)
    assert {c["suffix"]: c["count"] for c in s["channels"]} == dict(want)
    # bus messages, and Foxglove's display channels (outside shipsync/) apart
    display = sum(n for k, n in want.items() if k.startswith("/foxglove/"))
    assert display > 0 and s["display_messages"] == display
    assert s["messages"] == sum(want.values()) - display
    with sim_run.open("rb") as f:
        summary = SeekingReader(f).get_summary()
        assert summary is not None and summary.statistics is not None
        span = (summary.statistics.message_end_time - summary.statistics.message_start_time) / 1e9
        assert {sc["name"] for sc in s["schemas"]} == {x.name for x in summary.schemas.values()}
    assert s["duration_s"] == pytest.approx(span) and span == pytest.approx(30.0, abs=0.11)
    by = {c["suffix"]: c for c in s["channels"]}
    assert by["state/main"]["rate_hz"] == pytest.approx(want["state/main"] / span)
    assert by["pose/main"]["kind"] == "foxglove.PoseInFrame" and by["est"]["schema"] == "shipsync.Estimate"
    assert s["run"]["scenario_name"] == "paper" and s["run"]["writer"] == "shipsync-sim"
    assert s["attachments"] == [{"name": "paper.toml", "media_type": "application/toml",
                                 "bytes": (ROOT / "shared" / "scenarios" / "paper.toml").stat().st_size}]
    assert s["audited"] and s["sequence_missing"] == 0 and s["verify"]["ok"], s["verify"]

    table = _shipsync("info", str(sim_run))
    assert table.returncode == 0, table.stderr
    rows = {line.split()[0]: line.split() for line in table.stdout.splitlines() if line.startswith("  ")}
    for suffix, n in want.items():
        assert rows[suffix][2] == str(n), rows[suffix]
    assert "paper (seed" in table.stdout and "span 30.000 s" in table.stdout  # the sim span


@pytest.mark.timeout(120)
def test_recover_a_truncated_run_then_info_reads_it(sim_run: Path, tmp_path: Path) -> None:
    blob = sim_run.read_bytes()
    broken = tmp_path / "broken.mcap"
    broken.write_bytes(blob[: len(blob) * 3 // 5])
    res = _shipsync("info", str(broken))
    assert res.returncode == 2 and "truncated" in res.stderr and "recover" in res.stderr, res.stderr
    fixed = tmp_path / "fixed.mcap"
    res = _shipsync("recover", str(broken), "-o", str(fixed))
    assert res.returncode == 0, res.stderr
    assert "salvaged" in res.stdout and "incomplete record" in res.stdout
    res = _shipsync("info", str(fixed), "--json", "--verify")
    assert res.returncode == 0, res.stderr
    s = json.loads(res.stdout)
    got = _counts(fixed)
    full = _counts(sim_run)
    assert 0 < sum(got.values()) < sum(full.values())
    assert all(got[k] <= full[k] for k in got)
    assert s["messages"] + s["display_messages"] == sum(got.values()) and s["verify"]["ok"]
    assert s["status"]["status"] == "recovered" and s["run"]["scenario_name"] == "paper"
    assert s["attachments"][0]["name"] == "paper.toml"
    # recovering again refuses to overwrite, unless asked
    again = _shipsync("recover", str(broken), "-o", str(fixed))
    assert again.returncode == 2 and "exists" in again.stderr
    assert _shipsync("recover", str(broken), "-o", str(fixed), "--force").returncode == 0


@pytest.mark.timeout(120)
def test_a_flipped_byte_is_caught_by_verify(sim_run: Path, tmp_path: Path) -> None:
    from shipsync.log import mcaplog

    with mcaplog.open_recording(sim_run) as rec:
        ci = rec.summary.chunk_indexes[0]
    blob = bytearray(sim_run.read_bytes())
    blob[ci.chunk_start_offset + ci.chunk_length // 2] ^= 0x55
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(blob))
    res = _shipsync("info", str(bad), "--verify")
    assert res.returncode == 2, res.stdout + res.stderr
    assert "bad.mcap" in res.stderr and "Traceback" not in res.stderr


@pytest.mark.timeout(120)
def test_bad_inputs_exit_2_with_one_line_and_no_traceback(tmp_path: Path, sim_run: Path) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_text("hello, I am text\n" * 20)
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    cases = [
        (["info", str(junk)], "not an MCAP file"),
        (["info", str(empty)], "not an MCAP file"),
        (["info", str(tmp_path / "missing.mcap")], "no such file"),
        (["info", str(tmp_path)], "no run.mcap in this folder"),
        (["info"], "required"),
        (["recover", str(junk), "-o", str(tmp_path / "o1.mcap")], "not an MCAP file"),
        (["recover", str(sim_run)], "required"),
        (["recover", str(sim_run), "-o", str(tmp_path / "no" / "such" / "dir.mcap")], "does not exist"),
    ]
    for args, needle in cases:
        res = _shipsync(*args)
        assert res.returncode == 2, (args, res.stdout, res.stderr)
        assert needle in res.stderr and "Traceback" not in res.stderr, (args, res.stderr)
        assert len(res.stderr.strip().splitlines()) <= 3, res.stderr  # argparse: usage + error
