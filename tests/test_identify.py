"""robq_sim.identify: excitation design, per-axis and coupled fits, W from residuals, output.

Every experiment here is a synthetic linear plant with known parameters, simulated through
the exact ZOH with bounded uniform noise of the sizes below, from fixed seeds.
"""

from __future__ import annotations

import json
import math
import tomllib
from importlib import resources

import numpy as np
import pytest
from scipy.linalg import expm

from robq_sim.errors import ConfigError, InputError, NotFiniteError, ShapeError
from robq_sim.identify import (
    DEFAULT_MARGIN,
    Record,
    axis_record,
    covering_centred_ellipsoid,
    fit_axis,
    fit_coupled,
    fit_disturbance_bound,
    identification_json,
    identified_scenario,
    min_volume_centred_ellipsoid,
    multisine,
    one_step_residuals,
    prbs,
    quad_form,
    scenario_toml,
    split_record,
    write_identified_scenario,
    zoh_axis,
)
from robq_sim.identify.excitation import PRBS_HALF_POWER
from robq_sim.scenarios import load_scenario, parse_scenario

T = 0.01  # s, the control period
PAPER = {"X": (1172.5, 46.2), "Y": (536.8, 38.9), "Z": (2285.8, 132.2)}  # (a 1/s^2, b 1/s)
# Noise sizes (uniform, independent per component and step):
# process noise |w| <= 1 um on the position and 0.1 mm/s on the velocity per step;
# measurement noise on the recorded states |v| <= 1 um and 0.01 mm/s (the plant's own state
# read-out, not the 20 um tracker).
W_BOUND = np.array([1e-3, 0.1])
V_BOUND = np.array([1e-3, 0.01])
AMPLITUDE_MM = 2.0
BAND_HZ = (0.2, 15.0)  # covers sqrt(a) / 2 pi = 3.7 ... 7.6 Hz with a decade of margin below
N_PERIOD, PERIODS = 500, 8  # 5 s periods (0.2 Hz lines), 40 s in all


