"""Rerun recordings, post hoc and live: entity tree, archetypes, row counts, size, what the
default blueprint frames, units and colours, and a live stream equal to the post-hoc one."""

from __future__ import annotations

import functools
import json
import math
import re
import subprocess
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from rerun.chunk import RrdReader

from robq_sim.errors import InputError
from robq_sim.runner import run
from robq_sim.viewer import RECORDING_FILE, record_run, view_run
from robq_sim.viewer.live import LiveRecorder

ARM_STEPS = 30
#: Bodies of the UR5 scene that move with the joints (one Transform3D row per step each).
MOVING_BODIES = ("shoulder_link", "upper_arm_link", "forearm_link", "wrist_1_link",
                 "wrist_2_link", "wrist_3_link", "ee_link", "tool0")
_LINE = re.compile(r"^(\S+)\s+rows=(\d+)\s+static=(True|False)\s+timelines=\[(.*?)\]\s+cols=\[(.*)\]$")


# --------------------------------------------------------------------------- readers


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


@functools.lru_cache(maxsize=16)
def _rows(path: Path, store: str = "recording") -> list[tuple[str, int | None, str, Any]]:
    """Every logged value: (entity, step or None when static, component, value), sorted."""
    reader = RrdReader(path)
    entries = reader.recordings() if store == "recording" else reader.blueprints()
    out = []
    for entry in entries:
        for chunk in reader.stream(store=entry).to_chunks():
            rb = chunk.to_record_batch()
            data = [f.name for f in rb.schema
                    if (f.metadata or {}).get(b"rerun:kind") == b"data"]
            steps = rb.column("step").to_pylist() if "step" in rb.schema.names else [None] * rb.num_rows
            for name in data:
                for i, v in enumerate(rb.column(name).to_pylist()):
                    if v is not None:
                        out.append((chunk.entity_path, steps[i], name, v))
    return sorted(out, key=lambda r: (r[0], -1 if r[1] is None else r[1], r[2], repr(r[3])))


def _by_entity(rows: list[tuple[str, int | None, str, Any]]) -> dict[str, dict[str, list[tuple[int | None, Any]]]]:
    out: dict[str, dict[str, list[tuple[int | None, Any]]]] = defaultdict(lambda: defaultdict(list))
    for ent, step, comp, v in rows:
        out[ent][comp].append((step, v))
    return out


def _views(path: Path) -> list[dict[str, Any]]:
    """The blueprint's views: class, name, origin, contents query, eye controls."""
    ents = _by_entity(_rows(path, "blueprint"))
    views = []
    for ent, comps in ents.items():
        if not ent.startswith("/view/") or ent.count("/") != 2:
            continue
        def one(comps: dict[str, Any], key: str, default: Any = None) -> Any:
            return comps[key][0][1][0] if key in comps else default

        view = {"class": one(comps, "ViewBlueprint:class_identifier"),
                "name": one(comps, "ViewBlueprint:display_name", ""),
                "origin": "/" + one(comps, "ViewBlueprint:space_origin").strip("/")}
        view["contents"] = ents.get(f"{ent}/ViewContents", {}).get("ViewContents:query", [(None, [])])[0][1]
        eye = ents.get(f"{ent}/EyeControls3D", {})
        view["eye"] = {k.split(":")[1]: np.asarray(v[0][1][0]) for k, v in eye.items()}
        view["legend_visible"] = one(ents.get(f"{ent}/PlotLegend", {}), "PlotLegend:visible")
        axis_y = ents.get(f"{ent}/ScalarAxis", {})
        view["y_range"] = next((v[0][1][0] for key, v in axis_y.items() if key.endswith(":range")), None)
        views.append(view)
    return views


def _scalars(ents: dict[str, Any], entity: str) -> tuple[list[int], np.ndarray]:
    pts = ents[entity]["Scalars:scalars"]
    return [s for s, _ in pts], np.array([v[0] for _, v in pts])


# --------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def arm_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("arm")
    run("arm", seed=3, steps=ARM_STEPS, out=d, figures=False, progress=False)
    return d


@pytest.fixture(scope="module")
def arm_rrd(arm_run: Path) -> Path:
    return view_run(arm_run)


