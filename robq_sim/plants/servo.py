"""The UR5 as an industrial robot: Cartesian position commands, IK, filtered joint PD servos.

Every control period T the outer loop sends a tool-position command, setpoint + u (u in mm),
with the orientation held at the home orientation. The robot's controller

1. turns the command into joint targets by inverse kinematics (:mod:`robq_sim.plants.servo_ik`,
   warm-started from the previous targets, converged to 1 nm / 1 nrad by default),
2. smooths the targets with a first-order command filter inside the actuators
   (MuJoCo dyntype ``filterexact``, time constant ``filter_tau``), and
3. drives each joint with a PD servo, torque = kp (target_filtered - q) - kv q', limited to the
   URDF effort limits, plus gravity compensation if enabled (:mod:`robq_sim.plants.servo_model`).

No model-based decoupling: no M(q), no J^-1 on accelerations; each joint servo sees only its
own angle and velocity. A moving reference may add a velocity feed-forward
(:attr:`ServoPlant.velocity_feedforward`, tool velocity m/s): the joint target velocity
q'_t = J(q_target)^-1 [v; 0] enters each servo through its kv, torque += kv q'_t, so the PD law
becomes kp (target - q) + kv (q'_t - q'). MuJoCo's position actuator damps against zero
velocity only, so this term is applied as a joint torque (``qfrc_applied``, held over the
period, each joint's share clipped to its effort limit). The physics between commands, nstep
= T / physics_dt MuJoCo steps with the plant's checks after each, is one compiled call
(:meth:`ServoPlant._physics`), with no Python per physics step.

:class:`ServoPlant` has the public interface of :class:`robq_sim.plants.arm.ArmPlant` (axis
states in mm and mm/s, commands in mm) plus :attr:`ServoPlant.joint_targets`,
:attr:`ServoPlant.filtered_targets` and :attr:`ServoPlant.servo_torques`.

Defaults of :class:`ServoConfig` and their sources
--------------------------------------------------
* ``armature`` 0.1 kg m^2 on the three size-3 joints (base, shoulder, elbow), 0.05 on the wrist:
  reflected rotor inertia = gear ratio^2 x rotor inertia. UR joints use ~100:1 strain-wave
  gears; a rotor of ~1e-5 kg m^2 (size 3) reflects to ~0.1 kg m^2, the value MuJoCo
  Menagerie's UR5e model uses for every joint (our reference). The wrist motor is smaller;
  half the size-3 value is our estimate.
* ``damping`` 2.0 N m s/rad (size 3) and 0.5 (wrist): the viscous friction of a strain-wave
  gear plus bearing at the output side: our order-of-magnitude estimate (Universal Robots
  publish no friction data), small against kv (1-8% of it), so its exact value matters little. Menagerie's
  200 / 15 N m s/rad is not friction: its position actuators have no kv, so the joint damping
  stands in for the servo's D term. Here the D term is ``kv`` and the damping is the drive's.
* ``frictionloss`` 0.05 N m (size 3) and 0.02 N m (wrist): dry friction left after the drive's
  own friction feed-forward. A UR5's raw Coulomb friction is several N m per joint, but the
  controller compensates most of it; what remains holds each joint anywhere within
  frictionloss / kp of its target, a dead band of ~25 um at the tool here (0.05 / 1030 rad on
  the base joint at 0.49 m reach), well inside the UR5's stated +-0.1 mm repeatability. Larger
  values (0.3 N m was tried) leave 10-20% of a 1 mm step unreached for seconds under MuJoCo's
  soft dry-friction model.
* ``kp``, ``kv``: per joint, kp_j = wn_j^2 I_j and kv_j = 2 zeta wn_j I_j - damping_j, with I_j
  the joint's own diagonal inertia (armature included) at the home pose, a constant per joint
  (no M(q) in the control law), zeta = 0.75 and wn = (30, 42, 60, 70, 70, 70) rad/s
  (:data:`robq_sim.plants.servo_tuning.DEFAULT_WN`), rounded to 3 digits. The three wn of the
  arm joints were chosen by trial so that the measured Cartesian -3 dB bandwidths at home are
  close to the per-axis model's sqrt(a) = 34, 23, 48 rad/s on X, Y, Z (sine tests: 32.7, 24.2,
  42.3 rad/s); raising the elbow further brings Z to 48 rad/s but raises the X -> Z coupling
  (35% peak). ``python scripts/servo_study.py`` prints the measurements. For
  reference, Menagerie's UR5e uses kp = 3500 / 3000 N m/rad (size 3 / wrist).
* ``filter_tau`` 0.005 s = T/2: a step command is 86% realised within one 10 ms period
  (1 - e^-2), so the joint targets move smoothly rather than jumping every period, and the
  filter's corner (200 rad/s) is four times above the fastest target bandwidth (48 rad/s), so
  it costs little phase there.
* ``gravity_compensation`` True: industrial controllers feed the model gravity torque forward;
  without it a PD servo sags by g(q) / kp (~mrad here).

Size (over 500 lines, on purpose): the joint-servo plant and its config, with the source or
reasoning of every default (armature, damping, friction, gains) written beside it; the model
builder, the IK and the tuning harness are in servo_model.py, servo_ik.py, servo_tuning.py.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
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
from robq_sim.plants.arm_model import TCP_SITE
from robq_sim.plants.bandwidth import bandwidth_3db
from robq_sim.plants.config_fields import check_arm_fields, config_flag, config_scalar, config_vector
from robq_sim.plants.servo_ik import IK_SOLVERS, IKResult, make_ik
from robq_sim.plants.servo_model import ServoParams, joint_limits, servo_model
from robq_sim.plants.tool_readouts import ForceSampler, ToolReadouts, joint_velocity
from robq_sim.robots import ROBOT_ARM_KEYS, Robot, get_robot, robot_from_arm

__all__ = [
    "INNER_LOOP",
    "SERVO_ARCHITECTURES",
    "SERVO_ARM_KEYS",
    "ForceSampler",
    "IndustrialServoPlant",
    "ServoConfig",
    "ServoPlant",
    "ServojServoPlant",
    "make_servo_plant",
    "servo_config_from_arm",
    "servo_config_from_scenario_arm",
]

#: ``fn(k, t) -> (3,)`` external force on the tool (N, world frame) for control step k at time t s.
#: The scenario's ``[arm] inner_loop`` value this plant stands for.
INNER_LOOP = "joint-servo"
#: The servo architectures a scenario's ``[arm] servo`` may name (their classes are below).
SERVO_ARCHITECTURES: tuple[str, ...] = ("joint-pd", "industrial", "servoj")

_MM = 1000.0
# A force equal to the limit within round-off counts as saturated.
_SAT_RTOL = 1e-9


def _where(target: Array) -> list[float]:
    """A target (3,) m as an error message shows it."""
    return np.round(target, 6).tolist()  # type: ignore[no-any-return]


@dataclass(frozen=True)
class ServoConfig:
    """Joint-servo arm settings (SI units unless stated; (n,) tuples run base to tool, n the
    robot's joints).

    physics_dt s; control_period s (a whole multiple of physics_dt); kp (n,) N m/rad and
    kv (n,) N m s/rad the joint PD gains (> 0); filter_tau s the command filter's time constant
    (>= 0, 0: none, targets jump every period); armature (n,) kg m^2, damping (n,) N m s/rad,
    frictionloss (n,) N m (>= 0); gravity_compensation; contacts (False: the floor contact
    is disabled, see :mod:`robq_sim.plants.servo_model`); ik_solver "newton" | "mink";
    ik_tol_m m and ik_tol_rad rad the IK convergence tolerances; ik_max_iter; home_qpos (n,) rad;
    setpoint (3,) m (None: the tool at home); tracker_position (3,) m (None: the scene's);
    singular_threshold: start poses and checked targets need the 6x6 tool Jacobian's smallest
    singular value above it; force_bound N (0: no external force allowed);
    check_each_physics_step: True (default) checks torque saturation and joint acceleration
    after every physics step; False only after the period's last one (the physics is the
    same either way).
    servo: the architecture, "joint-pd" | "industrial" | "servoj" (:data:`SERVO_ARCHITECTURES`).
    The industrial architecture's joint_bandwidth_hz Hz (the -3 dB bandwidth of each joint
    position loop), joint_zeta, interpolator_tau s, controller_cycle s, delay_cycles,
    acceleration_feedforward: see :class:`IndustrialServoPlant`.
    robot: a :class:`robq_sim.robots.Robot` (None: the UR5 of the shipped scene). kp, kv,
    armature, damping, frictionloss and home_qpos left None take the robot's defaults (for
    the UR5 the values of the module docstring). The joint velocity and acceleration limits are the robot's
    (:func:`robq_sim.plants.servo_model.joint_limits`). Sources of the defaults: the module
    docstrings and the robot's ``sources``.
    """

    physics_dt: float = 0.001
    control_period: float = 0.01
    kp: tuple[float, ...] = None  # type: ignore[assignment]  # None: the robot's
    kv: tuple[float, ...] = None  # type: ignore[assignment]
    filter_tau: float = 0.005
    armature: tuple[float, ...] = None  # type: ignore[assignment]
    damping: tuple[float, ...] = None  # type: ignore[assignment]
    frictionloss: tuple[float, ...] = None  # type: ignore[assignment]
    gravity_compensation: bool = True
    contacts: bool = False
    ik_solver: str = "newton"
    ik_tol_m: float = 1e-9
    ik_tol_rad: float = 1e-9
    ik_max_iter: int = 50
    home_qpos: tuple[float, ...] = None  # type: ignore[assignment]
    setpoint: tuple[float, float, float] | None = None
    tracker_position: tuple[float, float, float] | None = None
    singular_threshold: float = 0.03
    force_bound: float = 0.0
    check_each_physics_step: bool = True
    servo: str = "joint-pd"
    joint_bandwidth_hz: float = 20.0
    joint_zeta: float = 1.0
    interpolator_tau: float = 0.03
    controller_cycle: float = 0.002
    delay_cycles: int = 1
    acceleration_feedforward: bool = True
    servoj_gain: float = 300.0
    servoj_lookahead: float = 0.1
    robot: Robot | None = None

    def _robot_defaults(self) -> int:
        """The robot (default: the registry's default) and, where not given, its home pose,
        servo gains, armature, damping and friction; returns its number of joints."""
        set_ = object.__setattr__
        if self.robot is None:
            set_(self, "robot", get_robot())
        elif not isinstance(self.robot, Robot):
            raise ConfigError(f"robot: expected a robq_sim.robots.Robot, found {self.robot!r}")
        robot = self.robot
        assert robot is not None
        if self.home_qpos is None:
            set_(self, "home_qpos", tuple(robot.home_q.tolist()))
        if self.kp is None or self.kv is None:
            kp, kv = robot.default_servo_gains()
            set_(self, "kp", kp if self.kp is None else self.kp)
            set_(self, "kv", kv if self.kv is None else self.kv)
        for name in ("armature", "damping", "frictionloss"):
            if getattr(self, name) is None:
                set_(self, name, tuple(getattr(robot, name).tolist()))
        return robot.n_joints

    def _check_architecture(self) -> None:
        """The servo architecture's name and its parameters (industrial, servoj)."""
        set_ = object.__setattr__
        if not isinstance(self.servo, str) or self.servo not in SERVO_ARCHITECTURES:
            raise ConfigError(f"servo: expected one of {list(SERVO_ARCHITECTURES)}, found {self.servo!r}")
        for name in ("joint_bandwidth_hz", "joint_zeta", "interpolator_tau", "controller_cycle"):
            set_(self, name, config_scalar(name, getattr(self, name), positive=True))
        g = config_scalar("servoj_gain", self.servoj_gain, positive=True)
        la = config_scalar("servoj_lookahead", self.servoj_lookahead, positive=True)
        if not (100.0 <= g <= 2000.0 and 0.03 <= la <= 0.2):
            raise ConfigError(
                f"servoj_gain, servoj_lookahead: expected servoj's ranges 100-2000 and 0.03-0.2 s, "
                f"found {g:g} and {la:g} s"
            )
        set_(self, "servoj_gain", g)
        set_(self, "servoj_lookahead", la)

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        n = self._robot_defaults()
        check_arm_fields(self, n)
        for name in ("kp", "kv"):
            set_(self, name, config_vector(name, getattr(self, name), n, positive=True))
        for name in ("armature", "damping", "frictionloss"):
            set_(self, name, config_vector(name, getattr(self, name), n, nonneg=True))
        set_(self, "filter_tau", config_scalar("filter_tau", self.filter_tau, nonnegative=True))
        for name in ("gravity_compensation", "contacts", "check_each_physics_step",
                     "acceleration_feedforward"):
            set_(self, name, config_flag(name, getattr(self, name)))
        self._check_architecture()
        dc = self.delay_cycles
        if isinstance(dc, bool) or not isinstance(dc, int) or dc < 0:
            raise ConfigError(f"delay_cycles: expected a whole number >= 0, found {dc!r}")
        delay = dc * self.controller_cycle
        steps = delay / self.physics_dt
        if abs(steps - round(steps)) > 1e-9 * max(1.0, steps) or delay >= self.control_period:
            raise ConfigError(
                f"delay_cycles: expected a delay (delay_cycles x controller_cycle = {delay:g} s) "
                f"that is a whole number of physics steps ({self.physics_dt:g} s) shorter than "
                f"the control period {self.control_period:g} s, found {dc!r}"
            )
        if not isinstance(self.ik_solver, str) or self.ik_solver not in IK_SOLVERS:
            raise ConfigError(f"ik_solver: expected one of {list(IK_SOLVERS)}, found {self.ik_solver!r}")
        set_(self, "ik_tol_m", config_scalar("ik_tol_m", self.ik_tol_m, positive=True))
        set_(self, "ik_tol_rad", config_scalar("ik_tol_rad", self.ik_tol_rad, positive=True))
        it = self.ik_max_iter
        if isinstance(it, bool) or not isinstance(it, int) or it < 1:
            raise ConfigError(f"ik_max_iter: expected a positive integer, found {self.ik_max_iter!r}")

    @property
    def substeps(self) -> int:
        """Physics steps per control period."""
        return round(self.control_period / self.physics_dt)

    def servo_params(self) -> ServoParams:
        """The model-building subset of the settings."""
        return ServoParams(
            kp=self.kp,
            kv=self.kv,
            filter_tau=self.filter_tau,
            armature=self.armature,
            damping=self.damping,
            frictionloss=self.frictionloss,
            gravity_compensation=self.gravity_compensation,
            contacts=self.contacts,
        )

    def to_dict(self) -> dict[str, Any]:
        """Plain dict of the fields (tuples become lists)."""
        out: dict[str, Any] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, Robot):
                v = v.label
            out[f.name] = list(v) if isinstance(v, tuple) else v
        return out


