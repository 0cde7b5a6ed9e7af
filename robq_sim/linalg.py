"""Small linear-algebra helpers for symmetric PSD matrices (eigen-decomposition based)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

__all__ = ["inv_sqrt_pd", "sqrt_factor", "sym"]

Array = NDArray[np.float64]


def sym(S: Array) -> Array:
    """The symmetric part (S + S^T) / 2."""
    return 0.5 * (S + S.T)


def sqrt_factor(S: Array) -> Array:
    """A square factor L with L L^T = S for symmetric PSD S (n, n); exact for singular S.

    Eigenvalues below zero from round-off are clipped to zero, so L has zero columns in
    the null space of S.
    """
    w, U = np.linalg.eigh(sym(S))
    return U * np.sqrt(np.clip(w, 0.0, None))


def inv_sqrt_pd(S: Array) -> Array:
    """The symmetric inverse square root S^{-1/2} of a positive definite S."""
    w, U = np.linalg.eigh(sym(S))
    return (U / np.sqrt(w)) @ U.T
