"""The controller interface shared by every control law, and its per-step input and result."""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from robq_sim.errors import InputError

__all__ = ["ControlResult", "ControlStep", "Controller"]

Array = NDArray[np.float64]


@dataclass(frozen=True)
class ControlStep:
    """Everything a controller may use at step k (all arrays already validated).

    Shapes: xhat (n,), P (n, n), W (n, n), A (n, n), B (n, m), Q (n, n) (weight on
    x(k+1)), R (m, m); y (p,) the measurement at k (NaN at k = 0), C (p, n), V (p, p).
    """

    k: int
    xhat: Array
    P: Array
    W: Array
    A: Array
    B: Array
    Q: Array
    R: Array
    y: Array | None = None
    C: Array | None = None
    V: Array | None = None
    u_prev: Array | None = None

    @property
    def n(self) -> int:
        return int(self.A.shape[0])

    @property
    def m(self) -> int:
        return int(self.B.shape[1])


def _readonly(a: Array) -> Array:
    a.setflags(write=False)
    return a


_NO_TAU = _readonly(np.full(2, np.nan))
_NO_Z = _readonly(np.zeros(0))


class _ControlResultFields(NamedTuple):
    u: Array
    lam: float
    tau: Array
    z: Array
    bound: float
    status: str
    solve_ms: float
    backend: str
    fallback: bool


class ControlResult(_ControlResultFields):
    """One control decision (immutable; validated on construction).

    u (m,) the control applied; lam the SDP's lambda (worst-case bound on the reduced
    cost J~; NaN for laws without one); tau (2,) the S-procedure multipliers
    (tau1 for w, tau2 for eta); z (m,) the compensation variable; bound the upper bound
    on the one-step cost x(k+1)'Qx(k+1) + u'Ru; status the solver's word ("optimal",
    ...); solve_ms the wall time of the solve; backend which code produced it;
    fallback True when a fast solve failed its own check and the oracle answered.
    A validated NamedTuple rather than a frozen dataclass: one is built at every control
    step of every run, and this costs about half as much (~1 us).
    """

    __slots__ = ()

    def __new__(
        cls,
        u: Array,
        lam: float = math.nan,
        tau: Array = _NO_TAU,
        z: Array = _NO_Z,
        bound: float = math.nan,
        status: str = "optimal",
        solve_ms: float = 0.0,
        backend: str = "",
        fallback: bool = False,
    ) -> ControlResult:
        if type(u) is not np.ndarray or u.dtype != np.float64:
            u = np.asarray(u, dtype=float)
        if u.ndim != 1:
            raise InputError(f"ControlResult.u: expected (m,), found {u.shape}")
        # math.isfinite over a short list is ~10x cheaper than np.isfinite for m <= 3
        if not all(map(math.isfinite, u.tolist())):
            raise InputError(f"ControlResult.u: expected finite values, found {u}")
        return super().__new__(cls, u, lam, tau, z, bound, status, solve_ms, backend, fallback)


class Controller(ABC):
    """A control law: ``control(step) -> ControlResult``.

    Controllers with internal state (an estimator of their own) reset it in ``reset``;
    the runner calls ``reset`` once before each run.
    """

    #: Short name used on the command line and in tables.
    name: str = "controller"
    #: The backend label written to summaries (e.g. "cvxpy", "fast", "closed-form").
    backend: str = ""

    def reset(self) -> None:  # noqa: B027 - stateless controllers need nothing here
        """Forget any state from a previous run."""

    @abstractmethod
    def control(self, step: ControlStep) -> ControlResult:
        """The control for step k."""
