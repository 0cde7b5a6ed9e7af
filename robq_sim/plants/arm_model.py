"""The UR5 scene: URDF from example-robot-data -> MuJoCo MJCF -> dm_control.mjcf composition.

The robot is converted by MuJoCo's own URDF compiler (collision STL meshes, resolved from the
installed ``example-robot-data`` package at build time; the .dae visuals are dropped because
MuJoCo cannot read them). Each link mesh appears twice: ``<link>_collision`` in group 3 (hidden
by default viewers) and ``<link>_visual`` in group 2 (shown; no contacts, no mass: every link's
inertial is explicit). The scene adds, with :mod:`dm_control.mjcf`:

* a floor plane (z = 0, drawn :data:`FLOOR_HALF_SIZE` m each way; collides with the robot, the
  robot does not self-collide, because MuJoCo replaces each collision mesh by its convex hull
  and the hulls of non-adjacent links would touch),
* a site ``"tcp"`` at the tool frame ``tool0`` (``fusestatic="false"`` keeps the frame as a body),
* the laser tracker: a static body ``"laser_tracker"`` with a small visual sphere (no collision)
  and a site ``"tracker"`` at its centre, default position :data:`DEFAULT_TRACKER_POS` (m),
  about 1.5 m from the tool at the home pose,
* torque motors ``"<joint>_motor"`` on the 6 joints, gear 1, ``ctrlrange`` = the URDF effort
  limits (150 N m on the three base joints, 28 N m on the wrist),
* two lights (one overhead, one key light in front) and a camera ``"overview"`` on the arm,
* ``implicitfast`` integrator, 1 ms timestep, gravity on (-9.81 m/s^2 along z),
* joint damping: the URDF value, or :data:`DEFAULT_JOINT_DAMPING` (N m s/rad) where it is zero.

Files written: ``<out_dir>/ur5_scene.xml`` and ``<out_dir>/meshes/*.stl`` (names carry a hash of
the content; the XML uses ``meshdir="meshes"``, all paths relative).
"""

from __future__ import annotations

import importlib.metadata
import os
import re
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from pathlib import Path

import mujoco
import numpy as np

from robq_sim.checks import as_scalar, as_vector
from robq_sim.errors import ConfigError

__all__ = [
    "COLLISION_GROUP",
    "DEFAULT_JOINT_DAMPING",
    "DEFAULT_TRACKER_POS",
    "FLOOR_HALF_SIZE",
    "HOME_QPOS",
    "JOINT_NAMES",
    "MESH_SUBDIR",
    "SCENE_FILE",
    "TCP_SITE",
    "TOOL_BODY",
    "TRACKER_BODY",
    "TRACKER_SITE",
    "VISUAL_GROUP",
    "build_scene",
    "robot_package_dir",
    "scene_path",
    "urdf_effort_limits",
]

#: The six actuated joints, base to wrist.
JOINT_NAMES: tuple[str, ...] = (
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    "wrist_1_joint",
    "wrist_2_joint",
    "wrist_3_joint",
)
#: Home joint configuration (rad): tool 0.49 m in front of the base (+x), 0.43 m high,
#: pointing down; smallest singular value of the 6x6 site Jacobian about 0.22.
HOME_QPOS: tuple[float, ...] = (0.0, -np.pi / 2, np.pi / 2, -np.pi / 2, -np.pi / 2, 0.0)
#: Laser tracker position in the world (m): ~1.5 m from the tool at :data:`HOME_QPOS`.
DEFAULT_TRACKER_POS: tuple[float, float, float] = (1.95, 0.10, 0.80)
#: Viscous joint damping (N m s/rad) used where the URDF gives zero.
DEFAULT_JOINT_DAMPING = 0.1
#: Geom groups: MuJoCo's viewers show groups 0-2 and hide 3 by default.
VISUAL_GROUP = 2
COLLISION_GROUP = 3
#: Half side of the drawn floor (m); the plane collides everywhere whatever its drawn size.
FLOOR_HALF_SIZE = 1.0

