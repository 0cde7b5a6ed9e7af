"""The loop list is real: two independent 2-state systems in one scenario file run as two
(model, filter, controller) loops, each with its own rows, containment and determinism;
and the environment/loop/recorder pieces behave as their interfaces say."""

from __future__ import annotations

import numpy as np
import pytest
from scenario_texts import EXAMPLE2_TABLES

from robq_sim.errors import ConfigError
from robq_sim.runner import run
from robq_sim.scenarios import load_scenario, parse_scenario

TWO_LOOPS = """
name = "two-loops"
steps = 25
dt = 0.01
[systems.fast]                     # Example 2's axis (forward Euler, T = 0.01 s)
A = [[1.0, 0.01], [-11.725, 0.538]]
B = [[0.0], [11.725]]
C = [[1.0, 0.0]]
[systems.slow]                     # a slower, lightly damped axis
A = [[1.0, 0.01], [-2.0, 0.9]]
B = [[0.0], [2.0]]
C = [[1.0, 0.0]]
""" + EXAMPLE2_TABLES

TIMING = {"solve_ms", "filter_ms"}


def _columns(table, axis):
    sel = np.asarray(table.column("axis").to_pylist()) == axis
    return {c: table.column(c).to_numpy(zero_copy_only=False)[sel]
            for c in table.column_names if c not in TIMING}


@pytest.fixture(scope="module")
def two_loop_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("two") / "two-loops.toml"
    path.write_text(TWO_LOOPS)
    return path


def test_two_loops_each_have_their_rows_and_stay_contained(two_loop_path):
    r = run(two_loop_path, seed=4, figures=False, progress=False)
    t = r.table
    axis = t.column("axis").to_pylist()
    # rows come per step, loop by loop, in the file's order
    assert axis == ["fast", "slow"] * 26
    assert t.column("k").to_pylist() == [k for k in range(26) for _ in range(2)]
    assert set(r.summary["per_axis"]) == {"fast", "slow"}
    for name in ("fast", "slow"):
        assert r.summary["per_axis"][name]["containment_rate"] == 1.0
    # the two loops are different systems: their trajectories differ from step 1 on,
    # and each loop's x(k+1) = A x + B u + w with its own A, B and |w|_W^-1 <= 1
    sc = load_scenario(two_loop_path)
    Winv = np.linalg.inv(sc.axes[0].W(0))
    for ax in sc.axes:
        c = _columns(t, ax.name)
        x = np.stack([c["x_0"], c["x_1"]], 1)
        u = c["u_0"][:-1, None]
        w = x[1:] - x[:-1] @ ax.system.A.T - u @ ax.system.B.T
        # 1e-9: the residual reconstructs w from doubles, a few ulps of x's ~1e1 scale
        assert np.all(np.einsum("ki,ij,kj->k", w, Winv, w) <= 1 + 1e-9)
    assert not np.array_equal(_columns(t, "fast")["x_0"][1:], _columns(t, "slow")["x_0"][1:])


def test_two_loops_are_deterministic_and_seeded(two_loop_path):
    a = run(two_loop_path, seed=4, figures=False, progress=False).table
    b = run(two_loop_path, seed=4, figures=False, progress=False).table
    c = run(two_loop_path, seed=5, figures=False, progress=False).table
    for name in ("fast", "slow"):
        ca, cb, cc = _columns(a, name), _columns(b, name), _columns(c, name)
        for col in ca:
            if ca[col].dtype.kind == "f":
                assert np.array_equal(ca[col], cb[col], equal_nan=True), col
            else:
                assert np.array_equal(ca[col], cb[col]), col
        assert not np.array_equal(ca["x_0"], cc["x_0"])


def test_two_loops_verify_independently(two_loop_path, tmp_path):
    # verify recomputes every filter update and every SDP of each loop from the table
    # alone, with that loop's own model: a loop fed another loop's data would fail it
    from robq_sim.verify import verify_run

    out = tmp_path / "run"
    run(two_loop_path, seed=4, out=out, figures=False, progress=False)
    rep = verify_run(out)
    assert rep.ok, rep.failures
    assert rep.filter_checked == 2 * 25 and rep.lambda_checked == 2 * 25


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda d: d["systems"]["slow"].update(B=[[0.0, 1.0], [1.0, 0.0]]),
         r"\[systems.slow\]: expected \(n, m, p\) = \(2, 1, 1\)"),
        (lambda d: d.update(system=d["systems"]["fast"]), r"give one system or named systems"),
        (lambda d: d["systems"]["fast"].update(D=[[0.0]]), r"\[systems.fast\]: unknown key\(s\) \['D'\]"),
        (lambda d: d["systems"]["slow"].pop("C"), r"\[systems.slow\].C: missing"),
    ],
)
def test_bad_systems_tables_name_the_key(mutate, message):
    import tomllib

    doc = tomllib.loads(TWO_LOOPS)
    mutate(doc)
    with pytest.raises(ConfigError, match=message):
        parse_scenario(doc)


def test_waypoint_task_and_registries():
    from robq_sim.noise import NoiseModel
    from robq_sim.scenarios.build import PLANTS, TASKS, build_plant, build_task
    from robq_sim.tasks import Regulate, Waypoints

    wp = Waypoints([0.0, 0.0, 0.0], {200: [0.0, 1.0, 0.0], 100: [1.0, 0.0, 0.0]})
    assert wp.change(99) is None and list(wp.change(100)) == [1.0, 0.0, 0.0]
    assert list(wp.reference(0)) == [0.0] * 3 and list(wp.reference(150)) == [1.0, 0.0, 0.0]
    assert list(wp.reference(10_000)) == [0.0, 1.0, 0.0]
    assert set(PLANTS) == {"linear", "arm"} and {"regulate", "setpoint", "waypoints"} <= set(TASKS)
    sc = load_scenario("paper-example2")
    plant = build_plant(sc, NoiseModel("uniform"), 0)
    assert plant.describe() == {} and plant.reference() is None
    assert isinstance(build_task(sc, plant), Regulate)
    import dataclasses

    with pytest.raises(ConfigError, match=r"plant: expected one of \['arm', 'linear'\], found 'crane'"):
        build_plant(dataclasses.replace(sc, plant="crane"), NoiseModel("uniform"), 0)
    with pytest.raises(ConfigError, match="plant 'linear': has no reference to move"):
        plant.move_reference([1.0, 0.0])
