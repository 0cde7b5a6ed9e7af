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
from numba import carray, njit

from robq_sim.kernels import njit as declared_njit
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
from robq_sim.plants._mjc import as_bool, as_f64, as_i64, call_pp, call_ppppi

__all__ = ["CHECK", "DONE", "MAXVAL", "PACKED_ARRAYS", "PACKED_FLOATS", "PACKED_INTS", "PYTHON", "QUIET",
           "REFUSED", "SINGULAR", "STACKED_FIXED", "STACKED_ROWS", "period", "physics_checks", "readouts",
           "settle", "stacked_period", "stacked_reading", "step", "step_packed"]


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
    """After a period: :func:`settle` (``forward`` the address of ``mj_forward``), then the
    tool's read-outs as :class:`~robq_sim.plants.tool_readouts.ToolReadouts` computes them: ``pos``
    (3,) = the site's position (m); ``J`` (6, nv) = ``mj_jacSite`` at the site; ``states``
    (3, 2) = [(pos - setpoint) 1000, (J[:3] @ qvel) 1000] (mm, mm/s; the product numpy's
    ``cblas_dgemv``); ``quat`` (4,) = ``mju_mat2Quat`` of the site's frame; ``dist[0]`` =
    sqrt((pos - tracker) . (pos - tracker)) m (numpy's ``cblas_ddot``). ``ikfn`` the addresses of
    :data:`robq_sim.plants._ik_kernel.FN_NAMES`; ``dvec`` (3,) work. Returns :data:`CHECK`
    when ``warn`` differs from ``warn_counts`` (a new MuJoCo warning) or qpos, qvel or qacc
    holds a non-finite value (the divergence check names it), else :data:`DONE`."""
    settle(ikfn, forward, m, d, qpos, qvel)
    return _readouts_now(ikfn, m, d, site, J, qvel, xpos, xmat, setpoint, tracker, qpos, qacc,
                         warn, warn_counts, pos, states, quat, dvec, dist)


#: MuJoCo's mjMAXVAL: mj_step's checks take a qpos or qvel entry beyond it (or not finite)
#: as bad (a warning and a reset).
MAXVAL = 1e10


@njit(cache=True)
def settle(ikfn, forward, m, d, qpos, qvel):  # pragma: no cover - compiled
    """The kinematics of the state a period ends in, for its read-outs: ``mj_kinematics`` and
    ``mj_comPos`` (``ikfn[0]``, ``ikfn[3]``; the site's pose and its Jacobian need no more)
    while every qpos and qvel entry is within :data:`MAXVAL`, else ``mj_forward``
    (``forward``), as :meth:`robq_sim.plants.tool_readouts.ToolReadouts._settle` does. The next
    ``mj_step`` recomputes every other stage from qpos, qvel, act, ctrl and the applied
    forces, and ``mj_forward`` writes none of those nor ``qacc_warmstart``, so the next
    period is the same either way. Returns True where it ran ``mj_forward``."""
    for i in range(qpos.shape[0]):
        if not abs(qpos[i]) <= MAXVAL:
            call_pp(forward, m, d)
            return True
    for i in range(qvel.shape[0]):
        if not abs(qvel[i]) <= MAXVAL:
            call_pp(forward, m, d)
            return True
    call_pp(ikfn[0], m, d)
    call_pp(ikfn[3], m, d)
    return False


@njit(cache=True)
def _readouts_now(ikfn, m, d, site, J, qvel, xpos, xmat, setpoint, tracker, qpos, qacc, warn,
                  warn_counts, pos, states, quat, dvec, dist):  # pragma: no cover - compiled
    """:func:`readouts` on the kinematics the data holds (no ``mj_forward``)."""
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
    torques of the last physics step, and :func:`readouts` (``sfn[1]`` the address of
    ``mj_forward``).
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


