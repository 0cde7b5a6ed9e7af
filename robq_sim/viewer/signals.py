"""Per-loop entities: the time series under ``signals/<axis>`` and the normalised phase
plane under ``axes/<axis>/phase``, logged batch by batch.

Units. On the arm the position error and its bound are shown in um (state mm x 1000, entity
``error_position_um``), the velocity error in mm/s, u in mm. Elsewhere the state's own units.
Error plots start at k = 1: the k = 0 row is the prior (10 mm on the arm), which would set
the plot's range and hide the +-sqrt(P_0_0) band (tens of um)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import rerun as rr

from robq_sim.arrays import Array
from robq_sim.viewer.rows import AxisRows
from robq_sim.viewer.series import (
    BOUND_COLOR,
    COST_BOUND_COLOR,
    ESTIMATE_COLOR,
    LAMBDA_COLOR,
    TRUE_COLOR,
    Extents,
    Series,
    axis_color,
    send_points,
    send_series,
    times,
)

__all__ = ["AxisLayout", "AxisSignals", "mm_states", "normalised_ellipse"]


#: Extent of the normalised phase plane's drawn axes (units of sqrt(P_ii)).
PHASE_EXTENT = 1.5


@dataclass(frozen=True)
class AxisLayout:
    """What one loop's views show: the series per plot (title -> series) and the units."""

    name: str
    plots: dict[str, tuple[Series, ...]]
    phase: bool


def _component_names(n: int) -> list[str]:
    return ["position", "velocity"] if n == 2 else [f"x{i}" for i in range(n)]


def mm_states(summary: dict[str, Any]) -> bool:
    """Whether the run's states are [position mm, velocity mm/s] with u in mm: the arm, and
    the paper's Example 2 (one Cartesian axis in mm, its scenario file says so)."""
    return summary.get("plant") == "arm" or summary.get("scenario") == "paper-example2"


def _units(mm: bool, n: int) -> list[tuple[str, float]]:
    """(unit label, factor from state units) per state component for display."""
    if mm and n == 2:
        return [("um", 1000.0), ("mm/s", 1.0)]
    return [("", 1.0)] * n


def _unit(u: str) -> str:
    return f" ({u})" if u else ""


def normalised_ellipse(P: Array, npts: int) -> Array:
    """Boundary (npts + 1, 2), closed, of E(0, P) in the coordinates z_i / sqrt(P_ii) (the
    ellipse of the correlation matrix, inscribed in the unit box); NaN rows if P is not
    finite or a diagonal entry is not > 0."""
    d = np.sqrt(np.diag(P)) if np.all(np.isfinite(P)) else np.full(2, np.nan)
    if not (np.all(np.isfinite(d)) and np.all(d > 0)):
        return np.full((npts + 1, 2), np.nan)
    R = P / np.outer(d, d)
    w, V = np.linalg.eigh(0.5 * (R + R.T))
    L = V * np.sqrt(np.clip(w, 0.0, None))
    th = np.linspace(0.0, 2.0 * math.pi, npts + 1)
    th[-1] = 0.0
    return (L @ np.stack([np.cos(th), np.sin(th)])).T


