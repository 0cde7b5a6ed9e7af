"""Compiled (numba) kernels of the fast Theorem-1 solve in the whitened k x k form.

Private to ``robq_sim.control.fast``, imported on its first solve. Each function is
``@njit(cache=True)``: the first process compiles and writes the machine code beside this
file (or under ``NUMBA_CACHE_DIR``); later processes load it (first compile ~36 s of CPU;
loading ~0.35 s after numba's import). The algebra is the one of ``fast._KernelW`` (the
plain-LAPACK reference kernel), written out as loops (in scalars at k = 2, the same sums
in the same order), ``solve`` runs the whole certified solve (a port of ``fast._core``),
and ``control_step`` a whole control step, in one call:
  S(tau) = Wh/tau1 + Xh/tau2 (feasibility: lambda_max(S) <= 1),
  S~(tau) = Wt/tau1 + Xt/tau2, y = (I - S~)^-1 c, f = tau1 + tau2 + y'S~c.
Shapes: Wh, Wt, Xh, Xt (k, k); c, wc = Wt c, xc = Xt c (k,).

Size (over 500 lines, on purpose): one compiled unit. numba caches machine code per module,
and these kernels call one another, so splitting them would compile and cache them twice.
"""

from __future__ import annotations

import math

import numpy as np

from robq_sim.kernels import njit

__all__ = ["boundary_point", "control_bank", "control_step", "evaluate", "lmax", "per_step", "prepare",
           "prepare_factor", "solve_control", "whiten", "whiten_q"]

#: Return codes of ``evaluate``.
OK, INFEASIBLE, DOMAIN = 0, 1, 2


@njit(cache=True)
def _chol(M, L):  # pragma: no cover - compiled
    """Lower Cholesky factor of the symmetric M into L; False unless M is positive definite.
    (Any positive pivot passes: the certificate checks the step afterwards; the filter
    kernels' factor, which decides definiteness by the pivot ratio, is kept apart on purpose.)"""
    k = M.shape[0]
    for j in range(k):
        s = M[j, j]
        for p in range(j):
            s -= L[j, p] * L[j, p]
        if not s > 0.0:
            return False
        d = math.sqrt(s)
        L[j, j] = d
        for i in range(j + 1, k):
            t = M[i, j]
            for p in range(j):
                t -= L[i, p] * L[j, p]
            L[i, j] = t / d
    return True


@njit(cache=True)
def _chol_solve(L, b, x):  # pragma: no cover - compiled
    """x = (L L')^-1 b for lower-triangular L."""
    k = L.shape[0]
    for i in range(k):
        t = b[i]
        for p in range(i):
            t -= L[i, p] * x[p]
        x[i] = t / L[i, i]
    for i in range(k - 1, -1, -1):
        t = x[i]
        for p in range(i + 1, k):
            t -= L[p, i] * x[p]
        x[i] = t / L[i, i]


@njit(cache=True)
def _quad(M, a, b):  # pragma: no cover - compiled
    """a' M b."""
    k = M.shape[0]
    s = 0.0
    for i in range(k):
        t = 0.0
        for j in range(k):
            t += M[i, j] * b[j]
        s += a[i] * t
    return s


@njit(cache=True)
def _mm(A, B):  # pragma: no cover - compiled
    """A @ B by loops (small matrices: no BLAS call overhead)."""
    r, k = A.shape
    c = B.shape[1]
    out = np.zeros((r, c))
    for i in range(r):
        for p in range(k):
            a = A[i, p]
            if a != 0.0:
                for j in range(c):
                    out[i, j] += a * B[p, j]
    return out


@njit(cache=True)
def _mtm(A, B):  # pragma: no cover - compiled
    """A' @ B by loops."""
    k, r = A.shape
    c = B.shape[1]
    out = np.zeros((r, c))
    for p in range(k):
        for i in range(r):
            a = A[p, i]
            if a != 0.0:
                for j in range(c):
                    out[i, j] += a * B[p, j]
    return out


@njit(cache=True)
def _congruence(E, P):  # pragma: no cover - compiled
    """E P E' (symmetrised: the mean of it and its transpose) for E (r, k), P (k, k)."""
    EP = _mm(E, P)
    r = E.shape[0]
    k = E.shape[1]
    out = np.empty((r, r))
    for i in range(r):
        for j in range(r):
            s = 0.0
            for p in range(k):
                s += EP[i, p] * E[j, p]
            out[i, j] = s
    for i in range(r):
        for j in range(i):
            v = 0.5 * (out[i, j] + out[j, i])
            out[i, j] = v
            out[j, i] = v
    return out


@njit(cache=True)
def _dot(a, b):  # pragma: no cover - compiled
    """a'b by a loop (no BLAS call: ~0.1 us each at these sizes)."""
    s = 0.0
    for i in range(a.shape[0]):
        s += a[i] * b[i]
    return s


@njit(cache=True)
def _mv(A, x):  # pragma: no cover - compiled
    r, k = A.shape
    out = np.zeros(r)
    for i in range(r):
        s = 0.0
        for p in range(k):
            s += A[i, p] * x[p]
        out[i] = s
    return out


@njit(cache=True)
def _mtv(A, x):  # pragma: no cover - compiled
    k, r = A.shape
    out = np.zeros(r)
    for p in range(k):
        xp = x[p]
        for i in range(r):
            out[i] += A[p, i] * xp
    return out


