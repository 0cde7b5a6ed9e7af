"""Compiled (numba) kernels of the set-membership filter: the whole n = 2 step; for any n
the prediction (``predict_n``), the scalar fusion (``fuse_scalar_n``) and the whitened
fusion of a vector reading (``fuse_whitened``).

Loaded by :func:`robq_sim.kernels.load_kernels` for ``robq_sim.estimation.setmembership``,
``robq_sim.sets.fusion`` and ``robq_sim.sets.whitened`` on the first filter step under the
volume criterion; the entry points below are its public names. Each entry point is
``@njit(cache=True)`` with an explicit signature (float64 arrays of any layout; anything
else gets a TypeError and the caller copies or takes the numpy path): the first process
compiles them and writes the machine code beside this file (or under ``NUMBA_CACHE_DIR``),
later processes load it (first compile ~16 s of CPU; loading 0.35-0.7 s, numba's import included).

``step2`` runs a whole predict + update in one call: the prediction's parameter p (the
cubic of ``setmembership._volume_parameter_2x2``, the same operations), the predicted
shape and centre with their rounding cover, then for one output the scalar fusion of
``fusion._fuse_scalar_2`` with its cover, line for line, and for more the whitened
fusion (``_fuse_w``, the compiled ``whitened.whitened_fusion``; also ``fuse_whitened`` alone).
The prediction's products are written out in scalars (numpy's 2 x 2 matmul runs in BLAS,
with another summation order and fused multiply-adds), so the predicted shape may differ
from the numpy path in its last bits; the cover bounds the rounding of the operations
performed here (docs/method.md, "The cover of the compiled n = 2 step"). numba compiles
without fast-math, so no multiply-add is contracted. Where the closed forms do not apply
(W or X singular for the cubic, a flat cover, an inconsistent reading) the kernel returns
a status and the caller takes the general path.

``out`` (length OUT_SIZE, its slots named in :mod:`robq_sim.sets.kernel_layout`): xhat (2), P row by row
(4), p, q, beta, beta_min, eps_pred, eps_fuse, inflation. After FUSE_FALLBACK (the fusion needs the
general path) it holds the prior: centre, inflated shape, p and eps_pred.

Size (over 500 lines, on purpose): one compiled unit; numba caches machine code per
module, and the entry points share their inner functions.
"""

from __future__ import annotations

import math

import numpy as np
from numba import float64, int64

from robq_sim.kernels import njit
from robq_sim.linalg import roundoff_tolerance
from robq_sim.sets.kernel_layout import (
    OUT_BETA,
    OUT_BETA_MIN,
    OUT_CENTRE,
    OUT_EPS_FUSE,
    OUT_EPS_PRED,
    OUT_INFLATION,
    OUT_P,
    OUT_Q,
    OUT_SHAPE,
    OUT_SIZE,
)

__all__ = ["BANK_CALLER", "BANK_OK", "BANK_STATE_BEYOND", "FAR_GAP", "FUSE_FALLBACK", "OK",
           "PRED_FALLBACK", "fuse_scalar_n", "fuse_whitened", "predict2", "predict_n", "step2",
           "step2_bank"]

#: Status codes: done; the prediction needs the general path (nothing written); the
#: prediction is in ``out`` and the fusion needs the general path.
OK, PRED_FALLBACK, FUSE_FALLBACK = 0, 1, 2

_U = 0.5 * np.finfo(np.float64).eps
_TOL2 = 4.0 * np.finfo(np.float64).eps  # linalg.roundoff_tolerance(2)


def _gamma(k):
    return k * _U / (1.0 - k * _U)


_G2, _G3, _G4, _G8 = _gamma(2), _gamma(3), _gamma(4), _gamma(8)


@njit(cache=True)
def _gam(k):  # pragma: no cover - compiled
    """rounding.gamma(k), compiled."""
    return k * _U / (1.0 - k * _U)

_MAT = float64[:, :]
_VEC = float64[:]


@njit(cache=True)
def _volume_root(g2, g1):  # pragma: no cover - compiled
    """minkowski.volume_root([g2, g1], 2), the same operations."""
    gmax = max(g2, g1)
    lo, hi = math.sqrt(max(min(g2, g1), 0.0)), math.sqrt(gmax)
    if hi - lo <= 1e-15 * hi:
        return hi
    p = 0.5 * (lo + hi)
    for _ in range(100):
        s1 = 0.0
        s2 = 0.0
        for gi in (g2, g1):
            r = 1.0 / (gi + p)
            s1 += r
            s2 += r * r
        f = p * (p + 1.0) * s1 - 2.0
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


@njit(cache=True)
def _volume_parameter(x00, x01, x11, w00, w01, w11):  # pragma: no cover - compiled
    """setmembership._volume_parameter_2x2, the same operations; NaN: general path."""
    if not (w00 > 0.0 and w11 > 0.0) or x00 + x11 <= 0.0:
        return math.nan
    s0, s1 = 1.0 / math.sqrt(w00), 1.0 / math.sqrt(w11)
    rho = w01 * s0 * s1
    detW = 1.0 - rho * rho
    if not detW > 1e-8:
        return math.nan
    x00, x01, x11 = x00 * s0 * s0, x01 * s0 * s1, x11 * s1 * s1
    tr = (x00 - 2.0 * rho * x01 + x11) / detW
    det = max((x00 * x11 - x01 * x01) / detW, 0.0)
    disc = math.sqrt(max(tr * tr - 4.0 * det, 0.0))
    g1 = max(0.5 * (tr + disc), 0.0)
    g2 = max(det / g1, 0.0) if g1 > 0.0 else 0.0
    if g1 <= 0.0:
        return math.nan
    sg, pg = g1 + g2, g1 * g2
    p = math.sqrt(g1)
    for _ in range(60):
        f = ((2.0 * p + sg) * p - sg) * p - 2.0 * pg
        df = (6.0 * p + 2.0 * sg) * p - sg
        if not df > 0.0:
            return _volume_root(g2, g1)
        step = f / df
        p -= step
        if abs(step) <= 4e-16 * p:
            return p
    return _volume_root(g2, g1)


@njit(cache=True)
def _cover(s00, s01, s11, e00, e01, e11, c0, c1, rel_beta):  # pragma: no cover - compiled
    """rounding.rounding_cover_2x2's definite branch, the same operations; NaN where it
    would fall back to the general cover (S flat to round-off)."""
    if s00 > 0.0 and s11 > 0.0:
        d0, d1 = math.sqrt(s00), math.sqrt(s11)
        lam = 1.0 - abs(s01) / (d0 * d1)
        if lam > _TOL2:
            eps_s = math.sqrt((e00 / s00) ** 2 + 2.0 * (e01 / (d0 * d1)) ** 2 + (e11 / s11) ** 2) / lam
            eta = math.sqrt((c0 / d0) ** 2 + (c1 / d1) ** 2) / math.sqrt(lam)
            return 2.0 * ((1.0 + rel_beta) * (1.0 + eps_s) * (1.0 + eta) ** 2 - 1.0)
    return math.nan