#: Scenario ``[arm]`` keys of the joint-servo robot -> (ServoConfig field, meaning).
SERVO_ARM_KEYS: dict[str, tuple[str, str]] = {
    "servo_kp": ("kp", "(n,) N m/rad, joint PD stiffness, base to wrist"),
    "servo_kv": ("kv", "(n,) N m s/rad, joint PD damping"),
    "command_filter_tau_s": ("filter_tau", "s, first-order command filter (0: none)"),
    "armature": ("armature", "(n,) kg m^2, reflected rotor inertia"),
    "joint_damping": ("damping", "(n,) N m s/rad, viscous joint friction"),
    "frictionloss": ("frictionloss", "(n,) N m, dry joint friction"),
    "gravity_compensation": ("gravity_compensation", "true | false (default true)"),
    "ik_solver": ("ik_solver", "newton | mink (default newton)"),
    "servo": ("servo", "joint-pd | industrial | servoj (default joint-pd)"),
    "joint_bandwidth_hz": ("joint_bandwidth_hz", "Hz, industrial: joint position loops' -3 dB"),
    "joint_zeta": ("joint_zeta", "industrial: joint loops' damping ratio (default 1)"),
    "interpolator_tau_s": ("interpolator_tau", "s, industrial: the shared interpolator's time constant"),
    "controller_cycle_s": ("controller_cycle", "s, industrial: the robot controller's cycle (0.002)"),
    "delay_cycles": ("delay_cycles", "industrial: transport delay in controller cycles (default 1)"),
    "acceleration_feedforward": ("acceleration_feedforward", "true | false (default true)"),
    "check_each_physics_step": ("check_each_physics_step", "true | false (default true)"),
    "servoj_gain": ("servoj_gain", "servoj: its gain, within 100-2000 (default 300)"),
    "servoj_lookahead_s": ("servoj_lookahead", "s, servoj: its lookahead_time, 0.03-0.2 (default 0.1)"),
}
#: ``[arm]`` keys that only the joint-pd architecture reads.
JOINT_PD_KEYS = frozenset({"servo_kp", "servo_kv", "command_filter_tau_s"})
#: ``[arm]`` keys of the industrial and servoj architectures' joint loops and delay.
INDUSTRIAL_KEYS = frozenset({"joint_bandwidth_hz", "joint_zeta", "controller_cycle_s",
                             "delay_cycles", "acceleration_feedforward"})
#: ``[arm]`` keys by architecture that no other architecture reads.
_OWN_KEYS = {"joint-pd": JOINT_PD_KEYS, "industrial": frozenset({"interpolator_tau_s"}),
             "servoj": frozenset({"servoj_gain", "servoj_lookahead_s"})}
#: Every ``[arm]`` key the joint-servo inner loop reads beyond those it shares with the
#: inverse-dynamics arm -> its meaning: the servo keys and the robot's
#: (:data:`robq_sim.robots.ROBOT_ARM_KEYS`: robot, urdf / mjcf, limits).
JOINT_SERVO_ARM_KEYS: dict[str, str] = {**{k: v[1] for k, v in SERVO_ARM_KEYS.items()},
                                        **ROBOT_ARM_KEYS}