@njit(cache=True)
def _jacobi(S):  # pragma: no cover - compiled
    """Eigenvalues (unsorted) and eigenvectors (columns) of the symmetric S by cyclic
    Jacobi rotations, to full relative accuracy; S is not modified."""
    k = S.shape[0]
    A = S.copy()
    V = np.eye(k)
    for _sweep in range(60):
        off = 0.0
        diag = 0.0
        for i in range(k):
            diag += A[i, i] * A[i, i]
            for j in range(i + 1, k):
                off += A[i, j] * A[i, j]
        if off <= 1e-34 * diag or off == 0.0:
            break
        for p in range(k - 1):
            for q in range(p + 1, k):
                apq = A[p, q]
                if apq == 0.0:
                    continue
                app, aqq = A[p, p], A[q, q]
                theta = (aqq - app) / (2.0 * apq)
                t = (1.0 if theta >= 0.0 else -1.0) / (abs(theta) + math.sqrt(theta * theta + 1.0))
                c = 1.0 / math.sqrt(t * t + 1.0)
                s = t * c
                for r in range(k):
                    arp, arq = A[r, p], A[r, q]
                    A[r, p] = c * arp - s * arq
                    A[r, q] = s * arp + c * arq
                for r in range(k):
                    apr, aqr = A[p, r], A[q, r]
                    A[p, r] = c * apr - s * aqr
                    A[q, r] = s * apr + c * aqr
                A[p, q] = 0.0
                A[q, p] = 0.0
                for r in range(k):
                    vrp, vrq = V[r, p], V[r, q]
                    V[r, p] = c * vrp - s * vrq
                    V[r, q] = s * vrp + c * vrq
    w = np.empty(k)
    for i in range(k):
        w[i] = A[i, i]
    return w, V


@njit(cache=True)
def _evaluate2(K, C, i1, i2, feas_tol, check, hess):  # pragma: no cover - compiled
    """``evaluate`` for k = 2 in scalars: the same Cholesky factorisations, solves and sums,
    without the loops and the work arrays (the n = 2 loops of the paper and the arm)."""
    Wh, Wt, Xh, Xt = K[0], K[1], K[2], K[3]
    t1 = 1.0 / i1 if i1 > 0.0 else 0.0
    t2 = 1.0 / i2 if i2 > 0.0 else 0.0
    if check:  # (1 + feas_tol) I - S positive definite
        c = 1.0 + feas_tol
        m00 = c - (Wh[0, 0] * i1 + Xh[0, 0] * i2)
        if not m00 > 0.0:
            return INFEASIBLE, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
        l10 = -(Wh[1, 0] * i1 + Xh[1, 0] * i2) / math.sqrt(m00)
        if not (c - (Wh[1, 1] * i1 + Xh[1, 1] * i2)) - l10 * l10 > 0.0:
            return INFEASIBLE, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    # I - S~ = L L'
    a00 = 1.0 - (Wt[0, 0] * i1 + Xt[0, 0] * i2)
    if not a00 > 0.0:
        return DOMAIN, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    l00 = math.sqrt(a00)
    l10 = -(Wt[1, 0] * i1 + Xt[1, 0] * i2) / l00
    d = (1.0 - (Wt[1, 1] * i1 + Xt[1, 1] * i2)) - l10 * l10
    if not d > 0.0:
        return DOMAIN, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    l11 = math.sqrt(d)
    c0, c1 = C[0, 0], C[0, 1]
    v0 = c0 / l00
    v1 = (c1 - l10 * v0) / l11
    y1 = v1 / l11
    y0 = (v0 - l10 * y1) / l00
    term = y0 * (C[1, 0] * i1 + C[2, 0] * i2) + y1 * (C[1, 1] * i1 + C[2, 1] * i2)
    f = t1 + t2 + term
    p0 = (Wt[0, 0] * y0 + Wt[0, 1] * y1) * i1
    p1 = (Wt[1, 0] * y0 + Wt[1, 1] * y1) * i1
    q0 = (Xt[0, 0] * y0 + Xt[0, 1] * y1) * i2
    q1 = (Xt[1, 0] * y0 + Xt[1, 1] * y1) * i2
    ya = y0 * p0 + y1 * p1
    yb = y0 * q0 + y1 * q1
    g1, g2 = t1 - ya, t2 - yb
    if not hess:
        return OK, f, g1, g2, 0.0, 0.0, 0.0
    v0 = p0 / l00
    v1 = (p1 - l10 * v0) / l11
    sp1 = v1 / l11
    sp0 = (v0 - l10 * sp1) / l00
    v0 = q0 / l00
    v1 = (q1 - l10 * v0) / l11
    sq1 = v1 / l11
    sq0 = (v0 - l10 * sq1) / l00
    gpp = p0 * sp0 + p1 * sp1
    gpq = p0 * sq0 + p1 * sq1
    gqq = q0 * sq0 + q1 * sq1
    return OK, f, g1, g2, t1 + ya + 2.0 * gpp, 2.0 * gpq, t2 + yb + 2.0 * gqq


@njit(cache=True)
def _lmax2(K, i1, i2):  # pragma: no cover - compiled
    """``lmax`` for k = 2 in closed form: lambda_max = mean + hypot(half difference,
    off-diagonal), a sum of two non-negative terms for the PSD S (full relative accuracy);
    the top eigenvector by the stable one of its two formulas (e1 where S is isotropic, as
    the Jacobi sweep gives)."""
    Wh, Xh = K[0], K[2]
    a00, a01, a11 = Wh[0, 0] * i1, Wh[0, 1] * i1, Wh[1, 1] * i1
    s00 = a00 + Xh[0, 0] * i2
    s01 = a01 + Xh[0, 1] * i2
    s11 = a11 + Xh[1, 1] * i2
    hd = 0.5 * (s00 - s11)
    d = math.hypot(hd, s01)
    lam = 0.5 * (s00 + s11) + d
    if i1 == 0.0:
        return lam, 0.0
    if not lam > 0.0:
        return lam, 0.5
    if hd >= 0.0:
        v0, v1 = hd + d, s01
    else:
        v0, v1 = s01, d - hd
    nv = v0 * v0 + v1 * v1
    if nv == 0.0:
        v0, v1, nv = 1.0, 0.0, 1.0
    return lam, (a00 * v0 * v0 + 2.0 * a01 * v0 * v1 + a11 * v1 * v1) / (nv * lam)


