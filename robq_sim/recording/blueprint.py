"""The default layout a recording opens on.

Arm runs: left, the 3-D view framed on the tool (tabs with the About text) over the close-up
that follows the estimate (um, robot hidden); right, one tab per axis with its time series
and its normalised phase plane, two columns. Linear runs: the same tab, About beside.
The side panels start collapsed so that the data has the room."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import rerun.blueprint as rrb
from numpy.typing import NDArray

from robq_sim.recording.signals import PHASE_EXTENT, AxisLayout

__all__ = ["CLOSEUP_EYE_UM", "build_blueprint", "main_eye"]

Array = NDArray[np.float64]

#: Close-up camera, um from the estimate: in front (-y), to the left (-x), above (+z).
CLOSEUP_EYE_UM = (-60.0, -100.0, 55.0)


def main_eye(setpoint_m: Array, tracker_m: Array) -> tuple[Array, Array]:
    """(eye position, look target) in m for the main 3-D view: about 0.35 m from the tool,
    behind it as seen from the tracker, to the robot's front (-y) and at the tool's height
    (the flange points down, so a view from above hides the tool behind the wrist), looking
    past the tool towards the tracker: the tool near the centre, the beam and the tracker
    head beyond it."""
    tool = np.asarray(setpoint_m, dtype=float).reshape(3)
    tracker = np.asarray(tracker_m, dtype=float).reshape(3)
    d = tracker - tool
    along = np.array([d[0], d[1], 0.0]) / max(float(np.hypot(d[0], d[1])), 1e-9)
    side = np.cross(along, [0.0, 0.0, 1.0])  # horizontal, perpendicular to the beam
    if side[1] > 0:  # the robot's front (-y), as MuJoCo's scene is built
        side = -side
    eye = tool - 0.24 * along + 0.26 * side + np.array([0.0, 0.0, -0.02])
    return eye, tool + 0.08 * d


def _series_view(title: str, paths: Sequence[str], origin: str) -> rrb.TimeSeriesView:
    return rrb.TimeSeriesView(origin=origin, contents=list(paths), name=title,
                              plot_legend=rrb.PlotLegend(visible=False))


def _axis_tab(layout: AxisLayout, extra: dict[str, Sequence[str]]) -> rrb.Grid:
    """One loop's tab: its time series and its phase plane, two columns."""
    s = f"signals/{layout.name}"
    views: list[Any] = [_series_view(title, [sr.path for sr in series], s)
                        for title, series in layout.plots.items()]
    views += [_series_view(title, paths, s) for title, paths in extra.items()]
    if layout.phase:
        views.append(_phase_view(layout.name))
    return rrb.Grid(*views, grid_columns=2, name=f"{layout.name}")


def _phase_view(name: str) -> rrb.Spatial2DView:
    e = PHASE_EXTENT
    return rrb.Spatial2DView(origin=f"axes/{name}", name=f"{name} phase",
                             visual_bounds=rrb.VisualBounds2D(x_range=[-e - 0.4, e + 1.2],
                                                              y_range=[-e - 0.4, e + 0.4]))


def build_blueprint(layouts: Sequence[AxisLayout], *, plant: str,
                    eye: tuple[Array, Array] | None = None,
                    extra_plots: dict[str, dict[str, Sequence[str]]] | None = None) -> rrb.Blueprint:
    """The default blueprint for loops ``layouts``; on the arm ``eye`` = (position, look
    target) m of the main 3-D view and ``extra_plots`` = {axis: {title: series paths}} (the
    tracker error)."""
    extra_plots = extra_plots or {}
    tabs = [_axis_tab(lay, extra_plots.get(lay.name, {})) for lay in layouts]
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
        left = rrb.Vertical(rrb.Tabs(main, info), closeup, row_shares=[3, 2])
        layout = rrb.Horizontal(left, right, column_shares=[1, 1])
    else:
        layout = rrb.Horizontal(right, info, column_shares=[4, 1])
    return rrb.Blueprint(layout, rrb.BlueprintPanel(state="collapsed"),
                         rrb.SelectionPanel(state="collapsed"),
                         rrb.TimePanel(state="collapsed"))