@njit(cache=True)
def _predict(A, B, u, P, xhat, W, cover, out):  # pragma: no cover - compiled
    """The prediction into the centre and shape slots (inflated shape), OUT_P and OUT_EPS_PRED;
    False where the general path is needed."""
    a00, a01, a10, a11 = A[0, 0], A[0, 1], A[1, 0], A[1, 1]
    p00, p11 = P[0, 0], P[1, 1]
    p01 = 0.5 * (P[0, 1] + P[1, 0])  # exact for the filter's symmetric P
    # X = (A P) A^T, entry by entry; X is symmetric by construction (x01 computed once)
    t00, t01 = a00 * p00 + a01 * p01, a00 * p01 + a01 * p11
    t10, t11 = a10 * p00 + a11 * p01, a10 * p01 + a11 * p11
    x00 = t00 * a00 + t01 * a01
    x01 = t00 * a10 + t01 * a11
    x11 = t10 * a10 + t11 * a11
    w00, w11 = W[0, 0], W[1, 1]
    w01 = 0.5 * (W[0, 1] + W[1, 0])  # exact for a symmetric W
    p = _volume_parameter(x00, x01, x11, w00, w01, w11)
    if not p > 0.0 or math.isinf(p):
        return False
    fx, fw = 1.0 + 1.0 / p, 1.0 + p
    s00 = fx * x00 + fw * w00
    s01 = fx * x01 + fw * w01
    s11 = fx * x11 + fw * w11
    m = B.shape[1]
    bu0 = 0.0
    bu1 = 0.0
    abu0 = 0.0
    abu1 = 0.0
    for j in range(m):
        bu0 += B[0, j] * u[j]
        bu1 += B[1, j] * u[j]
        abu0 += abs(B[0, j]) * abs(u[j])
        abu1 += abs(B[1, j]) * abs(u[j])
    x0, x1 = xhat[0], xhat[1]
    c0 = (a00 * x0 + a01 * x1) + bu0
    c1 = (a10 * x0 + a11 * x1) + bu1
    # cover: gamma_4 |A||P||A'| for X, times (1 + gamma_4) for fx, the product and the
    # sum: gamma_8 on the X term; (1 + p)|W| to gamma_3 (bounded by gamma_8); the centre
    # is a dot product of length 2 + m: gamma_{2 + m + 1} (|A||xhat| + |B||u|)
    b00, b01, b10, b11 = abs(a00), abs(a01), abs(a10), abs(a11)
    q00, q01, q11 = abs(p00), abs(p01), abs(p11)
    r00, r01 = b00 * q00 + b01 * q01, b00 * q01 + b01 * q11
    r10, r11 = b10 * q00 + b11 * q01, b10 * q01 + b11 * q11
    y00 = r00 * b00 + r01 * b01
    y01 = r00 * b10 + r01 * b11
    y11 = r10 * b10 + r11 * b11
    e00 = _G8 * (fx * y00 + fw * abs(w00))
    e01 = _G8 * (fx * y01 + fw * abs(w01))
    e11 = _G8 * (fx * y11 + fw * abs(w11))
    k = 3 + m
    gc = k * _U / (1.0 - k * _U)
    ce0 = gc * (b00 * abs(x0) + b01 * abs(x1) + abu0)
    ce1 = gc * (b10 * abs(x0) + b11 * abs(x1) + abu1)
    eps = _cover(s00, s01, s11, e00, e01, e11, ce0, ce1, 0.0)
    if math.isnan(eps):
        return False
    eps *= cover
    f = 1.0 + eps
    out[OUT_CENTRE] = c0
    out[OUT_CENTRE + 1] = c1
    out[OUT_SHAPE] = s00 * f
    out[OUT_SHAPE + 1] = out[OUT_SHAPE + 2] = s01 * f
    out[OUT_SHAPE + 3] = s11 * f
    out[OUT_P] = p
    out[OUT_EPS_PRED] = eps
    return True


@njit(cache=True)
def _scalar_beta_min(sigma, e2):  # pragma: no cover - compiled
    """fusion._scalar_q's smallest beta over q for a scalar reading: sigma = c'Pc / V,
    e2 = delta^2 / V (<= 0: the reading misses the prior)."""
    ae = math.sqrt(e2)
    if ae <= 1.0:
        return 1.0
    if sigma <= 0.0:
        return -math.inf
    return 1.0 - (ae - 1.0) ** 2 / sigma


@njit(cache=True)
def _scalar_rel_beta(q, d2s, rel_s, ad, e_d, S, beta):  # pragma: no cover - compiled
    """fusion._scalar_cover's bound on beta = 1 + q - delta^2 / S relative to beta: its
    own rounding, S's (rel_s) and delta's (e_d, |delta| = ad; d2s = delta^2 / S)."""
    return (_G3 * (1.0 + q) + d2s * (rel_s + _G3) + (2.0 * ad + e_d) * e_d / S) / beta


@njit(cache=True)
def _fuse(c0, c1, V, delta, xh0, xh1, p00, p01, p11, cover, out):  # pragma: no cover - compiled
    """fusion._fuse_scalar_2 line for line into the centre, shape, q, beta, beta_min and
    OUT_EPS_FUSE slots; False where
    the general path is needed (an inconsistent reading, a flat cover)."""
    pc0 = p00 * c0 + p01 * c1
    pc1 = p01 * c0 + p11 * c1
    cPc = c0 * pc0 + c1 * pc1
    sigma = max(cPc / V, 0.0)
    e2 = delta * delta / V
    beta_min = _scalar_beta_min(sigma, e2)
    if beta_min <= 0.0:
        return False
    q = 0.0 if sigma <= 0.0 else _scalar_volume_q_n(2, sigma, e2)
    if not q > 0.0:  # the reading does not shrink the volume: the prior is kept
        out[OUT_CENTRE] = xh0
        out[OUT_CENTRE + 1] = xh1
        out[OUT_SHAPE] = p00
        out[OUT_SHAPE + 1] = out[OUT_SHAPE + 2] = p01
        out[OUT_SHAPE + 3] = p11
        out[OUT_Q] = 0.0
        out[OUT_BETA] = 1.0
        out[OUT_BETA_MIN] = beta_min
        out[OUT_EPS_FUSE] = 0.0
        return True
    S = cPc + V / q
    k0, k1 = pc0 / S, pc1 / S
    beta = 1.0 + q - delta * delta / S
    if not beta > 0.0:  # inconsistent to round-off: the general path decides
        return False
    m00, m01, m10, m11 = 1.0 - k0 * c0, -k0 * c1, -k1 * c0, 1.0 - k1 * c1
    a00 = m00 * p00 + m01 * p01
    a01 = m00 * p01 + m01 * p11
    a10 = m10 * p00 + m11 * p01
    a11 = m10 * p01 + m11 * p11
    vq = V / q
    n00 = a00 * m00 + a01 * m01 + vq * k0 * k0
    n01 = 0.5 * ((a00 * m10 + a01 * m11) + (a10 * m00 + a11 * m01)) + vq * k0 * k1
    n11 = a10 * m10 + a11 * m11 + vq * k1 * k1
    ac0, ac1 = abs(c0), abs(c1)
    ap00, ap01, ap11 = abs(p00), abs(p01), abs(p11)
    pa0 = ap00 * ac0 + ap01 * ac1
    pa1 = ap01 * ac0 + ap11 * ac1
    rel_s = (_G4 * (ac0 * pa0 + ac1 * pa1) + _G2 * (abs(S) + vq)) / S
    d2s = delta * delta / S
    ad = abs(delta)
    # delta = y - c'xhat itself is within e_d = gamma_2 |c||xhat| + gamma_1 |delta| of
    # its exact value: delta^2 / S moves by at most (2 |delta| e_d + e_d^2) / S
    e_d = _G3 * (ac0 * abs(xh0) + ac1 * abs(xh1) + ad)
    rel_beta = _scalar_rel_beta(q, d2s, rel_s, ad, e_d, S, beta)
    ak0, ak1 = abs(k0), abs(k1)
    b00, b01, b10, b11 = abs(m00), abs(m01), abs(m10), abs(m11)
    t00 = b00 * ap00 + b01 * ap01
    t01 = b00 * ap01 + b01 * ap11
    t10 = b10 * ap00 + b11 * ap01
    t11 = b10 * ap01 + b11 * ap11
    u00, u01, u10, u11 = ak0 * pa0, ak0 * pa1, ak1 * pa0, ak1 * pa1
    x00 = u00 * b00 + u01 * b01
    x01 = u00 * b10 + u01 * b11
    x10 = u10 * b00 + u11 * b01
    x11 = u10 * b10 + u11 * b11
    e00 = _G8 * (t00 * b00 + t01 * b01) + _G2 * 2.0 * x00 + _G4 * vq * ak0 * ak0
    e01 = _G8 * (t00 * b10 + t01 * b11) + _G2 * (x01 + x10) + _G4 * vq * ak0 * ak1
    e11 = _G8 * (t10 * b10 + t11 * b11) + _G2 * 2.0 * x11 + _G4 * vq * ak1 * ak1
    ce0 = _G2 * (abs(xh0) + ak0 * ad) + (_G3 * pa0 / S + ak0 * rel_s) * ad + ak0 * e_d
    ce1 = _G2 * (abs(xh1) + ak1 * ad) + (_G3 * pa1 / S + ak1 * rel_s) * ad + ak1 * e_d
    sb = math.sqrt(abs(beta))
    eps = _cover(n00, n01, n11, e00, e01, e11, ce0 / sb, ce1 / sb, rel_beta)
    if math.isnan(eps):
        return False
    eps *= cover
    f = beta * (1.0 + eps)
    out[OUT_CENTRE] = xh0 + k0 * delta
    out[OUT_CENTRE + 1] = xh1 + k1 * delta
    out[OUT_SHAPE] = f * n00
    out[OUT_SHAPE + 1] = out[OUT_SHAPE + 2] = f * n01
    out[OUT_SHAPE + 3] = f * n11
    out[OUT_Q] = q
    out[OUT_BETA] = beta
    out[OUT_BETA_MIN] = beta_min
    out[OUT_EPS_FUSE] = eps
    return True


