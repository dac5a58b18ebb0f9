"""The one Rerun layout for a shipsync run, live or recorded: :func:`build_blueprint`.

Left: the map (earth-fixed, both hulls to scale with trails, the station, measurements, the estimated
main ship as a ghost) above an alongside view in the main ship's own frame, where "on station" reads
as the supply outline covering the station outline. Right, at a glance: synchronization error,
observer errors, estimated against true main ship motion, commanded against saturated thrust, bus
health, and the mode timeline with the event log (faults, mode changes). Beside the thrust, the sea's tabs
(:func:`sea_tabs`): thrusters, position references and their vote, environment forces.
"""

from __future__ import annotations

from typing import Any

from shipsync.viewer.rr_out import TIMELINE

TRAIL_PATHS = ("/world/main/trail", "/world/supply/trail")
MEASURED_PATHS = ("/world/main/measured", "/world/supply/measured")
MEASURED_WINDOW_S = 30.0
ALONGSIDE_TRAIL_S = 120.0
# main ship frame (x forward, y starboard): room for the approach from astern and a breakaway
ALONGSIDE_X = (-220.0, 160.0)
ALONGSIDE_Y = (-90.0, 190.0)


def sea_tabs(ts: Any, time_view: Any) -> tuple[Any, ...]:
    """The sea's tabs (docs/SEA.md): each thruster's demand against delivery, each position reference's
    distance from the vote and its status, and the environment's forces on both ships."""
    import rerun.blueprint as rrb

    return (
        ts("Supply thrusters: demand vs delivered", "/thrusters/supply"),
        ts("References: distance from the voted fix [m]", "/references",
           ["/references/*/*/deviation"]),
        rrb.StateTimelineView(name="References: vote status", origin="/references",
                              contents=["/references/*/*/status"], time_view=time_view),
        ts("Environment forces τ_env", "/environment"),
    )


def build_blueprint() -> Any:
    """The shipsync blueprint (``rerun.blueprint.Blueprint``)."""
    import rerun as rr
    import rerun.blueprint as rrb

    def since(seconds: float | None) -> Any:
        start = (rrb.TimeRangeBoundary.infinite() if seconds is None
                 else rrb.TimeRangeBoundary.cursor_relative(seconds=-seconds))
        return rrb.VisibleTimeRanges(timeline=TIMELINE, start=start, end=rrb.TimeRangeBoundary.cursor_relative())

    # every plot shows the run from its start to the time cursor, x axes linked across plots
    whole_run = rrb.TimeAxis(link="Independent", view_range=rr.TimeRange(
        start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.cursor_relative()))

    def ts(name: str, origin: str, contents: Any = "$origin/**") -> Any:
        return rrb.TimeSeriesView(name=name, origin=origin, contents=contents, axis_x=whole_run,
                                  plot_legend=rrb.PlotLegend(corner="LeftTop", visible=True))

    map_overrides: dict[str | rr.datatypes.EntityPath, Any] = {p: since(None) for p in TRAIL_PATHS}
    map_overrides |= {p: since(MEASURED_WINDOW_S) for p in MEASURED_PATHS}
    alongside_overrides: dict[str | rr.datatypes.EntityPath, Any] = {p: since(ALONGSIDE_TRAIL_S) for p in TRAIL_PATHS}
    alongside_overrides |= {p: since(MEASURED_WINDOW_S) for p in MEASURED_PATHS}

    world = rrb.Vertical(
        rrb.Spatial2DView(name="Map: x north →, y east ↓ [m]", origin="/world", contents="/world/**",
                          overrides=map_overrides),
        rrb.Spatial2DView(name="Alongside: main ship frame [m]", origin="/world/main/hull",
                          contents="/world/**", overrides=alongside_overrides,
                          visual_bounds=rrb.VisualBounds2D(x_range=ALONGSIDE_X, y_range=ALONGSIDE_Y)),
        row_shares=[3, 2],
    )
    health = rrb.Tabs(
        ts("Bus: rate [Hz]", "/bus/health/rate_hz"),
        ts("Bus: jitter p99 [ms]", "/bus/health/jitter_p99_ms"),
        ts("Bus: latency p99 [ms]", "/bus/health/latency_p99_ms"),
        ts("Bus: drops (sequence gaps)", "/bus/drops"),
        ts("Bus: overruns, stale, rejected", "/bus/health",
           ["/bus/health/overruns/**", "/bus/health/stale_inputs/**", "/bus/health/rejected/**"]),
    )
    motion = rrb.Tabs(
        ts("Main ship velocity: estimated vs true", "/observer/velocity"),
        ts("Main ship acceleration: estimated vs true", "/observer/acceleration"),
    )
    thrust = rrb.Tabs(
        ts("Supply thrust: commanded vs saturated", "/thrust/supply"),
        ts("Main thrust: commanded vs saturated", "/thrust/main"),
        *sea_tabs(ts, whole_run),
    )
    events = rrb.Vertical(
        rrb.StateTimelineView(name="Mode", origin="/events/mode", time_view=whole_run),
        rrb.TextLogView(name="Events: faults, mode changes", origin="/events/log"),
        row_shares=[1, 3],
    )
    plots = rrb.Grid(
        ts("Synchronization error e", "/errors"),
        ts("Observer errors: ẽ, η̃_s, η̃_m", "/observer/errors"),
        motion,
        thrust,
        health,
        events,
        grid_columns=2,
    )
    return rrb.Blueprint(
        rrb.Horizontal(world, plots, column_shares=[2, 3]),
        rrb.TimePanel(timeline=TIMELINE),
        rrb.SelectionPanel(state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
    )