@njit(cache=True)
def evaluate(K, C, i1, i2, feas_tol, check, hess):  # pragma: no cover - compiled
    """(code, f, g1, g2, h11, h12, h22) at 1/tau = (i1, i2) (0 for an absent block);
    K = [Wh, Wt, Xh, Xt] (4, k, k), C = [c, wc, xc] (3, k) as made by ``per_step``.

    g = df/dtheta, h its Hessian in theta = log tau (only when ``hess``). ``check``: first
    test lambda_max(S) <= 1 + feas_tol by a Cholesky factorisation (code INFEASIBLE if not).
    code DOMAIN when I - S~ is not positive definite.
    """
    if K.shape[1] == 2:
        return _evaluate2(K, C, i1, i2, feas_tol, check, hess)
    return _evaluate_k(K, C, i1, i2, feas_tol, check, hess)


@njit(cache=True)
def _evaluate_k(K, C, i1, i2, feas_tol, check, hess):  # pragma: no cover - compiled
    """``evaluate`` for any k, by loops."""
    Wh, Wt, Xh, Xt = K[0], K[1], K[2], K[3]
    c, wc, xc = C[0], C[1], C[2]
    k = Wt.shape[0]
    M = np.empty((k, k))
    L = np.zeros((k, k))
    t1 = 1.0 / i1 if i1 > 0.0 else 0.0
    t2 = 1.0 / i2 if i2 > 0.0 else 0.0
    if check:
        for i in range(k):
            for j in range(k):
                M[i, j] = -(Wh[i, j] * i1 + Xh[i, j] * i2)
            M[i, i] += 1.0 + feas_tol
        if not _chol(M, L):
            return INFEASIBLE, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    for i in range(k):
        for j in range(k):
            M[i, j] = -(Wt[i, j] * i1 + Xt[i, j] * i2)
        M[i, i] += 1.0
    if not _chol(M, L):
        return DOMAIN, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    y = np.empty(k)
    _chol_solve(L, c, y)
    term = 0.0
    for i in range(k):
        term += y[i] * (wc[i] * i1 + xc[i] * i2)
    f = t1 + t2 + term
    p = np.empty(k)
    q = np.empty(k)
    for i in range(k):
        s1 = 0.0
        s2 = 0.0
        for j in range(k):
            s1 += Wt[i, j] * y[j]
            s2 += Xt[i, j] * y[j]
        p[i] = s1 * i1
        q[i] = s2 * i2
    ya = 0.0
    yb = 0.0
    for i in range(k):
        ya += y[i] * p[i]
        yb += y[i] * q[i]
    g1, g2 = t1 - ya, t2 - yb
    if not hess:
        return OK, f, g1, g2, 0.0, 0.0, 0.0
    sp = np.empty(k)
    sq = np.empty(k)
    _chol_solve(L, p, sp)
    _chol_solve(L, q, sq)
    gpp = 0.0
    gpq = 0.0
    gqq = 0.0
    for i in range(k):
        gpp += p[i] * sp[i]
        gpq += p[i] * sq[i]
        gqq += q[i] * sq[i]
    return OK, f, g1, g2, t1 + ya + 2.0 * gpp, 2.0 * gpq, t2 + yb + 2.0 * gqq


@njit(cache=True)
def lmax(K, i1, i2):  # pragma: no cover - compiled
    """(lambda_max(S), alpha = v'(Wh i1) v / lambda_max) for the top unit eigenvector v."""
    if K.shape[1] == 2:
        return _lmax2(K, i1, i2)
    return _lmax_k(K, i1, i2)


@njit(cache=True)
def _lmax_k(K, i1, i2):  # pragma: no cover - compiled
    """``lmax`` for any k, by cyclic Jacobi."""
    Wh, Xh = K[0], K[2]
    k = Wh.shape[0]
    S = np.empty((k, k))
    for i in range(k):
        for j in range(k):
            S[i, j] = Wh[i, j] * i1 + Xh[i, j] * i2
    w, V = _jacobi(S)
    top = 0
    for i in range(1, k):
        if w[i] > w[top]:
            top = i
    lam = w[top]
    if i1 == 0.0:
        return lam, 0.0
    if not lam > 0.0:
        return lam, 0.5
    v = np.ascontiguousarray(V[:, top])
    return lam, _quad(Wh, v, v) * i1 / lam


@njit(cache=True)
def whiten(L, A, B, R, W):  # pragma: no cover - compiled
    """From a factor L (n, k) of Q = L L': (ok, Lt = L'A, E = N'L'A, Wh = L'WL, Wt = N'Wh N,
    U = L'B, N, Bt = U'U + R, Bt^{-1/2}, Bt^-1 U'), N the Cholesky factor of
    Qr = I - U Bt^-1 U'. ok False when Bt or Qr is not numerically positive definite."""
    k = L.shape[1]
    m = B.shape[1]
    Lt = _mtm(L, A)
    U = _mtm(L, B)
    Bt = _mtm(U, U) + R
    Bt = 0.5 * (Bt + Bt.T)
    w, V = _jacobi(Bt)
    ok = True
    for p in range(m):
        ok = ok and w[p] > 0.0
    Bi = np.zeros((m, m))
    if ok:
        for i in range(m):
            for j in range(m):
                s = 0.0
                for p in range(m):
                    s += V[i, p] * V[j, p] / math.sqrt(w[p])
                Bi[i, j] = s
    UtBt = _mm(_mm(Bi, Bi), np.ascontiguousarray(U.T))
    Qr = np.eye(k) - _mm(U, UtBt)
    Qr = 0.5 * (Qr + Qr.T)
    N = np.zeros((k, k))
    if ok:
        ok = _chol(Qr, N)
    Wh = _congruence(np.ascontiguousarray(L.T), W)
    Nt = np.ascontiguousarray(N.T)
    Wt = _congruence(Nt, Wh)
    E = _mm(Nt, Lt)
    return ok, Lt, E, Wh, Wt, U, N, Bt, Bi, UtBt


@njit(cache=True)
def cholesky(Q):  # pragma: no cover - compiled
    """(ok, lower Cholesky factor of Q)."""
    L = np.zeros(Q.shape)
    ok = _chol(0.5 * (Q + Q.T), L)
    return ok, L