SCENE_FILE = "ur5_scene.xml"
MESH_SUBDIR = "meshes"
TCP_SITE = "tcp"
TOOL_BODY = "tool0"
TRACKER_BODY = "laser_tracker"
TRACKER_SITE = "tracker"

_DIST = "example-robot-data"
_UR_SUBDIR = "cmeel.prefix/share/example-robot-data/robots/ur_description"
_URDF_REL = "urdf/ur5_robot.urdf"
_PACKAGE_MESH = re.compile(
    r"package://example-robot-data/robots/ur_description/meshes/ur5/collision/"
)
_PRECISION = 10


def robot_package_dir() -> Path:
    """The installed ``ur_description`` directory of example-robot-data (found at run time)."""
    try:
        dist = importlib.metadata.distribution(_DIST)
    except importlib.metadata.PackageNotFoundError as exc:
        raise ConfigError(f"{_DIST}: package not installed; pip install {_DIST}") from exc
    candidates = [Path(str(dist.locate_file(_UR_SUBDIR)))]
    # Fallback: any cmeel.prefix reachable from the files the distribution lists.
    for f in dist.files or ():
        s = str(f)
        if s.endswith(_URDF_REL) and "ur_description" in s:
            candidates.append(Path(str(dist.locate_file(f))).parents[1])
            break
    for c in candidates:
        if (c / _URDF_REL).is_file():
            return c.resolve()
    looked = [str(c) for c in candidates]
    raise ConfigError(f"{_DIST}: ur_description not found; looked in {looked}")


def urdf_effort_limits(urdf_text: str) -> dict[str, float]:
    """Joint name -> URDF ``<limit effort>`` (N m) for the joints that state one."""
    root = ET.fromstring(urdf_text)
    out: dict[str, float] = {}
    for joint in root.iter("joint"):
        limit = joint.find("limit")
        if limit is not None and "effort" in limit.attrib:
            out[joint.attrib["name"]] = float(limit.attrib["effort"])
    return out


def _urdf_damping(urdf_text: str) -> dict[str, float]:
    root = ET.fromstring(urdf_text)
    out: dict[str, float] = {}
    for joint in root.iter("joint"):
        dyn = joint.find("dynamics")
        if dyn is not None and "damping" in dyn.attrib:
            out[joint.attrib["name"]] = float(dyn.attrib["damping"])
    return out


def _mujoco_urdf(urdf_text: str) -> str:
    """URDF text MuJoCo can compile: no visuals, no gazebo/transmission, bare mesh names."""
    root = ET.fromstring(urdf_text)
    for tag in ("gazebo", "transmission"):
        for el in list(root.findall(tag)):
            root.remove(el)
    for link in root.findall("link"):
        for vis in list(link.findall("visual")):
            link.remove(vis)
    # The URDF roots the tree at a link named "world", which would clash with MuJoCo's world body.
    for link in list(root.findall("link")):
        if link.attrib.get("name") == "world":
            root.remove(link)
    for joint in list(root.findall("joint")):
        parent = joint.find("parent")
        if parent is not None and parent.attrib.get("link") == "world":
            root.remove(joint)
    for mesh in root.iter("mesh"):
        mesh.attrib["filename"] = _PACKAGE_MESH.sub("", mesh.attrib["filename"])
    mj = ET.Element("mujoco")
    ET.SubElement(
        mj, "compiler", {"fusestatic": "false", "discardvisual": "false", "strippath": "true"}
    )
    root.insert(0, mj)
    return ET.tostring(root, encoding="unicode")


def _robot_mjcf(pkg: Path) -> tuple[str, dict[str, bytes], str]:
    """(MJCF text of the robot compiled by MuJoCo, mesh assets by file name, raw URDF text)."""
    urdf_text = (pkg / _URDF_REL).read_text()
    mj_urdf = _mujoco_urdf(urdf_text)
    assets: dict[str, bytes] = {}
    for name in sorted(set(re.findall(r'filename="([^"]+\.stl)"', mj_urdf))):
        path = pkg / "meshes" / "ur5" / "collision" / name
        if not path.is_file():
            raise ConfigError(f"{_DIST}: collision mesh {name} not found at {path}")
        assets[name] = path.read_bytes()
    spec = mujoco.MjSpec.from_string(mj_urdf, assets=assets)
    spec.compile()
    return spec.to_xml(), assets, urdf_text


