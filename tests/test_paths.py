"""Path tasks (line, circle) and the [arm] inner_loop wiring: every task on both inner loops,
the moving reference's feed-forward, the table's columns, per-axis W, and each bad input's
error."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from robq_sim.errors import ConfigError
from robq_sim.identify.axis import zoh_axis
from robq_sim.runner import run
from robq_sim.scenarios import parse_scenario
from robq_sim.scenarios.build import arm_config_from_scenario, build_task
from robq_sim.tasks.paths import Circle, Line

ROOT = Path(__file__).resolve().parents[1]
ARM = tomllib.loads((ROOT / "robq_sim" / "scenarios" / "arm.toml").read_text())
AB = {"X": (1172.5, 46.2), "Y": (536.8, 38.9), "Z": (2285.8, 132.2)}
LINE = {"path": "line", "path_feed_mm_s": 50.0, "path_end_mm": [30.0, 0.0, 0.0], "path_ramp_s": 0.2}
CIRCLE = {"path": "circle", "path_feed_mm_s": 50.0, "path_radius_mm": 10.0, "path_plane": "yz",
          "path_ramp_s": 0.2}
WAYPOINTS = {"waypoints_mm": [[5.0, 0.0, 0.0], [5.0, 5.0, 0.0]], "waypoint_period_s": 0.2}


def scenario(arm: dict, **top):
    doc = {**ARM, **top, "arm": {**ARM["arm"], **arm}}
    if "initial" not in top:
        doc["initial"] = {"xhat": [0.5, 0.0], "P": [[0.25, 0.0], [0.0, 0.01]]}
    return parse_scenario(doc, source="<test>")


def columns(table):
    return {c: np.asarray(table.column(c).to_numpy(zero_copy_only=False)) for c in table.column_names}


def residuals(cols, axis, a, b):
    m = cols["axis"] == axis
    x = np.stack([cols["x_0"][m], cols["x_1"][m]], 1)
    u = cols["u_0"][m][:-1]
    A, B = zoh_axis(a, b, 0.01)
    return x[1:] - x[:-1] @ A.T - np.outer(u, B[:, 0])


# --------------------------------------------------------------------------- the path geometry
@pytest.mark.parametrize("path", [
    Line([0.4, 0.1, 0.4], [0.45, 0.12, 0.38], 50.0, 0.01, ramp_s=0.3, start_s=0.1),
    Circle([0.4, 0.1, 0.4], 20.0, "xz", 40.0, 0.01, turns=1.0, ramp_s=0.4),
])
def test_motion_is_consistent(path) -> None:
    """Velocity and acceleration are the derivatives of the position (central differences at
    a 1e-5 s step: error O(h^2) ~ 1e-10 of the values), the speed never exceeds the feed rate,
    and the path ends, at rest, where it should."""
    h = 1e-5
    for t in np.linspace(0.0, path.profile.end + 0.2, 97):
        p0, p1 = (path.at(*path.profile(t + s)) for s in (-h, h))
        m = path.at(*path.profile(t))
        assert np.allclose((p1.position - p0.position) / (2 * h), m.velocity, atol=1e-6)
        assert np.allclose((p1.velocity - p0.velocity) / (2 * h), m.acceleration, atol=1e-3)
        assert np.linalg.norm(m.velocity) <= path.feed_mm_s / 1000.0 * (1 + 1e-12)
    end = path.motion(path.end_step + 1)
    assert np.allclose(end.velocity, 0.0) and np.allclose(end.acceleration, 0.0)
    if isinstance(path, Line):
        assert np.allclose(end.position, path.end, atol=1e-12)
    else:
        assert np.allclose(end.position, path.start, atol=1e-12)  # one whole turn
        r = [np.linalg.norm(path.motion(k).position - path.center) for k in range(0, path.end_step, 7)]
        assert np.allclose(r, path.radius, rtol=1e-12)
    # Travel time: the ramps take ramp_s each at mean speed F/2.
    F = path.feed_mm_s / 1000.0
    assert path.profile.end == pytest.approx(path.start_s + path.profile.length / F + path.ramp_s)


def test_path_errors() -> None:
    with pytest.raises(ConfigError, match="path_feed_mm_s"):
        Line([0, 0, 0], [0.1, 0, 0], -5.0, 0.01)
    with pytest.raises(ConfigError, match="feed x ramp"):
        Line([0, 0, 0], [0.01, 0, 0], 50.0, 0.01, ramp_s=1.0)  # 10 mm < 50 mm/s x 1 s
    with pytest.raises(ConfigError, match="path_plane"):
        Circle([0, 0, 0], 10.0, "xx", 50.0, 0.01)
    with pytest.raises(ConfigError, match="path_radius_mm"):
        Circle([0, 0, 0], 0.0, "xy", 50.0, 0.01)
    with pytest.raises(ConfigError, match="path_end_mm"):
        Line([0, 0, 0], [0, 0, 0], 50.0, 0.01)


@pytest.mark.parametrize("arm, match", [
    ({"path": "spiral", "path_feed_mm_s": 1.0}, r"\[arm\]\.path: expected 'line' or 'circle'"),
    ({"path": "line", "path_end_mm": [10.0, 0.0, 0.0]}, r"\[arm\]\.path_feed_mm_s"),
    ({"path": "line", "path_feed_mm_s": 10.0}, r"\[arm\]\.path_end_mm"),
    ({**LINE, "path_radius_mm": 5.0}, r"path_radius_mm.*do not apply"),
    ({**LINE, **WAYPOINTS}, "either a path or waypoints_mm"),
    ({**LINE, "path_end_mm": [2000.0, 0.0, 0.0]}, r"\[arm\]\.path \(point \d+ of the line"),
    ({"inner_loop": "torque"}, r"\[arm\]\.inner_loop: expected one of"),
    ({"inner_loop": "joint-servo", "servo_kp": [0.0, 1, 1, 1, 1, 1]}, r"\[arm\]\.servo_kp: expected positive"),
    ({"servo_kp": [1.0] * 6}, r"need inner_loop = \"joint-servo\""),
])
def test_bad_arm_keys(arm, match) -> None:
    """Each bad key is a ConfigError naming it, before any step (the path's points are all
    checked reachable at set-up, 1 mm apart)."""
    from robq_sim.plants.arm_run import TrackedArmPlant

    with pytest.raises(ConfigError, match=match):
        sc = scenario(arm)
        build_task(sc, TrackedArmPlant(arm_config_from_scenario(sc)))


def test_per_axis_w_in_the_loader() -> None:
    doc = {**ARM, "axes": {"discretisation": "zoh", "X": {"a": 1.0, "b": 1.0, "W": [[2.0, 0], [0, 3.0]]},
                           "Y": {"a": 1.0, "b": 1.0, "W": [[4.0, 0], [0, 5.0]]},
                           "Z": {"a": 1.0, "b": 1.0}}}
    sc = parse_scenario(doc, source="<test>")
    assert [float(ax.W(0)[0, 0]) for ax in sc.axes] == [2.0, 4.0, 9.0]  # Z falls back to [bounds].W
    doc["bounds"] = {"V": "tracker"}
    with pytest.raises(ConfigError, match=r"\[bounds\]\.W: missing"):
        parse_scenario(doc, source="<test>")  # Z has no W of its own
    doc["axes"]["Z"]["W"] = [[1.0, 0], [0, 1.0]]
    assert parse_scenario(doc, source="<test>").axes[2].W(0)[1, 1] == 1.0
    doc["axes"]["Z"]["W"] = [[1.0, 0], [0, -1.0]]
    with pytest.raises(ConfigError, match=r"\[axes\]\.Z\.W"):
        parse_scenario(doc, source="<test>")


# --------------------------------------------------------------------------- both inner loops
TASK_CASES = {"setpoint": {}, "waypoints": WAYPOINTS, "line": LINE, "circle": CIRCLE}


@pytest.mark.parametrize("loop", ["inverse-dynamics", "joint-servo"])
@pytest.mark.parametrize("task", list(TASK_CASES))
def test_every_task_on_both_inner_loops(loop, task) -> None:
    sc = scenario({**TASK_CASES[task], "inner_loop": loop})
    res = run(sc, seed=1, steps=80, figures=False, progress=False)
    assert res.summary["status"] == "ok"
    cols = columns(res.table)
    servo_cols = {f"{p}_{i}" for p in ("joint_target", "servo_torque") for i in range(6)}
    assert servo_cols <= set(cols) if loop == "joint-servo" else not servo_cols & set(cols)
    if task in ("line", "circle"):
        # The deviation frame moves with the reference: no jumps, the setpoint stays the start.
        for j in range(3):
            assert np.all(cols[f"setpoint_{j}"] == cols[f"setpoint_{j}"][0])
        m = cols["axis"] == "X"
        ref = np.stack([cols[f"reference_{j}"][m] for j in range(3)], 1)
        tool = np.stack([cols[f"tool_pos_{j}"][m] for j in range(3)], 1)
        dev = np.stack([cols["x_0"][cols["axis"] == ax] for ax in "XYZ"], 1)
        assert np.allclose((tool - ref) * 1000.0, dev, atol=1e-9)  # x = tool - reference, mm
        assert np.ptp(ref, axis=0).max() > 0.005  # it moved (> 5 mm in 0.8 s)


def test_inverse_dynamics_feedforward_is_exact_on_a_path() -> None:
    """On the inverse-dynamics loop the reference's velocity and acceleration are fed forward
    inside the period, so the deviation follows the per-axis model along a line as it does at
    a setpoint: residuals (after the start, k >= 20) stay at the physics step's truncation
    level (< 0.2 mm/s here), where dropping the feed-forward would leave b x feed x T = 23 mm/s."""
    sc = scenario({**LINE, "path_ramp_s": 0.1})
    cols = columns(run(sc, seed=2, steps=60, figures=False, progress=False).table)
    for ax, (a, b) in AB.items():
        d = residuals(cols, ax, a, b)[20:]
        assert np.abs(d[:, 1]).max() < 0.2, ax


def test_joint_servo_velocity_feedforward_reduces_path_residuals() -> None:
    """The joint-servo robot's velocity feed-forward (kv J^-1 r') cuts the cruise-phase lag:
    without it the servo needs a position error ~ kv q'/kp per joint to move, a residual that
    scales with the feed rate. Compared on the same run, cruise steps only."""
    from robq_sim.plants import servo as servo_mod

    sc = scenario({**LINE, "path_feed_mm_s": 60.0, "path_end_mm": [40.0, 0.0, 0.0], "inner_loop": "joint-servo"})
    with_ff = columns(run(sc, seed=2, steps=60, figures=False, progress=False).table)
    orig, fused = servo_mod.ServoPlant._feedforward, servo_mod.ServoPlant._fused_step
    try:  # the Python step, whose feed-forward is replaced by none
        servo_mod.ServoPlant._feedforward = lambda self, q, v: self._tau_ff.fill(0.0)  # type: ignore
        servo_mod.ServoPlant._fused_step = lambda self, u: False  # type: ignore
        without = columns(run(sc, seed=2, steps=60, figures=False, progress=False).table)
    finally:
        servo_mod.ServoPlant._feedforward, servo_mod.ServoPlant._fused_step = orig, fused
    m = with_ff["axis"] == "X"
    x_ff, x_no = with_ff["x_0"][m][30:55], without["x_0"][m][30:55]  # cruise at 60 mm/s
    assert np.abs(x_no).mean() > 3.0 * np.abs(x_ff).mean()
    assert math.isfinite(float(np.abs(x_ff).mean()))


def test_ik_failure_during_a_path_stops_at_the_step_with_rows_kept(tmp_path, monkeypatch) -> None:
    """A command the IK cannot solve mid-run (forced here from step 6 on) is a DivergenceError
    naming the step; the rows up to it and a summary with the error are written."""
    import json

    from robq_sim.errors import DivergenceError
    from robq_sim.plants.servo_ik import IKResult, NewtonIK

    sc = scenario({**LINE, "inner_loop": "joint-servo"})
    real = NewtonIK.solve

    def failing(self, target, q0):
        res = real(self, target, q0)
        return res if failing.calls < failing.after else IKResult(res.q, 50, 1e-3, 0.0, False)

    failing.calls = 0
    failing.after = 10**9

    def counting(self, target, q0):
        failing.calls += 1
        return failing(self, target, q0)

    monkeypatch.setattr(NewtonIK, "solve", counting)
    from robq_sim.plants.servo import ServoPlant

    # the Python step, which calls the solver's solve (the fused step runs its kernel)
    monkeypatch.setattr(ServoPlant, "_fused_step", lambda self, u: False)
    # Count the set-up's IK calls (path checks, reset), then fail 6 steps into the run.
    from robq_sim.plants.arm_run import TrackedArmPlant

    failing.calls = 0
    plant = TrackedArmPlant(arm_config_from_scenario(sc))
    build_task(sc, plant)
    setup_calls = failing.calls + 1  # + the reset's IK
    failing.calls = 0
    failing.after = setup_calls + 1 + 6  # + run()'s own plant construction (its setpoint IK)
    with pytest.raises(DivergenceError, match=r"control step k=\d+.*IK did not converge"):
        run(sc, seed=1, steps=40, out=tmp_path, figures=False, progress=False)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert "IK did not converge" in summary["status"]
    import pyarrow.parquet as pq

    rows = pq.read_table(tmp_path / "trajectory.parquet").num_rows
    assert 3 * 3 <= rows < 3 * 41  # some steps per axis were kept, not the whole run
