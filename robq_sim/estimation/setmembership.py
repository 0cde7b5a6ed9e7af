"""The ellipsoidal set-membership filter of Huang et al. 2022, Section 3.1.

Predict: xhat(k|k-1) = A xhat + B u,  P(k|k-1) = (1 + 1/p) A P A^T + (1 + p) W;
update with y(k), V(k): the fusion in :func:`robq_sim.ellipsoid.fuse_measurement`.
p and q minimise the volume (default) or the trace. A, B, C, W and V are passed at
every call, so all of them may vary with k. W = 0 gives the exact image (p = inf).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from robq_sim.checks import as_matrix, as_psd, as_vector
from robq_sim.ellipsoid import (
    Ellipsoid,
    _sum_shape,
    _volume_root,
    fuse_measurement,
    minkowski_parameter,
)
from robq_sim.errors import InconsistentMeasurementError, InputError

__all__ = ["FilterStep", "InconsistencyPolicy", "SetMembershipFilter"]

Array = NDArray[np.float64]
InconsistencyPolicy = Literal["raise", "skip", "inflate"]

#: Factor by which V is inflated per try under the "inflate" policy.
INFLATE_FACTOR = 1.5


@dataclass(frozen=True)
class FilterStep:
    """The estimate after one predict + update: xhat (n,), P (n, n), the parameters p
    (prediction), q (fusion; 0 = measurement unused), beta, and ``event``: "" normally,
    "skipped" or "inflated:<factor>" when the measurement was inconsistent."""

    xhat: Array
    P: Array
    p: float
    q: float
    beta: float
    event: str = ""


def _volume_parameter_2x2(X: Array, W: Array) -> float:
    """Minimum-volume p for n = 2 with W definite, in scalar arithmetic: the eigenvalues
    of W^-1 X from its trace and determinant, then the same bracketed root as the
    generic path. NaN where W is not safely definite or X is zero (generic path)."""
    w00, w01, w11 = float(W[0, 0]), float(W[0, 1]), float(W[1, 1])
    x00, x01, x11 = float(X[0, 0]), float(X[0, 1]), float(X[1, 1])
    detW = w00 * w11 - w01 * w01
    trW = w00 + w11
    if not (trW > 0.0 and detW > 1e-12 * trW * trW) or x00 + x11 <= 0.0:
        return math.nan
    # tr(W^-1 X) and det(W^-1 X)
    tr = (w11 * x00 - 2.0 * w01 * x01 + w00 * x11) / detW
    det = max((x00 * x11 - x01 * x01) / detW, 0.0)
    disc = math.sqrt(max(tr * tr - 4.0 * det, 0.0))
    g1 = max(0.5 * (tr + disc), 0.0)
    g2 = max(det / g1, 0.0) if g1 > 0.0 else 0.0
    if g1 <= 0.0:
        return math.nan
    # For n = 2 the stationarity condition sum 1/(g_i + p) = 2/(p(p + 1)) is the cubic
    # f(p) = 2p^3 + s p^2 - s p - 2 g = 0 (s = g1 + g2, g = g1 g2), convex for p > 0,
    # with its one positive root in [sqrt(g2), sqrt(g1)] where f(sqrt(g1)) >= 0: Newton
    # from sqrt(g1) decreases monotonically to the root.
    sg, pg = g1 + g2, g1 * g2
    p = math.sqrt(g1)
    for _ in range(60):
        f = ((2.0 * p + sg) * p - sg) * p - 2.0 * pg
        df = (6.0 * p + 2.0 * sg) * p - sg
        if not df > 0.0:
            return _volume_root([g2, g1], 2)
        step = f / df
        p -= step
        if abs(step) <= 4e-16 * p:
            return p
    return _volume_root([g2, g1], 2)


class SetMembershipFilter:
    """Holds E(xhat(k), P(k)) and advances it by ``step(u, y, ...)``.

    ``on_inconsistent``: "raise" (default) raises InconsistentMeasurementError when the
    measurement set misses the predicted ellipsoid (beta <= 0); "skip" keeps the
    prediction; "inflate" scales V by 1.5 until the sets meet. Both record the event.
    """

    def __init__(
        self,
        xhat0: Array,
        P0: Array,
        *,
        criterion: str = "volume",
        on_inconsistent: InconsistencyPolicy = "raise",
    ) -> None:
        if criterion not in ("volume", "trace"):
            raise InputError(f"criterion: expected 'volume' or 'trace', found {criterion!r}")
        if on_inconsistent not in ("raise", "skip", "inflate"):
            raise InputError(
                f"on_inconsistent: expected 'raise', 'skip' or 'inflate', found {on_inconsistent!r}"
            )
        self.criterion = criterion
        self.on_inconsistent = on_inconsistent
        self.estimate = Ellipsoid(xhat0, P0)
        self.k = 0

    @property
    def xhat(self) -> Array:
        return self.estimate.center

    @property
    def P(self) -> Array:
        return self.estimate.shape

    def predict(
        self, u: Array, A: Array, B: Array, W: Array, *, check: bool = True
    ) -> tuple[Ellipsoid, float]:
        """The predicted set E(A xhat + B u, (1 + 1/p) A P A^T + (1 + p) W) and p.

        ``check=False`` skips the input validation (for callers whose inputs were
        validated once, like the runner with a loaded scenario)."""
        if check:
            n = self.estimate.n
            A = as_matrix("A", A, (n, n))
            B = as_matrix("B", B, (n, None))
            u = as_vector("u", u, B.shape[1])
            W = as_psd("W", W, n)
        X = A @ self.P @ A.T
        X = 0.5 * (X + X.T)
        p = math.nan
        if X.shape[0] == 2 and self.criterion == "volume":
            p = _volume_parameter_2x2(X, W)
        if math.isnan(p):
            p = minkowski_parameter(X, W, self.criterion)
        return Ellipsoid.trusted(A @ self.xhat + B @ u, _sum_shape(X, W, p)), p

    def step(
        self, u: Array, y: Array, *, A: Array, B: Array, C: Array, W: Array, V: Array,
        check: bool = True,
    ) -> FilterStep:
        """Predict with (A, B, u, W(k)) then update with y(k+1), C, V(k+1).

        NaN or inf in y is always an error; ``check=False`` skips the shape and PSD
        validation of the other inputs (validated once by the caller)."""
        prior, p = self.predict(u, A, B, W, check=check)
        if check:
            y = as_vector("y", y)
            C = as_matrix("C", C, (y.shape[0], prior.n))
            V = as_psd("V", V, y.shape[0], definite=True)
        elif not np.all(np.isfinite(y)):
            y = as_vector("y", y)  # raises NotFiniteError naming y
        fused = fuse_measurement(prior, C, V, y, self.criterion, check=False)
        event = ""
        if fused.beta_min <= 0.0:
            if self.on_inconsistent == "raise":
                raise InconsistentMeasurementError(
                    f"measurement at k={self.k + 1} is inconsistent with the bounds: the set "
                    f"{{x: (y - Cx)' V^-1 (y - Cx) <= 1}} misses the predicted ellipsoid "
                    f"(min beta = {fused.beta_min:.4g} <= 0)",
                    k=self.k + 1,
                    beta_min=fused.beta_min,
                )
            if self.on_inconsistent == "skip":
                event = "skipped"
                self.estimate = prior
                self.k += 1
                return FilterStep(prior.center, prior.shape, p, 0.0, math.nan, event)
            factor = 1.0
            while fused.beta_min <= 0.0:
                factor *= INFLATE_FACTOR
                fused = fuse_measurement(prior, C, V * factor, y, self.criterion, check=False)
            event = f"inflated:{factor:.6g}"
        self.estimate = fused.ellipsoid
        self.k += 1
        return FilterStep(self.xhat, self.P, p, fused.q, fused.beta, event)
