"""Random Theorem-1 instances: the one generator behind the bench's agreement sweep and n-sweep
and the agreement tests (tests/test_fast.py).

An instance is (xhat, P, W, A, B, Q, R) with A of spectral radius in [0.7, 1.3] and Q, R, W,
P symmetric positive (semi)definite with log-spaced eigenvalues; a :class:`Spread` sets how
far their condition numbers and scales range. The draws are made in one fixed order, so a
seed gives the same instance wherever it is drawn.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import numpy as np

from robq_sim.control.base import ControlStep

__all__ = ["SWEEP", "WIDE", "RandomProblem", "Spread", "random_instance", "random_problem",
           "random_spd", "sweep_instance"]


def random_spd(rng: np.random.Generator, n: int, cond: float, scale: float,
               rank: int | None = None) -> np.ndarray:
    """A random symmetric PSD matrix with log-spaced eigenvalues.

    Parameters
    ----------
    rng : numpy.random.Generator
        The random source (one (n, n) standard-normal draw for the eigenvectors).
    n : int
        The size.
    cond : float
        The ratio of the largest eigenvalue to the smallest (>= 1).
    scale : float
        The largest eigenvalue.
    rank : int, optional
        When given, the smallest ``n - rank`` eigenvalues are set to zero.

    Returns
    -------
    ndarray
        The matrix (n, n), eigenvalues over [scale / cond, scale], symmetrised.
    """
    U, _ = np.linalg.qr(rng.standard_normal((n, n)))
    ev = scale * np.logspace(0.0, -np.log10(cond), n)
    if rank is not None:
        ev[rank:] = 0.0
    S = (U * ev) @ U.T
    return 0.5 * (S + S.T)


class Spread(NamedTuple):
    """How far a random instance's matrices range, in decades.

    Attributes
    ----------
    cond : tuple of float
        log10 of the largest condition number of Q, R, W and P (each drawn uniformly in
        log over [1, 10**cond]).
    scale : float
        Q's, W's and P's largest eigenvalue over 10**-scale..10**scale.
    r_scale : float
        R's largest eigenvalue over 10**-r_scale..10**r_scale times tr(B'QB).
    xhat : float
        |xhat| per component over 10**-xhat..10**xhat times sqrt(max(W's, P's scale)).
    """

    cond: tuple[float, float, float, float]
    scale: float
    r_scale: float
    xhat: float


#: The agreement sweep's: condition numbers up to 1e3 (Q, R), 1e6 (W), 1e12 (P), scales over
#: 1e-6..1e6.
WIDE = Spread((3.0, 3.0, 6.0, 12.0), 6.0, 3.0, 2.0)
#: The n-sweep's well-posed instances: condition numbers up to 1e2, scales over 0.1..10
#: (lambda of order one, where Clarabel's absolute tolerances are meaningful).
SWEEP = Spread((2.0, 2.0, 2.0, 2.0), 1.0, 1.0, 1.0)


class RandomProblem(NamedTuple):
    """One random instance, with the scales its W and P were drawn at.

    Attributes
    ----------
    step : ControlStep
        The instance as the control step k = 0.
    w_scale : float
        W's largest eigenvalue.
    p_scale : float
        P's largest eigenvalue.
    """

    step: ControlStep
    w_scale: float
    p_scale: float


def random_problem(rng: np.random.Generator, n: int, m: int, spread: Spread) -> RandomProblem:
    """A random instance of shape (n, m).

    Parameters
    ----------
    rng : numpy.random.Generator
        The random source: A, its radius, B, Q, R, the scales of W and P, W, P, xhat, in that
        order.
    n : int
        The number of states.
    m : int
        The number of inputs.
    spread : Spread
        How far the condition numbers and scales range (:data:`WIDE`, :data:`SWEEP`).

    Returns
    -------
    RandomProblem
        The instance and the scales of its W and P.
    """
    cq, cr, cw, cp = spread.cond
    s, sr = spread.scale, spread.r_scale
    A = rng.standard_normal((n, n))
    A *= rng.uniform(0.7, 1.3) / max(abs(np.linalg.eigvals(A)))
    B = rng.standard_normal((n, m))
    Q = random_spd(rng, n, 10 ** rng.uniform(0, cq), 10 ** rng.uniform(-s, s))
    btqb = float(np.trace(B.T @ Q @ B))
    R = random_spd(rng, m, 10 ** rng.uniform(0, cr), btqb * 10 ** rng.uniform(-sr, sr))
    sw, sp = 10 ** rng.uniform(-s, s), 10 ** rng.uniform(-s, s)
    W = random_spd(rng, n, 10 ** rng.uniform(0, cw), sw)
    P = random_spd(rng, n, 10 ** rng.uniform(0, cp), sp)
    xhat = (rng.standard_normal(n) * math.sqrt(max(sw, sp))
            * 10 ** rng.uniform(-spread.xhat, spread.xhat))
    return RandomProblem(ControlStep(0, xhat, P, W, A, B, Q, R), float(sw), float(sp))


def random_instance(rng: np.random.Generator) -> ControlStep:
    """A random instance of the agreement sweep.

    n in 2..6, m in 1..min(n, 3), the :data:`WIDE` spread; one in ten has W = 0, one in ten
    xhat = 0, one in ten a P of rank n - n // 2.

    Parameters
    ----------
    rng : numpy.random.Generator
        The random source.

    Returns
    -------
    ControlStep
        The instance at k = 0.
    """
    n = int(rng.integers(2, 7))
    m = 1 if rng.uniform() < 0.5 else int(rng.integers(1, min(n, 3) + 1))
    step = random_problem(rng, n, m, WIDE).step
    pick = rng.uniform()
    if pick < 0.1:
        step = dataclasses.replace(step, W=np.zeros((n, n)))
    elif pick < 0.2:
        step = dataclasses.replace(step, xhat=np.zeros(n))
    elif pick < 0.3:
        w, U = np.linalg.eigh(step.P)
        w[: n // 2] = 0.0
        step = dataclasses.replace(step, P=(U * w) @ U.T)
    return step


def sweep_instance(rng: np.random.Generator, n: int, m: int) -> ControlStep:
    """A random well-posed instance of shape (n, m) for the n-sweep (the :data:`SWEEP`
    spread; the hard cases are in the agreement tests).

    Parameters
    ----------
    rng : numpy.random.Generator
        The random source.
    n : int
        The number of states.
    m : int
        The number of inputs.

    Returns
    -------
    ControlStep
        The instance at k = 0.
    """
    return random_problem(rng, n, m, SWEEP).step
