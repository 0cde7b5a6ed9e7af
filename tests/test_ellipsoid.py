"""Properties of the ellipsoid calculus: outer sums and fusions contain what they must,
and the chosen parameters are local minimisers of the volume."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from robq_sim.errors import ShapeError
from robq_sim.sets.ellipsoid import Ellipsoid
from robq_sim.sets.fusion import fuse_measurement
from robq_sim.sets.minkowski import minkowski_parameter, outer_minkowski_sum
from robq_sim.sets.minkowski import minkowski_sum_shape as _sum_shape


def random_spd(rng, n, cond=1e3, scale=1.0):
    Q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    w = scale * np.geomspace(1.0, 1.0 / cond, n)
    return (Q * w) @ Q.T


seeds = st.integers(min_value=0, max_value=2**32 - 1)
dims = st.integers(min_value=1, max_value=4)


@settings(max_examples=60, deadline=None)
@given(seed=seeds, n=dims, criterion=st.sampled_from(["volume", "trace"]))
def test_outer_minkowski_sum_contains_sampled_sums(seed, n, criterion):
    rng = np.random.default_rng(seed)
    e1 = Ellipsoid(rng.standard_normal(n), random_spd(rng, n, 10 ** rng.uniform(0, 4)))
    e2 = Ellipsoid(rng.standard_normal(n), random_spd(rng, n, 10 ** rng.uniform(0, 4), 10 ** rng.uniform(-2, 2)))
    out = outer_minkowski_sum(e1, e2, criterion)
    pts = e1.sample(rng, 400, "boundary") + e2.sample(rng, 400, "boundary")
    # 1e-9 relative slack: the sum's shape went through one eigen-decomposition.
    assert np.all(out.contains(pts, rtol=1e-9))


@settings(max_examples=60, deadline=None)
@given(seed=seeds, n=dims)
def test_minimum_volume_parameter_is_a_local_minimum(seed, n):
    rng = np.random.default_rng(seed)
    X = random_spd(rng, n, 10 ** rng.uniform(0, 3))
    Y = random_spd(rng, n, 10 ** rng.uniform(0, 3), 10 ** rng.uniform(-2, 2))
    p = minkowski_parameter(X, Y, "volume")
    v = np.linalg.slogdet(_sum_shape(X, Y, p))[1]
    for f in (0.98, 0.999, 1.001, 1.02):
        # the log-volume is smooth in p; 1e-12 absolute covers its round-off
        assert v <= np.linalg.slogdet(_sum_shape(X, Y, p * f))[1] + 1e-12


def test_degenerate_sums():
    X = np.diag([2.0, 1.0])
    assert math.isinf(minkowski_parameter(X, np.zeros((2, 2))))
    assert minkowski_parameter(np.zeros((2, 2)), X) == 0.0
    e = outer_minkowski_sum(Ellipsoid([0, 0], X), Ellipsoid([1, 1], np.zeros((2, 2))))
    # the exact image, up to the inflation covering the rounding of the centre's sum
    # (a few eps: 1e-14 relative)
    np.testing.assert_allclose(e.shape, X, rtol=1e-14, atol=0)
    # singular but nonzero W: the flat ellipsoid's points still lie in the sum
    rng = np.random.default_rng(1)
    Wsing = np.diag([0.0, 3.0])
    out = outer_minkowski_sum(Ellipsoid([0, 0], X), Ellipsoid([0, 0], Wsing))
    pts = Ellipsoid([0, 0], X).sample(rng, 500, "boundary") + Ellipsoid([0, 0], Wsing).sample(rng, 500, "boundary")
    assert np.all(out.contains(pts))


@settings(max_examples=60, deadline=None)
@given(seed=seeds, n=st.integers(min_value=1, max_value=4), p=st.integers(min_value=1, max_value=3))
def test_fusion_contains_the_intersection(seed, n, p):
    rng = np.random.default_rng(seed)
    prior = Ellipsoid(rng.standard_normal(n), random_spd(rng, n, 10 ** rng.uniform(0, 3)))
    C = rng.standard_normal((p, n))
    V = random_spd(rng, p, 10, 10 ** rng.uniform(-2, 0))
    x_true = prior.sample(rng, 1)[0]
    v = Ellipsoid(np.zeros(p), V).sample(rng, 1)[0]
    y = C @ x_true + v
    res = fuse_measurement(prior, C, V, y)
    assert res.beta_min > 0
    # sample the intersection by rejection from the prior
    cand = prior.sample(rng, 20000)
    r = y - cand @ C.T
    inside = np.einsum("ij,jk,ik->i", r, np.linalg.inv(V), r) <= 1.0
    pts = cand[inside]
    assert np.all(res.ellipsoid.contains(pts, rtol=1e-8))
    assert res.ellipsoid.contains(x_true, rtol=1e-8)


def _one_reading(rng, n, v_decades):
    """A centred prior (cond up to 1e2), one scalar reading y = C x + v of a state x drawn
    in it, v uniform in the bound V = 10**u, u uniform in [v_decades, 0]: (prior, C, V, x, y)."""
    prior = Ellipsoid(np.zeros(n), random_spd(rng, n, 10 ** rng.uniform(0, 2)))
    C = rng.standard_normal((1, n))
    V = np.array([[10 ** rng.uniform(v_decades, 0)]])
    x = prior.sample(rng, 1)[0]
    y = C @ x + math.sqrt(V[0, 0]) * rng.uniform(-1, 1, 1)
    return prior, C, V, x, y


def _fused_shape(prior, C, V, y, q):
    """The fused set's shape at weight q, written out: beta (P - K S K') with
    S = C P C' + V / q, K = P C' S^-1, beta = 1 + q - d' S^-1 d."""
    S = C @ prior.shape @ C.T + V / q
    K = prior.shape @ C.T @ np.linalg.inv(S)
    d = y - C @ prior.center
    beta = 1 + q - float(d @ np.linalg.solve(S, d))
    return beta * (prior.shape - K @ S @ K.T)


