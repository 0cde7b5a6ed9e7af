"""The fast Theorem-1 backend against the CVXPY oracle, its certificate, and its fallback.

Accuracy contract (why these tolerances):
* The oracle runs Clarabel at tol 1e-11 (gap_abs, gap_rel, feas). Its *absolute* gap
  tolerance means that for lambda far from 1 its relative accuracy degrades, so the
  oracle is always solved on the scale-normalised instance (Q, R) -> alpha (Q, R) with
  alpha = 1 / lambda_fast. That scaling is exact: lambda -> alpha lambda, tau -> alpha tau,
  u unchanged, z -> sqrt(alpha) z. The fast solver itself always sees the raw scale.
* lambda: |lambda_fast - lambda_oracle| <= 1e-7 lambda.
* u: the oracle's z is only as accurate as sqrt(its gap) (lambda is flat to first order
  in z). The bound Lambda(z) = min_tau (S-procedure bound with z fixed) is 2-strongly
  convex in z, so |z_o - z*|^2 <= Lambda(z_o) - lambda* <= (lambda_o - lambda_f) + gap_f +
  slack, slack = 1e-9 covering Clarabel's 1e-11 LMI feasibility residual (normalised
  units). u is compared to 1e-6 relative OR within that proven bound mapped through
  Bt^{-1/2}, whichever is larger; the larger allowance is what Clarabel can certify, not a
  loosening of the fast solver (its own gap is checked separately to 1e-9).
* The two fast paths (float n = 2 kernel and the numpy 2n kernel) agree to 1e-9.
"""

from __future__ import annotations

import numpy as np
import pytest

from robq_sim.control import make_controller
from robq_sim.control.base import ControlStep
from robq_sim.control.fast import (
    FastRobustController,
    FastSolution,
    solve_step_fast,
    solve_theorem1_fast,
)
from robq_sim.control.sdp_cvxpy import solve_theorem1_cvxpy
from robq_sim.control.theorem1 import reduced_cost, theorem1_data
from robq_sim.errors import SolverError

LAM_RTOL = 1e-7
U_RTOL = 1e-6
ORACLE_SLACK = 1e-9


# --------------------------------------------------------------------------- instances
def _spd(rng: np.random.Generator, n: int, cond: float, scale: float, rank: int | None = None):
    """Random symmetric PSD (n, n): eigenvalues log-spaced over [scale/cond, scale]; the
    smallest n - rank set to zero when ``rank`` is given."""
    U, _ = np.linalg.qr(rng.standard_normal((n, n)))
    ev = scale * np.logspace(0.0, -np.log10(cond), n)
    if rank is not None:
        ev[rank:] = 0.0
    S = (U * ev) @ U.T
    return 0.5 * (S + S.T)


