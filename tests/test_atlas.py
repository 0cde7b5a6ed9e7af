"""The atlas' statistics, verdicts and baselines, on data whose answer is known."""

from __future__ import annotations

import numpy as np
import pytest

from robq_sim.control.base import ControlStep
from robq_sim.decoupling.atlas import (
    ATLAS_CRITERIA,
    atlas_entries,
    controllers_table,
    paired_ci,
    sensitivity,
)
from robq_sim.decoupling.baselines import HoldController, IntegratingLaw, TrackerPD, tune_pd
from robq_sim.decoupling.w_margin import held_out_margin
from robq_sim.errors import ConfigError, InputError


def test_paired_ratio_of_a_constant_factor_is_exact():
    """Pairing: controller b costs exactly 2x a on every seed while the seeds themselves vary
    by 100x; the paired ratio's CI is [2, 2] (to rounding), the unpaired means' CIs are wide.
    Shuffling b's seeds (breaking the pairing) widens the ratio's CI: the test would fail
    on an unpaired bootstrap."""
    rng = np.random.default_rng(0)
    a = np.exp(rng.uniform(0, np.log(100.0), 20))
    out = paired_ci({"ref": a, "b": 2.0 * a}, reference="ref")
    lo, hi = out["b"]["ratio_ci95"]
    assert lo == pytest.approx(2.0, rel=1e-12) and hi == pytest.approx(2.0, rel=1e-12)
    assert out["b"]["ci95"][1] / out["b"]["ci95"][0] > 1.5
    shuffled = paired_ci({"ref": a, "b": 2.0 * rng.permutation(a)}, reference="ref")
    lo2, hi2 = shuffled["b"]["ratio_ci95"]
    assert hi2 - lo2 > 0.1


@pytest.mark.parametrize("scale", [1e-8, 1.0, 1e8])
def test_paired_ci_covers_the_mean_at_any_scale(scale):
    rng = np.random.default_rng(1)
    x = scale * rng.uniform(1.0, 2.0, 25)
    e = paired_ci({"ref": x}, reference="ref")["ref"]
    assert e["ci95"][0] <= e["mean"] <= e["ci95"][1]
    assert e["mean"] == pytest.approx(float(np.mean(x)), rel=1e-12)
    assert e["ratio"] == pytest.approx(1.0)


def test_paired_ci_drops_a_failed_seed_from_every_controller():
    out = paired_ci({"ref": [1.0, 2.0, np.nan, 4.0], "b": [1.0, 2.0, 3.0, 4.0]}, reference="ref")
    assert out["b"]["n"] == 3 and out["b"]["mean"] == pytest.approx(7.0 / 3.0)


def _run(j_task, rms, cont=1.0, seed=0):
    return {"J_o_task": j_task, "J_o_paper": j_task / 10, "rms_um": rms, "max_um": 2 * rms,
            "containment_rate": cont, "offset_um": [rms, 0.0, 0.0], "x0_um": [rms, 1.0, 1.0], "status": "ok"}


def _doc(coupling_low, wmax, dec_rms, cpl_rms, cont=1.0):
    f = [0.1, 1.0, 2.0, 10.0]
    sp = {"freq_hz": f, "max_relative_pct": [coupling_low, coupling_low, coupling_low, 99.0]}
    pose = {"name": "home", "region": "grid", "status": "ok", "coupling_spectrum": sp,
            "axes": {n: {"W_validation_max": wmax} for n in "XYZ"}}
    runs = {"robust-decoupled": [_run(r, r, cont) for r in dec_rms],
            "robust-coupled": [_run(r, r) for r in cpl_rms]}
    return {"poses": [pose], "closed_loop_cases": [{"region": "grid", "controllers": controllers_table(runs)}]}


def test_atlas_verdict_flips_on_each_criterion():
    base = np.linspace(1.0, 2.0, 20)

    def verdict(**kw):
        d = _doc(**{"coupling_low": 5.0, "wmax": 0.5, "dec_rms": base, "cpl_rms": base, **kw})
        return next(r for r in atlas_entries("ur5/joint-pd", d) if r["region"] == "grid")

    good = verdict()
    assert good["verdict"] == "holds" and good["statistics"]["cost_ratio"] == pytest.approx(1.0)
    assert verdict(coupling_low=12.0)["verdict"] == "does not hold"
    assert verdict(wmax=1.3)["verdict"] == "does not hold"
    assert verdict(cont=0.99)["verdict"] == "does not hold"
    assert verdict(dec_rms=2.0 * base)["verdict"] == "does not hold"  # cost and accuracy 2x
    shoulder = next(r for r in atlas_entries("ur5/joint-pd", _doc(5.0, 0.5, base, base)) if r["region"] == "shoulder")
    assert shoulder["verdict"] == "not measured"


