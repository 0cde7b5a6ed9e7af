"""The fast Theorem-1 backend against the CVXPY oracle, its certificate, and its fallback.

Accuracy contract (why these tolerances):
* The oracle runs Clarabel at tol 1e-10 (gap_abs, gap_rel, feas). Its *absolute* gap
  tolerance means that for lambda far from 1 its relative accuracy degrades, so the
  oracle is always solved on the scale-normalised instance (Q, R) -> alpha (Q, R) with
  alpha = 1 / lambda_fast. That scaling is exact: lambda -> alpha lambda, tau -> alpha tau,
  u unchanged, z -> sqrt(alpha) z. The fast solver itself always sees the raw scale.
* lambda: |lambda_fast - lambda_oracle| <= 1e-7 lambda.
* u: the oracle's z is only as accurate as sqrt(its gap) (lambda is flat to first order
  in z). The bound Lambda(z) = min_tau (S-procedure bound with z fixed) is 2-strongly
  convex in z, so |z_o - z*|^2 <= Lambda(z_o) - lambda* <= (lambda_o - lambda_f) + gap_f +
  slack, slack = 1e-9 covering Clarabel's 1e-10 LMI feasibility residual (normalised
  units). u is compared to 1e-6 relative OR within that proven bound mapped through
  Bt^{-1/2}, whichever is larger; the larger allowance is what Clarabel can certify, not a
  loosening of the fast solver (its own gap is checked separately to 1e-9).
* The fast paths (the compiled whitened kernel, its plain-LAPACK twin and the numpy 2n
  kernel, the last two driven by the Python driver) agree to 1e-9.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from child_process import assert_loaded_from_cache

from robq_sim.bench.instances import WIDE, random_problem, random_spd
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
#: The bench's wide spread with P's condition number up to 1e6 (the kinds add the extremes).
TEST_SPREAD = WIDE._replace(cond=(3.0, 3.0, 6.0, 6.0))


def random_step(rng: np.random.Generator, n: int, m: int, *, kind: str = "generic") -> ControlStep:
    """A random Theorem-1 instance.

    A has spectral radius in [0.7, 1.3]; Q, R, W, P are SPD with condition numbers up to
    1e3 (Q, R), 1e6 (W) and 1e6 (P) and scales 1e-6..1e6 (:data:`TEST_SPREAD`). ``kind``:
    "generic", "W0" (W = 0), "x0" (xhat = 0), "singular" (rank-deficient W and P), "illP"
    (cond P = 1e12), "P0" (P = 0), "iso" (W, P, Q, A multiples of I).
    """
    pr = random_problem(rng, n, m, TEST_SPREAD)
    step, sw, sp = pr.step, pr.w_scale, pr.p_scale
    change: dict[str, np.ndarray] = {}
    if kind == "W0":
        change = {"W": np.zeros((n, n))}
    elif kind == "x0":
        change = {"xhat": np.zeros(n)}
    elif kind == "singular":
        W = random_spd(rng, n, 1.0, sw, rank=max(1, n // 2))
        change = {"W": W, "P": random_spd(rng, n, 1.0, sp, rank=1)}
    elif kind == "illP":
        change = {"P": random_spd(rng, n, 1e12, sp)}
    elif kind == "P0":
        change = {"P": np.zeros((n, n))}
    elif kind == "iso":  # multiple eigenvalues everywhere: S(tau) = I on the boundary
        change = {"W": sw * np.eye(n), "P": sp * np.eye(n), "Q": step.Q[0, 0] * np.eye(n),
                  "A": 0.9 * np.eye(n)}
    return dataclasses.replace(step, **change)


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
        if step.n == 2 and step.m == 1:  # the compiled path against the numpy 2n kernel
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
    good = fast._solve_compiled(step, fast._new_state(fast.DEFAULT_TOL, fast.DEFAULT_MAX_ITER))
    assert good is not None and good[5] == 0.0  # certified by the compiled call

    def broken(step, state):  # the compiled call reports an uncertified answer
        out = good.copy()
        out[5], out[3] = fast.STATUS_NAMES.index("inaccurate"), 1.0
        state[0] = 0.0
        return out

    monkeypatch.setattr(fast, "_solve_compiled", broken)
    ctrl = fast.FastRobustController()
    res = ctrl.control(step)
    assert res.fallback and res.lam == pytest.approx(good[2], rel=1e-7)
    assert ctrl._state[0] == 0.0  # no warm start from a failed step

    # the plain-LAPACK route (where the compiled whitening is refused) is checked the same way
    lap = fast._solve_lapack(step, fast.DEFAULT_TOL, fast.DEFAULT_MAX_ITER)
    assert lap.status == "optimal"
    monkeypatch.setattr(fast, "_solve_compiled", lambda step, state: None)
    res = fast.FastRobustController().control(step)
    assert not res.fallback and res.lam == pytest.approx(good[2], rel=1e-9)
    monkeypatch.setattr(fast, "_solve_lapack",
                        lambda *args: lap._replace(status="inaccurate", gap=1.0))
    assert fast.FastRobustController().control(step).fallback

    def raising(*args, **kwargs):
        raise FloatingPointError("boom")

    monkeypatch.setattr(fast, "_solve_compiled", raising)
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


# --------------------------------------------------------------------------- every sweep size
# The sizes ``robq-sim bench`` times (bench.SWEEP_SHAPES), each on seeded random instances of
# every hard kind: scales 1e-6..1e6 (random_step), cond(P) = 1e12, rank-deficient W and P,
# W = 0, P = 0, xhat = 0, and isotropic W, P, Q, A (eigenvalues of S all equal).
SWEEP_KINDS = ["generic", "generic", "illP", "singular", "W0", "P0", "x0", "iso"]
#: SCS at eps 1e-10 (abs and rel, SCS_OPTIONS) on the instance normalised to lambda ~ 1;
#: 1e-9 is the target the fast solver is held to (its own certified gap is <= 1e-9).
LAM_RTOL_SCS = 1e-9
#: The bound at the returned u (lambda minimised over tau with z fixed) may exceed the optimum
#: only by round-off: the fast z comes from a tau certified to 1e-9 and the bound is
#: quadratic in z - z*, so the excess is far below 1e-9; the fixed-z SDP itself (Clarabel,
#: normalised, gap 1e-10) is good to ~1e-9 relative, hence 1e-8.
U_BOUND_RTOL = 1e-8


class _FixedZBound:
    """min lambda over tau >= 0 with z fixed (Schur complement of the I block of (17)):
    [[lambda - tau1 - tau2 - z'z, -(h + F'z)'], [-(h + F'z), tau1 M1 + tau2 M2 - Gt]] >= 0."""

    def __init__(self, n: int) -> None:
        import cvxpy as cp

        d = 2 * n
        self.cp = cp
        self.zz = cp.Parameter(nonneg=True)
        self.hz = cp.Parameter((d, 1))
        self.G = cp.Parameter((d, d), symmetric=True)
        self.lam = cp.Variable()
        self.tau = cp.Variable(2, nonneg=True)
        M1 = np.zeros((d, d))
        M1[:n, :n] = np.eye(n)
        M2 = np.zeros((d, d))
        M2[n:, n:] = np.eye(n)
        corner = cp.reshape(self.lam - self.tau[0] - self.tau[1] - self.zz, (1, 1), order="F")
        lmi = cp.bmat([[corner, -self.hz.T],
                       [-self.hz, self.tau[0] * M1 + self.tau[1] * M2 - self.G]])
        self.problem = cp.Problem(cp.Minimize(self.lam), [lmi >> 0])
        self.retries = 0

    def __call__(self, data, z) -> float:
        from robq_sim.control.sdp_cvxpy import SOLVER_OPTIONS

        self.zz.value = float(z @ z)
        self.hz.value = (data.h + data.F.T @ z).reshape(-1, 1)
        self.G.value = 0.5 * (data.Gt + data.Gt.T)
        import warnings

        # Clarabel at the oracle's 1e-10; where it stops at "inaccurate" (seen at n = 12 with
        # cond(P) = 1e12), SCS at eps 1e-10, then 1e-9. Each fallback is counted.
        for solver, opts in (("CLARABEL", SOLVER_OPTIONS["CLARABEL"]), ("SCS", SCS_OPTIONS),
                             ("SCS", SCS_RETRY)):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)
                self.problem.solve(solver=solver, **opts)
            if self.problem.status == self.cp.OPTIMAL:
                return float(self.lam.value)
            self.retries += 1
        raise AssertionError(f"fixed-z bound: no solver reached optimal ({self.problem.status})")


_SCS: dict[tuple[int, int], object] = {}
#: SCS tighter than the library's oracle setting (eps 1e-9): at 1e-9 its lambda was seen
#: 1.1e-9 relative below the certified optimum on an n = 12 instance (first-order method,
#: slightly infeasible); at 1e-10 it is good to a few 1e-11.
SCS_OPTIONS = {"eps_abs": 1e-10, "eps_rel": 1e-10, "max_iters": 500000}


def _scs_lambda(data, options=SCS_OPTIONS) -> float | None:
    """lambda of the SDP (17) by SCS at ``options`` (the same compiled problem as the
    oracle), or None when SCS does not report "optimal"."""
    import cvxpy as cp

    from robq_sim.control.sdp_cvxpy import CvxpyTheorem1

    key = (data.n, data.m)
    if key not in _SCS:
        _SCS[key] = CvxpyTheorem1(data.n, data.m, "scs")
    pr = _SCS[key]
    assert isinstance(pr, CvxpyTheorem1)
    pr.F.value = data.F
    pr.h.value = data.h.reshape(-1, 1)
    H = data.F.T @ data.F - data.Gt
    pr.H.value = 0.5 * (H + H.T)
    import warnings

    with warnings.catch_warnings():  # SCS's "inaccurate" warning: the status is checked
        warnings.simplefilter("ignore", UserWarning)
        pr.problem.solve(solver="SCS", **options)
    if pr.problem.status != cp.OPTIMAL:
        return None
    return float(pr.lam.value)


#: Where SCS at eps 1e-10 stops short ("optimal_inaccurate", seen at n = 12), the instance is
#: re-solved at the library's eps 1e-9 and judged at 2e-9: SCS's own error at 1e-9 was seen
#: at 1.1e-9. Such instances are counted and printed, and at most a third may need it.
SCS_RETRY = {"eps_abs": 1e-9, "eps_rel": 1e-9, "max_iters": 200000}
LAM_RTOL_SCS_RETRY = 2e-9


def _check_against_scs(step: ControlStep, sol, bound, label: str) -> tuple[float, float, bool]:
    """lambda against SCS at eps 1e-10 on the normalised instance to LAM_RTOL_SCS (retried at
    SCS_RETRY and judged at LAM_RTOL_SCS_RETRY where SCS stops short), and u by its bound,
    the fixed-z SDP at the returned u, to U_BOUND_RTOL; ``sol`` has lam > 0. Returns
    lambda's relative error, u's bound suboptimality and whether SCS was retried."""
    alpha = 1.0 / sol.lam
    ds = _data(step, alpha)
    tol = LAM_RTOL_SCS
    lam_n = _scs_lambda(ds)
    retried = lam_n is None
    if retried:
        tol = LAM_RTOL_SCS_RETRY
        lam_n = _scs_lambda(ds, SCS_RETRY)
        assert lam_n is not None, (label, "SCS failed at eps 1e-9 too")
    lam_s = lam_n / alpha
    rel = abs(sol.lam - lam_s) / lam_s
    assert rel <= tol, (label, sol.lam, lam_s, rel)
    # u by its bound: z (normalised units) from the returned u, u = -Bt^-1 b + Bt^-1/2 z
    z = np.linalg.solve(ds.Bt_isqrt, sol.u + np.linalg.solve(ds.Bt, ds.b))
    lam_u = bound(ds, z) / alpha
    lam_o = min(lam_s, sol.lam)
    sub = (lam_u - lam_o) / lam_o
    assert sub <= U_BOUND_RTOL, (label, lam_u, lam_o, sub)
    return rel, sub, retried


@pytest.mark.parametrize("shape", [(2, 1), (3, 1), (4, 2), (6, 3), (8, 4), (12, 6)])
def test_agreement_every_sweep_size(shape) -> None:
    """lambda against SCS at tight tolerance, u by its bound, on every size the bench times."""
    from robq_sim.bench.timing import SWEEP_SHAPES

    assert shape in SWEEP_SHAPES
    n, m = shape
    rng = np.random.default_rng([71, n, m])
    bound = _FixedZBound(n)
    worst_lam = worst_sub = 0.0
    retried = 0
    for i, kind in enumerate(SWEEP_KINDS * 2):
        step = random_step(rng, n, m, kind=kind)
        sol = solve_step_fast(step)
        label = f"n={n} m={m} case {i} {kind}"
        assert sol.status == "optimal", (label, sol)
        assert sol.gap <= 1e-9 * abs(sol.lam) + 1e-300, (label, sol.gap)
        if sol.lam == 0.0:  # no noise reaches x(k+1) (P = 0 and W = 0): nothing to compare
            continue
        rel, sub, again = _check_against_scs(step, sol, bound, label)
        retried += again
        worst_lam, worst_sub = max(worst_lam, rel), max(worst_sub, sub)
    assert retried <= len(SWEEP_KINDS) * 2 // 3, retried
    assert bound.retries <= len(SWEEP_KINDS) * 2 // 3, bound.retries
    print(f"n={n} m={m}: worst |lambda - lambda_SCS|/lambda = {worst_lam:.2e}, "
          f"worst bound suboptimality of u = {worst_sub:.2e}, SCS retried at 1e-9: {retried}, "
          f"bound solver fallbacks: {bound.retries}")


def test_u_bound_check_catches_a_wrong_u() -> None:
    """The bound at u is a real check: a u scaled by 1.01 or sign-flipped z is suboptimal."""
    rng = np.random.default_rng(81)
    step = random_step(rng, 4, 2)
    sol = solve_step_fast(step)
    alpha = 1.0 / sol.lam
    ds = _data(step, alpha)
    bound = _FixedZBound(4)
    z = np.linalg.solve(ds.Bt_isqrt, sol.u + np.linalg.solve(ds.Bt, ds.b))
    good = bound(ds, z)
    u_bad = 1.01 * sol.u
    z_bad = np.linalg.solve(ds.Bt_isqrt, u_bad + np.linalg.solve(ds.Bt, ds.b))
    assert (bound(ds, z_bad) - good) / good > U_BOUND_RTOL
    assert (bound(ds, -z) - good) / good > U_BOUND_RTOL or np.allclose(z, 0.0)


@pytest.mark.parametrize("shape", [(2, 1), (2, 2), (3, 1), (6, 3), (12, 6)])
def test_compiled_kernel_matches_lapack_and_2n_kernels(shape) -> None:
    """Three implementations of the same solve agree: the compiled whitened kernel, the
    plain-LAPACK whitened kernel and the 2n square-root kernel (tolerance: each certifies
    its lambda to 1e-9; the three are the same algebra, so they agree far closer)."""
    from robq_sim.control import fast

    rng = np.random.default_rng([91, *shape])
    for kind in SWEEP_KINDS:
        step = random_step(rng, *shape, kind=kind)
        a = fast._solve_whitened(step, fast.DEFAULT_TOL, fast.DEFAULT_MAX_ITER)
        b = fast._solve_lapack(step, fast.DEFAULT_TOL, fast.DEFAULT_MAX_ITER)
        c = solve_theorem1_fast(_data(step))
        for other in (b, c):
            assert a.status == other.status == "optimal", (kind, a.status, other.status)
            assert abs(a.lam - other.lam) <= 1e-9 * abs(other.lam) + 1e-300, (kind, a.lam, other.lam)
            assert abs(a.bound - other.bound) <= 1e-9 * abs(other.bound) + 1e-12 * abs(a.lam)
            un = np.linalg.norm(other.u) + 1e-300
            assert np.linalg.norm(a.u - other.u) <= 1e-6 * un, (kind, a.u, other.u)


def test_controller_sequence_n6_warm_start() -> None:
    """A closed-loop-like sequence at n = 6, m = 3 (P shrinking, xhat moving): the warm
    started controller stays certified (no fallback) and matches a cold solve."""
    rng = np.random.default_rng(101)
    base = random_step(rng, 6, 3)
    ctrl = FastRobustController()
    for k in range(20):
        f = 0.9 ** k
        step = ControlStep(k, base.xhat * (1.0 + 0.1 * np.sin(k)), base.P * f, base.W, base.A,
                           base.B, base.Q, base.R)
        res = ctrl.control(step)
        cold = solve_step_fast(step)
        assert not res.fallback and res.backend == "fast"
        assert res.lam == pytest.approx(cold.lam, rel=1e-9)
    assert ctrl.fallbacks == 0


@pytest.mark.slow  # compiles every kernel from scratch into an empty cache: 20-50 s
def test_compiled_kernels_are_cached_on_disk(tmp_path) -> None:
    """A fresh process loads the compiled kernels from numba's cache instead of compiling."""
    code = ("import numpy as np\n"
            "from robq_sim.control import fast, _fast_kernels as nb\n"
            "from robq_sim.control.base import ControlStep\n"
            "rng = np.random.default_rng(0)\n"
            "for n, m in ((2, 1), (3, 1)):  # the scalar k = 2 path and the general one\n"
            "    st = ControlStep(0, rng.standard_normal(n), np.eye(n), np.eye(n), 0.5 * np.eye(n),\n"
            "                     rng.standard_normal((n, m)), np.eye(n), np.eye(m))\n"
            "    assert fast.FastRobustController().control(st).backend == 'fast'\n"
            "s = [nb.control_step.stats, nb.prepare.stats]\n"
            "print(sum(len(x.cache_misses) for x in s), sum(len(x.cache_hits) for x in s))\n")
    assert_loaded_from_cache(code, tmp_path)


