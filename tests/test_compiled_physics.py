"""The arms' compiled control periods against their Python loops: the same bits, the same
counts, the same failures at the same physics step.

``compiled_physics`` False runs a period as one Python call per MuJoCo function (the
bindings); True runs it as one compiled call into MuJoCo's C library. The comparisons are
exact (bytes of the state, counters, messages): the same C calls in the same order must give
the same result, so no tolerance applies.
"""

from __future__ import annotations

import numpy as np
import pytest

from robq_sim.errors import DivergenceError
from robq_sim.plants.arm import ArmConfig, ArmPlant
from robq_sim.plants.servo import ServoConfig, make_servo_plant


def _state(p) -> bytes:
    d = p.data
    return b"".join(np.asarray(a).tobytes() for a in (d.qpos, d.qvel, d.act, d.ctrl, d.qacc,
                                                      d.qfrc_actuator, d.actuator_force))


def _counts(p) -> tuple:
    out = (p.physics_clip_count, p.clip_counts.tolist(), p.saturated.tolist())
    if hasattr(p, "acceleration_limit_counts"):
        out += (p.acceleration_limit_counts.tolist(), p.velocity_limit_counts.tolist())
    if hasattr(p, "contact_steps"):
        out += (p.contact_steps,)
    return out


def _trace(p, us, compiled: bool, moving: bool = False) -> list:
    """Per period: the state's bytes and the counters, along commands ``us`` (mm)."""
    p.compiled_physics = compiled
    sp = p.config.setpoint
    sp0 = np.array(sp, dtype=float) if sp is not None else p.home_tool_position.copy()
    p.setpoint = sp0.copy()
    p.velocity_feedforward = None
    p.reference_motion = None
    p.reset(np.zeros((3, 2)))
    out = []
    for k, u in enumerate(us):
        if moving:  # a circle-like moving reference, 1 cm radius, 2 rad/s
            t = (k + 1) * p.config.control_period
            pos = sp0 + 0.01 * np.array([np.cos(2 * t) - 1.0, np.sin(2 * t), 0.0])
            vel = 0.02 * np.array([-np.sin(2 * t), np.cos(2 * t), 0.0])
            acc = 0.04 * np.array([-np.cos(2 * t), -np.sin(2 * t), 0.0])
            if k == 0:
                p.start_motion(vel, acc)
            p.step_along(u, pos, vel, acc)
        else:
            p.step(u)
        out.append((_state(p), _counts(p)))
    return out


def _commands(n: int, scale: float, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-scale, scale, size=(n, 3))


@pytest.fixture(scope="module")
def arm() -> ArmPlant:
    return ArmPlant()


@pytest.mark.parametrize("scale", [0.5, 40.0])  # mm: inside the limits, and clipping torques
def test_arm_compiled_period_is_the_python_loop_to_the_bit(arm: ArmPlant, scale: float) -> None:
    us = _commands(40, scale)
    a, b = _trace(arm, us, False), _trace(arm, us, True)
    assert a == b
    if scale > 1:  # the comparison covered periods where the clip count moved
        assert a[-1][1][0] > 0


def test_arm_compiled_period_follows_a_moving_reference_to_the_bit(arm: ArmPlant) -> None:
    us = _commands(30, 0.2, seed=1)
    assert _trace(arm, us, False, moving=True) == _trace(arm, us, True, moving=True)


@pytest.mark.parametrize("z", [0.09, 0.01])
def test_arm_steps_needing_contacts_are_the_python_loops(z: float) -> None:
    # A setpoint 9 cm above the floor and a 15 mm vertical swing: the floor guard hands some
    # physics steps to MuJoCo's contact pass and clears others; at 1 cm the swing presses
    # the wrist into the floor, so contacts form. The compiled period returns those steps to
    # Python: both paths must agree to the bit, contact-step counts included.
    p = ArmPlant(ArmConfig(setpoint=(0.49, 0.11, z)))
    us = np.zeros((30, 3))
    us[:, 2] = 15.0 * np.sin(np.arange(30) / 3.0) - (15.0 if z < 0.05 else 0.0)
    a, b = _trace(p, us, False), _trace(p, us, True)
    assert a == b
    steps = a[-1][1][-1]
    assert 0 < steps <= 30 * p.config.substeps
    if z > 0.05:
        assert steps < 30 * p.config.substeps  # both kinds of step were compared