@pytest.fixture(scope="module")
def arm_table(arm_run: Path) -> tuple[pa.Table, dict[str, Any]]:
    return pq.read_table(arm_run / "trajectory.parquet"), json.loads((arm_run / "summary.json").read_text())


@pytest.fixture(scope="module")
def ex1_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("ex1")
    run("paper-example1", seed=7, out=d, figures=False, progress=False)
    return d


def _axis_col(table: pa.Table, axis: str, name: str) -> np.ndarray:
    sel = np.asarray(table.column("axis").to_pylist()) == axis
    k = table.column("k").to_numpy()[sel]
    return np.asarray(table.column(name).to_numpy(zero_copy_only=False), dtype=float)[sel][np.argsort(k)]


# --------------------------------------------------------------------------- post hoc


def test_arm_recording_entities_and_rows(arm_rrd: Path) -> None:
    c = _contents(arm_rrd)
    steps = ARM_STEPS + 1  # rows k = 0..N
    meshes = [e for (e, s), a in c.items() if s and "Mesh3D" in a]
    assert len(meshes) == 7 and all(e.startswith("/world/robot/") for e in meshes)
    assert all(c[(e, True)]["Mesh3D"] == 1 for e in meshes)
    assert "Ellipsoids3D" in c[("/world/tracker/tracker_head", True)]
    assert "Boxes3D" in c[("/world/floor", True)]
    for b in MOVING_BODIES:
        assert c[(f"/world/robot/{b}", False)]["Transform3D"] == steps, b
    assert c[("/world/robot/base_link", True)]["Transform3D"] == 1
    for key, n in (("true", steps), ("estimate", steps), ("measured", steps - 1)):
        assert c[(f"/world/tool/{key}", False)]["Points3D"] == n
        assert c[(f"/world/tool/{key}/trail", False)]["LineStrips3D"] == n
    assert c[("/world/tool/feasible_set", False)]["Boxes3D"] == steps
    assert c[("/world/tool/feasible_set_scale", True)]["Scalars"] == 1
    # the close-up frame and its content, per step
    assert c[("/world/tool/closeup", False)]["Transform3D"] == steps
    assert c[("/world/tool/closeup/feasible_set", False)]["Boxes3D"] == steps
    assert c[("/world/tool/closeup/true", False)]["Points3D"] == steps
    assert c[("/world/tool/closeup/measured", False)]["Points3D"] == steps - 1
    assert c[("/world/tool/closeup/tracker_bound", False)]["Boxes3D"] == steps - 1
    for ax in "XYZ":
        ph = f"/axes/{ax}/phase"
        for ent, arch in (("feasible_set", "LineStrips2D"), ("true", "Points2D"), ("scale", "Points2D")):
            assert c[(f"{ph}/{ent}", False)][arch] == steps
        assert "Points2D" in c[(f"{ph}/legend", True)]
        s = f"/signals/{ax}"
        for name in ("u", "lambda", "cost_bound"):  # NaN at k = N is left out
            assert c[(f"{s}/{name}", False)]["Scalars"] == steps - 1
            assert "SeriesLines" in c[(f"{s}/{name}", True)]
        for base in ("error_position_um", "error_velocity", "tracker_error_um"):
            for suffix in ("", "_bound_plus", "_bound_minus"):  # from k = 1: no prior row
                assert c[(f"{s}/{base}{suffix}", False)]["Scalars"] == steps - 1, base + suffix
    assert "TextDocument" in c[("/info", True)]