@njit(int64(_MAT, _MAT, _VEC, _MAT, _VEC, _MAT, float64, _VEC), cache=True)
def predict2(A, B, u, P, xhat, W, cover, out):  # pragma: no cover - compiled
    """The prediction alone (``SetMembershipFilter.predict`` at n = 2): OK with the centre, shape,
    OUT_P and OUT_EPS_PRED slots written, or PRED_FALLBACK. Shapes are the caller's to check."""
    return OK if _predict(A, B, u, P, xhat, W, cover, out) else PRED_FALLBACK


# --------------------------------------------------------------------------- vector reading
#: whitened.FAR_GAP (kept equal by a test)
FAR_GAP = 1e-12


@njit(cache=True)
def _beta(q, c0, sgp, eep):  # pragma: no cover - compiled
    b = 1.0 + q * c0
    for i in range(sgp.shape[0]):
        b -= eep[i] * q / (1.0 + q * sgp[i])
    return b


@njit(cache=True)
def _dvol_log(q, n, m, c0, sgp, eep):  # pragma: no cover - compiled
    """whitened._Whitened.dvol_log, the same operations."""
    beta = 1.0 + q * c0
    N = -1.0
    dN = 0.0
    sp = 0.0
    stp = 0.0
    for i in range(sgp.shape[0]):
        sg = sgp[i]
        ee = eep[i]
        pi = 1.0 / (1.0 + q * sg)
        tau = q * sg * pi
        beta -= ee * q * pi
        N += ee * q * pi * tau
        dN += 2.0 * ee * q * pi * pi * tau
        sp += pi
        stp += tau * pi
    D = n * N / beta + (n - m) + sp
    dD = n * dN / beta - n * N * (N + beta) / (beta * beta) - stp
    return D, dD


@njit(cache=True)
def _vol_gap(q, n, c0, sgp, eep):  # pragma: no cover - compiled
    """whitened._Whitened.vol_gap."""
    t = 1.0 / q
    for i in range(sgp.shape[0]):
        t -= eep[i] / (1.0 + q * sgp[i])
    if not t / c0 > -1.0:
        return math.inf
    gap = n * math.log1p(t / c0)
    for i in range(sgp.shape[0]):
        gap -= math.log1p(1.0 / (q * sgp[i]))
    return gap


@njit(cache=True)
def _log_step(x, f, df, hi):  # pragma: no cover - compiled
    """roots.root_log's Newton step on log x for f(x) with df = x f'(x), clamped to a factor
    e^4 and, while no upper bracket is known and f < 0, at least e^0.5 upwards."""
    step = -f / df if df > 0.0 else (4.0 if f < 0.0 else -4.0)
    if hi == math.inf and f < 0.0:
        step = max(step, 0.5)
    step = min(max(step, -4.0), 4.0)
    return x * math.exp(step)


@njit(cache=True)
def _bracketed(xn, lo, hi):  # pragma: no cover - compiled
    """roots.root_log's safeguard: xn if inside (lo, hi), else the bracket's geometric mean
    (or e^-4 hi, e^4 lo where one end is open)."""
    if lo < xn < hi:
        return xn
    if lo > 0.0 and hi < math.inf:
        return math.sqrt(lo * hi)
    if hi < math.inf:
        return hi * math.exp(-4.0)
    return lo * math.exp(4.0)


@njit(cache=True)
def _log_converged(x, xn, lo, hi):  # pragma: no cover - compiled
    """roots.root_log's stop: the step below 1e-13 in log, or the bracket within 4e-16."""
    return abs(math.log(xn / x)) <= 1e-13 or (lo > 0.0 and hi <= lo * (1.0 + 4e-16))


@njit(cache=True)
def _root_log(q, n, m, c0, sgp, eep, use_far, q_far):  # pragma: no cover - compiled
    """roots.root_log on _dvol_log, with far(q) = 0 <= vol_gap(q) <= FAR_GAP when use_far."""
    lo, hi = 0.0, math.inf
    for _ in range(400):
        f, df = _dvol_log(q, n, m, c0, sgp, eep)
        if f > 0.0:
            hi = q
        elif f < 0.0:
            lo = q
            if use_far:
                g = _vol_gap(q, n, c0, sgp, eep)
                if 0.0 <= g <= FAR_GAP:
                    return q
        else:
            return q
        qn = _log_step(q, f, df, hi)
        if f < 0.0 and hi == math.inf and use_far and q_far < math.inf:
            qn = max(qn, q_far)
            q_far = math.inf
        qn = _bracketed(qn, lo, hi)
        if _log_converged(q, qn, lo, hi):
            return qn
        if qn > 1e300 or qn < 1e-300:
            return q
        q = qn
    return q


@njit(cache=True)
def _scalar_volume_q_n(n, sigma, e2):  # pragma: no cover - compiled
    """whitened.scalar_volume_q for any n."""
    cc = -(1.0 + n * (e2 - 1.0) / sigma)
    if cc >= 0.0:
        return 0.0
    bc = 2.0 * n - 1.0 - sigma + e2
    ac = (n - 1.0) * sigma
    if ac == 0.0:
        return -cc / bc if bc > 0.0 else math.inf
    disc = math.sqrt(bc * bc - 4.0 * ac * cc)
    return (-bc + disc) / (2.0 * ac) if bc <= 0.0 else (-2.0 * cc) / (bc + disc)


