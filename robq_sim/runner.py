"""The closed loop of one run: it steps the loops and the environment, and hands each
finished step to the recorders (docs/DESIGN.md's flow).

At every step k = 0..N-1: every loop maps (xhat(k), P(k), W(k), y(k)) to u(k); the
environment advances the plant (a linear plant adds w(k)), reads the sensor at k + 1 and
moves the reference when the task says so; every loop predicts with W(k) and fuses
y(k + 1). Row k of the table holds the state, measurement and estimate at k and the
control decided at k. A run that fails keeps the rows it had and records the error.
"""

from __future__ import annotations

import gc
import math
import signal
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pyarrow as pa

from robq_sim.arrays import Array
from robq_sim.checks import as_matrix, as_vector
from robq_sim.control.base import Controller, ControlResult
from robq_sim.control.function import controller_factory
from robq_sim.environment import Environment, Observation
from robq_sim.errors import ConfigError, DivergenceError, RobqError, RunInterrupted
from robq_sim.kernels import kernel_path
from robq_sim.loops import Loop, LoopBank, LoopState, adversary_for
from robq_sim.noise import NOISE_MODELS, NoiseModel
from robq_sim.output.recorders import (
    LoopRecord,
    ProgressRecorder,
    Recorder,
    RunEnd,
    StepRecord,
    StepWriter,
    TableRecorder,
    skip_step,
)
from robq_sim.output.rundir import prepare_run_dir
from robq_sim.plants.base import Plant
from robq_sim.scenarios import Scenario, check_range, load_scenario
from robq_sim.scenarios.build import build_environment, build_loops, build_plant

__all__ = ["DIVERGENCE_FACTOR", "RunResult", "build_plant", "check_within", "checked_scenario",
           "problem_scale", "run", "run_loops", "step_scale"]



class _TableField:
    """A run's table: a pyarrow.Table, or the Parquet file a long run streamed it to, read
    on first access."""

    def __get__(self, obj: Any, owner: Any = None) -> pa.Table:
        if obj is None:
            raise AttributeError("table")  # no default: the field is required
        held = obj.__dict__["_table"]
        if isinstance(held, Path):
            from robq_sim.output.table import read_trajectory

            held = obj.__dict__["_table"] = read_trajectory(held)
        return held

    def __set__(self, obj: Any, value: pa.Table | Path) -> None:
        obj.__dict__["_table"] = value


@dataclass
class RunResult:
    """A finished (or failed) run: the table, the summary, where they were written.

    Attributes
    ----------
    table : pyarrow.Table
        The trajectory table, one row per loop and step (docs/outputs.md).
    summary : dict
        The run's summary (``summary.json``): scenario, seed, models, J_o, containment, ...
    out_dir : pathlib.Path or None
        Where the files were written (None: in memory only).
    error : BaseException or None
        What stopped the run (None when it finished).
    """

    table: _TableField = _TableField()
    summary: dict[str, Any]
    out_dir: Path | None = None
    error: BaseException | None = field(default=None, repr=False)

    @property
    def num_rows(self) -> int:
        """The table's rows (a streamed table's from its file's footer, not read)."""
        held = self.__dict__["_table"]
        if isinstance(held, Path):
            import pyarrow.parquet as pq

            return int(pq.ParquetFile(held).metadata.num_rows)
        return int(held.num_rows)

    @property
    def ok(self) -> bool:
        """True when the run finished without an error."""
        return self.error is None


def checked_scenario(sc: Scenario, seed: int, noise: str | None, steps: int | None) -> Scenario:
    if steps is not None:
        if not isinstance(steps, int) or steps < 1:
            raise ConfigError(f"steps: expected a whole number >= 1, found {steps!r}")
        sc = sc.with_overrides(steps=steps)
    if noise is not None:
        if noise not in NOISE_MODELS:
            raise ConfigError(f"noise: expected one of {list(NOISE_MODELS)}, found {noise!r}")
        sc = sc.with_overrides(noise=noise)
    if not isinstance(seed, int) or seed < 0:
        raise ConfigError(f"seed: expected a whole number >= 0, found {seed!r}")
    for ax in sc.loop_axes:  # a Scenario built in code skips the loader: check its shapes once
        n, m, p, where = ax.system.n, ax.system.m, ax.system.p, f"scenario.axes[{ax.name!r}]"
        as_vector(f"{where}.xhat0", ax.xhat0, n)
        for label, arr in (("xhat0", ax.xhat0), ("A", ax.system.A), ("B", ax.system.B), ("C", ax.system.C)):
            check_range(f"{where}.{label}", arr)
        for name, val, shape in (("P0", ax.P0, (n, n)), ("Q", ax.Q, (n, n)), ("R", ax.R, (m, m)),
                                 ("W(0)", ax.W(0), (n, n)), ("V(0)", ax.V(0) if ax.V else None, (p, p))):
            if val is not None:
                as_matrix(f"{where}.{name}", val, shape)
                check_range(f"{where}.{name}", val)
    return sc


