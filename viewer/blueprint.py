"""The one Rerun layout for a shipsync run, live or recorded: :func:`build_blueprint`.

Left: the map (earth-fixed, both hulls to scale with trails, the station, measurements, the estimated
main ship as a ghost) above an alongside view in the station's own frame, zoomed to it, where "on
station" reads as the supply outline covering the station outline, with the main ship's safety
envelope (limit and breakaway circles) beside it. Right, at a glance: synchronization error,
observer errors, estimated against true main ship motion, commanded against saturated thrust, bus
health (rates per sim second), and the mode lanes (SYNCHRONIZED / DEGRADED / BREAKAWAY) with the
event log (faults, mode changes). Beside the thrust, the sea's tabs (:func:`sea_tabs`): thrusters,
position references and their vote, environment forces.

Legible on a laptop screen: every series of three is x, y, ψ (or surge, sway, yaw) in red, green,
blue, said in the view's title, so the plots carry no legend over their data; the one label per
outline sits where no other label lies (see :mod:`shipsync.viewer.mapping`).
"""

from __future__ import annotations

from typing import Any

from shipsync.viewer.rr_out import TIMELINE

TRAIL_PATHS = ("/world/main/trail", "/world/supply/trail")
ENVELOPE = "/world/main/hull/envelope"
MEASURED_PATHS = ("/world/main/measured", "/world/supply/measured")
MEASURED_WINDOW_S = 30.0
ALONGSIDE_TRAIL_S = 120.0
# the station's frame (x forward, y starboard): the supply hull and its approach from astern, with the
# main ship (50 m to port in the paper) and its envelope in view
ALONGSIDE_X = (-110.0, 70.0)
ALONGSIDE_Y = (-100.0, 30.0)
XYPSI = "x/y/ψ red/green/blue"
THRUST = "surge/sway/yaw red/green/blue"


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

    def ts(name: str, origin: str, contents: Any = "$origin/**", legend: bool = False) -> Any:
        # the legend only where the series are not the three axes (services, keys); top right, where a
        # series that starts at the cursor has no data yet
        return rrb.TimeSeriesView(name=name, origin=origin, contents=contents, axis_x=whole_run,
                                  plot_legend=rrb.PlotLegend(corner="RightTop", visible=legend))

    map_overrides: dict[str | rr.datatypes.EntityPath, Any] = {p: since(None) for p in TRAIL_PATHS}
    map_overrides |= {p: since(MEASURED_WINDOW_S) for p in MEASURED_PATHS}
    alongside_overrides: dict[str | rr.datatypes.EntityPath, Any] = {p: since(ALONGSIDE_TRAIL_S) for p in TRAIL_PATHS}
    alongside_overrides |= {p: since(MEASURED_WINDOW_S) for p in MEASURED_PATHS}

    world = rrb.Vertical(
        # the envelope belongs to the alongside view: at the map's scale its circles and names are clutter
        rrb.Spatial2DView(name="Map: x north →, y east ↓ [m]", origin="/world",
                          contents=["+ /world/**", f"- {ENVELOPE}/**"],
                          overrides=map_overrides),
        rrb.Spatial2DView(name="Alongside: station frame [m], safety envelope", origin="/world/station",
                          contents="/world/**", overrides=alongside_overrides,
                          visual_bounds=rrb.VisualBounds2D(x_range=ALONGSIDE_X, y_range=ALONGSIDE_Y)),
        row_shares=[3, 2],
    )
    health = rrb.Tabs(
        ts("Bus: received per sim second [Hz]", "/bus/health/rate_hz", legend=True),
        ts("Bus: jitter p99 [ms]", "/bus/health/jitter_p99_ms", legend=True),
        ts("Bus: latency p99 [ms]", "/bus/health/latency_p99_ms", legend=True),
        ts("Bus: drops (sequence gaps)", "/bus/drops", legend=True),
        ts("Bus: overruns, stale, rejected", "/bus/health",
           ["/bus/health/overruns/**", "/bus/health/stale_inputs/**", "/bus/health/rejected/**"], legend=True),
    )
    motion = rrb.Tabs(
        ts(f"Main velocity, light: estimated · {XYPSI}", "/observer/velocity"),
        ts(f"Main acceleration, light: estimated · {XYPSI}", "/observer/acceleration"),
    )
    thrust = rrb.Tabs(
        ts(f"Supply thrust, light: commanded · {THRUST}", "/thrust/supply"),
        ts(f"Main thrust, light: commanded · {THRUST}", "/thrust/main"),
        *sea_tabs(ts, whole_run),
    )
    events = rrb.Vertical(
        rrb.StateTimelineView(name="Mode", origin="/events/mode", time_view=whole_run),
        rrb.TextLogView(name="Events: faults, mode changes", origin="/events/log"),
        row_shares=[3, 2],
    )
    plots = rrb.Grid(
        ts(f"Sync error e, light: measured · {XYPSI}", "/errors"),
        ts(f"Observer errors ẽ, η̃_s, η̃_m (lighter) · {XYPSI}", "/observer/errors"),
        motion,
        thrust,
        health,
        events,
        grid_columns=2,
    )
    return rrb.Blueprint(
        rrb.Horizontal(world, plots, column_shares=[2, 3]),
        rrb.TimePanel(timeline=TIMELINE, state="collapsed"),  # one line: the cursor and the controls
        rrb.SelectionPanel(state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
    )
