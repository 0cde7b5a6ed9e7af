"""The arm as a plant: ArmPlant (physics + inner loop) read by the laser tracker.

Axis j's state is [deviation of the tool from the setpoint along world axis j in mm,
its velocity in mm/s]; u_j is the commanded position offset in mm; y_j is the tracker's
reading minus the setpoint (mm) and V_j(k) = r(k)^2 mm^2 with r(k) = 15 um + 5 um per
metre of tracker-to-tool distance: each component of an error inside the ball of radius
r is bounded by r. Tracker error models: uniform -> uniform in the ball, sphere -> on
the sphere, worst -> each axis' sign chosen by the adversary to push the estimate away,
along (+-1, +-1, +-1)/sqrt 3 times r. The arm's disturbance is its own dynamics: it draws
no w. ``force_bound > 0`` in the config adds a process force on the tool drawn uniformly
in the ball of that radius (N), constant over each control period, from its own seeded
stream. The setpoint is the task's reference: :meth:`TrackedArmPlant.move_reference`
moves it, and the axis states' origin with it (x -> x - [delta mm, 0]).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from robq_sim.errors import ConfigError
from robq_sim.plants.arm import ArmConfig, ArmPlant
from robq_sim.plants.base import Adversary, Measurement, Plant
from robq_sim.plants.tracker import TRACKER_MODELS, LaserTracker

__all__ = ["TrackedArmPlant", "arm_config_from_scenario"]

Array = NDArray[np.float64]

class TrackedArmPlant(Plant):
    """:class:`ArmPlant` read by a :class:`LaserTracker`: ``TrackedArmPlant(config,
    tracker_model="uniform", seed=0)`` (``seed`` seeds the process-force stream)."""

    name = "arm"

    def __init__(self, config: ArmConfig, tracker_model: str = "uniform", seed: int = 0) -> None:
        self.config = config
        self.arm = ArmPlant(self.config)
        if tracker_model not in TRACKER_MODELS:
            raise ConfigError(
                f"[arm].tracker_error_model: expected one of {list(TRACKER_MODELS)}, "
                f"found {tracker_model!r}"
            )
        self.tracker = LaserTracker(self.arm.tracker_position, model=tracker_model)
        self.axes = ("X", "Y", "Z")
        self._setpoint_mm = np.asarray(self.arm.setpoint, dtype=float) * 1000.0
        self._force_rng = np.random.default_rng(np.random.SeedSequence([seed, 0xF0]))
        if self.config.force_bound > 0:
            fb = self.config.force_bound

            def sampler(k: int, t: float) -> Array:
                d = self._force_rng.standard_normal(3)
                d /= max(float(np.linalg.norm(d)), 1e-300)
                return fb * self._force_rng.random() ** (1.0 / 3.0) * d

            self.arm.set_external_force_sampler(sampler)

    def reference(self) -> Array | None:
        """The current setpoint (3,) m, world frame (a copy)."""
        return np.asarray(self.arm.setpoint, dtype=float).copy()

    def check_reference(self, target: Array, what: str) -> None:
        """ConfigError unless the tool can reach ``target`` (3,) m with the home orientation."""
        self.arm.check_reachable(target, what)

    def move_reference(self, target: Array) -> list[Array]:
        delta_mm = (target - self.arm.setpoint) * 1000.0
        self.arm.setpoint = target.copy()
        self._setpoint_mm = target * 1000.0
        return [np.array([delta_mm[j], 0.0]) for j in range(3)]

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


def arm_config_from_scenario(scenario: Any) -> ArmConfig:
    """The ArmConfig a scenario describes: kept here for callers of the old path; the
    scenario builder (robq_sim.scenarios.build) owns it."""
    from robq_sim.scenarios.build import arm_config_from_scenario as build

    return build(scenario)
