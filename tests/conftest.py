"""Helpers that several test modules share, as fixtures (a test module never imports another one).

Each fixture hands out a plain function or class, session-scoped (so tests under ``hypothesis.given`` may
use them too): ``free_port()`` for a free loopback port, the Rerun/MCAP readers of the viewer tests
(``rrd_summary``, ``rerun_verify``, ``mcap_messages``, ``blueprint_view_names``), ``sim_recording`` for a
real recording from ``shipsync sim``, and ``float_fields`` for every float slot of a bus message.
"""

from __future__ import annotations

import socket
import subprocess
import sys
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
PAPER = REPO / "shared" / "scenarios" / "paper.toml"


# --------------------------------------------------------------------------------------------- network
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="session")
def free_port() -> Callable[[], int]:
    """``free_port()``: a TCP port on 127.0.0.1 that nothing listened on when asked (one per call)."""
    return _free_port


# ------------------------------------------------------------------------------------------ bus messages
def _float_fields(msg: Any) -> list[tuple[str, int | None]]:
    out: list[tuple[str, int | None]] = []
    for f in fields(msg):
        v = getattr(msg, f.name)
        if isinstance(v, float):
            out.append((f.name, None))
        elif isinstance(v, tuple) and v and isinstance(v[0], float):
            out.extend((f.name, i) for i in range(len(v)))
    return out


@pytest.fixture(scope="session")
def float_fields() -> Callable[[Any], list[tuple[str, int | None]]]:
    """``float_fields(msg)``: every float slot of a message, (field, None) or (field, index in a tuple)."""
    return _float_fields


# ------------------------------------------------------------------------------- recordings and Rerun
@dataclass
class RrdSummary:
    rows: Counter[str] = field(default_factory=Counter)            # temporal rows per entity
    static: set[str] = field(default_factory=set)                  # entities with static data
    timelines: set[str] = field(default_factory=set)
    view_names: set[str] = field(default_factory=set)              # from the blueprint store
    blueprints: int = 0
    columns: dict[str, dict[str, list[Any]]] = field(default_factory=dict)  # entity -> column -> values


def _rrd_summary(path: Path, columns_of: tuple[str, ...] = ()) -> RrdSummary:
    """What a .rrd holds, read with Rerun's own chunk reader."""
    from rerun.chunk import RrdReader

    r = RrdReader(path)
    out = RrdSummary()
    for c in (r.stream().to_chunks() if r.recordings() else []):
        if c.is_static:
            out.static.add(c.entity_path)
            continue
        out.rows[c.entity_path] += c.num_rows
        out.timelines |= set(c.timeline_names)
        if c.entity_path in columns_of:
            rb = c.to_record_batch()
            cols = out.columns.setdefault(c.entity_path, {})
            for name in rb.schema.names:
                cols.setdefault(name, []).extend(rb.column(name).to_pylist())
    bps = r.blueprints()
    out.blueprints = len(bps)
    for bp in bps:
        for c in r.stream(store=bp).to_chunks():
            rb = c.to_record_batch()
            for name in rb.schema.names:
                if name.endswith("display_name"):
                    out.view_names |= {v[0] if isinstance(v, list) else v for v in rb.column(name).to_pylist() if v}
    return out


def _rerun_verify(path: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(BIN / "rerun"), "rrd", "verify", str(path)], capture_output=True, text=True,
                          timeout=60)