class AxisSignals:
    """Series and phase plane of the loop ``name`` (n states, m inputs, p outputs)."""

    def __init__(self, name: str, n: int, m: int, p: int, *, plant: str, ellipse_points: int,
                 has_C: bool, mm: bool | None = None, extents: Extents | None = None) -> None:
        self.name, self.n, self.m, self.p, self.plant = name, n, m, p, plant
        self.ellipse_points = ellipse_points
        self.mm = plant == "arm" if mm is None else bool(mm)
        self.units = _units(self.mm, n)
        self.comps = _component_names(n)
        self.measurement = plant != "arm" and p == 1 and has_C
        self.extents = extents
        s, c = f"signals/{name}", axis_color(name)
        plots: dict[str, tuple[Series, ...]] = {}
        u_unit = " (mm)" if self.mm else ""
        # u: the average per pixel column where the viewer has more samples than pixels (a
        # line through a chattering u, not a filled block); zoom in for every step
        if m == 1:
            plots[f"{name}: u{u_unit}"] = (Series(f"{s}/u", f"{name} u{u_unit}", c, 1.2, "Average"),)
        else:
            plots[f"{name}: u{u_unit}"] = tuple(Series(f"{s}/u_{i}", f"{name} u_{i}{u_unit}", c, 1.2,
                                                       "Average") for i in range(m))
        plots[f"{name}: cost bound (one-step, worst case)"] = (
            Series(f"{s}/cost_bound", f"{name} cost bound (one-step, worst case)",
                   COST_BOUND_COLOR, 1.5),)
        plots[f"{name}: lambda (SDP multiplier)"] = (
            Series(f"{s}/lambda", f"{name} lambda (SDP multiplier)", LAMBDA_COLOR, 1.5),)
        for i, comp in enumerate(self.comps):
            unit, _ = self.units[i]
            base = f"{s}/error_{comp}" + ("_um" if unit == "um" else "")
            plots[f"{name}: {comp} error, +-sqrt(P_{i}{i}){_unit(unit)}"] = (
                Series(base, f"{name} {comp} error{_unit(unit)}", c),
                Series(f"{base}_bound_plus", f"+sqrt(P_{i}{i}){_unit(unit)}", BOUND_COLOR, 1.0),
                Series(f"{base}_bound_minus", f"-sqrt(P_{i}{i}){_unit(unit)}", BOUND_COLOR, 1.0))
        if self.measurement:
            base = f"{s}/measurement_error"
            y_unit = " (mm)" if self.mm else ""
            plots[f"{name}: y - Cx, +-sqrt(V){y_unit}"] = (
                Series(base, f"{name} y - Cx{y_unit}", c),
                Series(f"{base}_bound_plus", f"+sqrt(V){y_unit}", BOUND_COLOR, 1.0),
                Series(f"{base}_bound_minus", f"-sqrt(V){y_unit}", BOUND_COLOR, 1.0))
        self.layout = AxisLayout(name, plots, phase=n >= 2)

    # ------------------------------------------------------------------ static

    def log_static(self, rec: rr.RecordingStream) -> None:
        for series in self.layout.plots.values():
            for sr in series:
                sr.style(rec)
        if not self.layout.phase:
            return
        ph = f"axes/{self.name}/phase"
        E = PHASE_EXTENT
        rec.log(ph, rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)  # vertical axis up
        tick = 0.04
        strips = [[[-E, 0], [E, 0]], [[0, -E], [0, E]]]
        for v in (-1.0, 1.0):
            strips += [[[v, -tick], [v, tick]], [[-tick, v], [tick, v]]]
        rec.log(f"{ph}/frame", rr.LineStrips2D(strips, colors=[(170, 170, 170)],
                                               radii=[rr.Radius.ui_points(1.0)]), static=True)
        box = [[-1, -1], [1, -1], [1, 1], [-1, 1], [-1, -1]]
        rec.log(f"{ph}/unit_box", rr.LineStrips2D([box], colors=[(110, 110, 110)],
                                                  radii=[rr.Radius.ui_points(0.5)]), static=True)
        (u0, _), (u1, _) = self.units[0], self.units[1]
        # a legend for the dots, right of the plane
        rec.log(f"{ph}/legend", rr.Points2D(
            [[E + 0.6, 1.0], [E + 0.6, 0.4]], colors=[TRUE_COLOR, ESTIMATE_COLOR],
            radii=[rr.Radius.ui_points(4.0)], labels=["true x", "estimate, set E"],
            show_labels=True), static=True)
        rec.log(f"{ph}/estimate", rr.Points2D([[0.0, 0.0]], colors=[ESTIMATE_COLOR],
                                              radii=[rr.Radius.ui_points(3.0)]), static=True)
        rec.log(f"{ph}/true", rr.Points2D.from_fields(colors=[TRUE_COLOR],
                                                      radii=[rr.Radius.ui_points(5.0)]), static=True)
        rec.log(f"{ph}/feasible_set", rr.LineStrips2D.from_fields(
            colors=[ESTIMATE_COLOR], radii=[rr.Radius.ui_points(1.5)]), static=True)
        rec.log(f"{ph}/scale", rr.Points2D.from_fields(radii=[0.0], colors=[(120, 120, 120)],
                                                       show_labels=True), static=True)
        self._scale_units = (u0, u1)

    # ------------------------------------------------------------------ per batch

    def write(self, rec: rr.RecordingStream, ax: AxisRows) -> None:
        k, t = ax.k, ax.t
        ext = self.extents
        plots = list(self.layout.plots.values())
        for i, sr in enumerate(plots[0]):
            send_series(rec, sr.path, k, t, ax.u[:, i], ext)
        (bound,), (lam,) = plots[1], plots[2]
        send_series(rec, bound.path, k, t, ax.bound, ext)
        send_series(rec, lam.path, k, t, ax.lam, ext)
        post = k >= 1  # the prior row k = 0 is left out of the error plots
        for i in range(self.n):
            _, f = self.units[i]
            err, plus, minus = plots[3 + i]
            e = np.where(post, (ax.x[:, i] - ax.xhat[:, i]) * f, np.nan)
            b = np.where(post, np.sqrt(np.clip(ax.P[:, i, i], 0.0, None)) * f, np.nan)
            send_series(rec, err.path, k, t, e, ext)
            send_series(rec, plus.path, k, t, b, ext)
            send_series(rec, minus.path, k, t, -b, ext)
        if self.measurement and ax.C is not None and ax.C.shape == (1, self.n):
            err, plus, minus = plots[3 + self.n]
            e = ax.y[:, 0] - ax.x @ ax.C[0]
            b = np.where(np.isfinite(e), np.sqrt(np.clip(ax.V[:, 0, 0], 0.0, None)), np.nan)
            send_series(rec, err.path, k, t, e, ext)
            send_series(rec, plus.path, k, t, b, ext)
            send_series(rec, minus.path, k, t, -b, ext)
        if self.layout.phase:
            self._write_phase(rec, ax)

    def _write_phase(self, rec: rr.RecordingStream, ax: AxisRows) -> None:
        ph = f"axes/{self.name}/phase"
        k, t, N = ax.k, ax.t, len(ax.k)
        P2 = ax.P[:, :2, :2]
        sig = np.sqrt(np.clip(np.diagonal(P2, axis1=1, axis2=2), 0.0, None))  # (N, 2)
        with np.errstate(divide="ignore", invalid="ignore"):
            z = np.where(sig > 0, (ax.x[:, :2] - ax.xhat[:, :2]) / sig, np.nan)
        send_points(rec, f"{ph}/true", k, t, z, rr.Points2D)
        strips = [normalised_ellipse(P2[i], self.ellipse_points) for i in range(N)]
        ok = np.array([np.all(np.isfinite(e)) for e in strips], dtype=bool)
        if np.any(ok):
            good = [e for e, o in zip(strips, ok, strict=True) if o]
            rec.send_columns(f"{ph}/feasible_set", indexes=times(k[ok], t[ok]),
                             columns=rr.LineStrips2D.columns(strips=good).partition(
                                 np.ones(len(good), int)))
        # each axis' name and what 1 stands for at this step, under and over the unit box
        u0, u1 = self._scale_units
        f0, f1 = self.units[0][1], self.units[1][1]
        c0, c1 = self.comps[0], self.comps[1]
        ok_s = np.all(np.isfinite(sig), axis=1)
        if np.any(ok_s):
            idx = np.flatnonzero(ok_s)
            labels = []
            for i in idx:
                labels += [f"{c0} error / {sig[i, 0] * f0:.3g}{(' ' + u0) if u0 else ''} ->",
                           f"^ {c1} error / {sig[i, 1] * f1:.3g}{(' ' + u1) if u1 else ''}"]
            pos = np.tile(np.array([[0.0, -1.15], [0.0, PHASE_EXTENT + 0.05]]), (len(idx), 1))
            rec.send_columns(f"{ph}/scale", indexes=times(k[idx], t[idx]),
                             columns=rr.Points2D.columns(positions=pos, labels=labels).partition(
                                 np.full(len(idx), 2)))
