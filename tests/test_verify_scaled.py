"""`robq-sim verify` at every scale and on ill-conditioned sets.

A run whose state is scaled by any factor s (x -> s x: B -> s B, W, V, P0 -> s^2 (.),
Q -> Q / s^2, xhat0 -> s xhat0; u, lambda and the costs unchanged) is the same run, so
verify must give it the same verdict and the same worst relative disagreements. And on
runs whose sets are ill-conditioned (a badly scaled n = 4 system, a precise sensor on a
hugely uncertain state, weakly coupled 6-state systems with one output, W x 1e8) verify
must pass where a 60-digit recomputation says the run is right, while the tamper checks
still fail on those runs.
"""

import json
import shutil
import warnings
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from scenario_texts import example2_doc
from table_helpers import edit_column

from robq_sim.runner import run
from robq_sim.scenarios import parse_scenario
from robq_sim.verify import verify_run

EX2 = example2_doc()


def _doc(name: str, steps: int = 30, dt: float = 0.01, **parts) -> dict:
    return {"name": name, "steps": steps, "dt": dt, **parts}


def _scaled_ex2(s: float) -> dict:
    """Example 2 with its state scaled by s (the same run in other units)."""
    A = np.array(EX2["system"]["A"])
    B = np.array(EX2["system"]["B"]) * s
    C = np.array(EX2["system"]["C"])
    return _doc(f"ex2x{s:g}", 20,
                system={"A": A.tolist(), "B": B.tolist(), "C": C.tolist()},
                cost={"Q": (np.array(EX2["cost"]["Q"]) / s**2).tolist(), "R": EX2["cost"]["R"]},
                bounds={"W": (np.array(EX2["bounds"]["W"]) * s**2).tolist(),
                        "V": (np.array(EX2["bounds"]["V"]) * s**2).tolist()},
                initial={"xhat": (np.array(EX2["initial"]["xhat"]) * s).tolist(),
                         "P": (np.array(EX2["initial"]["P"]) * s**2).tolist()})


def _n4_badly_scaled() -> dict:
    """Two lightly coupled oscillators (n = 4, m = 2, p = 2) in units spread over 1e10:
    x = T x0 with T = diag(1e-4, 1e-2, 1e3, 1e6)."""
    A = np.array([[1, .1, 0, 0], [-.2, .95, .05, 0], [0, 0, 1, .1], [0.03, 0, -.3, .9]])
    B = np.array([[0, 0], [.1, 0], [0, 0], [0, .1]])
    C = np.array([[1.0, 0, 0, 0], [0, 0, 1, 0]])
    T = np.diag([1e-4, 1e-2, 1e3, 1e6])
    Ti = np.linalg.inv(T)
    return _doc("n4", 30, 0.1, system={"A": (T @ A @ Ti).tolist(), "B": (T @ B).tolist(),
                                       "C": (C @ Ti).tolist()},
                cost={"Q": (Ti @ Ti).tolist(), "R": np.eye(2).tolist()},
                bounds={"W": (T @ (1e-3 * np.eye(4)) @ T).tolist(), "V": (1e-4 * np.eye(2)).tolist()},
                initial={"xhat": (T @ np.ones(4)).tolist(), "P": (T @ T).tolist()})


def _precise_sensor() -> dict:
    """Example 2 with P0 = 1e10 I and V = 1e-10: a 10 um reading of a state known to 1e5."""
    return _doc("precise", **{**EX2, "bounds": {**EX2["bounds"], "V": [[1e-10]]},
                               "initial": {**EX2["initial"], "P": [[1e10, 0.0], [0.0, 1e10]]}})


def _w_times_1e8() -> dict:
    return _doc("w1e8", **{**EX2, "bounds": {**EX2["bounds"], "W": [[9e8, 0.0], [0.0, 25e8]]}})


