"""Membership z'S^-1 z <= 1 at any condition number, with the interval round-off leaves."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray
from scipy.linalg.lapack import dtrtrs

__all__ = ["CONTAINED_SLACK", "Mahalanobis", "mahalanobis"]

Array = NDArray[np.float64]
_EPS = float(np.finfo(float).eps)
#: The slack of the run's own membership test (points within 1 + 1e-9 of the boundary
#: count as inside): within [1 - slack, 1 + slack] either value of `contained` is accepted.
CONTAINED_SLACK = 1e-9


class Mahalanobis(NamedTuple):
    """m = d'S^-1 d (Cholesky where S is resolved, else the lower end), and lo <= m <= hi,
    the interval that the rounding of the computation (and of d, if given) allows."""

    m: float
    lo: float
    hi: float

    def inside(self) -> bool | None:
        """True / False where the interval decides against 1 +- CONTAINED_SLACK, else None."""
        if self.hi <= 1.0 - CONTAINED_SLACK:
            return True
        if self.lo > 1.0 + CONTAINED_SLACK:
            return False
        return None


def mahalanobis(d: Array, S: Array, d_err: float = 0.0) -> Mahalanobis:
    """d'S^-1 d for symmetric PSD S (n, n), singular or of any condition number.

    S is scaled to unit diagonal (St = D^-1 S D^-1, D = sqrt(diag S); a zero diagonal
    entry keeps D = 1), so only the conditioning left after choosing units counts. Its
    eigenvalues are known to delta = 16 n eps lambda_max(St) (the backward error of the
    eigensolver, with room), so with c = U' D^-1 d the value lies in
    [sum c_i^2 / (lambda_i + delta), sum c_i^2 / (lambda_i - delta)] (the upper end inf
    once some lambda_i <= delta carries a component of d). ``d_err`` (units of d) bounds
    the rounding of d itself (e.g. a residual computed from larger vectors) and widens
    the interval by shrinking / growing each |c_i| by d_err / min(D).
    """
    n = d.shape[0]
    diag = np.diag(S).copy()
    D = np.where(diag > 0.0, np.sqrt(np.where(diag > 0.0, diag, 1.0)), 1.0)
    St = S / np.outer(D, D)
    St = 0.5 * (St + St.T)
    dt = d / D
    lam, U = np.linalg.eigh(St)
    delta = 16.0 * n * _EPS * max(float(lam[-1]), 0.0)
    c = np.abs(U.T @ dt)
    e = d_err / float(np.min(D)) if d_err > 0.0 else 0.0
    c_lo, c_hi = np.maximum(c - e, 0.0), c + e
    den_lo = np.maximum(lam, 0.0) + delta
    with np.errstate(divide="ignore", invalid="ignore"):
        lo_terms = np.where(c_lo > 0.0, c_lo**2 / den_lo, 0.0)
        hi_terms = np.where(c_hi > 0.0, np.where(lam > delta, c_hi**2 / (lam - delta), np.inf), 0.0)
    lo, hi = float(np.sum(lo_terms)), float(np.sum(hi_terms))
    m = lo
    if lam[0] > delta:
        try:
            L = np.linalg.cholesky(St)
        except np.linalg.LinAlgError:
            pass
        else:
            y, _ = dtrtrs(L, dt, lower=1)
            m = float(y @ y)
            lo, hi = min(lo, m), max(hi, m)
    return Mahalanobis(m if math.isfinite(m) else lo, lo, hi)