#: :func:`step_packed`'s tables: the names of :func:`step`'s arguments it takes as the
#: addresses and shapes of their arrays (``ptr``, ``shape``), as ints (``ival``, ``each`` 0
#: or 1) and as floats (``fval``), in these orders.
PACKED_ARRAYS = ("sfn", "ikfn", "shoulder", "target", "q", "ik_qpos", "ik_xpos", "ik_xmat", "ik_quat",
                 "ik_eo", "quat_ref", "ik_err", "ik_J", "A", "work", "y", "dq", "ipiv", "ints", "reg", "at_q",
                 "at", "posture", "g", "Jg", "vel_counts", "dq_prev", "ctrl", "qfrc_applied", "tau_ff",
                 "xfrc", "force", "no_ctrl", "actuator_force", "qfrc_actuator", "qacc", "sat", "acc_counts",
                 "clip_counts", "tau", "tau_servo", "J", "qvel", "xpos", "xmat", "qpos", "pos", "states",
                 "quat", "dvec", "dist", "res", "ff_qpos", "J_ff", "twist", "qd", "kv", "lim")
PACKED_INTS = ("m", "d", "ikd", "ik_site", "site", "nsub", "each", "ffd")
PACKED_FLOATS = ("reach_max", "step_max", "gain")


@declared_njit(cache=True)
def step_packed(u, setpoint, tracker, q_target, warn_counts, limited, lo, hi, dq_max, level,
                amax, tol_m, tol_rad, max_iter, ffv, warn, ptr, shape, ival,
                fval):  # pragma: no cover - compiled
    """:func:`step` with the plant's fixed buffers and addresses packed: ``ptr`` (int64) the
    data addresses of the arrays :data:`PACKED_ARRAYS` names (float64, int64 or bool, each
    C-contiguous, alive as long as the plant that holds them), ``shape`` (int64, (len, 2))
    their shapes (a 1-D array's second entry unused), ``ival`` the ints of
    :data:`PACKED_INTS` and ``fval`` the floats of :data:`PACKED_FLOATS`; ``warn`` MuJoCo's
    warning counters (strided). The same call of :func:`step` on the same memory, so the same
    bits; one dispatch of 20 arguments instead of 85."""
    m = ival[0]
    d = ival[1]
    ikd = ival[2]
    ik_site = ival[3]
    site = ival[4]
    nsub = ival[5]
    each = ival[6] != 0
    ffd = ival[7]
    reach_max = fval[0]
    step_max = fval[1]
    gain = fval[2]
    sfn = carray(as_i64(ptr[0]), (shape[0, 0],))
    ikfn = carray(as_i64(ptr[1]), (shape[1, 0],))
    shoulder = carray(as_f64(ptr[2]), (shape[2, 0],))
    target = carray(as_f64(ptr[3]), (shape[3, 0],))
    q = carray(as_f64(ptr[4]), (shape[4, 0],))
    ik_qpos = carray(as_f64(ptr[5]), (shape[5, 0],))
    ik_xpos = carray(as_f64(ptr[6]), (shape[6, 0],))
    ik_xmat = carray(as_f64(ptr[7]), (shape[7, 0],))
    ik_quat = carray(as_f64(ptr[8]), (shape[8, 0],))
    ik_eo = carray(as_f64(ptr[9]), (shape[9, 0],))
    quat_ref = carray(as_f64(ptr[10]), (shape[10, 0],))
    ik_err = carray(as_f64(ptr[11]), (shape[11, 0],))
    ik_J = carray(as_f64(ptr[12]), (shape[12, 0], shape[12, 1]))
    A = carray(as_f64(ptr[13]), (shape[13, 0], shape[13, 1]))
    work = carray(as_f64(ptr[14]), (shape[14, 0], shape[14, 1]))
    y = carray(as_f64(ptr[15]), (shape[15, 0],))
    dq = carray(as_f64(ptr[16]), (shape[16, 0],))
    ipiv = carray(as_i64(ptr[17]), (shape[17, 0],))
    ints = carray(as_i64(ptr[18]), (shape[18, 0],))
    reg = carray(as_f64(ptr[19]), (shape[19, 0], shape[19, 1]))
    at_q = carray(as_f64(ptr[20]), (shape[20, 0],))
    at = carray(as_f64(ptr[21]), (shape[21, 0],))
    posture = carray(as_f64(ptr[22]), (shape[22, 0],))
    g = carray(as_f64(ptr[23]), (shape[23, 0],))
    Jg = carray(as_f64(ptr[24]), (shape[24, 0],))
    vel_counts = carray(as_i64(ptr[25]), (shape[25, 0],))
    dq_prev = carray(as_f64(ptr[26]), (shape[26, 0],))
    ctrl = carray(as_f64(ptr[27]), (shape[27, 0],))
    qfrc_applied = carray(as_f64(ptr[28]), (shape[28, 0],))
    tau_ff = carray(as_f64(ptr[29]), (shape[29, 0],))
    xfrc = carray(as_f64(ptr[30]), (shape[30, 0],))
    force = carray(as_f64(ptr[31]), (shape[31, 0],))
    no_ctrl = carray(as_f64(ptr[32]), (shape[32, 0], shape[32, 1]))
    actuator_force = carray(as_f64(ptr[33]), (shape[33, 0],))
    qfrc_actuator = carray(as_f64(ptr[34]), (shape[34, 0],))
    qacc = carray(as_f64(ptr[35]), (shape[35, 0],))
    sat = carray(as_bool(ptr[36]), (shape[36, 0],))
    acc_counts = carray(as_i64(ptr[37]), (shape[37, 0],))
    clip_counts = carray(as_i64(ptr[38]), (shape[38, 0],))
    tau = carray(as_f64(ptr[39]), (shape[39, 0],))
    tau_servo = carray(as_f64(ptr[40]), (shape[40, 0],))
    J = carray(as_f64(ptr[41]), (shape[41, 0], shape[41, 1]))
    qvel = carray(as_f64(ptr[42]), (shape[42, 0],))
    xpos = carray(as_f64(ptr[43]), (shape[43, 0],))
    xmat = carray(as_f64(ptr[44]), (shape[44, 0],))
    qpos = carray(as_f64(ptr[45]), (shape[45, 0],))
    pos = carray(as_f64(ptr[46]), (shape[46, 0],))
    states = carray(as_f64(ptr[47]), (shape[47, 0], shape[47, 1]))
    quat = carray(as_f64(ptr[48]), (shape[48, 0],))
    dvec = carray(as_f64(ptr[49]), (shape[49, 0],))
    dist = carray(as_f64(ptr[50]), (shape[50, 0],))
    res = carray(as_i64(ptr[51]), (shape[51, 0],))
    ff_qpos = carray(as_f64(ptr[52]), (shape[52, 0],))
    J_ff = carray(as_f64(ptr[53]), (shape[53, 0], shape[53, 1]))
    twist = carray(as_f64(ptr[54]), (shape[54, 0],))
    qd = carray(as_f64(ptr[55]), (shape[55, 0],))
    kv = carray(as_f64(ptr[56]), (shape[56, 0],))
    lim = carray(as_f64(ptr[57]), (shape[57, 0],))
    return step(u, setpoint, tracker, q_target, warn_counts, limited, lo, hi, dq_max, level, amax, tol_m,
                tol_rad, max_iter, ffv, sfn, ikfn, m, d, ikd, ik_site, site, nsub, each, shoulder, reach_max,
                target, q, ik_qpos, ik_xpos, ik_xmat, ik_quat, ik_eo, quat_ref, ik_err, ik_J, A, work, y, dq,
                ipiv, ints, reg, at_q, at, step_max, posture, gain, g, Jg, vel_counts, dq_prev, ctrl,
                qfrc_applied, tau_ff, xfrc, force, no_ctrl, actuator_force, qfrc_actuator, qacc, sat,
                acc_counts, clip_counts, tau, tau_servo, warn, J, qvel, xpos, xmat, qpos, pos, states, quat,
                dvec, dist, res, ffd, ff_qpos, J_ff, twist, qd, kv, lim)