def _n6_weak(eps: float, w: float, p0: float, v: float) -> dict:
    """A chain of 6 integrators coupled by eps, driven at the end, read at the start."""
    A = np.eye(6)
    for i in range(5):
        A[i, i + 1] = eps
    B = np.zeros((6, 1))
    B[5, 0] = 0.1
    C = np.zeros((1, 6))
    C[0, 0] = 1.0
    return _doc("n6", 30, 0.1, system={"A": A.tolist(), "B": B.tolist(), "C": C.tolist()},
                cost={"Q": np.eye(6).tolist(), "R": [[1.0]]},
                bounds={"W": (w * np.eye(6)).tolist(), "V": [[v]]},
                initial={"xhat": np.ones(6).tolist(), "P": (p0 * np.eye(6)).tolist()})


ILL = {
    "n4-badly-scaled": _n4_badly_scaled,
    "precise-sensor": _precise_sensor,
    "W-x-1e8": _w_times_1e8,
    "n6-weak-1e-3": lambda: _n6_weak(1e-3, 1e-6, 1.0, 1e-6),
    "n6-weak-tiny-W": lambda: _n6_weak(1e-3, 1e-10, 1e2, 1e-12),
}


def _run(doc: dict, out: Path, seed: int = 1, noise: str = "adversarial") -> Path:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        run(parse_scenario(doc), seed=seed, noise=noise, out=out, figures=False, progress=False)
    return out


def _failed(rep) -> set[str]:
    return {n for n, c in rep.checks.items() if not c.ok}


FACTORS = (1e-8, 1e-4, 1.0, 1e4, 1e8)


@pytest.fixture(scope="module")
def scaled(tmp_path_factory):
    root = tmp_path_factory.mktemp("scaled")
    return {s: _run(_scaled_ex2(s), root / f"s{s:g}", seed=3, noise="uniform") for s in FACTORS}


def test_a_scaled_run_verifies_as_the_original(scaled):
    """Same verdict and the same worst relative disagreements at every factor. Tolerance:
    1e-8 absolute on each worst value (relative quantities of ~1e-12..1e-9): 100x below the
    tightest judged tolerance (1e-6), and far above the few-ulp differences that rounding
    the scaled inputs (1e8 is not a power of 2) leaves between the runs."""
    reps = {s: verify_run(d, progress=False) for s, d in scaled.items()}
    base = reps[1.0]
    assert base.ok, base.failures
    for s, rep in reps.items():
        assert rep.ok, (s, rep.failures)
        for name in ("filter", "lambda", "control", "bound", "stage", "contained"):
            a, b = rep.checks[name], base.checks[name]
            assert a.checked == b.checked, (s, name)
            assert abs(a.worst - b.worst) <= 1e-8, (s, name, a.worst, b.worst)


@pytest.mark.parametrize("s", [1e-8, 1e8])
def test_tampering_is_caught_at_extreme_scales(scaled, tmp_path, s):
    """The tamper checks of tests/test_verify.py at the extreme factors: a P entry 1e-4
    off at k = 10, u 1% off, a stage cost 1e-5 off."""
    src = scaled[s]
    t = pq.read_table(src / "trajectory.parquet")
    r10 = int(np.flatnonzero(t.column("k").to_numpy() == 10)[0])
    r3 = int(np.flatnonzero(t.column("k").to_numpy() == 3)[0])
    cases = [("P_0_0", lambda c: np.where(np.arange(len(c)) == r10, c * (1 + 1e-4), c), "filter"),
             ("u_0", lambda c: c * 1.01, "control"),
             ("stage_cost", lambda c: np.where(np.arange(len(c)) == r3, c * (1 + 1e-5), c), "stage")]
    for col, fn, check in cases:
        d = tmp_path / col
        shutil.copytree(src, d)
        edit_column(d, col, fn)
        assert check in _failed(verify_run(d, progress=False)), (s, col)


@pytest.fixture(scope="module", params=sorted(ILL))
def ill(request, tmp_path_factory):
    out = tmp_path_factory.mktemp("ill") / request.param
    return request.param, _run(ILL[request.param](), out)


def test_ill_conditioned_runs_pass(ill):
    name, d = ill
    rep = verify_run(d, progress=False)
    assert rep.ok, (name, rep.failures)
    assert rep.checks["filter"].checked == 30 and rep.checks["lambda"].checked == 30


