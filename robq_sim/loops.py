"""A loop: one (model, filter, controller) triple. A run holds a list of them (the per-axis
arm: three loops of n = 2; a linear scenario: one per system). A loop sees only its own
readings and bounds, never the plant."""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import numpy as np

from robq_sim.arrays import Array
from robq_sim.control.base import Controller, ControlResult, ControlStep
from robq_sim.estimation.setmembership import FilterStep, SetMembershipFilter
from robq_sim.noise import vector_v_candidates
from robq_sim.plants.base import Adversary
from robq_sim.sets.ellipsoid import Ellipsoid
from robq_sim.sets.fusion import fuse_measurement
from robq_sim.sets.kernel_layout import OUT_BETA as _OUT_BETA
from robq_sim.sets.kernel_layout import OUT_INFLATION as _OUT_INFLATION
from robq_sim.sets.kernel_layout import OUT_P as _OUT_P
from robq_sim.sets.kernel_layout import OUT_Q as _OUT_Q
from robq_sim.sets.kernel_layout import OUT_SIZE as _OUT_SIZE
from robq_sim.systems import DiscreteSystem

__all__ = ["Loop", "LoopBank", "LoopModel", "LoopState", "adversary_for"]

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


#: The rtol of the table's ``contained`` (output.recorders.CONTAINS_RTOL), for which the
#: bank's filter call decides each new set's membership of the true state
_CONTAINS_RTOL = 1e-9
_INSIDE_LIMIT = 1.0 + _CONTAINS_RTOL


class _Seen(NamedTuple):
    """A loop's reading as :meth:`LoopBank.update` reads it from the environment's."""

    y: Array
    V: Array
    shift: Array | None


