"""Small linear-algebra helpers for symmetric PSD matrices.

"Definite" and "singular" are decided by what double precision can resolve, not by a
fixed ratio of eigenvalues: a symmetric S with positive diagonal is scaled to unit
diagonal, D S D with D = diag(S_ii^-1/2) (the scaling that Cholesky and the
eigenvalues of the pencil are insensitive to), and S counts as numerically definite
when the smallest eigenvalue of D S D exceeds :func:`roundoff_tolerance` (a small
multiple of n times the machine epsilon, the size of the backward error of a Cholesky
or eigen-decomposition of a unit-diagonal matrix). So diag(1e-6, 1e6) is definite
(its scaled form is I), while [[1, 1], [1, 1 + 1e-17]] is numerically singular.
"""

from __future__ import annotations

import importlib
import math
from typing import Any

import numpy as np

from robq_sim.arrays import Array

__all__ = [
    "EPS",
    "cholesky_lower",
    "inv_sqrt_pd",
    "lapack",
    "roundoff_tolerance",
    "scaled_min_eigenvalue",
    "sqrt_factor",
    "sym",
]


class _LazyModule:
    """A module imported on the first use of one of its names; each name, once read, is
    an attribute of this object (read as fast as a module's)."""

    def __init__(self, name: str) -> None:
        self._name = name

    def __getattr__(self, attr: str) -> Any:
        if attr.startswith("__"):
            raise AttributeError(attr)
        value = getattr(importlib.import_module(self._name), attr)
        setattr(self, attr, value)
        return value

    def __repr__(self) -> str:
        return f"<{self._name}, imported on first use>"


#: ``scipy.linalg.lapack``, imported on the first call through it: scipy.linalg's import
#: (~0.15 s of CPU and ~29 MiB, its array-API layer importing numpy.testing and
#: numpy.f2py) is not paid by a run that never calls LAPACK from Python (the compiled
#: path's).
lapack: Any = _LazyModule("scipy.linalg.lapack")

#: Machine epsilon of float64 (2.2e-16).
EPS = float(np.finfo(float).eps)


def roundoff_tolerance(n: int) -> float:
    """2 n eps: the round-off level of an eigenvalue or pivot of a unit-diagonal n x n
    symmetric matrix (its entries are known to eps, and the backward error of Cholesky or
    eigh is a small multiple of n eps). Below it the smallest eigenvalue is not resolved
    (its relative error would exceed ~1/2); above it a Cholesky solve gives a Mahalanobis
    value with relative error ~ n eps / lambda_min, below 1."""
    return 2.0 * max(int(n), 1) * EPS


def sym(S: Array) -> Array:
    """The symmetric part (S + S^T) / 2."""
    return 0.5 * (S + S.T)


def scaled_min_eigenvalue(S: Array) -> float:
    """Smallest eigenvalue of the unit-diagonal scaling D S D, D = diag(S_ii^-1/2) of a
    symmetric S; 0 when a diagonal entry is 0 and -inf when one is negative.

    In [0, n] for PSD S: the scale-free measure of how far S is from singular."""
    n = S.shape[0]
    if n == 0:
        return 1.0
    d = np.diagonal(S)
    if np.any(d < 0.0):
        return -math.inf
    if np.any(d == 0.0):
        return 0.0
    if n == 1:
        return 1.0
    s = 1.0 / np.sqrt(d)
    if n == 2:
        rho = float(S[0, 1] + S[1, 0]) * 0.5 * float(s[0] * s[1])
        return 1.0 - abs(rho)
    return float(np.linalg.eigvalsh(S * s[:, None] * s[None, :])[0])


def cholesky_lower(S: Array) -> Array | None:
    """Lower Cholesky factor L (L L^T = S) when S is numerically definite (see the module
    docstring: every pivot ratio L_ii^2 / S_ii above :func:`roundoff_tolerance`), else None."""
    n = S.shape[0]
    if n == 0:
        return np.zeros((0, 0))
    L, info = lapack.dpotrf(S, lower=1, clean=1)
    if info != 0:
        return None
    piv = np.diagonal(L) ** 2 / np.diagonal(S)
    if not float(np.min(piv)) > roundoff_tolerance(n):
        return None
    return np.asarray(L)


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
