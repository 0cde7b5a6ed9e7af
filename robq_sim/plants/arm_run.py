"""The arm as a runner plant: ArmPlant (physics + inner loop) read by the laser tracker.

Axis j's state is [deviation of the tool from the setpoint along world axis j in mm,
its velocity in mm/s]; u_j is the commanded position offset in mm; y_j is the tracker's
reading minus the setpoint (mm) and V_j(k) = r(k)^2 mm^2 with r(k) = 15 um + 5 um per
metre of tracker-to-tool distance: each component of an error inside the ball of radius
r is bounded by r. Tracker error model by noise model: uniform -> uniform in the ball,
boundary -> on the sphere, adversarial -> "worst" (each axis' sign chosen by the
runner's adversary to push the estimate away, along (+-1, +-1, +-1)/sqrt 3 times r),
truncated-gaussian -> uniform in the ball (the tracker has no Gaussian model);
``[arm] tracker_error_model`` overrides. The arm's disturbance is its own dynamics: the
runner's w is not applied. ``[arm] force_bound_N > 0`` adds a process force on the tool
drawn uniformly in the ball of that radius (N), constant over each control period.
``[arm] waypoints_mm`` (offsets from the setpoint) are visited in turn, each for
``waypoint_period_s``: at a switch the axis states' origin moves (x -> x - [delta, 0]) and
the runner shifts the estimates by the same amount; the table's ``setpoint_*`` columns
(m) record the setpoint in force at each row.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from robq_sim.checks import as_vector
from robq_sim.errors import ConfigError, InputError
from robq_sim.noise import NoiseModel
from robq_sim.plants.arm import ArmConfig, ArmPlant
from robq_sim.plants.base import Adversary, Measurement, Plant
from robq_sim.plants.tracker import TRACKER_MODELS, LaserTracker

__all__ = ["ARM_KEYS", "ArmRunPlant", "arm_config_from_scenario"]

Array = NDArray[np.float64]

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
_NOISE_TO_TRACKER = {"uniform": "uniform", "boundary": "sphere", "adversarial": "worst",
                     "truncated-gaussian": "uniform"}


def arm_config_from_scenario(scenario: Any) -> ArmConfig:
    """The ArmConfig a scenario describes (axes' a, b; dt as the control period)."""
    arm = dict(scenario.arm)
    unknown = sorted(set(arm) - set(ARM_KEYS))
    if unknown:
        raise ConfigError(f"[arm]: unknown key(s) {unknown}; expected some of {sorted(ARM_KEYS)}")
    names = [ax.name for ax in scenario.axes]
    if names != ["X", "Y", "Z"]:
        raise ConfigError(f"[axes]: expected the axes X, Y, Z in that order, found {names}")
    a = tuple(-float(ax.continuous[0][1, 0]) for ax in scenario.axes)
    b = tuple(-float(ax.continuous[0][1, 1]) for ax in scenario.axes)
    kw: dict[str, Any] = {"control_period": scenario.dt, "a": a, "b": b}
    if "physics_dt" in arm:
        kw["physics_dt"] = arm["physics_dt"]
    if "tracker_position_m" in arm:
        kw["tracker_position"] = arm["tracker_position_m"]
    if "setpoint_m" in arm:
        kw["setpoint"] = arm["setpoint_m"]
    if "force_bound_N" in arm:
        kw["force_bound"] = arm["force_bound_N"]
    if "home_qpos" in arm:
        kw["home_qpos"] = arm["home_qpos"]
    return ArmConfig(**kw)


class ArmRunPlant(Plant):
    """Adapter of :class:`ArmPlant` and :class:`LaserTracker` to the runner's Plant."""

    def __init__(self, scenario: Any, noise: NoiseModel, seed: int = 0) -> None:
        self.config = arm_config_from_scenario(scenario)
        self.arm = ArmPlant(self.config)
        model = scenario.arm.get("tracker_error_model", _NOISE_TO_TRACKER[noise.name])
        if model not in TRACKER_MODELS:
            raise ConfigError(
                f"[arm].tracker_error_model: expected one of {list(TRACKER_MODELS)}, found {model!r}"
            )
        self.tracker = LaserTracker(self.arm.tracker_position, model=model)
        self.axes = tuple(ax.name for ax in scenario.axes)
        self._base_setpoint = np.asarray(self.arm.setpoint, dtype=float).copy()  # m
        self._setpoint_mm = self._base_setpoint * 1000.0
        self._switches = self._waypoint_schedule(scenario)
        for k_sw, target in self._switches.items():
            self.arm.check_reachable(target, f"[arm].waypoints_mm (the one taking effect at k={k_sw})")
        self._force_rng = np.random.default_rng(np.random.SeedSequence([seed, 0xF0]))
        if self.config.force_bound > 0:
            fb = self.config.force_bound

            def sampler(k: int, t: float) -> Array:
                d = self._force_rng.standard_normal(3)
                d /= max(float(np.linalg.norm(d)), 1e-300)
                return fb * self._force_rng.random() ** (1.0 / 3.0) * d

            self.arm.set_external_force_sampler(sampler)

    def _waypoint_schedule(self, scenario: Any) -> dict[int, Array]:
        """{k: new setpoint (3,) m}: waypoint i takes effect at k = round((i + 1) T_w / dt)."""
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
                f"[arm].waypoint_period_s: expected a whole multiple of dt={scenario.dt:g} s, "
                f"found {period!r}"
            )
        out: dict[int, Array] = {}
        for i, wp in enumerate(wps):
            try:
                off = as_vector(f"[arm].waypoints_mm[{i}]", wp, 3)
            except InputError as exc:
                raise ConfigError(str(exc)) from exc
            out[(i + 1) * per] = self._base_setpoint + off / 1000.0
        return out

    def frame_shift(self, k: int) -> list[Array] | None:
        target = self._switches.get(k)
        if target is None:
            return None
        delta_mm = (target - self.arm.setpoint) * 1000.0
        self.arm.setpoint = target.copy()
        self._setpoint_mm = target * 1000.0
        return [np.array([delta_mm[j], 0.0]) for j in range(3)]

    @property
    def uses_disturbance(self) -> bool:
        return False

    def reset(self, x0: Sequence[Array]) -> None:
        self.arm.reset(np.stack([np.asarray(x, dtype=float) for x in x0]))

    def step(self, us: Sequence[Array], ws: Sequence[Array] | None) -> None:
        self.arm.step(np.array([float(u[0]) for u in us]))

    def states(self) -> list[Array]:
        s = self.arm.axis_states()
        return [s[j].copy() for j in range(3)]

    def measure(
        self,
        rng: np.random.Generator,
        k: int,
        adversary: Adversary | None = None,
    ) -> Measurement:
        pos = self.arm.tool_position()
        r = self.tracker.radius_mm(pos)
        V = np.array([[r * r]])
        direction = None
        if self.tracker.model == "worst":
            signs = np.ones(3)
            if adversary is not None:
                e = r / math.sqrt(3.0)
                for j in range(3):
                    _, err = adversary(j, V)
                    signs[j] = 1.0 if err(np.array([e])) >= err(np.array([-e])) else -1.0
            direction = signs / math.sqrt(3.0)
        reading, r_used = self.tracker.measure(pos, rng, worst_direction=direction)
        y = reading - self._setpoint_mm
        self._last_r = r_used
        return [(np.array([y[j]]), V) for j in range(3)]

    def extras(self) -> dict[str, Any]:
        a = self.arm
        return {
            "tool_pos": a.tool_position(),            # m, world frame
            "tool_quat": a.tool_quat(),               # wxyz
            "qpos": a.qpos.copy(),                    # rad
            "torque": a.torques.copy(),               # N m, applied in the last period
            "saturated": bool(np.any(a.saturated)),   # any joint clipped in the last period
            "clip_count": int(a.clip_count),          # (joint, period) clips so far
            "tracker_r_mm": float(self.tracker.radius_mm(a.tool_position())),
            "setpoint": np.asarray(a.setpoint, dtype=float).copy(),  # m, the current setpoint
        }

    def describe(self) -> dict[str, Any]:
        """Static facts for the summary: setpoint, tracker, config."""
        return {
            "setpoint_m": np.asarray(self.arm.setpoint, dtype=float),
            "tracker_position_m": np.asarray(self.arm.tracker_position, dtype=float),
            "tracker_error_model": self.tracker.model,
            "config": self.config.to_dict(),
        }
