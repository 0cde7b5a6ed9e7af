"""The servo plants' Newton IK (:class:`robq_sim.plants.servo_ik.NewtonIK`, no posture) in one
compiled call.

Private to :mod:`robq_sim.plants.servo_ik`. ``@njit(cache=True)``. The iteration is the
Python one step for step: MuJoCo's ``mj_kinematics``, ``mju_mat2Quat``, ``mju_subQuat``,
``mj_comPos`` and ``mj_jacSite`` (C, :mod:`robq_sim.plants._mjc`), and the linear algebra
numpy does, as numpy does it: ``J @ J.T`` is numpy's ``cblas_dsyrk`` (upper triangle, then
mirrored), ``np.linalg.solve`` its LAPACK ``dgesv`` on a column-major copy, ``J.T @ y`` and
``R @ e`` its ``cblas_dgemv``, ``v.dot(v)`` its ``cblas_ddot``, all called in numpy's own
OpenBLAS (the library numpy has loaded, :func:`robq_sim.plants._mjc.blas_address`); the
element-wise steps (differences, sums, the step cap) are the same float64 operations in
the same order. :func:`check` compares the calls with numpy's on random inputs before a
solver uses them.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from robq_sim.plants._mjc import call, call_pp, call_ppp, call_ppppi

__all__ = ["FALLBACK", "FN_NAMES", "check", "solve"]

#: The C functions :func:`solve` takes, in the order of its ``fn`` (MuJoCo's, then numpy's BLAS).
FN_NAMES = ("mj_kinematics", "mju_mat2Quat", "mju_subQuat", "mj_comPos", "mj_jacSite",
            "cblas_dsyrk", "cblas_dgemv", "dgesv_", "cblas_ddot")
#: :func:`solve`'s return where LAPACK found the matrix singular: the caller solves in numpy.
FALLBACK = -1

_syrk = call("iiilldpldpl")
_gemv = call("iilldplpldpl")
_gesv = call("pppppppp")
_ddot = call("lplpl", "d")

_ROW, _COL, _NOTRANS, _UPPER = 101, 102, 111, 121


@njit(cache=True)
def _same(a, b):  # pragma: no cover - compiled
    """a and b (n,) float64 hold the same bytes (as ``a.tobytes() == b.tobytes()``)."""
    ia, ib = a.view(np.int64), b.view(np.int64)
    for i in range(ia.shape[0]):
        if ia[i] != ib[i]:
            return False
    return True


@njit(cache=True)
def _norm3(v, o):  # pragma: no cover - compiled
    return math.sqrt(v[o] ** 2 + v[o + 1] ** 2 + v[o + 2] ** 2)


@njit(cache=True)
def _dsyrk_upper_mirrored(fn, J, C):  # pragma: no cover - compiled
    """C = J @ J.T as numpy's matmul computes it: dsyrk into the upper triangle, mirrored."""
    n, k = J.shape
    _syrk(fn, _ROW, _UPPER, _NOTRANS, n, k, 1.0, J.ctypes.data, k, 0.0, C.ctypes.data, n)
    for i in range(n):
        for j in range(i + 1, n):
            C[j, i] = C[i, j]


@njit(cache=True)
def _dgesv(fn, A, b, out, work, ipiv, ints):  # pragma: no cover - compiled
    """out = np.linalg.solve(A, b) as numpy's gufunc computes it (A copied column-major into
    ``work``, b into ``out``, LAPACK dgesv); returns LAPACK's info (0: solved)."""
    n = A.shape[0]
    for j in range(n):
        for i in range(n):
            work[j, i] = A[i, j]
        out[j] = b[j]
    ints[0] = n
    ints[1] = 1
    ints[2] = 0
    base = ints.ctypes.data
    _gesv(fn, base, base + 8, work.ctypes.data, base, ipiv.ctypes.data, out.ctypes.data, base,
          base + 16)
    return ints[2]