#: ``[arm]`` keys shared with the inverse-dynamics arm -> ServoConfig field.
_SHARED_ARM_KEYS = {
    "physics_dt": "physics_dt",
    "tracker_position_m": "tracker_position",
    "setpoint_m": "setpoint",
    "force_bound_N": "force_bound",
    "home_qpos": "home_qpos",
}


def servo_config_from_arm(arm: Mapping[str, Any], control_period: float,
                          robot: Robot | None = None) -> ServoConfig:
    """The ServoConfig of a scenario's ``[arm]`` table (``control_period`` = the scenario's dt,
    ``robot`` the arm, None: the one its robot keys describe, :func:`robq_sim.robots.
    robot_from_arm`, the UR5 without any): reads :data:`SERVO_ARM_KEYS` and the keys shared
    with the inverse-dynamics arm, ignores the rest (the caller checks for unknown keys).
    ConfigError names the ``[arm]`` key."""
    if robot is None:
        robot = robot_from_arm(arm)
    kw: dict[str, Any] = {"control_period": control_period, "robot": robot}
    names: dict[str, str] = {}
    table = {**_SHARED_ARM_KEYS, **{k: v[0] for k, v in SERVO_ARM_KEYS.items()}}
    for key, field in table.items():
        if key in arm:
            value = arm[key]
            kw[field] = tuple(value) if isinstance(value, list) else value
            names[field] = key
    arch = arm.get("servo", "joint-pd")
    other = set().union(*(k for a, k in _OWN_KEYS.items() if a != arch))
    if arch == "joint-pd":
        other |= INDUSTRIAL_KEYS
    foreign = sorted(set(arm) & other)
    if foreign and arch in SERVO_ARCHITECTURES:
        raise ConfigError(f"[arm]: key(s) {foreign} do not apply to servo = {arch!r}")
    try:
        return ServoConfig(**kw)
    except ConfigError as exc:
        msg = str(exc)
        field = msg.split(":", 1)[0]
        if field in names:
            raise ConfigError(f"[arm].{names[field]}{msg[len(field):]}") from exc
        raise


