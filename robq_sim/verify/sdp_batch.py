"""The one-step SDPs of many rows at once: a batched primal barrier method with a certificate.

Both SDPs verify solves reduce, by Schur complements, to a convex problem in the two
S-procedure multipliers tau = (tau1, tau2) (the paper's sqrt form, d = 2n):

    minimise f(tau) = tau1 + tau2 + h' (N(tau) + E)^-1 h   subject to  N(tau) >= 0,
    N(tau) = blkdiag(tau1 I_n, tau2 I_n) - Gt,

with E = F'F for the optimal bound over u (z eliminated) and E = 0 for the bound at a
given u. This module minimises f + mu (-log det N) by damped Newton in tau, all rows at
once (numpy stacks), and lowers mu by 0.03 per stage until d mu <= 1e-13 f, then centres
every row once more tightly (the certificate is evaluated there).

Certificate: by convexity, f* >= f(tau) + g'(tau* - tau), g = grad f(tau), so any lower
bound on min of g'tau' over the feasible set gives one on f*. Two are used, the smaller gap
kept: (i) weak duality: for Z >= 0 with tr(Z on block i) = g_i (g >= 0),
g'tau' = tr((sum tau'_i M_i) Z) >= tr(Gt Z); Z = mu C N^-1 C, C = blkdiag(c_i I) scaled to
those traces (c = 1 and the gap is d mu exactly at the barrier's minimiser). (ii) the
triangle {tau >= 0, tau1 + tau2 <= f(tau)} holds tau* (h'(N + E)^-1 h >= 0), and
-log det N is a d-self-concordant barrier (grad'(tau' - tau) <= d), so with r = g +
mu grad(-log det N), f* >= f(tau) - max_v |r'(v - tau)| - d mu over the triangle's
vertices v. ``gap`` = f(tau) - the better bound.

A block that is exactly zero (W = 0 or P = 0) has tau = 0 at the optimum and is dropped
(the rows are grouped by which blocks they have). Newton's step is affine invariant, so
the iteration is the same on a problem scaled by any factor.

Nothing here uses robq_sim.control (the run's fast solver works in the Q-whitened n x n
form with a boundary search and a Lagrangian certificate; this is a different method).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from robq_sim.arrays import Array

__all__ = ["BatchSolution", "solve_multiplier_problem"]


#: Relative accuracy asked of the barrier path: the last stage has d mu <= this x f.
_MU_END = 1e-13
#: mu's reduction per stage (0.1 took 40% more Newton steps for the same certified gaps).
_MU_FACTOR = 0.03
#: Newton steps allowed per stage; a stage ends when the squared Newton decrement (an
#: estimate of twice the distance to the stage's minimum) is below 1e-4 mu (far inside
#: the barrier's own d mu) or 1e-18 |f| (round-off).
_NEWTON_MAX = 60
_DECREMENT_MU = 1e-4
#: The same on the way to the last stage, 1e-2 mu: half the Newton steps of centring as
#: tightly as the last stage, with certified gaps still <= 2e-10 relative on the
#: ill-conditioned test runs (0.1 mu let them reach 1e-9).
_DECREMENT_MU_PATH = 1e-2
_DECREMENT = 1e-18
#: Halvings allowed in the backtracking line search.
_HALVINGS = 60


class BatchSolution(NamedTuple):
    """Per row (R,): f the value at the returned tau (an upper bound on the optimum,
    tau being feasible), gap (f - a certified lower bound), tau (R, 2) (0 on a dropped
    block), ok: finite, feasible, gap <= 1e-9 f."""

    f: Array
    gap: Array
    tau: Array
    ok: Array


def _sym(S: Array) -> Array:
    return 0.5 * (S + np.swapaxes(S, -1, -2))


class _Group(NamedTuple):
    """One group of rows sharing a block layout: the problem data and the block masks."""

    Gt: Array
    h: Array
    E: Array
    Mk: Array  # (b, d) diagonal masks of the blocks
    has_e: bool


def _parts(grp: _Group, tau: Array, ix: Array) -> tuple[Any, ...]:
    """N's unit-diagonal factor Lt and scale dg (identity where infeasible), T, y, f,
    log det N, feasible, for rows ix."""
    Mk, E = grp.Mk, grp.E
    d = Mk.shape[1]
    eye = np.eye(d)[None]
    didx = np.arange(d)
    G, hh = grp.Gt[ix], grp.h[ix]
    ok = np.all(np.isfinite(tau), axis=1) & np.all(tau > 0.0, axis=1)
    N = -G
    N[:, didx, didx] += np.where(ok[:, None], tau, 1.0) @ Mk
    N = np.where(ok[:, None, None], N, eye)
    dg = np.sqrt(np.maximum(np.diagonal(N, axis1=1, axis2=2), 1e-300))
    with np.errstate(over="ignore", invalid="ignore"):
        Nt = N / (dg[:, :, None] * dg[:, None, :])
    ok &= np.all(np.isfinite(Nt.reshape(len(tau), -1)), axis=1)
    Nt = np.where(ok[:, None, None], Nt, eye)
    # definiteness in the unit-diagonal scaling: Cholesky of the batch, and where one
    # row fails it, the smallest eigenvalue of each first
    try:
        Lt = np.linalg.cholesky(Nt)
        feas = ok
    except np.linalg.LinAlgError:
        feas = ok & (np.linalg.eigvalsh(Nt)[:, 0] > 0.0)
        dg = np.where(feas[:, None], dg, 1.0)
        Lt = np.linalg.cholesky(np.where(feas[:, None, None], Nt, eye))
    Ns = (dg[:, :, None] * dg[:, None, :]) * (Lt @ np.swapaxes(Lt, 1, 2))
    T = Ns + E[ix]
    y = np.linalg.solve(T, hh[..., None])[..., 0]
    f = np.sum(tau, axis=1) + np.sum(hh * y, axis=1)
    logdet = 2.0 * np.sum(np.log(np.diagonal(Lt, axis1=1, axis2=2)) + np.log(dg), axis=1)
    return Lt, dg, T, y, f, np.where(feas, logdet, -np.inf), feas


def _derivs(grp: _Group, tau: Array, ix: Array) -> tuple[Any, ...]:
    """f, log det N, feasible, the gradient and Hessian of f and of -log det N, L^-1 and
    N^-1, for rows ix."""
    Mk = grp.Mk
    Lt, dg, T, y, f, logdet, feas = _parts(grp, tau, ix)
    Li = np.linalg.inv(Lt) / dg[:, None, :]  # L^-1, L = diag(dg) Lt
    Ni = np.swapaxes(Li, 1, 2) @ Li
    Ti = Ni if not grp.has_e else np.linalg.inv(T)
    Y = y[:, None, :] * Mk[None]  # (R, b, d): y on each block
    gf = 1.0 - np.sum(Y * y[:, None, :], axis=2)
    Hf = 2.0 * np.einsum("rid,rde,rje->rij", Y, Ti, Y)
    gphi = -np.einsum("bd,rdd->rb", Mk, Ni)
    Hphi = np.einsum("id,je,rde->rij", Mk, Mk, Ni * Ni)
    return f, logdet, feas, gf, Hf, gphi, Hphi, Li, Ni


def _solve_group(Gt: Array, h: Array, E: Array, blk: Array) -> tuple[Array, Array, Array]:
    """(f, gap, tau (R, b)) for one group of rows sharing the block layout ``blk`` (d,),
    values 0..b-1: tau_i multiplies the identity on the coordinates with blk == i."""
    R, d = h.shape
    b = int(blk.max()) + 1
    Mk = np.stack([(blk == i).astype(float) for i in range(b)])  # (b, d) diagonal masks
    lmax = np.linalg.eigvalsh(Gt)[:, -1]
    scale = np.maximum(np.maximum(lmax, 0.0), np.sqrt(np.sum(h * h, axis=1)))
    scale = np.where(scale > 0.0, scale, 1.0)
    tau = np.repeat((2.0 * np.maximum(lmax, 0.0) + 1e-3 * scale)[:, None], b, axis=1)
    grp = _Group(Gt, h, E, Mk, bool(np.any(E)))
    every = np.arange(R)
    f0 = _parts(grp, tau, every)[4]
    mu = np.maximum(f0, 1e-300) / d
    done = np.zeros(R, bool)
    tight = False
    for _stage in range(201):
        act = np.flatnonzero(~done) if not tight else every
        _centre(grp, tau, mu, act, tight)
        if tight:
            break
        f = _parts(grp, tau, every)[4]
        fin = mu * d <= _MU_END * np.maximum(np.abs(f), 1e-300)
        done |= fin | ~np.isfinite(f)
        if np.all(done):
            tight = True  # one more centring of every row at its last mu, tightly
            continue
        mu = np.where(done, mu, mu * _MU_FACTOR)
    return _certified(grp, tau, mu)


def _centre(grp: _Group, tau: Array, mu: Array, act: Array, tight: bool) -> None:
    """Damped Newton steps on f - mu log det N for rows ``act``, tau updated in place, until
    each row's decrement is below its threshold (loose on the way, tight at the last stage)."""
    b, d = grp.Mk.shape
    for _ in range(_NEWTON_MAX):
        if not len(act):
            break
        ta, ma = tau[act], mu[act]
        f, logdet, _, gf, Hf, gphi, Hphi, Li, _ = _derivs(grp, ta, act)
        psi = f - ma * logdet
        g = gf + ma[:, None] * gphi
        H = _sym(Hf + ma[:, None, None] * Hphi) + 1e-300 * np.eye(b)[None]
        try:
            step = -np.linalg.solve(H, g[..., None])[..., 0]
        except np.linalg.LinAlgError:
            step = -g * np.maximum(ta, 1e-300) / np.maximum(np.abs(g), 1e-300)
        dec = -np.sum(g * step, axis=1)
        # loose centring on the way, tight at the last stage (the certificate's)
        last = (ma * d <= _MU_END * np.abs(f)) | tight
        thr = np.where(last, _DECREMENT_MU * ma, _DECREMENT_MU_PATH * ma)
        live = (dec > np.maximum(thr, _DECREMENT * np.abs(f))) & np.isfinite(dec)
        if not np.any(live):
            break
        act, ta, ma, psi, dec, step, Li = (v[live] for v in (act, ta, ma, psi, dec, step, Li))
        new_t, accepted = _line_search(grp, act, ta, ma, psi, dec, step, Li)
        tau[act] = new_t
        act = act[accepted]


