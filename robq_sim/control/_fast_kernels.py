"""Compiled (numba) kernels of the fast Theorem-1 solve in the whitened k x k form.

Private to ``robq_sim.control.fast``, imported on first use of a shape other than
(n, m) = (2, 1). Each function is ``@njit(cache=True)``: the first process compiles and
writes the machine code beside this file (or under ``NUMBA_CACHE_DIR``); later processes
load it. The algebra is the one of ``fast._KernelW`` (the plain-LAPACK reference kernel),
written out as loops so that one call does a whole evaluation without Python overhead:
  S(tau) = Wh/tau1 + Xh/tau2 (feasibility: lambda_max(S) <= 1),
  S~(tau) = Wt/tau1 + Xt/tau2, y = (I - S~)^-1 c, f = tau1 + tau2 + y'S~c.
Shapes: Wh, Wt, Xh, Xt (k, k); c, wc = Wt c, xc = Xt c (k,).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["evaluate", "lmax", "per_step", "solve_control", "whiten"]

#: Return codes of ``evaluate``.
OK, INFEASIBLE, DOMAIN = 0, 1, 2


@njit(cache=True)
def _chol(M, L):  # pragma: no cover - compiled
    """Lower Cholesky factor of the symmetric M into L; False unless M is positive definite."""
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
def evaluate(Wh, Wt, Xh, Xt, c, wc, xc, i1, i2, feas_tol, check, hess):  # pragma: no cover
    """(code, f, g1, g2, h11, h12, h22) at 1/tau = (i1, i2) (0 for an absent block).

    g = df/dtheta, h its Hessian in theta = log tau (only when ``hess``). ``check``: first
    test lambda_max(S) <= 1 + feas_tol by a Cholesky factorisation (code INFEASIBLE if not).
    code DOMAIN when I - S~ is not positive definite.
    """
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
def lmax(Wh, Xh, i1, i2):  # pragma: no cover - compiled
    """(lambda_max(S), alpha = v'(Wh i1) v / lambda_max) for the top unit eigenvector v."""
    k = Wh.shape[0]
    S = np.empty((k, k))
    for i in range(k):
        for j in range(k):
            S[i, j] = Wh[i, j] * i1 + Xh[i, j] * i2
    w, V = np.linalg.eigh(S)
    lam = w[k - 1]
    if i1 == 0.0:
        return lam, 0.0
    if not lam > 0.0:
        return lam, 0.5
    v = np.ascontiguousarray(V[:, k - 1])
    return lam, _quad(Wh, v, v) * i1 / lam


@njit(cache=True)
def whiten(L, A, B, R, W):  # pragma: no cover - compiled
    """From a factor L (n, k) of Q = L L': (ok, Lt = L'A, E = N'L'A, Wh = L'WL, Wt = N'Wh N,
    U = L'B, N, Bt = U'U + R, Bt^{-1/2}, Bt^-1 U'), N the Cholesky factor of
    Qr = I - U Bt^-1 U'. ok False when Bt or Qr is not numerically positive definite."""
    k = L.shape[1]
    m = B.shape[1]
    Lt = L.T @ A
    U = L.T @ B
    Bt = U.T @ U + R
    Bt = 0.5 * (Bt + Bt.T)
    w, V = np.linalg.eigh(Bt)
    ok = w[0] > 0.0
    Bi = np.zeros((m, m))
    if ok:
        for i in range(m):
            for j in range(m):
                s = 0.0
                for p in range(m):
                    s += V[i, p] * V[j, p] / math.sqrt(w[p])
                Bi[i, j] = s
    UtBt = (Bi @ Bi) @ U.T
    Qr = np.eye(k) - U @ UtBt
    Qr = 0.5 * (Qr + Qr.T)
    N = np.zeros((k, k))
    if ok:
        ok = _chol(Qr, N)
    Wh = L.T @ W @ L
    Wh = 0.5 * (Wh + Wh.T)
    Wt = N.T @ Wh @ N
    Wt = 0.5 * (Wt + Wt.T)
    E = N.T @ Lt
    return ok, Lt, E, Wh, Wt, U, N, Bt, Bi, UtBt


@njit(cache=True)
def cholesky(Q):  # pragma: no cover - compiled
    """(ok, lower Cholesky factor of Q)."""
    L = np.zeros(Q.shape)
    ok = _chol(0.5 * (Q + Q.T), L)
    return ok, L


@njit(cache=True)
def per_step(Lt, E, Wt, P, xhat):  # pragma: no cover - compiled
    """(Xh = Lt P Lt', Xt = E P E', c = E xhat, wc = Wt c, xc = Xt c, ah = Lt xhat)."""
    Xh = Lt @ P @ Lt.T
    Xh = 0.5 * (Xh + Xh.T)
    Xt = E @ P @ E.T
    Xt = 0.5 * (Xt + Xt.T)
    c = E @ xhat
    return Xh, Xt, c, Wt @ c, Xt @ c, Lt @ xhat


@njit(cache=True)
def solve_control(Wh, Wt, Xh, Xt, c, N, U, UtBt, Bi, ah, i1, i2):  # pragma: no cover
    """(ok, u, z, const) at 1/tau = (i1, i2): y = (I - S~)^-1 c, u = -Bt^-1 U'(ah + S N y),
    z = -Bt^{-1/2} U' S N y, const = |ah|^2 - b'Bt^-1 b with b = U'ah."""
    k = Wt.shape[0]
    b = U.T @ ah
    const = ah @ ah - b @ (UtBt @ ah)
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
        Ny = N @ y
        SNy = (Wh @ Ny) * i1 + (Xh @ Ny) * i2
    u = -(UtBt @ (ah + SNy))
    z = -(Bi @ (U.T @ SNy))
    return True, u, z, const
