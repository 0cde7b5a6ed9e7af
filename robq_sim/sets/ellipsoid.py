"""The ellipsoid value E(c, S) = {z : (z - c)^T S^+ (z - c) <= 1, z - c in range(S)} and its calculus.

S may be singular (a degenerate, flat ellipsoid). Operations: membership, support
function, seeded sampling (inside, on the boundary, truncated Gaussian), affine map.

The calculus lives beside it, one concept per module: the outer Minkowski sum and its
parameter (:mod:`robq_sim.sets.minkowski`), the fusion with a measurement set
{x : (y - Cx)^T V^-1 (y - Cx) <= 1} (:mod:`robq_sim.sets.fusion`), the outward-safe rounding
cover (:mod:`robq_sim.sets.rounding`); each imports :class:`Ellipsoid` from here.

Scale. Nothing here decides by a fixed ratio of eigenvalues. Membership solves with a
Cholesky factor and treats S as flat only when it is numerically singular (see
:mod:`robq_sim.linalg`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from robq_sim.arrays import Array
from robq_sim.checks import as_matrix, as_psd, as_vector
from robq_sim.errors import InputError
from robq_sim.linalg import EPS, cholesky_lower, lapack, roundoff_tolerance, sqrt_factor, sym

__all__ = [
    "Ellipsoid",
    "ball_point_floats",
    "closed_form_2x2",
    "sample_ball",
    "sample_ball_point",
]


SampleKind = Literal["uniform", "boundary", "truncated-gaussian"]
_U = 0.5 * EPS  # unit round-off


def sample_ball(rng: np.random.Generator, n: int, count: int, kind: SampleKind = "uniform") -> Array:
    """``count`` seeded points (count, n) of the unit ball: uniform inside, uniform on the
    sphere, or a Gaussian N(0, I/9) truncated to the ball (resampled until inside)."""
    if kind == "truncated-gaussian":
        out = np.empty((count, n))
        filled = 0
        while filled < count:
            cand = rng.standard_normal((max(count - filled, 1) * 2, n)) / 3.0
            cand = cand[np.sum(cand * cand, axis=1) <= 1.0]
            take = min(len(cand), count - filled)
            out[filled : filled + take] = cand[:take]
            filled += take
        return out
    if count == 1 and n <= 2 and kind in ("uniform", "boundary"):
        return sample_ball_point(rng, n, kind).reshape(1, n)
    d = rng.standard_normal((count, n))
    norms = np.linalg.norm(d, axis=1, keepdims=True)
    norms[norms == 0.0] = 1.0
    d = d / norms
    if kind == "boundary":
        return d
    if kind == "uniform":
        return d * rng.random((count, 1)) ** (1.0 / n)
    raise InputError(
        f"kind: expected 'uniform', 'boundary' or 'truncated-gaussian', found {kind!r}"
    )


def sample_ball_point(rng: np.random.Generator, n: int, kind: SampleKind = "uniform") -> Array:
    """One seeded point (n,) of the unit ball: ``sample_ball(rng, n, 1, kind)[0]``, the same
    draws in the same order and the same bits. For n <= 2 (uniform, boundary) in scalars:
    the draws are the same (numpy fills a (1, n) array from the stream as it fills (n,),
    and ``random()`` is the first value of ``random((1, 1))``) and so are the operations
    (numpy's norm of two entries is sqrt(d0^2 + d1^2); its power 1/2 is sqrt, its power 1
    the identity), without the array calls."""
    if n > 2 or kind not in ("uniform", "boundary"):
        return sample_ball(rng, n, 1, kind)[0]
    return np.array(ball_point_floats(rng, n, kind))


def ball_point_floats(rng: np.random.Generator, n: int, kind: str) -> list[float]:
    """:func:`sample_ball_point`'s point for n <= 2 (uniform, boundary) as Python floats.

    Parameters
    ----------
    rng : numpy.random.Generator
        The seeded source (one normal draw per coordinate, then one uniform for "uniform").
    n : int
        The dimension, 1 or 2.
    kind : str
        "uniform" (inside the ball) or "boundary" (on the sphere).

    Returns
    -------
    list of float
        The point's n coordinates (the same draws and operations as
        :func:`sample_ball_point`, without building an array).
    """
    d = rng.standard_normal(n).tolist()
    # d0^2 + d1^2 written out: the builtin sum of floats is compensated from Python 3.12
    nrm = math.sqrt(d[0] * d[0] + d[1] * d[1] if n == 2 else d[0] * d[0])
    if nrm == 0.0:
        nrm = 1.0
    if kind == "uniform":
        r = rng.random()
        f = math.sqrt(r) if n == 2 else r
        return [v / nrm * f for v in d]
    return [v / nrm for v in d]

#: float64's dtype (an identity test before the slower equality)
_F64 = np.dtype(np.float64)

#: The closed form of a 2 x 2 membership decides only pivots above this ratio (8 times
#: the definiteness threshold 2 n eps; below, the general path's own test decides).
_PIVOT_SURE_2 = 4.0 * roundoff_tolerance(2)


def closed_form_2x2(s00: float, s01: float, s11: float, d0: float, d1: float,
                     limit: float) -> float | None:
    """d' S^-1 d for S = [[s00, s01], [s01, s11]] by its Cholesky factor in scalars, or
    None where the general path (LAPACK's Cholesky and triangular solve) might decide
    differently: S flat or near the definiteness threshold (pivot ratio at or below
    :data:`_PIVOT_SURE_2`), or the value within a bound on the two computations'
    difference of ``limit`` (the membership threshold 1 + rtol).

    The bound (u = eps/2): each path computes l10 = s01/l00 within 3u and the pivot
    s11 - l10^2 within 8u (s11 + l10^2) <= 16u s11 of the exact values (l10^2 <= s11
    for PSD S), so they differ by at most twice that; z0 = d0/l00 within 4u, the
    residual d1 - l10 z0 within 16u (|d1| + |l10 z0|), l11 = sqrt(piv) within
    16u s11/piv + 2u relative. The value's bound adds 2 |z| dz + dz^2 per coordinate
    and 4u of the sum, and is doubled for margin.

    Parameters
    ----------
    s00, s01, s11 : float
        The entries of the symmetric S (2, 2).
    d0, d1 : float
        The point's offset from the centre.
    limit : float
        The membership threshold (1 + rtol) the value is compared with.

    Returns
    -------
    float or None
        d' S^-1 d, or None where the general path decides.
    """
    if not (s00 > 0.0 and s11 > 0.0):
        return None
    l00 = math.sqrt(s00)
    l10 = s01 / l00
    piv = s11 - l10 * l10
    if not piv > _PIVOT_SURE_2 * s11:
        return None
    l11 = math.sqrt(piv)
    z0 = d0 / l00
    r1 = d1 - l10 * z0
    z1 = r1 / l11
    val = z0 * z0 + z1 * z1
    dz0 = 8.0 * _U * abs(z0)
    dz1 = abs(z1) * (32.0 * _U * s11 / piv + 4.0 * _U) + 32.0 * _U * (abs(d1) + abs(l10 * z0)) / l11
    err = 2.0 * (2.0 * abs(z0) * dz0 + dz0 * dz0 + 2.0 * abs(z1) * dz1 + dz1 * dz1 + 4.0 * _U * val)
    if abs(val - limit) <= err or not math.isfinite(val):
        return None
    return val

@dataclass(frozen=True)
class Ellipsoid:
    """The ellipsoid E(c, S) = {c + L s : |s| <= 1}, L L' = S.

    Attributes
    ----------
    center : ndarray
        The centre c (n,).
    shape : ndarray
        The shape S (n, n), symmetric positive semidefinite (singular allowed).

    Raises
    ------
    ShapeError
        When the shapes do not fit.
    NotSymmetricError, NotPSDError, NotFiniteError
        When S is not symmetric PSD or holds NaN or inf.

    Examples
    --------
    >>> import numpy as np
    >>> from robq_sim import Ellipsoid
    >>> E = Ellipsoid([0.0, 0.0], np.diag([4.0, 1.0]))
    >>> bool(E.contains(np.array([1.9, 0.0]))), bool(E.contains(np.array([0.0, 1.1])))
    (True, False)
    >>> E.support(np.array([1.0, 0.0]))
    2.0
    """

    center: Array
    shape: Array

    def __post_init__(self) -> None:
        c = as_vector("center", self.center)
        S = as_psd("shape", self.shape, c.shape[0])
        object.__setattr__(self, "center", c)
        object.__setattr__(self, "shape", S)

    @classmethod
    def trusted(cls, center: Array, shape: Array) -> Ellipsoid:
        """Build without validation: for results that are symmetric PSD by construction.

        Parameters
        ----------
        center : ndarray
            The centre (n,), float64.
        shape : ndarray
            The shape (n, n), symmetric PSD.

        Returns
        -------
        Ellipsoid
            E(center, shape).
        """
        obj = object.__new__(cls)
        d = obj.__dict__  # a frozen dataclass's fields, set as object.__setattr__ sets them
        d["center"] = center
        d["shape"] = shape
        return obj

    @property
    def n(self) -> int:
        """The dimension n."""
        return int(self.center.shape[0])

    def factor(self) -> Array:
        """A square-root factor of the shape.

        Returns
        -------
        ndarray
            L (n, n) with L L' = S, so that E = {c + L s : |s| <= 1}.
        """
        return sqrt_factor(self.shape)

    def contains(self, points: Array, rtol: float = 1e-9) -> bool | NDArray[np.bool_]:
        """Membership of one point or many.

        Solves with a Cholesky factor of S whenever S is numerically definite (whatever its
        condition number); only a numerically singular S is treated as flat, and then a
        component outside range(S) must be below (rtol + 2 n eps) sqrt(max eig S). For n = 2
        the factor and the solve are a closed form in scalars (one point: no numpy call), used
        only where its verdict is certain to be the general path's (see
        :func:`closed_form_2x2`). A set made by the loop bank may carry that closed form's
        verdict for the true state it was made with (computed there, compiled, by the same
        operations): the same point (by value) and rtol read it instead.

        Parameters
        ----------
        points : ndarray
            One point (n,) or many (count, n).
        rtol : float, optional
            Relative slack that absorbs round-off: points within (1 + rtol) of the boundary count
            as inside (default 1e-9).

        Returns
        -------
        bool or ndarray of bool
            The verdict for one point, or one per row.
        """
        c = self.center
        if type(points) is np.ndarray and points.shape == (2,) and c.shape == (2,):
            if ((points.dtype is _F64 or points.dtype == np.float64)
                    and (c.dtype is _F64 or c.dtype == np.float64)):
                p0, p1 = points.tolist()
                hint = self.__dict__.get("_inside")
                if hint is not None and hint[0] == p0 and hint[1] == p1 and hint[2] == rtol:
                    return hint[3]  # this closed form's verdict, decided where the set was made
                c0, c1 = c.tolist()
                d0, d1 = p0 - c0, p1 - c1  # in floats: numpy's difference, to the bit
            else:
                d0, d1 = (points - c).tolist()
            S = self.shape
            if S.dtype is _F64 or S.dtype == np.float64:
                (s00, s01), (_, s11) = S.tolist()
            else:
                s00, s01, s11 = float(S[0, 0]), float(S[0, 1]), float(S[1, 1])
            val = closed_form_2x2(s00, s01, s11, d0, d1, 1.0 + rtol)
            if val is not None:
                return val <= 1.0 + rtol
        pts = np.atleast_2d(np.asarray(points, dtype=float))
        inside = self._mahalanobis_rows(pts - self.center, rtol) <= 1.0 + rtol
        if np.ndim(points) == 1:
            return bool(inside[0])
        return inside

    def _mahalanobis_rows(self, d: Array, rtol: float, small: bool = True) -> Array:
        """(z - c)^T S^+ (z - c) for rows d = z - c (count, n); inf off range(S).
        ``small``: n = 2 by the closed form where it decides as the general path does
        (rows it cannot certify, and ``small=False``, take the general path)."""
        S = self.shape
        n = S.shape[0]
        if n == 2 and small:
            s00, s01, s11 = float(S[0, 0]), float(S[0, 1]), float(S[1, 1])
            if s00 > 0.0 and s11 > 0.0:
                # closed_form_2x2 on every row (the same operations, vectorised)
                l00 = math.sqrt(s00)
                l10 = s01 / l00
                piv = s11 - l10 * l10
                if piv > _PIVOT_SURE_2 * s11:
                    l11 = math.sqrt(piv)
                    z0 = d[:, 0] / l00
                    lz = l10 * z0
                    z1 = (d[:, 1] - lz) / l11
                    out: Array = z0 * z0 + z1 * z1
                    dz0 = 8.0 * _U * np.abs(z0)
                    dz1 = (np.abs(z1) * (32.0 * _U * s11 / piv + 4.0 * _U)
                           + 32.0 * _U * (np.abs(d[:, 1]) + np.abs(lz)) / l11)
                    err = 2.0 * (2.0 * np.abs(z0) * dz0 + dz0 * dz0 + 2.0 * np.abs(z1) * dz1
                                 + dz1 * dz1 + 4.0 * _U * out)
                    unsure = (np.abs(out - (1.0 + rtol)) <= err) | ~np.isfinite(out)
                    # one row at a time: LAPACK's solve with several right-hand sides
                    # may round differently from its solve of one
                    for i in np.flatnonzero(unsure).tolist():
                        out[i] = self._mahalanobis_rows(d[i : i + 1], rtol, small=False)[0]
                    return out
        if n > 0:
            L = cholesky_lower(S)
            if L is not None:
                z = lapack.dtrtrs(L, np.ascontiguousarray(d.T), lower=1)[0]
                return np.asarray(np.sum(z * z, axis=0))
        # numerically singular: a flat ellipsoid, judged in its eigenbasis
        w, U = np.linalg.eigh(S)
        wmax = max(float(w[-1]), 0.0) if w.size else 0.0
        pos = w > roundoff_tolerance(n) * wmax
        coords = d @ U
        val = np.sum(coords[:, pos] ** 2 / w[pos], axis=1)
        off = np.sqrt(np.sum(coords[:, ~pos] ** 2, axis=1))
        scale = math.sqrt(wmax)
        val[off > (rtol + roundoff_tolerance(n)) * scale] = math.inf
        return np.asarray(val)

    def mahalanobis_sq(self, point: Array) -> float:
        """(z - c)' S^+ (z - c) for one point, decided as in :meth:`contains`.

        Parameters
        ----------
        point : ndarray
            The point z (n,).

        Returns
        -------
        float
            The value (inf if z - c leaves range(S) beyond a 1e-9 relative slack).
        """
        d = as_vector("point", point, self.n) - self.center
        return float(self._mahalanobis_rows(d.reshape(1, -1), 1e-9)[0])

    def support(self, direction: Array) -> float:
        """The support function h(d) = max over z in E of d' z = d' c + sqrt(d' S d).

        Parameters
        ----------
        direction : ndarray
            The direction d (n,).

        Returns
        -------
        float
            h(d).
        """
        d = as_vector("direction", direction, self.n)
        return float(d @ self.center + math.sqrt(max(float(d @ self.shape @ d), 0.0)))

    def sample(self, rng: np.random.Generator, count: int, kind: SampleKind = "uniform") -> Array:
        """Seeded points of E (see :func:`sample_ball`).

        Parameters
        ----------
        rng : numpy.random.Generator
            The stream.
        count : int
            How many points.
        kind : {"uniform", "boundary", "truncated-gaussian"}, optional
            Uniform inside (default), uniform on the boundary, or a Gaussian N(0, S/9)
            truncated to E.

        Returns
        -------
        ndarray
            The points (count, n).
        """
        s = sample_ball(rng, self.n, count, kind)
        return self.center + s @ self.factor().T

    def affine(self, M: Array, t: Array | None = None) -> Ellipsoid:
        """The image {M z + t : z in E} = E(M c + t, M S M').

        Parameters
        ----------
        M : ndarray
            The map (k, n).
        t : ndarray, optional
            The offset (k,).

        Returns
        -------
        Ellipsoid
            The image, in R^k.
        """
        M = as_matrix("M", M, (None, self.n))
        c = M @ self.center
        if t is not None:
            c = c + as_vector("t", t, M.shape[0])
        return Ellipsoid(c, sym(M @ self.shape @ M.T))

    def volume_log(self) -> float:
        """log det S; the volume is proportional to sqrt(det S).

        Returns
        -------
        float
            log det S (-inf when S is singular).
        """
        sign, logdet = np.linalg.slogdet(self.shape)
        return float(logdet) if sign > 0 else -math.inf
