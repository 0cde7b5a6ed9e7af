"""Validate the decoupling assumption of the arm scenario (``robq-sim validate-decoupling``).

The robust loops treat each Cartesian axis j of the UR5 tool as the linear system
x_j'' = a_j (u_j - x_j) - b_j x_j' (x in mm, x' in mm/s, u in mm) with a bounded additive
disturbance w(k) in the ellipsoid E(0, W). This package measures on the MuJoCo plant:

1. open-loop step and chirp responses per axis (from rest at the setpoint): the (a, b) the
   response identifies (:mod:`~robq_sim.decoupling.identification`), the RMS deviation from
   the exact continuous model (matrix exponential) in % of the step, the peak cross-axis
   response in % of the step, and a sweep of step sizes showing where torque saturation
   breaks the decoupling (:mod:`~robq_sim.decoupling.coupling`);
2. the residuals d(k) = x(k+1) - A x(k) - B u(k) of a robust closed-loop run for the Euler
   model (the paper's) and the exact zero-order hold (the scenario's), as d' W^-1 d;
3. the minimum-volume centred ellipsoid containing the residuals (the tightest W the data
   support) and a rerun of the closed loop with it (:mod:`~robq_sim.decoupling.residuals`);
4. ``report.md``, ``decoupling.json`` and figures in the output directory
   (:mod:`~robq_sim.decoupling.report`).

:func:`validate_decoupling` (:mod:`~robq_sim.decoupling.study`) runs them all.

On the joint-servo robot (``inner_loop="joint-servo"``) it runs the decoupling map instead:
workspace poses and singularity measures (:mod:`~robq_sim.decoupling.workspace`), per-pose
identification, paths at feed rates and closed loops decoupled and coupled
(:mod:`~robq_sim.decoupling.servo_map`), on Dask with a resumable store
(:mod:`~robq_sim.decoupling.map_driver`), and the verdict, figures and report
(:mod:`~robq_sim.decoupling.map_report`); :mod:`~robq_sim.decoupling.joint_servo` is the entry.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "disable")
os.environ.setdefault("MPLBACKEND", "Agg")

from robq_sim.decoupling.identification import (
    PAPER_AB,
    fit_accel_model,
    fit_zoh_model,
    model_response,
)
from robq_sim.decoupling.residuals import (
    axis_trajectory,
    khachiyan_centred,
    min_volume_centred_ellipsoid,
    residuals,
)
from robq_sim.decoupling.study import validate_decoupling

__all__ = [
    "PAPER_AB",
    "axis_trajectory",
    "fit_accel_model",
    "fit_zoh_model",
    "khachiyan_centred",
    "min_volume_centred_ellipsoid",
    "model_response",
    "residuals",
    "validate_decoupling",
]
