"""Control laws behind one interface, and the registry the runner and CLI build them from."""

from __future__ import annotations

from collections.abc import Callable

from robq_sim.control.base import Controller, ControlResult, ControlStep
from robq_sim.errors import ConfigError

__all__ = [
    "BACKENDS",
    "CONTROLLERS",
    "ControlResult",
    "ControlStep",
    "Controller",
    "make_controller",
]

#: Backends of the robust (Theorem-1) controller.
BACKENDS = ("fast", "cvxpy")


def _robust(backend: str, solver: str) -> Controller:
    if backend == "cvxpy":
        from robq_sim.control.sdp_cvxpy import RobustSDPController

        return RobustSDPController(solver=solver)
    if backend == "fast":
        from robq_sim.control.fast import FastRobustController

        return FastRobustController(solver=solver)
    raise ConfigError(f"backend: expected one of {list(BACKENDS)}, found {backend!r}")


def _ce(backend: str, solver: str) -> Controller:
    from robq_sim.control.ce import CertaintyEquivalentController

    return CertaintyEquivalentController()


def _ofrmpc(backend: str, solver: str) -> Controller:
    from robq_sim.control.ofrmpc import OFRMPCController

    return OFRMPCController(quadratic_boundedness=False, solver=solver)


def _ofrmpc_qb(backend: str, solver: str) -> Controller:
    from robq_sim.control.ofrmpc import OFRMPCController

    return OFRMPCController(quadratic_boundedness=True, solver=solver)


def _lqg(backend: str, solver: str) -> Controller:
    from robq_sim.control.lqg import LQGController

    return LQGController()


#: name -> factory(backend, solver)
CONTROLLERS: dict[str, Callable[[str, str], Controller]] = {
    "robust": _robust,
    "ce": _ce,
    "ofrmpc": _ofrmpc,
    "ofrmpc-qb": _ofrmpc_qb,
    "lqg": _lqg,
}


def make_controller(name: str, backend: str = "fast", solver: str = "clarabel") -> Controller:
    """Build a controller by name: robust, ce, ofrmpc, ofrmpc-qb, lqg."""
    if name not in CONTROLLERS:
        raise ConfigError(f"controller: expected one of {sorted(CONTROLLERS)}, found {name!r}")
    if backend not in BACKENDS:
        raise ConfigError(f"backend: expected one of {list(BACKENDS)}, found {backend!r}")
    return CONTROLLERS[name](backend, solver)