@njit(cache=True)
def _evaluate(fn, m, d, target, q, qpos, xpos, xmat, quat, eo, quat_ref, err, at_q,
              at):  # pragma: no cover - compiled
    """The kinematics at ``q`` in the solver's data and the pose error there (``err``, as
    :meth:`NewtonIK._error`); ``at_q`` = q, ``at[0:2]`` = [1.0, the orientation residual].
    Returns the position and orientation residuals."""
    n = q.shape[0]
    for i in range(n):
        qpos[i] = q[i]
    call_pp(fn[0], m, d)
    for i in range(3):
        err[i] = target[i] - xpos[i]
    call_pp(fn[1], quat.ctypes.data, xmat.ctypes.data)
    call_ppp(fn[2], eo.ctypes.data, quat_ref.ctypes.data, quat.ctypes.data)
    _gemv(fn[6], _ROW, _NOTRANS, 3, 3, 1.0, xmat.ctypes.data, 3, eo.ctypes.data, 1, 0.0,
          err.ctypes.data + 24, 1)
    res_p = _norm3(err, 0)
    res_o = _norm3(err, 3)
    for i in range(n):
        at_q[i] = q[i]
    at[0] = 1.0
    at[1] = res_o
    return res_p, res_o


@njit(cache=True)
def _posture_step(fn, m, d, site, q, posture, gain, J, A, work, y, dq, g, Jg, ipiv, ints,
                  reg):  # pragma: no cover - compiled
    """q += gain (I - J^+ J)(posture - q) as :meth:`NewtonIK._posture_step` computes it at
    ``q`` (the data's kinematics at q): g = posture - q, J^+ J g = J^T solve(J J^T + reg,
    J g) (numpy's dsyrk, dgemv, dgesv, dgemv), q + gain (g - J^+ J g). Returns False where
    LAPACK found the matrix singular (nothing changed)."""
    n = q.shape[0]
    call_pp(fn[3], m, d)
    call_ppppi(fn[4], m, d, J.ctypes.data, J.ctypes.data + 8 * 3 * n, site)
    for i in range(n):
        g[i] = posture[i] - q[i]
    _dsyrk_upper_mirrored(fn[5], J, A)
    for i in range(6):
        for j in range(6):
            A[i, j] = A[i, j] + reg[i, j]
    _gemv(fn[6], _ROW, _NOTRANS, 6, n, 1.0, J.ctypes.data, n, g.ctypes.data, 1, 0.0,
          Jg.ctypes.data, 1)
    if _dgesv(fn[7], A, Jg, y, work, ipiv, ints) != 0:
        return False
    _gemv(fn[6], _COL, _NOTRANS, n, 6, 1.0, J.ctypes.data, n, y.ctypes.data, 1, 0.0,
          dq.ctypes.data, 1)
    for i in range(n):
        q[i] = q[i] + gain * (g[i] - dq[i])
    return True