class ServoPlant(ToolReadouts):
    """The joint-servo arm (the config's robot), joint-pd architecture; one :meth:`step` is
    one control period (drop-in for ArmPlant).

    ``ServoPlant(config=None, scene=None)``: ``scene`` is the scene XML path (default: the
    config's robot's scene, :meth:`robq_sim.robots.Robot.spec`). The plant starts reset to
    x0 = 0.
    Raises ConfigError for a singular home pose or an unreachable setpoint.

    Joint limits (:meth:`_limit_command`, both architectures): the joint command of each
    period (the IK of the Cartesian target) is rate-limited to the joint velocity limit, as a
    robot controller limits a streamed command: a joint whose step from the last command
    exceeds v_max T is moved by v_max T only, and the period is counted for that joint
    (:attr:`velocity_limit_counts`). The limits are the robot's
    (:func:`robq_sim.plants.servo_model.joint_limits`; UR robots have no joint acceleration
    limit of their own, only torque limits, see :mod:`robq_sim.robots.registry`); torques are clipped to the
    effort limits and counted at every physics step, and the physics steps at which a joint's
    acceleration exceeds its figure are counted (:attr:`acceleration_limit_counts`); the
    industrial architecture's interpolator also clamps its acceleration to it.
    """

    inner_loop = INNER_LOOP
    architecture = "joint-pd"
    #: True: a period's physics steps run in one compiled call after a reset's first period
    #: (on the compiled kernel path, :func:`robq_sim.kernels.kernel_path`)
    #: (:meth:`_physics`); False: one Python call per MuJoCo step (the same bits).
    compiled_physics = True

    def __init__(self, config: ServoConfig | None = None, scene: str | Path | None = None):
        if kernel_path() != "compiled":  # a cold cache: the kernels compile in the background
            self.compiled_physics = False  # the same bits, without waiting for the compile
        self.config = config if config is not None else ServoConfig()
        if not isinstance(self.config, ServoConfig):
            raise ConfigError(f"config: expected a ServoConfig, found {type(self.config).__name__}")
        cfg = self.config
        if cfg.servo != self.architecture:
            raise ConfigError(
                f"config.servo: expected {self.architecture!r} for {type(self).__name__}, found "
                f"{cfg.servo!r} (make_servo_plant picks the class)"
            )
        robot = cfg.robot
        assert robot is not None
        #: The arm (joints, limits, sources): :class:`robq_sim.robots.Robot`.
        self.robot = robot
        n = robot.n_joints
        self.model = servo_model(self._model_params(),
                                 Path(scene) if scene is not None else robot, cfg.physics_dt)
        self.data = mujoco.MjData(self.model)
        m, d = self.model, self.data
        if m.nq != n or m.nv != n or m.nu != n:
            raise ConfigError(f"scene: expected nq = nv = nu = {n}, found {m.nq}, {m.nv}, {m.nu}")
        for i, name in enumerate(robot.joint_names):
            jid = m.joint(name).id
            if m.jnt_dofadr[jid] != i or m.actuator_trnid[i, 0] != jid:
                raise ConfigError(f"scene: servo {i} does not drive joint {name} (dof {i})")
        self._site = m.site(TCP_SITE).id
        self._tool_body = m.body(robot.tool_link).id
        self._shoulder_link = robot.shoulder_link
        self._nsub = cfg.substeps
        #: Torque limits (nu,) N m (the URDF effort limits, the servos' forcerange).
        self.torque_limits = m.actuator_forcerange[:, 1].astype(np.float64).copy()
        self._sat_level = self.torque_limits * (1.0 - _SAT_RTOL)
        self._jnt_range = m.jnt_range.copy()
        self._jnt_limited = m.jnt_limited.astype(bool).copy()
        self._jnt_lo, self._jnt_hi = self._jnt_range[:, 0].copy(), self._jnt_range[:, 1].copy()
        lim = joint_limits(robot)
        #: Joint velocity limits (nu,) rad/s and acceleration figures (nu,) rad/s^2 in force
        #: (the robot's, :func:`robq_sim.plants.servo_model.joint_limits`).
        self.velocity_limits = np.array(lim.velocity, dtype=np.float64)
        self.acceleration_limits = np.array(lim.acceleration, dtype=np.float64)
        self.limit_sources = dict(lim.sources)
        self._dq_max = self.velocity_limits * cfg.control_period
        from robq_sim.plants import _mjc, _servo_kernel  # compiled on first use, cached on disk

        self._kernel = _servo_kernel.physics_checks
        self._period_kernel = _servo_kernel.period
        self._step_kernel = _servo_kernel.step_packed
        self._DONE, self._PYTHON = _servo_kernel.DONE, _servo_kernel.PYTHON
        self._SINGULAR = _servo_kernel.SINGULAR
        self._fused: Packed | None = None
        self._fused_cfg: ServoConfig | None = None
        self._last_ik: IKResult | None = None
        self._ik_fused = False  # True: last_ik is the fused step's, still in its buffers
        self._no_ff = np.zeros(0)
        # MuJoCo's mj_step and this plant's model and data as the compiled period takes them
        # (addresses; MuJoCo never moves a model's or a data's memory for their life).
        self._c_step, self._c_m, self._c_d = _mjc.address("mj_step"), m._address, d._address
        self._no_ctrl = np.zeros((0, n))

        self._J = np.zeros((6, m.nv))
        self._force = np.zeros(3)
        self._xfrc_v = d.xfrc_applied[self._tool_body, :3]  # a view: MuJoCo never moves it
        self._init_readouts()
        self._ro_clips = True  # the fused period leaves the clip state
        self._sat = np.zeros(n, dtype=bool)
        self._clip_counts = np.zeros(n, dtype=np.int64)
        self._vel_counts = np.zeros(n, dtype=np.int64)
        self._acc_counts = np.zeros(n, dtype=np.int64)
        self.physics_clip_count = 0
        self._sampler: ForceSampler | None = None
        self._tau = np.zeros(n)
        self._tau_servo = np.zeros(n)
        self._tau_ff = np.zeros(n)
        #: Tool velocity feed-forward (3,) m/s for the next command, or None: the joint
        #: target velocity J(q_target)^-1 [v; 0] enters each servo through its kv (module doc).
        self.velocity_feedforward: Array | None = None
        self._ff_data = mujoco.MjData(m)
        self._J_ff = np.zeros((6, m.nv))

        self._home = np.array(cfg.home_qpos, dtype=np.float64)
        self._stand_at_home(cfg.singular_threshold)  # a fresh MjData: qvel is 0 already
        self._configure()
        self.ik = make_ik(
            cfg.ik_solver,
            m,
            TCP_SITE,
            self._qref,
            tol_m=cfg.ik_tol_m,
            tol_rad=cfg.ik_tol_rad,
            max_iter=cfg.ik_max_iter,
            posture=self._home if n > 6 else None,
        )
        self._place_targets(cfg.setpoint, cfg.tracker_position)
        try:
            self._q_setpoint = self.solve_target(self.setpoint, self._home, "setpoint", InputError)
        except InputError as exc:
            raise ConfigError(str(exc)) from exc
        self._q_target = self._q_setpoint.copy()
        self._dq_prev = np.zeros(n)
        self.last_ik = None
        self.reset(np.zeros((3, 2)))

    # ------------------------------------------------------------------ architecture hooks
    def _model_params(self) -> ServoParams:
        """The servo model's parameters (joint-pd: the config's gains and command filter)."""
        return self.config.servo_params()

    def _configure(self) -> None:
        """Architecture set-up once the model sits at home (joint-pd: nothing)."""

    def _hold_at(self, q: Array) -> None:
        d = self.data
        d.ctrl[:] = q
        d.act[:] = q

    def _period(self, q_t: Array) -> NDArray[np.bool_]:
        """Run the control period's physics toward the joint command ``q_t``; the joints whose
        torque was at its limit (at any physics step, or at the last one without
        ``check_each_physics_step``). joint-pd: ctrl = q_t through MuJoCo's command filter, the
        velocity feed-forward as a joint torque held over the period."""
        m, d = self.model, self.data
        d.ctrl[:] = q_t
        if self.velocity_feedforward is not None:
            self._feedforward(q_t, self.velocity_feedforward)
            d.qfrc_applied[:] = self._tau_ff
        elif self._tau_ff.any():
            self._tau_ff[:] = 0.0
            d.qfrc_applied[:] = 0.0
        sat = np.zeros(m.nu, dtype=bool)
        self._physics(sat, self._no_ctrl)
        return sat

    def _physics(self, sat: NDArray[np.bool_], ctrl_seq: Array) -> None:
        """The period's ``nsub`` physics steps, ``ctrl`` = ``ctrl_seq[i]`` before step i when
        ``ctrl_seq`` has rows (none: ctrl as it is), :meth:`_physics_checks` after each (after
        the last one without ``check_each_physics_step``). After a reset (its first period)
        and without :attr:`compiled_physics` one Python call per MuJoCo step; otherwise one
        compiled call for the period (:func:`robq_sim.plants._servo_kernel.period`): the same
        C calls in the same order, so the same bits (tests/test_compiled_physics.py)."""
        if self._k > 1:
            self._physics_period(sat, ctrl_seq)
            return
        with first_call_notice(f"the servo plant ({'compiled' if self._k else 'first'} period)"):
            self._physics_period(sat, ctrl_seq)  # a cold cache compiles the plant's kernels here

    def _physics_period(self, sat: NDArray[np.bool_], ctrl_seq: Array) -> None:
        m, d = self.model, self.data
        each, nsub = self.config.check_each_physics_step, self._nsub
        if self.compiled_physics and self._k:
            if d._address != self._c_d or m._address != self._c_m:  # a copied plant
                self._c_m, self._c_d = m._address, d._address
            self.physics_clip_count += self._period_kernel(
                self._c_step, self._c_m, self._c_d, nsub, ctrl_seq, d.ctrl, d.actuator_force,
                d.qfrc_actuator, d.qacc, self._sat_level, self.acceleration_limits, sat,
                self._acc_counts, each)
            return
        step, checks, rows = mujoco.mj_step, self._physics_checks, len(ctrl_seq)
        for i in range(nsub):
            if rows:
                d.ctrl[:] = ctrl_seq[i]
            step(m, d)
            if each or i == nsub - 1:
                checks(sat)

    # ------------------------------------------------------------------ kinematics helpers
    def solve_target(
        self, target: Array, q0: Array, what: str, error: type[Exception]
    ) -> Array:
        """IK joint angles (n,) for ``target`` (3,) m, or ``error`` with a one-line reason."""
        d = target - self._shoulder
        reach = math.sqrt(d.dot(d))  # np.linalg.norm of a real vector, to the bit
        if reach > self.robot.reach:
            raise error(
                f"{what}: unreachable: tool target {_where(target)} m is {reach:.4f} m from the "
                f"shoulder, the arm reaches at most {self.robot.reach:.4f} m"
            )
        res = self.ik.solve(target, q0)
        self.last_ik = res
        if not res.converged:
            raise error(
                f"{what}: IK did not converge for tool target {_where(target)} m with the home "
                f"orientation: position residual {res.residual_m * _MM:.3g} mm, orientation "
                f"residual {res.residual_rad:.3g} rad after {res.iterations} iterations"
            )
        lo, hi = self._jnt_lo, self._jnt_hi
        out = self._jnt_limited & ((res.q < lo) | (res.q > hi))
        if out.any():
            j = int(np.argmax(out))
            raise error(
                f"{what}: unreachable: tool target {_where(target)} m needs {self.robot.joint_names[j]} = "
                f"{res.q[j]:.4f} rad, outside its range [{lo[j]:.4f}, {hi[j]:.4f}] rad"
            )
        return res.q

    def _failure_where(self) -> tuple[str, dict[str, Any]]:
        t = self._k * self.config.control_period
        return (f"arm ({self.inner_loop}, {self.architecture}) failed in control step "
                f"k={self._k} (t={t:.4f} s)", {"k": self._k, "time": t})

    def joint_speeds(self, q: ArrayLike, v_tool: ArrayLike) -> Array:
        """The joint velocities (nv,) rad/s that move the tool at ``v_tool`` (3,) m/s with the
        orientation held, at joint angles ``q``: J(q)^-1 [v; 0] (a redundant arm: the
        least-norm solution, :func:`robq_sim.plants.tool_readouts.joint_velocity`)."""
        m, fd, J = self.model, self._ff_data, self._J_ff
        fd.qpos[:] = q
        mujoco.mj_kinematics(m, fd)
        mujoco.mj_comPos(m, fd)
        mujoco.mj_jacSite(m, fd, J[:3], J[3:], self._site)
        twist = np.zeros(6)
        twist[:3] = v_tool
        return joint_velocity(J, twist)

    # ------------------------------------------------------------------ public interface
    def reset(self, x0: ArrayLike) -> None:
        """Place the arm: ``x0`` (3, 2), row j = [deviation mm, velocity mm/s] of axis X, Y, Z.

        The tool goes to setpoint + deviation with the home orientation, qdot = J^-1 [v; 0];
        the joint targets and the drives' state start at that pose. Time, clip and limit
        counters and warnings restart from zero. Raises InputError for an unreachable target
        or a near-singular start pose.
        """
        _, q = self._start_pose(x0)
        d = self.data
        self._q_target[:] = q  # in place: a stacked step's table holds its address
        self._dq_prev[:] = 0.0
        self._tau[:] = d.qfrc_actuator
        self._tau_servo[:] = d.actuator_force
        self._tau_ff[:] = 0.0
        self._vel_counts[:] = 0
        self._acc_counts[:] = 0
        self._reset_counters()
        self._reset_drives(q)

    def _reset_drives(self, q: Array) -> None:
        """Architecture state at the start pose (joint-pd: none beyond MuJoCo's)."""

    def _physics_checks(self, sat: NDArray[np.bool_]) -> None:
        """After a physics step: ``sat`` |= the joints whose servo force or total actuator
        torque is at its limit now (counted into ``physics_clip_count``); joints accelerating
        beyond their figure are counted into :attr:`acceleration_limit_counts`. One compiled
        call (:mod:`robq_sim.plants._servo_kernel`)."""
        d = self.data
        self.physics_clip_count += self._kernel(d.actuator_force, d.qfrc_actuator, d.qacc,
                                                self._sat_level, self.acceleration_limits, sat,
                                                self._acc_counts)

    def _limit_command(self, q_t: Array) -> Array:
        """``q_t`` rate-limited to the joint velocity limits (class docstring); a command
        within them is returned as it is, to the bit."""
        dq = q_t - self._q_target
        over = np.abs(dq) > self._dq_max
        if over.any():
            self._vel_counts += over
            dq = np.clip(dq, -self._dq_max, self._dq_max)
            q_t = self._q_target + dq
        self._dq_prev[:] = dq
        return q_t

    def step(self, u_mm: ArrayLike, force: ArrayLike | None = None) -> None:
        """Advance one control period with command ``u_mm`` (3,) mm (commanded position offset
        from the setpoint). ``force`` (3,) N on the tool for this period overrides the sampler.
        Raises DivergenceError (attributes ``k``, ``time``) when the IK fails for the command
        (unreachable, not converged, out of joint range), on NaN/inf or on physics warnings."""
        u = u_mm
        if not (type(u) is np.ndarray and u.dtype == np.float64 and u.shape == (3,)
                and all(map(math.isfinite, u.tolist()))):  # a finite float64 (3,): as checked
            u = as_vector("u_mm", u_mm, 3)
        self._ro_k = -1  # the state changes: no read-outs until a compiled period leaves them
        self._counts_same = False
        if force is None and self._sampler is None and self._k:
            if self._k > 1:
                if self._fused_step(u):
                    return
            else:
                with first_call_notice("the servo plant (compiled step)"):  # compiled here
                    if self._fused_step(u):  # on a cold cache
                        return
        self._python_step(u, force)

    def step_fused(self, u: Array) -> bool:
        """:meth:`step` of the command ``u`` (3,) mm without a tool force, its period in one
        compiled call (:meth:`_fused_step`; where that call hands the period back, the Python
        step as :meth:`step` takes it); False, having done nothing, where :meth:`step` would
        not try it (a tool force sampler, a reset's first two periods, another architecture,
        the Python physics or IK, a setpoint or feed-forward that is not a C-ordered float64
        (3,) array). ``u`` must be a finite, C-ordered float64 (3,) array: the caller has
        checked it as :meth:`step` does."""
        if self._k < 2 or self._sampler is not None:
            return False
        ff = self.velocity_feedforward
        if ff is None:
            ff = self._no_ff
        elif not _plain3(ff):
            return False
        if not _plain3(self.setpoint):
            return False
        fa = self._fused_args()
        if fa is None:
            return False
        self._ro_k = -1  # as step: no read-outs until the compiled period leaves them
        self._counts_same = False
        if not self._fused_run(u, ff, fa):
            self._python_step(u, None)
        return True

    def _python_step(self, u: Array, force: ArrayLike | None) -> None:
        """:meth:`step`'s period in Python calls (``u`` checked)."""
        target = self.setpoint + u / _MM
        try:
            q_t = self.solve_target(target, self._q_target, "command", InputError)
        except InputError as exc:
            self._raise_divergence(str(exc))
        q_t = self._limit_command(q_t)
        self._q_target[:] = q_t
        if force is not None:
            self._force[:] = self._check_force(force)
        elif self._sampler is not None:
            self._force[:] = self._check_force(self._sampler(self._k, self.time))
        else:
            self._force[:] = 0.0
        d = self.data
        self._xfrc_v[:] = self._force
        sat = self._period(q_t)
        self._sat[:] = sat
        self._clip_counts += sat
        # Forces applied during the last physics step.
        self._tau[:] = d.qfrc_actuator
        self._tau_servo[:] = d.actuator_force
        self._settle()
        self._check_divergence()
        self._k += 1

    def _fused_args(self) -> Packed | None:
        """The arguments of :func:`robq_sim.plants._servo_kernel.step` after ``max_iter``,
        the plant's own buffers and addresses, packed for
        :func:`~robq_sim.plants._servo_kernel.step_packed` (:func:`_pack_step_args`), or None
        where the period cannot run fused: another architecture's period, the Python physics
        or the Python IK (:attr:`compiled_physics`,
        :attr:`robq_sim.plants.servo_ik.NewtonIK.compiled`)."""
        ik: Any = self.ik
        compiled = getattr(ik, "_compiled", None)
        if (type(self)._period is not ServoPlant._period or not self.compiled_physics
                or compiled is None or not getattr(ik, "compiled", False)):
            return None
        m, d = self.model, self.data
        if d._address != self._c_d or m._address != self._c_m:  # a copied plant
            self._c_m, self._c_d = m._address, d._address
            self._fused = None
        if self._fused is None or self._fused_cfg is not self.config:
            from robq_sim.plants import _mjc
            from robq_sim.plants.servo_ik import _STEP_MAX, POSTURE_GAIN

            _, fn, A, work, y, dq, ipiv, ints = compiled
            sfn = np.array([self._c_step, _mjc.address("mj_forward")], dtype=np.int64)
            ro = self._ro
            args = (
                sfn, fn, self._c_m, self._c_d, ik.data._address, ik.site_id, self._site,
                self._nsub, self.config.check_each_physics_step, self._shoulder, self.robot.reach,
                ro.target, ro.q, ik._qpos, ik._xpos, ik._xmat, ik._quat, ik._eo, ik.quat_ref,
                ik._err, ik._J, A, work, y, dq, ipiv, ints, ik._reg, ik._at_q, ik._at, _STEP_MAX,
                ik._posture_v, POSTURE_GAIN, ik._g, ik._Jg,
                self._vel_counts, self._dq_prev, d.ctrl, d.qfrc_applied, self._tau_ff,
                self._xfrc_v, self._force, self._no_ctrl, d.actuator_force, d.qfrc_actuator,
                d.qacc, self._sat, self._acc_counts, self._clip_counts, self._tau,
                self._tau_servo, self._warn_v, self._J, d.qvel, self._xpos_v, self._xmat_v,
                d.qpos, ro.pos, ro.states, ro.quat, ro.work, ro.dist, ro.res,
                self._ff_data._address, self._ff_data.qpos, self._J_ff, np.zeros(6),
                np.zeros(m.nv), np.asarray(self.config.kv, dtype=np.float64), self.torque_limits)
            self._fused = _pack_step_args(args)
            self._fused_cfg = self.config
        return self._fused

    def _fused_step(self, u: Array) -> bool:
        """:meth:`step` for a period without a tool force in one compiled call
        (:func:`robq_sim.plants._servo_kernel.step`: the same C and BLAS calls and float64
        operations in the same order as the Python step, so the same bits,
        tests/test_fused_period.py), its read-outs kept for :meth:`axis_states`,
        :meth:`tool_position`, :meth:`tool_quat` and the tracker's distance. False (nothing
        done) where it cannot run, or where the Python step must take the period to raise
        its error (the target out of reach, the IK not converged, a joint out of range)."""
        ff = self.velocity_feedforward
        if ff is None:
            ff = self._no_ff
        elif not _plain3(ff):
            return False  # the Python step takes it as it comes
        if not (u.flags.c_contiguous and _plain3(self.setpoint)):  # u: a float64 (3,) (step)
            return False
        fa = self._fused_args()
        if fa is None:
            return False
        return self._fused_run(u, ff, fa)

    def _fused_run(self, u: Array, ff: Array, fa: Packed) -> bool:
        """The period of :meth:`_fused_step` once its conditions hold (``ff`` the velocity
        feed-forward, empty for none; ``fa`` :meth:`_fused_args`); False where the kernel
        handed it back before any physics (the Python step must take it)."""
        ik: Any = self.ik  # a NewtonIK with its compiled solve (_fused_args)
        tracker = self._tracker_at if self._tracker_at is not None else self.tracker_position
        code = self._step_kernel(
            u, self.setpoint, tracker, self._q_target, self._warn_counts, self._jnt_limited,
            self._jnt_lo, self._jnt_hi, self._dq_max, self._sat_level, self.acceleration_limits,
            ik.tol_m, ik.tol_rad, ik.max_iter, ff, self._warn_v, fa[0], fa[1], fa[2], fa[3])
        if code == self._PYTHON:
            return False
        self._fused_done(code, tracker)
        return True

    def _fused_done(self, code: int, tracker: Array) -> None:
        """:meth:`_fused_run` after its kernel returned ``code`` (not PYTHON)."""
        self._ik_fused = True  # last_ik: the kernel's solution, built when asked for
        if code == self._SINGULAR:  # where numpy's solve of the feed-forward raises
            raise np.linalg.LinAlgError("Singular matrix")
        res = self._ro.res
        clips = int(res[1])
        if clips:
            self.physics_clip_count += clips
        self._counts_same = not res[2]
        if code != self._DONE:
            self._check_divergence()
        self._k += 1
        self._ro_k = self._k
        self._ro_sp = self.setpoint.tobytes()
        self._ro_tracker = tracker

    def stacked_table(self) -> tuple[Any, ...] | None:
        """The stacked period's call (:func:`robq_sim.plants._servo_kernel.stacked_period`)
        and its tables (addresses, shapes, ints, floats) with the arrays they address, for
        the plant as it is now; None where :meth:`step_fused` would not run its period as
        that one call now (a tool force sampler, a reset's first two periods, a velocity
        feed-forward, another architecture, the Python physics or IK).

        Returns
        -------
        tuple or None
            (the kernel, addresses, shapes, ints, floats, the arrays held).
        """
        if self._k < 2 or self._sampler is not None or self.velocity_feedforward is not None:
            return None
        sp = self.setpoint
        fa = self._fused_args() if _plain3(sp) else None
        if fa is None:
            return None
        from robq_sim.plants import _servo_kernel as K

        ik: Any = self.ik
        tracker = self._tracker_at if self._tracker_at is not None else self.tracker_position
        extra = (sp, tracker, self._q_target, self._jnt_limited, self._jnt_lo, self._jnt_hi,
                 self._dq_max, self._sat_level, self.acceleration_limits, self._no_ff, np.zeros(3))
        if not (_plain3(tracker) and all(
                type(a) is np.ndarray and a.ndim == 1 and a.flags.c_contiguous
                and a.dtype == (np.bool_ if a is self._jnt_limited else np.float64) for a in extra)):
            return None
        held = (*fa.arrays.values(), *extra)
        ptr = np.array([a.ctypes.data for a in held], dtype=np.int64)
        shape = np.array([(a.shape[0], a.shape[1] if a.ndim == 2 else 0) for a in held],
                         dtype=np.int64).reshape(len(held), 2)
        ival = np.concatenate([fa.ival, np.array([int(ik.max_iter)], dtype=np.int64)])
        fval = np.concatenate([fa.fval, np.array([float(ik.tol_m), float(ik.tol_rad)])])
        return K.stacked_period, ptr, shape, ival, fval, held

    def stacked_done(self, code: int, u: Array) -> None:
        """:meth:`step_fused` after :func:`~robq_sim.plants._servo_kernel.stacked_period`
        returned ``code`` (not REFUSED) for the command ``u`` (3,) mm: what it does after
        its kernel (PYTHON: the Python step takes the period).

        Raises
        ------
        DivergenceError
            Where the period diverged or the target is out of reach (as :meth:`step`).
        """
        self._ro_k = -1  # as step_fused leaves them until the period is done
        self._counts_same = False
        if code == self._PYTHON:
            self._python_step(u, None)
            return
        tracker = self._tracker_at if self._tracker_at is not None else self.tracker_position
        from robq_sim.plants import _servo_kernel as K

        self._fused_done(K.DONE if code == K.QUIET else code, tracker)

    def stacked_failed(self, exc: BaseException) -> None:
        """:meth:`step_fused` where :func:`~robq_sim.plants._servo_kernel.stacked_period`
        raised ``exc``: the plant left as :meth:`_fused_run` leaves it (the caller raises
        ``exc`` after)."""
        self._ro_k = -1
        self._counts_same = False

    @property
    def last_ik(self) -> IKResult | None:
        """The IK of the last command (None before the first): its joint angles (n,) rad,
        iterations, position residual m, orientation residual rad and verdict."""
        if self._ik_fused:  # the fused step's solution, in its buffers until the next step
            ik: Any = self.ik  # the NewtonIK the fused step ran
            ro, at = self._ro, ik._at
            self._last_ik = IKResult(ro.q.copy(), int(ro.res[0]), float(at[2]), float(at[3]),
                                     True)
            self._ik_fused = False
        return self._last_ik

    @last_ik.setter
    def last_ik(self, value: IKResult | None) -> None:
        self._last_ik = value
        self._ik_fused = False

    def _feedforward(self, q_t: Array, v_tool: Array) -> None:
        """kv (J(q_t)^-1 [v_tool; 0]) (n,) N m into ``_tau_ff``, each joint's share clipped to
        its effort limit: the servo's D term on the target velocity, no M(q)."""
        qd_t = self.joint_speeds(q_t, v_tool)
        lim = self.torque_limits
        np.clip(np.asarray(self.config.kv) * qd_t, -lim, lim, out=self._tau_ff)

    # ------------------------------------------------------------------ the inner-loop face
    def start_motion(self, velocity: Array, acceleration: Array) -> None:
        """A moving reference starts (the run's reset): the servos take the reference's
        velocity with each command (:meth:`step_along`), nothing before it."""

    def step_along(self, u_mm: Array, position: Array, velocity: Array, acceleration: Array) -> None:
        """One period along a moving reference: the Cartesian target r(k+1) + u (``position``
        = r(k+1) m) and the joint target velocity J^-1 [r'(k+1); 0] (``velocity`` m/s) as the
        velocity feed-forward; no acceleration feed-forward."""
        self.setpoint = position.copy()
        self.velocity_feedforward = velocity
        self.step(u_mm)

    def extras_into(self, out: dict[str, Any], moving: bool) -> None:
        """The servo's table columns: joint targets, servo torques, and with a moving
        reference the feed-forward torques."""
        out["joint_target"] = self.joint_targets  # rad, IK of the last command
        out["servo_torque"] = self.servo_torques  # N m, PD servo (after its clamp)
        if moving:
            out["feedforward_torque"] = self.feedforward_torques  # N m, kv J^-1 r'

    def stacked_extras(self) -> dict[str, Array]:
        """The arrays :meth:`extras_into` copies without a moving reference, by key in its
        order (the buffers themselves, never rebound)."""
        return {"joint_target": self._q_target, "servo_torque": self._tau_servo}

    def limit_counts(self) -> dict[str, Any]:
        """Per joint since reset: torque clips (control periods; and the (joint, physics
        step) total), velocity-limited periods, physics steps over the acceleration figure,
        and the limits in force with their sources."""
        return {
            "joints": list(self.robot.joint_names),
            "torque_clip_periods": self._clip_counts.tolist(),
            "torque_clip_physics_steps": int(self.physics_clip_count),
            "velocity_limited_periods": self._vel_counts.tolist(),
            "acceleration_over_physics_steps": self._acc_counts.tolist(),
            "velocity_limit_rad_s": self.velocity_limits.tolist(),
            "acceleration_limit_rad_s2": self.acceleration_limits.tolist(),
            "policy": "joint command rate-limited to the velocity limit and counted; torque "
                      "clipped and counted at every physics step; acceleration counted"
                      + (" and clamped in the interpolator" if self.architecture == "industrial" else ""),
            "sources": dict(self.limit_sources),
        }

    # ------------------------------------------------------------------ joint loops
    def joint_loop_step(self, reference: ArrayLike) -> None:
        """One physics step with the joint position loops tracking ``reference`` (nu,) rad
        directly (no IK, no interpolation, no feed-forward): the small-signal joint
        experiment of :func:`robq_sim.identify.joints.joint_bandwidths`."""
        m, d = self.model, self.data
        r = as_vector("reference", reference, m.nu)
        self._ro_k = -1
        d.ctrl[:] = r
        if m.na:
            d.act[:] = r
        d.qfrc_applied[:] = 0.0
        mujoco.mj_step(m, d)

    def joint_inertia(self) -> Array:
        """The diagonal of the joint-space inertia (nv,) kg m^2 (armature included) now."""
        M = np.zeros((self.model.nv, self.model.nv))
        fd = self._ff_data
        fd.qpos[:] = self.data.qpos
        mujoco.mj_forward(self.model, fd)
        mujoco.mj_fullM(self.model, fd, M)
        return np.diag(M).copy()

    def design_bandwidths_hz(self) -> Array:
        """Per joint, the -3 dB bandwidth (Hz) of its position loop alone at the current pose:
        kp / (I s^2 + (kv + c) s + kp), I the joint's own inertia, c its viscous damping."""
        m = self.model
        inertia = self.joint_inertia()
        kp = m.actuator_gainprm[:, 0]
        kv = -m.actuator_biasprm[:, 2] + m.dof_damping
        return np.array([bandwidth_3db(kp[j] / inertia[j], kv[j] / inertia[j]) / (2.0 * math.pi)
                         for j in range(m.nu)])

    def describe(self) -> dict[str, Any]:
        """The architecture, its parameters and where each comes from."""
        m = self.model
        return {
            "servo": self.architecture,
            "kp_N_m_rad": m.actuator_gainprm[:, 0].tolist(),
            "kv_N_m_s_rad": (-m.actuator_biasprm[:, 2]).tolist(),
            "command_filter_tau_s": self.config.filter_tau,
            "armature_kg_m2": m.dof_armature.tolist(),
            "damping_N_m_s_rad": m.dof_damping.tolist(),
            "frictionloss_N_m": m.dof_frictionloss.tolist(),
            "sources": {
                "kp, kv": self._gain_source(),
                "command_filter_tau_s": "T/2: a step command 86% realised within one period",
                **self._robot_sources(),
            },
        }

    def _gain_source(self) -> str:
        """Where the joint-pd gains come from: the robot's rule (or stored UR5 gains) or the
        scenario."""
        cfg, robot = self.config, self.robot
        if (cfg.kp, cfg.kv) != robot.default_servo_gains():
            return "the scenario's [arm] servo_kp / servo_kv"
        wn = ", ".join(f"{w:g}" for w in robot.servo_wn)
        return (f"kp = wn^2 I, kv = 2 zeta wn I - c at home, wn = ({wn}) rad/s, zeta 0.75, "
                f"rounded to 3 digits: wn tuned on the UR5 so its Cartesian bandwidths at home are "
                f"close to the paper's sqrt(a) (a tuning target, not a datasheet value)")

    def _robot_sources(self) -> dict[str, str]:
        """The robot and the sources of its drive parameters and effort limits."""
        src = self.robot.sources
        return {"robot": self.robot.label,
                "armature, damping, frictionloss": src["armature, damping, frictionloss"],
                "effort limits": src["effort_limits"]}

    # ------------------------------------------------------------------ read-outs
    @property
    def joint_targets(self) -> Array:
        """Joint targets (n,) rad from the IK of the last command (before the filter)."""
        return self._q_target.copy()

    @property
    def filtered_targets(self) -> Array:
        """The command filter's output (n,) rad now: what the PD servos track."""
        return self.data.act.copy()

    @property
    def servo_torques(self) -> Array:
        """PD servo torques (n,) N m at the last physics step (after the forcerange clamp)."""
        return self._tau_servo.copy()

    @property
    def feedforward_torques(self) -> Array:
        """Velocity feed-forward torques (n,) N m held over the last period (0 without one)."""
        return self._tau_ff.copy()

    @property
    def torques(self) -> Array:
        """Joint torques (n,) N m from the drives at the last physics step: servo plus gravity
        compensation, after the effort-limit clamp."""
        return self._tau.copy()

    @property
    def saturated(self) -> NDArray[np.bool_]:
        """Flags (n,): joint j's torque was at its limit in the last period (at any physics
        step; at its last physics step without ``check_each_physics_step``)."""
        return self._sat.copy()

    @property
    def velocity_limit_counts(self) -> NDArray[np.int64]:
        """Per joint (nu,): control periods since reset whose command was rate-limited."""
        return self._vel_counts.copy()

    @property
    def acceleration_limit_counts(self) -> NDArray[np.int64]:
        """Per joint (nu,): physics steps since reset with |q''| above the acceleration figure."""
        return self._acc_counts.copy()


