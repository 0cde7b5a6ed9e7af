"""The plant interface: physics and sensors, with true per-axis states, one control period
at a time. A plant knows nothing of scenarios, estimates or tasks: it takes plain models,
and the environment (robq_sim.environment) drives it."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from robq_sim.errors import ConfigError

__all__ = ["Adversary", "Measurement", "Plant"]

Array = NDArray[np.float64]

#: Per axis: (y (p,), V (p, p)).
Measurement = list[tuple[Array, Array]]
#: ``adversary(axis_index, V) -> (candidates or None, error_after(v))`` for adversarial v.
Adversary = Callable[[int, Array], tuple[list[Array] | None, Callable[[Array], float]]]


class Plant(ABC):
    """A plant with named axes, each with a true state (n,).

    ``step(us, ws)`` advances one control period with the controls u (m,) per axis;
    a plant whose ``uses_disturbance`` is True adds the disturbances ws (n,) per axis the
    environment draws inside ``disturbance_bound(k)``; a physical plant ignores them (its
    disturbance is its own dynamics). ``measure(rng, k, ...)`` returns the sensor's
    readings and bounds V(k) per axis.
    """

    #: The plant's kind, as a scenario's ``plant`` key names it.
    name: str = "plant"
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

    def bounds(self, k: int) -> list[Array | None]:
        """Per axis the sensor bound V(k) (p, p) known before a reading, or None when the
        sensor sets it at reading time (the tracker's depends on the tool's distance)."""
        return [None] * len(self.axes)

    @property
    def uses_disturbance(self) -> bool:
        """True when ``step`` applies the environment's drawn w (linear plants)."""
        return False

    def disturbance_bound(self, j: int, k: int) -> Array:
        """W(k) (n, n) of axis j: the set the environment draws w(k) in."""
        raise ConfigError(f"plant {self.name!r}: draws no disturbance")

    def predicted_mean(self, j: int, u: Array) -> Array:
        """A x + B u of axis j at the current state (the adversarial w's centre)."""
        raise ConfigError(f"plant {self.name!r}: draws no disturbance")

    def reference(self) -> Array | None:
        """The reference the axis states are measured from now (None: the origin)."""
        return None

    def check_reference(self, target: Array, what: str) -> None:
        """ConfigError (naming ``what``) unless the plant can take ``target`` as its
        reference; call it before :meth:`reset`."""
        raise ConfigError(f"{what}: plant {self.name!r} has no reference")

    def move_reference(self, target: Array) -> list[Array]:
        """Make ``target`` the reference the axis states are measured from; returns the
        per-axis shifts s (n,) of the state's origin (x -> x - s). The environment applies
        the same exact shift to the loops' estimates and readings."""
        raise ConfigError(f"plant {self.name!r}: has no reference to move")

    def extras(self) -> dict[str, Any]:
        """Plant-specific per-step values for the trajectory table (scalars or arrays)."""
        return {}

    def describe(self) -> dict[str, Any]:
        """Static facts for the run summary (empty when the scenario says it all)."""
        return {}
