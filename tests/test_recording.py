"""Rerun recordings built post hoc from a run: entity tree, archetypes, row counts, size."""

from __future__ import annotations

import json
import re
from collections import defaultdict
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from rerun.chunk import RrdReader

from robq_sim.errors import InputError
from robq_sim.recording import RECORDING_FILE, record_run, view_run
from robq_sim.runner import run

ARM_STEPS = 30
#: Bodies of the UR5 scene that move with the joints (one Transform3D row per step each).
MOVING_BODIES = ("shoulder_link", "upper_arm_link", "forearm_link", "wrist_1_link",
                 "wrist_2_link", "wrist_3_link", "ee_link", "tool0")
_LINE = re.compile(r"^(\S+)\s+rows=(\d+)\s+static=(True|False)\s+timelines=\[(.*?)\]\s+cols=\[(.*)\]$")


def _contents(path: Path) -> dict[tuple[str, bool], dict[str, int]]:
    """{(entity, static): {archetype: rows}} from the file's chunk manifest."""
    out: dict[tuple[str, bool], dict[str, int]] = defaultdict(lambda: defaultdict(int))
    for line in RrdReader(path).store().summary().splitlines():
        m = _LINE.match(line.strip())
        assert m, line
        ent, rows, static, _, cols = m.groups()
        archetypes = {c.strip().strip("'").split(":")[0] for c in cols.split(",") if ":" in c}
        for a in archetypes:
            out[(ent, static == "True")][a] += int(rows)
    return out


@pytest.fixture(scope="module")
def arm_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("arm")
    run("arm", seed=3, steps=ARM_STEPS, backend="cvxpy", out=d, figures=False, progress=False)
    return d


@pytest.fixture(scope="module")
def ex1_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("ex1")
    run("paper-example1", seed=7, backend="cvxpy", out=d, figures=False, progress=False)
    return d


def test_arm_recording_entities_and_rows(arm_run: Path, tmp_path: Path) -> None:
    table = pq.read_table(arm_run / "trajectory.parquet")
    summary = json.loads((arm_run / "summary.json").read_text())
    out = record_run(table, summary, path=tmp_path / "arm.rrd")
    assert out == tmp_path / "arm.rrd" and out.stat().st_size > 0
    c = _contents(out)
    steps = ARM_STEPS + 1  # rows k = 0..N
    # geometry once (static): a Mesh3D per link, the tracker and floor as primitives
    meshes = [e for (e, s), a in c.items() if s and "Mesh3D" in a]
    assert len(meshes) == 7 and all(e.startswith("/world/robot/") for e in meshes)
    assert all(c[(e, True)]["Mesh3D"] == 1 for e in meshes)
    assert "Ellipsoids3D" in c[("/world/tracker/tracker_head", True)]
    assert "Transform3D" in c[("/world/tracker", True)]
    assert "Boxes3D" in c[("/world/floor", True)]
    # body transforms: one row per step per moving body, none static for them
    for b in MOVING_BODIES:
        assert c[(f"/world/robot/{b}", False)]["Transform3D"] == steps, b
    assert c[("/world/robot/base_link", True)]["Transform3D"] == 1
    # tool points and trails; no reading at k = 0
    for key, n in (("true", steps), ("estimate", steps), ("measured", steps - 1)):
        assert c[(f"/world/tool/{key}", False)]["Points3D"] == n
        assert c[(f"/world/tool/{key}/trail", False)]["LineStrips3D"] == n
    assert c[("/world/tool/feasible_set", False)]["Ellipsoids3D"] == steps
    assert c[("/world/tool/feasible_set_scale", True)]["Scalars"] == 1
    # phase planes and signals per axis
    for ax in "XYZ":
        for ent, arch in (("feasible_set", "LineStrips2D"), ("true", "Points2D"),
                          ("estimate", "Points2D")):
            assert c[(f"/axes/{ax}/phase/{ent}", False)][arch] == steps
        s = f"/signals/{ax}"
        for name in ("u", "lambda", "cost_bound"):  # NaN at k = N is left out
            assert c[(f"{s}/{name}", False)]["Scalars"] == steps - 1
            assert "SeriesLines" in c[(f"{s}/{name}", True)]
        for q in ("position", "velocity"):
            for suffix in ("", "_bound_plus", "_bound_minus"):
                assert c[(f"{s}/error_{q}{suffix}", False)]["Scalars"] == steps
        for suffix in ("", "_bound_plus", "_bound_minus"):
            assert c[(f"{s}/tracker_error{suffix}", False)]["Scalars"] == steps - 1
    assert "TextDocument" in c[("/info", True)]
    assert RrdReader(out).blueprints(), "default blueprint missing"


def test_arm_recording_size_budget(arm_run: Path) -> None:
    """A 1000-step (10 s) arm recording stays under 50 MB.

    Everything per step is logged once per step (transforms, points, one ellipsoid, three
    64-point ellipses, scalars) except the trails, whose per-step strips grow up to
    DEFAULT_TRAIL_STEPS = 100 points and then stay that long. So the file is static +
    per_step x steps with per_step bounded by the per-step cost of a run longer than the
    trail: we record this 30-step run twice, with trails of 1 and of 100 steps, and bound
    bytes per step by (size(trail 1) - static) / 30 + 3 trails x 100 points x 12 bytes
    (float32 xyz, uncompressed), then extrapolate: static + 1000 x per_step < 50 MB."""
    table = pq.read_table(arm_run / "trajectory.parquet")
    summary = json.loads((arm_run / "summary.json").read_text())
    d = arm_run / "size"
    short = record_run(table, summary, path=d / "t1.rrd", trail_steps=1)
    static = record_run(table.filter(table.column("k").to_numpy() == 0), summary,
                        path=d / "static.rrd", trail_steps=1)
    assert short is not None and static is not None
    s_static = static.stat().st_size
    per_step = (short.stat().st_size - s_static) / ARM_STEPS + 3 * 100 * 12
    estimate = s_static + 1000 * per_step
    assert estimate < 50e6, f"estimated 1000-step recording {estimate / 1e6:.1f} MB"


def test_linear_recording(ex1_run: Path) -> None:
    out = view_run(ex1_run)
    assert out == ex1_run / RECORDING_FILE and out.is_file()
    c = _contents(out)
    steps = 31  # paper-example1: N = 30
    assert not any(e.startswith("/world/robot") for e, _ in c)
    assert c[("/axes/x/phase/feasible_set", False)]["LineStrips2D"] == steps
    assert c[("/axes/x/phase/true", False)]["Points2D"] == steps
    assert c[("/signals/x/error_position", False)]["Scalars"] == steps
    assert c[("/signals/x/measurement_error", False)]["Scalars"] == steps - 1
    assert c[("/signals/x/u", False)]["Scalars"] == steps - 1


def test_errors(tmp_path: Path, ex1_run: Path) -> None:
    with pytest.raises(InputError, match=r"trajectory\.parquet"):
        view_run(tmp_path)
    table = pq.read_table(ex1_run / "trajectory.parquet")
    summary = json.loads((ex1_run / "summary.json").read_text())
    with pytest.raises(InputError, match="sink"):
        record_run(table, summary)
    with pytest.raises(InputError, match="missing"):
        record_run(table.drop_columns(["P_0_0"]), summary, path=tmp_path / "x.rrd")
    with pytest.raises(InputError, match="qpos_0"):
        record_run(table, {**summary, "plant": "arm"}, path=tmp_path / "y.rrd")