def _compose(
    robot_xml: str,
    assets: dict[str, bytes],
    urdf_text: str,
    tracker_pos: np.ndarray,
    joint_damping: float,
    timestep: float,
):
    from dm_control import mjcf  # imported lazily: only the build needs it

    root = mjcf.from_xml_string(robot_xml, assets=assets, model_dir="")
    root.model = "ur5_scene"
    root.compiler.angle = "radian"
    root.option.timestep = timestep
    root.option.integrator = "implicitfast"
    root.option.gravity = [0.0, 0.0, -9.81]

    # Robot geoms: collide with the floor only; give them stable names. Every link states its
    # inertial explicitly, so no geom (collision or visual) contributes mass.
    for body in root.find_all("body"):
        if body.inertial is None:
            raise ConfigError(f"URDF: link {body.name} has no <inertial>; its mass would come "
                              "from the geoms")
    for geom in root.find_all("geom"):
        body = geom.parent
        geom.name = f"{body.name}_collision" if geom.type == "mesh" else f"{body.name}_box"
        geom.contype = 1
        geom.conaffinity = 0
        geom.group = COLLISION_GROUP
        if geom.type == "mesh":
            # The same STL, shown: the default viewers hide group 3. No contacts, no mass.
            body.add(
                "geom",
                name=f"{body.name}_visual",
                type="mesh",
                mesh=geom.mesh,
                pos=geom.pos,
                quat=geom.quat,
                contype=0,
                conaffinity=0,
                group=VISUAL_GROUP,
                mass=0,
                material="robot",
            )

    efforts = urdf_effort_limits(urdf_text)
    damping = _urdf_damping(urdf_text)
    for name in JOINT_NAMES:
        joint = root.find("joint", name)
        if joint is None:
            raise ConfigError(f"URDF: joint {name} missing")
        d = damping.get(name, 0.0)
        joint.damping = d if d > 0 else joint_damping
        if name not in efforts:
            raise ConfigError(f"URDF: joint {name} has no <limit effort>")
        lim = efforts[name]
        root.actuator.add(
            "motor",
            name=name.replace("_joint", "_motor"),
            joint=joint,
            gear=[1.0],
            ctrllimited="true",
            ctrlrange=[-lim, lim],
        )

    tool = root.find("body", TOOL_BODY)
    if tool is None:
        raise ConfigError(f"URDF: body {TOOL_BODY} missing (needs fusestatic=false)")
    tool.add("site", name=TCP_SITE, pos=[0, 0, 0], size=[0.004], rgba=[1, 0, 0, 1], group=2)

    root.asset.add(
        "texture",
        name="grid",
        type="2d",
        builtin="checker",
        width=256,
        height=256,
        rgb1=[0.2, 0.3, 0.4],
        rgb2=[0.1, 0.15, 0.2],
    )
    root.asset.add("material", name="grid", texture="grid", texrepeat=[4, 4], reflectance=0.1)
    root.asset.add("material", name="robot", rgba=[0.7, 0.72, 0.75, 1], specular=0.3, shininess=0.3)
    root.worldbody.add("light", name="top", pos=[0, 0, 3], dir=[0, 0, -1], directional="true")
    # A key light in front of the arm, so that its sides are not black in a default viewer.
    root.worldbody.add(
        "light", name="key", pos=[1.5, -1.5, 2.0], dir=[-0.5, 0.5, -0.6], diffuse=[0.6, 0.6, 0.6]
    )
    root.worldbody.add(
        "geom",
        name="floor",
        type="plane",
        size=[FLOOR_HALF_SIZE, FLOOR_HALF_SIZE, 0.05],
        material="grid",
        contype=1,
        conaffinity=1,
    )
    tracker = root.worldbody.add("body", name=TRACKER_BODY, pos=list(map(float, tracker_pos)))
    tracker.add(
        "geom",
        name="tracker_head",
        type="sphere",
        size=[0.06],
        rgba=[0.9, 0.6, 0.1, 1],
        contype=0,
        conaffinity=0,
        group=1,
        mass=0,
    )
    tracker.add("site", name=TRACKER_SITE, pos=[0, 0, 0], size=[0.01], group=2)
    root.worldbody.add(
        "camera", name="overview", pos=[1.6, -1.6, 1.4], xyaxes=[0.7, 0.7, 0, -0.3, 0.3, 0.9]
    )
    return root


