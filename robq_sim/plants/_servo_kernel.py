"""The servo plants' physics steps and per-physics-step checks, compiled.

Private to :mod:`robq_sim.plants.servo`. ``@njit(cache=True)``: the first process compiles
them (a few seconds) and caches the machine code on disk. :func:`physics_checks` makes the
same comparisons as the numpy expressions in its docstring, element by element, so the
verdicts are the same; :func:`period` runs a control period's physics steps, each one
``mj_step`` of MuJoCo's C library (:mod:`robq_sim.plants._mjc`) followed by those checks,
in one call: the same C calls in the same order as a Python loop over ``mujoco.mj_step``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from robq_sim.plants._ik_kernel import (
    _COL,
    _NOTRANS,
    _ROW,
    _ddot,
    _dgesv,
    _dsyrk_upper_mirrored,
    _gemv,
    solve,
)
from robq_sim.plants._mjc import call_pp, call_ppppi

__all__ = ["CHECK", "DONE", "PYTHON", "SINGULAR", "period", "physics_checks", "readouts", "step"]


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


#: :func:`step`'s returns: the period ran and the read-outs are fresh (``DONE``), or the
#: period ran and the divergence check must run in Python (``CHECK``: a new MuJoCo warning or
#: a non-finite qpos, qvel or qacc), or nothing ran and the Python step must take the period
#: (``PYTHON``: the target out of reach, the IK not converged or singular, a joint out of range).
#: ``SINGULAR``: the Jacobian of the velocity feed-forward is singular (numpy's solve would
#: raise LinAlgError there; the plant raises it, its state as the Python step leaves it).
DONE, CHECK, PYTHON, SINGULAR = 0, 1, 2, 3


@njit(cache=True)
def readouts(ikfn, forward, m, d, site, J, qvel, xpos, xmat, setpoint, tracker, qpos, qacc,
             warn, warn_counts, pos, states, quat, dvec, dist):  # pragma: no cover - compiled
    """After a period: ``mj_forward`` (``forward``, the address of it), then the tool's
    read-outs as :class:`~robq_sim.plants.tool_readouts.ToolReadouts` computes them: ``pos``
    (3,) = the site's position (m); ``J`` (6, nv) = ``mj_jacSite`` at the site; ``states``
    (3, 2) = [(pos - setpoint) 1000, (J[:3] @ qvel) 1000] (mm, mm/s; the product numpy's
    ``cblas_dgemv``); ``quat`` (4,) = ``mju_mat2Quat`` of the site's frame; ``dist[0]`` =
    sqrt((pos - tracker) . (pos - tracker)) m (numpy's ``cblas_ddot``). ``ikfn`` the addresses of
    :data:`robq_sim.plants._ik_kernel.FN_NAMES`; ``dvec`` (3,) work. Returns :data:`CHECK`
    when ``warn`` differs from ``warn_counts`` (a new MuJoCo warning) or qpos, qvel or qacc
    holds a non-finite value (the divergence check names it), else :data:`DONE`."""
    call_pp(forward, m, d)
    nv = qvel.shape[0]
    for i in range(3):
        pos[i] = xpos[i]
        states[i, 0] = (xpos[i] - setpoint[i]) * 1000.0
    call_ppppi(ikfn[4], m, d, J.ctypes.data, J.ctypes.data + 8 * 3 * nv, site)
    _gemv(ikfn[6], _ROW, _NOTRANS, 3, nv, 1.0, J.ctypes.data, nv, qvel.ctypes.data, 1, 0.0,
          dvec.ctypes.data, 1)
    for i in range(3):
        states[i, 1] = dvec[i] * 1000.0
    call_pp(ikfn[1], quat.ctypes.data, xmat.ctypes.data)
    for i in range(3):
        dvec[i] = xpos[i] - tracker[i]
    dist[0] = math.sqrt(_ddot(ikfn[8], 3, dvec.ctypes.data, 1, dvec.ctypes.data, 1))
    for i in range(warn.shape[0]):
        if warn[i] != warn_counts[i]:
            return CHECK
    for i in range(nv):
        if not (math.isfinite(qpos[i]) and math.isfinite(qvel[i]) and math.isfinite(qacc[i])):
            return CHECK
    return DONE


@njit(cache=True)
def _rate_limit(q, q_target, dq_max, vel_counts, dq_prev):  # pragma: no cover - compiled
    """``q_target`` = ``q`` rate-limited from ``q_target`` as
    :meth:`~robq_sim.plants.servo.ServoPlant._limit_command` does (a step beyond ``dq_max``
    clipped to it and counted into ``vel_counts``; ``q`` to the bit where none is); ``dq_prev``
    the step taken. Returns True when a joint was limited."""
    n = q.shape[0]
    over = False
    for j in range(n):
        dq_prev[j] = q[j] - q_target[j]
        if abs(dq_prev[j]) > dq_max[j]:
            over = True
    if not over:
        for j in range(n):
            q_target[j] = q[j]
        return False
    for j in range(n):
        step_j = dq_prev[j]
        if abs(step_j) > dq_max[j]:
            vel_counts[j] += 1
            step_j = dq_max[j] if step_j > dq_max[j] else -dq_max[j]
        dq_prev[j] = step_j
        q_target[j] = q_target[j] + step_j
    return True


@njit(cache=True)
def _hold(q_target, ctrl, qfrc_applied, tau_ff, xfrc, force):  # pragma: no cover - compiled
    """The joint-pd period's inputs without a tool force or a feed-forward: ``force`` and the
    tool's ``xfrc`` zero, ``ctrl = q_target``, the feed-forward torques (``tau_ff``, and
    ``qfrc_applied`` with them) zeroed where one was held."""
    for i in range(3):
        force[i] = 0.0
        xfrc[i] = 0.0
    n = q_target.shape[0]
    held = False
    for j in range(n):
        ctrl[j] = q_target[j]
        if tau_ff[j] != 0.0:
            held = True
    if held:
        for j in range(n):
            tau_ff[j] = 0.0
            qfrc_applied[j] = 0.0


@njit(cache=True)
def _feedforward(ikfn, m, ffd, site, q_target, ff_qpos, v, J, A, work, y, twist, qd, ipiv, ints,
                 kv, lim, tau_ff, qfrc_applied):  # pragma: no cover - compiled
    """The velocity feed-forward of :meth:`~robq_sim.plants.servo.ServoPlant._feedforward`:
    the joint speeds J(q_target)^-1 [v; 0] on the feed-forward data ``ffd`` (mj_kinematics,
    mj_comPos, mj_jacSite into ``J``; numpy's dgesv for six joints, J^T solve(J J^T, .) for
    more, as :func:`robq_sim.plants.tool_readouts.joint_velocity`), ``tau_ff`` = clip(kv qd,
    -lim, lim) and ``qfrc_applied`` = ``tau_ff``. Returns False where LAPACK found the matrix
    singular (``tau_ff`` and ``qfrc_applied`` untouched)."""
    n = q_target.shape[0]
    for j in range(n):
        ff_qpos[j] = q_target[j]
    call_pp(ikfn[0], m, ffd)
    call_pp(ikfn[3], m, ffd)
    call_ppppi(ikfn[4], m, ffd, J.ctypes.data, J.ctypes.data + 8 * 3 * n, site)
    for i in range(3):
        twist[i] = v[i]
        twist[3 + i] = 0.0
    if n == 6:
        if _dgesv(ikfn[7], J, twist, qd, work, ipiv, ints) != 0:
            return False
    else:
        _dsyrk_upper_mirrored(ikfn[5], J, A)
        if _dgesv(ikfn[7], A, twist, y, work, ipiv, ints) != 0:
            return False
        _gemv(ikfn[6], _COL, _NOTRANS, n, 6, 1.0, J.ctypes.data, n, y.ctypes.data, 1, 0.0,
              qd.ctypes.data, 1)
    for j in range(n):
        x = kv[j] * qd[j]
        if x < -lim[j]:
            x = -lim[j]
        elif x > lim[j]:
            x = lim[j]
        tau_ff[j] = x
        qfrc_applied[j] = x
    return True


@njit(cache=True)
def step(u, setpoint, tracker, q_target, warn_counts, limited, lo, hi, dq_max, level, amax,
         tol_m, tol_rad, max_iter, ffv,
         sfn, ikfn, m, d, ikd, ik_site, site, nsub, each, shoulder, reach_max,
         target, q, ik_qpos, ik_xpos, ik_xmat, ik_quat, ik_eo, quat_ref, ik_err, ik_J, A, work, y,
         dq, ipiv, ints, reg, at_q, at, step_max, posture, gain, g, Jg, vel_counts, dq_prev,
         ctrl, qfrc_applied, tau_ff, xfrc, force, no_ctrl,
         actuator_force, qfrc_actuator, qacc, sat, acc_counts,
         clip_counts, tau, tau_servo, warn, J, qvel, xpos, xmat, qpos, pos, states, quat, dvec, dist,
         res, ffd, ff_qpos, J_ff, twist, qd, kv, lim):  # pragma: no cover - compiled
    """One control period of the joint-pd servo plant without a tool force, as
    :meth:`robq_sim.plants.servo.ServoPlant.step` takes it in Python, in one call: the
    Cartesian target ``setpoint + u / 1000``, its reach from ``shoulder`` (numpy's
    ``cblas_ddot``), the IK from ``q_target`` (:func:`robq_sim.plants._ik_kernel.solve`,
    into ``q``), the joint-range check, the rate limit (``vel_counts``, ``dq_prev``,
    ``q_target`` updated), the tool force zeroed, ``ctrl = q_target``, the velocity
    feed-forward ``ffv`` (3,) m/s (:func:`_feedforward` on the data ``ffd``; empty: none, its
    torques zeroed where they were held),
    the physics (:func:`period`, ``sfn[0]`` the address of ``mj_step``), ``sat``'s counts, the
    torques of the last physics step, and :func:`readouts` (``sfn[1]`` that of ``mj_forward``).
    ``res`` (int64): [IK iterations, the physics steps' clip count, 1 if any limit count
    (velocity-limited periods, clipped periods, clipped or over-acceleration physics steps)
    grew else 0, the clipped periods' total ``clip_counts.sum()``, 1 if ``sat.any()`` else
    0]. Returns :data:`PYTHON`
    before any physics (nothing of the plant's state touched but the IK's own data) where the
    Python step must take the period and raise, else :func:`readouts`' verdict. The
    arguments up to ``max_iter`` are those a caller may replace between periods (a new
    setpoint, limits); the others are the plant's own buffers and addresses, fixed for its
    life."""
    n = q.shape[0]
    for i in range(3):
        target[i] = setpoint[i] + u[i] / 1000.0
        dvec[i] = target[i] - shoulder[i]
    reach = math.sqrt(_ddot(ikfn[8], 3, dvec.ctypes.data, 1, dvec.ctypes.data, 1))
    if reach > reach_max:
        return PYTHON
    for j in range(n):
        q[j] = q_target[j]
    it = solve(ikfn, m, ikd, ik_site, target, q, ik_qpos, ik_xpos, ik_xmat, ik_quat, ik_eo,
               quat_ref, ik_err, ik_J, A, work, y, dq, ipiv, ints, reg, at_q, at, tol_m, tol_rad,
               max_iter, step_max, posture, gain, g, Jg)
    if it < 0 or at[4] != 1.0:
        return PYTHON
    for j in range(n):
        if limited[j] and (q[j] < lo[j] or q[j] > hi[j]):
            return PYTHON
    res[0] = it
    over = _rate_limit(q, q_target, dq_max, vel_counts, dq_prev)
    if ffv.shape[0] == 0:
        _hold(q_target, ctrl, qfrc_applied, tau_ff, xfrc, force)
    else:
        for i in range(3):
            force[i] = 0.0
            xfrc[i] = 0.0
        for j in range(n):
            ctrl[j] = q_target[j]
        if not _feedforward(ikfn, m, ffd, site, q_target, ff_qpos, ffv, J_ff, A, work, y, twist,
                            qd, ipiv, ints, kv, lim, tau_ff, qfrc_applied):
            return SINGULAR
    acc_before = 0
    for j in range(n):
        sat[j] = False
        acc_before += acc_counts[j]
    res[1] = period(sfn[0], m, d, nsub, no_ctrl, ctrl, actuator_force, qfrc_actuator, qacc,
                    level, amax, sat, acc_counts, each)
    acc_after = 0
    clips = 0
    res[4] = 0
    for j in range(n):
        if sat[j]:
            clip_counts[j] += 1
            over = True
            res[4] = 1
        acc_after += acc_counts[j]
        clips += clip_counts[j]
        tau[j] = qfrc_actuator[j]
        tau_servo[j] = actuator_force[j]
    res[2] = 1 if (over or res[1] != 0 or acc_after != acc_before) else 0
    res[3] = clips
    return readouts(ikfn, sfn[1], m, d, site, J, qvel, xpos, xmat, setpoint, tracker, qpos, qacc,
                    warn, warn_counts, pos, states, quat, dvec, dist)
