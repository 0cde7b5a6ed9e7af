"""End-to-end runs of the linear examples: files, columns, determinism, guarantees,
independent recomputation, and every bad input's error."""

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
from scenario_texts import example2_doc, example2_toml

from robq_sim.errors import ConfigError, InconsistentMeasurementError
from robq_sim.runner import run
from robq_sim.scenarios import load_scenario, parse_scenario
from robq_sim.verify import verify_run

EXPECTED_LINEAR_COLUMNS = [
    "axis", "k", "t", "x_0", "x_1", "y_0", "xhat_0", "xhat_1", "P_0_0", "P_0_1", "P_1_0",
    "P_1_1", "W_0_0", "W_0_1", "W_1_0", "W_1_1", "V_0_0", "u_0", "lambda", "cost_bound",
    "stage_cost", "p", "q", "beta", "contained", "solve_ms", "filter_ms",
]
TIMING = {"solve_ms", "filter_ms"}


def same_table(a, b):
    """Bit-for-bit equality of every non-timing column (NaN equal to NaN)."""
    if a.column_names != b.column_names or a.num_rows != b.num_rows:
        return False
    for c in a.column_names:
        if c in TIMING:
            continue
        x = a.column(c).to_numpy(zero_copy_only=False)
        y = b.column(c).to_numpy(zero_copy_only=False)
        if x.dtype.kind == "f":
            if not np.array_equal(x, y, equal_nan=True):
                return False
        elif not np.array_equal(x, y):
            return False
    return True


def _backend():
    try:
        import robq_sim.control.fast  # noqa: F401
        return "fast"
    except ImportError:
        return "cvxpy"


@pytest.mark.parametrize("scenario", ["paper-example1", "paper-example2"])
def test_run_writes_files_with_full_containment_and_verifies(tmp_path, scenario):
    out = tmp_path / scenario
    r = run(scenario, seed=7, backend="cvxpy", out=out)
    t = pq.read_table(out / "trajectory.parquet")
    assert t.column_names == EXPECTED_LINEAR_COLUMNS
    assert t.num_rows == 31 and t.column("k").to_pylist() == list(range(31))
    assert np.isnan(t.column("y_0").to_numpy()[0]) and np.isnan(t.column("u_0").to_numpy()[-1])
    assert np.isnan(t.column("p").to_numpy()[0])
    s = json.loads((out / "summary.json").read_text())
    for key in ("scenario", "seed", "controller", "backend", "solver", "noise", "steps", "dt",
                "axes", "J_o", "containment_rate", "median_solve_ms", "versions"):
        assert key in s
    assert s["containment_rate"] == 1.0
    # J_o from its definition, recomputed from the table
    x = np.stack([t.column("x_0").to_numpy(), t.column("x_1").to_numpy()], 1)
    u = t.column("u_0").to_numpy()[:-1]
    Q = np.array(s["axes"]["x"]["Q"])
    R = np.array(s["axes"]["x"]["R"])
    J = np.einsum("ij,jk,ik->", x, Q, x) + float(R[0, 0]) * float(u @ u)
    assert s["J_o"] == pytest.approx(J, rel=1e-12)
    for fig in ("states.png", "errors.png", "feasible_sets.png", "control.png", "cost_bound.png"):
        assert (out / fig).stat().st_size > 1000
    rep = verify_run(out)
    assert rep.ok, rep.failures
    assert rep.filter_checked == 30 and rep.lambda_checked == 30
    # the bound is a bound: every realised stage cost lies below its cost bound
    stage = t.column("stage_cost").to_numpy()[:-1]
    bound = t.column("cost_bound").to_numpy()[:-1]
    assert np.all(stage <= bound * (1 + 1e-9))
    assert r.summary["status"] == "ok"


