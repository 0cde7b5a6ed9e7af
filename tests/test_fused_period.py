"""The fused control period of the servo plant (IK, rate limit, physics, the checks and the
read-outs in one compiled call) and the compiled read-outs of both arms, against the Python
step: the same bits, the same counts, the same failure at the same step with the same message.

``compiled_physics`` False runs the Python step (one Python call per MuJoCo function, the IK's
own Python or compiled solve); True runs a period without a tool force or a feed-forward as
one compiled call after a reset's first period. The comparisons are exact (bytes, counts,
messages): the same C and BLAS calls and float64 operations in the same order must give the
same result, so no tolerance applies.
"""

from __future__ import annotations

import copy
import inspect

import mujoco
import numpy as np
import pytest

from robq_sim.errors import DivergenceError
from robq_sim.plants import _servo_kernel
from robq_sim.plants.arm import ArmConfig, ArmPlant
from robq_sim.plants.servo import ServoConfig, ServoPlant, make_servo_plant
from robq_sim.plants.tracker import LaserTracker

_TRACKER = np.array([1.2, -0.4, 0.3])  # m, a tracker position away from the arm's own


def _readouts(p) -> bytes:
    """The read-outs the tracked plant takes after a period, as bytes."""
    r = [p.axis_states(), p.tool_position(), p.tool_quat()]
    dist = p.fresh_tracker_distance(p._tracker_at)
    if dist is None:  # the Python step: the tracker's own distance
        dist = LaserTracker(_TRACKER)._distance(p.tool_position())
    return b"".join(np.asarray(a).tobytes() for a in r) + np.float64(dist).tobytes()


def _counts(p) -> tuple:
    out = (p.physics_clip_count, p.clip_counts.tolist(), p.saturated.tolist(), p.k, p.clip_state())
    if hasattr(p, "velocity_limit_counts"):
        out += (p.velocity_limit_counts.tolist(), p.acceleration_limit_counts.tolist(),
                p.joint_targets.tobytes())
    return out


def _trace(p, us, compiled: bool) -> tuple[list, int]:
    """Per period the state's bytes, the read-outs and the counts; the number of periods that
    ran fused (compiled read-outs left)."""
    p.compiled_physics = compiled
    p._tracker_at = _TRACKER
    p.reset(np.zeros((3, 2)))
    out, fused = [], 0
    for u in us:
        p.step(u)
        fused += p._ro_k == p.k
        d = p.data
        state = b"".join(np.asarray(a).tobytes() for a in (d.qpos, d.qvel, d.qacc, d.ctrl,
                                                           d.actuator_force, d.qfrc_actuator))
        out.append((state, _readouts(p), _counts(p)))
    return out, fused


def _commands(n: int, scale: float, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-scale, scale, size=(n, 3))


@pytest.fixture(scope="module")
def servo() -> ServoPlant:
    return make_servo_plant(ServoConfig())


@pytest.mark.parametrize("each", [True, False])
def test_fused_servo_period_is_the_python_step_to_the_bit(each: bool) -> None:
    p = make_servo_plant(ServoConfig(check_each_physics_step=each))
    us = _commands(30, 3.0)
    (a, fa), (b, fb) = _trace(p, us, False), _trace(p, us, True)
    assert a == b
    assert fa == 0 and fb == len(us) - 1  # every period after a reset's first ran fused


def test_fused_servo_counts_planted_limits_at_the_same_periods(servo: ServoPlant) -> None:
    # Limits planted where the arm's own motion crosses them in some periods and not in
    # others: the joint step per period at 0.5 mrad (a 5 mm command moves the joints by
    # up to ~10 mrad, holding still by far less), the torque level at the holding
    # torque, the acceleration figure at 2 rad/s^2.
    p = servo
    p.compiled_physics = False
    p.reset(np.zeros((3, 2)))
    p.step(np.zeros(3))
    dq_max, level, amax = p._dq_max, p._sat_level, p.acceleration_limits
    p._dq_max = np.full_like(dq_max, 5e-4)
    p._sat_level = np.abs(p.data.qfrc_actuator) + 1e-3
    p.acceleration_limits = np.full_like(amax, 2.0)
    try:
        us = np.zeros((40, 3))
        us[:20, 0] = 5.0
        (a, _), (b, fb) = _trace(p, us, False), _trace(p, us, True)
    finally:
        p._dq_max, p._sat_level, p.acceleration_limits = dq_max, level, amax
    assert a == b and fb == len(us) - 1
    vel, clips, accs = sum(a[-1][2][4]), a[-1][2][0], sum(a[-1][2][5])
    total = 40 * p.model.nu
    assert 0 < vel < total  # some periods were rate-limited, not all
    assert 0 < clips < total * p.config.substeps and 0 < accs < total * p.config.substeps


