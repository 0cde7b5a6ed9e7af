"""The default layout a recording opens on.

Arm runs: left, the 3-D view of the robot and the tool (tabs with the About text) over the
close-up that follows the estimate (um, robot hidden) and the normalised phase planes (a
tab per axis); right, two tabs per axis with its time series, one column. Linear runs: the
axis tab (time series and phase plane), About beside. The side panels start collapsed so
that the data has the room; the time series' y ranges are fitted to the run after its start
(:func:`robq_sim.viewer.series.range_start`) and widened to show decade ticks
(:func:`tick_range`)."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import rerun.blueprint as rrb

from robq_sim.arrays import Array
from robq_sim.viewer.signals import PHASE_EXTENT, AxisLayout

__all__ = ["CLOSEUP_EYE_UM", "build_blueprint", "main_eye", "tick_range"]


#: Close-up camera, um from the estimate: in front (-y), to the left (-x), above (+z).
CLOSEUP_EYE_UM = (-60.0, -100.0, 55.0)


#: Main 3-D view: distance (m) of the camera from its look target, its elevation (deg) and
#: its azimuth from the robot's front (-y), towards the tracker's side (deg).
MAIN_EYE_DISTANCE_M = 1.0
MAIN_EYE_ELEVATION_DEG = 22.0
MAIN_EYE_AZIMUTH_DEG = 20.0
#: Where the main view looks: this share of the way from the robot's upper arm to the tool.
MAIN_EYE_TOOL_SHARE = 0.6
#: Height (m) above the base of the point on the robot the look target leans towards.
_ROBOT_MID_M = 0.3


def main_eye(tool_m: Array, tracker_m: Array, base_m: Array | None = None) -> tuple[Array, Array]:
    """(eye position, look target) in m for the main 3-D view: the whole robot and the tool
    in frame. ``tool_m``: the tool's position (3,), or the points it visits (N, 3) (a path:
    their bounding box's centre is used); ``base_m``: the robot's base (default the origin).
    The target lies :data:`MAIN_EYE_TOOL_SHARE` of the way from the robot's middle to the
    tool; the camera is :data:`MAIN_EYE_DISTANCE_M` from it, in front of the robot (-y),
    turned :data:`MAIN_EYE_AZIMUTH_DEG` towards the tracker and raised
    :data:`MAIN_EYE_ELEVATION_DEG`, so the beam leaves the frame towards the tracker."""
    pts = np.asarray(tool_m, dtype=float).reshape(-1, 3)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    tool = 0.5 * (pts.min(axis=0) + pts.max(axis=0))
    base = np.zeros(3) if base_m is None else np.asarray(base_m, dtype=float).reshape(3)
    tracker = np.asarray(tracker_m, dtype=float).reshape(3)
    robot_mid = base + np.array([0.0, 0.0, _ROBOT_MID_M])
    target = robot_mid + MAIN_EYE_TOOL_SHARE * (tool - robot_mid)
    side = 1.0 if tracker[0] >= target[0] else -1.0  # turn towards the tracker's side (x)
    az = math.radians(MAIN_EYE_AZIMUTH_DEG) * side
    el = math.radians(MAIN_EYE_ELEVATION_DEG)
    direction = np.array([math.sin(az) * math.cos(el), -math.cos(az) * math.cos(el), math.sin(el)])
    return target + MAIN_EYE_DISTANCE_M * direction, target


#: The y range of a view from its series paths (None: the viewer's automatic range).
Ranges = Callable[[Sequence[str]], "tuple[float, float] | None"]


def tick_range(lo: float, hi: float) -> tuple[float, float]:
    """``(lo, hi)`` widened, where needed, to the multiples of the decade step 10^floor(log10(
    hi - lo)) around it, so that at least three decade ticks fall inside: the viewer labels
    decade ticks only, and a range such as +-62 would show the label 0 alone."""
    span = hi - lo
    if not (math.isfinite(span) and span > 0):
        return lo, hi
    step = 10.0 ** math.floor(math.log10(span))
    inside = math.floor(hi / step) - math.ceil(lo / step) + 1
    if inside >= 3:
        return lo, hi
    lo2, hi2 = math.floor(lo / step) * step, math.ceil(hi / step) * step
    if math.floor(hi2 / step) - math.ceil(lo2 / step) + 1 < 3:  # still 2: the half step
        step /= 2.0
        lo2, hi2 = math.floor(lo / step) * step, math.ceil(hi / step) * step
    return lo2, hi2


def _series_view(title: str, paths: Sequence[str], origin: str,
                 ranges: Ranges | None = None) -> rrb.TimeSeriesView:
    span = ranges(paths) if ranges is not None else None
    axis_y = rrb.ScalarAxis(range=tick_range(*span), zoom_lock=False) if span is not None else None
    return rrb.TimeSeriesView(origin=origin, contents=list(paths), name=title,
                              plot_legend=rrb.PlotLegend(visible=False), axis_y=axis_y)


#: Time series per tab in one column: the viewer labels a time tick only some 60-80 px
#: from the next (a run of 10^n s has ten decade ticks across the plot, so a plot needs
#: ~700 px of width) and a value tick some 25 px from the next (~250 px of height).
SERIES_PER_TAB = 3


def _axis_tabs(layout: AxisLayout, extra: dict[str, Sequence[str]],
               ranges: Ranges | None = None, phase: bool = True) -> list[Any]:
    """One loop's tabs: its time series and its phase plane in two columns (``phase``), or
    its time series in one column, :data:`SERIES_PER_TAB` per tab: "X" holds u and the
    state errors, "X cost, tracker" the cost bound, lambda and the tracker error."""
    s = f"signals/{layout.name}"
    items = [(title, [sr.path for sr in series]) for title, series in layout.plots.items()]
    items += list(extra.items())
    if layout.phase and phase:
        views: list[Any] = [_series_view(title, paths, s, ranges) for title, paths in items]
        views.append(_phase_view(layout.name))
        return [rrb.Grid(*views, grid_columns=2, name=f"{layout.name}")]
    cost = [it for it in items if "cost bound" in it[0] or "lambda" in it[0] or "tracker" in it[0]]
    state = [it for it in items if it not in cost]
    tabs = []
    for group, suffix in ((state, ""), (cost, " cost, tracker")):
        for i in range(0, len(group), SERIES_PER_TAB):
            part = group[i:i + SERIES_PER_TAB]
            name = f"{layout.name}{suffix}" + (f" {i // SERIES_PER_TAB + 1}" if i else "")
            tabs.append(rrb.Vertical(*(_series_view(t, p, s, ranges) for t, p in part), name=name))
    return tabs


def _phase_view(name: str) -> rrb.Spatial2DView:
    e = PHASE_EXTENT
    return rrb.Spatial2DView(origin=f"axes/{name}", name=f"{name} phase",
                             visual_bounds=rrb.VisualBounds2D(x_range=[-e - 0.4, e + 1.2],
                                                              y_range=[-e - 0.4, e + 0.4]))


def build_blueprint(layouts: Sequence[AxisLayout], *, plant: str,
                    eye: tuple[Array, Array] | None = None,
                    extra_plots: dict[str, dict[str, Sequence[str]]] | None = None,
                    ranges: Ranges | None = None, timeline: str = "step") -> rrb.Blueprint:
    """The default blueprint for loops ``layouts``; on the arm ``eye`` = (position, look
    target) m of the main 3-D view and ``extra_plots`` = {axis: {title: series paths}} (the
    tracker error). ``ranges``: each time series view's y range from its series paths
    (None: automatic); ``timeline``: the one the viewer opens on (``sim_time`` labels its
    axis in seconds)."""
    extra_plots = extra_plots or {}
    arm = plant == "arm"  # the arm's phase planes go under the 3-D view: wider time series
    tabs = [tab for lay in layouts
            for tab in _axis_tabs(lay, extra_plots.get(lay.name, {}), ranges, phase=not arm)]
    right: Any = rrb.Tabs(*tabs) if len(tabs) > 1 else tabs[0]
    info = rrb.TextDocumentView(origin="info", name="About")
    if plant == "arm":
        eye_ctl = None
        if eye is not None:
            eye_ctl = rrb.EyeControls3D(position=eye[0], look_target=eye[1], eye_up=[0.0, 0.0, 1.0])
        main = rrb.Spatial3DView(origin="world", name="Arm and tool (m)", eye_controls=eye_ctl,
                                 contents=["+ $origin/**", "- /world/tool/closeup/**"])
        closeup = rrb.Spatial3DView(
            origin="world/tool/closeup", name="Tool close-up, follows the estimate (um)",
            eye_controls=rrb.EyeControls3D(position=CLOSEUP_EYE_UM, look_target=[0.0, 0.0, 0.0],
                                           eye_up=[0.0, 0.0, 1.0]),
            line_grid=rrb.LineGrid3D(visible=False))
        phases = [_phase_view(lay.name) for lay in layouts if lay.phase]
        bottom: Any = closeup
        if phases:
            bottom = rrb.Horizontal(closeup, rrb.Tabs(*phases) if len(phases) > 1 else phases[0])
        left = rrb.Vertical(rrb.Tabs(main, info), bottom, row_shares=[3, 2])
        layout = rrb.Horizontal(left, right, column_shares=[2, 3])  # 60 % of the width: time
    else:
        layout = rrb.Horizontal(right, info, column_shares=[4, 1])
    return rrb.Blueprint(layout, rrb.BlueprintPanel(state="collapsed"),
                         rrb.SelectionPanel(state="collapsed"),
                         rrb.TimePanel(state="collapsed", timeline=timeline))
