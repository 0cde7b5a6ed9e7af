"""`robq-sim verify` rechecks what a run vouches for, and fails on every kind of tampering.

Each tamper test changes one thing in a copy of a real run and asserts that the check
meant to catch it fails at the row that was changed; the pass tests run verify on runs
that use each setting it must honour (trace criterion, skip and inflate events,
waypoint frames, controllers without a bound).
"""

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from table_helpers import edit_column

from robq_sim.cli import main
from robq_sim.errors import InputError
from robq_sim.plants.linear import LinearPlant
from robq_sim.runner import run
from robq_sim.scenarios import load_scenario
from robq_sim.verify import bound_at_control, mahalanobis, optimal_bound, verify_run


@pytest.fixture(scope="module")
def ex2(tmp_path_factory):
    out = tmp_path_factory.mktemp("ex2") / "run"
    run("paper-example2", seed=7, out=out, figures=False, progress=False)
    return out


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def _row(run_dir: Path, k: int, axis: str = "x") -> int:
    t = pq.read_table(run_dir / "trajectory.parquet")
    ax = t.column("axis").to_pylist()
    ks = t.column("k").to_numpy()
    return next(r for r in range(t.num_rows) if ax[r] == axis and ks[r] == k)


def _failed(rep) -> set[str]:
    return {name for name, c in rep.checks.items() if not c.ok}


def test_untouched_run_passes_every_check(ex2):
    rep = verify_run(ex2)
    assert rep.ok, rep.failures
    assert set(rep.checks) >= {"table", "filter", "events", "lambda", "control", "bound", "stage",
                               "stage<=bound", "contained", "summary"}
    assert rep.checks["control"].checked == 30 and rep.checks["filter"].checked == 30


def test_flipped_u_fails_the_control_check(ex2, tmp_path):
    d = _copy(ex2, tmp_path / "flip")
    edit_column(d, "u_0", lambda u: -u)
    rep = verify_run(d)
    assert "control" in _failed(rep) and "bound" in _failed(rep)
    assert rep.checks["control"].failed >= 25  # every row whose u is not tiny


def test_u_scaled_by_one_percent_fails_the_control_check(ex2, tmp_path):
    d = _copy(ex2, tmp_path / "scale")
    edit_column(d, "u_0", lambda u: u * 1.01)
    rep = verify_run(d)
    assert "control" in _failed(rep)
    # the bound's loss is |dz|^2 / lambda ~ 1e-5 at k = 0 (u = 1.45): 1e-6 sees it
    assert rep.checks["control"].worst > 1e-6
    assert any("k=0:" in m for m in rep.checks["control"].messages)


def test_one_small_P_entry_perturbed_fails_the_filter_check(ex2, tmp_path):
    d = _copy(ex2, tmp_path / "P")
    r = _row(d, 10)
    # P_0_0 is the smallest entry (~1e-3 of P_1_1): a norm-wise comparison would miss a
    # 1e-4 relative change of it; the check is relative in every direction
    edit_column(d, "P_0_0", lambda c: np.where(np.arange(len(c)) == r, c * (1 + 1e-4), c))
    rep = verify_run(d)
    assert "filter" in _failed(rep)
    assert any("k=10:" in m for m in rep.checks["filter"].messages)


def test_flipped_contained_fails_the_containment_check(ex2, tmp_path):
    d = _copy(ex2, tmp_path / "cont")
    r = _row(d, 12)
    edit_column(d, "contained", lambda c: np.where(np.arange(len(c)) == r, ~c.astype(bool), c.astype(bool)))
    rep = verify_run(d)
    assert "contained" in _failed(rep)
    assert rep.checks["contained"].messages[0].startswith("axis x k=12:")


def test_swapped_rows_fail(ex2, tmp_path):
    d = _copy(ex2, tmp_path / "swap")
    t = pq.read_table(d / "trajectory.parquet")
    order = np.arange(t.num_rows)
    order[[5, 6]] = order[[6, 5]]
    pq.write_table(t.take(pa.array(order)), d / "trajectory.parquet")
    rep = verify_run(d)
    assert "table" in _failed(rep)
    assert any("row 5:" in m for m in rep.checks["table"].messages)
    # the same swap keeping the k and t columns in place: the filter sees it
    d2 = _copy(ex2, tmp_path / "swap2")
    t2 = t.take(pa.array(order))
    t2 = t2.set_column(t2.column_names.index("k"), "k", t.column("k"))
    t2 = t2.set_column(t2.column_names.index("t"), "t", t.column("t"))
    pq.write_table(t2, d2 / "trajectory.parquet")
    rep2 = verify_run(d2)
    assert "filter" in _failed(rep2) and "table" not in _failed(rep2)


