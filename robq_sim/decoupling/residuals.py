"""Closed-loop residuals d(k) = x(k+1) - A x(k) - B u(k) and the tightest W they support.

The fitted W is the minimum-volume centred ellipsoid containing the residuals (CVXPY with
Clarabel, then SCS, then Khachiyan's algorithm).
"""

from __future__ import annotations

import math
import warnings
from typing import Any

import numpy as np

from robq_sim.arrays import Array
from robq_sim.errors import InputError, SolverError

__all__ = [
    "axis_trajectory",
    "khachiyan_centred",
    "min_volume_centred_ellipsoid",
    "quad_form",
    "residuals",
]



def residuals(x: Array, u: Array, A: Array, B: Array) -> Array:
    """d(k) = x(k+1) - A x(k) - B u(k), (N, 2), from states (N + 1, 2) and commands (N,)."""
    return x[1:] - x[:-1] @ A.T - np.outer(u, B[:, 0])


def quad_form(D: Array, Minv: Array) -> Array:
    """d_i' M^-1 d_i (N,) for the rows of ``D`` (N, n), given ``Minv`` = M^-1 (n, n)."""
    return np.einsum("ij,jk,ik->i", D, Minv, D)


def khachiyan_centred(D: Array, tol: float = 1e-7, max_iter: int = 20000) -> Array:
    """Shape W (n, n) of the minimum-volume ellipsoid {d : d' W^-1 d <= 1} centred at 0
    containing the points D (N, n) (Khachiyan on the symmetric set +-D)."""
    Q = np.vstack([D, -D])
    N, n = Q.shape
    w = np.full(N, 1.0 / N)
    for _ in range(max_iter):
        S = (Q * w[:, None]).T @ Q
        M = quad_form(Q, np.linalg.inv(S))
        j = int(np.argmax(M))
        if M[j] <= n * (1.0 + tol):
            break
        step = (M[j] - n) / (n * (M[j] - 1.0))
        w *= 1.0 - step
        w[j] += step
    return n * ((Q * w[:, None]).T @ Q)


def min_volume_centred_ellipsoid(D: Array, W_ref: Array, floor: float = 1e-6) -> dict[str, Any]:
    """Tightest W (n, n) with d_i' W^-1 d_i <= 1 for every residual row of ``D`` (N, n):
    max log det X s.t. d_i' X d_i <= 1, X = W^-1 (CVXPY with Clarabel, then SCS, then
    Khachiyan's algorithm as fallbacks). The problem is solved in coordinates whitened by
    ``W_ref`` and scaled by the largest whitened residual r: there W >= floor * r^2 I is
    imposed (a floor relative to the data) so that nearly degenerate point sets (all residuals
    on a line) still give a bounded answer; ``floor_active`` says when it binds. The result
    is rescaled so the largest d_i' W^-1 d_i is exactly 1 (containment up to rounding).
    Returns W, method, floor, floor_active, support_points, condition_number,
    volume_ratio_to_W = sqrt(det W / det W_ref)."""
    D = np.asarray(D, dtype=float)
    if D.ndim != 2:
        raise InputError(f"D: expected (N, n) residuals, found shape {D.shape}")
    D = D[np.all(np.isfinite(D), axis=1)]
    if D.shape[0] < 1:
        raise InputError("D: expected at least one finite residual")
    n = D.shape[1]
    W_ref = np.asarray(W_ref, dtype=float)
    Lr = np.linalg.cholesky(W_ref)
    Li = np.linalg.inv(Lr)
    Z = D @ Li.T
    r = float(np.max(np.linalg.norm(Z, axis=1)))
    if not math.isfinite(r) or r <= 0:
        raise InputError("D: all residuals are zero; no ellipsoid is defined")
    Z = Z / r
    Y: Array | None = None  # X in whitened, scaled coordinates
    method = ""
    try:
        import cvxpy as cp

        Yv = cp.Variable((n, n), PSD=True)
        cons = [cp.sum(cp.multiply(Z @ Yv, Z), axis=1) <= 1.0, np.eye(n) / floor - Yv >> 0]
        prob = cp.Problem(cp.Maximize(cp.log_det(Yv)), cons)
        for solver in ("CLARABEL", "SCS"):
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    prob.solve(solver=solver)
            except Exception:  # solver missing or failed: try the next one
                continue
            if prob.status == "optimal" and Yv.value is not None:
                Y = 0.5 * (Yv.value + Yv.value.T)
                method = f"cvxpy/{solver.lower()}"
                break
    except ImportError:
        pass
    if Y is None or np.min(np.linalg.eigvalsh(Y)) <= 0:
        pad = math.sqrt(floor) * np.eye(n)  # floor points keep it bounded
        Y = np.linalg.inv(khachiyan_centred(np.vstack([Z, pad, -pad])))
        method = "khachiyan"
    X = Li.T @ (Y / r**2) @ Li
    qmax = float(np.max(quad_form(D, X)))
    if not math.isfinite(qmax) or qmax <= 0:
        raise SolverError("minimum-volume ellipsoid: no finite answer", status=method)
    X = X / qmax  # exact containment: max d' X d = 1
    W = np.linalg.inv(X)
    W = 0.5 * (W + W.T)
    rel = np.linalg.eigvalsh(Li @ W @ Li.T) / r**2
    return {
        "W": W,
        "method": method,
        "floor": floor,
        "floor_active": bool(np.min(rel) < 2.0 * floor),
        "support_points": int(np.sum(quad_form(D, X) > 1.0 - 1e-3)),
        "condition_number": float(np.linalg.cond(W)),
        "volume_ratio_to_W": float(math.sqrt(max(np.linalg.det(W), 0.0) / np.linalg.det(W_ref))),
    }



def axis_trajectory(table: Any, name: str) -> tuple[Array, Array]:
    """States (N + 1, 2) [mm, mm/s] and commands (N,) mm of axis ``name`` in a run's table,
    in step order (the last row's command is dropped: it moves no recorded state)."""
    axis = np.asarray(table.column("axis").to_pylist())
    sel = axis == name
    k = table.column("k").to_numpy()[sel]
    order = np.argsort(k)
    x = np.stack([table.column("x_0").to_numpy()[sel], table.column("x_1").to_numpy()[sel]], axis=1)[order]
    u = table.column("u_0").to_numpy()[sel][order]
    return x, u[:-1]

