"""State estimators: the ellipsoidal set-membership filter (and the Kalman filter for LQG)."""

from robq_sim.estimation.setmembership import FilterStep, InconsistencyPolicy, SetMembershipFilter

__all__ = ["FilterStep", "InconsistencyPolicy", "SetMembershipFilter"]
