"""The runner's lean lane (runner._Lane): steps taken from the loop bank's and the
environment's stacked arrays give the table, the summary and the loops' objects of the
runner's own steps, bit for bit, on whole runs and across every way the lane hands a step
back (a control fallback, a step the environment does not stack, an update the bank does
not take, an error or an interruption inside it)."""

from __future__ import annotations

import io
import math
import signal
from typing import Any

import numpy as np
import pytest
from table_helpers import same_fields
from test_loop_bank import _loop_state
from test_table_hashes import table_digest

import robq_sim.runner as runner
from robq_sim import lane_kernel
from robq_sim.environment import Environment
from robq_sim.errors import DivergenceError, RunInterrupted
from robq_sim.lane_layout import ROW_STAGE
from robq_sim.loops import LoopBank
from robq_sim.output.recorders import _RowWriter


def _run(monkeypatch: pytest.MonkeyPatch, scenario: str, steps: int, lane: bool,
         count: dict[str, int] | None = None) -> tuple[Any, list[Any], BaseException | None]:
    """(the run's result or None, its loops, the error it raised), the lane on or off;
    ``count["lane"]``: the steps the lane took."""
    built: list[Any] = []
    real_build = runner.build_loops

    def build(*a: Any, **kw: Any) -> Any:
        loops = real_build(*a, **kw)
        built.extend(loops)
        return loops

    with monkeypatch.context() as mp:
        mp.setattr(runner, "build_loops", build)
        if not lane:
            mp.setattr(runner._Lane, "of", classmethod(lambda cls, *a: None))
        elif count is not None:
            real = runner._Lane.run

            def counted(self: Any, k: int, *a: Any) -> Any:
                out = real(self, k, *a)
                count["lane"] += out[0] - k
                return out

            mp.setattr(runner._Lane, "run", counted)
        try:
            res = runner.run(scenario, seed=3, steps=steps, figures=False, progress=False)
            return res, built, None
        except (DivergenceError, RunInterrupted) as exc:
            return None, built, exc


def _same_loops(a: list[Any], b: list[Any]) -> bool:
    """The loops' states and last filter steps bit for bit (tests/test_loop_bank.py's)."""
    return len(a) == len(b) and all(
        _loop_state(x) == _loop_state(y) and (x.last is None) == (y.last is None)
        and (x.last is None or same_fields(x.last, y.last))
        for x, y in zip(a, b, strict=True))


# (scenario, steps, the steps the lane takes): k = 0 and 1 are the runner's own (the
# writer learns the layout at 1, the first with a filter step; the arm's first two periods
# after a reset are not stacked); arm-waypoints hands back at its reference changes (k =
# 99 and 199 are not stacked: their steps move the origin; 100 and 200 follow a shift) and
# at its one control fallback (k = 168, seed 3); a path is never stacked
@pytest.mark.parametrize(("scenario", "steps", "taken"), [
    ("arm", 80, 78), ("arm-servo", 80, 78), ("arm-waypoints", 210, 203),
    ("arm-servo-line", 30, 0)])
def test_lane_is_the_runners_own_steps(scenario, steps, taken, monkeypatch) -> None:
    count = {"lane": 0}
    on, loops_on, _ = _run(monkeypatch, scenario, steps, True, count)
    off, loops_off, _ = _run(monkeypatch, scenario, steps, False)
    assert count["lane"] == taken
    assert table_digest(on.table) == table_digest(off.table)
    assert on.summary["containment_rate"] == off.summary["containment_rate"]
    assert on.summary["filter_events"] == off.summary["filter_events"]
    assert _same_loops(loops_on, loops_off)


def test_comparison_sees_one_ulp_in_a_lane_row(monkeypatch) -> None:
    # the checker above fails when the lane holds one stage cost one ulp off
    real = _RowWriter.lane_row

    def off_by_one(self: Any, k: int, *a: Any) -> None:
        if k == 17:
            row = self.lane_scalars[self.pending, 0]
            row[ROW_STAGE] = math.nextafter(row[ROW_STAGE], math.inf)
        real(self, k, *a)

    clean, _, _ = _run(monkeypatch, "arm", 30, True)
    monkeypatch.setattr(_RowWriter, "lane_row", off_by_one)
    planted, _, _ = _run(monkeypatch, "arm", 30, True)
    assert table_digest(planted.table) != table_digest(clean.table)


