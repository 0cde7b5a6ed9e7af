"""The decoupling map's UR5 payload, mounted in memory on the flange body, equals the scene
compiled with the payload written into tool0's ``<inertial>``: every model array, and the
closed-loop states over 200 control steps bit for bit (so the in-memory mount changes no
number while writing nothing outside the output directory)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from robq_sim.decoupling import workspace as ws
from robq_sim.errors import RobqError
from robq_sim.plants.arm_model import scene_path


def _scene_with_payload(payload: ws.Payload, out: Path) -> Path:
    """The UR5 scene with the payload written into tool0's inertial (mesh paths absolute)."""
    base = scene_path()
    text = base.read_text().replace('meshdir="meshes"',
                                    f'meshdir="{(base.parent / "meshes").resolve()}"')
    old = '<inertial pos="0 0 0" mass="0" diaginertia="0 0 0" />'
    head, sep, tail = text.partition('<body name="tool0"')
    assert sep and old in tail
    ix, iy, iz = payload.inertia
    new = (f'<inertial pos="0 0 {payload.height_m / 2.0!r}" mass="{payload.mass_kg!r}" '
           f'diaginertia="{ix!r} {iy!r} {iz!r}" />')
    path = out / "scene_payload.xml"
    path.write_text(head + sep + tail.replace(old, new, 1))
    return path


def test_mounted_payload_equals_the_scene_with_it(tmp_path: Path) -> None:
    payload = ws.PAYLOADS["5kg"]
    spec = ws.workspace_poses(quick=True)[0]
    mounted, why = ws.pose_plant(spec, payload)
    assert mounted is not None, why
    q, _ = ws._reach(spec)
    cfg = ws._config(ws.DEFAULT_ARM, home_qpos=tuple(float(v) for v in q))
    from robq_sim.plants.servo import make_servo_plant

    written = make_servo_plant(cfg, scene=_scene_with_payload(payload, tmp_path))
    differ = [name for name in dir(written.model)
              if isinstance(a := getattr(written.model, name), np.ndarray)
              and not np.array_equal(a, getattr(mounted.model, name), equal_nan=True)]
    assert differ == []
    u = np.random.default_rng(0).uniform(-1.0, 1.0, (200, 3))  # mm commands
    xs = []
    for plant in (mounted, written):  # mounted: as pose_plant left it; written: as built
        states = []
        for uk in u:
            plant.step(uk)
            states.append(plant.axis_states().copy())
        xs.append(np.array(states))
    assert np.array_equal(xs[0], xs[1])


def test_mount_refuses_a_flange_that_already_has_mass() -> None:
    spec = ws.workspace_poses(quick=True)[0]
    plant, why = ws.pose_plant(spec, ws.PAYLOADS["5kg"])
    assert plant is not None, why
    with pytest.raises(RobqError, match="payload: expected the scene's flange body tool0 massless"):
        ws._mount_payload(plant, ws.PAYLOADS["5kg"])
