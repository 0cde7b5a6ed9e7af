"""Theorem 1: the SDP's lambda bounds the reduced cost for every admissible noise, and
is not far above the worst case found by sampling and local ascent."""

import numpy as np
import pytest
from scipy.optimize import minimize

from robq_sim.control.sdp_cvxpy import RobustSDPController, solve_theorem1_cvxpy
from robq_sim.control.theorem1 import reduced_cost, theorem1_data
from robq_sim.errors import InputError


def random_instance(rng, n=2, m=1, singular_w=False):
    A = rng.standard_normal((n, n))
    A *= rng.uniform(0.5, 1.2) / max(abs(np.linalg.eigvals(A)))
    B = rng.standard_normal((n, m))
    def spd(scale):
        M = rng.standard_normal((n, n))
        return scale * (M @ M.T + 0.1 * np.eye(n))
    W = spd(rng.uniform(0.01, 1))
    if singular_w:
        W[:, 0] = W[0, :] = 0.0
    P = spd(rng.uniform(0.1, 10))
    Q = spd(1.0)
    R = np.eye(m) * rng.uniform(0.1, 2)
    xhat = rng.standard_normal(n) * rng.uniform(0, 5)
    return xhat, P, W, A, B, Q, R


def unit_ball(rng, n, count, boundary):
    d = rng.standard_normal((count, n))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return d if boundary else d * rng.random((count, 1)) ** (1 / n)


@pytest.mark.parametrize("case", range(24))
def test_lambda_bounds_sampled_noise_and_is_not_loose(case):
    rng = np.random.default_rng(1000 + case)
    n = 2 if case < 16 else 3
    inst = random_instance(rng, n=n, m=1 if case % 2 else 2 if n == 3 else 1, singular_w=case % 5 == 0)
    data = theorem1_data(*inst)
    lam, tau, z, status = solve_theorem1_cvxpy(data)
    assert status == "optimal"
    # rho = [s; r], |s| <= 1, |r| <= 1, boundary points included
    for boundary in (False, True):
        s = unit_ball(rng, n, 4000, boundary)
        r = unit_ball(rng, n, 4000, boundary)
        J = reduced_cost(data, z, np.hstack([s, r]))
        # 1e-7 relative: the solver's 1e-10 gap plus the sampled sums' round-off
        assert J.max() <= lam + 1e-7 * max(1.0, abs(lam))
    # local ascent from the best samples finds the worst case found by search
    def neg(v):
        s_, r_ = v[:n], v[n:]
        s_ = s_ / max(1.0, np.linalg.norm(s_))
        r_ = r_ / max(1.0, np.linalg.norm(r_))
        return -reduced_cost(data, z, np.r_[s_, r_])[0]
    s = unit_ball(rng, n, 2000, True)
    r = unit_ball(rng, n, 2000, True)
    J = reduced_cost(data, z, np.hstack([s, r]))
    best = -np.inf
    for i in np.argsort(J)[-5:]:
        res = minimize(neg, np.r_[s[i], r[i]], method="Nelder-Mead", options={"xatol": 1e-10, "fatol": 1e-12})
        best = max(best, -res.fun)
    assert best <= lam + 1e-7 * max(1.0, abs(lam))
    # The S-procedure with two constraints is lossy, but little here: over 200 other
    # seeds of this generator the largest relative gap was 2.3% (median 1e-6); 10%
    # leaves room, while an error in the formulation (a sign, a missing term) makes the
    # bound off by far more.
    gap = (lam - best) / max(abs(lam), 1e-12)
    assert gap <= 0.10, f"lambda {lam:.6g} vs worst found {best:.6g}"


def test_example2_first_step_value_from_notes():
    T, a, b = 0.01, 1172.5, 46.2
    A = np.array([[1, T], [-a * T, 1 - b * T]])
    B = np.array([[0.0], [a * T]])
    data = theorem1_data(np.array([2.0, 10.0]), 100 * np.eye(2), np.diag([9.0, 25.0]), A, B,
                         0.001 * np.eye(2), np.eye(1))
    lam, *_ = solve_theorem1_cvxpy(data)
    assert lam == pytest.approx(17.19719, rel=1e-6)  # docs/method.md cites this step: 17.19719 (6 digits)


def test_zero_W_is_well_posed():
    rng = np.random.default_rng(3)
    xhat, P, W, A, B, Q, R = random_instance(rng)
    data = theorem1_data(xhat, P, np.zeros((2, 2)), A, B, Q, R)
    lam, tau, z, status = solve_theorem1_cvxpy(data)
    assert status == "optimal" and tau[0] <= 1e-6 * max(1.0, lam)


def test_unknown_solver_is_named():
    with pytest.raises(InputError, match="solver: expected one of"):
        RobustSDPController(solver="mosek-free")