def test_arm_series_units_colours_and_values(arm_rrd: Path, arm_table: tuple[pa.Table, dict[str, Any]]) -> None:
    table, _ = arm_table
    ents = _by_entity(_rows(arm_rrd))

    def style(entity: str, comp: str) -> Any:
        return ents[entity][f"SeriesLines:{comp}"][0][1][0]

    for ax in "XYZ":
        s = f"/signals/{ax}"
        # lambda and the cost bound: own names, colours apart from each other and the axis colour
        assert "lambda" in style(f"{s}/lambda", "names") and "cost bound" in style(f"{s}/cost_bound", "names")
        colours = {style(f"{s}/lambda", "colors"), style(f"{s}/cost_bound", "colors"),
                   style(f"{s}/u", "colors")}
        assert len(colours) == 3
        # units in the legend names
        assert style(f"{s}/error_position_um", "names").endswith("(um)")
        assert style(f"{s}/error_velocity", "names").endswith("(mm/s)")
        assert style(f"{s}/tracker_error_um", "names").endswith("(um)")
        assert style(f"{s}/u", "names").endswith("(mm)")
        # the position error in um is x_0 - xhat_0 (mm) x 1000 from k = 1, inside +-sqrt(P_00)
        steps, err = _scalars(ents, f"{s}/error_position_um")
        _, bound = _scalars(ents, f"{s}/error_position_um_bound_plus")
        x0, xh0, P00 = (_axis_col(table, ax, c) for c in ("x_0", "xhat_0", "P_0_0"))
        assert steps == list(range(1, ARM_STEPS + 1))
        np.testing.assert_allclose(err, (x0 - xh0)[1:] * 1000.0, rtol=1e-12)
        np.testing.assert_allclose(bound, np.sqrt(P00[1:]) * 1000.0, rtol=1e-12)
        # the bound is tens of um, so a plot of this series is not set by the 10 mm prior
        assert np.all(np.abs(err) <= bound) and float(np.max(bound)) < 100.0
        assert math.sqrt(P00[0]) * 1000.0 > 100 * float(np.max(bound))


def test_arm_phase_plane_is_normalised(arm_rrd: Path, arm_table: tuple[pa.Table, dict[str, Any]]) -> None:
    table, _ = arm_table
    ents = _by_entity(_rows(arm_rrd))
    for ax in "XYZ":
        ph = f"/axes/{ax}/phase"
        pts = ents[f"{ph}/true"]["Points2D:positions"]
        z = np.array([v[0] for _, v in pts])
        x, xh = (np.stack([_axis_col(table, ax, f"{c}_{i}") for i in range(2)], axis=1) for c in ("x", "xhat"))
        sig = np.sqrt(np.stack([_axis_col(table, ax, f"P_{i}_{i}") for i in range(2)], axis=1))
        np.testing.assert_allclose(z, (x - xh) / sig, rtol=1e-5, atol=1e-6)  # float32 positions
        assert np.all(np.abs(z) <= 1.0 + 1e-6)  # contained: inside the unit box
        # the set's boundary touches the unit box and stays in it
        strips = np.array([v[0] for _, v in ents[f"{ph}/feasible_set"]["LineStrips2D:strips"]])
        assert np.allclose(np.max(np.abs(strips), axis=1), 1.0, atol=1e-2)
        # labels: what 1 stands for, with units, at every step; a legend for the dots
        labels = ents[f"{ph}/scale"]["Points2D:labels"]
        assert len(labels) == ARM_STEPS + 1
        assert all("um" in lab[0] and "mm/s" in lab[1] for _, lab in labels)
        assert ents[f"{ph}/legend"]["Points2D:labels"][0][1] == ["true x", "estimate, set E"]
        # vertical axis up, not shrunk
        assert ents[ph]["Transform3D:scale"][0][1] == [[1.0, -1.0, 1.0]]


def test_arm_blueprint_frames_the_tool(arm_rrd: Path, arm_table: tuple[pa.Table, dict[str, Any]]) -> None:
    _, summary = arm_table
    setpoint = np.asarray(summary["arm"]["setpoint_m"])
    tracker = np.asarray(summary["arm"]["tracker_position_m"])
    views = _views(arm_rrd)
    main = [v for v in views if v["class"] == "3D" and v["origin"] == "/world"]
    follow = [v for v in views if v["class"] == "3D" and v["origin"] == "/world/tool/closeup"]
    assert len(main) == 1 and len(follow) == 1
    eye, target = main[0]["eye"]["position"], main[0]["eye"]["look_target"]
    # the robot and the tool: the camera 0.8-2 m from the tool, the tool, the robot's base
    # and its shoulder height all within 25 degrees of the line of sight (the viewer's field
    # of view is wider), the tracker to the side the camera turns to (+x here)
    assert 0.8 < np.linalg.norm(eye - setpoint) < 2.0
    sight = (target - eye) / np.linalg.norm(target - eye)
    for p in (setpoint, np.zeros(3), np.array([0.0, 0.0, 0.4])):
        to = (p - eye) / np.linalg.norm(p - eye)
        assert float(sight @ to) > math.cos(math.radians(25)), p
    assert eye[0] > target[0] and tracker[0] > target[0]
    assert "- /world/tool/closeup/**" in main[0]["contents"]
    # the follow view: the close-up frame only (no robot), camera some 100 um away
    assert follow[0]["contents"] == ["$origin/**"]
    assert 50 < np.linalg.norm(follow[0]["eye"]["position"]) < 300
    assert np.allclose(follow[0]["eye"]["look_target"], 0.0)
    # short titles for the phase planes, no legend over the time series
    phases = [v for v in views if v["class"] == "2D"]
    assert sorted(v["name"] for v in phases) == ["X phase", "Y phase", "Z phase"]
    series = [v for v in views if v["class"] == "TimeSeries"]
    assert len(series) == 3 * 6 and all(v["legend_visible"] is False for v in series)
    assert any("um" in v["name"] for v in series)


