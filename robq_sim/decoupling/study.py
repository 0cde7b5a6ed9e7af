"""The decoupling validation of the arm scenario, end to end (``robq-sim validate-decoupling``).

Open-loop experiments per axis (:mod:`~robq_sim.decoupling.coupling`), then a robust
closed loop with the paper's W whose residuals (:mod:`~robq_sim.decoupling.residuals`)
give the tightest W the data support, then a rerun with that W; the report is written by
:mod:`~robq_sim.decoupling.report`.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from robq_sim.arrays import Array
from robq_sim.decoupling.coupling import (
    CROSS_LIMIT_PCT,
    SWEEP_MM,
    SWEEP_MM_QUICK,
    make_plant,
    open_loop_axis,
)
from robq_sim.decoupling.identification import AXES
from robq_sim.decoupling.report import jsonable, report_markdown, summary_table, write_figures
from robq_sim.decoupling.residuals import (
    axis_trajectory,
    min_volume_centred_ellipsoid,
    quad_form,
    residuals,
)
from robq_sim.errors import ConfigError, RobqError
from robq_sim.output.rundir import write_text
from robq_sim.progress import progress_bar
from robq_sim.scenarios import Scenario, Schedule, load_scenario
from robq_sim.systems import discretise

__all__ = ["INNER_LOOPS", "validate_decoupling"]



def _closed_loop(sc: Scenario, seed: int, steps: int, backend: str, out: Path) -> tuple[Any, str]:
    """A robust closed-loop run of ``sc`` written to ``out``: (result, "") or (None, error)."""
    from robq_sim.runner import run

    try:
        return run(sc, seed=seed, steps=steps, backend=backend, out=out, figures=False, progress=False), ""
    except RobqError as exc:
        return None, f"{type(exc).__name__}: {exc}"


def _run_metrics(res: Any, err: str, name: str) -> dict[str, Any]:
    """Axis ``name``'s J_o, containment and estimation errors of a closed-loop run."""
    if res is None:
        return {"status": f"error: {err}"}
    pa_ = res.summary.get("per_axis", {}).get(name, {})
    return {
        "status": res.summary.get("status", "ok"),
        "J_o": pa_.get("J_o"),
        "containment_rate": pa_.get("containment_rate"),
        "mean_estimation_error": pa_.get("mean_estimation_error"),
        "max_estimation_error": pa_.get("max_estimation_error"),
    }


def _paper_W_residuals(sc: Scenario, res0: Any, err0: str, result: dict[str, Any], T: float
                       ) -> tuple[dict[str, dict[str, Array]], list[Any]]:
    """Residual statistics of the paper-W closed loop for the Euler and ZOH models and the
    fitted W, into each axis' entry of ``result``. Returns the residuals per axis and
    method, and the scenario's axes with W replaced by the fitted (ZOH) W."""
    resid: dict[str, dict[str, Array]] = {}
    new_axes = []
    for ax in sc.axes:
        name = ax.name
        x, u = axis_trajectory(res0.table, name)
        W = ax.W(0)
        Winv = np.linalg.inv(W)
        Ac, Bc, Cc = ax.continuous
        entry = result[name]
        resid[name] = {}
        for method in ("euler", "zoh"):
            d = discretise(Ac, Bc, Cc, T, method)
            D = residuals(x, u, d.A, d.B)
            q = quad_form(D, Winv)
            resid[name][method] = D
            entry[f"residual_max_{method}"] = float(np.max(q))
            entry[f"residual_pct_{method}"] = {
                f"p{p}": float(np.percentile(q, p)) for p in (50, 90, 99)
            }
            entry[f"residual_fraction_over_1_{method}"] = float(np.mean(q > 1.0))
            entry[f"residual_argmax_k_{method}"] = int(np.argmax(q))
        fit = min_volume_centred_ellipsoid(resid[name]["zoh"], W)
        fit_e = min_volume_centred_ellipsoid(resid[name]["euler"], W)
        entry["fitted_W"] = fit["W"].tolist()
        entry["fitted_W_info"] = {k: v for k, v in fit.items() if k != "W"}
        entry["fitted_W_euler"] = fit_e["W"].tolist()
        entry["paper_W"] = W.tolist()
        entry["scenario_discretisation"] = sc.discretisation
        own = entry.get(f"residual_max_{sc.discretisation}", math.nan)
        entry["holds"] = bool(own <= 1.0 and entry["cross_coupling_pct"] < CROSS_LIMIT_PCT)
        entry["holds_euler"] = bool(
            entry["residual_max_euler"] <= 1.0 and entry["cross_coupling_pct"] < CROSS_LIMIT_PCT
        )
        entry["closed_loop_paper_W"] = _run_metrics(res0, err0, name)
        new_axes.append(dataclasses.replace(ax, W=Schedule.constant(fit["W"])))
    return resid, new_axes


