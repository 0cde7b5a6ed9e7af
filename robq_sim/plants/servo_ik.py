"""Inverse kinematics for the joint-servo arm: tool position target, orientation held.

Two solvers behind one small base, both on their own :class:`mujoco.MjData` (they never touch
the physics state):

* :class:`NewtonIK`: damped Gauss-Newton on the 6-D pose error (position, and the rotation
  vector to the held orientation in the world frame), J from ``mj_jacSite``; the default.
  For a redundant arm (n > 6 joints) it also holds a posture: once the pose error has
  converged, one step dq = k (I - J^+ J)(q_posture - q) (k = :data:`POSTURE_GAIN`, J^+ the
  damped pseudo-inverse) moves the joints toward ``posture`` inside the Jacobian's null
  space, and the pose is converged again; the null-space error shrinks by about (1 - k)
  per solve (each control period), the tool pose is what it would be without it.
  The iteration, the posture step included, runs in one compiled call
  (:mod:`robq_sim.plants._ik_kernel`: MuJoCo's C functions and numpy's own BLAS and LAPACK
  with numpy's arguments, so the same bits as the Python loop, which runs wherever that
  library is not found or its self-check fails at the arm's number of joints).
* :class:`MinkIK`: the same iteration through mink (``FrameTask`` on the tool site,
  ``ConfigurationLimit``, ``solve_ik`` with the daqp QP solver), kept for comparison.

Both stop when the position residual is below ``tol_m`` and the orientation residual below
``tol_rad``; :meth:`IKSolver.solve` returns an :class:`IKResult` either way and the caller
decides (``converged`` False is an error in the plant).
"""

from __future__ import annotations

import abc
import math
from typing import NamedTuple

import mujoco
import numpy as np

from robq_sim.arrays import Array
from robq_sim.errors import ConfigError

__all__ = ["IK_SOLVERS", "POSTURE_GAIN", "IKResult", "IKSolver", "MinkIK", "NewtonIK", "make_ik"]

IK_SOLVERS: tuple[str, ...] = ("newton", "mink")
_STEP_MAX = 0.3  # rad, the largest joint step per iteration (keeps far targets on one branch)
_LAMBDA = 1e-6  # damping of the least-squares step; tiny against the Jacobian's s_min (> 0.03)
#: Fraction of the null-space posture error removed per solve (redundant arms): large enough
#: that the posture settles within a few tens of control periods, small enough that the
#: step stays well inside the linear range of the pose error (second-order pose drift).
POSTURE_GAIN = 0.5


class IKResult(NamedTuple):
    """q (n,) rad; iterations; position residual m; orientation residual rad; converged."""

    q: Array
    iterations: int
    residual_m: float
    residual_rad: float
    converged: bool


class IKSolver(abc.ABC):
    """``solve(target_pos (3,) m, q0 (n,) rad) -> IKResult`` with the orientation ``quat_ref``
    (wxyz) held at site ``site``; ``posture`` (n,) rad, for a redundant arm, the joint
    posture held in the null space (None: none)."""

    def __init__(
        self,
        model: mujoco.MjModel,
        site: str,
        quat_ref: Array,
        *,
        tol_m: float,
        tol_rad: float,
        max_iter: int,
        posture: Array | None = None,
    ) -> None:
        self.model = model
        self.site_id = model.site(site).id
        self.site = site
        self.quat_ref = np.asarray(quat_ref, dtype=float).copy()
        self.tol_m = tol_m
        self.tol_rad = tol_rad
        self.max_iter = max_iter
        self.posture = None if posture is None else np.asarray(posture, dtype=float).copy()
        if self.posture is not None and self.posture.shape != (model.nv,):
            raise ConfigError(f"posture: expected {model.nv} joint angles, found shape "
                              f"{self.posture.shape}")

    @abc.abstractmethod
    def solve(self, target_pos: Array, q0: Array) -> IKResult:
        """Joint angles putting the site at ``target_pos`` with the held orientation."""