def test_plot_ranges_leave_out_the_start(path_run: tuple[Path, pa.Table]) -> None:
    """The time series' y ranges are fitted to the steps from range_start(steps) on: lambda's
    start spike is off the top, every later value inside; lambda and the bound are apart."""
    from robq_sim.viewer.series import range_start

    rrd, table = path_run
    views = {v["name"]: v for v in _views(rrd) if v["class"] == "TimeSeries"}
    k0 = range_start(PATH_STEPS)
    for ax in "XYZ":
        lam = _axis_col(table, ax, "lambda")
        later = lam[k0:][np.isfinite(lam[k0:])]
        lo, hi = views[f"{ax}: lambda (SDP multiplier)"]["y_range"]
        assert lo <= later.min() and hi >= later.max()
        assert hi - lo < 1.2 * (later.max() - later.min()) + 1e-12  # padded 6% a side
        bound_view = views[f"{ax}: cost bound (one-step, worst case)"]
        assert bound_view["contents"] == [f"signals/{ax}/cost_bound"]
        for name, v in views.items():
            if name.startswith(f"{ax}:"):
                assert v["y_range"] is not None and v["y_range"][0] < v["y_range"][1], name
    # the start is left out where it matters: X's lambda at k = 0..k0 leaves the range
    lam_x = _axis_col(table, "X", "lambda")
    assert float(np.nanmax(lam_x[:k0])) > views["X: lambda (SDP multiplier)"]["y_range"][1]


def test_closeup_follows_the_estimate(arm_rrd: Path, arm_table: tuple[pa.Table, dict[str, Any]]) -> None:
    table, summary = arm_table
    ents = _by_entity(_rows(arm_rrd))
    tr = np.array([v[0] for _, v in ents["/world/tool/closeup"]["Transform3D:translation"]])
    scale = np.array([v[0] for _, v in ents["/world/tool/closeup"]["Transform3D:scale"]])
    sp = np.stack([_axis_col(table, "X", f"setpoint_{i}") for i in range(3)], axis=1)
    xh = np.stack([_axis_col(table, a, "xhat_0") for a in "XYZ"], axis=1)
    np.testing.assert_allclose(tr, sp + xh * 1e-3, atol=1e-7)  # float32 of ~0.5 m
    assert np.all(scale == np.float32(1e-6))
    half = np.array([v[0] for _, v in ents["/world/tool/closeup/feasible_set"]["Boxes3D:half_sizes"]])
    P00 = np.stack([_axis_col(table, a, "P_0_0") for a in "XYZ"], axis=1)
    np.testing.assert_allclose(half, np.sqrt(P00) * 1000.0, rtol=1e-6)
    floor = ents["/world/floor"]["Boxes3D:half_sizes"][0][1][0]
    assert max(floor[:2]) <= 0.5  # a small patch, not the scene's 2 m plane


#: Steps of the path run: from about step 30 on, the moving reference of arm-servo-line is
#: more than 1 mm from the path's start, so markers drawn at the start are caught.
PATH_STEPS = 60


@pytest.fixture(scope="module")
def path_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, pa.Table]:
    d = tmp_path_factory.mktemp("line")
    run("arm-servo-line", seed=3, steps=PATH_STEPS, out=d, figures=False, progress=False)
    return view_run(d), pq.read_table(d / "trajectory.parquet")


