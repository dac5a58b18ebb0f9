"""``shipsync view RUN.mcap``: a recording in the same Rerun view as a live run.

Reads the recording with :mod:`shipsync.log.mcaplog`, decodes only the keys the view shows (poses duplicate
the states, lockstep ticks and acks are skipped unread), maps them with :class:`shipsync.viewer.mapping.Mapper`
(the live bridge's mapping) and sends everything column-wise (``send_columns``), once per entity.
The station needs the run's offset: from ``--scenario``, else the scenario file the recording names
(when it is still there), else the scenario text attached to the recording.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import tempfile
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

from shipsync.errors import UserError
from shipsync.viewer.rr_out import MODES, default_mode

# the order keys are fed to the mapper: state before estimates, so the joins fill in one pass
_ORDER = ("state/main", "state/supply", "meas/", "est", "cmd/", "mode", "faults", "health/")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("recording", type=Path, help="a run.mcap written by the logger or by shipsync sim")
    p.add_argument("--save", type=Path, metavar="OUT.rrd", help="write a Rerun file instead of opening a viewer")
    p.add_argument("--viewer", choices=[m for m in MODES if m != "none"], default=None,
                   help="spawn: the native viewer; web: serve the web viewer on 127.0.0.1 until Ctrl-C; "
                        "save: write a .rrd (default: spawn with a display, else save RUN.rrd beside RUN.mcap)")
    p.add_argument("--scenario", type=Path, help="scenario file for the station (default: the recording's)")
    p.add_argument("--force", action="store_true",
                   help="replace an existing OUT.rrd (written under a temporary name, renamed once complete)")
    p.add_argument("--web-port", type=int, default=9090, help="web viewer HTTP port (default 9090)")
    p.add_argument("--grpc-port", type=int, default=9876, help="gRPC port of the web mode (default 9876)")


def _station_from(recording: Any, scenario: Path | None) -> tuple[Any, str]:
    """(Station or None, where it came from)."""
    from shipsync.config.scenario import load_scenario
    from shipsync.errors import ScenarioError
    from shipsync.viewer.mapping import Station

    if scenario is not None:
        return Station.of(load_scenario(scenario)), str(scenario)
    text = recording.scenario_text
    named = recording.run.get("scenario_path", "")
    if named and Path(named).is_file():
        try:
            sc = load_scenario(named)
        except ScenarioError:
            sc = None
        if sc is not None and (not text or sc.text == text):
            return Station.of(sc), named
    if text:
        with tempfile.TemporaryDirectory(prefix="shipsync-view-") as tmp:
            path = Path(tmp) / "scenario.toml"
            path.write_text(text, encoding="utf-8")
            try:
                return Station.of(load_scenario(path)), "the recording's attachment"
            except ScenarioError as exc:
                return None, f"the recording's scenario does not load ({exc})"
    return None, "no scenario in the recording"


def load(path: Path, rec: Any, *, scenario: Path | None = None) -> dict[str, Any]:
    """Map the recording at ``path`` into the Rerun recording stream ``rec``; returns counts."""
    from shipsync.log.mcaplog import open_recording
    from shipsync.viewer import rr_out
    from shipsync.viewer.mapping import Mapper, wanted
    from shipsync.wire.contract import ContractError, decode, finite

    t0 = time.perf_counter()
    stats: dict[str, Any] = {"messages": 0, "undecodable": 0, "rows": 0}
    with open_recording(path) as recording:
        station, source = _station_from(recording, scenario)
        stats["station"] = source if station is not None else f"none: {source}"
        by_key: dict[str, list[Any]] = defaultdict(list)
        kinds: dict[str, str] = {}
        for m in recording.messages(suffixes=wanted):
            stats["messages"] += 1
            try:
                msg = decode(m.kind, m.data)
            except ContractError:
                stats["undecodable"] += 1
                continue
            if not finite(msg):
                stats["undecodable"] += 1
                continue
            by_key[m.suffix].append(msg)
            kinds[m.suffix] = m.kind
        stats["run_id"] = recording.run_id
    # the run's own (sim) time span; a live logger's log times are wall clock
    stamps = [m.stamp for msgs in by_key.values() for m in (msgs[0], msgs[-1])]
    stats["duration_s"] = max(stamps) - min(stamps) if stamps else 0.0
    t_read = time.perf_counter()
    mapper = Mapper(station)
    rr_out.log_statics(rec, mapper.statics())

    def order(suffix: str) -> tuple[int, str]:
        return next((i for i, p in enumerate(_ORDER) if suffix == p or (p.endswith("/") and
                                                                          suffix.startswith(p))), len(_ORDER)), suffix

    for suffix in sorted(by_key, key=order):
        stats["rows"] += rr_out.send_rows(rec, mapper.add(suffix, by_key[suffix]))
    stats["read_s"] = t_read - t0
    stats["map_send_s"] = time.perf_counter() - t_read
    return stats


def run(args: argparse.Namespace) -> int:
    from shipsync.log.mcaplog import open_recording
    from shipsync.log.outputs import refuse_existing, temporary_sibling
    from shipsync.viewer import rr_out
    from shipsync.viewer.blueprint import build_blueprint

    src: Path = args.recording
    if not src.is_file():
        raise UserError(f"{src}: no such recording")
    with open_recording(src):  # not a recording: a one-line error before any output exists
        pass
    mode = "save" if args.save else (args.viewer or default_mode())
    out = args.save or src.with_suffix(".rrd")
    if mode == "save":
        if out.resolve() == src.resolve():
            raise UserError(f"--save {out}: would overwrite the recording")
        refuse_existing(out, args.force, "--save")
    if mode == "spawn" and not rr_out.has_display():
        raise UserError("--viewer spawn: no display ($DISPLAY, $WAYLAND_DISPLAY) for the native viewer; "
                        "use --viewer web or --save OUT.rrd")
    t0 = time.perf_counter()
    rec = rr_out.new_recording(name=src.stem if src.stem != "run" else src.parent.name or src.stem)
    # save: the .rrd is written beside the target and renamed over it only once complete
    partial = temporary_sibling(out) if mode == "save" else None
    try:
        sink = rr_out.attach(rec, mode, build_blueprint(), out=partial, web_port=args.web_port,
                             grpc_port=args.grpc_port)
    except (rr_out.ViewerError, OSError) as exc:
        raise UserError(f"--viewer {mode}: {exc}") from None
    done = False
    try:
        stats = load(src, rec, scenario=args.scenario)
        rec.flush()
        done = True
    finally:
        if mode != "web":
            rec.disconnect()
        if partial is not None:
            if done:
                os.replace(partial, out)
            else:
                with contextlib.suppress(OSError):
                    partial.unlink()
    dt = time.perf_counter() - t0
    speed = stats["duration_s"] / dt if dt > 0 else float("inf")
    print(f"shipsync view: {stats['messages']} messages, {stats['duration_s']:.0f} s of run in {dt:.2f} s "
          f"({speed:.0f}× real time); station: {stats['station']}"
          + (f"; {stats['undecodable']} undecodable skipped" if stats["undecodable"] else ""))
    if mode == "save":
        print(f"wrote {out}; open it with: rerun {out}")
    elif mode == "web":
        from shipsync.runtime.service import StopFlag, stop_on_signals

        print(f"web viewer: {sink.url}  (Ctrl-C to stop)", flush=True)
        stop = StopFlag()
        try:
            with stop_on_signals(stop):
                while not stop.wait(1.0):
                    pass
        finally:
            rec.disconnect()
            sink.close()
    return 0