def _fitted_W_rerun(sc: Scenario, new_axes: list[Any], seed: int, steps: int, backend: str,
                    out_dir: Path, result: dict[str, Any], T: float) -> tuple[Any, str]:
    """Rerun with the fitted W (the scenario's filter policy; if that fails, "inflate") and
    record its metrics per axis in ``result``. Returns (result or None, error)."""
    sc_fit = sc.with_overrides(axes=tuple(new_axes))
    res1, err1 = _closed_loop(sc_fit, seed, steps, backend, out_dir / "closed_loop_fitted_W")
    policy = sc.on_inconsistent
    if res1 is None and policy != "inflate":
        first_err = err1
        res1, err1 = _closed_loop(sc_fit.with_overrides(on_inconsistent="inflate"), seed, steps, backend,
                                  out_dir / "closed_loop_fitted_W_inflate")
        policy = "inflate"
        err1 = err1 or ""
    else:
        first_err = ""
    for ax in sc.axes:
        e = result[ax.name]
        e["closed_loop_fitted_W"] = _run_metrics(res1, err1, ax.name)
        e["closed_loop_fitted_W"]["on_inconsistent"] = policy
        if first_err:
            e["closed_loop_fitted_W"]["first_attempt_error"] = first_err
        if res1 is not None:
            x1, u1 = axis_trajectory(res1.table, ax.name)
            d = discretise(*ax.continuous, T, sc.discretisation)
            D1 = residuals(x1, u1, d.A, d.B)
            e["closed_loop_fitted_W"]["residual_max_fittedW"] = float(
                np.max(quad_form(D1, np.linalg.inv(np.asarray(e["fitted_W"]))))
            )
    return res1, err1


#: The arm inner loops validate-decoupling measures.
INNER_LOOPS = ("inverse-dynamics", "joint-servo")


