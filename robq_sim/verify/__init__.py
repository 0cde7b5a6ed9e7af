"""Independent recheck of a saved run: filter, SDP bounds at the applied control, stage
costs, containment, the run's own settings (see :mod:`robq_sim.verify.run`)."""

from robq_sim.verify.bounds import Bound, bound_at_control, optimal_bound
from robq_sim.verify.filter_model import FilterRecompute, recompute_filter_update
from robq_sim.verify.geometry import Mahalanobis, mahalanobis
from robq_sim.verify.run import TOLERANCES, Check, VerifyReport, format_report, verify_run

__all__ = [
    "TOLERANCES",
    "Bound",
    "Check",
    "FilterRecompute",
    "Mahalanobis",
    "VerifyReport",
    "bound_at_control",
    "format_report",
    "mahalanobis",
    "optimal_bound",
    "recompute_filter_update",
    "verify_run",
]
