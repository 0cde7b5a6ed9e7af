"""The UR5 workspace for the decoupling map: tool positions, the joint-servo robot at each,
its singularity measures, and the payload variant.

Poses (:func:`workspace_poses`), all with the tool pointing down (the home orientation held):

- ``grid``: a cylindrical grid about the base axis, radius rho (m) x azimuth phi x height z;
- ``shoulder``: the tool approaching rho = d4 = 0.109 m at the home height, where the wrist
  lies in the plane through the base axis parallel to the shoulder axis (shoulder
  singularity). With the tool pointing down rho >= d4 at every pose: closer is unreachable;
- ``elbow``: rho growing at the home height until the arm is stretched (elbow singularity)
  and beyond (unreachable points are kept, with the reason);
- ``wrist``: with the tool pointing down the wrist singularity cannot be approached at all:
  q5 = -pi/2 at every such pose (joint 6's axis is vertical, joint 4's horizontal, and the
  wrist is singular when they align, q5 -> 0). This series therefore leaves the tool-down
  orientation on purpose: the home joint angles with q5 moved towards 0, the tool tilted by
  pi/2 + q5 from vertical, that orientation held.

Each pose is reached by continuation inverse kinematics from the home pose (targets 2 cm
apart along the way, each solve warm-started from the last, so the arm stays on the home
branch: elbow up, wrist down). A pose is skipped, with the reason recorded, when a target
is out of reach, IK does not converge, a joint leaves its range or the robot refuses the
pose as singular.

Singularity measures at a pose, from the 6x6 tool Jacobian J (m/rad, rad/rad):

- ``sigma_min``: the smallest singular value of the position Jacobian with the orientation
  held, 1 / sigma_max(G) with G = J^-1[:, :3] (6, 3) the joint motion per unit tool
  translation at fixed orientation (m/rad): it falls to 0 at every singularity that
  constrains the tool's translation (the 3x6 block J[:3] alone does not see the wrist);
- ``sigma_min_J6``: the smallest singular value of J; ``manipulability``: |det J|
  (Yoshikawa's sqrt(det J J') for a square J); ``sigma_min_Jp``: that of J[:3] (3, 6).
"""

from __future__ import annotations

import math
from dataclasses import replace
from functools import lru_cache
from typing import Any, NamedTuple

import numpy as np

from robq_sim.arrays import Array
from robq_sim.errors import RobqError

__all__ = [
    "DEFAULT_ARM",
    "PAYLOADS",
    "ArmSpec",
    "Payload",
    "PoseSpec",
    "atlas_poses",
    "home_position",
    "kinematics",
    "pose_plant",
    "registered_robots",
    "registered_servos",
    "workspace_poses",
]


#: Lateral offset of the UR5's wrist from the arm plane (d4, m): with the tool pointing
#: down the tool's distance from the base axis is at least this.
D4_M = 0.10915
#: Continuation IK: the largest step between successive targets (m).
_IK_STEP_M = 0.02
#: The robot's singular-pose guard for the map (smallest singular value of the 6x6 tool
#: Jacobian): lower than the plant's default 0.03 so the map can approach singularities;
#: below it the servo robot's IK steps become ill-conditioned and the pose is skipped.
MAP_SINGULAR_THRESHOLD = 0.005


class Payload(NamedTuple):
    """A payload on the flange: ``mass_kg``; a solid cylinder of ``radius_m`` and
    ``height_m`` on the tool axis, its centre of mass ``height_m / 2`` out from the flange.
    Inertia about its centre of mass: axial m r^2 / 2, transverse m (3 r^2 + h^2) / 12."""

    name: str
    mass_kg: float
    radius_m: float
    height_m: float

    @property
    def inertia(self) -> tuple[float, float, float]:
        m, r, h = self.mass_kg, self.radius_m, self.height_m
        t = m * (3.0 * r * r + h * h) / 12.0
        return (t, t, 0.5 * m * r * r)

    def describe(self) -> dict[str, Any]:
        return {"name": self.name, "mass_kg": self.mass_kg, "shape": "solid cylinder",
                "radius_m": self.radius_m, "height_m": self.height_m,
                "com_from_flange_m": self.height_m / 2.0,
                "inertia_kg_m2": list(self.inertia)}