def _plant_control_fault(monkeypatch: pytest.MonkeyPatch, how: str, at: int) -> None:
    """At step ``at``, loop 1's compiled control reports a status other than optimal
    ("unclean"), or raises after loop 0's ("error"), on whichever path decides it: the
    bank's control call (the runner's own steps, the lane's first) or the lane's fused
    call after step at - 1 (``fused``: that path; else the lane takes the control call)."""
    real_call = LoopBank._control_call
    real_step = lane_kernel.step_packed
    real_lane_step = LoopBank.lane_step
    now: dict[str, Any] = {"k": -1, "bank": None}

    def fault(out: np.ndarray) -> BaseException | None:
        if how == "unclean":
            out[1, 5] = 3.0
            return None
        out[1:, 5] = -1.0  # control_bank's mark of the rows not done
        return ZeroDivisionError("planted")

    def control_call(self: LoopBank, k: int) -> Any:
        got = real_call(self, k)
        if got is None or k != at:
            return got
        out, bad, t0, ms, exc = got
        self.controlled = None
        err = fault(out)
        return (out, 0, t0, math.nan, err) if err is not None else (out, 1, t0, ms, exc)

    def lane_step(self: LoopBank, k: int, *a: Any) -> Any:
        now["k"], now["bank"] = k, self
        return real_lane_step(self, k, *a)

    def step(*a: Any) -> int:
        code = real_step(*a)
        if now["k"] + 1 == at and a[6]:  # the fused call deciding step `at`
            fu = now["bank"]._fused
            st, cnext = fu["st"], fu["Cr"][1 - a[0]]  # its st and the control rows' slot b
            err = fault(cnext)
            if err is not None:
                raise err
            st[1] = 1
        return code

    monkeypatch.setattr(LoopBank, "_control_call", control_call)
    monkeypatch.setattr(LoopBank, "lane_step", lane_step)
    monkeypatch.setattr(lane_kernel, "step_packed", step)


@pytest.mark.parametrize("how", ["unclean", "error"])
@pytest.mark.parametrize("path", ["fused", "control call"])
def test_lane_hands_back_a_control_fallback(how, path, monkeypatch) -> None:
    # loop 1's compiled step at k = 12 not clean, or raising: its controller's fallback
    # decides it (the same in both runs), the runner steps on and the lane takes over again
    _plant_control_fault(monkeypatch, how, 12)
    if path == "control call":  # the lane decides 12 by the bank's control call
        real_fuses = LoopBank.fuses
        monkeypatch.setattr(LoopBank, "fuses", lambda self, k: k != 11 and real_fuses(self, k))
    count = {"lane": 0}
    on, loops_on, _ = _run(monkeypatch, "arm", 30, True, count)
    off, loops_off, _ = _run(monkeypatch, "arm", 30, False)
    assert on.summary["fallbacks"] == off.summary["fallbacks"] == 1
    assert 20 < count["lane"] < 28  # handed back at 12 and taken again after
    assert table_digest(on.table) == table_digest(off.table)
    assert _same_loops(loops_on, loops_off)


@pytest.mark.parametrize("where", ["env", "update"])
def test_lane_hands_back_a_step_it_does_not_take(where, monkeypatch) -> None:
    # the environment does not stack steps 10, 11 and 30; or the bank does not take the
    # update after 15 (each as its contract says: nothing done)
    if where == "env":
        real_env = Environment.step_stacked

        def stacked(self: Environment, U: np.ndarray) -> Any:
            return None if self.k in (10, 11, 30) else real_env(self, U)

        monkeypatch.setattr(Environment, "step_stacked", stacked)
    else:
        real_step = LoopBank.lane_step

        def update(self: LoopBank, k: int, *a: Any) -> Any:
            return None if k == 15 else real_step(self, k, *a)

        monkeypatch.setattr(LoopBank, "lane_step", update)
    count = {"lane": 0}
    on, loops_on, _ = _run(monkeypatch, "arm-servo", 40, True, count)
    off, loops_off, _ = _run(monkeypatch, "arm-servo", 40, False)
    # of the 38 steps from k = 2: env, the runner's own at 10, 11, 30 and 12 (the lane
    # waits a step after 11, the first step of an entry refused); update, at 15
    assert count["lane"] == (34 if where == "env" else 37)
    assert table_digest(on.table) == table_digest(off.table)
    assert _same_loops(loops_on, loops_off)


