"""Membership z'S^-1 z <= 1 decided by a Cholesky solve, with the round-off it can resolve."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray
from scipy.linalg.lapack import dtrtrs

__all__ = ["CONTAINED_SLACK", "mahalanobis"]

Array = NDArray[np.float64]
_EPS = float(np.finfo(float).eps)
#: The slack the run's own membership test grants (points within 1 + 1e-9 of the
#: boundary count as inside): a value of `contained` is accepted either way there.
CONTAINED_SLACK = 1e-9


def mahalanobis(d: Array, S: Array, scale: float = 0.0) -> tuple[float, float]:
    """(m, margin): m = d'S^-1 d for symmetric PSD S (n, n), and the margin within which
    round-off cannot tell m from 1.

    S is first scaled to unit diagonal (D^-1 S D^-1, D = sqrt(diag S)), then factored by
    Cholesky; m = |L^-1 D^-1 d|^2. A backward-stable Cholesky solve gives m to a relative
    error of about n eps cond(scaled S), so margin = 16 n eps cond + CONTAINED_SLACK.
    When the scaled S is numerically singular (Cholesky fails or cond > 1/(16 n eps)),
    its eigenvectors with eigenvalues below 16 n eps lambda_max are directions the numbers
    do not resolve: a component of d there must be below 1e-9 (scaled) or 1e-12 * scale
    (``scale``: the size of the vectors d was computed from, for round-off in d) to count
    as in range; m is then taken over the resolved part and margin is 1 (undecided near
    the boundary: both answers are accepted by the caller).
    """
    n = d.shape[0]
    diag = np.diag(S).copy()
    D = np.where(diag > 0.0, np.sqrt(np.where(diag > 0.0, diag, 1.0)), 1.0)
    St = S / np.outer(D, D)
    St = 0.5 * (St + St.T)
    dt = d / D
    w = np.linalg.eigvalsh(St)
    resolve = 16.0 * n * _EPS
    if w[0] > resolve * w[-1] and w[-1] > 0.0:
        try:
            L = np.linalg.cholesky(St)
        except np.linalg.LinAlgError:
            pass
        else:
            y, _ = dtrtrs(L, dt, lower=1)
            return float(y @ y), resolve * float(w[-1] / w[0]) + CONTAINED_SLACK
    wv, U = np.linalg.eigh(St)
    c = U.T @ dt
    top = max(float(wv[-1]), 0.0)
    pos = wv > resolve * top
    off = float(np.sqrt(np.sum(c[~pos] ** 2)))
    # d's own round-off (in scaled units), when it was computed from vectors of size `scale`
    d_round = 1e-12 * scale / float(np.min(D)) if scale > 0.0 else 0.0
    if off > max(1e-9 * math.sqrt(top), d_round) and off > 0.0:
        return math.inf, 1.0
    return float(np.sum(c[pos] ** 2 / wv[pos])), 1.0
