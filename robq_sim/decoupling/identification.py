"""Identification of the per-axis model x'' = a (u - x) - b x' (x in mm, u in mm, times in s).

Least-squares fits of (a, b) from sampled records: the forward-difference acceleration
regression at the physics rate (one or several records pooled), and a discrete
zero-order-hold fit at the control rate converted back with a matrix logarithm; the exact
response of the continuous model to a held command.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import logm

from robq_sim.arrays import Array
from robq_sim.errors import InputError
from robq_sim.identify.axis import accel_regression

__all__ = ["AXES", "PAPER_AB", "fit_accel_model", "fit_zoh_model", "model_response", "pooled_accel"]

AXES = ("X", "Y", "Z")

#: The paper's (a 1/s^2, b 1/s) per axis.
PAPER_AB: dict[str, tuple[float, float]] = {
    "X": (1172.5, 46.2),
    "Y": (536.8, 38.9),
    "Z": (2285.8, 132.2),
}


def model_response(a: float, b: float, u: Array, h: float, x0: Array | None = None) -> Array:
    """Exact response (N + 1, 2) [mm, mm/s] of x'' = a (u - x) - b x' to ``u`` (N,) mm held
    constant over each interval of ``h`` s (zero-order hold = the matrix exponential:
    :func:`robq_sim.identify.zoh_axis` run by :func:`robq_sim.identify.simulate`)."""
    from robq_sim.identify.axis import simulate, zoh_axis

    A, B = zoh_axis(a, b, h)
    u = np.asarray(u, dtype=float)
    start = np.zeros(2) if x0 is None else np.asarray(x0, dtype=float)
    return simulate(A, B, start, u.reshape(-1, 1))


def fit_accel_model(x: Array, u: Array, h: float) -> tuple[float, float]:
    """Least-squares (a 1/s^2, b 1/s) of x'' = a (u - x) - b x' from states ``x`` (N + 1, 2)
    [mm, mm/s] sampled every ``h`` s and commands ``u`` (N,) mm; x'' is the forward
    difference of the velocity (v(k+1) - v(k)) / h, which is what a semi-implicit physics
    step of length h applies."""
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    if x.ndim != 2 or x.shape[1] != 2 or u.shape != (x.shape[0] - 1,):
        raise InputError(f"x, u: expected (N + 1, 2) and (N,), found {x.shape}, {u.shape}")
    return accel_regression([x], [u], h)


def fit_zoh_model(x: Array, u: Array, T: float) -> tuple[float, float, Array, Array]:
    """Least-squares discrete model x(k+1) = Ad x(k) + Bd u(k) from samples every ``T`` s, and
    the continuous (a, b) it implies: logm([[Ad, Bd], [0, 1]]) / T = [[Ac, Bc], [0, 0]],
    a = -Ac[1, 0], b = -Ac[1, 1]. Returns (a, b, Ad (2, 2), Bd (2,))."""
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    Phi = np.column_stack([x[:-1], u])
    theta, *_ = np.linalg.lstsq(Phi, x[1:], rcond=None)
    Ad, Bd = theta[:2].T, theta[2]
    aug = np.eye(3)
    aug[:2, :2] = Ad
    aug[:2, 2] = Bd
    L = np.real(logm(aug)) / T
    return float(-L[1, 0]), float(-L[1, 1]), Ad, Bd


def pooled_accel(xs: list[Array], us: list[Array], h: float) -> tuple[float, float]:
    """(a, b) from several records pooled: stacked forward-difference regressions."""
    kept_x, kept_u = [], []
    for x, u in zip(xs, us, strict=True):  # each record up to its first non-finite state
        ok = np.all(np.isfinite(x), axis=1)
        n = int(np.argmin(ok)) if not ok.all() else x.shape[0]
        kept_x.append(x[:n])
        kept_u.append(u[: n - 1])
    return accel_regression(kept_x, kept_u, h)