#: 0 kg and 5 kg (the UR5's rated payload): a steel-like cylinder 8 cm across, 10 cm long.
PAYLOADS = {"0kg": Payload("0kg", 0.0, 0.0, 0.0), "5kg": Payload("5kg", 5.0, 0.04, 0.10)}


class ArmSpec(NamedTuple):
    """A robot and its servo architecture, as the scenario's ``[arm] robot`` and
    ``[arm] servo`` overrides (passed to :func:`robq_sim.plants.servo.servo_config_from_arm`)."""

    robot: str = "ur5"
    servo: str = "joint-pd"

    @property
    def label(self) -> str:
        return f"{self.robot}/{self.servo}"

    def overrides(self) -> dict[str, Any]:
        """The ``[arm]`` overrides of this slice (none for the default robot and servo, so
        the default plant is the scenario loader's unchanged)."""
        out: dict[str, Any] = {}
        if self.robot != DEFAULT_ARM.robot:
            out["robot"] = self.robot
        if self.servo != DEFAULT_ARM.servo:
            out["servo"] = self.servo
        return out


#: Today's robot and servo (the map's default slice).
DEFAULT_ARM = ArmSpec("ur5", "joint-pd")


def registered_robots() -> tuple[str, ...]:
    """The robots the plant knows (:data:`robq_sim.robots.ROBOTS`)."""
    from robq_sim.robots import ROBOTS

    return tuple(ROBOTS)


def registered_servos() -> tuple[str, ...]:
    """The servo architectures the plant knows (:data:`robq_sim.plants.servo.SERVO_ARCHITECTURES`)."""
    from robq_sim.plants.servo import SERVO_ARCHITECTURES

    return tuple(SERVO_ARCHITECTURES)


class PoseSpec(NamedTuple):
    """One map pose: ``name``, ``region`` (grid | shoulder | elbow | wrist), the tool
    target ``position_m`` (3,) (None for the wrist series, set by joint angles) or the
    joint angles ``qpos`` (6,) of a wrist-series pose."""

    name: str
    region: str
    position_m: tuple[float, float, float] | None
    qpos: tuple[float, ...] | None = None


def _cyl(rho: float, phi_deg: float, z: float) -> tuple[float, float, float]:
    ph = math.radians(phi_deg)
    return (round(rho * math.cos(ph), 6), round(rho * math.sin(ph), 6), z)


def workspace_poses(quick: bool = False) -> list[PoseSpec]:
    """The map's poses (module docstring): 60 grid points and 17 series points (full), or 8
    (quick: home, 3 grid points, one of each series and one unreachable point)."""
    from robq_sim.plants.arm_model import HOME_QPOS

    home_z = 0.431859
    poses: list[PoseSpec] = [PoseSpec("home", "grid", (0.4869, 0.10915, home_z))]
    if quick:
        poses += [PoseSpec("grid-r0.35-p60-z0.30", "grid", _cyl(0.35, 60.0, 0.30)),
                  PoseSpec("grid-r0.65-p-60-z0.05", "grid", _cyl(0.65, -60.0, 0.05)),
                  PoseSpec("grid-r0.50-p120-z0.55", "grid", _cyl(0.50, 120.0, 0.55)),
                  PoseSpec("shoulder-x0.030", "shoulder", (0.030, D4_M, home_z)),
                  PoseSpec("elbow-x0.78", "elbow", (0.78, D4_M, home_z)),
                  PoseSpec("elbow-x0.95", "elbow", (0.95, D4_M, home_z)),
                  _wrist(HOME_QPOS, -0.35)]
        return poses
    for z in (0.05, 0.30, 0.55):
        for phi in (-60.0, 0.0, 60.0, 120.0):
            for rho in (0.20, 0.35, 0.50, 0.65, 0.80):
                poses.append(PoseSpec(f"grid-r{rho:.2f}-p{phi:g}-z{z:.2f}", "grid", _cyl(rho, phi, z)))
    for x in (0.10, 0.05, 0.030, 0.015):
        poses.append(PoseSpec(f"shoulder-x{x:.3f}", "shoulder", (x, D4_M, home_z)))
    for x in (0.70, 0.74, 0.78, 0.79, 0.95):
        poses.append(PoseSpec(f"elbow-x{x:.2f}", "elbow", (x, D4_M, home_z)))
    for q5 in (-1.0, -0.6, -0.35, -0.2):
        poses.append(_wrist(HOME_QPOS, q5))
    return poses