@njit(cache=True)
def per_step(Lt, E, Wh, Wt, P, xhat):  # pragma: no cover - compiled
    """(K = [Wh, Wt, Xh, Xt], C = [c, wc, xc], ah, p2, tr2) with Xh = Lt P Lt', Xt = E P E',
    c = E xhat, wc = Wt c, xc = Xt c, ah = Lt xhat; p2 whether Xh != 0, tr2 its trace."""
    k = Wh.shape[0]
    K = np.empty((4, k, k))
    K[0] = Wh
    K[1] = Wt
    K[2] = _congruence(Lt, P)
    K[3] = _congruence(E, P)
    C = np.empty((3, k))
    C[0] = _mv(E, xhat)
    C[1] = _mv(Wt, C[0])
    C[2] = _mv(K[3], C[0])
    p2 = False
    tr2 = 0.0
    for i in range(k):
        tr2 += K[2, i, i]
        for j in range(k):
            p2 = p2 or K[2, i, j] != 0.0
    return K, C, _mv(Lt, xhat), p2, tr2


@njit(cache=True)
def solve_control(K, C, N, U, UtBt, Bi, ah, i1, i2):  # pragma: no cover - compiled
    """(ok, u, z, const) at 1/tau = (i1, i2): y = (I - S~)^-1 c, u = -Bt^-1 U'(ah + S N y),
    z = -Bt^{-1/2} U' S N y, const = |ah|^2 - b'Bt^-1 b with b = U'ah."""
    Wh, Wt, Xh, Xt = K[0], K[1], K[2], K[3]
    c = C[0]
    k = Wt.shape[0]
    b = _mtv(U, ah)
    const = _dot(ah, ah) - _dot(b, _mv(UtBt, ah))
    SNy = np.zeros(k)
    if i1 != 0.0 or i2 != 0.0:
        M = np.empty((k, k))
        L = np.zeros((k, k))
        for i in range(k):
            for j in range(k):
                M[i, j] = -(Wt[i, j] * i1 + Xt[i, j] * i2)
            M[i, i] += 1.0
        if not _chol(M, L):
            return False, np.zeros(U.shape[1]), np.zeros(U.shape[1]), const
        y = np.empty(k)
        _chol_solve(L, c, y)
        Ny = _mv(N, y)
        SNy = _mv(Wh, Ny) * i1 + _mv(Xh, Ny) * i2
    u = -_mv(UtBt, ah + SNy)
    z = -_mv(Bi, _mtv(U, SNy))
    return True, u, z, const


@njit(cache=True)
def whiten_q(A, B, Q, R, W):  # pragma: no cover - compiled
    """``whiten`` with L the Cholesky factor of Q; (False, ...) also when Q is not definite
    (the caller then passes an exact square factor of the singular Q to ``whiten``)."""
    L = np.zeros(Q.shape)
    if not _chol(0.5 * (Q + Q.T), L):
        z = np.zeros((1, 1))
        return False, z, z, z, z, z, z, z, z, z
    return whiten(L, A, B, R, W)


@njit(cache=True)
def boundary_point(K, C, r, p1, p2, feas_tol):  # pragma: no cover - compiled
    """The point of the boundary curve lambda_max(S) = 1 at r = log(tau1/tau2):
    (code, t1, t2, alpha, f, g1, g2, dphi/dr = (1 - alpha) g1 - alpha g2)."""
    e = math.exp(r)
    lam, alpha = lmax(K, 1.0 / e if p1 else 0.0, 1.0 if p2 else 0.0)
    if not p1:
        alpha = 0.0
    t1, t2 = lam * e, lam
    code, f, g1, g2, _, _, _ = evaluate(K, C, 1.0 / t1 if p1 else 0.0, 1.0 / t2 if p2 else 0.0,
                                        feas_tol, False, False)
    return code, t1, t2, alpha, f, g1, g2, (1.0 - alpha) * g1 - alpha * g2


# --------------------------------------------------------------------------- the driver
# A compiled port of fast._core / _solve_2d / _solve_1d / _newton_2d / _boundary_search /
# _certify for this kernel (same steps, same constants; failures are return codes).
#: Status codes of ``solve`` (fast.STATUS_NAMES maps them to the words of _core).
S_OPTIMAL, S_MAX_ITER, S_DOMAIN, S_HESSIAN, S_LINE_SEARCH, S_ROUNDS = 0, 1, 2, 3, 4, 5
S_NOT_FINITE, S_INFEASIBLE, S_INACCURATE = 6, 7, 8
_BOUNDARY_ROUNDS = 4
_BLOCKED_RESTART = 6


@njit(cache=True)
def _inv(t, present):  # pragma: no cover - compiled
    return 1.0 / t if present else 0.0


