"""Benchmarks: per-step latency of the Theorem-1 backends and the filter, and fast/oracle agreement.

``run_benchmarks()`` returns a JSON-ready dict; ``format_table(results)`` renders it. All
timings are wall-clock ``perf_counter`` per call, in one process, on realistic Example-2
(X axis) steps collected from a closed-loop run of the set-membership filter and the
fast robust controller.
"""

from __future__ import annotations

import math
import platform
import time
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np

from robq_sim.control.base import ControlStep
from robq_sim.control.fast import FastRobustController, solve_step_fast
from robq_sim.control.sdp_cvxpy import RobustSDPController, solve_theorem1_cvxpy
from robq_sim.control.theorem1 import theorem1_data
from robq_sim.progress import progress_bar

__all__ = [
    "bench_arm_run",
    "bench_paper_run",
    "example2_steps",
    "format_table",
    "random_instance",
    "run_benchmarks",
]


# --------------------------------------------------------------------------- instances
def _example2_model(T: float = 0.01, a: float = 1172.5, b: float = 46.2):
    A = np.array([[1.0, T], [-a * T, 1.0 - b * T]])
    B = np.array([[0.0], [a * T]])
    C = np.array([[1.0, 0.0]])
    return A, B, C


def example2_steps(count: int, seed: int = 0) -> tuple[list[ControlStep], list[dict[str, Any]]]:
    """``count`` control steps of a closed-loop Example-2 run (restarted every 50 steps), and
    the matching filter-step arguments (u, y, A, B, C, W, V) for timing the filter."""
    from robq_sim.estimation import SetMembershipFilter

    rng = np.random.default_rng(seed)
    A, B, C = _example2_model()
    W, V = np.diag([9.0, 25.0]), np.array([[4e-4]])
    Q, R = 0.001 * np.eye(2), np.eye(1)
    LW = np.sqrt(np.diag(W))
    ctrl = FastRobustController()
    steps: list[ControlStep] = []
    fsteps: list[dict[str, Any]] = []
    while len(steps) < count:
        xhat0, P0 = np.array([2.0, 10.0]), 100.0 * np.eye(2)
        d = rng.standard_normal(2)
        x = xhat0 + 10.0 * d / np.linalg.norm(d) * rng.uniform() ** 0.5
        filt = SetMembershipFilter(xhat0, P0, on_inconsistent="inflate")
        for k in range(50):
            st = ControlStep(k, filt.xhat.copy(), filt.P.copy(), W, A, B, Q, R)
            steps.append(st)
            u = ctrl.control(st).u
            s = rng.standard_normal(2)
            w = LW * s / np.linalg.norm(s) * rng.uniform() ** 0.5
            x = A @ x + B @ u + w
            y = C @ x + 0.02 * rng.uniform(-1.0, 1.0, 1)
            args = {"est": filt.estimate, "u": u, "y": y, "A": A, "B": B, "C": C, "W": W, "V": V}
            fsteps.append(args)
            filt.step(u, y, A=A, B=B, C=C, W=W, V=V)
            if len(steps) >= count:
                break
    return steps, fsteps


def _spd(rng: np.random.Generator, n: int, cond: float, scale: float) -> np.ndarray:
    U, _ = np.linalg.qr(rng.standard_normal((n, n)))
    S = (U * (scale * np.logspace(0.0, -np.log10(cond), n))) @ U.T
    return 0.5 * (S + S.T)


