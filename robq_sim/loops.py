"""A loop: one (model, filter, controller) triple. A run holds a list of them (the per-axis
arm: three loops of n = 2; a linear scenario: one per system). A loop sees only its own
readings and bounds, never the plant."""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from typing import NamedTuple

import numpy as np

from robq_sim.arrays import Array
from robq_sim.control.base import Controller, ControlResult, ControlStep
from robq_sim.estimation.setmembership import FilterStep, SetMembershipFilter
from robq_sim.noise import vector_v_candidates
from robq_sim.plants.base import Adversary
from robq_sim.sets.ellipsoid import Ellipsoid
from robq_sim.sets.fusion import fuse_measurement
from robq_sim.systems import DiscreteSystem

__all__ = ["Loop", "LoopModel", "LoopState", "adversary_for"]

_F64 = np.dtype(np.float64)



class LoopModel(NamedTuple):
    """What a loop assumes: its discrete model, its weights and its disturbance bound.

    Attributes
    ----------
    name : str
        The loop's name (``"x"``, or the arm's ``"X"``, ``"Y"``, ``"Z"``).
    system : DiscreteSystem
        The discrete model (A, B, C).
    Q : ndarray
        Weight (n, n) on x(k+1) in the stage cost.
    R : ndarray
        Weight (m, m) on u(k).
    W : callable
        ``W(k)``: the disturbance bound (n, n) at step k.
    """

    name: str
    system: DiscreteSystem
    Q: Array
    R: Array
    W: Callable[[int], Array]


class LoopState(NamedTuple):
    """One loop at step k, as the table records it.

    Attributes
    ----------
    x : ndarray
        The true state (n,).
    y : ndarray
        The reading (p,) (NaN at k = 0).
    V : ndarray or None
        Its bound (p, p), or None before the first reading when the sensor sets it then.
    estimate : Ellipsoid
        The filter's set E(xhat, P) after the update at k.
    W : ndarray
        W(k) (n, n).
    filter : FilterStep or None
        The filter's step into k (None at k = 0).
    filter_ms : float
        That step's wall time, ms (NaN at k = 0).
    """

    x: Array
    y: Array
    V: Array | None
    estimate: Ellipsoid
    W: Array
    filter: FilterStep | None
    filter_ms: float


