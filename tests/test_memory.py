"""Memory stays flat with a run's length: what a run keeps is bounded, not one entry per tick or second.

The numbers of a day's run are measured by ``benchmarks/bench_memory.py`` (1 h against 24 h, side by side);
these tests hold the structures that grew to their bounds.
"""

from __future__ import annotations

import tracemalloc
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from shipsync.config.scenario import load_scenario
from shipsync.engine.sim import run_scenario
from shipsync.log import foxglove as fx
from shipsync.log import mcaplog


def test_the_timestamp_cache_keeps_few_entries_however_many_seconds_pass() -> None:
    """Each second of a run repeats for its ticks, then never again: the cache keeps the recent ones."""
    fx._small_varint.cache_clear()
    for sec in range(0, 50_000, 7):  # a long run's transforms (its 10 sub-second parts each second)
        for tenth in range(10):
            ns = sec * 1_000_000_000 + tenth * 100_000_000
            got = fx._timestamp(ns)
            assert got[2:] == ((b"\x08" + fx._varint(sec) if sec else b"")
                               + (b"\x10" + fx._varint(tenth * 100_000_000) if tenth else b""))
    assert fx._small_varint.cache_info().currsize <= fx.SMALL_VARINTS
    assert fx._small_varint.cache_info().hits > 0  # the sub-second parts are still found


def _held(tmp_path: Path, marks_s: tuple[float, float, float]) -> tuple[int, int, int]:
    """An in-process run of the paper's scenario with its MCAP and Foxglove display channels, traced from
    the first mark on: the bytes allocated since then and still held at the second and at the third mark
    (the open chunk written out first: its buffer is bounded by the chunk size), and the chunks cut
    between the two. The bounded caches (the display's timestamps, the helm's recent samples) have
    turned over entirely by the second mark, so what the third holds more has grown."""
    sc = load_scenario("paper").with_overrides(duration_s=marks_s[2])
    k0, k1, k2 = (round(m / sc.dt) for m in marks_s)
    held: list[int] = []

    def hook(d: Any) -> Callable[[int, float], None]:
        sink = d.writer._sink

        def on_tick(k: int, _t: float) -> None:
            if k == k0:
                tracemalloc.start(1)
            elif k in (k1, k2):
                sink.flush()
                held.extend((tracemalloc.get_traced_memory()[0], sink._chunk_count))
        return on_tick

    try:
        run_scenario(sc, tmp_path, on_tick=hook)
    finally:
        tracemalloc.stop()
    return held[0], held[2], held[3] - held[1]


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_a_run_holds_no_more_memory_after_minutes_of_sim_time(tmp_path: Path,
                                                               monkeypatch: pytest.MonkeyPatch) -> None:
    """From 450 s to 700 s of sim time (2500 ticks, 250 seconds of timestamps, a few 1 MiB chunks) a run
    with its MCAP comes to hold less than 8 KiB more. Before, it kept ~130 bytes for every second of sim
    time (the display's timestamp cache: ~32 kB over this span, ~10 MiB in a day) and ~1.3 kB for each
    chunk's index (now its ~250-byte record in the summary to be written)."""
    # chunks cut on size only: under tracing the wall-clock cuts came many times as often
    monkeypatch.setitem(mcaplog.RunWriter.__init__.__kwdefaults__, "flush_interval_s", 1e9)
    at_450, at_700, chunks = _held(tmp_path, (200.0, 450.0, 700.0))
    assert 0 < chunks < 20
    assert at_700 - at_450 < 8 * 1024, (at_450, at_700, chunks)


def test_the_encoder_keeps_few_texts_however_many_fault_events_it_encodes() -> None:
    """A fault event's detail names its seq: each one is encoded once, and the cache stays bounded."""
    from shipsync.wire import contract
    from shipsync.wire.contract import FaultEvent, decode, encode

    contract._text.cache_clear()
    for seq in range(1, 3 * contract.TEXT_CACHE):
        ev = FaultEvent(0.1 * seq, "observer", seq, "est", "drop", f"seq {seq} dropped (p=0.3)")
        assert decode("FaultEvent", encode(ev)) == ev
    info = contract._text.cache_info()
    assert info.misses >= 3 * contract.TEXT_CACHE - 1  # every detail went through the cache
    assert info.currsize <= contract.TEXT_CACHE