def test_arm_planted_warning_fails_at_the_same_physics_step(arm: ArmPlant) -> None:
    # A non-finite external force on the tool makes MuJoCo warn (and reset its state) in the
    # step where it acts: both paths must stop there with the same message.
    msgs = []
    for compiled in (False, True):
        arm.compiled_physics = compiled
        arm.reset(np.zeros((3, 2)))
        for _ in range(3):
            arm.step(np.zeros(3))
        arm._check_force = lambda f: np.asarray(f, dtype=float)  # plant past the force check
        with pytest.raises(DivergenceError) as exc:
            arm.step(np.zeros(3), force=np.array([np.nan, 0.0, 0.0]))
        del arm._check_force
        msgs.append((str(exc.value), exc.value.k, exc.value.physics_step))
    assert msgs[0] == msgs[1]
    assert msgs[0][1] == 3 and "physics step 3" in msgs[0][0]


@pytest.mark.parametrize("servo", ["joint-pd", "industrial", "servoj"])
@pytest.mark.parametrize("each", [True, False])
def test_servo_compiled_period_is_the_python_loop_to_the_bit(servo: str, each: bool) -> None:
    p = make_servo_plant(ServoConfig(servo=servo, check_each_physics_step=each))
    us = _commands(30, 3.0)
    assert _trace(p, us, False) == _trace(p, us, True)


@pytest.mark.parametrize("servo", ["joint-pd", "industrial"])
def test_servo_planted_limits_are_counted_at_the_same_physics_steps(servo: str) -> None:
    # Limits planted where the arm's own motion crosses them on some physics steps and not
    # on others: each joint's torque level at its holding torque at the start pose (gravity
    # plus the servo's), the acceleration figure at 2 rad/s^2 (a 5 mm command step
    # accelerates the joints far beyond it at first, holding still far below it).
    p = make_servo_plant(ServoConfig(servo=servo))
    p.compiled_physics = False
    p.reset(np.zeros((3, 2)))
    p.step(np.zeros(3))
    p._sat_level = np.abs(p.data.qfrc_actuator) + 1e-3
    p.acceleration_limits = np.full_like(p.acceleration_limits, 2.0)
    us = np.zeros((40, 3))
    us[:20, 0] = 5.0
    a, b = _trace(p, us, False), _trace(p, us, True)
    assert a == b
    clips, accs = a[-1][1][0], sum(a[-1][1][3])
    total = 40 * p.config.substeps * p.model.nu
    assert 0 < clips < total and 0 < accs < total


def test_stale_addresses_are_rebound_not_followed(arm: ArmPlant) -> None:
    # The compiled calls take the model's and data's addresses; where they no longer match
    # the plant's own (a copied plant), the plant takes them again instead of stepping
    # another object's memory. Planted: bogus addresses, then the same run as untouched.
    servo = make_servo_plant(ServoConfig())
    us = _commands(6, 1.0, seed=3)
    for p in (arm, servo):
        want = _trace(p, us, True)
        p.compiled_physics = True
        p.reset(np.zeros((3, 2)))
        p.step(us[0])
        if p is arm:
            arm._c.d = 8
        else:
            servo._c_d = 8
        p.step(us[1])
        assert _state(p) == want[1][0]


@pytest.mark.parametrize("servo", ["joint-pd", "industrial"])
def test_the_numpy_kernel_path_steps_the_plants_in_python_with_the_same_bits(servo: str) -> None:
    """On the numpy kernel path (a cold cache while the kernels compile in the background)
    the plants take their Python loops and the servo IK its Python solve, so a first run
    does not wait for those kernels; the states are the compiled path's, bit for bit."""
    from robq_sim import kernels

    us = np.random.default_rng(7).uniform(-0.5, 0.5, (40, 3))  # mm
    traces = {}
    try:
        for path in ("compiled", "numpy"):
            kernels.set_kernel_path(path)
            arm = ArmPlant(ArmConfig())
            sv = make_servo_plant(ServoConfig(servo=servo))
            assert arm.compiled_physics is (path == "compiled")
            assert sv.compiled_physics is (path == "compiled")
            assert (sv.ik._compiled is None) is (path == "numpy")
            traces[path] = [_trace(arm, us, arm.compiled_physics),
                            _trace(sv, us, sv.compiled_physics)]
    finally:
        kernels.set_kernel_path(None)
    assert traces["numpy"] == traces["compiled"]