class NewtonIK(IKSolver):
    """Damped Gauss-Newton: dq = J^T (J J^T + lam^2 I)^-1 e, steps capped at 0.3 rad."""

    def __init__(self, *args: object, **kw: object) -> None:
        super().__init__(*args, **kw)  # type: ignore[arg-type]
        self.data = mujoco.MjData(self.model)
        self._J = np.zeros((6, self.model.nv))
        self._err = np.zeros(6)
        self._quat = np.zeros(4)
        self._eo = np.zeros(3)
        self._reg = _LAMBDA**2 * np.eye(6)
        # views into the solver's MjData (MuJoCo never moves its arrays for the life of data)
        d = self.data
        self._qpos = d.qpos
        self._xpos = d.site_xpos[self.site_id]
        self._xmat = d.site_xmat[self.site_id]
        self._R = self._xmat.reshape(3, 3)
        self._err_p, self._err_o = self._err[:3], self._err[3:]
        # The joint angles whose kinematics the solver's data holds (the last point a solve
        # evaluated; its orientation error is in ``_err_o``), and [1.0 if it holds them, that
        # orientation residual, then the last solve's residuals and converged flag].
        self._at_q = np.zeros(self.model.nv)
        self._at = np.zeros(5)
        # the compiled solve's posture (empty: none) and its work arrays
        self._posture_v = self.posture if self.posture is not None else np.zeros(0)
        self._g, self._Jg = np.zeros(self.model.nv), np.zeros(6)
        self._compiled = self._compiled_solver()

    def _compiled_solver(self) -> tuple | None:
        """The compiled solve's C functions and work arrays (:mod:`robq_sim.plants._ik_kernel`),
        or None: for fewer joints than six, on the numpy kernel path
        (:func:`robq_sim.kernels.kernel_path`), or where numpy's own BLAS is not found or its
        calls do not give numpy's bits at this number of joints (the Python loop then runs)."""
        if self.model.nv < 6:
            return None
        from robq_sim.kernels import first_call_notice, kernel_path

        if kernel_path() != "compiled":  # a cold cache: the kernels compile in the background
            return None
        from robq_sim.plants import _ik_kernel, _mjc

        addr = [_mjc.address(n) if n.startswith("mj") else _mjc.blas_address(n)
                for n in _ik_kernel.FN_NAMES]
        if any(not a for a in addr):
            return None
        fn = np.array(addr, dtype=np.int64)
        n = self.model.nv
        with first_call_notice("the servo IK"):  # a cold cache compiles the solve here
            if not _ik_kernel.check(fn, n=n):
                return None
        # y is (6,): the solve's right-hand side rows (the Python loop's solve of J J^T)
        return (_ik_kernel.solve, fn, np.zeros((6, 6)), np.zeros((6, 6)), np.zeros(6),
                np.zeros(n), np.zeros(n, dtype=np.int64), np.zeros(6, dtype=np.int64))

    @staticmethod
    def _norm3(v: Array) -> float:
        """||v|| of a (3,) float64 as the sum of squares' square root."""
        e0, e1, e2 = v.tolist()
        try:  # Python's float ** 2 and numpy's float64 ** 2 are the same libm pow: the same bits
            return math.sqrt(e0 ** 2 + e1 ** 2 + e2 ** 2)
        except OverflowError:  # numpy's power gives inf there
            return math.sqrt(v[0] ** 2 + v[1] ** 2 + v[2] ** 2)  # type: ignore[no-any-return]

    def _error(self, target: Array) -> tuple[float, float]:
        np.subtract(target, self._xpos, out=self._err_p)
        mujoco.mju_mat2Quat(self._quat, self._xmat)
        mujoco.mju_subQuat(self._eo, self.quat_ref, self._quat)  # body-frame rotation vector
        np.dot(self._R, self._eo, out=self._err_o)
        err = self._err
        e0, e1, e2, e3, e4, e5 = err.tolist()
        try:  # Python's float ** 2 and numpy's float64 ** 2 are the same libm pow: the same bits
            return math.sqrt(e0 ** 2 + e1 ** 2 + e2 ** 2), math.sqrt(e3 ** 2 + e4 ** 2 + e5 ** 2)
        except OverflowError:  # numpy's power gives inf there
            return self._norm3(self._err_p), self._norm3(self._err_o)

    #: True: the solve runs compiled where it can (:meth:`_compiled_solver`); False: the
    #: Python loop always (the same bits, tests/test_servo.py).
    compiled = True

    def solve(self, target_pos: Array, q0: Array) -> IKResult:
        c = self._compiled
        if c is not None and self.compiled:
            q = np.array(q0, dtype=float)
            target = np.asarray(target_pos, dtype=np.float64)
            kernel, fn, A, work, y, dq, ipiv, ints = c
            d, at = self.data, self._at
            it = kernel(fn, self.model._address, d._address, self.site_id, target, q,
                        self._qpos, self._xpos, self._xmat, self._quat, self._eo, self.quat_ref,
                        self._err, self._J, A, work, y, dq, ipiv, ints, self._reg, self._at_q, at,
                        self.tol_m, self.tol_rad, self.max_iter, _STEP_MAX, self._posture_v,
                        POSTURE_GAIN, self._g, self._Jg)
            if it >= 0:
                return IKResult(q, it, float(at[2]), float(at[3]), bool(at[4]))
        return self._solve_python(target_pos, q0)

    def _solve_python(self, target_pos: Array, q0: Array) -> IKResult:
        m, d, J = self.model, self.data, self._J
        q = np.array(q0, dtype=float)
        res_p = res_o = math.inf
        qpos = self._qpos
        posture_pending = self.posture is not None
        at = self._at
        for it in range(self.max_iter + 1):
            if it == 0 and at[0] == 1.0 and q.tobytes() == self._at_q.tobytes():
                # The data holds the kinematics at q0 (the last point evaluated, a warm
                # start from the last solution): only the position error is new.
                np.subtract(target_pos, self._xpos, out=self._err_p)
                res_p, res_o = self._norm3(self._err_p), float(at[1])
            else:
                qpos[:] = q
                mujoco.mj_kinematics(m, d)
                res_p, res_o = self._error(target_pos)
                self._at_q[:] = q
                at[0], at[1] = 1.0, res_o
            if res_p < self.tol_m and res_o < self.tol_rad:
                if not posture_pending:
                    return IKResult(q, it, res_p, res_o, True)
                posture_pending = False
                q += self._posture_step(q)
                continue
            if it == self.max_iter:
                break
            mujoco.mj_comPos(m, d)  # the Jacobian needs it; the error check does not
            mujoco.mj_jacSite(m, d, J[:3], J[3:], self.site_id)
            dq = J.T @ np.linalg.solve(J @ J.T + self._reg, self._err)
            nrm = math.sqrt(dq.dot(dq))  # np.linalg.norm of a real vector, to the bit
            if nrm > _STEP_MAX:
                dq *= _STEP_MAX / nrm
            q += dq
        return IKResult(q, self.max_iter, res_p, res_o, False)

    def _posture_step(self, q: Array) -> Array:
        """POSTURE_GAIN (I - J^+ J)(posture - q) at ``q`` (the kinematics already at q)."""
        m, d, J = self.model, self.data, self._J
        assert self.posture is not None
        mujoco.mj_comPos(m, d)
        mujoco.mj_jacSite(m, d, J[:3], J[3:], self.site_id)
        g = self.posture - q
        Jpinv_Jg = J.T @ np.linalg.solve(J @ J.T + self._reg, J @ g)
        return POSTURE_GAIN * (g - Jpinv_Jg)  # type: ignore[no-any-return]


