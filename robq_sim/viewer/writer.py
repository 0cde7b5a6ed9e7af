"""The recording writer: logs a run's table rows into a Rerun stream in consecutive batches.

Both paths use it: post hoc (:func:`robq_sim.viewer.record_run`, the whole saved table in
one batch) and live (:class:`robq_sim.viewer.live.LiveRecorder`, the steps a run has
finished since the last flush). Static content (geometry, styles, blueprint) is logged with
the first batch; the arm's feasible-set magnification is chosen at the first step after the
prior (k = 1), so rows before it are held back until that step arrives."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pyarrow as pa
import rerun as rr

from robq_sim.errors import InputError, ViewerError
from robq_sim.viewer.arm import ArmScene, auto_feasible_set_scale
from robq_sim.viewer.blueprint import build_blueprint, main_eye
from robq_sim.viewer.rows import check_columns, family, parse_axes, split_coupled
from robq_sim.viewer.series import Extents, range_start
from robq_sim.viewer.signals import AxisSignals, mm_states

__all__ = ["APPLICATION_ID", "DEFAULT_TRAIL_STEPS", "RecordingWriter", "open_stream"]

APPLICATION_ID = "robq-sim"
#: Length of the per-step tool trails (steps); 100 steps = 1 s at the arm's 10 ms period.
DEFAULT_TRAIL_STEPS = 100
_DEFAULT_PORT = 9876


def open_stream(*, path: Any = None, spawn: bool = False, connect: str | None = None,
                recording_id: str | None = None) -> rr.RecordingStream:
    """A RecordingStream with its sinks: an .rrd file, a spawned viewer, a viewer's gRPC
    address (``HOST:PORT`` or ``rerun+http://HOST:PORT/proxy``); at least one."""
    if path is None and not spawn and connect is None:
        raise InputError("recording: expected a sink (path=..., spawn=True or connect=ADDR), "
                         "found none")
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id)
    sinks: list[Any] = []
    if path is not None:
        from pathlib import Path

        out = Path(path)
        out.parent.mkdir(parents=True, exist_ok=True)
        if out.is_symlink():  # the sink would write through it: replace the link, not its target
            out.unlink()
        sinks.append(rr.FileSink(str(out)))
    if spawn:
        try:
            rec.spawn(port=_DEFAULT_PORT, connect=False)
        except (RuntimeError, OSError) as exc:
            raise ViewerError(f"--rerun-spawn: could not start a Rerun viewer ({exc}); "
                              f"expected the `rerun` viewer and a display") from exc
        sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{_DEFAULT_PORT}/proxy"))
    if connect is not None:
        url = connect if "://" in connect else f"rerun+http://{connect}/proxy"
        if all(getattr(s, "url", None) != url for s in sinks):
            sinks.append(rr.GrpcSink(url))
    rec.set_sinks(*sinks)
    return rec


def flush(rec: rr.RecordingStream, where: str) -> None:
    """Flush ``rec``; a viewer that is not there is a ViewerError naming ``where``."""
    try:
        rec.flush()
    except RuntimeError as exc:
        raise ViewerError(f"Rerun viewer at {where}: expected a viewer listening, found none "
                          f"({exc})") from exc


def check_options(trail_steps: Any, ellipse_points: Any, feasible_set_scale: Any) -> None:
    if not isinstance(trail_steps, int) or trail_steps < 1:
        raise InputError(f"trail_steps: expected a whole number >= 1, found {trail_steps!r}")
    if not isinstance(ellipse_points, int) or ellipse_points < 8:
        raise InputError(f"ellipse_points: expected a whole number >= 8, found {ellipse_points!r}")
    if feasible_set_scale is not None and not (
            isinstance(feasible_set_scale, (int, float)) and math.isfinite(feasible_set_scale)
            and feasible_set_scale > 0):
        raise InputError(f"feasible_set_scale: expected a finite number > 0, "
                         f"found {feasible_set_scale!r}")