#: :func:`stacked_period`'s address table: :data:`PACKED_ARRAYS`'s rows, then these (its
#: ``ival`` :data:`PACKED_INTS` then ``max_iter``, its ``fval`` :data:`PACKED_FLOATS` then
#: ``tol_m`` and ``tol_rad``).
STACKED_ROWS = ("setpoint", "tracker", "q_target", "limited", "lo", "hi", "dq_max", "level", "amax",
                "ffv", "u")
#: :func:`stacked_period`'s returns besides :func:`step`'s: the command refused (not a
#: finite (3, 1) array: nothing done); the period done with the verdict DONE, no clip and
#: no limit count grown (``res[1]`` and ``res[2]`` 0: what a Python caller has nothing to
#: do after).
REFUSED, QUIET = -16, 1024
_RES_ROW = PACKED_ARRAYS.index("res")


@declared_njit("int64(float64[:, ::1], int32[::1], int32[:], int64[::1], int64[:, ::1], int64[::1], "
               "float64[::1])", cache=True)
def stacked_period(U, warn_counts, warn, ptr, shape, ival, fval):  # pragma: no cover - compiled
    """:func:`step_packed` of the stacked command ``U`` (3, 1) mm, the arguments a caller
    may replace between periods packed with the others (:data:`STACKED_ROWS`, the last a
    (3,) buffer the command is copied into); ``warn_counts`` (rebound where a warning is
    handled) and MuJoCo's strided ``warn`` given. Returns :data:`REFUSED` with nothing done
    where ``U`` is not (3, 1) or not finite (the Python step refuses it), :data:`QUIET`
    where :func:`step` returned DONE with ``res[1]`` and ``res[2]`` 0, else :func:`step`'s
    return. Declared with its one signature: an argument of another type is a TypeError,
    never a compile."""
    if U.shape[0] != 3 or U.shape[1] != 1:
        return REFUSED
    n = len(PACKED_ARRAYS)
    u = carray(as_f64(ptr[n + 10]), (3,))
    for i in range(3):
        v = U[i, 0]
        if not math.isfinite(v):
            return REFUSED
        u[i] = v
    setpoint = carray(as_f64(ptr[n]), (3,))
    tracker = carray(as_f64(ptr[n + 1]), (3,))
    q_target = carray(as_f64(ptr[n + 2]), (shape[n + 2, 0],))
    limited = carray(as_bool(ptr[n + 3]), (shape[n + 3, 0],))
    lo = carray(as_f64(ptr[n + 4]), (shape[n + 4, 0],))
    hi = carray(as_f64(ptr[n + 5]), (shape[n + 5, 0],))
    dq_max = carray(as_f64(ptr[n + 6]), (shape[n + 6, 0],))
    level = carray(as_f64(ptr[n + 7]), (shape[n + 7, 0],))
    amax = carray(as_f64(ptr[n + 8]), (shape[n + 8, 0],))
    ffv = carray(as_f64(ptr[n + 9]), (shape[n + 9, 0],))
    m = len(PACKED_INTS)
    k = len(PACKED_FLOATS)
    code = step_packed(u, setpoint, tracker, q_target, warn_counts, limited, lo, hi, dq_max, level, amax,
                       fval[k], fval[k + 1], ival[m], ffv, warn, ptr, shape, ival, fval)
    res = carray(as_i64(ptr[_RES_ROW]), (shape[_RES_ROW, 0],))
    if code == DONE and res[1] == 0 and res[2] == 0:
        return QUIET
    return code


