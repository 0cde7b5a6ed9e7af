"""W's margin from held-out data, in any dimension, and W with and without the command steps.

W = c x W_data, W_data the minimum-volume centred ellipsoid of the fit residuals. The
smallest factor that covers a fraction q of residuals held out from the fit is

    c_q = the q-quantile over the held-out d of d' W_data^-1 d,

(c_1 = their max: every held-out residual inside c_1 W_data). Its 95% CI is a moving-block
bootstrap over the held-out residuals (blocks of ``block`` consecutive steps: the residuals
of a periodic excitation are correlated in time; resampling single steps would narrow the
interval). The margin in use is justified when it is at least c_1's upper CI bound; the
argument needs no picture of the ellipsoid, so it holds for the 2-D per-axis W and the 6-D
coupled one alike.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from robq_sim.arrays import Array
from robq_sim.errors import InputError
from robq_sim.identify.ellipsoids import min_volume_centred_ellipsoid, quad_form

__all__ = ["QUANTILES", "held_out_margin"]


#: The held-out fractions reported.
QUANTILES = (1.0, 0.99, 0.95)


def held_out_margin(D_fit: Array, D_val: Array, *, block: int = 25, reps: int = 400,
                    seed: int = 0, margin_in_use: float | None = None) -> dict[str, Any]:
    """The held-out factors c_q (module docstring) with moving-block bootstrap 95% CIs.

    Parameters
    ----------
    D_fit : numpy.ndarray
        (N, n) the fit residuals W_data is fitted on.
    D_val : numpy.ndarray
        (M, n) held-out residuals (at least 2 ``block``).
    block : int, optional
        The bootstrap's block length in steps (default 25).
    reps : int, optional
        Bootstrap resamples (default 400).
    seed : int, optional
        The bootstrap's random seed (default 0).
    margin_in_use : float, optional
        The margin to judge (None: not judged).

    Returns
    -------
    dict
        ``c`` and ``ci95`` by q (as strings "1.0", "0.99", "0.95"), ``n_fit``,
        ``n_validation``, ``dimension``, ``block``, ``reps``, ``margin_in_use`` and
        ``margin_covers_ci`` (margin_in_use >= c_1's upper CI end; None if not given).

    Raises
    ------
    InputError
        For residual arrays of mismatched or too small shape.
    """
    D_fit = np.asarray(D_fit, dtype=float)
    D_val = np.asarray(D_val, dtype=float)
    if D_fit.ndim != 2 or D_val.ndim != 2 or D_fit.shape[1] != D_val.shape[1]:
        raise InputError(f"residuals: expected (N, n) and (M, n), found {D_fit.shape} and {D_val.shape}")
    if D_val.shape[0] < 2 * block:
        raise InputError(f"D_val: expected at least {2 * block} held-out residuals, found {D_val.shape[0]}")
    Wd = min_volume_centred_ellipsoid(D_fit).W
    q = quad_form(D_val, Wd)
    c = {str(p): float(np.quantile(q, p)) for p in QUANTILES}
    rng = np.random.default_rng(seed)
    M = q.size
    n_blocks = -(-M // block)
    boot = np.empty((reps, len(QUANTILES)))
    for r in range(reps):
        starts = rng.integers(0, M - block + 1, n_blocks)
        sample = np.concatenate([q[s:s + block] for s in starts])[:M]
        boot[r] = np.quantile(sample, QUANTILES)
    lo, hi = np.percentile(boot, [2.5, 97.5], axis=0)
    ci = {str(p): [float(lo[i]), float(hi[i])] for i, p in enumerate(QUANTILES)}
    out: dict[str, Any] = {"c": c, "ci95": ci, "n_fit": int(D_fit.shape[0]), "n_validation": int(M),
                           "dimension": int(D_fit.shape[1]), "block": block, "reps": reps,
                           "margin_in_use": margin_in_use}
    out["margin_covers_ci"] = None if margin_in_use is None else bool(margin_in_use >= ci["1.0"][1])
    return out
