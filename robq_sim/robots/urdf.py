"""A URDF arm as a MuJoCo scene, built in memory: :func:`scene_spec`.

MuJoCo's own URDF compiler reads the robot (``mujoco.MjSpec.from_string``) after
:func:`clean_urdf` has made the text compilable: no visuals (MuJoCo cannot read the
``.dae`` files), no ``gazebo`` / ``transmission`` elements, no link called ``world``
(it would clash with MuJoCo's world body), joints outside the arm (a gripper's) made
fixed, mesh file names reduced to their base names with the bytes passed as assets
(collision meshes MuJoCo cannot read are dropped: collision is skipped in these tasks,
every link's mass and inertia is explicit in the URDF). :func:`scene_spec` then adds
what every arm scene here has, with :mod:`mujoco.MjSpec` (the same elements as the
shipped UR5 scene of :mod:`robq_sim.plants.arm_model`):

* a floor plane (z = 0, colliding with the robot only);
* a site ``"tcp"`` at the tool link's frame (the link kept as a body: ``fusestatic``
  false);
* the laser tracker: a static body ``"laser_tracker"`` with a massless sphere and a site
  ``"tracker"`` at its centre;
* a torque motor ``"<joint>_motor"`` per arm joint, gear 1, ``ctrlrange`` = the effort
  limit (N m);
* joint damping: the URDF value, or ``joint_damping`` (N m s/rad) where it is zero;
* ``implicitfast``, 1 ms timestep, gravity -9.81 m/s^2 along z.

Nothing is written to disk.
"""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import NamedTuple

import mujoco
import numpy as np

from robq_sim.errors import ConfigError

__all__ = [
    "InertialFix",
    "URDFJoint",
    "add_scene",
    "clean_urdf",
    "scene_spec",
    "urdf_joints",
]

_PACKAGE = re.compile(r"^package://[^/]+/")
#: Mesh formats MuJoCo reads.
_MESH_EXT = (".stl", ".obj", ".msh")


class URDFJoint(NamedTuple):
    """A movable URDF joint: name, type, lower / upper rad (None when the URDF has none),
    velocity rad/s, effort N m (None when absent), damping N m s/rad."""

    name: str
    type: str
    lower: float | None
    upper: float | None
    velocity: float | None
    effort: float | None
    damping: float


class InertialFix(NamedTuple):
    """A replacement link inertia: the principal moments (ixx, iyy, izz) kg m^2 in the link's
    URDF inertial frame (the products set to zero) and the source of the figures. Mass and
    centre of mass stay the URDF's."""

    moments: tuple[float, float, float]
    source: str


def _float(el: ET.Element, key: str) -> float | None:
    v = el.attrib.get(key)
    return None if v is None else float(v)


def urdf_joints(urdf_text: str) -> list[URDFJoint]:
    """The movable (revolute, continuous, prismatic) joints of a URDF, in file order."""
    try:
        root = ET.fromstring(urdf_text)
    except ET.ParseError as exc:
        raise ConfigError(f"urdf: expected well-formed URDF XML, found a parse error: {exc}") from exc
    out = []
    for j in root.iter("joint"):
        kind = j.attrib.get("type", "")
        if kind not in ("revolute", "continuous", "prismatic") or "name" not in j.attrib:
            continue
        lim = j.find("limit")
        dyn = j.find("dynamics")
        lo = hi = vel = eff = None
        if lim is not None:
            lo, hi = _float(lim, "lower"), _float(lim, "upper")
            vel, eff = _float(lim, "velocity"), _float(lim, "effort")
        if kind == "continuous":
            lo = hi = None
        damp = _float(dyn, "damping") if dyn is not None else None
        out.append(URDFJoint(j.attrib["name"], kind, lo, hi, vel, eff, damp or 0.0))
    return out


def _resolve_mesh(filename: str, urdf_dir: Path, package_root: Path | None) -> Path:
    if filename.startswith("package://"):
        # package://<pkg>/<rest>: <rest> under the package root (example-robot-data's
        # URDFs name paths from robots/ onwards: package://example-robot-data/robots/...);
        # without a root, under the nearest directory above the URDF that holds <rest>.
        rest = _PACKAGE.sub("", filename)
        if package_root is not None:
            return package_root / rest
        for up in (urdf_dir, *urdf_dir.parents):
            if (up / rest).is_file():
                return up / rest
        return urdf_dir / rest
    if filename.startswith("file://"):
        filename = filename[len("file://"):]
    p = Path(filename)
    return p if p.is_absolute() else urdf_dir / p


