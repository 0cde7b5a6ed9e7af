"""The runner keeps the objects alive before a run out of the cyclic collector's scans
while it runs (gc.freeze) and gives them back at the end, however the run ends; a freeze
made by the caller is left as it was."""

from __future__ import annotations

import gc

import pytest
from test_divergence import _doc

import robq_sim.runner as runner_mod
from robq_sim.errors import DivergenceError
from robq_sim.output.recorders import Recorder, StepRecord
from robq_sim.runner import run
from robq_sim.scenarios import parse_scenario


class FreezeSeen(Recorder):
    """Records gc's freeze count at every step."""

    def __init__(self):
        self.counts = []

    def on_step(self, record: StepRecord) -> None:
        self.counts.append(gc.get_freeze_count())


def test_a_run_freezes_while_it_runs_and_unfreezes_after():
    gc.unfreeze()
    seen = FreezeSeen()
    run("paper-example2", seed=1, steps=5, figures=False, progress=False, recorders=[seen])
    assert len(seen.counts) == 6 and all(c > 0 for c in seen.counts)
    assert gc.get_freeze_count() == 0


def test_a_failed_run_unfreezes():
    gc.unfreeze()
    with pytest.raises(DivergenceError):
        run(parse_scenario(_doc([1.0, 0.0])), seed=2, controller="ce", figures=False,
            progress=False)
    assert gc.get_freeze_count() == 0


def test_a_callers_freeze_is_left_alone():
    gc.unfreeze()
    gc.freeze()
    try:
        seen = FreezeSeen()
        run("paper-example2", seed=1, steps=3, figures=False, progress=False, recorders=[seen])
        assert gc.get_freeze_count() > 0  # still frozen (an unfreeze empties it)
    finally:
        gc.unfreeze()


def test_no_freeze_with_the_collector_disabled(monkeypatch):
    gc.unfreeze()
    calls = []
    monkeypatch.setattr(runner_mod.gc, "freeze", lambda: calls.append(1))
    gc.disable()
    try:
        run("paper-example2", seed=1, steps=3, figures=False, progress=False)
    finally:
        gc.enable()
    assert calls == []