def _failure(p, compiled: bool, plant_it, k_fail: int = 5) -> tuple[str, int]:
    """Step until ``plant_it(p, k)`` plants a violation at step ``k_fail``; the error raised."""
    p.compiled_physics = compiled
    p.reset(np.zeros((3, 2)))
    u = np.array([0.4, -0.2, 0.1])
    with pytest.raises(DivergenceError) as exc:
        for k in range(10):
            u_k = plant_it(p, k, u) if k == k_fail else u
            p.step(u_k)
    return str(exc.value), exc.value.k


def _unreachable(p, k, u):
    return np.array([3000.0, 0.0, 0.0])  # 3 m: beyond the reach


def _out_of_range(p, k, u):
    q = p.joint_targets
    p._jnt_limited = np.ones_like(p._jnt_limited)
    p._jnt_hi = p._jnt_hi.copy()
    p._jnt_hi[2] = q[2] - 1e-3 if q[2] > 0 else q[2] + 1e-3  # the elbow's target beyond it
    p._jnt_lo = np.minimum(p._jnt_lo, p._jnt_hi - 1.0)
    return u


def _no_convergence(p, k, u):
    p.ik.max_iter = 0  # no Newton step: a new target is not reached
    return u + 1.0


def _bad_velocity(p, k, u):
    p.data.qvel[1] = np.inf  # MuJoCo warns (BADQVEL) and resets its state
    return u


@pytest.mark.parametrize("plant_it", [_unreachable, _out_of_range, _no_convergence, _bad_velocity])
def test_fused_servo_check_fails_at_the_planted_step(plant_it) -> None:
    got = []
    for compiled in (False, True):
        p = make_servo_plant(ServoConfig())  # a fresh plant: the planted changes stay in it
        got.append(_failure(p, compiled, plant_it))
    assert got[0] == got[1]
    assert got[0][1] == 5


@pytest.mark.parametrize("bad", ["qpos", "qvel", "qacc", "warning", None])
def test_readouts_kernel_names_a_planted_non_finite_value_or_warning(servo: ServoPlant, bad) -> None:
    # The compiled read-outs' divergence verdict on the data of a real period, with one
    # value planted non-finite (or one warning counter moved): CHECK, so that the Python
    # check names it; DONE on the untouched data.
    from robq_sim.plants import _ik_kernel

    p = servo
    p.compiled_physics = True
    p.reset(np.zeros((3, 2)))
    for _ in range(3):
        p.step(np.array([0.3, 0.0, -0.2]))
    fn = p._fused_args().arrays["ikfn"]
    assert _ik_kernel.check(fn)
    d = p.data
    qpos, qvel, qacc = d.qpos.copy(), d.qvel.copy(), d.qacc.copy()
    warn_counts = p._warn_counts.copy()
    if bad == "warning":
        warn_counts[3] += 1
    elif bad is not None:
        {"qpos": qpos, "qvel": qvel, "qacc": qacc}[bad][4] = np.nan
    ro = p._ro
    fwd = p._fused_args().arrays["sfn"][1]
    # mj_forward recomputes qacc in the data; the planted copies are what the check reads
    code = _servo_kernel.readouts(fn, fwd, p.model._address, d._address, p._site, p._J, qvel,
                                  p._xpos_v, p._xmat_v, p.setpoint, _TRACKER, qpos, qacc,
                                  p._warn_v, warn_counts, ro.pos, ro.states, ro.quat, ro.work,
                                  ro.dist)
    assert code == (_servo_kernel.DONE if bad is None else _servo_kernel.CHECK)