def _pack_step_args(args: tuple) -> Packed:
    """:func:`robq_sim.plants._servo_kernel.step`'s arguments after ``max_iter`` as
    :func:`~robq_sim.plants._servo_kernel.step_packed` takes them
    (:func:`robq_sim.plants._packing.pack`)."""
    from robq_sim.plants import _servo_kernel as K

    return pack(K.step, 15, args, K.PACKED_ARRAYS, K.PACKED_INTS, K.PACKED_FLOATS)


def _plain3(v: Any) -> bool:
    """``v`` a C-ordered float64 (3,) array: what the compiled step takes (anything else goes
    the Python way, so that no new machine code is compiled for it)."""
    return type(v) is np.ndarray and v.dtype == np.float64 and v.shape == (3,) and v.flags.c_contiguous


def _bandwidth_ratio(zeta: float) -> float:
    """-3 dB bandwidth / wn of wn^2 / (s^2 + 2 zeta wn s + wn^2)."""
    return bandwidth_3db(1.0, 2.0 * zeta)


class IndustrialServoPlant(ServoPlant):
    """The industrial architecture: what a robot controller does between a Cartesian
    correction and the motors.

    Every control period T the IK of the Cartesian target gives the joint command q_t (rate-
    limited as in :class:`ServoPlant`). The controller then, at every physics step h (its
    servo rate):

    1. **transport delay**: q_t takes effect ``delay_cycles`` controller cycles after it was
       sent (``controller_cycle`` s each);
    2. **interpolator** (one, shared by every joint): a critically damped second-order filter
       of time constant ``interpolator_tau``, r'' = (c - r) / tau^2 - 2 r' / tau, which turns
       the staircase of commands c into a smooth joint reference (r, r', r'') with |r''|
       clamped to the acceleration figure; along a moving reference, c = q_t + 2 tau q'_t
       (q'_t = J^-1 [v; 0]), so that a ramp passes it without lag (as servoj's lookahead
       projects the target forward with its velocity);
    3. **joint position loops**, stiff and of matched bandwidth: tau_j = kp_j (r - q) +
       kv_j (r' - q') + I_j r'' (velocity and acceleration feed-forward; I_j the joint's own
       inertia at home), plus gravity compensation, limited to the effort limits. kp_j =
       wn^2 I_j, kv_j = 2 zeta wn I_j - c_j with wn = 2 pi f / g(zeta), g(zeta) the -3 dB
       bandwidth of the unit second-order loop: each joint's loop alone has the -3 dB
       bandwidth ``joint_bandwidth_hz`` f (the same for every joint).

    The loop is a MuJoCo ``position`` actuator (kp, kv; kv implicit in the integrator) whose
    ctrl carries the feed-forward: ctrl = r + (kv r' + I r'') / kp.

    Defaults and their sources
    --------------------------
    * ``joint_bandwidth_hz`` 20 Hz: the middle of the 15-25 Hz the project's design brief
      states for industrial joint position loops (robot makers publish no servo bandwidths;
      an assumption, varied in ``scripts/robot_table.py``); -3 dB as defined for servo loops
      (output amplitude 70.7% of the input).
    * ``joint_zeta`` 1.0: a position loop tuned without overshoot (our choice).
    * ``interpolator_tau`` 0.03 s: the shortest ``lookahead_time`` UR's servoj accepts
      (URScript manual: lookahead_time 0.03-0.2 s, default 0.1, "smoothens the trajectory");
      it also puts the Cartesian bandwidth 1/tau = 33 rad/s near the paper's sqrt(a).
    * ``controller_cycle`` 0.002 s: the e-Series controller's 500 Hz cycle (UR article
      "ServoJ command": t = 0.002 s for e-Series, 0.008 s for CB3); ``delay_cycles`` 1.
    * armature, damping, friction, effort limits: as the joint-pd robot (servo.py's module
      docstring); for comparison Menagerie's UR5e position actuators use kp = 3500 / 3000
      N m/rad (size 3 / size 1) with joint damping 200 / 15 N m s/rad standing in for kv.
    """

    architecture = "industrial"

    def _filter(self) -> tuple[float, float]:
        """The interpolator r'' = kf (c - r) - bf r': (kf 1/s^2, bf 1/s) = (1/tau^2, 2/tau)."""
        tau = self.config.interpolator_tau
        return 1.0 / tau**2, 2.0 / tau

    def _model_params(self) -> ServoParams:
        # Placeholder gains (the home inertia is needed first: _configure sets them).
        p = self.config.servo_params()
        n = len(p.kp)
        return ServoParams(kp=(1.0,) * n, kv=(1.0,) * n, filter_tau=0.0, armature=p.armature,
                           damping=p.damping, frictionloss=p.frictionloss,
                           gravity_compensation=p.gravity_compensation, contacts=p.contacts)

    def _configure(self) -> None:
        cfg, m = self.config, self.model
        M = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, self.data, M)
        self._inertia = np.diag(M).copy()
        wn = 2.0 * math.pi * cfg.joint_bandwidth_hz / _bandwidth_ratio(cfg.joint_zeta)
        kp = wn * wn * self._inertia
        kv = 2.0 * cfg.joint_zeta * wn * self._inertia - m.dof_damping
        if np.any(kv <= 0):
            raise ConfigError(
                f"joint_bandwidth_hz: expected loops whose D gain exceeds the joint damping, "
                f"found kv {kv.tolist()} at {cfg.joint_bandwidth_hz:g} Hz"
            )
        m.actuator_gainprm[:, 0] = kp
        m.actuator_biasprm[:, 1] = -kp
        m.actuator_biasprm[:, 2] = -kv
        self._kp, self._kv = kp, kv
        self._delay_steps = round(cfg.delay_cycles * cfg.controller_cycle / cfg.physics_dt)
        h = cfg.physics_dt
        kf, bf = self._kf, self._bf = self._filter()
        from scipy.linalg import expm

        Ac = np.array([[0.0, 1.0, 0.0], [-kf, -bf, kf], [0.0, 0.0, 0.0]])
        E = expm(Ac * h)
        self._Ad, self._Bd = E[:2, :2].copy(), E[:2, 2].copy()
        # z_i = G_i z_0 + Hold_i c_old + Hnew_i c_new at the start of physics step i (i = 0..nsub),
        # the command switching from c_old to c_new at step delay_steps.
        nsub, dl = self._nsub, self._delay_steps
        G = np.empty((nsub + 1, 2, 2))
        Ho, Hn = np.zeros((nsub + 1, 2)), np.zeros((nsub + 1, 2))
        G[0] = np.eye(2)
        for i in range(nsub):
            G[i + 1] = self._Ad @ G[i]
            Ho[i + 1] = self._Ad @ Ho[i] + (self._Bd if i < dl else 0.0)
            Hn[i + 1] = self._Ad @ Hn[i] + (self._Bd if i >= dl else 0.0)
        self._after = np.arange(nsub) >= dl
        # r'' at step i = kf (c_i - r_i) - bf r'_i, c_i the old or the new command.
        after = self._after.astype(float)
        acc = np.zeros((nsub, 4))
        acc[:, 0] = -kf * G[:-1, 0, 0] - bf * G[:-1, 1, 0]
        acc[:, 1] = -kf * G[:-1, 0, 1] - bf * G[:-1, 1, 1]
        acc[:, 2] = kf * (1.0 - after - Ho[:-1, 0]) - bf * Ho[:-1, 1]
        acc[:, 3] = kf * (after - Hn[:-1, 0]) - bf * Hn[:-1, 1]
        self._coef = np.vstack([
            np.column_stack([G[:, 0, 0], G[:, 0, 1], Ho[:, 0], Hn[:, 0]]),
            np.column_stack([G[:, 1, 0], G[:, 1, 1], Ho[:, 1], Hn[:, 1]]),
            acc,
        ])
        self._z = np.zeros((4, m.nu))
        n = m.nu
        self._r = np.zeros(n)   # interpolator position rad
        self._rd = np.zeros(n)  # velocity rad/s
        self._rdd = np.zeros(n)  # acceleration rad/s^2 (of the last physics step)
        self._c = np.zeros(n)   # the interpolator's input (the delayed command)
        self._interp_clamps = np.zeros(n, dtype=np.int64)

    def _hold_at(self, q: Array) -> None:
        self.data.ctrl[:] = q

    def _reset_drives(self, q: Array) -> None:
        self._r[:] = q
        self._rd[:] = self.data.qvel
        self._rdd[:] = 0.0
        self._c[:] = q
        self._interp_clamps[:] = 0

    def _period(self, q_t: Array) -> NDArray[np.bool_]:
        m, cfg = self.model, self.config
        c_new = q_t
        if self.velocity_feedforward is not None:  # the lead that passes a ramp without lag
            c_new = q_t + (self._bf / self._kf) * self.joint_speeds(q_t, self.velocity_feedforward)
        r, rd, c_old = self._r, self._rd, self._c
        # The interpolator over the period from its state and the two inputs (the old
        # command before the delay, the new one after): exact ZOH, one product for all of
        # it, rows [r (nsub + 1); r' (nsub + 1); r'' (nsub)] = coefficients @ [r; r'; c_old; c_new].
        z = self._z
        z[0], z[1], z[2], z[3] = r, rd, c_old, c_new
        traj = self._coef @ z
        ns = self._nsub
        rs, rds, rdds = traj[:ns + 1], traj[ns + 1:2 * ns + 2], traj[2 * ns + 2:]
        amax = self.acceleration_limits
        if np.any(np.abs(rdds) > amax):
            cs = np.where(self._after[:, None], c_new, c_old)
            rs, rds, rdds = self._clamped(cs, amax)
        ctrl = rs[:-1] + (self._kv * rds[:-1]) / self._kp
        if cfg.acceleration_feedforward:
            ctrl += (self._inertia * rdds) / self._kp
        sat = np.zeros(m.nu, dtype=bool)
        self._physics(sat, ctrl)
        r[:] = rs[-1]
        rd[:] = rds[-1]
        c_old[:] = c_new
        self._rdd[:] = rdds[-1]
        return sat

    def _clamped(self, cs: Array, amax: Array) -> tuple[Array, Array, Array]:
        """The period's interpolator step by step with |r''| clamped to ``amax`` (the
        trajectory generator's limit; counted per joint and physics step)."""
        kf, bf, h = self._kf, self._bf, self.config.physics_dt
        a00, a01, a10, a11 = self._Ad.ravel().tolist()
        b0, b1 = self._Bd.tolist()
        nsub, n = cs.shape
        rs, rds, rdds = np.empty((nsub + 1, n)), np.empty((nsub + 1, n)), np.empty((nsub, n))
        rs[0], rds[0] = self._r, self._rd
        for i in range(nsub):
            r, rd, c = rs[i], rds[i], cs[i]
            rdd = kf * (c - r) - bf * rd
            over = np.abs(rdd) > amax
            if over.any():
                self._interp_clamps += over
                rdd = np.clip(rdd, -amax, amax)
                rs[i + 1] = r + h * rd + (0.5 * h * h) * rdd
                rds[i + 1] = rd + h * rdd
            else:
                rs[i + 1] = a00 * r + a01 * rd + b0 * c
                rds[i + 1] = a10 * r + a11 * rd + b1 * c
            rdds[i] = rdd
        return rs, rds, rdds

    def joint_loop_step(self, reference: ArrayLike) -> None:
        m, d = self.model, self.data
        d.ctrl[:] = as_vector("reference", reference, m.nu)
        self._ro_k = -1
        mujoco.mj_step(m, d)

    @property
    def filtered_targets(self) -> Array:
        """The interpolator's output (n,) rad now: what the joint loops track."""
        return self._r.copy()

    @property
    def interpolator_clamps(self) -> NDArray[np.int64]:
        """Per joint: physics steps whose interpolator acceleration was clamped."""
        return self._interp_clamps.copy()

    def limit_counts(self) -> dict[str, Any]:
        out = super().limit_counts()
        out["interpolator_acceleration_clamped_steps"] = self._interp_clamps.tolist()
        return out

    def describe(self) -> dict[str, Any]:
        cfg, m = self.config, self.model
        return {
            "servo": self.architecture,
            "joint_bandwidth_hz": cfg.joint_bandwidth_hz,
            "joint_zeta": cfg.joint_zeta,
            "kp_N_m_rad": self._kp.tolist(),
            "kv_N_m_s_rad": self._kv.tolist(),
            "inertia_home_kg_m2": self._inertia.tolist(),
            "interpolator_tau_s": cfg.interpolator_tau,
            "controller_cycle_s": cfg.controller_cycle,
            "delay_cycles": cfg.delay_cycles,
            "delay_s": self._delay_steps * cfg.physics_dt,
            "acceleration_feedforward": cfg.acceleration_feedforward,
            "armature_kg_m2": m.dof_armature.tolist(),
            "damping_N_m_s_rad": m.dof_damping.tolist(),
            "frictionloss_N_m": m.dof_frictionloss.tolist(),
            "sources": {
                "joint_bandwidth_hz": "assumption: the middle of the 15-25 Hz of industrial "
                                      "joint position loops (no robot maker publishes it)",
                "joint_zeta": "our choice: a position loop without overshoot",
                "kp, kv": "kp = wn^2 I, kv = 2 zeta wn I - c, wn = 2 pi f / g(zeta): each loop "
                          "alone has the -3 dB bandwidth f",
                "interpolator_tau_s": "URScript servoj lookahead_time range 0.03-0.2 s (its "
                                      "shortest); UR article 'ServoJ command'",
                "controller_cycle_s": "UR e-Series 500 Hz (servoj t = 0.002 s; CB3 0.008 s), "
                                      "UR article 'ServoJ command'",
                "delay_cycles": "one controller cycle of transport delay (configurable)",
                **self._robot_sources(),
            },
        }