def _header(sc: Scenario, seed: int, controller: str, backend: str, solver: str) -> dict[str, Any]:
    return {
        "scenario": sc.name, "scenario_source": sc.source, "seed": seed, "controller": controller,
        "backend": backend, "solver": solver, "noise": sc.noise, "steps": sc.steps, "dt": sc.dt,
        "plant": sc.plant, "discretisation": sc.discretisation,
        "axes": {
            ax.name: {"A": ax.system.A, "B": ax.system.B, "C": ax.system.C, "Q": ax.Q, "R": ax.R}
            for ax in sc.loop_axes
        },
        "filter": {"criterion": sc.criterion, "on_inconsistent": sc.on_inconsistent},
        "kernels": kernel_path(),  # the same seed on the same path: the same table
        "filter_events": [],
        "fallbacks": 0,
        **({"overrides": dict(sc.overrides)} if sc.overrides else {}),
    }


def run(
    scenario: Scenario | str | Path,
    *,
    seed: int = 0,
    controller: str | Controller | Callable[..., Any] = "robust",
    backend: str = "fast",
    solver: str = "clarabel",
    noise: str | None = None,
    steps: int | None = None,
    out: str | Path | None = None,
    figures: bool = True,
    progress: bool | None = None,
    plant: Plant | None = None,
    overwrite: bool = False,
    recorders: Sequence[Recorder] = (),
) -> RunResult:
    """Run one seeded closed loop: build it from a scenario, step it, record it.

    The same seed gives the same table bit for bit (the timing columns ``solve_ms`` and
    ``filter_ms`` aside). When the run fails it writes what it had, then raises (the
    RunResult, with its ``error``, is what a recorder kept).

    Parameters
    ----------
    scenario : Scenario, str or pathlib.Path
        A validated :class:`Scenario`, a built-in scenario's name, or a scenario file.
    seed : int, optional
        The seed of the noise streams x(0), w and v (default 0; a whole number >= 0).
    controller : str, Controller class or callable, or Controller, optional
        A registered name (``"robust"``, the default; ``"ce"``, ``"ofrmpc"``,
        ``"ofrmpc-qb"``, ``"lqg"``), a Controller class or factory (one instance per loop),
        an instance (for a scenario of one loop), or a plain function ``f(step) -> u``
        (a :class:`ControlStep` in, m numbers out; one loop, or a factory of no arguments
        returning one function per loop; no bound: lambda and the cost bound are NaN).
    backend : {"fast", "cvxpy"}, optional
        The robust law's solver path: the certified compiled step (default) or CVXPY at
        every step.
    solver : str, optional
        The CVXPY solver (``"clarabel"``, the default, or ``"scs"``): the robust law's on the
        cvxpy backend, the fast backend's fallback, OFRMPC's.
    noise : str, optional
        The noise model, replacing the scenario's (uniform, boundary, truncated-gaussian,
        adversarial).
    steps : int, optional
        The number of control steps N, replacing the scenario's.
    out : str or pathlib.Path, optional
        Write ``trajectory.parquet``, ``summary.json`` and the figures there; a directory
        that holds a run is refused unless ``overwrite`` (:func:`robq_sim.output.rundir.prepare_run_dir`).
        None keeps the results in memory.
    figures : bool, optional
        Write the PNG figures with the table (default True; only with ``out``).
    progress : bool, optional
        A progress bar over the steps on stderr: True, False, or None (default) for only on
        a terminal.
    plant : Plant, optional
        A plant to drive instead of the one the scenario builds (one axis per scenario axis).
    overwrite : bool, optional
        Replace the run already in ``out`` (its files only; default False).
    recorders : sequence of Recorder, optional
        More listeners of the steps (e.g. a live Rerun stream); each gets the run's header
        through :meth:`Recorder.start` before the first step.

    Returns
    -------
    RunResult
        The table, the summary and the output directory.

    Raises
    ------
    ConfigError
        Naming the argument or scenario key that is wrong, before anything is simulated or
        written.
    DivergenceError
        When a state or estimate diverges (the rows so far are written first).
    InconsistentMeasurementError
        When a reading contradicts the bounds under ``on_inconsistent = "raise"``.
    RunInterrupted
        After SIGINT or SIGTERM, at the end of the step (the summary's status is
        "interrupted").

    Examples
    --------
    >>> import robq_sim as rq
    >>> res = rq.run("paper-example2", seed=7, figures=False)
    >>> res.ok, res.table.num_rows, res.summary["containment_rate"]
    (True, 31, 1.0)
    """
    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    sc = checked_scenario(sc, seed, noise, steps)
    noise_model = NoiseModel(sc.noise)
    loops = build_loops(sc, *_controller_choice(sc, controller, backend), solver)
    if plant is None:
        plant = build_plant(sc, noise_model, seed)
    env = build_environment(sc, noise_model, plant)
    # the output directory is settled (refused, emptied, checked writable) after every
    # input is validated and before the first step
    out_dir = prepare_run_dir(out, overwrite=overwrite) if out is not None else None
    label = controller if isinstance(controller, str) else loops[0].controller.name
    summary = _header(sc, seed, label, loops[0].controller.backend, solver)
    if described := env.describe():
        summary[env.plant.name] = described
    table_rec = TableRecorder(summary, [lp.model for lp in loops], out_dir, figures,
                              capacity=(sc.steps + 1) * len(loops))  # no regrowth up to a chunk
    progress_rec = ProgressRecorder(sc.steps, f"{sc.name}/{label}", progress)
    for rec in recorders:
        rec.start(summary)
    env.seed(seed)
    error = run_loops(env, loops, sc.steps, sc.dt, [table_rec, progress_rec, *recorders])
    table = table_rec.table if table_rec.table is not None else table_rec.table_path
    assert table is not None
    result = RunResult(table, table_rec.summary, out_dir, error)
    if error is not None:
        raise error
    return result


