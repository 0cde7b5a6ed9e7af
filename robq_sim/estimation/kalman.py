"""A plain discrete-time Kalman filter (exact Joseph-form update), for the LQG comparator.

Model: x(k+1) = A x(k) + B u(k) + w(k), y(k) = C x(k) + v(k), with cov w = Wcov (n, n)
and cov v = Vcov (p, p), both symmetric PSD (singular allowed).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from robq_sim.checks import as_matrix, as_psd, as_vector, psd_tolerance
from robq_sim.linalg import sym

__all__ = ["KalmanFilter"]

Array = NDArray[np.float64]


class KalmanFilter:
    """Mean (n,) and covariance (n, n) of the state, advanced by ``predict`` and ``update``.

    ``update`` uses the Joseph form P+ = (I - K C) P (I - K C)' + K V K', which stays
    symmetric PSD in floating point and is exact for any gain; K = P C' S^-1 with
    S = C P C' + V (the pseudo-inverse when S is singular, e.g. V = 0 and C P C' rank
    deficient: the minimum-norm optimal gain).
    """

    def __init__(self, mean: Array, cov: Array) -> None:
        self.mean = as_vector("mean", mean)
        self.cov = as_psd("cov", cov, self.mean.shape[0])

    @property
    def n(self) -> int:
        return int(self.mean.shape[0])

    def predict(self, u: Array, A: Array, B: Array, Wcov: Array) -> tuple[Array, Array]:
        """Time update with u (m,), A (n, n), B (n, m), Wcov (n, n); returns (mean, cov)."""
        n = self.n
        A = as_matrix("A", A, (n, n))
        B = as_matrix("B", B, (n, None))
        u = as_vector("u", u, B.shape[1])
        Wcov = as_psd("Wcov", Wcov, n)
        self.mean = A @ self.mean + B @ u
        self.cov = sym(A @ self.cov @ A.T + Wcov)
        return self.mean.copy(), self.cov.copy()

    def update(self, y: Array, C: Array, Vcov: Array) -> tuple[Array, Array]:
        """Measurement update with y (p,), C (p, n), Vcov (p, p); returns (mean, cov)."""
        n = self.n
        C = as_matrix("C", C, (None, n))
        p = C.shape[0]
        y = as_vector("y", y, p)
        Vcov = as_psd("Vcov", Vcov, p)
        PCt = self.cov @ C.T
        S = sym(C @ PCt + Vcov)
        w = np.linalg.eigvalsh(S)
        if w.size and w[0] > psd_tolerance(S, 1e-12):
            K = np.linalg.solve(S, PCt.T).T
        else:
            K = PCt @ np.linalg.pinv(S, hermitian=True)
        self.mean = self.mean + K @ (y - C @ self.mean)
        IKC = np.eye(n) - K @ C
        self.cov = sym(IKC @ self.cov @ IKC.T + K @ Vcov @ K.T)
        return self.mean.copy(), self.cov.copy()