class LoopBank:
    """The loops of a run stepped together: one compiled call for all their controls and
    one for all their filter steps, with the runner's divergence checks in it.

    Built by :meth:`of` when every loop takes the compiled bound paths with the same
    shapes (the fast robust controller, the volume filter at n = 2, scheduled W); each
    loop's numbers are those of its own :meth:`Loop.control` and :meth:`Loop.update`
    (the same compiled functions on the same inputs, in the same order), and each loop's
    objects (its filter's estimate, ``last``, ``y``, ``V``, ``u_prev``, the controller's
    warm start) hold what its own calls would leave. A step the bank does not take (a
    loop's model off the compiled path, a reading of another shape) returns None and the
    caller steps the loops one by one. The model arrays (A, B, C, Q, R) are fixed for the
    run; W(k) is looked up once per step and compared by its bytes.

    Attributes
    ----------
    loops : tuple of Loop
        The loops, in order.
    S : list of float
        Each loop's divergence scale at the last step (the runner's ``step_scale``).
    us : list of ndarray
        The controls u(k) (m,) of the last :meth:`control`, one per loop.
    W : list of ndarray
        W(k) (n, n) of the last :meth:`control`, one per loop.
    controlled : tuple or None
        After a :meth:`control` at k that certified every loop's compiled step: (k, the
        control call's output rows as lists, solve_ms per loop, u stacked (L, m), W(k)
        stacked (L, n, n)); else None.
    updated : tuple or None
        After an :meth:`update` into k + 1 that stepped every loop in the bank without a
        reference shift: (k + 1, x, y, V, xhat, P stacked over the loops, the filter
        call's output rows as lists, filter_ms per loop); else None. The table's writer
        reads a step from these (``output.recorders``).
    """

    def __init__(self, loops: Sequence[Loop], scales: Sequence[object],
                 limit: Callable[[float], float]) -> None:
        from robq_sim.control import fast
        from robq_sim.estimation import setmembership
        from robq_sim.sets import rounding

        self.loops = tuple(loops)
        L = self._L = len(self.loops)
        self._fk = fast._nb()
        self._sk = setmembership._kernel_module()
        self._rounding = rounding
        self._filters = [lp.filter for lp in self.loops]
        self._ctls = [lp.controller for lp in self.loops]
        self._sched = [lp.model.W for lp in self.loops]
        #: the W objects when every schedule is constant (no look-up per step; still
        #: compared by value)
        self._const_W = ([w(0) for w in self._sched]
                         if all(getattr(w, "form", None) == "constant" for w in self._sched) else None)
        sysm = [lp.model.system for lp in self.loops]
        self._m, self._r = sysm[0].m, sysm[0].p
        self._A = np.array([s.A for s in sysm], dtype=np.float64)
        self._B = np.array([s.B for s in sysm], dtype=np.float64)
        self._C = np.array([s.C for s in sysm], dtype=np.float64)
        self._states = np.empty((L, self._fk.STATE_SIZE))
        for ctl, row in zip(self._ctls, self._states, strict=True):
            ctl._share_state(row)  # type: ignore[attr-defined]
        self._scales = list(scales)
        self._limit = limit
        self._keys: list[bytes | None] = [None] * L
        self._Wst = np.empty((L, 2, 2))
        self._lim = np.empty(L)
        self.S: list[float] = [math.nan] * L
        self.W: list[Array] = []
        self._packs: Array | None = None
        self._pk: list[Array | None] = [None] * L
        self._fresh = False
        self._X: Array = np.empty((L, 2))
        self._P: Array = np.empty((L, 2, 2))
        self.us: list[Array] = []
        self._U: Array | None = None
        self._out: Array = np.empty((0, 0))  # the last clean control call's output rows
        #: lane steps since the last sync and the controls of the last one
        self._lane_steps = 0
        self._lane_us: list[Array] = []
        #: lane_step's set-up (None: not looked at yet; False: not available) and whether
        #: the estimates are those of its slots (``_slot``: step k's)
        self._fused: dict[str, Any] | bool | None = None
        self._in_slots = False
        self._slot = 0
        #: after a :meth:`lane_step` that decided the controls at k + 1: u(k + 1) stacked
        #: (L, m) when every loop's step was clean, else the results of :meth:`control`
        self.next_controls: Array | list[ControlResult] | None = None
        self._out_w = self._fk.OUT_HEAD + 2 * self._m
        #: the last :meth:`control` when the bank decided every loop on its compiled path:
        #: (k, its output rows as lists, solve_ms per loop, the controls (L, m), W(k)
        #: stacked (L, n, n), held until the next step's look-up); else None
        self._controlled: tuple[int, list[list[float]], float, Array, Array] | None = None
        #: a clean control of :meth:`lane_step`: (k, ms per loop), its tuple built on demand
        self._ctl_lazy: tuple[int, float] | None = None
        #: the last :meth:`update` when every loop stepped in the bank with no reference
        #: shift: (k + 1, x (L, n), y (L, p), V (L, p, p), xhat (L, n), P (L, n, n), the
        #: filter output rows as lists, filter_ms per loop); else None. The arrays are the
        #: bank's own for that step (not reused), the values the loops' objects hold.
        self.updated: tuple[int, Array, Array, Array, Array, Array, list[list[float]],
                            float] | None = None

    @property
    def controlled(self) -> tuple[int, list[list[float]], float, Array, Array] | None:
        """After a :meth:`control` at k that certified every loop's compiled step: (k, the
        control call's output rows as lists, solve_ms per loop, u stacked (L, m), W(k)
        stacked (L, n, n)); else None."""
        c = self._controlled
        if c is None and self._ctl_lazy is not None:
            k, ms = self._ctl_lazy
            c = self._controlled = (k, self._out.tolist(), ms, self._U, self._Wst)  # type: ignore[assignment]
        return c

    @controlled.setter
    def controlled(self, value: tuple[int, list[list[float]], float, Array, Array] | None) -> None:
        self._controlled = value
        self._ctl_lazy = None

    @property
    def m(self) -> int:
        """Every loop's number of inputs m."""
        return self._m

    @property
    def p(self) -> int:
        """Every loop's number of outputs p."""
        return self._r

    @classmethod
    def of(cls, loops: Sequence[Loop], scales: Sequence[object],
           limit: Callable[[float], float]) -> LoopBank | None:
        """The bank of ``loops``, or None when one of them does not take the compiled bound
        paths with the others' shapes (then each loop steps alone).

        Parameters
        ----------
        loops : sequence of Loop
            The run's loops, reset.
        scales : sequence
            Per loop, the runner's remembered scale (``at(W) -> S``).
        limit : callable
            ``limit(S)``: the divergence limit at scale S.

        Returns
        -------
        LoopBank or None
            The bank, or None.
        """
        from robq_sim.control import fast
        from robq_sim.estimation import setmembership
        from robq_sim.kernels import kernel_path
        from robq_sim.scenarios import Schedule

        # the kernels the loops' own bound paths would call: compiled in this process
        # (robq_sim.kernels' path, or already loaded), for the controls and the filters both
        compiled = kernel_path() == "compiled"
        if not loops or not ((fast._NB is not None or compiled)
                             and (setmembership._kernels is not None or compiled)):
            return None
        ctls = [lp.controller for lp in loops]
        filts = [lp.filter for lp in loops]
        if len({id(c) for c in ctls}) != len(ctls) or len({id(f) for f in filts}) != len(filts):
            return None
        s0 = loops[0].model.system
        for lp in loops:
            s, f = lp.model.system, lp.filter
            if (lp._control_fast is None or lp._filter_fast is None or not f._small
                    or not isinstance(lp.model.W, Schedule) or lp.model.W.dim != 2
                    or any(v.dtype != _F64 for v in lp.model.W.values)):
                return None
            if s.A.shape != (2, 2) or s.B.shape != s0.B.shape or s.C.shape != s0.C.shape:
                return None
            if any(type(a) is not np.ndarray or a.dtype != _F64
                   for a in (s.A, s.B, s.C, lp.model.Q, lp.model.R)):
                return None
        return cls(loops, scales, limit)

    def _refresh(self, k: int, Ws: list[Array], keys: list[bytes]) -> None:
        """W(k) changed by value for some loop: its stacked copy, scale, limit and pack."""
        for j, (W, key) in enumerate(zip(Ws, keys, strict=True)):
            if key == self._keys[j]:
                continue
            lp = self.loops[j]
            self._Wst[j] = W
            self.S[j] = s = self._scales[j].at(W)  # type: ignore[attr-defined]
            self._lim[j] = self._limit(s)
            memo = self._ctls[j]._memo_for(k, W, lp.model, lp.control_step)  # type: ignore[attr-defined]
            self._pk[j] = memo[1] if memo[3] == (2,) else None
            self._keys[j] = key
        pks = self._pk
        if any(p is None for p in pks):
            self._packs = None
            return
        # one row per pack, a shorter one (a singular Q's rank) padded with NaN that its
        # step never reads (its header gives its own sizes)
        packs = np.full((len(pks), max(p.size for p in pks)), math.nan)  # type: ignore[union-attr]
        for row, p in zip(packs, pks, strict=True):
            row[:p.size] = p  # type: ignore[union-attr]
        self._packs = packs

    def _gather(self) -> bool:
        """The stacked estimates from the filters (after a step the bank did not take)."""
        try:
            X = np.array([f.xhat for f in self._filters])
            P = np.array([f.P for f in self._filters])
        except ValueError:
            return False
        L = len(self.loops)
        if X.shape != (L, 2) or P.shape != (L, 2, 2) or X.dtype != _F64 or P.dtype != _F64:
            return False
        self._X, self._P, self._fresh = X, P, True
        return True

    def invalidate(self) -> None:
        """The filters were stepped outside the bank: the next call reads their estimates."""
        self._fresh = False

    def control(self, k: int) -> list[ControlResult] | None:
        """Every loop's :meth:`Loop.control` at step k, in one compiled call.

        W(k) is looked up here for the step (``W``, ``S``) whatever the answer.

        Parameters
        ----------
        k : int
            The step.

        Returns
        -------
        list of ControlResult or None
            Per loop, the result its own call gives (the wall time of the bank's call
            shared equally: ``solve_ms``); None when the bank does not take the step
            (a loop's model has no compiled pack).
        """
        self.sync()
        got = self.lane_control(k)
        return self.results() if isinstance(got, np.ndarray) else got

    def lane_control(self, k: int) -> Array | list[ControlResult] | None:
        """:meth:`control` without the per-loop results when every loop's step is clean.

        Parameters
        ----------
        k : int
            The step.

        Returns
        -------
        ndarray, list of ControlResult or None
            The controls u(k) stacked (L, m) when the bank certified every loop's compiled
            step (:attr:`controlled` is then set, and :meth:`results` builds the results
            :meth:`control` would have returned); the results of :meth:`control` when a
            loop fell back or its step raised; None when the bank does not take the step.
        """
        called = self._control_call(k)
        if called is None:
            return None
        out, bad, t0, ms, exc = called
        if exc is None and not bad:
            return self._U
        self.sync()  # the loops' own fallbacks read their objects
        if exc is not None:
            return self._after_error(k, out, t0, exc)
        return self._unclean(k, out, t0, ms)

    def _control_call(self, k: int) -> tuple[Array, int, float, float, BaseException | None] | None:
        """The compiled call of :meth:`control`: (its output rows, how many are not clean,
        its start time, ms per loop, the exception it raised); None when the bank does not
        take the step. A clean call sets :attr:`controlled` and :attr:`us`."""
        self.controlled = None
        Ws = self._const_W if self._const_W is not None else [w(k) for w in self._sched]
        keys = [W.tobytes() for W in Ws]
        if keys != self._keys:
            self._refresh(k, Ws, keys)
        self.W = Ws
        packs = self._packs
        if packs is None or (not self._fresh and not self._gather()):
            return None
        L = self._L
        out = np.empty((L, self._out_w))
        t0 = time.perf_counter()
        try:
            bad = self._fk.control_bank(packs, self._P, self._X, self._states, out)
        except (ArithmeticError, ValueError, np.linalg.LinAlgError) as exc:
            return out, 0, t0, math.nan, exc
        ms = (time.perf_counter() - t0) * 1e3 / L
        if not bad:
            self._out = out
            U = self._U = out[:, 9:9 + self._m]
            self.us = list(U)  # the rows' views, as out[j, 9:9 + m]
            self.controlled = (k, out.tolist(), ms, U, self._Wst)
        return out, bad, t0, ms, None

    def results(self) -> list[ControlResult]:
        """The results of the last clean :meth:`control` or :meth:`lane_control`
        (:attr:`controlled`), one per loop: the same objects' values either gives.

        Returns
        -------
        list of ControlResult
            Per loop, u a view of the call's output row, as its own call gives it.
        """
        assert self.controlled is not None
        _, vals, ms, _, _ = self.controlled
        return self._as_results(self.us, self._out, vals, ms)

    def _as_results(self, us: list[Array], out: Array, vals: list[list[float]],
                    ms: float) -> list[ControlResult]:
        """Per loop, the optimal result of its control call's output row (``us`` its u, a
        view of the row; ``vals`` the rows as lists)."""
        new = tuple.__new__
        e = 9 + self._m
        return [new(ControlResult, (u, v[2], head, tail, v[8], "optimal", ms, "fast", False))
                for u, v, head, tail in zip(us, vals, list(out[:, 0:2]), list(out[:, e:]),
                                            strict=True)]

    def _unclean(self, k: int, out: Array, t0: float, ms: float) -> list[ControlResult]:
        """The results of a call where some loop's step was not clean: the clean rows as
        they are, each other loop's finished by its controller (its fallback)."""
        vals = out.tolist()
        e = 9 + self._m
        res = self._as_results(list(out[:, 9:e]), out, vals, ms)
        for j, v in enumerate(vals):
            if not (v[5] == 0.0 and all(map(math.isfinite, v[9:e]))):
                lp = self.loops[j]
                res[j] = self._ctls[j]._finish(lp.control_step(k), out[j], t0)  # type: ignore[attr-defined]
        self.us = [r.u for r in res]
        self._U = None
        return res

    def _after_error(self, k: int, out: Array, t0: float, exc: BaseException) -> list[ControlResult]:
        """The results after loop j's compiled step raised: the loops before j from their
        rows, loop j's fallback (as its own call falls back), the loops after it alone."""
        res: list[ControlResult] = []
        m = self._m
        codes = out[:, 5].tolist()
        j = next(i for i, c in enumerate(codes) if not c >= 0.0)
        for i in range(j):
            v = out[i].tolist()
            ctl, lp = self._ctls[i], self.loops[i]
            if v[5] == 0.0 and all(map(math.isfinite, v[9:9 + m])):
                res.append(ControlResult(out[i, 9:9 + m], v[2], out[i, 0:2], out[i, 9 + m:], v[8],
                                         "optimal", (time.perf_counter() - t0) * 1e3, "fast"))
            else:
                res.append(ctl._finish(lp.control_step(k), out[i], t0))  # type: ignore[attr-defined]
        lp = self.loops[j]
        res.append(self._ctls[j]._fall_back(lp.control_step(k), t0,  # type: ignore[attr-defined]
                                            f"{type(exc).__name__}: {exc}"))
        res.extend(lp.control(k) for lp in self.loops[j + 1:])
        self.us = [r.u for r in res]
        self._U = None
        return res

    def update(self, k: int, us: list[Array], states: Sequence[Array],
               seen: Sequence[object]) -> int | None:
        """Every loop's :meth:`Loop.update` after step k and the runner's divergence checks,
        in one compiled call.

        Parameters
        ----------
        k : int
            The step u was applied at.
        us : list of ndarray
            The controls u(k) (m,), one per loop.
        states : sequence of ndarray
            The true states x(k + 1) (n,), one per loop.
        seen : sequence
            Per loop, what it read at k + 1 (``y``, ``V``, ``shift``: the environment's).

        Returns
        -------
        int or None
            0: every loop stepped and x(k + 1), xhat and P within their limits; 1: a
            true state beyond its limit (no loop stepped: the caller raises for it);
            2: every loop stepped, the checks left to the caller; None: the bank does
            not take the step (a reading of another shape or type), no loop stepped.
        """
        self.updated = None
        self.sync()
        self._in_slots = False  # the estimates this call leaves are its own arrays
        if not self._fresh and not self._gather():
            return None
        try:
            Y = np.array([lo.y for lo in seen])  # type: ignore[attr-defined]
            V = np.array([lo.V for lo in seen])  # type: ignore[attr-defined]
            X = np.array(states)
        except ValueError:
            return None
        U = self._U if us is self.us and self._U is not None else np.array(us)
        L = self._L
        if X.shape != (L, 2):
            return None
        sk = self._sk
        xo, Po = np.empty((L, 2)), np.empty((L, 2, 2))
        out = np.empty((L, _OUT_SIZE + 2))
        t0 = time.perf_counter()
        try:
            code = sk.step2_bank(self._A, self._B, U, self._P, self._X, self._Wst, self._C, V, Y,
                                 X, self._lim, self._rounding.COVER_SCALE, _INSIDE_LIMIT, out, xo,
                                 Po)
        except TypeError:  # a dtype or rank the kernel does not take: the loops step alone
            return None
        if code == sk.BANK_STATE_BEYOND:
            return 1
        ms = (time.perf_counter() - t0) * 1e3 / L
        return self._apply(k, us, seen, X, Y, V, xo, Po, out.tolist(), ms, code)

    def _apply(self, k: int, us: list[Array], seen: Sequence[object], X: Array, Y: Array,
               V: Array, xo: Array, Po: Array, vals: list[list[float]], ms: float,
               code: int) -> int:
        """The loops' objects after the compiled filter call of :meth:`update` (its output
        rows ``vals``, the new centres ``xo`` and shapes ``Po``): each loop's estimate,
        ``last``, ``y``, ``V`` and ``u_prev``, or its own update where the call left it
        the general path; :attr:`updated` when every loop stepped in the bank."""
        sk = self._sk
        xs = X.tolist()
        new, obj = tuple.__new__, object.__new__
        fresh = plain = True
        loops, filters = self.loops, self._filters
        for j, (v, lo, lp, f, c, S, xj) in enumerate(zip(vals, seen, loops, filters, list(xo),
                                                          list(Po), xs, strict=True)):
            if v[_OUT_SIZE] != 0.0:  # the general path, as the loop's own update takes it
                lp.update(k, us[j], lo.y, lo.V, lo.shift)  # type: ignore[attr-defined]
                fresh = plain = False
                continue
            est = obj(Ellipsoid)  # Ellipsoid.trusted(c, S), inline
            d = est.__dict__
            d["center"] = c
            d["shape"] = S
            inside = v[_OUT_SIZE + 1]
            if inside >= 0.0:  # x(k + 1) in the new set, as contains() decides it in closed form
                x0, x1 = xj
                d["_inside"] = (x0, x1, _CONTAINS_RTOL, inside == 1.0)
            f.estimate = est
            f.k += 1
            lp.last = new(FilterStep, (c, S, v[_OUT_P], v[_OUT_Q], v[_OUT_BETA], "",
                                       v[_OUT_INFLATION]))
            lp.last_ms = ms
            y, shift = lo.y, lo.shift  # type: ignore[attr-defined]
            if shift is not None:
                f.estimate = Ellipsoid.trusted(c - shift, S)
                y = y - lp.model.system.C @ shift
                fresh = plain = False
            lp.y, lp.V, lp.u_prev = y, lo.V, us[j]  # type: ignore[attr-defined]
        self._X, self._P, self._fresh = xo, Po, fresh
        if plain:
            self.updated = (k + 1, X, Y, V, xo, Po, vals, ms)
        return 0 if code == sk.BANK_OK else 2

    def slot_updated(self, slot: int) -> tuple[Any, ...]:
        """The :attr:`updated` value that :meth:`lane_step`'s ``slot`` holds (0 or 1: the
        step :meth:`lane_step` last stepped into, or the one before), copied out.

        Parameters
        ----------
        slot : int
            The slot.

        Returns
        -------
        tuple
            As :attr:`updated` (the step k of the slot, its filter_ms).
        """
        fu = self._fused
        assert isinstance(fu, dict)
        k, ms = (fu["k"], fu["ms"]) if slot == self._slot else (fu["k"] - 1, fu["ms_before"])
        return (k, fu["Xr"][slot].copy(), fu["Yr"][slot].copy(), fu["Vr"][slot].copy(),
                fu["xr"][slot].copy(), fu["Pr"][slot].copy(), fu["Fr"][slot].tolist(), ms)

    @property
    def slot(self) -> int:
        """The slot of :meth:`lane_step`'s rings that holds the current step."""
        return self._slot

    @property
    def in_slots(self) -> bool:
        """Whether the estimates are those of :meth:`lane_step`'s slots (its last call
        stepped every loop in the bank)."""
        return self._in_slots

    @property
    def lane_ms(self) -> float:
        """filter_ms per loop of the last :meth:`lane_step` that stepped every loop."""
        fu = self._fused
        return fu["ms"] if isinstance(fu, dict) else math.nan

    def _fused_setup(self) -> dict[str, Any] | bool:
        """:meth:`lane_step`'s buffers and constants, or False where it is not available
        (m != 1, a weight not a float64 (2, 2) array, numpy's BLAS not found or not giving
        numpy's bits, the C library's clock not found)."""
        from robq_sim import lane_kernel as lk

        if self._m != 1 or any(lp._r00 is None for lp in self.loops):
            return False
        Q = np.array([lp._Q for lp in self.loops])
        if Q.shape != (self._L, 2, 2) or Q.dtype != _F64:
            return False
        fn, clock = lk.addresses(), lk.clock_address()
        if fn is None or clock is None or not lk.check(fn):
            return False
        L, p = self._L, self._r
        fu: dict[str, Any] = {
            "lk": lk, "Xr": np.empty((2, L, 2)), "Yr": np.empty((2, L, p)),
            "Vr": np.empty((2, L, p, p)), "xr": np.empty((2, L, 2)), "Pr": np.empty((2, L, 2, 2)),
            "Fr": np.empty((2, L, _OUT_SIZE + 2)), "Cr": np.empty((2, L, self._out_w)),
            "st": np.zeros(5, dtype=np.int64), "tprev": np.zeros(2),
            "states_before": np.empty_like(self._states), "k": 0, "ms": math.nan,
            "ms_before": math.nan}
        #: per slot: its estimate's views (the bank's _X, _P), its control rows, u and the
        #: list of u's rows (the bank's _out, _U, us while the lane runs)
        fu["views"] = [(fu["xr"][i], fu["Pr"][i], fu["Cr"][i], fu["Cr"][i][:, 9:10],
                        list(fu["Cr"][i][:, 9:10])) for i in (0, 1)]
        fu["Q"], fu["r00"] = Q, np.array([lp._r00 for lp in self.loops])
        fu["fn"], fu["clock"] = fn, clock
        return fu

    def _tables(self, fu: dict[str, Any]) -> tuple[Any, ...]:
        """:func:`robq_sim.lane_kernel.step_packed`'s tables of the arguments that stay
        while the lane runs (the packs and limits of this W)."""
        arrays = {"A": self._A, "B": self._B, "C": self._C, "W": self._Wst, "lim": self._lim,
                  "packs": self._packs, "cstates": self._states, "work": np.empty(2),
                  "stages": np.empty(self._L), "ts": np.zeros(2, dtype=np.int64)}
        arrays.update((k, fu[k]) for k in ("Xr", "Yr", "Vr", "xr", "Pr", "Fr", "Cr", "Q", "r00",
                                             "fn", "st", "tprev"))
        Ws = self._const_W  # the schedule's own arrays, compared with W by the call
        ok = Ws is not None and all(W.flags.c_contiguous and W.shape == (2, 2) for W in Ws)
        arrays["wsrc"] = np.array([W.ctypes.data for W in Ws] if ok else [],  # type: ignore[union-attr]
                                  dtype=np.int64)
        fu["wsrc_ok"] = ok
        addr, shape, fval, ival, held = fu["lk"].pack(arrays, self._rounding.COVER_SCALE,
                                                      _INSIDE_LIMIT, fu["clock"])
        fu["held"] = held  # the arrays the tables address
        fu["packs_ref"] = self._packs
        return addr, shape, fval, ival

    @property
    def lanes(self) -> bool:
        """Whether :meth:`lane_step` is available (m = 1, float64 (2, 2) weights, numpy's
        own BLAS found and giving numpy's bits, the C library's clock found); its set-up
        is made on the first look."""
        if self._fused is None:
            self._fused = self._fused_setup()
        return isinstance(self._fused, dict)

    def lane_begin(self, updated: tuple[Any, ...]) -> None:
        """Take the next steps by :meth:`lane_step`, from the update into k (where
        :attr:`lanes`).

        Parameters
        ----------
        updated : tuple
            :attr:`updated` of the update into k (its arrays are copied into the slot of k).
        """
        fu = self._fused
        assert isinstance(fu, dict)
        k, X, Y, V, xo, Po, vals, ms = updated
        a = self._slot = 0
        fu["Xr"][a], fu["Yr"][a], fu["Vr"][a] = X, Y, V
        fu["xr"][a], fu["Pr"][a], fu["Fr"][a] = xo, Po, vals
        fu["k"], fu["ms"] = k, ms
        fu["tprev"][0] = ms
        fu["tables"] = self._tables(fu)  # the packs and the limits of this W
        self._X, self._P = fu["xr"][a], fu["Pr"][a]
        self._in_slots = True

    def lane_end(self) -> None:
        """The lane hands back: the controls and estimates the bank holds become its own
        arrays (copies of :meth:`lane_step`'s slots, which the next lane reuses)."""
        fu = self._fused
        if not (isinstance(fu, dict) and self._in_slots):
            return
        if any(self._out is v[2] for v in fu["views"]):
            ctl = self.controlled  # built from the slot before it is left
            out = self._out = self._out.copy()
            if self._U is not None:
                self._U = out[:, 9:9 + self._m]
                self.us = list(self._U)
            if ctl is not None:
                self.controlled = (ctl[0], ctl[1], ctl[2], self._U, self._Wst)  # type: ignore[assignment]
        self._X, self._P = self._X.copy(), self._P.copy()

    def lane_step(self, k: int, X: Array, Y: Array, V: Array, hold_row: Array, srow: Array,
                  control: bool) -> int | None:
        """:meth:`update` after the controls at k, row k's numbers and, with
        ``control``, the controls at k + 1, in one compiled call
        (:func:`robq_sim.lane_kernel.step`), after :meth:`lane_begin`.

        Parameters
        ----------
        k : int
            The step u(k) (:meth:`lane_control`'s, or the last call's) was applied at.
        X, Y, V : ndarray
            x(k + 1) (L, 2), y(k + 1) (L, p), V(k + 1) (L, p, p); copied.
        hold_row : ndarray
            (L, width): row k's array entries, per loop, in the table writer's order.
        srow : ndarray
            (L, ROW_SIZE): row k's scalars (:data:`robq_sim.lane_kernel.ROW_P` ...).
        control : bool
            Whether to decide the controls at k + 1 in the same call (W(k + 1) = W(k)
            and its pack known: :meth:`fuses`).

        Returns
        -------
        int or None
            As :meth:`update`: 0 with every loop stepped in the bank and the row written
            (:attr:`in_slots`; :meth:`slot_updated` then gives the update into k + 1 and,
            with ``control``, :attr:`next_controls` the controls at k + 1); otherwise as
            :meth:`update` would return after the same call (the row not written).
        """
        fu = self._fused
        assert isinstance(fu, dict) and self._in_slots
        a = self._slot
        va = fu["views"][a]
        if self._out is not va[2]:  # the controls at k from a control call: into slot a
            va[2][...] = self._out
            ctl = self.controlled
            fu["tprev"][1] = ctl[2] if ctl is not None else math.nan
        self.next_controls = None
        if control:  # the warm starts before the call (drop_next_controls puts them back)
            fu["states_before"][...] = self._states
        st = fu["st"]
        t0 = time.perf_counter()
        err: BaseException | None = None
        try:
            code = fu["lk"].step_packed(a, X, Y, V, hold_row, srow, control, *fu["tables"])
        except TypeError:  # a dtype or rank the kernel does not take: the loops step alone
            return None
        except (ArithmeticError, ValueError, np.linalg.LinAlgError) as exc:
            if st[0] != fu["lk"].CONTROLLED:  # not from the controls' part
                raise
            code, err = 0, exc  # the filter steps and the row made: the controls failed
        sk = self._sk
        if code != 0:
            if code == sk.BANK_STATE_BEYOND:
                return 1
            # update()'s handling of the same call, from its values
            ms = (time.perf_counter() - t0) * 1e3 / self._L
            b = 1 - a
            self.sync()
            Xb, Yb, Vb = fu["Xr"][b].copy(), fu["Yr"][b].copy(), fu["Vr"][b].copy()
            seen = [_Seen(y, v, None) for y, v in zip(list(Yb), list(Vb), strict=True)]
            self.lane_end()
            self._in_slots = False
            return self._apply(k, self.us, seen, Xb, Yb, Vb, fu["xr"][b].copy(),
                               fu["Pr"][b].copy(), fu["Fr"][b].tolist(), ms, code)
        b = self._slot = 1 - a
        vb = fu["views"][b]
        fu["k"], fu["ms_before"], fu["ms"] = k + 1, fu["ms"], fu["tprev"][0]
        self._X, self._P = vb[0], vb[1]
        self.updated = None
        self._lane_us = self.us
        self._lane_steps += 1
        if not control or st[4]:  # no control decided (a W changed: control() refreshes)
            return 0
        # the controls at k + 1, as control(k + 1) gives them
        self.controlled = None
        if err is not None:
            self.sync()  # the loops' own fallbacks read their objects
            self.next_controls = self._after_error(k + 1, vb[2].copy(), t0, err)
        elif st[1]:
            self.sync()
            self.next_controls = self._unclean(k + 1, vb[2].copy(), t0, fu["tprev"][1])
        else:
            self._out, self._U, self.us = vb[2], vb[3], vb[4]
            self._ctl_lazy = (k + 1, fu["tprev"][1])
            self.next_controls = vb[3]
        return 0

    def drop_next_controls(self) -> None:
        """Undo the controls the last :meth:`lane_step` decided at k + 1 (a signal stopped
        the run before step k + 1): the controllers' warm starts as before that call."""
        fu = self._fused
        if isinstance(fu, dict) and self.next_controls is not None:
            self._states[...] = fu["states_before"]
            self.next_controls = None
            self.controlled = None

    def fuses(self, k: int) -> bool:
        """Whether :meth:`lane_step` after step k can decide the controls at k + 1: every
        W constant (the call compares each with the W of its packs, by value, and decides
        none where one changed), every loop's pack known.

        Parameters
        ----------
        k : int
            The step.

        Returns
        -------
        bool
            True when it can.
        """
        fu = self._fused
        return (isinstance(fu, dict) and fu["wsrc_ok"] and self._packs is not None
                and fu["packs_ref"] is self._packs)

    def sync(self) -> None:
        """The loops' objects as :meth:`update` would have left them after the
        :meth:`lane_step` steps since the last sync (nothing when there were none)."""
        n = self._lane_steps
        if not n:
            return
        self._lane_steps = 0
        updated, us = self.slot_updated(self._slot), self._lane_us
        for (est, last, y, V), lp, f, u in zip(self.built(updated), self.loops, self._filters,
                                               us, strict=True):
            f.estimate = est
            f.k += n
            lp.last, lp.last_ms = last, updated[7]
            lp.y, lp.V, lp.u_prev = y, V, u

    def built(self, updated: tuple[Any, ...]) -> list[tuple[Ellipsoid, FilterStep, Array, Array]]:
        """Per loop, the objects :meth:`update` builds from an :attr:`updated` tuple: its
        filter's estimate (with the membership verdict of x(k + 1) its call decided), its
        ``last``, and its ``y`` and ``V`` (views of the stacked arrays).

        Parameters
        ----------
        updated : tuple
            An :attr:`updated` value.

        Returns
        -------
        list of tuple
            Per loop (estimate, FilterStep, y (p,), V (p, p)).
        """
        _, X, Y, V, xo, Po, vals, _ = updated
        new, obj = tuple.__new__, object.__new__
        out = []
        for v, c, S, xj, y, Vj in zip(vals, list(xo), list(Po), X.tolist(), list(Y), list(V),
                                      strict=True):
            est = obj(Ellipsoid)  # Ellipsoid.trusted(c, S), inline
            d = est.__dict__
            d["center"] = c
            d["shape"] = S
            inside = v[_OUT_SIZE + 1]
            if inside >= 0.0:  # as update() leaves it
                x0, x1 = xj
                d["_inside"] = (x0, x1, _CONTAINS_RTOL, inside == 1.0)
            out.append((est, new(FilterStep, (c, S, v[_OUT_P], v[_OUT_Q], v[_OUT_BETA], "",
                                              v[_OUT_INFLATION])), y, Vj))
        return out

