"""The servo plants' physics steps and per-physics-step checks, compiled.

Private to :mod:`robq_sim.plants.servo`. ``@njit(cache=True)``: the first process compiles
them (a few seconds) and caches the machine code on disk. :func:`physics_checks` makes the
same comparisons as the numpy expressions in its docstring, element by element, so the
verdicts are the same; :func:`period` runs a control period's physics steps, each one
``mj_step`` of MuJoCo's C library (:mod:`robq_sim.plants._mjc`) followed by those checks,
in one call: the same C calls in the same order as a Python loop over ``mujoco.mj_step``.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from robq_sim.plants._mjc import call_pp

__all__ = ["period", "physics_checks"]


@njit(cache=True)
def physics_checks(actuator_force: np.ndarray, qfrc_actuator: np.ndarray, qacc: np.ndarray,
                   level: np.ndarray, amax: np.ndarray, sat: np.ndarray,
                   acc_counts: np.ndarray) -> int:  # pragma: no cover - compiled
    """sat |= (|actuator_force| >= level) | (|qfrc_actuator| >= level); acc_counts +=
    |qacc| > amax; returns the number of joints at their torque limit now."""
    n = 0
    for j in range(level.shape[0]):
        if abs(actuator_force[j]) >= level[j] or abs(qfrc_actuator[j]) >= level[j]:
            sat[j] = True
            n += 1
        if abs(qacc[j]) > amax[j]:
            acc_counts[j] += 1
    return n


@njit(cache=True)
def period(step: int, m: int, d: int, nsub: int, ctrl_seq: np.ndarray, ctrl: np.ndarray,
           actuator_force: np.ndarray, qfrc_actuator: np.ndarray, qacc: np.ndarray,
           level: np.ndarray, amax: np.ndarray, sat: np.ndarray, acc_counts: np.ndarray,
           each: bool) -> int:  # pragma: no cover - compiled
    """``nsub`` physics steps: before step i, ``ctrl[:] = ctrl_seq[i]`` when ``ctrl_seq`` has
    rows (none: ctrl stays as it is); ``step(m, d)`` (the address of ``mj_step``, of the model
    and of the data, :mod:`robq_sim.plants._mjc`); then :func:`physics_checks` after every
    step (``each``) or after the last one. Returns the sum of the checks' counts."""
    n = 0
    rows = ctrl_seq.shape[0]
    nu = ctrl.shape[0]
    for i in range(nsub):
        if rows:
            for j in range(nu):
                ctrl[j] = ctrl_seq[i, j]
        call_pp(step, m, d)
        if each or i == nsub - 1:
            n += physics_checks(actuator_force, qfrc_actuator, qacc, level, amax, sat, acc_counts)
    return n
