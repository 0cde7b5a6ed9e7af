"""Theorem 1 without an SDP solver: a certified 2-variable convex solve (the "fast" backend).

Eliminating z and lambda from the SDP (17) by Schur complements leaves (docs/method.md, "Controller")
  min_{tau >= 0}  f(tau) = tau1 + tau2 + h' T(tau)^-1 h,  T = tau1 M1 + tau2 M2 - Gt + F'F,
  s.t.  tau1 M1 + tau2 M2 >= Gt,
with z* = -F T^-1 h and lambda* = f(tau*). Whitening by Q^{1/2} (Wh = Q^½ W Q^½,
Xh = Q^½ A P A' Q^½, ah = Q^½ a, U = Q^½ B, Qr = I - U Bt^-1 U', g = Qr ah) gives the n x n form
  f = tau1 + tau2 + g' S y,  y = (I - Qr S)^-1 g,  S(tau) = Wh/tau1 + Xh/tau2,  s.t. S <= I,
and z* = -Bt^{-1/2} U' S y. Both forms are convex in theta = log tau, which makes the
iteration scale-free. The solve:

* boundary: the curve lambda_max(S) = 1 is parametrised by r = log(tau1/tau2)
  (tau = l(r) (e^r, 1), l(r) = lambda_max(Wh e^-r + Xh)); the stationary point of f along it is
  found by safeguarded false position on df/dr = (1 - alpha) g1 - alpha g2, where
  g = df/dtheta and alpha = v' (Wh/tau1) v for the top eigenvector v of S;
* if the multiplier nu of that point is negative the optimum is interior: damped Newton in
  theta with the analytic Hessian, staying feasible;
* a block that is exactly zero (W = 0, or P = 0) has tau = 0 and drops out (1-D problem).

Certificate: with Z = nu v v', L(tau) = f(tau) + nu (v' S(tau) v - 1) <= f on the feasible set
and is convex, so f* >= L(t) + min over the triangle {tau >= 0, tau1 + tau2 <= f(t)}
(which holds tau*) of grad L(t)'(tau - t). ``gap`` = f(t) - that bound >= f(t) - f*.
Kernels:
* every shape (``solve_step_fast``, ``FastRobustController``): the whitened form in
  k = rank(Q) dimensions with a second whitening by Qr = N N' so that the objective is
  symmetric, f = tau1 + tau2 + y'S~c, S~ = N'S N, y = (I - S~)^-1 c, c = N'ah, solved by
  compiled code (``_fast_kernels``, numba, cached on disk). A control step is one compiled
  call (``_fast_kernels.control_step``): the whitening of P and xhat, the certified solve
  (``_fast_kernels.solve``, a port of ``_core`` with the same steps and constants), the
  control and the bound, written into one output array. What depends only on
  (A, B, Q, R, W) is made once per model and cached (``_COMPILED_CACHE``, one flat array).
* ``_KernelW``: the same algebra on plain LAPACK calls (dpotrf, dpotrs, dsyevr) driven by
  the Python ``_core``, the reference the compiled kernel is tested against and the path
  where the compiled whitening finds B'QB + R or Qr not numerically definite.
* ``solve_theorem1_fast`` (from ``Theorem1Data``): the 2n square-root form with numpy,
  driven by ``_core``: the independent reference of the tests.

Size (over 500 lines, on purpose): the certified driver, the LAPACK and 2n kernels, the
certificate and the fallback are one algorithm whose invariants (the feasible curve, the
multiplier's sign, the gap) must change together; the compiled kernels are in
:mod:`robq_sim.control._fast_kernels`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from robq_sim.arrays import Array
from robq_sim.control.base import Controller, ControlResult, ControlStep, check_step
from robq_sim.control.theorem1 import Theorem1Data
from robq_sim.errors import InputError, SolverError
from robq_sim.kernels import kernel_path
from robq_sim.linalg import lapack as _lapack
from robq_sim.solvers import CVXPY_SOLVER_NAMES as _SOLVERS

if TYPE_CHECKING:  # cvxpy loads only when a step falls back to the oracle
    from robq_sim.control.sdp_cvxpy import CvxpyTheorem1

__all__ = ["DEFAULT_MAX_ITER", "DEFAULT_TOL", "FastRobustController", "FastSolution",
           "kernels_module", "solve_step_fast", "solve_theorem1_fast"]


#: Certified relative gap required for status "optimal": (f(tau) - lower bound) <= tol * f(tau).
DEFAULT_TOL = 1e-9
#: Cap on the iterations (function evaluations of the boundary search + Newton steps).
DEFAULT_MAX_ITER = 200
#: Primal feasibility slack allowed on lambda_max(S(tau)) <= 1 (relative, round-off level).
FEAS_TOL = 1e-12


class FastSolution(NamedTuple):
    """A certified solve of Theorem 1.

    lam the optimal lambda (bound on the reduced cost J~); tau (2,) the multipliers; z (m,)
    the compensation variable; u (m,) the control; bound = lam + const, the bound on the
    one-step cost; status "optimal" when certified, else the reason; iterations used;
    gap the certified optimality gap (lam - gap <= lambda* <= lam); active whether the
    constraint tau1 M1 + tau2 M2 >= Gt is active (boundary solution); feas lambda_max(S).
    """

    lam: float
    tau: Array
    z: Array
    u: Array
    bound: float
    status: str
    iterations: int
    gap: float
    active: bool
    feas: float


class _Fail(Exception):
    """Internal: the iteration could not proceed (domain, cap); carries a status word."""

    def __init__(self, status: str, iterations: int = 0):
        super().__init__(status)
        self.status = status
        self.iterations = iterations


# --------------------------------------------------------------------------- kernels
class _KernelN:
    """Any n, m in the 2n square-root form of Theorem1Data, with numpy."""

    def __init__(self, data: Theorem1Data):
        n = data.n
        Gt = 0.5 * (data.Gt + data.Gt.T)
        H0 = Gt - data.F.T @ data.F
        H0 = 0.5 * (H0 + H0.T)
        self.p1 = bool(np.any(Gt[:n, :n] != 0.0))
        self.p2 = bool(np.any(Gt[n:, n:] != 0.0))
        idx = ([*range(n)] if self.p1 else []) + ([*range(n, 2 * n)] if self.p2 else [])
        self.idx = np.array(idx, dtype=int)
        self.n1 = n if self.p1 else 0
        ix = np.ix_(self.idx, self.idx)
        self.Gt, self.H0 = Gt[ix], H0[ix]
        self.h = data.h[self.idx]
        self.F = data.F[:, self.idx]
        self.tr1 = float(np.trace(Gt[:n, :n]))
        self.tr2 = float(np.trace(Gt[n:, n:]))

    def _tvec(self, t1, t2):
        k = self.idx.size
        tv = np.empty(k)
        tv[: self.n1] = t1
        tv[self.n1 :] = t2
        return tv

    def lmax(self, t1, t2):
        dv = 1.0 / np.sqrt(self._tvec(t1, t2))
        w, V = np.linalg.eigh(dv[:, None] * self.Gt * dv[None, :])
        v = V[:, -1]
        return float(w[-1]), float(v[: self.n1] @ v[: self.n1])

    def feasible(self, t1, t2):
        return self.lmax(t1, t2)[0] <= 1.0 + FEAS_TOL

    def _solve_y(self, t1, t2):
        T = np.diag(self._tvec(t1, t2)) - self.H0
        try:
            L = np.linalg.cholesky(T)
        except np.linalg.LinAlgError as exc:
            raise _Fail("domain") from exc
        y = _cho_solve(L, self.h)
        return L, y

    def grad(self, t1, t2):
        _, y = self._solve_y(t1, t2)
        n1 = self.n1
        f = t1 * self.p1 + t2 * self.p2 + float(self.h @ y)
        y1, y2 = y[:n1], y[n1:]
        return f, t1 - t1 * float(y1 @ y1), t2 - t2 * float(y2 @ y2)

    def hess_feasible(self, t1, t2):
        """``hess(t1, t2)`` if ``feasible(t1, t2)``, else None."""
        return self.hess(t1, t2) if self.feasible(t1, t2) else None

    def hess(self, t1, t2):
        L, y = self._solve_y(t1, t2)
        n1 = self.n1
        f = t1 * self.p1 + t2 * self.p2 + float(self.h @ y)
        c1 = float(y[:n1] @ y[:n1])
        c2 = float(y[n1:] @ y[n1:])
        m1 = np.zeros_like(y)
        m2 = np.zeros_like(y)
        m1[:n1], m2[n1:] = y[:n1], y[n1:]
        s1, s2 = _cho_solve(L, m1), _cho_solve(L, m2)
        h11 = t1 - t1 * c1 + 2.0 * t1 * t1 * float(m1 @ s1)
        h22 = t2 - t2 * c2 + 2.0 * t2 * t2 * float(m2 @ s2)
        h12 = 2.0 * t1 * t2 * float(m1 @ s2)
        return f, t1 - t1 * c1, t2 - t2 * c2, h11, h12, h22

    def z(self, t1, t2):
        _, y = self._solve_y(t1, t2)
        return -(self.F @ y)


class _Whitened(NamedTuple):
    """What the n x n whitened form needs from (A, B, Q, R, W) alone (cached per run).

    With L'L-whitening by Q = L L' and Qr = I - U Bt^-1 U' = N N' (U = L'B, Bt = U'U + R):
    Lt = L' A (k, n), E = N' L' A (k, n), Wh = L'W L, Wt = N' Wh N, and the stacked
    coefficient matrices Zf = [(1 + FEAS_TOL) I; -Wh; -Xh-slot] / Zo = [I; -Wt; -Xt-slot]
    that turn one dot product into (1 + FEAS_TOL) I - S(tau) and I - S~(tau).
    """

    k: int
    Lt: Array
    E: Array
    Wh: Array
    Wt: Array
    U: Array
    N: Array
    Bt: Array
    Bt_isqrt: Array
    UtBt: Array  # Bt^-1 U' (m, k)
    p1: bool
    tr1: float


#: Per (A, B, Q, R, W) bytes: the _Whitened data (bounded; cleared past 64 keys).
_WHITE_CACHE: dict[bytes, _Whitened] = {}


def _whitened(A: Array, B: Array, Q: Array, R: Array, W: Array) -> _Whitened:
    key = b"".join((A.tobytes(), B.tobytes(), Q.tobytes(), R.tobytes(), W.tobytes(),
                    bytes(A.shape + B.shape)))
    hit = _WHITE_CACHE.get(key)
    if hit is not None:
        return hit
    from robq_sim.linalg import inv_sqrt_pd, sqrt_factor, sym

    Qs = sym(Q)
    c, info = _lapack.dpotrf(Qs, lower=1, clean=1)
    if info == 0:
        L = c
    else:  # a singular Q: an exact square factor, null columns dropped
        Lf = sqrt_factor(Qs)
        keep = np.linalg.norm(Lf, axis=0) > 0.0
        L = Lf[:, keep]
    k = L.shape[1]
    U = L.T @ B
    Bt = sym(U.T @ U + R)
    if not np.all(np.isfinite(Bt)):
        raise InputError("B'QB + R: expected finite entries, found a non-finite one")
    try:
        Bt_isqrt = inv_sqrt_pd(Bt)
        UtBt = np.linalg.solve(Bt, U.T)
    except np.linalg.LinAlgError as exc:
        raise InputError(f"B'QB + R: expected a positive definite matrix ({exc})") from exc
    Qr = sym(np.eye(k) - U @ UtBt)
    Nc, info = _lapack.dpotrf(Qr, lower=1, clean=1)
    if info != 0:  # Qr = (I + U R^-1 U')^-1 is definite; round-off can still break it
        Nc = sqrt_factor(Qr)
    N = Nc
    Lt = L.T @ A
    E = N.T @ Lt
    Wh = sym(L.T @ W @ L)
    Wt = sym(N.T @ Wh @ N)
    hit = _Whitened(k, Lt, E, Wh, Wt, U, N, Bt, Bt_isqrt, UtBt, bool(np.any(Wh != 0.0)),
                    float(np.trace(Wh)))
    if len(_WHITE_CACHE) > 64:
        _WHITE_CACHE.clear()
    _WHITE_CACHE[key] = hit
    return hit


class _KernelW:
    """Any (n, m) in the whitened k x k form (k = rank Q), plain LAPACK calls.

    f = tau1 + tau2 + c'(I - S~)^-1 c - c'c, S~ = Wt/tau1 + Xt/tau2 (its domain), and
    feasibility lambda_max(S) <= 1 with S = Wh/tau1 + Xh/tau2 (see module docstring).
    """

    __slots__ = ("I", "Wh", "Wt", "Xh", "Xt", "Zf", "Zo", "c", "cc", "k", "p1", "p2", "tr1",
                 "tr2", "wd")

    def __init__(self, wd: _Whitened, P: Array, xhat: Array):
        self.wd = wd
        k = self.k = wd.k
        Xh = wd.Lt @ P @ wd.Lt.T
        Xh = 0.5 * (Xh + Xh.T)
        Xt = wd.E @ P @ wd.E.T
        Xt = 0.5 * (Xt + Xt.T)
        self.Wh, self.Wt, self.Xh, self.Xt = wd.Wh, wd.Wt, Xh, Xt
        self.c = wd.E @ xhat
        # c'(I - S~)^-1 c - c'c = y'S~ c, summed without cancellation
        self.cc = np.vstack([wd.Wt @ self.c, Xt @ self.c])
        self.p1 = wd.p1
        self.p2 = bool(np.any(Xh != 0.0))
        self.tr1 = wd.tr1
        self.tr2 = float(np.trace(Xh))
        eye = np.eye(k).reshape(1, k * k)
        self.Zf = np.vstack([(1.0 + FEAS_TOL) * eye, -wd.Wh.reshape(1, -1), -Xh.reshape(1, -1)])
        self.Zo = np.vstack([eye, -wd.Wt.reshape(1, -1), -Xt.reshape(1, -1)])
        self.I = eye

    def _coef(self, t1, t2):
        return np.array((1.0, 1.0 / t1 if self.p1 else 0.0, 1.0 / t2 if self.p2 else 0.0))

    def lmax(self, t1, t2):
        """(lambda_max(S), alpha = v'(Wh/tau1) v / lambda_max) for the top eigenvector v."""
        cf = self._coef(t1, t2)
        cf[0] = 0.0
        negS = (cf @ self.Zf).reshape(self.k, self.k)  # -S, its smallest eigenpair
        w, v, _, _, info = _lapack.dsyevr(negS, compute_v=1, range="I", il=1, iu=1, overwrite_a=1)
        if info != 0:
            raise _Fail("eigen")
        lam = -w[0]
        if not self.p1 or not lam > 0.0:
            return lam, (0.0 if not self.p1 else 0.5)
        v = v[:, 0]
        return lam, float(v @ (self.Wh @ v)) * cf[1] / lam

    def feasible(self, t1, t2):
        M = (self._coef(t1, t2) @ self.Zf).reshape(self.k, self.k)
        return _lapack.dpotrf(M, lower=1, clean=0, overwrite_a=1)[1] == 0

    def _solve_y(self, t1, t2):
        cf = self._coef(t1, t2)
        M = (cf @ self.Zo).reshape(self.k, self.k)
        Lc, info = _lapack.dpotrf(M, lower=1, clean=0, overwrite_a=1)
        if info != 0:
            raise _Fail("domain")
        y, info = _lapack.dpotrs(Lc, self.c, lower=1)
        return cf, Lc, y

    def grad(self, t1, t2):
        cf, _, y = self._solve_y(t1, t2)
        f = (t1 if self.p1 else 0.0) + (t2 if self.p2 else 0.0) + float(cf[1:] @ (self.cc @ y))
        ya = float(y @ (self.Wt @ y)) * cf[1]
        yb = float(y @ (self.Xt @ y)) * cf[2]
        return f, t1 - ya, t2 - yb

    def hess_feasible(self, t1, t2):
        """``hess(t1, t2)`` if ``feasible(t1, t2)``, else None."""
        return self.hess(t1, t2) if self.feasible(t1, t2) else None

    def hess(self, t1, t2):
        cf, Lc, y = self._solve_y(t1, t2)
        f = (t1 if self.p1 else 0.0) + (t2 if self.p2 else 0.0) + float(cf[1:] @ (self.cc @ y))
        pq = np.empty((self.k, 2), order="F")
        pq[:, 0] = self.Wt @ y
        pq[:, 0] *= cf[1]
        pq[:, 1] = self.Xt @ y
        pq[:, 1] *= cf[2]
        ya = float(y @ pq[:, 0])
        yb = float(y @ pq[:, 1])
        s, _ = _lapack.dpotrs(Lc, pq, lower=1)
        G = pq.T @ s
        h11 = t1 + ya + 2.0 * G[0, 0]
        h22 = t2 + yb + 2.0 * G[1, 1]
        h12 = (G[0, 1] + G[1, 0])
        return f, t1 - ya, t2 - yb, h11, h12, h22

    def control(self, xhat_a: Array, t1, t2) -> tuple[Array, Array, float]:
        """(u, z, const) at tau; ``xhat_a`` = L'A xhat. u = -Bt^-1 U'(ah + S N y) and
        z = -Bt^{-1/2} U' S N y (y = (I - S~)^-1 c), const = |ah|^2 - b'Bt^-1 b, b = U'ah."""
        wd = self.wd
        b = wd.U.T @ xhat_a
        const = float(xhat_a @ xhat_a - b @ (wd.UtBt @ xhat_a))
        if not (self.p1 or self.p2):
            return -(wd.UtBt @ xhat_a), np.zeros(wd.U.shape[1]), const
        cf, _, y = self._solve_y(t1, t2)
        Ny = wd.N @ y
        SNy = (self.Wh @ Ny) * cf[1] + (self.Xh @ Ny) * cf[2]
        u = -(wd.UtBt @ (xhat_a + SNy))
        z = -(wd.Bt_isqrt @ (wd.U.T @ SNy))
        return u, z, const


#: The words of ``_core``'s statuses, by the codes of the compiled driver
#: (``_fast_kernels.solve``, a port of ``_core`` for the compiled kernel).
STATUS_NAMES = ("optimal", "max_iter", "domain", "hessian", "line_search", "boundary_rounds",
                "not finite", "infeasible", "inaccurate")

#: Per (A, B, Q, R, W) bytes: the compiled kernel's (A, B, Q, R, W)-only arrays packed into
#: one flat array (``_fast_kernels.prepare``), or None where the compiled whitening finds
#: B'QB + R or Qr not numerically definite (bounded; cleared past 64 keys).
_COMPILED_CACHE: dict[bytes, Array | None] = {}


_NB = None


def kernels_module() -> Any:
    """The compiled kernels of this module (:mod:`robq_sim.control._fast_kernels`),
    imported, and numba with them, on first use.

    Returns
    -------
    module
        The kernels module (``control_step``, ``control_bank``, ...).
    """
    return _nb()


def _nb():
    """The compiled kernels module (imported, and numba with it, on first use)."""
    global _NB
    if _NB is None:
        from robq_sim.kernels import load_kernels

        _NB = load_kernels("robq_sim.control._fast_kernels")
    return _NB


def _compiled(A: Array, B: Array, Q: Array, R: Array, W: Array) -> Array | None:
    """The packed whitening for the compiled kernel, or None when Bt or Qr is not definite."""
    key = b"".join((A.tobytes(), B.tobytes(), Q.tobytes(), R.tobytes(), W.tobytes(),
                    bytes(A.shape + B.shape)))
    try:
        return _COMPILED_CACHE[key]
    except KeyError:
        pass
    nb = _nb()
    f64 = np.ascontiguousarray
    A, B, Q, R, W = f64(A, np.float64), f64(B, np.float64), f64(Q, np.float64), \
        f64(R, np.float64), f64(W, np.float64)
    ok, pack = nb.prepare(A, B, Q, R, W)
    if not ok:  # a singular Q (or Bt, Qr not definite): an exact square factor of Q
        from robq_sim.linalg import sqrt_factor

        Lf = sqrt_factor(Q)
        L = f64(Lf[:, np.linalg.norm(Lf, axis=0) > 0.0])
        ok, pack = nb.prepare_factor(L, A, B, R, W)
    hit = pack if ok else None
    if len(_COMPILED_CACHE) > 64:
        _COMPILED_CACHE.clear()
    _COMPILED_CACHE[key] = hit
    return hit


def _new_state(tol: float, max_iter: int, warm=None) -> Array:
    """The compiled call's state array (``_fast_kernels.STATE_SIZE``): the warm start
    (active, tau1, tau2) or none, tol, max_iter, FEAS_TOL."""
    if warm is None:
        return np.array([0.0, 0.0, 1.0, 1.0, tol, max_iter, FEAS_TOL])
    return np.array([1.0, float(warm[0]), warm[1], warm[2], tol, max_iter, FEAS_TOL])


def _solve_compiled(step: ControlStep, state: Array) -> Array | None:
    """The whole solve and its control in one compiled call: the output array of
    ``_fast_kernels.control_step`` (t1, t2, lam, gap, iterations, code, active, feas,
    bound, u (m,), z (m,)), or None where the compiled whitening cannot be used (then
    ``_solve_lapack`` answers). ``state`` (see ``_new_state``) is updated with the warm
    start for the next step."""
    if _NB is None and kernel_path() != "compiled":
        return None  # the numpy path of this process (robq_sim.kernels)
    pack = _compiled(step.A, step.B, step.Q, step.R, step.W)
    if pack is None:
        return None
    nb = _NB if _NB is not None else _nb()
    out = np.empty(nb.OUT_HEAD + 2 * step.B.shape[1])
    try:
        nb.control_step(pack, step.P, step.xhat, state, out)
    except TypeError:  # not C-contiguous float64, the one signature it is compiled for
        f64 = np.ascontiguousarray
        nb.control_step(pack, f64(step.P, np.float64), f64(step.xhat, np.float64), state, out)
    return out


def _solution(out: Array) -> FastSolution:
    """A FastSolution from the output array of ``_solve_compiled``."""
    _, _, lam, gap, its, code, active, feas, bound = out[:9].tolist()
    m = (out.size - 9) // 2
    return FastSolution(lam=lam, tau=out[0:2].copy(), z=out[9 + m:].copy(), u=out[9:9 + m].copy(),
                        bound=bound, status=STATUS_NAMES[int(code)], iterations=int(its),
                        gap=gap, active=active != 0.0, feas=feas)


def _cho_solve(L: Array, b: Array) -> Array:
    from scipy.linalg import solve_triangular

    return solve_triangular(L.T, solve_triangular(L, b, lower=True), lower=False)


# --------------------------------------------------------------------------- the solve
class _Counter:
    __slots__ = ("cap", "n")

    def __init__(self, cap: int):
        self.n = 0
        self.cap = cap

    def tick(self) -> None:
        self.n += 1
        if self.n > self.cap:
            raise _Fail("max_iter", self.n - 1)


def _certify(ker, t1, t2, nu, f, g1, g2, lam, alpha):
    """Certified gap f(t) - lower bound (see module docstring); tau of an absent block is 0."""
    L = f + nu * (lam - 1.0)
    d1 = (g1 - nu * lam * alpha) / t1 if ker.p1 else 0.0
    d2 = (g2 - nu * lam * (1.0 - alpha)) / t2 if ker.p2 else 0.0
    U = f
    base = -(d1 * t1 if ker.p1 else 0.0) - (d2 * t2 if ker.p2 else 0.0)
    low = min(0.0, d1 * U if ker.p1 else 0.0, d2 * U if ker.p2 else 0.0)
    return f - (L + base + low)


def _newton_2d(ker, t1, t2, cnt, stop_at_boundary=0):
    """Damped Newton in theta = log tau from a feasible point, staying feasible.

    Returns (t1, t2, f, g1, g2, None) at convergence, or, once ``stop_at_boundary`` (> 0)
    full steps in a row have left the feasible set, the infeasible full-step target as
    (t1, t2, f, g1, g2, r) with r = log(tau1/tau2) there.
    """
    th1, th2 = math.log(t1), math.log(t2)
    f, g1, g2, h11, h12, h22 = ker.hess(t1, t2)
    e1, e2 = t1, t2
    blocked = 0
    while True:
        cnt.n += 1  # cnt.tick(), inlined in the hot loop
        if cnt.n > cnt.cap:
            raise _Fail("max_iter", cnt.n - 1)
        det = h11 * h22 - h12 * h12
        if not det > 0.0:
            raise _Fail("hessian")
        d1 = -(h22 * g1 - h12 * g2) / det
        d2 = -(h11 * g2 - h12 * g1) / det
        dec = -(g1 * d1 + g2 * d2)
        af = abs(f)
        if dec <= 1e-24 * af:
            return e1, e2, f, g1, g2, None
        a = 1.0
        for _ in range(60):
            n1, n2 = th1 + a * d1, th2 + a * d2
            x1, x2 = math.exp(n1), math.exp(n2)
            H = ker.hess_feasible(x1, x2)
            if H is not None:
                fn = H[0]
                if fn <= f - 1e-4 * a * dec or (dec <= 1e-14 * af and fn <= f + 1e-14 * af):
                    break
            elif a == 1.0:
                blocked += 1
                if blocked == stop_at_boundary:
                    return e1, e2, f, g1, g2, n1 - n2
            a *= 0.5
        else:
            raise _Fail("line_search")
        if a == 1.0:
            blocked = 0
        th1, th2, e1, e2 = n1, n2, x1, x2
        f, g1, g2, h11, h12, h22 = H
        if dec <= 1e-12 * abs(f) and a == 1.0:
            # a full Newton step from decrement 1e-12 f lands at ~1e-24 f (quadratic rate)
            return e1, e2, f, g1, g2, None


def _boundary_point(ker, r):
    """(t1, t2, alpha, f, g1, g2, dphi/dr) at the boundary point with log(tau1/tau2) = r."""
    lam, alpha = ker.lmax(math.exp(r), 1.0)
    t1, t2 = lam * math.exp(r), lam
    f, g1, g2 = ker.grad(t1, t2)
    return t1, t2, alpha, f, g1, g2, (1.0 - alpha) * g1 - alpha * g2


def _solve_2d(ker, cnt, warm):
    """Both blocks present. Returns (t1, t2, nu, f, g1, g2, active).

    ``warm`` = (active, tau1, tau2) of a previous, similar solve, or None.
    """
    step0 = 1.0
    inner = None  # the last feasible interior point (t1, t2) of a Newton run
    if warm is not None and warm[0]:
        r0, step0 = math.log(warm[1] / warm[2]), 0.05
    else:
        if warm is not None and ker.lmax(warm[1], warm[2])[0] < 1.0:
            t1, t2 = warm[1], warm[2]
        else:
            t1, t2 = _natural_point(ker)
        t1, t2, f, g1, g2, r0 = _newton_2d(ker, t1, t2, cnt, stop_at_boundary=2)
        if r0 is None:
            return t1, t2, 0.0, f, g1, g2, False
        inner = (t1, t2)
    # The boundary curve need not carry a single stationary point of f: one with a
    # negative multiplier sends the search inside, and a Newton run that the boundary
    # blocks again restarts the boundary search at its target (a few rounds at most).
    for _ in range(_BOUNDARY_ROUNDS):
        try:
            best = _boundary_search(ker, cnt, r0, step0)
        except _Fail as exc:
            if exc.status != "domain":
                raise
            # f is infinite on that part of the boundary (I - S~ singular there, e.g. an
            # isotropic S = I with m < n): the optimum is interior; plain damped Newton
            t1, t2 = inner if inner is not None else _natural_point(ker)
            t1, t2, f, g1, g2, _ = _newton_2d(ker, t1, t2, cnt)
            return t1, t2, 0.0, f, g1, g2, False
        t1, t2, alpha, f, g1, g2, _ = best
        nu = (alpha * g1 + (1.0 - alpha) * g2) / (alpha * alpha + (1.0 - alpha) ** 2)
        if nu >= 0.0:
            return t1, t2, nu, f, g1, g2, True
        # the optimum is not here: Newton from a point moved inside C
        s = math.exp(0.25)
        t1, t2, f, g1, g2, r0 = _newton_2d(ker, t1 * s, t2 * s, cnt,
                                           stop_at_boundary=_BLOCKED_RESTART)
        if r0 is None:
            return t1, t2, 0.0, f, g1, g2, False
        inner = (t1, t2)
        step0 = 0.25
    raise _Fail("boundary_rounds", cnt.n)


def _natural_point(ker):
    """Twice the trace-majorised "natural" point (lambda_max(S) <= 1/2 there)."""
    s1, s2 = math.sqrt(ker.tr1), math.sqrt(ker.tr2)
    return 2.0 * s1 * (s1 + s2), 2.0 * s2 * (s1 + s2)


#: Boundary searches allowed in one solve (see ``_solve_2d``).
_BOUNDARY_ROUNDS = 4
#: Full Newton steps in a row blocked by the boundary after which an interior run goes
#: back to the boundary search (a full step far from the optimum may leave C once or
#: twice; creeping along C for this many steps means the optimum is on it).
_BLOCKED_RESTART = 6


def _boundary_search(ker, cnt, r0, step0):
    """A zero of dphi/dr on the boundary curve near r0 (bracketed from r0 with first step
    ``step0``, then safeguarded false position); the boundary point with the smallest
    |dphi/dr| found, as returned by ``_boundary_point``."""
    cnt.tick()
    P0 = _boundary_point(ker, r0)
    best = P0
    # bracket the zero of dphi/dr: it is < 0 as r -> -inf and > 0 as r -> +inf
    if P0[6] < 0.0:
        lo, Plo = r0, P0
        step = step0
        while True:
            cnt.tick()
            hi = r0 + step
            Phi = _boundary_point(ker, hi)
            if Phi[6] >= 0.0:
                break
            lo, Plo = hi, Phi
            step *= 2.0
    else:
        hi, Phi = r0, P0
        step = step0
        while True:
            cnt.tick()
            lo = r0 - step
            Plo = _boundary_point(ker, lo)
            if Plo[6] <= 0.0:
                break
            hi, Phi = lo, Plo
            step *= 2.0
    dlo, dhi = Plo[6], Phi[6]
    best = Plo if abs(dlo) < abs(dhi) else Phi
    side = 0
    while hi - lo > 1e-13 * max(1.0, abs(lo), abs(hi)):
        if abs(best[6]) <= 1e-15 * abs(best[3]):
            break
        cnt.tick()
        if dhi != dlo:
            r = (lo * dhi - hi * dlo) / (dhi - dlo)
        else:
            r = 0.5 * (lo + hi)
        if not lo < r < hi:
            r = 0.5 * (lo + hi)
        P = _boundary_point(ker, r)
        if abs(P[6]) < abs(best[6]):
            best = P
        if P[6] < 0.0:
            lo, dlo = r, P[6]
            if side == -1:
                dhi *= 0.5
            side = -1
        elif P[6] > 0.0:
            hi, dhi = r, P[6]
            if side == 1:
                dlo *= 0.5
            side = 1
        else:
            break
    return best


def _solve_1d(ker, cnt):
    """One block present (the other has tau = 0). Returns (t1, t2, nu, f, g1, g2, active)."""
    first = ker.p1
    lam0, _ = ker.lmax(1.0, 1.0)
    tb = lam0  # boundary: tau = lambda_max of the block

    def pack(t):
        return (t, 0.0) if first else (0.0, t)

    def gh(t):
        f, g1, g2, h11, _, h22 = ker.hess(*pack(t))
        return (f, g1, h11) if first else (f, g2, h22)

    cnt.tick()
    f, g, h = gh(tb)
    if g >= 0.0:
        t1, t2 = pack(tb)
        return t1, t2, g, f, (g if first else 0.0), (0.0 if first else g), True
    lo, th = math.log(tb), math.log(tb)
    hi = math.inf
    while True:
        cnt.tick()
        step = -g / h if h > 0.0 else 1.0
        new = th + step
        if not (lo < new < hi):
            new = 0.5 * (lo + hi) if hi < math.inf else th + max(1.0, 2.0 * abs(step))
        f, g, h = gh(math.exp(new))
        if g < 0.0:
            lo = new
        else:
            hi = new
        done = abs(new - th) <= 1e-13 * max(1.0, abs(new)) or abs(g) <= 1e-15 * abs(f)
        th = new
        if done:
            break
    t1, t2 = pack(math.exp(th))
    return t1, t2, 0.0, f, (g if first else 0.0), (0.0 if first else g), False


def _core(ker, tol: float, max_iter: int, warm=None):
    """(t1, t2, lam, gap, iterations, status, active, feas) for a kernel."""
    cnt = _Counter(max_iter)
    if not ker.p1 and not ker.p2:
        if max_iter < 1:
            return 0.0, 0.0, math.nan, math.inf, 0, "max_iter", False, 0.0
        return 0.0, 0.0, 0.0, 0.0, 0, "optimal", False, 0.0
    try:
        if ker.p1 and ker.p2:
            t1, t2, nu, f, g1, g2, active = _solve_2d(ker, cnt, warm)
        else:
            t1, t2, nu, f, g1, g2, active = _solve_1d(ker, cnt)
        lam, alpha = ker.lmax(t1 if ker.p1 else 1.0, t2 if ker.p2 else 1.0)
    except _Fail as exc:
        return math.nan, math.nan, math.nan, math.inf, cnt.n, exc.status, False, math.nan
    except (ArithmeticError, ValueError, np.linalg.LinAlgError) as exc:
        return math.nan, math.nan, math.nan, math.inf, cnt.n, f"error: {exc}", False, math.nan
    gap = _certify(ker, t1, t2, nu, f, g1, g2, lam, alpha)
    if not (math.isfinite(f) and math.isfinite(gap)):
        status = "not finite"
    elif lam > 1.0 + FEAS_TOL:
        status = "infeasible"
    elif gap > tol * abs(f) or gap < -1e-12 * abs(f):
        status = "inaccurate"
    else:
        status = "optimal"
    return t1, t2, f, max(gap, 0.0), cnt.n, status, active, lam


def solve_theorem1_fast(
    data: Theorem1Data, *, tol: float = DEFAULT_TOL, max_iter: int = DEFAULT_MAX_ITER,
    _warm: tuple[bool, float, float] | None = None,
) -> FastSolution:
    """Solve Theorem 1 for any (n, m) from its square-root data (2n form, numpy).

    Never raises for numerical trouble: the status says "optimal" only when the answer is
    primal feasible and its certified relative gap is <= tol.
    """
    ker = _KernelN(data)
    t1, t2, lam, gap, its, status, active, feas = _core(ker, tol, max_iter, _warm)
    if status == "optimal":
        z = ker.z(t1, t2) if (ker.p1 or ker.p2) else np.zeros(data.m)
    else:
        z = np.full(data.m, np.nan)
    u = data.control_from_z(z)
    return FastSolution(lam=lam, tau=np.array([t1, t2]), z=z, u=u,
                        bound=data.bound_from_lambda(lam), status=status, iterations=its,
                        gap=gap, active=active, feas=feas)


def solve_step_fast(
    step: ControlStep,
    *,
    tol: float = DEFAULT_TOL,
    max_iter: int = DEFAULT_MAX_ITER,
    warm: FastSolution | None = None,
) -> FastSolution:
    """Solve Theorem 1 at a control step (any n, m): the whitened form, one compiled call.
    ``warm``: a previous solution to start from (only a starting point; the answer is
    certified the same way). ShapeError naming the field of ``step`` that does not fit."""
    check_step(step)
    hint = None
    if warm is not None and warm.status == "optimal":
        w1, w2 = warm.tau.tolist()
        if w1 > 0.0 and w2 > 0.0:
            hint = (warm.active, w1, w2)
    return _solve_whitened(step, float(tol), int(max_iter), hint)


def _solve_whitened(step: ControlStep, tol: float, max_iter: int, warm=None) -> FastSolution:
    """Any (n, m) in the whitened form: compiled kernel, (A, B, Q, R, W)-only work cached
    per run; the plain-LAPACK kernel where the compiled whitening finds Bt or Qr not
    numerically definite (it then reports the input error)."""
    out = _solve_compiled(step, _new_state(tol, max_iter, warm))
    if out is None:
        return _solve_lapack(step, tol, max_iter, warm)
    return _solution(out)


def _solve_lapack(step: ControlStep, tol: float, max_iter: int, warm=None) -> FastSolution:
    """Any (n, m) in the whitened form with the plain-LAPACK reference kernel."""
    wd = _whitened(step.A, step.B, step.Q, step.R, step.W)
    ker = _KernelW(wd, step.P, step.xhat)
    t1, t2, lam, gap, its, status, active, feas = _core(ker, tol, max_iter, warm)
    ah = wd.Lt @ step.xhat
    if status == "optimal":
        u, z, const = ker.control(ah, t1, t2)
    else:
        b = wd.U.T @ ah
        const = float(ah @ ah - b @ (wd.UtBt @ ah))
        z = np.full(step.B.shape[1], np.nan)
        u = -(wd.UtBt @ ah) + wd.Bt_isqrt @ z
    return FastSolution(lam=lam, tau=np.array([t1, t2]), z=z, u=u, bound=lam + const,
                        status=status, iterations=its, gap=gap, active=active, feas=feas)


class FastRobustController(Controller):
    """The robust controller with the certified fast solve of Theorem 1.

    One compiled call per step (docs/method.md); it falls back to CVXPY when the fast answer
    fails its own check (``fallback=True`` on the result) or raises SolverError.

    Parameters
    ----------
    solver : str, optional
        The CVXPY solver of the fallback: ``"clarabel"`` (default) or another name of
        ``robq_sim.solvers.SOLVERS``.
    fallback : bool, optional
        Fall back to CVXPY when the fast solve is not certified (default True); False raises
        SolverError instead.
    tol : float, optional
        The certified relative gap required for "optimal": (f(tau) - lower bound) <= tol
        f(tau) (default 1e-9).
    max_iter : int, optional
        The cap on the iterations: function evaluations of the boundary search plus Newton
        steps (default 200).

    Raises
    ------
    InputError
        When ``solver`` is unknown or ``tol`` is not positive.
    """

    name = "robust"
    backend = "fast"

    def __init__(
        self,
        solver: str = "clarabel",
        fallback: bool = True,
        *,
        tol: float = DEFAULT_TOL,
        max_iter: int = DEFAULT_MAX_ITER,
    ) -> None:
        if solver.lower() not in _SOLVERS:
            raise InputError(f"solver: expected one of {sorted(_SOLVERS)}, found {solver!r}")
        if not tol > 0.0:
            raise InputError(f"tol: expected a positive number, found {tol!r}")
        self.solver = solver
        self.fallback = fallback
        self.tol = float(tol)
        self.max_iter = int(max_iter)
        self._problems: dict[tuple[int, int, str], CvxpyTheorem1] = {}
        #: How many steps fell back to the oracle since construction / reset.
        self.fallbacks = 0
        #: The compiled call's state (``_new_state``): the warm start, the previous step's
        #: certified (active, tau1, tau2) when both tau are positive (the compiled call
        #: updates it; cleared by reset and by a failed step), and the settings.
        self._state = _new_state(self.tol, self.max_iter)
        #: ``_control_bound``'s memo: (W bytes, compiled pack, m, (n,), (n, n), model).
        self._memo: tuple[bytes, Array | None, int, tuple[int], tuple[int, int], object] | None = None

    def reset(self) -> None:
        self.fallbacks = 0
        self._state[0] = 0.0
        self._memo = None

    def _bound_path(self) -> Callable[..., ControlResult] | None:
        """The runner's way to :meth:`control` (``_control_bound``), or None for a subclass,
        a class or an instance whose ``control`` is another one."""
        plain = type(self).control is _PLAIN_CONTROL and "control" not in self.__dict__
        return self._control_bound if plain else None

    def control(self, step: ControlStep) -> ControlResult:
        """The control for step k by the certified fast solve, or by CVXPY when it is not certified.

        Parameters
        ----------
        step : ControlStep
            The estimate, the model and the bounds at step k.

        Returns
        -------
        ControlResult
            u, lambda and the bound; ``fallback=True`` and backend ``"fast->cvxpy/SOLVER"`` when
            CVXPY answered.

        Raises
        ------
        SolverError
            When the fast solve is not certified and ``fallback`` is False, or CVXPY fails too.
        ShapeError
            Naming the first field of ``step`` whose shape does not fit.
        """
        self.check(step)
        t0 = time.perf_counter()
        try:
            out = _solve_compiled(step, self._state)
        except (ArithmeticError, ValueError, np.linalg.LinAlgError) as exc:
            return self._fall_back(step, t0, f"{type(exc).__name__}: {exc}")
        return self._finish(step, out, t0)

    def _control_bound(self, k: int, xhat: Array, P: Array, W: Array, model: object,
                       step_of: Callable[[int], ControlStep]) -> ControlResult:
        """:meth:`control` of ``step_of(k)`` for a caller whose model arrays (A, B, Q, R)
        are fixed objects for the run (the runner's loops; ``model``, compared by
        identity, is what holds them): the same numbers, with the step built and checked
        only when W(k) is new (by value) or a step leaves the compiled path.

        ``xhat``, ``P`` and ``W`` are ``step_of(k)``'s; xhat and P come from the loop's
        filter and their shapes are compared every call, W by its bytes."""
        memo = self._memo_for(k, W, model, step_of)
        pack = memo[1]
        if pack is None or xhat.shape != memo[3] or P.shape != memo[4]:
            return self.control(step_of(k))  # the plain-LAPACK path, or a misfit to name
        t0 = time.perf_counter()
        m = memo[2]
        out = np.empty(9 + 2 * m)
        try:
            try:
                _NB.control_step(pack, P, xhat, self._state, out)  # type: ignore[union-attr]
            except TypeError:  # not C-contiguous float64, the one signature it is compiled for
                f64 = np.ascontiguousarray
                _NB.control_step(pack, f64(P, np.float64), f64(xhat, np.float64),  # type: ignore[union-attr]
                                 self._state, out)
        except (ArithmeticError, ValueError, np.linalg.LinAlgError) as exc:
            return self._fall_back(step_of(k), t0, f"{type(exc).__name__}: {exc}")
        vals = out.tolist()
        if vals[5] == 0.0 and all(map(math.isfinite, vals[9:9 + m])):
            # certified, u finite: the ControlResult that control() builds, without its
            # re-validation of u (just done on the same numbers)
            return tuple.__new__(ControlResult, (  # type: ignore[return-value]
                out[9:9 + m], vals[2], out[0:2], out[9 + m:], vals[8], "optimal",
                (time.perf_counter() - t0) * 1e3, "fast", False))
        return self._finish(step_of(k), out, t0)

    def _memo_for(self, k: int, W: Array, model: object, step_of: Callable[[int], ControlStep]
                  ) -> tuple[bytes, Array | None, int, tuple[int], tuple[int, int], object]:
        """``_control_bound``'s memo for W(k) (compared by its bytes) and ``model`` (by
        identity): kept when both are those of the last call, else made anew from
        ``step_of(k)``, which is checked (ShapeError, ... naming what does not fit) and
        whose compiled pack is looked up (None: the plain-LAPACK path)."""
        wb = W.tobytes()
        memo = self._memo
        if memo is None or memo[0] != wb or memo[5] is not model:
            step = step_of(k)
            self.check(step)
            pack = None
            if _NB is not None or kernel_path() == "compiled":
                try:
                    pack = _compiled(step.A, step.B, step.Q, step.R, step.W)
                except (ArithmeticError, ValueError, np.linalg.LinAlgError):
                    pack = None  # control() meets the same error and falls back
            memo = self._memo = (wb, pack, step.m, (step.n,), (step.n, step.n), model)
        return memo

    def _share_state(self, row: Array) -> None:
        """Hold the compiled call's state in ``row`` (a C-contiguous float64 row of a bank's
        state array, :class:`robq_sim.loops.LoopBank`), its values copied there first: the
        bank's one call and this controller's own paths read and update the same numbers."""
        row[:] = self._state
        self._state = row

    def _finish(self, step: ControlStep, out: Array | None, t0: float) -> ControlResult:
        """The result of the compiled call's output ``out`` (None: the plain-LAPACK path
        answers), or of the fallback when the answer is not certified."""
        why = ""
        try:
            if out is not None:
                _, _, lam, gap, _, code, _, _, bound = out[:9].tolist()
                if code == 0.0:  # certified: the result straight from the output array
                    m = (out.size - 9) // 2
                    return ControlResult(
                        out[9:9 + m], lam, out[0:2], out[9 + m:], bound, "optimal",
                        (time.perf_counter() - t0) * 1e3, "fast")
                why = f"status {STATUS_NAMES[int(code)]!r}, certified gap {gap:.3g}, lambda {lam:.6g}"
            else:
                st = self._state
                warm = (st[1] != 0.0, st[2], st[3]) if st[0] != 0.0 else None
                sol = _solve_lapack(step, self.tol, self.max_iter, warm)
                if sol.status == "optimal":
                    t1, t2 = sol.tau.tolist()
                    if t1 > 0.0 and t2 > 0.0:
                        st[:4] = (1.0, float(sol.active), t1, t2)
                    else:
                        st[0] = 0.0
                    return ControlResult(
                        u=sol.u, lam=sol.lam, tau=sol.tau, z=sol.z, bound=sol.bound,
                        status="optimal", solve_ms=(time.perf_counter() - t0) * 1e3,
                        backend="fast")
                why = f"status {sol.status!r}, certified gap {sol.gap:.3g}, lambda {sol.lam:.6g}"
        except (ArithmeticError, ValueError, np.linalg.LinAlgError) as exc:
            why = f"{type(exc).__name__}: {exc}"
        return self._fall_back(step, t0, why)

    def _fall_back(self, step: ControlStep, t0: float, why: str) -> ControlResult:
        """CVXPY's answer for ``step`` (the fast one was not certified: ``why``), or
        SolverError without the fallback."""
        self._state[0] = 0.0
        if not self.fallback:
            raise SolverError(
                f"fast Theorem-1 solve at k={step.k}: expected a certified optimum "
                f"(relative gap <= {self.tol:g}), found {why}; fallback disabled",
                status=why,
            )
        self.fallbacks += 1
        from robq_sim.control.sdp_cvxpy import solve_step_cvxpy

        cv = solve_step_cvxpy(step.xhat, step.P, step.W, step.A, step.B, step.Q, step.R,
                              self.solver, _cache=self._problems)
        return ControlResult(
            u=cv.u, lam=cv.lam, tau=cv.tau, z=cv.z, bound=cv.bound,
            status=cv.status, solve_ms=(time.perf_counter() - t0) * 1e3,
            backend=f"fast->cvxpy/{self.solver.lower()}" + ("" if cv.basis == "plain" else "/balanced"),
            fallback=True,
        )


#: FastRobustController.control as defined here: ``_bound_path`` is only for it (a subclass
#: or a wrapper with a control of its own is called as such)
_PLAIN_CONTROL = FastRobustController.control