@njit(cache=True)
def _newton(K, C, p1, p2, t1, t2, cnt, cap, stop, feas_tol):  # pragma: no cover - compiled
    """fast._newton_2d: (code, cnt, e1, e2, f, g1, g2, blocked_out, r)."""
    th1, th2 = math.log(t1), math.log(t2)
    code, f, g1, g2, h11, h12, h22 = evaluate(K, C, _inv(t1, p1), _inv(t2, p2), feas_tol,
                                              False, True)
    if code:
        return S_DOMAIN, cnt, 0.0, 0.0, 0.0, 0.0, 0.0, False, 0.0
    e1, e2 = t1, t2
    blocked = 0
    while True:
        cnt += 1
        if cnt > cap:
            return S_MAX_ITER, cnt, 0.0, 0.0, 0.0, 0.0, 0.0, False, 0.0
        det = h11 * h22 - h12 * h12
        if not det > 0.0:
            return S_HESSIAN, cnt, 0.0, 0.0, 0.0, 0.0, 0.0, False, 0.0
        d1 = -(h22 * g1 - h12 * g2) / det
        d2 = -(h11 * g2 - h12 * g1) / det
        dec = -(g1 * d1 + g2 * d2)
        af = abs(f)
        if dec <= 1e-24 * af:
            return S_OPTIMAL, cnt, e1, e2, f, g1, g2, False, 0.0
        a = 1.0
        found = False
        n1 = n2 = x1 = x2 = 0.0
        fn = gn1 = gn2 = hn11 = hn12 = hn22 = 0.0
        for _ in range(60):
            n1, n2 = th1 + a * d1, th2 + a * d2
            x1, x2 = math.exp(n1), math.exp(n2)
            code, fn, gn1, gn2, hn11, hn12, hn22 = evaluate(K, C, _inv(x1, p1), _inv(x2, p2),
                                                            feas_tol, True, True)
            if code == DOMAIN:
                return S_DOMAIN, cnt, 0.0, 0.0, 0.0, 0.0, 0.0, False, 0.0
            if code == OK:
                if fn <= f - 1e-4 * a * dec or (dec <= 1e-14 * af and fn <= f + 1e-14 * af):
                    found = True
                    break
            elif a == 1.0:
                blocked += 1
                if blocked == stop:
                    return S_OPTIMAL, cnt, e1, e2, f, g1, g2, True, n1 - n2
            a *= 0.5
        if not found:
            return S_LINE_SEARCH, cnt, 0.0, 0.0, 0.0, 0.0, 0.0, False, 0.0
        if a == 1.0:
            blocked = 0
        th1, th2, e1, e2 = n1, n2, x1, x2
        f, g1, g2, h11, h12, h22 = fn, gn1, gn2, hn11, hn12, hn22
        if dec <= 1e-12 * abs(f) and a == 1.0:
            return S_OPTIMAL, cnt, e1, e2, f, g1, g2, False, 0.0


@njit(cache=True)
def _bsearch(K, C, p1, p2, r0, step0, cnt, cap, feas_tol):  # pragma: no cover - compiled
    """fast._boundary_search: (code, cnt, t1, t2, alpha, f, g1, g2, dphi)."""
    z = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    cnt += 1
    if cnt > cap:
        return S_MAX_ITER, cnt, z
    P0 = boundary_point(K, C, r0, p1, p2, feas_tol)
    if P0[0]:
        return S_DOMAIN, cnt, z
    P0t = (P0[1], P0[2], P0[3], P0[4], P0[5], P0[6], P0[7])
    if P0t[6] < 0.0:
        lo, Plo = r0, P0t
        step = step0
        while True:
            cnt += 1
            if cnt > cap:
                return S_MAX_ITER, cnt, z
            hi = r0 + step
            Ph = boundary_point(K, C, hi, p1, p2, feas_tol)
            if Ph[0]:
                return S_DOMAIN, cnt, z
            Phi = (Ph[1], Ph[2], Ph[3], Ph[4], Ph[5], Ph[6], Ph[7])
            if Phi[6] >= 0.0:
                break
            lo, Plo = hi, Phi
            step *= 2.0
    else:
        hi, Phi = r0, P0t
        step = step0
        while True:
            cnt += 1
            if cnt > cap:
                return S_MAX_ITER, cnt, z
            lo = r0 - step
            Pl = boundary_point(K, C, lo, p1, p2, feas_tol)
            if Pl[0]:
                return S_DOMAIN, cnt, z
            Plo = (Pl[1], Pl[2], Pl[3], Pl[4], Pl[5], Pl[6], Pl[7])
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
        cnt += 1
        if cnt > cap:
            return S_MAX_ITER, cnt, z
        if dhi != dlo:
            r = (lo * dhi - hi * dlo) / (dhi - dlo)
        else:
            r = 0.5 * (lo + hi)
        if not lo < r < hi:
            r = 0.5 * (lo + hi)
        Pp = boundary_point(K, C, r, p1, p2, feas_tol)
        if Pp[0]:
            return S_DOMAIN, cnt, z
        P = (Pp[1], Pp[2], Pp[3], Pp[4], Pp[5], Pp[6], Pp[7])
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
    return S_OPTIMAL, cnt, best


@njit(cache=True)
def _natural(tr1, tr2):  # pragma: no cover - compiled
    s1, s2 = math.sqrt(tr1), math.sqrt(tr2)
    return 2.0 * s1 * (s1 + s2), 2.0 * s2 * (s1 + s2)


@njit(cache=True)
def _solve2(K, C, tr1, tr2, cap, has_warm, w_active, w1, w2, feas_tol):  # pragma: no cover
    """fast._solve_2d: (code, cnt, t1, t2, nu, f, g1, g2, active)."""
    p1 = p2 = True
    cnt = 0
    step0 = 1.0
    have_inner = False
    i1 = i2 = 0.0
    r0 = 0.0
    if has_warm and w_active:
        r0, step0 = math.log(w1 / w2), 0.05
    else:
        if has_warm and lmax(K, 1.0 / w1, 1.0 / w2)[0] < 1.0:
            t1, t2 = w1, w2
        else:
            t1, t2 = _natural(tr1, tr2)
        code, cnt, t1, t2, f, g1, g2, hit, r0 = _newton(K, C, p1, p2, t1, t2, cnt, cap, 2,
                                                         feas_tol)
        if code:
            return code, cnt, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, False
        if not hit:
            return S_OPTIMAL, cnt, t1, t2, 0.0, f, g1, g2, False
        have_inner, i1, i2 = True, t1, t2
    for _ in range(_BOUNDARY_ROUNDS):
        code, cnt, best = _bsearch(K, C, p1, p2, r0, step0, cnt, cap, feas_tol)
        if code == S_DOMAIN:
            if have_inner:
                t1, t2 = i1, i2
            else:
                t1, t2 = _natural(tr1, tr2)
            code, cnt, t1, t2, f, g1, g2, hit, r0 = _newton(K, C, p1, p2, t1, t2, cnt, cap, 0,
                                                             feas_tol)
            if code:
                return code, cnt, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, False
            return S_OPTIMAL, cnt, t1, t2, 0.0, f, g1, g2, False
        if code:
            return code, cnt, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, False
        t1, t2, alpha, f, g1, g2 = best[0], best[1], best[2], best[3], best[4], best[5]
        nu = (alpha * g1 + (1.0 - alpha) * g2) / (alpha * alpha + (1.0 - alpha) ** 2)
        if nu >= 0.0:
            return S_OPTIMAL, cnt, t1, t2, nu, f, g1, g2, True
        s = math.exp(0.25)
        code, cnt, t1, t2, f, g1, g2, hit, r0 = _newton(K, C, p1, p2, t1 * s, t2 * s, cnt, cap,
                                                         _BLOCKED_RESTART, feas_tol)
        if code:
            return code, cnt, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, False
        if not hit:
            return S_OPTIMAL, cnt, t1, t2, 0.0, f, g1, g2, False
        have_inner, i1, i2 = True, t1, t2
        step0 = 0.25
    return S_ROUNDS, cnt, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, False