@njit(cache=True)
def _chol(S, L):  # pragma: no cover - compiled
    """Lower Cholesky factor of S into L; False unless every pivot ratio L_ii^2 / S_ii is
    above 2 k eps (linalg.cholesky_lower's test). Kept apart from the control kernel's
    factor on purpose: that one accepts any positive pivot (its callers certify the result
    afterwards), this one decides "not definite" by what double precision resolves."""
    k = S.shape[0]
    for j in range(k):
        s = S[j, j]
        for p in range(j):
            s -= L[j, p] * L[j, p]
        if not (s > 0.0 and s / S[j, j] > 2.0 * k * 2.220446049250313e-16):
            return False
        d = math.sqrt(s)
        L[j, j] = d
        for i in range(j + 1, k):
            t = S[i, j]
            for p in range(j):
                t -= L[i, p] * L[j, p]
            L[i, j] = t / d
    return True


@njit(cache=True)
def _lower_solve(L, b):  # pragma: no cover - compiled
    """L^-1 b for lower-triangular L and b (k,) or (k, c), by forward substitution."""
    k = L.shape[0]
    x = np.empty_like(b)
    for c in range(b.shape[1]):
        for i in range(k):
            t = b[i, c]
            for p in range(i):
                t -= L[i, p] * x[p, c]
            x[i, c] = t / L[i, i]
    return x


@njit(cache=True)
def _keep_prior(P, xh, beta_min, xo, Po, so):  # pragma: no cover - compiled
    """q = 0 (the reading does not shrink the set): the prior into xo, Po; so = (0, 1,
    beta_min, 0)."""
    n = P.shape[0]
    for i in range(n):
        xo[i] = xh[i]
        for j in range(n):
            Po[i, j] = P[i, j]
    so[0] = 0.0
    so[1] = 1.0
    so[2] = beta_min
    so[3] = 0.0


@njit(cache=True)
def _whiten_reading(P, xh, C, V, y):  # pragma: no cover - compiled
    """The reading in the whitened basis: the Cholesky factors Lp of P and Lv of V, M =
    Lv^-1 C Lp, the whitened innovation et = Lv^-1 (y - C xh) and dn, a bound on et's
    error from the rounding of delta (|Lv^-1| |d delta|). ok is False where a factor fails
    (P or V not numerically definite)."""
    n = P.shape[0]
    r = C.shape[0]
    Lp = np.zeros((n, n))
    Lv = np.zeros((r, r))
    M = np.zeros((r, n))
    et = np.zeros(r)
    if not _chol(P, Lp) or not _chol(V, Lv):
        return False, Lp, M, et, 0.0
    delta = np.empty((r, 1))
    dd = np.empty(r)  # bound on the rounding of delta
    for i in range(r):
        t = 0.0
        a = 0.0
        for j in range(n):
            t += C[i, j] * xh[j]
            a += abs(C[i, j]) * abs(xh[j])
        delta[i, 0] = y[i] - t
        dd[i] = _gam(n + 1) * (a + abs(delta[i, 0]))
    CL = np.zeros((r, n))
    for i in range(r):
        for j in range(n):
            t = 0.0
            for p in range(j, n):
                t += C[i, p] * Lp[p, j]
            CL[i, j] = t
    M = np.ascontiguousarray(_lower_solve(Lv, CL))
    et = _lower_solve(Lv, delta)[:, 0]
    Li = _lower_solve(Lv, np.eye(r))
    dn2 = 0.0
    for i in range(r):
        t = 0.0
        for j in range(i + 1):
            t += abs(Li[i, j]) * dd[j]
        dn2 += t * t
    return True, Lp, M, et, math.sqrt(dn2)


@njit(cache=True)
def _whitened_weights(s, e, k, r):  # pragma: no cover - compiled
    """whitened._Whitened: from the singular values s (k) of M and the rotated innovation e
    (r), the resolved weights sgp = s_i^2 > 0 with their eep = e_i^2 (m of them), c0 = 1 -
    the innovation outside the resolved directions, ee = |e|^2 and sum s_i^2."""
    m = 0
    for i in range(k):
        if s[i] * s[i] > 0.0:
            m += 1
    sgp = np.empty(m)
    eep = np.empty(m)
    j = 0
    c0s = 0.0
    ee = 0.0
    sig_sum = 0.0
    for i in range(r):
        e2 = e[i] * e[i]
        ee += e2
        sg = s[i] * s[i] if i < k else 0.0
        if i < k:
            sig_sum += sg
        if sg > 0.0:
            sgp[j] = sg
            eep[j] = e2
            j += 1
        else:
            c0s += e2
    return m, sgp, eep, 1.0 - c0s, ee, sig_sum


@njit(cache=True)
def _beta_min_w(m, sgp, eep, c0, ee):  # pragma: no cover - compiled
    """whitened.beta_min: the smallest beta over q > 0 (Newton from the side where the
    derivative's root lies, 200 steps at most); -inf for an inconsistent reading."""
    if ee <= 1.0:
        return 1.0
    if c0 < 0.0:
        return -math.inf
    if c0 == 0.0:
        return 0.0
    rc = math.sqrt(c0)
    q0 = 0.0
    for i in range(m):
        if eep[i] > c0:
            q0 = max(q0, (math.sqrt(eep[i]) / rc - 1.0) / sgp[i])
    if not q0 > 0.0:
        mx = 1.0
        if m > 0:
            mx = sgp[0]
            for i in range(m):
                mx = max(mx, sgp[i])
        q0 = 1.0 / mx
    qb = q0
    for _ in range(200):
        f = c0
        df = 0.0
        for i in range(m):
            pi = 1.0 / (1.0 + qb * sgp[i])
            f -= eep[i] * pi * pi
            df += 2.0 * eep[i] * sgp[i] * pi * pi * pi
        if not (f < 0.0 and df > 0.0):
            break
        step = -f / df
        qb += step
        if step <= 1e-15 * qb:
            break
    return _beta(qb, c0, sgp, eep)


@njit(cache=True)
def _volume_q_w(n, m, sgp, eep, c0, ee):  # pragma: no cover - compiled
    """whitened.volume_q for a reading that shrinks the volume: the root of the volume
    criterion's derivative in log q, started at the scalar closed form; bracketed from
    above by the gap to the far root when every direction is resolved (m = n) and the
    derivative at infinity is negative."""
    sg_max = 0.0
    for i in range(m):
        sg_max = max(sg_max, sgp[i])
    q0 = _scalar_volume_q_n(n, sg_max, ee) if sg_max > 0.0 else 1.0
    if not (0.0 < q0 < math.inf):
        q0 = 1.0 / sg_max if sg_max > 0.0 else 1.0
    if m != n:
        return _root_log(q0, n, m, c0, sgp, eep, False, math.inf)
    L = 0.0
    for i in range(m):
        L += 1.0 / sgp[i]
    t = 0.0
    for i in range(m):
        t += eep[i] / sgp[i]
    L += n * (t - 1.0) / c0
    if L >= 0.0:
        return _root_log(q0, n, m, c0, sgp, eep, False, math.inf)
    return _root_log(q0, n, m, c0, sgp, eep, True, -2.0 * L / FAR_GAP)


