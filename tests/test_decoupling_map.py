"""The joint-servo decoupling map (``validate-decoupling --inner-loop joint-servo``).

The identification on a synthetic coupled linear plant with known off-diagonal terms is
tests/test_identify.py::test_coupled_fit_recovers_off_diagonal_terms (and its tamper
twin test_coupled_check_fails_on_the_decoupled_truth); the map calls the same fit_coupled.
The coupled loop through runner + verify is tests/test_coupled_loop.py.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from robq_sim.errors import ConfigError
from robq_sim.validation.map_report import _crossing, _verdict

AXES = ("X", "Y", "Z")


@pytest.fixture(scope="module")
def quick_map(tmp_path_factory):
    from robq_sim.validation import validate_decoupling

    out = tmp_path_factory.mktemp("map")
    doc = validate_decoupling(out, quick=True, inner_loop="joint-servo", workers=2)
    return out, doc


def _is_matrix(M, shape):
    return np.asarray(M, dtype=float).shape == shape and np.all(np.isfinite(np.asarray(M, dtype=float)))


def test_quick_map_schema(quick_map):
    out, doc = quick_map
    on_disk = json.loads((out / "decoupling.json").read_text())
    assert on_disk == doc
    assert (out / "report.md").is_file()
    for fig in ("workspace_map.png", "coupling_vs_sigma_min.png", "residual_vs_feed.png",
                "jo_decoupled_vs_coupled.png"):
        assert (out / fig).is_file() and fig in doc["meta"]["figures"]
    assert doc["inner_loop"] == "joint-servo"
    for n in AXES:  # today's top-level keys: the default pose
        assert isinstance(doc[n]["a"], float) and doc[n]["a"] > 0 and doc[n]["b"] > 0
        assert _is_matrix(doc[n]["W"], (2, 2))
    poses = doc["poses"]
    assert 1 <= len(poses) <= 8
    ok = [p for p in poses if p["status"] == "ok"]
    skipped = [p for p in poses if p["status"] != "ok"]
    assert ok and skipped and all(isinstance(p["reason"], str) and p["reason"] for p in skipped)
    for p in ok:
        assert _is_matrix(p["position_m"], (3,))
        assert p["sigma_min"] > 0 and p["manipulability"] > 0
        assert _is_matrix(p["cross_coupling_pct"], (3, 3)) and _is_matrix(p["cross_coupling_gain_pct"], (3, 3))
        assert np.allclose(np.diag(p["cross_coupling_pct"]), 100.0)
        for n in AXES:
            ax = p["axes"][n]
            assert set(ax) >= {"a", "b", "fit", "W", "paper_W_covers"}
            assert isinstance(ax["paper_W_covers"], bool)
            assert _is_matrix(ax["W"], (2, 2)) and np.all(np.linalg.eigvalsh(ax["W"]) > 0)
            assert 0.0 <= ax["fit"]["nrmse"] < 1.0
        assert _is_matrix(p["coupled"]["W"], (6, 6))
    assert {p["region"] for p in ok} == {"grid", "shoulder", "elbow", "wrist"}
    speeds = doc["speeds"]
    assert {s["path"] for s in speeds} == {"line", "circle"}
    assert max(s["feed_mm_s"] for s in speeds) >= 500 and min(s["feed_mm_s"] for s in speeds) <= 10
    for s in speeds:
        assert set(s["residual_max"]) == set(AXES)
        assert all(v is None or v >= 0 for v in s["residual_max"].values())
    assert doc["speed_limits"] and doc["payloads"]
    pl = doc["payloads"][0]
    assert pl["status"] == "ok" and pl["payload"]["mass_kg"] == 5.0 and len(pl["payload"]["inertia_kg_m2"]) == 3
    assert doc["closed_loop"]
    for c in doc["closed_loop"]:
        for design in ("decoupled", "coupled"):
            assert c[design]["status"] == "ok"
            assert isinstance(c[design]["J_o"], float) and c[design]["J_o"] > 0
        assert (c["path"] is None) == (c["feed_mm_s"] is None)
    on_paths = [c for c in doc["closed_loop"] if c["path"] is not None]
    assert {c["path"] for c in on_paths} == {"line", "circle"} and all(c["feed_mm_s"] > 0 for c in on_paths)
    assert {(r["path"], r["feed_mm_s"]) for r in doc["verdict"]["closed_loop_on_paths"]} == {
        (c["path"], c["feed_mm_s"]) for c in on_paths}
    v = doc["verdict"]
    assert set(v["regions"]) == {"grid", "shoulder", "elbow", "wrist"}
    assert all(r["verdict"] in ("holds", "does not hold") for r in v["regions"].values())
    assert "by construction" in v["inverse_dynamics"]


def test_quick_map_closed_loop_is_contained_out_of_sample(quick_map):
    """Containment of every out-of-sample closed-loop run, holding a pose or on a path at a
    feed rate: the identified W (fitted on the excitation records, at rest or along that
    path; no noise drawn) must hold on the runs of seeds 1001.. at the same pose and path,
    over the whole run (a run the filter stopped is not ok)."""
    _, doc = quick_map
    cases = doc["closed_loop"]
    assert {c["path"] for c in cases} == {None, "line", "circle"}  # holding and speed cases
    settings = doc["meta"]["settings"]
    for c in cases:
        assert c["seed"] >= 1000
        for design in ("decoupled", "coupled"):
            assert c[design]["status"] == "ok", (c["pose"], c["path"], design)
            assert c[design]["containment_rate"] == 1.0, (c["pose"], c["path"], c["feed_mm_s"], design)
            assert c[design]["steps"] >= settings["closed_loop_steps"]
        if c["path"] is not None:
            assert c["model"] == "identified along the path at the feed rate"
            assert all(v <= 1.0 for v in c["W_validation_max"].values())


def test_quick_map_identified_W_covers_held_out_residuals(quick_map):
    _, doc = quick_map
    for p in doc["poses"]:
        if p["status"] == "ok":
            for n in AXES:
                assert p["axes"][n]["W_validation_max"] <= 1.0, (p["name"], n)


def _tiny_plan():
    from robq_sim.identify.experiment import ExperimentSettings
    from robq_sim.validation.map_driver import MapPlan
    from robq_sim.validation.servo_map import MapSettings
    from robq_sim.validation.workspace import PoseSpec

    poses = (PoseSpec("home", "grid", (0.4869, 0.10915, 0.431859)),
             PoseSpec("inside-d4", "shoulder", (0.05, 0.0, 0.4)))
    s = MapSettings(experiment=ExperimentSettings(n_period=128, periods=1, joint_experiments=1),
                    feeds_mm_s=(10.0,), cruise_s=0.2,
                    closed_loop_steps=10)
    return MapPlan(poses, (), ("home",), ("line",), (), (1001,), s)


def test_map_resumes_without_recomputing(tmp_path):
    """Interrupted after its first stored task, the map resumes: the stored task is not run
    again (its row is unchanged), the others are."""
    from robq_sim.validation.map_driver import read_map, run_map

    plan = _tiny_plan()
    seen = []

    def stop(row):
        seen.append(row["key"])
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_map(plan, tmp_path, workers=1, on_result=stop)
    first = read_map(tmp_path)
    assert list(first) == seen and len(first) == 1
    res = run_map(plan, tmp_path, workers=1)
    assert res.skipped == 1 and res.executed == 2
    assert set(res.results) == {"pose|home|0kg", "pose|inside-d4|0kg", "speed|home|line|10"}
    assert res.results[seen[0]] == first[seen[0]]
    again = run_map(plan, tmp_path, workers=1)
    assert again.executed == 0 and again.skipped == 3
    reason = res.results["pose|inside-d4|0kg"]
    assert reason["status"] == "skipped" and "d4" in reason["result"]["reason"]


def test_crossing_interpolates_and_reports_bounds():
    feeds = [10.0, 100.0, 1000.0]
    assert _crossing(feeds, [0.1, 0.5, 5.0]) == pytest.approx(10 ** (2 + math.log10(2) / 1.0), rel=1e-12)
    assert _crossing(feeds, [2.0, 3.0, 4.0]) == "<10"
    assert _crossing(feeds, [0.1, 0.2, 0.3]) == ">1000"


def _pose(cpl: float, wval: float) -> dict:
    M = np.full((3, 3), cpl)
    np.fill_diagonal(M, 100.0)
    ax = {"W_validation_max": wval, "paper_W_covers": True}
    return {"name": "p", "region": "grid", "status": "ok", "cross_coupling_max_pct": cpl,
            "sigma_min": 0.1, "axes": {n: ax for n in AXES}}


def test_verdict_flips_on_each_criterion():
    assert _verdict([_pose(5.0, 0.9)], [], [], [])["regions"]["grid"]["verdict"] == "holds"
    assert _verdict([_pose(15.0, 0.9)], [], [], [])["regions"]["grid"]["verdict"] == "does not hold"
    assert _verdict([_pose(5.0, 1.2)], [], [], [])["regions"]["grid"]["verdict"] == "does not hold"
    case = {"region": "grid", "decoupled": {"containment_rate": 1.0}, "J_o_ratio_decoupled_to_coupled": 2.0}
    assert _verdict([_pose(5.0, 0.9)], [case], [], [])["regions"]["grid"]["verdict"] == "does not hold"
    case = {"region": "grid", "decoupled": {"containment_rate": 0.99}, "J_o_ratio_decoupled_to_coupled": 1.0}
    assert _verdict([_pose(5.0, 0.9)], [case], [], [])["regions"]["grid"]["verdict"] == "does not hold"


def test_payload_scene_adds_the_stated_mass_and_inertia():
    from robq_sim.validation.workspace import PAYLOADS, PoseSpec, pose_plant

    p5 = PAYLOADS["5kg"]
    plant, why = pose_plant(PoseSpec("home", "grid", (0.4869, 0.10915, 0.431859)), p5)
    assert why == ""
    bid = plant.model.body("tool0").id
    assert plant.model.body_mass[bid] == pytest.approx(5.0)
    np.testing.assert_allclose(sorted(plant.model.body_inertia[bid]), sorted(p5.inertia), rtol=1e-9)


def test_bad_inner_loop_is_a_named_error(tmp_path):
    from robq_sim.validation import validate_decoupling

    with pytest.raises(ConfigError, match="inner_loop: expected one of"):
        validate_decoupling(tmp_path, inner_loop="magic")


def test_map_runs_on_an_external_scheduler(tmp_path):
    """``scheduler=ADDRESS``: the same map on a cluster the caller started."""
    from distributed import LocalCluster

    from robq_sim.validation.map_driver import run_map

    plan = _tiny_plan()._replace(poses=_tiny_plan().poses[1:], speed_poses=())
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=":0") as cl:
        res = run_map(plan, tmp_path, scheduler=cl.scheduler_address)
    assert res.executed == 1 and res.results["pose|inside-d4|0kg"]["status"] == "skipped"


def test_path_case_the_robot_cannot_follow_is_skipped_with_its_reason(tmp_path):
    """A closed-loop path case whose line leaves the reachable workspace (from the elbow
    series' x = 0.78 m, 100 mm outwards) is skipped at its path identification with the
    reason, runs no closed loop, and is listed in the report's closed_loop_skipped."""
    from robq_sim.validation.map_driver import run_map
    from robq_sim.validation.map_report import assemble
    from robq_sim.validation.workspace import D4_M, PoseSpec

    plan = _tiny_plan()
    plan = plan._replace(poses=(PoseSpec("edge", "elbow", (0.78, D4_M, 0.431859)),), speed_poses=(),
                         closed_paths=(("edge", "line", 200.0),))
    res = run_map(plan, tmp_path, workers=1)
    assert res.results["pose|edge|0kg"]["status"] == "ok"
    row = res.results["pathid|edge|line|200"]
    assert row["status"] == "skipped" and "along the path" in row["result"]["reason"]
    assert not [k for k in res.results if k.startswith("closed|")]
    doc = assemble(res.results, plan, {})
    assert doc["closed_loop"] == []
    assert [(c["pose"], c["path"], c["feed_mm_s"]) for c in doc["closed_loop_skipped"]] == [("edge", "line", 200.0)]