def test_readouts_follow_every_other_change_of_the_state(servo: ServoPlant) -> None:
    # After a fused period: a moved setpoint, a joint-loop step and a reset each make the
    # read-outs the live data's again (planted: the kept read-outs overwritten with zeros,
    # which a stale read would return).
    p = servo
    p.compiled_physics = True
    p._tracker_at = _TRACKER
    p.reset(np.zeros((3, 2)))
    for _ in range(4):
        p.step(np.array([0.2, 0.1, 0.0]))
    assert p._ro_k == p.k
    kept = p.axis_states()
    p._ro.states[:] = 0.0
    assert np.array_equal(p.axis_states(), np.zeros((3, 2)))  # the kept ones are served
    sp = p.setpoint
    p.setpoint = sp + np.array([1e-3, 0.0, 0.0])
    want = kept.copy()
    want[:, 0] = (p.data.site_xpos[p._site] - p.setpoint) * 1000.0
    assert np.array_equal(p.axis_states(), want)
    p.setpoint = sp
    p._ro.pos[:] = 0.0
    p.joint_loop_step(p.data.qpos.copy())
    assert p._ro_k == -1
    assert np.array_equal(p.tool_position(), p.data.site_xpos[p._site])
    p.step(np.zeros(3))
    p.reset(np.zeros((3, 2)))
    assert p._ro_k == -1 and p.fresh_tracker_distance(_TRACKER) is None


@pytest.mark.parametrize("scale", [0.5, 40.0])  # mm: inside the limits, and clipping torques
def test_arm_compiled_readouts_are_the_python_step_to_the_bit(scale: float) -> None:
    p = ArmPlant(ArmConfig())
    us = _commands(30, scale, seed=2)
    (a, fa), (b, fb) = _trace(p, us, False), _trace(p, us, True)
    assert a == b
    assert fa == 0 and fb == len(us) - 1  # every period after a reset's first
    if scale > 1:
        assert a[-1][2][0] > 0  # the comparison covered clipped periods


def test_tracked_limit_counts_are_the_arm_counts_after_every_step() -> None:
    # The tracked plant refreshes its limit counts only after a period that moved one; with
    # a velocity limit planted so that they move in some periods, they equal the arm's after
    # each.
    from robq_sim.plants.arm_run import TrackedArmPlant

    tp = TrackedArmPlant(ServoConfig())
    arm = tp.arm
    tp.reset([np.zeros(2)] * 3)
    tp.step([np.zeros(1)] * 3, None)
    arm._dq_max = np.full_like(arm._dq_max, 2e-3)  # rate-limits a 5 mm step for a few periods
    moved = same = 0
    for k in range(30):
        before = dict(tp.limit_counts)
        u = 5.0 if k < 15 else 0.0
        tp.step([np.array([u]), np.zeros(1), np.zeros(1)], None)
        assert tp.limit_counts == arm.limit_counts()
        moved += tp.limit_counts != before
        same += tp.limit_counts == before
    assert moved > 0 and same > 0


def test_blas_calls_give_numpys_bits_on_thousands_of_random_inputs(servo: ServoPlant) -> None:
    # The compiled IK's and read-outs' BLAS and LAPACK calls (J J^T, the solve, J^T b, R v,
    # J[:3] b, b.b, v.v) against numpy's on 5000 random inputs, J scaled over 1e-3..1e3; and
    # the check itself fails where a call differs (planted: BLAS's dasum, sum |b_i|, where
    # the ddot belongs; its first three arguments are the ddot's, the others unread).
    from robq_sim.plants import _ik_kernel, _mjc

    fn = servo._fused_args().arrays["ikfn"]
    assert _ik_kernel.check(fn, trials=5000, seed=11)
    bad = fn.copy()
    bad[8] = _mjc.blas_address("cblas_dasum")
    assert not _ik_kernel._check(bad, 3, 12)