@njit(cache=True)
def _fused_shape(Lp, Wt, s, e, k, q, b):  # pragma: no cover - compiled
    """The fused set before the cover: G = Lp Wt', pi_i = 1 / (1 + q s_i^2), the whitened
    step w, and Pn = G diag(b pi) G'."""
    n = Lp.shape[0]
    G = np.zeros((n, n))
    for i in range(n):
        for jj in range(n):
            t = 0.0
            for p in range(i + 1):
                t += Lp[i, p] * Wt[jj, p]
            G[i, jj] = t
    pi = np.empty(n)
    w = np.zeros(n)
    for i in range(n):
        sg = s[i] * s[i] if i < k else 0.0
        pi[i] = 1.0 / (1.0 + q * sg)
        if i < k:
            w[i] = q * s[i] * pi[i] * e[i]
    Gs = np.empty((n, n))
    for jj in range(n):
        f = math.sqrt(b * pi[jj])
        for i in range(n):
            Gs[i, jj] = G[i, jj] * f
    Pn = np.empty((n, n))
    for i in range(n):
        for jj in range(i + 1):
            t = 0.0
            for p in range(n):
                t += Gs[i, p] * Gs[jj, p]
            Pn[i, jj] = t
            Pn[jj, i] = t
    return G, pi, w, Pn


@njit(cache=True)
def _fusion_cover(xh, G, pi, w, Pn, s, k, r, m, sgp, eep, c0, q, b, dn):  # pragma: no cover - compiled
    """The rounding cover of the whitened fusion (whitened.whitened_fusion): beta's
    cancellation, the factors, the SVD and the products, and the rounding of delta
    (|Lv^-1| |d delta| in the whitened basis). Returns eps, or -1.0 where the cover is
    flat (a diagonal entry of Pn not positive, or Pn's scaled smallest eigenvalue below
    what double precision resolves): the general path decides."""
    n = Pn.shape[0]
    t2 = 0.0
    for i in range(m):
        t2 += eep[i] / (1.0 + q * sgp[i])
    big = 1.0 + q * abs(c0) + q * t2
    t2 += 1.0 - c0
    rel_beta = (_gam(4 * r + 2 * n + 8) * big + q * (2.0 * math.sqrt(max(t2, 0.0)) + dn) * dn) / b
    kk = (n + r + 2) ** 2
    gk = _gam(kk)
    dg = np.empty(n)
    for i in range(n):
        if not Pn[i, i] > 0.0:
            return -1.0
        dg[i] = math.sqrt(Pn[i, i])
    if n == 1:
        lam = 1.0
    elif n == 2:
        s0, s1 = 1.0 / math.sqrt(Pn[0, 0]), 1.0 / math.sqrt(Pn[1, 1])
        lam = 1.0 - abs((Pn[0, 1] + Pn[1, 0]) * 0.5 * (s0 * s1))
    else:
        D = np.empty((n, n))
        for i in range(n):
            for jj in range(n):
                D[i, jj] = Pn[i, jj] / (dg[i] * dg[jj])
        lam = np.linalg.eigvalsh(D)[0]
    if not lam > 2.0 * n * 2.220446049250313e-16:
        return -1.0
    eta2 = 0.0
    for i in range(n):
        t = 0.0
        for jj in range(n):
            dw = q * s[jj] * pi[jj] * dn if jj < k else 0.0
            t += abs(G[i, jj]) * (abs(w[jj]) * gk + dw)
        ce = gk * abs(xh[i]) + t
        eta2 += (ce / dg[i]) ** 2
    eta = math.sqrt(eta2) / math.sqrt(lam)
    return 2.0 * ((1.0 + rel_beta) * (1.0 + gk * n / lam) * (1.0 + eta) ** 2 - 1.0)


@njit(cache=True)
def _fuse_w(P, xh, C, V, y, cover, xo, Po, so):  # pragma: no cover - compiled
    """whitened.whitened_fusion under the volume criterion: the fusion of E(xh, P) (n) with
    {x : (y - Cx)' V^-1 (y - Cx) <= 1} (r) in the whitened basis, Cholesky factors and
    forward substitution written out, LAPACK's SVD (numba's np.linalg.svd), beta_min, q
    and the cover line for line. Writes the centre xo (n,), the inflated shape Po (n, n)
    and so = (q, beta, beta_min, eps). Returns OK; FUSE_FALLBACK where the general path
    must decide (P not numerically definite, V not definite, beta_min <= 0, a flat result).
    q = 0 (the reading does not shrink the volume) returns the prior."""
    n = P.shape[0]
    r = C.shape[0]
    ok, Lp, M, et, dn = _whiten_reading(P, xh, C, V, y)
    if not ok:
        return FUSE_FALLBACK
    U, s, Wt = np.linalg.svd(M)
    k = s.shape[0]
    e = np.zeros(r)
    for i in range(r):
        t = 0.0
        for j in range(r):
            t += U[j, i] * et[j]
        e[i] = t
    m, sgp, eep, c0, ee, sig_sum = _whitened_weights(s, e, k, r)
    beta_min = _beta_min_w(m, sgp, eep, c0, ee)
    if beta_min <= 0.0:
        return FUSE_FALLBACK
    if n * (1.0 - ee) - sig_sum >= 0.0:  # q = 0: the reading does not shrink the volume
        _keep_prior(P, xh, beta_min, xo, Po, so)
        return OK
    q = _volume_q_w(n, m, sgp, eep, c0, ee)
    if not q > 0.0:
        return FUSE_FALLBACK
    b = _beta(q, c0, sgp, eep)
    if not b > 0.0:  # inconsistent to round-off: the general path decides
        return FUSE_FALLBACK
    G, pi, w, Pn = _fused_shape(Lp, Wt, s, e, k, q, b)
    eps = _fusion_cover(xh, G, pi, w, Pn, s, k, r, m, sgp, eep, c0, q, b, dn)
    if eps < 0.0:
        return FUSE_FALLBACK
    eps *= cover
    f = 1.0 + eps
    for i in range(n):
        t = 0.0
        for jj in range(n):
            t += G[i, jj] * w[jj]
        xo[i] = xh[i] + t
        for jj in range(n):
            Po[i, jj] = Pn[i, jj] * f
    so[0] = q
    so[1] = b
    so[2] = beta_min
    so[3] = eps
    return OK


@njit(int64(_MAT, _VEC, _MAT, _MAT, _VEC, float64, _VEC, _MAT, _VEC), cache=True)
def fuse_whitened(P, xh, C, V, y, cover, xo, Po, so):  # pragma: no cover - compiled
    """The whitened fusion alone (fusion.fuse_measurement with r >= 2): see _fuse_w."""
    return _fuse_w(P, xh, C, V, y, cover, xo, Po, so)