@pytest.mark.parametrize("noise", ["uniform", "boundary"])
def test_same_seed_same_table_bit_for_bit(noise):
    b = _backend()
    t1 = run("paper-example2", seed=11, backend=b, noise=noise, figures=False).table
    t2 = run("paper-example2", seed=11, backend=b, noise=noise, figures=False).table
    assert same_table(t1, t2)
    t3 = run("paper-example2", seed=12, backend=b, noise=noise, figures=False).table
    assert not same_table(t1, t3)


def test_controllers_see_the_same_noise_for_a_seed():
    # common random numbers: the true x(0) and the noise draws do not depend on the law
    a = run("paper-example1", seed=5, controller="ce", figures=False).table
    b = run("paper-example1", seed=5, controller="robust", backend="cvxpy", figures=False).table
    assert a.column("x_0").to_numpy()[0] == b.column("x_0").to_numpy()[0]


def test_ce_differs_from_robust_by_the_compensation_term():
    a = run("paper-example2", seed=1, controller="ce", figures=False).table
    b = run("paper-example2", seed=1, controller="robust", backend="cvxpy", figures=False).table
    assert not np.allclose(a.column("u_0").to_numpy()[:1], b.column("u_0").to_numpy()[:1])
    assert np.all(np.isnan(a.column("lambda").to_numpy()))


def test_failing_run_keeps_its_rows(tmp_path):
    doc = example2_doc(5)
    doc["bounds"]["W"] = [[0.0, 0.0], [0.0, 0.0]]
    doc["steps"] = 20
    sc = parse_scenario(doc)
    # x(0) on the boundary and V tiny: fine; now lie about the dynamics so that the
    # measurement leaves the predicted set: the true plant gets a different B.
    from dataclasses import replace

    from robq_sim.systems import DiscreteSystem
    ax = sc.axes[0]
    wrong = replace(ax, system=DiscreteSystem(ax.system.A, 50 * ax.system.B, ax.system.C))
    bad = replace(sc, axes=(wrong,))
    import robq_sim.plants.linear as lin

    class LyingPlant(lin.LinearPlant):
        def __init__(self, axes, noise):
            super().__init__(axes, noise)
            self.specs = (replace(axes[0], system=ax.system),)

        def step(self, us, ws):
            self._x[0] = ax.system.A @ self._x[0] + 50 * ax.system.B @ us[0] + 3.0

    import robq_sim.runner as runner_mod
    orig = runner_mod.build_plant
    runner_mod.build_plant = lambda sc_, noise, seed: LyingPlant(sc_.axes, noise)
    try:
        with pytest.raises(InconsistentMeasurementError):
            run(bad, seed=0, controller="ce", out=tmp_path / "fail", figures=False)
    finally:
        runner_mod.build_plant = orig
    t = pq.read_table(tmp_path / "fail" / "trajectory.parquet")
    s = json.loads((tmp_path / "fail" / "summary.json").read_text())
    assert t.num_rows >= 1
    assert s["status"].startswith("error: InconsistentMeasurementError")


def test_minimal_scenario_file_runs(tmp_path):
    path = tmp_path / "mini.toml"
    path.write_text(example2_toml(5))
    r = run(path, seed=0, controller="ce", figures=False)
    assert r.table.num_rows == 6 and r.summary["containment_rate"] == 1.0


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda d: d.update(stepz=3), r"unknown key\(s\) \['stepz'\]"),
        (lambda d: d["system"].update(A=[[1.0, 0.0, 0.0]] * 3), r"\[system\].B: expected \(3, n\), found \(2, 1\)"),
        (lambda d: d["bounds"].update(W=[[1.0]]), r"\[bounds\].W: expected \(2, 2\), found \(1, 1\)"),
        (lambda d: d["bounds"].update(W=[[1.0, 0.0], [0.0, -1.0]]), r"\[bounds\].W: expected a positive semidefinite"),
        (lambda d: d["cost"].pop("R"), r"\[cost\].R: missing"),
        (lambda d: d.update(steps=0), r"steps: expected a whole number in 1\.\.10,000,000 \(split a longer run\), found 0"),
        (lambda d: d.update(steps=2.5), r"steps: expected a whole number in 1\.\.10,000,000 \(split a longer run\), found 2\.5"),
        (lambda d: d.update(dt=-1), r"dt: expected a positive number"),
        (lambda d: d["system"].update(continuous=True, discretisation="tustin"), r"discretisation: expected one of"),
        (lambda d: d["bounds"].update(V={"form": "sine"}), r"\[bounds\].V.form: expected"),
        (lambda d: d["initial"].update(xhat=[1.0, float("nan")]), r"\[initial\].xhat: expected finite"),
        (lambda d: d.update(noise={"model": "pink"}), r"\[noise\].model: expected one of"),
        (lambda d: d["system"].update(D=[[0.0]]), r"\[system\]: unknown key\(s\) \['D'\]"),
    ],
)
def test_bad_scenarios_name_the_key(mutate, message):
    doc = example2_doc(5)
    mutate(doc)
    with pytest.raises(ConfigError, match=message):
        parse_scenario(doc)