#: The UR5's home tool distance from the base axis (m): the atlas scales its poses by the
#: slice's own over this.
_UR5_HOME_RHO = math.hypot(0.4869, 0.10915)


def atlas_poses(arm: ArmSpec = DEFAULT_ARM, quick: bool = False) -> list[PoseSpec]:
    """The atlas' poses of slice ``arm``, placed relative to its home tool position h (x, y,
    z) and scaled by s = |h_xy| / the UR5's (on the UR5 the series are the map's): ``home``; grid
    ``grid-in`` (0.7 |h_xy|, azimuth +60 deg, z - 0.13 s), ``grid-out`` (1.3 |h_xy|, -60 deg,
    z - 0.38 s), ``grid-back`` (|h_xy|, +120 deg, z + 0.12 s), ``grid-far`` (1.3 |h_xy|, +60 deg,
    z - 0.13 s), ``grid-near-low`` (0.7 |h_xy|, -60 deg, z - 0.38 s); shoulder ``shoulder-1``,
    ``shoulder-2`` (x scaled to 0.050 / 0.4869 and 0.030 / 0.4869 of h's, y and z held: the
    tool towards the base axis); elbow ``elbow-1``, ``elbow-2`` (x scaled by 0.74 / 0.4869 and
    0.78 / 0.4869: the arm stretching); wrist ``wrist-1``, ``wrist-2`` (the home joint angles
    with joint 5 at -0.35 and -0.20 rad). Quick: home and elbow-2."""
    h = home_position(arm)
    rho, phi, z = math.hypot(h[0], h[1]), math.degrees(math.atan2(h[1], h[0])), float(h[2])
    sc = rho / _UR5_HOME_RHO

    def cyl(r: float, dphi: float, dz: float) -> tuple[float, float, float]:
        p = _cyl(r, phi + dphi, 0.0)
        return (p[0], p[1], round(z + dz * sc, 6))

    def along_x(f: float) -> tuple[float, float, float]:
        return (round(float(h[0]) * f, 6), float(h[1]), z)

    home = PoseSpec("home", "grid", (float(h[0]), float(h[1]), z))
    elbow2 = PoseSpec("elbow-2", "elbow", along_x(0.78 / 0.4869))
    if quick:
        return [home, elbow2]
    q_home = tuple(_home_plant(arm).config.home_qpos)
    wrist = []
    for nm, q5 in (("wrist-1", -0.35), ("wrist-2", -0.20)):
        q = list(q_home)
        q[4] = q5
        wrist.append(PoseSpec(nm, "wrist", None, tuple(q)))
    return [home,
            PoseSpec("grid-in", "grid", cyl(0.7 * rho, 60.0, -0.13)),
            PoseSpec("grid-out", "grid", cyl(1.3 * rho, -60.0, -0.38)),
            PoseSpec("grid-back", "grid", cyl(rho, 120.0, 0.12)),
            PoseSpec("grid-far", "grid", cyl(1.3 * rho, 60.0, -0.13)),
            PoseSpec("grid-near-low", "grid", cyl(0.7 * rho, -60.0, -0.38)),
            PoseSpec("shoulder-1", "shoulder", along_x(0.050 / 0.4869)),
            PoseSpec("shoulder-2", "shoulder", along_x(0.030 / 0.4869)),
            PoseSpec("elbow-1", "elbow", along_x(0.74 / 0.4869)), elbow2, *wrist]