def _line_search(grp: _Group, act: Array, ta: Array, ma: Array, psi: Array, dec: Array, step: Array,
                 Li: Array) -> tuple[Array, Array]:
    """Backtracking (Armijo) along each row's Newton step from the largest step keeping
    N > 0; returns the new tau of rows ``act`` and which rows took a step."""
    # the largest step keeping N > 0: N + a diag(step) singular at a = 1 / lambda_max of
    # -L^-1 diag(step) L^-T (L L' = N); start the search at 0.95 of it (or 1)
    Dst = step @ grp.Mk
    Mst = -(Li * Dst[:, None, :]) @ np.swapaxes(Li, 1, 2)
    top = np.linalg.eigvalsh(_sym(Mst))[:, -1]
    alpha = np.where(top > 0.0, np.minimum(1.0, 0.95 / np.where(top > 0.0, top, 1.0)), 1.0)
    accepted = np.zeros(len(act), bool)
    new_t = ta.copy()
    for _h in range(_HALVINGS):
        pend = np.flatnonzero(~accepted)
        cand = ta[pend] + alpha[pend, None] * step[pend]
        _, _, _, _, fc, ldc, fc_ok = _parts(grp, cand, act[pend])
        psic = fc - ma[pend] * ldc
        good = fc_ok & (psic <= psi[pend] - 0.25 * alpha[pend] * dec[pend]
                        + 1e-15 * np.abs(psi[pend]))
        new_t[pend[good]] = cand[good]
        accepted[pend[good]] = True
        if np.all(accepted):
            break
        alpha[pend[~good]] *= 0.5
    return new_t, accepted


