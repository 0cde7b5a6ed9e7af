"""A scenario's ``[arm]`` robot keys -> a :class:`Robot`: :func:`robot_from_arm`.

``robot = "NAME"`` picks a registered arm (:data:`robq_sim.robots.registry.ROBOTS`);
``urdf = "PATH"`` or ``mjcf = "PATH"`` loads your own (a relative path starts at the
scenario file's directory), with ``tool_link`` (required), ``home_qpos`` (required),
``joints`` (default: every movable joint of the file, in file order), ``shoulder_link``
(default: the link the second joint moves) and the limit keys, which also override a
registered robot's figures:

* ``joint_velocity_limits_rad_s`` (n,) rad/s (default: the URDF's ``<limit velocity>``),
* ``joint_acceleration_limits_rad_s2`` (n,) rad/s^2 (default: derived as in the
  registry, effort / joint inertia at home),
* ``joint_effort_limits_Nm`` (n,) N m (default: the URDF's ``<limit effort>``),
* ``joint_position_limits_rad`` (n, 2) rad (default: the file's ranges).

``inertias = "urdf" | "corrected"`` chooses a registered robot's inertia source (a user's
file has no known corrections: its inertias are the file's, checked by the same tests).
Every bad value is a one-line ConfigError naming the ``[arm]`` key.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from robq_sim.errors import ConfigError
from robq_sim.robots.registry import (
    DEFAULT_ROBOT,
    _finish,
    example_robot_data_dir,
    get_robot,
)
from robq_sim.robots.robot import Robot
from robq_sim.robots.urdf import urdf_joints

__all__ = ["ROBOT_ARM_KEYS", "robot_from_arm", "robot_from_file"]

#: ``[arm]`` keys read here -> meaning.
ROBOT_ARM_KEYS: dict[str, str] = {
    "robot": "a registered arm: ur5 (default), ur3, ur10, z1, panda",
    "inertias": "urdf | corrected: link inertias as published or with known errors fixed",
    "urdf": "path of your own URDF (instead of robot)",
    "mjcf": "path of your own MJCF robot (instead of robot)",
    "tool_link": "with urdf / mjcf: the link carrying the tool site",
    "joints": "with urdf / mjcf: the actuated joints, base to tool (default: all movable)",
    "shoulder_link": "with urdf / mjcf: the link the reach is measured from",
    "joint_velocity_limits_rad_s": "(n,) rad/s joint velocity limits",
    "joint_acceleration_limits_rad_s2": "(n,) rad/s^2 joint acceleration limits",
    "joint_effort_limits_Nm": "(n,) N m joint effort (torque) limits",
    "joint_position_limits_rad": "(n, 2) rad joint ranges [lower, upper]",
}
_LIMIT_KEYS = {
    "joint_velocity_limits_rad_s": "velocity_limits",
    "joint_acceleration_limits_rad_s2": "acceleration_limits",
    "joint_effort_limits_Nm": "effort_limits",
}
_FILE_ONLY = ("tool_link", "joints", "shoulder_link")
_SRC_USER = "scenario [arm].{key}"


def _vector(key: str, value: Any, n: int) -> np.ndarray:
    if (not isinstance(value, (list, tuple)) or len(value) != n
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)):
        raise ConfigError(f"[arm].{key}: expected a list of {n} numbers, found {value!r}")
    arr = np.array(value, dtype=float)
    if not np.all(np.isfinite(arr)) or not np.all(arr > 0):
        raise ConfigError(f"[arm].{key}: expected {n} positive finite numbers, found {value!r}")
    return arr


def _ranges(key: str, value: Any, n: int) -> np.ndarray:
    ok = isinstance(value, (list, tuple)) and len(value) == n and all(
        isinstance(r, (list, tuple)) and len(r) == 2
        and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in r) for r in value)
    if not ok:
        raise ConfigError(f"[arm].{key}: expected {n} pairs [lower, upper] in rad, found {value!r}")
    arr = np.array(value, dtype=float)
    if not np.all(arr[:, 0] < arr[:, 1]):
        raise ConfigError(f"[arm].{key}: expected lower < upper for every joint, found {value!r}")
    return arr


def _path(key: str, value: Any, base_dir: Path | None) -> Path:
    if not isinstance(value, str) or not value:
        raise ConfigError(f"[arm].{key}: expected a file path, found {value!r}")
    p = Path(value).expanduser()
    if not p.is_absolute() and base_dir is not None:
        p = base_dir / p
    if not p.is_file():
        raise ConfigError(f"[arm].{key}: file not found: {p}")
    return p


def _names(key: str, value: Any) -> tuple[str, ...]:
    if not isinstance(value, list) or not value or not all(isinstance(v, str) for v in value):
        raise ConfigError(f"[arm].{key}: expected a list of joint names, found {value!r}")
    return tuple(value)


def robot_from_file(
    *,
    urdf: Path | None = None,
    mjcf: Path | None = None,
    tool_link: str,
    home_q: Sequence[float],
    joints: Sequence[str] | None = None,
    shoulder_link: str | None = None,
    velocity_limits: Sequence[float] | None = None,
    acceleration_limits: Sequence[float] | None = None,
    effort_limits: Sequence[float] | None = None,
    position_limits: Any = None,
) -> Robot:
    """A :class:`Robot` from your own URDF or MJCF (exactly one of ``urdf``, ``mjcf``).

    Parameters
    ----------
    urdf, mjcf : Path
        The robot file. A URDF's ``package://`` mesh paths resolve under the nearest
        directory above the file that holds them; meshes MuJoCo cannot read are dropped.
    tool_link : str
        The link carrying the ``tcp`` site.
    home_q : (n,) rad
    joints : joint names, base to tool (default: every movable joint, in file order).
    shoulder_link : str, optional
        The link the reach bound is measured from (default: the body of the second joint).
    velocity_limits, acceleration_limits, effort_limits : (n,), optional
        rad/s, rad/s^2, N m (defaults: the file's; acceleration derived).
    position_limits : (n, 2) rad, optional (default: the file's ranges).

    Raises
    ------
    ConfigError
        One line naming the ``[arm]`` key at fault.
    """
    if (urdf is None) == (mjcf is None):
        raise ConfigError("[arm].urdf: expected exactly one of urdf and mjcf, found "
                          f"{'both' if urdf is not None else 'neither'}")
    key = "urdf" if urdf is not None else "mjcf"
    path = urdf if urdf is not None else mjcf
    assert path is not None
    if urdf is not None:
        names, file_joints = _urdf_joints(urdf, joints)
    else:
        names, file_joints = _mjcf_joints(path, joints)
    n = len(names)
    if n < 6:
        raise ConfigError(f"[arm].joints: expected at least 6 actuated joints (a Cartesian pose "
                          f"has 6 coordinates), found {n}: {list(names)}")
    home = np.asarray(home_q, dtype=float) if home_q is not None else None
    if home is None or home.shape != (n,):
        raise ConfigError(f"[arm].home_qpos: expected {n} joint angles (rad) for "
                          f"{list(names)}, found {home_q!r}")
    pos = _file_position_limits(position_limits, urdf is not None, file_joints, names)
    vel = (np.asarray(velocity_limits, dtype=float) if velocity_limits is not None
           else _file_limit(urdf is not None, file_joints, names, "velocity"))
    eff = (np.asarray(effort_limits, dtype=float) if effort_limits is not None
           else _file_limit(urdf is not None, file_joints, names, "effort"))
    lacks = ("states none (an MJCF has no such limits)" if urdf is None
             else "does not give <limit {}> for every joint")
    if vel is None:
        raise ConfigError(f"[arm].joint_velocity_limits_rad_s: expected {n} limits (rad/s): "
                          f"{path.name} {lacks.format('velocity')}")
    if eff is None:
        raise ConfigError(f"[arm].joint_effort_limits_Nm: expected {n} limits (N m): "
                          f"{path.name} {lacks.format('effort')}")
    sources = _file_sources(f"{key} {path}", position_limits is not None, velocity_limits is not None,
                            effort_limits is not None, acceleration_limits is not None)
    try:
        robot = Robot(
            name=key, joint_names=names, position_limits=pos, velocity_limits=vel,
            acceleration_limits=np.full(n, np.inf), effort_limits=eff, tool_link=tool_link,
            shoulder_link=shoulder_link or "", reach=1.0, home_q=home,
            base_pos=(0.0, 0.0, 0.0), tracker_pos=(1.95, 0.10, 0.80), inertias="urdf",
            inertial_fixes={}, armature=np.full(n, 0.1), damping=np.full(n, 2.0),
            frictionloss=np.full(n, 0.05), servo_wn=(30.0, 42.0, 60.0) + (70.0,) * (n - 3),
            servo_gains=None, sources=sources, urdf=urdf, mjcf=mjcf,
            package_root=_package_root(urdf) if urdf is not None else None,
        )
    except ConfigError as exc:
        raise ConfigError(_arm_prefixed(str(exc))) from exc
    robot = _checked_model(robot, names, shoulder_link, path)
    acc = np.asarray(acceleration_limits, dtype=float) if acceleration_limits is not None else None
    return _finish(robot, acc, None)


def _urdf_joints(urdf: Path, joints: Sequence[str] | None) -> tuple[tuple[str, ...], dict[str, Any]]:
    """The chosen joint names (default: every movable joint, in file order) and the URDF's
    movable joints by name."""
    file_joints: dict[str, Any] = {j.name: j for j in urdf_joints(urdf.read_text())}
    names = tuple(joints) if joints is not None else tuple(file_joints)
    missing = [n for n in names if n not in file_joints]
    if missing:
        raise ConfigError(f"[arm].joints: {missing} are not movable joints of {urdf.name} "
                          f"(found {list(file_joints)})")
    return names, file_joints


def _mjcf_joints(path: Path, joints: Sequence[str] | None) -> tuple[tuple[str, ...], dict[str, Any]]:
    """The chosen joint names (default: every hinge and slide joint, in file order) and each
    one's range in the MJCF ((-inf, inf) where unlimited)."""
    try:
        spec = mujoco.MjSpec.from_file(str(path))
    except ValueError as exc:
        raise ConfigError(f"[arm].mjcf: MuJoCo cannot load {path}: "
                          f"{str(exc).splitlines()[0]}") from exc
    movable = [j for j in spec.joints
               if j.type in (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE)]
    names = tuple(joints) if joints is not None else tuple(j.name for j in movable)
    by_name = {j.name: j for j in movable}
    missing = [n for n in names if n not in by_name]
    if missing:
        raise ConfigError(f"[arm].joints: {missing} are not hinge or slide joints of "
                          f"{path.name} (found {list(by_name)})")
    file_joints: dict[str, Any] = {}
    for jn in names:
        j = by_name[jn]
        lo, hi = (float(j.range[0]), float(j.range[1]))
        limited = j.limited == mujoco.mjtLimited.mjLIMITED_TRUE or (
            j.limited == mujoco.mjtLimited.mjLIMITED_AUTO and lo < hi)
        file_joints[jn] = (lo, hi) if limited else (-math.inf, math.inf)
    return names, file_joints


def _file_limit(is_urdf: bool, file_joints: dict[str, Any], names: tuple[str, ...],
                what: str) -> np.ndarray | None:
    """A URDF's ``<limit what>`` of every joint (None: an MJCF, or a joint without it)."""
    if not is_urdf:
        return None
    vals = [getattr(file_joints[j], what) for j in names]
    return None if any(v is None for v in vals) else np.array(vals, dtype=float)


def _file_position_limits(position_limits: Any, is_urdf: bool, file_joints: dict[str, Any],
                          names: tuple[str, ...]) -> np.ndarray:
    """The given position limits, else the file's ranges (a URDF's missing bound infinite)."""
    if position_limits is not None:
        return np.asarray(position_limits, dtype=float)
    if is_urdf:
        return np.array([(-math.inf if file_joints[j].lower is None else file_joints[j].lower,
                          math.inf if file_joints[j].upper is None else file_joints[j].upper)
                         for j in names])
    return np.array([file_joints[j] for j in names], dtype=float)


def _file_sources(src_file: str, pos_given: bool, vel_given: bool, eff_given: bool,
                  acc_given: bool) -> dict[str, str]:
    """Where each parameter of a robot from a file comes from."""
    return {
        "kinematics, masses, inertias": src_file,
        "position_limits": _SRC_USER.format(key="joint_position_limits_rad")
        if pos_given else src_file,
        "velocity_limits": _SRC_USER.format(key="joint_velocity_limits_rad_s")
        if vel_given else src_file + " <limit velocity>",
        "effort_limits": _SRC_USER.format(key="joint_effort_limits_Nm")
        if eff_given else src_file + " <limit effort>",
        "acceleration_limits": _SRC_USER.format(key="joint_acceleration_limits_rad_s2")
        if acc_given
        else "derived: effort_j / (M_jj(home) + armature_j), rounded down to 2 digits",
        "armature, damping, frictionloss": "the UR5's size-3 drive values (robq_sim.plants.servo)",
        "home_q": "scenario [arm].home_qpos",
    }


def _checked_model(robot: Robot, names: tuple[str, ...], shoulder_link: str | None, path: Path) -> Robot:
    """The robot with its model checked, and the shoulder link (default: the second joint's
    body) resolved."""
    m = robot.model()
    try:
        robot.check_model(m)
    except ConfigError as exc:
        raise ConfigError(f"[arm].joints: {exc}") from exc
    if shoulder_link is None:
        body = int(m.jnt_bodyid[m.joint(names[1]).id])
        robot = dataclasses.replace(robot, shoulder_link=m.body(body).name)
        robot._cache["model"] = m
    elif shoulder_link not in {m.body(b).name for b in range(m.nbody)}:
        raise ConfigError(f"[arm].shoulder_link: expected a link of {path.name}, found "
                          f"{shoulder_link!r}")
    return robot


def _package_root(urdf: Path) -> Path | None:
    """example-robot-data's root when the URDF lies inside it (its package:// paths start
    there), else None (resolved by searching above the file)."""
    try:
        root = example_robot_data_dir()
    except ConfigError:
        return None
    try:
        urdf.resolve().relative_to(root)
    except ValueError:
        return None
    return root.parent


_FIELD_KEYS = {"home_q": "home_qpos", "velocity_limits": "joint_velocity_limits_rad_s",
               "effort_limits": "joint_effort_limits_Nm",
               "acceleration_limits": "joint_acceleration_limits_rad_s2",
               "position_limits": "joint_position_limits_rad"}


def _arm_prefixed(msg: str) -> str:
    field = msg.split(":", 1)[0]
    if field in _FIELD_KEYS:
        return f"[arm].{_FIELD_KEYS[field]}{msg[len(field):]}"
    return msg if msg.startswith("[arm]") else f"[arm]: {msg}"


def robot_from_arm(arm: Mapping[str, Any], base_dir: Path | None = None) -> Robot:
    """The :class:`Robot` a scenario's ``[arm]`` table describes (module docstring).
    ``base_dir``: where relative ``urdf`` / ``mjcf`` paths start (None: the working
    directory). Unknown keys are the caller's to refuse."""
    has_file = [k for k in ("urdf", "mjcf") if k in arm]
    if len(has_file) > 1:
        raise ConfigError("[arm].urdf: expected one of urdf and mjcf, found both")
    if has_file and "robot" in arm:
        raise ConfigError(f"[arm].robot: expected either robot or {has_file[0]}, found both")
    if has_file:
        return _robot_from_arm_file(arm, has_file[0], base_dir)
    extra = [k for k in _FILE_ONLY if k in arm]
    if extra:
        raise ConfigError(f"[arm].{extra[0]}: applies to urdf / mjcf robots only; with robot = "
                          f"{arm.get('robot', DEFAULT_ROBOT)!r} remove it")
    robot = get_robot(arm.get("robot", DEFAULT_ROBOT), arm.get("inertias"))
    n = robot.n_joints
    changes: dict[str, Any] = {}
    sources = dict(robot.sources)
    for k, field in _LIMIT_KEYS.items():
        if k in arm:
            changes[field] = _vector(k, arm[k], n)
            sources[field] = _SRC_USER.format(key=k)
    if "joint_position_limits_rad" in arm:
        changes["position_limits"] = _ranges("joint_position_limits_rad",
                                             arm["joint_position_limits_rad"], n)
        sources["position_limits"] = _SRC_USER.format(key="joint_position_limits_rad")
    if not changes:
        return robot
    try:
        out = dataclasses.replace(robot, sources=sources, **changes)
    except ConfigError as exc:
        raise ConfigError(_arm_prefixed(str(exc))) from exc
    out._cache.update(robot._cache)
    return out


def _robot_from_arm_file(arm: Mapping[str, Any], key: str, base_dir: Path | None) -> Robot:
    """An ``[arm]`` table naming a ``urdf`` or ``mjcf`` file (``key``): its keys checked, then
    :func:`robot_from_file`."""
    path = _path(key, arm[key], base_dir)
    if "tool_link" not in arm or not isinstance(arm["tool_link"], str):
        raise ConfigError(f"[arm].tool_link: expected the name of the link carrying the "
                          f"tool (with {key}), found {arm.get('tool_link')!r}")
    if "home_qpos" not in arm:
        raise ConfigError(f"[arm].home_qpos: expected the home joint angles (rad) with "
                          f"{key}, found none")
    if "inertias" in arm and arm["inertias"] != "urdf":
        raise ConfigError(f"[arm].inertias: a {key} file has no known corrections; expected "
                          f"'urdf' or no key, found {arm['inertias']!r}")
    joints = _names("joints", arm["joints"]) if "joints" in arm else None
    home = arm["home_qpos"]
    if not isinstance(home, list) or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in home):
        raise ConfigError(f"[arm].home_qpos: expected a list of joint angles (rad), found {home!r}")
    n = len(joints) if joints is not None else len(home)
    lim: dict[str, Any] = {}
    for k, field in _LIMIT_KEYS.items():
        if k in arm:
            lim[field] = _vector(k, arm[k], n)
    if "joint_position_limits_rad" in arm:
        lim["position_limits"] = _ranges("joint_position_limits_rad",
                                         arm["joint_position_limits_rad"], n)
    shoulder = arm.get("shoulder_link")
    if shoulder is not None and not isinstance(shoulder, str):
        raise ConfigError(f"[arm].shoulder_link: expected a link name, found {shoulder!r}")
    return robot_from_file(
        urdf=path if key == "urdf" else None, mjcf=path if key == "mjcf" else None,
        tool_link=arm["tool_link"], home_q=home, joints=joints, shoulder_link=shoulder, **lim)