@njit(cache=True)
def _solve1(K, C, p1, p2, cap, feas_tol):  # pragma: no cover - compiled
    """fast._solve_1d: (code, cnt, t1, t2, nu, f, g1, g2, active)."""
    cnt = 0
    first = p1
    lam0 = lmax(K, 1.0 if p1 else 0.0, 1.0 if p2 else 0.0)[0]
    tb = lam0
    cnt += 1
    if cnt > cap:
        return S_MAX_ITER, cnt, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, False
    t1, t2 = (tb, 0.0) if first else (0.0, tb)
    code, f, g1, g2, h11, _, h22 = evaluate(K, C, _inv(t1, p1), _inv(t2, p2), feas_tol, False,
                                            True)
    if code:
        return S_DOMAIN, cnt, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, False
    g, h = (g1, h11) if first else (g2, h22)
    if g >= 0.0:
        return S_OPTIMAL, cnt, t1, t2, g, f, (g if first else 0.0), (0.0 if first else g), True
    lo = th = math.log(tb)
    hi = math.inf
    while True:
        cnt += 1
        if cnt > cap:
            return S_MAX_ITER, cnt, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, False
        step = -g / h if h > 0.0 else 1.0
        new = th + step
        if not (lo < new < hi):
            new = 0.5 * (lo + hi) if hi < math.inf else th + max(1.0, 2.0 * abs(step))
        t = math.exp(new)
        t1, t2 = (t, 0.0) if first else (0.0, t)
        code, f, g1, g2, h11, _, h22 = evaluate(K, C, _inv(t1, p1), _inv(t2, p2), feas_tol,
                                                False, True)
        if code:
            return S_DOMAIN, cnt, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, False
        g, h = (g1, h11) if first else (g2, h22)
        if g < 0.0:
            lo = new
        else:
            hi = new
        done = abs(new - th) <= 1e-13 * max(1.0, abs(new)) or abs(g) <= 1e-15 * abs(f)
        th = new
        if done:
            break
    t = math.exp(th)
    t1, t2 = (t, 0.0) if first else (0.0, t)
    return S_OPTIMAL, cnt, t1, t2, 0.0, f, (g if first else 0.0), (0.0 if first else g), False


@njit(cache=True)
def solve(K, C, p1, p2, tr1, tr2, tol, cap, has_warm, w_active, w1, w2,
          feas_tol):  # pragma: no cover - compiled
    """fast._core for this kernel: (t1, t2, lam, gap, iterations, code, active, feas)."""
    nan = math.nan
    if not p1 and not p2:
        if cap < 1:
            return 0.0, 0.0, nan, math.inf, 0, S_MAX_ITER, False, 0.0
        return 0.0, 0.0, 0.0, 0.0, 0, S_OPTIMAL, False, 0.0
    if p1 and p2:
        code, cnt, t1, t2, nu, f, g1, g2, active = _solve2(K, C, tr1, tr2, cap, has_warm,
                                                          w_active, w1, w2, feas_tol)
    else:
        code, cnt, t1, t2, nu, f, g1, g2, active = _solve1(K, C, p1, p2, cap, feas_tol)
    if code:
        return nan, nan, nan, math.inf, cnt, code, False, nan
    lam, alpha = lmax(K, 1.0 / t1 if p1 else 0.0, 1.0 / t2 if p2 else 0.0)
    if not p1:
        alpha = 0.0
    # fast._certify
    L = f + nu * (lam - 1.0)
    d1 = (g1 - nu * lam * alpha) / t1 if p1 else 0.0
    d2 = (g2 - nu * lam * (1.0 - alpha)) / t2 if p2 else 0.0
    base = -(d1 * t1 if p1 else 0.0) - (d2 * t2 if p2 else 0.0)
    low = min(0.0, d1 * f if p1 else 0.0, d2 * f if p2 else 0.0)
    gap = f - (L + base + low)
    if not (math.isfinite(f) and math.isfinite(gap)):
        code = S_NOT_FINITE
    elif lam > 1.0 + feas_tol:
        code = S_INFEASIBLE
    elif gap > tol * abs(f) or gap < -1e-12 * abs(f):
        code = S_INACCURATE
    return t1, t2, f, max(gap, 0.0), cnt, code, active, lam


# --------------------------------------------------------------------------- one call per step
# The whole control step in one compiled call: the (A, B, Q, R, W)-only arrays of ``whiten``
# packed into one flat array (made once per model by ``prepare`` / ``prepare_factor``), the
# warm start and the settings in a small state array that the call itself updates, and
# ``control_step`` = ``per_step`` + ``solve`` + ``solve_control`` writing into one output
# array: the Python side passes five arrays and reads one (each argument crossing the
# boundary costs ~0.1 us, each returned tuple element more).
#: Header of a pack: k, n, m, p1 (Wh != 0), tr1 (trace Wh); then Lt (k, n), E (k, n),
#: Wh (k, k), Wt (k, k), U (k, m), N (k, k), Bi (m, m), UtBt (m, k), row-major.
PACK_HEAD = 5
#: The state array: has_warm, warm_active, warm_tau1, warm_tau2 (the last certified solve
#: with both tau positive; has_warm 0 otherwise), tol, max_iter, feas_tol.
STATE_SIZE = 7
#: Output of ``control_step``: t1, t2, lam, gap, iterations, code, active, feas, bound, u, z.
OUT_HEAD = 9


