"""``robq-sim bench --quick``: runs end to end and its JSON has every row (no timing asserted:
speed goals live in the benchmark's output, not in a test)."""

from __future__ import annotations

import json
import math

import pytest

from robq_sim.bench.timing import SWEEP_SHAPES, format_table
from robq_sim.cli import main


def test_bench_quick_writes_every_row(tmp_path, capsys) -> None:
    out = tmp_path / "bench.json"
    assert main(["bench", "--quick", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    res = json.loads(out.read_text())
    assert res["meta"]["quick"] is True
    for key in ("cvxpy_rebuild_clarabel", "cvxpy_param_clarabel", "cvxpy_param_scs", "fast",
                "filter_step"):
        row = res["latency"][key]
        assert row["count"] > 0 and math.isfinite(row["median_us"]) and row["median_us"] > 0
    # the n-sweep: every size, both backends timed in this call
    assert [(r["n"], r["m"]) for r in res["sweep"].values()] == list(SWEEP_SHAPES)
    for row in res["sweep"].values():
        assert row["fast_median_us"] > 0 and row["cvxpy_median_us"] > 0
        assert math.isclose(row["ratio"], row["cvxpy_median_us"] / row["fast_median_us"])
    assert set(res["filter_outputs"]) == {"p=1", "p=2", "p=3"}
    # the n = 2 filter: compiled and general path timed side by side, and p = 1..3
    assert all(res["filter_n2"][k]["median_us"] > 0 for k in ("compiled", "general"))
    assert set(res["filter_outputs_n2"]) == {"p=1", "p=2", "p=3"}
    ag = res["agreement"]
    assert ag["count"] > 0 and ag["fast_not_optimal"] == 0
    pr = res["paper_run"]
    assert pr["runs"] > 0 and pr["median_wall_ms"] > 0
    for ar in (res["arm_run"], res["servo_run"]):  # inverse dynamics, then the joint servos
        # the real-time factor divides by the loop's whole wall time, not a compute time
        assert math.isclose(ar["realtime_factor"], ar["sim_s"] / ar["wall_s"])
        assert ar["wall_s"] >= ar["compute_s"] and ar["containment_rate"] == 1.0
        # the physics floor on the same model, and the loop's share of it
        fl = ar["mj_step_floor"]
        assert fl["nstep"] == 10 and fl["us_per_control_step"] > 0
        assert math.isclose(fl["loop_share"], fl["us_per_control_step"] * ar["steps"] * 1e-6 / ar["wall_s"])
        # the loop's wall split at the environment's step: the two parts add up to it
        assert fl["us_in_plant"] > 0 and fl["us_outside_plant"] > 0
        assert math.isclose((fl["us_in_plant"] + fl["us_outside_plant"]) * ar["steps"] * 1e-6,
                            ar["wall_s"])
        # the plant's own period beside the floor: the share a loop costing nothing beyond it
        # would reach, floor over period
        assert fl["period_us"] > 0 and 0 < fl["period_share"]
    al = res["arm_loop"]
    assert al["physics_steps"] == 10 * al["steps"] and al["median_us"] > 0
    assert al["contact_steps"] == 0  # the floor guard never handed a step to contacts
    rm = res["row_memory"]  # the growth per step, beside the Arrow row it is measured against
    assert rm["steps"] == 2000 and rm["rows"] == 2001 and rm["arrow_row_bytes"] > 0
    assert math.isclose(rm["ratio"], rm["bytes_per_step"] / rm["arrow_row_bytes"])
    pc = res["process"]  # a child process's own wall, CPU and peak RSS
    assert pc["processes"] == 1 and pc["wall_s"] > 0 and pc["cpu_s"] > 0 and pc["peak_rss_mib"] > 0
    for label in ("memory held per step", "a process of", "n-sweep", "p = 3", "general path", "paper-example2", "arm run", "joint servo", "12, 6",
                  "raw mujoco.mj_step", "arm inner loop", "the plant's own control period"):
        assert label in text
    # it prints what it measured and nothing else: no figure of earlier code
    for word in ("before", "recorded", "commit"):
        assert word not in text.lower()
    assert format_table(res) in text  # the printed table is the JSON's figures


def test_process_cost_peak_is_the_childs_own() -> None:
    """The child's peak RSS does not depend on the parent's size: with 300 MiB more held
    here it moves by far less than those 300 MiB (wait4's ru_maxrss, which Linux carries
    over the child's exec from the forked parent, moved by all of them). 60 MiB: ten times
    the spread between repeated 1-step processes seen here (about 5 MiB)."""
    import numpy as np

    from robq_sim.bench.footprint import process_cost

    small = process_cost(repeat=1)["peak_rss_mib"]
    held = np.ones(300 * 2**20 // 8)  # touched: resident
    big = process_cost(repeat=1)["peak_rss_mib"]
    assert held.sum() > 0
    assert abs(big - small) < 60.0, (small, big)


@pytest.mark.parametrize("scenario", ["arm", "arm-servo"])
def test_period_call_steps_the_plants_physics(scenario):
    """The bench's period alone is the plant's whole control period: one call advances
    MuJoCo's time by the period's physics steps and moves the arm (not a call that does
    nothing, which would make the ceiling it reports meaningless)."""
    import numpy as np

    from robq_sim.bench.timing import _period_call
    from robq_sim.noise import NoiseModel
    from robq_sim.scenarios import load_scenario
    from robq_sim.scenarios.build import build_plant

    sc = load_scenario(scenario)
    plant = build_plant(sc, NoiseModel(sc.noise), 0)
    plant.reset([np.zeros(2)] * len(plant.axes))
    arm = plant.arm
    for _ in range(3):
        arm.step(np.array([0.5, -0.5, 0.5]))  # a command off the setpoint: the arm moves
    d = arm.data
    t0, q0 = d.time, d.qpos.copy()
    _period_call(arm)()
    nstep = arm.config.substeps
    assert math.isclose(d.time - t0, nstep * arm.model.opt.timestep, rel_tol=1e-9)
    assert not np.array_equal(d.qpos, q0)