def test_changed_criterion_in_the_summary_fails_the_filter_check(ex2, tmp_path):
    d = _copy(ex2, tmp_path / "crit")
    s = json.loads((d / "summary.json").read_text())
    s["filter"]["criterion"] = "trace"
    (d / "summary.json").write_text(json.dumps(s))
    rep = verify_run(d)
    assert "filter" in _failed(rep)
    assert rep.checks["filter"].failed >= 25


def test_other_tampering_is_caught(ex2, tmp_path):
    cases = {"lambda": "lambda", "cost_bound": "bound", "stage_cost": "stage"}
    for col, check in cases.items():
        d = _copy(ex2, tmp_path / col)
        r = _row(d, 3)
        edit_column(d, col, lambda c, r=r: np.where(np.arange(len(c)) == r, c * (1 + 1e-5), c))
        assert check in _failed(verify_run(d)), col
    d = _copy(ex2, tmp_path / "event")
    s = json.loads((d / "summary.json").read_text())
    s["filter_events"] = [{"k": 4, "axis": "x", "event": "skipped"}]
    (d / "summary.json").write_text(json.dumps(s))
    assert "events" in _failed(verify_run(d))


def test_a_relative_inflation_of_P_up_to_1e_6_passes_the_filter_check(ex2, tmp_path):
    """The filter may inflate P outward by up to 1e-6 relative (round-off safety)."""
    d = _copy(ex2, tmp_path / "infl")
    for c in ("P_0_0", "P_0_1", "P_1_0", "P_1_1"):
        edit_column(d, c, lambda v: v * (1 + 1e-6))
    rep = verify_run(d, max_lambda=0)
    assert rep.checks["filter"].ok and rep.checks["filter"].worst > 5e-7


def test_trace_criterion_run_passes(tmp_path):
    sc = load_scenario("paper-example2").with_overrides(criterion="trace")
    out = tmp_path / "trace"
    run(sc, seed=2, out=out, figures=False, progress=False)
    rep = verify_run(out)
    assert rep.ok, rep.failures
    assert rep.settings["criterion"] == "trace"


def _outlier_measure(monkeypatch, k_bad: int, offset: float) -> None:
    orig = LinearPlant.measure

    def measure(self, rng, k, adversary=None):
        out = orig(self, rng, k, adversary)
        if k == k_bad:
            out = [(y + offset, V) for y, V in out]
        return out

    monkeypatch.setattr(LinearPlant, "measure", measure)


@pytest.mark.parametrize("policy", ["skip", "inflate"])
def test_skip_and_inflate_runs_pass(tmp_path, monkeypatch, policy):
    # a 50 mm outlier at k = 10 (the bound on v is 0.02 mm): inconsistent with the set
    _outlier_measure(monkeypatch, 10, 50.0)
    sc = load_scenario("paper-example2").with_overrides(on_inconsistent=policy)
    out = tmp_path / policy
    r = run(sc, seed=4, out=out, figures=False, progress=False)
    assert [e["k"] for e in r.summary["filter_events"]] == [10]
    rep = verify_run(out)
    assert rep.ok, rep.failures
    assert rep.settings["events"] == 1
    # the event must be where the measurement is inconsistent: moved to k = 11, it fails
    s = json.loads((out / "summary.json").read_text())
    s["filter_events"][0]["k"] = 11
    (out / "summary.json").write_text(json.dumps(s))
    assert "events" in _failed(verify_run(out, max_lambda=0))


def _waypoint_run(tmp_path: Path) -> Path:
    """A 45-step arm-waypoints run whose setpoint switches at k = 20 and 40, in tmp_path/wp."""
    sc = load_scenario("arm-waypoints")
    sc = sc.with_overrides(arm={**sc.arm, "waypoint_period_s": 0.2})  # switches at k = 20, 40
    out = tmp_path / "wp"
    run(sc, seed=1, steps=45, out=out, figures=False, progress=False)
    return out


def test_waypoint_run_passes(tmp_path):
    out = _waypoint_run(tmp_path)
    t = pq.read_table(out / "trajectory.parquet")
    assert len(set(t.column("setpoint_0").to_pylist())) >= 2
    rep = verify_run(out)
    assert rep.ok, rep.failures
    # without the frame shift undone the filter check fails at the switch
    t = t.drop_columns([c for c in t.column_names if c.startswith("setpoint_")])
    pq.write_table(t, out / "trajectory.parquet")
    rep = verify_run(out, max_lambda=0)
    assert "filter" in _failed(rep)
    assert any("k=20:" in m for m in rep.checks["filter"].messages)