@njit(cache=True)
def _pack(Lt, E, Wh, Wt, U, N, Bi, UtBt):  # pragma: no cover - compiled
    k, n = Lt.shape
    m = U.shape[1]
    size = PACK_HEAD + 2 * k * n + 3 * k * k + 2 * k * m + m * m
    pk = np.empty(size)
    pk[0], pk[1], pk[2] = k, n, m
    p1 = False
    tr1 = 0.0
    for i in range(k):
        tr1 += Wh[i, i]
        for j in range(k):
            p1 = p1 or Wh[i, j] != 0.0
    pk[3] = 1.0 if p1 else 0.0
    pk[4] = tr1
    o = PACK_HEAD
    for M in (Lt, E, Wh, Wt, U, N, Bi, UtBt):
        for v in M.ravel():
            pk[o] = v
            o += 1
    return pk


@njit(cache=True)
def _view(pk, o, r, c):  # pragma: no cover - compiled
    """The (r, c) block of the pack at offset o (a view) and the next offset."""
    return pk[o:o + r * c].reshape((r, c)), o + r * c


@njit(cache=True)
def prepare(A, B, Q, R, W):  # pragma: no cover - compiled
    """(ok, pack) of ``whiten_q``: ok False when Q, Bt or Qr is not numerically definite."""
    ok, Lt, E, Wh, Wt, U, N, _Bt, Bi, UtBt = whiten_q(A, B, Q, R, W)
    if not ok:
        return False, np.zeros(1)
    return True, _pack(Lt, E, Wh, Wt, U, N, Bi, UtBt)


@njit(cache=True)
def prepare_factor(L, A, B, R, W):  # pragma: no cover - compiled
    """(ok, pack) of ``whiten`` from a square factor L (n, k) of a singular Q = L L'."""
    ok, Lt, E, Wh, Wt, U, N, _Bt, Bi, UtBt = whiten(L, A, B, R, W)
    if not ok:
        return False, np.zeros(1)
    return True, _pack(Lt, E, Wh, Wt, U, N, Bi, UtBt)


@njit(cache=True)
def _sym_congruence22(e00, e01, e10, e11, P):  # pragma: no cover - compiled
    """``_congruence(E, P)`` for 2 x 2 E = [[e00, e01], [e10, e11]]: (out00, out01, out11)."""
    f00 = e00 * P[0, 0] + e01 * P[1, 0]
    f01 = e00 * P[0, 1] + e01 * P[1, 1]
    f10 = e10 * P[0, 0] + e11 * P[1, 0]
    f11 = e10 * P[0, 1] + e11 * P[1, 1]
    o01 = 0.5 * ((f10 * e00 + f11 * e01) + (f00 * e10 + f01 * e11))
    return f00 * e00 + f01 * e01, o01, f10 * e10 + f11 * e11


@njit(cache=True)
def _per_step22(pk, P, xhat):  # pragma: no cover - compiled
    """``per_step`` for k = n = 2, read from the pack in scalars."""
    o = PACK_HEAD
    L00, L01, L10, L11 = pk[o], pk[o + 1], pk[o + 2], pk[o + 3]
    E00, E01, E10, E11 = pk[o + 4], pk[o + 5], pk[o + 6], pk[o + 7]
    K = np.empty((4, 2, 2))
    for i in range(2):
        for j in range(2):
            K[0, i, j] = pk[o + 8 + 2 * i + j]
            K[1, i, j] = pk[o + 12 + 2 * i + j]
    h00, h01, h11 = _sym_congruence22(L00, L01, L10, L11, P)
    K[2, 0, 0], K[2, 0, 1], K[2, 1, 0], K[2, 1, 1] = h00, h01, h01, h11
    t00, t01, t11 = _sym_congruence22(E00, E01, E10, E11, P)
    K[3, 0, 0], K[3, 0, 1], K[3, 1, 0], K[3, 1, 1] = t00, t01, t01, t11
    x0, x1 = xhat[0], xhat[1]
    c0, c1 = E00 * x0 + E01 * x1, E10 * x0 + E11 * x1
    C = np.empty((3, 2))
    C[0, 0], C[0, 1] = c0, c1
    C[1, 0] = K[1, 0, 0] * c0 + K[1, 0, 1] * c1
    C[1, 1] = K[1, 1, 0] * c0 + K[1, 1, 1] * c1
    C[2, 0] = t00 * c0 + t01 * c1
    C[2, 1] = t01 * c0 + t11 * c1
    ah = np.empty(2)
    ah[0], ah[1] = L00 * x0 + L01 * x1, L10 * x0 + L11 * x1
    p2 = h00 != 0.0 or h01 != 0.0 or h11 != 0.0
    return K, C, ah, p2, h00 + h11