def test_sensitivity_flips_where_the_statistic_is():
    base = np.linspace(1.0, 2.0, 20)
    rows = atlas_entries("ur5/joint-pd", _doc(12.0, 0.5, base, base))
    sens = [s for s in sensitivity(rows) if s["region"] == "grid" and s["criterion"] == "coupling_low_band_pct"]
    (s,) = sens
    assert s["flips_at"] == pytest.approx(12.0)
    # 10 % x 1.25 = 12.5 > 12: passes; x 1 = 10: fails
    assert s["criterion_by_factor"]["1.25"] == "pass" and s["criterion_by_factor"]["1"] == "fail"
    assert s["verdict_by_factor"]["2"] == "holds" and s["verdict_by_factor"]["1"] == "does not hold"
    assert set(ATLAS_CRITERIA) == {x["criterion"] for x in sensitivity(rows) if x["region"] == "grid"}


def test_a_rate_threshold_is_capped_at_one():
    """A containment rate of 1 passes at every factor (a scaled threshold above 1 could not
    be reached); 0.9 fails at x1 and passes at x0.8 (threshold 0.8)."""
    base = np.linspace(1.0, 2.0, 20)
    for cont, want in ((1.0, {"0.5": "pass", "0.8": "pass", "1": "pass", "1.25": "pass", "2": "pass"}),
                       (0.9, {"0.5": "pass", "0.8": "pass", "1": "fail", "1.25": "fail", "2": "fail"})):
        rows = atlas_entries("ur5/joint-pd", _doc(5.0, 0.5, base, base, cont=cont))
        (s,) = [x for x in sensitivity(rows) if x["region"] == "grid" and x["criterion"] == "containment_rate"]
        assert s["criterion_by_factor"] == want
        assert s["threshold_by_factor"] == {"0.5": 0.5, "0.8": 0.8, "1": 1.0, "1.25": 1.0, "2": 1.0}


@pytest.mark.parametrize("scale", [1e-8, 1.0, 1e8])
def test_held_out_margin_on_a_known_set(scale):
    """Residuals uniform in a known 3-D ball (held-out ones from the same law): c_1 is the
    held-out max of d' W_data^-1 d, below 1.2 for 4000 fit points (the fit's extreme points
    reach within a few % of the ball); held-out points from a ball 1.5x as large need c_1
    above 1.5^2 / 1.1 (fails the 1.2 margin). Scale invariant (the ratio is)."""
    rng = np.random.default_rng(3)

    def ball(n, r):
        g = rng.standard_normal((n, 3))
        g /= np.linalg.norm(g, axis=1, keepdims=True)
        return scale * r * g * rng.random((n, 1)) ** (1 / 3)

    fit = ball(4000, 1.0)
    same = held_out_margin(fit, ball(1000, 1.0), margin_in_use=1.2)
    assert same["c"]["1.0"] < 1.2 and same["margin_covers_ci"] is True
    assert same["c"]["0.99"] <= same["c"]["1.0"] and same["dimension"] == 3
    big = held_out_margin(fit, ball(1000, 1.5), margin_in_use=1.2)
    assert big["c"]["1.0"] > 1.5**2 / 1.1 and big["margin_covers_ci"] is False
    with pytest.raises(InputError, match="D_val"):
        held_out_margin(fit, fit[:10])


def _step(y, m=1, k=1):
    return ControlStep(k=k, xhat=np.zeros(2), P=np.eye(2), W=np.eye(2), A=np.eye(2), B=np.ones((2, 1)),
                       Q=np.eye(2), R=np.eye(1), y=None if y is None else np.array([y]), C=np.array([[1.0, 0.0]]),
                       V=np.eye(1))


def test_hold_and_pd_laws():
    assert HoldController().control(_step(3.0)).u.tolist() == [0.0]
    pd = TrackerPD(0.5, 0.01, 0.01)
    assert pd.control(_step(np.nan, k=0)).u.tolist() == [0.0]  # no reading yet
    assert pd.control(_step(2.0)).u[0] == pytest.approx(-1.0)  # P only: no previous reading
    assert pd.control(_step(3.0)).u[0] == pytest.approx(-1.5 - 0.01 * 1.0 / 0.01)
    with pytest.raises(InputError, match="kp"):
        TrackerPD(-1.0, 0.0, 0.01)


