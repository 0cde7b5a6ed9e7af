"""A robot arm: kinematics and dynamics (its MuJoCo scene), limits, home pose, sources.

:class:`Robot` is a frozen description; :meth:`Robot.spec` builds its MuJoCo scene in
memory (or, for the UR5 with its URDF inertias, loads the shipped
``models/ur5_scene.xml`` the project's tables were made on), so nothing is written at run
time. Limits are (n,) arrays in SI units, joints base to tool:

* ``position_limits`` (n, 2) rad (-inf / +inf for a continuous joint),
* ``velocity_limits`` rad/s, ``acceleration_limits`` rad/s^2, ``effort_limits`` N m.

:meth:`Robot.describe` gives each figure with its public source.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from robq_sim.arrays import Array
from robq_sim.errors import ConfigError
from robq_sim.robots.urdf import InertialFix, scene_spec

__all__ = ["INERTIA_SOURCES", "TCP_SITE", "Robot", "home_joint_inertia"]

#: The tool-centre-point site every scene carries (on the robot's tool link).
TCP_SITE = "tcp"
#: ``Robot.inertias`` values: the URDF's link inertias as published, or with the known
#: errors replaced (:attr:`Robot.inertial_fixes`).
INERTIA_SOURCES = ("urdf", "corrected")


def _frozen(a: Any, shape: tuple[int, ...], what: str) -> Array:
    arr = np.array(a, dtype=np.float64)
    if arr.shape != shape:
        raise ConfigError(f"{what}: expected shape {shape}, found {arr.shape}")
    arr.flags.writeable = False
    return arr


@dataclass(frozen=True, eq=False)
class Robot:
    """One arm (units: rad, rad/s, rad/s^2, N m, m, kg m^2; arrays (n,) base to tool).

    Attributes
    ----------
    name : str
        The registry name ("ur5", ...) or "urdf" / "mjcf" for a user's file.
    joint_names : tuple of str
        The n actuated joints, base to tool (every other joint of the file is fixed).
    position_limits : (n, 2) array, rad
    velocity_limits, acceleration_limits, effort_limits : (n,) arrays
        rad/s, rad/s^2, N m. Read by the servo's limiter and the task checks.
    tool_link : str
        The link (MuJoCo body) carrying the ``"tcp"`` site.
    shoulder_link : str
        The link whose origin the reach check measures from.
    reach : float
        m, an upper bound of the shoulder-to-tool distance (the sum of the link offsets
        from ``shoulder_link`` to the tool): a target beyond it is refused without IK.
    home_q : (n,) array
        rad, the home pose (away from singularities and joint limits).
    base_pos : (3,) array
        m, the robot base's position in the world.
    tracker_pos : (3,) array
        m, the default laser-tracker position for this arm (about 1.5 m from the tool).
    inertias : str
        "urdf" or "corrected" (:data:`INERTIA_SOURCES`).
    inertial_fixes : mapping
        link -> :class:`~robq_sim.robots.urdf.InertialFix` applied when ``inertias`` is
        "corrected" (empty: the URDF's inertias are plausible as published).
    armature, damping, frictionloss : (n,) arrays
        Drive parameters for the joint servo: kg m^2 reflected rotor inertia, N m s/rad
        viscous and N m dry friction.
    servo_wn : (n,) array
        rad/s, the joint natural frequencies the servo's default PD gains are set for
        (kp = wn^2 I_jj, kv = 2 zeta wn I_jj - damping at the home pose).
    servo_gains : tuple of two (n,) tuples, or None
        Stored (kp, kv) N m/rad, N m s/rad (the UR5's shipped gains), or None: computed
        from ``servo_wn`` by the rule above.
    sources : mapping
        figure -> its public source (URDF file, datasheet, published MJCF).
    urdf : Path or None
        The URDF file (None: ``mjcf`` or ``scene_file``).
    package_root : Path or None
        Where ``package://<pkg>/`` mesh paths start.
    mjcf : Path or None
        A user's MJCF scene (the robot only; the scene elements are added).
    scene_file : Path or None
        A complete scene XML to load as it is (the shipped UR5 scene).
    """

    name: str
    joint_names: tuple[str, ...]
    position_limits: Array
    velocity_limits: Array
    acceleration_limits: Array
    effort_limits: Array
    tool_link: str
    shoulder_link: str
    reach: float
    home_q: Array
    base_pos: Array
    tracker_pos: Array
    inertias: str
    inertial_fixes: Mapping[str, InertialFix]
    armature: Array
    damping: Array
    frictionloss: Array
    servo_wn: Array
    servo_gains: tuple[tuple[float, ...], tuple[float, ...]] | None
    sources: Mapping[str, str]
    urdf: Path | None = None
    package_root: Path | None = None
    mjcf: Path | None = None
    scene_file: Path | None = None
    _cache: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self) -> None:
        n = len(self.joint_names)
        if n < 6:
            raise ConfigError(f"robot {self.name}: expected at least 6 joints (a Cartesian "
                              f"pose has 6 coordinates), found {n}")
        set_ = object.__setattr__
        set_(self, "joint_names", tuple(str(j) for j in self.joint_names))
        set_(self, "position_limits", _frozen(self.position_limits, (n, 2), "position_limits"))
        for name in ("velocity_limits", "acceleration_limits", "effort_limits", "home_q",
                     "armature", "damping", "frictionloss", "servo_wn"):
            set_(self, name, _frozen(getattr(self, name), (n,), name))
        for name in ("base_pos", "tracker_pos"):
            set_(self, name, _frozen(getattr(self, name), (3,), name))
        for name in ("velocity_limits", "acceleration_limits", "effort_limits"):
            v = getattr(self, name)
            if not np.all(v > 0):
                raise ConfigError(f"{name}: expected positive values, found {v.tolist()}")
        lo, hi = self.position_limits[:, 0], self.position_limits[:, 1]
        if not np.all(lo < hi):
            raise ConfigError(f"position_limits: expected lower < upper, found "
                              f"{self.position_limits.tolist()}")
        out = (self.home_q < lo) | (self.home_q > hi)
        if out.any():
            j = int(np.argmax(out))
            raise ConfigError(f"home_q: {self.joint_names[j]} = {self.home_q[j]:g} rad is outside "
                              f"its range [{lo[j]:g}, {hi[j]:g}] rad")
        if self.inertias not in INERTIA_SOURCES:
            raise ConfigError(f"inertias: expected one of {list(INERTIA_SOURCES)}, "
                              f"found {self.inertias!r}")
        if not (math.isfinite(self.reach) and self.reach > 0):
            raise ConfigError(f"reach: expected a positive number of m, found {self.reach!r}")

    # ------------------------------------------------------------------ model
    @property
    def n_joints(self) -> int:
        """Number of actuated joints n."""
        return len(self.joint_names)

    def spec(self) -> mujoco.MjSpec:
        """A fresh, uncompiled MuJoCo scene of the robot (floor, ``tcp`` site, tracker,
        torque motors with ``ctrlrange`` = the effort limits), built in memory."""
        if self.scene_file is not None:
            return mujoco.MjSpec.from_file(str(self.scene_file))
        if self.mjcf is not None:
            from robq_sim.robots.mjcf import mjcf_scene_spec

            return mjcf_scene_spec(self)
        assert self.urdf is not None
        fixes = self.inertial_fixes if self.inertias == "corrected" else {}
        return scene_spec(
            self.urdf.read_text(),
            self.joint_names,
            tool_body=self.tool_link,
            effort_limits=self.effort_limits.tolist(),
            urdf_dir=self.urdf.parent,
            package_root=self.package_root,
            inertial_fixes=fixes,
            tracker_pos=self.tracker_pos.tolist(),
            base_pos=self.base_pos.tolist(),
        )

    def model(self) -> mujoco.MjModel:
        """The compiled scene (compiled once per Robot; MuJoCo models are not shared
        between plants: callers that change a model compile their own from :meth:`spec`)."""
        if "model" not in self._cache:
            try:
                self._cache["model"] = self.spec().compile()
            except ConfigError:
                raise
            except ValueError as exc:
                raise ConfigError(f"robot {self.name}: the scene does not compile: {exc}") from exc
        m: mujoco.MjModel = self._cache["model"]
        return m

    def check_model(self, m: mujoco.MjModel) -> None:
        """ConfigError unless ``m`` has the robot's n joints as its first n dofs, in order,
        each a hinge or slide with one dof."""
        n = self.n_joints
        if m.nq != n or m.nv != n:
            raise ConfigError(f"robot {self.name}: expected nq = nv = {n} (the joints "
                              f"{list(self.joint_names)}), found nq = {m.nq}, nv = {m.nv}")
        for i, name in enumerate(self.joint_names):
            try:
                jid = m.joint(name).id
            except KeyError as exc:
                raise ConfigError(f"robot {self.name}: joint {name!r} missing") from exc
            if m.jnt_dofadr[jid] != i:
                raise ConfigError(f"robot {self.name}: joint {name} is dof {m.jnt_dofadr[jid]}, "
                                  f"expected {i}")

    # ------------------------------------------------------------------ servo defaults
    def default_servo_gains(self, zeta: float = 0.75) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """(kp (n,) N m/rad, kv (n,) N m s/rad): :attr:`servo_gains` if stored, else
        kp = wn^2 I_jj and kv = 2 zeta wn I_jj - damping_j, I_jj the joint's own inertia
        (armature included) at :attr:`home_q`, each rounded to 3 significant digits."""
        if self.servo_gains is not None:
            return self.servo_gains
        key = f"gains{zeta!r}"
        if key not in self._cache:
            self._cache[key] = computed_servo_gains(self, zeta)
        out: tuple[tuple[float, ...], tuple[float, ...]] = self._cache[key]
        return out

    # ------------------------------------------------------------------ describe
    def describe(self) -> dict[str, Any]:
        """Every figure of the robot with its source (JSON-ready)."""
        rows = {}
        for i, j in enumerate(self.joint_names):
            rows[j] = {
                "position_rad": self.position_limits[i].tolist(),
                "velocity_rad_s": float(self.velocity_limits[i]),
                "acceleration_rad_s2": float(self.acceleration_limits[i]),
                "effort_Nm": float(self.effort_limits[i]),
                "home_rad": float(self.home_q[i]),
            }
        fixes = {k: {"moments_kg_m2": list(v.moments), "source": v.source}
                 for k, v in self.inertial_fixes.items()}
        return {
            "name": self.name,
            "n_joints": self.n_joints,
            "joints": rows,
            "tool_link": self.tool_link,
            "reach_m": self.reach,
            "base_pos_m": self.base_pos.tolist(),
            "inertias": self.inertias,
            "inertia_corrections": fixes if self.inertias == "corrected" else {},
            "file": str(self.scene_file or self.urdf or self.mjcf),
            "sources": dict(self.sources),
        }

    @property
    def label(self) -> str:
        """A one-line name for summaries: the registry name, with its inertia source unless
        it is the shipped UR5 scene, or the kind and path of a user's file."""
        if self.scene_file is not None:
            return self.name
        if self.name in ("urdf", "mjcf"):
            return f"{self.name} {self.urdf or self.mjcf}"
        return f"{self.name} (inertias {self.inertias})"

    def __repr__(self) -> str:
        return f"Robot({self.name!r}, n={self.n_joints}, inertias={self.inertias!r})"


def round3(x: float) -> float:
    """``x`` rounded to 3 significant digits."""
    if x == 0 or not math.isfinite(x):
        return float(x)
    return float(f"{x:.3g}")


def home_joint_inertia(robot: Robot) -> Array:
    """(n,) kg m^2: each joint's inertia at the home pose, the mass matrix's diagonal
    M_jj(home) of ``robot``'s scene plus the joint's armature (the scene has no armature;
    the servo adds it, and the gain and acceleration rules count it)."""
    m = robot.model()
    d = mujoco.MjData(m)
    d.qpos[: robot.n_joints] = robot.home_q
    mujoco.mj_forward(m, d)
    M = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, M)
    return np.diag(M)[: robot.n_joints] + robot.armature


def computed_servo_gains(robot: Robot, zeta: float = 0.75) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """The default PD gains by the rule of :meth:`Robot.default_servo_gains` (computed)."""
    inertia = home_joint_inertia(robot)
    w = robot.servo_wn
    kp = tuple(round3(v) for v in w * w * inertia)
    kv = tuple(round3(v) for v in 2.0 * zeta * w * inertia - robot.damping)
    return kp, kv
