"""The environment: a plant (physics + sensors) and a task (the reference), with the
noise streams of a run. ``reset(seed)`` and ``step(commands)`` return an
:class:`Observation`: per loop the reading y, its bound V and any shift of the state's
origin, and the true states for the table. The environment never sees an estimate; the
adversarial noise model reaches the loops only through the ``adversary`` callback the
runner passes in.

Loops and plant axes: loop i is plant axis i (the per-axis arm: three loops of n = 2;
a linear scenario: one loop per system). A coupled design (one loop over several axes)
maps here, in :meth:`Environment.step` and :meth:`Environment.observe`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from robq_sim.ellipsoid import Ellipsoid
from robq_sim.errors import ConfigError
from robq_sim.noise import NoiseModel
from robq_sim.plants.base import Adversary, Plant
from robq_sim.tasks.base import Task

__all__ = ["Environment", "LoopObservation", "Observation"]

Array = NDArray[np.float64]


class LoopObservation(NamedTuple):
    """What one loop sees at step k: the reading y (p,) (None before the first reading),
    its bound V (p, p) (None when not known), and the shift s (n,) of the state's origin
    that took effect at k, after the reading (None: no shift)."""

    y: Array | None
    V: Array | None
    shift: Array | None = None


class Observation(NamedTuple):
    """Step k of the environment: per loop its observation and true state (n,) (after any
    shift), and the plant's extra per-step values for the table."""

    k: int
    loops: tuple[LoopObservation, ...]
    states: tuple[Array, ...]
    extras: dict[str, Any]


class Environment:
    """``Environment(plant, task, noise, initial_sets, weights)``.

    ``initial_sets`` (one Ellipsoid per plant axis) is where the true x(0) is drawn;
    ``weights`` (n, n) per axis are the next-step weights Q the adversarial w maximises.
    The seed's streams x(0), w, v are ``SeedSequence(seed).spawn(3)``.
    """

    def __init__(
        self,
        plant: Plant,
        task: Task,
        noise: NoiseModel,
        initial_sets: Sequence[Ellipsoid],
        weights: Sequence[Array],
    ) -> None:
        if len(initial_sets) != len(plant.axes) or len(weights) != len(plant.axes):
            raise ConfigError(
                f"environment: expected one initial set and one weight per plant axis "
                f"({len(plant.axes)}), found {len(initial_sets)} and {len(weights)}"
            )
        self.plant = plant
        self.task = task
        self.noise = noise
        self.initial_sets = tuple(initial_sets)
        self.weights = tuple(weights)
        self.k = 0
        self._rng_w = np.random.default_rng(0)
        self._rng_v = np.random.default_rng(0)
        self._x0: list[Array] | None = None

    def seed(self, seed: int) -> None:
        """Seed the streams and draw the true x(0) (the plant is not touched yet)."""
        rng_x0, self._rng_w, self._rng_v = (
            np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(3)
        )
        self._x0 = [self.noise.x0(rng_x0, prior) for prior in self.initial_sets]

    def reset(self, seed: int | None = None) -> Observation:
        """Start the run at k = 0 (with ``seed``, or the one :meth:`seed` was given)."""
        if seed is not None:
            self.seed(seed)
        if self._x0 is None:
            raise ConfigError("environment: reset needs a seed")
        self.plant.reset(self._x0)
        self.k = 0
        bounds = self.plant.bounds(0)
        return self.observe(tuple(LoopObservation(None, V) for V in bounds))

    def observe(self, loops: tuple[LoopObservation, ...]) -> Observation:
        return Observation(self.k, loops, tuple(self.plant.states()), self.plant.extras())

    def step(
        self,
        commands: Sequence[Array],
        adversary: Callable[[Sequence[Array]], Adversary] | None = None,
    ) -> Observation:
        """Apply the loops' commands u(k) for one control period and read the sensors at
        k + 1; ``adversary(true states) -> Adversary`` serves adversarial v."""
        plant, k = self.plant, self.k
        ws = None
        if plant.uses_disturbance:
            ws = [
                self.noise.w(self._rng_w, plant.disturbance_bound(j, k),
                             c=plant.predicted_mean(j, commands[j]), Q=self.weights[j])
                for j in range(len(plant.axes))
            ]
        plant.step(commands, ws)
        adv = adversary(plant.states()) if self.noise.adversarial and adversary is not None else None
        meas = plant.measure(self._rng_v, k + 1, adv)
        self.k = k + 1
        target = self.task.change(self.k)
        if target is None:
            return self.observe(tuple(LoopObservation(y, V) for y, V in meas))
        shifts = plant.move_reference(target)
        return self.observe(tuple(LoopObservation(y, V, s) for (y, V), s in zip(meas, shifts, strict=True)))

    def describe(self) -> dict[str, Any]:
        """The plant's static facts for the summary."""
        return self.plant.describe()
