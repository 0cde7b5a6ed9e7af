"""Compiled (numba) kernel of the arm's inverse-dynamics law, one call per physics step.

Private to :mod:`robq_sim.plants.arm`. ``@njit(cache=True)``: the first process compiles
(a few seconds) and writes the machine code beside this file (or under ``NUMBA_CACHE_DIR``);
later processes load it. The law is the one stated in :mod:`robq_sim.plants.arm`:

    e_o  = R rotvec(conj(q) q_ref)          (q the tool quaternion, R its rotation matrix)
    acc  = [a (u - (p - p_set)) - b (J qd)_trans ;  kp e_o - kd (J qd)_rot]
    qdd  = J# (acc - Jdot qd),  J# = V diag(s / (s^2 + lam^2)) U^T  (lam = 0 while s_min >= thr)
    tau  = clip(M qdd + qfrc_bias - qfrc_passive, lo, hi)

``JJM`` (18, 6): rows 0-5 the site Jacobian J (translation, rotation), 6-11 its time
derivative, 12-17 the joint-space inertia M. Parameter vector ``par`` (float64,
:data:`PAR_SIZE`): [0:3] u (m), [3:6] the setpoint (m), [6:9] a (1/s^2), [9:12] b (1/s),
[12] kp (1/s^2), [13] kd (1/s), [14] the singular threshold, [15] the largest damping lam,
[16:22] the lower and [22:28] the upper torque limits (N m), [28:32] q_ref (wxyz), [32:35] the
feed-forward acceleration b r' + r'' of a moving reference (m/s^2; 0 for a fixed setpoint).
"""

from __future__ import annotations

import math

import numpy as np
from numba import carray, njit

from robq_sim.kernels import njit as declared_njit
from robq_sim.plants._mjc import (
    as_bool,
    as_f64,
    as_i64,
    call_pp,
    call_ppp,
    call_ppppi,
    call_pppppi,
)
from robq_sim.plants._servo_kernel import readouts

__all__ = ["CONTACT_NEEDED", "DONE", "FUSED", "NEEDS_CONTACT", "NEW_WARNING", "NON_FINITE",
           "PACKED_ARRAYS", "PACKED_INTS", "PAR_SIZE", "QUIET", "REFUSED", "STACKED_ROWS",
           "TORQUE_NON_FINITE", "floor_clear", "inner_law", "mat_to_quat", "orientation_error",
           "period", "stacked_period", "step", "step_packed"]

PAR_SIZE = 35
#: Return code of :func:`inner_law`: the torque is not finite (nothing written).
NON_FINITE = -1
#: Flag added to the return code of :func:`inner_law` when :func:`floor_clear` fails.
CONTACT_NEEDED = 64
#: Return codes of :func:`period`: every step done; the law's torque not finite at step
#: ``state[0]``; the floor guard failed at step ``state[0]`` (MuJoCo's step1 and the law
#: done, ``state[2]`` the law's code); a new MuJoCo warning after step ``state[0]``.
DONE, TORQUE_NON_FINITE, NEEDS_CONTACT, NEW_WARNING = 0, 1, 2, 3
#: :func:`step`'s return after a whole period: ``FUSED`` plus the verdict of
#: :func:`robq_sim.plants._servo_kernel.readouts` (its DONE, or CHECK: the Python check runs).
FUSED = 16
#: Below this norm (MuJoCo's mjMINVAL) a rotation axis is taken as (1, 0, 0).
_MIN_NORM = 1e-15


@njit(cache=True)
def floor_clear(geom_xpos, guard):  # pragma: no cover - compiled
    """True when every guarded geom's bounding sphere is above its plane by more than the
    contact margin. ``guard`` (k, 5): rows [geom id, n_x, n_y, n_z, level] with the test
    ``geom_xpos[g] . n > level``."""
    for i in range(guard.shape[0]):
        g = int(guard[i, 0])
        h = geom_xpos[g, 0] * guard[i, 1] + geom_xpos[g, 1] * guard[i, 2] + geom_xpos[g, 2] * guard[i, 3]
        if not h > guard[i, 4]:
            return False
    return True