@njit(cache=True)
def solve(fn, m, d, site, target, q, qpos, xpos, xmat, quat, eo, quat_ref, err, J, A, work,
          y, dq, ipiv, ints, reg, at_q, at, tol_m, tol_rad, max_iter, step_max, posture, gain,
          g, Jg):  # pragma: no cover - compiled
    """:meth:`NewtonIK.solve` from ``q`` (updated in place) toward ``target``.

    ``fn`` the addresses of :data:`FN_NAMES`; ``m``, ``d`` the model's and the solver's
    data's; ``qpos``, ``xpos``, ``xmat`` views into that data (the site's); ``quat``, ``eo``,
    ``err`` (6,) [position; orientation], ``J`` (6, n) C-ordered, ``A`` and ``work`` (6, 6),
    ``y``, ``dq`` (n,), ``ipiv`` and ``ints`` (int64 work), ``reg`` (6, 6) the damping
    lam^2 I. ``at_q`` (n,) the joint angles whose kinematics the data holds, and ``at`` (5,)
    [1.0 if it holds them, the orientation residual there, then this solve's position
    residual, orientation residual and 1.0 if converged]: both updated. ``posture`` (n,)
    the joint posture a redundant arm holds in the null space (empty: none), ``gain`` its
    :data:`~robq_sim.plants.servo_ik.POSTURE_GAIN`, ``g`` (n,) and ``Jg`` (6,) work: once the
    pose has converged, one posture step (:func:`_posture_step`) and the pose converged
    again, as the Python loop does. Returns the
    iterations (as :class:`~robq_sim.plants.servo_ik.IKResult` counts them), or
    :data:`FALLBACK` where LAPACK found the matrix singular (numpy would raise: the caller
    solves again in numpy)."""
    compos, jac = fn[3], fn[4]
    syrk, gemv, gesv, ddot = fn[5], fn[6], fn[7], fn[8]
    n = q.shape[0]
    res_p = math.inf
    res_o = math.inf
    posture_pending = posture.shape[0] > 0
    for it in range(max_iter + 1):
        if it == 0 and at[0] == 1.0 and _same(q, at_q):
            for i in range(3):
                err[i] = target[i] - xpos[i]
            res_p = _norm3(err, 0)
            res_o = at[1]
        else:
            res_p, res_o = _evaluate(fn, m, d, target, q, qpos, xpos, xmat, quat, eo, quat_ref,
                                     err, at_q, at)
        if res_p < tol_m and res_o < tol_rad:
            if not posture_pending:
                at[2], at[3], at[4] = res_p, res_o, 1.0
                return it
            posture_pending = False
            if not _posture_step(fn, m, d, site, q, posture, gain, J, A, work, y, dq, g, Jg,
                                 ipiv, ints, reg):
                return FALLBACK
            continue
        if it == max_iter:
            break
        call_pp(compos, m, d)
        call_ppppi(jac, m, d, J.ctypes.data, J.ctypes.data + 8 * 3 * n, site)
        _dsyrk_upper_mirrored(syrk, J, A)
        for i in range(6):
            for j in range(6):
                A[i, j] = A[i, j] + reg[i, j]
        if _dgesv(gesv, A, err, y, work, ipiv, ints) != 0:
            return FALLBACK
        # J.T @ y: numpy's gemv of the transposed view, column-major J data, no transpose
        _gemv(gemv, _COL, _NOTRANS, n, 6, 1.0, J.ctypes.data, n, y.ctypes.data, 1, 0.0,
              dq.ctypes.data, 1)
        nrm = math.sqrt(_ddot(ddot, n, dq.ctypes.data, 1, dq.ctypes.data, 1))
        if nrm > step_max:
            s = step_max / nrm
            for i in range(n):
                dq[i] = dq[i] * s
        for i in range(n):
            q[i] = q[i] + dq[i]
    at[2], at[3], at[4] = res_p, res_o, 0.0
    return max_iter


@njit(cache=True)
def _ops(fn, J, R, v, b, reg, out):  # pragma: no cover - compiled
    """The BLAS/LAPACK steps of :func:`solve` (and of the plants' compiled read-outs,
    :func:`robq_sim.plants._servo_kernel.readouts`) on given inputs, for :func:`check`: out
    rows [J J^T + reg (6 rows), solve(that, b), J^T b, R v (first 3), [b.b, v.v, ...],
    J[:3] b (first 3)]."""
    n = J.shape[1]
    A = np.empty((6, 6))
    _dsyrk_upper_mirrored(fn[5], J, A)
    for i in range(6):
        for j in range(6):
            A[i, j] = A[i, j] + reg[i, j]
    out[0:6, :] = A
    work = np.empty((6, 6))
    y = np.empty(6)
    ints = np.zeros(6, dtype=np.int64)
    ipiv = np.zeros(6, dtype=np.int64)
    _dgesv(fn[7], A, b, y, work, ipiv, ints)
    out[6, :] = y
    t = np.empty(n)
    _gemv(fn[6], _COL, _NOTRANS, n, 6, 1.0, J.ctypes.data, n, b.ctypes.data, 1, 0.0, t.ctypes.data, 1)
    out[7, :] = t
    r = np.zeros(6)
    _gemv(fn[6], _ROW, _NOTRANS, 3, 3, 1.0, R.ctypes.data, 3, v.ctypes.data, 1, 0.0, r.ctypes.data, 1)
    out[8, :] = r
    out[9, 0] = _ddot(fn[8], 6, b.ctypes.data, 1, b.ctypes.data, 1)
    out[9, 1] = _ddot(fn[8], 3, v.ctypes.data, 1, v.ctypes.data, 1)
    s = np.zeros(6)
    _gemv(fn[6], _ROW, _NOTRANS, 3, n, 1.0, J.ctypes.data, n, b.ctypes.data, 1, 0.0, s.ctypes.data, 1)
    out[10, :] = s


