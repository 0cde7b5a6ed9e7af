"""The UR5 plant: config checks, reset placement, inner-loop fidelity, clipping, error paths."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "disable")

import numpy as np
import pytest
from scipy.linalg import expm

from robq_sim.errors import ConfigError, DivergenceError, InputError
from robq_sim.plants.arm import ArmConfig, ArmPlant

N_FREE = 100  # control steps (1 s) of free response


@pytest.fixture(scope="module")
def plant() -> ArmPlant:
    return ArmPlant()


def _run(plant: ArmPlant, u: np.ndarray, n: int) -> np.ndarray:
    xs = [plant.axis_states()]
    for _ in range(n):
        plant.step(u)
        xs.append(plant.axis_states())
    return np.array(xs)


def _exact(a: float, b: float, x0: float, dt: float, n: int) -> np.ndarray:
    """Exact samples (n + 1, 2) of x'' = -a x - b x' from [x0, 0] every dt."""
    Ad = expm(np.array([[0.0, 1.0], [-a, -b]]) * dt)
    z = np.array([x0, 0.0])
    out = [z]
    for _ in range(n):
        z = Ad @ z
        out.append(z)
    return np.array(out)


def _semi_implicit_euler(a: float, b: float, x0: float, h: float, sub: int, n: int) -> np.ndarray:
    """The same ODE integrated like MuJoCo does (velocity first), sampled every sub steps."""
    x, v = x0, 0.0
    out = [(x, v)]
    for _ in range(n):
        for _ in range(sub):
            v += h * (-a * x - b * v)
            x += h * v
        out.append((x, v))
    return np.array(out)


# ----------------------------------------------------------------------------- config
def test_control_period_must_be_a_whole_multiple_of_physics_dt() -> None:
    with pytest.raises(ConfigError) as err:
        ArmConfig(control_period=0.0105)
    assert str(err.value) == (
        "control_period: expected a whole multiple of physics_dt=0.001 s, found 0.0105 s"
    )
    assert ArmConfig(control_period=0.003).substeps == 3
    assert ArmConfig(control_period=0.1 * 0.1).substeps == 10  # float noise tolerated


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("a", (1.0, -2.0, 3.0)),
        ("b", (1.0, 2.0)),
        ("physics_dt", 0.0),
        ("force_bound", -1.0),
        ("home_qpos", (0.0,) * 5),
        ("setpoint", (0.0, float("nan"), 0.0)),
    ],
)
def test_config_errors_name_the_field(field: str, value: object) -> None:
    with pytest.raises(ConfigError, match=f"^{field}:"):
        ArmConfig(**{field: value})


def test_singular_home_and_unreachable_setpoint_are_config_errors() -> None:
    with pytest.raises(ConfigError, match=r"home_qpos: near-singular"):
        ArmPlant(ArmConfig(home_qpos=(0.0,) * 6))
    with pytest.raises(ConfigError, match=r"setpoint: unreachable.*1\.5, 0\.0, 0\.4"):
        ArmPlant(ArmConfig(setpoint=(1.5, 0.0, 0.4)))
    with pytest.raises(ConfigError, match=r"setpoint: unreachable.*residual"):
        ArmPlant(ArmConfig(setpoint=(0.87, 0.109, 0.43)))


# ----------------------------------------------------------------------------- reset
def test_reset_places_tool_and_velocity(plant: ArmPlant) -> None:
    x0 = np.array([[1.5, 3.0], [-0.7, -2.0], [2.3, 1.0]])
    plant.reset(x0)
    np.testing.assert_allclose(plant.axis_states(), x0, rtol=0, atol=1e-6)
    np.testing.assert_allclose(
        plant.tool_position(), plant.setpoint + x0[:, 0] / 1000, rtol=0, atol=1e-9
    )
    assert plant.orientation_error() < 1e-9
    assert np.linalg.norm(plant.data.qvel) > 0
    assert plant.time == 0.0 and plant.k == 0 and plant.clip_count == 0
    np.testing.assert_allclose(np.linalg.norm(plant.tool_quat()), 1.0)