def clean_urdf(
    urdf_text: str,
    arm_joints: Sequence[str],
    *,
    urdf_dir: Path,
    package_root: Path | None = None,
    inertial_fixes: Mapping[str, InertialFix] | None = None,
) -> tuple[str, dict[str, bytes]]:
    """(URDF text MuJoCo compiles, mesh assets by file name): see the module doc.

    ``arm_joints``: the joints that stay movable (all others become fixed). ``urdf_dir``:
    where relative mesh paths start; ``package_root``: where ``package://<pkg>/`` paths
    start. ``inertial_fixes``: link name -> :class:`InertialFix`.
    """
    try:
        root = ET.fromstring(urdf_text)
    except ET.ParseError as exc:
        raise ConfigError(f"urdf: expected well-formed URDF XML, found a parse error: {exc}") from exc
    for tag in ("gazebo", "transmission"):
        for el in list(root.findall(tag)):
            root.remove(el)
    links = {ln.attrib.get("name"): ln for ln in root.findall("link")}
    for link in links.values():
        for vis in list(link.findall("visual")):
            link.remove(vis)
    if "world" in links:
        _drop_world(root, links)
    keep = set(arm_joints)
    for joint in root.findall("joint"):
        if joint.attrib.get("type") != "fixed" and joint.attrib.get("name") not in keep:
            joint.attrib["type"] = "fixed"
    for name, fix in (inertial_fixes or {}).items():
        _fix_inertia(links, name, fix)
    assets: dict[str, bytes] = {}
    for link in links.values():
        assets.update(_collision_meshes(link, urdf_dir, package_root))
    mj = ET.Element("mujoco")
    ET.SubElement(mj, "compiler", {"fusestatic": "false", "discardvisual": "false",
                                   "strippath": "false", "balanceinertia": "false"})
    root.insert(0, mj)
    return ET.tostring(root, encoding="unicode"), assets


def _drop_world(root: ET.Element, links: dict[str | None, ET.Element]) -> None:
    """Remove the ``world`` link (from ``root`` and ``links``) and the joints hanging from it."""
    root.remove(links.pop("world"))
    for joint in list(root.findall("joint")):
        parent = joint.find("parent")
        if parent is not None and parent.attrib.get("link") == "world":
            root.remove(joint)


def _fix_inertia(links: dict[str | None, ET.Element], name: str, fix: InertialFix) -> None:
    """Set link ``name``'s principal moments to ``fix.moments`` and its products to 0."""
    lk = links.get(name)
    inertial = lk.find("inertial") if lk is not None else None
    inertia = inertial.find("inertia") if inertial is not None else None
    if inertia is None:
        raise ConfigError(f"urdf: inertia correction for link {name!r}, which has no <inertia>")
    for key, val in zip(("ixx", "iyy", "izz"), fix.moments, strict=True):
        inertia.attrib[key] = repr(float(val))
    for key in ("ixy", "ixz", "iyz"):
        inertia.attrib[key] = "0.0"


def _collision_meshes(link: ET.Element, urdf_dir: Path, package_root: Path | None) -> dict[str, bytes]:
    """A link's collision meshes as assets named LINK__FILE (its mesh elements renamed to
    match); a collision whose mesh MuJoCo cannot read, or that is absent, is removed."""
    assets: dict[str, bytes] = {}
    for col in list(link.findall("collision")):
        geom = col.find("geometry")
        mesh = geom.find("mesh") if geom is not None else None
        if mesh is None:
            continue
        path = _resolve_mesh(mesh.attrib.get("filename", ""), urdf_dir, package_root)
        if path.suffix.lower() not in _MESH_EXT or not path.is_file():
            link.remove(col)  # a mesh MuJoCo cannot read, or absent: collision is skipped
            continue
        name = f"{link.attrib.get('name')}__{path.name}"
        mesh.attrib["filename"] = name
        assets[name] = path.read_bytes()
    return assets


