"""robq-sim: robust quadratic output-feedback control under bounded, non-stochastic noise.

After Huang et al. 2022: an ellipsoidal set-membership filter and the Theorem-1 SDP
controller, with a fast exact backend, a MuJoCo arm, Rerun recordings and campaigns.

The public surface is here, as in mink: ``robq_sim.run``, ``robq_sim.load_scenario``,
``robq_sim.Controller``, ``robq_sim.verify_run``, ``robq_sim.read_results``, ... (the
tour in docs/api.md shows them at work; each has a numpydoc docstring). The names are imported on first use
(PEP 562), so that ``import robq_sim`` and the command line's ``--help`` do not pay for
numpy, scipy or a solver; the errors (standard library only) are imported at once.
"""

from __future__ import annotations

from importlib import import_module
from typing import TYPE_CHECKING, Any

from robq_sim.errors import (
    ConfigError,
    DivergenceError,
    InconsistentMeasurementError,
    InputError,
    NotFiniteError,
    NotPSDError,
    NotSymmetricError,
    RobqError,
    ShapeError,
    SolverError,
    ViewerError,
)

if TYPE_CHECKING:
    from robq_sim.campaign import (
        CampaignSpec,
        load_spec,
        read_results,
        read_steps,
        run_campaign,
        write_report,
    )
    from robq_sim.control import CONTROLLERS, Controller, ControlResult, ControlStep, make_controller
    from robq_sim.control.ce import CertaintyEquivalentController
    from robq_sim.control.fast import FastRobustController
    from robq_sim.control.function import FunctionController
    from robq_sim.control.lqg import LQGController
    from robq_sim.control.ofrmpc import OFRMPCController
    from robq_sim.control.sdp_cvxpy import RobustSDPController
    from robq_sim.decoupling import validate_decoupling
    from robq_sim.environment import Environment, Observation
    from robq_sim.estimation import SetMembershipFilter
    from robq_sim.estimation.kalman import KalmanFilter
    from robq_sim.loops import Loop, LoopModel, LoopState
    from robq_sim.noise import NoiseModel
    from robq_sim.output.recorders import (
        LoopRecord,
        ProgressRecorder,
        Recorder,
        RunEnd,
        StepRecord,
        TableRecorder,
    )
    from robq_sim.plants.arm import ArmConfig
    from robq_sim.plants.arm_run import TrackedArmPlant
    from robq_sim.plants.base import Plant
    from robq_sim.plants.linear import LinearModel, LinearPlant
    from robq_sim.progress import progress_bar, set_progress
    from robq_sim.runner import RunResult, run, run_loops
    from robq_sim.scenarios import (
        AxisSpec,
        Scenario,
        Schedule,
        builtin_scenarios,
        load_scenario,
        parse_scenario,
    )
    from robq_sim.scenarios.build import build_environment, build_loops, build_plant
    from robq_sim.sets.ellipsoid import Ellipsoid
    from robq_sim.systems import DiscreteSystem, discretise
    from robq_sim.tasks import Regulate, Setpoint, Task, Waypoints
    from robq_sim.verify import VerifyReport, format_report, verify_run
    from robq_sim.viewer import record_run, view_run

__all__ = [
    "CONTROLLERS",
    "ArmConfig",
    "AxisSpec",
    "CampaignSpec",
    "CertaintyEquivalentController",
    "ConfigError",
    "ControlResult",
    "ControlStep",
    "Controller",
    "DiscreteSystem",
    "DivergenceError",
    "Ellipsoid",
    "Environment",
    "FastRobustController",
    "FunctionController",
    "InconsistentMeasurementError",
    "InputError",
    "KalmanFilter",
    "LQGController",
    "LinearModel",
    "LinearPlant",
    "Loop",
    "LoopModel",
    "LoopRecord",
    "LoopState",
    "NoiseModel",
    "NotFiniteError",
    "NotPSDError",
    "NotSymmetricError",
    "OFRMPCController",
    "Observation",
    "Plant",
    "ProgressRecorder",
    "Recorder",
    "Regulate",
    "RobqError",
    "RobustSDPController",
    "RunEnd",
    "RunResult",
    "Scenario",
    "Schedule",
    "SetMembershipFilter",
    "Setpoint",
    "ShapeError",
    "SolverError",
    "StepRecord",
    "TableRecorder",
    "Task",
    "TrackedArmPlant",
    "VerifyReport",
    "ViewerError",
    "Waypoints",
    "__version__",
    "build_environment",
    "build_loops",
    "build_plant",
    "builtin_scenarios",
    "discretise",
    "format_report",
    "load_scenario",
    "load_spec",
    "make_controller",
    "parse_scenario",
    "progress_bar",
    "read_results",
    "read_steps",
    "record_run",
    "run",
    "run_campaign",
    "run_loops",
    "set_progress",
    "validate_decoupling",
    "verify_run",
    "view_run",
    "write_report",
]
__version__ = "0.1.0"