def _per_step_points(ents: dict[str, Any], entity: str, comp: str) -> dict[int, np.ndarray]:
    """{step: the entity's positions (M, 3)} of a per-step component."""
    return {int(step): np.asarray(v, dtype=float).reshape(-1, 3)
            for step, v in ents[entity][comp] if step is not None}


def test_path_markers_follow_the_tool(path_run: tuple[Path, pa.Table]) -> None:
    """On a path the true / estimate / measured markers, their trails' heads, the beam's
    end and the magnified set's centre are within 1 mm of the tool (tool_pos_*) at every
    step. The tolerance: after the prior the estimate is tens of um from the tool and the
    reading within r (~20 um); the k = 0 prior's centre is the one wider miss (< 0.5 mm on
    this scenario). The true marker is the tool itself, to float32 (~0.1 um at 0.5 m)."""
    rrd, table = path_run
    ents = _by_entity(_rows(rrd))
    tool = np.stack([_axis_col(table, "X", f"tool_pos_{i}") for i in range(3)], axis=1)
    start = np.stack([_axis_col(table, "X", f"setpoint_{i}") for i in range(3)], axis=1)
    # the path moves: the check below would not pass with the markers at the path's start
    assert float(np.max(np.linalg.norm(tool - start, axis=1))) > 0.01
    checks = {"/world/tool/true": "Points3D:positions", "/world/tool/estimate": "Points3D:positions",
              "/world/tool/measured": "Points3D:positions",
              "/world/tool/feasible_set": "Boxes3D:centers"}
    for ent, comp in checks.items():
        pts = _per_step_points(ents, ent, comp)
        assert len(pts) >= PATH_STEPS, ent  # every step (measured from k = 1)
        for step, p in pts.items():
            miss = float(np.max(np.linalg.norm(p - tool[step], axis=1)))
            assert miss < 1e-3, f"{ent} at step {step}: {miss * 1e3:.2f} mm from the tool"
    for step, p in _per_step_points(ents, "/world/tool/true", "Points3D:positions").items():
        assert float(np.max(np.abs(p - tool[step]))) < 1e-6, step
    for ent in ("/world/tool/true/trail", "/world/tool/estimate/trail",
                "/world/tool/measured/trail", "/world/tool/tracker_beam"):
        for step, strip in _per_step_points(ents, ent, "LineStrips3D:strips").items():
            miss = float(np.linalg.norm(strip[-1] - tool[step]))  # the strip's head
            assert miss < 1e-3, f"{ent} at step {step}: {miss * 1e3:.2f} mm from the tool"


def test_arm_recording_size_budget(arm_table: tuple[pa.Table, dict[str, Any]], tmp_path: Path) -> None:
    """A 1000-step (10 s) arm recording stays under 50 MB.

    Everything per step is logged once per step except the trails, whose strips grow up to
    DEFAULT_TRAIL_STEPS = 100 points and then stay that long. So the file is static +
    per_step x steps with per_step bounded by the per-step cost of this run with trails of
    1 step plus 3 trails x 100 points x 12 bytes (float32 xyz, uncompressed)."""
    table, summary = arm_table
    short = record_run(table, summary, path=tmp_path / "t1.rrd", trail_steps=1)
    static = record_run(table.filter(pa.compute.less_equal(table.column("k"), 1)), summary,
                        path=tmp_path / "static.rrd", trail_steps=1)
    assert short is not None and static is not None
    per_step = (short.stat().st_size - static.stat().st_size) / (ARM_STEPS - 1) + 3 * 100 * 12
    estimate = static.stat().st_size + 1000 * per_step
    assert estimate < 50e6, f"estimated 1000-step recording {estimate / 1e6:.1f} MB"


def test_linear_recording(ex1_run: Path) -> None:
    out = view_run(ex1_run)
    assert out == ex1_run / RECORDING_FILE and out.is_file()
    c = _contents(out)
    steps = 31  # paper-example1: N = 30
    assert not any(e.startswith("/world") for e, _ in c)
    assert c[("/axes/x/phase/feasible_set", False)]["LineStrips2D"] == steps
    assert c[("/axes/x/phase/true", False)]["Points2D"] == steps
    assert c[("/signals/x/error_position", False)]["Scalars"] == steps - 1
    assert c[("/signals/x/measurement_error", False)]["Scalars"] == steps - 1
    assert c[("/signals/x/u", False)]["Scalars"] == steps - 1
    assert not any(v["class"] == "3D" for v in _views(out))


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
    with pytest.raises(InputError, match="trail_steps"):
        record_run(table, summary, path=tmp_path / "z.rrd", trail_steps=0)
    with pytest.raises(InputError, match="flush_s"):
        LiveRecorder(path=tmp_path / "w.rrd", flush_s=-1.0)


