"""Independent recomputation of a run from its table: every filter update and every SDP.

Independent means: none of the filter's or controller's code is reused. Each filter
update is recomputed from the row's inputs (previous xhat, P; u; W; y; V) with p and q
found by bounded scalar minimisation of the log-volume (scipy ``minimize_scalar``), not
by the filter's root finding; each lambda is recomputed by a CVXPY model of the LMI
(17) in the paper's own form with M1 = blkdiag(W^-1, 0), M2 = blkdiag(0, P^-1) when W
and P are definite (the square-root form only where one is singular), solved by SCS or
Clarabel freshly built. Tolerances: filter 1e-5 relative, lambda 1e-4 relative (the
issue's acceptance figures; the scalar minimisations reach ~1e-8 in p and q).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cvxpy as cp
import numpy as np
import pyarrow as pa
from scipy.optimize import minimize_scalar

from robq_sim.results import read_trajectory

__all__ = ["VerifyReport", "recompute_filter_update", "recompute_lambda", "verify_run"]

FILTER_RTOL = 1e-5
LAMBDA_RTOL = 1e-4


@dataclass
class VerifyReport:
    """Worst relative disagreements found; ``ok`` when within the tolerances."""

    filter_checked: int = 0
    lambda_checked: int = 0
    worst_filter_rel: float = 0.0
    worst_lambda_rel: float = 0.0
    failures: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.failures

    def as_dict(self) -> dict[str, Any]:
        return {"filter_checked": self.filter_checked, "lambda_checked": self.lambda_checked,
                "worst_filter_rel": self.worst_filter_rel, "worst_lambda_rel": self.worst_lambda_rel,
                "ok": self.ok, "failures": self.failures[:20]}


def _logdet(M: np.ndarray) -> float:
    s, v = np.linalg.slogdet(M)
    return v if s > 0 else -math.inf


def recompute_filter_update(xhat, P, u, A, B, C, W, V, y) -> tuple[np.ndarray, np.ndarray]:
    """xhat(k+1), P(k+1) by direct minimisation of the log-volume over p then q."""
    X = A @ P @ A.T
    if np.max(np.abs(W)) == 0.0:
        Pp = X
    elif np.max(np.abs(X)) == 0.0:
        Pp = W
    else:
        def vol_p(t: float) -> float:  # p = exp(t)
            p = math.exp(t)
            return _logdet((1 + 1 / p) * X + (1 + p) * W)

        r = minimize_scalar(vol_p, bounds=(-40.0, 40.0), method="bounded",
                            options={"xatol": 1e-12, "maxiter": 2000})
        p = math.exp(r.x)
        Pp = (1 + 1 / p) * X + (1 + p) * W
    xp = A @ xhat + B @ u
    d = y - C @ xp
    n = len(xhat)

    def fused(q: float) -> tuple[np.ndarray, np.ndarray, float]:
        S = C @ Pp @ C.T + V / q
        K = Pp @ C.T @ np.linalg.inv(S)
        beta = 1 + q - float(d @ np.linalg.inv(S) @ d)
        IKC = np.eye(n) - K @ C
        Pn = beta * (IKC @ Pp @ IKC.T + K @ (V / q) @ K.T)
        return xp + K @ d, Pn, beta

    def vol_q(t: float) -> float:
        q = math.exp(t)
        _, Pn, beta = fused(q)
        return _logdet(Pn) if beta > 0 else math.inf

    # The volume at q -> 0 equals the prediction's; compare with the best q > 0.
    grid = np.linspace(-30, 30, 241)
    vals = [vol_q(t) for t in grid]
    i = int(np.argmin(vals))
    lo, hi = grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]
    r = minimize_scalar(vol_q, bounds=(lo, hi), method="bounded", options={"xatol": 1e-12, "maxiter": 2000})
    if not (r.fun < _logdet(Pp)):
        return xp, Pp
    xn, Pn, _ = fused(math.exp(r.x))
    return xn, 0.5 * (Pn + Pn.T)


def recompute_lambda(xhat, P, W, A, B, Q, R) -> float:
    """lambda of the SDP (17) from a fresh CVXPY model in the paper's variables.

    The paper's form (M1 = blkdiag(W^-1, 0), M2 = blkdiag(0, P^-1)) is tried first when W
    and P are definite; when it is singular or ill-conditioned enough that the solver
    does not report "optimal", the square-root form (w = L_W s, eta = L_P r) built here
    is used, with Clarabel then SCS. NaN if no form is solved to optimality."""
    def definite(M: np.ndarray) -> bool:
        w = np.linalg.eigvalsh(M)
        return bool(w[0] > 1e-9 * max(w[-1], 1e-300))

    forms = (["paper"] if definite(W) and definite(P) else []) + ["sqrt"]
    for form in forms:
        for solver in ("CLARABEL", "SCS"):
            lam, status = _lambda_sdp(xhat, P, W, A, B, Q, R, form, solver)
            if status == "optimal":
                return lam
    return math.nan


def _lambda_sdp(xhat, P, W, A, B, Q, R, form: str, solver: str) -> tuple[float, str]:
    n, m = A.shape[0], B.shape[1]
    G = np.hstack([np.eye(n), A])
    a = A @ xhat
    Bt = B.T @ Q @ B + R
    wB, UB = np.linalg.eigh(Bt)
    Bis = (UB / np.sqrt(wB)) @ UB.T
    if form == "paper":
        Lr = np.eye(2 * n)
        M1 = np.zeros((2 * n, 2 * n))
        M1[:n, :n] = np.linalg.inv(W)
        M2 = np.zeros((2 * n, 2 * n))
        M2[n:, n:] = np.linalg.inv(P)
    else:
        def root(S: np.ndarray) -> np.ndarray:
            w, U = np.linalg.eigh(S)
            return U * np.sqrt(np.clip(w, 0, None))
        Lr = np.block([[root(W), np.zeros((n, n))], [np.zeros((n, n)), root(P)]])
        M1 = np.diag(np.r_[np.ones(n), np.zeros(n)])
        M2 = np.diag(np.r_[np.zeros(n), np.ones(n)])
    Gr = G @ Lr
    b = B.T @ Q @ a
    c = Gr.T @ Q @ a
    D = B.T @ Q @ Gr
    Gt = Gr.T @ Q @ Gr
    F = Bis @ D
    h = c - D.T @ np.linalg.solve(Bt, b)
    # divide the cost by s (an exact change of units: lambda and tau scale by 1/s, z by
    # 1/sqrt(s), so F -> F/sqrt(s), h -> h/s, Gt -> Gt/s) to make the data O(1)
    s = max(float(np.max(np.abs(Gt))), float(np.sqrt(h @ h)), 1e-300)
    F, h, Gt = F / math.sqrt(s), h / s, Gt / s
    lam = cp.Variable()
    t1 = cp.Variable(nonneg=True)
    t2 = cp.Variable(nonneg=True)
    z = cp.Variable((m, 1))
    Hm = F.T @ F - Gt
    Hm = 0.5 * (Hm + Hm.T)
    corner = cp.reshape(lam - t1 - t2, (1, 1), order="F")
    hc = h.reshape(-1, 1)
    LMI = cp.bmat([[np.eye(m), z, F], [z.T, corner, -hc.T], [F.T, -hc, t1 * M1 + t2 * M2 + Hm]])
    prob = cp.Problem(cp.Minimize(lam), [0.5 * (LMI + LMI.T) >> 0])
    try:
        with warnings.catch_warnings():  # "inaccurate" is read from the status below
            warnings.simplefilter("ignore", UserWarning)
            if solver == "CLARABEL":
                prob.solve(solver="CLARABEL", tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
            else:
                prob.solve(solver="SCS", eps_abs=1e-10, eps_rel=1e-10, max_iters=200000)
    except cp.SolverError:
        return math.nan, "error"
    if prob.status != "optimal" or lam.value is None:
        return math.nan, str(prob.status)
    return float(lam.value) * s, "optimal"


def _row_mats(cols: dict[str, np.ndarray], r: int, key: str, a: int, b: int) -> np.ndarray:
    return np.array([[cols[f"{key}_{i}_{j}"][r] for j in range(b)] for i in range(a)])


def _row_vec(cols: dict[str, np.ndarray], r: int, key: str, a: int) -> np.ndarray:
    return np.array([cols[f"{key}_{i}"][r] for i in range(a)])


_AXIS_INDEX = {"X": 0, "Y": 1, "Z": 2}


def _origin_shift(cols: dict[str, np.ndarray], r: int, r1: int, axis: str, n: int) -> np.ndarray:
    """The shift s (n,) of the state origin between rows r and r1 (arm waypoints: the
    setpoint_* columns in m; the position component moves by the setpoint change in mm)."""
    s = np.zeros(n)
    j = _AXIS_INDEX.get(axis)
    key = f"setpoint_{j}"
    if j is not None and key in cols:
        s[0] = (cols[key][r1] - cols[key][r]) * 1000.0
    return s


def verify_run(run_dir: str | Path, *, max_lambda: int | None = None) -> VerifyReport:
    """Recompute every filter update and SDP solve of the run in ``run_dir``."""
    import json

    run_dir = Path(run_dir)
    table: pa.Table = read_trajectory(run_dir)
    summary = json.loads((run_dir / "summary.json").read_text())
    rep = VerifyReport()
    axis = np.asarray(table.column("axis").to_pylist())
    cols = {c: table.column(c).to_numpy(zero_copy_only=False) for c in table.column_names if c != "axis"}
    robust = summary.get("controller") == "robust"
    for name, mats in summary["axes"].items():
        A = np.array(mats["A"], dtype=float)
        B = np.array(mats["B"], dtype=float)
        C = np.array(mats["C"], dtype=float)
        Q = np.array(mats["Q"], dtype=float)
        R = np.array(mats["R"], dtype=float)
        n, m, p = A.shape[0], B.shape[1], C.shape[0]
        rows = np.flatnonzero(axis == name)
        rows = rows[np.argsort(cols["k"][rows])]
        for idx in range(len(rows)):
            r = rows[idx]
            xh = _row_vec(cols, r, "xhat", n)
            P = _row_mats(cols, r, "P", n, n)
            W = _row_mats(cols, r, "W", n, n)
            u = _row_vec(cols, r, "u", m)
            if idx + 1 < len(rows) and np.all(np.isfinite(u)):
                r1 = rows[idx + 1]
                y = _row_vec(cols, r1, "y", p)
                V = _row_mats(cols, r1, "V", p, p)
                shift = _origin_shift(cols, r, r1, name, n)
                # rows after a setpoint change are in the new frame: undo it for the
                # update, which happened in the old one, then apply it to the result
                xn, Pn = recompute_filter_update(xh, P, u, A, B, C, W, V, y + C @ shift)
                xn = xn - shift
                xt = _row_vec(cols, r1, "xhat", n)
                Pt = _row_mats(cols, r1, "P", n, n)
                sc_x = max(float(np.sqrt(np.max(np.abs(np.diag(Pt))))), float(np.max(np.abs(xt))), 1e-12)
                ex = float(np.max(np.abs(xn - xt))) / sc_x
                eP = float(np.max(np.abs(Pn - Pt))) / max(float(np.max(np.abs(Pt))), 1e-300)
                e = max(ex, eP)
                rep.filter_checked += 1
                rep.worst_filter_rel = max(rep.worst_filter_rel, e)
                if e > FILTER_RTOL:
                    rep.failures.append(f"axis {name} k={int(cols['k'][r1])}: filter rel. error {e:.3g}")
            lam_t = cols["lambda"][r]
            if robust and np.isfinite(lam_t) and (max_lambda is None or rep.lambda_checked < max_lambda):
                lam = recompute_lambda(xh, P, W, A, B, Q, R)
                if not math.isfinite(lam):
                    rep.failures.append(f"axis {name} k={int(cols['k'][r])}: lambda could not be "
                                        f"recomputed (no independent SDP solved to optimality)")
                    continue
                e = abs(lam - lam_t) / max(abs(lam), 1e-12)
                rep.lambda_checked += 1
                rep.worst_lambda_rel = max(rep.worst_lambda_rel, e)
                if e > LAMBDA_RTOL:
                    rep.failures.append(f"axis {name} k={int(cols['k'][r])}: lambda {lam_t:.8g} vs {lam:.8g}")
    return rep
