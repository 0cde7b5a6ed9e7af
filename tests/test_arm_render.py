"""A default offscreen render of the shipped scene shows the robot, not only the floor.

The test suite runs with MUJOCO_GL=disable, and mujoco picks its GL backend when it is first
imported, so each render runs in a subprocess (scripts/render_arm_model.py) that sets its own
MUJOCO_GL: egl first, then osmesa; the test is skipped, with both errors, where neither works.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "scripts" / "render_arm_model.py"
SCENE = REPO / "models" / "ur5_scene.xml"
# The UR5 at home pose fills ~4% of the 480x360 overview frame (7393 pixels when written);
# a quarter of that leaves room for other GL drivers' rasterisation, while a robot that is
# hidden, or drawn by only a link or two, stays below it.
MIN_ROBOT_FRACTION = 0.01


def _render(model: Path, backend: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(REPO), "MUJOCO_GL": backend}
    return subprocess.run(
        [sys.executable, str(SCRIPT), "--gl", backend, "--model", str(model), "--json"],
        capture_output=True, text=True, env=env, timeout=300, check=False,
    )


@pytest.fixture(scope="module")
def backend() -> str:
    errors = []
    for name in ("egl", "osmesa"):
        proc = _render(SCENE, name)
        if proc.returncode == 0:
            return name
        last = (proc.stderr.strip().splitlines() or ["(no output)"])[-1]
        errors.append(f"{name}: {last}")
    pytest.skip("no offscreen OpenGL backend: " + "; ".join(errors))


def _robot_fraction(model: Path, backend: str) -> float:
    proc = _render(model, backend)
    assert proc.returncode == 0, proc.stderr
    return float(json.loads(proc.stdout)["robot_fraction"])


def test_default_render_shows_robot_pixels(backend: str) -> None:
    assert _robot_fraction(SCENE, backend) > MIN_ROBOT_FRACTION


def test_robot_only_in_the_hidden_collision_group_is_not_seen(backend: str, tmp_path: Path) -> None:
    """Tamper: the visual geoms moved to group 3 (the shipped model before it had visuals)."""
    text = SCENE.read_text()
    tampered = text.replace('group="2" material="robot"', 'group="3" material="robot"')
    assert tampered.count('group="3" material="robot"') == 7  # the seven link visuals
    (tmp_path / "meshes").symlink_to(SCENE.parent / "meshes")
    model = tmp_path / SCENE.name
    model.write_text(tampered)
    assert _robot_fraction(model, backend) < MIN_ROBOT_FRACTION / 10
