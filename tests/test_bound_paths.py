"""The runner's bound paths: the fast controller's ``_control_bound`` and the filter's
``_step_bound`` give the public ``control(step)`` and ``step(..., check=False)`` bit for
bit (every field of the result, and the state each carries to the next step), and a bad
input reaches the public function, which names it."""

from __future__ import annotations

import math

import numpy as np
import pytest
from table_helpers import same_fields

from robq_sim.bench.timing import random_instance
from robq_sim.control.base import ControlStep
from robq_sim.control.fast import FastRobustController
from robq_sim.errors import NotFiniteError, ShapeError
from robq_sim.estimation import SetMembershipFilter


def _drift(rng: np.random.Generator, st: ControlStep, k: int) -> ControlStep:
    """The next step of a run-like sequence: a new estimate near the last (the warm start
    carries over), the model and W the same objects."""
    n = st.n
    xhat = st.xhat * rng.uniform(0.9, 1.1) + 0.01 * rng.standard_normal(n) * math.sqrt(
        float(np.max(np.abs(np.diag(st.P)))) + 1e-300)
    P = st.P * rng.uniform(0.8, 1.2)
    return ControlStep(k, xhat, P, st.W, st.A, st.B, st.Q, st.R)


def test_control_bound_is_control_bit_for_bit() -> None:
    # 300 random models (n = 2..6, m = 1..3, scales over 1e-6..1e6, singular P, W = 0),
    # each stepped 8 times with a drifting estimate (warm starts, the memo's hits) and a
    # W that changes by value at one step (the memo's miss)
    rng = np.random.default_rng(11)
    compared = 0
    for _ in range(300):
        st = random_instance(rng)
        model = object()
        pub, bound = FastRobustController(), FastRobustController()
        for k in range(8):
            if k == 5:
                st = ControlStep(k, st.xhat, st.P, st.W * 1.5, st.A, st.B, st.Q, st.R)
            a = pub.control(st)
            b = bound._control_bound(k, st.xhat, st.P, st.W, model, lambda _k, s=st: s)
            assert same_fields(a, b), (k, a, b)
            assert pub._state.tobytes() == bound._state.tobytes()
            assert pub.fallbacks == bound.fallbacks
            compared += 1
            st = _drift(rng, st, k + 1)
    assert compared == 2400


def test_control_bound_names_a_bad_input_as_control_does() -> None:
    st = random_instance(np.random.default_rng(2))
    c = FastRobustController()
    c._control_bound(0, st.xhat, st.P, st.W, "model", lambda _k: st)
    bad_x = np.zeros(st.n + 1)
    with pytest.raises(ShapeError, match="xhat"):
        c._control_bound(1, bad_x, st.P, st.W, "model",
                         lambda k: ControlStep(k, bad_x, st.P, st.W, st.A, st.B, st.Q, st.R))
    bad_W = np.eye(st.n + 1)
    with pytest.raises(ShapeError, match="W"):
        c._control_bound(2, st.xhat, st.P, bad_W, "model",
                         lambda k: ControlStep(k, st.xhat, st.P, bad_W, st.A, st.B, st.Q, st.R))
    # the public function refuses the same inputs
    with pytest.raises(ShapeError, match="xhat"):
        c.control(ControlStep(3, bad_x, st.P, st.W, st.A, st.B, st.Q, st.R))


def test_control_bound_memo_follows_the_model() -> None:
    # the same controller on another model (a new token) recomputes its whitening
    rng = np.random.default_rng(4)
    s1, s2 = random_instance(rng), random_instance(rng)
    c = FastRobustController()
    for st, tok in ((s1, "a"), (s2, "b"), (s1, "a")):
        ref = FastRobustController().control(st)
        c.reset()
        got = c._control_bound(0, st.xhat, st.P, st.W, tok, lambda _k, s=st: s)
        assert same_fields(ref, got)