def _controller_choice(sc: Scenario, controller: str | Controller | Callable[..., Any],
                       backend: str) -> tuple[str | Callable[[], Controller], str]:
    """(name or per-loop factory, backend) for :func:`build_loops`
    (:func:`robq_sim.control.function.controller_factory` reads what was given)."""
    if isinstance(controller, str):
        return controller, backend
    return controller_factory(controller, len(sc.loop_axes), sc.name), backend


class _Step(NamedTuple):
    """A step whose record is not yet complete: the loops' states at k (each the fields of
    :meth:`Loop.state`'s LoopState) and the plant's extras, as they were at k, and the
    controls decided at k so far; ``banked``: the loop bank's stacked arrays of the
    update into k (:attr:`LoopBank.updated`) when it stepped every loop, else None."""

    k: int
    states: list[tuple[Any, ...]]
    extras: dict[str, Any]
    controls: list[ControlResult]
    banked: tuple[Any, ...] | None = None


def _observed(loops: Sequence[Loop], obs: Observation, bank: LoopBank | None = None) -> _Step:
    k = obs.k  # Loop.state's fields, without the LoopState (built only for a record)
    upd = bank.updated if bank is not None else None
    return _Step(k, [(x, lp.y, lp.V, lp.filter.estimate, lp.model.W(k), lp.last, lp.last_ms)
                     for lp, x in zip(loops, obs.states, strict=True)], obs.extras, [],
                 upd if upd is not None and upd[0] == k else None)


_EPS = float(np.finfo(float).eps)
#: Divergence: a state, an estimate's centre (max |entry|) or the set's half-width
#: (sqrt of P's largest diagonal entry) beyond DIVERGENCE_FACTOR x S, where S is the
#: problem's own scale (the initial set and W(k): max of |xhat0|, sqrt(P0_ii),
#: sqrt(W_ii)). 1/sqrt(eps) = 6.7e7: the cost x'Qx, P and the SDP work with squares, and
#: beyond S/sqrt(eps) the noise's part of those squares (order S^2) is below their
#: round-off, so every later number is meaningless. A stabilised run stays within a few
#: orders of magnitude of S.
DIVERGENCE_FACTOR = 1.0 / math.sqrt(_EPS)


class _Signals:
    """SIGINT / SIGTERM during a run (main thread only): the first sets ``signum`` and the
    loop stops at the end of the step; a second one interrupts at once; after ``final``
    (the recorders are writing) further signals are ignored until the run has closed."""

    def __init__(self) -> None:
        self.signum: int | None = None
        self.final = False
        self._old: dict[int, Any] = {}

    def _handle(self, signum: int, frame: Any) -> None:
        if self.final:
            return
        if self.signum is not None:
            raise RunInterrupted(signum)
        self.signum = signum

    def __enter__(self) -> _Signals:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                try:
                    if signal.getsignal(sig) is signal.SIG_IGN:  # e.g. nohup, a background job
                        continue
                    self._old[sig] = signal.signal(sig, self._handle)
                except (ValueError, OSError):  # pragma: no cover - no signals here
                    pass
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, handler in self._old.items():
            signal.signal(sig, handler)


