"""Path tasks: the tool follows a straight line or a circle in a plane at a feed rate.

The path is travelled by arc length s(t) with a smooth speed profile: after ``start_s``
seconds at the start point, the speed rises from 0 to the feed rate F over ``ramp_s``
seconds as F (1 - cos(pi t / ramp_s)) / 2 (a bounded acceleration, at most
pi F / (2 ramp_s)), cruises, falls back to 0 the same way at the end and holds the end
point. ``ramp_s = 0`` starts and stops at full speed (a velocity step: the deviation state
then jumps by the feed rate, which no small W covers). The task's :meth:`Path.motion` gives
position, velocity and acceleration at every step; the axis states are the deviation from
that moving reference (see :mod:`robq_sim.plants.arm_run`). Units: m, m/s, s (the feed
rate and lengths are given in mm and mm/s and converted once).
"""

from __future__ import annotations

import math
from abc import abstractmethod
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from robq_sim.arrays import Array
from robq_sim.checks import as_scalar, as_vector
from robq_sim.errors import ConfigError, InputError
from robq_sim.tasks.base import Motion, Task

__all__ = ["PLANES", "Circle", "Line", "Path", "SpeedProfile"]

#: Plane name -> (first, second) world axis spanning it.
PLANES = {"xy": (0, 1), "yz": (1, 2), "xz": (0, 2)}


class SpeedProfile:
    """Arc length s(t), speed and tangential acceleration of a path of ``length`` m at feed
    rate ``feed`` m/s, cosine ramps of ``ramp`` s, starting after ``start`` s (module doc)."""

    def __init__(self, length: float, feed: float, ramp: float, start: float) -> None:
        self.length, self.feed, self.ramp, self.start = length, feed, ramp, start
        ramps = feed * ramp  # distance covered by the two ramps together
        if ramps > length:
            raise ConfigError(
                f"path: expected a length of at least feed x ramp = {ramps * 1e3:.4g} mm for the two "
                f"speed ramps, found {length * 1e3:.4g} mm; shorten path_ramp_s or slow the feed"
            )
        self.cruise = (length - ramps) / feed
        #: Time s at which the end point is reached.
        self.end = start + 2.0 * ramp + self.cruise

    def __call__(self, t: float) -> tuple[float, float, float]:
        """(s m, s' m/s, s'' m/s^2) at time t s."""
        F, tr, L = self.feed, self.ramp, self.length
        tau = t - self.start
        if tau <= 0.0:
            return 0.0, 0.0, 0.0
        if tau < tr:
            w = math.pi / tr
            return (0.5 * F * (tau - math.sin(w * tau) / w), 0.5 * F * (1.0 - math.cos(w * tau)),
                    0.5 * F * w * math.sin(w * tau))
        s_up = 0.5 * F * tr
        tau -= tr
        if tau < self.cruise:
            return s_up + F * tau, F, 0.0
        tau -= self.cruise
        if tau < tr:
            w = math.pi / tr
            return (s_up + F * self.cruise + 0.5 * F * (tau + math.sin(w * tau) / w),
                    0.5 * F * (1.0 + math.cos(w * tau)), -0.5 * F * w * math.sin(w * tau))
        return L, 0.0, 0.0


class Path(Task):
    """A path sampled every ``dt`` s: ``motion(k)`` is the reference at t = k dt. It never
    jumps (``change`` is None); ``reference(k)`` is the motion's position."""

    name = "path"

    def __init__(self, length: float, feed_mm_s: float, dt: float, ramp_s: float, start_s: float) -> None:
        self.feed_mm_s = _positive("path_feed_mm_s", feed_mm_s)
        self.dt = as_scalar("dt", dt, positive=True)
        self.ramp_s = _nonneg("path_ramp_s", ramp_s)
        self.start_s = _nonneg("path_start_s", start_s)
        self.profile = SpeedProfile(length, self.feed_mm_s / 1000.0, self.ramp_s, self.start_s)

    @abstractmethod
    def at(self, s: float, sd: float, sdd: float) -> Motion:
        """The reference at arc length s m, speed sd m/s, tangential acceleration sdd m/s^2."""

    def motion(self, k: int) -> Motion:
        return self.at(*self.profile(k * self.dt))

    def reference(self, k: int) -> Array:
        return self.motion(k).position

    def change(self, k: int) -> Array | None:
        return None

    @property
    def end_step(self) -> int:
        """The first step at which the reference rests at the end point."""
        return math.ceil(self.profile.end / self.dt - 1e-9)

    def points(self, spacing_m: float = 1e-3) -> Array:
        """Points (M, 3) m along the whole path, at most ``spacing_m`` apart (both ends
        included): what a set-up check of reachability visits."""
        n = max(1, math.ceil(self.profile.length / spacing_m))
        return np.stack([self.at(self.profile.length * i / n, 0.0, 0.0).position for i in range(n + 1)])

    def describe(self) -> dict[str, Any]:
        return {"path": self.kind, "feed_mm_s": self.feed_mm_s, "length_mm": self.profile.length * 1e3,
                "ramp_s": self.ramp_s, "start_s": self.start_s, "end_s": self.profile.end}

    kind = "path"


