"""System identification from sampled data: excitation design, per-axis grey-box fits of
x'' = a (u - x) - b x' through the exact ZOH, the coupled multi-axis model, the disturbance
bound W from one-step residuals, and their serialisation.

Everything works on arrays (records of states and commands), so the same code serves the
MuJoCo arm, a linear plant and any other source of data. Units: mm, mm/s, s.
"""

from robq_sim.identify.axis import AxisFit, fit_axis, one_step_residuals, simulate, zoh_axis
from robq_sim.identify.coupled import CoupledFit, fit_coupled
from robq_sim.identify.disturbance import DEFAULT_MARGIN, DisturbanceBound, fit_disturbance_bound
from robq_sim.identify.ellipsoids import (
    PointEllipsoid,
    covering_centred_ellipsoid,
    min_volume_centred_ellipsoid,
    quad_form,
)
from robq_sim.identify.excitation import Excitation, multisine, prbs
from robq_sim.identify.quality import FitQuality, fit_quality
from robq_sim.identify.records import DEFAULT_HOLDOUT, Record, axis_record, make_record, split_record
from robq_sim.identify.serialise import (
    excitation_json,
    identification_json,
    identified_scenario,
    scenario_toml,
    write_identified_scenario,
)

__all__ = [
    "DEFAULT_HOLDOUT",
    "DEFAULT_MARGIN",
    "AxisFit",
    "CoupledFit",
    "DisturbanceBound",
    "Excitation",
    "FitQuality",
    "PointEllipsoid",
    "Record",
    "axis_record",
    "covering_centred_ellipsoid",
    "excitation_json",
    "fit_axis",
    "fit_coupled",
    "fit_disturbance_bound",
    "fit_quality",
    "identification_json",
    "identified_scenario",
    "make_record",
    "min_volume_centred_ellipsoid",
    "multisine",
    "one_step_residuals",
    "prbs",
    "quad_form",
    "scenario_toml",
    "simulate",
    "split_record",
    "write_identified_scenario",
    "zoh_axis",
]