def _wrist(home: tuple[float, ...], q5: float) -> PoseSpec:
    q = list(home)
    q[4] = q5
    return PoseSpec(f"wrist-q5{q5:+.2f}", "wrist", None, tuple(q))


def _mount_payload(plant: Any, payload: Payload) -> None:
    """Mount ``payload`` on the UR5 scene's flange body (``tool0``, massless in the scene) in
    the plant's MuJoCo model, in memory: its mass, its centre of mass ``height_m / 2`` out
    along the tool axis, its principal inertia; the derived constants recomputed with
    ``mj_setConst``. The model equals, array for array, the one compiled from the scene
    with the payload written into tool0's ``<inertial>`` (tests/test_payload_mount.py)."""
    import mujoco

    m = plant.model
    bid = m.body("tool0").id
    if m.body_mass[bid] != 0.0 or np.any(m.body_ipos[bid] != 0.0):
        raise RobqError("payload: expected the scene's flange body tool0 massless at the flange, "
                        f"found mass {m.body_mass[bid]!r} kg at {m.body_ipos[bid].tolist()} m")
    m.body_mass[bid] = payload.mass_kg
    m.body_ipos[bid] = (0.0, 0.0, payload.height_m / 2.0)
    m.body_iquat[bid] = (1.0, 0.0, 0.0, 0.0)
    m.body_inertia[bid] = payload.inertia
    mujoco.mj_setConst(m, mujoco.MjData(m))


def _config(arm: ArmSpec, **fields: Any) -> Any:
    """The servo robot's config of the slice ``arm`` (its ``[arm]`` overrides), with the
    map's singular threshold and ``fields`` replaced."""
    from robq_sim.plants.servo import servo_config_from_arm
    from robq_sim.robots import robot_from_arm

    ov = arm.overrides()
    cfg = servo_config_from_arm(ov, 0.01, robot=robot_from_arm(ov))
    return replace(cfg, singular_threshold=MAP_SINGULAR_THRESHOLD, **fields)


def _plant(cfg: Any, scene: str | None = None) -> Any:
    """The servo plant of ``cfg``: its architecture's class (:func:`make_servo_plant`)."""
    from robq_sim.plants.servo import make_servo_plant

    return make_servo_plant(cfg, scene=scene)


@lru_cache(maxsize=8)
def _home_plant(arm: ArmSpec = DEFAULT_ARM) -> Any:
    return _plant(_config(arm))


def home_position(arm: ArmSpec = DEFAULT_ARM) -> Array:
    """The slice's home tool position (3,) m."""
    return np.asarray(_home_plant(arm).home_tool_position, dtype=float).copy()


def _reach(spec: PoseSpec, arm: ArmSpec = DEFAULT_ARM) -> tuple[Array, str]:
    """Joint angles (6,) at the pose (continuation IK from home), or (empty, reason)."""
    if spec.qpos is not None:
        return np.array(spec.qpos, dtype=float), ""
    assert spec.position_m is not None
    base = _home_plant(ArmSpec(arm.robot, DEFAULT_ARM.servo))  # the kinematics: any servo's
    target = np.array(spec.position_m, dtype=float)
    start = base.home_tool_position

    def cyl(p: Array) -> Array:
        return np.array([math.hypot(p[0], p[1]), math.atan2(p[1], p[0]), p[2]])

    c0, c1 = cyl(start), cyl(target)
    dphi = (c1[1] - c0[1] + math.pi) % (2.0 * math.pi) - math.pi
    dist = float(np.linalg.norm(target - start)) + abs(dphi) * max(c0[0], c1[0])
    n = max(1, math.ceil(dist / _IK_STEP_M))
    q = np.array(base.config.home_qpos, dtype=float)
    # the plant's IK with its one-line reasons: (target, q0, what, error) -> q
    solve = base.solve_target
    for i in range(1, n + 1):
        s = i / n
        rho, phi, z = c0[0] + s * (c1[0] - c0[0]), c0[1] + s * dphi, c0[2] + s * (c1[2] - c0[2])
        p = np.array([rho * math.cos(phi), rho * math.sin(phi), z]) if i < n else target
        try:
            q = solve(p, q, "pose", RobqError)
        except RobqError as exc:
            return np.zeros(0), str(exc).removeprefix("pose: ")
    return q, ""


