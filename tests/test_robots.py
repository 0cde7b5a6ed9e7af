"""Robots: the registry, the in-memory scenes, limits and sources, inertia checks and the
UR5 wrist correction, the redundant arm's null-space posture, your own URDF, and the
shipped arm-servo-<robot> scenarios."""

from __future__ import annotations

import dataclasses
import itertools
import math
import textwrap
from pathlib import Path

import mujoco
import numpy as np
import pyarrow as pa
import pytest
from test_table_hashes import table_digest  # NaN-aware: the bytes of every value

from robq_sim.errors import ConfigError
from robq_sim.plants.arm_model import HOME_QPOS, JOINT_NAMES, SCENE_FILE
from robq_sim.plants.servo import ServoConfig, ServoPlant
from robq_sim.plants.servo_ik import NewtonIK
from robq_sim.robots import ROBOTS, Robot, get_robot, inertia_problems, robot_from_arm
from robq_sim.robots.inertia import UR5_WRIST_FIXES, link_size
from robq_sim.robots.registry import derived_acceleration_limits, example_robot_data_dir
from robq_sim.robots.robot import computed_servo_gains
from robq_sim.runner import run

REPO = Path(__file__).resolve().parents[1]
NAMES = list(ROBOTS)
NEW_ARMS = ["ur3", "ur10", "z1", "panda"]


# ---------------------------------------------------------------- registry, errors
def test_unknown_robot_is_one_line_with_the_names_and_a_close_match() -> None:
    with pytest.raises(ConfigError) as e:
        get_robot("ur6")
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith("[arm].robot:")
    assert all(n in msg for n in NAMES) and "did you mean 'ur5'" in msg
    with pytest.raises(ConfigError, match="did you mean") as e2:
        get_robot("pandas")
    assert "'panda'" in str(e2.value)
    with pytest.raises(ConfigError) as e3:
        get_robot("kuka")
    assert "did you mean" not in str(e3.value)  # nothing close: no guess
    with pytest.raises(ConfigError, match=r"\[arm\]\.inertias: expected 'urdf' or 'corrected'"):
        get_robot("ur5", "measured")


@pytest.mark.parametrize("name", NAMES)
def test_each_robot_builds_with_limits_and_sources(name: str) -> None:
    r = get_robot(name)
    m = r.model()
    n = r.n_joints
    r.check_model(m)
    assert m.nu == n and m.site("tcp").id >= 0 and m.body("laser_tracker").id >= 0
    # the motors' ranges are the effort limits
    np.testing.assert_array_equal(m.actuator_ctrlrange[:, 1], r.effort_limits)
    for arr in (r.velocity_limits, r.acceleration_limits, r.effort_limits):
        assert arr.shape == (n,) and np.all(arr > 0) and np.all(np.isfinite(arr))
        with pytest.raises(ValueError):
            arr[0] = 1.0  # frozen: read-only arrays
    assert r.position_limits.shape == (n, 2)
    desc = r.describe()
    for fig in ("position_limits", "velocity_limits", "acceleration_limits", "effort_limits",
                "home_q", "kinematics, masses, inertias"):
        assert desc["sources"][fig], fig
    assert set(desc["joints"]) == set(r.joint_names)
    # the files come from the installed package, not a machine path
    assert r.urdf is not None and example_robot_data_dir() in r.urdf.parents


def test_default_ur5_is_the_shipped_scene_and_an_in_memory_build_equals_it() -> None:
    r = get_robot()
    assert r.name == "ur5" and r.inertias == "urdf" and r.scene_file is not None
    assert r.scene_file.name == SCENE_FILE and r.joint_names == JOINT_NAMES
    np.testing.assert_array_equal(r.home_q, HOME_QPOS)
    shipped = r.model()
    fresh = dataclasses.replace(r, scene_file=None).model()  # URDF -> MjSpec in memory
    assert fresh.nbody == shipped.nbody and fresh.njnt == shipped.njnt
    # The shipped XML holds 10 significant digits: agreement to 1e-9 relative.
    for field in ("body_mass", "body_inertia", "body_ipos", "body_pos", "body_quat",
                  "jnt_axis", "jnt_range", "actuator_ctrlrange", "dof_damping"):
        a, b = getattr(fresh, field), getattr(shipped, field)
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12, err_msg=field)
    # the same kinematics: the tool at home
    d1, d2 = mujoco.MjData(fresh), mujoco.MjData(shipped)
    for m, d in ((fresh, d1), (shipped, d2)):
        d.qpos[:] = HOME_QPOS
        mujoco.mj_kinematics(m, d)
    np.testing.assert_allclose(d1.site_xpos[fresh.site("tcp").id],
                               d2.site_xpos[shipped.site("tcp").id], atol=1e-12)