@njit(int64(_MAT, _MAT, _VEC, _MAT, _VEC, _MAT, _MAT, _MAT, _VEC, float64, _VEC), cache=True)
def step2(A, B, u, P, xhat, W, C, V, y, cover, out):  # pragma: no cover - compiled
    """Predict + update at n = 2 into ``out`` (module docstring): the scalar fusion for
    r = 1, the whitened one (_fuse_w) for r >= 2. PRED_FALLBACK also for a shape other
    than A, P, W (2, 2), B (2, m), u (m,), xhat (2,), C (r, 2), V (r, r), y (r,) or a
    non-finite y (the general path names the error)."""
    r = y.shape[0]
    if (A.shape[0] != 2 or A.shape[1] != 2 or P.shape[0] != 2 or P.shape[1] != 2
            or W.shape[0] != 2 or W.shape[1] != 2 or B.shape[0] != 2 or u.shape[0] != B.shape[1]
            or xhat.shape[0] != 2 or r < 1 or C.shape[0] != r or C.shape[1] != 2
            or V.shape[0] != r or V.shape[1] != r):
        return PRED_FALLBACK
    for i in range(r):
        if not math.isfinite(y[i]):
            return PRED_FALLBACK
    if not _predict(A, B, u, P, xhat, W, cover, out):
        return PRED_FALLBACK
    if r > 1:  # a vector reading: the whitened fusion on the prior in out
        Pp = np.empty((2, 2))
        Pp[0, 0] = out[OUT_SHAPE]
        Pp[0, 1] = out[OUT_SHAPE + 1]
        Pp[1, 0] = out[OUT_SHAPE + 2]
        Pp[1, 1] = out[OUT_SHAPE + 3]
        xp = out[OUT_CENTRE:OUT_CENTRE + 2].copy()
        xo = np.empty(2)
        Po = np.empty((2, 2))
        so = np.empty(4)
        if _fuse_w(Pp, xp, C, V, y, cover, xo, Po, so) != OK:
            return FUSE_FALLBACK
        out[OUT_CENTRE] = xo[0]
        out[OUT_CENTRE + 1] = xo[1]
        out[OUT_SHAPE] = Po[0, 0]
        out[OUT_SHAPE + 1] = Po[0, 1]
        out[OUT_SHAPE + 2] = Po[1, 0]
        out[OUT_SHAPE + 3] = Po[1, 1]
        out[OUT_Q] = so[0]
        out[OUT_BETA] = so[1]
        out[OUT_BETA_MIN] = so[2]
        out[OUT_EPS_FUSE] = so[3]
        out[OUT_INFLATION] = (1.0 + out[OUT_EPS_PRED]) * (1.0 + out[OUT_EPS_FUSE]) - 1.0
        return OK
    c0, c1 = C[0, 0], C[0, 1]
    x0, x1 = out[OUT_CENTRE], out[OUT_CENTRE + 1]
    delta = y[0] - (c0 * x0 + c1 * x1)
    if not _fuse(c0, c1, V[0, 0], delta, x0, x1, out[OUT_SHAPE], out[OUT_SHAPE + 1],
                 out[OUT_SHAPE + 3], cover, out):
        return FUSE_FALLBACK
    out[OUT_INFLATION] = (1.0 + out[OUT_EPS_PRED]) * (1.0 + out[OUT_EPS_FUSE]) - 1.0
    return OK


# --------------------------------------------------------------------------- any n
@njit(cache=True)
def _volume_parameter_ab(a, b):  # pragma: no cover - compiled
    """minkowski.volume_parameter on the balanced weights (a, b), the same iteration
    (roots.root_log on F(p) = sum (b p^2 - a) / (a + p b), F' p)."""
    k = a.shape[0]
    anyb = False
    anya = False
    gmin = math.inf
    gmax = 0.0
    for i in range(k):
        if a[i] > 0.0 or b[i] > 0.0:
            anyb = anyb or b[i] > 0.0
            anya = anya or a[i] > 0.0
            if a[i] > 0.0 and b[i] > 0.0:
                g = a[i] / b[i]
                gmin = min(gmin, g)
                gmax = max(gmax, g)
    if not anyb:
        return math.inf
    if not anya:
        return 0.0
    p = math.exp(0.25 * (math.log(gmin) + math.log(gmax))) if gmax > 0.0 else 1.0
    lo, hi = 0.0, math.inf
    for _ in range(400):
        f = 0.0
        df = 0.0
        for i in range(k):
            ai, bi = a[i], b[i]
            if ai > 0.0 or bi > 0.0:
                den = ai + p * bi
                f += (bi * p * p - ai) / den
                df += (bi * bi * p * p + 2.0 * ai * bi * p + ai * bi) / (den * den)
        df = p * df
        if f > 0.0:
            hi = p
        elif f < 0.0:
            lo = p
        else:
            return p
        pn = _bracketed(_log_step(p, f, df, hi), lo, hi)
        if _log_converged(p, pn, lo, hi):
            return pn
        if pn > 1e300 or pn < 1e-300:
            return p
        p = pn
    return p


@njit(cache=True)
def _apat(A, P):  # pragma: no cover - compiled
    """X = A P A' in loops, symmetric by construction (the lower triangle mirrored)."""
    n = P.shape[0]
    T = np.zeros((n, n))  # A P
    for i in range(n):
        for j in range(n):
            t = 0.0
            for k in range(n):
                t += A[i, k] * P[k, j]
            T[i, j] = t
    X = np.empty((n, n))
    for i in range(n):
        for j in range(i + 1):
            t = 0.0
            for k in range(n):
                t += T[i, k] * A[j, k]
            X[i, j] = t
            X[j, i] = t
    return X


@njit(cache=True)
def _pencil_p(X, W):  # pragma: no cover - compiled
    """p in the balanced basis of the pencil (X, W) (minkowski.pencil_weights, every
    direction kept; LAPACK's eigh twice, then minkowski.volume_parameter's iteration), or
    -1.0 where the general path decides (W or X zero, a direction of X + W below
    round-off, no finite positive p)."""
    n = X.shape[0]
    tX = 0.0
    tW = 0.0
    for i in range(n):
        tX += X[i, i]
        tW += W[i, i]
    if not (tX > 0.0 and tW > 0.0):
        return -1.0
    s = np.empty(n)
    for i in range(n):
        z = X[i, i] + W[i, i]
        if not z > 0.0:
            return -1.0
        s[i] = 1.0 / math.sqrt(z)
    Xs = np.empty((n, n))
    Ys = np.empty((n, n))
    Z = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            Xs[i, j] = X[i, j] * s[i] * s[j]
            Ys[i, j] = 0.5 * (W[i, j] + W[j, i]) * s[i] * s[j]
    for i in range(n):
        for j in range(n):
            Z[i, j] = 0.5 * ((Xs[i, j] + Ys[i, j]) + (Xs[j, i] + Ys[j, i]))
    w, Q = np.linalg.eigh(Z)
    if not w[0] > 2.0 * n * 2.220446049250313e-16 * w[n - 1]:
        return -1.0
    Tb = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            Tb[i, j] = Q[i, j] / math.sqrt(w[j])
    Y2 = Tb.T @ Ys @ Tb
    Y2 = 0.5 * (Y2 + Y2.T)
    bw, Vb = np.linalg.eigh(Y2)
    TV = Tb @ Vb
    XTV = Xs @ TV
    aw = np.empty(n)
    bb = np.empty(n)
    for i in range(n):
        t = 0.0
        for j in range(n):
            t += TV[j, i] * XTV[j, i]
        aw[i] = max(t, 0.0)
        bb[i] = max(bw[i], 0.0)
    p = _volume_parameter_ab(aw, bb)
    if not (p > 0.0) or math.isinf(p):
        return -1.0
    return p


