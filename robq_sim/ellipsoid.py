"""The ellipsoid value E(c, S) = {z : (z - c)^T S^+ (z - c) <= 1, z - c in range(S)} and its calculus.

S may be singular (a degenerate, flat ellipsoid). Operations: membership, support
function, seeded sampling (inside, on the boundary, truncated Gaussian), affine map,
the outer Minkowski sum with the minimum-volume or minimum-trace parameter, and the
fusion with a measurement set {x : (y - Cx)^T V^-1 (y - Cx) <= 1}.

Scale. Nothing here decides by a fixed ratio of eigenvalues. Membership solves with a
Cholesky factor and treats S as flat only when it is numerically singular (see
:mod:`robq_sim.linalg`). The Minkowski parameter works in the balanced basis of the
pencil (X, Y) (scaled so that X + Y has unit diagonal), so it is the same for any
diagonal rescaling of the state and defined whenever X + Y is. The fusion works in the
basis that whitens V and P (an SVD of V^-1/2 C P^1/2), where beta(q), the log-volume and
the result are sums of positive terms, and its q has no cap: it stops at infinity
only when the remaining decrease of log det is below :data:`FAR_GAP`.

Outward-safe rounding. Any p > 0 and any q > 0 give an outer ellipsoid in exact
arithmetic, so only the evaluation of the formulas at the chosen p and q can lose
containment. Each result is therefore inflated, S <- (1 + eps_k) S, by a bound eps_k
on its own floating-point error (returned as ``inflation``): with u = eps/2 and
gamma_k = k u / (1 - k u) (the standard model), an entrywise bound E on the error of S
and e on the error of the centre give, in the unit-diagonal scaling D S D,
eps_S = ||D E D||_F / lambda_min(D S D) and eta = ||D e|| / sqrt(lambda_min(D S D)), and
eps_k = 2 [(1 + eps_beta)(1 + eps_S)(1 + eta)^2 - 1], the factor 2 covering the
second-order terms; eps_beta = |error of beta| / beta is the cancellation in
beta = 1 + q - delta' S^-1 delta, the only large term (4.6e-7 at Example 1's first
update with boundary noise, seed 503, where beta = 5.9e-9). On the paper's examples eps_k
is about 1e-12 otherwise, below the 1e-6 the results may move. Note that beta itself
is ill-conditioned near tangency (relative condition ~ (1 + q) / beta): an inflation of
the prior by eps moves beta, and so P+, by about eps / beta (7.6e-6 in that seed-503
step, from a 4e-14 prediction cover); that is the problem's conditioning, and the
containment it buys is needed (without it that run contains 96.8% of its states).
For a flat S the matrix term uses its entrywise scale only (off-range membership is then
judged by :meth:`Ellipsoid.contains`' slack). The p >= 2 path's matrix term is a
first-order estimate, gamma_{(n+r+2)^2} per entry of the unit-diagonal scaling, for the
Cholesky factors, triangular solves and SVD (all backward stable). It is conservative:
divided by the smallest eigenvalue of that scaling, it exceeds 1e-6 when the fused
shape's scaled condition number passes ~1e8 (seen on random ill-conditioned instances,
not on the paper's scalar-measurement examples).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import lapack
from scipy.optimize import brentq

from robq_sim.checks import as_matrix, as_psd, as_vector
from robq_sim.errors import InputError, NotPSDError
from robq_sim.linalg import EPS, cholesky_lower, roundoff_tolerance, scaled_min_eigenvalue, sqrt_factor, sym

__all__ = [
    "FAR_GAP",
    "Ellipsoid",
    "FusionResult",
    "fuse_measurement",
    "gamma",
    "minkowski_parameter",
    "minkowski_sum_shape",
    "outer_minkowski_sum",
    "pencil_weights",
    "rounding_cover",
    "rounding_cover_2x2",
    "sample_ball",
    "volume_parameter",
    "volume_root",
]

Array = NDArray[np.float64]
#: The fusion takes q as infinite (stops increasing it) once log det P+ is within this of its limit.
FAR_GAP = 1e-12
SampleKind = Literal["uniform", "boundary", "truncated-gaussian"]
_U = 0.5 * EPS  # unit round-off


def gamma(k: int) -> float:
    """gamma_k = k u / (1 - k u), u = eps/2: the relative error bound of k floating-point
    operations in the standard model (Higham, Accuracy and Stability, ch. 3)."""
    return k * _U / (1.0 - k * _U)


#: gamma_k for small k, precomputed for the scalar paths
_G = {k: gamma(k) for k in range(1, 17)}


def rounding_cover(S: Array, E: Array | None = None, center_err: Array | None = None,
                   rel_beta: float = 0.0) -> float:
    """The relative inflation eps with (1 + eps) S covering an error of at most E
    (entrywise, (n, n)) in S, ``center_err`` (n,) in its centre and a relative error
    ``rel_beta`` of a scalar factor of S (see the module docstring). 0 when all are 0."""
    n = S.shape[0]
    d = np.sqrt(np.clip(np.diagonal(S), 0.0, None))
    lam = scaled_min_eigenvalue(S)
    flat = not (lam > roundoff_tolerance(n)) or not np.all(d > 0.0)
    eps_s = 0.0
    eta = 0.0
    if flat:
        scale = float(np.max(d)) if d.size else 0.0
        if scale > 0.0:
            if E is not None:
                eps_s = float(np.max(E)) / scale**2
            if center_err is not None:
                eta = float(np.max(np.abs(center_err))) / scale
    else:
        if E is not None:
            eps_s = float(np.linalg.norm(E / np.outer(d, d))) / lam
        if center_err is not None:
            eta = float(np.linalg.norm(center_err / d)) / math.sqrt(lam)
    return 2.0 * ((1.0 + rel_beta) * (1.0 + eps_s) * (1.0 + eta) ** 2 - 1.0)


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
    if count == 1 and n <= 2 and kind in ("uniform", "boundary"):
        return _one_in_ball(rng, d[0].tolist(), kind)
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


def _one_in_ball(rng: np.random.Generator, d: list[float], kind: str) -> Array:
    """:func:`sample_ball` of one point for n <= 2 in scalars: the same draws and the same
    operations (numpy's norm of two entries is sqrt(d0^2 + d1^2); its power 1/2 is sqrt,
    its power 1 the identity), so the same bits, without the array calls."""
    nrm = math.sqrt(sum(v * v for v in d))
    if nrm == 0.0:
        nrm = 1.0
    d = [v / nrm for v in d]
    if kind == "uniform":
        r = float(rng.random((1, 1))[0, 0])
        f = math.sqrt(r) if len(d) == 2 else r
        d = [v * f for v in d]
    return np.array([d])


#: The closed form of a 2 x 2 membership decides only pivots above this ratio (8 times
#: the definiteness threshold 2 n eps; below, the general path's own test decides).
_PIVOT_SURE_2 = 4.0 * roundoff_tolerance(2)


def _closed_form_2x2(s00: float, s01: float, s11: float, d0: float, d1: float,
                     limit: float) -> float | None:
    """d' S^-1 d for S = [[s00, s01], [s01, s11]] by its Cholesky factor in scalars, or
    None where the general path (LAPACK's Cholesky and triangular solve) might decide
    differently: S flat or near the definiteness threshold (pivot ratio at or below
    :data:`_PIVOT_SURE_2`), or the value within a bound on the two computations'
    difference of ``limit`` (the membership threshold 1 + rtol).

    The bound (u = eps/2): each path computes l10 = s01/l00 within 3u and the pivot
    s11 - l10^2 within 8u (s11 + l10^2) <= 16u s11 of the exact values (l10^2 <= s11
    for PSD S), so they differ by at most twice that; z0 = d0/l00 within 4u, the
    residual d1 - l10 z0 within 16u (|d1| + |l10 z0|), l11 = sqrt(piv) within
    16u s11/piv + 2u relative. The value's bound adds 2 |z| dz + dz^2 per coordinate
    and 4u of the sum, and is doubled for margin."""
    if not (s00 > 0.0 and s11 > 0.0):
        return None
    l00 = math.sqrt(s00)
    l10 = s01 / l00
    piv = s11 - l10 * l10
    if not piv > _PIVOT_SURE_2 * s11:
        return None
    l11 = math.sqrt(piv)
    z0 = d0 / l00
    r1 = d1 - l10 * z0
    z1 = r1 / l11
    val = z0 * z0 + z1 * z1
    dz0 = 8.0 * _U * abs(z0)
    dz1 = abs(z1) * (32.0 * _U * s11 / piv + 4.0 * _U) + 32.0 * _U * (abs(d1) + abs(l10 * z0)) / l11
    err = 2.0 * (2.0 * abs(z0) * dz0 + dz0 * dz0 + 2.0 * abs(z1) * dz1 + dz1 * dz1 + 4.0 * _U * val)
    if abs(val - limit) <= err or not math.isfinite(val):
        return None
    return val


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
        absorbs round-off (points within (1 + rtol) of the boundary count as inside).

        Solves with a Cholesky factor of S whenever S is numerically definite (whatever
        its condition number); only a numerically singular S is treated as flat, and then
        a component outside range(S) must be below (rtol + 2 n eps) * sqrt(max eig S).
        For n = 2 the factor and the solve are a closed form in scalars (one point: no
        numpy call), used only where its verdict is certain to be the general path's
        (see :func:`_closed_form_2x2`)."""
        if type(points) is np.ndarray and points.shape == (2,) and self.center.shape == (2,):
            S = self.shape
            d0, d1 = (points - self.center).tolist()
            val = _closed_form_2x2(float(S[0, 0]), float(S[0, 1]), float(S[1, 1]), d0, d1,
                                   1.0 + rtol)
            if val is not None:
                return val <= 1.0 + rtol
        pts = np.atleast_2d(np.asarray(points, dtype=float))
        inside = self._mahalanobis_rows(pts - self.center, rtol) <= 1.0 + rtol
        if np.ndim(points) == 1:
            return bool(inside[0])
        return inside

    def _mahalanobis_rows(self, d: Array, rtol: float, small: bool = True) -> Array:
        """(z - c)^T S^+ (z - c) for rows d = z - c (count, n); inf off range(S).
        ``small``: n = 2 by the closed form where it decides as the general path does
        (rows it cannot certify, and ``small=False``, take the general path)."""
        S = self.shape
        n = S.shape[0]
        if n == 2 and small:
            s00, s01, s11 = float(S[0, 0]), float(S[0, 1]), float(S[1, 1])
            if s00 > 0.0 and s11 > 0.0:
                # _closed_form_2x2 on every row (the same operations, vectorised)
                l00 = math.sqrt(s00)
                l10 = s01 / l00
                piv = s11 - l10 * l10
                if piv > _PIVOT_SURE_2 * s11:
                    l11 = math.sqrt(piv)
                    z0 = d[:, 0] / l00
                    lz = l10 * z0
                    z1 = (d[:, 1] - lz) / l11
                    out: Array = z0 * z0 + z1 * z1
                    dz0 = 8.0 * _U * np.abs(z0)
                    dz1 = (np.abs(z1) * (32.0 * _U * s11 / piv + 4.0 * _U)
                           + 32.0 * _U * (np.abs(d[:, 1]) + np.abs(lz)) / l11)
                    err = 2.0 * (2.0 * np.abs(z0) * dz0 + dz0 * dz0 + 2.0 * np.abs(z1) * dz1
                                 + dz1 * dz1 + 4.0 * _U * out)
                    unsure = (np.abs(out - (1.0 + rtol)) <= err) | ~np.isfinite(out)
                    # one row at a time: LAPACK's solve with several right-hand sides
                    # may round differently from its solve of one
                    for i in np.flatnonzero(unsure).tolist():
                        out[i] = self._mahalanobis_rows(d[i : i + 1], rtol, small=False)[0]
                    return out
        if n > 0:
            L = cholesky_lower(S)
            if L is not None:
                z = lapack.dtrtrs(L, np.ascontiguousarray(d.T), lower=1)[0]
                return np.asarray(np.sum(z * z, axis=0))
        # numerically singular: a flat ellipsoid, judged in its eigenbasis
        w, U = np.linalg.eigh(S)
        wmax = max(float(w[-1]), 0.0) if w.size else 0.0
        pos = w > roundoff_tolerance(n) * wmax
        coords = d @ U
        val = np.sum(coords[:, pos] ** 2 / w[pos], axis=1)
        off = np.sqrt(np.sum(coords[:, ~pos] ** 2, axis=1))
        scale = math.sqrt(wmax)
        val[off > (rtol + roundoff_tolerance(n)) * scale] = math.inf
        return np.asarray(val)

    def mahalanobis_sq(self, point: Array) -> float:
        """(z - c)^T S^+ (z - c) for one point (inf if z - c leaves range(S) beyond a
        1e-9 relative slack); decided as in :meth:`contains`."""
        d = as_vector("point", point, self.n) - self.center
        return float(self._mahalanobis_rows(d.reshape(1, -1), 1e-9)[0])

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


def pencil_weights(X: Array, Y: Array) -> tuple[list[float], list[float]]:
    """(a, b): the pencil (X, Y) of PSD (n, n) matrices in its balanced basis, a_i + b_i = 1.

    X and Y are scaled so that X + Y has unit diagonal, then T with T^T (X + Y) T = I on
    range(X + Y) (an eigen-decomposition, directions below 2 n eps dropped: every sum
    is flat there) and an eigenbasis of T^T Y T give T^T X T = diag(a),
    T^T Y T = diag(b). The generalised eigenvalues are g_i = a_i / b_i (0 and inf
    allowed), and log det((1 + 1/p) X + (1 + p) Y) = const + sum log((1 + 1/p) a_i + (1 + p) b_i)."""
    z = np.diagonal(X) + np.diagonal(Y)
    keep = z > 0.0
    if not np.all(keep):
        X, Y, z = X[np.ix_(keep, keep)], Y[np.ix_(keep, keep)], z[keep]
    k = z.shape[0]
    if k == 0:
        return [], []
    s = 1.0 / np.sqrt(z)
    Xs = X * s[:, None] * s[None, :]
    Ys = Y * s[:, None] * s[None, :]
    w, Q = np.linalg.eigh(sym(Xs + Ys))
    r = w > roundoff_tolerance(k) * w[-1]
    T = Q[:, r] / np.sqrt(w[r])
    b, Vb = np.linalg.eigh(sym(T.T @ Ys @ T))
    TV = T @ Vb
    a = np.einsum("ji,jk,ki->i", TV, Xs, TV)
    return np.clip(a, 0.0, None).tolist(), np.clip(b, 0.0, None).tolist()


def volume_parameter(a: Sequence[float], b: Sequence[float]) -> float:
    """The p > 0 minimising sum log((1 + 1/p) a_i + (1 + p) b_i) (see :func:`pencil_weights`).

    Stationarity is F(p) = sum (b_i p^2 - a_i) / (a_i + p b_i) = 0, F increasing (F' > 0)
    from F(0) < 0 to F(inf) > 0; solved by Newton's method in log p inside a bracket.
    inf when every b_i is 0 (Y = 0 on the range), 0 when every a_i is 0."""
    pairs = [(ai, bi) for ai, bi in zip(a, b, strict=True) if ai > 0.0 or bi > 0.0]
    if not any(bi > 0.0 for _, bi in pairs):
        return math.inf
    if not any(ai > 0.0 for ai, _ in pairs):
        return 0.0
    g = [ai / bi for ai, bi in pairs if ai > 0.0 and bi > 0.0]
    p = math.exp(0.25 * (math.log(min(g)) + math.log(max(g)))) if g else 1.0

    def fun(p: float) -> tuple[float, float]:
        f = 0.0
        df = 0.0
        for ai, bi in pairs:
            den = ai + p * bi
            f += (bi * p * p - ai) / den
            df += (bi * bi * p * p + 2.0 * ai * bi * p + ai * bi) / (den * den)
        return f, p * df

    return _root_log(fun, p)


def _root_log(fun: Callable[[float], tuple[float, float]], q: float,
              far: Callable[[float], bool] | None = None, q_far: float = math.inf) -> float:
    """A sign change (negative to positive) of f(q), for q > 0, by Newton's method in
    u = log q safeguarded by bisection (fun returns f and df/du). Steps are at most a
    factor e^4 while no bracket is known. ``far(q)``, when given, may stop the search
    at a q where f < 0 (the minimum is at infinity and q is close enough to it);
    ``q_far`` is a guess of that q, tried once the search has passed it."""
    lo, hi = 0.0, math.inf
    for _ in range(400):
        f, df = fun(q)
        if f > 0.0:
            hi = q
        elif f < 0.0:
            lo = q
            if far is not None and far(q):
                return q
        else:
            return q
        step = -f / df if df > 0.0 else (4.0 if f < 0.0 else -4.0)
        if hi == math.inf and f < 0.0:
            step = max(step, 0.5)
        step = min(max(step, -4.0), 4.0)
        qn = q * math.exp(step)
        if f < 0.0 and hi == math.inf and far is not None and q_far < math.inf:
            qn = max(qn, q_far)
            q_far = math.inf  # once
        if not lo < qn < hi:
            if lo > 0.0 and hi < math.inf:
                qn = math.sqrt(lo * hi)
            elif hi < math.inf:
                qn = hi * math.exp(-4.0)
            else:
                qn = lo * math.exp(4.0)
        if abs(math.log(qn / q)) <= 1e-13 or (lo > 0.0 and hi <= lo * (1.0 + 4e-16)):
            return qn
        if qn > 1e300 or qn < 1e-300:
            return q
        q = qn
    return q


def volume_root(g: list[float], n: int) -> float:
    """The positive root of f(p) = p (p + 1) sum 1/(g_i + p) - n, g_i >= 0 not all 0.

    f < 0 below sqrt(min g) and f > 0 above sqrt(max g), and f is increasing there, so
    a Newton iteration safeguarded by bisection inside that bracket converges."""
    gmax = max(g)
    lo, hi = math.sqrt(max(min(g), 0.0)), math.sqrt(gmax)
    if hi - lo <= 1e-15 * hi:
        return hi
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


def minkowski_parameter(X: Array, Y: Array, criterion: str = "volume") -> float:
    """The parameter p > 0 of the outer sum (1 + 1/p) X + (1 + p) Y of E(0, X) + E(0, Y).

    ``criterion="volume"`` minimises log det over p in the balanced basis of the pencil
    (:func:`pencil_weights`, :func:`volume_parameter`): the same answer for any diagonal
    rescaling of the state, and defined for singular X or Y as long as the sum is
    (if X + Y itself is singular, over its range). ``"trace"`` gives p = sqrt(tr X / tr Y).
    Returns inf when Y = 0 (the sum is X) and 0 when X = 0 (the sum is Y).
    """
    tX, tY = float(np.trace(X)), float(np.trace(Y))
    if not tY > 0.0:
        return math.inf
    if not tX > 0.0:
        return 0.0
    if criterion == "trace":
        return math.sqrt(tX / tY)
    if criterion != "volume":
        raise InputError(f"criterion: expected 'volume' or 'trace', found {criterion!r}")
    a, b = pencil_weights(X, Y)
    return volume_parameter(a, b)


def minkowski_sum_shape(X: Array, Y: Array, p: float) -> Array:
    """(1 + 1/p) X + (1 + p) Y, with the limits X (p = inf) and Y (p = 0)."""
    if math.isinf(p):
        return X.copy()
    if p == 0.0:
        return Y.copy()
    return sym((1.0 + 1.0 / p) * X + (1.0 + p) * Y)


def minkowski_sum_error(Xabs: Array, Y: Array, p: float, k: int) -> Array:
    """Entrywise bound on the rounding error of minkowski_sum_shape(X, Y, p) when X was
    itself computed with an error of at most gamma_k * Xabs (Xabs >= |X| entrywise)."""
    if math.isinf(p):
        return gamma(k) * Xabs
    if p == 0.0:
        return np.zeros_like(Y)
    return gamma(k + 4) * ((1.0 + 1.0 / p) * Xabs + (1.0 + p) * np.abs(Y))


def outer_minkowski_sum(e1: Ellipsoid, e2: Ellipsoid, criterion: str = "volume") -> Ellipsoid:
    """An outer ellipsoid of E1 + E2: E(c1 + c2, (1 + eps)((1 + 1/p) S1 + (1 + p) S2)),
    eps covering the rounding of the sum (see the module docstring)."""
    if e1.n != e2.n:
        raise InputError(f"e2: expected dimension {e1.n}, found {e2.n}")
    p = minkowski_parameter(e1.shape, e2.shape, criterion)
    S = minkowski_sum_shape(e1.shape, e2.shape, p)
    c = e1.center + e2.center
    eps = rounding_cover(S, minkowski_sum_error(np.abs(e1.shape), e2.shape, p, 0),
                         _U * np.abs(c))
    return Ellipsoid.trusted(c, S * (1.0 + eps))


@dataclass(frozen=True)
class FusionResult:
    """The fused ellipsoid and its parameters: q >= 0 the weight on the measurement
    (0 = the measurement was not used), beta = beta(q), beta_min = min over q > 0 of
    beta(q) (<= 0 means the measurement set misses the prior ellipsoid), and
    ``inflation``: the relative inflation applied to cover the rounding error."""

    ellipsoid: Ellipsoid
    q: float
    beta: float
    beta_min: float
    inflation: float = 0.0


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
    tr P+ (``"trace"``) over q > 0, with no cap on q. beta(q) is convex in q with
    beta(0) = 1, so the admissible range is an interval and its emptiness is exact.

    A scalar measurement uses the closed form of :func:`_fuse_scalar` unless
    ``closed_form=False``; otherwise the whitened basis (an SVD of V^-1/2 C L, L L^T = P)
    gives beta, the volume, the trace and the result as sums of positive terms, and q
    by Newton's method on the stationarity condition. P+ is inflated by its rounding
    bound (see the module docstring).
    """
    n = prior.n
    if check:
        C = as_matrix("C", C, (None, n))
        V = as_psd("V", V, C.shape[0], definite=True)
        y = as_vector("y", y, C.shape[0])
    if criterion not in ("volume", "trace"):
        raise InputError(f"criterion: expected 'volume' or 'trace', found {criterion!r}")
    xh = prior.center
    delta = y - C @ xh
    if closed_form and C.shape[0] == 1 and criterion == "volume":
        return _fuse_scalar(prior, C, float(V[0, 0]), float(delta[0]))
    return _fuse_whitened(prior, C, V, delta, criterion)


class _Whitened:
    """beta(q) and the fusion's criteria in the whitened basis: sigma_i = s_i^2 (the
    singular values s of M = Lv^-1 C L), e = U^T Lv^-1 delta, c0 = 1 - sum of e_i^2 over
    the measured directions that P does not reach (sigma = 0)."""

    def __init__(self, n: int, s: Array, e: Array, r: int) -> None:
        k = s.shape[0]
        sig = (s * s).tolist()
        e2 = (e * e).tolist()
        self.n = n
        self.pos = [(sg, ee) for sg, ee in zip(sig, e2[:k], strict=True) if sg > 0.0]
        self.m = len(self.pos)
        self.c0 = 1.0 - sum(ee for sg, ee in zip(sig + [0.0] * (r - k), e2, strict=True) if sg == 0.0)
        self.ee = sum(e2)
        self.sig_sum = sum(sig)

    def beta(self, q: float) -> float:
        b = 1.0 + q * self.c0
        for sg, ee in self.pos:
            b -= ee * q / (1.0 + q * sg)
        return b

    def dbeta_log(self, q: float) -> tuple[float, float]:
        """beta'(q) and its derivative in log q (beta' is increasing)."""
        f = self.c0
        df = 0.0
        for sg, ee in self.pos:
            pi = 1.0 / (1.0 + q * sg)
            f -= ee * pi * pi
            df += 2.0 * ee * q * sg * pi * pi * pi
        return f, df

    def dvol_log(self, q: float) -> tuple[float, float]:
        """D = d/d(log q) of n log beta - sum log(1 + q sigma) and dD/d(log q), as sums
        without cancellation: D = n N / beta + (n - m) + sum pi_i, N = q beta' - beta."""
        n = self.n
        beta = 1.0 + q * self.c0
        N = -1.0
        dN = 0.0
        sp = 0.0
        stp = 0.0
        for sg, ee in self.pos:
            pi = 1.0 / (1.0 + q * sg)
            tau = q * sg * pi
            beta -= ee * q * pi
            N += ee * q * pi * tau
            dN += 2.0 * ee * q * pi * pi * tau
            sp += pi
            stp += tau * pi
        D = n * N / beta + (n - self.m) + sp
        dD = n * dN / beta - n * N * (N + beta) / (beta * beta) - stp
        return D, dD

    def vol_gap(self, q: float) -> float:
        """log det P+(q) - its limit at q = inf (defined when m = n)."""
        t = 1.0 / q
        for sg, ee in self.pos:
            t -= ee / (1.0 + q * sg)
        if not t / self.c0 > -1.0:  # beta <= 0: not reached when beta_min > 0
            return math.inf
        gap = self.n * math.log1p(t / self.c0)
        for sg, _ in self.pos:
            gap -= math.log1p(1.0 / (q * sg))
        return gap

    def beta_min(self) -> float:
        if self.ee <= 1.0:  # beta'(0) = 1 - |e|^2 >= 0
            return 1.0
        if self.c0 < 0.0:
            return -math.inf
        if self.c0 == 0.0:
            return 0.0
        # each term alone gives a lower bound on the root of beta' (beta' <= c0 - e_i^2 pi_i^2)
        rc = math.sqrt(self.c0)
        q0 = max(((math.sqrt(ee) / rc - 1.0) / sg for sg, ee in self.pos if ee > self.c0), default=0.0)
        if not q0 > 0.0:
            q0 = 1.0 / max((sg for sg, _ in self.pos), default=1.0)
        # beta' is increasing and concave in q, so Newton's method from below the root
        # increases monotonically to it
        q = q0
        for _ in range(200):
            f = self.c0
            df = 0.0
            for sg, ee in self.pos:
                pi = 1.0 / (1.0 + q * sg)
                f -= ee * pi * pi
                df += 2.0 * ee * sg * pi * pi * pi
            if not (f < 0.0 and df > 0.0):
                break
            step = -f / df
            q += step
            if step <= 1e-15 * q:
                break
        return self.beta(q)

    def volume_q(self) -> float:
        n = self.n
        if n * (1.0 - self.ee) - self.sig_sum >= 0.0:  # d/dq log det at q = 0
            return 0.0
        sg_max = max((sg for sg, _ in self.pos), default=0.0)
        q0 = _scalar_volume_q(n, sg_max, self.ee) if sg_max > 0.0 else 1.0
        if not (0.0 < q0 < math.inf):
            q0 = 1.0 / sg_max if sg_max > 0.0 else 1.0
        if self.m != n:  # log det -> +inf as q -> inf: a finite minimiser
            return _root_log(self.dvol_log, q0)
        # q D(q) -> L as q -> inf. L > 0: log det approaches its limit from below, so the
        # minimiser is finite. L < 0: from above, log det(q) - limit ~ -L/q, and the
        # minimum is at infinity once the search has passed any finite one
        L = sum(1.0 / sg for sg, _ in self.pos)
        L += n * (sum(ee / sg for sg, ee in self.pos) - 1.0) / self.c0
        if L >= 0.0:
            return _root_log(self.dvol_log, q0)
        return _root_log(self.dvol_log, q0, lambda q: 0.0 <= self.vol_gap(q) <= FAR_GAP,
                         -2.0 * L / FAR_GAP)


