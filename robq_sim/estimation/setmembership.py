"""The ellipsoidal set-membership filter of Huang et al. 2022, Section 3.1.

Predict: xhat(k|k-1) = A xhat + B u,  P(k|k-1) = (1 + 1/p) A P A^T + (1 + p) W;
update with y(k), V(k): the fusion in :func:`robq_sim.sets.fusion.fuse_measurement`.
p and q minimise the volume (default) or the trace. A, B, C, W and V are passed at
every call, so all of them may vary with k. W = 0 gives the exact image (p = inf).

Outward-safe: both halves inflate their result by a bound on its own rounding error
(:mod:`robq_sim.sets.rounding`'s module docstring gives the bound). For the prediction,
A P A^T is two products of n terms each, so its error is at most gamma_{2n} |A||P||A^T|
entrywise, the sum with W adds gamma_4 of each term, and the centre A xhat + B u is
within gamma_{n+m+1} (|A||xhat| + |B||u|); P(k|k-1) is scaled by 1 + eps_pred with
eps_pred from :func:`robq_sim.sets.rounding.rounding_cover`. The prior used by the fusion
therefore contains the exact predicted set, and the fusion's own inflation covers its
rounding, so the true state stays inside whatever the round-off. ``FilterStep.inflation``
reports (1 + eps_pred)(1 + eps_fuse) - 1; on the paper's examples it is about 1e-12,
7.4e-7 at most (Example 1's first update with boundary noise, where beta ~ 6e-9),
below 1e-6.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from types import ModuleType
from typing import Literal, NamedTuple

import numpy as np

from robq_sim.arrays import Array
from robq_sim.checks import as_matrix, as_psd, as_vector, expect_shape
from robq_sim.errors import InconsistentMeasurementError, InputError
from robq_sim.kernels import kernel_path
from robq_sim.sets import kernel_layout as lay
from robq_sim.sets import rounding
from robq_sim.sets.ellipsoid import Ellipsoid
from robq_sim.sets.fusion import fuse_measurement
from robq_sim.sets.minkowski import minkowski_parameter, minkowski_sum_error, minkowski_sum_shape, volume_root
from robq_sim.sets.rounding import gamma, rounding_cover, rounding_cover_2x2

__all__ = ["FilterStep", "InconsistencyPolicy", "SetMembershipFilter"]

InconsistencyPolicy = Literal["raise", "skip", "inflate"]

_G4, _G8 = gamma(4), gamma(8)

#: Factor by which V is inflated per try under the "inflate" policy.
INFLATE_FACTOR = 1.5


_kernels: ModuleType | None = None


def _kernel_module() -> ModuleType:
    """robq_sim.sets.filter_kernels, imported (and its machine code loaded from
    numba's cache, compiled on a first run) on the first n = 2 step."""
    global _kernels
    if _kernels is None:
        from robq_sim.kernels import load_kernels

        _kernels = load_kernels("robq_sim.sets.filter_kernels")
    return _kernels


class FilterStep(NamedTuple):
    """The estimate after one predict + update: xhat (n,), P (n, n), the parameters p
    (prediction), q (fusion; 0 = measurement unused), beta, ``event``: "" normally,
    "skipped" or "inflated:<factor>" when the measurement was inconsistent, and
    ``inflation``: the relative enlargement of P that covers this step's rounding."""

    xhat: Array
    P: Array
    p: float
    q: float
    beta: float
    event: str = ""
    inflation: float = 0.0


def _volume_parameter_2x2(X: Array, W: Array) -> float:
    """Minimum-volume p for n = 2 with W definite, in scalar arithmetic: W and X scaled
    so that W has unit diagonal (the eigenvalues of W^-1 X do not change, and the
    scaling removes any difference of units between the two states), the eigenvalues
    of W^-1 X from its trace and determinant, then the same bracketed root as the
    generic path. NaN where the scaled W is within 1e-8 of singular (its correlation
    above 1 - 5e-9) or X is zero: the generic, balanced path handles those."""
    w00, w01, w11 = float(W[0, 0]), float(W[0, 1]), float(W[1, 1])
    x00, x01, x11 = float(X[0, 0]), float(X[0, 1]), float(X[1, 1])
    if not (w00 > 0.0 and w11 > 0.0) or x00 + x11 <= 0.0:
        return math.nan
    s0, s1 = 1.0 / math.sqrt(w00), 1.0 / math.sqrt(w11)
    rho = w01 * s0 * s1
    detW = 1.0 - rho * rho
    if not detW > 1e-8:
        return math.nan
    x00, x01, x11 = x00 * s0 * s0, x01 * s0 * s1, x11 * s1 * s1
    # tr(W^-1 X) and det(W^-1 X) in the scaled basis
    tr = (x00 - 2.0 * rho * x01 + x11) / detW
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
            return volume_root([g2, g1], 2)
        step = f / df
        p -= step
        if abs(step) <= 4e-16 * p:
            return p
    return volume_root([g2, g1], 2)


def _prediction_cover_2(A: Array, P: Array, W: Array, p: float, S: Array, xhat: Array,
                        B: Array, u: Array) -> float:
    """The prediction's rounding cover for n = 2 in scalar arithmetic: the same bound as the
    generic path (minkowski_sum_error with k = 2n, then rounding_cover), without numpy calls."""
    a00, a01, a10, a11 = abs(float(A[0, 0])), abs(float(A[0, 1])), abs(float(A[1, 0])), abs(float(A[1, 1]))
    p00, p01, p11 = abs(float(P[0, 0])), abs(float(P[0, 1])), abs(float(P[1, 1]))
    t00, t01 = a00 * p00 + a01 * p01, a00 * p01 + a01 * p11  # |A||P|
    t10, t11 = a10 * p00 + a11 * p01, a10 * p01 + a11 * p11
    x00 = t00 * a00 + t01 * a01  # |A||P||A'|
    x01 = t00 * a10 + t01 * a11
    x11 = t10 * a10 + t11 * a11
    if math.isinf(p):
        g = _G4
        e00, e01, e11 = g * x00, g * x01, g * x11
    elif p == 0.0:
        e00 = e01 = e11 = 0.0
    else:
        g, fx, fw = _G8, 1.0 + 1.0 / p, 1.0 + p
        e00 = g * (fx * x00 + fw * abs(float(W[0, 0])))
        e01 = g * (fx * x01 + fw * abs(float(W[0, 1])))
        e11 = g * (fx * x11 + fw * abs(float(W[1, 1])))
    m = B.shape[1]
    if m == 1:
        au = abs(float(u[0]))
        bu0, bu1 = abs(float(B[0, 0])) * au, abs(float(B[1, 0])) * au
    else:
        bu = np.abs(B) @ np.abs(u)
        bu0, bu1 = float(bu[0]), float(bu[1])
    ax0, ax1 = abs(float(xhat[0])), abs(float(xhat[1]))
    gc = gamma(2 + m + 1)
    c0 = gc * (a00 * ax0 + a01 * ax1 + bu0)
    c1 = gc * (a10 * ax0 + a11 * ax1 + bu1)
    return rounding_cover_2x2(float(S[0, 0]), float(S[0, 1]), float(S[1, 1]), e00, e01, e11, c0, c1, 0.0)


def _call_kernel(name: str, args: tuple[object, ...], *outs: Array) -> int:
    """Run the compiled kernel ``name`` on ``args``, the cover scale and ``outs``: its status
    (0 = done), or 1 (the general path) when an argument is not a float64 array of the
    right rank. Read-only or non-float arrays are copied once and tried again."""
    if _kernels is None and kernel_path() != "compiled":
        return 1  # the numpy path of this process (robq_sim.kernels)
    fn = getattr(_kernel_module(), name)
    try:
        return int(fn(*args, rounding.COVER_SCALE, *outs))
    except TypeError:
        pass
    try:
        arrs = [np.array(a, dtype=np.float64) for a in args]
    except (TypeError, ValueError):
        return 1
    try:
        return int(fn(*arrs, rounding.COVER_SCALE, *outs))
    except TypeError:  # a rank the kernel does not take: the general path names it
        return 1


def _prior_of(out: Array) -> Ellipsoid:
    """The set in the n = 2 kernels' result array (its centre and shape slots)."""
    c = lay.OUT_CENTRE
    return Ellipsoid.trusted(out[c:c + 2], out[lay.OUT_SHAPE:lay.OUT_SHAPE + 4].reshape(2, 2))


class SetMembershipFilter:
    """Holds E(xhat(k), P(k)) and advances it by ``step(u, y, ...)``.

    Each step predicts with the outer Minkowski sum of A E B u and E(0, W) and fuses the
    reading's set {x : (y - C x)' V^-1 (y - C x) <= 1}, both with the parameter that
    minimises the criterion, and inflates P by a bound on its own rounding so that
    containment survives floating point (docs/method.md).

    Parameters
    ----------
    xhat0 : ndarray
        The initial centre (n,).
    P0 : ndarray
        The initial shape (n, n): x(0) in E(xhat0, P0).
    criterion : {"volume", "trace"}, optional
        What the predict and update parameters minimise: log det (the paper's; default) or
        the trace of the shape.
    on_inconsistent : {"raise", "skip", "inflate"}, optional
        When the measurement set misses the predicted ellipsoid (beta <= 0): raise
        InconsistentMeasurementError (default), keep the prediction, or scale V by 1.5 until
        the sets meet. Both "skip" and "inflate" record the event.

    Raises
    ------
    InputError
        When ``criterion`` or ``on_inconsistent`` is none of its values.

    Examples
    --------
    >>> import numpy as np
    >>> from robq_sim import SetMembershipFilter
    >>> f = SetMembershipFilter([2.0, 10.0], 100.0 * np.eye(2))
    >>> A, B, C = np.array([[1.0, 0.01], [-11.725, 0.538]]), np.array([[0.0], [11.725]]), np.eye(1, 2)
    >>> s = f.step(np.zeros(1), np.array([1.5]), A=A, B=B, C=C, W=np.diag([9.0, 25.0]), V=np.array([[4e-4]]))
    >>> bool(s.P[0, 0] < 1e-3)  # the reading (bound 0.02) pins the position: sqrt(P00) ~ 0.03
    True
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
        self._pred_inflation = 0.0
        #: the compiled kernels (robq_sim.sets.filter_kernels) under the volume
        #: criterion: the whole step at n = 2 (``_small``), the prediction for n > 2 (the
        #: fusion's own kernels serve the update there)
        self._compiled = criterion == "volume"
        self._small = self._compiled and self.estimate.n == 2
        #: ``_step_bound``'s compiled n = 2 step (None: not looked up yet; False: none)
        self._step2: object = None

    @property
    def xhat(self) -> Array:
        """The estimate's centre (n,)."""
        return self.estimate.center

    @property
    def P(self) -> Array:
        """The estimate's shape (n, n)."""
        return self.estimate.shape

    def predict(
        self, u: Array, A: Array, B: Array, W: Array, *, check: bool = True
    ) -> tuple[Ellipsoid, float]:
        """The predicted set E(A xhat + B u, (1 + eps)((1 + 1/p) A P A' + (1 + p) W)) and p.

        eps covers the rounding (module docstring). Under the volume criterion it runs compiled
        (the same formulas; ``robq_sim.sets.filter_kernels``). The filter's estimate is not changed.

        Parameters
        ----------
        u : ndarray
            The control (m,).
        A : ndarray
            The state matrix (n, n).
        B : ndarray
            The input matrix (n, m).
        W : ndarray
            The disturbance bound W(k) (n, n).
        check : bool, optional
            False skips the value validation (for callers whose inputs were validated once, like
            the runner with a loaded scenario); shapes are always compared.

        Returns
        -------
        prior : Ellipsoid
            The predicted set.
        p : float
            The Minkowski parameter used.

        Raises
        ------
        ShapeError
            Naming the argument whose shape does not fit.
        """
        n = self.estimate.n
        if check:
            A = as_matrix("A", A, (n, n))
            B = as_matrix("B", B, (n, None))
            u = as_vector("u", u, B.shape[1])
            W = as_psd("W", W, n)
        else:
            nn = (n, n)
            if (np.shape(A) != nn or np.shape(W) != nn or np.ndim(B) != 2 or B.shape[0] != n
                    or np.shape(u) != (B.shape[1],)):
                expect_shape("A", A, nn)
                expect_shape("B", B, (n, None))
                expect_shape("u", u, (B.shape[1],))
                expect_shape("W", W, nn)
        P = self.P
        if self._small and n == 2:  # (an estimate of another size may have been set)
            out = np.empty(lay.OUT_SIZE)
            if _call_kernel("predict2", (A, B, u, P, self.xhat, W), out) == 0:
                self._pred_inflation = float(out[lay.OUT_EPS_PRED])
                return _prior_of(out), float(out[lay.OUT_P])
        elif n > 2 and self._compiled:
            xo, So, so = np.empty(n), np.empty((n, n)), np.empty(2)
            if _call_kernel("predict_n", (A, B, u, P, self.xhat, W), xo, So, so) == 0:
                p_n, self._pred_inflation = so.tolist()
                return Ellipsoid.trusted(xo, So), p_n
        X = A @ P @ A.T
        X = 0.5 * (X + X.T)
        p = math.nan
        if n == 2 and self.criterion == "volume":
            p = _volume_parameter_2x2(X, W)
        if math.isnan(p):
            p = minkowski_parameter(X, W, self.criterion)
        S = minkowski_sum_shape(X, W, p)
        center = A @ self.xhat + B @ u
        if n == 2:
            eps = _prediction_cover_2(A, P, W, p, S, self.xhat, B, u)
        else:
            Aa = np.abs(A)
            E = minkowski_sum_error(Aa @ np.abs(P) @ Aa.T, W, p, 2 * n)
            cerr = gamma(n + B.shape[1] + 1) * (Aa @ np.abs(self.xhat) + np.abs(B) @ np.abs(u))
            eps = rounding_cover(S, E, cerr)
        self._pred_inflation = eps
        return Ellipsoid.trusted(center, S * (1.0 + eps)), p

    def _bound_path(self) -> Callable[..., FilterStep] | None:
        """The runner's way to ``step(..., check=False)`` (``_step_bound``), or None for a
        subclass, a class or an instance whose ``step`` is another one."""
        plain = type(self).step is _PLAIN_STEP and "step" not in self.__dict__
        return self._step_bound if plain else None

    def _step_bound(self, u: Array, y: Array, A: Array, B: Array, C: Array, W: Array,
                    V: Array) -> FilterStep:
        """``step(u, y, A=A, ..., check=False)`` for the runner, whose inputs were validated
        once: the compiled n = 2 step called directly, the same numbers; every other case
        (another n or criterion, the numpy path, an argument the kernel does not take, a
        reading its closed forms do not cover) is :meth:`step` itself."""
        fn = self._step2
        if fn is None:
            fn = self._step2 = False
            if self._small and (_kernels is not None or kernel_path() == "compiled"):
                fn = self._step2 = _kernel_module().step2
        est = self.estimate
        if fn is not False and est.center.shape == (2,):
            out = np.empty(lay.OUT_SIZE)
            try:
                status = fn(A, B, u, est.shape, est.center, W, C, V, y,  # type: ignore[operator]
                            rounding.COVER_SCALE, out)
            except TypeError:  # a dtype or rank the kernel does not take: step() converts
                status = -1
            if status == 0:
                est = self.estimate = _prior_of(out)
                self.k += 1
                v = out.tolist()
                return FilterStep(est.center, est.shape, v[lay.OUT_P], v[lay.OUT_Q],
                                  v[lay.OUT_BETA], "", v[lay.OUT_INFLATION])
        return self.step(u, y, A=A, B=B, C=C, W=W, V=V, check=False)

    def step(
        self, u: Array, y: Array, *, A: Array, B: Array, C: Array, W: Array, V: Array,
        check: bool = True,
    ) -> FilterStep:
        """Predict with (A, B, u, W(k)), then update with the reading y(k+1).

        NaN or inf in y is always an error, and shapes are always compared. n = 2 under the
        volume criterion runs as one compiled call (:mod:`robq_sim.sets.filter_kernels`:
        the same formulas and rounding cover, the prediction's products in scalars; the scalar
        fusion for one output, the whitened one for more); inconsistent readings and the cases
        its closed forms do not cover take the general path.

        Parameters
        ----------
        u : ndarray
            The control u(k) (m,).
        y : ndarray
            The reading y(k+1) (r,).
        A : ndarray
            The state matrix (n, n).
        B : ndarray
            The input matrix (n, m).
        C : ndarray
            The output matrix (r, n).
        W : ndarray
            The disturbance bound W(k) (n, n).
        V : ndarray
            The measurement bound V(k+1) (r, r).
        check : bool, optional
            False skips the finiteness, symmetry and definiteness validation of the inputs other
            than y (validated once by the caller).

        Returns
        -------
        FilterStep
            The new estimate (xhat, P), the parameters p, q, beta, the event ("" normally,
            "skipped" or "inflated:<factor>") and the rounding inflation.

        Raises
        ------
        InconsistentMeasurementError
            Under ``on_inconsistent="raise"``, when the reading misses the predicted set.
        ShapeError
            Naming the argument whose shape does not fit.
        NotFiniteError
            When y holds NaN or inf.
        """
        if check:
            n = self.estimate.n
            A = as_matrix("A", A, (n, n))
            B = as_matrix("B", B, (n, None))
            u = as_vector("u", u, B.shape[1])
            W = as_psd("W", W, n)
            y = as_vector("y", y)
            C = as_matrix("C", C, (y.shape[0], n))
            V = as_psd("V", V, y.shape[0], definite=True)
        prior: Ellipsoid | None = None
        if self._small:
            est = self.estimate
            out = np.empty(lay.OUT_SIZE)
            status = _call_kernel("step2", (A, B, u, est.shape, est.center, W, C, V, y), out)
            if status == 0:
                est = self.estimate = _prior_of(out)
                self.k += 1
                return FilterStep(est.center, est.shape, float(out[lay.OUT_P]),
                                  float(out[lay.OUT_Q]), float(out[lay.OUT_BETA]), "",
                                  float(out[lay.OUT_INFLATION]))
            if status == 2:  # the prediction is done; the fusion needs the general path
                prior = _prior_of(out)
                p = float(out[lay.OUT_P])
                self._pred_inflation = float(out[lay.OUT_EPS_PRED])
        if prior is None:
            prior, p = self.predict(u, A, B, W, check=False)
        if not check:
            if not np.all(np.isfinite(y)):
                y = as_vector("y", y)  # raises NotFiniteError naming y
            ys = np.shape(y)
            r = ys[0] if len(ys) == 1 else -1
            if r < 0 or np.shape(C) != (r, prior.n) or np.shape(V) != (r, r):
                expect_shape("y", y, (None,))
                expect_shape("C", C, (r, prior.n))
                expect_shape("V", V, (r, r))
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
                return FilterStep(prior.center, prior.shape, p, 0.0, math.nan, event,
                                  self._pred_inflation)
            factor = 1.0
            while fused.beta_min <= 0.0:
                factor *= INFLATE_FACTOR
                fused = fuse_measurement(prior, C, V * factor, y, self.criterion, check=False)
            event = f"inflated:{factor:.6g}"
        self.estimate = fused.ellipsoid
        self.k += 1
        infl = (1.0 + self._pred_inflation) * (1.0 + fused.inflation) - 1.0
        return FilterStep(self.xhat, self.P, p, fused.q, fused.beta, event, infl)


#: SetMembershipFilter.step as defined here (see ``_bound_path``)
_PLAIN_STEP = SetMembershipFilter.step