def test_ill_conditioned_runs_still_fail_when_tampered(ill, tmp_path):
    """An inward change of P (the set shrunk: states may be lost) and a changed lambda
    fail on every ill-conditioned run."""
    name, src = ill
    t = pq.read_table(src / "trajectory.parquet")
    r = int(np.flatnonzero(t.column("k").to_numpy() == 5)[0])
    d = tmp_path / "p"
    shutil.copytree(src, d)
    n = json.loads((src / "summary.json").read_text())["axes"]
    n = len(next(iter(n.values()))["A"])
    for i in range(n):
        for j in range(n):
            edit_column(d, f"P_{i}_{j}", lambda c: np.where(np.arange(len(c)) == r, c * (1 - 1e-3), c))
    rep = verify_run(d, max_lambda=0, progress=False)
    assert "filter" in _failed(rep), name
    d2 = tmp_path / "lam"
    shutil.copytree(src, d2)
    edit_column(d2, "lambda", lambda c: np.where(np.arange(len(c)) == r, c * (1 + 1e-5), c))
    assert "lambda" in _failed(verify_run(d2, progress=False)), name


def test_precise_sensor_update_agrees_with_60_digit_arithmetic(tmp_path):
    """The first update of the precise-sensor run (P- ~ 1e12, V = 1e-10: q sigma ~ 1e20),
    recomputed by verify, against the exact minimum-volume fusion in 60-digit arithmetic
    (p and q by golden-section search in log space to 1e-40): relative 1e-8 in every
    direction of P (the recomputation reaches ~1e-10; mpmath's search is exact to ~1e-20)."""
    d = _run(ILL["precise-sensor"](), tmp_path / "precise-sensor")
    mp = pytest.importorskip("mpmath")
    from robq_sim.verify.filter_model import recompute_filter_update

    mp.mp.dps = 60
    t = pq.read_table(d / "trajectory.parquet")
    c = {k: t.column(k).to_numpy(zero_copy_only=False) for k in t.column_names}
    A, B, C = (np.array(EX2["system"][k]) for k in "ABC")
    P = np.array([[c[f"P_{i}_{j}"][0] for j in range(2)] for i in range(2)])
    W = np.array([[c[f"W_{i}_{j}"][0] for j in range(2)] for i in range(2)])
    xh, u = np.array([c["xhat_0"][0], c["xhat_1"][0]]), np.array([c["u_0"][0]])
    y, V = np.array([c["y_0"][1]]), np.array([[c["V_0_0"][1]]])
    fr = recompute_filter_update(xh, P, u, A, B, C, W, V, y)

    def golden(fun, a, b):
        g = (mp.sqrt(5) - 1) / 2
        for _ in range(260):
            c1, d1 = b - g * (b - a), a + g * (b - a)
            a, b = (a, d1) if fun(c1) < fun(d1) else (c1, b)
        return (a + b) / 2

    Am, Pm, Wm, Cm = (mp.matrix(M.tolist()) for M in (A, P, W, C))
    X = Am * Pm * Am.T
    p = mp.e ** golden(lambda s: mp.log(mp.det((1 + 1 / mp.e**s) * X + (1 + mp.e**s) * Wm)), -40, 40)
    Pp = (1 + 1 / p) * X + (1 + p) * Wm
    xp = Am * mp.matrix(xh.tolist()) + mp.matrix(B.tolist()) * mp.matrix(u.tolist())
    dl = mp.mpf(y[0]) - (Cm * xp)[0]

    def fused(q):
        S = (Cm * Pp * Cm.T)[0] + mp.mpf(V[0, 0]) / q
        K = Pp * Cm.T / S
        return (1 + q - dl**2 / S) * (Pp - K * Cm * Pp), 1 + q - dl**2 / S

    def crit(s):
        Pn, b = fused(mp.e**s)
        return mp.log(mp.det(Pn)) if b > 0 else mp.inf

    Pe = np.array(fused(mp.e ** golden(crit, -60, 30))[0].tolist(), dtype=float)
    L = np.linalg.cholesky(Pe)
    Li = np.linalg.inv(L)
    err = np.abs(np.linalg.eigvalsh(Li @ (fr.P - Pe) @ Li.T)).max()
    assert err <= 1e-8, err
