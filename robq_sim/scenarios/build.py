"""From a validated Scenario to the objects of a run: the plant and the task (looked up by
name in :data:`PLANTS` and :data:`TASKS`), the environment, and the loops. The plants and
tasks take plain models; this module is the only place that reads scenario types for them.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from robq_sim.checks import as_vector
from robq_sim.control import Controller, make_controller
from robq_sim.ellipsoid import Ellipsoid
from robq_sim.environment import Environment
from robq_sim.errors import ConfigError, InputError
from robq_sim.estimation.setmembership import SetMembershipFilter
from robq_sim.loops import Loop, LoopModel
from robq_sim.noise import NoiseModel
from robq_sim.plants.base import Plant
from robq_sim.scenarios import Scenario
from robq_sim.tasks import Regulate, Setpoint, Task, Waypoints

if TYPE_CHECKING:  # mujoco is imported only for arm scenarios
    from robq_sim.plants.arm import ArmConfig

__all__ = [
    "ARM_KEYS",
    "PLANTS",
    "TASKS",
    "arm_config_from_scenario",
    "build_environment",
    "build_loops",
    "build_plant",
    "build_task",
    "loop_models",
]

#: Keys allowed in a scenario's [arm] table.
ARM_KEYS = {
    "physics_dt": "s, physics step (default 0.001)",
    "tracker_position_m": "(3,) m, tracker position (default: the scene's)",
    "tracker_error_model": "uniform | sphere | worst (default: from the noise model)",
    "setpoint_m": "(3,) m, the Cartesian setpoint (default: the tool at the home pose)",
    "force_bound_N": "N, bound on an external process force on the tool (default 0)",
    "home_qpos": "(6,) rad, the home joint configuration",
    "waypoints_mm": "list of (3,) mm offsets from the setpoint, visited in turn (default none)",
    "waypoint_period_s": "s, time at each waypoint before the next (default 1.0)",
}
#: Tracker error model by noise model (the tracker has no Gaussian model).
_NOISE_TO_TRACKER = {"uniform": "uniform", "boundary": "sphere", "adversarial": "worst",
                     "truncated-gaussian": "uniform"}


def arm_config_from_scenario(scenario: Scenario) -> ArmConfig:
    """The ArmConfig a scenario describes (axes' a, b; dt as the control period)."""
    from robq_sim.plants.arm import ArmConfig

    arm = dict(scenario.arm)
    unknown = sorted(set(arm) - set(ARM_KEYS))
    if unknown:
        raise ConfigError(f"[arm]: unknown key(s) {unknown}; expected some of {sorted(ARM_KEYS)}")
    names = [ax.name for ax in scenario.axes]
    if names != ["X", "Y", "Z"]:
        raise ConfigError(f"[axes]: expected the axes X, Y, Z in that order, found {names}")
    assert all(ax.continuous is not None for ax in scenario.axes)
    a = tuple(-float(ax.continuous[0][1, 0]) for ax in scenario.axes)  # type: ignore[index]
    b = tuple(-float(ax.continuous[0][1, 1]) for ax in scenario.axes)  # type: ignore[index]
    kw: dict[str, Any] = {"control_period": scenario.dt, "a": a, "b": b}
    for key, field in (("physics_dt", "physics_dt"), ("tracker_position_m", "tracker_position"),
                       ("setpoint_m", "setpoint"), ("force_bound_N", "force_bound"),
                       ("home_qpos", "home_qpos")):
        if key in arm:
            kw[field] = arm[key]
    return ArmConfig(**kw)


def _linear_plant(scenario: Scenario, noise: NoiseModel, seed: int) -> Plant:
    from robq_sim.plants.linear import LinearModel, LinearPlant

    models = []
    for ax in scenario.axes:
        assert ax.V is not None  # the loader allows V = "tracker" only for the arm
        models.append(LinearModel(ax.name, ax.system, ax.W, ax.V))
    return LinearPlant(models, noise)


def _arm_plant(scenario: Scenario, noise: NoiseModel, seed: int) -> Plant:
    from robq_sim.plants.arm_run import TrackedArmPlant

    config = arm_config_from_scenario(scenario)
    model = scenario.arm.get("tracker_error_model", _NOISE_TO_TRACKER[noise.name])
    return TrackedArmPlant(config, model, seed)


#: Plant kind (a scenario's ``plant``) -> factory(scenario, noise, seed).
PLANTS: dict[str, Callable[[Scenario, NoiseModel, int], Plant]] = {
    "linear": _linear_plant,
    "arm": _arm_plant,
}


def build_plant(scenario: Scenario, noise: NoiseModel, seed: int) -> Plant:
    """The plant a scenario names, from the :data:`PLANTS` registry."""
    if scenario.plant not in PLANTS:
        raise ConfigError(f"plant: expected one of {sorted(PLANTS)}, found {scenario.plant!r}")
    return PLANTS[scenario.plant](scenario, noise, seed)


def _regulate(scenario: Scenario, plant: Plant) -> Task:
    return Regulate()


def _setpoint(scenario: Scenario, plant: Plant) -> Task:
    ref = plant.reference()
    if ref is None:
        raise ConfigError(f"task 'setpoint': plant {plant.name!r} has no reference")
    return Setpoint(ref)


def _waypoints(scenario: Scenario, plant: Plant) -> Task:
    """Waypoint i (offset from the setpoint, mm) takes effect at k = round((i + 1) T_w / dt)."""
    arm = scenario.arm
    wps = arm.get("waypoints_mm", [])
    if not isinstance(wps, list):
        raise ConfigError(f"[arm].waypoints_mm: expected a list of [dx, dy, dz] in mm, found {wps!r}")
    period = arm.get("waypoint_period_s", 1.0)
    if not isinstance(period, (int, float)) or not period > 0:
        raise ConfigError(f"[arm].waypoint_period_s: expected a positive number of s, found {period!r}")
    per = round(float(period) / scenario.dt)
    if per < 1 or abs(per * scenario.dt - period) > 1e-9 * period:
        raise ConfigError(
            f"[arm].waypoint_period_s: expected a whole multiple of dt={scenario.dt:g} s, found {period!r}"
        )
    ref = plant.reference()
    if ref is None:
        raise ConfigError(f"[arm].waypoints_mm: plant {plant.name!r} has no reference")
    start = ref  # m, the plant's setpoint
    switches: dict[int, Any] = {}
    for i, wp in enumerate(wps):
        try:
            off = as_vector(f"[arm].waypoints_mm[{i}]", wp, 3)
        except InputError as exc:
            raise ConfigError(str(exc)) from exc
        switches[(i + 1) * per] = start + off / 1000.0
    for k_sw, target in switches.items():
        plant.check_reference(target, f"[arm].waypoints_mm (the one taking effect at k={k_sw})")
    return Waypoints(start, switches)


#: Task kind -> factory(scenario, plant).
TASKS: dict[str, Callable[[Scenario, Plant], Task]] = {
    "regulate": _regulate,
    "setpoint": _setpoint,
    "waypoints": _waypoints,
}


def scenario_task(scenario: Scenario) -> str:
    """The task kind a scenario describes: linear plants regulate; the arm holds its
    setpoint, or visits ``[arm] waypoints_mm`` when given."""
    if scenario.plant == "linear":
        return "regulate"
    return "waypoints" if "waypoints_mm" in scenario.arm else "setpoint"


def build_task(scenario: Scenario, plant: Plant) -> Task:
    """The task a scenario describes, from the :data:`TASKS` registry."""
    return TASKS[scenario_task(scenario)](scenario, plant)


def build_environment(scenario: Scenario, noise: NoiseModel, plant: Plant) -> Environment:
    """Plant + task + noise; the true x(0) drawn in the scenario's initial set per axis."""
    task = build_task(scenario, plant)
    initial = [Ellipsoid(ax.xhat0, ax.P0) for ax in scenario.axes]
    return Environment(plant, task, noise, initial, [ax.Q for ax in scenario.axes])


def loop_models(scenario: Scenario) -> list[LoopModel]:
    """One loop model per scenario axis."""
    return [LoopModel(ax.name, ax.system, ax.Q, ax.R, ax.W) for ax in scenario.axes]


def build_loops(scenario: Scenario, controller: str | Callable[[], Controller], backend: str,
                solver: str) -> list[Loop]:
    """One (model, filter, controller) loop per scenario axis, controllers reset;
    ``controller`` a registered name or a factory called once per loop."""
    loops = []
    for ax, model in zip(scenario.axes, loop_models(scenario), strict=True):
        ctrl = (make_controller(controller, backend, solver) if isinstance(controller, str)
                else controller())
        if not isinstance(ctrl, Controller):
            raise ConfigError(f"controller: expected the factory to return a Controller, "
                              f"found {type(ctrl).__name__}")
        ctrl.reset()
        filt = SetMembershipFilter(ax.xhat0, ax.P0, criterion=scenario.criterion,
                                   on_inconsistent=scenario.on_inconsistent)
        loops.append(Loop(model, filt, ctrl))
    return loops
