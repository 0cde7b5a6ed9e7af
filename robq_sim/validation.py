"""Validate the decoupled-axis assumption of the arm scenario (``robq-sim validate-decoupling``).

The robust loops treat each Cartesian axis j of the UR5 tool as the linear system
x_j'' = a_j (u_j - x_j) - b_j x_j' (x in mm, x' in mm/s, u in mm) with a bounded additive
disturbance w(k) in the ellipsoid E(0, W). This module measures on the MuJoCo plant:

1. open-loop step and chirp responses per axis (from rest at the setpoint): the (a, b) the
   response identifies, the RMS deviation from the exact continuous model (matrix
   exponential) in % of the step, the peak cross-axis response in % of the step, and a sweep
   of step sizes showing where torque saturation breaks the decoupling;
2. the residuals d(k) = x(k+1) - A x(k) - B u(k) of a robust closed-loop run for the Euler
   model (the paper's) and the exact zero-order hold (the scenario's), as d' W^-1 d;
3. the minimum-volume centred ellipsoid containing the residuals (the tightest W the data
   support) and a rerun of the closed loop with it;
4. ``report.md``, ``decoupling.json`` and figures in the output directory.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import math
import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import logm

from robq_sim.errors import ConfigError, InputError, RobqError, SolverError
from robq_sim.scenarios import Scenario, Schedule, load_scenario
from robq_sim.systems import discretise, second_order_axis

os.environ.setdefault("MUJOCO_GL", "disable")
os.environ.setdefault("MPLBACKEND", "Agg")

__all__ = [
    "PAPER_AB",
    "fit_accel_model",
    "fit_zoh_model",
    "min_volume_centred_ellipsoid",
    "model_response",
    "residuals",
    "validate_decoupling",
]

Array = NDArray[np.float64]
AXES = ("X", "Y", "Z")

#: The paper's (a 1/s^2, b 1/s) per axis.
PAPER_AB: dict[str, tuple[float, float]] = {
    "X": (1172.5, 46.2),
    "Y": (536.8, 38.9),
    "Z": (2285.8, 132.2),
}
#: Cross-coupling limit for ``holds`` (% of the step).
CROSS_LIMIT_PCT = 0.1
DEFAULT_STEP_MM = 1.0
SWEEP_MM = (1.0, 10.0, 50.0, 100.0, 200.0, 400.0)
SWEEP_MM_QUICK = (1.0, 100.0, 400.0)


# --------------------------------------------------------------------------- model helpers
def model_response(a: float, b: float, u: Array, h: float, x0: Array | None = None) -> Array:
    """Exact response (N + 1, 2) [mm, mm/s] of x'' = a (u - x) - b x' to ``u`` (N,) mm held
    constant over each interval of ``h`` s (zero-order hold = the matrix exponential)."""
    Ac, Bc, Cc = second_order_axis(a, b)
    d = discretise(Ac, Bc, Cc, h, "zoh")
    u = np.asarray(u, dtype=float)
    out = np.zeros((u.shape[0] + 1, 2))
    if x0 is not None:
        out[0] = x0
    for k in range(u.shape[0]):
        out[k + 1] = d.A @ out[k] + d.B[:, 0] * u[k]
    return out


def fit_accel_model(x: Array, u: Array, h: float) -> tuple[float, float]:
    """Least-squares (a 1/s^2, b 1/s) of x'' = a (u - x) - b x' from states ``x`` (N + 1, 2)
    [mm, mm/s] sampled every ``h`` s and commands ``u`` (N,) mm; x'' is the forward
    difference of the velocity (v(k+1) - v(k)) / h, which is what a semi-implicit physics
    step of length h applies."""
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    if x.ndim != 2 or x.shape[1] != 2 or u.shape != (x.shape[0] - 1,):
        raise InputError(f"x, u: expected (N + 1, 2) and (N,), found {x.shape}, {u.shape}")
    acc = (x[1:, 1] - x[:-1, 1]) / h
    Phi = np.stack([u - x[:-1, 0], -x[:-1, 1]], axis=1)
    theta, *_ = np.linalg.lstsq(Phi, acc, rcond=None)
    return float(theta[0]), float(theta[1])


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


def residuals(x: Array, u: Array, A: Array, B: Array) -> Array:
    """d(k) = x(k+1) - A x(k) - B u(k), (N, 2), from states (N + 1, 2) and commands (N,)."""
    return x[1:] - x[:-1] @ A.T - np.outer(u, B[:, 0])


def _quad(D: Array, Minv: Array) -> Array:
    return np.einsum("ij,jk,ik->i", D, Minv, D)


# --------------------------------------------------------------------------- MVEE
def _khachiyan_centred(D: Array, tol: float = 1e-7, max_iter: int = 20000) -> Array:
    """Shape W (n, n) of the minimum-volume ellipsoid {d : d' W^-1 d <= 1} centred at 0
    containing the points D (N, n) (Khachiyan on the symmetric set +-D)."""
    Q = np.vstack([D, -D])
    N, n = Q.shape
    w = np.full(N, 1.0 / N)
    for _ in range(max_iter):
        S = (Q * w[:, None]).T @ Q
        M = _quad(Q, np.linalg.inv(S))
        j = int(np.argmax(M))
        if M[j] <= n * (1.0 + tol):
            break
        step = (M[j] - n) / (n * (M[j] - 1.0))
        w *= 1.0 - step
        w[j] += step
    return n * ((Q * w[:, None]).T @ Q)


def min_volume_centred_ellipsoid(D: Array, W_ref: Array, floor: float = 1e-6) -> dict[str, Any]:
    """Tightest W (n, n) with d_i' W^-1 d_i <= 1 for every residual row of ``D`` (N, n):
    max log det X s.t. d_i' X d_i <= 1, X = W^-1 (CVXPY with Clarabel, then SCS, then
    Khachiyan's algorithm as fallbacks). The problem is solved in coordinates whitened by
    ``W_ref`` and scaled by the largest whitened residual r: there W >= floor * r^2 I is
    imposed (a floor relative to the data) so that nearly degenerate point sets (all residuals
    on a line) still give a bounded answer; ``floor_active`` says when it binds. The result
    is rescaled so the largest d_i' W^-1 d_i is exactly 1 (containment up to rounding).
    Returns W, method, floor, floor_active, support_points, condition_number,
    volume_ratio_to_W = sqrt(det W / det W_ref)."""
    D = np.asarray(D, dtype=float)
    if D.ndim != 2:
        raise InputError(f"D: expected (N, n) residuals, found shape {D.shape}")
    D = D[np.all(np.isfinite(D), axis=1)]
    if D.shape[0] < 1:
        raise InputError("D: expected at least one finite residual")
    n = D.shape[1]
    W_ref = np.asarray(W_ref, dtype=float)
    Lr = np.linalg.cholesky(W_ref)
    Li = np.linalg.inv(Lr)
    Z = D @ Li.T
    r = float(np.max(np.linalg.norm(Z, axis=1)))
    if not math.isfinite(r) or r <= 0:
        raise InputError("D: all residuals are zero; no ellipsoid is defined")
    Z = Z / r
    Y: Array | None = None  # X in whitened, scaled coordinates
    method = ""
    try:
        import cvxpy as cp

        Yv = cp.Variable((n, n), PSD=True)
        cons = [cp.sum(cp.multiply(Z @ Yv, Z), axis=1) <= 1.0, np.eye(n) / floor - Yv >> 0]
        prob = cp.Problem(cp.Maximize(cp.log_det(Yv)), cons)
        for solver in ("CLARABEL", "SCS"):
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    prob.solve(solver=solver)
            except Exception:  # solver missing or failed: try the next one
                continue
            if prob.status == "optimal" and Yv.value is not None:
                Y = 0.5 * (Yv.value + Yv.value.T)
                method = f"cvxpy/{solver.lower()}"
                break
    except ImportError:
        pass
    if Y is None or np.min(np.linalg.eigvalsh(Y)) <= 0:
        pad = math.sqrt(floor) * np.eye(n)  # floor points keep it bounded
        Y = np.linalg.inv(_khachiyan_centred(np.vstack([Z, pad, -pad])))
        method = "khachiyan"
    X = Li.T @ (Y / r**2) @ Li
    qmax = float(np.max(_quad(D, X)))
    if not math.isfinite(qmax) or qmax <= 0:
        raise SolverError("minimum-volume ellipsoid: no finite answer", status=method)
    X = X / qmax  # exact containment: max d' X d = 1
    W = np.linalg.inv(X)
    W = 0.5 * (W + W.T)
    rel = np.linalg.eigvalsh(Li @ W @ Li.T) / r**2
    return {
        "W": W,
        "method": method,
        "floor": floor,
        "floor_active": bool(np.min(rel) < 2.0 * floor),
        "support_points": int(np.sum(_quad(D, X) > 1.0 - 1e-3)),
        "condition_number": float(np.linalg.cond(W)),
        "volume_ratio_to_W": float(math.sqrt(max(np.linalg.det(W), 0.0) / np.linalg.det(W_ref))),
    }


# --------------------------------------------------------------------------- experiments
def _make_plant(sc: Scenario, period: float) -> Any:
    from robq_sim.plants.arm import ArmPlant
    from robq_sim.plants.arm_run import arm_config_from_scenario

    cfg = arm_config_from_scenario(sc)
    cfg = dataclasses.replace(cfg, control_period=period)
    return ArmPlant(cfg)


def _run_open_loop(plant: Any, j: int, u_j: Array) -> tuple[Array, int, str]:
    """Command u_j (N,) mm on axis j, 0 elsewhere, from rest; states (N + 1, 3, 2), clips."""
    plant.reset(np.zeros((3, 2)))
    U = np.zeros((u_j.shape[0], 3))
    U[:, j] = u_j
    out = np.full((u_j.shape[0] + 1, 3, 2), np.nan)
    out[0] = plant.axis_states()
    status = "ok"
    try:
        for k in range(u_j.shape[0]):
            plant.step(U[k])
            out[k + 1] = plant.axis_states()
    except RobqError as exc:
        status = f"error: {type(exc).__name__}: {exc}"
    return out, int(plant.clip_count), status


def _step_metrics(S: Array, j: int, s: float, a: float, b: float, h: float) -> dict[str, Any]:
    ok = np.all(np.isfinite(S.reshape(S.shape[0], -1)), axis=1)
    S = S[ok]
    model = model_response(a, b, np.full(S.shape[0] - 1, s), h)
    dev = S[:, j, 0] - model[:, 0]
    others = [i for i in range(3) if i != j]
    cross = np.max(np.abs(S[:, others, 0]), axis=0)
    return {
        "rms_deviation_pct": float(100.0 * np.sqrt(np.mean(dev**2)) / abs(s)),
        "max_deviation_pct": float(100.0 * np.max(np.abs(dev)) / abs(s)),
        "cross_coupling_pct": float(100.0 * np.max(cross) / abs(s)),
        "cross_coupling_pct_per_axis": {
            AXES[i]: float(100.0 * c / abs(s)) for i, c in zip(others, cross, strict=True)
        },
        "model": model,
    }


def _chirp(T: float, h: float, hold: float, amp: float, f0: float, f1: float) -> Array:
    """Linear chirp (N,) mm from f0 to f1 Hz over T s, sampled every h s, held over ``hold`` s."""
    n = round(T / h)
    r = max(round(hold / h), 1)
    t = (np.arange(n) // r) * r * h
    return amp * np.sin(2.0 * np.pi * (f0 * t + 0.5 * (f1 - f0) * t**2 / T))


def _closed_loop(sc: Scenario, seed: int, steps: int, backend: str, out: Path) -> tuple[Any, str]:
    from robq_sim.runner import run

    try:
        return run(sc, seed=seed, steps=steps, backend=backend, out=out, figures=False, progress=False), ""
    except RobqError as exc:
        return None, f"{type(exc).__name__}: {exc}"


def _axis_xu(table: Any, name: str) -> tuple[Array, Array]:
    axis = np.asarray(table.column("axis").to_pylist())
    sel = axis == name
    k = table.column("k").to_numpy()[sel]
    order = np.argsort(k)
    x = np.stack([table.column("x_0").to_numpy()[sel], table.column("x_1").to_numpy()[sel]], axis=1)[order]
    u = table.column("u_0").to_numpy()[sel][order]
    return x, u[:-1]


def _run_metrics(res: Any, err: str, name: str) -> dict[str, Any]:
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


def _pick_backend(backend: str) -> str:
    if backend == "fast" and importlib.util.find_spec("robq_sim.control.fast") is None:
        return "cvxpy"
    if backend == "fast":
        try:
            import robq_sim.control.fast  # noqa: F401
        except ImportError:
            return "cvxpy"
    return backend


def validate_decoupling(
    out_dir: Path, *, seed: int = 3, quick: bool = False, backend: str = "fast"
) -> dict[str, Any]:
    """Run the decoupling experiments on the arm scenario and write ``report.md``,
    ``decoupling.json`` and figures into ``out_dir``.

    Step sizes in mm, states in mm and mm/s, times in s. ``quick``: shorter step/chirp
    records, three sweep sizes and a 100-step closed loop (300 otherwise). ``backend``: the
    robust controller's ("fast", falling back to "cvxpy" when it cannot be imported).
    Returns the JSON object (keys "X", "Y", "Z" and "meta").
    """
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise ConfigError(f"seed: expected a whole number >= 0, found {seed!r}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    backend = _pick_backend(backend)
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
    plant = _make_plant(sc, h)  # one physics step per read-out: 1 ms samples
    ab = {ax.name: (-float(ax.continuous[0][1, 0]), -float(ax.continuous[0][1, 1])) for ax in sc.axes}

    result: dict[str, Any] = {}
    traces: dict[str, Any] = {}
    for j, name in enumerate(AXES):
        a0, b0 = ab[name]
        n_step = round(step_T / h)
        u_step = np.full(n_step, DEFAULT_STEP_MM)
        S, clips, status = _run_open_loop(plant, j, u_step)
        m = _step_metrics(S, j, DEFAULT_STEP_MM, a0, b0, h)
        u_ch = _chirp(chirp_T, h, T, DEFAULT_STEP_MM, 0.2, 15.0)
        C, clips_c, status_c = _run_open_loop(plant, j, u_ch)
        # identification: step + chirp pooled, at the physics rate (1 ms)
        ai, bi = _pooled_accel([S[:, j], C[:, j]], [u_step, u_ch], h)
        # the same data at the control rate (10 ms) through a fitted ZOH model
        r = round(T / h)
        az, bz, _, _ = fit_zoh_model(C[::r, j], u_ch[::r], T)
        sweep_rows = []
        for s in sweep:
            Ss, cl, st = _run_open_loop(plant, j, np.full(n_step, s))
            mm = _step_metrics(Ss, j, s, a0, b0, h)
            sweep_rows.append({
                "step_mm": s,
                "rms_deviation_pct": mm["rms_deviation_pct"],
                "cross_coupling_pct": mm["cross_coupling_pct"],
                "clip_count": cl,
                "status": st,
            })
        sat = [row["step_mm"] for row in sweep_rows if row["clip_count"] > 0]
        broken = [row["step_mm"] for row in sweep_rows
                  if row["cross_coupling_pct"] >= CROSS_LIMIT_PCT or row["status"] != "ok"]
        result[name] = {
            "identified_a": ai,
            "identified_b": bi,
            "paper_a": PAPER_AB[name][0],
            "paper_b": PAPER_AB[name][1],
            "scenario_a": a0,
            "scenario_b": b0,
            "identified_a_zoh_10ms": az,
            "identified_b_zoh_10ms": bz,
            "identification_error_pct": {
                "a": 100.0 * (ai - PAPER_AB[name][0]) / PAPER_AB[name][0],
                "b": 100.0 * (bi - PAPER_AB[name][1]) / PAPER_AB[name][1],
                "a_zoh_10ms": 100.0 * (az - PAPER_AB[name][0]) / PAPER_AB[name][0],
                "b_zoh_10ms": 100.0 * (bz - PAPER_AB[name][1]) / PAPER_AB[name][1],
            },
            "rms_deviation_pct": m["rms_deviation_pct"],
            "max_deviation_pct": m["max_deviation_pct"],
            "cross_coupling_pct": m["cross_coupling_pct"],
            "cross_coupling_pct_per_axis": m["cross_coupling_pct_per_axis"],
            "default_step_mm": DEFAULT_STEP_MM,
            "open_loop_clip_count": clips + clips_c,
            "open_loop_status": status if status != "ok" else status_c,
            "sweep": sweep_rows,
            "saturation_starts_mm": min(sat) if sat else None,
            "decoupling_breaks_mm": min(broken) if broken else None,
        }
        traces[name] = {"S": S, "model": m["model"]}

    # ---- closed loop with the paper's W: residuals for Euler and ZOH
    res0, err0 = _closed_loop(sc, seed, steps, backend, out_dir / "closed_loop_paper_W")
    if res0 is None:
        raise RobqError(f"closed-loop arm run failed: {err0}")
    resid: dict[str, dict[str, Array]] = {}
    new_axes = []
    for ax in sc.axes:
        name = ax.name
        x, u = _axis_xu(res0.table, name)
        W = ax.W(0)
        Winv = np.linalg.inv(W)
        Ac, Bc, Cc = ax.continuous
        entry = result[name]
        resid[name] = {}
        for method in ("euler", "zoh"):
            d = discretise(Ac, Bc, Cc, T, method)
            D = residuals(x, u, d.A, d.B)
            q = _quad(D, Winv)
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

    # ---- rerun with the fitted W (scenario's filter policy; if that fails, "inflate")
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
            x1, u1 = _axis_xu(res1.table, ax.name)
            d = discretise(*ax.continuous, T, sc.discretisation)
            D1 = residuals(x1, u1, d.A, d.B)
            e["closed_loop_fitted_W"]["residual_max_fittedW"] = float(
                np.max(_quad(D1, np.linalg.inv(np.asarray(e["fitted_W"]))))
            )
    keys = ("J_o", "containment_rate", "mean_estimation_error")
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
    figs = _write_figures(out_dir, result, traces, resid, sc, h)
    result["meta"]["figures"] = figs
    (out_dir / "decoupling.json").write_text(json.dumps(_jsonable(result), indent=2, allow_nan=True))
    (out_dir / "report.md").write_text(_report(result))
    print(_summary_table(result))
    return result


def _pooled_accel(xs: list[Array], us: list[Array], h: float) -> tuple[float, float]:
    """(a, b) from several records pooled: stacked forward-difference regressions."""
    acc, Phi = [], []
    for x, u in zip(xs, us, strict=True):
        ok = np.all(np.isfinite(x), axis=1)
        n = int(np.argmin(ok)) if not ok.all() else x.shape[0]
        x, u = x[:n], u[: n - 1]
        acc.append((x[1:, 1] - x[:-1, 1]) / h)
        Phi.append(np.stack([u - x[:-1, 0], -x[:-1, 1]], axis=1))
    theta, *_ = np.linalg.lstsq(np.vstack(Phi), np.concatenate(acc), rcond=None)
    return float(theta[0]), float(theta[1])


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating | float):
        v = float(obj)
        return v if math.isfinite(v) else None
    return obj


# --------------------------------------------------------------------------- output
def _write_figures(out_dir: Path, result: dict[str, Any], traces: dict[str, Any],
                   resid: dict[str, dict[str, Array]], sc: Scenario, h: float) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written: list[str] = []

    def save(fig: Any, fname: str, title: str) -> None:
        fig.suptitle(title)
        fig.tight_layout()
        fig.savefig(out_dir / fname, dpi=110)
        plt.close(fig)
        written.append(fname)

    fig, axs = plt.subplots(2, 3, figsize=(12.6, 5.6), squeeze=False)
    for c, name in enumerate(AXES):
        S, model = traces[name]["S"], traces[name]["model"]
        n = model.shape[0]
        t = np.arange(n) * h
        ax = axs[0][c]
        ax.plot(t, S[:n, c, 0], "k-", label="MuJoCo arm")
        ax.plot(t, model[:, 0], "C1--", label="continuous model (expm)")
        ax.set_title(f"axis {name}: {DEFAULT_STEP_MM:g} mm step")
        ax.set_ylabel("position [mm]")
        ax.grid(alpha=0.3)
        ax = axs[1][c]
        ax.plot(t, S[:n, c, 0] - model[:, 0], "C3-", label="on-axis: arm - model")
        for i in range(3):
            if i != c:
                ax.plot(t, S[:n, i, 0], lw=0.8, label=f"cross: axis {AXES[i]}")
        ax.set_xlabel("time [s]")
        ax.set_ylabel("deviation [mm]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    axs[0][0].legend(fontsize=7)
    save(fig, "step_responses.png", "arm step responses vs the decoupled model")

    fig, axs = plt.subplots(1, 2, figsize=(10.0, 3.8), squeeze=False)
    for name in AXES:
        rows = result[name]["sweep"]
        s = np.array([r["step_mm"] for r in rows])
        cc = np.array([max(r["cross_coupling_pct"], 1e-14) for r in rows])
        rm = np.array([max(r["rms_deviation_pct"], 1e-14) for r in rows])
        clipped = np.array([r["clip_count"] > 0 for r in rows])
        for ax, v, lab in ((axs[0][0], cc, "cross-coupling"), (axs[0][1], rm, "on-axis RMS deviation")):
            line, = ax.loglog(s, v, "o-", label=f"axis {name}")
            ax.loglog(s[clipped], v[clipped], "x", ms=10, color=line.get_color())
            ax.set_xlabel("step size [mm]")
            ax.set_ylabel(f"{lab} [% of step]")
            ax.grid(alpha=0.3, which="both")
    axs[0][0].axhline(CROSS_LIMIT_PCT, color="k", ls=":", label=f"{CROSS_LIMIT_PCT} % limit")
    axs[0][0].legend(fontsize=7)
    axs[0][1].legend(fontsize=7)
    save(fig, "cross_coupling_vs_step.png", "decoupling vs step size (x = torque clipped)")

    theta = np.linspace(0.0, 2.0 * np.pi, 200)
    circle = np.stack([np.cos(theta), np.sin(theta)])

    def ellipse(M: Array) -> Array:
        w, U = np.linalg.eigh(0.5 * (M + M.T))
        return (U * np.sqrt(np.clip(w, 0.0, None))) @ circle

    fig, axs = plt.subplots(2, 3, figsize=(12.6, 7.6), squeeze=False)
    for c, ax_spec in enumerate(sc.axes):
        name = ax_spec.name
        W = ax_spec.W(0)
        for r, method in enumerate(("zoh", "euler")):
            ax = axs[r][c]
            D = resid[name][method]
            ax.plot(D[:, 0], D[:, 1], ".", ms=3, color="C0" if method == "zoh" else "C3",
                    label=f"d(k), {method}")
            e = ellipse(W)
            ax.plot(e[0], e[1], "k-", label="paper W")
            fit = np.asarray(result[name]["fitted_W" if method == "zoh" else "fitted_W_euler"])
            e = ellipse(fit)
            ax.plot(e[0], e[1], "C2--", label=f"min-volume W ({method})")
            ax.set_title(f"axis {name}: {method} residuals, max d'W^-1 d = "
                         f"{result[name]['residual_max_' + method]:.3g}", fontsize=9)
            ax.set_xlabel("d_0 [mm]")
            ax.set_ylabel("d_1 [mm/s]")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
    save(fig, "residuals_phase_plane.png", "closed-loop residuals vs the W ellipse")

    fig, axs = plt.subplots(1, 3, figsize=(12.6, 3.4), squeeze=False)
    for c, ax_spec in enumerate(sc.axes):
        name = ax_spec.name
        Winv = np.linalg.inv(ax_spec.W(0))
        ax = axs[0][c]
        for method, col in (("zoh", "C0"), ("euler", "C3")):
            q = np.clip(_quad(resid[name][method], Winv), 1e-16, None)
            ax.semilogy(q, ".", ms=3, color=col, label=method)
        ax.axhline(1.0, color="k", ls=":", label="bound (= 1)")
        ax.set_title(f"axis {name}: d(k)' W^-1 d(k)")
        ax.set_xlabel("step k")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    save(fig, "residuals_vs_k.png", "closed-loop residuals against the paper's W")
    return written


def _fmt(v: Any, spec: str = ".4g") -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float | int):
        return format(v, spec)
    return str(v)


def _summary_table(result: dict[str, Any]) -> str:
    head = (f"{'axis':<4} {'a_id':>9} {'a_paper':>8} {'b_id':>7} {'b_paper':>7} {'rms%':>8} "
            f"{'cross%':>9} {'res_euler':>9} {'res_zoh':>8} {'sat_mm':>6} {'holds':>5}")
    lines = [head]
    for n in AXES:
        e = result[n]
        lines.append(
            f"{n:<4} {e['identified_a']:9.2f} {e['paper_a']:8.1f} {e['identified_b']:7.2f} "
            f"{e['paper_b']:7.1f} {e['rms_deviation_pct']:8.2g} {e['cross_coupling_pct']:9.2g} "
            f"{e['residual_max_euler']:9.3g} {e['residual_max_zoh']:8.3g} "
            f"{_fmt(e['saturation_starts_mm'], 'g'):>6} {_fmt(e['holds']):>5}"
        )
    return "\n".join(lines)


def _report(result: dict[str, Any]) -> str:
    meta = result["meta"]
    h_ms = meta["physics_dt_s"] * 1e3
    L: list[str] = []
    L.append("# Decoupling validation of the arm scenario\n")
    L.append(
        f"Seed {meta['seed']}, {'quick' if meta['quick'] else 'full'} run, controller backend "
        f"`{meta['backend']}`, physics step {h_ms:g} ms, control period "
        f"{meta['control_period_s'] * 1e3:g} ms, closed loop {meta['closed_loop_steps']} steps. "
        "States in mm and mm/s, commands in mm.\n"
    )
    L.append("## 1. Open-loop identification and step responses\n")
    L.append(
        f"Each axis is commanded alone from rest at the setpoint (others 0), read every {h_ms:g} ms: "
        f"a {DEFAULT_STEP_MM:g} mm step ({meta['step_record_s']:g} s) and a {DEFAULT_STEP_MM:g} mm "
        f"chirp 0.2-15 Hz held over the control period ({meta['chirp_record_s']:g} s). (a, b) are "
        "fitted by least squares on x'' = a (u - x) - b x' with x'' = (v(k+1) - v(k)) / h "
        "(both records pooled); the '10 ms ZOH' column fits the discrete model at the control "
        "rate to the chirp and converts it back with a matrix logarithm. RMS deviation: on-axis "
        "response minus the exact continuous response (matrix exponential) with the paper's (a, b), "
        "% of the step. Cross-coupling: largest |x| on another axis, % of the step.\n"
    )
    L.append("| axis | a id | a paper | a err % | b id | b paper | b err % | a (10 ms ZOH) | "
             "b (10 ms ZOH) | RMS dev % | cross % |")
    L.append("|---|---|---|---|---|---|---|---|---|---|---|")
    for n in AXES:
        e = result[n]
        ie = e["identification_error_pct"]
        L.append(
            f"| {n} | {e['identified_a']:.2f} | {e['paper_a']:g} | {ie['a']:+.3f} | "
            f"{e['identified_b']:.3f} | {e['paper_b']:g} | {ie['b']:+.3f} | "
            f"{e['identified_a_zoh_10ms']:.2f} ({ie['a_zoh_10ms']:+.2f} %) | "
            f"{e['identified_b_zoh_10ms']:.3f} ({ie['b_zoh_10ms']:+.2f} %) | "
            f"{e['rms_deviation_pct']:.3g} | {e['cross_coupling_pct']:.2g} |"
        )
    L.append("")
    L.append(
        "Reading: the inner loop imposes the law exactly at each physics step, so the 1 ms "
        "regression recovers it almost exactly. What the outer loop sees is that law integrated "
        f"by a semi-implicit {h_ms:g} ms step instead of the continuous flow; the 10 ms ZOH fit and "
        "the RMS deviation measure that physics-step discretisation error (order h b / 2 and "
        "h^2 a relative), not coupling.\n"
    )
    L.append("### Step-size sweep (where torque saturation breaks the decoupling)\n")
    L.append("| axis | step mm | cross % | RMS dev % | clips (joint x 1 ms) | status |")
    L.append("|---|---|---|---|---|---|")
    for n in AXES:
        for r in result[n]["sweep"]:
            st = r["status"] if len(r["status"]) < 60 else r["status"][:57] + "..."
            L.append(f"| {n} | {r['step_mm']:g} | {r['cross_coupling_pct']:.3g} | "
                     f"{r['rms_deviation_pct']:.3g} | {r['clip_count']} | {st} |")
    L.append("")
    for n in AXES:
        e = result[n]
        L.append(f"- axis {n}: torque clipping first at {_fmt(e['saturation_starts_mm'], 'g')} mm; "
                 f"cross-coupling >= {CROSS_LIMIT_PCT} % first at {_fmt(e['decoupling_breaks_mm'], 'g')} mm "
                 "(of the sizes tried; '-' = none).")
    L.append("\nBelow saturation the axes are decoupled to numerical precision (the inverse-dynamics "
             "inner loop cancels the arm's coupling exactly); once a joint torque is clipped the "
             "commanded Cartesian acceleration is no longer realised and the other axes move.\n")
    L.append("## 2. Closed-loop residuals d(k) = x(k+1) - A x(k) - B u(k)\n")
    L.append("From the robust closed loop with the paper's W = diag(9, 25) (true states). "
             "The bounded-disturbance assumption holds while d'W^-1 d <= 1.\n")
    L.append("| axis | model | max | p50 | p90 | p99 | fraction > 1 | k of max |")
    L.append("|---|---|---|---|---|---|---|---|")
    for n in AXES:
        e = result[n]
        for m in ("euler", "zoh"):
            p = e[f"residual_pct_{m}"]
            L.append(f"| {n} | {m} | {e[f'residual_max_{m}']:.3g} | {p['p50']:.2g} | {p['p90']:.2g} | "
                     f"{p['p99']:.2g} | {e[f'residual_fraction_over_1_{m}']:.3g} | "
                     f"{e[f'residual_argmax_k_{m}']} |")
    L.append("")
    L.append("`holds` = max residual of the scenario's own discretisation "
             f"({result['X']['scenario_discretisation']}) <= 1 and cross-coupling < {CROSS_LIMIT_PCT} % "
             "at the default step; `holds (Euler)` is the same test for the paper's Euler model.\n")
    L.append("| axis | holds | holds (Euler) |")
    L.append("|---|---|---|")
    for n in AXES:
        L.append(f"| {n} | {_fmt(result[n]['holds'])} | {_fmt(result[n]['holds_euler'])} |")
    L.append("")
    L.append("The residuals are largest in the first steps, where the state and the command move "
             "most: the model error is proportional to the motion (the Euler truncation error "
             "grows with a dt^2 and b dt), so the assumption is a statement about the operating "
             "range, not a constant noise floor.\n")
    L.append("## 3. Tightest W the data support (minimum-volume centred ellipsoid)\n")
    L.append("max log det X s.t. d_i' X d_i <= 1, W_fit = X^-1, fitted to the ZOH residuals "
             "(rescaled so the largest d'W_fit^-1 d is exactly 1; a floor W_fit >= 1e-8 W keeps "
             "degenerate point sets bounded).\n")
    L.append("| axis | W_fit | method | support pts | floor active | sqrt(det W_fit / det W) |")
    L.append("|---|---|---|---|---|---|")
    for n in AXES:
        e = result[n]
        Wf = np.asarray(e["fitted_W"])
        info = e["fitted_W_info"]
        L.append(f"| {n} | [[{Wf[0, 0]:.3g}, {Wf[0, 1]:.3g}], [{Wf[1, 0]:.3g}, {Wf[1, 1]:.3g}]] | "
                 f"{info['method']} | {info['support_points']} | {_fmt(info['floor_active'])} | "
                 f"{info['volume_ratio_to_W']:.3g} |")
    L.append("")
    L.append("Rerun of the same seed with W = W_fit (per axis) next to the paper's W:\n")
    L.append("| axis | W | status | J_o | containment | mean est. error mm | max est. error | "
             "max d'W_fit^-1 d in rerun |")
    L.append("|---|---|---|---|---|---|---|---|")
    for n in AXES:
        e = result[n]
        for lab, key in (("paper", "closed_loop_paper_W"), ("fitted", "closed_loop_fitted_W")):
            r = e[key]
            st = str(r.get("status", ""))
            st = st if len(st) < 50 else st[:47] + "..."
            if key == "closed_loop_fitted_W" and r.get("on_inconsistent") == "inflate":
                st += " (on_inconsistent=inflate)"
            L.append(f"| {n} | {lab} | {st} | {_fmt(r.get('J_o'))} | {_fmt(r.get('containment_rate'))} | "
                     f"{_fmt(r.get('mean_estimation_error'))} | {_fmt(r.get('max_estimation_error'))} | "
                     f"{_fmt(r.get('residual_max_fittedW'))} |")
    L.append("")
    first = result["X"]["closed_loop_fitted_W"].get("first_attempt_error")
    if first:
        L.append(f"With the scenario's filter policy the fitted-W run failed: `{first}`; it was "
                 "rerun with on_inconsistent = inflate.\n")
    L.append("W_fit is fitted to one trajectory: a rerun changes the controller (it sees a smaller W), "
             "hence the trajectory and its residuals, so W_fit carries no guarantee off that data. "
             "A containment rate below 1 or a rerun residual above 1 is that gap made visible.\n")
    L.append("## Figures\n")
    for f in meta.get("figures", []):
        L.append(f"- `{f}`")
    L.append("")
    return "\n".join(L)