class RecordingWriter:
    """Logs the rows of one run into ``rec``: call :meth:`write` with consecutive batches
    of rows (every loop's rows of the steps in the batch, steps in increasing order), then
    :meth:`close`. ``summary``: the run's summary or header (plant, axes' C, arm facts)."""

    def __init__(self, rec: rr.RecordingStream, summary: dict[str, Any], *,
                 feasible_set_scale: float | None = None,
                 trail_steps: int = DEFAULT_TRAIL_STEPS, ellipse_points: int = 64,
                 blueprint_at_close: bool = False) -> None:
        if not isinstance(summary, dict):
            raise InputError(f"summary: expected a dict, found {type(summary).__name__}")
        check_options(trail_steps, ellipse_points, feasible_set_scale)
        self.rec = rec
        self.summary = summary
        self.plant = str(summary.get("plant", "linear"))
        self.trail_steps = trail_steps
        self.ellipse_points = ellipse_points
        self.fixed_scale = None if feasible_set_scale is None else float(feasible_set_scale)
        self.signals: dict[str, AxisSignals] = {}
        self.arm: ArmScene | None = None
        self._pending: list[pa.Table] = []
        self.steps = 0
        # the plots' y ranges from the run after its start: known once every row is in, so
        # a post-hoc recording (blueprint_at_close) sends its blueprint last, with them
        self.blueprint_at_close = bool(blueprint_at_close)
        self.extents = Extents(range_start(int(summary.get("steps") or 0)))
        self._tool_points: list[np.ndarray] = []

    @property
    def started(self) -> bool:
        return bool(self.signals)

    def _start(self, table: pa.Table) -> None:
        cols = table.column_names
        n, m, p = len(family(cols, "x")), len(family(cols, "u")), len(family(cols, "y"))
        names = [str(a) for a in dict.fromkeys(table.column("axis").to_pylist())]
        axes_info = self.summary.get("axes", {})
        if self.plant == "arm":
            self.arm = ArmScene(self.summary, cols, names, trail_steps=self.trail_steps,
                                extents=self.extents)
        mm = mm_states(self.summary)
        for name in names:
            has_C = isinstance(axes_info, dict) and axes_info.get(name, {}).get("C") is not None
            self.signals[name] = AxisSignals(name, n, m, p, plant=self.plant,
                                             ellipse_points=self.ellipse_points, has_C=has_C,
                                             mm=mm, extents=self.extents)
        rec = self.rec
        if self.arm is not None:
            self.arm.log_static(rec)
        for sig in self.signals.values():
            sig.log_static(rec)
        if not self.blueprint_at_close:
            self._send_blueprint(table)
        if self.arm is None:
            self._log_info()

    def _send_blueprint(self, table: pa.Table | None) -> None:
        """The default layout; the main 3-D view frames the robot and the tool's points of
        ``table`` (or of the rows written so far)."""
        extra = None
        eye = None
        if self.arm is not None:
            pts = list(self._tool_points)
            if table is not None:
                pts.append(self.arm.tool_points(table))
            tool = np.concatenate(pts) if pts else self.arm.setpoint
            eye = main_eye(tool if np.any(np.isfinite(tool)) else self.arm.setpoint,
                           self.arm.tracker_pos, self.arm.base_pos)
            extra = {a: {f"{a}: tracker error y - x, +-r (um)": [s.path for s in series]}
                     for a, series in self.arm.tracker_series.items()}
        ranges = self.extents.span if self.blueprint_at_close else None
        dt = self.summary.get("dt")
        timeline = "sim_time" if isinstance(dt, (int, float)) and dt != 1.0 else "step"
        bp = build_blueprint([s.layout for s in self.signals.values()], plant=self.plant,
                             eye=eye, extra_plots=extra, ranges=ranges, timeline=timeline)
        self.rec.send_blueprint(bp, make_active=True, make_default=True)

    def write(self, table: pa.Table) -> None:
        """Log the rows of ``table`` (the steps after those already written)."""
        if not isinstance(table, pa.Table):
            raise InputError(f"table: expected a pyarrow.Table, found {type(table).__name__}")
        check_columns(table)
        if table.num_rows == 0:
            return
        if self.plant == "arm":  # one coupled loop over X, Y, Z is shown as the three axes
            table = split_coupled(table)
        if not self.started:
            self._start(table)
        if self.arm is not None and self.arm.scale is None:
            self._pending.append(table)
            table = pa.concat_tables(self._pending, promote_options="default")
            if not np.any(np.asarray(table.column("k").to_numpy()) >= 1):
                return  # hold the prior back until the first posterior fixes the scale
            self._pending = []
            self._fix_scale(table)
        self._write(table)

    def _fix_scale(self, table: pa.Table) -> None:
        assert self.arm is not None
        if self.fixed_scale is not None:
            scale = self.fixed_scale
        else:
            axes = parse_axes(table, self.summary)
            P00 = []
            for ax in axes:
                post = np.flatnonzero(ax.k >= 1)
                rows = post if post.size else np.arange(len(ax.k))
                P00.append(ax.P[rows[0], 0, 0] if rows.size else np.nan)
            scale = auto_feasible_set_scale(np.asarray([P00]))
        self.arm.scale = scale
        self.rec.log("world/tool/feasible_set_scale", rr.Scalars([float(scale)]), static=True)
        self._log_info()

    def _write(self, table: pa.Table) -> None:
        axes = parse_axes(table, self.summary)
        for ax in axes:
            sig = self.signals.get(ax.name)
            if sig is None:
                raise InputError(f"trajectory rows: expected the loops {list(self.signals)}, "
                                 f"found {ax.name!r}")
            sig.write(self.rec, ax)
        if self.arm is not None:
            self.arm.write(self.rec, table, axes)
            if self.blueprint_at_close:
                self._tool_points.append(self.arm.tool_points(table))
        self.steps += len(set(np.asarray(table.column("k").to_numpy()).tolist()))

    def close(self) -> None:
        """Log what is held back (a run that ended at the prior), and the blueprint when it
        comes last."""
        if self._pending:
            table = pa.concat_tables(self._pending, promote_options="default")
            self._pending = []
            self._fix_scale(table)
            self._write(table)
        if self.blueprint_at_close and self.started:
            self._send_blueprint(None)
            self._tool_points = []

    def _log_info(self) -> None:
        s = self.summary
        lines = [f"# robq-sim run: {s.get('scenario', '?')}", "",
                 f"plant: {s.get('plant', '?')}, seed {s.get('seed', '?')}, "
                 f"controller {s.get('controller', '?')}, backend {s.get('backend', '?')}, "
                 f"dt {s.get('dt', '?')} s", ""]
        if self.arm is not None and self.arm.scale is not None:
            lines += [f"**Arm and tool (m)**: `world/tool/feasible_set` is the box of the X/Y/Z "
                      f"position intervals (half-widths sqrt(P_0_0)), **magnified "
                      f"{self.arm.scale:g}x** about the estimate; the true box is micrometres wide.",
                      "",
                      "**Tool close-up (um)**: follows the estimate; everything in it is at true "
                      "size, in um: the same box, the true point, the reading and the tracker's "
                      "bound box +-r about it, an arrow towards the tracker. The robot is hidden.",
                      ""]
        lines += ["**Phase planes** (`axes/<axis>/phase`): the error x - xhat of the first two "
                  "states, each divided by its own half-width sqrt(P_ii), so the feasible set "
                  "is the ellipse inscribed in the unit box and the true point must lie inside "
                  "it. The labels at +1 give what 1 stands for at this step.", "",
                  "**Error plots** start at k = 1 (the k = 0 row is the prior). On the arm the "
                  "position and tracker errors are in um, the velocity error in mm/s, u in mm.",
                  "",
                  f"**Plot ranges** (post hoc) are fitted to the steps k >= {self.extents.k0}, so "
                  "the start transient of lambda and the bounds does not set them; double-click "
                  "a plot to see all of it. Where there are more steps than pixels, **u** is drawn "
                  "as its average per pixel column (zoom in for every step), the others as min/max.",
                  "", "Timelines: `step` (k) and `sim_time` (t, s)."]
        self.rec.log("info", rr.TextDocument("\n".join(lines), media_type="text/markdown"),
                     static=True)