@njit(cache=True)
def _ops_n(fn, J, b, g, reg, A, y, t, s):  # pragma: no cover - compiled
    """The BLAS/LAPACK steps of :func:`solve` at J (6, n), for :func:`check`: A = J J^T +
    reg, y = solve(A, b), t = J^T y (n,), s = J g (6,)."""
    n = J.shape[1]
    _dsyrk_upper_mirrored(fn[5], J, A)
    for i in range(6):
        for j in range(6):
            A[i, j] = A[i, j] + reg[i, j]
    work = np.empty((6, 6))
    ints = np.zeros(6, dtype=np.int64)
    ipiv = np.zeros(6, dtype=np.int64)
    _dgesv(fn[7], A, b, y, work, ipiv, ints)
    _gemv(fn[6], _COL, _NOTRANS, n, 6, 1.0, J.ctypes.data, n, y.ctypes.data, 1, 0.0, t.ctypes.data, 1)
    _gemv(fn[6], _ROW, _NOTRANS, 6, n, 1.0, J.ctypes.data, n, g.ctypes.data, 1, 0.0, s.ctypes.data, 1)


_CHECKED: dict[bytes, bool] = {}


def check(fn: np.ndarray, trials: int = 200, seed: int = 0, n: int = 6) -> bool:
    """True when :func:`solve`'s BLAS and LAPACK calls, and those of the plants' compiled
    read-outs, give numpy's bits on ``trials`` random inputs of their shapes (J (6, 6), R (3,
    3), b (6,), v (3,), lam^2 = 1e-12); decided once per process for the same functions
    (``fn``) and arguments; with ``n`` > 6 joints, also J (6, n) in the IK's products and
    the posture step's."""
    key = fn.tobytes() + repr((trials, seed, n)).encode()
    if key not in _CHECKED:
        _CHECKED[key] = _check(fn, trials, seed) and (n == 6 or _check_n(fn, trials, seed, n))
    return _CHECKED[key]


def _check_n(fn: np.ndarray, trials: int, seed: int, n: int) -> bool:
    gen = np.random.default_rng([seed, n])
    reg = 1e-12 * np.eye(6)
    A, y, t, s = np.zeros((6, 6)), np.zeros(6), np.zeros(n), np.zeros(6)
    for _ in range(trials):
        J = gen.normal(size=(6, n)) * 10.0 ** gen.uniform(-3, 3)
        b, g = gen.normal(size=6), gen.normal(size=n)
        _ops_n(fn, J, b, g, reg, A, y, t, s)
        AA = J @ J.T + reg
        yy = np.linalg.solve(AA, b)
        want = [AA, yy, J.T @ yy, J @ g]
        if any(a.tobytes() != w.tobytes() for a, w in zip([A, y, t, s], want, strict=True)):
            return False
        if _dot_n(fn, t) != t.dot(t):
            return False
    return True


@njit(cache=True)
def _dot_n(fn, v):  # pragma: no cover - compiled
    """v.v by numpy's ``cblas_ddot``, for :func:`check`."""
    return _ddot(fn[8], v.shape[0], v.ctypes.data, 1, v.ctypes.data, 1)


def _check(fn: np.ndarray, trials: int, seed: int) -> bool:
    gen = np.random.default_rng(seed)
    reg = 1e-12 * np.eye(6)
    out = np.zeros((11, 6))
    for _ in range(trials):
        J = gen.normal(size=(6, 6)) * 10.0 ** gen.uniform(-3, 3)
        R, v, b = gen.normal(size=(3, 3)), gen.normal(size=3), gen.normal(size=6)
        _ops(fn, J, R, v, b, reg, out)
        A = J @ J.T + reg
        want = [A, np.linalg.solve(A, b), J.T @ b, np.dot(R, v), J[:3] @ b]
        got = [out[0:6], out[6], out[7], out[8, :3], out[10, :3]]
        if any(g.tobytes() != w.tobytes() for g, w in zip(got, want, strict=True)):
            return False
        if out[9, 0] != b.dot(b) or out[9, 1] != v.dot(v):
            return False
    return True
