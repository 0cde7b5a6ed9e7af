"""Baseline controllers for the closed-loop comparison, and the PD's tuning rule.

- :class:`HoldController` ("hold"): u = 0 on top of the servo (the robot holds the pose
  with its own servos; the outer loop adds nothing);
- :class:`TrackerPD` ("pd"): u(k) = -kp y(k) - kd (y(k) - y(k-1)) / T on the tracker's
  reading y (mm, deviation from the reference), u = 0 at k = 0 (no reading yet);
- :func:`tune_pd`: the PD's gains by a stated rule: the (kp, kd) of a grid that minimises
  the mean task-weighted cost (Q = diag(1, 0.001), R = 1 per axis) of the identified
  per-axis ZOH model x(k+1) = A x + B u under the tracker's noise (uniform in the ball of
  radius r, the reading's one component), x(0) uniform in the map's initial set, over
  ``tuning_seeds`` seeds none of the evaluation uses, summed over the three axes. No
  disturbance w is drawn: W is a worst-case bound, not a distribution, and the hold case
  has no command steps.

Units: mm, mm/s, s.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np

from robq_sim.arrays import Array
from robq_sim.control.base import Controller, ControlResult, ControlStep
from robq_sim.errors import InputError

__all__ = [
    "INTEGRATOR_STEPS",
    "PD_GRID",
    "TASK_Q",
    "HoldController",
    "IntegratingLaw",
    "PDTuning",
    "TrackerPD",
    "tune_pd",
]


#: Position-weighted task weights per axis: position error (mm^2) weighs 1000x velocity's.
TASK_Q = np.diag([1.0, 1e-3])
#: The PD grid: kp (mm/mm) x kd (mm s/mm).
PD_GRID = ((0.0, 0.1, 0.2, 0.3, 0.5, 0.7, 1.0, 1.5), (0.0, 0.001, 0.002, 0.005, 0.01))


class HoldController(Controller):
    """u = 0: the servo alone holds the pose."""

    name = "hold"
    backend = "closed-form"

    def control(self, step: ControlStep) -> ControlResult:
        self.check(step)
        return ControlResult(u=np.zeros(step.m), status="closed-form", backend=self.backend)


class TrackerPD(Controller):
    """u(k) = -kp y(k) - kd (y(k) - y(k-1)) / T on the reading (module docstring); the
    derivative term starts at the second reading."""

    name = "pd"
    backend = "closed-form"

    def __init__(self, kp: float, kd: float, T: float) -> None:
        for nm, v in (("kp", kp), ("kd", kd)):
            if not (isinstance(v, float | int) and math.isfinite(v) and v >= 0):
                raise InputError(f"{nm}: expected a finite gain >= 0, found {v!r}")
        if not (isinstance(T, float | int) and T > 0):
            raise InputError(f"T: expected a positive period in s, found {T!r}")
        self.kp, self.kd, self.T = float(kp), float(kd), float(T)
        self.reset()

    def reset(self) -> None:
        self._y_prev: Array | None = None

    def control(self, step: ControlStep) -> ControlResult:
        self.check(step)
        t0 = time.perf_counter()
        y = step.y
        if y is None or not np.all(np.isfinite(y)):
            return ControlResult(u=np.zeros(step.m), status="closed-form", backend=self.backend)
        u = -self.kp * y[:step.m]
        if self._y_prev is not None:
            u = u - self.kd * (y[:step.m] - self._y_prev[:step.m]) / self.T
        self._y_prev = np.array(y, dtype=float)
        return ControlResult(u=np.asarray(u, dtype=float), status="closed-form",
                             solve_ms=(time.perf_counter() - t0) * 1e3, backend=self.backend)


#: The integrator option's time constant in control periods (20 x 10 ms = 0.2 s: well below
#: the closed-loop settling time the comparison states, well above the servo's lag).
INTEGRATOR_STEPS = 20


class IntegratingLaw(Controller):
    """An option on top of any law ``inner`` (the robust one): u = u_inner - i(k), with the
    integral i(k + 1) = i(k) + xhat_pos(k) / ``steps`` of the filter's position estimate.
    The one-step law leaves a position offset it finds cheaper in the worst case than the
    velocity a correction makes (see docs/atlas.md); the integral removes it over ``steps``
    periods. The inner law's one-step certificate no longer bounds the applied u's cost."""

    backend = "closed-form"

    def __init__(self, inner: Controller, steps: int = INTEGRATOR_STEPS) -> None:
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
            raise InputError(f"steps: expected a whole number >= 1, found {steps!r}")
        self.inner, self.steps = inner, steps
        self.name = f"{inner.name}+i"
        self.reset()

    def reset(self) -> None:
        self.inner.reset()
        self._i: Array | None = None

    def control(self, step: ControlStep) -> ControlResult:
        res = self.inner.control(step)
        if self._i is None:
            self._i = np.zeros(step.m)
        u = res.u - self._i
        self._i = self._i + step.xhat[:step.m] / self.steps
        return res._replace(u=np.asarray(u, dtype=float))


class PDTuning(NamedTuple):
    """The tuned gains, the grid's mean task cost (kp x kd), the rule's settings."""

    kp: float
    kd: float
    cost: Array
    rule: dict[str, Any]


def tune_pd(models: Sequence[tuple[Array, Array]], T: float, r_mm: float, P0: Array, steps: int,
            tuning_seeds: int = 16, grid: tuple[tuple[float, ...], tuple[float, ...]] = PD_GRID) -> PDTuning:
    """The gains of :class:`TrackerPD` by the module docstring's rule.

    Parameters
    ----------
    models : sequence of (numpy.ndarray, numpy.ndarray)
        Per axis the identified ZOH model (A (2, 2), B (2, 1)).
    T : float
        The control period in s.
    r_mm : float
        The tracker's error radius (mm): each reading's error is uniform in +-r_mm.
    P0 : numpy.ndarray
        (2, 2) the initial set's shape; x(0) is uniform in E(0, P0).
    steps : int
        The horizon in periods.
    tuning_seeds : int, optional
        Draws of x(0) and noise per axis (default 16).
    grid : tuple of two tuples of float, optional
        The kp and kd (s) values (default :data:`PD_GRID`).

    Returns
    -------
    PDTuning
        The gains with the least mean cost (ties: the first in the grid order), the cost
        grid and the rule's description.
    """
    kps, kds = grid
    rng = np.random.default_rng(np.random.SeedSequence([20, 0x9D]))  # tuning stream, no run seed
    n_s = int(tuning_seeds)
    L = np.linalg.cholesky(np.asarray(P0, dtype=float))
    cost = np.zeros((len(kps), len(kds)))
    for A, B in models:
        g = rng.standard_normal((n_s, 2))
        g /= np.linalg.norm(g, axis=1, keepdims=True)
        x0 = (g * rng.random((n_s, 1)) ** 0.5) @ L.T  # uniform in E(0, P0)
        e = r_mm * (2.0 * rng.random((n_s, steps + 1)) - 1.0)
        for i, kp in enumerate(kps):
            for j, kd in enumerate(kds):
                x = x0.copy()
                y_prev = None
                J = np.einsum("si,ij,sj->s", x, TASK_Q, x)
                for k in range(steps):
                    y = x[:, 0] + e[:, k]
                    # as TrackerPD: no reading at k = 0, the derivative from the second reading
                    u = np.zeros(n_s) if k == 0 else -kp * y
                    if y_prev is not None:
                        u = u - kd * (y - y_prev) / T
                    y_prev = None if k == 0 else y
                    x = x @ A.T + np.outer(u, B[:, 0])
                    J += np.einsum("si,ij,sj->s", x, TASK_Q, x) + u * u
                cost[i, j] += float(np.mean(J))
    bi, bj = (int(v) for v in np.unravel_index(int(np.argmin(cost)), cost.shape))
    rule = {"weights": "task: Q = diag(1, 0.001), R = 1 per axis",
            "grid_kp": list(kps), "grid_kd_s": list(kds),
            "tuning_seeds": n_s, "steps": steps, "noise": f"uniform in +-{r_mm:g} mm per reading",
            "model": "the identified per-axis ZOH model at the pose", "disturbance": "none drawn"}
    return PDTuning(float(kps[bi]), float(kds[bj]), cost, rule)