class MinkIK(IKSolver):
    """mink: FrameTask (position and orientation cost 1, gain 1) plus ConfigurationLimit, one
    ``solve_ik`` (daqp, dt = 1 s so a step is a full Gauss-Newton step) per iteration."""

    def __init__(self, *args: object, **kw: object) -> None:
        super().__init__(*args, **kw)  # type: ignore[arg-type]
        if self.posture is not None or self.model.nv != 6:
            raise ConfigError(f"ik_solver: 'mink' expected a six-joint arm, found "
                              f"{self.model.nv} joints; use 'newton' (it holds the posture)")
        import mink  # imported here: only this solver needs it

        self._mink = mink
        self.configuration = mink.Configuration(self.model)
        self.task = mink.FrameTask(
            self.site, "site", position_cost=1.0, orientation_cost=1.0, lm_damping=0.0
        )
        self.limits = [mink.ConfigurationLimit(self.model)]
        self._rot = mink.SO3(wxyz=self.quat_ref)

    def solve(self, target_pos: Array, q0: Array) -> IKResult:
        mink = self._mink
        cfg = self.configuration
        cfg.update(np.array(q0, dtype=float))
        self.task.set_target(mink.SE3.from_rotation_and_translation(self._rot, target_pos))
        res_p = res_o = math.inf
        for it in range(self.max_iter + 1):
            err = self.task.compute_error(cfg)  # (6,) [position; rotation], m and rad
            res_p = float(np.linalg.norm(err[:3]))
            res_o = float(np.linalg.norm(err[3:]))
            if res_p < self.tol_m and res_o < self.tol_rad:
                return IKResult(cfg.q.copy(), it, res_p, res_o, True)
            if it == self.max_iter:
                break
            vel = mink.solve_ik(cfg, [self.task], 1.0, "daqp", damping=1e-12, limits=self.limits)
            cfg.integrate_inplace(vel, 1.0)
        return IKResult(cfg.q.copy(), self.max_iter, res_p, res_o, False)


def make_ik(name: str, *args: object, **kw: object) -> IKSolver:
    """The IK solver called ``name`` (one of :data:`IK_SOLVERS`)."""
    if name == "newton":
        return NewtonIK(*args, **kw)
    if name == "mink":
        return MinkIK(*args, **kw)
    raise ConfigError(f"ik_solver: expected one of {list(IK_SOLVERS)}, found {name!r}")
