"""The fusion of an ellipsoid with a measurement set in the whitened basis, the general
path of :func:`robq_sim.sets.fusion.fuse_measurement` (any n, any number r of outputs).

With M = Lv^-1 C L (L L^T = P, Lv Lv^T = V) and its SVD, sigma_i = s_i^2 and
e = U^T Lv^-1 delta, beta(q), the log-volume and the fused shape are sums of positive
terms. q minimises the volume (Newton in log q, no cap: it stops at infinity only when
the remaining decrease of log det is below :data:`FAR_GAP`) or the trace. The result is
inflated by a bound on its rounding (:mod:`robq_sim.sets.rounding`), including the rounding of
delta itself. :func:`compiled_fusion` is the same under the volume criterion as one
compiled call (:mod:`robq_sim.sets.filter_kernels`).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from robq_sim.arrays import Array
from robq_sim.errors import NotPSDError
from robq_sim.linalg import (
    cholesky_lower,
    lapack,
    roundoff_tolerance,
    scaled_min_eigenvalue,
    sqrt_factor,
)
from robq_sim.sets.roots import root_log
from robq_sim.sets.rounding import gamma, rounding_cover

__all__ = ["FAR_GAP", "WhitenedResult", "compiled_fusion", "scalar_volume_q", "whitened_fusion",
           "whitened_volume_q"]

#: The fusion takes q as infinite (stops increasing it) once log det P+ is within this of its limit.
FAR_GAP = 1e-12


class WhitenedResult(NamedTuple):
    """A fusion's result: the centre (n,) and the inflated shape (n, n), both None when the
    prior is kept (q = 0) or the reading is inconsistent (beta_min <= 0); q, beta(q),
    beta_min and the inflation (0 when the prior is kept)."""

    center: Array | None
    shape: Array | None
    q: float
    beta: float
    beta_min: float
    inflation: float = 0.0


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
        q0 = scalar_volume_q(n, sg_max, self.ee) if sg_max > 0.0 else 1.0
        if not (0.0 < q0 < math.inf):
            q0 = 1.0 / sg_max if sg_max > 0.0 else 1.0
        if self.m != n:  # log det -> +inf as q -> inf: a finite minimiser
            return root_log(self.dvol_log, q0)
        # q D(q) -> L as q -> inf. L > 0: log det approaches its limit from below, so the
        # minimiser is finite. L < 0: from above, log det(q) - limit ~ -L/q, and the
        # minimum is at infinity once the search has passed any finite one
        L = sum(1.0 / sg for sg, _ in self.pos)
        L += n * (sum(ee / sg for sg, ee in self.pos) - 1.0) / self.c0
        if L >= 0.0:
            return root_log(self.dvol_log, q0)
        return root_log(self.dvol_log, q0, lambda q: 0.0 <= self.vol_gap(q) <= FAR_GAP,
                         -2.0 * L / FAR_GAP)


def whitened_fusion(P: Array, xh: Array, C: Array, V: Array, delta: Array,
                    criterion: str) -> WhitenedResult:
    """The fusion of E(xh, P) with the reading's set in the whitened basis (numpy and
    LAPACK), delta = y - C xh; criterion "volume" or "trace" (see the module docstring)."""
    n = P.shape[0]
    r = C.shape[0]
    Lp = cholesky_lower(P)
    if Lp is None:
        Lp = sqrt_factor(P)
    Lv, info = lapack.dpotrf(V, lower=1, clean=1)
    if info != 0:
        raise NotPSDError("V: expected a positive definite matrix (its Cholesky factorisation failed)")
    M = lapack.dtrtrs(Lv, C @ Lp, lower=1)[0]
    et = lapack.dtrtrs(Lv, delta, lower=1)[0]
    # delta = y - C xhat is within dd = gamma_{n+1} (|C||xhat| + |delta|) of its exact
    # value; whitened, |Lv^-1| dd bounds its error
    dd = gamma(n + 1) * (np.abs(C) @ np.abs(xh) + np.abs(delta))
    Li = lapack.dtrtrs(Lv, np.eye(r), lower=1)[0]
    dn = float(np.linalg.norm(np.abs(Li) @ dd))
    U, s, Wt, info = lapack.dgesdd(M)
    if info != 0:  # pragma: no cover - LAPACK's SVD does not fail on finite input
        U, s, Wt = np.linalg.svd(M)
    e = U.T @ et
    wb = _Whitened(n, s, e, r)
    beta_min = wb.beta_min()
    if beta_min <= 0.0:
        return WhitenedResult(None, None, math.nan, math.nan, beta_min)
    G = Lp @ Wt.T
    k = s.shape[0]
    sig = np.concatenate([s * s, np.zeros(n - k)])
    if criterion == "volume":
        q = wb.volume_q()
    else:
        q = _trace_q(wb, np.sum(G * G, axis=0), sig)
    if q == 0.0:
        return WhitenedResult(None, None, 0.0, 1.0, beta_min)
    pi = 1.0 / (1.0 + q * sig)
    b = wb.beta(q)
    if not b > 0.0:  # beta_min > 0 only by round-off: inconsistent to the precision at hand
        return WhitenedResult(None, None, math.nan, math.nan, min(beta_min, b))
    w = np.zeros(n)
    w[:k] = q * s * pi[:k] * e[:k]
    Gs = G * np.sqrt(b * pi)
    Pn = Gs @ Gs.T
    center = xh + G @ w
    # rounding: beta's cancellation, then the factor, whitening, SVD and products, each
    # backward stable with an error of a modest multiple of (n + r) eps relative to the
    # unit-diagonal scaling of the result
    t2 = sum(ee / (1.0 + q * sg) for sg, ee in wb.pos)
    big = 1.0 + q * abs(wb.c0) + q * t2
    # delta's own error moves q e' diag(pi) e by at most q (2 |diag(pi)^1/2 e| dn + dn^2)
    t2 += 1.0 - wb.c0
    rel_beta = (gamma(4 * r + 2 * n + 8) * big + q * (2.0 * math.sqrt(max(t2, 0.0)) + dn) * dn) / b
    kk = (n + r + 2) ** 2
    dw = np.zeros(n)
    dw[:k] = q * s * pi[:k] * dn
    cerr = gamma(kk) * (np.abs(xh) + np.abs(G) @ np.abs(w)) + np.abs(G) @ dw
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
    return WhitenedResult(center, Pn * (1.0 + eps), q, b, beta_min, eps)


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
    from scipy.optimize import brentq  # here: scipy.optimize costs ~0.2 s to import

    return math.exp(float(brentq(dtrace_log, lo, hi, xtol=1e-13, rtol=1e-13)))


def scalar_volume_q(n: int, sigma: float, e2: float) -> float:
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


def whitened_volume_q(n: int, s: Array, e: Array, r: int) -> float:
    """The minimum-volume q of the whitened problem (singular values s, whitened e)."""
    return _Whitened(n, s, e, r).volume_q()


def compiled_fusion(P: Array, xh: Array, C: Array, V: Array, y: Array,
                    cover: float) -> WhitenedResult | None:
    """:func:`whitened_fusion` under the volume criterion as one compiled call, its cover
    scaled by ``cover`` (1; 0 only in the tamper tests), or None where the numpy path must
    decide (or an argument is not a float64 array the kernel takes)."""
    from robq_sim.kernels import kernel_path, load_kernels

    if kernel_path() != "compiled":
        return None  # the numpy path of this process

    kern = load_kernels("robq_sim.sets.filter_kernels")

    n = P.shape[0]
    xo = np.empty(n)
    Po = np.empty((n, n))
    so = np.empty(4)
    try:
        status = kern.fuse_whitened(P, xh, C, V, y, cover, xo, Po, so)
    except TypeError:
        return None
    if status != kern.OK:
        return None
    q, beta, beta_min, eps = so.tolist()
    if q == 0.0:
        return WhitenedResult(None, None, 0.0, 1.0, beta_min)
    return WhitenedResult(xo, Po, q, beta, beta_min, eps)