def test_reset_errors_for_unreachable_and_singular_starts(plant: ArmPlant) -> None:
    with pytest.raises(InputError, match=r"x0: unreachable.*from the shoulder"):
        plant.reset([[2000.0, 0], [0, 0], [0, 0]])
    with pytest.raises(InputError, match=r"x0: unreachable: IK.*residual"):
        plant.reset([[0, 0], [0, 0], [450.0, 0]])
    with pytest.raises(InputError, match=r"x0: near-singular start pose.*0\.00\d+ < "):
        plant.reset([[-480.0, 0], [0, 0], [0, 0]])
    with pytest.raises(InputError, match=r"x0: expected \(3, 2\)"):
        plant.reset(np.zeros((3,)))


def test_defaults_tool_in_front_and_tracker_about_1p5_m(plant: ArmPlant) -> None:
    plant.reset(np.zeros((3, 2)))
    p = plant.tool_position()
    assert p[0] > 0.3 and p[2] > 0.2
    assert 1.45 < plant.tracker_distance() < 1.55


# ----------------------------------------------------------------------------- inner loop
@pytest.mark.parametrize("axis", [0, 1, 2])
def test_free_response_matches_second_order_model(plant: ArmPlant, axis: int) -> None:
    """u = 0 from a 2 mm offset: x(k) vs x'' = -a x - b x'.

    Tolerance: MuJoCo integrates with a 1 ms semi-implicit Euler step, whose own deviation from
    the exact solution (computed here, ~5 um RMS) is the floor; the plant must be within
    2x that floor + 1 um of the exact solution, and within 0.5 um RMS of the semi-implicit
    Euler recursion of the same ODE (which shows the linearisation itself is exact).
    """
    cfg = plant.config
    x0 = np.zeros((3, 2))
    x0[axis, 0] = 2.0
    plant.reset(x0)
    xs = _run(plant, np.zeros(3), N_FREE)
    a, b = cfg.a[axis], cfg.b[axis]
    ex = _exact(a, b, 2.0, cfg.control_period, N_FREE)
    se = _semi_implicit_euler(a, b, 2.0, cfg.physics_dt, cfg.substeps, N_FREE)
    rms = float(np.sqrt(np.mean((xs[:, axis, 0] - ex[:, 0]) ** 2)))
    floor = float(np.sqrt(np.mean((se[:, 0] - ex[:, 0]) ** 2)))
    rms_se = float(np.sqrt(np.mean((xs[:, axis, 0] - se[:, 0]) ** 2)))
    print(
        f"axis {axis}: RMS vs exact {rms * 1e3:.2f} um, Euler floor {floor * 1e3:.2f} um, "
        f"vs Euler {rms_se * 1e6:.1f} nm"
    )
    assert rms < 2 * floor + 1e-3
    assert rms < 0.01 * 2.0  # < 1 % of the offset
    assert rms_se < 5e-4
    np.testing.assert_allclose(xs[:, axis, 1], se[:, 1], rtol=0, atol=5e-3)
    assert abs(xs[-1, axis, 0]) < 1e-3  # settled
    assert plant.orientation_error() < 1e-9
    assert plant.clip_count == 0


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_cross_axis_coupling_is_tiny(plant: ArmPlant, axis: int) -> None:
    """1 mm step on one axis: the other axes move by < 0.1 % (measured ~0.002 %)."""
    plant.reset(np.zeros((3, 2)))
    u = np.zeros(3)
    u[axis] = 1.0
    xs = _run(plant, u, 100)
    others = [j for j in range(3) if j != axis]
    coupling = float(np.abs(xs[:, others, 0]).max()) / 1.0
    print(f"axis {axis}: cross-axis coupling {coupling * 100:.2e} %")
    assert coupling < 1e-3
    assert xs[-1, axis, 0] == pytest.approx(1.0, abs=1e-4)  # unit DC gain