def scene_spec(
    urdf_text: str,
    arm_joints: Sequence[str],
    *,
    tool_body: str,
    effort_limits: Sequence[float],
    urdf_dir: Path,
    package_root: Path | None = None,
    inertial_fixes: Mapping[str, InertialFix] | None = None,
    tracker_pos: Sequence[float] = (1.95, 0.10, 0.80),
    joint_damping: float = 0.1,
    base_pos: Sequence[float] = (0.0, 0.0, 0.0),
) -> mujoco.MjSpec:
    """The arm scene of a URDF as an uncompiled :class:`mujoco.MjSpec` (module doc).

    ``effort_limits`` (n,) N m, one per joint of ``arm_joints``; ``tracker_pos`` (3,) m;
    ``joint_damping`` N m s/rad where the URDF gives none; ``base_pos`` (3,) m, the robot's
    base in the world. Raises ConfigError naming what is missing or does not compile.
    """
    text, assets = clean_urdf(urdf_text, arm_joints, urdf_dir=urdf_dir,
                              package_root=package_root, inertial_fixes=inertial_fixes)
    try:
        robot = mujoco.MjSpec.from_string(text, assets=assets)
    except ValueError as exc:
        raise ConfigError(f"urdf: MuJoCo cannot compile it: {str(exc).splitlines()[0]}") from exc
    damping = {j.name: j.damping for j in urdf_joints(urdf_text)}
    return add_scene(robot, arm_joints, tool_body=tool_body, effort_limits=effort_limits,
                     damping=damping, tracker_pos=tracker_pos, joint_damping=joint_damping,
                     base_pos=base_pos)


def add_scene(
    spec: mujoco.MjSpec,
    arm_joints: Sequence[str],
    *,
    tool_body: str,
    effort_limits: Sequence[float],
    damping: Mapping[str, float],
    tracker_pos: Sequence[float] = (1.95, 0.10, 0.80),
    joint_damping: float = 0.1,
    base_pos: Sequence[float] = (0.0, 0.0, 0.0),
) -> mujoco.MjSpec:
    """Add the scene elements of the module doc to a robot's ``spec`` (in place; returned).

    ``damping``: joint -> the file's damping N m s/rad (``joint_damping`` where it is 0).
    """
    spec.modelname = "arm_scene"
    spec.option.timestep = 0.001
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.gravity = np.array([0.0, 0.0, -9.81])
    world = spec.worldbody
    first = world.first_body()
    if first is None:
        raise ConfigError("robot: expected at least one link, found none")
    first.pos = np.asarray(first.pos, dtype=float) + np.asarray(base_pos, dtype=float)
    bodies = {b.name for b in spec.bodies}
    if tool_body not in bodies:
        raise ConfigError(f"[arm].tool_link: expected a link of the robot, found {tool_body!r} "
                          f"(links: {sorted(bodies - {'world'})})")
    joints = {j.name: j for j in spec.joints}
    missing = [n for n in arm_joints if n not in joints]
    if missing:
        raise ConfigError(f"joints: {missing} not in the robot's file (found {sorted(joints)})")
    for g in spec.geoms:
        g.contype, g.conaffinity, g.group = 1, 0, 3
    for name, lim in zip(arm_joints, effort_limits, strict=True):
        j = joints[name]
        d = damping.get(name, 0.0)
        try:
            j.damping = np.array([d if d > 0 else joint_damping, 0.0, 0.0])
        except TypeError:  # MuJoCo 3.x: a scalar
            j.damping = d if d > 0 else joint_damping
        act = spec.add_actuator()
        act.name = f"{name.removesuffix('_joint')}_motor"
        act.trntype = mujoco.mjtTrn.mjTRN_JOINT
        act.target = name
        act.gear[0] = 1.0
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.ctrlrange = np.array([-lim, lim])
    tool = spec.body(tool_body)
    tool.add_site(name="tcp", size=np.array([0.004, 0, 0]), rgba=np.array([1, 0, 0, 1.0]), group=2)
    world.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=np.array([1.0, 1.0, 0.05]),
                   contype=1, conaffinity=1)
    world.add_light(name="top", pos=np.array([0, 0, 3.0]), dir=np.array([0, 0, -1.0]))
    tracker = world.add_body(name="laser_tracker", pos=np.asarray(tracker_pos, dtype=float))
    tracker.add_geom(name="tracker_head", type=mujoco.mjtGeom.mjGEOM_SPHERE,
                     size=np.array([0.06, 0, 0]), contype=0, conaffinity=0, group=1, mass=0)
    tracker.add_site(name="tracker", size=np.array([0.01, 0, 0]), group=2)
    return spec