def _fuse_whitened(prior: Ellipsoid, C: Array, V: Array, delta: Array, criterion: str) -> FusionResult:
    n = prior.n
    r = C.shape[0]
    P, xh = prior.shape, prior.center
    Lp = cholesky_lower(P)
    if Lp is None:
        Lp = sqrt_factor(P)
    Lv, info = lapack.dpotrf(V, lower=1, clean=1)
    if info != 0:
        raise NotPSDError("V: expected a positive definite matrix (its Cholesky factorisation failed)")
    M = lapack.dtrtrs(Lv, C @ Lp, lower=1)[0]
    et = lapack.dtrtrs(Lv, delta, lower=1)[0]
    U, s, Wt, info = lapack.dgesdd(M)
    if info != 0:  # pragma: no cover - LAPACK's SVD does not fail on finite input
        U, s, Wt = np.linalg.svd(M)
    e = U.T @ et
    wb = _Whitened(n, s, e, r)
    beta_min = wb.beta_min()
    if beta_min <= 0.0:
        return FusionResult(prior, math.nan, math.nan, beta_min)
    G = Lp @ Wt.T
    k = s.shape[0]
    sig = np.concatenate([s * s, np.zeros(n - k)])
    if criterion == "volume":
        q = wb.volume_q()
    else:
        q = _trace_q(wb, np.sum(G * G, axis=0), sig)
    if q == 0.0:
        return FusionResult(prior, 0.0, 1.0, beta_min)
    pi = 1.0 / (1.0 + q * sig)
    b = wb.beta(q)
    w = np.zeros(n)
    w[:k] = q * s * pi[:k] * e[:k]
    Gs = G * np.sqrt(b * pi)
    Pn = Gs @ Gs.T
    center = xh + G @ w
    # rounding: beta's cancellation, then the factor, whitening, SVD and products, each
    # backward stable with an error of a modest multiple of (n + r) eps relative to the
    # unit-diagonal scaling of the result
    big = 1.0 + q * abs(wb.c0) + q * sum(ee / (1.0 + q * sg) for sg, ee in wb.pos)
    rel_beta = gamma(4 * r + 2 * n + 8) * big / b
    kk = (n + r + 2) ** 2
    cerr = gamma(kk) * (np.abs(xh) + np.abs(G) @ np.abs(w))
    # E = gamma_kk sqrt(P+_ii P+_jj): in the unit-diagonal scaling its Frobenius norm is
    # gamma_kk n (rounding_cover with that E, written out)
    lam = scaled_min_eigenvalue(Pn)
    dg = np.sqrt(np.diagonal(Pn))
    if lam > roundoff_tolerance(n) and np.all(dg > 0.0):
        eta = float(np.linalg.norm(cerr / dg)) / math.sqrt(lam)
        eps = 2.0 * ((1.0 + rel_beta) * (1.0 + gamma(kk) * n / lam) * (1.0 + eta) ** 2 - 1.0)
    else:
        E = gamma(kk) * np.sqrt(np.outer(np.diagonal(Pn), np.diagonal(Pn)))
        eps = rounding_cover(Pn, E, cerr, rel_beta)
    return FusionResult(Ellipsoid.trusted(center, Pn * (1.0 + eps)), q, b, beta_min, eps)