class Line(Path):
    """Straight line from ``start`` (3,) m to ``end`` (3,) m at ``feed_mm_s`` mm/s."""

    kind = "line"
    pure_schedule = True

    def __init__(self, start: ArrayLike, end: ArrayLike, feed_mm_s: float, dt: float,
                 ramp_s: float = 0.5, start_s: float = 0.0) -> None:
        self.start = as_vector("start", start, 3)
        self.end = as_vector("end", end, 3)
        d = self.end - self.start
        length = float(np.linalg.norm(d))
        if not length > 0:
            raise ConfigError("path_end_mm: expected an end point away from the start, found the start")
        self.direction = d / length
        super().__init__(length, feed_mm_s, dt, ramp_s, start_s)

    def at(self, s: float, sd: float, sdd: float) -> Motion:
        u = self.direction
        return Motion(self.start + s * u, sd * u, sdd * u)

    def describe(self) -> dict[str, Any]:
        return {**super().describe(), "start_m": self.start, "end_m": self.end}


class Circle(Path):
    """``turns`` turns of a circle of ``radius_mm`` in ``plane`` ("xy", "yz", "xz"), starting
    at ``start`` (3,) m and turning counter-clockwise about the plane's normal (first axis
    to second); the centre is ``start`` minus the radius along the plane's first axis."""

    kind = "circle"
    pure_schedule = True

    def __init__(self, start: ArrayLike, radius_mm: float, plane: str, feed_mm_s: float, dt: float,
                 turns: float = 1.0, ramp_s: float = 0.5, start_s: float = 0.0) -> None:
        self.start = as_vector("start", start, 3)
        self.radius = _positive("path_radius_mm", radius_mm) / 1000.0
        if plane not in PLANES:
            raise ConfigError(f"path_plane: expected one of {sorted(PLANES)}, found {plane!r}")
        self.plane = plane
        self.turns = _positive("path_turns", turns)
        i, j = PLANES[plane]
        self.e1 = np.eye(3)[i]
        self.e2 = np.eye(3)[j]
        self.center = self.start - self.radius * self.e1
        super().__init__(2.0 * math.pi * self.radius * self.turns, feed_mm_s, dt, ramp_s, start_s)

    def at(self, s: float, sd: float, sdd: float) -> Motion:
        R = self.radius
        th = s / R
        c, sn = math.cos(th), math.sin(th)
        radial = c * self.e1 + sn * self.e2
        tangent = -sn * self.e1 + c * self.e2
        return Motion(self.center + R * radial, sd * tangent, sdd * tangent - (sd * sd / R) * radial)

    def describe(self) -> dict[str, Any]:
        return {**super().describe(), "center_m": self.center, "radius_mm": self.radius * 1e3,
                "plane": self.plane, "turns": self.turns}


def _arm_number(name: str, value: Any, *, positive: bool) -> float:
    """``[arm].name`` as a float, > 0 (``positive``) or >= 0; a bool is refused (TOML's
    ``true`` is not a number here), and the checker's error is named under ``[arm]``."""
    if isinstance(value, bool):
        want = "a positive number" if positive else "a number >= 0"
        raise ConfigError(f"[arm].{name}: expected {want}, found {value!r}")
    try:
        return as_scalar(name, value, positive=positive, nonnegative=not positive)
    except InputError as exc:
        raise ConfigError(f"[arm].{exc}") from exc


def _positive(name: str, value: Any) -> float:
    return _arm_number(name, value, positive=True)


def _nonneg(name: str, value: Any) -> float:
    return _arm_number(name, value, positive=False)