def test_integrator_option_pulls_against_the_offset():
    law = IntegratingLaw(HoldController(), steps=10)
    s = ControlStep(k=1, xhat=np.array([1.0, 0.0]), P=np.eye(2), W=np.eye(2), A=np.eye(2), B=np.ones((2, 1)),
                    Q=np.eye(2), R=np.eye(1))
    us = [law.control(s).u[0] for _ in range(3)]
    assert us == pytest.approx([0.0, -0.1, -0.2])
    with pytest.raises(InputError, match="steps"):
        IntegratingLaw(HoldController(), steps=0)


def test_pd_rule_picks_feedback_without_noise_and_none_under_heavy_noise():
    """On x(k+1) = A x + B u with A = [[0.95, 0.01], [0, 0.9]]: the rule's cost falls with kp
    when readings are exact (the start offset is corrected) and the rule picks kp = kd = 0
    when the reading's error dwarfs the start set."""
    from robq_sim.identify import zoh_axis

    A, B = zoh_axis(700.0, 40.0, 0.01)
    clean = tune_pd([(A, B)], 0.01, 1e-9, np.diag([1.0, 25.0]), 200)
    assert clean.kp > 0
    noisy = tune_pd([(A, B)], 0.01, 50.0, np.diag([1e-6, 1e-6]), 200)
    assert noisy.kp == 0.0 and noisy.kd == 0.0


def test_atlas_slice_names_are_checked():
    from robq_sim.decoupling.joint_servo import _names

    assert _names(None, ("ur5",), "robots") == ("ur5",)
    with pytest.raises(ConfigError, match="--robots: expected some of"):
        _names(["kuka"], ("ur5",), "robots")


def test_atlas_estimate_counts_every_task():
    """The estimate's counts equal the tasks the plan makes (poses + payload poses, the
    controllers x seeds at each closed-loop pose, both transfer runs per seed)."""
    from robq_sim.decoupling.joint_servo import ATLAS_SEEDS, atlas_plans, estimate

    plans = atlas_plans(("ur5",), ("joint-pd",), quick=True)
    est = estimate(plans, 2)
    assert est["tasks"]["pose"] == 3
    assert est["tasks"]["closed"] == len(ATLAS_SEEDS) * len(plans[0].controllers) >= 20 * 6
    assert est["tasks"]["transfer"] == 2 * 2 * 5
    assert est["wall_s"] > est["core_s"] / 2


def test_robust_law_keeps_an_offset_under_the_papers_weights():
    """The mechanism docs/atlas.md states, on the shipped arm-servo scenario's Z axis
    (a, b, W identified at home): with the paper's weights (Q = 0.001 I, R = 1) Theorem 1's
    law answers an offset xhat = (0.1 mm, 0) with u = xhat (it keeps it), and its certified
    one-step bound equals a sampled worst case (40,000 points on the product of the two
    unit spheres, where the maximum of a convex quadratic over the balls lies) within 1e-3
    relative (sampling falls short of the maximum, never above it); with the task weights and
    the paper's W it pulls back (u < 0)."""
    from robq_sim.control import make_controller
    from robq_sim.decoupling.baselines import TASK_Q
    from robq_sim.identify import zoh_axis
    from robq_sim.linalg import sqrt_factor

    A, B = zoh_axis(1835.653722695667, 59.71727201825681, 0.01)
    W = np.array([[0.032469926004366156, 5.564929183436929], [5.564929183436929, 1051.30951299341]])
    P = np.diag([1.0, 25.0])
    xh = np.array([0.1, 0.0])
    ctrl = make_controller("robust", "fast", "clarabel")
    res = ctrl.control(ControlStep(k=1, xhat=xh, P=P, W=W, A=A, B=B, Q=1e-3 * np.eye(2), R=np.eye(1)))
    assert res.u[0] == pytest.approx(0.1, rel=2e-2)
    rng = np.random.default_rng(0)
    K = np.hstack([sqrt_factor(W), A @ sqrt_factor(P)])
    s = rng.standard_normal((40000, 4))
    s[:, :2] /= np.linalg.norm(s[:, :2], axis=1, keepdims=True)
    s[:, 2:] /= np.linalg.norm(s[:, 2:], axis=1, keepdims=True)
    xn = (A @ xh + B[:, 0] * res.u[0])[None] + s @ K.T
    sampled = float(np.max(1e-3 * np.sum(xn * xn, axis=1))) + float(res.u[0] ** 2)
    assert sampled <= res.bound * (1 + 1e-9) and sampled >= res.bound * (1 - 1e-3)
    pull = ctrl.control(ControlStep(k=1, xhat=xh, P=P, W=np.diag([9.0, 25.0]), A=A, B=B, Q=TASK_Q, R=np.eye(1)))
    assert pull.u[0] < 0