@njit(cache=True)
def mat_to_quat(mat, q):  # pragma: no cover - compiled
    """Unit quaternion q (4,) wxyz of the rotation matrix ``mat`` (9,) row-major (Shepperd:
    the largest of w, x, y, z is found from the diagonal, the others from off-diagonal sums)."""
    tr = mat[0] + mat[4] + mat[8]
    if tr > 0.0:
        q[0] = 0.5 * math.sqrt(1.0 + tr)
        q[1] = 0.25 * (mat[7] - mat[5]) / q[0]
        q[2] = 0.25 * (mat[2] - mat[6]) / q[0]
        q[3] = 0.25 * (mat[3] - mat[1]) / q[0]
    elif mat[0] > mat[4] and mat[0] > mat[8]:
        q[1] = 0.5 * math.sqrt(1.0 + mat[0] - mat[4] - mat[8])
        q[0] = 0.25 * (mat[7] - mat[5]) / q[1]
        q[2] = 0.25 * (mat[1] + mat[3]) / q[1]
        q[3] = 0.25 * (mat[2] + mat[6]) / q[1]
    elif mat[4] > mat[8]:
        q[2] = 0.5 * math.sqrt(1.0 - mat[0] + mat[4] - mat[8])
        q[0] = 0.25 * (mat[2] - mat[6]) / q[2]
        q[1] = 0.25 * (mat[1] + mat[3]) / q[2]
        q[3] = 0.25 * (mat[5] + mat[7]) / q[2]
    else:
        q[3] = 0.5 * math.sqrt(1.0 - mat[0] - mat[4] + mat[8])
        q[0] = 0.25 * (mat[3] - mat[1]) / q[3]
        q[1] = 0.25 * (mat[2] + mat[6]) / q[3]
        q[2] = 0.25 * (mat[5] + mat[7]) / q[3]
    nrm = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    for i in range(4):
        q[i] /= nrm


@njit(cache=True)
def orientation_error(qref, q, e):  # pragma: no cover - compiled
    """Rotation vector e (3,) rad taking q to qref (q * quat(e) = qref), angle in (-pi, pi]:
    e = angle * axis of conj(q) qref."""
    w = q[0] * qref[0] + q[1] * qref[1] + q[2] * qref[2] + q[3] * qref[3]
    x = q[0] * qref[1] - q[1] * qref[0] - q[2] * qref[3] + q[3] * qref[2]
    y = q[0] * qref[2] + q[1] * qref[3] - q[2] * qref[0] - q[3] * qref[1]
    z = q[0] * qref[3] - q[1] * qref[2] + q[2] * qref[1] - q[3] * qref[0]
    s = math.sqrt(x * x + y * y + z * z)
    if s < _MIN_NORM:
        x, y, z = 1.0, 0.0, 0.0
    else:
        x, y, z = x / s, y / s, z / s
    angle = 2.0 * math.atan2(s, w)
    if angle > math.pi:
        angle -= 2.0 * math.pi
    e[0] = x * angle
    e[1] = y * angle
    e[2] = z * angle


