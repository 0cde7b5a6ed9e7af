"""The UR5 arm plant: MuJoCo physics plus an operational-space inner loop at physics rate.

Each Cartesian axis j (world X, Y, Z) of the tool-centre point follows

    x_j'' = a_j (u_j - x_j) - b_j x_j'

where x_j (m) is the tool's deviation from the setpoint and u_j (m) the commanded position
offset, held constant over one control period. The orientation is held at the home orientation
by a PD law. The inner loop is inverse dynamics on the 6-D task (J from ``mj_jacSite``,
Jdot qdot from ``mj_jacDot``, M from ``mj_fullM``, gravity/Coriolis from ``qfrc_bias``, the
known joint damping from ``qfrc_passive``):

    tau = M J#(xdd_des - Jdot qdot) + qfrc_bias - qfrc_passive

with J# = V diag(s / (s^2 + lam^2)) U^T (SVD of J); lam = 0 while the smallest singular value
s_min >= ``singular_threshold`` (the exact inverse), rising smoothly to ``inverse_damping``
as s_min -> 0. Torques are clipped to the actuator limits and every clip is counted.

Per physics step, MuJoCo computes the terms (``mj_step1``, ``mj_jacSite``, ``mj_jacDot``,
``mj_fullM`` into preallocated arrays) and one compiled call (numba, cached on disk:
:mod:`robq_sim.plants._arm_kernel`) evaluates the law into ``ctrl``: J^-1 by LU while
s_min >= threshold is proven by ||J^-1||_F, the SVD otherwise. MuJoCo's contact pass runs
only at a step where a link's bounding sphere is within the contact margin of the floor
(:class:`_FloorGuard`); the floor is the only thing the robot could touch, so elsewhere
skipping it changes nothing (``contact_steps`` counts the steps that needed it).

The public interface is in mm and mm/s (axis states, commands); forces in N, torques in N m.

Size (over 500 lines, on purpose): the plant, its validated config and the floor guard that
lets it skip MuJoCo's contact pass are one concept (the inverse-dynamics arm); the compiled
law is in :mod:`robq_sim.plants._arm_kernel`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
from numpy.typing import ArrayLike, NDArray

from robq_sim.arrays import Array
from robq_sim.checks import as_vector
from robq_sim.errors import ConfigError, InputError
from robq_sim.kernels import first_call_notice, kernel_path
from robq_sim.plants._packing import Packed, pack
from robq_sim.plants.arm_model import (
    HOME_QPOS,
    JOINT_NAMES,
    TCP_SITE,
    TOOL_BODY,
    scene_path,
)
from robq_sim.plants.config_fields import check_arm_fields, config_scalar, config_vector
from robq_sim.plants.tool_readouts import ForceSampler, ToolReadouts

__all__ = ["ArmConfig", "ArmPlant", "ForceSampler", "arm_config_from_arm"]

#: ``fn(k, t) -> (3,)`` external force on the tool (N, world frame) for control step k at time t s.

_MM = 1000.0
_IK_TOL_M = 1e-12  # IK position tolerance (m) = 1e-9 mm
_IK_TOL_RAD = 1e-11
_IK_MAX_ITER = 200
_IK_STEP_MAX = 0.3  # rad per Newton step
_IK_LAMBDA = 1e-4


#: Added to each floor guard level (m): far above the round-off of a height (~1e-16 m) and far
#: below any clearance that matters, so that "clear" never rests on a last-bit comparison.
_GUARD_SAFETY_M = 1e-9
#: |axis x normal| below this (unit vectors) counts as parallel: a few ulps of the axis.
_PARALLEL_TOL = 64 * np.finfo(np.float64).eps


class _FloorGuard:
    """Decides when MuJoCo's contact pass can be skipped without changing the physics.

    At load, the candidate contact pairs are the geom pairs MuJoCo would test: contype /
    conaffinity compatible, on bodies of different weld groups (MuJoCo never collides one weld
    group with itself). If every such pair is a plane on a static body against a geom that
    moves, and the scene has no explicit ``<pair>``, contacts are switched off
    (``mjDSBL_CONTACT``) and, at every physics step, turned back on for that step only when a
    geom's bounding sphere comes within the contact margin of its plane (the exact test then
    being MuJoCo's own collision pass). A contact forms only when the distance falls below the
    margin, and the distance from the plane is at least the sphere's, so a step the guard clears
    would have formed no contact: skipping the pass changes nothing, to the bit.

    A geom whose height above its plane cannot change (every joint between it and the world is
    a hinge about the plane's normal) and whose lowest vertex clears the plane at home is never
    within reach; it is left out of the per-step test (the UR5's shoulder link: its bounding
    sphere dips below the floor, its mesh never does). Any other candidate pair keeps contacts
    on at every step (``active`` False).
    """

    def __init__(self, m: Any, d: Any, q_home: Array) -> None:
        self.active = False
        #: (k, 5) rows [geom id, plane normal (3,), level m] of the per-step test.
        self.rows = np.zeros((0, 5))
        #: Geoms left out of the per-step test, with their constant clearance (m).
        self.invariant: dict[str, float] = {}
        flag = int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
        self._flag = flag
        if m.opt.disableflags & flag:
            return  # the scene has contacts off already
        d.qpos[:] = q_home
        mujoco.mj_kinematics(m, d)
        weld = m.body_weldid
        rows: list[tuple[int, Array, float]] = []
        for g1 in range(m.ngeom):
            for g2 in range(g1 + 1, m.ngeom):
                if not ((m.geom_contype[g1] & m.geom_conaffinity[g2])
                        or (m.geom_contype[g2] & m.geom_conaffinity[g1])):
                    continue
                b1, b2 = m.geom_bodyid[g1], m.geom_bodyid[g2]
                if weld[b1] == weld[b2]:
                    continue
                plane, other = (g1, g2) if m.geom_type[g1] == mujoco.mjtGeom.mjGEOM_PLANE else (g2, g1)
                pb = m.geom_bodyid[plane]
                if (m.geom_type[plane] != mujoco.mjtGeom.mjGEOM_PLANE or weld[pb] != 0
                        or self._mocap_in_chain(m, pb)
                        or m.geom_type[other] == mujoco.mjtGeom.mjGEOM_PLANE):
                    return  # a pair the guard cannot judge: contacts stay on
                n = d.geom_xmat[plane].reshape(3, 3)[:, 2].copy()
                offset = float(n @ d.geom_xpos[plane])
                margin = max(float(m.geom_margin[plane]), float(m.geom_margin[other]))
                radius = self._radius(m, other)
                if self._height_invariant(m, d, m.geom_bodyid[other], n):
                    clearance = self._lowest(m, d, other, n) - offset
                    if clearance > margin + _GUARD_SAFETY_M:
                        self.invariant[m.geom(other).name] = clearance
                        continue
                rows.append((other, n, offset + radius + margin + _GUARD_SAFETY_M))
        if m.npair:
            return
        self.active = True
        if rows:
            self.rows = np.array([[g, *n, level] for g, n, level in rows], dtype=np.float64)
        m.opt.disableflags |= flag

    @staticmethod
    def _mocap_in_chain(m: Any, b: int) -> bool:
        while b > 0:
            if m.body_mocapid[b] >= 0:
                return True
            b = m.body_parentid[b]
        return False

    @staticmethod
    def _radius(m: Any, g: int) -> float:
        """A bounding radius (m) of geom g about its frame origin (for a mesh, its vertices')."""
        r = float(m.geom_rbound[g])
        if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH:
            v = _mesh_vertices(m, g)
            r = max(r, float(np.sqrt((v * v).sum(axis=1)).max()))
        return r

    @staticmethod
    def _lowest(m: Any, d: Any, g: int, n: Array) -> float:
        """Lowest point of geom g along n (m): a mesh's lowest vertex (MuJoCo collides its
        convex hull), otherwise the bottom of its bounding sphere."""
        h = float(n @ d.geom_xpos[g])
        if m.geom_type[g] != mujoco.mjtGeom.mjGEOM_MESH:
            return h - float(m.geom_rbound[g])
        R = d.geom_xmat[g].reshape(3, 3)
        return h + float((_mesh_vertices(m, g) @ (R.T @ n)).min())

    @staticmethod
    def _height_invariant(m: Any, d: Any, b: int, n: Array) -> bool:
        """True if body b's height along n is the same at every joint configuration: each joint
        from b up to the world is a hinge about an axis parallel to n (a rotation about n keeps
        heights along n, and keeps the axes below it parallel to n)."""
        if b == 0 or m.body_mocapid[b] >= 0:
            return b == 0
        while b > 0:
            for j in range(m.body_jntadr[b], m.body_jntadr[b] + m.body_jntnum[b]):
                if m.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE:
                    return False
                if np.linalg.norm(np.cross(d.xaxis[j], n)) > _PARALLEL_TOL:
                    return False
            b = m.body_parentid[b]
            if b > 0 and m.body_mocapid[b] >= 0:
                return False
        return True

    def enable(self, m: Any) -> None:
        """Contacts on (for the step whose test failed)."""
        m.opt.disableflags &= ~self._flag

    def disable(self, m: Any) -> None:
        """Contacts off again."""
        m.opt.disableflags |= self._flag


def _mesh_vertices(m: Any, g: int) -> Array:
    """Vertices (nv, 3) m of mesh geom g in the geom's frame."""
    mid = m.geom_dataid[g]
    a = m.mesh_vertadr[mid]
    return np.asarray(m.mesh_vert[a:a + m.mesh_vertnum[mid]], dtype=np.float64)



@dataclass(frozen=True)
class ArmConfig:
    """The inverse-dynamics arm's settings (SI units unless stated).

    Attributes
    ----------
    physics_dt : float
        The physics step, s (default 0.001).
    control_period : float
        The control period, s, a whole multiple of ``physics_dt`` (default 0.01).
    a : tuple of float
        The X, Y, Z axis gains a (3,), 1/s^2 (default the paper's 1172.5, 536.8, 2285.8).
    b : tuple of float
        The X, Y, Z axis dampings b (3,), 1/s (default the paper's 46.2, 38.9, 132.2).
    orient_kp : float
        The orientation PD's stiffness, 1/s^2.
    orient_kd : float
        The orientation PD's damping, 1/s.
    home_qpos : tuple of float
        The home pose (6,), rad.
    setpoint : tuple of float or None
        The tool setpoint (3,), m (None: the tool position at home).
    tracker_position : tuple of float or None
        The laser tracker's position (3,), m (None: the scene's ``laser_tracker`` body).
    inverse_damping : float
        The largest damping lambda of the damped inverse.
    singular_threshold : float
        The smallest singular value of the 6x6 tool Jacobian below which damping starts
        (start poses must be above it).
    force_bound : float
        The bound on the optional external force on the tool, N (0: none).

    Raises
    ------
    ConfigError
        Naming the field whose value is out of range.
    """

    physics_dt: float = 0.001
    control_period: float = 0.01
    a: tuple[float, float, float] = (1172.5, 536.8, 2285.8)
    b: tuple[float, float, float] = (46.2, 38.9, 132.2)
    orient_kp: float = 2500.0
    orient_kd: float = 100.0
    home_qpos: tuple[float, ...] = HOME_QPOS
    setpoint: tuple[float, float, float] | None = None
    tracker_position: tuple[float, float, float] | None = None
    inverse_damping: float = 0.02
    singular_threshold: float = 0.03
    force_bound: float = 0.0

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        check_arm_fields(self)
        for name in ("a", "b"):
            v = config_vector(name, getattr(self, name), 3)
            if min(v) <= 0:
                raise ConfigError(f"{name}: expected positive gains, found {v}")
            set_(self, name, v)
        set_(self, "orient_kp", config_scalar("orient_kp", self.orient_kp, positive=True))
        set_(self, "orient_kd", config_scalar("orient_kd", self.orient_kd, positive=True))
        set_(
            self,
            "inverse_damping",
            config_scalar("inverse_damping", self.inverse_damping, nonnegative=True),
        )

    @property
    def substeps(self) -> int:
        """Physics steps per control period."""
        return round(self.control_period / self.physics_dt)

    def to_dict(self) -> dict[str, Any]:
        """A plain dict of the fields (tuples become lists).

        Returns
        -------
        dict
            Field name -> value, JSON-ready.
        """
        out: dict[str, Any] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            out[f.name] = list(v) if isinstance(v, tuple) else v
        return out


#: ``[arm]`` keys of the inverse-dynamics arm -> ArmConfig field.
_ARM_KEYS = (("physics_dt", "physics_dt"), ("tracker_position_m", "tracker_position"),
             ("setpoint_m", "setpoint"), ("force_bound_N", "force_bound"), ("home_qpos", "home_qpos"))


def arm_config_from_arm(arm: Any, control_period: float, a: tuple[float, ...],
                        b: tuple[float, ...]) -> ArmConfig:
    """The ArmConfig of a scenario's ``[arm]`` table.

    Parameters
    ----------
    arm : Mapping
        The ``[arm]`` table (its shared keys are read, the rest ignored).
    control_period : float
        The scenario's dt, s.
    a, b : tuple of float
        The axes' gains (1/s^2, 1/s), imposed by the inverse-dynamics loop.

    Returns
    -------
    ArmConfig

    Raises
    ------
    ConfigError
        A bad value, naming its field.
    """
    kw: dict[str, Any] = {"control_period": control_period, "a": a, "b": b}
    for key, field in _ARM_KEYS:
        if key in arm:
            kw[field] = arm[key]
    return ArmConfig(**kw)


class _CPeriod:
    """What :func:`robq_sim.plants._arm_kernel.period` takes of MuJoCo: ``fn`` the addresses
    of mj_step1, mj_step2, mj_jacSite, mj_jacDot and mj_fullM; ``m``, ``d`` those of the
    model and data; ``ptr`` those of J's translation and rotation rows, Jdot's, M (inside
    ``JJM``, (18, nv) C-ordered) and the tool point ``pos`` (a view into the data). MuJoCo
    never moves a model's or data's memory for their life, nor numpy an array's."""

    def __init__(self, m: Any, d: Any, JJM: Array, pos: Array) -> None:
        from robq_sim.plants import _mjc

        self.fn = np.array([_mjc.address(n) for n in
                            ("mj_step1", "mj_step2", "mj_jacSite", "mj_jacDot", "mj_fullM")],
                           dtype=np.int64)
        self.m, self.d = int(m._address), int(d._address)
        if not (JJM.flags.c_contiguous and JJM.dtype == np.float64 and JJM.shape[0] == 18):
            raise ConfigError("JJM: expected a C-ordered float64 (18, nv) block")
        base, row = JJM.ctypes.data, JJM.strides[0]
        self.ptr = np.array([base, base + 3 * row, base + 6 * row, base + 9 * row,
                             base + 12 * row, pos.ctypes.data], dtype=np.int64)


class ArmPlant(ToolReadouts):
    """The UR5 with its Cartesian inner loop; one :meth:`step` is one control period.

    ``ArmPlant(config=None, scene=None)``: ``scene`` is the scene XML path (default
    :func:`robq_sim.plants.arm_model.scene_path`). The plant starts reset to x0 = 0.
    Raises ConfigError for a singular home pose or an unreachable setpoint.
    """

    #: True: a period's physics steps run in one compiled call after a reset's first period
    #: (on the compiled kernel path, :func:`robq_sim.kernels.kernel_path`)
    #: (:meth:`_physics_steps`); False: one Python call per MuJoCo function (the same bits).
    compiled_physics = True

    def __init__(self, config: ArmConfig | None = None, scene: str | Path | None = None):
        self.config = config if config is not None else ArmConfig()
        if kernel_path() != "compiled":  # a cold cache: the kernels compile in the background
            self.compiled_physics = False  # the same bits, without waiting for the compile
        cfg = self.config
        path = Path(scene) if scene is not None else scene_path()
        if not path.is_file():
            raise ConfigError(f"scene: file not found: {path}")
        self.model = mujoco.MjModel.from_xml_path(str(path))
        self.data = mujoco.MjData(self.model)
        m = self.model
        m.opt.timestep = cfg.physics_dt
        m.opt.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
        nv = m.nv
        if m.nq != 6 or nv != 6 or m.nu != 6:
            raise ConfigError(f"scene: expected nq = nv = nu = 6, found {m.nq}, {nv}, {m.nu}")
        for i, name in enumerate(JOINT_NAMES):
            jid = m.joint(name).id
            if m.jnt_dofadr[jid] != i or m.actuator_trnid[i, 0] != jid:
                raise ConfigError(f"scene: actuator {i} does not drive joint {name} (dof {i})")
            if m.actuator_gear[i, 0] != 1.0:
                raise ConfigError(f"scene: actuator {i} gear {m.actuator_gear[i, 0]}, expected 1")
        self._site = m.site(TCP_SITE).id
        self._tool_body = m.body(TOOL_BODY).id
        self._nsub = cfg.substeps

        #: Torque limits (6,) N m, from the actuators' ctrlrange.
        self.torque_limits = np.abs(m.actuator_ctrlrange[:, 1]).astype(np.float64)
        self._lim_lo = m.actuator_ctrlrange[:, 0].astype(np.float64).copy()
        self._lim_hi = m.actuator_ctrlrange[:, 1].astype(np.float64).copy()

        # Preallocated work arrays (float64); the *_v names are views into MjData's memory,
        # which MuJoCo never moves for the life of ``data``.
        # One (18, 6) block for the kernel: J, Jdot and M, each filled in place by MuJoCo.
        self._JJM = np.zeros((3 * 6, nv))
        self._J, self._Jd, self._M = self._JJM[0:6], self._JJM[6:12], self._JJM[12:18]
        self._Jp, self._Jr = self._J[:3], self._J[3:]
        self._Jdp, self._Jdr = self._Jd[:3], self._Jd[3:]
        self._quat = np.zeros(4)
        self._eo = np.zeros(3)
        self._tau = self.data.ctrl  # the torques the last physics step applied
        self._force = np.zeros(3)
        self._sat = np.zeros(nv, dtype=bool)
        self._clip_counts = np.zeros(nv, dtype=np.int64)
        self.physics_clip_count = 0
        self._sampler: ForceSampler | None = None
        d = self.data
        self._pos_v = d.site_xpos[self._site]
        self._xmat_v = d.site_xmat[self._site]
        self._warn_v = d.warning.number
        self._xfrc_v = d.xfrc_applied[self._tool_body, :3]
        self._init_readouts()
        self._ro_fns: tuple | None = None  # _readouts_kernel's, once looked up
        self._fused: Packed | None = None  # _fused_step's fixed arguments, once packed
        # The compiled kernel (numba, ~0.5 s to import, its machine code cached on disk) is
        # imported by the first plant, not by importing this module.
        from robq_sim.plants import _arm_kernel

        self._kernel = _arm_kernel
        self._par = np.zeros(_arm_kernel.PAR_SIZE)
        par = self._par
        par[6:9] = cfg.a
        par[9:12] = cfg.b
        par[12] = cfg.orient_kp
        par[13] = cfg.orient_kd
        par[14] = cfg.singular_threshold
        par[15] = cfg.inverse_damping
        par[16:22] = self._lim_lo
        par[22:28] = self._lim_hi
        self._home = np.array(cfg.home_qpos, dtype=np.float64)
        self._guard = _FloorGuard(m, d, self._home)
        #: A moving reference over the next period: (velocity (3,) m/s, acceleration (3,) m/s^2)
        #: of the reference at the setpoint, or None (a fixed setpoint). The inner loop then
        #: tracks r(tau) = setpoint + v tau + a tau^2 / 2 with the feed-forward b r' + r''.
        self.reference_motion: tuple[Array, Array] | None = None
        #: Physics steps since reset at which the floor guard failed, so that contacts were
        #: computed.
        self.contact_steps = 0

        # Home pose: orientation reference, default setpoint, conditioning.
        self._stand_at_home(cfg.singular_threshold)
        self._par[28:32] = self._qref
        self._c = _CPeriod(m, d, self._JJM, self._pos_v)
        self._state = np.zeros(3, dtype=np.int64)
        self._motion_par = np.zeros(14)
        self._motion_par[13] = cfg.physics_dt
        self._place_targets(cfg.setpoint, cfg.tracker_position)
        try:
            self._q_setpoint = self._solve_ik(self.setpoint, self._home, "setpoint")
        except InputError as exc:
            raise ConfigError(str(exc)) from exc
        self.reset(np.zeros((3, 2)))

    # ------------------------------------------------------------------ kinematics helpers
    def _pose_error(self, target: Array, err: Array) -> None:
        d = self.data
        err[:3] = target - d.site_xpos[self._site]
        mujoco.mju_mat2Quat(self._quat, d.site_xmat[self._site])
        mujoco.mju_subQuat(self._eo, self._qref, self._quat)
        err[3:] = d.site_xmat[self._site].reshape(3, 3) @ self._eo

    def _solve_ik(self, target: Array, q0: Array, what: str) -> Array:
        """Joint angles (6,) putting the tcp at ``target`` (3,) m with the home orientation."""
        m, d = self.model, self.data
        reach = float(np.linalg.norm(target - self._shoulder))
        max_reach = 0.425 + 0.39225 + 0.09465 + 0.0823 + 0.13585  # generous upper bound (m)
        if reach > max_reach:
            raise InputError(
                f"{what}: unreachable: tool target {np.round(target, 6).tolist()} m is "
                f"{reach:.4f} m from the shoulder, the arm reaches at most {max_reach:.4f} m"
            )
        q = q0.copy()
        err = np.zeros(6)
        eye = np.eye(6)
        res_p = res_o = math.inf
        for _ in range(_IK_MAX_ITER):
            d.qpos[:] = q
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            self._pose_error(target, err)
            res_p = float(np.linalg.norm(err[:3]))
            res_o = float(np.linalg.norm(err[3:]))
            if res_p < _IK_TOL_M and res_o < _IK_TOL_RAD:
                break
            J = self._jac()
            dq = J.T @ np.linalg.solve(J @ J.T + _IK_LAMBDA**2 * eye, err)
            nrm = float(np.linalg.norm(dq))
            if nrm > _IK_STEP_MAX:
                dq *= _IK_STEP_MAX / nrm
            q += dq
        else:
            raise InputError(
                f"{what}: unreachable: IK for tool target {np.round(target, 6).tolist()} m "
                f"with the home orientation stopped at position residual {res_p * _MM:.3g} mm, "
                f"orientation residual {res_o:.3g} rad after {_IK_MAX_ITER} iterations"
            )
        return q

    def solve_target(self, target: Array, q0: Array, what: str, error: type[Exception]) -> Array:
        try:
            return self._solve_ik(target, q0, what)
        except InputError as exc:
            if error is InputError:
                raise
            raise error(str(exc)) from exc

    # ------------------------------------------------------------------ public interface
    def reset(self, x0: ArrayLike) -> None:
        """Place the arm: ``x0`` (3, 2), row j = [deviation mm, velocity mm/s] of axis X, Y, Z.

        The tool goes to setpoint + deviation with the home orientation (damped Newton IK) and
        qdot = J^-1 [v; 0]. Time, clip and contact-step counters and warnings restart from zero.
        Raises InputError for an unreachable target or a near-singular start pose.
        """
        self._start_pose(x0)
        self._par[0:3] = 0.0
        self._tau[:] = 0.0
        self._reset_counters()
        self.contact_steps = 0
        self._i = 0

    def step(self, u_mm: ArrayLike, force: ArrayLike | None = None) -> None:
        """Advance one control period with command ``u_mm`` (3,) mm (commanded position offset
        from the setpoint). ``force`` (3,) N on the tool for this period overrides the sampler.
        Raises DivergenceError (attributes ``k``, ``time``) on NaN/inf or physics warnings."""
        if not (type(u_mm) is np.ndarray and u_mm.dtype == np.float64 and u_mm.shape == (3,)
                and all(map(math.isfinite, u_mm.tolist()))):  # a finite float64 (3,): as checked
            u_mm = as_vector("u_mm", u_mm, 3)
        self._ro_k = -1  # the state changes: no read-outs until a compiled period leaves them
        self._counts_same = False
        if force is None and self._sampler is None and self.reference_motion is None and self._k:
            if self._k > 1:
                if self._fused_step(u_mm):
                    return
            else:
                with first_call_notice("the arm plant (compiled step)"):  # compiled here on a
                    if self._fused_step(u_mm):  # cold cache
                        return
        u = u_mm
        par = self._par
        par[0:3] = u / _MM
        par[3:6] = self.setpoint  # an attribute: the waypoint task moves it between periods
        par[32:35] = 0.0
        if force is not None:
            self._force[:] = self._check_force(force)
        elif self._sampler is not None:
            self._force[:] = self._check_force(self._sampler(self._k, self.time))
        else:
            self._force[:] = 0.0
        self._xfrc_v[:] = self._force
        self._sat[:] = False
        self._physics_steps()
        self._finish()

    def _fused_step(self, u: Array) -> bool:
        """:meth:`step` for a period without a tool force or a moving reference in one
        compiled call where no event stops it (:func:`robq_sim.plants._arm_kernel.step`: the
        same C calls and float64 operations in the same order, so the same bits,
        tests/test_fused_period.py); an event (contacts, a warning) is handled as the
        Python step handles it. False (nothing done) where the read-outs cannot run compiled."""
        ro = self._readouts_kernel()
        sp = self.setpoint
        if ro is None or not all(type(v) is np.ndarray and v.dtype == np.float64 and v.shape == (3,)
                                 and v.flags.c_contiguous for v in (u, sp)):
            return False
        self._fused_run(u, ro)
        return True

    def step_fused(self, u: Array) -> bool:
        """:meth:`step` of the command ``u`` (3,) mm without a tool force, its period in one
        compiled call (:meth:`_fused_step`); False, having done nothing, where :meth:`step`
        would not take it so (a tool force sampler, a moving reference, a reset's first two
        periods, the Python physics or read-outs, a setpoint that is not a C-ordered float64
        (3,) array). ``u`` must be a finite, C-ordered float64 (3,) array: the caller has
        checked it as :meth:`step` does."""
        if self._k < 2 or self._sampler is not None or self.reference_motion is not None:
            return False
        ro = self._readouts_kernel()
        sp = self.setpoint
        if ro is None or not (type(sp) is np.ndarray and sp.dtype == np.float64 and sp.shape == (3,)
                              and sp.flags.c_contiguous):
            return False
        self._ro_k = -1  # as step: no read-outs until the compiled period leaves them
        self._counts_same = False
        self._fused_run(u, ro)
        return True

    def _fused_run(self, u: Array, ro: tuple) -> None:
        """The period of :meth:`_fused_step` once its conditions hold (``ro`` the read-outs'
        kernel and functions, :meth:`_readouts_kernel`)."""
        m, d, kernel, st = self.model, self.data, self._kernel, self._state
        if d._address != self._c.d or m._address != self._c.m:  # a copied plant
            self._c = _CPeriod(m, d, self._JJM, self._pos_v)
            self._fused = None
        if self._fused is None:
            c, r = self._c, self._ro
            args = (
                c.fn, c.m, c.d, self._nsub, c.ptr, self._site, self._tool_body, self._JJM,
                d.qvel, self._pos_v, self._xmat_v, d.qfrc_bias, d.qfrc_passive, self._par,
                d.ctrl, self._sat, d.geom_xpos, self._warn_v, self._motion_par, st,
                self._force, self._xfrc_v, self._clip_counts, ro[1], ro[2], self._J, d.qpos,
                d.qacc, r.pos, r.states, r.quat, r.work, r.dist)
            self._fused = pack(kernel.step, 5, args, kernel.PACKED_ARRAYS, kernel.PACKED_INTS, ())
        tracker = self._tracker_at if self._tracker_at is not None else self.tracker_position
        fa = self._fused
        try:  # the packed kernel: one dispatch of 9 arguments (robq_sim.plants._packing)
            event = kernel.step_packed(u, self.setpoint, self._warn_counts, self._guard.rows,
                                       tracker, self._warn_v, fa.ptr, fa.shape, fa.ival)
        except np.linalg.LinAlgError as exc:
            self._fused_failed(exc)
        self._fused_done(event, tracker)

    def _fused_failed(self, exc: Exception) -> None:
        """:meth:`_fused_run` where its kernel raised LinAlgError: the step it stopped at,
        its clips, and the DivergenceError."""
        st = self._state
        self._i = int(st[0])
        self.physics_clip_count += int(st[1])
        self._raise_divergence(f"SVD of the tool Jacobian failed ({exc})")

    def _fused_done(self, event: int, tracker: Array) -> None:
        """:meth:`_fused_run` after its kernel returned ``event``."""
        kernel, st = self._kernel, self._state
        clips = int(st[1])
        self.physics_clip_count += clips
        if event < kernel.FUSED:  # an event inside the period: on as the Python step goes
            self._physics_compiled(event)
            self._finish()
            return
        self._i = self._nsub
        if event != kernel.FUSED:
            self._check_divergence()
        self._counts_same = not clips  # no torque clipped: no clip count moved
        self._k += 1
        self._ro_k = self._k
        self._ro_sp = self.setpoint.tobytes()
        self._ro_tracker = tracker

    def stacked_table(self) -> tuple[Any, ...] | None:
        """The stacked period's call (:func:`robq_sim.plants._arm_kernel.stacked_period`) and
        its tables (address, shape, ints) with the arrays they address, for the plant as it
        is now; None where its period does not run as that one call now (what
        :meth:`step_fused` would refuse, or its tables not packed yet: a period taken fused
        packs them).

        Returns
        -------
        tuple or None
            (the kernel, addresses, shapes, ints, the arrays held).
        """
        sp, fa, kernel = self.setpoint, self._fused, self._kernel
        if (self._k < 2 or self._sampler is not None or self.reference_motion is not None
                or self._readouts_kernel() is None or fa is None
                or self.data._address != self._c.d or self.model._address != self._c.m
                or not (type(sp) is np.ndarray and sp.dtype == np.float64 and sp.shape == (3,)
                        and sp.flags.c_contiguous)):
            return None
        tracker = self._tracker_at if self._tracker_at is not None else self.tracker_position
        extra = (sp, self._guard.rows, tracker, np.zeros(3))
        if not all(type(a) is np.ndarray and a.dtype == np.float64 and a.flags.c_contiguous
                   for a in extra) or tracker.shape != (3,):
            return None
        held = (*fa.arrays.values(), *extra)
        ptr = np.array([a.ctypes.data for a in held], dtype=np.int64)
        shape = np.array([(a.shape[0], a.shape[1] if a.ndim == 2 else 0) for a in held],
                         dtype=np.int64).reshape(len(held), 2)
        return kernel.stacked_period, ptr, shape, fa.ival, held

    def stacked_done(self, code: int) -> None:
        """:meth:`step_fused` after :func:`~robq_sim.plants._arm_kernel.stacked_period`
        returned ``code`` (not REFUSED): what :meth:`_fused_run` does after its kernel.

        Raises
        ------
        DivergenceError
            Where the period diverged (as :meth:`step` raises it).
        """
        self._ro_k = -1  # as step_fused leaves them until the period is done
        self._counts_same = False
        tracker = self._tracker_at if self._tracker_at is not None else self.tracker_position
        self._fused_done(self._kernel.FUSED if code == self._kernel.QUIET else code, tracker)

    def stacked_failed(self, exc: BaseException) -> None:
        """:meth:`step_fused` where :func:`~robq_sim.plants._arm_kernel.stacked_period`
        raised ``exc``: the plant left as :meth:`_fused_run` leaves it (the caller raises
        ``exc`` after).

        Raises
        ------
        DivergenceError
            For a LinAlgError (as :meth:`step` raises it).
        """
        self._ro_k = -1
        self._counts_same = False
        if isinstance(exc, np.linalg.LinAlgError):
            self._fused_failed(exc)

    def _finish(self) -> None:
        """The end of a period: the clip counts, the kinematics (:meth:`_settle`), the
        divergence check and the read-outs (compiled where :meth:`_readouts_kernel` allows)."""
        self._clip_counts += self._sat
        self._i = self._nsub
        ro = self._readouts_kernel()
        if ro is None:
            self._settle()
            self._check_divergence()
            self._k += 1
            return
        kernel, fn, fwd = ro
        m, d, r = self.model, self.data, self._ro
        tracker = self._tracker_at if self._tracker_at is not None else self.tracker_position
        if kernel(fn, fwd, m._address, d._address, self._site, self._J, d.qvel, self._pos_v,
                  self._xmat_v, self.setpoint, tracker, d.qpos, d.qacc, self._warn_v,
                  self._warn_counts, r.pos, r.states, r.quat, r.work, r.dist):
            self._check_divergence()
        self._k += 1
        self._ro_k = self._k
        self._ro_sp = self.setpoint.tobytes()
        self._ro_tracker = tracker

    def _readouts_kernel(self) -> tuple | None:
        """(:func:`robq_sim.plants._servo_kernel.readouts`, the C functions it takes, the
        address of mj_forward) for a compiled period, or None: the Python calls (the Python
        physics, or numpy's own BLAS not found or not giving numpy's bits)."""
        if not (self.compiled_physics and self._k):
            return None
        if self._ro_fns is None:
            from robq_sim.plants import _ik_kernel, _mjc, _servo_kernel

            addr = [_mjc.address(n) if n.startswith("mj") else _mjc.blas_address(n)
                    for n in _ik_kernel.FN_NAMES]
            fn = np.array([a or 0 for a in addr], dtype=np.int64)
            ok = all(addr) and _ik_kernel.check(fn)
            self._ro_fns = (_servo_kernel.readouts, fn, _mjc.address("mj_forward")) if ok else ()
        return self._ro_fns or None

    def _physics_steps(self) -> None:
        """The control period's physics steps: MuJoCo's kinematics and dynamics terms (C), the
        inverse-dynamics law (:mod:`robq_sim.plants._arm_kernel`, which writes ``ctrl``),
        MuJoCo's integration. After a reset's first period (with :attr:`compiled_physics`)
        the period is one compiled call (:func:`robq_sim.plants._arm_kernel.period`) that
        returns here only for a step needing contacts or a new MuJoCo warning; otherwise one
        Python call per MuJoCo function and step. The same C calls in the same order either
        way, so the same bits (tests/test_compiled_physics.py)."""
        if self._k > 1:
            self._physics_period()
            return
        with first_call_notice(f"the arm plant ({'compiled' if self._k else 'first'} period)"):
            self._physics_period()  # a cold cache compiles the plant's kernels here

    def _physics_period(self) -> None:
        if self.compiled_physics and self._k:
            self._physics_compiled()
        else:
            self._physics_python(0)

    def _physics_compiled(self, event: int | None = None) -> None:
        """:meth:`_physics_steps` in compiled calls; the events they return are handled here
        as :meth:`_physics_python` handles them; ``event``: the period's first call was made
        (:meth:`_fused_step`) and returned it."""
        kernel = self._kernel
        d = self.data
        if d._address != self._c.d or self.model._address != self._c.m:  # a copied plant
            self._c = _CPeriod(self.model, d, self._JJM, self._pos_v)
        period, st, motion, c = kernel.period, self._state, self._motion_par, self._c
        motion[0] = 0.0
        if self.reference_motion is not None:
            rv, ra = self.reference_motion
            motion[0] = 1.0
            motion[1:4] = self.setpoint
            motion[4:7] = rv
            motion[7:10] = ra
            motion[10:13] = self._par[9:12]
        i0 = 0
        while True:
            if event is None:
                st[1] = 0
                try:
                    event = period(c.fn, c.m, c.d, i0, self._nsub, c.ptr, self._site,
                                   self._tool_body, self._JJM, d.qvel, self._pos_v, self._xmat_v,
                                   d.qfrc_bias, d.qfrc_passive, self._par, d.ctrl, self._sat,
                                   d.geom_xpos, self._guard.rows, self._warn_v, self._warn_counts,
                                   motion, st)
                except np.linalg.LinAlgError as exc:
                    self._i = int(st[0])
                    self.physics_clip_count += int(st[1])
                    self._raise_divergence(f"SVD of the tool Jacobian failed ({exc})")
                self.physics_clip_count += int(st[1])
            if event == kernel.DONE:
                return
            i = self._i = int(st[0])
            if event == kernel.TORQUE_NON_FINITE:
                self._raise_divergence("non-finite torque from the inner loop")
            m = self.model
            if event == kernel.NEEDS_CONTACT:
                guard = self._guard
                guard.enable(m)
                mujoco.mj_step1(m, d)
                self.contact_steps += 1
                self.physics_clip_count += int(st[2]) - kernel.CONTACT_NEEDED
                mujoco.mj_step2(m, d)
                guard.disable(m)
                if self._warn_v.tobytes() != self._warn_bytes:
                    self._check_divergence()
            else:  # NEW_WARNING after step i's mj_step2
                self._check_divergence()
            i0 = i + 1
            event = None

    def _physics_python(self, i0: int) -> None:
        """:meth:`_physics_steps` from step ``i0`` in Python calls; names bound once."""
        m, d = self.model, self.data
        step1, step2 = mujoco.mj_step1, mujoco.mj_step2
        jac_site, jac_dot, full_m = mujoco.mj_jacSite, mujoco.mj_jacDot, mujoco.mj_fullM
        kernel = self._kernel
        law = kernel.inner_law
        contact_needed = kernel.CONTACT_NEEDED
        JJM, Jp, Jr, Jdp, Jdr, M = self._JJM, self._Jp, self._Jr, self._Jdp, self._Jdr, self._M
        pos, xmat, par, sat = self._pos_v, self._xmat_v, self._par, self._sat
        qvel, bias, passive, ctrl, geom_xpos = d.qvel, d.qfrc_bias, d.qfrc_passive, d.ctrl, d.geom_xpos
        guard = self._guard
        rows = guard.rows
        warn = self._warn_v
        sid, body = self._site, self._tool_body
        motion = self.reference_motion
        if motion is not None:
            rv, ra = motion
            sp, bb, h = self.setpoint.copy(), par[9:12].copy(), self.config.physics_dt
        for i in range(i0, self._nsub):
            self._i = i
            if motion is not None:  # r(tau) and its feed-forward at this physics step
                t_in = i * h
                par[3:6] = sp + rv * t_in + (0.5 * t_in * t_in) * ra
                par[32:35] = bb * (rv + t_in * ra) + ra
            step1(m, d)
            jac_site(m, d, Jp, Jr, sid)
            jac_dot(m, d, Jdp, Jdr, pos, body)
            full_m(m, d, M)
            try:
                code = law(JJM, qvel, pos, xmat, bias, passive, par, ctrl, sat, geom_xpos, rows)
            except np.linalg.LinAlgError as exc:
                self._raise_divergence(f"SVD of the tool Jacobian failed ({exc})")
            contact = False
            if code:
                if code < 0:
                    self._raise_divergence("non-finite torque from the inner loop")
                if code >= contact_needed:
                    # A link is within reach of the floor: this step computes contacts.
                    contact = True
                    code -= contact_needed
                    guard.enable(m)
                    step1(m, d)
                    self.contact_steps += 1
                self.physics_clip_count += code
            step2(m, d)
            if contact:
                guard.disable(m)
            if warn.tobytes() != self._warn_bytes:
                self._check_divergence()

    def _failure_where(self) -> tuple[str, dict[str, Any]]:
        n = self._k * self._nsub + self._i
        t = n * self.config.physics_dt
        return (f"arm diverged in control step k={self._k}, physics step {n} (t={t:.4f} s)",
                {"k": self._k, "physics_step": n, "time": t})

    # ------------------------------------------------------------------ the inner-loop face
    inner_loop = "inverse-dynamics"

    def start_motion(self, velocity: Array, acceleration: Array) -> None:
        """A moving reference starts: the inner loop tracks r(tau) = r + v tau + a tau^2 / 2
        over the next period with the feed-forward b r' + r'' (:attr:`reference_motion`)."""
        self.reference_motion = (velocity, acceleration)

    def step_along(self, u_mm: Array, position: Array, velocity: Array, acceleration: Array) -> None:
        """One period along a moving reference: tracks r(tau) from r(k) with the feed-forward
        set at k, then takes the reference at k + 1 (``position`` m, ``velocity`` m/s,
        ``acceleration`` m/s^2) for the next period."""
        self.step(u_mm)
        self.setpoint = position.copy()
        self.reference_motion = (velocity, acceleration)

    def extras_into(self, out: dict[str, Any], moving: bool) -> None:
        """No table columns beyond the arm's common ones."""

    def stacked_extras(self) -> dict[str, Array]:
        """The arrays :meth:`extras_into` copies without a moving reference, by key in its
        order (none)."""
        return {}

    def limit_counts(self) -> dict[str, Any]:
        """Per joint since reset: torque-clipped control periods and the (joint, physics
        step) total. The inverse-dynamics arm applies no joint velocity limit."""
        return {"joints": list(JOINT_NAMES), "torque_clip_periods": self._clip_counts.tolist(),
                "torque_clip_physics_steps": int(self.physics_clip_count)}

    def describe(self) -> dict[str, Any]:
        """The inner loop's parameters: the imposed per-axis gains and the orientation PD."""
        cfg = self.config
        return {"a_1_s2": list(cfg.a), "b_1_s": list(cfg.b), "orient_kp": cfg.orient_kp,
                "orient_kd": cfg.orient_kd, "inverse_damping": cfg.inverse_damping,
                "sources": {"a, b": "the scenario's [axes] (imposed, not identified)"}}

    # ------------------------------------------------------------------ read-outs
    @property
    def torques(self) -> Array:
        """Torques (6,) N m applied at the last physics step (after clipping)."""
        return self._tau.copy()

    @property
    def saturated(self) -> NDArray[np.bool_]:
        """Flags (6,): joint j's torque was clipped at some physics step of the last period."""
        return self._sat.copy()