def problem_scale(x0: Array, P0: Array) -> float:
    """The initial set's size: max(|xhat0|, sqrt(P0_ii))."""
    return max(float(np.max(np.abs(x0), initial=0.0)), math.sqrt(max(float(np.max(np.diag(P0))), 0.0)))


def _check_values(k: int, name: str, what: str, v: Array, S: float) -> None:
    """Raise DivergenceError when ``v`` (x, xhat: max |entry|; P: sqrt of the largest
    diagonal entry) is not finite or beyond DIVERGENCE_FACTOR x S (no bound when S = 0)."""
    big = float(np.abs(v).max()) if what != "P" else math.sqrt(abs(float(v.diagonal().max())))
    limit = DIVERGENCE_FACTOR * S if S > 0.0 else math.inf
    if big <= limit:  # False for NaN
        return
    if not (math.isfinite(big) and np.all(np.isfinite(v))):
        raise DivergenceError(f"axis {name}: diverged at k={k}: {what} is not finite", k=k)
    label = f"max |{what}|" if what != "P" else "sqrt(max P_ii)"
    raise DivergenceError(
        f"axis {name}: diverged at k={k}: {label} = {big:.3g} > {limit:.3g} (1/sqrt(eps) x "
        f"S = {S:.3g}, the scale of the initial set and W; beyond it the noise is below the "
        f"round-off of x'Qx and P)", k=k)


def _entries_within(values: list[float], limit: float) -> bool:
    """max |entry| <= limit over ``values`` (False for NaN): :func:`_check_values`' test
    on a vector in scalars (for the short vectors of a run, ~10x cheaper than numpy's)."""
    for e in values:
        if not abs(e) <= limit:
            return False
    return True


def _diagonal_max(values: list[float]) -> float:
    """max of a diagonal's entries as numpy's ``max`` takes it (NaN if any is NaN)."""
    for e in values:
        if e != e:
            return math.nan
    return max(values)


def check_within(k: int, name: str, x: Array | None, xhat: Array | None, P: Array | None,
            S: float) -> None:
    """:func:`_check_values` of a loop's x, xhat and P (those given), decided in scalars;
    a value that fails goes to :func:`_check_values` for its error."""
    limit = DIVERGENCE_FACTOR * S if S > 0.0 else math.inf
    if x is not None and not _entries_within(x.tolist(), limit):
        _check_values(k, name, "x", x, S)
    if xhat is not None and not _entries_within(xhat.tolist(), limit):
        _check_values(k, name, "xhat", xhat, S)
    if P is not None and not math.sqrt(abs(_diagonal_max(P.diagonal().tolist()))) <= limit:
        _check_values(k, name, "P", P, S)


def step_scale(s0: float, W: Array) -> float:
    """The problem's scale at a step: max(S0, sqrt(max W_ii)) (NaN entries as numpy's max)."""
    return max(s0, math.sqrt(abs(_diagonal_max(W.diagonal().tolist()))))


def _limit(S: float) -> float:
    """The divergence limit at scale S (:func:`_check_values`')."""
    return DIVERGENCE_FACTOR * S if S > 0.0 else math.inf


class _Scale:
    """:func:`step_scale` of one loop, remembered for the last W(k) by its bytes (a
    constant W is one look-up per step)."""

    __slots__ = ("key", "s", "s0", "shape")

    def __init__(self, s0: float) -> None:
        self.s0 = s0
        self.key: bytes | None = None
        self.shape: tuple[int, ...] = ()
        self.s = math.nan

    def at(self, W: Array) -> float:
        key = W.tobytes()
        if key != self.key or W.shape != self.shape:
            self.s = step_scale(self.s0, W)
            self.key, self.shape = key, W.shape
        return self.s


def _interruption(exc: KeyboardInterrupt, k_at: int) -> RunInterrupted:
    """The RunInterrupted a run ends with: ``exc`` itself when it names its step, else one
    at ``k_at`` (a Ctrl-C outside the loop's own handler is SIGINT)."""
    if isinstance(exc, RunInterrupted):
        return exc if exc.k is not None else RunInterrupted(exc.signum, k_at)
    return RunInterrupted(signal.SIGINT, k_at)


def _decide(bank: LoopBank | None, controls_of: Sequence[Callable[[int], ControlResult]],
            controls: list[ControlResult], k: int) -> list[Array]:
    """Every loop's control at k appended to ``controls`` (by the bank's one call, or loop
    by loop where it does not take the step); the controls u(k)."""
    banked = bank.control(k) if bank is not None else None
    if banked is not None:
        controls.extend(banked)
        return bank.us  # type: ignore[union-attr]
    for ctl in controls_of:
        controls.append(ctl(k))
    return [r.u for r in controls]