# --------------------------------------------------------------------------- the k = 2 scalar paths
def _pack_views(pk):
    from robq_sim.control import _fast_kernels as nb

    k, n, m = (int(v) for v in pk[:3])
    o, out = nb.PACK_HEAD, []
    for r, c in ((k, n), (k, n), (k, k), (k, k), (k, m), (k, k), (m, m), (m, k)):
        out.append(pk[o:o + r * c].reshape(r, c))
        o += r * c
    return out


@pytest.mark.parametrize("m", [1, 2])
def test_scalar_k2_paths_match_the_loops(m) -> None:
    """At k = n = 2 the control step runs scalar code (``_per_step22``, ``_evaluate2``,
    ``_control22``) written as the same sums in the same order as the general loops
    (``per_step``, ``_evaluate_k``, ``solve_control``): they must agree bit for bit.
    ``_lmax2`` is a closed form against cyclic Jacobi, two algorithms each accurate to a few
    ulps of lambda_max (S is PSD): 1e-14 relative; alpha (a Rayleigh quotient of the top
    eigenvector, whose error is ~eps / gap of the eigenvalues) to 1e-9 where the gap is
    above 1e-3 lambda_max."""
    from robq_sim.bench.instances import sweep_instance
    from robq_sim.control import _fast_kernels as nb
    from robq_sim.control import fast

    rng = np.random.default_rng([111, m])
    steps = [sweep_instance(rng, 2, m) for _ in range(40)]
    steps += [random_step(rng, 2, m, kind=kind) for kind in SWEEP_KINDS for _ in range(3)]
    compared = 0
    for st in steps:
        pk = fast._compiled(st.A, st.B, st.Q, st.R, st.W)
        if pk is None or int(pk[0]) != 2:
            continue
        Lt, E, Wh, Wt, U, N, Bi, UtBt = _pack_views(pk)
        K, C, ah, p2, tr2 = nb.per_step(Lt, E, Wh, Wt, st.P, st.xhat)
        K2, C2, ah2, p22, tr22 = nb._per_step22(pk, st.P, st.xhat)
        assert np.array_equal(K, K2) and np.array_equal(C, C2) and np.array_equal(ah, ah2)
        assert (p2, tr2) == (p22, tr22)
        lam0 = nb._lmax_k(K, 1.0, 1.0)[0]
        for s1, s2 in ((1.0, 1.0), (3.0, 0.5), (0.2, 7.0), (1.01, 1.01)):
            i1, i2 = 1.0 / (s1 * lam0 + 1e-300), 1.0 / (s2 * lam0 + 1e-300)
            for check in (False, True):
                for hess in (False, True):
                    a = nb._evaluate_k(K, C, i1, i2, 1e-12, check, hess)
                    b = nb._evaluate2(K, C, i1, i2, 1e-12, check, hess)
                    assert a == b, (a, b)
            (la, aa), (lb, ab) = nb._lmax_k(K, i1, i2), nb._lmax2(K, i1, i2)
            assert abs(la - lb) <= 1e-14 * abs(la), (la, lb)
            ev = np.linalg.eigvalsh(K[0] * i1 + K[2] * i2)
            if ev[1] - ev[0] > 1e-3 * ev[1]:
                assert abs(aa - ab) <= 1e-9, (aa, ab)
            ok, u, z, const = nb.solve_control(K, C, N, U, UtBt, Bi, ah, i1, i2)
            out = np.zeros(nb.OUT_HEAD + 2 * m)
            ok2, const2 = nb._control22(pk, K, C, ah, i1, i2, True, out)
            assert ok == ok2
            if ok:
                assert const == const2
                assert np.array_equal(u, out[9:9 + m]) and np.array_equal(z, out[9 + m:])
                compared += 1
    assert compared >= 100, compared


