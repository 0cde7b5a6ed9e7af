"""The task interface: what the tool must do. A task owns the reference (a setpoint,
waypoints, later a path) and says when it changes; the environment applies it to the
plant."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["Task"]

Array = NDArray[np.float64]


class Task(ABC):
    """``reference(k)``: the reference in force at step k (plant units, e.g. (3,) m), or
    None for a task with no reference (regulation to the origin); ``change(k)``: the new
    reference taking effect at step k, or None when it stays."""

    #: The task's kind, as the scenario builder's registry names it.
    name: str = "task"

    @abstractmethod
    def reference(self, k: int) -> Array | None:
        """The reference in force at step k."""

    @abstractmethod
    def change(self, k: int) -> Array | None:
        """The new reference taking effect at step k, or None."""

    def describe(self) -> dict[str, Any]:
        """Static facts for the run summary."""
        return {}