def _advance(bank: LoopBank | None, loops: Sequence[Loop], scaled: Sequence[_Scale], k: int,
             us: list[Array], states: Sequence[Array], seen: Sequence[Any],
             done: int | None = None) -> None:
    """The divergence checks of x(k + 1), every loop's filter update and the checks of its
    new xhat and P: by the bank's one call, or loop by loop where it does not take the step
    (also for the error's message when the bank found one). ``done``: the code of the
    bank's update already made (:meth:`LoopBank.lane_step`): only the checks remain."""
    code = done if done is not None else (bank.update(k, us, states, seen) if bank is not None
                                          else None)
    if code == 0:
        return
    S = (bank.S if bank is not None
         else [sc.at(lp.model.W(k)) for sc, lp in zip(scaled, loops, strict=True)])
    if code is None or code == 1:
        for lp, x, s in zip(loops, states, S, strict=True):
            if not _entries_within(x.tolist(), _limit(s)):
                _check_values(k + 1, lp.name, "x", x, s)
        for lp, lo, u in zip(loops, seen, us, strict=True):
            lp.update(k, u, lo.y, lo.V, lo.shift)
        if bank is not None:
            bank.invalidate()
    for lp, s in zip(loops, S, strict=True):
        f = lp.filter
        check_within(k + 1, lp.name, None, f.xhat, f.P, s)


