"""The closed loop of one run, for any plant, estimator and controller (DESIGN.md's flow).

At every step k = 0..N-1 and for every axis: the controller maps (xhat(k), P(k), W(k))
to u(k); the plant advances to x(k+1) (a linear plant adds w(k)); the sensor gives
y(k+1) with its bound V(k+1); the set-membership filter predicts with W(k) and fuses
y(k+1). Row k of the table holds the state, measurement and estimate at k and the
control decided at k. A run that fails keeps the rows it had and records the error.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
from numpy.typing import NDArray

from robq_sim.control import make_controller
from robq_sim.control.base import ControlResult, ControlStep
from robq_sim.ellipsoid import Ellipsoid, fuse_measurement
from robq_sim.errors import ConfigError, RobqError
from robq_sim.estimation.setmembership import SetMembershipFilter
from robq_sim.noise import NOISE_MODELS, NoiseModel
from robq_sim.plants.base import Adversary, Plant
from robq_sim.results import TrajectoryRecorder, package_versions, write_summary
from robq_sim.scenarios import Scenario, load_scenario

__all__ = ["RunResult", "build_plant", "run"]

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


def build_plant(scenario: Scenario, noise: NoiseModel, seed: int) -> Plant:
    """The plant a scenario names: the linear systems, or the MuJoCo arm."""
    if scenario.plant == "linear":
        from robq_sim.plants.linear import LinearPlant

        return LinearPlant(scenario.axes, noise)
    from robq_sim.plants.arm_run import ArmRunPlant

    return ArmRunPlant(scenario, noise, seed)


def _progress(total: int, enabled: bool | None, desc: str) -> Any:
    if enabled is None:
        enabled = sys.stderr.isatty()
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="step", leave=False)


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
    out_dir = Path(out) if out is not None else None
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)

    noise_model = NoiseModel(sc.noise)
    rng_x0, rng_w, rng_v = (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(3))
    controllers = [make_controller(controller, backend, solver) for _ in sc.axes]
    for ctrl in controllers:
        ctrl.reset()
    plant = build_plant(sc, noise_model, seed)
    filters = [
        SetMembershipFilter(ax.xhat0, ax.P0, criterion=sc.criterion, on_inconsistent=sc.on_inconsistent)
        for ax in sc.axes
    ]
    x0 = [noise_model.x0(rng_x0, Ellipsoid(ax.xhat0, ax.P0)) for ax in sc.axes]
    recorder = TrajectoryRecorder()
    summary: dict[str, Any] = {
        "scenario": sc.name,
        "scenario_source": sc.source,
        "seed": seed,
        "controller": controller,
        "backend": controllers[0].backend,
        "solver": solver,
        "noise": sc.noise,
        "steps": sc.steps,
        "dt": sc.dt,
        "plant": sc.plant,
        "discretisation": sc.discretisation,
        "axes": {
            ax.name: {"A": ax.system.A, "B": ax.system.B, "C": ax.system.C, "Q": ax.Q, "R": ax.R}
            for ax in sc.axes
        },
        "filter": {"criterion": sc.criterion, "on_inconsistent": sc.on_inconsistent},
        "filter_events": [],
        "fallbacks": 0,
    }
    if hasattr(plant, "describe"):
        summary["arm"] = plant.describe()
    bar = _progress(sc.steps, progress, f"{sc.name}/{controller}")
    error: BaseException | None = None
    pending: list[dict[str, Any]] = []
    results: list[ControlResult] = []
    results_k = -1
    extras: dict[str, Any] = {}
    t_start = time.perf_counter()
    compute_s = 0.0
    try:
        plant.reset(x0)
        states = plant.states()
        meas0 = [(np.full(ax.system.p, np.nan), ax.V(0) if ax.V is not None else None) for ax in sc.axes]
        for j, ax in enumerate(sc.axes):
            pending.append(_state_row(ax.name, 0, sc.dt, states[j], meas0[j][0], filters[j].estimate,
                                      ax.W(0), meas0[j][1], math.nan, math.nan, math.nan, math.nan))
        extras = plant.extras()
        ys = [m[0] for m in meas0]
        Vs = [m[1] for m in meas0]
        u_prev: list[Array | None] = [None] * len(sc.axes)
        for k in range(sc.steps):
            tk = time.perf_counter()
            results = []
            results_k = k
            for j, ax in enumerate(sc.axes):
                f = filters[j]
                step = ControlStep(
                    k=k, xhat=f.xhat, P=f.P, W=ax.W(k), A=ax.system.A, B=ax.system.B,
                    Q=ax.Q, R=ax.R, y=ys[j], C=ax.system.C, V=Vs[j], u_prev=u_prev[j],
                )
                res = controllers[j].control(step)
                if res.fallback:
                    summary["fallbacks"] += 1
                results.append(res)
            us = [r.u for r in results]
            ws = None
            if plant.uses_disturbance:
                ws = []
                for j, ax in enumerate(sc.axes):
                    mean_next = ax.system.A @ states[j] + ax.system.B @ us[j]
                    ws.append(noise_model.w(rng_w, ax.W(k), c=mean_next, Q=ax.Q))
            plant.step(us, ws)
            new_states = plant.states()
            adversary = _adversary(sc, filters, us, k, new_states) if noise_model.adversarial else None
            meas = plant.measure(rng_v, k + 1, adversary)
            steps_f = []
            filter_ms = []
            for j, ax in enumerate(sc.axes):
                t0 = time.perf_counter()
                fs = filters[j].step(us[j], meas[j][0], A=ax.system.A, B=ax.system.B,
                                     C=ax.system.C, W=ax.W(k), V=meas[j][1], check=False)
                filter_ms.append((time.perf_counter() - t0) * 1e3)
                steps_f.append(fs)
                if fs.event:
                    summary["filter_events"].append({"k": k + 1, "axis": ax.name, "event": fs.event})
            shifts = plant.frame_shift(k + 1)
            if shifts is not None:  # a new setpoint: move the origin of state and estimate
                for j, ax in enumerate(sc.axes):
                    est = filters[j].estimate
                    filters[j].estimate = Ellipsoid.trusted(est.center - shifts[j], est.shape)
                    meas[j] = (meas[j][0] - ax.system.C @ shifts[j], meas[j][1])
                new_states = plant.states()
            compute_s += time.perf_counter() - tk
            # complete rows k (control part) and write them, then start rows k+1
            for j, ax in enumerate(sc.axes):
                r = results[j]
                xn = new_states[j]
                stage = float(xn @ ax.Q @ xn + us[j] @ ax.R @ us[j])
                row = pending[j]
                row.update(_control_part(r, stage))
                row.update(extras)
                recorder.append(row)
            extras = plant.extras()
            pending = []
            for j, ax in enumerate(sc.axes):
                fs = steps_f[j]
                pending.append(_state_row(ax.name, k + 1, sc.dt, new_states[j], meas[j][0],
                                          filters[j].estimate, ax.W(k + 1), meas[j][1],
                                          fs.p, fs.q, fs.beta, filter_ms[j]))
            states = new_states
            ys = [m[0] for m in meas]
            Vs = [m[1] for m in meas]
            u_prev = list(us)
            if bar is not None:
                bar.update(1)
        for j, ax in enumerate(sc.axes):
            row = pending[j]
            m = ax.system.B.shape[1]
            row.update(_control_part(None, math.nan, m))
            row.update(extras)
            recorder.append(row)
        pending = []
    except (RobqError, FloatingPointError, np.linalg.LinAlgError) as exc:
        error = exc
        # keep what the run had: the rows of the step that failed, with the control
        # decided there when it got that far
        for j, row in enumerate(pending):
            if "u" not in row:
                r_ = results[j] if len(results) > j and results_k == row["k"] else None
                row.update(_control_part(r_, math.nan, sc.axes[j].system.B.shape[1]))
            row.update(extras)
            recorder.append(row)
        summary["status"] = f"error: {type(exc).__name__}: {exc}"
        summary["failed_at_step"] = recorder.rows // max(len(sc.axes), 1)
    finally:
        if bar is not None:
            bar.close()
    summary.setdefault("status", "ok")
    summary["wall_s"] = time.perf_counter() - t_start
    summary["compute_s"] = compute_s
    table = recorder.table()
    summary.update(_metrics(table, sc))
    summary["versions"] = package_versions()
    result = RunResult(table, summary, out_dir, error)
    if out_dir is not None:
        recorder.write(out_dir / "trajectory.parquet")
        write_summary(out_dir / "summary.json", summary)
        if figures and table.num_rows:
            from robq_sim.figures import write_figures

            summary["figures"] = write_figures(table, summary, out_dir)
            write_summary(out_dir / "summary.json", summary)
    if error is not None:
        raise error
    return result


def _state_row(axis: str, k: int, dt: float, x: Array, y: Array, est: Ellipsoid, W: Array,
               V: Array | None, p: float, q: float, beta: float, filter_ms: float) -> dict[str, Any]:
    Vm = V if V is not None else np.full((y.shape[0], y.shape[0]), np.nan)
    return {
        "axis": axis, "k": k, "t": k * dt, "x": x, "y": y, "xhat": est.center, "P": est.shape,
        "W": W, "V": Vm, "p": p, "q": q, "beta": beta,
        "contained": bool(est.contains(x)), "filter_ms": filter_ms,
    }


def _control_part(r: ControlResult | None, stage: float, m: int = 1) -> dict[str, Any]:
    if r is None:
        return {"u": np.full(m, np.nan), "lambda": math.nan, "cost_bound": math.nan,
                "stage_cost": math.nan, "solve_ms": math.nan}
    return {"u": r.u, "lambda": r.lam, "cost_bound": r.bound, "stage_cost": stage,
            "solve_ms": r.solve_ms}


def _adversary(sc: Scenario, filters: Sequence[SetMembershipFilter], us: Sequence[Array], k: int,
               states: Sequence[Array]) -> Adversary:
    """For adversarial v: candidates and |x - xhat after the update with v| per axis."""

    def adversary(j: int, V: Array) -> tuple[list[Array] | None, Callable[[Array], float]]:
        ax = sc.axes[j]
        prior, _ = filters[j].predict(us[j], ax.system.A, ax.system.B, ax.W(k), check=False)
        x = states[j]
        Cx = ax.system.C @ x

        def err(v: Array) -> float:
            fused = fuse_measurement(prior, ax.system.C, V, Cx + v, sc.criterion, check=False)
            return float(np.linalg.norm(fused.ellipsoid.center - x))

        return None, err

    return adversary


def _metrics(table: pa.Table, sc: Scenario) -> dict[str, Any]:
    """J_o, containment rate, estimation errors, solve time, from the table."""
    if table.num_rows == 0:
        return {"J_o": math.nan, "containment_rate": math.nan, "median_solve_ms": math.nan}
    out: dict[str, Any] = {}
    axis = np.asarray(table.column("axis").to_pylist())
    k = table.column("k").to_numpy()
    stage = table.column("stage_cost").to_numpy()
    J = 0.0
    per_axis: dict[str, Any] = {}
    for ax in sc.axes:
        sel = axis == ax.name
        n = ax.system.n
        x = np.stack([table.column(f"x_{i}").to_numpy()[sel] for i in range(n)], axis=1)
        xh = np.stack([table.column(f"xhat_{i}").to_numpy()[sel] for i in range(n)], axis=1)
        k0 = k[sel] == 0
        Jx = float(x[k0][0] @ ax.Q @ x[k0][0]) + float(np.nansum(stage[sel]))
        J += Jx
        err = np.linalg.norm(x - xh, axis=1)
        per_axis[ax.name] = {
            "J_o": Jx,
            "containment_rate": float(np.mean(table.column("contained").to_numpy(zero_copy_only=False)[sel])),
            "mean_estimation_error": float(np.mean(err)),
            "max_estimation_error": float(np.max(err)),
        }
    out["J_o"] = J
    contained = table.column("contained").to_numpy(zero_copy_only=False)
    out["containment_rate"] = float(np.mean(contained))
    lam = table.column("lambda").to_numpy()
    solve = table.column("solve_ms").to_numpy()
    out["max_lambda"] = float(np.nanmax(lam)) if np.any(np.isfinite(lam)) else math.nan
    out["median_solve_ms"] = float(np.nanmedian(solve)) if np.any(np.isfinite(solve)) else math.nan
    fm = table.column("filter_ms").to_numpy()
    out["median_filter_ms"] = float(np.nanmedian(fm)) if np.any(np.isfinite(fm)) else math.nan
    out["mean_estimation_error"] = float(np.mean([a["mean_estimation_error"] for a in per_axis.values()]))
    out["max_estimation_error"] = float(np.max([a["max_estimation_error"] for a in per_axis.values()]))
    out["per_axis"] = per_axis
    return out