class ServojServoPlant(IndustrialServoPlant):
    """UR's ``servoj`` as the interpolator of the industrial architecture: the same transport
    delay and joint position loops with feed-forward, the trajectory from the streamed joint
    target q_t by servoj's law as UR describes it (UR article "ServoJ command": "the gain
    parameter works the same way as the P-term of a PID controller ... lookahead_time is used
    to project the current position forward in time with the current velocity"):

        r'' = gain (c - (r + lookahead r')),  i.e. kf = gain, bf = gain x lookahead,

    a second-order reference of natural frequency sqrt(gain) and damping ratio
    lookahead sqrt(gain) / 2; along a moving reference c = q_t + lookahead q'_t.
    Defaults: servoj's own, ``servoj_gain`` 300 (range 100-2000) and ``servoj_lookahead``
    0.1 s (range 0.03-0.2 s) (URScript manual; UR article "ServoJ command"). UR does not
    publish the law itself: this reading of the two sentences is ours.
    """

    architecture = "servoj"

    def _filter(self) -> tuple[float, float]:
        g, la = self.config.servoj_gain, self.config.servoj_lookahead
        return g, g * la

    def describe(self) -> dict[str, Any]:
        out = super().describe()
        out.pop("interpolator_tau_s")
        out["sources"].pop("interpolator_tau_s")
        out["servoj_gain"] = self.config.servoj_gain
        out["servoj_lookahead_s"] = self.config.servoj_lookahead
        out["sources"]["servoj_gain, servoj_lookahead_s"] = (
            "URScript servoj defaults gain 300 (range 100-2000), lookahead_time 0.1 s (range "
            "0.03-0.2 s); the law r'' = gain (c - r - lookahead r') is our reading of UR's "
            "article 'ServoJ command'")
        return out