def test_switch_row_stage_cost_is_in_the_frame_its_bound_covers(tmp_path):
    out = _waypoint_run(tmp_path)
    t = pq.read_table(out / "trajectory.parquet")
    axis = np.asarray(t.column("axis").to_pylist())
    k = t.column("k").to_numpy()
    stage = t.column("stage_cost").to_numpy()
    bound = t.column("cost_bound").to_numpy()
    Q = np.diag([0.001, 0.001])
    moved = 0
    for j, ax in enumerate(("X", "Y", "Z")):
        sel = np.flatnonzero(axis == ax)
        sp = t.column(f"setpoint_{j}").to_numpy()[sel] * 1000.0  # m -> mm
        x = np.stack([t.column(f"x_{i}").to_numpy()[sel] for i in range(2)], 1)
        u = t.column("u_0").to_numpy()[sel]
        for r in np.flatnonzero(np.diff(sp) != 0.0):  # row r = k before a switch of this axis
            moved += 1
            x1_old = x[r + 1] + np.array([sp[r + 1] - sp[r], 0.0])  # undo the origin's move
            x1_new = x[r + 1]
            rec = stage[sel][r]
            assert rec == pytest.approx(float(x1_old @ Q @ x1_old + u[r] ** 2), rel=1e-12)
            assert rec != pytest.approx(float(x1_new @ Q @ x1_new + u[r] ** 2), rel=1e-6)
            assert rec <= bound[sel][r] and k[sel][r] in (19, 39)
    assert moved >= 2
    # tamper: the stage cost of a switch row in the new frame (the old behaviour) fails verify
    sel = np.flatnonzero((axis == "X") & (k == 19))[0]
    x1 = np.array([t.column(f"x_{i}").to_numpy()[sel + 3] for i in range(2)])
    vals = stage.copy()
    vals[sel] = float(x1 @ Q @ x1 + t.column("u_0").to_numpy()[sel] ** 2)
    t = t.set_column(t.column_names.index("stage_cost"), "stage_cost", pa.array(vals))
    pq.write_table(t, out / "trajectory.parquet")
    assert "stage" in _failed(verify_run(out, max_lambda=0))


@pytest.mark.parametrize("controller", ["ce", "lqg", "ofrmpc"])
def test_baseline_controller_runs_pass(tmp_path, controller):
    out = tmp_path / controller
    run("paper-example2", seed=5, controller=controller, steps=12, out=out, figures=False,
        progress=False)
    rep = verify_run(out)
    assert rep.ok, rep.failures
    assert "control" not in rep.checks and "lambda" not in rep.checks
    assert rep.notes and controller in rep.notes[0]
    assert rep.checks["stage<=bound"].checked > 0
    if controller == "ofrmpc":
        assert rep.checks["bound"].checked == 12


def test_cvxpy_backend_run_passes(tmp_path):
    """Clarabel's z is good to ~sqrt(gap) only: u is judged by its bound, which passes."""
    out = tmp_path / "cvx"
    run("paper-example1", seed=3, backend="cvxpy", out=out, figures=False, progress=False)
    rep = verify_run(out)
    assert rep.ok, rep.failures


def test_bound_at_control_is_the_optimum_at_the_optimal_u():
    A = np.array([[1.0, 0.01], [-11.725, 0.538]])
    B = np.array([[0.0], [11.725]])
    Q, R = 0.001 * np.eye(2), np.eye(1)
    xh, P, W = np.array([2.0, 10.0]), 100.0 * np.eye(2), np.diag([9.0, 25.0])
    opt = optimal_bound(xh, P, W, A, B, Q, R)
    assert opt.lam == pytest.approx(17.19719, abs=1e-5)  # the paper's Example 2, first step
    from robq_sim.control.base import ControlStep
    from robq_sim.control.fast import FastRobustController

    u = FastRobustController().control(ControlStep(k=0, xhat=xh, P=P, W=W, A=A, B=B, Q=Q, R=R)).u
    at = bound_at_control(u, xh, P, W, A, B, Q, R)
    assert abs(at.bound - opt.bound) <= 1e-8 * opt.lam
    # strongly convex in z: a 1% larger u loses |Bt^{1/2} 0.01 u|^2 at least
    worse = bound_at_control(1.01 * u, xh, P, W, A, B, Q, R)
    Bt = float((B.T @ Q @ B + R)[0, 0])
    assert worse.bound - opt.bound >= 0.9 * Bt * (0.01 * u[0]) ** 2


