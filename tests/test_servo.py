"""The joint-servo UR5: determinism, torque limits, step response, orientation, IK, bad input."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from robq_sim.errors import ConfigError, DivergenceError, InputError
from robq_sim.plants.arm import ArmPlant
from robq_sim.plants.bandwidth import bandwidth_3db
from robq_sim.plants.servo import ServoConfig, ServoPlant
from robq_sim.plants.servo_ik import MinkIK, NewtonIK
from robq_sim.plants.servo_tuning import (
    fit_second_order,
    frequency_response,
    step_study,
    zoh_step_response,
)
from robq_sim.robots import robot_from_arm

#: The per-axis model's sqrt(a) (rad/s) for X, Y, Z: the order the servo bandwidths aim at.
TARGET_SQRT_A = (math.sqrt(1172.5), math.sqrt(536.8), math.sqrt(2285.8))


@pytest.fixture(scope="module")
def plant() -> ServoPlant:
    return ServoPlant()


@pytest.fixture(scope="module")
def study(plant: ServoPlant):
    return step_study(plant, amp_mm=1.0, n=60)


def _commands(n: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-2.0, 2.0, (n, 3))


# ----------------------------------------------------------------------------- interface
def test_public_interface_covers_arm_plant(plant: ServoPlant) -> None:
    arm_names = {n for n in dir(ArmPlant) if not n.startswith("_")}
    missing = sorted(n for n in arm_names if not hasattr(plant, n))
    assert missing == []
    for extra in ("joint_targets", "filtered_targets", "servo_torques"):
        assert getattr(plant, extra).shape == (6,)


def test_model_has_position_servos_with_urdf_effort_limits(plant: ServoPlant) -> None:
    m = plant.model
    cfg = plant.config
    assert m.nu == 6
    assert np.all(m.actuator_biastype == mujoco.mjtBias.mjBIAS_AFFINE)
    assert np.all(m.actuator_dyntype == mujoco.mjtDyn.mjDYN_FILTEREXACT)
    np.testing.assert_array_equal(m.actuator_dynprm[:, 0], cfg.filter_tau)
    np.testing.assert_array_equal(m.actuator_gainprm[:, 0], cfg.kp)
    np.testing.assert_array_equal(-m.actuator_biasprm[:, 1], cfg.kp)
    np.testing.assert_array_equal(-m.actuator_biasprm[:, 2], cfg.kv)
    np.testing.assert_array_equal(m.actuator_forcerange[:, 1], [150, 150, 150, 28, 28, 28])
    np.testing.assert_array_equal(m.dof_armature, cfg.armature)
    np.testing.assert_array_equal(m.dof_damping, cfg.damping)
    np.testing.assert_array_equal(m.dof_frictionloss, cfg.frictionloss)
    assert m.jnt_actgravcomp.all()


# ----------------------------------------------------------------------------- determinism
def test_same_inputs_give_bit_identical_runs() -> None:
    cfg = ServoConfig(force_bound=2.0)
    runs = []
    for _ in range(2):
        p = ServoPlant(cfg)
        rng = np.random.default_rng(7)
        p.set_external_force_sampler(lambda k, t, rng=rng: rng.uniform(-1.0, 1.0, 3))
        p.reset(np.array([[1.0, 5.0], [-0.5, 0.0], [0.3, -2.0]]))
        xs = p.run(_commands(100, 3))
        runs.append((xs, p.qpos, p.qvel, p.torques, p.filtered_targets, p.joint_targets))
    for a, b in zip(runs[0], runs[1], strict=True):
        assert np.array_equal(a, b)


def test_disabling_floor_contact_changes_nothing() -> None:
    # The floor is the only thing the robot could touch; at these poses it never does.
    out = []
    for contacts in (False, True):
        p = ServoPlant(ServoConfig(contacts=contacts))
        xs = p.run(_commands(50, 1))
        assert p.data.ncon == 0
        out.append((xs, p.qpos))
    assert np.array_equal(out[0][0], out[1][0])
    assert np.array_equal(out[0][1], out[1][1])


# ----------------------------------------------------------------------------- torques
@pytest.mark.parametrize("each_step", [False, True])
def test_torques_stay_within_forcerange_and_clipping_is_flagged(each_step: bool) -> None:
    # The velocity limit off (100 rad/s): a rate-limited command would not reach the torques.
    fast = robot_from_arm({"joint_velocity_limits_rad_s": [100.0] * 6})
    p = ServoPlant(ServoConfig(check_each_physics_step=each_step, robot=fast))
    lim = p.torque_limits
    seen_sat = False
    big = np.array([40.0, -40.0, 40.0])  # mm: far beyond what the servos follow within limits
    for _ in range(30):
        p.step(big)
        assert np.all(np.abs(p.servo_torques) <= lim)
        assert np.all(np.abs(p.torques) <= lim)
        seen_sat |= bool(p.saturated.any())
    assert seen_sat
    assert p.clip_count == int(p.clip_counts.sum()) > 0
    # A small command never saturates (tamper check of the flag: it is not always on).
    p.reset(np.zeros((3, 2)))
    for _ in range(30):
        p.step(np.array([0.5, 0.5, 0.5]))
        assert not p.saturated.any()


# ----------------------------------------------------------------------------- response
def test_one_mm_step_settles_within_the_friction_dead_band() -> None:
    # Dry friction f_j holds joint j anywhere within f_j / kp_j of its target: the tool can
    # stop up to sum_j |J_ij| f_j / kp_j away (plus 1 um for the decaying transient).
    for fl in ((0.0,) * 6, ServoConfig().frictionloss):
        p = ServoPlant(ServoConfig(frictionloss=fl))
        J = p._jac()[:3].copy()
        dead_mm = np.abs(J) @ (np.array(fl) / np.array(p.config.kp)) * 1000.0 + 1e-3
        for j in range(3):
            p.reset(np.zeros((3, 2)))
            u = np.zeros(3)
            u[j] = 1.0
            for _ in range(150):
                p.step(u)
            err = p.axis_states()[:, 0] - u
            assert np.all(np.abs(err) <= dead_mm), (fl, j, err, dead_mm)
            assert np.all(np.abs(p.axis_states()[:, 1]) < 0.05)  # mm/s: at rest


def test_step_response_bandwidth_is_of_the_order_of_sqrt_a(study) -> None:
    # "Of the order of": the fitted model's -3 dB bandwidth within a factor 1.5 of the paper's
    # sqrt(a) (the tuning puts it at 0.9-1.05 of it). The fit must describe the data (NRMSE
    # < 5% of the response range; friction and coupling make it imperfect).
    for fit, target in zip(study.fits, TARGET_SQRT_A, strict=True):
        assert target / 1.5 <= fit.bandwidth <= target * 1.5
        assert fit.nrmse < 0.05


def test_sine_tests_agree_with_the_step_fit(plant: ServoPlant, study) -> None:
    # Two independent measurements of the -3 dB bandwidth: sine tests (gain read off the
    # response) and the step fit. They differ by the fit's model error: within 15%.
    omega = np.geomspace(8.0, 100.0, 10)
    for j, (fit, target) in enumerate(zip(study.fits, TARGET_SQRT_A, strict=True)):
        fr = frequency_response(plant, j, omega, periods=3, settle=1)
        assert target / 1.5 <= fr.bandwidth <= target * 1.5
        assert fr.bandwidth == pytest.approx(fit.bandwidth, rel=0.15)


def test_cross_coupling_is_real_but_bounded_at_home(study) -> None:
    # Joint PD servos couple the axes (this is what the plant is for): some cross response
    # exists, and at the home pose none exceeds the on-axis step.
    off = study.cross_pct[~np.eye(3, dtype=bool)]
    assert off.max() > 1.0
    assert off.max() < 100.0


def test_orientation_is_held(plant: ServoPlant, study) -> None:
    assert study.orientation_max < 2e-3  # rad, transient during a 1 mm step
    plant.reset(np.zeros((3, 2)))
    for _ in range(150):
        plant.step(np.array([1.0, -1.0, 1.0]))
    assert plant.orientation_error() < 1e-4  # rad, at rest (friction dead band of the wrist)


def test_command_filter_is_first_order_with_the_stated_time_constant(plant: ServoPlant) -> None:
    plant.reset(np.zeros((3, 2)))
    q0 = plant.filtered_targets
    plant.step(np.array([1.0, 0.0, 0.0]))
    qt = plant.joint_targets
    T, tau = plant.config.control_period, plant.config.filter_tau
    expected = q0 + (qt - q0) * (1.0 - math.exp(-T / tau))
    # filterexact integrates act' = (ctrl - act) / tau exactly per physics step.
    np.testing.assert_allclose(plant.filtered_targets, expected, rtol=0, atol=1e-12)


def test_fit_recovers_a_known_second_order_system() -> None:
    y = zoh_step_response(1172.5, 46.2, 0.01, 60)
    fit = fit_second_order(y, 0.01)
    assert fit.a == pytest.approx(1172.5, rel=1e-6)
    assert fit.b == pytest.approx(46.2, rel=1e-6)
    # -3 dB of a / (s^2 + b s + a) checked against the transfer function directly.
    w = fit.bandwidth
    h = abs(fit.a / complex(fit.a - w * w, fit.b * w))
    assert h == pytest.approx(1.0 / math.sqrt(2.0), rel=1e-9)
    assert bandwidth_3db(1.0, math.sqrt(2.0)) == pytest.approx(1.0)


# ----------------------------------------------------------------------------- IK
def test_ik_solvers_reach_targets_and_agree(plant: ServoPlant) -> None:
    rng = np.random.default_rng(11)
    q0 = plant.joint_targets
    newton = plant.ik
    assert isinstance(newton, NewtonIK)
    mink_ik = MinkIK(plant.model, "tcp", newton.quat_ref, tol_m=1e-9, tol_rad=1e-9, max_iter=50)
    d = mujoco.MjData(plant.model)
    ref = newton.quat_ref
    for _ in range(20):
        target = plant.setpoint + rng.uniform(-0.02, 0.02, 3)
        r1 = newton.solve(target, q0)
        r2 = mink_ik.solve(target, q0)
        assert r1.converged and r2.converged
        for q in (r1.q, r2.q):
            d.qpos[:] = q
            mujoco.mj_kinematics(plant.model, d)
            # Independent check by forward kinematics: 1 nm, 1 nrad (the tolerances).
            assert np.linalg.norm(d.site_xpos[plant._site] - target) < 1e-9
            quat = np.zeros(4)
            mujoco.mju_mat2Quat(quat, d.site_xmat[plant._site])
            e = np.zeros(3)
            mujoco.mju_subQuat(e, ref, quat)
            assert np.linalg.norm(e) < 1e-9
        # Same branch, same answer: a 1 nm residual is ~1e-8 rad in joint space here.
        np.testing.assert_allclose(r1.q, r2.q, rtol=0, atol=1e-7)


# ----------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("kp", (1.0, 1.0, 1.0, 1.0, 1.0, -1.0)),
        ("kv", (0.0,) * 6),
        ("kp", (1.0,) * 5),
        ("filter_tau", -0.001),
        ("armature", (0.1,) * 5 + (-0.1,)),
        ("damping", (float("nan"),) * 6),
        ("frictionloss", (-1.0,) * 6),
        ("gravity_compensation", "yes"),
        ("contacts", 1),
        ("check_each_physics_step", None),
        ("ik_solver", "jacobian-transpose"),
        ("ik_tol_m", 0.0),
        ("ik_tol_rad", -1.0),
        ("ik_max_iter", 0),
        ("ik_max_iter", 2.5),
        ("physics_dt", 0.0),
        ("control_period", 0.0105),
        ("force_bound", -1.0),
        ("home_qpos", (0.0,) * 5),
        ("setpoint", (0.0, float("inf"), 0.0)),
        ("singular_threshold", 0.0),
    ],
)
def test_bad_config_raises_config_error_naming_the_field(field: str, value: object) -> None:
    with pytest.raises(ConfigError, match=f"^{field}:"):
        ServoConfig(**{field: value})


def test_unreachable_setpoint_and_singular_home_are_config_errors() -> None:
    with pytest.raises(ConfigError, match=r"^setpoint: unreachable"):
        ServoPlant(ServoConfig(setpoint=(2.0, 0.0, 0.5)))
    with pytest.raises(ConfigError, match=r"^home_qpos: near-singular"):
        ServoPlant(ServoConfig(home_qpos=(0.0, -math.pi / 2, 0.0, -math.pi / 2, -math.pi / 2, 0.0)))


def test_check_reachable(plant: ServoPlant) -> None:
    plant.check_reachable(plant.setpoint + np.array([0.05, 0.0, 0.0]), "waypoint")
    with pytest.raises(ConfigError, match=r"^waypoint: unreachable"):
        plant.check_reachable(np.array([0.0, 0.0, 2.0]), "waypoint")
    plant.reset(np.zeros((3, 2)))


def test_unreachable_command_is_a_divergence_at_its_step(plant: ServoPlant) -> None:
    plant.reset(np.zeros((3, 2)))
    plant.run(np.zeros((3, 3)))
    with pytest.raises(DivergenceError, match=r"k=3 .*command: unreachable") as err:
        plant.step(np.array([2000.0, 0.0, 0.0]))
    assert err.value.k == 3  # type: ignore[attr-defined]
    plant.reset(np.zeros((3, 2)))


def test_ik_that_does_not_converge_is_a_divergence_at_its_step() -> None:
    p = ServoPlant(ServoConfig(ik_max_iter=1))
    p.step(np.zeros(3))
    with pytest.raises(DivergenceError, match=r"k=1 .*IK did not converge"):
        p.step(np.array([50.0, 0.0, 0.0]))


def test_bad_start_and_force() -> None:
    p = ServoPlant()
    with pytest.raises(InputError, match=r"^x0: unreachable"):
        p.reset(np.array([[2000.0, 0.0], [0.0, 0.0], [0.0, 0.0]]))
    with pytest.raises(InputError, match=r"^force:"):
        p.step(np.zeros(3), force=np.array([1.0, 0.0, 0.0]))
    with pytest.raises(InputError, match=r"^u_mm:"):
        p.step(np.zeros(2))


def test_gravity_compensation_option_is_what_holds_the_arm_up() -> None:
    # Without it the PD servos sag by about g(q) / kp: 15.9 N m / 2960 N m/rad ~ 5 mrad at the
    # shoulder, millimetres at the tool; with it the arm stays within the friction dead band.
    sag = []
    for comp in (True, False):
        p = ServoPlant(ServoConfig(gravity_compensation=comp))
        p.run(np.zeros((100, 3)))
        sag.append(float(np.linalg.norm(p.axis_states()[:, 0])))
    assert sag[0] < 0.01  # mm
    assert sag[1] > 0.5  # mm


def test_default_gains_follow_the_stated_tuning_rule(plant: ServoPlant) -> None:
    from robq_sim.plants.servo_tuning import pd_gains

    kp, kv = pd_gains(plant)
    # The defaults are these numbers rounded to 3 significant digits: within 0.5%.
    np.testing.assert_allclose(plant.config.kp, kp, rtol=5e-3)
    np.testing.assert_allclose(plant.config.kv, kv, rtol=5e-3)


def test_servo_config_from_an_arm_table_names_the_key() -> None:
    from robq_sim.plants.servo import servo_config_from_arm

    cfg = servo_config_from_arm(
        {"servo_kp": [1000.0] * 6, "gravity_compensation": False, "waypoints_mm": []}, 0.01
    )
    assert cfg.kp == (1000.0,) * 6 and cfg.gravity_compensation is False
    with pytest.raises(ConfigError, match=r"^\[arm\]\.servo_kv: expected positive values"):
        servo_config_from_arm({"servo_kv": [0.0] * 6}, 0.01)
    with pytest.raises(ConfigError, match=r"^\[arm\]\.ik_solver: expected one of"):
        servo_config_from_arm({"ik_solver": "pinv"}, 0.01)
    with pytest.raises(ConfigError, match=r"^control_period: expected a whole multiple"):
        servo_config_from_arm({}, 0.0105)


@pytest.mark.parametrize("compiled", [False, True])
def test_newton_ik_gives_a_fresh_python_solvers_bits(plant: ServoPlant, compiled: bool) -> None:
    # The solver reuses the kinematics its data holds at a warm start, and (compiled) runs
    # the iteration in one compiled call with numpy's own BLAS and LAPACK; a fresh solver on
    # the Python loop (nothing to reuse) must give the same q, residuals and iterations, bit
    # for bit, along a chain of targets and after a warm start elsewhere (no reuse).
    ik = plant.ik
    assert isinstance(ik, NewtonIK)
    assert ik._compiled is not None  # this platform has numpy's OpenBLAS: the path is tested
    ik.compiled = compiled
    args = (plant.model, ik.site, ik.quat_ref)
    kw = {"tol_m": ik.tol_m, "tol_rad": ik.tol_rad, "max_iter": ik.max_iter}
    gen = np.random.default_rng(5)
    q = plant._q_setpoint.copy()
    reused = 0
    try:
        for k in range(60):
            target = plant.setpoint + gen.uniform(-3e-3, 3e-3, 3) * (10.0 if k % 11 == 0 else 1.0)
            q0 = q if k % 7 else q + 1e-3  # every 7th: a start the data does not hold
            reused += ik._at[0] == 1.0 and q0.tobytes() == ik._at_q.tobytes()
            got = ik.solve(target, q0)
            fresh = NewtonIK(*args, **kw)
            fresh.compiled = False
            want = fresh.solve(target, q0)
            assert got.q.tobytes() == want.q.tobytes()
            assert (got.iterations, got.residual_m, got.residual_rad, got.converged) == \
                (want.iterations, want.residual_m, want.residual_rad, want.converged)
            q = got.q
    finally:
        ik.compiled = True
    assert reused >= 40  # the comparison covered the reuse


def test_newton_ik_unconverged_result_is_the_python_loops() -> None:
    # Too few iterations for a far target: both paths stop at max_iter with the same state.
    p = ServoPlant(ServoConfig(ik_max_iter=2))
    target = p.setpoint + np.array([0.05, -0.04, 0.03])
    got = p.ik.solve(target, p._q_setpoint)
    p.ik.compiled = False
    want = p.ik.solve(target, p._q_setpoint)
    assert not got.converged and got.iterations == 2
    assert got.q.tobytes() == want.q.tobytes()
    assert (got.residual_m, got.residual_rad) == (want.residual_m, want.residual_rad)
