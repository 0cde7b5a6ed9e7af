"""The plant interface: true per-axis states, one control period at a time, and its sensor."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["Adversary", "Measurement", "Plant"]

Array = NDArray[np.float64]

#: Per axis: (y (p,), V (p, p)).
Measurement = list[tuple[Array, Array]]
#: ``adversary(axis_index, V) -> (candidates or None, error_after(v))`` for adversarial v.
Adversary = Callable[[int, Array], tuple[list[Array] | None, Callable[[Array], float]]]


class Plant(ABC):
    """A plant with named axes, each with a true state (n,) the runner reads.

    ``step(us, ws)`` advances one control period with the controls u (m,) per axis;
    a linear plant adds the drawn disturbances ws (n,) per axis, a physical plant
    ignores them (its disturbance is its own dynamics). ``measure(rng, k, ...)`` returns
    the sensor's readings and bounds V(k) per axis.
    """

    axes: tuple[str, ...]

    @abstractmethod
    def reset(self, x0: Sequence[Array]) -> None:
        """Set the true initial state of every axis."""

    @abstractmethod
    def step(self, us: Sequence[Array], ws: Sequence[Array] | None) -> None:
        """Advance one control period."""

    @abstractmethod
    def states(self) -> list[Array]:
        """The true state (n,) of every axis now."""

    @abstractmethod
    def measure(
        self,
        rng: np.random.Generator,
        k: int,
        adversary: Adversary | None = None,
    ) -> Measurement:
        """Readings y(k) and bounds V(k) per axis at the current state."""

    def frame_shift(self, k: int) -> list[Array] | None:
        """Per-axis shifts s (n,) of the state's origin taking effect at step k (a new
        setpoint: x -> x - s), or None. The runner applies the same exact shift to the
        estimate, so the filter's guarantee is untouched."""
        return None

    @property
    def uses_disturbance(self) -> bool:
        """True when ``step`` applies the runner's drawn w (linear plants)."""
        return True

    def extras(self) -> dict[str, Any]:
        """Plant-specific per-step values for the trajectory table (scalars or arrays)."""
        return {}
