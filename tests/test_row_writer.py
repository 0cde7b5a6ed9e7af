"""The table's step writer (:meth:`TableRecorder.step_writer`) against the record path.

A run's own TableRecorder writes its rows through its writer; a second TableRecorder that
takes the records (``step_writer`` None: :meth:`TableRecorder.on_step`) is attached to the
same run, so both see the same values, timing columns included. Their tables and their
Parquet files must be the same to the byte: on every built-in scenario, with the writer's
hold and the table's chunks small enough that every boundary is crossed, after a failure
and with a recorder that reads the records attached.
"""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
from table_helpers import assert_same_table
from test_divergence import _doc

import robq_sim.output.recorders as recorders
import robq_sim.output.table as results
from robq_sim.errors import DivergenceError
from robq_sim.output.recorders import Recorder, StepRecord, TableRecorder
from robq_sim.runner import run
from robq_sim.scenarios import builtin_scenarios, parse_scenario
from robq_sim.sets.ellipsoid import Ellipsoid


class RecordTable(TableRecorder):
    """A TableRecorder that reads the records (the path the writer must reproduce)."""

    def step_writer(self, loops):
        return None


class Seen(Recorder):
    """Keeps what each record held (copies: the arrays may be reused after the step)."""

    def __init__(self):
        self.steps = []

    def on_step(self, record: StepRecord) -> None:
        self.steps.append((record.k, record.t, [
            (lr.name, lr.state.x.copy(), lr.state.estimate.center.copy(),
             None if lr.control is None else lr.control.u.copy(), lr.stage_cost)
            for lr in record.loops]))


def _models(sc):
    from robq_sim.scenarios import load_scenario
    from robq_sim.scenarios.build import build_loops

    sc = sc if not isinstance(sc, str) else load_scenario(sc)
    return sc, [lp.model for lp in build_loops(sc, "robust", "fast", "clarabel")]


def _twin(tmp_path, scenario, steps, *, seed=3, noise=None, extra=(), **kw):
    """The run's table and file, and the record path's of the same run."""
    sc, models = _models(scenario)

    class Twin(RecordTable):
        def __init__(self):
            super().__init__({}, models, tmp_path / "ref", False)

        def start(self, summary):
            self.summary.update({k: v for k, v in summary.items()
                                 if k not in ("filter_events", "fallbacks")})

    twin = Twin()
    error = None
    try:
        res = run(sc, seed=seed, steps=steps, noise=noise, out=tmp_path / "run", figures=False,
                  progress=False, recorders=[twin, *extra], **kw)
    except DivergenceError as exc:
        error, res = exc, None
    return res, twin, error