@settings(max_examples=40, deadline=None)
@given(seed=seeds, n=st.integers(min_value=2, max_value=4))
def test_fusion_q_is_a_local_volume_minimum(seed, n):
    prior, C, V, _, y = _one_reading(np.random.default_rng(seed), n, -3.0)
    res = fuse_measurement(prior, C, V, y)
    if res.q == 0.0:
        return

    def logvol(q):
        return np.linalg.slogdet(_fused_shape(prior, C, V, y, q))[1]

    v0 = logvol(res.q)
    for f in (0.98, 0.999, 1.001, 1.02):
        assert v0 <= logvol(res.q * f) + 1e-10


def test_inconsistent_measurement_detected():
    prior = Ellipsoid([0.0, 0.0], np.eye(2))
    res = fuse_measurement(prior, np.array([[1.0, 0.0]]), np.array([[0.01]]), np.array([5.0]))
    assert res.beta_min <= 0


def test_membership_support_affine_and_sampling():
    e = Ellipsoid([1.0, -1.0], np.diag([4.0, 1.0]))
    assert e.contains([3.0, -1.0]) and not e.contains([3.1, -1.0])
    assert e.support(np.array([1.0, 0.0])) == pytest.approx(3.0)
    M = np.array([[2.0, 0.0], [1.0, 1.0]])
    img = e.affine(M, [0.5, 0.5])
    rng = np.random.default_rng(0)
    pts = e.sample(rng, 300, "boundary")
    assert np.all(img.contains(pts @ M.T + 0.5, rtol=1e-9))
    # boundary samples lie on the boundary (Mahalanobis 1 to round-off)
    assert all(abs(e.mahalanobis_sq(p_) - 1.0) < 1e-12 for p_ in pts[:20])
    assert np.all(e.contains(e.sample(rng, 300, "truncated-gaussian")))
    assert Ellipsoid([0, 0], np.zeros((2, 2))).contains([0.0, 0.0])
    with pytest.raises(ShapeError, match=r"shape: expected \(2, 2\)"):
        Ellipsoid([0.0, 0.0], np.eye(3))