@pytest.mark.parametrize("where", ["qvel", "ctrl_range"])
def test_fused_arm_planted_failure_stops_at_the_same_physics_step(where: str) -> None:
    # Planted at step 5 of a run: a non-finite joint velocity (MuJoCo warns and resets its
    # state in the first physics step), or torque limits of 1e-6 N m (every step clips:
    # no failure, counted at the same physics steps). Both paths agree on the message and
    # the step, or on every count.
    got = []
    for compiled in (False, True):
        p = ArmPlant(ArmConfig())
        p.compiled_physics = compiled
        p.reset(np.zeros((3, 2)))
        u = np.array([0.4, -0.2, 0.1])
        try:
            for k in range(8):
                if k == 5 and where == "qvel":
                    p.data.qvel[1] = np.inf
                if k == 5 and where == "ctrl_range":
                    p._par[16:22] = -1e-6
                    p._par[22:28] = 1e-6
                p.step(u)
            got.append(("ran", _counts(p), _readouts(p)))
        except DivergenceError as exc:
            got.append((str(exc), exc.k, exc.physics_step))
    assert got[0] == got[1]
    if where == "qvel":
        assert got[0][1] == 5 and "physics step 50" in got[0][0]
    else:
        assert got[0][1][0] > 0  # clipped physics steps were compared


def _moving_trace(p, compiled: bool, steps: int = 30) -> tuple[list, int]:
    """Along a circle-like moving reference (1 cm radius, 2 rad/s), per period the state's
    bytes, the read-outs and the counts; the number of periods that ran fused."""
    p.compiled_physics = compiled
    p._tracker_at = _TRACKER
    p.velocity_feedforward = None
    sp0 = p.home_tool_position.copy()
    p.setpoint = sp0.copy()
    p.reset(np.zeros((3, 2)))
    us = _commands(steps, 0.3, seed=4)
    out, fused = [], 0
    for k, u in enumerate(us):
        t = (k + 1) * p.config.control_period
        pos = sp0 + 0.01 * np.array([np.cos(2 * t) - 1.0, np.sin(2 * t), 0.0])
        vel = 0.02 * np.array([-np.sin(2 * t), np.cos(2 * t), 0.0])
        p.step_along(u, pos, vel, np.zeros(3))
        fused += p._ro_k == p.k
        d = p.data
        state = b"".join(np.asarray(a).tobytes() for a in (d.qpos, d.qvel, d.qacc, d.ctrl,
                                                           d.qfrc_applied, d.actuator_force))
        out.append((state, _readouts(p), _counts(p), p.feedforward_torques.tobytes()))
    return out, fused


@pytest.mark.parametrize("robot", ["ur5", "panda"])  # six joints (J^-1), seven (least norm)
def test_fused_servo_feedforward_is_the_python_step_to_the_bit(robot: str) -> None:
    from robq_sim.robots import get_robot

    p = make_servo_plant(ServoConfig(robot=get_robot(robot)))
    (a, fa), (b, fb) = _moving_trace(p, False), _moving_trace(p, True)
    assert a == b
    assert fa == 0 and fb == len(a) - 1
    assert any(np.frombuffer(r[3]).any() for r in a)  # feed-forward torques were compared


def test_fused_servo_singular_feedforward_raises_at_the_same_step() -> None:
    # Planted at step 5: the wrist-3 joint axis zeroed, so the tool Jacobian's last column
    # vanishes and numpy's solve of the feed-forward finds it singular. Both paths raise
    # LinAlgError there, with the same state left (commands, counts, torques).
    got = []
    for compiled in (False, True):
        p = make_servo_plant(ServoConfig())
        p.compiled_physics = compiled
        p.reset(np.zeros((3, 2)))
        v = np.array([0.01, 0.0, 0.0])
        with pytest.raises(np.linalg.LinAlgError, match="Singular matrix"):
            for k in range(8):
                if k == 5:
                    p.model.jnt_axis[5] = 0.0
                p.step_along(np.zeros(3), p.setpoint + v * 0.01, v, np.zeros(3))
        d = p.data
        got.append((p.k, _counts(p), d.ctrl.tobytes(), d.qfrc_applied.tobytes(),
                    p.feedforward_torques.tobytes(), p.last_ik.q.tobytes()))
    assert got[0] == got[1]
    assert got[0][0] == 5


def _counting(fn, calls: list[int]):
    """``fn`` that appends to ``calls`` at each call."""
    def wrapped(*args):
        calls.append(1)
        return fn(*args)
    return wrapped