def _certified(grp: _Group, tau: Array, mu: Array) -> tuple[Array, Array, Array]:
    """(f, gap, tau) at the last centre: the gap the smaller of the dual certificate's and
    the triangle bound's (inf where infeasible)."""
    Gt, Mk = grp.Gt, grp.Mk
    b, d = Mk.shape
    R = len(tau)
    every = np.arange(R)
    f, _, feas, gf, _, gphi, _, _, Ni = _derivs(grp, tau, every)
    # dual certificate: Z = mu C Ni C (C = blkdiag(c_i I)) scaled so that tr(M_i Z) = gf_i
    # (gf >= 0); then min over {N >= 0} of gf'tau' >= tr(Gt Z) (weak duality)
    trb = np.einsum("bd,rdd->rb", Mk, Ni)
    with np.errstate(invalid="ignore", divide="ignore"):
        c = np.sqrt(np.where(gf >= 0.0, gf, np.nan) / (mu[:, None] * trb))
    cd = c @ Mk  # (R, d)
    trGZ = mu * np.einsum("rjk,rkj,rj,rk->r", Gt, Ni, cd, cd)
    dual_gap = np.sum(gf * tau, axis=1) - trGZ
    # the triangle bound (any sign of gf): r = the barrier residual
    r = gf + mu[:, None] * gphi
    worst = np.abs(np.sum(r * tau, axis=1))
    for i in range(b):
        v = np.zeros((R, b))
        v[:, i] = f
        worst = np.maximum(worst, np.abs(np.sum(r * (v - tau), axis=1)))
    tri_gap = worst + d * mu
    gap = np.fmin(np.where(np.isfinite(dual_gap), dual_gap, np.inf), tri_gap)
    gap = np.where(feas, np.maximum(gap, 0.0), np.inf)
    return np.where(feas, f, np.nan), gap, tau