def pose_plant(spec: PoseSpec, payload: Payload = PAYLOADS["0kg"],
               arm: ArmSpec = DEFAULT_ARM) -> tuple[Any, str]:
    """The servo robot of slice ``arm`` standing at the pose (its setpoint), with
    ``payload``: (ServoPlant, "") or (None, the reason it cannot stand there). The UR5's
    payload is mounted on its flange body (:func:`_mount_payload`); another robot's is added to its tool
    body's mass and inertia (:func:`robq_sim.identify.experiment.add_payload`)."""
    if spec.position_m is not None and math.hypot(spec.position_m[0], spec.position_m[1]) < D4_M \
            and arm.robot == "ur5":
        return None, (f"unreachable with the tool pointing down: {math.hypot(*spec.position_m[:2]):.4f} m "
                      f"from the base axis, at least d4 = {D4_M} m is needed")
    try:
        q, why = _reach(spec, arm)
        if why:
            return None, why
        cfg = _config(arm, home_qpos=tuple(float(v) for v in q))
        plant = _plant(cfg)
        if payload.mass_kg > 0 and arm.robot == "ur5":
            _mount_payload(plant, payload)
            plant.reset(np.zeros((3, 2)))  # the reset state of the loaded arm, as built
        elif payload.mass_kg > 0:
            from robq_sim.identify.experiment import Payload as ToolPayload
            from robq_sim.identify.experiment import add_payload

            add_payload(plant, ToolPayload(payload.mass_kg, payload.inertia))
        return plant, ""
    except RobqError as exc:
        return None, f"{type(exc).__name__}: {exc}"


def kinematics(plant: Any) -> dict[str, Any]:
    """Singularity measures (module docstring) at the plant's current pose, the joint
    angles q (rad), q5, and the wrist's distance from the base axis (m; None on an arm
    without the UR link names). With a non-square tool Jacobian (a redundant arm)
    ``sigma_min`` is that of J[:3] and ``manipulability`` sqrt(det J J')."""
    import mujoco

    m, d = plant.model, plant.data
    J = np.zeros((6, m.nv))
    mujoco.mj_jacSite(m, d, J[:3], J[3:], plant._site)
    s6 = np.linalg.svd(J, compute_uv=False)
    sp = np.linalg.svd(J[:3], compute_uv=False)
    try:  # the UR arms' link names
        wrist = d.xpos[m.body("wrist_2_link").id]
        shoulder = d.xpos[m.body("upper_arm_link").id]
        wrist_d: float | None = float(math.hypot(wrist[0], wrist[1]))
        reach: float | None = float(np.linalg.norm(wrist - shoulder))
    except KeyError:
        wrist_d = reach = None
    if J.shape[1] == 6:
        sG = np.linalg.svd(np.linalg.solve(J, np.eye(6))[:, :3], compute_uv=False)
        sigma, manip = float(1.0 / sG[0]), float(abs(np.linalg.det(J)))
    else:
        sigma, manip = float(sp[-1]), float(np.sqrt(abs(np.linalg.det(J @ J.T))))
    return {
        "sigma_min": sigma,
        "sigma_min_J6": float(s6[-1]),
        "sigma_min_Jp": float(sp[-1]),
        "manipulability": manip,
        "q": d.qpos.copy().tolist(),
        "q5": float(d.qpos[4]),
        "wrist_axis_distance_m": wrist_d,
        "reach_m": reach,
    }
