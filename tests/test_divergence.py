"""Divergence: a state, estimate or P beyond 1/sqrt(eps) x the problem's scale, or a
non-finite value, stops the run with DivergenceError at that step; the rows are kept."""

from __future__ import annotations

import json
import math

import numpy as np
import pyarrow.parquet as pq
import pytest

import robq_sim.plants.linear as lin
import robq_sim.runner as runner_mod
from robq_sim.errors import DivergenceError
from robq_sim.runner import DIVERGENCE_FACTOR, run
from robq_sim.scenarios import parse_scenario


def _doc(C, scale=1.0, steps=80):
    """A = diag(5, 0.5), B = 0: the first state grows 5x per step, nothing can stop it.
    ``scale`` multiplies every length (xhat0, the square roots of P0, W, V)."""
    c2 = scale * scale
    return {
        "steps": steps, "dt": 0.01,
        "system": {"A": [[5.0, 0.0], [0.0, 0.5]], "B": [[0.0], [0.0]], "C": [C]},
        "cost": {"Q": [[0.001, 0.0], [0.0, 0.001]], "R": [[1.0]]},
        "bounds": {"W": [[9.0 * c2, 0.0], [0.0, 25.0 * c2]], "V": [[4e-4 * c2]]},
        "initial": {"xhat": [2.0 * scale, 10.0 * scale], "P": [[100.0 * c2, 0.0], [0.0, 100.0 * c2]]},
    }


def _run_diverging(tmp_path, doc, name):
    out = tmp_path / name
    with pytest.raises(DivergenceError) as info:
        run(parse_scenario(doc), seed=2, controller="ce", out=out, figures=False, progress=False)
    t = pq.read_table(out / "trajectory.parquet")
    s = json.loads((out / "summary.json").read_text())
    return info.value, t, s


def test_unstable_state_is_divergence_with_its_step_and_rows_kept(tmp_path):
    err, t, s = _run_diverging(tmp_path, _doc([1.0, 0.0]), "x")
    # S = max(|xhat0|, sqrt(P0_ii), sqrt(W_ii)) = 10
    limit = DIVERGENCE_FACTOR * 10.0
    assert "max |x|" in str(err) and f"{limit:.3g}" in str(err)
    assert err.k is not None and f"at k={err.k}:" in str(err)
    assert s["status"].startswith("error: DivergenceError: axis x: diverged at k=")
    # rows 0..k-1 kept, all in bound; the step that left the bound is the next one
    assert t.column("k").to_pylist() == list(range(err.k))
    x0 = np.abs(t.column("x_0").to_numpy())
    assert np.all(x0 <= limit) and x0[-1] * 5.0 > limit / 2  # it was on its way out
    assert err.k < 20  # long before the SDP or the filter break down (it said "ok" at 1.6e21)


def test_unobserved_unstable_direction_is_divergence_of_P(tmp_path):
    err, t, _ = _run_diverging(tmp_path, _doc([0.0, 1.0]), "p")
    # the state and P grow together (5^k and 25^k); whichever leaves first is named
    assert "sqrt(max P_ii)" in str(err) or "max |x|" in str(err)
    P00 = t.column("P_0_0").to_numpy()
    assert np.all(np.sqrt(P00) <= DIVERGENCE_FACTOR * 10.0)


def test_the_bound_scales_with_the_problem(tmp_path):
    # the same problem in units 1e-6 and 1e6 as large: the same step diverges
    ks = []
    for i, scale in enumerate((1.0, 1e-6, 1e6)):
        err, _, _ = _run_diverging(tmp_path, _doc([1.0, 0.0], scale), f"s{i}")
        ks.append(err.k)
    assert ks[0] == ks[1] == ks[2]


def test_non_finite_state_is_divergence(tmp_path, monkeypatch):
    class NaNPlant(lin.LinearPlant):
        def step(self, us, ws):
            super().step(us, ws)
            self.calls = getattr(self, "calls", 0) + 1
            if self.calls == 4:
                self._x[0] = self._x[0] * math.nan

    monkeypatch.setattr(runner_mod, "build_plant", lambda sc, noise, seed: NaNPlant(
        [lin.LinearModel(a.name, a.system, a.W, a.V) for a in sc.axes], noise))  # type: ignore[misc]
    out = tmp_path / "nan"
    with pytest.raises(DivergenceError, match=r"axis x: diverged at k=4: x is not finite"):
        run("paper-example2", seed=1, controller="ce", out=out, figures=False, progress=False)
    t = pq.read_table(out / "trajectory.parquet")
    assert t.column("k").to_pylist() == [0, 1, 2, 3]
    assert np.all(np.isfinite(t.column("x_0").to_numpy()))


def test_stable_runs_are_far_from_the_bound():
    # a stabilised run stays within a few orders of the problem's scale (no false alarm)
    r = run("paper-example2", seed=3, steps=200, figures=False, progress=False)
    x = np.abs(np.stack([r.table.column(f"x_{i}").to_numpy() for i in range(2)]))
    assert r.summary["status"] == "ok" and float(x.max()) < 1e3 * 10.0
