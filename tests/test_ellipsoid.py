"""Properties of the ellipsoid calculus: outer sums and fusions contain what they must,
and the chosen parameters are local minimisers of the volume."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from robq_sim.ellipsoid import (
    Ellipsoid,
    minkowski_sum_shape as _sum_shape,
    fuse_measurement,
    minkowski_parameter,
    outer_minkowski_sum,
)
from robq_sim.errors import ShapeError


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


@settings(max_examples=40, deadline=None)
@given(seed=seeds, n=st.integers(min_value=2, max_value=4))
def test_fusion_q_is_a_local_volume_minimum(seed, n):
    rng = np.random.default_rng(seed)
    prior = Ellipsoid(np.zeros(n), random_spd(rng, n, 10 ** rng.uniform(0, 2)))
    C = rng.standard_normal((1, n))
    V = np.array([[10 ** rng.uniform(-3, 0)]])
    y = C @ prior.sample(rng, 1)[0] + math.sqrt(V[0, 0]) * rng.uniform(-1, 1, 1)
    res = fuse_measurement(prior, C, V, y)
    if res.q == 0.0:
        return

    def logvol(q):
        S = C @ prior.shape @ C.T + V / q
        K = prior.shape @ C.T @ np.linalg.inv(S)
        d = y - C @ prior.center
        beta = 1 + q - float(d @ np.linalg.solve(S, d))
        return np.linalg.slogdet(beta * (prior.shape - K @ S @ K.T))[1]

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
    rng = np.random.default_rng(seed)
    prior = Ellipsoid(np.zeros(n), random_spd(rng, n, 10 ** rng.uniform(0, 2)))
    C = rng.standard_normal((1, n))
    V = np.array([[10 ** rng.uniform(-2, 0)]])
    x_true = prior.sample(rng, 1)[0]
    y = C @ x_true + math.sqrt(V[0, 0]) * rng.uniform(-1, 1, 1)
    res = fuse_measurement(prior, C, V, y, criterion="trace")
    assert res.ellipsoid.contains(x_true, rtol=1e-8)
    if res.q == 0.0:
        return

    def trace_at(q):
        S = C @ prior.shape @ C.T + V / q
        K = prior.shape @ C.T @ np.linalg.inv(S)
        d = y - C @ prior.center
        beta = 1 + q - float(d @ np.linalg.solve(S, d))
        return beta * np.trace(prior.shape - K @ S @ K.T)

    t0 = trace_at(res.q)
    for f in (0.98, 1.02):
        # the q search uses a central difference of the trace: 1e-7 relative slack
        assert t0 <= trace_at(res.q * f) * (1 + 1e-7)
