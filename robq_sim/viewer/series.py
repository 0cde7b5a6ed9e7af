"""Shared pieces of a recording: the timelines, the colours and the scalar series (a styled
Scalars entity that leaves out rows without a value)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import rerun as rr
from numpy.typing import NDArray

from robq_sim.arrays import Array

__all__ = ["AXIS_COLORS", "BOUND_COLOR", "COST_BOUND_COLOR", "LAMBDA_COLOR", "Extents", "Series",
           "axis_color", "range_start", "send_points", "send_series", "times"]

RGB = tuple[int, ...]

AXIS_COLORS: dict[str, RGB] = {"X": (230, 80, 70), "Y": (70, 170, 80), "Z": (60, 110, 220),
                               "x": (60, 110, 220)}
BOUND_COLOR: RGB = (150, 150, 150)
#: lambda and the cost bound are drawn in one plot: two colours apart from every axis colour.
LAMBDA_COLOR: RGB = (150, 70, 200)
COST_BOUND_COLOR: RGB = (235, 160, 20)
TRUE_COLOR: RGB = (40, 200, 90)
ESTIMATE_COLOR: RGB = (240, 140, 30)
MEASURED_COLOR: RGB = (200, 60, 200)


def axis_color(name: str) -> RGB:
    return AXIS_COLORS.get(name, (60, 110, 220))


def times(k: NDArray[np.int64], t: Array) -> list[rr.TimeColumn]:
    """The two timelines: ``step`` (sequence k) and ``sim_time`` (duration t s)."""
    return [rr.TimeColumn("step", sequence=np.asarray(k, dtype=np.int64)),
            rr.TimeColumn("sim_time", duration=np.asarray(t, dtype=float))]


@dataclass(frozen=True)
class Series:
    """A scalar series: entity path, legend name (with its unit), colour, line width (ui
    points), and how the viewer draws more samples than pixels (``aggregation``: Rerun's
    AggregationPolicy name; None: its default, the min/max per pixel column)."""

    path: str
    name: str
    color: RGB
    width: float = 1.5
    aggregation: str | None = None

    def style(self, rec: rr.RecordingStream) -> None:
        rec.log(self.path, rr.SeriesLines(names=[self.name], colors=[self.color],
                                          widths=[self.width],
                                          aggregation_policy=self.aggregation), static=True)


def range_start(steps: int) -> int:
    """The first step the plots' default y ranges are fitted to: a twentieth of the run,
    at least 3 and at most 50 steps in (the start transient of lambda and of the bounds
    would otherwise set the range)."""
    return int(min(50, max(3, int(steps) // 20)))


class Extents:
    """Running min / max per series path of the values at steps k >= ``k0`` (the plots'
    default y ranges)."""

    def __init__(self, k0: int) -> None:
        self.k0 = int(k0)
        self.lo: dict[str, float] = {}
        self.hi: dict[str, float] = {}

    def update(self, path: str, k: NDArray[np.int64], values: Array) -> None:
        v = np.asarray(values, dtype=float)[np.asarray(k) >= self.k0]
        v = v[np.isfinite(v)]
        if v.size:
            self.lo[path] = min(self.lo.get(path, math.inf), float(v.min()))
            self.hi[path] = max(self.hi.get(path, -math.inf), float(v.max()))

    def span(self, paths: Sequence[str], pad: float = 0.06) -> tuple[float, float] | None:
        """(lo, hi) over ``paths`` padded by ``pad`` of the span on each side (a flat
        series: +-``pad`` of its size, or +-1 at 0); None when none has a value."""
        lo = min((self.lo[p] for p in paths if p in self.lo), default=math.inf)
        hi = max((self.hi[p] for p in paths if p in self.hi), default=-math.inf)
        if not math.isfinite(lo) or not math.isfinite(hi):
            return None
        d = hi - lo
        if d <= 0:
            d = abs(hi) if hi != 0 else 1.0
        return lo - pad * d, hi + pad * d


def send_series(rec: rr.RecordingStream, path: str, k: NDArray[np.int64], t: Array,
                values: Array, extents: Extents | None = None) -> None:
    """Scalars at the steps where ``values`` (N,) is finite (and their extent noted)."""
    if extents is not None:
        extents.update(path, k, values)
    ok = np.isfinite(values)
    if np.any(ok):
        rec.send_columns(path, indexes=times(k[ok], t[ok]),
                         columns=rr.Scalars.columns(scalars=values[ok]))


def send_points(rec: rr.RecordingStream, path: str, k: NDArray[np.int64], t: Array,
                positions: Array, archetype: type[rr.Points2D] | type[rr.Points3D],
                labels: Sequence[str] | None = None) -> None:
    """One point per step (positions (N, 2 or 3)) where it is finite."""
    ok = np.all(np.isfinite(positions), axis=1)
    if not np.any(ok):
        return
    kw = {"positions": positions[ok]}
    if labels is not None:
        kw["labels"] = [lab for lab, o in zip(labels, ok, strict=True) if o]  # type: ignore[assignment]
    rec.send_columns(path, indexes=times(k[ok], t[ok]),
                     columns=archetype.columns(**kw).partition(np.ones(int(ok.sum()), int)))