# --------------------------------------------------------------------------- live


def _data_rows(path: Path) -> list[tuple[str, int | None, str, Any]]:
    return [r for r in _rows(path) if r[0] != "/__properties"]


@pytest.mark.parametrize("flush_s", [0.0, 1e9])
def test_live_stream_equals_post_hoc(tmp_path: Path, flush_s: float) -> None:
    """A LiveRecorder attached to an arm run receives every step once, in order, and what it
    streams (one batch per step with flush_s = 0; one batch at the end with 1e9) is, value
    for value, the post-hoc recording of the saved table."""
    steps = 12
    live = LiveRecorder(path=tmp_path / "live.rrd", flush_s=flush_s)
    res = run("arm", seed=5, steps=steps, out=tmp_path / "run", figures=False, progress=False,
              recorders=[live])
    assert live.steps_seen == list(range(steps + 1)) and live.closed
    post = record_run(res.table, res.summary, path=tmp_path / "post.rrd")
    assert post is not None
    a, b = _data_rows(tmp_path / "live.rrd"), _data_rows(post)
    assert len(a) == len(b) and a == b
    # the comparison sees a difference: a post-hoc recording with shorter trails differs
    other = record_run(res.table, res.summary, path=tmp_path / "other.rrd", trail_steps=5)
    assert other is not None and _data_rows(other) != b


def test_live_stream_keeps_a_failed_run(tmp_path: Path) -> None:
    """A run stopped mid-way (an interruption, as Ctrl-C) keeps what it had in the live
    recording: the recorder is closed and the steps up to the stop are in the file."""
    from robq_sim.output.recorders import Recorder, StepRecord

    class Stop(BaseException):
        pass

    class StopAt4(Recorder):
        def on_step(self, record: StepRecord) -> None:
            if record.k == 4:
                raise Stop

    live = LiveRecorder(path=tmp_path / "live.rrd", flush_s=1e9)  # everything sent at close
    with pytest.raises(Stop):
        run("paper-example1", seed=1, out=None, figures=False, progress=False,
            recorders=[live, StopAt4()])
    assert live.closed and live.steps_seen == [0, 1, 2, 3, 4]
    steps, _ = _scalars(_by_entity(_rows(tmp_path / "live.rrd")), "/signals/x/u")
    assert steps == [0, 1, 2, 3, 4]