def test_bad_run_arguments_are_named():
    with pytest.raises(ConfigError, match="seed: expected a whole number >= 0, found -1"):
        run("paper-example2", seed=-1, figures=False)
    with pytest.raises(ConfigError, match="noise: expected one of"):
        run("paper-example2", noise="pink", figures=False)
    with pytest.raises(ConfigError, match="controller: expected one of"):
        run("paper-example2", controller="pid", figures=False)
    with pytest.raises(ConfigError, match="backend: expected one of"):
        run("paper-example2", backend="gpu", figures=False)
    with pytest.raises(ConfigError, match="scenario: expected a built-in name"):
        load_scenario("no-such-scenario")
    with pytest.raises(ConfigError, match="steps: expected"):
        run("paper-example2", steps=0, figures=False)


def test_euler_and_zoh_discretisations():
    d = example2_doc(5)
    d["system"] = {"continuous": True, "A": [[0.0, 1.0], [-1172.5, -46.2]], "B": [[0.0], [1172.5]],
                   "C": [[1.0, 0.0]], "discretisation": "euler"}
    e = parse_scenario(d).axes[0].system
    np.testing.assert_allclose(e.A, [[1, 0.01], [-11.725, 0.538]], rtol=1e-12)
    d["system"]["discretisation"] = "zoh"
    z = parse_scenario(d).axes[0].system
    from scipy.linalg import expm
    np.testing.assert_allclose(z.A, expm(np.array([[0.0, 1.0], [-1172.5, -46.2]]) * 0.01), rtol=1e-10)


def test_inconsistent_measurements_are_skipped_and_recorded_when_asked():
    doc = example2_doc(5)
    doc["steps"] = 10
    doc["filter"] = {"on_inconsistent": "skip"}
    sc = parse_scenario(doc)
    import robq_sim.plants.linear as lin
    import robq_sim.runner as runner_mod

    class KickedPlant(lin.LinearPlant):
        def step(self, us, ws):
            super().step(us, ws)
            if self._k == 4:  # an unmodelled kick of 50 mm, far outside W
                self._x[0] = self._x[0] + np.array([50.0, 0.0])
            self._k += 1

    def build(sc_, noise, seed):
        p = KickedPlant(sc_.axes, noise)
        p._k = 0
        return p

    orig = runner_mod.build_plant
    runner_mod.build_plant = build
    try:
        r = run(sc, seed=0, controller="ce", figures=False)
    finally:
        runner_mod.build_plant = orig
    events = r.summary["filter_events"]
    assert events and events[0]["k"] == 5 and events[0]["event"] == "skipped"
    assert r.table.num_rows == 11  # the run went on


def test_summary_splits_the_compute_time_at_the_environment():
    # plant_s is the environment's steps, a part of compute_s, itself a part of the wall
    from robq_sim.runner import run

    s = run("paper-example2", seed=1, figures=False, progress=False).summary
    assert 0.0 < s["plant_s"] <= s["compute_s"] <= s["wall_s"]