@njit(cache=True)
def inner_law(JJM, qvel, pos, xmat, bias, passive, par, ctrl, sat, geom_xpos,
              guard):  # pragma: no cover - compiled
    """Torques of one physics step into ``ctrl`` (clipped) and ``sat[j] |= clipped``. Returns
    the number of joints clipped (0..6), plus :data:`CONTACT_NEEDED` when the floor guard
    fails; :data:`NON_FINITE` (nothing written) on a non-finite torque. Shapes: JJM (18, 6);
    qvel, bias, passive, ctrl, sat (6,); pos (3,); xmat (9,) row-major; the guard as in
    :func:`floor_clear`. Raises LinAlgError when an SVD of J is needed and fails."""
    J = JJM[0:6]
    r = np.empty(6)
    v = np.empty(6)
    for i in range(6):
        acc = 0.0
        for j in range(6):
            acc += J[i, j] * qvel[j]
        v[i] = acc
    q = np.empty(4)
    eo = np.empty(3)
    mat_to_quat(xmat, q)
    orientation_error(par[28:32], q, eo)
    kp = par[12]
    kd = par[13]
    for i in range(3):
        r[i] = par[6 + i] * (par[i] - (pos[i] - par[3 + i])) - par[9 + i] * v[i] + par[32 + i]
        eo_w = xmat[3 * i] * eo[0] + xmat[3 * i + 1] * eo[1] + xmat[3 * i + 2] * eo[2]
        r[3 + i] = kp * eo_w - kd * v[3 + i]
    for i in range(6):
        acc = 0.0
        for j in range(6):
            acc += JJM[6 + i, j] * qvel[j]
        r[i] -= acc
    qdd = np.empty(6)
    if not _exact_inverse(J, r, par[14], qdd):
        # s_min may be below the threshold: the SVD decides, and damps if so.
        U, s, Vt = np.linalg.svd(J)
        w = U.T @ r
        smin = s[5]
        thr = par[14]
        if smin >= thr:
            w /= s
        else:
            lam2 = par[15] ** 2 * (1.0 - (smin / thr) ** 2)
            w *= s / (s * s + lam2)
        qdd[:] = Vt.T @ w
    tr = np.empty(6)
    total = 0.0
    for i in range(6):
        acc = 0.0
        for j in range(6):
            acc += JJM[12 + i, j] * qdd[j]
        tr[i] = acc + bias[i] - passive[i]
        total += tr[i]
    if not math.isfinite(total):
        return NON_FINITE
    n = 0
    for j in range(6):
        t = max(min(tr[j], par[22 + j]), par[16 + j])
        ctrl[j] = t
        if t != tr[j]:
            sat[j] = True
            n += 1
    if not floor_clear(geom_xpos, guard):
        n += CONTACT_NEEDED
    return n


@njit(cache=True)
def _exact_inverse(J, r, thr, out):  # pragma: no cover - compiled
    """``out = J^-1 r`` by LU with partial pivoting when s_min(J) >= thr is proven, else False.

    The proof: s_min = 1 / ||J^-1||_2 >= 1 / ||J^-1||_F. The computed ||J^-1||_F carries a
    relative error of about cond(J) eps (~1e-14 here); no margin is added, because at
    s_min = thr the damping lam^2 = lam_max^2 (1 - (s_min / thr)^2) is zero, so the two
    branches agree there and a decision that close to the threshold changes the torque only
    by about lam_max^2 1e-14. Where the bound does not hold the SVD decides."""
    n = 6
    A = J.copy()
    piv = np.empty(n, dtype=np.int64)
    for i in range(n):
        piv[i] = i
    for c in range(n):
        p = c
        big = abs(A[c, c])
        for i in range(c + 1, n):
            if abs(A[i, c]) > big:
                big = abs(A[i, c])
                p = i
        if not big > 0.0:
            return False
        if p != c:
            for j in range(n):
                t = A[c, j]
                A[c, j] = A[p, j]
                A[p, j] = t
            t2 = piv[c]
            piv[c] = piv[p]
            piv[p] = t2
        for i in range(c + 1, n):
            f = A[i, c] / A[c, c]
            A[i, c] = f
            for j in range(c + 1, n):
                A[i, j] -= f * A[c, j]
    # ||J^-1||_F^2 column by column (P J = L U, so J^-1 e_k = U^-1 L^-1 P e_k).
    fro2 = 0.0
    x = np.empty(n)
    for k in range(n):
        for i in range(n):
            x[i] = 1.0 if piv[i] == k else 0.0
        _lu_solve(A, x)
        for i in range(n):
            fro2 += x[i] * x[i]
    if not fro2 * thr * thr <= 1.0:
        return False
    for i in range(n):
        out[i] = r[piv[i]]
    _lu_solve(A, out)
    return True