@njit(cache=True)
def _predict_cover(A, B, u, P, xhat, W, So, fx, fw, xo):  # pragma: no cover - compiled
    """The centre A xhat + B u into xo and the prediction's cover (gamma_{2n+4} on the
    shape, gamma_{n+m+1} on the centre; docs/method.md) for the shape So, or -1.0 where
    the general path decides (a flat So)."""
    n = P.shape[0]
    m = B.shape[1]
    Ta = np.zeros((n, n))  # |A||P|
    for i in range(n):
        for j in range(n):
            t = 0.0
            for k in range(n):
                t += abs(A[i, k]) * abs(P[k, j])
            Ta[i, j] = t
    g = _gam(2 * n + 4)
    gc = _gam(n + m + 1)
    d = np.empty(n)
    for i in range(n):
        if not So[i, i] > 0.0:
            return -1.0
        d[i] = math.sqrt(So[i, i])
    D = np.empty((n, n))
    e2 = 0.0
    for i in range(n):
        for j in range(n):
            t = 0.0
            for k in range(n):
                t += Ta[i, k] * abs(A[j, k])
            eij = g * (fx * t + fw * abs(W[i, j]))
            e2 += (eij / (d[i] * d[j])) ** 2
            D[i, j] = So[i, j] / (d[i] * d[j])
    lam = np.linalg.eigvalsh(D)[0]
    if not lam > 2.0 * n * 2.220446049250313e-16:
        return -1.0
    c2 = 0.0
    for i in range(n):
        c = 0.0
        ca = 0.0
        for k in range(n):
            c += A[i, k] * xhat[k]
            ca += abs(A[i, k]) * abs(xhat[k])
        for j in range(m):
            c += B[i, j] * u[j]
            ca += abs(B[i, j]) * abs(u[j])
        xo[i] = c
        c2 += (gc * ca / d[i]) ** 2
    eps_s = math.sqrt(e2) / lam
    eta = math.sqrt(c2) / math.sqrt(lam)
    return 2.0 * ((1.0 + eps_s) * (1.0 + eta) ** 2 - 1.0)


@njit(int64(_MAT, _MAT, _VEC, _MAT, _VEC, _MAT, float64, _VEC, _MAT, _VEC), cache=True)
def predict_n(A, B, u, P, xhat, W, cover, xo, So, so):  # pragma: no cover - compiled
    """SetMembershipFilter.predict at any n under the volume criterion: X = A P A' (loops,
    symmetric by construction), p in the balanced basis of the pencil (X, W) (LAPACK's eigh
    twice, then minkowski.volume_parameter's iteration), S = (1 + 1/p) X + (1 + p) W, the
    centre, and the cover of the general path (gamma_{2n+4} on the shape, gamma_{n+m+1} on
    the centre; docs/method.md). Writes xo (n,), the inflated So (n, n), so = (p, eps).
    PRED_FALLBACK where the general path decides (W or X zero, a direction of X + W below
    round-off, a flat S)."""
    n = P.shape[0]
    X = _apat(A, P)
    p = _pencil_p(X, W)
    if p < 0.0:
        return PRED_FALLBACK
    fx, fw = 1.0 + 1.0 / p, 1.0 + p
    for i in range(n):
        for j in range(i + 1):
            v = fx * X[i, j] + fw * (0.5 * (W[i, j] + W[j, i]))
            So[i, j] = v
            So[j, i] = v
    eps = _predict_cover(A, B, u, P, xhat, W, So, fx, fw, xo)
    if eps < 0.0:
        return PRED_FALLBACK
    eps *= cover
    f = 1.0 + eps
    for i in range(n):
        for j in range(n):
            So[i, j] = So[i, j] * f
    so[0] = p
    so[1] = eps
    return OK


@njit(cache=True)
def _scalar_terms(P, xh, C):  # pragma: no cover - compiled
    """For the scalar reading c = C[0]: P c and |P||c|, c'P c and |c|'|P||c|, c'xh and
    |c|'|xh| (the products and the bounds on their rounding)."""
    n = P.shape[0]
    Pc = np.empty(n)
    Pca = np.empty(n)
    cPc = 0.0
    cPa = 0.0
    cx = 0.0
    cxa = 0.0
    for i in range(n):
        t = 0.0
        ta = 0.0
        for j in range(n):
            t += P[i, j] * C[0, j]
            ta += abs(P[i, j]) * abs(C[0, j])
        Pc[i] = t
        Pca[i] = ta
        cx += C[0, i] * xh[i]
        cxa += abs(C[0, i]) * abs(xh[i])
    for i in range(n):
        cPc += C[0, i] * Pc[i]
        cPa += abs(C[0, i]) * Pca[i]
    return Pc, Pca, cPc, cPa, cx, cxa


@njit(cache=True)
def _joseph(P, C, K, beta, vq):  # pragma: no cover - compiled
    """The Joseph product beta ((I - K c') P (I - K c')' + vq K K'), symmetrised, with M =
    I - K c' and |M||P| for the cover."""
    n = P.shape[0]
    M = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            M[i, j] = (1.0 if i == j else 0.0) - K[i] * C[0, j]
    MP = np.empty((n, n))
    MaPa = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            t = 0.0
            ta = 0.0
            for k in range(n):
                t += M[i, k] * P[k, j]
                ta += abs(M[i, k]) * abs(P[k, j])
            MP[i, j] = t
            MaPa[i, j] = ta
    Pn = np.empty((n, n))
    for i in range(n):
        for j in range(i + 1):
            t1 = 0.0
            t2 = 0.0
            for k in range(n):
                t1 += MP[i, k] * M[j, k]
                t2 += MP[j, k] * M[i, k]
            v = beta * (0.5 * ((t1 + vq * K[i] * K[j]) + (t2 + vq * K[j] * K[i])))
            Pn[i, j] = v
            Pn[j, i] = v
    return M, MaPa, Pn


@njit(cache=True)
def _scalar_fusion_cover(xh, K, M, MaPa, Pn, Pca, cPa, cxa, S, vq, q, beta,
                         delta):  # pragma: no cover - compiled
    """fusion._scalar_cover: the rounding cover of the scalar fusion, or -1.0 where the
    general path decides (a flat result)."""
    n = Pn.shape[0]
    rel_s = (_gam(2 * n) * cPa + _G2 * (abs(S) + vq)) / S
    d2s = delta * delta / S
    ad = abs(delta)
    e_d = _gam(n + 1) * (cxa + ad)
    rel_beta = _scalar_rel_beta(q, d2s, rel_s, ad, e_d, S, beta)
    g = _gam(2 * n + 4)
    gk = _gam(n + 1)
    dg = np.empty(n)
    for i in range(n):
        if not Pn[i, i] > 0.0:
            return -1.0
        dg[i] = math.sqrt(Pn[i, i])
    D = np.empty((n, n))
    e2s = 0.0
    for i in range(n):
        for j in range(n):
            mpm = 0.0
            xij = 0.0
            xji = 0.0
            for k in range(n):
                mpm += MaPa[i, k] * abs(M[j, k])
                xij += abs(K[i]) * Pca[k] * abs(M[j, k])
                xji += abs(K[j]) * Pca[k] * abs(M[i, k])
            eij = abs(beta) * (g * mpm + _G2 * (xij + xji) + _G4 * vq * abs(K[i]) * abs(K[j]))
            e2s += (eij / (dg[i] * dg[j])) ** 2
            D[i, j] = Pn[i, j] / (dg[i] * dg[j])
    lam = np.linalg.eigvalsh(D)[0]
    if not lam > 2.0 * n * 2.220446049250313e-16:
        return -1.0
    c2 = 0.0
    for i in range(n):
        ak = abs(K[i])
        dK = gk * Pca[i] / S + ak * rel_s
        ce = _G2 * (abs(xh[i]) + ak * ad) + dK * ad + ak * e_d
        c2 += (ce / dg[i]) ** 2
    eps_s = math.sqrt(e2s) / lam
    eta = math.sqrt(c2) / math.sqrt(lam)
    return 2.0 * ((1.0 + rel_beta) * (1.0 + eps_s) * (1.0 + eta) ** 2 - 1.0)