#: Servo architecture (``[arm] servo``) -> plant class.
SERVO_PLANTS: dict[str, type[ServoPlant]] = {
    "joint-pd": ServoPlant,
    "industrial": IndustrialServoPlant,
    "servoj": ServojServoPlant,
}


def make_servo_plant(config: ServoConfig, scene: str | Path | None = None) -> ServoPlant:
    """The servo plant of ``config.servo`` (:data:`SERVO_PLANTS`).

    Parameters
    ----------
    config : ServoConfig
        The robot's settings; ``config.servo`` picks the class.
    scene : str or Path, optional
        The scene XML (default: the scene of ``config.robot``).

    Returns
    -------
    ServoPlant
        A :class:`ServoPlant`, :class:`IndustrialServoPlant` or :class:`ServojServoPlant`.

    Raises
    ------
    ConfigError
        ``config`` not a ServoConfig, or what the plant's construction raises.
    """
    if not isinstance(config, ServoConfig):
        raise ConfigError(f"config: expected a ServoConfig, found {type(config).__name__}")
    return SERVO_PLANTS[config.servo](config, scene)


def servo_config_from_scenario_arm(arm: Mapping[str, Any], control_period: float,
                                   a: tuple[float, ...], b: tuple[float, ...]) -> ServoConfig:
    """:func:`servo_config_from_arm` in the inner-loop registry's signature.

    Parameters
    ----------
    arm : Mapping
        The scenario's ``[arm]`` table.
    control_period : float
        The scenario's dt, s.
    a, b : tuple of float
        The axes' gains: the loops' model only, the servo robot does not read them.

    Returns
    -------
    ServoConfig

    Raises
    ------
    ConfigError
        A bad ``[arm]`` value, naming its key.
    """
    return servo_config_from_arm(arm, control_period)  # the robot from the robot keys