class Loop:
    """One (model, filter, controller) triple.

    ``control(k)`` decides u(k) from the estimate and the last reading; ``update(k, u, y,
    V, shift)`` fuses the reading at k + 1. A loop sees only its own readings and bounds.

    Parameters
    ----------
    model : LoopModel
        What the loop assumes.
    filter : SetMembershipFilter
        Its set-membership filter, holding the estimate E(xhat, P).
    controller : Controller
        Its control law.
    """

    def __init__(self, model: LoopModel, filter: SetMembershipFilter, controller: Controller) -> None:
        self.model = model
        self.filter = filter
        self.controller = controller
        self.y: Array = np.full(model.system.p, np.nan)
        self.V: Array | None = None
        self.u_prev: Array | None = None
        self.last: FilterStep | None = None
        self.last_ms = math.nan
        self._bind()

    def _bind(self) -> None:
        """The controller's and the filter's paths for a run whose model arrays are fixed
        (``_bound_path`` of the fast controller; the filter's ``_step_bound``): the same
        numbers as ``control(step)`` and ``step(..., check=False)``, without rebuilding and
        rechecking what the model fixed."""
        hook = getattr(self.controller, "_bound_path", None)
        self._control_fast = hook() if hook is not None else None
        hook = getattr(self.filter, "_bound_path", None)
        self._filter_fast = hook() if hook is not None else None
        R, Q = self.model.R, self.model.Q
        #: R's one entry for m = 1 (float64 R and Q), else None: the stage cost's scalar term
        self._r00 = (float(R[0, 0]) if R.shape == (1, 1) and R.dtype == np.float64
                     and type(Q) is np.ndarray and Q.dtype == np.float64 else None)
        self._Q = Q

    @property
    def name(self) -> str:
        """The loop's name (its model's)."""
        return self.model.name

    @property
    def m(self) -> int:
        """The number of inputs m."""
        return self.model.system.m

    def reset(self, V0: Array | None) -> None:
        """Start at k = 0: no reading yet, the sensor bound V(0) if known.

        Parameters
        ----------
        V0 : ndarray or None
            V(0) (p, p), or None when the sensor sets it at its first reading.
        """
        self.y = np.full(self.model.system.p, np.nan)
        self.V = V0
        self.u_prev = None
        self.last = None
        self.last_ms = math.nan
        self._bind()

    def control(self, k: int) -> ControlResult:
        """u(k) from the estimate at k, W(k) and the reading y(k).

        Parameters
        ----------
        k : int
            The step.

        Returns
        -------
        ControlResult
            The controller's result (u and, for the robust law, lambda and the bound).
        """
        fast = self._control_fast
        if fast is not None:
            est, mod = self.filter.estimate, self.model
            return fast(k, est.center, est.shape, mod.W(k), mod, self.control_step)
        return self.controller.control(self.control_step(k))

    def control_step(self, k: int) -> ControlStep:
        """What a controller sees at step k: the estimate, W(k), the model and the last reading.

        Parameters
        ----------
        k : int
            The step.

        Returns
        -------
        ControlStep
            The step :meth:`control` hands to the controller.
        """
        mod, f = self.model, self.filter
        s = mod.system
        return ControlStep(k=k, xhat=f.xhat, P=f.P, W=mod.W(k), A=s.A, B=s.B, Q=mod.Q, R=mod.R,
                           y=self.y, C=s.C, V=self.V, u_prev=self.u_prev)

    def update(self, k: int, u: Array, y: Array, V: Array, shift: Array | None) -> None:
        """Fuse the reading y(k + 1) after u(k), then apply a reference shift exactly.

        Parameters
        ----------
        k : int
            The step u was applied at.
        u : ndarray
            The control u(k) (m,).
        y : ndarray
            The reading y(k + 1) (p,).
        V : ndarray
            Its bound V(k + 1) (p, p).
        shift : ndarray or None
            When the reference changed: the shift (n,) of the state's origin, applied to the
            estimate's centre and (through C) to the reading; None otherwise.
        """
        s = self.model.system
        fast = self._filter_fast
        t0 = time.perf_counter()
        if fast is not None:
            fs = fast(u, y, s.A, s.B, s.C, self.model.W(k), V)
        else:
            fs = self.filter.step(u, y, A=s.A, B=s.B, C=s.C, W=self.model.W(k), V=V, check=False)
        self.last_ms = (time.perf_counter() - t0) * 1e3
        self.last = fs
        if shift is not None:
            est = self.filter.estimate
            self.filter.estimate = Ellipsoid.trusted(est.center - shift, est.shape)
            y = y - s.C @ shift
        self.y, self.V, self.u_prev = y, V, u

    def state(self, k: int, x: Array) -> LoopState:
        """The loop at step k with the true state x, for the record.

        Parameters
        ----------
        k : int
            The step.
        x : ndarray
            The true state (n,).

        Returns
        -------
        LoopState
            The record of this loop at k.
        """
        return LoopState(x, self.y, self.V, self.filter.estimate, self.model.W(k), self.last, self.last_ms)

    def stage_cost(self, x_next: Array, u: Array) -> float:
        """The stage cost x(k+1)' Q x(k+1) + u' R u.

        Parameters
        ----------
        x_next : ndarray
            x(k+1) (n,), in step k's frame.
        u : ndarray
            u(k) (m,).

        Returns
        -------
        float
            The stage cost.
        """
        mod = self.model
        r00 = self._r00
        if (r00 is not None and type(u) is np.ndarray and u.shape == (1,) and u.dtype is _F64
                and type(x_next) is np.ndarray and x_next.dtype is _F64):
            # m = 1: numpy's u @ R and its @ u are dots of one entry, 0 + a b: in floats;
            # x' Q x by ndarray.dot, the same BLAS calls as @ for float64 (tests/test_bound_paths.py)
            # at half its overhead
            u0 = u.item()
            return float(x_next.dot(self._Q).dot(x_next)) + (0.0 + (0.0 + u0 * r00) * u0)
        R = mod.R
        if R.shape == (1, 1) and u.shape == (1,) and R.dtype == u.dtype == np.float64:
            u0 = float(u[0])
            return float(x_next @ mod.Q @ x_next) + (0.0 + (0.0 + u0 * float(R[0, 0])) * u0)
        return float(x_next @ mod.Q @ x_next + u @ R @ u)

    def error_after(self, u: Array, k: int, x: Array, V: Array) -> Callable[[Array], float]:
        """The estimation error after this loop's update with the reading C x + v, for adversarial v.

        Parameters
        ----------
        u : ndarray
            The control u(k) (m,).
        k : int
            The step.
        x : ndarray
            The true state x(k + 1) (n,).
        V : ndarray
            The reading's bound (p, p).

        Returns
        -------
        callable
            ``err(v) -> float``: |x - xhat| after fusing C x + v.
        """
        s = self.model.system
        prior, _ = self.filter.predict(u, s.A, s.B, self.model.W(k), check=False)
        Cx = s.C @ x
        criterion = self.filter.criterion

        def err(v: Array) -> float:
            fused = fuse_measurement(prior, s.C, V, Cx + v, criterion, check=False)
            return float(np.linalg.norm(fused.ellipsoid.center - x))

        return err

    def v_candidates(self, u: Array, k: int, x: Array, V: Array) -> list[Array]:
        """Adversarial v candidates for a vector reading at k + 1.

        Parameters
        ----------
        u : ndarray
            The control u(k) (m,).
        k : int
            The step.
        x : ndarray
            The true state x(k + 1) (n,).
        V : ndarray
            The reading's bound (p, p).

        Returns
        -------
        list of ndarray
            Candidate v (p,) on the boundary of E(0, V) (``noise.vector_v_candidates``).
        """
        s = self.model.system
        prior, _ = self.filter.predict(u, s.A, s.B, self.model.W(k), check=False)
        return vector_v_candidates(prior.center, prior.shape, s.C, V, x)


def adversary_for(
    loops: Sequence[Loop], us: Sequence[Array], k: int
) -> Callable[[Sequence[Array]], Adversary]:
    """The adversary of step k for the environment: given the true states at k + 1, per
    loop j and bound V, the candidates (None for a scalar reading: the noise model's own
    +-sqrt(V); a vector reading: :meth:`Loop.v_candidates`) and error_after(v)."""

    def at(states: Sequence[Array]) -> Adversary:
        def adversary(j: int, V: Array) -> tuple[list[Array] | None, Callable[[Array], float]]:
            lp = loops[j]
            cands = lp.v_candidates(us[j], k, states[j], V) if V.shape[0] > 1 else None
            return cands, lp.error_after(us[j], k, states[j], V)

        return adversary

    return at
