"""The environment's stacked step against its plain step: the same values to the bit, the
same draws, the same state after it, and None (nothing done) wherever it cannot take the
step.

Two environments of one scenario and seed step through the same commands, one by
``step(list(U))``, the other by ``step_stacked(U)`` (``step`` where it returns None, or
where a pattern asks for a plain step): every state, reading, bound and extra is compared
by dtype, shape and bytes, every scalar by its exact type and bits, and the plant's and the
streams' state at the end. The comparisons are exact (no tolerance): the stacked step makes
the same draws and the same float64 operations in the same order. Each checker is first
shown to fail on planted input (a reading one ulp off, a scalar of another type, a skipped
draw, a draw made before a None, a shared buffer).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from robq_sim.environment import Environment, Observation, StackedStep
from robq_sim.errors import DivergenceError
from robq_sim.noise import NoiseModel
from robq_sim.plants.arm_run import TrackedArmPlant
from robq_sim.plants.base import Plant
from robq_sim.runner import run
from robq_sim.scenarios import load_scenario
from robq_sim.scenarios.build import build_environment, build_plant
from robq_sim.tasks.base import NEVER, pure_schedule, quiet_until
from robq_sim.tasks.references import Setpoint


def _env(name: str, seed: int = 3, noise: str | None = None, **arm: Any) -> Environment:
    """The scenario's environment, seeded and reset (``arm``: keys replacing ``[arm]``'s)."""
    sc = load_scenario(name)
    if arm:
        sc = sc.with_overrides(arm={**sc.arm, **arm})
    nm = NoiseModel(noise if noise is not None else sc.noise)
    env = build_environment(sc, nm, build_plant(sc, nm, seed))
    env.seed(seed)
    env.reset()
    return env


def _same(a: Any, b: Any) -> bool:
    """Bit for bit and of the same type: arrays by dtype, shape and bytes; floats by their
    bits (NaN equal to NaN, -0.0 not 0.0); anything else by type and ==."""
    if type(a) is not type(b):
        return False
    if isinstance(a, np.ndarray):
        return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
    if isinstance(a, float):
        return np.float64(a).tobytes() == np.float64(b).tobytes()
    return bool(a == b)


def _mismatch(a: Observation, b: Observation) -> str | None:
    """Where two observations differ (None: nowhere), bit for bit and type for type."""
    if not _same(a.k, b.k):
        return f"k {a.k} != {b.k}"
    if len(a.states) != len(b.states) or len(a.loops) != len(b.loops):
        return "loop counts"
    for i, (x, y) in enumerate(zip(a.states, b.states, strict=True)):
        if not _same(x, y):
            return f"state {i} at k = {a.k}"
    for i, (p, q) in enumerate(zip(a.loops, b.loops, strict=True)):
        for f in ("y", "V", "shift"):
            if not _same(getattr(p, f), getattr(q, f)):
                return f"loop {i} {f} at k = {a.k}"
    if list(a.extras) != list(b.extras):
        return f"extras keys {list(a.extras)} != {list(b.extras)}"
    for key in a.extras:
        if not _same(a.extras[key], b.extras[key]):
            return f"extra {key!r} at k = {a.k}"
    return None


def _stacked_mismatch(obs: Observation, s: StackedStep, layout: tuple) -> str | None:
    """Where a StackedStep's own arrays differ from the plain step's Observation."""
    for i, x in enumerate(obs.states):
        if not _same(s.X[i], x):
            return f"X[{i}]"
    for i, lo in enumerate(obs.loops):
        if not (_same(s.Y[i], lo.y) and _same(s.V[i], lo.V)):
            return f"Y or V [{i}]"
    arrays = [v.ravel() for v in obs.extras.values() if isinstance(v, np.ndarray)]
    if not _same(s.flat, np.concatenate(arrays)):
        return "flat"
    scalars = tuple(v for v in obs.extras.values() if not isinstance(v, np.ndarray))
    if len(s.scalars) != len(scalars) or not all(map(_same, s.scalars, scalars)):
        return f"scalars {s.scalars} != {scalars}"
    if layout != tuple((k, v.shape if isinstance(v, np.ndarray) else None)
                       for k, v in obs.extras.items()):
        return "layout"
    return None


def _state(env: Environment) -> bytes:
    """The environment's, streams' and plant's state, as bytes (what a step may change)."""
    out = [repr(env.k).encode()]
    for rng in (env._rng_w, env._rng_v):
        bg = getattr(rng, "bit_generator", None)
        out.append(repr(bg.state if bg is not None else rng.__dict__).encode())
    plant = env.plant
    if isinstance(plant, TrackedArmPlant):
        arm, d = plant.arm, plant.arm.data
        out += [np.asarray(getattr(d, f)).tobytes() for f in ("qpos", "qvel", "act", "ctrl", "qacc", "time")]
        out += [repr(plant._force_rng.bit_generator.state).encode(),
                repr((arm._k, arm._ro_k, arm._counts_same, arm.physics_clip_count,
                      arm._clip_counts.tolist(), plant._r_fresh, plant._r_at,
                      plant.limit_counts)).encode(),
                arm._ro.pos.tobytes(), arm._ro.states.tobytes(), arm.setpoint.tobytes()]
    return b"".join(out)


