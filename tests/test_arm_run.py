"""The arm under the robust controller end to end: containment, independent recomputation,
the decoupled-axis residuals against W, bad inputs."""

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
from scipy.linalg import expm

from robq_sim.errors import ConfigError
from robq_sim.runner import run
from robq_sim.scenarios import load_scenario, parse_scenario
from robq_sim.verify import verify_run


@pytest.fixture(scope="module")
def arm_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("arm")
    run("arm", seed=3, steps=300, out=out, figures=False, progress=False)
    return out


def test_arm_run_contains_every_axis_and_verifies(arm_run):
    t = pq.read_table(arm_run / "trajectory.parquet")
    s = json.loads((arm_run / "summary.json").read_text())
    assert sorted(set(t.column("axis").to_pylist())) == ["X", "Y", "Z"]
    assert t.num_rows == 3 * 301
    for name, ax in s["per_axis"].items():
        assert ax["containment_rate"] == 1.0, name
    for col in ("tool_pos_0", "tool_quat_3", "qpos_5", "torque_0", "saturated", "clip_count"):
        assert col in t.column_names
    # recompute every filter update and the first 60 SDPs per run (all 900 take ~15 s;
    # the per-step code path is the same at every k)
    rep = verify_run(arm_run, max_lambda=60)
    assert rep.ok, rep.failures


def test_arm_residuals_lie_inside_W(arm_run):
    """d(k) = x(k+1) - A x(k) - B u(k) with the scenario's (ZOH) model: d'W^-1 d <= 1."""
    t = pq.read_table(arm_run / "trajectory.parquet")
    sc = load_scenario("arm")
    for ax in sc.axes:  # the scenario's model is the exact ZOH of x'' = a (u - x) - b x'
        np.testing.assert_allclose(ax.system.A, expm(ax.continuous[0] * sc.dt), rtol=1e-10)
    assert _residual_max(t, sc) <= 1.0


def test_arm_scenario_bad_keys_are_named():
    doc = {"plant": "arm", "steps": 5, "dt": 0.01,
           "axes": {"X": {"a": 1.0, "b": 1.0, "c": 2.0}},
           "cost": {"Q": [[1, 0], [0, 1]], "R": [[1]]}, "bounds": {"W": [[1, 0], [0, 1]], "V": "tracker"},
           "initial": {"xhat": [0, 0], "P": [[1, 0], [0, 1]]}}
    with pytest.raises(ConfigError, match=r"\[axes\].X: unknown key\(s\) \['c'\]"):
        parse_scenario(doc)


def test_control_period_must_be_a_multiple_of_the_physics_step():
    sc = load_scenario("arm").with_overrides(dt=0.0105)
    with pytest.raises(ConfigError, match="control_period: expected a whole multiple of physics_dt"):
        run(sc, seed=0, steps=2, figures=False)


def test_unreachable_setpoint_fails_before_the_run(tmp_path):
    sc = load_scenario("arm")
    far = sc.with_overrides(arm={**sc.arm, "setpoint_m": [3.0, 0.0, 0.5]})
    with pytest.raises(ConfigError):
        run(far, seed=0, steps=2, out=tmp_path / "far", figures=False)


def test_waypoints_move_the_origin_and_keep_the_guarantee(tmp_path):
    sc = load_scenario("arm-waypoints")
    out = tmp_path / "wp"
    run(sc, seed=1, steps=220, out=out, figures=False, progress=False)  # two switches
    t = pq.read_table(out / "trajectory.parquet")
    s = json.loads((out / "summary.json").read_text())
    assert s["containment_rate"] == 1.0
    axis = np.asarray(t.column("axis").to_pylist())
    sp = t.column("setpoint_0").to_numpy()[axis == "X"]
    k = t.column("k").to_numpy()[axis == "X"]
    # waypoint 1 (+20 mm in X) takes effect at k = 100, waypoint 2 keeps X at +20 mm
    assert np.all(sp[k < 100] == sp[0])
    np.testing.assert_allclose(sp[k >= 100] - sp[0], 0.020, atol=1e-12)
    # the true position in the new frame jumps by -20 mm at the switch, as does xhat
    x = t.column("x_0").to_numpy()[axis == "X"]
    xh = t.column("xhat_0").to_numpy()[axis == "X"]
    assert x[100] - x[99] == pytest.approx(-20.0, abs=1.0)
    assert abs((xh[100] - xh[99]) - (x[100] - x[99])) < 0.5
    rep = verify_run(out, max_lambda=10)
    assert rep.ok, rep.failures


