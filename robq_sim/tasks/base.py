"""The task interface: what the tool must do. A task owns the reference (a setpoint,
waypoints, a path) and says when it jumps (:meth:`Task.change`) or how it moves
(:meth:`Task.motion`); the environment applies it to the plant."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any, NamedTuple

from robq_sim.arrays import Array

__all__ = ["NEVER", "Motion", "Task", "pure_schedule", "quiet_until"]

#: :func:`quiet_until` of a schedule with no event from k on: beyond any step of a run.
NEVER = 2 ** 62



class Motion(NamedTuple):
    """A moving reference at one instant: ``position`` (d,) m, ``velocity`` (d,) m/s and
    ``acceleration`` (d,) m/s^2 (world frame)."""

    position: Array
    velocity: Array
    acceleration: Array


class Task(ABC):
    """What the plant is asked to do: the reference over the steps of a run.

    ``reference(k)`` is the reference in force at step k (plant units, e.g. (3,) m), or None
    for a task with no reference (regulation to the origin); ``change(k)`` is the new
    reference taking effect at step k, or None when it stays; ``motion(k)`` is a moving
    reference (a path). Subclasses set ``name``.
    """

    #: The task's kind, as the scenario builder's registry names it.
    name: str = "task"
    #: True on a class whose ``change(k)`` and ``motion(k)`` are pure functions of k (no
    #: draw, no state read but what its constructor set, none written), so that they may be
    #: asked for a step before it is taken; read from the task's own class only
    #: (:func:`pure_schedule`): a subclass declares it again or is taken as impure.
    pure_schedule: bool = False

    @abstractmethod
    def reference(self, k: int) -> Array | None:
        """The reference in force at step k.

        Parameters
        ----------
        k : int
            The step.

        Returns
        -------
        ndarray or None
            The reference (d,) in plant units, or None for the origin.
        """

    @abstractmethod
    def change(self, k: int) -> Array | None:
        """The new reference taking effect at step k.

        Parameters
        ----------
        k : int
            The step.

        Returns
        -------
        ndarray or None
            The new reference (d,), or None when it stays.
        """

    def describe(self) -> dict[str, Any]:
        """Static facts for the run summary.

        Returns
        -------
        dict
            JSON-ready values (empty by default).
        """
        return {}

    def motion(self, k: int) -> Motion | None:
        """The moving reference at step k (a path).

        A task with a motion never jumps: the axis states are the deviation from the moving
        reference, whose origin moves continuously (no shift).

        Parameters
        ----------
        k : int
            The step.

        Returns
        -------
        Motion or None
            Position, velocity and acceleration of the reference at k, or None for a reference
            that only jumps.
        """
        return None


def pure_schedule(task: Task) -> bool:
    """True when ``task``'s own class declares ``change`` and ``motion`` pure functions of k.

    Parameters
    ----------
    task : Task
        The task.

    Returns
    -------
    bool
        ``pure_schedule`` as ``type(task)`` itself sets it (an inherited value does not
        count: an override of ``change`` or ``motion`` may read or draw).
    """
    return type(task).__dict__.get("pure_schedule") is True


def quiet_until(task: Task, k: int) -> int:
    """The first step j >= k at which ``task``'s ``change(j)`` or ``motion(j)`` may not be
    None: steps k .. j - 1 have neither, so that they need not be asked.

    Read from the task's own class (as :func:`pure_schedule`): its ``next_event(k)``
    (the first step j >= k with a change or a motion, or None for none), declared on a
    class whose schedule is pure; k where the class declares none (every step asked).

    Parameters
    ----------
    task : Task
        The task.
    k : int
        The first step asked about.

    Returns
    -------
    int
        That step j (:data:`NEVER` where no step from k on has a change or a motion).
    """
    f = type(task).__dict__.get("next_event") if pure_schedule(task) else None
    if f is None:
        return k
    j = f(task, k)
    return NEVER if j is None else max(int(j), k)