@pytest.mark.parametrize("cls", ["servo", "arm"])
def test_a_strided_command_goes_the_python_way_with_the_same_bits(cls: str) -> None:
    # A command that is a strided view (not C-ordered) takes the Python step (no new machine
    # code for its layout): the same state as the same values in a C-ordered array, which
    # take the compiled one.
    states, fused = [], []
    for strided in (False, True):
        p = make_servo_plant(ServoConfig()) if cls == "servo" else ArmPlant(ArmConfig())
        p.compiled_physics = True
        p.reset(np.zeros((3, 2)))
        for _ in range(3):
            p.step(np.zeros(3))
        buf = np.zeros(6)
        buf[::2] = [0.3, -0.1, 0.2]
        u = buf[::2] if strided else buf[::2].copy()
        assert u.flags.c_contiguous is not strided
        calls: list[int] = []
        if cls == "servo":
            p._step_kernel = _counting(p._step_kernel, calls)
        else:
            module = p._kernel
            p._kernel = type("K", (), {**{k: getattr(module, k) for k in module.__all__},
                                       "step_packed": staticmethod(_counting(module.step_packed,
                                                                             calls))})
        p.step(u)
        fused.append(bool(calls))
        states.append(p.data.qpos.tobytes() + p.data.qvel.tobytes() + p.axis_states().tobytes())
    assert states[0] == states[1]
    assert fused == [True, False]


def _unpacked(p) -> tuple:
    """The plant's packed tables (``_fused_args``) back as :func:`_servo_kernel.step`'s 70
    arguments after ``ffv``."""
    fa = p._fused_args()
    out = []
    for name in list(inspect.signature(_servo_kernel.step.py_func).parameters)[15:]:
        if name in fa.arrays:
            out.append(fa.arrays[name])
        elif name in _servo_kernel.PACKED_INTS:
            v = int(fa.ival[_servo_kernel.PACKED_INTS.index(name)])
            out.append(bool(v) if name == "each" else v)
        elif name in _servo_kernel.PACKED_FLOATS:
            out.append(float(fa.fval[_servo_kernel.PACKED_FLOATS.index(name)]))
        else:
            assert name == "warn"
            out.append(p._warn_v)
    return tuple(out)


def _kernel_trace(planted: str | None) -> tuple[list, list]:
    """Ten periods of two plants from the same state, one through the packed kernel (with
    ``planted`` swapped into the address of ``tau``), one through the 85-argument kernel:
    per period the verdict and the state's and the buffers' bytes."""
    traces = []
    for packed in (True, False):
        p = make_servo_plant(ServoConfig())
        p.compiled_physics = True
        p.reset(np.zeros((3, 2)))
        for _ in range(3):
            p.step(np.array([0.2, -0.1, 0.1]))
        fa = p._fused_args()
        ptr = fa.ptr.copy()
        if planted is not None:
            i, j = (_servo_kernel.PACKED_ARRAYS.index(n) for n in ("tau", planted))
            ptr[i], ptr[j] = ptr[j], ptr[i]
        ik, out = p.ik, []
        for u in _commands(10, 0.5, seed=4):
            head = (u, p.setpoint, _TRACKER, p._q_target, p._warn_counts, p._jnt_limited,
                    p._jnt_lo, p._jnt_hi, p._dq_max, p._sat_level, p.acceleration_limits,
                    ik.tol_m, ik.tol_rad, ik.max_iter, p._no_ff)
            if packed:
                code = _servo_kernel.step_packed(*head, p._warn_v, ptr, fa.shape, fa.ival, fa.fval)
            else:
                code = _servo_kernel.step(*head, *_unpacked(p))
            d, ro = p.data, p._ro
            out.append((code, b"".join(np.asarray(a).tobytes() for a in (
                d.qpos, d.qvel, d.act, d.ctrl, p._q_target, p._tau, p._tau_servo, ro.states,
                ro.pos, ro.quat, ro.dist, ro.res, p._clip_counts, p._vel_counts))))
        traces.append(out)
    return traces[0], traces[1]


def test_packed_kernel_is_the_85_argument_kernel_to_the_bit() -> None:
    # The packed step reads every buffer through its address: the same call of the same
    # kernel on the same memory, so every verdict and byte agrees (no tolerance).
    packed, direct = _kernel_trace(None)
    assert packed == direct


def test_packed_kernel_check_fails_on_a_planted_address() -> None:
    # Planted: the addresses of the torques and the servo torques swapped in the table
    # (each written where the other belongs): the comparison above sees it.
    packed, direct = _kernel_trace("tau_servo")
    assert packed != direct