@njit(cache=True)
def _control22(pk, K, C, ah, i1, i2, optimal, out):  # pragma: no cover - compiled
    """``solve_control`` for k = n = 2 in scalars, u and z written into ``out`` (NaN unless
    ``optimal``): (ok, const). The same sums in the same order as the general path."""
    m = int(pk[2])
    o = PACK_HEAD + 16  # U (2, m), N (2, 2), Bi (m, m), UtBt (m, 2)
    oN = o + 2 * m
    oB = oN + 4
    oT = oB + m * m
    a0, a1 = ah[0], ah[1]
    bb = 0.0
    for j in range(m):  # b'Bt^-1 b, b = U'ah
        bb += (pk[o + j] * a0 + pk[o + m + j] * a1) * (pk[oT + 2 * j] * a0 + pk[oT + 2 * j + 1] * a1)
    const = (a0 * a0 + a1 * a1) - bb
    if not optimal:
        for i in range(m):
            out[OUT_HEAD + i] = math.nan
            out[OUT_HEAD + m + i] = math.nan
        return True, const
    s0 = s1 = 0.0  # S N y, y = (I - S~)^-1 c
    if i1 != 0.0 or i2 != 0.0:
        Wh, Wt, Xh, Xt = K[0], K[1], K[2], K[3]
        a00 = 1.0 - (Wt[0, 0] * i1 + Xt[0, 0] * i2)
        if not a00 > 0.0:
            return False, const
        l00 = math.sqrt(a00)
        l10 = -(Wt[1, 0] * i1 + Xt[1, 0] * i2) / l00
        d = (1.0 - (Wt[1, 1] * i1 + Xt[1, 1] * i2)) - l10 * l10
        if not d > 0.0:
            return False, const
        l11 = math.sqrt(d)
        v0 = C[0, 0] / l00
        v1 = (C[0, 1] - l10 * v0) / l11
        y1 = v1 / l11
        y0 = (v0 - l10 * y1) / l00
        n0 = pk[oN] * y0 + pk[oN + 1] * y1
        n1 = pk[oN + 2] * y0 + pk[oN + 3] * y1
        s0 = (Wh[0, 0] * n0 + Wh[0, 1] * n1) * i1 + (Xh[0, 0] * n0 + Xh[0, 1] * n1) * i2
        s1 = (Wh[1, 0] * n0 + Wh[1, 1] * n1) * i1 + (Xh[1, 0] * n0 + Xh[1, 1] * n1) * i2
    for i in range(m):
        out[OUT_HEAD + i] = -(pk[oT + 2 * i] * (a0 + s0) + pk[oT + 2 * i + 1] * (a1 + s1))
        zi = 0.0
        for j in range(m):
            zi += pk[oB + m * i + j] * (pk[o + j] * s0 + pk[o + m + j] * s1)
        out[OUT_HEAD + m + i] = -zi
    return True, const


@njit("int64(float64[::1], float64[:, ::1], float64[::1], float64[::1], float64[::1])",
      cache=True)
def control_step(pk, P, xhat, state, out):  # pragma: no cover - compiled
    """One certified solve and its control from a pack and the step's P (n, n), xhat (n,),
    warm started and set by ``state`` (STATE_SIZE,), which it updates with this solve:
    fills ``out`` (OUT_HEAD + 2m,) with t1, t2, lam, gap, iterations, code, active, feas,
    bound, then u (m,), z (m,) (NaN unless code is S_OPTIMAL); returns the code.

    Compiled for this one signature (C-contiguous float64 arrays) on its first call
    (:func:`robq_sim.kernels.njit`), then compiling is off: any other argument type is a
    TypeError, never a new compilation (the caller converts and retries), and the dispatch
    is cheaper than a lazy one's (~0.4 us against ~0.6 us)."""
    k, n, m = int(pk[0]), int(pk[1]), int(pk[2])
    p1, tr1 = pk[3] != 0.0, pk[4]
    if k == 2 and n == 2:
        K, C, ah, p2, tr2 = _per_step22(pk, P, xhat)
    else:
        Lt, o = _view(pk, PACK_HEAD, k, n)
        E, o = _view(pk, o, k, n)
        Wh, o = _view(pk, o, k, k)
        Wt, o = _view(pk, o, k, k)
        K, C, ah, p2, tr2 = per_step(Lt, E, Wh, Wt, P, xhat)
    t1, t2, lam, gap, its, code, active, feas = solve(
        K, C, p1, p2, tr1, tr2, state[4], int(state[5]), state[0] != 0.0, state[1] != 0.0,
        state[2], state[3], state[6])
    i1 = 1.0 / t1 if p1 and t1 > 0.0 else 0.0
    i2 = 1.0 / t2 if p2 and t2 > 0.0 else 0.0
    if k == 2 and n == 2:
        ok, const = _control22(pk, K, C, ah, i1, i2, code == S_OPTIMAL, out)
        if not ok:
            code = S_DOMAIN
            _control22(pk, K, C, ah, i1, i2, False, out)
    else:
        U, o = _view(pk, PACK_HEAD + 2 * k * n + 2 * k * k, k, m)
        N, o = _view(pk, o, k, k)
        Bi, o = _view(pk, o, m, m)
        UtBt, o = _view(pk, o, m, k)
        if code == S_OPTIMAL:
            ok, u, z, const = solve_control(K, C, N, U, UtBt, Bi, ah, i1, i2)
            if not ok:
                code = S_DOMAIN
        if code != S_OPTIMAL:
            b = _mtv(U, ah)
            const = _dot(ah, ah) - _dot(b, _mv(UtBt, ah))
            u = np.full(m, math.nan)
            z = np.full(m, math.nan)
        for i in range(m):
            out[OUT_HEAD + i] = u[i]
            out[OUT_HEAD + m + i] = z[i]
    out[0], out[1], out[2], out[3] = t1, t2, lam, gap
    out[4], out[5] = its, code
    out[6] = 1.0 if active else 0.0
    out[7], out[8] = feas, lam + const
    if code == S_OPTIMAL and t1 > 0.0 and t2 > 0.0:
        state[0], state[1], state[2], state[3] = 1.0, out[6], t1, t2
    else:
        state[0] = 0.0
    return code


@njit("int64(float64[:, ::1], float64[:, :, ::1], float64[:, ::1], float64[:, ::1], "
      "float64[:, ::1])", cache=True)
def control_bank(packs, P, xhat, states, outs):  # pragma: no cover - compiled
    """``control_step`` of every loop j of a bank, in loop order: ``control_step(packs[j],
    P[j], xhat[j], states[j], outs[j])``, the same call on the same numbers.

    Every row's code slot ``outs[j, 5]`` is set to -1 first, so that after an exception
    raised by loop j's step the caller finds which rows are done (code >= 0). Returns how
    many loops' results are not clean: a code other than S_OPTIMAL or a u (m,) entry that
    is not finite."""
    L = packs.shape[0]
    for j in range(L):
        outs[j, 5] = -1.0
    bad = 0
    for j in range(L):
        code = control_step(packs[j], P[j], xhat[j], states[j], outs[j])
        if code != S_OPTIMAL:
            bad += 1
            continue
        m = int(packs[j, 2])
        for i in range(m):
            if not math.isfinite(outs[j, OUT_HEAD + i]):
                bad += 1
                break
    return bad
