"""The field checks both arm configs share (plants.config_fields): each bad value is a
ConfigError naming the field, the same for ArmConfig and ServoConfig."""

from __future__ import annotations

import pytest

from robq_sim.errors import ConfigError
from robq_sim.plants.arm import ArmConfig
from robq_sim.plants.servo import ServoConfig


@pytest.mark.parametrize("cls", [ArmConfig, ServoConfig])
@pytest.mark.parametrize(("field", "value", "match"), [
    ("physics_dt", True, r"physics_dt: expected a number, found True"),
    ("physics_dt", -0.001, r"physics_dt"),
    ("control_period", 0.0105, r"control_period: expected a whole multiple of physics_dt=0.001 s, found 0.0105 s"),
    ("home_qpos", (0.0, 1.0), r"home_qpos"),
    ("setpoint", (0.1, float("nan"), 0.3), r"setpoint"),
    ("tracker_position", "here", r"tracker_position"),
    ("singular_threshold", 0.0, r"singular_threshold"),
    ("force_bound", -1.0, r"force_bound"),
])
def test_shared_field_errors_name_the_field(cls, field, value, match):
    with pytest.raises(ConfigError, match=match):
        cls(**{field: value})


@pytest.mark.parametrize("cls", [ArmConfig, ServoConfig])
def test_shared_fields_are_normalised(cls):
    cfg = cls(physics_dt=0.002, control_period=0.01, setpoint=[0.3, 0.1, 0.4], force_bound=2)
    assert cfg.substeps == 5
    assert cfg.setpoint == (0.3, 0.1, 0.4) and isinstance(cfg.force_bound, float)