def test_packing_refuses_a_strided_buffer(servo: ServoPlant) -> None:
    # A buffer the kernel cannot address as one C-contiguous block: refused when packed,
    # naming it, never read through a wrong stride.
    from robq_sim.plants.servo import _pack_step_args

    args = list(_unpacked(servo))
    i = list(inspect.signature(_servo_kernel.step.py_func).parameters)[15:].index("tau")
    args[i] = np.zeros(12)[::2]
    with pytest.raises(TypeError, match=r"^tau: expected a C-contiguous"):
        _pack_step_args(tuple(args))


def _after_one_step(p, base, way: str) -> tuple[bytes, bytes, int]:
    """From a copy of ``base``: one physics step (the kinematics then lag one step behind),
    then ``way`` ("forward": mj_forward; "settle": :func:`_servo_kernel.settle`; "kinematics":
    mj_kinematics alone, planted); the site's pose and Jacobian as bytes, then the state after
    ten more physics steps as bytes, and the constraints active in that first step."""
    m = p.model
    d = copy.copy(base)
    mujoco.mj_step(m, d)
    nefc = int(d.nefc)
    fa = p._fused_args()
    if way == "forward":
        mujoco.mj_forward(m, d)
    elif way == "settle":
        assert not _servo_kernel.settle(fa.arrays["ikfn"], fa.arrays["sfn"][1], m._address,
                                        d._address, d.qpos, d.qvel)
    else:
        mujoco.mj_kinematics(m, d)
    J = np.zeros((6, m.nv))
    mujoco.mj_jacSite(m, d, J[:3], J[3:], p._site)
    read = d.site_xpos[p._site].tobytes() + d.site_xmat[p._site].tobytes() + J.tobytes()
    mujoco.mj_step(m, d, 10)
    after = b"".join(np.asarray(a).tobytes() for a in (
        d.qpos, d.qvel, d.act, d.qacc, d.qacc_warmstart, d.qfrc_actuator, d.actuator_force))
    return read, after, nefc


@pytest.mark.parametrize("at_limit", [False, True])
def test_settle_gives_the_read_outs_and_the_next_period_of_mj_forward(servo: ServoPlant,
                                                                     at_limit: bool) -> None:
    # A period ends in mj_kinematics + mj_comPos instead of mj_forward: the site's pose and
    # Jacobian (the read-outs) and the next ten physics steps (state, accelerations, the
    # solver's warm start, the torques) are the same bytes, with the constraint solver at
    # work (the joints' friction loss; and a joint limit): it warm-starts from
    # qacc_warmstart, which mj_forward does not write. Planted: mj_kinematics alone leaves the Jacobian stale.
    p = servo
    p.compiled_physics = True
    p.reset(np.zeros((3, 2)))
    for _ in range(3):
        p.step(np.array([0.3, 0.0, -0.2]))
    base = copy.copy(p.data)
    if at_limit:
        j = int(np.flatnonzero(p.model.jnt_limited)[1])
        base.qpos[j] = p.model.jnt_range[j, 1] + 0.02
    fwd, settled, planted = (_after_one_step(p, base, w) for w in ("forward", "settle", "kinematics"))
    assert settled == fwd
    # the solver was at work: a friction-loss row per joint, and the limit's row
    assert fwd[2] == int((p.model.dof_frictionloss > 0).sum()) + at_limit > 0
    assert planted[0] != fwd[0]


def test_settle_runs_mj_forward_beyond_mujocos_bound(servo: ServoPlant) -> None:
    # A qvel entry beyond mjMAXVAL (MuJoCo's next step warns and resets there): settle runs
    # mj_forward itself, so the data is as mj_forward leaves it, to the bit.
    p = servo
    p.reset(np.zeros((3, 2)))
    fa = p._fused_args()
    m = p.model
    for v in (2.0 * _servo_kernel.MAXVAL, np.nan):
        a, b = copy.copy(p.data), copy.copy(p.data)
        for d in (a, b):
            d.qvel[2] = v
        mujoco.mj_forward(m, a)
        assert _servo_kernel.settle(fa.arrays["ikfn"], fa.arrays["sfn"][1], m._address,
                                    b._address, b.qpos, b.qvel)
        assert a.qacc.tobytes() == b.qacc.tobytes() and a.cdof.tobytes() == b.cdof.tobytes()