def _trace_q(wb: _Whitened, g: Array, sig: Array) -> float:
    """q minimising beta(q) sum_j g_j / (1 + q sigma_j) (tr P+), g_j = |G e_j|^2."""
    gl = g.tolist()
    sl = sig.tolist()

    def dtrace_log(u: float) -> float:
        q = math.exp(u)
        beta = wb.beta(q)
        N = -1.0
        for sg, ee in wb.pos:
            pi = 1.0 / (1.0 + q * sg)
            N += ee * q * pi * q * sg * pi
        s1 = 0.0
        s2 = 0.0
        for gj, sj in zip(gl, sl, strict=True):
            pj = 1.0 / (1.0 + q * sj)
            s1 += gj * pj
            s2 += gj * q * sj * pj * pj
        # d tr / d log q = (beta + N) s1 - beta s2, normalised by beta s1
        return (beta + N) / beta - s2 / s1 if s1 > 0.0 else 0.0

    if not sum(gl) > 0.0:
        return 0.0
    sg_max = float(np.max(sig)) if sig.size else 0.0
    u0 = -math.log(sg_max) if sg_max > 0.0 else 0.0
    if dtrace_log(u0 - 60.0) >= 0.0:
        return 0.0
    all_seen = bool(np.all(sig > 0.0))
    t_inf = wb.c0 * sum(gj / sj for gj, sj in zip(gl, sl, strict=True)) if all_seen else math.inf
    lo = u0 - 60.0
    hi = u0
    while dtrace_log(hi) < 0.0:
        q = math.exp(hi)
        if all_seen:
            t = wb.beta(q) * sum(gj / (1.0 + q * sj) for gj, sj in zip(gl, sl, strict=True))
            if t - t_inf <= FAR_GAP * t_inf:
                return q
        lo = hi
        hi += 2.0
        if hi > 690.0:
            return math.exp(lo)
    return math.exp(float(brentq(dtrace_log, lo, hi, xtol=1e-13, rtol=1e-13)))