def test_seeded_sampling_is_deterministic():
    e = Ellipsoid([0.0, 0.0], np.eye(2))
    a = e.sample(np.random.default_rng(5), 10)
    b = e.sample(np.random.default_rng(5), 10)
    np.testing.assert_array_equal(a, b)


@settings(max_examples=30, deadline=None)
@given(seed=seeds, n=st.integers(min_value=2, max_value=3))
def test_trace_criterion_fusion_contains_and_is_a_local_trace_minimum(seed, n):
    prior, C, V, x_true, y = _one_reading(np.random.default_rng(seed), n, -2.0)
    res = fuse_measurement(prior, C, V, y, criterion="trace")
    assert res.ellipsoid.contains(x_true, rtol=1e-8)
    if res.q == 0.0:
        return

    def trace_at(q):
        return np.trace(_fused_shape(prior, C, V, y, q))

    t0 = trace_at(res.q)
    for f in (0.98, 1.02):
        # the q search uses a central difference of the trace: 1e-7 relative slack
        assert t0 <= trace_at(res.q * f) * (1 + 1e-7)


# --------------------------------------------------------------------------- every scale
# Each badly scaled case (SCALE_CASES), against an independent scan: a bounded scalar
# minimisation of log det P+(q) in log q, with P+ written in information form,
# beta(q) (P^-1 + q C' V^-1 C)^-1, a formula the implementation does not use.


def _scan_fused_logdet(P, C, V, xh, y, u_max=80.0):
    from scipy.optimize import minimize_scalar

    d = y - C @ xh
    Vi = np.linalg.inv(V)

    def logdet(u):
        q = math.exp(u)
        # delta' (C P C' + V/q)^-1 delta = q delta' (q C P C' + V)^-1 delta (V definite)
        try:
            beta = 1.0 + q - q * float(d @ np.linalg.solve(q * C @ P @ C.T + V, d))
        except np.linalg.LinAlgError:  # q so large that q C P C' swamps V: out of reach
            return math.inf
        if not beta > 0.0:  # cancellation in this float formula at huge q
            return math.inf
        info = np.linalg.inv(P) + q * C.T @ Vi @ C
        return P.shape[0] * math.log(beta) - np.linalg.slogdet(info)[1]

    best = minimize_scalar(logdet, bounds=(-40.0, u_max), method="bounded",
                           options={"xatol": 1e-9, "maxiter": 2000})
    # the scan's minimum or its value at its upper end (effectively infinite q)
    return min(float(best.fun), logdet(u_max)), math.exp(best.x)


SCALE_CASES = {
    # (xhat, P, C, V, y); the capped code of before gave 5x, 384x and 101x the volume
    "P=diag(1,1e6), C=e2, V=1e-6": (np.zeros(2), np.diag([1.0, 1e6]), np.array([[0.0, 1.0]]),
                                    np.array([[1e-6]]), np.zeros(1)),
    "n=3, P=diag(1e-6,1,1e6), C=[e1;e3], V=1e-8 I": (
        np.zeros(3), np.diag([1e-6, 1.0, 1e6]), np.array([[1.0, 0, 0], [0, 0, 1.0]]),
        1e-8 * np.eye(2), np.zeros(2)),
    "P=I, C=I, V=1e-12 I": (np.zeros(2), np.eye(2), np.eye(2), 1e-12 * np.eye(2), np.zeros(2)),
}


@pytest.mark.parametrize("case", list(SCALE_CASES))
@pytest.mark.parametrize("closed_form", [True, False])
def test_fusion_reaches_the_minimum_volume_at_every_scale(case, closed_form):
    xh, P, C, V, y = SCALE_CASES[case]
    res = fuse_measurement(Ellipsoid(xh, P), C, V, y, closed_form=closed_form)
    scan, _ = _scan_fused_logdet(P, C, V, xh, y)
    # 1e-6 in log det (the accuracy asked of the volume choice); the result also carries its inflation
    # (n log(1 + eps), eps ~ 1e-14 here)
    assert res.ellipsoid.volume_log() == pytest.approx(scan, abs=1e-6)
    assert res.inflation < 1e-12