def test_torques_within_limits_and_clip_counting(plant: ArmPlant) -> None:
    plant.reset(np.zeros((3, 2)))
    for _ in range(20):
        plant.step([0.5, -0.5, 0.5])
        assert np.all(np.abs(plant.torques) <= plant.torque_limits)
    assert plant.clip_count == 0 and not plant.saturated.any()

    plant.reset(np.zeros((3, 2)))
    plant.step([300.0, 0.0, 0.0])  # a huge step: the base joints saturate
    sat = plant.saturated
    assert sat.any()
    assert np.all(np.abs(plant.torques) <= plant.torque_limits + 1e-12)
    assert plant.clip_count == int(sat.sum())
    assert plant.physics_clip_count >= plant.clip_count
    np.testing.assert_array_equal(plant.clip_counts, sat.astype(int))
    for _ in range(9):
        plant.step([300.0, 0.0, 0.0])
    assert plant.clip_count > int(sat.sum())
    assert plant.clip_count <= 10 * 6
    assert plant.physics_clip_count <= 100 * 6
    plant.reset(np.zeros((3, 2)))
    assert plant.clip_count == 0 and plant.physics_clip_count == 0


def test_damped_inverse_near_singularity_stays_stable(plant: ArmPlant) -> None:
    plant.reset([[-400.0, 0], [0, 0], [0, 0]])
    for _ in range(150):
        plant.step([-520.0, 0, 0])  # through s_min < singular_threshold
    assert plant._sigma_min() < plant.config.singular_threshold
    assert np.all(np.isfinite(plant.axis_states()))
    assert plant.orientation_error() < 1e-3


# ----------------------------------------------------------------------------- errors
def test_divergence_on_nan_state(plant: ArmPlant) -> None:
    plant.reset(np.zeros((3, 2)))
    plant.step(np.zeros(3))
    plant.data.qvel[2] = np.nan
    with pytest.raises(DivergenceError, match=r"k=1, physics step 10 \(t=0\.0100 s\)") as err:
        plant.step(np.zeros(3))
    assert err.value.k == 1  # type: ignore[attr-defined]


def test_divergence_on_mujoco_warning(plant: ArmPlant) -> None:
    plant.reset(np.zeros((3, 2)))
    plant.data.qpos[0] = 1e12  # MuJoCo flags a bad qpos (and resets itself)
    pattern = r"k=0, physics step 0 .*MuJoCo warnings \[.BADQPOS.\]"
    with pytest.raises(DivergenceError, match=pattern):
        plant.step(np.zeros(3))
    plant.reset(np.zeros((3, 2)))  # usable again
    plant.step(np.zeros(3))


def test_step_input_errors(plant: ArmPlant) -> None:
    plant.reset(np.zeros((3, 2)))
    with pytest.raises(InputError, match=r"u_mm: expected \(3,\)"):
        plant.step([1.0, 2.0])
    with pytest.raises(InputError, match=r"u_mm: expected finite"):
        plant.step([1.0, np.inf, 0.0])
    with pytest.raises(InputError, match=r"force: .*force_bound=0 N"):
        plant.step(np.zeros(3), force=[0.0, 0.0, 1.0])


# ----------------------------------------------------------------------------- external force
def test_bounded_external_force() -> None:
    plant = ArmPlant(ArmConfig(force_bound=5.0))
    calls: list[tuple[int, float]] = []

    def sampler(k: int, t: float) -> np.ndarray:
        calls.append((k, t))
        return np.array([0.0, 0.0, -5.0])

    plant.set_external_force_sampler(sampler)
    for _ in range(50):
        plant.step(np.zeros(3))
    assert calls[:2] == [(0, 0.0), (1, pytest.approx(0.01))]
    np.testing.assert_allclose(plant.force, [0, 0, -5.0])
    z = plant.axis_states()[2, 0]
    assert z < -1e-4  # pushed down, held by the finite stiffness
    plant.set_external_force_sampler(lambda k, t: [0.0, 6.0, 0.0])
    with pytest.raises(InputError, match=r"force: \|f\| = 6 N exceeds force_bound=5 N"):
        plant.step(np.zeros(3))
    plant.set_external_force_sampler(None)
    plant.step(np.zeros(3))
    np.testing.assert_array_equal(plant.force, 0.0)
