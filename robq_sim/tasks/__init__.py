"""Tasks: what the tool must do (the reference). The scenario builder looks them up by
name in :data:`robq_sim.scenarios.build.TASKS`."""

from robq_sim.tasks.base import Task
from robq_sim.tasks.references import Regulate, Setpoint, Waypoints

__all__ = ["Regulate", "Setpoint", "Task", "Waypoints"]
