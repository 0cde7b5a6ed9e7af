"""validate_decoupling: the quick path end to end, and the minimum-volume ellipsoid."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from robq_sim.decoupling import (
    PAPER_AB,
    fit_accel_model,
    khachiyan_centred,
    min_volume_centred_ellipsoid,
    model_response,
)

AXES = ("X", "Y", "Z")
H = 0.001  # s, the arm's physics step

# Tolerances on the identified (a, b), justified from the 1 ms physics step h:
# - the 1 ms regression fits (v(k+1) - v(k)) / h, which is exactly the acceleration the inner loop
#   commands over one semi-implicit step; what is left is the implicit treatment of the joint
#   damping ((M + h D)^-1 M ~ 1 - h D / M, ~1e-4) and the tool kinematics' curvature at 1 mm: 1 %.
# - the 10 ms ZOH fit sees the law integrated by 1 ms semi-implicit Euler steps, whose effective
#   continuous model is biased by ~h b / 2 (relative; 2.3 % X, 1.9 % Y, 6.6 % Z): allow h b (2x).
ACCEL_TOL_PCT = 1.0


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    from robq_sim.decoupling import validate_decoupling

    out = tmp_path_factory.mktemp("decoupling")
    res = validate_decoupling(out, quick=True)
    return out, res


def test_json_keys_and_types(quick_run):
    out, res = quick_run
    data = json.loads((out / "decoupling.json").read_text())
    for name in AXES:
        assert name in data
        e = data[name]
        for key in ("identified_a", "identified_b", "paper_a", "paper_b", "rms_deviation_pct",
                    "cross_coupling_pct", "residual_max_euler", "residual_max_zoh"):
            assert isinstance(e[key], float), key
            assert math.isfinite(e[key]), key
        assert isinstance(e["holds"], bool)
        W = e["fitted_W"]
        assert isinstance(W, list) and len(W) == 2 and all(len(r) == 2 for r in W)
        assert (e["paper_a"], e["paper_b"]) == PAPER_AB[name]
        assert e["sweep"] and all("clip_count" in r for r in e["sweep"])
    assert res["X"]["identified_a"] == pytest.approx(data["X"]["identified_a"])


def test_identified_gains_match_paper(quick_run):
    _, res = quick_run
    for name in AXES:
        e = res[name]
        a, b = PAPER_AB[name]
        assert abs(e["identified_a"] - a) / a * 100 < ACCEL_TOL_PCT, name
        assert abs(e["identified_b"] - b) / b * 100 < ACCEL_TOL_PCT, name
        zoh_tol = 100 * H * b
        assert abs(e["identified_a_zoh_10ms"] - a) / a * 100 < zoh_tol, name
        assert abs(e["identified_b_zoh_10ms"] - b) / b * 100 < zoh_tol, name


def test_decoupled_at_default_step_and_residuals(quick_run):
    _, res = quick_run
    for name in AXES:
        e = res[name]
        assert e["cross_coupling_pct"] < 0.1, name
        assert e["rms_deviation_pct"] < 2.0, name
        assert e["residual_max_zoh"] <= 1.0, name
        assert e["holds"], name
        # the sweep's largest step saturates somewhere
    assert any(res[n]["saturation_starts_mm"] is not None for n in AXES)


def test_fitted_W_contains_every_residual(quick_run):
    from robq_sim.runner import run  # noqa: F401  (import check only)

    out, res = quick_run
    import pyarrow.parquet as pq

    from robq_sim.decoupling import axis_trajectory, residuals
    from robq_sim.scenarios import load_scenario
    from robq_sim.systems import discretise

    sc = load_scenario("arm")
    table = pq.read_table(out / "closed_loop_paper_W" / "trajectory.parquet")
    for ax in sc.axes:
        x, u = axis_trajectory(table, ax.name)
        d = discretise(*ax.continuous, sc.dt, "zoh")
        D = residuals(x, u, d.A, d.B)
        Wf = np.asarray(res[ax.name]["fitted_W"])
        assert np.all(np.linalg.eigvalsh(Wf) > 0)
        q = np.einsum("ij,jk,ik->i", D, np.linalg.inv(Wf), D)
        assert q.max() <= 1.0 + 1e-6, ax.name
        assert q.max() >= 1.0 - 1e-6, ax.name  # tight: some residual is on the boundary


def test_report_and_figures_exist(quick_run):
    out, res = quick_run
    text = (out / "report.md").read_text()
    assert "Decoupling validation" in text and "| X |" in text
    for f in res["meta"]["figures"]:
        assert (out / f).is_file() and (out / f).stat().st_size > 1000
    assert {"step_responses.png", "cross_coupling_vs_step.png",
            "residuals_phase_plane.png"} <= set(res["meta"]["figures"])


def test_mvee_matches_khachiyan_and_handles_degenerate_points():
    rng = np.random.default_rng(0)
    D = rng.standard_normal((200, 2)) @ np.array([[2.0, 0.0], [0.7, 0.3]])
    fit = min_volume_centred_ellipsoid(D, np.eye(2))
    Wk = khachiyan_centred(D, tol=1e-9)
    assert np.linalg.det(fit["W"]) == pytest.approx(np.linalg.det(Wk), rel=1e-3)
    q = np.einsum("ij,jk,ik->i", D, np.linalg.inv(fit["W"]), D)
    assert q.max() == pytest.approx(1.0)
    # all points on a line: bounded only by the floor
    line = np.outer(np.linspace(-1, 1, 21), [1.0, 2.0])
    fit = min_volume_centred_ellipsoid(line, np.eye(2))
    assert np.all(np.isfinite(fit["W"])) and fit["floor_active"]
    q = np.einsum("ij,jk,ik->i", line, np.linalg.inv(fit["W"]), line)
    assert q.max() <= 1.0 + 1e-9


def test_accel_fit_recovers_a_semi_implicit_model():
    a, b, h = 1172.5, 46.2, 1e-3
    x = np.zeros((401, 2))
    u = np.sin(np.arange(400) * 0.05)
    for k in range(400):
        v = x[k, 1] + h * (a * (u[k] - x[k, 0]) - b * x[k, 1])
        x[k + 1] = [x[k, 0] + h * v, v]
    ai, bi = fit_accel_model(x, u, h)
    assert ai == pytest.approx(a, rel=1e-9) and bi == pytest.approx(b, rel=1e-9)
    r = model_response(a, b, np.ones(100), h)
    assert r[-1, 0] == pytest.approx(1.0, abs=0.05)
