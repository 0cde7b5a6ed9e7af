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

from robq_sim.decoupling.map_report import _crossing, _verdict
from robq_sim.errors import ConfigError

AXES = ("X", "Y", "Z")


@pytest.fixture(scope="module")
def quick_map(tmp_path_factory):
    from robq_sim.decoupling import validate_decoupling

    out = tmp_path_factory.mktemp("map")
    doc = validate_decoupling(out, quick=True, inner_loop="joint-servo", workers=2)
    return out, doc


def _is_matrix(M, shape):
    return np.asarray(M, dtype=float).shape == shape and np.all(np.isfinite(np.asarray(M, dtype=float)))


def test_quick_map_schema(quick_map):
    """The quick atlas (UR5, every registered servo, two poses) writes today's keys and the
    atlas keys: per pose the coupling spectrum (F x 3 x 3 gain and phase) and at home the
    amplitude sweep; per closed-loop case every controller with J_o, rms_um, max_um,
    containment and ci95 per metric; transfer; sensitivity; atlas."""
    from robq_sim.decoupling.workspace import registered_servos

    out, doc = quick_map
    on_disk = json.loads((out / "decoupling.json").read_text())
    assert on_disk == doc
    assert doc["inner_loop"] == "joint-servo"
    for n in AXES:  # today's top-level keys: the default pose
        assert isinstance(doc[n]["a"], float) and doc[n]["a"] > 0 and doc[n]["b"] > 0
        assert _is_matrix(doc[n]["W"], (2, 2))
    for key in ("poses", "speeds", "speed_limits", "payloads", "closed_loop", "verdict", "meta",
                "transfer", "sensitivity", "atlas", "slices"):
        assert key in doc, key
    assert set(doc["slices"]) == {f"ur5/{s}" for s in registered_servos()}
    for label, sl in doc["slices"].items():
        ok = [p for p in sl["poses"] if p["status"] == "ok"]
        assert {p["name"] for p in ok} == {"home", "elbow-2"}, label
        for p in ok:
            assert _is_matrix(p["cross_coupling_pct"], (3, 3))
            sp = p["coupling_spectrum"]
            f = np.asarray(sp["freq_hz"])
            assert f[0] == pytest.approx(0.1) and f[-1] < 50.0 and np.all(np.diff(f) > 0)
            assert _is_matrix(sp["gain"], (f.size, 3, 3)) and _is_matrix(sp["phase_deg"], (f.size, 3, 3))
            assert np.all(np.abs(np.asarray(sp["phase_deg"])) <= 180.0)
            for n in AXES:
                ax = p["axes"][n]
                assert _is_matrix(ax["W_no_steps"], (2, 2))
                assert ax["margin_evidence"]["c"]["1.0"] > 0
                assert ax["margin_evidence"]["dimension"] == 2
            assert p["coupled"]["margin_evidence"]["dimension"] == 6
        home = next(p for p in ok if p["name"] == "home")
        sw = home["coupling_vs_amplitude"]
        assert sw["amplitude_mm"][0] == pytest.approx(0.1) and sw["amplitude_mm"][-1] == pytest.approx(2.0)
        assert len(sw["max_cross_pct_low_band"]) == len(sw["amplitude_mm"])
        (case,) = sl["closed_loop_cases"]
        assert len(case["seeds"]) >= 20
        ctrls = case["controllers"]
        assert set(ctrls) >= {"robust-decoupled", "robust-coupled", "hold", "pd", "ce", "lqg"}
        for name, c in ctrls.items():
            for m in ("J_o", "rms_um", "max_um", "containment", "ci95"):
                assert m in c, (name, m)
            assert c["J_o"]["task"] > 0 and c["J_o"]["paper"] > 0
            for m in ("J_o_task", "J_o_paper", "rms_um", "max_um", "containment_rate"):
                lo, hi = c["ci95"][m]["ci95"]
                assert lo <= hi
            lo, hi = c["ci95"]["rms_um"]["ci95"]
            assert lo <= c["rms_um"] <= hi
        assert ctrls["robust-decoupled"]["ci95"]["J_o_task"]["ratio"] == pytest.approx(1.0)
        assert [t["status"] for t in sl["transfer"]] == ["ok", "ok"]
    regions = {(r["robot"], r["servo"], r["region"]) for r in doc["atlas"]}
    assert regions == {("ur5", s, reg) for s in registered_servos()
                       for reg in ("grid", "shoulder", "elbow", "wrist")}
    assert all(r["verdict"] in ("holds", "does not hold", "not measured") for r in doc["atlas"])
    assert doc["sensitivity"] and all(set(s["verdict_by_factor"]) == {"0.5", "0.8", "1", "1.25", "2"}
                                      for s in doc["sensitivity"])


def test_quick_map_figures_read_back(quick_map):
    """Every figure decodes as a PNG of the size it was drawn at (> 300 x 200 px, at most
    the largest figure size x DPI), is listed in the JSON and is referenced from report.md;
    the atlas' figures are among them."""
    import matplotlib.image as mpimg

    out, doc = quick_map
    report = (out / "report.md").read_text()
    figs = doc["meta"]["figures"]
    for name in ("atlas_coupling_low_band.png", "atlas_coupling_full_band.png", "coupling_vs_amplitude.png",
                 "controllers_ci.png", "spectrum_ur5_joint-pd.png"):
        assert name in figs, name
    for name in figs:
        path = out / name
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
        img = mpimg.imread(path)
        h, w = img.shape[:2]
        assert 300 <= w <= 2000 and 200 <= h <= 2000, (name, w, h)
        assert f"]({name})" in report, name