def _mcap_messages(path: Path) -> tuple[Counter[str], dict[str, list[Any]]]:
    """Per-suffix counts and decoded messages, via the mcap library and its protobuf decoder."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    counts: Counter[str] = Counter()
    decoded: dict[str, list[Any]] = {}
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _schema, channel, _msg, proto in reader.iter_decoded_messages():
            suffix = channel.topic.split("/", 2)[2]
            counts[suffix] += 1
            if suffix in ("state/main", "est"):
                decoded.setdefault(suffix, []).append(proto)
    return counts, decoded


def _blueprint_view_names() -> set[str]:
    from shipsync.viewer.blueprint import build_blueprint

    names: set[str] = set()

    def walk(node: Any) -> None:
        if getattr(node, "name", None) and hasattr(node, "origin"):
            names.add(str(node.name))
        for child in getattr(node, "contents", []) or []:
            walk(child)

    walk(build_blueprint().root_container)
    return names


def _sim_recording(out: Path, duration: float = 30.0, scenario: Path = PAPER) -> Path:
    subprocess.run([str(BIN / "shipsync"), "sim", str(scenario), "--duration", str(duration), "--out", str(out),
                    "--no-report", "--quiet"], check=True, capture_output=True, timeout=60)
    return out / "run.mcap"


@pytest.fixture(scope="session")
def rrd_summary() -> Callable[..., RrdSummary]:
    """``rrd_summary(path, columns_of=())``: rows per entity, statics, timelines and blueprint views of a .rrd."""
    return _rrd_summary


@pytest.fixture(scope="session")
def rerun_verify() -> Callable[[Path], subprocess.CompletedProcess[str]]:
    """``rerun_verify(path)``: ``rerun rrd verify`` on a file."""
    return _rerun_verify


@pytest.fixture(scope="session")
def mcap_messages() -> Callable[[Path], tuple[Counter[str], dict[str, list[Any]]]]:
    """``mcap_messages(path)``: per-suffix counts of a recording, and its decoded states and estimates."""
    return _mcap_messages


@pytest.fixture(scope="session")
def blueprint_view_names() -> Callable[[], set[str]]:
    """``blueprint_view_names()``: the names of every view of the one blueprint."""
    return _blueprint_view_names


@pytest.fixture(scope="session")
def sim_recording() -> Callable[..., Path]:
    """``sim_recording(out, duration=30.0, scenario=paper)``: ``shipsync sim`` into ``out``; its run.mcap."""
    return _sim_recording


# ------------------------------------------------------------------------------------- fault invariants
STATION_MARGIN_M = 1.0  # the raw fixes' noise (σ 0.2 m per axis per ship) stays well inside it


def _unbacked_synchronized(run: Any, sc: Any, since_s: float = 0.0, from_s: float = 0.0
                           ) -> list[tuple[float, float]]:
    """The (t, true station error) at which the controller said SYNCHRONIZED although the true station error
    had been beyond ``safety.station_error_m`` + 1 m for the whole monitor's window before (plus the ticks a
    verdict takes: the sensor period and three ticks), once the station was kept after ``since_s`` (the true
    error within the bound − 1 m over a whole window: the monitor does not judge an approach), counted from
    ``from_s``. Empty: every SYNCHRONIZED claim was backed. ``run``: a
    :class:`~shipsync.engine.sim.FaultedRun` with its series."""
    import math

    s = run.series
    assert s is not None, "run_faulted(..., keep_series=True)"
    bound, window = sc.safety.station_error_m, sc.safety.station_window_s
    lag = window + 1.0 / sc.sensor_hz + 3.0 * sc.dt
    modes, i = run.modes, 0
    acquired, within_since, last_ok = False, None, -math.inf
    out: list[tuple[float, float]] = []
    for t, e in zip(s["t"], s["e"], strict=True):
        while i + 1 < len(modes) and modes[i + 1][0] <= t + 1e-9:
            i += 1
        err = math.hypot(e[0], e[1])
        if t < since_s:
            continue
        if err <= bound + STATION_MARGIN_M:
            last_ok = t
        if not acquired:
            if err <= bound - STATION_MARGIN_M:
                within_since = t if within_since is None else within_since
                acquired = t - within_since >= window - 1e-9
            else:
                within_since = None
            continue
        if modes[i][1] == 0 and t - last_ok > lag and t >= from_s:
            out.append((t, err))
    return out


@pytest.fixture(scope="session")
def unbacked_synchronized() -> Callable[..., list[tuple[float, float]]]:
    """``unbacked_synchronized(run, sc, since_s=0)``: the times a faulted run claimed SYNCHRONIZED off station
    (see :func:`_unbacked_synchronized`); the invariant of docs/FAULTS.md is that there are none."""
    return _unbacked_synchronized