@pytest.mark.parametrize("log_cond", [0, 6, 12, 15])
@pytest.mark.parametrize("angle", [0.0, 1e-3, 0.4])
def test_mahalanobis_at_any_condition_number(log_cond, angle):
    """P = U diag(1e3, 1e3 * 10^-log_cond) U' (U a rotation by ``angle``): points at
    m = 0.1 and 4, built from the eigen-decomposition, are never decided wrongly; they are
    decided wherever the scaled P resolves its eigenvalues (always when the condition
    comes from the units, angle ~ 0, and up to 1e12 when rotated by 0.4 rad; at 1e15 the
    rotated P's small eigenvalue is below the eigensolver's 16 n eps resolution, and the
    answer may be "undecided"), and the interval holds the true value."""
    U = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    w = np.array([1e3, 1e3 * 10.0 ** -log_cond])
    P = U @ np.diag(w) @ U.T
    for m_true, inside in ((0.1, True), (4.0, False)):
        d = U @ (np.sqrt(w) * np.array([0.6, 0.8]) * np.sqrt(m_true))
        mh = mahalanobis(d, P)
        assert mh.inside() in (inside, None)
        if angle < 0.1 or log_cond <= 12:
            assert mh.inside() is inside, (mh, m_true)
        # building P rounds its small eigenvalue by ~eps * 1e3 * sin(angle)^2 / w[1] relative
        slack = 4.0 * 2.2e-16 * 1e3 * (np.sin(angle) ** 2 + 1e-3) / w[1]
        assert mh.lo * (1 - slack) <= m_true <= mh.hi * (1 + slack)
        if log_cond <= 6:  # well resolved: the interval is tight
            assert mh.hi - mh.lo <= 1e-8 * m_true


def test_mahalanobis_of_a_singular_shape():
    Ps = np.diag([1.0, 0.0])
    assert mahalanobis(np.array([0.5, 0.0]), Ps).inside() is True
    assert mahalanobis(np.array([0.5, 1e-3]), Ps).inside() is False
    # W = 0 (Example 1 at k = 0): a residual of round-off size is not outside the set
    # (lo = 0: the premise of the bound holds), one above its rounding is
    assert mahalanobis(np.array([1e-16, 0.0]), np.zeros((2, 2)), d_err=1e-15).lo == 0.0
    assert mahalanobis(np.array([1e-12, 0.0]), np.zeros((2, 2)), d_err=1e-15).inside() is False