def _record(A, B, u, seed, w_bound=W_BOUND):
    """States of x(k+1) = A x + B u + w from rest, plus measurement noise; n = 2 per axis."""
    rng = np.random.default_rng(seed)
    n = A.shape[0]
    wb, vb = np.tile(w_bound, n // 2), np.tile(V_BOUND, n // 2)
    x = np.zeros((u.shape[0] + 1, n))
    for k in range(u.shape[0]):
        x[k + 1] = A @ x[k] + B @ u[k] + rng.uniform(-1.0, 1.0, n) * wb
    return Record(x + rng.uniform(-1.0, 1.0, x.shape) * vb, u)


def _axis_excitation(**kw):
    return multisine(N_PERIOD, T, AMPLITUDE_MM, BAND_HZ, periods=PERIODS, m=1, **kw)


@pytest.fixture(scope="module")
def axis_fits():
    ex = _axis_excitation()
    out = {}
    for i, (name, (a, b)) in enumerate(PAPER.items()):
        A, B = zoh_axis(a, b, T)
        out[name] = (fit_axis(_record(A, B, ex.signal, 10 + i), T), A, B)
    return ex, out


# --------------------------------------------------------------------------- per-axis fit
@pytest.mark.parametrize("name", list(PAPER))
def test_axis_fit_recovers_paper_ab_within_0p1_pct(axis_fits, name):
    _, fits = axis_fits
    f, _, _ = fits[name]
    a, b = PAPER[name]
    err_a, err_b = abs(f.a / a - 1.0), abs(f.b / b - 1.0)
    assert err_a < 1e-3 and err_b < 1e-3, (name, err_a, err_b)
    # The reported standard errors are honest: the errors are within 4 of them.
    assert abs(f.a - a) < 4.0 * f.stderr[0] and abs(f.b - b) < 4.0 * f.stderr[1]
    # Held-out free-run quality at the noise level: NRMSE ~ noise RMS / signal RMS ~ 0.5 %.
    assert f.quality_validation.nrmse < 0.01 and f.quality_validation.vaf_pct > 99.99
    assert f.quality_validation.samples == round(0.3 * N_PERIOD * PERIODS)


def test_axis_fit_simulation_error_also_within_0p1_pct():
    a, b = PAPER["Y"]  # the least damped, slowest axis: the largest standard errors
    A, B = zoh_axis(a, b, T)
    f = fit_axis(_record(A, B, _axis_excitation().signal, 20), T, criterion="simulation")
    assert f.criterion == "simulation"
    assert abs(f.a / a - 1.0) < 1e-3 and abs(f.b / b - 1.0) < 1e-3


def test_axis_fit_from_prbs_and_from_simultaneous_three_axis_excitation():
    """PRBS (4000 steps, 2 mm, 30 ms bits) on one axis, and the interleaved three-axis
    multisine on a decoupled three-axis plant read per axis: both within 0.1 %."""
    a, b = PAPER["X"]
    A, B = zoh_axis(a, b, T)
    ex = prbs(N_PERIOD * PERIODS, T, AMPLITUDE_MM, 3, m=1, seed=2)
    f = fit_axis(_record(A, B, ex.signal, 23), T)
    assert abs(f.a / a - 1.0) < 1e-3 and abs(f.b / b - 1.0) < 1e-3
    blocks = [zoh_axis(a_, b_, T) for a_, b_ in PAPER.values()]
    A3 = np.zeros((6, 6))
    B3 = np.zeros((6, 3))
    for i, (Ai, Bi) in enumerate(blocks):
        A3[2 * i:2 * i + 2, 2 * i:2 * i + 2], B3[2 * i:2 * i + 2, i:i + 1] = Ai, Bi
    ex3 = multisine(N_PERIOD, T, AMPLITUDE_MM, BAND_HZ, periods=PERIODS, m=3)
    r3 = _record(A3, B3, ex3.signal, 24)
    for i, (a_, b_) in enumerate(PAPER.values()):
        fi = fit_axis(axis_record(r3, i), T)
        assert abs(fi.a / a_ - 1.0) < 1e-3 and abs(fi.b / b_ - 1.0) < 1e-3


def test_axis_fit_is_exact_without_noise_and_deterministic():
    a, b = PAPER["Z"]
    A, B = zoh_axis(a, b, T)
    u = _axis_excitation().signal[:1000]
    x = np.zeros((1001, 2))
    for k in range(1000):
        x[k + 1] = A @ x[k] + B[:, 0] * u[k]
    f = fit_axis(Record(x, u), T)
    # Noise-free data: only rounding remains (the solver's tolerances are 1e-14 relative).
    assert abs(f.a / a - 1.0) < 1e-9 and abs(f.b / b - 1.0) < 1e-9
    g = fit_axis(Record(x, u), T)
    assert (f.a, f.b) == (g.a, g.b)


def test_axis_fit_detects_wrong_model_structure():
    """Tamper: data from the paper's forward-Euler model is not the ZOH model; the
    recovered (a, b) then miss by far more than 0.1 %, so the check above can fail."""
    a, b = PAPER["X"]
    A = np.array([[1.0, T], [-a * T, 1.0 - b * T]])
    B = np.array([[0.0], [a * T]])
    f = fit_axis(_record(A, B, _axis_excitation().signal, 21), T)
    assert abs(f.a / a - 1.0) > 1e-2 or abs(f.b / b - 1.0) > 1e-2


def test_axis_fit_uses_stated_holdout_and_explicit_validation():
    a, b = PAPER["Z"]
    A, B = zoh_axis(a, b, T)
    r = _record(A, B, _axis_excitation().signal, 22)
    fit_part, val_part = split_record(r, 0.3)
    assert fit_part.n_steps == 2800 and val_part.n_steps == 1200
    assert np.array_equal(fit_part.states[-1], val_part.states[0])
    f1 = fit_axis(r, T)
    f2 = fit_axis(fit_part, T, validation=val_part)
    assert f1.a == f2.a and f1.b == f2.b
    assert f1.residuals_fit.shape == (2800, 2) and f1.residuals_validation.shape == (1200, 2)


# --------------------------------------------------------------------------- coupled model
def _coupled_plant():
    """Three paper axes coupled in the acceleration: axis i gets K_ij a_i (u_j - x_j) and
    -K_ij b_i / 2 x_j' from axis j (1-5 % couplings), sampled by the exact ZOH."""
    K = np.array([[0.0, 0.05, -0.02], [0.03, 0.0, 0.04], [-0.01, 0.02, 0.0]])
    Ac, Bc = np.zeros((6, 6)), np.zeros((6, 3))
    for i, (a, b) in enumerate(PAPER.values()):
        Ac[2 * i, 2 * i + 1] = 1.0
        Ac[2 * i + 1, 2 * i], Ac[2 * i + 1, 2 * i + 1], Bc[2 * i + 1, i] = -a, -b, a
        for j in range(3):
            if j != i:
                Ac[2 * i + 1, 2 * j] -= K[i, j] * a
                Ac[2 * i + 1, 2 * j + 1] -= 0.5 * K[i, j] * b
                Bc[2 * i + 1, j] += K[i, j] * a
    M = np.zeros((9, 9))
    M[:6, :6], M[:6, 6:] = Ac, Bc
    E = expm(M * T)
    return E[:6, :6], E[:6, 6:]


@pytest.fixture(scope="module")
def coupled():
    A, B = _coupled_plant()
    ex = multisine(N_PERIOD, T, AMPLITUDE_MM, BAND_HZ, periods=PERIODS, m=3)
    return A, B, fit_coupled(_record(A, B, ex.signal, 30))


def test_coupled_fit_recovers_off_diagonal_terms(coupled):
    A, B, c = coupled
    assert c.A.shape == (6, 6) and c.B.shape == (6, 3)
    # Tolerance: least squares with noise independent of the regressors is unbiased and its
    # error is ~ N(0, stderr^2) per entry; 5 standard errors over the 54 entries is a tail
    # probability ~3e-5. The standard errors must be small against the coupling itself, or
    # that check would be empty: below 2 % of each true off-diagonal B entry.
    assert np.max(np.abs(c.A - A) / c.stderr_A) < 5.0
    assert np.max(np.abs(c.B - B) / c.stderr_B) < 5.0
    for i in range(3):
        for j in range(3):
            if i != j:
                assert c.stderr_B[2 * i + 1, j] < 0.02 * abs(B[2 * i + 1, j])
    # The relative block norms match the true plant's (to the same statistical accuracy).
    _, Br_true = _ratios(A, B)
    assert np.allclose(c.B_ratio, Br_true, rtol=0.02)
    assert c.quality_validation.nrmse < 0.01


def _ratios(A, B):
    Ar, Br = np.zeros((3, 3)), np.zeros((3, 3))
    for i in range(3):
        for j in range(3):
            Ar[i, j] = np.linalg.norm(A[2 * i:2 * i + 2, 2 * j:2 * j + 2], 2) / np.linalg.norm(
                A[2 * i:2 * i + 2, 2 * i:2 * i + 2], 2)
            Br[i, j] = np.linalg.norm(B[2 * i:2 * i + 2, j]) / np.linalg.norm(B[2 * j:2 * j + 2, j])
    return Ar, Br


def test_coupled_check_fails_on_the_decoupled_truth(coupled):
    """Tamper: against the block-diagonal (decoupled) plant the same 5-sigma check fails,
    so the test above does see the coupling."""
    A, B, c = coupled
    mask = np.kron(np.eye(3), np.ones((2, 1)))
    Bdec = B * mask
    assert np.max(np.abs(c.B - Bdec) / c.stderr_B) > 50.0


def test_coupled_fit_needs_every_axis_excited():
    A, B = _coupled_plant()
    ex = multisine(N_PERIOD, T, AMPLITUDE_MM, BAND_HZ, m=3, active=(0,))
    r = _record(A, B, ex.signal, 31)
    # Only u_0 moves: the regressor [x, u] lacks u_1, u_2 (rank 7 of 9).
    with pytest.raises(InputError, match=r"^data: expected states and commands that vary independently"):
        fit_coupled(Record(r.states, r.inputs))
    # Pooling the three per-axis experiments identifies the model.
    recs = [_record(A, B, multisine(N_PERIOD, T, AMPLITUDE_MM, BAND_HZ, m=3, active=(j,),
                                    periods=4).signal, 32 + j) for j in range(3)]
    c = fit_coupled(recs)
    assert np.max(np.abs(c.B - B) / c.stderr_B) < 5.0


# --------------------------------------------------------------------------- W
@pytest.mark.parametrize("name", list(PAPER))
def test_w_contains_fit_residuals_and_fresh_data(axis_fits, name):
    _, fits = axis_fits
    f, A, B = fits[name]
    wb = fit_disturbance_bound(f.residuals_fit, f.residuals_validation)
    assert wb.margin == DEFAULT_MARGIN and wb.rank == 2
    q_fit = quad_form(f.residuals_fit, wb.W)
    assert np.all(q_fit <= 1.0 / DEFAULT_MARGIN * (1.0 + 1e-12))  # every fit residual inside
    assert wb.fit_max == pytest.approx(1.0 / DEFAULT_MARGIN, rel=1e-9)  # the MVEE touches
    assert wb.validation_max is not None and wb.validation_max <= 1.0
    # Fresh record: other phases, other noise seed, same bounds.
    fresh = _record(A, B, _axis_excitation(phases="random", seed=5).signal, 40)
    assert np.max(quad_form(one_step_residuals(fresh, f.A, f.B), wb.W)) <= 1.0


def test_w_validation_detects_a_larger_disturbance(axis_fits):
    """Tamper: fresh data whose process noise is 1.5x the bound the W was fitted under
    must show validation max > 1 (so the <= 1 check above can fail)."""
    _, fits = axis_fits
    f, A, B = fits["X"]
    wb = fit_disturbance_bound(f.residuals_fit)
    big = _record(A, B, _axis_excitation(phases="random", seed=6).signal, 41, w_bound=1.5 * W_BOUND)
    assert np.max(quad_form(one_step_residuals(big, f.A, f.B), wb.W)) > 1.0


def test_mvee_agrees_with_cvxpy_log_det():
    import cvxpy as cp

    rng = np.random.default_rng(7)
    D = rng.uniform(-1.0, 1.0, (300, 2)) @ np.array([[2.0, 0.3], [0.0, 0.5]])
    e = min_volume_centred_ellipsoid(D)
    X = cp.Variable((2, 2), PSD=True)
    prob = cp.Problem(cp.Maximize(cp.log_det(X)), [cp.sum(cp.multiply(D @ X, D), axis=1) <= 1.0])
    prob.solve(solver="CLARABEL")
    # Khachiyan stops at a relative gap of 1e-7 in d' S^-1 d; Clarabel at ~1e-8: log det
    # agree to ~1e-6.
    assert np.linalg.slogdet(e.W)[1] == pytest.approx(-np.linalg.slogdet(X.value)[1], abs=1e-6)
    q = quad_form(D, e.W)
    assert np.all(q <= 1.0) and e.support >= 2
    # Tight: shrinking W by one part in 10^6 leaves a support point outside.
    assert np.max(quad_form(D, e.W * (1.0 - 1e-6))) > 1.0


def test_mvee_degenerate_points_give_thin_positive_definite_w():
    rng = np.random.default_rng(8)
    D = rng.uniform(-1.0, 1.0, (100, 1)) @ np.array([[1.0, 2.0]])  # all on one line
    e = min_volume_centred_ellipsoid(D)
    ev = np.linalg.eigvalsh(e.W)
    assert e.rank == 1 and ev[0] > 0.0 and ev[0] < 1e-10 * ev[1]
    assert np.all(quad_form(D, e.W) <= 1.0)


def test_covering_ellipsoid_contains_each_shape():
    def worst(Ws, W):
        return max(float(np.max(np.linalg.eigvalsh(
            np.linalg.cholesky(Wi).T @ np.linalg.solve(W, np.linalg.cholesky(Wi))))) for Wi in Ws)

    Ws = [np.diag([1.0, 4.0]), np.array([[4.0, 0.5], [0.5, 1.0]])]
    W = covering_centred_ellipsoid(Ws)
    assert worst(Ws, W) <= 1.0  # contains each, on the computed numbers
    assert worst(Ws, W * (1.0 - 1e-5)) > 1.0  # and touches: no uniform shrink keeps it
    assert np.linalg.det(W) < np.linalg.det(Ws[0] + Ws[1])  # W1 + W2 is a cover; this is smaller
    # Known answer: the two orthogonal ellipses with semi-axes (1, 2) and (2, 1) -> circle r = 2
    # (the solver's accuracy, ~1e-8 relative).
    assert np.allclose(covering_centred_ellipsoid([np.diag([1.0, 4.0]), np.diag([4.0, 1.0])]),
                       4.0 * np.eye(2), rtol=1e-6)


# --------------------------------------------------------------------------- excitation
def test_multisine_band_amplitude_flatness_and_orthogonality():
    ex = multisine(N_PERIOD, T, AMPLITUDE_MM, BAND_HZ, periods=2, m=3)
    assert ex.signal.shape == (2 * N_PERIOD, 3) and ex.kind == "multisine" and ex.T == T
    assert np.allclose(np.max(np.abs(ex.signal), axis=0), AMPLITUDE_MM, rtol=0, atol=1e-12)
    assert BAND_HZ[0] <= ex.band_hz[0] < ex.band_hz[1] <= BAND_HZ[1]
    assert ex.band_rad_s == pytest.approx((2 * math.pi * ex.band_hz[0], 2 * math.pi * ex.band_hz[1]))
    period = ex.signal[:N_PERIOD]
    F = np.abs(np.fft.rfft(period, axis=0))
    freqs = np.fft.rfftfreq(N_PERIOD, T)
    lines = []
    for col in range(3):
        on = np.isin(np.round(freqs, 9), np.round(ex.lines_hz[col], 9))
        assert on.sum() == ex.lines_hz[col].size
        # flat amplitude spectrum on its lines, nothing elsewhere (rounding only)
        assert np.ptp(F[on, col]) < 1e-9 * F[on, col].max()
        assert F[~on, col].max() < 1e-9 * F[on, col].max()
        lines.append(set(np.flatnonzero(on)))
    assert not (lines[0] & lines[1] or lines[0] & lines[2] or lines[1] & lines[2])
    # Disjoint lines: the circular cross-correlation over a period is 0 at every lag.
    for i in range(3):
        for j in range(i + 1, 3):
            xc = np.fft.irfft(np.fft.rfft(period[:, i]) * np.conj(np.fft.rfft(period[:, j])), N_PERIOD)
            assert np.max(np.abs(xc)) < 1e-9 * np.sum(period[:, i] ** 2)


def test_multisine_per_axis_holds_others_and_is_deterministic():
    ex = multisine(N_PERIOD, T, 1.5, BAND_HZ, m=3, active=(1,))
    assert np.all(ex.signal[:, [0, 2]] == 0.0) and ex.active == (1,)
    assert np.array_equal(ex.signal, multisine(N_PERIOD, T, 1.5, BAND_HZ, m=3, active=(1,)).signal)
    r1 = multisine(N_PERIOD, T, 1.5, BAND_HZ, m=1, phases="random", seed=3).signal
    r2 = multisine(N_PERIOD, T, 1.5, BAND_HZ, m=1, phases="random", seed=3).signal
    r3 = multisine(N_PERIOD, T, 1.5, BAND_HZ, m=1, phases="random", seed=4).signal
    assert np.array_equal(r1, r2) and not np.array_equal(r1, r3)


def test_prbs_levels_clock_band_and_independence():
    N, p = 6000, 3
    ex = prbs(N, T, 0.5, p, m=3, seed=11)
    assert ex.kind == "prbs" and ex.clock_period_s == pytest.approx(p * T)
    assert set(np.unique(ex.signal)) == {-0.5, 0.5}
    assert np.all(np.ptp(ex.signal.reshape(-1, p, 3), axis=1) == 0.0)  # bits held p samples
    # The stated upper band edge is the half-power point of the sinc^2 spectrum.
    assert np.sinc(PRBS_HALF_POWER) ** 2 == pytest.approx(0.5, abs=1e-3)
    assert ex.band_hz[1] == pytest.approx(PRBS_HALF_POWER / (p * T))
    assert np.array_equal(ex.signal, prbs(N, T, 0.5, p, m=3, seed=11).signal)
    # Column 2 alone is the same sequence as with all three active.
    assert np.array_equal(prbs(N, T, 0.5, p, m=3, active=(2,), seed=11).signal[:, 2], ex.signal[:, 2])
    # Independent streams: normalised cross-correlation at lags |l| <= 50 below 4 / sqrt(N/p)
    # (each is ~N(0, p / N) for independent bits held p samples; 4 sigma over 101 lags).
    s = ex.signal - ex.signal.mean(axis=0)
    bound = 4.0 / math.sqrt(N / p)
    for i in range(3):
        for j in range(i + 1, 3):
            for lag in range(-50, 51):
                a_, b_ = (s[lag:, i], s[: N - lag, j]) if lag >= 0 else (s[: N + lag, i], s[-lag:, j])
                rho = float(a_ @ b_) / math.sqrt(float(s[:, i] @ s[:, i]) * float(s[:, j] @ s[:, j]))
                assert abs(rho) < bound, (i, j, lag, rho)


# --------------------------------------------------------------------------- output
def test_identification_json_and_identified_scenario(axis_fits, tmp_path):
    ex, fits = axis_fits
    fitted = {n: f for n, (f, _, _) in fits.items()}
    bounds = {n: fit_disturbance_bound(f.residuals_fit, f.residuals_validation) for n, f in fitted.items()}
    js = identification_json(fitted, bounds, ex, meta={"source": "synthetic"})
    text = json.dumps(js, allow_nan=False)
    back = json.loads(text)
    for n in PAPER:
        e = back[n]
        assert e["a"] == fitted[n].a and e["b"] == fitted[n].b
        assert e["W"] == bounds[n].W.tolist() and e["validation_max"] == bounds[n].validation_max
        assert e["fit"]["validation"]["nrmse"] == fitted[n].quality_validation.nrmse
        assert e["excitation"]["amplitude_mm"] == AMPLITUDE_MM
        assert e["excitation"]["band_hz"] == list(ex.band_hz)
    base = (resources.files("robq_sim.scenarios") / "arm.toml").read_text()
    doc = identified_scenario(base, fitted, bounds, name="arm-identified")
    assert tomllib.loads(scenario_toml(doc)) == doc  # the writer round-trips
    sc = parse_scenario(doc)
    for ax in sc.axes:
        Ac = ax.continuous[0]
        assert -Ac[1, 0] == fitted[ax.name].a and -Ac[1, 1] == fitted[ax.name].b
        # the common W contains each axis' own W
        L = np.linalg.cholesky(bounds[ax.name].W)
        assert np.max(np.linalg.eigvalsh(L.T @ np.linalg.solve(ax.W(0), L))) <= 1.0
    path = write_identified_scenario(tmp_path / "identified.toml", base, fitted, bounds)
    assert load_scenario(path).axes[0].name == "X"
    with pytest.raises(InputError, match=r"^path: expected a new file"):
        write_identified_scenario(path, base, fitted, bounds)
    ex2 = (resources.files("robq_sim.scenarios") / "paper-example2.toml").read_text()
    with pytest.raises(ConfigError, match=r"^base: expected an \[axes\] table"):
        identified_scenario(ex2, fitted, bounds)


# --------------------------------------------------------------------------- bad input
def _xu(N=100):
    rng = np.random.default_rng(0)
    return rng.normal(size=(N + 1, 2)), rng.normal(size=N)


def test_bad_inputs_name_the_argument():
    x, u = _xu()
    with pytest.raises(ShapeError, match=r"^data\[0\]: expected states \(N \+ 1, n\)"):
        fit_axis(Record(x, u[:-1]), T)
    with pytest.raises(ShapeError, match=r"^data\[0\]\.states: expected \(n, 2\)"):
        fit_axis(Record(np.zeros((101, 3)), u), T)
    xb = x.copy()
    xb[5, 1] = np.nan
    with pytest.raises(NotFiniteError, match=r"^data\[0\]\.states: expected finite values"):
        fit_axis(Record(xb, u), T)
    with pytest.raises(InputError, match=r"^data: expected at least 20 steps"):
        fit_axis(Record(x[:21], u[:20]), T)
    with pytest.raises(InputError, match=r"^data: expected an exciting record"):
        fit_axis(Record(np.zeros((101, 2)), np.zeros(100)), T)
    with pytest.raises(InputError, match=r"^holdout: expected a fraction"):
        fit_axis(Record(x, u), T, holdout=1.5)
    with pytest.raises(ShapeError, match=r"^T: expected a positive number"):
        fit_axis(Record(x, u), -0.01)
    with pytest.raises(InputError, match=r"^criterion: expected"):
        fit_axis(Record(x, u), T, criterion="euler")
    with pytest.raises(InputError, match=r"^data: expected at least 90 steps"):
        fit_coupled(Record(np.zeros((51, 6)), np.zeros((50, 3))))
    with pytest.raises(InputError, match=r"^margin: expected a factor >= 1"):
        fit_disturbance_bound(np.ones((10, 2)), margin=0.9)
    with pytest.raises(InputError, match=r"^residuals_fit: expected at least 3 residuals"):
        fit_disturbance_bound(np.ones((2, 2)))
    with pytest.raises(ShapeError, match=r"^residuals_validation: expected \(M, 2\)"):
        fit_disturbance_bound(np.random.default_rng(1).normal(size=(10, 2)), np.ones((4, 3)))
    with pytest.raises(InputError, match=r"^points: expected a nonzero point"):
        min_volume_centred_ellipsoid(np.zeros((5, 2)))
    with pytest.raises(InputError, match=r"^band_hz: expected 0 < lo < hi < Nyquist 50 Hz"):
        multisine(N_PERIOD, T, 1.0, (1.0, 60.0))
    with pytest.raises(InputError, match=r"^band_hz: expected \(lo, hi\) in Hz"):
        multisine(N_PERIOD, T, 1.0, 10.0)
    with pytest.raises(InputError, match=r"^band_hz: expected at least 6 DFT lines"):
        multisine(20, T, 1.0, (1.0, 10.0))
    with pytest.raises(ShapeError, match=r"^amplitude_mm: expected a positive number"):
        multisine(N_PERIOD, T, 0.0, BAND_HZ)
    with pytest.raises(InputError, match=r"^active: expected distinct column indices"):
        multisine(N_PERIOD, T, 1.0, BAND_HZ, m=3, active=(3,))
    with pytest.raises(InputError, match=r"^clock_period: expected a whole number >= 1"):
        prbs(100, T, 1.0, 0)
    with pytest.raises(InputError, match=r"^n_samples: expected at least 2 clock periods"):
        prbs(5, T, 1.0, 4)
    with pytest.raises(InputError, match=r"^axis: expected an axis index in \[0, 3\)"):
        axis_record(Record(np.zeros((11, 6)), np.zeros((10, 3))), 3)
    with pytest.raises(ShapeError, match=r"^record.states: expected \(N \+ 1, 6\)"):
        axis_record(Record(np.zeros((11, 4)), np.zeros((10, 3))), 0)


def test_mvee_active_set_matches_cvxpy_on_many_points():
    """The active-set Khachiyan (N = 3000 points in 3-D, well beyond its first active set
    of 48) reaches the log-det optimum on all the points: the same check as the 300-point
    test above, where every point is iterated on. The points fill a shell (radius 0.8 to
    1) in every direction, so the first active set (the largest norms) misses support
    points everywhere and the violators must be added."""
    import cvxpy as cp

    from robq_sim.identify.ellipsoids import _ACTIVE_PER_DIM

    rng = np.random.default_rng(11)
    M = np.array([[2.0, 0.3, 0.1], [0.0, 0.5, 0.2], [0.0, 0.0, 1.0]])
    v = rng.standard_normal((3000, 3))
    D = (v / np.linalg.norm(v, axis=1, keepdims=True) * rng.uniform(0.8, 1.0, (3000, 1))) @ M
    assert D.shape[0] > 2 * _ACTIVE_PER_DIM * 3  # the active-set path runs
    e = min_volume_centred_ellipsoid(D)
    assert e.gap <= 1e-7  # the optimality condition on all 3000 points
    X = cp.Variable((3, 3), PSD=True)
    prob = cp.Problem(cp.Maximize(cp.log_det(X)), [cp.sum(cp.multiply(D @ X, D), axis=1) <= 1.0])
    prob.solve(solver="CLARABEL")
    # As above: Khachiyan's gap 1e-7, Clarabel's ~1e-8: log det agree to ~1e-6.
    assert np.linalg.slogdet(e.W)[1] == pytest.approx(-np.linalg.slogdet(X.value)[1], abs=1e-6)
    assert np.all(quad_form(D, e.W) <= 1.0)
    assert np.max(quad_form(D, e.W * (1.0 - 1e-6))) > 1.0


def test_mvee_of_periodic_elongated_residuals_starts_on_points_that_span():
    """A periodic excitation gives the same residual once per period: one period of a 2-D
    curve with one transient (the extreme of every whitened coordinate and of the norm),
    elongated 1000:1, repeated 40 times with 1e-12 relative jitter, so the extreme point
    comes in near-identical copies. The start must span to round-off (the earlier start
    took two copies of the transient, and its first design matrix was singular: "lost
    rank at iteration 1", as at four poses of the decoupling map), and the repeats must
    not move the ellipsoid: it equals the one period's MVEE (both to the Khachiyan gap
    1e-7, so W to ~1e-6 of its diagonal scale)."""
    rng = np.random.default_rng(5)
    t = np.linspace(0.0, 2.0 * np.pi, 250, endpoint=False)
    one = 0.1 * np.stack([np.sin(t), np.cos(2 * t)], axis=1)
    one[40] = [3.0, 3.0]
    one = one @ np.diag([300.0, 0.3])
    D = np.concatenate([one * (1.0 + 1e-12 * rng.standard_normal(one.shape)) for _ in range(40)])
    e = min_volume_centred_ellipsoid(D)
    e1 = min_volume_centred_ellipsoid(one)
    assert e.gap <= 1e-7 and e1.gap <= 1e-7
    assert np.all(quad_form(D, e.W) <= 1.0)
    scale = np.sqrt(np.outer(np.diagonal(e1.W), np.diagonal(e1.W)))
    assert np.max(np.abs(e.W - e1.W) / scale) < 1e-5
