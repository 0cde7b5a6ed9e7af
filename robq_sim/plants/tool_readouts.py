"""The base of both MuJoCo arms (the inverse-dynamics :class:`~robq_sim.plants.arm.ArmPlant` and
the joint-servo :class:`~robq_sim.plants.servo.ServoPlant`): what they report about their tool
and joints, and what they share in placing the arm and in failing.

Shared here: the start pose of :meth:`ToolReadouts._start_pose` (IK to setpoint + deviation,
the singularity check, the start velocity J^-1 [v; 0]), :meth:`ToolReadouts.check_reachable`,
the counters' reset, and the divergence check (MuJoCo warnings, non-finite state). A subclass
provides ``model``, ``data``, ``_site`` (the tool site), ``_J`` ((6, nv) buffer), ``_qref``
(the home orientation, wxyz), ``setpoint`` (3,) m, ``tracker_position`` (3,) m, ``config``
(with ``control_period`` s and ``singular_threshold``), ``step(u_mm)``, its IK
(:meth:`ToolReadouts.solve_target`), the text that places a failure
(:meth:`ToolReadouts._failure_where`), and the counters ``_k``, ``_clip_counts`` (nv,) and
``_force`` (3,) N that its step keeps.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import mujoco
import numpy as np
from numpy.typing import ArrayLike, NDArray

from robq_sim.arrays import Array
from robq_sim.checks import as_matrix, as_vector
from robq_sim.errors import ConfigError, DivergenceError, InputError
from robq_sim.plants.arm_model import TRACKER_BODY

__all__ = ["ForceSampler", "ToolReadouts", "joint_velocity"]

_MM = 1000.0  # mm per m
#: MuJoCo's mjMAXVAL (mjmodel.h): its step takes a qpos or qvel entry beyond it as bad.
_MAXVAL = 1e10
#: ``fn(k, t) -> (3,)`` N: the external force on the tool during control step k at t s.
ForceSampler = Callable[[int, float], ArrayLike]


def joint_velocity(J: Array, twist: Array) -> Array:
    """Joint velocities (n,) rad/s giving the tool ``twist`` (6,) (m/s, rad/s).

    Parameters
    ----------
    J : (6, n) array
        The tool Jacobian (n >= 6 joints).
    twist : (6,) array
        [linear; angular] tool velocity.

    Returns
    -------
    (n,) array
        J^-1 twist for a six-joint arm; for a redundant one the least-norm solution
        J^T (J J^T)^-1 twist (no null-space motion).
    """
    if J.shape[1] == 6:
        return np.asarray(np.linalg.solve(J, twist), dtype=np.float64)
    return np.asarray(J.T @ np.linalg.solve(J @ J.T, twist), dtype=np.float64)


class _Readouts:
    """The read-outs a compiled period leaves (:func:`robq_sim.plants._servo_kernel.readouts`)
    and its work arrays: ``pos`` (3,) m, ``states`` (3, 2) mm and mm/s, ``quat`` (4,) wxyz,
    ``dist`` (1,) the tracker-to-tool distance m; ``target`` (3,), ``q`` (nv,), ``work``
    (3,) and ``res`` (5,) int64 for the fused servo step (its clip state in ``res[3:]``)."""

    def __init__(self, nv: int) -> None:
        self.pos, self.states, self.quat = np.zeros(3), np.zeros((3, 2)), np.zeros(4)
        self.dist, self.target, self.q, self.work = np.zeros(1), np.zeros(3), np.zeros(nv), np.zeros(3)
        self.res = np.zeros(5, dtype=np.int64)


class ToolReadouts:
    """Tool pose, per-axis states and joint read-outs of a MuJoCo arm (units in each docstring).

    A compiled period leaves the read-outs of the state it ends in (:class:`_Readouts`); they
    are served while ``_ro_k`` is the current step ``_k`` (every other change of the state
    sets it to -1) and, for the axis states, the setpoint is the one they were taken at.
    """

    #: The step whose read-outs ``_ro`` holds (-1: none).
    _ro_k: int = -1
    #: The tracker position (3,) m the read-outs' distance is measured from (None: the arm's
    #: ``tracker_position``); the tracked plant gives its tracker's.
    _tracker_at: Array | None = None
    #: True: the last step was compiled (``_ro_k == _k``) and left every count of
    #: ``limit_counts()`` as it was.
    _counts_same: bool = False
    #: True: a compiled period's read-outs include the clip state (``_ro.res[3:]``).
    _ro_clips: bool = False

    model: Any
    data: Any
    setpoint: Array
    tracker_position: Array
    _site: int
    _J: Array
    _qref: Array
    _home: Array
    _shoulder: Array
    home_tool_position: Array
    _clip_counts: NDArray[np.int64]
    _k: int
    _force: Array
    _sat: NDArray[np.bool_]
    _q_setpoint: Array
    physics_clip_count: int
    config: Any
    step: Callable[..., None]
    _sampler: Any
    #: The link the reach check measures from (a subclass sets its robot's).
    _shoulder_link: str = "upper_arm_link"

    # ------------------------------------------------------------------ set-up
    def _init_readouts(self) -> None:
        """The read-outs' arrays and the views into the data they are taken from (after
        ``model``, ``data`` and ``_site`` are set)."""
        d = self.data
        self._ro = _Readouts(self.model.nv)
        self._ro_k = -1
        self._ro_sp = b""
        self._ro_tracker: Array | None = None
        self._xpos_v = d.site_xpos[self._site]
        self._xmat_v = d.site_xmat[self._site]
        self._warn_v = d.warning.number

    def _place_targets(self, setpoint: Any, tracker_position: Any) -> None:
        """Set ``setpoint`` (3,) m (None: the home tool position), ``tracker_position`` (3,) m
        (None: the scene's tracker body) and the shoulder's position, from the model at home."""
        m, d = self.model, self.data
        self.setpoint = (np.array(setpoint, dtype=np.float64) if setpoint is not None
                         else self.home_tool_position.copy())
        if tracker_position is not None:
            self.tracker_position = np.array(tracker_position, dtype=np.float64)
        else:
            try:
                tid = m.body(TRACKER_BODY).id
            except KeyError as exc:
                raise ConfigError(
                    f"tracker_position: not given and the scene has no body {TRACKER_BODY!r}"
                ) from exc
            self.tracker_position = d.xpos[tid].copy()
        self._shoulder = d.xpos[m.body(self._shoulder_link).id].copy()

    def set_external_force_sampler(self, fn: ForceSampler | None) -> None:
        """Install ``fn(k, t) -> (3,)`` N, the external force on the tool during control step k
        (held over the period); None removes it. Each value must satisfy |f| <= force_bound."""
        if fn is not None and not callable(fn):
            raise InputError(f"fn: expected a callable or None, found {type(fn).__name__}")
        self._sampler = fn

    def _check_force(self, f: ArrayLike) -> Array:
        """``f`` (3,) N checked against the config's force_bound (N)."""
        fv = as_vector("force", f, 3)
        bound = self.config.force_bound
        nrm = float(np.linalg.norm(fv))
        if nrm > bound * (1.0 + 1e-9) + 1e-12:
            raise InputError(
                f"force: |f| = {nrm:.6g} N exceeds force_bound={bound:g} N "
                f"({type(self.config).__name__}.force_bound)"
            )
        return fv

    # ------------------------------------------------------------------ shared by both arms
    def solve_target(self, target: Array, q0: Array, what: str, error: type[Exception]) -> Array:
        """Joint angles (nq,) putting the tool at ``target`` (3,) m with the home orientation,
        warm-started at ``q0``; ``error`` (a one-line reason naming ``what``) if none."""
        raise NotImplementedError

    def _failure_where(self) -> tuple[str, dict[str, Any]]:
        """(the message's opening, e.g. "arm diverged in control step k=3 (t=0.03 s)", the
        attributes the DivergenceError carries)."""
        raise NotImplementedError

    def _hold_at(self, q: Array) -> None:
        """Hook of :meth:`_start_pose`: the drives' state at the start pose ``q`` (default none)."""

    def check_reachable(self, target_m: ArrayLike, what: str) -> Array:
        """The joint angles (nq,) that put the tool at ``target_m`` (3,) m with the home
        orientation, at a pose whose Jacobian is not singular; ConfigError (naming ``what``)
        otherwise. Overwrites the kinematic state: call it before :meth:`reset`, as the run
        set-up does."""
        target = as_vector(what, target_m, 3)
        self._ro_k = -1
        q = self.solve_target(target, self._q_setpoint, what, ConfigError)
        self.data.qpos[:] = q
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_comPos(self.model, self.data)
        smin = self._sigma_min()
        if smin < self.config.singular_threshold:
            raise ConfigError(
                f"{what}: expected a pose away from singularities (smallest Jacobian singular "
                f"value >= {self.config.singular_threshold:g}), found {smin:.4g} at "
                f"{np.round(target, 6).tolist()} m"
            )
        return q  # type: ignore[no-any-return]

    def _start_pose(self, x0: ArrayLike) -> tuple[Array, Array]:
        """Place the arm for :meth:`reset`: ``x0`` (3, 2) [deviation mm, velocity mm/s] per
        axis; the tool at setpoint + deviation with the home orientation (IK from the setpoint's
        joint angles), qdot = J^-1 [v; 0] (least-norm on a redundant arm). Returns (x0 checked,
        q). InputError for an unreachable target or a start pose whose Jacobian's smallest
        singular value is below ``singular_threshold``."""
        x0 = as_matrix("x0", x0, (3, 2))
        m, d = self.model, self.data
        target = self.setpoint + x0[:, 0] / _MM
        q = self.solve_target(target, self._q_setpoint, "x0", InputError)
        mujoco.mj_resetData(m, d)
        d.qpos[:] = q
        d.qvel[:] = 0.0
        self._hold_at(q)
        mujoco.mj_forward(m, d)
        J = self._jac()
        s = np.linalg.svd(J, compute_uv=False)
        thr = self.config.singular_threshold
        if s[-1] < thr:
            raise InputError(
                f"x0: near-singular start pose: smallest singular value of the tool Jacobian "
                f"{s[-1]:.4g} < singular_threshold={thr:g} "
                f"(tool at {np.round(target, 6).tolist()} m)"
            )
        twist = np.zeros(6)
        twist[:3] = x0[:, 1] / _MM
        d.qvel[:] = joint_velocity(J, twist)
        mujoco.mj_forward(m, d)
        return x0, q

    def _reset_counters(self) -> None:
        """Clip counters, the tool force, time and the MuJoCo warning baseline back to zero."""
        self._sat[:] = False
        self._clip_counts[:] = 0
        self.physics_clip_count = 0
        self._force[:] = 0.0
        self.data.xfrc_applied[:] = 0.0
        self._k = 0
        self._ro_k = -1
        self._warn0 = int(self.data.warning.number.sum())
        self._warn_counts = self.data.warning.number.copy()
        self._warn_bytes = self._warn_counts.tobytes()

    def _raise_divergence(self, reason: str) -> None:
        head, attrs = self._failure_where()
        exc = DivergenceError(f"{head}: {reason}")
        for name, value in attrs.items():
            setattr(exc, name, value)
        raise exc

    def _check_divergence(self) -> None:
        """DivergenceError on a new MuJoCo warning or a non-finite qpos, qvel or qacc."""
        d = self.data
        warn = d.warning.number
        if warn.tobytes() != self._warn_bytes:  # the counters unchanged (their bytes): no new warning
            total = int(warn.sum())
            if total != self._warn0:
                names = [
                    mujoco.mjtWarning(i).name.removeprefix("mjWARN_")
                    for i in range(len(warn))
                    if warn[i] > self._warn_counts[i]
                ]
                self._warn0 = total
                self._warn_counts = warn.copy()
                self._warn_bytes = self._warn_counts.tobytes()
                self._raise_divergence(f"MuJoCo warnings {names} (MuJoCo reset its state)")
        for name in ("qpos", "qvel", "qacc"):
            vals = getattr(d, name).tolist()
            if not all(map(math.isfinite, vals)):  # in scalars: np.isfinite's verdict, ~5x cheaper
                self._raise_divergence(f"non-finite {name} {vals}")

    def _settle(self) -> None:
        """The kinematics of the state a period ends in, for the read-outs and the checks:
        ``mj_kinematics`` and ``mj_comPos`` (the site's pose and its Jacobian need no more)
        while every qpos and qvel entry is within MuJoCo's mjMAXVAL, else ``mj_forward``
        (:func:`robq_sim.plants._servo_kernel.settle`, the same calls). The next physics step
        recomputes every other stage from qpos, qvel, act, ctrl and the applied forces, and
        ``mj_forward`` writes none of those nor the solver's ``qacc_warmstart``, so the next
        period is the same either way (tests/test_fused_period.py)."""
        m, d = self.model, self.data
        if (all(abs(v) <= _MAXVAL for v in d.qpos.tolist())
                and all(abs(v) <= _MAXVAL for v in d.qvel.tolist())):
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
        else:
            mujoco.mj_forward(m, d)

    # ------------------------------------------------------------------ kinematics helpers
    def _jac(self) -> Array:
        J = self._J
        mujoco.mj_jacSite(self.model, self.data, J[:3], J[3:], self._site)
        return J

    def _sigma_min(self) -> float:
        return float(np.linalg.svd(self._jac(), compute_uv=False)[-1])

    def _stand_at_home(self, singular_threshold: float) -> None:
        """Put the arm at rest at its home pose (``_home``), refuse a near-singular one, and
        take the tool's home position and its orientation reference ``_qref`` there."""
        m, d = self.model, self.data
        d.qpos[:] = self._home
        d.qvel[:] = 0.0
        mujoco.mj_forward(m, d)
        s_home = self._sigma_min()
        if s_home < singular_threshold:
            raise ConfigError(
                f"home_qpos: near-singular pose, smallest singular value of the tool Jacobian "
                f"{s_home:.4g} < singular_threshold={singular_threshold:g}"
            )
        self.home_tool_position = d.site_xpos[self._site].copy()
        self._qref = np.zeros(4)
        mujoco.mju_mat2Quat(self._qref, d.site_xmat[self._site])

    # ------------------------------------------------------------------ read-outs
    def axis_states(self) -> Array:
        """True axis states (3, 2): row j = [deviation from setpoint mm, velocity mm/s]."""
        if self._ro_k == self._k and self.setpoint.tobytes() == self._ro_sp:
            return self._ro.states.copy()
        d = self.data
        out = np.empty((3, 2))
        out[:, 0] = (d.site_xpos[self._site] - self.setpoint) * _MM
        J = self._jac()
        out[:, 1] = (J[:3] @ d.qvel) * _MM
        return out

    def tool_position(self) -> Array:
        """Tool-centre-point position (3,) m, world frame."""
        if self._ro_k == self._k:
            return self._ro.pos.copy()
        return self.data.site_xpos[self._site].copy()

    def tool_quat(self) -> Array:
        """Tool orientation (4,) unit quaternion, wxyz."""
        if self._ro_k == self._k:
            return self._ro.quat.copy()
        q = np.zeros(4)
        mujoco.mju_mat2Quat(q, self.data.site_xmat[self._site])
        return q

    def orientation_error(self) -> float:
        """Angle (rad) between the tool orientation and the home orientation."""
        e = np.zeros(3)
        mujoco.mju_subQuat(e, self._qref, self.tool_quat())
        return float(np.linalg.norm(e))

    def fresh_tracker_distance(self, tracker: Array) -> float | None:
        """The distance (m) from ``tracker`` (3,) m to the tool as the last compiled period
        took it, or None when the state changed since or it measured from another array."""
        if self._ro_k == self._k and self._ro_tracker is tracker:
            return float(self._ro.dist[0])
        return None

    def tracker_distance(self) -> float:
        """Distance (m) from the laser tracker to the tool."""
        return float(np.linalg.norm(self.data.site_xpos[self._site] - self.tracker_position))

    @property
    def qpos(self) -> Array:
        """Joint angles (6,) rad."""
        return self.data.qpos.copy()

    @property
    def qvel(self) -> Array:
        """Joint velocities (6,) rad/s."""
        return self.data.qvel.copy()

    # ------------------------------------------------------------------ counters, time
    @property
    def clip_counts(self) -> NDArray[np.int64]:
        """Per joint (6,): number of control periods since reset in which it was clipped."""
        return self._clip_counts.copy()

    def clip_state(self) -> tuple[bool, int]:
        """(any joint clipped in the last period, :attr:`clip_count`), from a compiled period's
        read-outs where they hold them."""
        if self._ro_clips and self._ro_k == self._k:
            res = self._ro.res
            return bool(res[4]), int(res[3])
        return bool(self._sat.any()), int(self._clip_counts.sum())

    @property
    def clip_count(self) -> int:
        """Total (joint, control period) clip events since reset (sum of :attr:`clip_counts`)."""
        return int(self._clip_counts.sum())

    @property
    def time(self) -> float:
        """Simulated time s since reset (k * control_period, no float drift)."""
        return self._k * self.config.control_period

    @property
    def k(self) -> int:
        """Control steps taken since reset."""
        return self._k

    @property
    def force(self) -> Array:
        """External force (3,) N applied on the tool during the last control period."""
        return self._force.copy()

    def run(self, u_seq: Sequence[ArrayLike] | Array) -> Array:
        """Convenience: step through ``u_seq`` (N, 3) mm; return axis states (N + 1, 3, 2)."""
        u_arr = as_matrix("u_seq", u_seq, (None, 3))
        out = np.empty((u_arr.shape[0] + 1, 3, 2))
        out[0] = self.axis_states()
        for i, u in enumerate(u_arr):
            self.step(u)
            out[i + 1] = self.axis_states()
        return out