#: public name -> module that defines it (imported on first use)
_LAZY = {
    "RunResult": "robq_sim.runner",
    "run": "robq_sim.runner",
    "run_loops": "robq_sim.runner",
    "AxisSpec": "robq_sim.scenarios",
    "Scenario": "robq_sim.scenarios",
    "Schedule": "robq_sim.scenarios",
    "builtin_scenarios": "robq_sim.scenarios",
    "load_scenario": "robq_sim.scenarios",
    "parse_scenario": "robq_sim.scenarios",
    "build_environment": "robq_sim.scenarios.build",
    "build_loops": "robq_sim.scenarios.build",
    "build_plant": "robq_sim.scenarios.build",
    "CONTROLLERS": "robq_sim.control",
    "ControlResult": "robq_sim.control",
    "ControlStep": "robq_sim.control",
    "Controller": "robq_sim.control",
    "make_controller": "robq_sim.control",
    "FastRobustController": "robq_sim.control.fast",
    "FunctionController": "robq_sim.control.function",
    "RobustSDPController": "robq_sim.control.sdp_cvxpy",
    "CertaintyEquivalentController": "robq_sim.control.ce",
    "OFRMPCController": "robq_sim.control.ofrmpc",
    "LQGController": "robq_sim.control.lqg",
    "Plant": "robq_sim.plants.base",
    "LinearModel": "robq_sim.plants.linear",
    "LinearPlant": "robq_sim.plants.linear",
    "ArmConfig": "robq_sim.plants.arm",
    "TrackedArmPlant": "robq_sim.plants.arm_run",
    "Regulate": "robq_sim.tasks",
    "Setpoint": "robq_sim.tasks",
    "Task": "robq_sim.tasks",
    "Waypoints": "robq_sim.tasks",
    "Environment": "robq_sim.environment",
    "Observation": "robq_sim.environment",
    "Loop": "robq_sim.loops",
    "LoopModel": "robq_sim.loops",
    "LoopState": "robq_sim.loops",
    "LoopRecord": "robq_sim.output.recorders",
    "ProgressRecorder": "robq_sim.output.recorders",
    "Recorder": "robq_sim.output.recorders",
    "RunEnd": "robq_sim.output.recorders",
    "StepRecord": "robq_sim.output.recorders",
    "TableRecorder": "robq_sim.output.recorders",
    "Ellipsoid": "robq_sim.sets.ellipsoid",
    "SetMembershipFilter": "robq_sim.estimation",
    "KalmanFilter": "robq_sim.estimation.kalman",
    "DiscreteSystem": "robq_sim.systems",
    "discretise": "robq_sim.systems",
    "NoiseModel": "robq_sim.noise",
    "VerifyReport": "robq_sim.verify",
    "format_report": "robq_sim.verify",
    "verify_run": "robq_sim.verify",
    "CampaignSpec": "robq_sim.campaign",
    "load_spec": "robq_sim.campaign",
    "read_results": "robq_sim.campaign",
    "read_steps": "robq_sim.campaign",
    "run_campaign": "robq_sim.campaign",
    "write_report": "robq_sim.campaign",
    "record_run": "robq_sim.viewer",
    "view_run": "robq_sim.viewer",
    "validate_decoupling": "robq_sim.decoupling",
    "progress_bar": "robq_sim.progress",
    "set_progress": "robq_sim.progress",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        value = getattr(import_module(_LAZY[name]), name)
        globals()[name] = value  # later look-ups skip this hook
        return value
    raise AttributeError(f"module 'robq_sim' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