def build_scene(
    out_dir: Path,
    *,
    tracker_pos: Sequence[float] = DEFAULT_TRACKER_POS,
    joint_damping: float = DEFAULT_JOINT_DAMPING,
    timestep: float = 0.001,
) -> Path:
    """Write ``out_dir/ur5_scene.xml`` and ``out_dir/meshes/*.stl``; return the XML path.

    ``tracker_pos`` (3,) m: laser tracker position. ``joint_damping`` N m s/rad (used where the
    URDF damping is zero). ``timestep`` s. Stale ``.stl`` files in ``out_dir/meshes`` are removed.
    """
    tpos = as_vector("tracker_pos", tracker_pos, 3)
    damp = as_scalar("joint_damping", joint_damping, nonnegative=True)
    dt = as_scalar("timestep", timestep, positive=True)
    out_dir = Path(out_dir)
    pkg = robot_package_dir()
    robot_xml, assets, urdf_text = _robot_mjcf(pkg)
    root = _compose(robot_xml, assets, urdf_text, tpos, damp, dt)

    xml_text = root.to_xml_string(precision=_PRECISION, zero_threshold=1e-12)
    tree = ET.fromstring(xml_text)
    compiler = tree.find("compiler")
    if compiler is None:
        compiler = ET.Element("compiler")
        tree.insert(0, compiler)
    compiler.attrib["meshdir"] = MESH_SUBDIR
    # dm_control writes its root default class as class="/", which it cannot parse back.
    for el in tree.iter():
        if el.attrib.get("class") == "/":
            del el.attrib["class"]
    for default in list(tree.findall("default")):
        if all(len(c) == 0 and not c.attrib for c in default) and not default.attrib:
            tree.remove(default)
    compiler.attrib["fusestatic"] = "false"
    ET.indent(tree, space="  ")
    header = (
        "<!-- Generated by robq_sim.plants.arm_model.build_scene from example-robot-data "
        f"{importlib.metadata.version(_DIST)} (ur5_robot.urdf); do not edit. -->\n"
    )
    text = header + ET.tostring(tree, encoding="unicode") + "\n"

    mesh_dir = out_dir / MESH_SUBDIR
    mesh_dir.mkdir(parents=True, exist_ok=True)
    files = root.get_assets()
    for old in mesh_dir.glob("*.stl"):
        if old.name not in files:
            old.unlink()
    for name in sorted(files):
        data = files[name]
        target = mesh_dir / name
        if not target.is_file() or target.read_bytes() != data:
            target.write_bytes(data)
    xml_path = out_dir / SCENE_FILE
    xml_path.write_text(text)
    mujoco.MjModel.from_xml_path(str(xml_path))  # fail here, not later, if it does not compile
    return xml_path


def _cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "robq-sim" / "models"


def scene_path() -> Path:
    """Path of the scene XML: ``$ROBQ_SIM_MODELS/ur5_scene.xml`` if that variable is set, else the
    shipped ``<repo>/models/ur5_scene.xml``; if neither exists, build into
    ``~/.cache/robq-sim/models`` (or ``$XDG_CACHE_HOME/robq-sim/models``) and return that."""
    env = os.environ.get("ROBQ_SIM_MODELS")
    if env:
        p = Path(env).expanduser() / SCENE_FILE
        if p.is_file():
            return p
    shipped = Path(__file__).resolve().parents[2] / "models" / SCENE_FILE
    if shipped.is_file():
        return shipped
    cached = _cache_dir() / SCENE_FILE
    if cached.is_file():
        return cached
    return build_scene(_cache_dir())
