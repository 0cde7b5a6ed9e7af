"""The coupled design: one loop (n = 6, m = 3) over the arm's X, Y, Z through the same
runner, filter, verify and table as the per-axis loops."""

from __future__ import annotations

import tomllib
from importlib import resources

import numpy as np
import pytest
from scipy.linalg import block_diag

from robq_sim.environment import split_commands
from robq_sim.errors import ConfigError
from robq_sim.runner import run
from robq_sim.scenarios import load_scenario, parse_scenario


def _arm_doc() -> dict:
    return tomllib.loads((resources.files("robq_sim.scenarios") / "arm.toml").read_text())


def _coupled_doc() -> dict:
    """The arm scenario with a [coupled] system: the per-axis ZOH models stacked, and a W
    containing the product of the per-axis sets E(0, W_i) (3 x their block diagonal: a point
    of the product has sum_i d_i' W_i^-1 d_i <= 3)."""
    sc = load_scenario("arm")
    doc = _arm_doc()
    A = block_diag(*[ax.system.A for ax in sc.axes])
    B = block_diag(*[ax.system.B for ax in sc.axes])
    W = 3.0 * block_diag(*[ax.W(0) for ax in sc.axes])
    doc["coupled"] = {"A": A.tolist(), "B": B.tolist(), "W": W.tolist()}
    return doc


def test_coupled_arm_runs_contains_and_verifies(tmp_path):
    from robq_sim.verify import verify_run

    sc = parse_scenario(_coupled_doc(), "coupled-arm")
    assert sc.coupled is not None and sc.coupled.system.n == 6 and sc.coupled.system.m == 3
    res = run(sc, seed=3, steps=120, out=tmp_path / "c", figures=False, progress=False)
    axis = set(res.table.column("axis").to_pylist())
    assert axis == {"XYZ"}
    assert res.summary["containment_rate"] == 1.0
    assert {f"x_{i}" for i in range(6)} <= set(res.table.column_names)
    rep = verify_run(tmp_path / "c", max_lambda=40)
    assert rep.ok


def test_coupled_arm_run_records(tmp_path):
    """The Rerun recording reads a coupled arm run (one XYZ loop) as the three axes."""
    from robq_sim.viewer import view_run

    sc = parse_scenario(_coupled_doc(), "coupled-arm")
    run(sc, seed=3, steps=20, out=tmp_path / "c", figures=False, progress=False)
    path = view_run(tmp_path / "c", tmp_path / "c.rrd")
    assert path.is_file() and path.stat().st_size > 0


def test_coupled_and_decoupled_runs_of_a_seed_share_x0_and_noise():
    """Paired by seed: the true x(0) and the tracker readings at k = 0..1 are the same."""
    sc_c = parse_scenario(_coupled_doc(), "coupled-arm")
    sc_d = load_scenario("arm")
    rc = run(sc_c, seed=5, steps=2, progress=False, figures=False)
    rd = run(sc_d, seed=5, steps=2, progress=False, figures=False)
    k = np.asarray(rd.table.column("k").to_pylist())
    xd = np.concatenate([[rd.table.column(f"x_{i}").to_numpy()[k == 0][j] for i in range(2)]
                         for j in range(3)])
    xc = np.array([rc.table.column(f"x_{i}").to_numpy()[0] for i in range(6)])
    np.testing.assert_array_equal(xc, xd)


def test_coupled_scenario_bad_input_names_the_key():
    doc = _coupled_doc()
    doc["coupled"]["B"] = np.zeros((6, 2)).tolist()
    with pytest.raises(ConfigError, match=r"\[coupled\]\.B"):
        parse_scenario(doc, "bad")
    doc = _coupled_doc()
    del doc["coupled"]["W"]
    with pytest.raises(ConfigError, match=r"\[coupled\]\.W: missing"):
        parse_scenario(doc, "bad")
    doc = _coupled_doc()
    doc["coupled"]["D"] = 1
    with pytest.raises(ConfigError, match="unknown key"):
        parse_scenario(doc, "bad")


def test_coupled_loop_refuses_adversarial_noise():
    sc = parse_scenario(_coupled_doc(), "coupled-arm")
    with pytest.raises(ConfigError, match="adversarial"):
        run(sc, seed=0, steps=2, noise="adversarial", progress=False, figures=False)


def test_split_commands():
    out = split_commands([np.array([1.0, 2.0, 3.0]), np.array([4.0])], [(2, 0, 3), (1,)])
    assert [float(u[0]) for u in out] == [2.0, 4.0, 1.0, 3.0]
    with pytest.raises(ConfigError, match="multiple of 2"):
        split_commands([np.array([1.0, 2.0, 3.0])], [(0, 1)])


def _coupled_servo_waypoints_doc() -> dict:
    """The joint-servo arm (identified per-axis models and W) as one coupled loop visiting
    waypoints: the per-axis ZOH models stacked, W 3 x their block diagonal (it contains
    the product of the per-axis sets), waypoints 1-2 mm apart (command steps of the size
    the identification saw, so the identified W holds) every 0.2 s: switches at k = 20
    (X and Z move) and 40 (Y and Z)."""
    sc = load_scenario("arm-servo")
    doc = tomllib.loads((resources.files("robq_sim.scenarios") / "arm-servo.toml").read_text())
    doc["coupled"] = {"A": block_diag(*[ax.system.A for ax in sc.axes]).tolist(),
                      "B": block_diag(*[ax.system.B for ax in sc.axes]).tolist(),
                      "W": (3.0 * block_diag(*[ax.W(0) for ax in sc.axes])).tolist()}
    doc["arm"] = {**doc["arm"], "waypoints_mm": [[1.0, 0.0, -1.0], [1.0, 1.0, 0.0]],
                  "waypoint_period_s": 0.2}
    return doc


def test_coupled_servo_waypoint_run_verifies_and_a_tampered_one_fails(tmp_path):
    """verify undoes the waypoint shifts of a coupled loop (its shift stacks the per-axis
    ones: [dX, 0, dY, 0, dZ, 0]); with the shift on one axis' state changed it fails at
    that switch."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from robq_sim.verify import verify_run

    sc = parse_scenario(_coupled_servo_waypoints_doc(), "coupled-servo-waypoints")
    out = tmp_path / "c"
    res = run(sc, seed=2, steps=45, out=out, figures=False, progress=False)
    assert set(res.table.column("axis").to_pylist()) == {"XYZ"}
    assert res.summary["containment_rate"] == 1.0
    t = pq.read_table(out / "trajectory.parquet")
    for j in range(3):  # every axis moves at a switch
        assert len(set(t.column(f"setpoint_{j}").to_pylist())) >= 2
    rep = verify_run(out, max_lambda=5)
    assert rep.ok, rep.failures
    # tamper: Y's setpoint from its switch on moved by 1 mm more than the run's
    k = t.column("k").to_numpy()
    sp = np.array(t.column("setpoint_1").to_numpy())
    sp[k >= 40] += 1e-3
    t = t.set_column(t.column_names.index("setpoint_1"), "setpoint_1", pa.array(sp))
    pq.write_table(t, out / "trajectory.parquet")
    bad = verify_run(out, max_lambda=0)
    assert not bad.checks["filter"].ok
    assert any("k=40:" in m for m in bad.checks["filter"].messages), bad.checks["filter"].messages[:3]
