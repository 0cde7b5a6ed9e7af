"""Open-loop coupling experiments on the MuJoCo arm: one axis commanded, the others watched.

Step and chirp responses per axis from rest at the setpoint, the on-axis deviation from the
exact continuous model, the peak cross-axis response (% of the step), and a sweep of step
sizes that shows where torque saturation breaks the decoupling. Units: mm, mm/s, s.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from robq_sim.arrays import Array
from robq_sim.decoupling.identification import AXES, PAPER_AB, fit_zoh_model, model_response, pooled_accel
from robq_sim.errors import RobqError
from robq_sim.scenarios import Scenario

__all__ = [
    "CROSS_LIMIT_PCT",
    "DEFAULT_STEP_MM",
    "SWEEP_MM",
    "SWEEP_MM_QUICK",
    "chirp",
    "make_plant",
    "open_loop_axis",
    "run_open_loop",
    "step_metrics",
]


#: Cross-coupling limit for ``holds`` (% of the step).
CROSS_LIMIT_PCT = 0.1
#: The step (and chirp amplitude) of the identification records, mm.
DEFAULT_STEP_MM = 1.0
#: Step sizes of the saturation sweep, mm (full and quick runs).
SWEEP_MM = (1.0, 10.0, 50.0, 100.0, 200.0, 400.0)
SWEEP_MM_QUICK = (1.0, 100.0, 400.0)


def make_plant(sc: Scenario, period: float) -> Any:
    """The arm plant of scenario ``sc`` read out every ``period`` s."""
    from robq_sim.plants.arm import ArmPlant
    from robq_sim.scenarios.build import arm_config_from_scenario

    cfg = arm_config_from_scenario(sc)
    cfg = dataclasses.replace(cfg, control_period=period)
    return ArmPlant(cfg)


def run_open_loop(plant: Any, j: int, u_j: Array) -> tuple[Array, int, str]:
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


def step_metrics(S: Array, j: int, s: float, a: float, b: float, h: float) -> dict[str, Any]:
    """Deviation of axis j's response ``S`` (N + 1, 3, 2) to a step of ``s`` mm from the model
    (a, b) sampled every ``h`` s, and the other axes' peak response, in % of the step."""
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


def chirp(T: float, h: float, hold: float, amp: float, f0: float, f1: float) -> Array:
    """Linear chirp (N,) mm from f0 to f1 Hz over T s, sampled every h s, held over ``hold`` s."""
    n = round(T / h)
    r = max(round(hold / h), 1)
    t = (np.arange(n) // r) * r * h
    return amp * np.sin(2.0 * np.pi * (f0 * t + 0.5 * (f1 - f0) * t**2 / T))



def open_loop_axis(plant: Any, j: int, ab: tuple[float, float], h: float, T: float,
                   step_T: float, chirp_T: float, sweep: tuple[float, ...]
                   ) -> tuple[dict[str, Any], dict[str, Any]]:
    """The open-loop experiments on axis j (of AXES) with the scenario's (a, b) = ``ab``:
    a step of DEFAULT_STEP_MM over ``step_T`` s and a chirp over ``chirp_T`` s read every
    ``h`` s (held over the control period ``T`` s), the identified (a, b) at both rates,
    and the step-size ``sweep`` (mm). Returns (the axis' result entry, its step trace)."""
    name = AXES[j]
    a0, b0 = ab
    n_step = round(step_T / h)
    u_step = np.full(n_step, DEFAULT_STEP_MM)
    S, clips, status = run_open_loop(plant, j, u_step)
    m = step_metrics(S, j, DEFAULT_STEP_MM, a0, b0, h)
    u_ch = chirp(chirp_T, h, T, DEFAULT_STEP_MM, 0.2, 15.0)
    C, clips_c, status_c = run_open_loop(plant, j, u_ch)
    # identification: step + chirp pooled, at the physics rate (1 ms)
    ai, bi = pooled_accel([S[:, j], C[:, j]], [u_step, u_ch], h)
    # the same data at the control rate (10 ms) through a fitted ZOH model
    r = round(T / h)
    az, bz, _, _ = fit_zoh_model(C[::r, j], u_ch[::r], T)
    sweep_rows = []
    for s in sweep:
        Ss, cl, st = run_open_loop(plant, j, np.full(n_step, s))
        mm = step_metrics(Ss, j, s, a0, b0, h)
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
    entry = {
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
    return entry, {"S": S, "model": m["model"]}