def random_step(rng: np.random.Generator, n: int, m: int, *, kind: str = "generic") -> ControlStep:
    """A random Theorem-1 instance.

    A has spectral radius in [0.7, 1.3]; Q, R, W, P are SPD with condition numbers up to
    1e3 (Q, R), 1e6 (W) and 1e12 (P) and scales 1e-6..1e6. ``kind``: "generic",
    "W0" (W = 0), "x0" (xhat = 0), "singular" (rank-deficient W and P), "illP" (cond P =
    1e12), "P0" (P = 0).
    """
    A = rng.standard_normal((n, n))
    A *= rng.uniform(0.7, 1.3) / max(abs(np.linalg.eigvals(A)))
    B = rng.standard_normal((n, m))
    Q = _spd(rng, n, 10 ** rng.uniform(0, 3), 10 ** rng.uniform(-6, 6))
    btqb = float(np.trace(B.T @ Q @ B))
    R = _spd(rng, m, 10 ** rng.uniform(0, 3), btqb * 10 ** rng.uniform(-3, 3))
    sw, sp = 10 ** rng.uniform(-6, 6), 10 ** rng.uniform(-6, 6)
    W = _spd(rng, n, 10 ** rng.uniform(0, 6), sw)
    P = _spd(rng, n, 10 ** rng.uniform(0, 6), sp)
    xhat = rng.standard_normal(n) * np.sqrt(max(sw, sp)) * 10 ** rng.uniform(-2, 2)
    if kind == "W0":
        W = np.zeros((n, n))
    elif kind == "x0":
        xhat = np.zeros(n)
    elif kind == "singular":
        W = _spd(rng, n, 1.0, sw, rank=max(1, n // 2))
        P = _spd(rng, n, 1.0, sp, rank=1)
    elif kind == "illP":
        P = _spd(rng, n, 1e12, sp)
    elif kind == "P0":
        P = np.zeros((n, n))
    return ControlStep(k=0, xhat=xhat, P=P, W=W, A=A, B=B, Q=Q, R=R)


def _data(step: ControlStep, alpha: float = 1.0):
    return theorem1_data(step.xhat, step.P, step.W, step.A, step.B, alpha * step.Q, alpha * step.R)


def _oracle_normalised(step: ControlStep, lam_hint: float):
    """Oracle (lambda, tau, z, u) in the step's own units, solved at lambda ~ 1."""
    alpha = 1.0 / lam_hint if lam_hint > 0 else 1.0
    ds = _data(step, alpha)
    lam, tau, z, _ = solve_theorem1_cvxpy(ds)
    return lam / alpha, tau / alpha, z / np.sqrt(alpha), ds.control_from_z(z), alpha, ds


SHAPES = [(2, 1)] * 4 + [(2, 2), (3, 1), (3, 2), (4, 2), (5, 3), (6, 1), (6, 2)]
KINDS = ["generic", "generic", "generic", "W0", "x0", "singular", "illP", "P0"]


def _cases(count: int, seed: int):
    rng = np.random.default_rng(seed)
    for i in range(count):
        n, m = SHAPES[i % len(SHAPES)]
        kind = KINDS[(i // len(SHAPES)) % len(KINDS)] if i % 3 else "generic"
        yield i, kind, random_step(rng, n, m, kind=kind)


# --------------------------------------------------------------------------- oracle agreement
def _check_against_oracle(step: ControlStep, sol: FastSolution, label: str) -> None:
    assert sol.status == "optimal", f"{label}: {sol}"
    lam_o, _tau_o, _z_o, u_o, alpha, ds = _oracle_normalised(step, sol.lam)
    assert abs(sol.lam - lam_o) <= LAM_RTOL * abs(lam_o) + 1e-300, (label, sol.lam, lam_o)
    assert sol.gap <= 1e-9 * abs(sol.lam) + 1e-300, (label, sol.gap, sol.lam)
    # proven bound on the oracle's z error, normalised units (module docstring)
    dz2 = max(alpha * (lam_o - sol.lam), 0.0) + alpha * sol.gap + ORACLE_SLACK
    du_allow = np.linalg.norm(ds.Bt_isqrt, 2) * np.sqrt(dz2)
    du = np.linalg.norm(sol.u - u_o)
    assert du <= max(U_RTOL * np.linalg.norm(u_o), du_allow), (label, du, du_allow, sol.u, u_o)
    assert np.all(sol.tau >= 0.0)


@pytest.mark.parametrize("seed", [11, 12, 13])
def test_agreement_with_oracle(seed: int) -> None:
    for i, kind, step in _cases(100, seed):
        sol = solve_step_fast(step)
        _check_against_oracle(step, sol, f"seed {seed} case {i} {kind} n={step.n} m={step.m}")
        if step.n == 2 and step.m == 1:  # the float kernel against the numpy kernel
            gen = solve_theorem1_fast(_data(step))
            assert gen.status == "optimal"
            assert abs(gen.lam - sol.lam) <= 1e-9 * sol.lam + 1e-300
            assert np.allclose(gen.u, sol.u, rtol=1e-7, atol=1e-9 * np.linalg.norm(sol.u) + 1e-300)


def test_scale_invariance() -> None:
    rng = np.random.default_rng(5)
    for n, m in [(2, 1), (4, 2)]:
        base = random_step(rng, n, m)
        s0 = solve_step_fast(base)
        for cq in (1e-6, 1e6):
            for cn in (1e-6, 1e6):
                st = ControlStep(0, base.xhat * np.sqrt(cn), base.P * cn, base.W * cn,
                                 base.A, base.B, base.Q * cq, base.R * cq)
                s = solve_step_fast(st)
                assert s.status == "optimal"
                assert s.lam == pytest.approx(s0.lam * cq * cn, rel=1e-8)
                ref = s0.tau * cq * cn
                assert np.allclose(s.tau, ref, rtol=1e-5, atol=1e-9 * max(ref))
                assert np.allclose(s.u, s0.u * np.sqrt(cn), rtol=1e-7,
                                   atol=1e-9 * np.linalg.norm(s0.u) * np.sqrt(cn))


# --------------------------------------------------------------------------- S-procedure bound
def _rho_samples(rng: np.random.Generator, n: int, count: int) -> np.ndarray:
    s = rng.standard_normal((count, n))
    r = rng.standard_normal((count, n))
    s /= np.linalg.norm(s, axis=1, keepdims=True)
    r /= np.linalg.norm(r, axis=1, keepdims=True)
    # boundary points (|s| = |r| = 1), and interior ones with random radii
    rad = rng.uniform(0, 1, (count, 2))
    rad[: count // 2] = 1.0
    rad[count // 2 : count // 2 + count // 8, 0] = 0.0
    return np.hstack([s * rad[:, :1], r * rad[:, 1:]])


def test_s_procedure_bound_holds() -> None:
    rng = np.random.default_rng(21)
    for i, _kind, step in _cases(60, 22):
        sol = solve_step_fast(step)
        assert sol.status == "optimal"
        data = _data(step)
        rho = _rho_samples(rng, step.n, 400)
        # also the eigen-directions of Gt: the worst case tends to sit there
        _, V = np.linalg.eigh(data.Gt)
        for v in V.T[-2:]:
            for sign in (1.0, -1.0):
                e = sign * v
                nrm = max(np.linalg.norm(e[: step.n]), np.linalg.norm(e[step.n :]))
                rho = np.vstack([rho, e / nrm])
        J = reduced_cost(data, sol.z, rho)
        scale = abs(sol.lam) + np.max(np.abs(J)) + 1e-300
        assert np.max(J) <= sol.lam + 1e-9 * scale, (i, np.max(J), sol.lam)


# --------------------------------------------------------------------------- special cases
EX2 = {"T": 0.01, "a": 1172.5, "b": 46.2}


def example2_step() -> ControlStep:
    T, a, b = EX2["T"], EX2["a"], EX2["b"]
    A = np.array([[1.0, T], [-a * T, 1.0 - b * T]])
    B = np.array([[0.0], [a * T]])
    return ControlStep(0, np.array([2.0, 10.0]), 100.0 * np.eye(2), np.diag([9.0, 25.0]), A, B,
                       0.001 * np.eye(2), np.eye(1))


def test_example2_first_step() -> None:
    step = example2_step()
    sol = solve_step_fast(step)
    assert sol.status == "optimal"
    assert sol.lam == pytest.approx(17.19719, abs=1e-5)
    _check_against_oracle(step, sol, "example 2")
    res = FastRobustController().control(step)
    assert res.backend == "fast" and not res.fallback
    assert res.lam == pytest.approx(17.19719, abs=1e-5)


@pytest.mark.parametrize("shape", [(2, 1), (3, 2)])
def test_w_zero_gives_tau1_zero(shape) -> None:
    rng = np.random.default_rng(31)
    for _ in range(10):
        step = random_step(rng, *shape, kind="W0")
        sol = solve_step_fast(step)
        assert sol.tau[0] == 0.0
        _check_against_oracle(step, sol, "W=0")


@pytest.mark.parametrize("shape", [(2, 1), (4, 2)])
def test_xhat_zero(shape) -> None:
    rng = np.random.default_rng(41)
    for _ in range(10):
        step = random_step(rng, *shape, kind="x0")
        data = _data(step)
        assert np.allclose(data.h, 0.0)
        sol = solve_step_fast(step)
        # h = 0: lambda = min tau1 + tau2 on the constraint boundary, z = 0, u = CE control
        assert sol.active
        assert sol.lam == pytest.approx(sol.tau.sum(), rel=1e-12)
        assert np.allclose(sol.z, 0.0, atol=1e-12)
        _check_against_oracle(step, sol, "xhat=0")


def test_no_noise_at_all() -> None:
    step = random_step(np.random.default_rng(3), 2, 1, kind="W0")
    step = ControlStep(0, step.xhat, np.zeros((2, 2)), step.W, step.A, step.B, step.Q, step.R)
    sol = solve_step_fast(step)
    data = _data(step)
    assert sol.status == "optimal" and sol.lam == 0.0 and np.all(sol.tau == 0.0)
    assert np.allclose(sol.u, -np.linalg.solve(data.Bt, data.b))


# --------------------------------------------------------------------------- controller paths
def test_registry_builds_fast_controller() -> None:
    c = make_controller("robust", "fast")
    assert isinstance(c, FastRobustController)
    assert c.name == "robust" and c.backend == "fast"


@pytest.mark.parametrize("shape", [(2, 1), (3, 2)])
def test_fallback_on_iteration_cap(shape) -> None:
    step = random_step(np.random.default_rng(51), *shape)
    res = FastRobustController(max_iter=0).control(step)
    assert res.fallback and res.backend == "fast->cvxpy/clarabel"
    # the controller keeps its own compiled problem, so the two oracle runs are the same
    # problem but not bit-identical: compare at the oracle's own reproducibility
    lam, _, z, _ = solve_theorem1_cvxpy(_data(step))
    assert res.lam == pytest.approx(lam, rel=1e-9)
    assert np.allclose(res.u, _data(step).control_from_z(z), rtol=1e-6)


def test_fallback_on_bad_certificate(monkeypatch) -> None:
    import robq_sim.control.fast as fast

    step = example2_step()
    good = fast.solve_step_fast(step)

    def broken(*args, **kwargs):
        return good._replace(status="inaccurate", gap=1.0)

    monkeypatch.setattr(fast, "solve_step_fast", broken)
    res = fast.FastRobustController().control(step)
    assert res.fallback and res.lam == pytest.approx(good.lam, rel=1e-7)

    def raising(*args, **kwargs):
        raise FloatingPointError("boom")

    monkeypatch.setattr(fast, "solve_step_fast", raising)
    assert fast.FastRobustController().control(step).fallback


def test_raises_without_fallback() -> None:
    step = example2_step()
    with pytest.raises(SolverError, match="fallback disabled"):
        FastRobustController(fallback=False, max_iter=0).control(step)


# --------------------------------------------------------------------------- kernel derivatives
def test_kernel_derivatives_match_finite_differences() -> None:
    from robq_sim.control import fast

    step = random_step(np.random.default_rng(61), 3, 2)
    ker = fast._KernelN(_data(step))
    lam, _ = ker.lmax(1.0, 1.0)
    t = np.array([3.0, 2.0]) * lam
    f, g1, g2, h11, h12, h22 = ker.hess(*t)
    eps = 1e-6

    def fg(th):
        return ker.grad(*np.exp(th))

    th = np.log(t)
    for j, (gj, hj) in enumerate([(g1, (h11, h12)), (g2, (h12, h22))]):
        e = np.zeros(2)
        e[j] = eps
        fp, fm = fg(th + e), fg(th - e)
        assert (fp[0] - fm[0]) / (2 * eps) == pytest.approx(gj, rel=1e-6, abs=1e-9 * abs(f))
        assert (fp[1] - fm[1]) / (2 * eps) == pytest.approx(hj[0], rel=1e-5, abs=1e-8 * abs(f))
        assert (fp[2] - fm[2]) / (2 * eps) == pytest.approx(hj[1], rel=1e-5, abs=1e-8 * abs(f))