@njit(int64(_MAT, _VEC, _MAT, _MAT, _VEC, float64, _VEC, _MAT, _VEC), cache=True)
def fuse_scalar_n(P, xh, C, V, y, cover, xo, Po, so):  # pragma: no cover - compiled
    """fusion._fuse_scalar (the closed form of a scalar reading, Joseph product) and its
    cover fusion._scalar_cover at any n >= 2, written out. Writes xo, the inflated Po and
    so = (q, beta, beta_min, eps); q = 0 keeps the prior. FUSE_FALLBACK where the general
    path decides (an inconsistent reading, a flat result)."""
    n = P.shape[0]
    Pc, Pca, cPc, cPa, cx, cxa = _scalar_terms(P, xh, C)
    Vs = V[0, 0]
    delta = y[0] - cx
    sigma = max(cPc / Vs, 0.0)
    e2 = delta * delta / Vs
    beta_min = _scalar_beta_min(sigma, e2)
    if beta_min <= 0.0:
        return FUSE_FALLBACK
    q = 0.0 if sigma <= 0.0 else _scalar_volume_q_n(n, sigma, e2)
    if math.isinf(q):
        return FUSE_FALLBACK
    if not q > 0.0:
        _keep_prior(P, xh, beta_min, xo, Po, so)
        return OK
    S = cPc + Vs / q
    K = np.empty(n)
    for i in range(n):
        K[i] = Pc[i] / S
    beta = 1.0 + q - delta * delta / S
    if not beta > 0.0:
        return FUSE_FALLBACK
    vq = Vs / q
    M, MaPa, Pn = _joseph(P, C, K, beta, vq)
    eps = _scalar_fusion_cover(xh, K, M, MaPa, Pn, Pca, cPa, cxa, S, vq, q, beta, delta)
    if eps < 0.0:
        return FUSE_FALLBACK
    eps *= cover
    f = 1.0 + eps
    for i in range(n):
        xo[i] = xh[i] + K[i] * delta
        for j in range(n):
            Po[i, j] = Pn[i, j] * f
    so[0] = q
    so[1] = beta
    so[2] = beta_min
    so[3] = eps
    return OK


# --------------------------------------------------------------------------- a bank of loops
#: ``step2_bank``'s return codes: every step done and every check passed; a loop's true
#: state beyond its limit (nothing updated); some loop's step or check left to the caller.
BANK_OK, BANK_STATE_BEYOND, BANK_CALLER = 0, 1, 2

_T3 = float64[:, :, :]
#: ``ellipsoid.closed_form_2x2``'s constants: the unit round-off and the pivot ratio
#: below which the closed form does not decide
_UR = 0.5 * np.finfo(np.float64).eps
_PIVOT_SURE_2 = 4.0 * roundoff_tolerance(2)


@njit(cache=True)
def _inside_2x2(s00, s01, s11, d0, d1, limit):  # pragma: no cover - compiled
    """``Ellipsoid.contains``' verdict for one point at n = 2 by ``closed_form_2x2`` (the
    same operations in the same order): 1.0 inside (d' S^-1 d <= limit), 0.0 outside, -1.0
    where the closed form does not decide (the general path would)."""
    if not (s00 > 0.0 and s11 > 0.0):
        return -1.0
    l00 = math.sqrt(s00)
    l10 = s01 / l00
    piv = s11 - l10 * l10
    if not piv > _PIVOT_SURE_2 * s11:
        return -1.0
    l11 = math.sqrt(piv)
    z0 = d0 / l00
    r1 = d1 - l10 * z0
    z1 = r1 / l11
    val = z0 * z0 + z1 * z1
    dz0 = 8.0 * _UR * abs(z0)
    dz1 = abs(z1) * (32.0 * _UR * s11 / piv + 4.0 * _UR) + 32.0 * _UR * (abs(d1) + abs(l10 * z0)) / l11
    err = 2.0 * (2.0 * abs(z0) * dz0 + dz0 * dz0 + 2.0 * abs(z1) * dz1 + dz1 * dz1 + 4.0 * _UR * val)
    if abs(val - limit) <= err or not math.isfinite(val):
        return -1.0
    return 1.0 if val <= limit else 0.0


@njit(cache=True)
def _beyond(v, limit):  # pragma: no cover - compiled
    """The runner's divergence test of a vector: not (|v_i| <= limit) for some i (NaN too)."""
    for i in range(v.shape[0]):
        if not abs(v[i]) <= limit:
            return True
    return False


@njit(int64(_T3, _T3, _MAT, _T3, _MAT, _T3, _T3, _T3, _MAT, _MAT, _VEC, float64, float64, _MAT,
            _MAT, _T3), cache=True)
def step2_bank(A, B, U, P, xhat, W, C, V, Y, x, limit, cover, inside_limit, out, xo,
               Po):  # pragma: no cover - compiled
    """The filter steps of a bank of n = 2 loops with the runner's divergence checks.

    First every loop's true state x[j] against limit[j] (max |x_i| <= limit, False for
    NaN), in loop order: BANK_STATE_BEYOND at the first that fails, nothing updated.
    Then, in loop order, ``step2(A[j], B[j], U[j], P[j], xhat[j], W[j], C[j], V[j], Y[j],
    cover, out[j])``, the same call on the same numbers, its status written after the
    slots it fills (``out[j, OUT_SIZE]``; out is (L, OUT_SIZE + 2)); a done step's centre
    and shape are copied into xo[j] and Po[j] and checked as the runner checks them (max
    |xhat_i| and sqrt(|max P_ii|), NaN when a diagonal entry is, against limit[j]).
    ``out[j, OUT_SIZE + 1]`` is whether x[j] lies in the new set E(xo[j], Po[j]) as
    ``Ellipsoid.contains(x[j], rtol)`` decides it in closed form (``inside_limit`` = 1 +
    rtol): 1.0, 0.0, or -1.0 where the closed form leaves it to the general path.
    Returns BANK_OK when every step is done and within its limit, else BANK_CALLER: the
    caller steps the loops whose status is not OK and decides the checks."""
    if out.shape[1] != OUT_SIZE + 2:
        raise ValueError("out: expected OUT_SIZE + 2 columns")
    L = A.shape[0]
    for j in range(L):
        if _beyond(x[j], limit[j]):
            return BANK_STATE_BEYOND
    ret = BANK_OK
    for j in range(L):
        s = step2(A[j], B[j], U[j], P[j], xhat[j], W[j], C[j], V[j], Y[j], cover, out[j])
        out[j, OUT_SIZE] = s
        if s != OK:
            ret = BANK_CALLER
            continue
        xo[j, 0] = out[j, OUT_CENTRE]
        xo[j, 1] = out[j, OUT_CENTRE + 1]
        Po[j, 0, 0] = out[j, OUT_SHAPE]
        Po[j, 0, 1] = out[j, OUT_SHAPE + 1]
        Po[j, 1, 0] = out[j, OUT_SHAPE + 2]
        Po[j, 1, 1] = out[j, OUT_SHAPE + 3]
        d0, d1 = Po[j, 0, 0], Po[j, 1, 1]
        dmax = math.nan if (d0 != d0 or d1 != d1) else max(d0, d1)
        if _beyond(xo[j], limit[j]) or not math.sqrt(abs(dmax)) <= limit[j]:
            ret = BANK_CALLER
        out[j, OUT_SIZE + 1] = _inside_2x2(Po[j, 0, 0], Po[j, 0, 1], Po[j, 1, 1],
                                           x[j, 0] - xo[j, 0], x[j, 1] - xo[j, 1], inside_limit)
    return ret