def test_unreachable_waypoint_fails_before_the_run():
    sc = load_scenario("arm-waypoints")
    bad = sc.with_overrides(arm={**sc.arm, "waypoints_mm": [[0.0, 0.0, 0.0], [2500.0, 0.0, 0.0]]})
    with pytest.raises(ConfigError, match=r"waypoints_mm \(the one taking effect at k=200\).*unreachable"):
        run(bad, seed=0, steps=2, figures=False)


def test_divergence_stops_the_run_and_keeps_the_rows(tmp_path, monkeypatch):
    """A diverging arm (here: NaN joint velocities injected at k = 5) raises
    DivergenceError from the plant's own check; the rows up to it stay on disk."""
    from robq_sim.environment import Environment
    from robq_sim.errors import DivergenceError

    plain, stacked = Environment.step, Environment.step_stacked

    def inject(env):  # the velocities NaN before the period of step 5, whichever step takes it
        if env.k == 5:
            env.plant.arm.data.qvel[:] = np.nan

    def step(self, *args, **kw):
        inject(self)
        return plain(self, *args, **kw)

    def step_stacked(self, U):
        inject(self)
        return stacked(self, U)

    monkeypatch.setattr(Environment, "step", step)
    monkeypatch.setattr(Environment, "step_stacked", step_stacked)
    out = tmp_path / "div"
    with pytest.raises(DivergenceError):
        run("arm", seed=0, steps=20, out=out, figures=False)
    t = pq.read_table(out / "trajectory.parquet")
    s = json.loads((out / "summary.json").read_text())
    assert s["status"].startswith("error: DivergenceError")
    ks = sorted(set(t.column("k").to_pylist()))
    assert ks == list(range(6))  # rows 0..5 kept, row 5 with the control decided there
    assert np.all(np.isfinite(t.column("x_0").to_numpy()))


def _residual_max(table, sc):
    axis = np.asarray(table.column("axis").to_pylist())
    Winv = np.linalg.inv(sc.axes[0].W(0))
    worst = 0.0
    for ax in sc.axes:
        sel = axis == ax.name
        x = np.stack([table.column("x_0").to_numpy()[sel], table.column("x_1").to_numpy()[sel]], 1)
        u = table.column("u_0").to_numpy()[sel][:-1]
        d = x[1:] - x[:-1] @ ax.system.A.T - np.outer(u, ax.system.B[:, 0])
        worst = max(worst, float(np.max(np.einsum("ij,jk,ik->i", d, Winv, d))))
    return worst


def test_bounded_process_force_within_W_keeps_the_guarantee():
    """A process force on the tool of at most 2 N stays inside the paper's W on this arm
    (measured max d'W^-1 d 0.69-0.78 over seeds 2, 3); 5 N already gives ~4.8, so larger
    forces need a larger W (arm.toml says so)."""
    sc = load_scenario("arm")
    forced = sc.with_overrides(arm={**sc.arm, "force_bound_N": 2.0})
    r = run(forced, seed=2, steps=100, figures=False)
    assert r.summary["arm"]["config"]["force_bound"] == 2.0
    assert _residual_max(r.table, sc) <= 1.0
    assert r.summary["containment_rate"] == 1.0
    free = run(sc, seed=2, steps=100, figures=False)
    assert _residual_max(free.table, sc) < _residual_max(r.table, sc)  # the force is applied