@njit(cache=True)
def _lu_solve(A, x):  # pragma: no cover - compiled
    """x <- U^-1 L^-1 x in place, for the packed unit-lower L and upper U in A."""
    n = A.shape[0]
    for i in range(n):
        acc = x[i]
        for j in range(i):
            acc -= A[i, j] * x[j]
        x[i] = acc
    for i in range(n - 1, -1, -1):
        acc = x[i]
        for j in range(i + 1, n):
            acc -= A[i, j] * x[j]
        x[i] = acc / A[i, i]


@njit(cache=True)
def period(fn, m, d, i0, nsub, ptr, site, body, JJM, qvel, pos, xmat, bias, passive, par,
           ctrl, sat, geom_xpos, guard, warn, warn_ref, motion, state):  # pragma: no cover - compiled
    """Physics steps ``i0`` .. ``nsub - 1`` of a control period, each as the plant's Python
    loop does it (:meth:`robq_sim.plants.arm.ArmPlant._physics_steps`): MuJoCo's ``mj_step1``,
    ``mj_jacSite``, ``mj_jacDot`` and ``mj_fullM`` (C, :mod:`robq_sim.plants._mjc`),
    :func:`inner_law`, ``mj_step2``, then the warning counters against ``warn_ref``.

    ``fn`` (5,) the addresses of mj_step1, mj_step2, mj_jacSite, mj_jacDot, mj_fullM; ``m``,
    ``d`` the model's and data's; ``ptr`` (6,) those of the Jacobian's translation and
    rotation rows, of Jdot's, of M and of the tool point, all inside ``JJM`` and the data;
    ``site``, ``body`` the tool site and body ids; ``motion`` (14,): [moving (0 or 1), the
    setpoint (3,), r' (3,), r'' (3,), b (3,), h s]: a moving reference sets ``par[3:6]`` =
    sp + r' t + (t^2 / 2) r'' and ``par[32:35]`` = b (r' + t r'') + r'' at t = i h before
    step i, the Python loop's arithmetic in its order; the rest as :func:`inner_law` takes
    them. ``state`` (3,) int64: [the step reached, torque clips counted (added to), the law's
    code where the floor guard failed]. Returns :data:`DONE` or the code of the event the
    plant handles (the module's codes); raises LinAlgError where :func:`inner_law` does."""
    step1, step2, jac_site, jac_dot, full_m = fn[0], fn[1], fn[2], fn[3], fn[4]
    moving = motion[0] != 0.0
    h = motion[13]
    nw = warn.shape[0]
    for i in range(i0, nsub):
        state[0] = i
        if moving:
            t_in = i * h
            for k in range(3):
                par[3 + k] = motion[1 + k] + motion[4 + k] * t_in + (0.5 * t_in * t_in) * motion[7 + k]
                par[32 + k] = motion[10 + k] * (motion[4 + k] + t_in * motion[7 + k]) + motion[7 + k]
        call_pp(step1, m, d)
        call_ppppi(jac_site, m, d, ptr[0], ptr[1], site)
        call_pppppi(jac_dot, m, d, ptr[2], ptr[3], ptr[5], body)
        call_ppp(full_m, m, d, ptr[4])
        code = inner_law(JJM, qvel, pos, xmat, bias, passive, par, ctrl, sat, geom_xpos, guard)
        if code:
            if code < 0:
                return TORQUE_NON_FINITE
            if code >= CONTACT_NEEDED:
                state[2] = code
                return NEEDS_CONTACT
            state[1] += code
        call_pp(step2, m, d)
        for w in range(nw):
            if warn[w] != warn_ref[w]:
                return NEW_WARNING
    state[0] = nsub
    return DONE