# --------------------------------------------------------------------------- the paper examples
def _run_steps(scenario: str, steps: int | None, seed: int):
    """The (ControlStep, ControlResult) pairs of a run's fast controllers, in order (warm
    started as in the run)."""
    from robq_sim.control import fast
    from robq_sim.runner import run

    caught = []
    orig = fast.FastRobustController.control

    def wrap(self, step):
        res = orig(self, step)
        caught.append((step, res))
        return res

    fast.FastRobustController.control = wrap  # type: ignore[method-assign]
    try:
        run(scenario, seed=seed, steps=steps, figures=False, progress=False)
    finally:
        fast.FastRobustController.control = orig  # type: ignore[method-assign]
    return caught


@pytest.mark.parametrize(("scenario", "steps"), [("paper-example1", None),
                                                 ("paper-example2", None), ("arm", 10)])
def test_n2_path_agrees_on_the_paper_examples(scenario, steps) -> None:
    """Every control step of a run at n = 2, m = 1 (Example 1 with W(0) = 0, Example 2, and
    the arm's three per-axis loops), as the run's warm-started controller answered it: fast
    and certified (no fallback); lambda against SCS at eps 1e-10 on the normalised instance
    to 1e-9 relative (LAM_RTOL_SCS, retried at 1e-9 and judged at 2e-9 where SCS stops
    short, as in the sweep test); u by its bound, the fixed-z SDP at the returned u, to
    U_BOUND_RTOL; and lambda and u against the plain-LAPACK twin run by the Python driver
    (cold: the same algebra, each certified to 1e-9, so 1e-9 and 1e-6 as in
    test_compiled_kernel_matches_lapack_and_2n_kernels)."""
    from robq_sim.control import fast

    pairs = _run_steps(scenario, steps, 3)
    assert pairs and all(st.n == 2 and st.m == 1 for st, _ in pairs)
    bound = _FixedZBound(2)
    worst = 0.0
    for i, (step, res) in enumerate(pairs):
        label = f"{scenario} step {i} (k={step.k})"
        assert res.backend == "fast" and not res.fallback, (label, res)
        ref = fast._solve_lapack(step, fast.DEFAULT_TOL, fast.DEFAULT_MAX_ITER)
        assert ref.status == "optimal", label
        assert abs(res.lam - ref.lam) <= 1e-9 * abs(ref.lam) + 1e-300, (label, res.lam, ref.lam)
        assert np.linalg.norm(res.u - ref.u) <= 1e-6 * np.linalg.norm(ref.u) + 1e-300, label
        if res.lam == 0.0:
            continue
        rel, _, _ = _check_against_scs(step, res, bound, label)
        worst = max(worst, rel)
    print(f"{scenario}: {len(pairs)} steps, worst |lambda - lambda_SCS|/lambda = {worst:.2e}")


