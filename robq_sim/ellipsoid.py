"""The ellipsoid value E(c, S) = {z : (z - c)^T S^+ (z - c) <= 1, z - c in range(S)} and its calculus.

S may be singular (a degenerate, flat ellipsoid). Operations: membership, support
function, seeded sampling (inside, on the boundary, truncated Gaussian), affine map,
the outer Minkowski sum with the minimum-volume or minimum-trace parameter, and the
fusion with a measurement set {x : (y - Cx)^T V^-1 (y - Cx) <= 1}.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import brentq

from robq_sim.checks import as_matrix, as_psd, as_vector, psd_tolerance
from robq_sim.errors import InputError
from robq_sim.linalg import sqrt_factor, sym

__all__ = [
    "Ellipsoid",
    "FusionResult",
    "fuse_measurement",
    "minkowski_parameter",
    "outer_minkowski_sum",
    "sample_ball",
]

Array = NDArray[np.float64]
#: Largest q * sigma_max the fusion uses (see fuse_measurement).
Q_CAP = 1e10
SampleKind = Literal["uniform", "boundary", "truncated-gaussian"]


def sample_ball(rng: np.random.Generator, n: int, count: int, kind: SampleKind = "uniform") -> Array:
    """``count`` seeded points (count, n) of the unit ball: uniform inside, uniform on the
    sphere, or a Gaussian N(0, I/9) truncated to the ball (resampled until inside)."""
    if kind == "truncated-gaussian":
        out = np.empty((count, n))
        filled = 0
        while filled < count:
            cand = rng.standard_normal((max(count - filled, 1) * 2, n)) / 3.0
            cand = cand[np.sum(cand * cand, axis=1) <= 1.0]
            take = min(len(cand), count - filled)
            out[filled : filled + take] = cand[:take]
            filled += take
        return out
    d = rng.standard_normal((count, n))
    norms = np.linalg.norm(d, axis=1, keepdims=True)
    norms[norms == 0.0] = 1.0
    d = d / norms
    if kind == "boundary":
        return d
    if kind == "uniform":
        return d * rng.random((count, 1)) ** (1.0 / n)
    raise InputError(
        f"kind: expected 'uniform', 'boundary' or 'truncated-gaussian', found {kind!r}"
    )


@dataclass(frozen=True)
class Ellipsoid:
    """E(c, S): centre c (n,), shape S (n, n) symmetric PSD (singular allowed)."""

    center: Array
    shape: Array

    def __post_init__(self) -> None:
        c = as_vector("center", self.center)
        S = as_psd("shape", self.shape, c.shape[0])
        object.__setattr__(self, "center", c)
        object.__setattr__(self, "shape", S)

    @classmethod
    def trusted(cls, center: Array, shape: Array) -> Ellipsoid:
        """Build without validation: for results that are symmetric PSD by construction."""
        obj = object.__new__(cls)
        object.__setattr__(obj, "center", center)
        object.__setattr__(obj, "shape", shape)
        return obj

    @property
    def n(self) -> int:
        return int(self.center.shape[0])

    def factor(self) -> Array:
        """L (n, n) with L L^T = S: E = {c + L s : |s| <= 1}."""
        return sqrt_factor(self.shape)

    def contains(self, points: Array, rtol: float = 1e-9) -> bool | NDArray[np.bool_]:
        """Membership of one point (n,) or many (count, n); a relative slack ``rtol``
        absorbs round-off (points within (1 + rtol) of the boundary count as inside,
        and a component outside range(S) must be below rtol * scale)."""
        pts = np.atleast_2d(np.asarray(points, dtype=float))
        d = pts - self.center
        w, U = np.linalg.eigh(self.shape)
        tol = psd_tolerance(self.shape, 1e-12) + 1e-300
        coords = d @ U  # (count, n)
        pos = w > tol
        val = np.sum(coords[:, pos] ** 2 / w[pos], axis=1)
        scale = math.sqrt(max(float(np.max(w)), 0.0)) if w.size else 0.0
        off = np.sqrt(np.sum(coords[:, ~pos] ** 2, axis=1))
        inside = (val <= 1.0 + rtol) & (off <= rtol * max(scale, 1e-300) + 1e-12 * scale)
        if np.ndim(points) == 1:
            return bool(inside[0])
        return inside

    def mahalanobis_sq(self, point: Array) -> float:
        """(z - c)^T S^+ (z - c) for one point (inf if z - c leaves range(S))."""
        d = as_vector("point", point, self.n) - self.center
        w, U = np.linalg.eigh(self.shape)
        tol = psd_tolerance(self.shape, 1e-12)
        coords = U.T @ d
        pos = w > tol
        if np.any(np.abs(coords[~pos]) > 1e-9 * max(1.0, float(np.linalg.norm(d)))):
            return math.inf
        return float(np.sum(coords[pos] ** 2 / w[pos]))

    def support(self, direction: Array) -> float:
        """h(d) = max_{z in E} d^T z = d^T c + sqrt(d^T S d)."""
        d = as_vector("direction", direction, self.n)
        return float(d @ self.center + math.sqrt(max(float(d @ self.shape @ d), 0.0)))

    def sample(self, rng: np.random.Generator, count: int, kind: SampleKind = "uniform") -> Array:
        """``count`` seeded points (count, n) of E (see :func:`sample_ball`)."""
        s = sample_ball(rng, self.n, count, kind)
        return self.center + s @ self.factor().T

    def affine(self, M: Array, t: Array | None = None) -> Ellipsoid:
        """The image {M z + t : z in E} = E(M c + t, M S M^T); M (k, n), t (k,)."""
        M = as_matrix("M", M, (None, self.n))
        c = M @ self.center
        if t is not None:
            c = c + as_vector("t", t, M.shape[0])
        return Ellipsoid(c, sym(M @ self.shape @ M.T))

    def volume_log(self) -> float:
        """log det S (-inf when singular); the volume is proportional to sqrt(det S)."""
        sign, logdet = np.linalg.slogdet(self.shape)
        return float(logdet) if sign > 0 else -math.inf

    def __add__(self, other: Ellipsoid) -> Ellipsoid:
        """The minimum-volume outer ellipsoid of the Minkowski sum (same as outer_minkowski_sum)."""
        return outer_minkowski_sum(self, other)


def minkowski_parameter(X: Array, Y: Array, criterion: str = "volume") -> float:
    """The parameter p > 0 of the outer sum (1 + 1/p) X + (1 + p) Y of E(0, X) + E(0, Y).

    ``criterion="volume"`` solves sum_i 1/(g_i + p) = n / (p (p + 1)), g_i = eig(X Y^-1),
    by a bracketed root (the root lies in [sqrt(min g), sqrt(max g)]);
    ``"trace"`` gives p = sqrt(tr X / tr Y). Returns inf when Y = 0 (the sum is X) and
    0 when X = 0 (the sum is Y). When Y is singular but not zero, the log-volume is
    minimised over p through the generalised eigenvalues of (Y, X) if X is definite;
    if both are singular so that every sum is flat, the trace criterion is used.
    """
    n = X.shape[0]
    tX, tY = float(np.trace(X)), float(np.trace(Y))
    if tY <= psd_tolerance(Y, 1e-14) or tY == 0.0:
        return math.inf
    if tX <= psd_tolerance(X, 1e-14) or tX == 0.0:
        return 0.0
    if criterion == "trace":
        return math.sqrt(tX / tY)
    if criterion != "volume":
        raise InputError(f"criterion: expected 'volume' or 'trace', found {criterion!r}")
    wY = np.linalg.eigvalsh(Y)
    if wY[0] > 1e-12 * wY[-1]:
        Linv = np.linalg.inv(np.linalg.cholesky(Y))
        g = np.linalg.eigvalsh(sym(Linv @ X @ Linv.T))
        g = np.clip(g, 0.0, None)
        if g[-1] <= 0.0:
            return 0.0

        return _volume_root(g.tolist(), n)
    wX = np.linalg.eigvalsh(X)
    if wX[0] > 1e-12 * wX[-1]:
        # Y singular, X definite: log det = log det X + sum log((1 + 1/p) + (1 + p) h_i),
        # h = eig(Y X^-1) >= 0 with some zeros. d/dp = sum (h_i - 1/p^2) / ((1+1/p) + (1+p) h_i).
        Linv = np.linalg.inv(np.linalg.cholesky(X))
        h = np.clip(np.linalg.eigvalsh(sym(Linv @ Y @ Linv.T)), 0.0, None)

        def df(p: float) -> float:
            return float(np.sum((h - 1.0 / p**2) / ((1.0 + 1.0 / p) + (1.0 + p) * h)))

        lo, hi = 1e-8, 1.0
        while df(hi) < 0.0 and hi < 1e16:
            hi *= 4.0
        while df(lo) > 0.0 and lo > 1e-300:
            lo /= 4.0
        if df(hi) < 0.0:
            return hi
        return float(brentq(df, lo, hi, xtol=1e-14 * hi, rtol=1e-14))
    return math.sqrt(tX / tY)


def _volume_root(g: list[float], n: int) -> float:
    """The positive root of f(p) = p (p + 1) sum 1/(g_i + p) - n, g_i >= 0 not all 0.

    f < 0 below sqrt(min g) and f > 0 above sqrt(max g), and f is increasing there, so
    a Newton iteration safeguarded by bisection inside that bracket converges."""
    gmax = max(g)
    lo, hi = math.sqrt(max(min(g), 0.0)), math.sqrt(gmax)
    if hi - lo <= 1e-15 * hi:
        return hi
    if lo == 0.0:
        lo = 0.0
    p = 0.5 * (lo + hi)
    for _ in range(100):
        s1 = 0.0
        s2 = 0.0
        for gi in g:
            r = 1.0 / (gi + p)
            s1 += r
            s2 += r * r
        f = p * (p + 1.0) * s1 - n
        if f > 0.0:
            hi = p
        else:
            lo = p
        df = (2.0 * p + 1.0) * s1 - p * (p + 1.0) * s2
        step = f / df if df > 0.0 else math.inf
        p_new = p - step
        if not (lo < p_new < hi):
            p_new = 0.5 * (lo + hi)
        if abs(p_new - p) <= 1e-15 * p_new or hi - lo <= 1e-15 * hi:
            return p_new
        p = p_new
    return p


def outer_minkowski_sum(e1: Ellipsoid, e2: Ellipsoid, criterion: str = "volume") -> Ellipsoid:
    """An outer ellipsoid of E1 + E2: E(c1 + c2, (1 + 1/p) S1 + (1 + p) S2)."""
    if e1.n != e2.n:
        raise InputError(f"e2: expected dimension {e1.n}, found {e2.n}")
    p = minkowski_parameter(e1.shape, e2.shape, criterion)
    return Ellipsoid.trusted(e1.center + e2.center, _sum_shape(e1.shape, e2.shape, p))


def _sum_shape(X: Array, Y: Array, p: float) -> Array:
    if math.isinf(p):
        return X.copy()
    if p == 0.0:
        return Y.copy()
    return sym((1.0 + 1.0 / p) * X + (1.0 + p) * Y)


@dataclass(frozen=True)
class FusionResult:
    """The fused ellipsoid and its parameters: q >= 0 the weight on the measurement
    (0 = the measurement was not used), beta = beta(q), beta_min = min over q > 0 of
    beta(q) (<= 0 means the measurement set misses the prior ellipsoid)."""

    ellipsoid: Ellipsoid
    q: float
    beta: float
    beta_min: float


def _beta_parts(P: Array, C: Array, V: Array, delta: Array) -> tuple[Array, Array]:
    """sigma (r,), e (r,): with V^{-1/2} C P C^T V^{-1/2} = U diag(sigma) U^T and
    e = U^T V^{-1/2} delta, beta(q) = 1 + q - sum e_i^2 q / (1 + q sigma_i)."""
    wV, UV = np.linalg.eigh(V)
    Vis = (UV / np.sqrt(wV)) @ UV.T
    M = sym(Vis @ C @ P @ C.T @ Vis)
    sigma, U = np.linalg.eigh(M)
    sigma = np.clip(sigma, 0.0, None)
    e = U.T @ (Vis @ delta)
    return sigma, e


def fuse_measurement(
    prior: Ellipsoid,
    C: Array,
    V: Array,
    y: Array,
    criterion: str = "volume",
    *,
    check: bool = True,
    closed_form: bool = True,
) -> FusionResult:
    """Fuse E(xhat, P) with {x : (y - C x)^T V^-1 (y - C x) <= 1} (V definite).

    For q > 0: S = C P C^T + V/q, K = P C^T S^-1, xhat+ = xhat + K delta,
    beta = 1 + q - delta^T S^-1 delta, P+ = beta (P - K S K^T); q minimises
    log det P+ (``criterion="volume"``: n log beta - sum log(1 + q sigma_i)) or
    tr P+ (``"trace"``) over the range where beta > 0. A scalar measurement uses the
    closed form of :func:`_fuse_scalar` unless ``closed_form=False``. beta(q) is convex in q with
    beta(0) = 1, so the admissible range is an interval and its emptiness is exact.
    """
    n = prior.n
    if check:
        C = as_matrix("C", C, (None, n))
        V = as_psd("V", V, C.shape[0], definite=True)
        y = as_vector("y", y, C.shape[0])
    P, xh = prior.shape, prior.center
    delta = y - C @ xh
    if closed_form and C.shape[0] == 1 and criterion == "volume":
        return _fuse_scalar(prior, C, float(V[0, 0]), float(delta[0]))
    sigma, e = _beta_parts(P, C, V, delta)
    e2 = e * e

    def beta(q: float) -> float:
        return 1.0 + q - float(np.sum(e2 * q / (1.0 + q * sigma)))

    def dbeta(q: float) -> float:
        return 1.0 - float(np.sum(e2 / (1.0 + q * sigma) ** 2))

    # Minimum of the convex beta(q): q = 0 if beta'(0) >= 0, else the root of beta'.
    if dbeta(0.0) >= 0.0:
        q_bmin, beta_min = 0.0, 1.0
    else:
        hi = 1.0
        while dbeta(hi) < 0.0 and hi < 1e300:
            hi *= 4.0
        if dbeta(hi) < 0.0:  # beta decreases forever: sigma_i = 0 with e_i^2 > 1
            q_bmin, beta_min = math.inf, -math.inf
        else:
            q_bmin = float(brentq(dbeta, 0.0, hi, xtol=1e-15 * hi, rtol=1e-15))
            beta_min = beta(q_bmin)
    if beta_min <= 0.0:
        return FusionResult(prior, math.nan, math.nan, beta_min)

    if criterion == "volume":
        # d/dq [n log beta - sum log(1 + q sigma)] = n beta'/beta - sum sigma / (1 + q sigma)
        def dphi(q: float) -> float:
            return n * dbeta(q) / beta(q) - float(np.sum(sigma / (1.0 + q * sigma)))
    elif criterion == "trace":
        def dphi(q: float) -> float:
            h = 1e-7 * max(q, 1e-7)
            return (_fused_trace(P, C, V, delta, q + h, beta) - _fused_trace(
                P, C, V, delta, max(q - h, 0.0), beta)) / (q + h - max(q - h, 0.0))
    else:
        raise InputError(f"criterion: expected 'volume' or 'trace', found {criterion!r}")

    # q * sigma_max above Q_CAP: V/q is below 1e-10 of C P C' in every measured
    # direction, the volume has converged (when C has full column rank the log-volume
    # decreases to a finite limit as q -> inf) and larger q only loses precision.
    q_cap = Q_CAP / max(float(sigma[-1]) if sigma.size else 0.0, 1e-300)
    if dphi(0.0) >= 0.0:
        q = 0.0
    else:
        hi = min(1.0, q_cap)
        # beta > 0 on all of q > 0 here (beta_min > 0), so the search is unconstrained.
        while dphi(hi) < 0.0 and hi < q_cap:
            hi = min(4.0 * hi, q_cap)
        q = hi if dphi(hi) < 0.0 else float(brentq(dphi, 0.0, hi, xtol=1e-14 * hi, rtol=1e-14))
    if q == 0.0:
        return FusionResult(prior, 0.0, 1.0, beta_min)
    S = C @ P @ C.T + V / q
    K = np.linalg.solve(S, C @ P).T  # P C^T S^-1 (S symmetric)
    b = 1.0 + q - float(delta @ np.linalg.solve(S, delta))
    IKC = np.eye(n) - K @ C
    # Joseph form: PSD by construction, equal to P - K S K^T in exact arithmetic.
    Pn = b * sym(IKC @ P @ IKC.T + K @ (V / q) @ K.T)
    return FusionResult(Ellipsoid.trusted(xh + K @ delta, Pn), q, b, beta_min)


def _fuse_scalar(prior: Ellipsoid, C: Array, V: float, delta: float, small: bool = True) -> FusionResult:
    """Closed form of the minimum-volume fusion for one scalar measurement (p = 1).

    With sigma = c P c'/V and e^2 = delta^2/V: beta(q) = 1 + q - e^2 q/(1 + q sigma),
    min beta = 1 - (|e| - 1)^2/sigma when |e| > 1 (at 1 + q sigma = |e|), else 1 at q = 0.
    The log-volume derivative has the sign of h(t) = (n-1) t^2 + (1 - sigma + e^2) t
    - (n+1) e^2 in t = 1 + q sigma: one positive root t*, so q = (t* - 1)/sigma if t* > 1.
    ``small``: n = 2 in scalar arithmetic (:func:`_fuse_scalar_2`; the same formulas).
    """
    n = prior.n
    P, xh = prior.shape, prior.center
    if n == 2 and small:
        return _fuse_scalar_2(prior, C, V, delta)
    c = C[0]
    Pc = P @ c
    cPc = float(c @ Pc)
    sigma = max(cPc / V, 0.0)
    beta_min, q = _scalar_q(n, sigma, delta * delta / V)
    if math.isnan(q):
        return FusionResult(prior, math.nan, math.nan, beta_min)
    if q == 0.0:
        return FusionResult(prior, 0.0, 1.0, beta_min)
    S = cPc + V / q
    K = Pc / S
    beta = 1.0 + q - delta * delta / S
    # Joseph form, as a product: PSD by construction and accurate when q sigma is large
    # (the rank-one form P - Pc Pc'/S loses ~log10(q sigma) digits to cancellation).
    M = np.eye(n) - np.outer(K, c)
    Pn = M @ P @ M.T + (V / q) * np.outer(K, K)
    Pn = beta * 0.5 * (Pn + Pn.T)
    return FusionResult(Ellipsoid.trusted(xh + K * delta, Pn), q, beta, beta_min)


def _scalar_q(n: int, sigma: float, e2: float) -> tuple[float, float]:
    """(beta_min, q) of the scalar-measurement fusion (see _fuse_scalar); q = nan when the
    measurement is inconsistent (beta_min <= 0), 0 when it does not shrink the volume."""
    ae = math.sqrt(e2)
    if ae <= 1.0:
        beta_min = 1.0
    elif sigma <= 0.0:
        beta_min = -math.inf
    else:
        beta_min = 1.0 - (ae - 1.0) ** 2 / sigma
    if beta_min <= 0.0:
        return beta_min, math.nan
    if sigma <= 0.0:
        return beta_min, 0.0
    bq = 1.0 - sigma + e2
    if n >= 2:
        a2 = n - 1.0
        t = (-bq + math.sqrt(bq * bq + 4.0 * a2 * (n + 1.0) * e2)) / (2.0 * a2)
        q = (t - 1.0) / sigma
    else:
        q = (2.0 * e2 / bq - 1.0) / sigma if bq > 0.0 else math.inf
    q = min(q, Q_CAP / sigma)
    return beta_min, (q if q > 0.0 else 0.0)


def _fuse_scalar_2(prior: Ellipsoid, C: Array, V: float, delta: float) -> FusionResult:
    """_fuse_scalar for n = 2 in scalar arithmetic (same formulas, Joseph product form)."""
    P, xh = prior.shape, prior.center
    c0, c1 = float(C[0, 0]), float(C[0, 1])
    p00, p01, p11 = float(P[0, 0]), float(0.5 * (P[0, 1] + P[1, 0])), float(P[1, 1])
    pc0 = p00 * c0 + p01 * c1
    pc1 = p01 * c0 + p11 * c1
    cPc = c0 * pc0 + c1 * pc1
    sigma = max(cPc / V, 0.0)
    beta_min, q = _scalar_q(2, sigma, delta * delta / V)
    if math.isnan(q):
        return FusionResult(prior, math.nan, math.nan, beta_min)
    if q == 0.0:
        return FusionResult(prior, 0.0, 1.0, beta_min)
    S = cPc + V / q
    k0, k1 = pc0 / S, pc1 / S
    beta = 1.0 + q - delta * delta / S
    # M = I - K c'; Pn = M P M' + (V/q) K K'
    m00, m01, m10, m11 = 1.0 - k0 * c0, -k0 * c1, -k1 * c0, 1.0 - k1 * c1
    a00 = m00 * p00 + m01 * p01
    a01 = m00 * p01 + m01 * p11
    a10 = m10 * p00 + m11 * p01
    a11 = m10 * p01 + m11 * p11
    vq = V / q
    n00 = a00 * m00 + a01 * m01 + vq * k0 * k0
    n01 = 0.5 * ((a00 * m10 + a01 * m11) + (a10 * m00 + a11 * m01)) + vq * k0 * k1
    n11 = a10 * m10 + a11 * m11 + vq * k1 * k1
    Pn = np.array([[beta * n00, beta * n01], [beta * n01, beta * n11]])
    center = np.array([float(xh[0]) + k0 * delta, float(xh[1]) + k1 * delta])
    return FusionResult(Ellipsoid.trusted(center, Pn), q, beta, beta_min)


def _fused_trace(P: Array, C: Array, V: Array, delta: Array, q: float, beta) -> float:
    if q == 0.0:
        return float(np.trace(P))
    S = C @ P @ C.T + V / q
    K = np.linalg.solve(S, C @ P).T
    return beta(q) * float(np.trace(P - K @ S @ K.T))
