"""The plant interface: physics and sensors, with true per-axis states, one control period
at a time. A plant knows nothing of scenarios, estimates or tasks: it takes plain models,
and the environment (robq_sim.environment) drives it."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from robq_sim.arrays import Array
from robq_sim.errors import ConfigError

__all__ = ["Adversary", "Measurement", "Plant"]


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
    readings and bounds V(k) per axis. Subclasses set ``name`` and ``axes``.
    """

    #: The plant's kind, as a scenario's ``plant`` key names it.
    name: str = "plant"
    axes: tuple[str, ...]

    @abstractmethod
    def reset(self, x0: Sequence[Array]) -> None:
        """Set the true initial state of every axis.

        Parameters
        ----------
        x0 : sequence of ndarray
            Per axis, the initial state (n,) in the axis' units.
        """

    @abstractmethod
    def step(self, us: Sequence[Array], ws: Sequence[Array] | None) -> None:
        """Advance one control period.

        Parameters
        ----------
        us : sequence of ndarray
            Per axis, the control u (m,) applied over the period.
        ws : sequence of ndarray or None
            Per axis, the disturbance w (n,) the environment drew (None, or ignored, for a
            plant whose ``uses_disturbance`` is False).
        """

    @abstractmethod
    def states(self) -> list[Array]:
        """The true state of every axis now.

        Returns
        -------
        list of ndarray
            Per axis, the state (n,).
        """

    @abstractmethod
    def measure(
        self,
        rng: np.random.Generator,
        k: int,
        adversary: Adversary | None = None,
    ) -> Measurement:
        """Readings y(k) and bounds V(k) per axis at the current state.

        Parameters
        ----------
        rng : numpy.random.Generator
            The measurement-noise stream.
        k : int
            The step the reading belongs to.
        adversary : callable, optional
            ``adversary(axis_index, V) -> (candidates or None, error_after(v))`` for adversarial
            measurement noise; None draws it from the noise model.

        Returns
        -------
        list of (ndarray, ndarray)
            Per axis, the reading y (p,) and its bound V (p, p).
        """

    def step_stacked(self, U: Array, rng: np.random.Generator,
                     k: int) -> tuple[Array, Array, Array, Array, tuple[Any, ...]] | None:
        """:meth:`step` of the commands ``U`` without a disturbance, then :meth:`measure` at
        ``k`` without an adversary, with the values :meth:`states`, :meth:`measure` and
        :meth:`extras` then give written into the plant's own arrays; or None, having done
        nothing, where the plant cannot take the step so (the default: always).

        What :meth:`robq_sim.environment.Environment.step_stacked` calls for a run whose
        loops are the plant's axes: the same values to the bit, the same draws from ``rng``
        and the same state after it as ``step(list(U), None)``, ``measure(rng, k)``,
        ``states()`` and ``extras()``.

        Parameters
        ----------
        U : ndarray
            float64 (L, m), C-ordered: row j the control u (m,) of axis j.
        rng : numpy.random.Generator
            The measurement-noise stream.
        k : int
            The step the reading belongs to.

        Returns
        -------
        tuple or None
            (X (L, n) the states, Y (L, p) the readings, V (L, p, p) their bounds, flat (w,)
            the extras' array values ravelled in key order, the extras' other values in key
            order): the arrays are the plant's buffers, overwritten by its next stacked step.
        """
        return None

    def stacked_stepper(self, rng: np.random.Generator) -> Callable[[Array, int], Any] | None:
        """:meth:`step_stacked` bound to the plant as it is now and the stream ``rng``: a
        call ``step(U, k)`` returning what ``step_stacked(U, rng, k)`` returns, to the bit,
        or None having done nothing (the caller then asks :meth:`step_stacked`); None where
        the plant has no bound step (the default).

        Parameters
        ----------
        rng : numpy.random.Generator
            The measurement-noise stream the bound step draws from.

        Returns
        -------
        callable or None
            The bound step.
        """
        return None

    def bounds(self, k: int) -> list[Array | None]:
        """Per axis the sensor bound V(k) known before a reading.

        Parameters
        ----------
        k : int
            The step.

        Returns
        -------
        list of ndarray or None
            Per axis V(k) (p, p), or None when the sensor sets it at reading time (the
            tracker's depends on the tool's distance).
        """
        return [None] * len(self.axes)

    @property
    def uses_disturbance(self) -> bool:
        """True when ``step`` applies the environment's drawn w (linear plants)."""
        return False

    def disturbance_bound(self, j: int, k: int) -> Array:
        """W(k) of axis j: the set the environment draws w(k) in.

        Parameters
        ----------
        j : int
            The axis index.
        k : int
            The step.

        Returns
        -------
        ndarray
            W(k) (n, n).

        Raises
        ------
        ConfigError
            When the plant draws no disturbance.
        """
        raise ConfigError(f"plant {self.name!r}: draws no disturbance")

    def predicted_mean(self, j: int, u: Array) -> Array:
        """A x + B u of axis j at the current state (the adversarial w's centre).

        Parameters
        ----------
        j : int
            The axis index.
        u : ndarray
            The control (m,).

        Returns
        -------
        ndarray
            The predicted next state without disturbance (n,).

        Raises
        ------
        ConfigError
            When the plant draws no disturbance.
        """
        raise ConfigError(f"plant {self.name!r}: draws no disturbance")

    def reference(self) -> Array | None:
        """The reference the axis states are measured from now.

        Returns
        -------
        ndarray or None
            The reference (the tool position, m, on the arm), or None for the origin.
        """
        return None

    def check_reference(self, target: Array, what: str) -> None:
        """Check that the plant can take ``target`` as its reference; call it before :meth:`reset`.

        Parameters
        ----------
        target : ndarray
            The candidate reference.
        what : str
            What to name in the error (e.g. ``"[arm].waypoints_mm[2]"``).

        Raises
        ------
        ConfigError
            Naming ``what``, when the plant cannot take it.
        """
        raise ConfigError(f"{what}: plant {self.name!r} has no reference")

    def move_reference(self, target: Array) -> list[Array]:
        """Make ``target`` the reference the axis states are measured from.

        The environment applies the same exact shift to the loops' estimates and readings.

        Parameters
        ----------
        target : ndarray
            The new reference.

        Returns
        -------
        list of ndarray
            Per axis, the shift s (n,) of the state's origin (x -> x - s).

        Raises
        ------
        ConfigError
            When the plant has no reference to move.
        """
        raise ConfigError(f"plant {self.name!r}: has no reference to move")

    def follow(self, motion: Any) -> None:
        """Take a moving reference, from the end of the next step (before ``reset``: at the start).

        The axis states are the deviation from it; its origin moves continuously (no shift).

        Parameters
        ----------
        motion : robq_sim.tasks.base.Motion
            The reference's position, velocity and acceleration at the next step.

        Raises
        ------
        ConfigError
            When the plant cannot follow a moving reference.
        """
        raise ConfigError(f"plant {self.name!r}: cannot follow a moving reference")

    def extras(self) -> dict[str, Any]:
        """Plant-specific per-step values for the trajectory table.

        Returns
        -------
        dict
            Column stem -> scalar or array (an array of length d gives columns ``stem_0..d-1``).
        """
        return {}

    def describe(self) -> dict[str, Any]:
        """Static facts for the run summary.

        Returns
        -------
        dict
            JSON-ready values (empty when the scenario says it all).
        """
        return {}