def test_bound_path_is_not_taken_for_a_subclass() -> None:
    class Mine(FastRobustController):
        def control(self, step):  # type: ignore[override]
            return super().control(step)

    assert Mine()._bound_path() is None
    assert FastRobustController()._bound_path() is not None
    patched = FastRobustController()
    patched.control = lambda step: None  # type: ignore[method-assign]  # an instance's own
    assert patched._bound_path() is None
    f = SetMembershipFilter(np.zeros(2), np.eye(2))
    assert f._bound_path() is not None
    f.step = lambda *a, **k: None  # type: ignore[method-assign]
    assert f._bound_path() is None


def _spd2(rng: np.random.Generator, scale: float) -> np.ndarray:
    Q, _ = np.linalg.qr(rng.standard_normal((2, 2)))
    S = (Q * (scale * np.array([1.0, 10 ** -rng.uniform(0, 4)]))) @ Q.T
    return 0.5 * (S + S.T)


def test_step_bound_is_step_bit_for_bit() -> None:
    # 2000 random n = 2 runs of 5 steps (m = 1 or 2, scales 1e-3..1e3, readings inside the
    # prior and, one step in ten, far outside it: the general path's skip)
    rng = np.random.default_rng(7)
    compared = 0
    for i in range(400):
        m = int(rng.integers(1, 3))
        A = rng.standard_normal((2, 2))
        A *= rng.uniform(0.5, 1.5) / max(abs(np.linalg.eigvals(A)))
        B = rng.standard_normal((2, m))
        sp = 10 ** rng.uniform(-3, 3)
        W = _spd2(rng, sp * 10 ** rng.uniform(-2, 2))
        C = rng.standard_normal((1, 2))
        V = np.array([[sp * 10 ** rng.uniform(-3, 1)]])
        xh, P = rng.standard_normal(2) * math.sqrt(sp), _spd2(rng, sp)
        pub = SetMembershipFilter(xh, P, on_inconsistent="skip")
        bound = SetMembershipFilter(xh, P, on_inconsistent="skip")
        for k in range(5):
            u = rng.standard_normal(m)
            prior, _ = pub.predict(u, A, B, W)
            x = prior.sample(rng, 1)[0]
            y = C @ x + math.sqrt(V[0, 0]) * rng.uniform(-1.0, 1.0, 1)
            if rng.uniform() < 0.1:
                y = y + 1e3 * math.sqrt(float(np.max(np.abs(prior.shape)))) + 10.0
            a = pub.step(u, y, A=A, B=B, C=C, W=W, V=V, check=False)
            b = bound._step_bound(u, y, A, B, C, W, V)
            assert same_fields(a, b), (i, k, a, b)
            assert pub.k == bound.k
            assert pub.xhat.tobytes() == bound.xhat.tobytes()
            assert pub.P.tobytes() == bound.P.tobytes()
            compared += 1
    assert compared == 2000


def test_step_bound_refuses_what_step_refuses() -> None:
    rng = np.random.default_rng(3)
    A, B, C = np.array([[1.0, 0.01], [-0.5, 0.9]]), np.array([[0.0], [1.0]]), np.array([[1.0, 0.0]])
    W, V = np.diag([1e-4, 1e-3]), np.array([[1e-4]])
    f = SetMembershipFilter(np.zeros(2), np.eye(2))
    u = rng.standard_normal(1)
    with pytest.raises(NotFiniteError, match="y"):
        f._step_bound(u, np.array([math.nan]), A, B, C, W, V)
    with pytest.raises(ShapeError, match="W"):
        f._step_bound(u, np.array([0.1]), A, B, C, np.eye(3), V)
    assert f.k == 0  # nothing advanced
    with pytest.raises(NotFiniteError, match="y"):
        f.step(u, np.array([math.nan]), A=A, B=B, C=C, W=W, V=V, check=False)
    # the trace criterion and n = 3 have no bound kernel: step() itself answers
    g = SetMembershipFilter(np.zeros(2), np.eye(2), criterion="trace")
    h = SetMembershipFilter(np.zeros(2), np.eye(2), criterion="trace")
    a = g._step_bound(u, np.array([0.1]), A, B, C, W, V)
    b = h.step(u, np.array([0.1]), A=A, B=B, C=C, W=W, V=V, check=False)
    assert same_fields(a, b)