def _digest(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _check(tmp_path, res_table, twin):
    run_file = tmp_path / "run" / "trajectory.parquet"
    ref_file = tmp_path / "ref" / "trajectory.parquet"
    assert twin.table is not None or twin.table_path is not None
    ref_table = twin.table if twin.table is not None else results.read_trajectory(ref_file)
    assert_same_table(res_table, ref_table)
    assert _digest(run_file) == _digest(ref_file)


@pytest.mark.parametrize("scenario", builtin_scenarios())
def test_every_scenario_gives_the_record_paths_table_and_file(tmp_path, scenario, monkeypatch):
    # a hold of 5 steps and chunks of 16 rows: drains, conversions and growth cross steps
    monkeypatch.setattr(recorders, "WRITER_STEPS", 5)
    monkeypatch.setattr(results, "CHUNK_ROWS", 16)
    steps = 23 if scenario.startswith("arm") else None
    recorded = []
    orig = recorders._RowWriter._record
    monkeypatch.setattr(recorders._RowWriter, "_record",
                        lambda self, *a: (recorded.append(a[0]), orig(self, *a)))
    res, twin, error = _twin(tmp_path, scenario, steps)
    assert error is None
    last = res.summary["steps"]
    assert recorded == [0, 1, last]  # the prior, the first layout, the end without controls
    _check(tmp_path, res.table, twin)
    assert res.summary["filter_events"] == twin.summary["filter_events"]
    assert res.summary["fallbacks"] == twin.summary["fallbacks"]


@pytest.mark.parametrize(("hold", "chunk", "group"), [(1, 3, 6), (4, 7, 14), (64, 8192, 65536)])
def test_streamed_rows_give_the_record_paths_file(tmp_path, monkeypatch, hold, chunk, group):
    monkeypatch.setattr(recorders, "WRITER_STEPS", hold)
    monkeypatch.setattr(results, "CHUNK_ROWS", chunk)
    monkeypatch.setattr(results, "ROW_GROUP_ROWS", group)
    res, twin, error = _twin(tmp_path, "paper-example2", None, noise="adversarial")
    assert error is None
    _check(tmp_path, res.table, twin)


def test_a_run_that_diverges_keeps_the_record_paths_rows(tmp_path, monkeypatch):
    monkeypatch.setattr(recorders, "WRITER_STEPS", 3)
    monkeypatch.setattr(results, "CHUNK_ROWS", 4)
    res, twin, error = _twin(tmp_path, parse_scenario(_doc([1.0, 0.0])), None, seed=2,
                             controller="ce")
    assert isinstance(error, DivergenceError) and error.k is not None and error.k > 5
    t = results.read_trajectory(tmp_path / "run")
    assert t.column("k").to_pylist() == list(range(error.k))  # the failed step with its controls
    _check(tmp_path, t, twin)


def test_a_recorder_that_reads_records_gets_every_step_as_the_record_path_does(tmp_path):
    seen, ref = Seen(), Seen()

    class Both(RecordTable):
        def on_step(self, record):
            ref.on_step(record)
            super().on_step(record)

    # the run with a listener (records built for it) against a run whose only table is
    # the record path's: the same records, step for step, and the same table
    res = run("arm-servo", seed=3, steps=12, figures=False, progress=False, recorders=[seen])
    base = run("arm-servo", seed=3, steps=12, figures=False, progress=False,
               recorders=[Both({}, _models("arm-servo")[1], None, False)])
    assert [s[0] for s in seen.steps] == [s[0] for s in ref.steps] == list(range(13))
    for a, b in zip(seen.steps, ref.steps, strict=True):
        assert a[1] == b[1]
        for la, lb in zip(a[2], b[2], strict=True):
            assert la[0] == lb[0]
            assert np.float64(la[4]).tobytes() == np.float64(lb[4]).tobytes()  # NaN at the end
            for va, vb in zip(la[1:4], lb[1:4], strict=True):
                assert (va is None and vb is None) or va.tobytes() == vb.tobytes()
            assert (la[3] is None) == (a[0] == 12)  # no control after the last step
    assert_same_table(res.table.drop(["solve_ms", "filter_ms"]),
                      base.table.drop(["solve_ms", "filter_ms"]))


def test_a_step_of_another_shape_goes_through_the_record_path(tmp_path):
    # a plant extra that changes kind and shape mid-run, then a name of a row column:
    # each such step is recorded from its record, the columns as the record path makes them
    from robq_sim.environment import Environment

    calls = {"n": 0}
    orig = Environment.step

    def step(self, us, adversary=None):
        obs = orig(self, us, adversary)
        calls["n"] += 1
        n = calls["n"]
        extras = dict(obs.extras or {})
        extras["probe"] = np.arange(float(1 + (n // 4) % 3)) if n % 5 else float(n)
        if n == 9:
            extras["late"] = "text"
        return obs._replace(extras=extras)

    mp = pytest.MonkeyPatch()
    mp.setattr(Environment, "step", step)
    mp.setattr(recorders, "WRITER_STEPS", 2)
    try:
        res, twin, error = _twin(tmp_path, "paper-example2", 20)
    finally:
        mp.undo()
    assert error is None
    assert {"probe", "probe_0", "probe_1", "probe_2", "late"} & set(res.table.column_names)
    _check(tmp_path, res.table, twin)


def test_bad_extras_fail_as_the_record_path_does(tmp_path):
    # an extra that is both a scalar column and an array's entry: the record path's error
    from robq_sim.environment import Environment

    orig = Environment.step

    def step(self, us, adversary=None):
        obs = orig(self, us, adversary)
        extras = dict(obs.extras or {})
        extras["bad" if obs.k % 2 else "bad_0"] = np.zeros(1) if obs.k % 2 else 1.0
        return obs._replace(extras=extras)

    messages = []
    for path in ("writer", "records"):
        mp = pytest.MonkeyPatch()
        mp.setattr(Environment, "step", step)
        if path == "records":
            mp.setattr(TableRecorder, "step_writer", lambda self, loops: None)
        try:
            with pytest.raises(ValueError, match="is also") as info:
                run("paper-example2", seed=3, steps=6, figures=False, progress=False)
        finally:
            mp.undo()
        messages.append(str(info.value))
    assert messages[0] == messages[1]


def test_closed_form_containment_is_the_ellipsoids_verdict():
    # the writer decides n = 2 rows by Ellipsoid.contains' closed form on the same floats:
    # random sets and points at 1e-8 .. 1e8, points on and near the boundary
    rng = np.random.default_rng(7)
    from robq_sim.sets.ellipsoid import closed_form_2x2

    limit = 1.0 + recorders.CONTAINS_RTOL
    agree = 0
    for _ in range(4000):
        scale = 10.0 ** rng.integers(-8, 9)
        L = rng.standard_normal((2, 2))
        S = (L @ L.T + 1e-12 * np.eye(2)) * scale**2
        c = rng.standard_normal(2) * scale
        d = rng.standard_normal(2)
        d = d / np.sqrt(d @ np.linalg.solve(S, d)) * rng.choice([1.0, 1.0 - 1e-9, 1.0 + 1e-9,
                                                                 1.0 + 2e-9, 0.5, 2.0])
        x = c + d
        E = Ellipsoid(c, S)
        (p0, p1), (c0, c1), ((s00, s01), (_, s11)) = x.tolist(), c.tolist(), S.tolist()
        val = closed_form_2x2(s00, s01, s11, p0 - c0, p1 - c1, limit)
        got = val <= limit if val is not None else bool(E.contains(x, recorders.CONTAINS_RTOL))
        assert got == bool(E.contains(x, recorders.CONTAINS_RTOL))
        agree += val is not None
    assert agree > 1000  # the closed form decided most of them


def _synthetic_steps(rng, steps, n_loops, vary=True):
    """Steps of loops with sets at 1e-8 .. 1e8, x on, just inside and just outside the
    boundary, filter events, fallbacks, scalar kinds that vary (int, np.float64, NaN) and
    an occasional 3-state loop (another layout): what the writer must store as on_step."""
    from robq_sim.control.base import ControlResult
    from robq_sim.estimation.setmembership import FilterStep

    out = []
    for k in range(steps):
        states, controls = [], []
        for j in range(n_loops):
            n = 3 if (vary and j == 1 and k % 11 == 7) else 2
            scale = 10.0 ** rng.integers(-8, 9)
            L = rng.standard_normal((n, n))
            S = (L @ L.T + 1e-12 * np.eye(n)) * scale**2
            c = rng.standard_normal(n) * scale
            d = rng.standard_normal(n)
            d = d / np.sqrt(d @ np.linalg.solve(S, d)) * rng.choice(
                [1.0, 1.0 + 1e-9, 1.0 + 1.0000001e-9, 1.0 - 1e-12, 1.0 + 3e-9, 0.3])
            x = c + d
            y = rng.standard_normal(1)
            V = np.array([[rng.uniform(0.1, 2.0)]])
            W = np.eye(n) * rng.uniform(0.1, 2.0)
            fs = None if k == 0 else FilterStep(c, S, float(rng.uniform()), float(rng.uniform()),
                                                 np.float64(rng.uniform()),
                                                 "skipped" if rng.uniform() < 0.1 else "")
            states.append((x, y, V, Ellipsoid(c, S), W, fs, math_nan() if k == 0 else 0.01 * k))
            lam = [1.5, np.float64(2.5), float("nan"), 3][k % 4]
            controls.append(ControlResult(rng.standard_normal(1), lam=lam, bound=float(k),
                                          solve_ms=0.1, fallback=bool(rng.uniform() < 0.2)))
        stages = [float(rng.uniform()) for _ in range(n_loops)]
        last = k == steps - 1
        out.append((k, 0.01 * k, states, [] if last else controls,
                    [float("nan")] * n_loops if last else stages,
                    {"e": rng.standard_normal(3), "flag": bool(k % 2), "count": k}))
    return out


def math_nan():
    return float("nan")


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("hold", [1, 3, 256])
def test_the_writer_stores_synthetic_steps_as_on_step(seed, hold, monkeypatch):
    monkeypatch.setattr(recorders, "WRITER_STEPS", hold)
    monkeypatch.setattr(results, "CHUNK_ROWS", 10)
    rng = np.random.default_rng(seed)
    steps = _synthetic_steps(rng, 60, 3)
    names, m = ["a", "b", "c"], [1, 1, 1]
    fast, ref = TableRecorder({}, []), TableRecorder({}, [])
    write = fast.step_writer([])
    write.names, write.m = names, m
    for k, t, states, controls, stages, extras in steps:
        write(k, t, states, controls, stages, extras)
        ref.on_step(StepRecord(k, t, tuple(
            recorders.LoopRecord(nm, recorders.LoopState(*st), controls[j] if j < len(controls) else None,
                                 stages[j], 1) for j, (nm, st) in enumerate(zip(names, states, strict=True))),
            extras))
    for writer in fast._writers:
        writer.drain()
    assert_same_table(fast.rows.table(), ref.rows.table())
    assert fast.summary == ref.summary
    t = ref.rows.table()
    contained = t.column("contained").to_pylist()
    assert any(contained) and not all(contained)  # both verdicts occur


def test_a_drain_cut_short_by_a_signal_goes_on_where_it_stopped(monkeypatch):
    # a second Ctrl-C lands inside a drain (between two of its block copies): the next
    # drain (the recorder's close) moves the rest, and no held step is lost or doubled
    monkeypatch.setattr(recorders, "WRITER_STEPS", 1000)
    monkeypatch.setattr(results, "CHUNK_ROWS", 7)
    rng = np.random.default_rng(11)
    steps = _synthetic_steps(rng, 40, 2, vary=False)[:-1]  # one layout, every control
    names = ["a", "b"]
    for cut in (1, 2, 5):
        fast, ref = TableRecorder({}, []), TableRecorder({}, [])
        write = fast.step_writer([])
        write.names, write.m = names, [1, 1]
        for k, t, states, controls, stages, extras in steps:
            write(k, t, states, controls, stages, extras)
            ref.on_step(StepRecord(k, t, tuple(
                recorders.LoopRecord(nm, recorders.LoopState(*st), controls[j], stages[j], 1)
                for j, (nm, st) in enumerate(zip(names, states, strict=True))), extras))
        assert fast.rows.total_rows < ref.rows.total_rows  # steps held
        calls = {"n": 0}
        orig = results.TrajectoryRecorder.reserve

        def reserve(self, n, calls=calls, cut=cut, orig=orig):
            calls["n"] += 1
            if calls["n"] == cut:
                raise KeyboardInterrupt
            return orig(self, n)

        monkeypatch.setattr(results.TrajectoryRecorder, "reserve", reserve)
        assert write.pending == len(steps) - 2  # the prior and the first layout: recorded
        with pytest.raises(KeyboardInterrupt):
            write.drain()
        monkeypatch.setattr(results.TrajectoryRecorder, "reserve", orig)
        write.drain()
        assert fast.rows.total_rows == ref.rows.total_rows
        assert_same_table(fast.rows.table(), ref.rows.table())


def test_a_steps_states_are_the_fields_of_loop_state():
    # the runner captures Loop.state's fields without building it: the same objects
    import robq_sim.runner as runner_mod

    sc, _ = _models("arm-servo")
    captured = []
    banked = []

    orig = runner_mod._observed

    def observed(loops, obs, *bank):
        step = orig(loops, obs, *bank)
        captured.append([tuple(lp.state(obs.k, x)) for lp, x in zip(loops, obs.states, strict=True)])
        for got, want in zip(step.states, captured[-1], strict=True):
            assert len(got) == len(want) == len(recorders.LoopState._fields)
            for a, b in zip(got, want, strict=True):
                assert a is b or (isinstance(a, float) and np.isnan(a) and np.isnan(b)) or a == b
        if step.banked is not None:  # the bank's stacked arrays hold the objects' values
            banked.append(obs.k)
            kb, X, Y, V, xo, Po, fvals, fms = step.banked
            assert kb == obs.k
            for j, (x, y, Vj, est, _, fs, ms) in enumerate(step.states):
                for a, b in ((X[j], x), (Y[j], y), (V[j], Vj), (xo[j], est.center), (Po[j], est.shape)):
                    assert a.tobytes() == b.tobytes()
                assert (fvals[j][6], fvals[j][7], fvals[j][8], fms) == (fs.p, fs.q, fs.beta, ms)
        return step

    mp = pytest.MonkeyPatch()
    mp.setattr(runner_mod, "_observed", observed)
    # the runner's own steps (the lane builds its steps' fields in _Lane._cur, held equal
    # to these by tests/test_lane.py)
    mp.setattr(runner_mod._Lane, "of", classmethod(lambda cls, *a: None))
    try:
        run(sc, seed=3, steps=5, figures=False, progress=False)
    finally:
        mp.undo()
    assert len(captured) == 6
    from robq_sim.kernels import kernel_path

    if kernel_path() == "compiled":  # every step after the prior in the bank (numpy: no bank)
        assert banked == [1, 2, 3, 4, 5]


@pytest.mark.parametrize("steps", [1, 15, 16, 17, 40])
def test_a_shown_bar_counts_every_step_before_the_last(steps):
    from robq_sim.output.recorders import ProgressRecorder

    class Bar:
        def __init__(self):
            self.n, self.calls, self.closed_at = 0, 0, None

        def update(self, n=1):
            self.n += n
            self.calls += 1

        def close(self):
            self.closed_at = self.n

    rec = ProgressRecorder(steps, "t", enabled=False)
    rec.bar = bar = Bar()
    write = rec.step_writer([])
    for k in range(steps + 1):
        write(k, 0.0, [], [], [], {})
        assert bar.n <= k + 1
    rec.close(recorders.RunEnd(None, 0.0, 0.0))
    assert bar.closed_at == steps  # the last step (k = steps) is not one of the bar's
    assert bar.calls <= steps // recorders.PROGRESS_EVERY + 1


def test_the_recorders_page_runs_as_written(capsys):
    import re
    from pathlib import Path

    page = Path(__file__).resolve().parents[1] / "docs" / "recorders.md"
    blocks = re.findall(r"```python\n(.*?)```", page.read_text(), re.S)
    assert blocks, "docs/recorders.md: no python block"
    for code in blocks:
        exec(compile(code, str(page), "exec"), {})
    inside, rows = map(int, capsys.readouterr().out.split())
    assert rows == 31 and 0 < inside <= rows  # paper-example2: 30 steps, one loop


def _as_banked(step):
    """A synthetic step made one the loop bank takes (no filter event, no fallback: its
    objects rebuilt), with the bank's stacked arrays and output rows; None for a step the
    bank cannot take (the prior, the last, another layout)."""
    from robq_sim.control.base import ControlResult
    from robq_sim.estimation.setmembership import FilterStep

    k, t, states, controls, stages, extras = step
    if k == 0 or len(controls) != len(states) or any(st[0].shape != (2,) for st in states):
        return None
    ms, cms = 0.01 * k, 0.1
    fvals, cvals, new_states, new_controls = [], [], [], []
    for j, ((x, y, V, est, W, fs, _), r) in enumerate(zip(states, controls, strict=True)):
        p, q, beta = float(fs.p), float(fs.q), float(fs.beta)
        # the bank's verdict slot: decided (1 / 0, as contains decides it) or left open (-1)
        code = -1.0 if (k + j) % 3 == 0 else float(bool(est.contains(x, recorders.CONTAINS_RTOL)))
        fvals.append([0.0] * 6 + [p, q, beta, 0.0, 0.0, 0.0, 0.0, 0.0, code])
        lam = float(r.lam)
        cvals.append([0.0, 0.0, lam] + [0.0] * 5 + [float(r.bound)] + r.u.tolist())
        new_states.append((x, y, V, est, W, FilterStep(est.center, est.shape, p, q, beta, ""), ms))
        new_controls.append(ControlResult(r.u, lam=lam, bound=float(r.bound), solve_ms=cms))
    X = np.array([st[0] for st in new_states])
    Y = np.array([st[1] for st in new_states])
    V = np.array([st[2] for st in new_states])
    xo = np.array([st[3].center for st in new_states])
    Po = np.array([st[3].shape for st in new_states])
    U = np.array([r.u for r in new_controls])
    Wst = np.array([st[4] for st in new_states])
    step = (k, t, new_states, new_controls, stages, extras)
    return step, (k, X, Y, V, xo, Po, fvals, ms), (k, cvals, cms, U, Wst)


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("hold", [1, 3, 256])
def test_bank_steps_mixed_with_others_store_as_on_step(seed, hold, monkeypatch):
    # steps from the bank's stacked arrays (held in the writer's block) interleaved at
    # random with steps of values (held in its lists) and of another layout: the rows,
    # their order and the summary are the record path's
    monkeypatch.setattr(recorders, "WRITER_STEPS", hold)
    monkeypatch.setattr(results, "CHUNK_ROWS", 10)
    rng = np.random.default_rng(seed)
    names = ["a", "b", "c"]
    fast, ref = TableRecorder({}, []), TableRecorder({}, [])
    write = fast.step_writer([])
    write.names, write.m = names, [1, 1, 1]
    kinds = {"banked": 0, "values": 0}
    for step in _synthetic_steps(rng, 80, 3):
        as_bank = _as_banked(step) if rng.uniform() < 0.7 else None
        if as_bank is not None:
            step, upd, ctl = as_bank
            write.banked(*step, upd, ctl)
            kinds["banked"] += 1
        else:
            write(*step)
            kinds["values"] += 1
        k, t, states, controls, stages, extras = step
        ref.on_step(StepRecord(k, t, tuple(
            recorders.LoopRecord(nm, recorders.LoopState(*st), controls[j] if j < len(controls) else None,
                                 stages[j], 1) for j, (nm, st) in enumerate(zip(names, states, strict=True))),
            extras))
    for writer in fast._writers:
        writer.drain()
    assert kinds["banked"] > 20 and kinds["values"] > 10
    assert_same_table(fast.rows.table(), ref.rows.table())
    assert fast.summary == ref.summary