class _Lane:
    """The runner's lean lane: steps taken by the environment's stacked step
    (:meth:`Environment.step_stacked`) and the loop bank's one compiled call after it
    (:meth:`LoopBank.lane_step`), written into the table writer's held block, with no
    per-loop object built. The loops' objects are brought up to date
    (:meth:`LoopBank.sync`) and the step the lane stopped at is built as the runner's own
    (:attr:`cur`) whenever it hands back: the same values, so that the runner's own steps
    go on from there. It takes a run whose only recorder with a writer is the table's
    (beside a progress bar), without adversarial noise."""

    def __init__(self, env: Environment, bank: LoopBank, write: Any, loops: Sequence[Loop],
                 dt: float, layout: tuple[tuple[str, tuple[int, ...] | None], ...],
                 shapes: tuple[tuple[int, ...], ...], counters: list[StepWriter]) -> None:
        self.env, self.bank, self.write, self.loops, self.dt = env, bank, write, loops, dt
        self.layout, self.shapes = layout, shapes
        #: the writers that read a step's k alone (each called with k and t)
        self.counters = counters
        self.cur: _Step | None = None
        self.emitting = False
        self.compute_s = self.plant_s = 0.0
        #: the environment did not stack a step the lane offered: the lane is not entered
        #: before step ``skip_to``, the wait doubling at each such step in a row (a path
        #: scenario's environment stacks none), back to 1 after a stacked step
        self.skip_to = 0
        self._wait = 1

    @classmethod
    def of(cls, env: Environment, bank: LoopBank | None, sinks: Sequence[_Sink],
           loops: Sequence[Loop], dt: float) -> _Lane | None:
        """The lane of a run, or None where it cannot take its steps."""
        # the table's writer, beside writers that read a step's k alone (a progress bar)
        tables = [w for _, w, _ in sinks if getattr(w, "lane_row", None) is not None]
        counters = [w for _, w, _ in sinks if w is not None and getattr(w, "steps_only", False)]
        if (bank is None or len(tables) != 1 or len(tables) + len(counters) != len(sinks)
                or getattr(env, "step_stacked", None) is None
                or type(env.plant).step_stacked is Plant.step_stacked  # a plant that never stacks
                or not bank.lanes):
            return None
        L, p = len(loops), bank.p
        shapes = ((L, 2), (L, p), (L, p, p), (L, bank.m))
        return cls(env, bank, tables[0], loops, dt, env.extras_layout(), shapes, counters)

    def takes(self, cur: _Step | None) -> bool:
        """Whether the lane can go on from ``cur``: the bank took the update into it, no
        control is decided yet and the table's layout so far fits the lane's."""
        return (cur is not None and cur.k >= self.skip_to and cur.banked is not None
                and not cur.controls and self.write.lane_fits(self.shapes, self.layout)
                and self._flat(cur.extras) is not None)

    def _flat(self, extras: dict[str, Any]) -> tuple[list[float], tuple[Any, ...]] | None:
        """The extras' array entries in order and their scalars, or None when they do not
        follow the layout."""
        if tuple(extras) != tuple(key for key, _ in self.layout):
            return None
        flat: list[float] = []
        scalars = []
        for (_, shape), v in zip(self.layout, extras.values(), strict=True):
            if shape is None:
                if isinstance(v, np.ndarray):
                    return None
                scalars.append(v)
            elif type(v) is not np.ndarray or v.dtype != np.float64 or v.shape != shape:
                return None
            else:
                flat += v.ravel().tolist()
        return flat, tuple(scalars)

    def _extras(self, flat: list[float], scalars: tuple[Any, ...]) -> dict[str, Any]:
        """The extras dict of the flattened values (:meth:`_flat`'s inverse)."""
        out: dict[str, Any] = {}
        i = c = 0
        for key, shape in self.layout:
            if shape is None:
                out[key] = scalars[c]
                c += 1
                continue
            size = math.prod(shape)
            out[key] = np.array(flat[i:i + size], dtype=np.float64).reshape(shape)
            i += size
        return out

    def _cur(self, k: int, upd: tuple[Any, ...], flat: list[float], scalars: tuple[Any, ...],
             controls: list[ControlResult]) -> _Step:
        """Step k as the runner holds it (``_observed``'s fields): from the bank's update
        into k, the extras at k and the controls decided at k so far."""
        X = upd[1]
        states = [(x, y, V, est, lp.model.W(k), last, upd[7])
                  for (est, last, y, V), x, lp in zip(self.bank.built(upd), list(X), self.loops,
                                                      strict=True)]
        return _Step(k, states, self._extras(flat, scalars), controls, upd)

    def _decided(self, k: int) -> list[ControlResult]:
        ctl = self.bank.controlled
        return self.bank.results() if ctl is not None and ctl[0] == k else []

    def run(self, k: int, steps: int, cur: _Step, sigs: _Signals) -> tuple[int, tuple[Any, ...] | None]:
        """Steps from k (``cur``) while the lane takes them. Returns the step it stopped at
        and how the runner goes on: None at the top of that step (the end, or a signal);
        ("top",) the step from its start; ("decided",) the controls decided
        (``cur.controls``); ("stepped", the Observation, the bank's update code or None)
        after the environment's step."""
        self.compute_s = self.plant_s = 0.0
        self.emitting = False
        self.cur = cur
        upd = cur.banked
        assert upd is not None
        fl = self._flat(cur.extras)
        assert fl is not None
        self.bank.lane_begin(upd)
        return self._run_fused(k, steps, sigs, upd[7], *fl)

    def _run_fused(self, k: int, steps: int, sigs: _Signals, fms: float, xflat: list[float],
                   xscal: tuple[Any, ...]) -> tuple[int, tuple[Any, ...] | None]:
        """:meth:`run` by :meth:`LoopBank.lane_step` (the filter steps, stage costs, the
        row's numbers and the next controls in one compiled call, written into the table
        writer's held block); ``fms``: the filter_ms of the update into k."""
        bank, write, dt, env = self.bank, self.write, self.dt, self.env
        stacked = env.step_stacked
        perf = time.perf_counter
        sx, sy, sv, _ = self.shapes
        hold, scal = write.hold, write.lane_scalars
        counters = self.counters
        k0 = k
        U: Any = None  # the controls at k when the last call decided them
        upd_slot = True  # the step k whose state the bank's current slot holds
        try:
            while k < steps:
                if sigs.signum is not None:
                    bank.drop_next_controls()  # stopped before step k: as if never decided
                    break
                tk = perf()
                if U is None:
                    U = bank.lane_control(k)
                if type(U) is not np.ndarray:
                    self.compute_s += perf() - tk
                    self._leave(k, True, xflat, xscal, U if U is not None else [])
                    return k, ("decided",) if U is not None else ("top",)
                tp = perf()
                s = stacked(U.copy())  # C-ordered (U: a view of the control call's rows)
                self.plant_s += perf() - tp
                if s is None or s.X.shape != sx or s.Y.shape != sy or s.V.shape != sv:
                    self.compute_s += perf() - tk
                    self._leave(k, True, xflat, xscal, None)
                    if s is None:
                        self._unstacked(k, k0)
                        return k, ("decided",)
                    return k, ("stepped", env.observation_of(s), None)
                i = write.lane_index()
                fuse = k + 1 < steps and sigs.signum is None and bank.fuses(k)
                code = bank.lane_step(k, s.X, s.Y, s.V, hold[i], scal[i], fuse)
                self.compute_s += perf() - tk
                if code != 0 or not bank.in_slots:  # the row not written: the runner's own
                    self._leave(k, True, xflat, xscal, None)
                    return k, ("stepped", env.observation_of(s),
                               code if code is not None and code != 1 else None)
                upd_slot = False
                self.emitting = True
                write.lane_row(k, k * dt, xflat, xscal)
                for count in counters:
                    count(k, k * dt, (), (), (), {})
                self.emitting = False
                xflat, xscal = s.flat.tolist(), s.scalars
                k += 1
                upd_slot = True
                U = bank.next_controls if fuse else None
            self._leave(k, True, xflat, xscal, [])
            return k, None
        except BaseException:  # the step it was in, with the controls decided at it
            self._leave(k, upd_slot, xflat, xscal, None)
            raise
        finally:
            bank.sync()

    def _unstacked(self, k: int, k0: int) -> None:
        """The environment did not stack step k (the lane entered at k0): wait before the
        next entry, twice as long when it was the entry's first step."""
        self._wait = min(2 * self._wait, 256) if k == k0 else 1
        self.skip_to = k + self._wait

    def _leave(self, k: int, current: bool, xflat: list[float], xscal: tuple[Any, ...],
               controls: list[ControlResult] | None) -> None:
        """Hand step k back (:attr:`cur`): the bank's own arrays again, the step built from
        the slot that holds k (``current``: the bank's current one, else the other: the
        call made the next), with ``controls`` (None: those the bank decided at k)."""
        bank = self.bank
        bank.lane_end()
        upd = bank.slot_updated(bank.slot if current else 1 - bank.slot)
        self.cur = self._cur(k, upd, xflat, xscal,
                             self._decided(k) if controls is None else controls)