#: :func:`stacked_reading`'s address table: its first rows, in this order (the flat
#: array's sources follow them; ``fn`` holds the address of numpy's ``cblas_ddot``).
STACKED_FIXED = ("pos", "states", "dist", "offset_mm", "sat", "clip_counts", "X", "Y", "V", "flat", "fn")
_N_FIXED = len(STACKED_FIXED)


@declared_njit("Tuple((boolean, int64, float64))(float64[::1], float64, float64, float64, "
               "int64[::1], int64[:, ::1])", cache=True)
def stacked_reading(g, cr, base_mm, per_metre_mm, addr, shape):  # pragma: no cover - compiled
    """The tracked arm's reading of a compiled period's read-outs and its step's values, in
    the stacked step's arrays (:meth:`robq_sim.plants.arm_run.TrackedArmPlant.step_stacked`).

    The rows of ``addr`` (int64 data addresses) and ``shape`` ((rows, 2) int64, a 1-D
    array's second entry 0) are :data:`STACKED_FIXED`'s arrays, then the flat array's
    sources (float64 1-D, copied into ``flat`` one after the other). With n = sqrt(g . g)
    (numpy's ``cblas_ddot``, as ``g.dot(g)``), r = base_mm + per_metre_mm dist[0] (mm, the
    tracker's radius of the period's distance) and s = r cr / n: ``Y[i, 0]`` = (pos[i] 1000
    + g[i] s) - offset_mm[i], ``V[i, 0, 0]`` = r r, ``X[i]`` = ``states[i]``: the float64
    operations of :meth:`robq_sim.plants.tracker.LaserTracker.reading_list` in its order,
    on the draws the caller made as it makes them (``g`` the three normals, ``cr`` the
    uniform draw to the power 1/3, or 1.0 on the sphere: r 1.0 is r). Returns (any ``sat``,
    the sum of ``clip_counts``, r): the clip state and the radius as Python's bool, int and
    float; or, where n = 0 (the direction drawn again), (False, 0, -1.0) with nothing
    written. Declared with its one signature: the background compile
    (:mod:`robq_sim.warmup`) caches it."""
    fn = carray(as_i64(addr[10]), (1,))
    nn = _ddot(fn[0], 3, g.ctypes.data, 1, g.ctypes.data, 1)
    if nn == 0.0:
        return False, 0, -1.0
    n = math.sqrt(nn)
    pos = carray(as_f64(addr[0]), (3,))
    states = carray(as_f64(addr[1]), (shape[1, 0], shape[1, 1]))
    dist = carray(as_f64(addr[2]), (1,))
    offset = carray(as_f64(addr[3]), (3,))
    sat = carray(as_bool(addr[4]), (shape[4, 0],))
    clips = carray(as_i64(addr[5]), (shape[5, 0],))
    X = carray(as_f64(addr[6]), (shape[6, 0], shape[6, 1]))
    Y = carray(as_f64(addr[7]), (shape[7, 0], 1))
    V = carray(as_f64(addr[8]), (shape[8, 0], 1, 1))
    flat = carray(as_f64(addr[9]), (shape[9, 0],))
    r = base_mm + per_metre_mm * dist[0]
    s = (r * cr) / n
    r2 = r * r
    for i in range(3):
        for j in range(X.shape[1]):
            X[i, j] = states[i, j]
        Y[i, 0] = (pos[i] * 1000.0 + g[i] * s) - offset[i]
        V[i, 0, 0] = r2
    o = 0
    for row in range(_N_FIXED, addr.shape[0]):
        m = shape[row, 0]
        src = carray(as_f64(addr[row]), (m,))
        for t in range(m):
            flat[o + t] = src[t]
        o += m
    any_sat = False
    for j in range(sat.shape[0]):
        if sat[j]:
            any_sat = True
    total = 0
    for j in range(clips.shape[0]):
        total += clips[j]
    return any_sat, total, r