def _commands(name: str, steps: int, seed: int = 0) -> np.ndarray:
    """(N, 3, 1) commands: a closed-loop run's u(k) (seed 3) for ``steps`` // 2 steps, then
    uniform draws within +-3 mm with a zero command, 20 within +-1e-8 mm and 20 within
    +-60 mm (torques at their limits)."""
    t = run(name, seed=3, steps=steps // 2, figures=False, progress=False).table
    u = np.asarray(t.column("u_0").to_numpy(zero_copy_only=False), dtype=float).reshape(-1, 3)
    u = u[:-1]  # the last row is the final state's: no control (NaN)
    assert np.isfinite(u).all()
    g = np.random.default_rng(seed)
    rest = g.uniform(-3.0, 3.0, size=(steps - u.shape[0], 3))
    rest[5] = 0.0
    rest[20:40] *= 1e-8 / 3.0
    rest[60:80] *= 20.0
    U = np.concatenate([u, rest])[:steps]
    return np.ascontiguousarray(U[:, :, None])


def _twin_run(name: str, U: np.ndarray, stacked_at: Callable[[int], bool],
              **arm: Any) -> tuple[str | None, list[int], Environment, Environment]:
    """Step twins through ``U``: plain, and stacked where ``stacked_at(k)`` (plain where the
    stacked step returns None). (the first mismatch or None, the steps that returned None,
    the twins)."""
    a, b = _env(name, **arm), _env(name, **arm)
    nones = []
    for k, u in enumerate(U):
        oa = a.step(list(u))
        if stacked_at(k):
            s = b.step_stacked(u)
            if s is None:
                nones.append(k)
                ob = b.step(list(u))
            else:
                why = _stacked_mismatch(oa, s, b.extras_layout())
                if why is not None:
                    return f"{why} at k = {k + 1}", nones, a, b
                ob = b.observation_of(s)
        else:
            ob = b.step(list(u))
        why = _mismatch(oa, ob)
        if why is not None:
            return why, nones, a, b
    if _state(a) != _state(b):
        return "the state after the run", nones, a, b
    return None, nones, a, b


@pytest.fixture(scope="module")
def arm_commands() -> np.ndarray:
    return _commands("arm", 300)


@pytest.fixture(scope="module")
def servo_commands() -> np.ndarray:
    return _commands("arm-servo", 300)


# ---------------------------------------------------------------------- the checkers
def test_the_comparisons_fail_on_planted_differences() -> None:
    # one ulp, a float of another type, a bool as an int, -0.0 against 0.0, a shape
    x = np.array([1.5, -2.0])
    assert _same(x, x.copy()) and _same(0.1, 0.1) and _same(True, True) and _same(3, 3)
    assert not _same(x, np.array([np.nextafter(1.5, 2.0), -2.0]))
    assert not _same(0.1, np.float64(0.1)) and not _same(True, 1) and not _same(0.0, -0.0)
    assert not _same(x, x.reshape(2, 1)) and not _same(x, x.astype(np.float32))
    env = _env("arm")
    obs = env.step([np.zeros(1)] * 3)
    y0 = obs.loops[0].y
    off = obs._replace(loops=(obs.loops[0]._replace(y=np.nextafter(y0, np.inf)), *obs.loops[1:]))
    assert _mismatch(obs, obs) is None and _mismatch(obs, off) == "loop 0 y at k = 1"
    extras = dict(obs.extras)
    extras["tracker_r_mm"] = np.float64(extras["tracker_r_mm"])
    assert _mismatch(obs, obs._replace(extras=extras)) == "extra 'tracker_r_mm' at k = 1"
    swapped = dict(reversed(list(obs.extras.items())))
    assert _mismatch(obs, obs._replace(extras=swapped)).startswith("extras keys")


def test_the_stacked_comparison_fails_on_planted_arrays() -> None:
    # each of the StackedStep's fields one ulp off (or of another type) is found
    a, b = _env("arm"), _env("arm")
    for _ in range(2):
        a.step([np.zeros(1)] * 3)
        b.step([np.zeros(1)] * 3)
    obs, s = a.step(list(_U)), b.step_stacked(_U)
    assert s is not None
    layout = b.extras_layout()
    assert _stacked_mismatch(obs, s, layout) is None

    def ulp(x: np.ndarray) -> np.ndarray:
        y = x.copy()
        y.flat[-1] = np.nextafter(y.flat[-1], np.inf)
        return y

    sc = list(s.scalars)
    sc[2] = np.float64(sc[2])
    for planted, where in ((s._replace(X=ulp(s.X)), "X[2]"), (s._replace(Y=ulp(s.Y)), "Y or V [2]"),
                           (s._replace(V=ulp(s.V)), "Y or V [2]"), (s._replace(flat=ulp(s.flat)), "flat"),
                           (s._replace(scalars=tuple(sc)), "scalars")):
        assert (_stacked_mismatch(obs, planted, layout) or "").startswith(where)
    assert _stacked_mismatch(obs, s, layout[::-1]) == "layout"


# ---------------------------------------------------------------------- bit for bit
@pytest.mark.parametrize("pattern", ["every", "alternate", "runs"])
@pytest.mark.parametrize("name", ["arm", "arm-servo"])
def test_stacked_steps_are_the_plain_steps_to_the_bit(name: str, pattern: str, arm_commands,
                                                      servo_commands) -> None:
    # every step stacked (None only at a reset's first two periods), every other step,
    # and runs of three stacked steps then two plain ones
    U = arm_commands if name == "arm" else servo_commands
    at = {"every": lambda k: True, "alternate": lambda k: k % 2 == 0,
          "runs": lambda k: k % 5 < 3}[pattern]
    why, nones, a, b = _twin_run(name, U, at)
    assert why is None
    assert nones == [k for k in (0, 1) if at(k)]
    assert a.k == b.k == len(U)
    assert b.plant.limit_counts == a.plant.limit_counts
    assert sum(b.plant.limit_counts["torque_clip_periods"]) > 0  # the clipping branch ran


def test_a_new_run_after_stacked_steps_is_the_plain_run(arm_commands) -> None:
    # reset with another seed after a stacked run: the buffers and the table of addresses
    # still serve, the values as the plain twin's
    a, b = _env("arm-servo"), _env("arm-servo")
    for seed in (3, 5):
        if seed != 3:
            a.reset(seed)
            b.reset(seed)
        for u in arm_commands[:40]:
            oa = a.step(list(u))
            s = b.step_stacked(u)
            ob = b.step(list(u)) if s is None else b.observation_of(s)
            assert _mismatch(oa, ob) is None
    assert _state(a) == _state(b)


def test_a_period_handed_back_to_python_is_read_by_the_python_calls(monkeypatch,
                                                                     servo_commands) -> None:
    # the servo's compiled step hands some periods back (as where LAPACK finds the IK's
    # matrix singular): the Python step takes them, no fresh read-outs are left, and the
    # stacked step fills its arrays from measure, states and extras: the same bits
    from robq_sim.plants import _servo_kernel as K

    handed = []

    def handing(arm, real):  # type: ignore[no-untyped-def]
        def kernel(*args):  # type: ignore[no-untyped-def]
            if arm._k in (4, 9, 10):
                handed.append(arm._k)
                return K.PYTHON  # before any physics, as the kernel hands a period back
            return real(*args)
        return kernel

    a, b = _env("arm-servo"), _env("arm-servo")
    a.plant.arm._step_kernel = handing(a.plant.arm, K.step_packed)  # the plain step's call
    b.plant.arm._step_kernel = handing(b.plant.arm, K.step_packed)
    monkeypatch.setattr(K, "stacked_period", handing(b.plant.arm, K.stacked_period))  # the bound step's
    python_read = []
    orig = TrackedArmPlant._stacked_python

    def seen(self, st, rng, k):  # type: ignore[no-untyped-def]
        python_read.append(k)
        return orig(self, st, rng, k)

    monkeypatch.setattr(TrackedArmPlant, "_stacked_python", seen)
    for u in servo_commands[:20]:
        oa = a.step(list(u))
        s = b.step_stacked(u)
        if s is None:
            ob = b.step(list(u))
        else:
            assert _stacked_mismatch(oa, s, b.extras_layout()) is None
            ob = b.observation_of(s)
        assert _mismatch(oa, ob) is None
    assert _state(a) == _state(b)
    assert python_read == [5, 10, 11] and handed == [4, 4, 9, 9, 10, 10]  # both twins
    assert b._bound is not None  # the bound step took them


def test_a_command_the_servo_cannot_reach_fails_as_the_plain_step_does(servo_commands) -> None:
    # a target 2 m away: the compiled step hands the period back, the Python step raises
    # the same DivergenceError, and the twins are left in the same state
    a, b = _env("arm-servo"), _env("arm-servo")
    for u in servo_commands[:6]:
        a.step(list(u))
        if b.step_stacked(u) is None:
            b.step(list(u))
    far = np.full((3, 1), 2000.0)
    with pytest.raises(DivergenceError) as ea:
        a.step(list(far))
    with pytest.raises(DivergenceError) as eb:
        b.step_stacked(far)
    assert str(ea.value) == str(eb.value) and "unreachable" in str(ea.value)
    assert _state(a) == _state(b)


def test_the_sphere_tracker_model_is_stacked_to_the_bit(arm_commands) -> None:
    why, nones, _, _ = _twin_run("arm", arm_commands[:120], lambda k: True,
                                 tracker_error_model="sphere")
    assert why is None and nones == [0, 1]


def test_a_reference_change_is_taken_by_the_plain_step(arm_commands) -> None:
    # arm-waypoints switches its target at k = 100 and 200: the step into each switch
    # (k + 1 a switch) returns None and the plain step takes it, with its shifts
    why, nones, a, _ = _twin_run("arm-waypoints", np.concatenate([arm_commands, arm_commands])[:230],
                                 lambda k: True)
    assert why is None
    assert nones == [0, 1, 99, 199]
    assert a.plant.arm.setpoint.tobytes() != _env("arm-waypoints").plant.arm.setpoint.tobytes()


def test_a_path_is_taken_by_the_plain_step(servo_commands) -> None:
    # a moving reference: every stacked step is None (the reference at k + 1 is the task's
    # motion), nothing done, and the plain steps make the same run
    why, nones, a, _ = _twin_run("arm-servo-line", servo_commands[:60], lambda k: True)
    assert why is None and nones == list(range(60))
    assert a.plant._motion is not None


def test_a_copied_arm_data_repacks_the_stacked_table(arm_commands) -> None:
    # the stacked table holds addresses into the arm's MjData: a plant whose data address
    # changed (its _stack_d no longer that address) packs it again, the same values after
    U = arm_commands[:40]
    a, b = _env("arm"), _env("arm")
    for u in U[:10]:
        a.step(list(u))
        if b.step_stacked(u) is None:
            b.step(list(u))
    old = b.plant._stack
    b.plant._stack_d = -2  # as after a copy: another MjData address than the one packed for
    b._bound = None  # the checked step (a bound step holds its own MjData: checked per call)
    for u in U[10:]:
        oa = a.step(list(u))
        s = b.step_stacked(u)
        assert s is not None and _mismatch(oa, b.observation_of(s)) is None
    assert b.plant._stack is not old


class _Scripted:
    """A stand-in for the tracker's stream: standard_normal and random from scripts."""

    def __init__(self) -> None:
        g = np.random.default_rng(11)
        self.normals = list(g.standard_normal((400, 3)))
        self.uniforms = list(g.random(400))
        self.calls: list[str] = []

    def standard_normal(self, size: int) -> np.ndarray:
        self.calls.append("n")
        return np.array(self.normals.pop(0)[:size])

    def random(self) -> float:
        self.calls.append("u")
        return float(self.uniforms.pop(0))


def test_a_zero_normal_draw_is_drawn_again_as_the_plain_step_does(arm_commands) -> None:
    # the direction's redraw (|g| = 0, probability zero): the same draws in the same order
    a, b = _env("arm"), _env("arm")
    a._rng_v, b._rng_v = _Scripted(), _Scripted()
    for u in arm_commands[:2]:
        a.step(list(u))
        b.step(list(u))
    a._rng_v.normals[:0] = [np.zeros(3), np.zeros(3)]  # two zero draws before the next reading
    b._rng_v.normals[:0] = [np.zeros(3), np.zeros(3)]
    for u in arm_commands[2:30]:
        oa = a.step(list(u))
        s = b.step_stacked(u)
        assert s is not None and _mismatch(oa, b.observation_of(s)) is None
    assert a._rng_v.calls == b._rng_v.calls
    assert a._rng_v.calls[:8] == ["n", "u", "n", "u", "n", "n", "n", "u"]


def test_the_bit_check_fails_on_a_planted_reading_and_a_skipped_draw(monkeypatch, arm_commands) -> None:
    # the reading one ulp off in the stacked buffer; the uniform radius draw skipped
    U = arm_commands[:20]
    real = TrackedArmPlant.step_stacked

    def ulp(self, U, rng, k):  # type: ignore[no-untyped-def]
        out = real(self, U, rng, k)
        if out is not None:
            out[1][2, 0] = np.nextafter(out[1][2, 0], np.inf)
        return out

    monkeypatch.setattr(TrackedArmPlant, "step_stacked", ulp)
    why, _, _, _ = _twin_run("arm", U, lambda k: True)
    assert why == "Y or V [2] at k = 3"
    monkeypatch.setattr(TrackedArmPlant, "step_stacked", real)

    class NoRadiusDraw(np.random.Generator):
        def random(self, *args, **kw):  # type: ignore[no-untyped-def]
            return 1.0  # the radius draw skipped: rho = r

    def skip(self, U, rng, k):  # type: ignore[no-untyped-def]
        fake = NoRadiusDraw(rng.bit_generator)  # the same stream, its uniform draw skipped
        return real(self, U, fake, k)

    monkeypatch.setattr(TrackedArmPlant, "step_stacked", skip)
    why, _, _, _ = _twin_run("arm", U, lambda k: True)
    assert why is not None and why.startswith("Y or V [0] at k = 3")


# ---------------------------------------------------------------------- observation_of
def test_observation_of_is_a_copy_with_the_plain_steps_types(arm_commands) -> None:
    a, b = _env("arm-servo"), _env("arm-servo")
    for u in arm_commands[:3]:
        a.step(list(u))
        b.step(list(u))
    u = arm_commands[3]
    oa = a.step(list(u))
    s = b.step_stacked(u)
    assert s is not None
    assert s.X.shape == (3, 2) and s.Y.shape == (3, 1) and s.V.shape == (3, 1, 1)
    layout = b.extras_layout()
    assert s.flat.shape == (sum(math.prod(sh) for _, sh in layout if sh is not None),)
    assert [type(v) for v in s.scalars] == [bool, int, float]
    ob = b.observation_of(s)
    assert _mismatch(oa, ob) is None
    assert [type(v) for v in ob.extras.values()] == [type(v) for v in oa.extras.values()]
    for arr in (s.X, s.Y, s.V, s.flat):  # the observation holds copies
        arr[...] = np.nan
    assert _mismatch(oa, ob) is None
    planted = Observation(ob.k, ob.loops, tuple(s.X), ob.extras)  # views of the buffers
    assert _mismatch(oa, planted) == "state 0 at k = 4"
    # the next stacked step writes the same buffers
    s2 = b.step_stacked(arm_commands[4])
    assert s2 is not None and s2.X is s.X and s2.flat is s.flat
    assert b.extras_layout() == layout


# ---------------------------------------------------------------------- None: nothing done
def _grouped() -> Environment:
    e = _env("arm")
    env = Environment(e.plant, e.task, e.noise, e.initial_sets, e.weights, groups=[(0, 1, 2)])
    env.seed(3)
    env.reset()
    return env


class _Drifting(Setpoint):
    """A setpoint task whose class does not itself declare its schedule pure."""


def _impure() -> Environment:
    env = _env("arm")
    env.task = _Drifting(env.task.setpoint)
    return env


def _numpy_path() -> Environment:
    env = _env("arm")
    env.plant.arm.compiled_physics = False
    return env


_U = np.full((3, 1), 0.25)
#: case -> (a maker of the environment, the stacked step's commands)
NONE_CASES: dict[str, tuple[Callable[[], Environment], np.ndarray]] = {
    "coupled loops": (_grouped, np.full((1, 3), 0.25)),
    "adversarial noise": (lambda: _env("arm", noise="adversarial"), _U),
    "a plant drawing w": (lambda: _env("paper-example2"), np.zeros((1, 1))),
    "a path": (lambda: _env("arm-servo-line"), _U),
    "an impure task": (_impure, _U),
    "a tool force": (lambda: _env("arm", force_bound_N=1.0), _U),
    "tracker latency": (lambda: _env("arm", tracker_latency_steps=1), _U),
    "the worst tracker": (lambda: _env("arm", tracker_error_model="worst"), _U),
    "the numpy path": (_numpy_path, _U),
    "another architecture": (lambda: _env("arm-servo-industrial"), _U),
    "a (3,) command": (lambda: _env("arm"), np.full(3, 0.25)),
    "a (3, 2) command": (lambda: _env("arm"), np.full((3, 2), 0.25)),
    "a float32 command": (lambda: _env("arm"), _U.astype(np.float32)),
    "a strided command": (lambda: _env("arm"), np.full((6, 1), 0.25)[::2]),
    "a list": (lambda: _env("arm"), [np.full(1, 0.25)] * 3),
    "a NaN command": (lambda: _env("arm"), np.array([[0.25], [np.nan], [0.0]])),
}


@pytest.mark.parametrize("case", list(NONE_CASES))
def test_a_step_it_cannot_take_is_none_and_touches_nothing(case: str) -> None:
    make, U = NONE_CASES[case]
    env = make()
    plain = make()
    cmd = [np.zeros(len(g)) for g in env.groups]  # one control per plant axis in a loop
    for _ in range(2):
        env.step(cmd)
        plain.step(cmd)
    before = _state(env)
    assert env.step_stacked(U) is None  # type: ignore[arg-type]
    assert _state(env) == before == _state(plain)
    if case == "a NaN command":  # the plain step refuses it, as without the stacked try
        with pytest.raises(Exception) as a:
            env.step(list(U))
        with pytest.raises(Exception) as b:
            plain.step(list(U))
        assert type(a.value) is type(b.value) and str(a.value) == str(b.value)
    else:  # the plain step goes on as if the stacked one had not been tried
        assert _mismatch(env.step(cmd), plain.step(cmd)) is None


@pytest.mark.parametrize("k", [0, 1])
def test_a_resets_first_two_periods_are_none(k: int) -> None:
    env = _env("arm-servo")
    for _ in range(k):
        env.step([np.zeros(1)] * 3)
    before = _state(env)
    assert env.step_stacked(_U) is None and _state(env) == before
    env.step(list(_U))
    assert env.k == k + 1


def test_the_none_check_fails_on_a_planted_draw(monkeypatch) -> None:
    # a stacked step that draws from the tracker's stream before it finds it cannot go on
    real = TrackedArmPlant.step_stacked

    def drawing(self, U, rng, k):  # type: ignore[no-untyped-def]
        rng.standard_normal(3)
        return real(self, U, rng, k)

    monkeypatch.setattr(TrackedArmPlant, "step_stacked", drawing)
    env = _env("arm", tracker_latency_steps=1)
    before = _state(env)
    assert env.step_stacked(_U) is None and _state(env) != before


def test_the_default_plant_has_no_stacked_step() -> None:
    assert Plant.step_stacked(_env("arm").plant, _U, np.random.default_rng(0), 1) is None


def test_pure_schedule_is_read_from_the_tasks_own_class() -> None:
    env = _env("arm")
    assert pure_schedule(env.task)
    assert not pure_schedule(_Drifting(env.task.setpoint))
    assert pure_schedule(_env("arm-waypoints").task) and pure_schedule(_env("arm-servo-line").task)



# ---------------------------------------------------------------------- the bound step
def _bound_env(name: str) -> Environment:
    """The scenario's environment after the two plain steps of a reset and one stacked
    step, which binds the plant's stacked step for the steps after it."""
    env = _env(name)
    for _ in range(2):
        env.step([np.zeros(1)] * 3)
    assert env.step_stacked(np.zeros((3, 1))) is not None and env._bound is not None
    return env


@pytest.mark.parametrize("name", ["arm", "arm-servo"])
def test_the_bound_step_takes_the_steps_of_a_run(monkeypatch, name: str, arm_commands,
                                                  servo_commands) -> None:
    # after the step that binds it, the checked step is not asked again (its calls
    # counted) and every value is the plain step's, to the bit
    from robq_sim.plants.arm import ArmPlant
    from robq_sim.plants.servo import ServoPlant

    U = arm_commands if name == "arm" else servo_commands
    checked, handed = [], []
    real = TrackedArmPlant.step_stacked
    cls = ArmPlant if name == "arm" else ServoPlant
    done = cls.stacked_done

    def counted(self, U, rng, k):  # type: ignore[no-untyped-def]
        checked.append(k)
        return real(self, U, rng, k)

    def handed_back(self, *args):  # type: ignore[no-untyped-def]
        handed.append(self._k)
        return done(self, *args)

    monkeypatch.setattr(TrackedArmPlant, "step_stacked", counted)
    monkeypatch.setattr(cls, "stacked_done", handed_back)
    why, nones, _, b = _twin_run(name, U, lambda k: True)
    assert why is None and nones == [0, 1]
    assert b._bound is not None
    # the reset's two periods (None) and the step that binds it, k = 3; the periods the
    # compiled call hands back (a torque clipped, a limit count grown: the commands at the
    # torque limits) are taken on by the bound step itself
    assert checked == [1, 2, 3] and len(handed) >= 10


BAD_COMMANDS: dict[str, Any] = {
    "a (3,) command": np.full(3, 0.25),
    "a (3, 2) command": np.full((3, 2), 0.25),
    "a (2, 1) command": np.full((2, 1), 0.25),
    "a float32 command": _U.astype(np.float32),
    "a strided command": np.full((6, 1), 0.25)[::2],
    "a read-only command": np.full((3, 1), 0.25),
    "a list": [np.full(1, 0.25)] * 3,
    "a NaN command": np.array([[0.25], [np.nan], [0.0]]),
    "an infinite command": np.array([[0.25], [0.0], [-np.inf]]),
}
BAD_COMMANDS["a read-only command"].setflags(write=False)


@pytest.mark.parametrize("name", ["arm", "arm-servo"])
@pytest.mark.parametrize("case", list(BAD_COMMANDS))
def test_the_bound_step_refuses_what_the_checked_step_refuses(name: str, case: str) -> None:
    # a command the bound step's compiled call or its dispatch refuses: None where the
    # checked step refuses it, nothing touched; a read-only one it leaves to the checked
    # step, which takes it
    env, plain = _bound_env(name), _bound_env(name)
    U = BAD_COMMANDS[case]
    before = _state(env)
    s = env.step_stacked(U)
    if case == "a read-only command":  # copied from then on, by the same bound step
        bound = env._bound
        for _ in range(4):
            ob = plain.step(list(U))
            assert s is not None and _mismatch(ob, env.observation_of(s)) is None
            s = env.step_stacked(U)
        assert env._bound is bound
        return
    assert s is None and _state(env) == before == _state(plain)
    cmd = [np.full(1, 0.1)] * 3
    assert _mismatch(env.step(cmd), plain.step(cmd)) is None
    s = env.step_stacked(np.full((3, 1), 0.1))
    assert s is not None and _mismatch(plain.step(cmd), env.observation_of(s)) is None


def test_a_zero_direction_in_the_bound_step_is_drawn_again_in_the_plain_order() -> None:
    # the bound step draws the uniform before its compiled call finds |g| = 0: it gives
    # the uniform back to the stream (PCG64, one output) and draws as reading_list draws.
    # Planted: the first normal draw of the next two readings zero (consuming nothing).
    zeros = {"a": 0, "b": 0}

    class ZeroFirst(np.random.Generator):  # the plain twin's stream
        def standard_normal(self, *args, **kw):  # type: ignore[no-untyped-def]
            if zeros["a"]:
                zeros["a"] -= 1
                return np.zeros(3)
            return super().standard_normal(*args, **kw)

    a, b = _bound_env("arm"), _bound_env("arm")
    a._rng_v = ZeroFirst(a._rng_v.bit_generator)
    step = b._bound.step
    cells = dict(zip(step.__code__.co_freevars, step.__closure__, strict=True))
    real = cells["normal"].cell_contents

    def planted(out):  # type: ignore[no-untyped-def]
        if zeros["b"]:
            zeros["b"] -= 1
            out[:] = 0.0
            return out
        return real(out=out)

    cells["normal"].cell_contents = planted
    for i, u in enumerate(_commands_fixed()):
        if i in (3, 7):
            zeros["a"] = zeros["b"] = 1 if i == 3 else 2
        oa = a.step(list(u))
        s = b.step_stacked(u)
        assert s is not None and _mismatch(oa, b.observation_of(s)) is None
        assert a._rng_v.bit_generator.state == b._rng_v.bit_generator.state
    assert zeros == {"a": 0, "b": 0}


def _commands_fixed() -> np.ndarray:
    g = np.random.default_rng(5)
    return np.ascontiguousarray(g.uniform(-0.5, 0.5, size=(12, 3, 1)))


def test_the_zero_direction_check_fails_without_the_uniform_given_back() -> None:
    # the same planted zero with the bound step's give-back skipped: the streams part
    hit = {"a": 1, "b": 1}

    class ZeroOnce(np.random.Generator):
        def standard_normal(self, *args, **kw):  # type: ignore[no-untyped-def]
            if hit["a"]:
                hit["a"] = 0
                return np.zeros(3)
            return super().standard_normal(*args, **kw)

    a, b = _bound_env("arm"), _bound_env("arm")
    a._rng_v = ZeroOnce(a._rng_v.bit_generator)
    step = b._bound.step
    cells = dict(zip(step.__code__.co_freevars, step.__closure__, strict=True))
    real = cells["normal"].cell_contents

    def planted(out):  # type: ignore[no-untyped-def]
        if hit["b"]:
            hit["b"] = 0
            out[:] = 0.0
            return out
        return real(out=out)

    cells["normal"].cell_contents = planted
    redraw = cells["redraw"].cell_contents
    rcells = dict(zip(redraw.__code__.co_freevars, redraw.__closure__, strict=True))
    bg = rcells["bg"].cell_contents

    class NoGiveBack:  # the stream's state read and written, its advance skipped
        state = property(lambda self: bg.state, lambda self, v: None)

        def advance(self, delta: int) -> None:
            pass

    rcells["bg"].cell_contents = NoGiveBack()
    u = _commands_fixed()[0]
    oa = a.step(list(u))
    s = b.step_stacked(u)
    assert s is not None and hit == {"a": 0, "b": 0}
    assert a._rng_v.bit_generator.state != b._rng_v.bit_generator.state
    assert _mismatch(oa, b.observation_of(s)) is not None


def test_a_period_that_raises_in_the_bound_step_leaves_the_plain_steps_state(servo_commands) -> None:
    # a target 2 m away, taken by the bound step: the compiled call hands it back, the
    # Python step raises the plain step's DivergenceError; the tracker's stream untouched
    # (the draws come after the period)
    a, b = _bound_env("arm-servo"), _bound_env("arm-servo")
    a._rng_v = np.random.default_rng(7)
    b._rng_v = np.random.default_rng(7)
    b._bound = None
    for u in servo_commands[:4]:
        a.step(list(u))
        if b.step_stacked(u) is None:
            b.step(list(u))
    assert b._bound is not None
    far = np.full((3, 1), 2000.0)
    with pytest.raises(DivergenceError) as ea:
        a.step(list(far))
    with pytest.raises(DivergenceError) as eb:
        b.step_stacked(far)
    assert str(ea.value) == str(eb.value)
    assert _state(a) == _state(b)


def test_a_task_without_next_event_is_asked_every_step() -> None:
    class Undeclared(Setpoint):  # pure, but no quiet window declared on its own class
        pure_schedule = True

    a, b = _env("arm"), _env("arm")
    b.task = Undeclared(b.task.setpoint)
    assert quiet_until(b.task, 5) == 5 and quiet_until(a.task, 5) == NEVER
    for u in _commands_fixed():
        oa = a.step(list(u))
        s = b.step_stacked(u)
        ob = b.step(list(u)) if s is None else b.observation_of(s)
        assert _mismatch(oa, ob) is None
        assert b._bound is None
    assert _state(a) == _state(b)


def test_quiet_until_reads_the_tasks_schedule() -> None:
    wp = _env("arm-waypoints").task
    switches = sorted(wp.switches)
    assert quiet_until(wp, 0) == switches[0] and quiet_until(wp, switches[0]) == switches[0]
    assert quiet_until(wp, switches[0] + 1) == switches[1]
    assert quiet_until(wp, switches[-1] + 1) == NEVER
    assert quiet_until(_env("arm-servo-line").task, 4) == 4  # a path: every step moves
    assert quiet_until(_Drifting(wp.start), 4) == 4  # not pure: no window


def test_a_reset_or_a_new_seed_unbinds_the_step() -> None:
    env = _bound_env("arm")
    env.reset()
    assert env._bound is None
    env = _bound_env("arm")
    env.seed(4)
    assert env._bound is None


def test_the_bound_step_is_never_copied() -> None:
    import copy
    import pickle

    b = _bound_env("arm")._bound
    assert copy.deepcopy(b) is None and copy.copy(b) is None and pickle.loads(pickle.dumps(b)) is None