def test_shipped_ur5_gains_are_the_rule_rounded() -> None:
    # ServoConfig's UR5 gains came from kp = wn^2 I_jj, kv = 2 zeta wn I_jj - damping at home:
    # the rule on the shipped scene gives them to 3 significant digits (wrist 3's kp 329.x
    # was rounded to 330: within half a unit of the third digit, 0.2%).
    r = get_robot()
    stored = r.default_servo_gains()
    rule = computed_servo_gains(r)
    np.testing.assert_allclose(np.array(rule), np.array(stored), rtol=0.0035)
    assert ServoConfig().kp == stored[0] and ServoConfig().kv == stored[1]


def test_derived_acceleration_limits_are_effort_over_inertia_rounded_down() -> None:
    r = get_robot("z1")
    m = r.model()
    d = mujoco.MjData(m)
    d.qpos[:] = r.home_q
    mujoco.mj_forward(m, d)
    M = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, M)
    raw = r.effort_limits / (np.diag(M) + r.armature)
    acc = derived_acceleration_limits(r)
    np.testing.assert_array_equal(acc, r.acceleration_limits)
    assert np.all(acc <= raw) and np.all(acc > 0.9 * raw)  # 2 significant digits, down
    # the Panda's are Franka's published figures, not derived
    np.testing.assert_array_equal(get_robot("panda").acceleration_limits,
                                  [15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0])
    # the UR arms': the controller's 40 rad/s^2 (UR's client library), on every joint below
    # what the drive alone could give (the derived figure), so the figure is the binding one
    for name in ("ur5", "ur3", "ur10"):
        ur = get_robot(name)
        np.testing.assert_array_equal(ur.acceleration_limits, [40.0] * 6)
        assert "speedj" in ur.sources["acceleration_limits"]
        assert np.all(derived_acceleration_limits(ur) > ur.acceleration_limits), name


# ---------------------------------------------------------------- inertias
@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("inertias", ["urdf", "corrected"])
def test_every_link_inertia_is_valid_and_plausible(name: str, inertias: str) -> None:
    problems = inertia_problems(get_robot(name, inertias).model())
    if name == "ur5" and inertias == "urdf":
        # the known error: the three wrists, and only they
        assert sorted(p.link for p in problems) == ["wrist_1_link", "wrist_2_link", "wrist_3_link"]
        assert all("m R^2" in p.reason for p in problems)
    else:
        assert problems == [], problems


def test_ur5_wrist_correction_is_the_urdf_formula_with_r_006_and_menageries_values() -> None:
    # The URDF's wrist 1 moments are the solid-cylinder formula with r = 0.6 m (izz = m r^2/2
    # = 0.21942); with r = 0.06 m and h = 0.12 m it gives Menagerie's figures to 5 digits.
    mass, r, h = 1.219, 0.06, 0.12
    ixx = mass * (3 * r * r + h * h) / 12
    izz = mass * r * r / 2
    fix = UR5_WRIST_FIXES["wrist_1_link"].moments
    assert fix == (0.0025599, 0.0025599, 0.0021942)
    np.testing.assert_allclose([ixx, ixx, izz], fix, rtol=2e-5)  # Menagerie prints 5 digits
    np.testing.assert_allclose(mass * 0.6**2 / 2, 0.21942, rtol=1e-12)  # the URDF's error
    m = get_robot("ur5", "corrected").model()
    for link, f in UR5_WRIST_FIXES.items():
        b = m.body(link).id
        np.testing.assert_allclose(sorted(m.body_inertia[b]), sorted(f.moments), rtol=1e-12)
    # the wrist's own mass-matrix diagonal drops with the correction (the URDF's is ~5x)
    diag = {}
    for inert in ("urdf", "corrected"):
        mm = get_robot("ur5", inert).model()
        d = mujoco.MjData(mm)
        d.qpos[:] = HOME_QPOS
        mujoco.mj_forward(mm, d)
        M = np.zeros((6, 6))
        mujoco.mj_fullM(mm, d, M)
        diag[inert] = np.diag(M)
    assert diag["urdf"][3] > 4 * diag["corrected"][3]
    np.testing.assert_allclose(diag["urdf"][:3] - diag["corrected"][:3], 0, atol=0.25)