def _go_on(resume: tuple[Any, ...] | None, bank: LoopBank | None,
           controls_of: Sequence[Callable[[int], ControlResult]], cur: _Step, k: int,
           env_step: Callable[..., Observation],
           adversaries: Sequence[Loop] | None) -> tuple[list[Array], Observation, int | None, float]:
    """Step k from where the lane handed it back (``resume``: None or ("top",) from its
    start, ("decided",) after the controls, ("stepped", obs, code) after the environment's
    step): (u(k), the observation at k + 1, the bank's update code when it made the update,
    the environment's wall time)."""
    perf = time.perf_counter
    if resume is not None and resume[0] == "stepped":
        assert bank is not None
        return bank.us, resume[1], resume[2], 0.0
    if resume is None or resume[0] == "top":
        us = _decide(bank, controls_of, cur.controls, k)
    else:  # "decided": the lane decided the controls at k
        assert bank is not None
        us = bank.us
    tp = perf()
    obs = env_step(us, adversary_for(adversaries, us, k) if adversaries is not None else None)
    return us, obs, None, perf() - tp


def run_loops(env: Environment, loops: Sequence[Loop], steps: int, dt: float,
              recorders: Sequence[Recorder]) -> BaseException | None:
    """Step ``loops`` and ``env`` (seeded) for ``steps`` periods, recording every step.

    The recorders are all closed at the end. The run stops with :class:`DivergenceError`
    when a state or estimate is not finite or beyond :data:`DIVERGENCE_FACTOR` x the
    problem's scale, and with :class:`RunInterrupted` (``RunEnd.interrupted``) on SIGINT or
    SIGTERM, at the end of the step.

    Parameters
    ----------
    env : Environment
        The plant, task and noise streams, already seeded (:meth:`Environment.seed`).
    loops : sequence of Loop
        One per loop of the environment.
    steps : int
        The number of control steps N.
    dt : float
        The control period, s (t = k dt in the records).
    recorders : sequence of Recorder
        The listeners (a :class:`TableRecorder` for the table).

    Returns
    -------
    BaseException or None
        The error that stopped the run (the rows so far are recorded), or None.
    """
    error: BaseException | None = None
    interrupted = False
    cur: _Step | None = None
    t_start = time.perf_counter()
    compute_s = 0.0
    plant_s = 0.0
    emitting = False
    sinks: list[_Sink] | None = None
    # the objects alive before the run (the modules, MuJoCo's and numba's: ~1e5) out of
    # the cyclic collector's scans while it runs (gc.freeze, undone at the end; not when
    # something else froze them): the run's own garbage is collected as ever
    frozen = gc.isenabled() and gc.get_freeze_count() == 0
    if frozen:
        gc.freeze()
    with _Signals() as sigs:
        try:
            sinks = _sinks(recorders, loops)  # who takes the steps by a writer, who by records
            obs = env.reset()
            for lp, lo in zip(loops, obs.loops, strict=True):
                lp.reset(lo.V)
            scales = [problem_scale(lp.filter.xhat, lp.filter.P) for lp in loops]
            adversarial = env.noise.adversarial  # only adversarial noise asks the loops
            cur = _observed(loops, obs)
            scaled = [_Scale(s0) for s0 in scales]
            controls_of = [lp.control for lp in loops]
            env_step = env.step
            perf = time.perf_counter
            # every loop on the compiled bound paths with the same shapes: one call for the
            # controls, one for the filter steps and checks (the same numbers)
            bank = LoopBank.of(loops, scaled, _limit)
            lane = _Lane.of(env, bank, sinks, loops, dt) if not adversarial else None
            k = 0
            while k < steps:
                if sigs.signum is not None:
                    raise RunInterrupted(sigs.signum, k)
                resume: tuple[Any, ...] | None = None
                if lane is not None and lane.takes(cur):
                    # the lean lane: steps held as the bank's and environment's arrays
                    try:
                        k, resume = lane.run(k, steps, cur, sigs)
                    finally:
                        cur = lane.cur  # the step the lane stopped at, as the loop holds one
                        emitting = lane.emitting
                        compute_s += lane.compute_s
                        plant_s += lane.plant_s
                    if resume is None:
                        continue  # the end, or a signal: at the top of step k
                assert cur is not None
                tk = perf()
                us, obs, done, dp = _go_on(resume, bank, controls_of, cur, k, env_step,
                                           loops if adversarial else None)
                plant_s += dp
                states, seen = obs.states, obs.loops
                _advance(bank, loops, scaled, k, us, states, seen, done)
                compute_s += perf() - tk
                # the stage cost in the frame its bound covers: before a reference change moved
                # the origin (x(k+1) + shift, the same point)
                x_old = [x if lo.shift is None else x + lo.shift
                         for x, lo in zip(states, seen, strict=True)]
                emitting = True
                _emit(sinks, loops, cur, dt, x_old, bank)
                emitting = False
                cur = _observed(loops, obs, bank)
                k += 1
            if sigs.signum is not None:
                raise RunInterrupted(sigs.signum, steps)
            emitting = True
            _emit(sinks, loops, cur, dt, None)
            emitting = False
            cur = None
        except KeyboardInterrupt as exc:  # Ctrl-C / SIGTERM: keep the rows, say where
            sigs.final = True
            error = _interruption(exc, cur.k if cur is not None else 0)
            interrupted = True
            if cur is not None and not emitting:
                _emit(_sinks(recorders, loops) if sinks is None else sinks, loops, cur, dt, None)
        except (RobqError, FloatingPointError, np.linalg.LinAlgError) as exc:
            sigs.final = True
            error = exc
            if cur is not None and not emitting:  # keep the step that failed, with its controls
                _emit(_sinks(recorders, loops) if sinks is None else sinks, loops, cur, dt, None)
        finally:
            sigs.final = True
            end = RunEnd(error, time.perf_counter() - t_start, compute_s, interrupted, plant_s)
            if frozen:
                gc.unfreeze()
            for rec in recorders:
                rec.close(end)
    return error