def test_run_without_rerun_never_imports_it(tmp_path: Path) -> None:
    code = ("import sys\n"
            "from robq_sim.cli import main\n"
            f"rc = main(['run', 'paper-example1', '--steps', '3', '--out', {str(tmp_path / 'r')!r},"
            " '--no-figures'])\n"
            "assert rc == 0, rc\n"
            "bad = sorted(m for m in sys.modules if m == 'rerun' or m.startswith('rerun.')"
            " or m.startswith('robq_sim.viewer'))\n"
            "print('IMPORTED', bad)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=Path(__file__).resolve().parents[1])
    assert "IMPORTED []" in out.stdout, out.stdout + out.stderr


# --------------------------------------------------------------------------- command line


def test_cli_run_names_the_recording(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from robq_sim.cli import main

    rrd = tmp_path / "ex1.rrd"
    assert main(["run", "paper-example1", "--steps", "4", "--out", str(tmp_path / "r"),
                 "--no-figures", "--rerun", str(rrd)]) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert last.startswith("wrote ") and f"recording {rrd}" in last and rrd.stat().st_size > 0


@pytest.mark.slow
def test_cli_live_viewer_absent_keeps_the_files(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """--rerun-connect to an address nobody listens on: the run's files and the .rrd are
    written, the summary line is printed, then a named error and exit code 2 (about 13 s:
    the SDK's gRPC connection timeouts)."""
    import socket

    from robq_sim.cli import main

    with socket.socket() as s:  # a port that was free a moment ago, and nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out, rrd = tmp_path / "r", tmp_path / "ex1.rrd"
    assert main(["run", "paper-example1", "--steps", "4", "--out", str(out), "--no-figures",
                 "--rerun", str(rrd), "--rerun-connect", f"127.0.0.1:{port}"]) == 2
    cap = capsys.readouterr()
    assert f"Rerun viewer at 127.0.0.1:{port}: expected a viewer listening" in cap.err
    assert str(rrd) in cap.out.strip().splitlines()[-1] and rrd.stat().st_size > 0
    assert (out / "trajectory.parquet").is_file()


def test_tick_range_shows_three_decade_ticks_at_any_scale() -> None:
    """The widened range holds the input and at least three multiples of its decade step
    (or half step), at 1e-8 and 1e8 scalings too; a range that has them is kept."""
    from robq_sim.viewer.blueprint import tick_range

    rng = np.random.default_rng(4)
    for scale in (1e-8, 1.0, 1e8):
        for _ in range(200):
            a, b = sorted(rng.normal(0, 50, 2) * scale)
            lo, hi = tick_range(a, b)
            assert lo <= a and hi >= b
            step = 10.0 ** math.floor(math.log10(b - a))
            counts = [math.floor(hi / s + 1e-9) - math.ceil(lo / s - 1e-9) + 1 for s in (step, step / 2)]
            assert max(counts) >= 3, (a, b, lo, hi)
    assert tick_range(-32.0, 32.0) == (-32.0, 32.0)  # 7 ticks of 10 inside: unchanged
    assert tick_range(-62.0, 62.0) == (-100.0, 100.0)  # only 0 inside before


# --------------------------------------------------------------------------- the run's robot


@pytest.mark.parametrize(("scenario", "robot"), [("arm-servo-z1", "z1"), ("arm-servo-panda", "panda")])
def test_a_non_ur5_arm_is_drawn_as_itself(tmp_path: Path, scenario: str, robot: str) -> None:
    """The scene draws the run's robot: its bodies under world/robot/, each posed at the
    registry robot's forward kinematics of the table's joint angles (not the UR5's)."""
    import mujoco

    from robq_sim.robots import get_robot

    d = tmp_path / scenario
    run(scenario, seed=3, steps=5, out=d, figures=False, progress=False)
    model = get_robot(robot).model()  # kinematics only: the inertia source does not matter
    ents = _by_entity(_rows(view_run(d, tmp_path / f"{scenario}.rrd")))
    drawn = {e.removeprefix("/world/robot/").split("/")[0] for e in ents if e.startswith("/world/robot/")}
    bodies = {model.body(b).name for b in range(1, model.nbody)}
    assert drawn and drawn <= bodies and not drawn & set(MOVING_BODIES) - bodies
    table = pq.read_table(d / "trajectory.parquet")
    qcols = sorted((c for c in table.column_names if c.startswith("qpos_")), key=lambda c: int(c[5:]))
    data = mujoco.MjData(model)
    moving = [b for b in drawn if any(s is not None for s, _ in ents[f"/world/robot/{b}"].get(
        "Transform3D:translation", []))]
    assert moving
    k_last = max(s for s, _ in ents[f"/world/robot/{moving[0]}"]["Transform3D:translation"] if s is not None)
    row = table.filter(pa.compute.equal(table.column("k"), k_last)).slice(0, 1)
    data.qpos[:] = [row.column(c)[0].as_py() for c in qcols]
    mujoco.mj_kinematics(model, data)
    for b in moving:
        logged = dict(ents[f"/world/robot/{b}"]["Transform3D:translation"])[k_last][0]
        # float32 in the recording: 1e-6 m is ~100 float32 ulps at 1 m, far below any body's offset
        np.testing.assert_allclose(logged, data.xpos[model.body(b).id], atol=1e-6)


def test_an_unknown_robot_in_a_summary_is_one_line() -> None:
    from robq_sim.viewer.arm import robot_model

    with pytest.raises(InputError, match=r"arm summary: expected a registered robot .* found robot 'nao'"):
        robot_model({"arm": {"config": {"robot": "nao"}}, "scenario_source": "builtin:x"})