def _reading(tp, seed: int, slow: bool, planted: bool = False) -> bytes:
    """The tracked plant's reading and extras after its last period, from the compiled
    read-outs or (``slow``) from the tool position and the tracker's own distance."""
    arm = tp.arm
    saved = arm._ro_tracker, arm._ro.dist[0]
    if slow:
        arm._ro_tracker = None  # not the tracker's array: the read-outs' distance is not used
    if planted:
        arm._ro.dist[0] *= 1.0 + 1e-12
    meas = tp.measure(np.random.default_rng(seed), tp.arm.k)
    ex = tp.extras()
    arm._ro_tracker, arm._ro.dist[0] = saved
    out = b"".join(np.asarray(a).tobytes() for yv in meas for a in yv)
    return out + b"".join(np.asarray(ex[k]).tobytes() for k in sorted(ex))


def test_tracked_reading_from_the_read_outs_is_the_tool_positions_to_the_bit() -> None:
    # After every compiled period the tracked plant reads the tool and the tracker's radius
    # from the period's read-outs; the same reading, bounds and extras (bytes) as from the
    # tool position and the tracker's own distance. Planted: the read-outs' distance off by
    # one part in 1e12 (one ulp can round away in r = 15 um + 5 um/m d) changes the radius,
    # and the comparison sees it.
    from robq_sim.plants.arm_run import TrackedArmPlant

    tp = TrackedArmPlant(ServoConfig())
    tp.reset([np.zeros(2)] * 3)
    for k, u in enumerate(_commands(8, 0.5, seed=6)):
        tp.step([np.array([v]) for v in u], None)
        if k:  # from the second period on, compiled
            assert tp.arm._ro_k == tp.arm.k
            assert _reading(tp, k, False) == _reading(tp, k, True)
    assert _reading(tp, 0, False, planted=True) != _reading(tp, 0, True)


def _arm_kernel_trace(planted: bool) -> tuple[list, list]:
    """Ten periods of two inverse-dynamics arms from the same state, one through the packed
    kernel (``planted``: the addresses of the bias and passive forces swapped in its table,
    so that the law reads each for the other), one through
    the 38-argument kernel: per period the event and the state's and read-outs' bytes."""
    from robq_sim.plants import _arm_kernel

    traces = []
    for packed in (True, False):
        p = ArmPlant(ArmConfig())
        p.compiled_physics = True
        p.reset(np.zeros((3, 2)))
        for _ in range(3):
            p.step(np.array([0.2, -0.1, 0.1]))
        fa = p._fused
        ptr = fa.ptr.copy()
        if planted:
            i, j = (_arm_kernel.PACKED_ARRAYS.index(n) for n in ("bias", "passive"))
            ptr[i], ptr[j] = ptr[j], ptr[i]
        args = []
        names = list(inspect.signature(_arm_kernel.step.py_func).parameters)[5:]
        for name in names:
            if name in fa.arrays:
                args.append(fa.arrays[name])
            elif name in _arm_kernel.PACKED_INTS:
                args.append(int(fa.ival[_arm_kernel.PACKED_INTS.index(name)]))
            else:
                assert name == "warn"
                args.append(p._warn_v)
        out = []
        for u in _commands(10, 0.5, seed=5):
            head = (u, p.setpoint, p._warn_counts, p._guard.rows, _TRACKER)
            if packed:
                code = _arm_kernel.step_packed(*head, p._warn_v, ptr, fa.shape, fa.ival)
            else:
                code = _arm_kernel.step(*head, *args)
            d, ro = p.data, p._ro
            out.append((code, b"".join(np.asarray(a).tobytes() for a in (
                d.qpos, d.qvel, d.ctrl, ro.states, ro.pos, ro.quat, ro.dist, p._clip_counts,
                p._state))))
        traces.append(out)
    return traces[0], traces[1]


def test_packed_arm_kernel_is_the_38_argument_kernel_to_the_bit() -> None:
    # As for the servo: the same call on the same memory, every event and byte the same;
    # planted, the addresses of the bias and passive forces swapped, and the comparison
    # sees it.
    packed, direct = _arm_kernel_trace(False)
    assert packed == direct
    bad, direct = _arm_kernel_trace(True)
    assert bad != direct