def test_quick_map_closed_loop_is_contained_out_of_sample(quick_map):
    """Containment of every out-of-sample closed-loop run (seeds 1001.., no seed used by the
    identification, which draws no noise) of every controller: the set-membership filters
    with the identified W hold over the whole run."""
    _, doc = quick_map
    for sl in doc["slices"].values():
        for case in sl["closed_loop_cases"]:
            assert min(case["seeds"]) >= 1000
            for name, c in case["controllers"].items():
                assert c["errors"] == 0, name
                assert c["containment_min"] == 1.0, name
    for c in doc["closed_loop"]:
        for design in ("decoupled", "coupled"):
            assert c[design]["status"] == "ok"
            assert c[design]["containment_rate"] == 1.0


def test_quick_map_identified_W_covers_held_out_residuals(quick_map):
    _, doc = quick_map
    for p in doc["poses"]:
        if p["status"] == "ok":
            for n in AXES:
                assert p["axes"][n]["W_validation_max"] <= 1.0, (p["name"], n)


def _tiny_plan():
    from robq_sim.decoupling.map_driver import MapPlan
    from robq_sim.decoupling.servo_map import MapSettings
    from robq_sim.decoupling.workspace import PoseSpec
    from robq_sim.identify.experiment import ExperimentSettings

    poses = (PoseSpec("home", "grid", (0.4869, 0.10915, 0.431859)),
             PoseSpec("inside-d4", "shoulder", (0.05, 0.0, 0.4)))
    s = MapSettings(experiment=ExperimentSettings(n_period=128, periods=1, joint_experiments=1),
                    feeds_mm_s=(10.0,), cruise_s=0.2,
                    closed_loop_steps=10)
    return MapPlan(poses, (), ("home",), ("line",), (), (1001,), s)


def test_map_resumes_without_recomputing(tmp_path):
    """Interrupted after its first stored task, the map resumes: the stored task is not run
    again (its row is unchanged), the others are."""
    from robq_sim.decoupling.map_driver import read_map, run_map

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
    pre = "ur5/joint-pd|"
    assert set(res.results) == {pre + "pose|home|0kg", pre + "pose|inside-d4|0kg", pre + "speed|home|line|10"}
    assert res.results[seen[0]] == first[seen[0]]
    again = run_map(plan, tmp_path, workers=1)
    assert again.executed == 0 and again.skipped == 3
    reason = res.results[pre + "pose|inside-d4|0kg"]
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
    from robq_sim.decoupling.workspace import PAYLOADS, PoseSpec, pose_plant

    p5 = PAYLOADS["5kg"]
    plant, why = pose_plant(PoseSpec("home", "grid", (0.4869, 0.10915, 0.431859)), p5)
    assert why == ""
    bid = plant.model.body("tool0").id
    assert plant.model.body_mass[bid] == pytest.approx(5.0)
    np.testing.assert_allclose(sorted(plant.model.body_inertia[bid]), sorted(p5.inertia), rtol=1e-9)


def test_bad_inner_loop_is_a_named_error(tmp_path):
    from robq_sim.decoupling import validate_decoupling

    with pytest.raises(ConfigError, match="inner_loop: expected one of"):
        validate_decoupling(tmp_path, inner_loop="magic")


def test_map_runs_on_an_external_scheduler(tmp_path):
    """``scheduler=ADDRESS``: the same map on a cluster the caller started."""
    from distributed import LocalCluster

    from robq_sim.decoupling.map_driver import run_map

    plan = _tiny_plan()._replace(poses=_tiny_plan().poses[1:], speed_poses=())
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as cl:
        res = run_map(plan, tmp_path, scheduler=cl.scheduler_address)
    assert res.executed == 1 and res.results["ur5/joint-pd|pose|inside-d4|0kg"]["status"] == "skipped"


def test_path_case_the_robot_cannot_follow_is_skipped_with_its_reason(tmp_path):
    """A closed-loop path case whose line leaves the reachable workspace (from the elbow
    series' x = 0.78 m, 100 mm outwards) is skipped at its path identification with the
    reason, runs no closed loop, and is listed in the report's closed_loop_skipped."""
    from robq_sim.decoupling.map_driver import run_map, slice_results
    from robq_sim.decoupling.map_report import assemble
    from robq_sim.decoupling.workspace import D4_M, PoseSpec

    plan = _tiny_plan()
    plan = plan._replace(poses=(PoseSpec("edge", "elbow", (0.78, D4_M, 0.431859)),), speed_poses=(),
                         closed_paths=(("edge", "line", 200.0),))
    res = run_map(plan, tmp_path, workers=1)
    pre = "ur5/joint-pd|"
    assert res.results[pre + "pose|edge|0kg"]["status"] == "ok"
    row = res.results[pre + "pathid|edge|line|200"]
    assert row["status"] == "skipped" and "along the path" in row["result"]["reason"]
    assert not [k for k in res.results if "|closed|" in k]
    doc = assemble(slice_results(res.results, plan.slice), plan, {})
    assert doc["closed_loop"] == []
    assert [(c["pose"], c["path"], c["feed_mm_s"]) for c in doc["closed_loop_skipped"]] == [("edge", "line", 200.0)]