def _fresh(name: str) -> mujoco.MjModel:
    return get_robot(name).spec().compile()  # a model of our own: the tests edit it


def test_inertia_checker_fails_on_broken_input_and_not_on_scaled_correct_input() -> None:
    m = _fresh("ur10")
    b = m.body("forearm_link").id
    assert inertia_problems(m) == []
    saved = m.body_inertia[b].copy()
    m.body_inertia[b] = [1.0, 0.1, 0.1]  # I1 > I2 + I3: no rigid body has it
    assert [p.reason[:8] for p in inertia_problems(m)] == ["triangle"]
    m.body_inertia[b] = [0.01, -0.01, 0.01]
    assert "not positive" in inertia_problems(m)[0].reason
    m.body_inertia[b] = [0.01, 0.01, np.nan]
    assert "not positive" in inertia_problems(m)[0].reason
    m.body_inertia[b] = saved * 50  # valid tensor, far too large for the link's size
    assert "m R^2" in inertia_problems(m)[0].reason
    # Correct input at any scale of mass (and inertia with it) passes: the bound is m R^2.
    for s in (1e-8, 1e8):
        mm = _fresh("ur10")
        mm.body_mass[:] *= s
        mm.body_inertia[:] *= s
        assert inertia_problems(mm) == [], s
    # a thin rod (I1 + I2 = I3 up to rounding) is valid
    mm = _fresh("ur10")
    bb = mm.body("wrist_3_link").id
    mm.body_inertia[bb] = [1e-4, 1e-4 * (1 + 1e-15), 2e-4]
    assert inertia_problems(mm) == []


def test_plausibility_size_is_the_geometry_or_the_frames() -> None:
    m = get_robot("z1").model()
    b_geom = m.body("link02").id  # has cylinders
    b_none = m.body("link01").id  # no collision geometry
    assert link_size(m, b_geom) > 0.2  # a 0.35 m link
    assert 0.05 < link_size(m, b_none) < 0.2


# ---------------------------------------------------------------- the arms move
@pytest.fixture(scope="module", params=NAMES)
def servo(request: pytest.FixtureRequest) -> ServoPlant:
    return ServoPlant(ServoConfig(robot=get_robot(request.param)))


def _dead_band_mm(p: ServoPlant) -> float:
    """Tool offset (mm) the dry friction can hold against the PD servos: sum over joints of
    frictionloss_j / kp_j (rad) times the reach bound (m), with a factor 2 for the soft
    dry-friction model."""
    cfg = p.config
    return 2.0 * float(np.sum(np.array(cfg.frictionloss) / np.array(cfg.kp))) * p.robot.reach * 1e3


def test_each_robot_holds_home_under_gravity_compensation(servo: ServoPlant) -> None:
    servo.reset(np.zeros((3, 2)))
    q0 = servo.qpos
    for _ in range(100):  # 1 s
        servo.step(np.zeros(3))
    drift = float(np.max(np.abs(servo.axis_states()[:, 0])))
    assert drift < _dead_band_mm(servo), drift
    assert float(np.max(np.abs(servo.qpos - q0))) < 1e-3
    assert servo.clip_count == 0


@pytest.mark.parametrize("name", ["ur3", "panda"])
def test_without_gravity_compensation_the_arm_sags(name: str) -> None:
    # the hold test can fail: the same servos without the gravity feed-forward sag
    p = ServoPlant(ServoConfig(robot=get_robot(name), gravity_compensation=False))
    p.reset(np.zeros((3, 2)))
    for _ in range(100):
        p.step(np.zeros(3))
    assert float(np.max(np.abs(p.axis_states()[:, 0]))) > _dead_band_mm(p)


def test_each_robot_reaches_a_cartesian_target(servo: ServoPlant) -> None:
    servo.reset(np.zeros((3, 2)))
    u = np.array([5.0, -3.0, 4.0])  # mm from the setpoint
    for _ in range(150):  # 1.5 s: several time constants of the slowest axis
        servo.step(u)
    err = servo.axis_states()[:, 0] - u
    assert float(np.max(np.abs(err))) < _dead_band_mm(servo) + 0.01, err
    assert servo.orientation_error() < 1e-3
    assert servo.last_ik is not None and servo.last_ik.converged