@njit(cache=True)
def step(u, setpoint, warn_ref, guard, tracker, fn, m, d, nsub, ptr, site, body, JJM, qvel, pos,
         xmat, bias, passive, par, ctrl, sat, geom_xpos, warn, motion, state, force, xfrc,
         clip_counts, rofn, forward, J, qpos, qacc, ro_pos, ro_states, ro_quat, ro_work,
         ro_dist):  # pragma: no cover - compiled
    """A control period of the plant without a tool force or a moving reference, as
    :meth:`robq_sim.plants.arm.ArmPlant.step` takes it in Python: ``par[0:3] = u / 1000``,
    ``par[3:6] = setpoint``, no feed-forward, the tool force zero, ``sat`` cleared, the
    period (:func:`period` from step 0, ``state[1]`` its clips), then ``clip_counts += sat``
    and the read-outs (:func:`robq_sim.plants._servo_kernel.readouts`: the kinematics of
    :func:`~robq_sim.plants._servo_kernel.settle`, ``rofn`` the C functions it takes and
    ``forward`` the address of mj_forward where it needs it). Returns :data:`FUSED` plus
    the read-outs' verdict, or the event of :func:`period` that stopped it (the plant then
    goes on as after that event); raises LinAlgError where :func:`period` does."""
    for i in range(3):
        par[i] = u[i] / 1000.0
        par[3 + i] = setpoint[i]
        par[32 + i] = 0.0
        force[i] = 0.0
        xfrc[i] = 0.0
    for j in range(sat.shape[0]):
        sat[j] = False
    motion[0] = 0.0
    state[1] = 0
    event = period(fn, m, d, 0, nsub, ptr, site, body, JJM, qvel, pos, xmat, bias, passive, par,
                   ctrl, sat, geom_xpos, guard, warn, warn_ref, motion, state)
    if event != DONE:
        return event
    for j in range(sat.shape[0]):
        if sat[j]:
            clip_counts[j] += 1
    return FUSED + readouts(rofn, forward, m, d, site, J, qvel, pos, xmat, setpoint, tracker, qpos,
                            qacc, warn, warn_ref, ro_pos, ro_states, ro_quat, ro_work, ro_dist)


#: :func:`step_packed`'s tables: the names of :func:`step`'s arguments it takes as the
#: addresses and shapes of their arrays (``addr``, ``shape``) and as ints (``ival``), in
#: these orders (:func:`robq_sim.plants._packing.pack`).
PACKED_ARRAYS = ("fn", "ptr", "JJM", "qvel", "pos", "xmat", "bias", "passive", "par", "ctrl", "sat",
                 "geom_xpos", "motion", "state", "force", "xfrc", "clip_counts", "rofn", "J", "qpos", "qacc",
                 "ro_pos", "ro_states", "ro_quat", "ro_work", "ro_dist")
PACKED_INTS = ("m", "d", "nsub", "site", "body", "forward")


