"""What the Foxglove display channels cost ``shipsync sim``: CPU per tick with and without them.

``shipsync sim paper`` (MCAP written, no report) in one process, run in interleaved pairs (with the
display channels at the default 10 Hz of sim time, i.e. every tick of the paper scenario, then without,
``foxglove_hz=0``; the order alternates from pair to pair) so that machine noise hits both alike. Each
run's CPU time (``time.process_time``) over its ticks; the medians, their difference (µs a tick) and
the file sizes. The machine's load average is reported with it.

``writer``: the same difference isolated from the rest of the loop, the two ships' ``state/{ship}`` puts
of ``shipsync sim``'s writer (:meth:`RunWriter.message_writer`) for as many ticks, with and without the
display, in interleaved pairs: on a loaded machine the whole-run difference drowns in the noise.

Prints one JSON object. ``python -m benchmarks.bench_foxglove [--pairs N] [--duration S] [--quick]``.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path
from typing import Any

from shipsync.config.scenario import load_scenario
from shipsync.engine.sim import run_scenario
from shipsync.log.foxglove import TF_HZ

from benchmarks import ROOT, emit, log, median

PAPER = ROOT / "shared" / "scenarios" / "paper.toml"


def _one(sc: Any, out: Path, hz: float) -> tuple[float, int]:
    """CPU µs a tick of one run, and the size of its run.mcap."""
    out.mkdir(parents=True, exist_ok=True)
    c0 = time.process_time()
    run_scenario(sc, out, foxglove_hz=hz)
    cpu = time.process_time() - c0
    return cpu / (sc.steps + 1) * 1e6, (out / "run.mcap").stat().st_size


def _writer(out: Path, hz: float, ticks: int) -> float:
    """CPU µs a tick of the two state puts alone (dt 0.1 s)."""
    from shipsync.log.foxglove import Display
    from shipsync.log.mcaplog import RunWriter
    from shipsync.wire.contract import ShipState, encoder_for

    states = [[ShipState(k * 0.1, f"plant-{ship}", k + 1, ship, (k * 0.5, 50.0 + k * 0.01, 0.001 * k), (5.0, 0.0, 0.0))
               for ship in ("main", "supply")] for k in range(ticks)]
    with RunWriter(out, run_id="bench", display=Display(tf_hz=hz)) as w:
        puts = [w.message_writer(f"state/{ship}", "ShipState", encoder_for("ShipState"), numbered=True)
                for ship in ("main", "supply")]
        tick, now = w.tick, time.time_ns
        c0 = time.process_time()
        for a, b in states:
            t = now()  # the sim reads the wall clock once a tick for its messages' publish time
            puts[0](a, t)
            puts[1](b, t)
            tick()
        cpu = time.process_time() - c0
    return cpu / ticks * 1e6


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=7)
    ap.add_argument("--duration", type=float, default=None, help="sim seconds (default: the scenario's)")
    ap.add_argument("--quick", action="store_true", help="3 pairs of 300 s")
    args = ap.parse_args(argv)
    if args.quick:
        args.pairs, args.duration = 3, 300.0
    sc = load_scenario(PAPER).with_overrides(duration_s=args.duration)
    load0 = os.getloadavg()
    on: list[float] = []
    off: list[float] = []
    sizes: dict[str, int] = {}
    with tempfile.TemporaryDirectory() as tmp:
        _one(sc, Path(tmp) / "warm", TF_HZ)  # imports, caches
        for i in range(args.pairs):
            order = [(TF_HZ, on, "on"), (0.0, off, "off")]
            for hz, acc, name in order if i % 2 == 0 else order[::-1]:
                us, size = _one(sc, Path(tmp) / f"{name}{i}", hz)
                acc.append(us)
                sizes[name] = size
            log(f"pair {i + 1}/{args.pairs}: with {on[-1]:.1f} µs/tick, without {off[-1]:.1f} µs/tick")
        w_on: list[float] = []
        w_off: list[float] = []
        for i in range(4 * args.pairs):
            order = [(TF_HZ, w_on), (0.0, w_off)]
            for hz, acc in order if i % 2 == 0 else order[::-1]:
                acc.append(_writer(Path(tmp) / f"w{i}-{hz:g}.mcap", hz, sc.steps + 1))
    diffs = [a - b for a, b in zip(on, off, strict=True)]
    return {
        "scenario": "paper", "ticks": sc.steps + 1, "pairs": args.pairs, "tf_hz": TF_HZ,
        "cpu_us_per_tick": {"with": median(on), "without": median(off), "pairwise_diff_median": median(diffs),
                            "with_all": on, "without_all": off},
        "writer": {"cpu_us_per_tick_with": median(w_on), "cpu_us_per_tick_without": median(w_off),
                   "pairwise_diff_median": median([a - b for a, b in zip(w_on, w_off, strict=True)]),
                   "pairs": len(w_on)},
        "mcap_bytes": sizes, "loadavg_start": load0, "loadavg_end": os.getloadavg(),
    }


if __name__ == "__main__":
    emit(main())
