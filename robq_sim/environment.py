"""The environment: a plant (physics + sensors) and a task (the reference), with the
noise streams of a run. ``reset(seed)`` and ``step(commands)`` return an
:class:`Observation`: per loop the reading y, its bound V and any shift of the state's
origin, and the true states for the table. The environment never sees an estimate; the
adversarial noise model reaches the loops only through the ``adversary`` callback the
runner passes in.

Loops and plant axes: by default loop i is plant axis i (the per-axis arm: three loops of
n = 2; a linear scenario: one loop per system). ``groups`` maps a coupled design: loop i
owns the plant axes ``groups[i]`` in that order; its state, reading and shift are theirs
stacked ([x_X, v_X, x_Y, v_Y, ...] on the arm), its bound V the block diagonal of theirs
(the tracker's ball r^2 I on the arm), and its command u is cut into equal consecutive
parts, one per axis (:func:`split_commands`, :meth:`Environment.observe`).

The stacked step (:meth:`Environment.step_stacked`) is :meth:`Environment.step` for a run
whose loops are the plant's axes, with the commands as one (L, m) array and the step's
values written into the plant's own (L, n), (L, p), (L, p, p) and flat arrays
(:class:`StackedStep`) instead of an Observation's tuples and dict: the same values to the
bit, the same draws and the same state after it. :meth:`Environment.observation_of`
turns one back into the Observation; :meth:`Environment.extras_layout` says where each
extra lies in the flat array.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import numpy as np

from robq_sim.arrays import Array
from robq_sim.errors import ConfigError
from robq_sim.noise import NoiseModel
from robq_sim.plants.base import Adversary, Plant
from robq_sim.sets.ellipsoid import Ellipsoid
from robq_sim.tasks.base import Task, pure_schedule, quiet_until

__all__ = ["Environment", "LoopObservation", "Observation", "StackedStep", "split_commands"]


class LoopObservation(NamedTuple):
    """What one loop sees at step k: the reading y (p,) (None before the first reading),
    its bound V (p, p) (None when not known), and the shift s (n,) of the state's origin
    that took effect at k, after the reading (None: no shift)."""

    y: Array | None
    V: Array | None
    shift: Array | None = None


class Observation(NamedTuple):
    """Step k of the environment.

    Attributes
    ----------
    k : int
        The step.
    loops : tuple of LoopObservation
        Per loop, the reading y, its bound V and any shift of the state's origin.
    states : tuple of ndarray
        Per loop, the true state (n,) (after any shift).
    extras : dict
        The plant's extra per-step values for the table.
    """

    k: int
    loops: tuple[LoopObservation, ...]
    states: tuple[Array, ...]
    extras: dict[str, Any]


class StackedStep(NamedTuple):
    """Step k + 1 of the environment as :meth:`Environment.step_stacked` returns it.

    The arrays are the plant's own buffers: the next stacked step overwrites them (copy
    what you keep).

    Attributes
    ----------
    X : ndarray
        float64 (L, n): row i the true state of loop i (``Observation.states[i]``).
    Y : ndarray
        float64 (L, p): row i the reading of loop i (``Observation.loops[i].y``).
    V : ndarray
        float64 (L, p, p): ``V[i]`` the bound of loop i's reading (``Observation.loops[i].V``).
    flat : ndarray
        float64 (w,): the extras' array values, each ravelled (C order), concatenated in
        the extras dict's key order (:meth:`Environment.extras_layout`).
    scalars : tuple
        The extras' other values (bool, int, float, as :meth:`Environment.step` gives
        them), in the extras dict's key order.
    """

    X: Array
    Y: Array
    V: Array
    flat: Array
    scalars: tuple[Any, ...]


class _Bound:
    """The environment's stacked step bound for the steps lo .. hi - 1 of a run: the task
    and the stream it was bound with, the plant's bound step. Never copied: a copy or an
    unpickled environment binds its own (``copy.deepcopy`` and pickling give None)."""

    __slots__ = ("hi", "lo", "rng", "step", "task")

    def __init__(self, lo: int, hi: int, task: Task, rng: Any, step: Callable[[Array, int], Any]) -> None:
        self.lo, self.hi, self.task, self.rng, self.step = lo, hi, task, rng, step

    def __deepcopy__(self, memo: dict[int, Any]) -> None:
        return None

    def __copy__(self) -> None:
        return None

    def __reduce__(self) -> tuple[Any, ...]:
        return (type(None), ())


class Environment:
    """A plant and a task with the noise streams of a run.

    The seed's streams x(0), w, v are ``SeedSequence(seed).spawn(3)``, so a seed gives the
    same x(0), w and v whatever the ``groups``: a coupled and a decoupled run of one seed
    are paired.

    Parameters
    ----------
    plant : Plant
        The physics and sensors.
    task : Task
        The reference (regulation, setpoint, waypoints, a path).
    noise : NoiseModel
        How w, v and x(0) are drawn.
    initial_sets : sequence of Ellipsoid
        One per plant axis: where the true x(0) is drawn.
    weights : sequence of ndarray
        One (n, n) per plant axis: the next-step weights Q the adversarial w maximises.
    groups : sequence of sequence of int, optional
        Plant-axis indices per loop (default: one loop per axis); a loop over several axes
        sees their states, readings and shifts stacked and its bound V block diagonal.

    Raises
    ------
    ConfigError
        When ``groups`` does not cover every plant axis exactly once, a coupled loop meets
        the adversarial noise model, or the sets or weights do not match the plant's axes.
    """

    def __init__(
        self,
        plant: Plant,
        task: Task,
        noise: NoiseModel,
        initial_sets: Sequence[Ellipsoid],
        weights: Sequence[Array],
        groups: Sequence[Sequence[int]] | None = None,
    ) -> None:
        n_axes = len(plant.axes)
        self.groups = tuple(tuple(g) for g in groups) if groups is not None else tuple(
            (j,) for j in range(n_axes))
        flat = sorted(j for g in self.groups for j in g)
        if flat != list(range(n_axes)) or any(not g for g in self.groups):
            raise ConfigError(f"environment: groups: expected every plant axis 0..{n_axes - 1} in "
                              f"exactly one non-empty group, found {self.groups}")
        self.grouped = any(len(g) > 1 for g in self.groups)
        if self.grouped and noise.adversarial:
            raise ConfigError("noise: the adversarial model works per plant axis; a coupled loop "
                              "(a group of several axes) takes uniform, boundary or truncated-gaussian")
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
        self._bound: _Bound | None = None  # step_stacked bound (_step_stacked_checked)

    def seed(self, seed: int) -> None:
        """Seed the streams and draw the true x(0) (the plant is not touched yet).

        Parameters
        ----------
        seed : int
            The run's seed.
        """
        self._bound = None
        rng_x0, self._rng_w, self._rng_v = (
            np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(3)
        )
        self._x0 = [self.noise.x0(rng_x0, prior) for prior in self.initial_sets]

    def reset(self, seed: int | None = None) -> Observation:
        """Start the run at k = 0.

        Parameters
        ----------
        seed : int, optional
            The run's seed; None uses the one :meth:`seed` was given.

        Returns
        -------
        Observation
            The observation at k = 0 (no reading yet; the bounds V(0) where known).

        Raises
        ------
        ConfigError
            When no seed was given here or to :meth:`seed`.
        """
        if seed is not None:
            self.seed(seed)
        if self._x0 is None:
            raise ConfigError("environment: reset needs a seed")
        self._bound = None
        motion = self.task.motion(0)
        if motion is not None:  # a path: the plant starts on the moving reference
            self.plant.follow(motion)
        self.plant.reset(self._x0)
        self.k = 0
        bounds = self.plant.bounds(0)
        return self.observe(tuple(LoopObservation(None, V) for V in bounds))

    def observe(self, axes: tuple[LoopObservation, ...]) -> Observation:
        """The observation from the plant axes' own readings, grouped per loop.

        Parameters
        ----------
        axes : tuple of LoopObservation
            One per plant axis.

        Returns
        -------
        Observation
            Per loop (a group's readings, bounds and shifts stacked), with the true states.
        """
        states = tuple(self.plant.states())
        if not self.grouped:
            return Observation(self.k, axes, states, self.plant.extras())
        loops = []
        for g in self.groups:
            ys = [axes[j].y for j in g]
            Vs = [axes[j].V for j in g]
            ss = [axes[j].shift for j in g]
            y: Array | None = None
            if not any(v is None for v in ys):
                y = np.concatenate([v for v in ys if v is not None])
            V = None if any(v is None for v in Vs) else block_diag(*[v for v in Vs if v is not None])
            sh = None if all(v is None for v in ss) else np.concatenate(
                [v if v is not None else np.zeros_like(states[j]) for v, j in zip(ss, g, strict=True)])
            loops.append(LoopObservation(y, V, sh))
        return Observation(self.k, tuple(loops),
                           tuple(np.concatenate([states[j] for j in g]) for g in self.groups),
                           self.plant.extras())

    def step(
        self,
        commands: Sequence[Array],
        adversary: Callable[[Sequence[Array]], Adversary] | None = None,
    ) -> Observation:
        """Apply the loops' commands u(k) for one control period and read the sensors at k + 1.

        Parameters
        ----------
        commands : sequence of ndarray
            Per loop, u(k) (m,).
        adversary : callable, optional
            ``adversary(true states) -> Adversary``, serving adversarial v (used only by the
            adversarial noise model).

        Returns
        -------
        Observation
            The observation at k + 1, with the shifts of a reference change.
        """
        plant, k = self.plant, self.k
        if self.grouped:
            commands = split_commands(commands, self.groups)
        ws = None
        if plant.uses_disturbance:
            noise, rng_w = self.noise, self._rng_w
            if noise.adversarial:  # w's centre A x + B u and the weight Q: the adversary's only
                ws = [noise.w(rng_w, plant.disturbance_bound(j, k),
                              c=plant.predicted_mean(j, commands[j]), Q=self.weights[j])
                      for j in range(len(plant.axes))]
            else:
                ws = [noise.w(rng_w, plant.disturbance_bound(j, k)) for j in range(len(plant.axes))]
        motion = self.task.motion(k + 1)
        if motion is not None:  # a path: the reference at k + 1, for the feed-forward
            plant.follow(motion)
        plant.step(commands, ws)
        adv = adversary(plant.states()) if self.noise.adversarial and adversary is not None else None
        meas = plant.measure(self._rng_v, k + 1, adv)
        self.k = k + 1
        target = self.task.change(self.k)
        if target is None:
            return self.observe(tuple([LoopObservation(y, V) for y, V in meas]))
        shifts = plant.move_reference(target)
        return self.observe(tuple([LoopObservation(y, V, s) for (y, V), s in zip(meas, shifts, strict=True)]))

    def step_stacked(self, U: Array) -> StackedStep | None:
        """:meth:`step` with the commands stacked and the step's values in arrays, or None.

        Applies u(k) for one control period and reads the sensors at k + 1 as
        ``step(list(U))`` does: the same draws from the same streams, the same values to the
        bit (the same float64 bytes, scalars of the same Python types), the environment,
        plant, task and counters left as it leaves them, so that stacked and plain steps
        may follow each other in any order.

        Parameters
        ----------
        U : ndarray
            float64 (L, m), C-ordered: row i the command u(k) of loop i.

        Returns
        -------
        StackedStep or None
            The step k + 1 (its arrays are the plant's buffers, overwritten by the next
            stacked step: copy what you keep); or None, having done nothing (no draw, no
            change of any state), where this step cannot be taken stacked: coupled loops
            (``groups``), the adversarial noise model, a plant that draws a disturbance w,
            a task whose schedule is not known pure (:func:`robq_sim.tasks.base.pure_schedule`),
            a moving reference or a reference change at k + 1, or a step the plant cannot
            take stacked (its :meth:`~robq_sim.plants.base.Plant.step_stacked`: on the arm,
            a tool force, tracker latency, the "worst" tracker model, the numpy path, a
            reset's first two periods, a command that is not a finite float64 (3, 1)
            array). :meth:`step` then takes it (and raises what it raises).
        """
        b, k1 = self._bound, self.k + 1
        if b is not None and b.lo <= k1 < b.hi and b.task is self.task and b.rng is self._rng_v:
            out = b.step(U, k1)
            if out is not None:
                self.k = k1
                return tuple.__new__(StackedStep, out)  # StackedStep(*out), without its __new__
        return self._step_stacked_checked(U, k1)

    def _step_stacked_checked(self, U: Array, k1: int) -> StackedStep | None:
        """:meth:`step_stacked` with every check made, into step ``k1``; binding the plant's
        stacked step (:meth:`~robq_sim.plants.base.Plant.stacked_stepper`) for the steps
        after it that the task's schedule leaves quiet
        (:func:`~robq_sim.tasks.base.quiet_until`)."""
        plant, task, rng = self.plant, self.task, self._rng_v
        self._bound = None
        if self.grouped or self.noise.adversarial or plant.uses_disturbance or not pure_schedule(task):
            return None
        if task.motion(k1) is not None or task.change(k1) is not None:
            return None
        out = plant.step_stacked(U, rng, k1)
        if out is None:
            return None
        self.k = k1
        hi = quiet_until(task, k1 + 1)
        if hi > k1 + 1:
            step = plant.stacked_stepper(rng)
            if step is not None:
                self._bound = _Bound(k1 + 1, hi, task, rng, step)
        return tuple.__new__(StackedStep, out)  # StackedStep(*out), without its __new__'s call

    def extras_layout(self) -> tuple[tuple[str, tuple[int, ...] | None], ...]:
        """Where the extras lie in a :class:`StackedStep`: per key, in the extras dict's
        order, an array value's shape (its values in ``flat``, ravelled) or None for a
        scalar (in ``scalars``). Constant over a run from its reset.

        Returns
        -------
        tuple of (str, tuple of int or None)
            The keys with their shapes.
        """
        return tuple((key, v.shape if isinstance(v, np.ndarray) else None)
                     for key, v in self.plant.extras().items())

    def observation_of(self, s: StackedStep) -> Observation:
        """The Observation :meth:`step` would have returned for the stacked step ``s``.

        Built from copies of ``s``'s values: equal to the bit, of the same types, the
        extras dict with the same keys in the same order. ``s`` must be the environment's
        latest step (its step number is the environment's ``k``).

        Parameters
        ----------
        s : StackedStep
            The step :meth:`step_stacked` returned last.

        Returns
        -------
        Observation
            The step's observation.
        """
        loops = tuple(LoopObservation(y.copy(), V.copy()) for y, V in zip(s.Y, s.V, strict=True))
        extras: dict[str, Any] = {}
        flat, scalars = s.flat, iter(s.scalars)
        o = 0
        for key, shape in self.extras_layout():
            if shape is None:
                extras[key] = next(scalars)
            else:
                size = math.prod(shape)
                extras[key] = flat[o:o + size].reshape(shape).copy()
                o += size
        return Observation(self.k, loops, tuple(x.copy() for x in s.X), extras)

    def describe(self) -> dict[str, Any]:
        """The plant's static facts for the summary.

        Returns
        -------
        dict
            JSON-ready values.
        """
        return self.plant.describe()


def block_diag(*blocks: Array) -> Array:
    """The block-diagonal matrix of the 2-D ``blocks`` (each (r_i, c_i))."""
    out = np.zeros((sum(b.shape[0] for b in blocks), sum(b.shape[1] for b in blocks)))
    i = j = 0
    for b in blocks:
        out[i:i + b.shape[0], j:j + b.shape[1]] = b
        i, j = i + b.shape[0], j + b.shape[1]
    return out


def split_commands(commands: Sequence[Array], groups: Sequence[Sequence[int]]) -> list[Array]:
    """Per plant axis its command: loop i's u (m_i,) cut into len(groups[i]) equal
    consecutive parts, part r going to axis groups[i][r]."""
    out: list[Array | None] = [None] * sum(len(g) for g in groups)
    for u, g in zip(commands, groups, strict=True):
        u = np.asarray(u, dtype=float)
        if u.shape[0] % len(g):
            raise ConfigError(f"environment: a loop over {len(g)} axes gave a command of width "
                              f"{u.shape[0]}, expected a multiple of {len(g)}")
        for part, j in zip(np.split(u, len(g)), g, strict=True):
            out[j] = part
    return out  # type: ignore[return-value]