def validate_decoupling(
    out_dir: Path, *, seed: int = 3, quick: bool = False, backend: str = "fast",
    progress: bool | None = None,
    inner_loop: str = "inverse-dynamics", scheduler: str | None = None, workers: int | None = None,
    robots: tuple[str, ...] | list[str] | None = None, servos: tuple[str, ...] | list[str] | None = None,
) -> dict[str, Any]:
    """Run the decoupling experiments on the arm and write ``report.md``, ``decoupling.json`` and figures.

    On the inverse-dynamics loop: per-axis identification, cross-coupling, the saturation
    sweep and the closed-loop residuals against W (Euler and ZOH). ``inner_loop="joint-servo"``
    runs the atlas of the joint-servo robots instead (per robot and servo architecture:
    poses, coupling spectra, speed, payload, controllers side by side, transfer, verdicts),
    on Dask, resuming an atlas already in ``out_dir``
    (:func:`robq_sim.decoupling.joint_servo.validate_decoupling_servo`). Step sizes in mm,
    states in mm and mm/s, times in s.

    Parameters
    ----------
    out_dir : pathlib.Path
        Where to write (created).
    seed : int, optional
        The closed loops' seed on the inverse-dynamics loop (default 3).
    quick : bool, optional
        Shorter records: on the inverse-dynamics loop shorter step and chirp records, three
        sweep sizes and a 100-step closed loop (300 otherwise); on the joint-servo loop the
        quick atlas (the UR5, every servo architecture, two poses). Default False.
    backend : {"fast", "cvxpy"}, optional
        The robust controller's backend (default ``"fast"``).
    progress : bool, optional
        A bar over the experiments (None: on a terminal, see :mod:`robq_sim.progress`).
    inner_loop : {"inverse-dynamics", "joint-servo"}, optional
        Which arm to study (default ``"inverse-dynamics"``).
    scheduler : str, optional
        The joint-servo atlas' Dask scheduler address (None: a LocalCluster).
    workers : int, optional
        The LocalCluster's worker processes.
    robots : sequence of str, optional
        The joint-servo atlas' robots (None: every registered one; quick: the UR5).
    servos : sequence of str, optional
        The joint-servo atlas' servo architectures (None: every registered one).

    Returns
    -------
    dict
        The JSON object written (keys "X", "Y", "Z" and "meta"; on the inverse-dynamics loop
        also "inner_loop"; on the joint-servo loop also the atlas' keys, see
        :mod:`robq_sim.decoupling.joint_servo`).

    Raises
    ------
    ConfigError
        For an unknown ``inner_loop``, a bad ``seed``, or a robot or servo not registered.
    RobqError
        When the closed-loop arm run with the paper's W fails.
    """
    if inner_loop not in INNER_LOOPS:
        raise ConfigError(f"inner_loop: expected one of {list(INNER_LOOPS)}, found {inner_loop!r}")
    if inner_loop == "joint-servo":
        from robq_sim.decoupling.joint_servo import validate_decoupling_servo

        return validate_decoupling_servo(Path(out_dir), quick=quick, scheduler=scheduler, workers=workers,
                                         progress=progress, robots=robots, servos=servos)
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise ConfigError(f"seed: expected a whole number >= 0, found {seed!r}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    sc = load_scenario("arm")
    names = [ax.name for ax in sc.axes]
    if tuple(names) != AXES:
        raise ConfigError(f"arm scenario: expected axes {AXES}, found {names}")
    h = float(sc.arm.get("physics_dt", 0.001))
    T = sc.dt
    step_T = 0.3 if quick else 0.6
    chirp_T = 1.0 if quick else 3.0
    sweep = SWEEP_MM_QUICK if quick else SWEEP_MM
    steps = 100 if quick else 300
    plant = make_plant(sc, h)  # one physics step per read-out: 1 ms samples
    ab = {ax.name: (-float(ax.continuous[0][1, 0]), -float(ax.continuous[0][1, 1])) for ax in sc.axes}

    result: dict[str, Any] = {}
    traces: dict[str, Any] = {}
    bar = progress_bar(len(AXES) + 3, "validate-decoupling", "experiment", enabled=progress)
    for j, name in enumerate(AXES):
        bar.set_description(f"validate-decoupling: {name} open loop")
        result[name], traces[name] = open_loop_axis(plant, j, ab[name], h, T, step_T, chirp_T, sweep)
        bar.update()

    # ---- closed loop with the paper's W: residuals for Euler and ZOH
    bar.set_description("validate-decoupling: closed loop, paper W")
    res0, err0 = _closed_loop(sc, seed, steps, backend, out_dir / "closed_loop_paper_W")
    bar.update()
    if res0 is None:
        raise RobqError(f"closed-loop arm run failed: {err0}")
    resid, new_axes = _paper_W_residuals(sc, res0, err0, result, T)

    # ---- rerun with the fitted W (scenario's filter policy; if that fails, "inflate")
    bar.set_description("validate-decoupling: closed loop, fitted W")
    res1, err1 = _fitted_W_rerun(sc, new_axes, seed, steps, backend, out_dir, result, T)
    bar.update()
    bar.set_description("validate-decoupling: figures")
    keys = ("J_o", "containment_rate", "mean_estimation_error")
    result["inner_loop"] = "inverse-dynamics"
    result["meta"] = {
        "seed": seed,
        "quick": quick,
        "backend": backend,
        "physics_dt_s": h,
        "control_period_s": T,
        "closed_loop_steps": steps,
        "step_record_s": step_T,
        "chirp_record_s": chirp_T,
        "sweep_mm": list(sweep),
        "cross_limit_pct": CROSS_LIMIT_PCT,
        "closed_loop_total": {
            "paper_W": {k: res0.summary.get(k) for k in keys},
            "fitted_W": ({k: res1.summary.get(k) for k in keys}
                         if res1 is not None else {"status": f"error: {err1}"}),
        },
    }
    figs = write_figures(out_dir, result, traces, resid, sc, h)
    result["meta"]["figures"] = figs
    write_text((out_dir / "decoupling.json"), json.dumps(jsonable(result), indent=2, allow_nan=True))
    write_text((out_dir / "report.md"), report_markdown(result))
    bar.update()
    bar.close()
    print(summary_table(result))
    return result