# ---------------------------------------------------------------- null-space posture
def _panda_ik(posture: np.ndarray | None) -> tuple[NewtonIK, np.ndarray, np.ndarray]:
    r = get_robot("panda")
    m = r.model()
    d = mujoco.MjData(m)
    d.qpos[:] = r.home_q
    mujoco.mj_kinematics(m, d)
    sid = m.site("tcp").id
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, d.site_xmat[sid])
    ik = NewtonIK(m, "tcp", quat, tol_m=1e-9, tol_rad=1e-9, max_iter=50, posture=posture)
    return ik, d.site_xpos[sid].copy(), r.home_q.copy()


def _null_error(ik: NewtonIK, q: np.ndarray, home: np.ndarray) -> float:
    m, d = ik.model, mujoco.MjData(ik.model)
    d.qpos[:] = q
    mujoco.mj_kinematics(m, d)
    mujoco.mj_comPos(m, d)
    J = np.zeros((6, m.nv))
    mujoco.mj_jacSite(m, d, J[:3], J[3:], ik.site_id)
    g = home - q
    return float(np.linalg.norm(g - np.linalg.pinv(J) @ (J @ g)))


def test_panda_posture_task_reaches_the_target_and_the_posture_error_decreases() -> None:
    home = get_robot("panda").home_q.copy()
    ik, target, _ = _panda_ik(home)
    plain, _, _ = _panda_ik(None)
    # Start from a pose off the home posture with the tool at the same target: move the
    # elbow (joint 3) and let the plain IK put the tool back.
    q_start = home.copy()
    q_start[2] += 0.4
    q = plain.solve(target, q_start).q
    e0 = _null_error(ik, q, home)
    assert e0 > 0.1
    errors = [e0]
    q_plain = q.copy()
    for _ in range(20):  # 20 control periods of the same target
        res = ik.solve(target, q)
        assert res.converged and res.residual_m < 1e-9  # the tool target reached every time
        q = res.q
        errors.append(_null_error(ik, q, home))
        res_plain = plain.solve(target, q_plain)
        q_plain = res_plain.q
    assert all(b < a for a, b in itertools.pairwise(errors))  # decreasing
    assert errors[-1] < 1e-3 * e0  # about (1 - 0.5)^20
    # without the posture task the redundant joints stay where they are
    assert _null_error(plain, q_plain, home) == pytest.approx(e0, rel=1e-6)


@pytest.mark.parametrize("posture", [True, False])
def test_panda_compiled_ik_gives_a_fresh_python_solvers_bits(posture: bool) -> None:
    # The seven-joint IK (with and without the null-space posture) in one compiled call
    # against a fresh solver on the Python loop, along a chain of targets (warm starts,
    # every 7th from a start the data does not hold, every 11th ten times farther): the
    # same q, iterations and residuals, bit for bit; the posture step ran (planted check:
    # the posture moves q off the plain solution).
    home = get_robot("panda").home_q.copy()
    ik, target0, q = _panda_ik(home if posture else None)
    assert ik._compiled is not None  # numpy's OpenBLAS here: the compiled path is tested
    gen = np.random.default_rng(9)
    for k in range(60):
        target = target0 + gen.uniform(-3e-3, 3e-3, 3) * (10.0 if k % 11 == 0 else 1.0)
        q0 = q if k % 7 else q + 1e-3
        got = ik.solve(target, q0)
        fresh, _, _ = _panda_ik(home if posture else None)
        fresh.compiled = False
        want = fresh.solve(target, q0)
        assert got.q.tobytes() == want.q.tobytes()
        assert (got.iterations, got.residual_m, got.residual_rad, got.converged) == \
            (want.iterations, want.residual_m, want.residual_rad, want.converged)
        q = got.q
    plain, _, _ = _panda_ik(None)
    moved = plain.solve(target, q0).q.tobytes() != ik.solve(target, q0).q.tobytes()
    assert moved is posture


def test_mink_refuses_a_redundant_arm() -> None:
    with pytest.raises(ConfigError, match="ik_solver: 'mink' expected a six-joint arm"):
        ServoPlant(ServoConfig(robot=get_robot("panda"), ik_solver="mink"))


# ---------------------------------------------------------------- your own URDF
def _ur3_urdf() -> Path:
    return example_robot_data_dir() / "ur_description" / "urdf" / "ur3_robot.urdf"


def _scenario(tmp_path: Path, arm_lines: str, steps: int = 20) -> Path:
    base = (REPO / "robq_sim" / "scenarios" / "arm-servo-ur3.toml").read_text()
    base = base.replace('robot = "ur3"\n', textwrap.dedent(arm_lines))
    p = tmp_path / "mine.toml"
    p.write_text(base.replace("steps = 1000", f"steps = {steps}"))
    return p