@pytest.mark.parametrize("error", ["divergence", "interrupt"])
def test_an_error_inside_the_lane_keeps_the_runners_rows(error, monkeypatch) -> None:
    # the environment's step into k = 25 raises (as a plant's divergence check or a
    # second Ctrl-C does): the rows up to 25 (its stage cost NaN) and the error, as the
    # runner's own steps keep them
    def planted(k: int) -> BaseException:
        return (DivergenceError("planted at k=25", k=k) if error == "divergence"
                else RunInterrupted(signal.SIGINT, None))

    real_step, real_stacked = Environment.step, Environment.step_stacked

    def step(self: Environment, *a: Any) -> Any:
        if self.k == 25:
            raise planted(self.k)
        return real_step(self, *a)

    def stacked(self: Environment, U: np.ndarray) -> Any:
        if self.k == 25:
            raise planted(self.k)
        return real_stacked(self, U)

    monkeypatch.setattr(Environment, "step", step)
    monkeypatch.setattr(Environment, "step_stacked", stacked)
    tables = []
    real_close = runner.TableRecorder.close
    for lane in (True, False):
        got: dict[str, Any] = {}

        def close(self: Any, end: Any, got: dict[str, Any] = got) -> None:
            real_close(self, end)
            got["table"], got["summary"] = self.table, self.summary

        with monkeypatch.context() as mp:
            mp.setattr(runner.TableRecorder, "close", close)
            _, loops, exc = _run(monkeypatch, "arm", 40, lane)
        assert exc is not None
        tables.append((table_digest(got["table"]), got["table"].num_rows, str(exc),
                       getattr(exc, "k", None), got["summary"]["status"],
                       [_loop_state(lp) for lp in loops]))
    assert tables[0] == tables[1]
    assert tables[0][1] == 26 * 3  # rows k = 0..25 of three loops


def test_a_w_changed_in_place_is_seen_by_the_lane(monkeypatch) -> None:
    # loop 0's constant W scaled in place during step 20 (a schedule's array mutated): the
    # bank compares W by value every step, on the lane's call as in its control call
    built: list[Any] = []
    real_build = runner.build_loops

    def build(*a: Any, **kw: Any) -> Any:
        loops = real_build(*a, **kw)
        built[:] = loops
        return loops

    def mutate(env: Environment) -> None:
        if env.k == 20:
            built[0].model.W.values[0][...] *= 1.5

    real_step, real_stacked = Environment.step, Environment.step_stacked

    def step(self: Environment, *a: Any) -> Any:
        mutate(self)
        return real_step(self, *a)

    def stacked(self: Environment, U: np.ndarray) -> Any:
        mutate(self)
        return real_stacked(self, U)

    monkeypatch.setattr(runner, "build_loops", build)
    monkeypatch.setattr(Environment, "step", step)
    monkeypatch.setattr(Environment, "step_stacked", stacked)
    digests = []
    for lane in (True, False):
        with monkeypatch.context() as mp:
            if not lane:
                mp.setattr(runner._Lane, "of", classmethod(lambda cls, *a: None))
            res = runner.run("arm", seed=3, steps=40, figures=False, progress=False)
        digests.append(table_digest(res.table))
    assert digests[0] == digests[1]
    # and the change moved the table (the check above is not vacuous)
    with monkeypatch.context() as mp:
        mp.setattr(Environment, "step", real_step)
        mp.setattr(Environment, "step_stacked", real_stacked)
        plain = runner.run("arm", seed=3, steps=40, figures=False, progress=False)
    assert table_digest(plain.table) != digests[0]


@pytest.mark.parametrize("bar", ["drawn", "lines"])
def test_lane_runs_beside_a_progress_bar(bar, monkeypatch, capsys) -> None:
    # a progress bar reads a step's k alone: the lane moves it, the bar reaches the total
    from robq_sim import progress
    from robq_sim.output import recorders

    def drawn(total: int, desc: str, unit: str, enabled: Any = None) -> Any:
        from tqdm import tqdm

        return tqdm(total=total, desc=desc, unit=unit, file=io.StringIO())

    def lines(total: int, desc: str, unit: str, enabled: Any = None) -> Any:
        return progress.LineProgress(total, desc, unit)  # moved step by step

    monkeypatch.setattr(recorders, "progress_bar", drawn if bar == "drawn" else lines)
    count = {"lane": 0}
    real = runner._Lane.run

    def counted(self: Any, k: int, *a: Any) -> Any:
        out = real(self, k, *a)
        count["lane"] += out[0] - k
        return out

    monkeypatch.setattr(runner._Lane, "run", counted)
    shown = []
    real_close = runner.ProgressRecorder.close

    def close(self: Any, end: Any) -> None:
        real_close(self, end)
        shown.append(self.bar.n)

    monkeypatch.setattr(runner.ProgressRecorder, "close", close)
    on = runner.run("arm", seed=3, steps=60, figures=False, progress=True)
    assert count["lane"] == 58
    with monkeypatch.context() as mp:
        mp.setattr(runner._Lane, "of", classmethod(lambda cls, *a: None))
        off = runner.run("arm", seed=3, steps=60, figures=False, progress=False)
    assert table_digest(on.table) == table_digest(off.table)
    assert shown[0] == 60  # every step counted