def test_missing_or_corrupt_run_dir_is_one_line(tmp_path, capsys):
    with pytest.raises(InputError, match="found nothing at"):
        verify_run(tmp_path / "none")
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "trajectory.parquet").write_text("not parquet")
    (bad / "summary.json").write_text("{}")
    with pytest.raises(InputError, match=r"trajectory\.parquet: expected a Parquet table"):
        verify_run(bad)
    assert main(["verify", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "bad/trajectory.parquet" in err


def test_cli_prints_each_check_and_a_summary_line(ex2, tmp_path, capsys):
    assert main(["verify", str(ex2)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[-1].startswith("verify: OK")
    assert any(line.split()[:1] == ["control"] for line in out)
    d = _copy(ex2, tmp_path / "flip")
    edit_column(d, "u_0", lambda u: -u)
    assert main(["verify", str(d)]) == 1
    last = capsys.readouterr().out.splitlines()[-1]
    assert last.startswith("verify: FAILED") and "control" in last


@pytest.mark.parametrize("criterion", ["volume", "trace"])
def test_three_states_and_two_outputs_pass(tmp_path, criterion):
    """n = 3, p = 2 (the matrix paths of the fusion and the SDPs), either criterion."""
    from robq_sim.scenarios import parse_scenario

    doc = {
        "name": "n3", "steps": 12, "dt": 0.01,
        "system": {"A": [[1.0, 0.1, 0.0], [0.0, 0.9, 0.1], [0.05, 0.0, 0.8]],
                   "B": [[0.0], [0.1], [1.0]], "C": [[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]},
        "cost": {"Q": np.diag([1.0, 0.5, 0.1]).tolist(), "R": [[0.3]]},
        "bounds": {"W": np.diag([0.01, 0.04, 0.02]).tolist(), "V": np.diag([1e-3, 4e-3]).tolist()},
        "initial": {"xhat": [1.0, -1.0, 0.5], "P": np.eye(3).tolist()},
        "filter": {"criterion": criterion},
    }
    out = tmp_path / criterion
    run(parse_scenario(doc), seed=6, backend="cvxpy", out=out, figures=False, progress=False)
    rep = verify_run(out)
    assert rep.ok, rep.failures
    # and the other criterion in the summary fails
    s = json.loads((out / "summary.json").read_text())
    s["filter"]["criterion"] = "trace" if criterion == "volume" else "volume"
    (out / "summary.json").write_text(json.dumps(s))
    assert "filter" in _failed(verify_run(out, max_lambda=0))


def test_containment_verdicts_match_exact_arithmetic_on_an_ill_conditioned_run(tmp_path):
    """A double integrator measured in velocity only: position is unobservable, P grows
    along it and its condition number passes 1e20 within 30 steps. On every row, verify's
    decision about (x-xhat)'P^-1(x-xhat) <= 1 equals the exact rational value's (Fraction
    arithmetic on the stored floats), and its `contained` check fails exactly on the rows
    where the recorded flag disagrees with the exact value (whatever the filter records)."""
    from fractions import Fraction

    from robq_sim.scenarios import parse_scenario

    doc = {
        "name": "di", "steps": 30, "dt": 0.1,
        "system": {"A": [[1.0, 0.1], [0.0, 1.0]], "B": [[0.005], [0.1]], "C": [[0.0, 1.0]]},
        "cost": {"Q": [[1.0, 0.0], [0.0, 1.0]], "R": [[1.0]]},
        "bounds": {"W": [[1e-4, 0.0], [0.0, 1e-4]], "V": [[1e-6]]},
        "initial": {"xhat": [0.0, 0.0], "P": [[1.0, 0.0], [0.0, 1.0]]},
    }
    out = tmp_path / "di"
    run(parse_scenario(doc), seed=0, out=out, figures=False, progress=False)
    t = pq.read_table(out / "trajectory.parquet")
    col = {c: t.column(c).to_numpy(zero_copy_only=False) for c in t.column_names}
    disagree = 0
    for r in range(t.num_rows):
        d = [Fraction(float(col[f"x_{i}"][r])) - Fraction(float(col[f"xhat_{i}"][r])) for i in (0, 1)]
        a, b, c, e = (Fraction(float(col[k][r])) for k in ("P_0_0", "P_0_1", "P_1_0", "P_1_1"))
        b = (b + c) / 2  # the symmetric part, as every test of P uses
        m_exact = (e * d[0] ** 2 - 2 * b * d[0] * d[1] + a * d[1] ** 2) / (a * e - b * b)
        P = np.array([[float(a), float(b)], [float(b), float(e)]])
        mh = mahalanobis(np.array([float(v) for v in d]), P)
        exact_inside = m_exact <= 1
        assert mh.inside() in (exact_inside, None), (r, float(m_exact), mh)
        if abs(float(m_exact) - 1.0) > 1e-6:
            assert mh.inside() is exact_inside, (r, float(m_exact), mh)
            disagree += int(bool(col["contained"][r]) != exact_inside)
    rep = verify_run(out, max_lambda=0)
    assert rep.checks["contained"].failed == disagree


def test_sample_mode_states_what_it_sampled(ex2):
    """--sample N: the filter and the SDPs on N drawn update rows plus the flagged ones
    and each loop's first and last; the other checks on every row; the same draw every
    call (a fixed seed)."""
    rep = verify_run(ex2, sample=5)
    again = verify_run(ex2, sample=5)
    assert rep.ok, rep.failures
    n = rep.info["sampled_rows"]
    assert 5 <= n <= 7 and rep.checks["filter"].checked == n == rep.checks["lambda"].checked
    assert rep.checks["contained"].checked == 31 and rep.checks["stage"].checked == 30
    assert any(s.startswith("sampled:") for s in rep.notes)
    assert again.checks["filter"].worst_at == rep.checks["filter"].worst_at
    with pytest.raises(InputError, match="sample: expected a whole number >= 1"):
        verify_run(ex2, sample=0)
    # a sample as large as the run is the whole run
    full = verify_run(ex2, sample=1000)
    assert "sampled_rows" not in full.info and full.checks["filter"].checked == 30


def test_sample_mode_always_rechecks_flagged_rows(tmp_path, monkeypatch):
    """A row with a filter event is in every sample: the event moved to k = 11 fails the
    events check at --sample 1."""
    _outlier_measure(monkeypatch, 10, 50.0)
    sc = load_scenario("paper-example2").with_overrides(on_inconsistent="skip")
    out = tmp_path / "skip"
    run(sc, seed=4, out=out, figures=False, progress=False)
    assert verify_run(out, sample=1).ok
    s = json.loads((out / "summary.json").read_text())
    s["filter_events"][0]["k"] = 11
    (out / "summary.json").write_text(json.dumps(s))
    assert "events" in _failed(verify_run(out, sample=1, max_lambda=0))