UR3_LINES = f"""\
urdf = "{_ur3_urdf()}"
tool_link = "tool0"
home_qpos = [0.0, -1.5707963267948966, 1.5707963267948966, -1.5707963267948966, -1.5707963267948966, 0.0]
joint_effort_limits_Nm = [56.0, 56.0, 28.0, 12.0, 12.0, 12.0]
"""


def test_urdf_key_runs_the_ur3_urdf_given_as_a_path(tmp_path: Path) -> None:
    path = _scenario(tmp_path, UR3_LINES)
    r = run(str(path), seed=3, figures=False, progress=False)
    assert r.table.num_rows == 3 * 20 + 3
    assert r.summary["containment_rate"] == 1.0
    assert r.summary["arm"]["config"]["robot"].startswith("urdf ")
    # With the registry UR3's drive values and tracker place it is the registry's UR3 (the
    # same URDF, effort limits, gains by the same rule): the same table, bit for bit.
    ur3 = get_robot("ur3")
    same = UR3_LINES + (f"armature = {ur3.armature.tolist()}\n"
                        f"joint_damping = {ur3.damping.tolist()}\n"
                        f"frictionloss = {ur3.frictionloss.tolist()}\n"
                        f"tracker_position_m = {ur3.tracker_pos.tolist()}\n"
                        f"servo_kp = {list(ur3.default_servo_gains()[0])}\n"
                        f"servo_kv = {list(ur3.default_servo_gains()[1])}\n")
    r = run(str(_scenario(tmp_path, same)), seed=3, figures=False, progress=False)
    ref = run(str(_scenario(tmp_path, 'robot = "ur3"\n')), seed=3, figures=False, progress=False)
    assert table_digest(r.table) == table_digest(ref.table)


def test_urdf_robot_reads_the_files_limits_and_derives_acceleration() -> None:
    r = robot_from_arm({"urdf": str(_ur3_urdf()), "tool_link": "tool0", "home_qpos": list(HOME_QPOS)})
    np.testing.assert_array_equal(r.velocity_limits, [2.16, 2.16, 3.15, 3.2, 3.2, 3.2])
    np.testing.assert_array_equal(r.effort_limits, [330.0, 330.0, 150.0, 54.0, 54.0, 54.0])
    assert r.shoulder_link == "upper_arm_link"  # the body the second joint moves (as the UR's)
    assert np.all(np.isfinite(r.acceleration_limits))
    assert "derived" in r.sources["acceleration_limits"]


@pytest.mark.parametrize(("arm", "message"), [
    ({"urdf": "no/such.urdf", "tool_link": "tool0", "home_qpos": [0.0] * 6},
     r"^\[arm\]\.urdf: file not found"),
    ({"urdf": "URDF", "home_qpos": [0.0] * 6}, r"^\[arm\]\.tool_link: expected"),
    ({"urdf": "URDF", "tool_link": "tool0"}, r"^\[arm\]\.home_qpos: expected the home"),
    ({"urdf": "URDF", "tool_link": "hand", "home_qpos": list(HOME_QPOS)},
     r"^\[arm\]\.tool_link: expected a link of the robot, found 'hand'"),
    ({"urdf": "URDF", "tool_link": "tool0", "home_qpos": [0.0] * 5},
     r"^\[arm\]\.home_qpos: expected 6 joint angles"),
    ({"urdf": "URDF", "tool_link": "tool0", "home_qpos": list(HOME_QPOS),
      "joint_velocity_limits_rad_s": [1.0, 2.0]}, r"^\[arm\]\.joint_velocity_limits_rad_s: expected a list of 6"),
    ({"urdf": "URDF", "tool_link": "tool0", "home_qpos": list(HOME_QPOS),
      "joints": ["shoulder_pan_joint", "nope"]}, r"^\[arm\]\.joints: \['nope'\] are not movable"),
    ({"urdf": "URDF", "robot": "ur3", "tool_link": "tool0", "home_qpos": list(HOME_QPOS)},
     r"^\[arm\]\.robot: expected either robot or urdf"),
    ({"robot": "ur3", "tool_link": "tool0"}, r"^\[arm\]\.tool_link: applies to urdf"),
    ({"robot": "ur3", "joint_effort_limits_Nm": [1.0, 1.0, 1.0, 1.0, 1.0, -1.0]},
     r"^\[arm\]\.joint_effort_limits_Nm: expected 6 positive"),
    ({"robot": "ur3", "joint_position_limits_rad": [[0, 1]] * 5},
     r"^\[arm\]\.joint_position_limits_rad: expected 6 pairs"),
])
def test_robot_keys_bad_input_is_one_line(arm: dict, message: str) -> None:
    arm = {k: (str(_ur3_urdf()) if v == "URDF" else v) for k, v in arm.items()}
    with pytest.raises(ConfigError, match=message) as e:
        robot_from_arm(arm)
    assert "\n" not in str(e.value)


