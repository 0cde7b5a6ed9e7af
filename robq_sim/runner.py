"""The closed loop of one run: it steps the loops and the environment, and hands each
finished step to the recorders (docs/DESIGN.md's flow).

At every step k = 0..N-1: every loop maps (xhat(k), P(k), W(k), y(k)) to u(k); the
environment advances the plant (a linear plant adds w(k)), reads the sensor at k + 1 and
moves the reference when the task says so; every loop predicts with W(k) and fuses
y(k + 1). Row k of the table holds the state, measurement and estimate at k and the
control decided at k. A run that fails keeps the rows it had and records the error.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pyarrow as pa
from numpy.typing import NDArray

from robq_sim.checks import as_matrix, as_vector
from robq_sim.control.base import ControlResult
from robq_sim.environment import Environment, Observation
from robq_sim.errors import ConfigError, RobqError
from robq_sim.loops import Loop, LoopState, adversary_for
from robq_sim.noise import NOISE_MODELS, NoiseModel
from robq_sim.recorders import LoopRecord, ProgressRecorder, Recorder, RunEnd, StepRecord, TableRecorder
from robq_sim.scenarios import Scenario, load_scenario
from robq_sim.scenarios.build import build_environment, build_loops, build_plant

__all__ = ["RunResult", "build_plant", "run", "run_loops"]

Array = NDArray[np.float64]


@dataclass
class RunResult:
    """A finished (or failed) run: the table, the summary, where they were written."""

    table: pa.Table
    summary: dict[str, Any]
    out_dir: Path | None = None
    error: BaseException | None = field(default=None, repr=False)

    @property
    def ok(self) -> bool:
        return self.error is None


def _checked(sc: Scenario, seed: int, noise: str | None, steps: int | None) -> Scenario:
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
    for ax in sc.axes:  # a Scenario built in code skips the loader: check its shapes once
        n, m, p, where = ax.system.n, ax.system.m, ax.system.p, f"scenario.axes[{ax.name!r}]"
        as_vector(f"{where}.xhat0", ax.xhat0, n)
        for name, val, shape in (("P0", ax.P0, (n, n)), ("Q", ax.Q, (n, n)), ("R", ax.R, (m, m)),
                                 ("W(0)", ax.W(0), (n, n)), ("V(0)", ax.V(0) if ax.V else None, (p, p))):
            if val is not None:
                as_matrix(f"{where}.{name}", val, shape)
    return sc


def _header(sc: Scenario, seed: int, controller: str, backend: str, solver: str) -> dict[str, Any]:
    return {
        "scenario": sc.name, "scenario_source": sc.source, "seed": seed, "controller": controller,
        "backend": backend, "solver": solver, "noise": sc.noise, "steps": sc.steps, "dt": sc.dt,
        "plant": sc.plant, "discretisation": sc.discretisation,
        "axes": {
            ax.name: {"A": ax.system.A, "B": ax.system.B, "C": ax.system.C, "Q": ax.Q, "R": ax.R}
            for ax in sc.axes
        },
        "filter": {"criterion": sc.criterion, "on_inconsistent": sc.on_inconsistent},
        "filter_events": [],
        "fallbacks": 0,
    }


def run(
    scenario: Scenario | str | Path,
    *,
    seed: int = 0,
    controller: str = "robust",
    backend: str = "fast",
    solver: str = "clarabel",
    noise: str | None = None,
    steps: int | None = None,
    out: str | Path | None = None,
    figures: bool = True,
    progress: bool | None = None,
) -> RunResult:
    """Run one seeded closed loop; write ``trajectory.parquet``, ``summary.json`` and
    figures to ``out`` when given. The same seed gives the same table bit for bit
    (timing columns ``solve_ms``/``filter_ms`` aside). Raises after writing what it had
    when the run fails (RunResult.error holds the error for callers that catch it)."""
    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    sc = _checked(sc, seed, noise, steps)
    out_dir = Path(out) if out is not None else None
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
    noise_model = NoiseModel(sc.noise)
    loops = build_loops(sc, controller, backend, solver)
    env = build_environment(sc, noise_model, build_plant(sc, noise_model, seed))
    summary = _header(sc, seed, controller, loops[0].controller.backend, solver)
    if described := env.describe():
        summary[env.plant.name] = described
    table_rec = TableRecorder(summary, [lp.model for lp in loops], out_dir, figures)
    progress_rec = ProgressRecorder(sc.steps, f"{sc.name}/{controller}", progress)
    env.seed(seed)
    error = run_loops(env, loops, sc.steps, sc.dt, [table_rec, progress_rec])
    assert table_rec.table is not None
    result = RunResult(table_rec.table, table_rec.summary, out_dir, error)
    if error is not None:
        raise error
    return result


class _Step(NamedTuple):
    """A step whose record is not yet complete: the loops' states at k and the plant's
    extras, as they were at k, and the controls decided at k so far."""

    k: int
    states: list[LoopState]
    extras: dict[str, Any]
    controls: list[ControlResult]


def _observed(loops: Sequence[Loop], obs: Observation) -> _Step:
    return _Step(obs.k, [lp.state(obs.k, x) for lp, x in zip(loops, obs.states, strict=True)],
                 obs.extras, [])


def run_loops(env: Environment, loops: Sequence[Loop], steps: int, dt: float,
              recorders: Sequence[Recorder]) -> BaseException | None:
    """Step ``loops`` and ``env`` (seeded) for ``steps`` periods of ``dt`` s, handing every
    finished step to ``recorders``; close them all at the end. Returns the error that
    stopped the run (the rows so far are recorded), or None."""
    error: BaseException | None = None
    interrupted = True
    cur: _Step | None = None
    t_start = time.perf_counter()
    compute_s = 0.0
    try:
        obs = env.reset()
        for lp, lo in zip(loops, obs.loops, strict=True):
            lp.reset(lo.V)
        cur = _observed(loops, obs)
        for k in range(steps):
            tk = time.perf_counter()
            cur.controls.extend(lp.control(k) for lp in loops)
            us = [r.u for r in cur.controls]
            obs = env.step(us, adversary_for(loops, us, k))
            for lp, lo, u in zip(loops, obs.loops, us, strict=True):
                lp.update(k, u, lo.y, lo.V, lo.shift)  # type: ignore[arg-type]  # y, V set after a step
            compute_s += time.perf_counter() - tk
            _emit(recorders, loops, cur, dt, obs.states)
            cur = _observed(loops, obs)
        _emit(recorders, loops, cur, dt, None)
        cur, interrupted = None, False
    except (RobqError, FloatingPointError, np.linalg.LinAlgError) as exc:
        error, interrupted = exc, False
        if cur is not None:  # keep the step that failed, with the controls decided there
            _emit(recorders, loops, cur, dt, None)
    finally:
        end = RunEnd(error, time.perf_counter() - t_start, compute_s, interrupted)
        for rec in recorders:
            rec.close(end)
    return error


def _emit(recorders: Sequence[Recorder], loops: Sequence[Loop], step: _Step, dt: float,
          x_next: Sequence[Array] | None) -> None:
    """Hand ``step`` to the recorders, with the stage costs when it completed (x_next)."""
    recs = []
    for j, lp in enumerate(loops):
        r = step.controls[j] if j < len(step.controls) else None
        stage = lp.stage_cost(x_next[j], r.u) if (r is not None and x_next is not None) else math.nan
        recs.append(LoopRecord(lp.name, step.states[j], r, stage, lp.m))
    record = StepRecord(step.k, step.k * dt, tuple(recs), step.extras)
    for rec in recorders:
        rec.on_step(record)