#: A recorder, its :class:`StepWriter` (None: it reads the records) and the writer's
#: ``banked`` method (None: it takes every step as values)
_Sink = tuple[Recorder, StepWriter | None, Callable[..., None] | None]


def _sinks(recorders: Sequence[Recorder], loops: Sequence[Loop]) -> list[_Sink]:
    """Each recorder with its :class:`StepWriter` and the writer's ``banked`` method (a
    writer that records nothing is left out: its recorder is only closed)."""
    out: list[_Sink] = []
    for rec in recorders:
        write = rec.step_writer(loops)
        if write is skip_step:  # a writer that records nothing (no bar shown): not called
            continue
        out.append((rec, write, getattr(write, "banked", None) if write is not None else None))
    return out


def _emit(sinks: Sequence[_Sink], loops: Sequence[Loop], step: _Step,
          dt: float, x_next: Sequence[Array] | None, bank: LoopBank | None = None) -> None:
    """Hand ``step`` to the recorders, with the stage costs when it completed (x_next): to
    a recorder's writer (from the loop bank's stacked arrays when the bank took both the
    update into k and the controls at k, for a writer that reads them), or as a
    :class:`StepRecord` (built once, only when one reads it)."""
    controls = step.controls
    k, t = step.k, step.k * dt
    if x_next is not None and len(controls) == len(loops):  # a completed step
        stages = [lp.stage_cost(x, r.u) for lp, r, x in zip(loops, controls, x_next, strict=True)]
        ctl = bank.controlled if bank is not None else None
        banked = step.banked if ctl is not None and ctl[0] == k else None
    else:
        stages = [lp.stage_cost(x_next[j], controls[j].u) if (j < len(controls) and x_next is not None)
                  else math.nan for j, lp in enumerate(loops)]
        banked = ctl = None
    record = None
    for rec, write, from_bank in sinks:
        if write is not None:
            if from_bank is not None and banked is not None:
                from_bank(k, t, step.states, controls, stages, step.extras, banked, ctl)
            else:
                write(k, t, step.states, controls, stages, step.extras)
            continue
        if record is None:
            record = StepRecord(k, t, tuple(
                [LoopRecord(lp.name, LoopState(*st), controls[j] if j < len(controls) else None,
                            stages[j], lp.m)
                 for j, (lp, st) in enumerate(zip(loops, step.states, strict=True))]), step.extras)
        rec.on_step(record)