def test_fusion_at_infinite_q_is_the_measurement_set():
    # P = I, C = I, V = 1e-12 I: the optimum is E(y, V) itself (q -> inf)
    res = fuse_measurement(Ellipsoid([0.0, 0.0], np.eye(2)), np.eye(2), 1e-12 * np.eye(2),
                           np.array([1e-7, -2e-7]))
    np.testing.assert_allclose(res.ellipsoid.shape, 1e-12 * np.eye(2) * (1 - 5e-2), rtol=6e-2)
    np.testing.assert_allclose(res.ellipsoid.center, [1e-7, -2e-7], rtol=1e-9)


def test_minkowski_parameter_is_scale_invariant_and_minimises_the_volume():
    from scipy.optimize import minimize_scalar

    from robq_sim.estimation import SetMembershipFilter

    # a badly balanced pair: A P A' = diag(1e-6, 1e6), W = diag(1e9, 1e-4)
    f = SetMembershipFilter([0.0, 0.0], np.diag([1e-6, 1e6]))
    prior, p = f.predict(u=[0.0], A=np.eye(2), B=np.zeros((2, 1)), W=np.diag([1e9, 1e-4]))
    X, W = np.diag([1e-6, 1e6]), np.diag([1e9, 1e-4])

    def logdet(u):
        return np.linalg.slogdet((1 + math.exp(-u)) * X + (1 + math.exp(u)) * W)[1]

    scan = minimize_scalar(logdet, bounds=(-40, 40), method="bounded", options={"xatol": 1e-10})
    assert p == pytest.approx(1.0, rel=1e-6)  # was 0.0316 (the trace fallback), 2.9x the volume
    assert prior.volume_log() == pytest.approx(scan.fun, abs=1e-6)
    # states in mm against m: p does not depend on a diagonal change of units
    rng = np.random.default_rng(3)
    for _ in range(20):
        X = random_spd(rng, 2, 10 ** rng.uniform(0, 3))
        W = random_spd(rng, 2, 10 ** rng.uniform(0, 3))
        D = np.diag([1e-3, 1e3])
        p0 = minkowski_parameter(X, W)
        # 1e-9: the balanced basis removes the scaling up to round-off of the scaled entries
        assert minkowski_parameter(D @ X @ D, D @ W @ D) == pytest.approx(p0, rel=1e-9)
        from robq_sim.estimation.setmembership import _volume_parameter_2x2

        assert _volume_parameter_2x2(D @ X @ D, D @ W @ D) == pytest.approx(p0, rel=1e-9)


def _double_integrator_run(steps=30):
    """A double integrator measured in velocity only: P grows along position (cond ~1e15)."""
    from robq_sim.estimation import SetMembershipFilter

    A = np.array([[1.0, 1.0], [0.0, 1.0]])
    B = np.array([[0.5], [1.0]])
    C = np.array([[0.0, 1.0]])
    W = np.diag([1e-4, 1e-2])
    V = np.array([[1e-6]])
    rng = np.random.default_rng(11)
    f = SetMembershipFilter([0.0, 0.0], np.diag([1.0, 1.0]))
    x = Ellipsoid([0.0, 0.0], np.diag([1.0, 1.0])).sample(rng, 1)[0]
    out = []
    for _ in range(steps):
        u = np.array([0.1])
        x = A @ x + B @ u + Ellipsoid([0.0, 0.0], W).sample(rng, 1, "uniform")[0]
        y = C @ x + 1e-3 * rng.uniform(-1, 1, 1)
        f.step(u, y, A=A, B=B, C=C, W=W, V=V)
        out.append((x.copy(), f.estimate))
    return out