def test_same_sees_one_ulp_and_a_nan() -> None:
    # the comparison's own check: one ulp in an array or a float, or NaN against a number,
    # is a difference; the wall time is not
    st = random_instance(np.random.default_rng(5))
    a = FastRobustController().control(st)
    assert same_fields(a, a._replace(solve_ms=a.solve_ms + 1.0))
    assert not same_fields(a, a._replace(u=np.nextafter(a.u, np.inf)))
    assert not same_fields(a, a._replace(lam=np.nextafter(a.lam, np.inf)))
    assert not same_fields(a, a._replace(bound=math.nan))


def test_the_runners_loops_take_the_bound_paths() -> None:
    from robq_sim.scenarios import load_scenario
    from robq_sim.scenarios.build import build_loops

    loops = build_loops(load_scenario("arm"), "robust", "fast", "clarabel")
    assert all(lp._control_fast is not None and lp._filter_fast is not None for lp in loops)
    cv = build_loops(load_scenario("paper-example2"), "robust", "cvxpy", "clarabel")
    assert all(lp._control_fast is None for lp in cv)


def test_stage_cost_is_numpys_formula_bit_for_bit() -> None:
    # the loop's stage cost (x'Qx by ndarray.dot and the m = 1 term in floats) against
    # numpy's float(x @ Q @ x + u @ R @ u) on 20000 random draws: Q symmetric PSD and
    # general, entries over 1e-6..1e6, n = 2 (the loops') and 3
    from robq_sim.loops import Loop, LoopModel
    from robq_sim.systems import DiscreteSystem

    rng = np.random.default_rng(21)
    for i in range(20000):
        n = 2 if i % 4 else 3
        Q = rng.standard_normal((n, n)) * 10.0 ** rng.uniform(-6, 6)
        if i % 2:
            Q = Q @ Q.T
        R = np.array([[10.0 ** rng.uniform(-6, 6)]])
        sysd = DiscreteSystem(np.eye(n), np.ones((n, 1)), np.eye(1, n))
        lp = Loop(LoopModel("x", sysd, Q, R, lambda k, n=n: np.eye(n)),
                  SetMembershipFilter(np.zeros(n), np.eye(n)), FastRobustController())
        x = rng.standard_normal(n) * 10.0 ** rng.uniform(-6, 6)
        u = rng.standard_normal(1) * 10.0 ** rng.uniform(-6, 6)
        ref = float(x @ Q @ x + u @ R @ u)
        got = lp.stage_cost(x, u)
        assert repr(got) == repr(ref), (i, got, ref)
        assert float(x.dot(Q).dot(x)) == float(x @ Q @ x)


def test_remembered_scale_is_step_scale() -> None:
    # the runner's per-loop scale, remembered for the last W by its bytes and shape: the
    # same number as step_scale for a constant W, a W changed in place, another shape,
    # NaN and -0.0 entries
    from robq_sim.runner import _Scale, step_scale

    rng = np.random.default_rng(8)
    sc = _Scale(0.5)
    W = np.diag([4.0, 1.0])
    for i in range(3000):
        pick = rng.uniform()
        if pick < 0.3:
            W[rng.integers(0, W.shape[0]), rng.integers(0, W.shape[0])] = rng.uniform(0, 9)
        elif pick < 0.35:
            W = np.diag(rng.uniform(0, 9, int(rng.integers(1, 4))))
        elif pick < 0.37:
            W = W.copy()
            W[0, 0] = math.nan
        elif pick < 0.39:
            W = np.diag([-0.0, 0.25])
        got, ref = sc.at(W), step_scale(0.5, W)
        assert repr(got) == repr(ref), (i, W, got, ref)
