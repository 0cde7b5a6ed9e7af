"""Shared pieces of a recording: the timelines, the colours and the scalar series (a styled
Scalars entity that leaves out rows without a value)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import rerun as rr
from numpy.typing import NDArray

__all__ = ["AXIS_COLORS", "BOUND_COLOR", "COST_BOUND_COLOR", "LAMBDA_COLOR", "Series",
           "axis_color", "send_points", "send_series", "times"]

Array = NDArray[np.float64]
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
    """A scalar series: entity path, legend name (with its unit), colour, line width (ui points)."""

    path: str
    name: str
    color: RGB
    width: float = 1.5

    def style(self, rec: rr.RecordingStream) -> None:
        rec.log(self.path, rr.SeriesLines(names=[self.name], colors=[self.color],
                                          widths=[self.width]), static=True)


def send_series(rec: rr.RecordingStream, path: str, k: NDArray[np.int64], t: Array,
                values: Array) -> None:
    """Scalars at the steps where ``values`` (N,) is finite."""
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