def test_contains_agrees_with_mahalanobis_at_any_condition_number():
    conds = []
    for x, est in _double_integrator_run():
        d = x - est.center
        m = float(d @ np.linalg.solve(est.shape, d))  # independent: an LU solve
        conds.append(np.linalg.cond(est.shape))
        assert est.contains(x) == (m <= 1 + 1e-9)
        assert est.contains(x), m  # the filter's guarantee
    assert max(conds) > 1e14  # the ill-conditioned regime (without the scaled membership test, contained turns False from k = 21)
    # random rotated ellipsoids up to cond 1e15 (beyond, a rotated S's smallest eigenvalue
    # is below the round-off of its entries) and graded (diagonal) ones up to cond 1e30
    rng = np.random.default_rng(5)
    for n in (2, 3, 5):
        for _ in range(30):
            Q, _ = np.linalg.qr(rng.standard_normal((n, n)))
            rotated = rng.random() < 0.5
            w = np.geomspace(1.0, 10 ** -rng.uniform(0, 15 if rotated else 30), n)
            S = (Q * w) @ Q.T if rotated else np.diag(w)
            S = 0.5 * (S + S.T)
            e = Ellipsoid(rng.standard_normal(n), S)
            L = np.linalg.cholesky(S)
            for r in (0.1, 0.9, 1.1, 10.0):
                s = rng.standard_normal(n)
                pt = e.center + L @ (math.sqrt(r) * s / np.linalg.norm(s))
                d = pt - e.center
                m = float(d @ np.linalg.solve(S, d))
                if abs(m - 1.0) > 1e-3:  # away from the boundary, where both are decisive
                    assert e.contains(pt) == (m <= 1.0), (n, w[-1], r, m)


@settings(max_examples=25, deadline=None)
@given(seed=seeds, n=st.integers(min_value=1, max_value=4), r=st.integers(min_value=2, max_value=3))
def test_vector_fusion_matches_the_independent_scan(seed, n, r):
    rng = np.random.default_rng(seed)
    P = random_spd(rng, n, 10 ** rng.uniform(0, 4), 10 ** rng.uniform(-3, 3))
    xh = rng.standard_normal(n)
    C = rng.standard_normal((r, n))
    V = random_spd(rng, r, 10, 10 ** rng.uniform(-6, 0))
    x = Ellipsoid(xh, P).sample(rng, 1)[0]
    y = C @ x + Ellipsoid(np.zeros(r), V).sample(rng, 1)[0]
    res = fuse_measurement(Ellipsoid(xh, P), C, V, y)
    assert res.beta_min > 0 and res.ellipsoid.contains(x)
    # the scan in 40-digit arithmetic: the float formula for beta cancels at large q
    # (error ~ q sigma eps), which would blur a minimum at q -> inf
    import mpmath as mp  # a test dependency (pyproject [test]): no silent skip
    from scipy.optimize import minimize_scalar

    mp.mp.dps = 40
    Pm, Cm, Vm = mp.matrix(P.tolist()), mp.matrix(C.tolist()), mp.matrix(V.tolist())
    dm = mp.matrix((y - C @ xh).tolist())
    info0, G = Pm ** -1, Cm.T * Vm ** -1 * Cm

    def logdet(u):
        q = mp.e ** mp.mpf(u)
        beta = 1 + q - q * (dm.T * (q * Cm * Pm * Cm.T + Vm) ** -1 * dm)[0]
        return float(n * mp.log(beta) - mp.log(mp.det(info0 + q * G)))

    best = minimize_scalar(logdet, bounds=(-40.0, 40.0), method="bounded",
                           options={"xatol": 1e-9, "maxiter": 2000})
    scan = min(float(best.fun), logdet(40.0))
    # 1e-6 in log det, the accuracy asked of the volume choice, for the choice of q: the result before its
    # rounding inflation (n log(1 + inflation) is added on purpose; for p >= 2 the bound
    # is conservative on results whose unit-diagonal scaling is ill-conditioned)
    v = res.ellipsoid.volume_log() - n * math.log1p(res.inflation)
    assert v == pytest.approx(scan, abs=1e-6)