def solve_multiplier_problem(Gt: Array, h: Array, E: Array, n: int) -> BatchSolution:
    """min over tau >= 0 of tau1 + tau2 + h'(N + E)^-1 h, N = blkdiag(tau1 I, tau2 I) - Gt >= 0.

    Parameters
    ----------
    Gt : (R, 2n, 2n) array
        G'QG per row (symmetric PSD).
    h : (R, 2n) array
    E : (R, 2n, 2n) array
        F'F (the optimal bound) or zeros (the bound at a given u).
    n : int
        The state dimension (block size).

    Returns
    -------
    BatchSolution
    """
    R = h.shape[0]
    Gt, E = _sym(Gt), _sym(E)
    p1 = np.any(Gt[:, :n, :n].reshape(R, -1) != 0.0, axis=1) | np.any(h[:, :n] != 0.0, axis=1)
    p2 = np.any(Gt[:, n:, n:].reshape(R, -1) != 0.0, axis=1) | np.any(h[:, n:] != 0.0, axis=1)
    f = np.full(R, np.nan)
    gap = np.full(R, np.inf)
    tau = np.zeros((R, 2))
    for a, c in ((True, True), (True, False), (False, True)):
        sel = np.flatnonzero((p1 == a) & (p2 == c))
        if not len(sel):
            continue
        keep = np.array(([True] * n if a else [False] * n) + ([True] * n if c else [False] * n))
        ix = np.flatnonzero(keep)
        blk = np.array([0] * (n if a else 0) + [1 if a else 0] * (n if c else 0))
        fg, gg, tg = _solve_group(Gt[sel][:, ix][:, :, ix], h[sel][:, ix], E[sel][:, ix][:, :, ix], blk)
        f[sel], gap[sel] = fg, gg
        cols = [0, 1] if (a and c) else ([0] if a else [1])
        tau[np.ix_(sel, cols)] = tg
    none = ~p1 & ~p2  # nothing uncertain: f = 0 at tau = 0
    f[none], gap[none] = 0.0, 0.0
    ok = np.isfinite(f) & np.isfinite(gap) & (gap <= 1e-9 * np.maximum(np.abs(f), 1e-300))
    return BatchSolution(f, gap, tau, ok)
