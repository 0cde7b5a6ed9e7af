"""A laser tracker with a distance-dependent, bounded (non-stochastic in the analysis) error.

The tracker at ``position_m`` reads the tool position (world frame, mm) with an error ``e``
bounded in Euclidean norm by

    r = base_mm + per_metre_mm * d        (mm; d = tracker-to-tool distance in m)

i.e. 15 um + 5 um per metre by default (r = 0.020 mm at 1 m, 0.0225 mm at 1.5 m).

Per-axis noise bound: every component satisfies |e_j| <= |e| <= r, so the per-axis
measurement-noise bound of the set-membership filter is ``V(k) = r(k)^2`` mm^2 (the scalar
constraint v_j(k)^2 / V(k) <= 1 holds for each axis separately); :meth:`LaserTracker.V`
returns it.

Error models (``model``):

* ``"uniform"``: uniform in the ball of radius r;
* ``"sphere"``: uniform on the sphere of radius r (|e| = r exactly);
* ``"worst"``: |e| = r along a caller-supplied direction (e.g. the one that hurts the
  controller most); if none is given, along the sign vector (1, 1, 1)/sqrt(3), so each axis
  error is r/sqrt(3).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from robq_sim.arrays import Array
from robq_sim.checks import as_scalar, as_vector
from robq_sim.errors import InputError

__all__ = ["TRACKER_MODELS", "LaserTracker"]

TRACKER_MODELS: tuple[str, ...] = ("uniform", "sphere", "worst")
_DEFAULT_WORST = np.full(3, 1.0 / math.sqrt(3.0))


class LaserTracker:
    """``LaserTracker(position_m (3,), base_mm=0.015, per_metre_mm=0.005, model="uniform")``."""

    def __init__(
        self,
        position_m: ArrayLike,
        base_mm: float = 0.015,
        per_metre_mm: float = 0.005,
        model: str = "uniform",
    ):
        self.position_m = as_vector("position_m", position_m, 3)
        self.base_mm = as_scalar("base_mm", base_mm, nonnegative=True)
        self.per_metre_mm = as_scalar("per_metre_mm", per_metre_mm, nonnegative=True)
        if not isinstance(model, str) or model not in TRACKER_MODELS:
            raise InputError(f"model: expected one of {list(TRACKER_MODELS)}, found {model!r}")
        self.model = model

    def __repr__(self) -> str:
        return (
            f"LaserTracker(position_m={self.position_m.tolist()}, base_mm={self.base_mm:g}, "
            f"per_metre_mm={self.per_metre_mm:g}, model={self.model!r})"
        )

    def distance_m(self, tool_pos_m: ArrayLike) -> float:
        """Tracker-to-tool distance (m); ``tool_pos_m`` (3,) m."""
        return self._distance(as_vector("tool_pos_m", tool_pos_m, 3))

    def radius_mm(self, tool_pos_m: ArrayLike) -> float:
        """Error bound r (mm) at tool position ``tool_pos_m`` (3,) m."""
        return self.radius_of(as_vector("tool_pos_m", tool_pos_m, 3))

    def V(self, tool_pos_m: ArrayLike) -> float:
        """Per-axis noise bound V = r^2 (mm^2) at ``tool_pos_m`` (3,) m."""
        r = self.radius_mm(tool_pos_m)
        return r * r

    def measure(
        self,
        tool_pos_m: ArrayLike,
        rng: np.random.Generator,
        worst_direction: ArrayLike | None = None,
    ) -> tuple[Array, float]:
        """One reading: ``(reading_mm (3,), r_mm)``, reading = 1000 * tool_pos_m + e, |e| <= r.

        ``rng`` is used by the "uniform" and "sphere" models; ``worst_direction`` (3,), any
        non-zero vector (normalised here), is used by the "worst" model only.
        """
        p = as_vector("tool_pos_m", tool_pos_m, 3)
        if not isinstance(rng, np.random.Generator):
            raise InputError(f"rng: expected a numpy.random.Generator, found {type(rng).__name__}")
        r = self.radius_of(p)
        return self.reading_of(p, r, rng, worst_direction), r

    # ---------------------------------------------------------------- checked-input kernels
    # For a plant that reads the tool position from its own validated, finite physics state
    # (float64 (3,)): the same arithmetic as the public methods, without their input checks.
    def _distance(self, p: Array) -> float:
        d = p - self.position_m
        return math.sqrt(d.dot(d))  # np.linalg.norm of a real vector, to the bit

    def radius_of(self, p: Array) -> float:
        """r (mm) at tool position ``p``, a float64 (3,) m already checked finite."""
        return self.base_mm + self.per_metre_mm * self._distance(p)

    def reading_of(self, p: Array, r: float, rng: np.random.Generator,
                   worst_direction: ArrayLike | None = None) -> Array:
        """The reading (3,) mm of :meth:`measure` at a checked ``p`` with its radius ``r``
        (:meth:`radius_of`); the same draws from ``rng``."""
        return np.array(self.reading_list(p, r, rng, worst_direction))

    def reading_list(self, p: Array, r: float, rng: np.random.Generator,
                     worst_direction: ArrayLike | None = None,
                     offset_mm: Array | None = None) -> list[float]:
        """:meth:`reading_of` minus ``offset_mm`` (3,) mm (None: nothing subtracted), as three
        floats: the same draws and the same float64 operations element by element (a
        numpy expression of (3,) arrays rounds each element as these scalars do)."""
        if self.model == "worst":
            w0, w1, w2 = self._worst(worst_direction).tolist()
            e0, e1, e2 = r * w0, r * w1, r * w2
        else:
            g = rng.standard_normal(3)
            n = math.sqrt(g.dot(g))
            while n == 0.0:  # probability zero; keeps the direction well defined
                g = rng.standard_normal(3)
                n = math.sqrt(g.dot(g))
            rho = r if self.model == "sphere" else r * float(rng.random()) ** (1.0 / 3.0)
            s = rho / n
            g0, g1, g2 = g.tolist()
            e0, e1, e2 = g0 * s, g1 * s, g2 * s
        p0, p1, p2 = p.tolist()
        y = [p0 * 1000.0 + e0, p1 * 1000.0 + e1, p2 * 1000.0 + e2]
        if offset_mm is None:
            return y
        o0, o1, o2 = offset_mm.tolist()
        return [y[0] - o0, y[1] - o1, y[2] - o2]

    @staticmethod
    def _worst(direction: Any) -> Array:
        if direction is None:
            return _DEFAULT_WORST.copy()
        v = as_vector("worst_direction", direction, 3)
        n = float(np.linalg.norm(v))
        if n == 0.0:
            raise InputError("worst_direction: expected a non-zero vector, found [0, 0, 0]")
        return v / n