@declared_njit(cache=True)
def step_packed(u, setpoint, warn_ref, guard, tracker, warn, addr, shape,
                ival):  # pragma: no cover - compiled
    """:func:`step` with the plant's fixed buffers and addresses packed (``addr`` the data
    addresses of the arrays :data:`PACKED_ARRAYS` names, ``shape`` their shapes, ``ival`` the
    ints of :data:`PACKED_INTS`; ``warn`` MuJoCo's warning counters, strided): the same call
    of :func:`step` on the same memory, so the same bits; 9 arguments instead of 38."""
    m = ival[0]
    d = ival[1]
    nsub = ival[2]
    site = ival[3]
    body = ival[4]
    forward = ival[5]
    fn = carray(as_i64(addr[0]), (shape[0, 0],))
    ptr = carray(as_i64(addr[1]), (shape[1, 0],))
    JJM = carray(as_f64(addr[2]), (shape[2, 0], shape[2, 1]))
    qvel = carray(as_f64(addr[3]), (shape[3, 0],))
    pos = carray(as_f64(addr[4]), (shape[4, 0],))
    xmat = carray(as_f64(addr[5]), (shape[5, 0],))
    bias = carray(as_f64(addr[6]), (shape[6, 0],))
    passive = carray(as_f64(addr[7]), (shape[7, 0],))
    par = carray(as_f64(addr[8]), (shape[8, 0],))
    ctrl = carray(as_f64(addr[9]), (shape[9, 0],))
    sat = carray(as_bool(addr[10]), (shape[10, 0],))
    geom_xpos = carray(as_f64(addr[11]), (shape[11, 0], shape[11, 1]))
    motion = carray(as_f64(addr[12]), (shape[12, 0],))
    state = carray(as_i64(addr[_STATE_ROW]), (shape[_STATE_ROW, 0],))
    force = carray(as_f64(addr[14]), (shape[14, 0],))
    xfrc = carray(as_f64(addr[15]), (shape[15, 0],))
    clip_counts = carray(as_i64(addr[16]), (shape[16, 0],))
    rofn = carray(as_i64(addr[17]), (shape[17, 0],))
    J = carray(as_f64(addr[18]), (shape[18, 0], shape[18, 1]))
    qpos = carray(as_f64(addr[19]), (shape[19, 0],))
    qacc = carray(as_f64(addr[20]), (shape[20, 0],))
    ro_pos = carray(as_f64(addr[21]), (shape[21, 0],))
    ro_states = carray(as_f64(addr[22]), (shape[22, 0], shape[22, 1]))
    ro_quat = carray(as_f64(addr[23]), (shape[23, 0],))
    ro_work = carray(as_f64(addr[24]), (shape[24, 0],))
    ro_dist = carray(as_f64(addr[25]), (shape[25, 0],))
    return step(u, setpoint, warn_ref, guard, tracker, fn, m, d, nsub, ptr, site, body, JJM, qvel, pos, xmat,
                bias, passive, par, ctrl, sat, geom_xpos, warn, motion, state, force, xfrc, clip_counts, rofn,
                forward, J, qpos, qacc, ro_pos, ro_states, ro_quat, ro_work, ro_dist)


#: :func:`stacked_period`'s address table: :data:`PACKED_ARRAYS`'s rows, then these.
STACKED_ROWS = ("setpoint", "guard", "tracker", "u")
#: :func:`stacked_period`'s returns besides :func:`step`'s: the command refused (not a
#: finite (3, 1) array: nothing done); the whole period done with no clip and the
#: read-outs' verdict DONE (what a Python caller has nothing to do after).
REFUSED, QUIET = -16, 1024
_STATE_ROW = PACKED_ARRAYS.index("state")


@declared_njit("int64(float64[:, ::1], int32[::1], int32[:], int64[::1], int64[:, ::1], int64[::1])",
               cache=True)
def stacked_period(U, warn_ref, warn, addr, shape, ival):  # pragma: no cover - compiled
    """:func:`step_packed` of the stacked command ``U`` (3, 1) mm, its other arguments
    packed: ``addr`` and ``shape`` :data:`PACKED_ARRAYS`'s rows, then
    :data:`STACKED_ROWS`'s (the setpoint, the floor guard's rows, the tracker position and
    a (3,) buffer the command is copied into), ``ival`` :data:`PACKED_INTS`. Returns
    :data:`REFUSED` with nothing done where ``U`` is not (3, 1) or not finite (the Python
    step refuses it), :data:`QUIET` where :func:`step` returned :data:`FUSED` and clipped
    no torque (``state[1]`` 0), else :func:`step`'s return; raises what it raises. Declared
    with its one signature: an argument of another type is a TypeError, never a compile."""
    if U.shape[0] != 3 or U.shape[1] != 1:
        return REFUSED
    n = len(PACKED_ARRAYS)
    u = carray(as_f64(addr[n + 3]), (3,))
    for i in range(3):
        v = U[i, 0]
        if not math.isfinite(v):
            return REFUSED
        u[i] = v
    setpoint = carray(as_f64(addr[n]), (3,))
    guard = carray(as_f64(addr[n + 1]), (shape[n + 1, 0], shape[n + 1, 1]))
    tracker = carray(as_f64(addr[n + 2]), (3,))
    code = step_packed(u, setpoint, warn_ref, guard, tracker, warn, addr, shape, ival)
    state = carray(as_i64(addr[_STATE_ROW]), (shape[_STATE_ROW, 0],))
    if code == FUSED and state[1] == 0:
        return QUIET
    return code
