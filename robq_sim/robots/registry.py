"""The registered arms (``[arm] robot = "NAME"``): :data:`ROBOTS`, :func:`get_robot`.

Every arm is an example-robot-data URDF (found from the installed package, its cmeel
prefix ``share/example-robot-data/robots/``), built in memory by
:func:`robq_sim.robots.urdf.scene_spec`; "ur5" with the URDF's inertias is the shipped
``models/ur5_scene.xml`` that every UR5 table of the project was made on (the same URDF
through the same MuJoCo compiler, written once by ``scripts/build_arm_model.py``).

Sources of the figures (also in each robot's ``sources`` and :meth:`Robot.describe`):

* position, velocity and effort limits: the URDF's ``<limit>``, except the UR3's effort,
  where example-robot-data's ur3_robot.urdf carries the UR10's 330 / 150 / 54 N m:
  Universal Robots, "Max. joint torques" (support article; the figures the ROS 2
  driver's Universal_Robots_ROS2_Description config/ur3e/joint_limits.yaml cites):
  56, 56, 28, 12, 12, 12 N m;
* acceleration: Franka Emika's published limits for the Panda ("Robot and interface
  specifications", frankaemika.github.io/docs/control_parameters.html: 15, 7.5, 10,
  12.5, 15, 20, 20 rad/s^2). Universal Robots publish no joint acceleration limit (their
  MoveIt configuration, Universal_Robots_ROS2_Driver ur_moveit_config/config/
  joint_limits.yaml: "the robot does not inherently have any limits on joint accelerations
  (only on torques)"); the figure a streamed joint command may ask is taken from UR's
  client library, whose external-control script streams ``speedj(qd, 40.0, steptime)``
  (Universal_Robots_Client_Library, resources/external_control.urscript): 40 rad/s^2 on
  every joint of every UR arm (:data:`UR_ACCELERATION_LIMIT`). Unitree publish none for
  the Z1, so its figure is derived: the joint's effort limit over its own inertia at the
  home pose, armature included, effort_j / (M_jj(q_home) + armature_j), rounded down to 2
  significant digits: the largest acceleration the drive can give that joint alone from
  rest (no gravity load); a user's URDF or MJCF without the key gets the same;
* inertias: the URDF's, with the known UR5 wrist error replaced
  (:data:`robq_sim.robots.inertia.UR5_WRIST_FIXES`) when ``inertias = "corrected"``;
* armature, damping, friction: the joint-servo docstring's reasoning per size
  (:mod:`robq_sim.plants.servo`); MuJoCo Menagerie's UR10e and Panda models use
  armature 0.1 kg m^2 on every joint (universal_robots_ur10e/ur10e.xml,
  franka_emika_panda/panda.xml), which the UR10 and Panda here take;
* home poses: the UR5's (shipped), the same joint angles for the UR3 and UR10 (same
  kinematic family), Franka's "ready" pose (0, -pi/4, 0, -3pi/4, 0, pi/2, pi/4) for
  the Panda, and for the Z1 a pose chosen here, (0, 1.2, -1.2, -0.4, 0, 0) rad: tool
  0.25 m in front of the base, 0.55 m high, every joint inside its range, smallest
  singular value of the tool Jacobian 0.108 (the plant refuses a home below 0.03);
* tracker positions: a placement choice, about 1.5 m from the tool at home, like the
  UR5 scene's.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import importlib.metadata
import math
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from robq_sim.errors import ConfigError
from robq_sim.robots.inertia import UR5_WRIST_FIXES
from robq_sim.robots.robot import Robot, home_joint_inertia
from robq_sim.robots.urdf import InertialFix, urdf_joints

__all__ = [
    "DEFAULT_ROBOT",
    "ROBOTS",
    "UR_ACCELERATION_LIMIT",
    "derived_acceleration_limits",
    "example_robot_data_dir",
    "get_robot",
    "robot_names",
]

#: The robot of a scenario without ``[arm] robot``.
DEFAULT_ROBOT = "ur5"
_DIST = "example-robot-data"
_ROBOTS_REL = "cmeel.prefix/share/example-robot-data/robots"

_UR_JOINTS = ("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint",
              "wrist_1_joint", "wrist_2_joint", "wrist_3_joint")
_UR_HOME = (0.0, -math.pi / 2, math.pi / 2, -math.pi / 2, -math.pi / 2, 0.0)
_UR_WN = (30.0, 42.0, 60.0, 70.0, 70.0, 70.0)
#: The UR5's shipped joint-servo gains (robq_sim.plants.servo's ServoConfig defaults:
#: kp = wn^2 I_jj, kv = 2 zeta wn I_jj - damping at home on the URDF-inertia scene).
_UR5_GAINS = ((1030.0, 4800.0, 3420.0, 1430.0, 1490.0, 330.0),
              (49.5, 169.0, 83.6, 30.1, 31.3, 6.55))
_FRANKA_READY = (0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4)

_SRC_UR_LIMITS = ("example-robot-data {ver} robots/ur_description/urdf/{file}: <limit> "
                  "lower/upper (rad), velocity (rad/s), effort (N m)")
#: rad/s^2, every joint of the UR arms: the ``speedj`` acceleration of UR's client library
#: (module docstring; UR publish no joint acceleration limit, only torque limits).
UR_ACCELERATION_LIMIT = 40.0
_SRC_UR_ACC = ("UR publishes none (Universal_Robots_ROS2_Driver ur_moveit_config "
               "joint_limits.yaml: torque-limited only); 40 rad/s^2 = the speedj acceleration of "
               "UR's client library (Universal_Robots_Client_Library "
               "resources/external_control.urscript)")
_SRC_DERIVED_ACC = ("derived (no public figure: Unitree publishes none for the Z1): "
                    "effort_j / (M_jj(home) + armature_j), rounded down to 2 significant digits")
_SRC_SERVO = ("robq_sim.plants.servo module docstring (armature: reflected rotor inertia; "
              "damping, frictionloss: drive estimates); MuJoCo Menagerie ur10e.xml and "
              "panda.xml: armature 0.1 kg m^2")


def example_robot_data_dir() -> Path:
    """The installed ``share/example-robot-data/robots`` directory (found at run time)."""
    try:
        dist = importlib.metadata.distribution(_DIST)
    except importlib.metadata.PackageNotFoundError as exc:
        raise ConfigError(f"{_DIST}: package not installed; pip install {_DIST}") from exc
    cand = Path(str(dist.locate_file(_ROBOTS_REL)))
    if cand.is_dir():
        return cand.resolve()
    for f in dist.files or ():
        s = str(f)
        if "/robots/" in s and s.endswith(".urdf"):
            p = Path(str(dist.locate_file(f)))
            while p.name != "robots" and p != p.parent:
                p = p.parent
            if p.is_dir():
                return p.resolve()
    raise ConfigError(f"{_DIST}: robots directory not found; looked in {cand}")


def _version() -> str:
    return importlib.metadata.version(_DIST)


def _urdf_limits(path: Path, joints: tuple[str, ...]) -> dict[str, np.ndarray]:
    found = {j.name: j for j in urdf_joints(path.read_text())}
    missing = [n for n in joints if n not in found]
    if missing:
        raise ConfigError(f"urdf {path.name}: joints {missing} missing")
    pos, vel, eff = [], [], []
    for n in joints:
        j = found[n]
        lo = -math.inf if j.lower is None else j.lower
        hi = math.inf if j.upper is None else j.upper
        pos.append((lo, hi))
        if j.velocity is None or j.effort is None:
            raise ConfigError(f"urdf {path.name}: joint {n} has no <limit velocity/effort>")
        vel.append(j.velocity)
        eff.append(j.effort)
    return {"position": np.array(pos), "velocity": np.array(vel), "effort": np.array(eff)}


def _floor2(x: float) -> float:
    """``x`` > 0 rounded down to 2 significant digits."""
    e = math.floor(math.log10(x)) - 1
    return math.floor(x / 10.0**e) * 10.0**e


def derived_acceleration_limits(robot: Robot) -> np.ndarray:
    """(n,) rad/s^2: effort_j / (M_jj(home) + armature_j) of ``robot``'s scene, rounded
    down to 2 significant digits (the registry's figure where no public one exists)."""
    inertia = home_joint_inertia(robot)
    return np.array([_floor2(float(e / i)) for e, i in zip(robot.effort_limits, inertia, strict=True)])


def _tool_reach(robot: Robot) -> float:
    """Sum of the body offsets from the shoulder link to the tool link (m): an upper bound
    of the shoulder-to-tool distance in any pose (triangle inequality)."""
    m = robot.model()
    b = m.body(robot.tool_link).id
    stop = m.body(robot.shoulder_link).id
    total = 0.0
    while b != stop:
        if b == 0:
            raise ConfigError(f"shoulder_link: {robot.shoulder_link!r} is not on the chain to "
                              f"the tool link {robot.tool_link!r}")
        total += float(np.linalg.norm(m.body_pos[b]))
        b = int(m.body_parentid[b])
    return total


def _finish(robot: Robot, acc: np.ndarray | None, reach: float | None) -> Robot:
    """``robot`` with its derived acceleration limits and reach where none was given."""
    if acc is None:
        acc = derived_acceleration_limits(robot)
    if reach is None:
        reach = _tool_reach(robot)
    out = dataclasses.replace(robot, acceleration_limits=acc, reach=reach)
    out._cache.update(robot._cache)  # the same scene: keep its compiled model
    return out


def _ur(name: str, file: str, inertias: str, *, effort: tuple[float, ...] | None,
        effort_source: str | None, armature: tuple[float, ...],
        damping: tuple[float, ...], frictionloss: tuple[float, ...],
        tracker: tuple[float, float, float], fixes: Mapping[str, InertialFix],
        gains: Any = None, scene_file: Path | None = None,
        reach: float | None = None) -> Robot:
    root = example_robot_data_dir()
    urdf = root / "ur_description" / "urdf" / file
    lim = _urdf_limits(urdf, _UR_JOINTS)
    src_lim = _SRC_UR_LIMITS.format(ver=_version(), file=file)
    sources = {
        "kinematics, masses, inertias": f"example-robot-data {_version()} ur_description/urdf/{file}",
        "position_limits": src_lim,
        "velocity_limits": src_lim,
        "effort_limits": effort_source or src_lim,
        "acceleration_limits": _SRC_UR_ACC,
        "armature, damping, frictionloss": _SRC_SERVO,
        "home_q": "the UR5 scene's home pose (robq_sim.plants.arm_model.HOME_QPOS)",
    }
    if inertias == "corrected" and fixes:
        sources["inertia corrections"] = "; ".join(f"{k}: {v.source}" for k, v in fixes.items())
    robot = Robot(
        name=name, joint_names=_UR_JOINTS, position_limits=lim["position"],
        velocity_limits=lim["velocity"], acceleration_limits=np.full(6, UR_ACCELERATION_LIMIT),
        effort_limits=np.array(effort) if effort is not None else lim["effort"],
        tool_link="tool0", shoulder_link="upper_arm_link", reach=1.0, home_q=_UR_HOME,
        base_pos=(0.0, 0.0, 0.0), tracker_pos=tracker, inertias=inertias,
        inertial_fixes=dict(fixes), armature=armature, damping=damping,
        frictionloss=frictionloss, servo_wn=_UR_WN, servo_gains=gains, sources=sources,
        urdf=urdf, package_root=root.parent, scene_file=scene_file,
    )
    return _finish(robot, robot.acceleration_limits, reach)


def _ur5(inertias: str) -> Robot:
    scene = None
    gains = None
    reach = None
    if inertias == "urdf":
        from robq_sim.plants.arm_model import scene_path

        scene = scene_path()  # the shipped scene: the project's UR5 tables rest on it
        gains = _UR5_GAINS
        # the joint-servo plant's own bound: the sum of the UR5's link lengths and offsets
        reach = 0.425 + 0.39225 + 0.09465 + 0.0823 + 0.13585
    return _ur("ur5", "ur5_robot.urdf", inertias, effort=None, effort_source=None,
               armature=(0.1, 0.1, 0.1, 0.05, 0.05, 0.05),
               damping=(2.0, 2.0, 2.0, 0.5, 0.5, 0.5),
               frictionloss=(0.05, 0.05, 0.05, 0.02, 0.02, 0.02),
               tracker=(1.95, 0.10, 0.80), fixes=UR5_WRIST_FIXES, gains=gains,
               scene_file=scene, reach=reach)


def _ur3(inertias: str) -> Robot:
    return _ur("ur3", "ur3_robot.urdf", inertias, effort=(56.0, 56.0, 28.0, 12.0, 12.0, 12.0),
               effort_source=("Universal Robots, 'Max. joint torques' support article "
                              "(UR3: 56, 56, 28, 12, 12, 12 N m; cited by "
                              "Universal_Robots_ROS2_Description config/ur3e/joint_limits.yaml); "
                              "example-robot-data's ur3_robot.urdf carries the UR10's "
                              "330 / 150 / 54 N m"),
               armature=(0.05, 0.05, 0.05, 0.02, 0.02, 0.02),
               damping=(1.0, 1.0, 1.0, 0.25, 0.25, 0.25),
               frictionloss=(0.03, 0.03, 0.03, 0.01, 0.01, 0.01),
               tracker=(1.75, 0.10, 0.60), fixes={})


def _ur10(inertias: str) -> Robot:
    return _ur("ur10", "ur10_robot.urdf", inertias, effort=None, effort_source=None,
               armature=(0.1, 0.1, 0.1, 0.1, 0.1, 0.1),
               damping=(4.0, 4.0, 2.0, 0.5, 0.5, 0.5),
               frictionloss=(0.1, 0.1, 0.05, 0.02, 0.02, 0.02),
               tracker=(2.15, 0.10, 0.90), fixes={})


def _z1(inertias: str) -> Robot:
    root = example_robot_data_dir()
    urdf = root / "z1_description" / "urdf" / "z1.urdf"
    joints = tuple(f"joint{i}" for i in range(1, 7))
    lim = _urdf_limits(urdf, joints)
    src = f"example-robot-data {_version()} robots/z1_description/urdf/z1.urdf"
    robot = Robot(
        name="z1", joint_names=joints, position_limits=lim["position"],
        velocity_limits=lim["velocity"], acceleration_limits=np.full(6, np.inf),
        effort_limits=lim["effort"], tool_link="gripperStator", shoulder_link="link02",
        reach=1.0, home_q=(0.0, 1.2, -1.2, -0.4, 0.0, 0.0), base_pos=(0.0, 0.0, 0.0),
        tracker_pos=(1.80, 0.10, 0.60), inertias=inertias, inertial_fixes={},
        armature=(0.02, 0.02, 0.02, 0.01, 0.01, 0.01),
        damping=(0.5, 0.5, 0.5, 0.2, 0.2, 0.2),
        frictionloss=(0.02, 0.02, 0.02, 0.01, 0.01, 0.01),
        servo_wn=_UR_WN, servo_gains=None,
        sources={
            "kinematics, masses, inertias": src + " (the gripper joint fixed; the gripper "
                                                  "stator carries the tool site)",
            "position_limits": src + ": <limit> lower/upper",
            "velocity_limits": src + ": <limit velocity> (3.1415 rad/s)",
            "effort_limits": src + ": <limit effort> (30 / 60 N m)",
            "acceleration_limits": _SRC_DERIVED_ACC,
            "armature, damping, frictionloss": "our estimates for a small geared drive "
                                               "(an order of magnitude below the UR5's)",
            "home_q": "chosen here (module docstring)",
        },
        urdf=urdf, package_root=root.parent,
    )
    return _finish(robot, None, None)


def _panda(inertias: str) -> Robot:
    root = example_robot_data_dir()
    urdf = root / "panda_description" / "urdf" / "panda.urdf"
    joints = tuple(f"panda_joint{i}" for i in range(1, 8))
    lim = _urdf_limits(urdf, joints)
    src = f"example-robot-data {_version()} robots/panda_description/urdf/panda.urdf"
    franka = ("Franka Emika, 'Robot and interface specifications' "
              "(frankaemika.github.io/docs/control_parameters.html)")
    robot = Robot(
        name="panda", joint_names=joints, position_limits=lim["position"],
        velocity_limits=lim["velocity"],
        acceleration_limits=np.array([15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0]),
        effort_limits=lim["effort"], tool_link="panda_hand_tcp", shoulder_link="panda_link2",
        reach=1.0, home_q=_FRANKA_READY, base_pos=(0.0, 0.0, 0.0),
        tracker_pos=(1.80, 0.10, 0.85), inertias=inertias, inertial_fixes={},
        armature=(0.1,) * 7, damping=(1.0, 1.0, 1.0, 1.0, 0.3, 0.3, 0.3),
        frictionloss=(0.05, 0.05, 0.05, 0.05, 0.02, 0.02, 0.02),
        servo_wn=(30.0, 42.0, 42.0, 60.0, 70.0, 70.0, 70.0), servo_gains=None,
        sources={
            "kinematics, masses, inertias": src + " (finger joints fixed; tool site at "
                                                  "panda_hand_tcp). Inertias: Gaz et al., RA-L "
                                                  "2019 (identified)",
            "position_limits": src + " <limit> (= " + franka + ")",
            "velocity_limits": src + " <limit velocity> (= " + franka + ")",
            "effort_limits": src + " <limit effort> 87 / 12 N m (= " + franka + ")",
            "acceleration_limits": franka + ": 15, 7.5, 10, 12.5, 15, 20, 20 rad/s^2",
            "armature, damping, frictionloss": "armature: MuJoCo Menagerie "
                                               "franka_emika_panda/panda.xml (0.1 kg m^2); "
                                               "damping, friction: our drive estimates",
            "home_q": "Franka's 'ready' pose (libfranka examples)",
        },
        urdf=urdf, package_root=root.parent,
    )
    return _finish(robot, robot.acceleration_limits, None)


#: name -> builder(inertias) of every registered arm.
ROBOTS: dict[str, Callable[[str], Robot]] = {
    "ur5": _ur5,
    "ur3": _ur3,
    "ur10": _ur10,
    "z1": _z1,
    "panda": _panda,
}
#: The inertia source of each robot when the scenario names none: "urdf" for the UR5
#: (its shipped tables, identified models and servo gains rest on the shipped scene),
#: "corrected" for every other arm (identical to "urdf" where no correction is known).
DEFAULT_INERTIAS: dict[str, str] = {"ur5": "urdf"}


def robot_names() -> list[str]:
    """The registered robot names."""
    return list(ROBOTS)


@functools.cache
def _cached(name: str, inertias: str) -> Robot:
    return ROBOTS[name](inertias)


def get_robot(name: str = DEFAULT_ROBOT, inertias: str | None = None) -> Robot:
    """The registered robot ``name`` (:data:`ROBOTS`) with ``inertias`` "urdf" or
    "corrected" (None: :data:`DEFAULT_INERTIAS`, else "corrected").

    Raises
    ------
    ConfigError
        One line naming ``[arm].robot`` and the known names (with a close match), or
        ``[arm].inertias`` and its values.
    """
    if not isinstance(name, str) or name not in ROBOTS:
        close = difflib.get_close_matches(str(name), list(ROBOTS), n=1, cutoff=0.5)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise ConfigError(f"[arm].robot: expected one of {list(ROBOTS)}, found {name!r}{hint}")
    if inertias is None:
        inertias = DEFAULT_INERTIAS.get(name, "corrected")
    if inertias not in ("urdf", "corrected"):
        raise ConfigError(f"[arm].inertias: expected 'urdf' or 'corrected', found {inertias!r}")
    return _cached(name, inertias)