def test_robot_key_needs_the_joint_servo(tmp_path: Path) -> None:
    text = (REPO / "robq_sim" / "scenarios" / "arm.toml").read_text()
    p = tmp_path / "bad.toml"
    p.write_text(text.replace("[arm]\n", '[arm]\nrobot = "ur3"\n'))
    with pytest.raises(ConfigError, match=r"need inner_loop = \"joint-servo\""):
        run(str(p), seed=1, steps=2, figures=False, progress=False)


def test_a_user_robot_is_a_robot() -> None:
    assert isinstance(robot_from_arm({"robot": "z1"}), Robot)
    lowered = robot_from_arm({"robot": "ur10", "joint_velocity_limits_rad_s": [1.0] * 6})
    np.testing.assert_array_equal(lowered.velocity_limits, np.ones(6))
    assert lowered.sources["velocity_limits"] == "scenario [arm].joint_velocity_limits_rad_s"
    assert get_robot("ur10").velocity_limits[0] == 2.16  # the registry's is unchanged


# ---------------------------------------------------------------- shipped scenarios
@pytest.mark.parametrize("name", NEW_ARMS)
def test_shipped_robot_scenario_is_deterministic_for_a_seed(name: str) -> None:
    a = run(f"arm-servo-{name}", seed=3, steps=40, figures=False, progress=False)
    b = run(f"arm-servo-{name}", seed=3, steps=40, figures=False, progress=False)
    assert table_digest(a.table) == table_digest(b.table)
    c = run(f"arm-servo-{name}", seed=4, steps=40, figures=False, progress=False)
    assert table_digest(c.table) != table_digest(a.table)  # the seed matters
    assert a.summary["containment_rate"] == 1.0
    assert a.summary["arm"]["config"]["robot"].startswith(name)
    assert isinstance(a.table, pa.Table) and len(a.summary["arm"]["config"]["kp"]) == (
        get_robot(name).n_joints)
    assert math.isfinite(a.summary["J_o"])


def test_mjcf_key_loads_a_robot_written_as_mjcf(tmp_path: Path) -> None:
    # The Z1 written as a plain MJCF (its primitive geoms; the scene's own elements removed)
    # loads through [arm] mjcf with the same kinematics and masses as the registry's Z1.
    ref = get_robot("z1")
    s = ref.spec()
    for g in list(s.geoms):
        if g.type == mujoco.mjtGeom.mjGEOM_MESH or g.name == "floor":
            s.delete(g)
    for el in [*s.meshes, *s.actuators, *s.lights, s.body("laser_tracker"), s.site("tcp")]:
        s.delete(el)
    path = tmp_path / "z1.xml"
    path.write_text(s.to_xml())
    arm = {"mjcf": str(path), "tool_link": "gripperStator", "home_qpos": ref.home_q.tolist()}
    with pytest.raises(ConfigError, match=r"^\[arm\]\.joint_velocity_limits_rad_s: expected 6 "
                                          r"limits \(rad/s\): z1.xml states none"):
        robot_from_arm(arm)
    arm |= {"joint_velocity_limits_rad_s": ref.velocity_limits.tolist(),
            "joint_effort_limits_Nm": ref.effort_limits.tolist()}
    mine = robot_from_arm(arm)
    # MjSpec.to_xml prints 6 significant digits: agreement to 1e-5 relative.
    np.testing.assert_allclose(mine.position_limits, ref.position_limits, rtol=1e-5)
    m1, m2 = mine.model(), ref.model()
    d1, d2 = mujoco.MjData(m1), mujoco.MjData(m2)
    for m, d in ((m1, d1), (m2, d2)):
        d.qpos[:] = ref.home_q
        mujoco.mj_kinematics(m, d)
    np.testing.assert_allclose(d1.site_xpos[m1.site("tcp").id], d2.site_xpos[m2.site("tcp").id],
                               atol=1e-5)
    np.testing.assert_allclose(sorted(m1.body_mass), sorted(m2.body_mass), rtol=1e-5)