def test_cached_whitening_follows_the_model_values() -> None:
    """The (A, B, Q, R, W)-only whitening is cached by the arrays' values, not their
    identity: a W changed in place between two steps gives the new W's answer."""
    step = example2_step()
    ctrl = FastRobustController()
    first = ctrl.control(step)
    step.W[1, 1] *= 4.0  # the same array object, new values
    second = ctrl.control(step)
    fresh = solve_step_fast(step)
    assert second.lam == pytest.approx(fresh.lam, rel=1e-9)
    assert abs(second.lam - first.lam) > 1e-3 * first.lam


def test_other_layouts_are_converted_not_compiled() -> None:
    """P and xhat that are not C-contiguous float64 (a Fortran-ordered P, an integer xhat)
    give the same answer as their converted copies (the compiled call has one signature)."""
    from robq_sim.control import _fast_kernels as nb

    base = example2_step()
    P = np.asfortranarray(base.P + np.array([[0.0, 3.0], [3.0, 0.0]]))
    step = ControlStep(0, np.array([2, 10]), P, base.W, base.A, base.B, base.Q, base.R)
    conv = ControlStep(0, np.array([2.0, 10.0]), np.ascontiguousarray(P), base.W, base.A,
                       base.B, base.Q, base.R)
    a, b = solve_step_fast(step), solve_step_fast(conv)
    assert a.status == "optimal" and a.lam == b.lam and np.array_equal(a.u, b.u)
    assert len(nb.control_step.signatures) == 1
