"""The shipped UR5 scene (models/) is what build_scene generates, and has the stated properties."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "disable")

import mujoco
import numpy as np
import pytest

from robq_sim.plants import arm_model
from robq_sim.plants.arm_model import (
    HOME_QPOS,
    JOINT_NAMES,
    MESH_SUBDIR,
    SCENE_FILE,
    build_scene,
    robot_package_dir,
    scene_path,
    urdf_effort_limits,
)

REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / "models"


def _normalised_xml(path: Path) -> str:
    text = path.read_text()
    return text.replace(str(path.parent.resolve()), "<DIR>").replace(str(path.parent), "<DIR>")


def _mesh_hashes(model_dir: Path) -> dict[str, str]:
    return {
        f.name: hashlib.sha256(f.read_bytes()).hexdigest()
        for f in sorted((model_dir / MESH_SUBDIR).iterdir())
    }


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return build_scene(tmp_path_factory.mktemp("scene"))


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_path(str(SHIPPED / SCENE_FILE))


def test_shipped_models_match_a_fresh_build(built: Path) -> None:
    shipped = SHIPPED / SCENE_FILE
    assert shipped.is_file(), "run scripts/build_arm_model.py"
    assert _normalised_xml(shipped) == _normalised_xml(built)
    assert _mesh_hashes(SHIPPED) == _mesh_hashes(built.parent)


def test_xml_has_only_relative_paths() -> None:
    text = (SHIPPED / SCENE_FILE).read_text()
    assert "package://" not in text
    assert str(robot_package_dir()) not in text
    assert str(REPO) not in text
    assert 'meshdir="meshes"' in text
    # Only the collision STLs of the links, no visuals.
    names = sorted(p.name.split("-")[0] for p in (SHIPPED / MESH_SUBDIR).iterdir())
    assert names == sorted(
        ["base", "shoulder", "upperarm", "forearm", "wrist1", "wrist2", "wrist3"]
    )
    assert all(p.suffix == ".stl" for p in (SHIPPED / MESH_SUBDIR).iterdir())


def test_scene_compiles_with_stated_options(model: mujoco.MjModel) -> None:
    assert model.opt.timestep == pytest.approx(0.001)
    assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    np.testing.assert_allclose(model.opt.gravity, [0, 0, -9.81])
    assert model.nq == model.nv == model.nu == 6
    assert model.site("tcp").bodyid == model.body("tool0").id
    assert (model.dof_damping > 0).all()


def test_motor_ctrlranges_are_the_urdf_effort_limits(model: mujoco.MjModel) -> None:
    np.testing.assert_array_equal(model.actuator_ctrlrange[:, 1], [150, 150, 150, 28, 28, 28])
    np.testing.assert_array_equal(model.actuator_ctrlrange[:, 0], [-150, -150, -150, -28, -28, -28])
    assert (model.actuator_ctrllimited == 1).all()
    for i, name in enumerate(JOINT_NAMES):
        assert model.actuator_trnid[i, 0] == model.joint(name).id
    efforts = urdf_effort_limits((robot_package_dir() / "urdf" / "ur5_robot.urdf").read_text())
    assert [efforts[n] for n in JOINT_NAMES] == [150, 150, 150, 28, 28, 28]


def test_tracker_body_is_visual_only_and_about_1p5_m_from_tool(model: mujoco.MjModel) -> None:
    d = mujoco.MjData(model)
    d.qpos[:] = HOME_QPOS
    mujoco.mj_forward(model, d)
    tracker = model.body("laser_tracker").id
    dist = float(np.linalg.norm(d.xpos[tracker] - d.site_xpos[model.site("tcp").id]))
    assert 1.45 < dist < 1.55
    geoms = [g for g in range(model.ngeom) if model.geom_bodyid[g] == tracker]
    assert geoms
    assert all(model.geom_contype[g] == 0 for g in geoms)
    assert all(model.geom_conaffinity[g] == 0 for g in geoms)
    assert d.ncon == 0  # no contact at the home pose


def test_dm_control_parses_the_saved_mjcf() -> None:
    from dm_control import mjcf

    root = mjcf.from_path(str(SHIPPED / SCENE_FILE))
    assert root.find("site", "tcp") is not None
    assert root.find("body", "tool0") is not None


def test_scene_path_prefers_env_then_shipped(
    built: Path, monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.setenv("ROBQ_SIM_MODELS", str(built.parent))
    assert scene_path() == built
    monkeypatch.setenv("ROBQ_SIM_MODELS", str(tmp_path / "missing"))
    assert scene_path() == SHIPPED / SCENE_FILE
    monkeypatch.delenv("ROBQ_SIM_MODELS")
    assert scene_path() == SHIPPED / SCENE_FILE


def test_scene_path_builds_into_cache_when_nothing_is_shipped(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.delenv("ROBQ_SIM_MODELS", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    fake_file = tmp_path / "pkg" / "robq_sim" / "plants" / "arm_model.py"
    monkeypatch.setattr(arm_model, "__file__", str(fake_file))
    p = scene_path()
    assert p == tmp_path / "robq-sim" / "models" / SCENE_FILE
    assert p.is_file()
    mujoco.MjModel.from_xml_path(str(p))


def test_every_link_mesh_has_a_visible_visual_twin_without_contacts_or_mass(
    model: mujoco.MjModel,
) -> None:
    from robq_sim.plants.arm_model import COLLISION_GROUP, VISUAL_GROUP

    mesh_geoms = [g for g in range(model.ngeom) if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH]
    collision = [g for g in mesh_geoms if model.geom_group[g] == COLLISION_GROUP]
    visual = [g for g in mesh_geoms if model.geom_group[g] == VISUAL_GROUP]
    assert len(collision) == len(visual) == 7
    assert VISUAL_GROUP < 3 <= COLLISION_GROUP  # MuJoCo's viewers show groups 0-2 by default
    pairs = {model.geom_bodyid[g]: g for g in collision}
    for g in visual:
        twin = pairs[model.geom_bodyid[g]]
        assert model.geom_dataid[g] == model.geom_dataid[twin]  # the same mesh
        np.testing.assert_array_equal(model.geom_pos[g], model.geom_pos[twin])
        np.testing.assert_array_equal(model.geom_quat[g], model.geom_quat[twin])
        assert model.geom_contype[g] == 0 and model.geom_conaffinity[g] == 0
    assert model.nlight >= 1


def test_body_masses_are_the_urdf_inertials(model: mujoco.MjModel) -> None:
    """The geoms (collision or visual) add no mass: every link's mass is its URDF <inertial>."""
    import xml.etree.ElementTree as ET

    urdf = ET.fromstring((robot_package_dir() / "urdf" / "ur5_robot.urdf").read_text())
    masses = {
        link.attrib["name"]: float(link.find("inertial/mass").attrib["value"])  # type: ignore[union-attr]
        for link in urdf.iter("link")
        if link.find("inertial/mass") is not None
    }
    for name, mass in masses.items():
        if name == "world":
            continue
        assert model.body(name).mass[0] == pytest.approx(mass, rel=1e-9), name
