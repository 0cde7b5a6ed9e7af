"""The set-membership filter: containment of the true state, degenerate cases, errors."""

import math

import numpy as np
import pytest

from robq_sim.errors import InconsistentMeasurementError, NotFiniteError, ShapeError
from robq_sim.estimation import SetMembershipFilter
from robq_sim.runner import run
from robq_sim.scenarios import load_scenario


@pytest.mark.parametrize("scenario", ["paper-example1", "paper-example2"])
@pytest.mark.parametrize("noise", ["uniform", "boundary", "truncated-gaussian"])
def test_true_state_always_contained_over_many_seeds(scenario, noise):
    # ce needs no SDP, so 40 seeded runs per case stay cheap; containment is the
    # filter's guarantee whatever the control law (the robust law is checked end to end
    # in test_runner).
    for seed in range(40):
        r = run(scenario, seed=seed, controller="ce", noise=noise, figures=False, progress=False)
        contained = r.table.column("contained").to_numpy(zero_copy_only=False)
        assert contained.all(), f"seed {seed}: first escape at row {int(np.argmin(contained))}"


def test_example1_first_step_has_zero_process_noise():
    sc = load_scenario("paper-example1")
    ax = sc.axes[0]
    assert np.all(ax.W(0) == 0.0)
    f = SetMembershipFilter(ax.xhat0, ax.P0)
    prior, p = f.predict(np.zeros(1), ax.system.A, ax.system.B, ax.W(0))
    # W(0) = 0: the prediction is the exact image A E(xhat0, P0) + B u (p = inf), up to
    # the inflation covering the rounding of A P A' (4e-14 here: 1e-12 is ample).
    assert math.isinf(p)
    np.testing.assert_allclose(prior.shape, ax.system.A @ ax.P0 @ ax.system.A.T, rtol=1e-12)
    y = ax.system.C @ prior.center + 0.5 * math.sqrt(ax.V(1)[0, 0])
    step = f.step(np.zeros(1), y, A=ax.system.A, B=ax.system.B, C=ax.system.C, W=ax.W(0), V=ax.V(1))
    assert step.q > 0 and step.beta > 0
    assert np.all(np.isfinite(step.P))


def _ex2_filter(**kw):
    ax = load_scenario("paper-example2").axes[0]
    return ax, SetMembershipFilter(ax.xhat0, ax.P0, **kw)


def test_inconsistent_measurement_raises_by_default():
    ax, f = _ex2_filter()
    y = np.array([1e3])  # 1 m away from a set of radius ~10 mm
    with pytest.raises(InconsistentMeasurementError, match="inconsistent with the bounds") as ei:
        f.step(np.zeros(1), y, A=ax.system.A, B=ax.system.B, C=ax.system.C, W=ax.W(0), V=ax.V(0))
    assert ei.value.k == 1 and ei.value.beta_min <= 0


def test_inconsistent_measurement_skip_and_inflate_are_recorded():
    ax, f = _ex2_filter(on_inconsistent="skip")
    s = f.step(np.zeros(1), np.array([1e3]), A=ax.system.A, B=ax.system.B, C=ax.system.C,
               W=ax.W(0), V=ax.V(0))
    assert s.event == "skipped" and s.q == 0.0
    ax, f = _ex2_filter(on_inconsistent="inflate")
    s = f.step(np.zeros(1), np.array([40.0]), A=ax.system.A, B=ax.system.B, C=ax.system.C,
               W=ax.W(0), V=ax.V(0))
    assert s.event.startswith("inflated:") and float(s.event.split(":")[1]) > 1.0
    assert s.beta > 0


def test_nan_inputs_are_clear_errors():
    ax, f = _ex2_filter()
    with pytest.raises(NotFiniteError, match="y: expected finite values"):
        f.step(np.zeros(1), np.array([np.nan]), A=ax.system.A, B=ax.system.B, C=ax.system.C,
               W=ax.W(0), V=ax.V(0))
    with pytest.raises(NotFiniteError, match="y: expected finite values"):
        f.step(np.zeros(1), np.array([np.inf]), A=ax.system.A, B=ax.system.B, C=ax.system.C,
               W=ax.W(0), V=ax.V(0), check=False)
    with pytest.raises(NotFiniteError, match="W"):
        f.step(np.zeros(1), np.array([0.0]), A=ax.system.A, B=ax.system.B, C=ax.system.C,
               W=np.full((2, 2), np.nan), V=ax.V(0))
    with pytest.raises(ShapeError, match=r"W: expected \(2, 2\), found \(3, 3\)"):
        f.step(np.zeros(1), np.array([0.0]), A=ax.system.A, B=ax.system.B, C=ax.system.C,
               W=np.eye(3), V=ax.V(0))


def test_singular_P_and_singular_W():
    ax = load_scenario("paper-example2").axes[0]
    f = SetMembershipFilter(np.zeros(2), np.diag([1.0, 0.0]))  # singular P0
    Wsing = np.diag([0.0, 4.0])
    rng = np.random.default_rng(0)
    x = np.array([0.5, 0.0])
    for _ in range(20):
        u = np.zeros(1)
        w = np.array([0.0, 2.0 * rng.uniform(-1, 1)])
        x = ax.system.A @ x + w
        y = ax.system.C @ x + 0.02 * rng.uniform(-1, 1, 1)
        s = f.step(u, y, A=ax.system.A, B=ax.system.B, C=ax.system.C, W=Wsing, V=ax.V(0))
        assert np.all(np.isfinite(s.P))
        assert f.estimate.contains(x)


def test_bad_options_named():
    with pytest.raises(ValueError, match="on_inconsistent: expected"):
        SetMembershipFilter(np.zeros(2), np.eye(2), on_inconsistent="ignore")
    with pytest.raises(ValueError, match="criterion: expected"):
        SetMembershipFilter(np.zeros(2), np.eye(2), criterion="area")
