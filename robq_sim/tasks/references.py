"""Tasks with a fixed reference: regulate to the origin, hold a setpoint, visit waypoints."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from numpy.typing import ArrayLike

from robq_sim.arrays import Array
from robq_sim.checks import as_vector
from robq_sim.tasks.base import Task

__all__ = ["Regulate", "Setpoint", "Waypoints"]



class Regulate(Task):
    """Drive every state to the origin: no reference (the linear scenarios)."""

    name = "regulate"
    pure_schedule = True

    def reference(self, k: int) -> Array | None:
        return None

    def change(self, k: int) -> Array | None:
        return None

    def next_event(self, k: int) -> int | None:
        """No change and no motion at any step (:func:`robq_sim.tasks.base.quiet_until`).

        Parameters
        ----------
        k : int
            The step from which to look.

        Returns
        -------
        int or None
            None: no event at any step.
        """
        return None


class Setpoint(Task):
    """Hold ``setpoint`` for the whole run.

    Parameters
    ----------
    setpoint : array_like
        The reference (d,), in plant units (m on the arm).
    """

    name = "setpoint"
    pure_schedule = True

    def __init__(self, setpoint: ArrayLike) -> None:
        self.setpoint = as_vector("setpoint", setpoint)

    def reference(self, k: int) -> Array | None:
        return self.setpoint

    def change(self, k: int) -> Array | None:
        return None

    def next_event(self, k: int) -> int | None:
        """No change and no motion at any step (:func:`robq_sim.tasks.base.quiet_until`).

        Parameters
        ----------
        k : int
            The step from which to look.

        Returns
        -------
        int or None
            None: no event at any step.
        """
        return None


class Waypoints(Task):
    """Hold ``start``, then each target in turn.

    Parameters
    ----------
    start : array_like
        The reference (d,) from k = 0, in plant units (m on the arm).
    switches : mapping of int to array_like
        The step k at which a target takes effect -> that target (d,).
    """

    name = "waypoints"
    pure_schedule = True

    def __init__(self, start: ArrayLike, switches: Mapping[int, ArrayLike]) -> None:
        self.start = as_vector("start", start)
        d = self.start.shape[0]
        self.switches = {int(k): as_vector(f"switches[{k}]", v, d) for k, v in sorted(switches.items())}

    def change(self, k: int) -> Array | None:
        return self.switches.get(k)

    def next_event(self, k: int) -> int | None:
        """The first switch at a step >= k (:func:`robq_sim.tasks.base.quiet_until`).

        Parameters
        ----------
        k : int
            The step from which to look.

        Returns
        -------
        int or None
            The step of that switch, or None when none is left.
        """
        return min((j for j in self.switches if j >= k), default=None)

    def reference(self, k: int) -> Array | None:
        ref = self.start
        for k_sw, target in self.switches.items():
            if k_sw > k:
                break
            ref = target
        return ref

    def describe(self) -> dict[str, Any]:
        return {"switches": {str(k): v for k, v in self.switches.items()}}
