"""The one blueprint: every view has data behind it from a real run, and Rerun reads it back."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Any

import pytest

pytestmark = pytest.mark.timeout(120)
SCENARIO = Path(__file__).resolve().parents[1] / "shared" / "scenarios" / "paper.toml"


def _views(node: Any) -> list[Any]:
    out = [node] if hasattr(node, "origin") else []
    for child in getattr(node, "contents", []) or []:
        out += _views(child)
    return out


def _mapped_paths(recording: Path, statics: bool = True) -> set[str]:
    """Entity paths the mapping produces for a recording (plus its statics)."""
    from shipsync.config.scenario import load_scenario
    from shipsync.log.mcaplog import open_recording
    from shipsync.viewer.mapping import Mapper, Station, wanted
    from shipsync.wire.contract import decode

    by_key: dict[str, list[Any]] = defaultdict(list)
    with open_recording(recording) as rec:
        for m in rec.messages(suffixes=wanted):
            by_key[m.suffix].append(decode(m.kind, m.data))
    mapper = Mapper(Station.of(load_scenario(SCENARIO)))
    paths = {s.path for s in mapper.statics()} if statics else set()
    for suffix in sorted(by_key, key=lambda s: not s.startswith("state")):
        paths |= {r.path for r in mapper.add(suffix, by_key[suffix]) if len(r)}
    return paths


@pytest.mark.slow
def test_every_view_shows_data_from_a_run(sim_recording: Any, tmp_path: Path) -> None:
    from shipsync.viewer.blueprint import build_blueprint

    paths = _mapped_paths(sim_recording(tmp_path, duration=10.0))
    views = _views(build_blueprint().root_container)
    names = [str(v.name) for v in views]
    assert len(names) == len(set(names)), "view names must be unique"
    # health and faults come from services, not from `shipsync sim`: those views are checked in the
    # live bridge tests
    from_services = ("/bus/health", "/bus/drops")
    for v in views:
        if str(v.origin).startswith(SEA_ORIGINS):  # test_the_sea_views_show_data_from_a_run_in_a_sea
            continue
        origin = str(v.origin)
        contents = v.contents if isinstance(v.contents, list) else [v.contents]
        prefixes = [c.removeprefix("+ ").replace("$origin", origin).removesuffix("/**") for c in map(str, contents)
                    if not c.startswith("- ")]
        if any(p.startswith(from_services) for p in prefixes):
            continue
        assert any(p == pre or p.startswith(pre + "/") for p in paths for pre in prefixes), (v.name, prefixes)


SEA_ORIGINS = ("/thrusters", "/references", "/environment")


@pytest.mark.slow
def test_the_sea_views_show_data_from_a_run_in_a_sea(sim_recording: Any, tmp_path: Path) -> None:
    """reference-drift on thrusters in a 10 m/s wind, a drift from 2 s and a tunnel lost at 5 s: every sea
    tab (thrusters, references' distance and status, environment forces) has mapped rows behind it,
    statics left out."""
    from fnmatch import fnmatch

    from shipsync.viewer.blueprint import build_blueprint

    scen = tmp_path / "sea.toml"
    scen.write_text('base = "reference-drift"\nname = "sea-view"\n[thrusters]\nenabled = true\n'
                    '[[thrusters.faults]]\nat_s = 5.0\nthruster = "bow1"\nkind = "lost"\n'
                    '[wind]\nspeed_m_s = 10.0\n'
                    '[[references.faults]]\nship = "supply"\nreference = "dgnss2"\nkind = "drift"\nat_s = 2.0\n'
                    'value = [0.0, 1.0]\n', encoding="utf-8")
    paths = _mapped_paths(sim_recording(tmp_path / "run", duration=10.0, scenario=scen), statics=False)
    assert {"/thrusters/supply/bow1/demand", "/thrusters/supply/bow1/delivered", "/world/supply/references/dgnss2",
            "/references/supply/dgnss2/deviation", "/references/supply/dgnss2/status"} <= paths
    views = [v for v in _views(build_blueprint().root_container) if str(v.origin).startswith(SEA_ORIGINS)]
    assert len(views) == 4
    for v in views:
        origin = str(v.origin)
        contents = v.contents if isinstance(v.contents, list) else [v.contents]
        pats = [c.replace("$origin", origin) for c in map(str, contents)]
        assert any(fnmatch(p, pat) or fnmatch(p, pat.removesuffix("/**") + "/*") for p in paths for pat in pats), \
            (v.name, pats)


def test_the_map_and_the_plots_are_there() -> None:
    import rerun.blueprint as rrb
    from shipsync.viewer.blueprint import build_blueprint

    views = _views(build_blueprint().root_container)
    spatial = {str(v.origin) for v in views if isinstance(v, rrb.Spatial2DView)}
    assert spatial == {"/world", "/world/station"}  # earth-fixed map and the station's frame
    series = {str(v.origin) for v in views if isinstance(v, rrb.TimeSeriesView)}
    assert {"/errors", "/observer/errors", "/observer/velocity", "/observer/acceleration", "/thrust/supply",
            "/bus/health/rate_hz", "/bus/health/jitter_p99_ms", "/bus/health/latency_p99_ms", "/bus/drops"} <= series
    assert any(isinstance(v, rrb.TextLogView) for v in views)
    assert any(isinstance(v, rrb.StateTimelineView) for v in views)


@pytest.mark.slow
def test_blueprint_file_reads_back(rerun_verify: Any, rrd_summary: Any, tmp_path: Path) -> None:
    from shipsync.viewer.blueprint import build_blueprint
    from shipsync.viewer.rr_out import APP_ID

    out = tmp_path / "shipsync.rbl"
    build_blueprint().save(APP_ID, out)
    assert rerun_verify(out).returncode == 0
    s = rrd_summary(out)
    assert s.blueprints == 1
    assert {"Map: x north →, y east ↓ [m]", "Bus: received per sim second [Hz]"} <= s.view_names