def _scalar_volume_q(n: int, sigma: float, e2: float) -> float:
    """The minimum-volume q of a scalar measurement (sigma > 0; see _fuse_scalar): the
    positive root of (n-1) sigma q^2 + (2n - 1 - sigma + e^2) q - (1 + n (e^2 - 1)/sigma),
    in the form without cancellation; 0 when the constant term is >= 0, and for n = 1
    inf when the volume decreases for ever (the linear coefficient is <= 0)."""
    cc = -(1.0 + n * (e2 - 1.0) / sigma)
    if cc >= 0.0:
        return 0.0
    bc = 2.0 * n - 1.0 - sigma + e2
    ac = (n - 1.0) * sigma
    if ac == 0.0:
        return -cc / bc if bc > 0.0 else math.inf
    disc = math.sqrt(bc * bc - 4.0 * ac * cc)
    return (-bc + disc) / (2.0 * ac) if bc <= 0.0 else (-2.0 * cc) / (bc + disc)


def _fuse_scalar(prior: Ellipsoid, C: Array, V: float, delta: float, small: bool = True) -> FusionResult:
    """Closed form of the minimum-volume fusion for one scalar measurement (p = 1).

    With sigma = c P c'/V and e^2 = delta^2/V: beta(q) = 1 + q - e^2 q/(1 + q sigma),
    min beta = 1 - (|e| - 1)^2/sigma when |e| > 1 (at 1 + q sigma = |e|), else 1 at q = 0.
    The log-volume derivative has the sign of h(t) = (n-1) t^2 + (1 - sigma + e^2) t
    - (n+1) e^2 in t = 1 + q sigma: one positive root, q from :func:`_scalar_volume_q`
    (no cap; for n = 1 the minimum may be at q = inf, then q stops within FAR_GAP of it).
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
    center = xh + K * delta
    eps = _scalar_cover(P, c, V, q, delta, S, K, beta, M, xh, Pn)
    return FusionResult(Ellipsoid.trusted(center, Pn * (1.0 + eps)), q, beta, beta_min, eps)


def _scalar_cover(P: Array, c: Array, V: float, q: float, delta: float, S: float, K: Array,
                  beta: float, M: Array, xh: Array, Pn: Array) -> float:
    """Rounding bound of the scalar fusion (module docstring): beta's cancellation, the
    Joseph product (first-order insensitive to the error of K, except through the
    centre) and the centre xhat + K delta."""
    n = P.shape[0]
    Pa = np.abs(P)
    ca = np.abs(c)
    Pca = Pa @ ca
    vq = V / q
    e_s = gamma(2 * n) * float(ca @ Pca) + _G[2] * (abs(S) + vq)  # error of S
    rel_s = e_s / S
    d2s = delta * delta / S
    rel_beta = (_G[3] * (1.0 + q) + d2s * (rel_s + _G[3])) / beta
    Ma = np.abs(M)
    Ka = np.abs(K)
    X = np.outer(Ka, Pca) @ Ma.T  # |K||c'||P||M'|: the error of M = I - K c' (first order)
    E = abs(beta) * (gamma(2 * n + 4) * (Ma @ Pa @ Ma.T) + _G[2] * (X + X.T)
                     + _G[4] * vq * np.outer(Ka, Ka))
    dK = gamma(n + 1) * Pca / S + Ka * rel_s
    cerr = _G[2] * (np.abs(xh) + Ka * abs(delta)) + dK * abs(delta)
    return rounding_cover(Pn, E, cerr, rel_beta)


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
    q = _scalar_volume_q(n, sigma, e2)
    if math.isinf(q):  # n = 1: the volume decreases to its limit at q = inf
        q = _Whitened(1, np.array([math.sqrt(sigma)]), np.array([ae]), 1).volume_q()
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
    # rounding bound (as _scalar_cover, in scalars)
    ac0, ac1 = abs(c0), abs(c1)
    ap00, ap01, ap11 = abs(p00), abs(p01), abs(p11)
    pa0 = ap00 * ac0 + ap01 * ac1
    pa1 = ap01 * ac0 + ap11 * ac1
    rel_s = (_G[4] * (ac0 * pa0 + ac1 * pa1) + _G[2] * (abs(S) + vq)) / S
    d2s = delta * delta / S
    rel_beta = (_G[3] * (1.0 + q) + d2s * (rel_s + _G[3])) / beta
    # Joseph product: gamma_{2n+4} |M||P||M'| for the products, and M = I - K c' itself
    # within u |M| + gamma_2 |K||c'| (first order: 2 sym(gamma_2 |K||c'| |P| |M'|))
    ak0, ak1 = abs(k0), abs(k1)
    b00, b01, b10, b11 = abs(m00), abs(m01), abs(m10), abs(m11)
    t00 = b00 * ap00 + b01 * ap01  # |M||P|
    t01 = b00 * ap01 + b01 * ap11
    t10 = b10 * ap00 + b11 * ap01
    t11 = b10 * ap01 + b11 * ap11
    # |K||c'||P| = |K| (|P||c|)'
    u00, u01, u10, u11 = ak0 * pa0, ak0 * pa1, ak1 * pa0, ak1 * pa1
    x00 = u00 * b00 + u01 * b01  # |K||c'||P||M'|
    x01 = u00 * b10 + u01 * b11
    x10 = u10 * b00 + u11 * b01
    x11 = u10 * b10 + u11 * b11
    g8, g4, g2 = _G[8], _G[4], _G[2]
    e00 = g8 * (t00 * b00 + t01 * b01) + g2 * 2.0 * x00 + g4 * vq * ak0 * ak0
    e01 = g8 * (t00 * b10 + t01 * b11) + g2 * (x01 + x10) + g4 * vq * ak0 * ak1
    e11 = g8 * (t10 * b10 + t11 * b11) + g2 * 2.0 * x11 + g4 * vq * ak1 * ak1
    ad = abs(delta)
    g3 = _G[3]
    ce0 = g2 * (abs(float(xh[0])) + ak0 * ad) + (g3 * pa0 / S + ak0 * rel_s) * ad
    ce1 = g2 * (abs(float(xh[1])) + ak1 * ad) + (g3 * pa1 / S + ak1 * rel_s) * ad
    # cover in the unit-diagonal scaling of beta * N (E scales with beta too)
    eps = rounding_cover_2x2(n00, n01, n11, e00, e01, e11, ce0 / math.sqrt(abs(beta)),
                   ce1 / math.sqrt(abs(beta)), rel_beta)
    f = beta * (1.0 + eps)
    Pn = np.array([[f * n00, f * n01], [f * n01, f * n11]])
    center = np.array([float(xh[0]) + k0 * delta, float(xh[1]) + k1 * delta])
    return FusionResult(Ellipsoid.trusted(center, Pn), q, beta, beta_min, eps)


def rounding_cover_2x2(s00: float, s01: float, s11: float, e00: float, e01: float, e11: float,
             c0: float, c1: float, rel_beta: float) -> float:
    """:func:`rounding_cover` for n = 2 in scalar arithmetic: S = [[s00, s01], [s01, s11]],
    E = [[e00, e01], [e01, e11]], centre error (c0, c1), scalar factor error rel_beta."""
    if s00 > 0.0 and s11 > 0.0:
        d0, d1 = math.sqrt(s00), math.sqrt(s11)
        lam = 1.0 - abs(s01) / (d0 * d1)
        if lam > roundoff_tolerance(2):
            eps_s = math.sqrt((e00 / s00) ** 2 + 2.0 * (e01 / (d0 * d1)) ** 2 + (e11 / s11) ** 2) / lam
            eta = math.sqrt((c0 / d0) ** 2 + (c1 / d1) ** 2) / math.sqrt(lam)
            return 2.0 * ((1.0 + rel_beta) * (1.0 + eps_s) * (1.0 + eta) ** 2 - 1.0)
    S = np.array([[s00, s01], [s01, s11]])
    return rounding_cover(S, np.array([[e00, e01], [e01, e11]]), np.array([c0, c1]), rel_beta)