def random_instance(rng: np.random.Generator) -> ControlStep:
    """A random instance: n in 2..6, m in 1..min(n, 3), spectral radius of A ~ 1, scales of
    Q, R, W, P over 1e-6..1e6, cond(P) up to 1e12; some W = 0, xhat = 0 or singular P."""
    n = int(rng.integers(2, 7))
    m = 1 if rng.uniform() < 0.5 else int(rng.integers(1, min(n, 3) + 1))
    A = rng.standard_normal((n, n))
    A *= rng.uniform(0.7, 1.3) / max(abs(np.linalg.eigvals(A)))
    B = rng.standard_normal((n, m))
    Q = _spd(rng, n, 10 ** rng.uniform(0, 3), 10 ** rng.uniform(-6, 6))
    btqb = float(np.trace(B.T @ Q @ B))
    R = _spd(rng, m, 10 ** rng.uniform(0, 3), btqb * 10 ** rng.uniform(-3, 3))
    sw, sp = 10 ** rng.uniform(-6, 6), 10 ** rng.uniform(-6, 6)
    W = _spd(rng, n, 10 ** rng.uniform(0, 6), sw)
    P = _spd(rng, n, 10 ** rng.uniform(0, 12), sp)
    xhat = rng.standard_normal(n) * math.sqrt(max(sw, sp)) * 10 ** rng.uniform(-2, 2)
    pick = rng.uniform()
    if pick < 0.1:
        W = np.zeros((n, n))
    elif pick < 0.2:
        xhat = np.zeros(n)
    elif pick < 0.3:
        w, U = np.linalg.eigh(P)
        w[: n // 2] = 0.0
        P = (U * w) @ U.T
    return ControlStep(0, xhat, P, W, A, B, Q, R)


# --------------------------------------------------------------------------- timing
def _latency(fn: Callable[[Any], Any], items: list[Any], repeat: int = 1) -> dict[str, float]:
    """Median and p99 wall time of fn(item) over the items (each ``repeat`` times), in us."""
    for it in items[: min(3, len(items))]:  # warm-up
        fn(it)
    ts = []
    clock = time.perf_counter
    for _ in range(repeat):
        for it in items:
            t0 = clock()
            fn(it)
            ts.append(clock() - t0)
    arr = np.array(ts) * 1e6
    return {"median_us": float(np.median(arr)), "p99_us": float(np.percentile(arr, 99)),
            "count": int(arr.size)}


def _agreement(count: int, seed: int) -> dict[str, Any]:
    """Fast vs oracle (Clarabel at tol 1e-11) on random instances; the oracle is solved on
    the (Q, R)-normalised instance (lambda ~ 1, see tests/test_fast.py for why)."""
    rng = np.random.default_rng(seed)
    worst_lam = worst_u = worst_gap = worst_u_scs = 0.0
    scs_failed = 0
    not_optimal = 0
    oracle_failed = 0
    for _ in range(count):
        st = random_instance(rng)
        sol = solve_step_fast(st)
        if sol.status != "optimal":
            not_optimal += 1
            continue
        alpha = 1.0 / sol.lam if sol.lam > 0 else 1.0
        ds = theorem1_data(st.xhat, st.P, st.W, st.A, st.B, alpha * st.Q, alpha * st.R)
        try:
            lam_o, _, z_o, _ = solve_theorem1_cvxpy(ds)
        except Exception:  # an oracle failure is counted, not fatal
            oracle_failed += 1
            continue
        lam_o /= alpha
        u_o = ds.control_from_z(z_o)
        worst_lam = max(worst_lam, abs(sol.lam - lam_o) / max(abs(lam_o), 1e-300))
        # u relative to its natural scale |u| + |Bt^-1/2| sqrt(lambda) (u = 0 when xhat = 0)
        d0 = theorem1_data(st.xhat, st.P, st.W, st.A, st.B, st.Q, st.R)
        un = float(np.linalg.norm(u_o)) + np.linalg.norm(d0.Bt_isqrt, 2) * math.sqrt(sol.lam)
        if un > 0:
            worst_u = max(worst_u, float(np.linalg.norm(sol.u - u_o)) / un)
            # Clarabel's z is only accurate to about the square root of its gap; SCS at
            # eps 1e-9 is the sharper oracle for u
            try:
                with warnings.catch_warnings():  # an inaccurate SCS solve raises; counted
                    warnings.simplefilter("ignore", UserWarning)
                    _, _, z_s, _ = solve_theorem1_cvxpy(ds, "scs")
                u_s = ds.control_from_z(z_s)
                worst_u_scs = max(worst_u_scs, float(np.linalg.norm(sol.u - u_s)) / un)
            except Exception:  # counted, not fatal
                scs_failed += 1
        worst_gap = max(worst_gap, sol.gap / max(sol.lam, 1e-300))
    return {"count": count, "worst_lam_rel": worst_lam, "worst_u_rel": worst_u,
            "worst_u_rel_scs": worst_u_scs, "scs_failed": scs_failed,
            "worst_certified_gap_rel": worst_gap, "fast_not_optimal": not_optimal,
            "oracle_failed": oracle_failed}


# --------------------------------------------------------------------------- hooks
def bench_paper_run(repeat: int = 20) -> dict[str, Any]:
    """Compute time of a whole 30-step ``paper-example2`` run (fast backend), I/O excluded:
    the runner's own clock around the loop (controller, plant, sensor, filter, rows)."""
    from robq_sim.runner import run

    times = []
    for i in range(repeat):
        r = run("paper-example2", seed=i, figures=False, progress=False)
        times.append(r.summary["compute_s"] * 1e3)
    arr = np.asarray(times)
    return {"steps": 30, "runs": repeat, "median_compute_ms": float(np.median(arr)),
            "max_compute_ms": float(np.max(arr))}


def bench_arm_run(steps: int = 1000) -> dict[str, Any]:
    """A ``steps``-step arm run (10 s at T = 0.01 s by default; 10 physics steps per control
    step) with the fast backend: compute time and the real-time factor."""
    from robq_sim.runner import run

    r = run("arm", seed=3, steps=steps, figures=False, progress=False)
    sim_s = steps * r.summary["dt"]
    comp = r.summary["compute_s"]
    return {"steps": steps, "sim_s": sim_s, "compute_s": comp, "wall_s": r.summary["wall_s"],
            "realtime_factor": sim_s / comp, "containment_rate": r.summary["containment_rate"]}


# --------------------------------------------------------------------------- driver
#: The sections run_benchmarks measures, in order (the progress bar counts them).
BENCH_SECTIONS = ("cvxpy_rebuild_clarabel", "cvxpy_param_clarabel", "cvxpy_param_scs", "fast",
                  "filter_step", "agreement", "paper_run", "arm_run")


def run_benchmarks(*, quick: bool = False, agreement_count: int = 1000, seed: int = 0,
                   progress: bool | None = None) -> dict:
    """Measure latencies (us per call) and the agreement sweep; see module docstring.
    ``progress``: a bar over the sections (None: on a terminal, see robq_sim.progress)."""
    bar = progress_bar(len(BENCH_SECTIONS), "bench", "section", enabled=progress)
    bar.set_description(f"bench: {BENCH_SECTIONS[0]}")
    n_steps = 100 if quick else 500
    steps, fsteps = example2_steps(n_steps, seed)
    lat: dict[str, dict[str, float]] = {}

    def done(section: str) -> None:  # the bar names the section running next
        bar.update()
        i = BENCH_SECTIONS.index(section) + 1
        bar.set_description(f"bench: {BENCH_SECTIONS[i] if i < len(BENCH_SECTIONS) else 'done'}")

    def rebuild(st: ControlStep) -> None:
        d = theorem1_data(st.xhat, st.P, st.W, st.A, st.B, st.Q, st.R)
        solve_theorem1_cvxpy(d, rebuild=True)

    lat["cvxpy_rebuild_clarabel"] = _latency(rebuild, steps[: 5 if quick else 30])
    done("cvxpy_rebuild_clarabel")
    clar = RobustSDPController("clarabel")
    lat["cvxpy_param_clarabel"] = _latency(clar.control, steps[: 50 if quick else 300])
    done("cvxpy_param_clarabel")
    scs = RobustSDPController("scs")
    lat["cvxpy_param_scs"] = _latency(scs.control, steps[: 20 if quick else 100])
    done("cvxpy_param_scs")
    fast = FastRobustController()
    lat["fast"] = _latency(fast.control, steps, repeat=5 if quick else 40)
    done("fast")

    from robq_sim.estimation import SetMembershipFilter

    filt = SetMembershipFilter(steps[0].xhat, steps[0].P, on_inconsistent="inflate")

    def fstep(args: dict[str, Any]) -> None:
        filt.estimate = args["est"]  # replay the recorded run step by step
        filt.step(args["u"], args["y"], A=args["A"], B=args["B"], C=args["C"], W=args["W"],
                  V=args["V"], check=False)  # as the runner calls it: inputs validated once

    lat["filter_step"] = _latency(fstep, fsteps[:100], repeat=3 if quick else 10)
    done("filter_step")

    agreement = _agreement(min(agreement_count, 100) if quick else agreement_count, seed + 1)
    done("agreement")
    paper_run = bench_paper_run(5 if quick else 20)
    done("paper_run")
    arm_run = bench_arm_run(200 if quick else 1000)
    done("arm_run")
    bar.close()
    speedup = lat["cvxpy_param_clarabel"]["median_us"] / lat["fast"]["median_us"]
    return {
        "meta": {"quick": quick, "seed": seed, "python": platform.python_version(),
                 "machine": platform.machine(), "example2_steps": len(steps),
                 "fast_fallbacks": fast.fallbacks},
        "latency": lat,
        "agreement": agreement,
        "speedup_fast_vs_param_clarabel": speedup,
        "paper_run": paper_run,
        "arm_run": arm_run,
    }


_LABELS = {
    "cvxpy_rebuild_clarabel": "CVXPY rebuilt each step (Clarabel)",
    "cvxpy_param_clarabel": "CVXPY parametrised, Clarabel",
    "cvxpy_param_scs": "CVXPY parametrised, SCS",
    "fast": "fast (FastRobustController.control)",
    "filter_step": "set-membership filter step (n=2, m=1)",
}


def _fmt_time(us: float) -> str:
    if us >= 1e6:
        return f"{us / 1e6:8.3f} s "
    if us >= 1e3:
        return f"{us / 1e3:8.3f} ms"
    return f"{us:8.1f} us"


def format_table(results: dict) -> str:
    """A plain-text table of the results of ``run_benchmarks``."""
    lines = [f"{'per-step latency':<42} {'median':>11} {'p99':>11} {'calls':>7}", "-" * 74]
    for key, row in results["latency"].items():
        lines.append(f"{_LABELS.get(key, key):<42} {_fmt_time(row['median_us']):>11} "
                     f"{_fmt_time(row['p99_us']):>11} {row['count']:>7d}")
    lines.append("-" * 74)
    lines.append(f"speed-up fast vs parametrised Clarabel (median): "
                 f"{results['speedup_fast_vs_param_clarabel']:.0f}x")
    ag = results["agreement"]
    lines.append(f"agreement over {ag['count']} random instances: worst |dlambda|/lambda = "
                 f"{ag['worst_lam_rel']:.2e} (Clarabel); worst |du|/scale(u) = "
                 f"{ag['worst_u_rel']:.2e} vs Clarabel, {ag['worst_u_rel_scs']:.2e} vs SCS "
                 f"({ag['scs_failed']} SCS failures); worst certified gap = "
                 f"{ag['worst_certified_gap_rel']:.2e}")
    lines.append(f"  fast not certified: {ag['fast_not_optimal']}, oracle failed: "
                 f"{ag['oracle_failed']}, fallbacks in the Example-2 run: "
                 f"{results['meta']['fast_fallbacks']}")
    pr = results.get("paper_run")
    if pr:
        lines.append(f"whole 30-step paper-example2 run (compute, I/O excluded): median "
                     f"{pr['median_compute_ms']:.2f} ms, max {pr['max_compute_ms']:.2f} ms "
                     f"over {pr['runs']} runs")
    ar = results.get("arm_run")
    if ar:
        lines.append(f"arm run, {ar['steps']} control steps = {ar['sim_s']:.1f} s simulated: "
                     f"{ar['compute_s']:.2f} s compute, {ar['realtime_factor']:.1f}x faster than "
                     f"real time (containment {100 * ar['containment_rate']:.0f}%)")
    cp = results.get("campaign")
    if cp:
        lines.append(f"campaign of {cp['n_runs']} paper-example2 runs on {cp['workers']} Dask workers: "
                     f"{cp['wall_s']:.1f} s wall (cluster start-up included), "
                     f"{cp['runs_per_s']:.1f} runs/s, {cp['ok']} ok")
    return "\n".join(lines)
