"""Benchmarks: per-step latency of the Theorem-1 backends and the filter, and fast/oracle agreement.

``run_benchmarks()`` returns a JSON-ready dict; ``format_table(results)`` renders it. All
timings are wall-clock ``perf_counter`` per call, in one process, on realistic Example-2
(X axis) steps collected from a closed-loop run of the set-membership filter and the
fast robust controller.

Every figure it prints is measured in the same call; ratios are taken within the call
(fast against CVXPY, the compiled filter against its general path, the arm loops against
raw ``mujoco.mj_step`` on the same model), because the machine is shared and absolute
times move with its load. Figures of earlier code, with their dates, commits and
commands, are in docs/performance.md.
"""

from __future__ import annotations

import math
import platform
import time
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np

from robq_sim.bench.instances import random_instance, random_spd, sweep_instance
from robq_sim.control.base import ControlStep
from robq_sim.control.fast import FastRobustController, solve_step_fast
from robq_sim.control.sdp_cvxpy import RobustSDPController, solve_theorem1_cvxpy
from robq_sim.control.theorem1 import theorem1_data
from robq_sim.errors import SolverError
from robq_sim.progress import progress_bar

__all__ = [
    "bench_arm_loop",
    "bench_arm_run",
    "bench_paper_run",
    "example2_steps",
    "format_table",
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
    return _us_stats(ts)


def _us_stats(seconds: list[float]) -> dict[str, float]:
    """Median, p99 (us) and count of wall times given in seconds."""
    arr = np.asarray(seconds) * 1e6
    return {"median_us": float(np.median(arr)), "p99_us": float(np.percentile(arr, 99)),
            "count": int(arr.size)}


def _agreement(count: int, seed: int) -> dict[str, Any]:
    """Fast vs oracle (Clarabel at tol 1e-10) on random instances; the oracle is solved on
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


#: The n-sweep: (n, m) pairs timed side by side, fast against parametrised CVXPY + Clarabel.
SWEEP_SHAPES: tuple[tuple[int, int], ...] = ((2, 1), (3, 1), (4, 2), (6, 3), (8, 4), (12, 6))


def bench_sweep(count: int = 200, seed: int = 0,
                shapes: tuple[tuple[int, int], ...] = SWEEP_SHAPES) -> dict[str, Any]:
    """Per-step latency of ``FastRobustController.control`` against the parametrised CVXPY +
    Clarabel controller at each (n, m), side by side: ``count`` random well-posed instances
    per size, cold start (the fast controller is reset before every call, so no warm
    start), the two backends interleaved call by call. Medians in us and their ratio."""
    out: dict[str, Any] = {}
    clock = time.perf_counter
    for n, m in shapes:
        rng = np.random.default_rng([seed, n, m])
        items = [sweep_instance(rng, n, m) for _ in range(count)]
        fast = FastRobustController()
        cvx = RobustSDPController("clarabel")
        fast.control(items[0])  # warm-up: compiles the CVXPY problem for this shape
        cvx.control(items[0])
        tf, tc = [], []
        cvx_failed = 0
        for st in items:
            fast.reset()
            t0 = clock()
            fast.control(st)
            t1 = clock()
            try:
                with warnings.catch_warnings():  # Clarabel "inaccurate": counted below
                    warnings.simplefilter("ignore", UserWarning)
                    cvx.control(st)
            except SolverError:  # its time still counts
                cvx_failed += 1
            t2 = clock()
            tf.append(t1 - t0)
            tc.append(t2 - t1)
        f_med = float(np.median(tf)) * 1e6
        c_med = float(np.median(tc)) * 1e6
        out[f"{n},{m}"] = {"n": n, "m": m, "count": count, "fast_median_us": f_med,
                           "fast_p99_us": float(np.percentile(tf, 99)) * 1e6,
                           "cvxpy_median_us": c_med, "ratio": c_med / f_med,
                           "fast_fallbacks": fast.fallbacks, "cvxpy_failed": cvx_failed}
    return out


def bench_filter_n2(fsteps: list[dict[str, Any]], repeat: int = 10) -> dict[str, dict[str, float]]:
    """``SetMembershipFilter.step`` on recorded Example-2 steps (n = 2, p = 1, ``check=False``
    as the runner calls it), the compiled step and the general (numpy) path interleaved step
    by step in this process: {"compiled": ..., "general": ...}, us per step."""
    from robq_sim.estimation import SetMembershipFilter

    fast = SetMembershipFilter(fsteps[0]["est"].center, fsteps[0]["est"].shape,
                               on_inconsistent="inflate")
    general = SetMembershipFilter(fsteps[0]["est"].center, fsteps[0]["est"].shape,
                                  on_inconsistent="inflate")
    general._small = False  # the general path: what every step ran before the compiled one
    times: dict[str, list[float]] = {"compiled": [], "general": []}
    clock = time.perf_counter
    for r in range(repeat + 1):  # the first pass warms up (the kernel's cache load included)
        for a in fsteps:
            for key, filt in (("compiled", fast), ("general", general)):
                filt.estimate = a["est"]  # replay the recorded run step by step
                t0 = clock()
                filt.step(a["u"], a["y"], A=a["A"], B=a["B"], C=a["C"], W=a["W"], V=a["V"],
                          check=False)
                if r:
                    times[key].append(clock() - t0)
    return {key: _us_stats(ts) for key, ts in times.items()}


def bench_filter_outputs(n: int = 6, outputs: tuple[int, ...] = (1, 2, 3), steps: int = 100,
                         repeat: int = 10, seed: int = 0) -> dict[str, Any]:
    """``SetMembershipFilter.step`` (minimum-volume criterion, ``check=False`` as the runner
    calls it) on an n-state system measured through a C with p rows, for each p in
    ``outputs``: a recorded closed-loop run of ``steps`` steps replayed ``repeat`` times,
    the p values interleaved step by step. Median and p99 in us per step."""
    from robq_sim.estimation import SetMembershipFilter

    rng = np.random.default_rng([seed, n])
    A = rng.standard_normal((n, n))
    A *= 0.95 / max(abs(np.linalg.eigvals(A)))
    B = rng.standard_normal((n, 1))
    W = random_spd(rng, n, 10.0, 1e-2)
    LW = np.linalg.cholesky(W)
    runs: dict[int, list[dict[str, Any]]] = {}
    for p in outputs:
        C = rng.standard_normal((p, n))
        V = random_spd(rng, p, 10.0, 1e-2)
        LV = np.linalg.cholesky(V)
        filt = SetMembershipFilter(np.zeros(n), np.eye(n), on_inconsistent="inflate")
        x = 0.5 * rng.standard_normal(n) / math.sqrt(n)
        rec = []
        for _ in range(steps):
            u = -0.1 * x[:1]
            s = rng.standard_normal(n)
            x = A @ x + B @ u + LW @ (s / np.linalg.norm(s) * rng.uniform() ** (1 / n))
            e = rng.standard_normal(p)
            y = C @ x + LV @ (e / np.linalg.norm(e) * rng.uniform() ** (1 / p))
            rec.append({"est": filt.estimate, "u": u, "y": y, "A": A, "B": B, "C": C, "W": W,
                        "V": V})
            filt.step(u, y, A=A, B=B, C=C, W=W, V=V, check=False)
        runs[p] = rec
    filt = SetMembershipFilter(np.zeros(n), np.eye(n), on_inconsistent="inflate")
    times: dict[int, list[float]] = {p: [] for p in outputs}
    clock = time.perf_counter
    for _ in range(repeat):
        for i in range(steps):
            for p in outputs:
                a = runs[p][i]
                filt.estimate = a["est"]  # replay the recorded run step by step
                t0 = clock()
                filt.step(a["u"], a["y"], A=a["A"], B=a["B"], C=a["C"], W=a["W"], V=a["V"],
                          check=False)
                times[p].append(clock() - t0)
    out = {f"p={p}": {"n": n, "p": p, **_us_stats(times[p])} for p in outputs}
    base = out[f"p={outputs[0]}"]["median_us"]
    for p in outputs:
        out[f"p={p}"]["ratio_to_first"] = out[f"p={p}"]["median_us"] / base
    return out


# --------------------------------------------------------------------------- hooks
def bench_paper_run(repeat: int = 20) -> dict[str, Any]:
    """A whole 30-step ``paper-example2`` run (fast backend), ``repeat`` seeds, the scenario
    loaded once: the wall time of the runner's loop (controller, plant, sensor, filter and
    recording the table rows; ``summary["wall_s"]``) and of the whole ``run`` call (also
    building the table and its metrics; no files), in ms."""
    from robq_sim.runner import run
    from robq_sim.scenarios import load_scenario

    sc = load_scenario("paper-example2")
    run(sc, seed=0, figures=False, progress=False)  # warm-up (imports, caches)
    wall, comp, call = [], [], []
    clock = time.perf_counter
    for i in range(repeat):
        t0 = clock()
        r = run(sc, seed=i, figures=False, progress=False)
        call.append((clock() - t0) * 1e3)
        wall.append(r.summary["wall_s"] * 1e3)
        comp.append(r.summary["compute_s"] * 1e3)
    return {"steps": 30, "runs": repeat, "median_wall_ms": float(np.median(wall)),
            "max_wall_ms": float(np.max(wall)), "median_compute_ms": float(np.median(comp)),
            "median_call_ms": float(np.median(call)),
            "wall_ms_quartiles": [float(np.percentile(wall, 25)), float(np.percentile(wall, 75))]}


def bench_arm_run(steps: int = 1000, scenario: str = "arm", rounds: int = 3) -> dict[str, Any]:
    """A ``steps``-step arm run (10 s at T = 0.01 s by default; 10 physics steps per control
    step; ``arm``: the inverse-dynamics inner loop, ``arm-servo``: the joint-servo robot with
    IK every control step) with the fast backend, after a 50-step run that takes the
    process's first calls, ``rounds`` times, each between two passes
    of :func:`mj_step_floor` (floor, run, floor, run, ..., floor: the floor is timed beside
    the loop it is compared with). A round's share is the mean of its two floors over its
    loop; the round of the median share is reported (its wall time, its floor, its share;
    the real-time factor divides the simulated time by that wall time, building the table
    rows included), with ``loop_share_range`` the spread of the rounds' shares."""
    from robq_sim.runner import run

    # a short run first: a process's first run of a scenario also pays its first calls
    # (cached kernels loaded, the lane's set-up), which are not the loop's
    run(scenario, seed=3, steps=50, figures=False, progress=False)
    floor_of, period_of = _floor_timer(scenario), _period_timer(scenario)
    floors, periods = [floor_of(steps)], [period_of(steps)]
    results = []
    for _ in range(rounds):
        results.append(run(scenario, seed=3, steps=steps, figures=False, progress=False))
        floors.append(floor_of(steps))
    periods.append(period_of(steps))
    walls = [r.summary["wall_s"] for r in results]
    us = [f["us_per_control_step"] for f in floors]
    shares = [0.5 * (us[i] + us[i + 1]) * steps * 1e-6 / walls[i] for i in range(rounds)]
    i = int(np.argsort(shares)[(rounds - 1) // 2])  # the round of the median share
    r = results[i]
    sim_s = steps * r.summary["dt"]
    wall = r.summary["wall_s"]
    floor: dict[str, Any] = {"nstep": floors[0]["nstep"],
                             "us_per_control_step": 0.5 * (us[i] + us[i + 1]),
                             "us_range": [float(min(us)), float(max(us))], "rounds": rounds}
    floor["loop_share"] = floor["us_per_control_step"] * steps * 1e-6 / wall
    floor["loop_share_range"] = [float(min(shares)), float(max(shares))]
    # the plant's own period, timed before the first round and after the last: the floor's
    # mean over it is the share a loop costing nothing beyond the plant's period would reach
    floor["period_us"] = float(np.mean(periods))
    floor["period_share"] = float(np.mean([us[0], us[-1]])) / floor["period_us"]
    # the loop's wall outside the environment's steps (the loops, the checks, the rows)
    floor["us_outside_plant"] = (wall - r.summary["plant_s"]) / steps * 1e6
    floor["us_in_plant"] = r.summary["plant_s"] / steps * 1e6
    return {"steps": steps, "sim_s": sim_s, "wall_s": wall, "compute_s": r.summary["compute_s"],
            "realtime_factor": sim_s / wall, "containment_rate": r.summary["containment_rate"],
            "mj_step_floor": floor}


def mj_step_floor(scenario: str, steps: int = 1000) -> dict[str, Any]:
    """The physics alone: ``mujoco.mj_step(m, d, nstep)`` on the scenario's own MuJoCo model
    (nstep = physics steps per control period), ``steps`` calls from the plant's reset state
    with the actuators' controls as the reset left them, the state put back every call so
    that every call steps the same operating point. us per control step (median of 3
    passes). ``loop_share`` (filled by :func:`bench_arm_run`) is this floor's time over the
    whole closed loop's: 1.0 would be a loop that costs nothing beyond the physics."""
    return _floor_timer(scenario)(steps)


def _floor_timer(scenario: str) -> Callable[[int], dict[str, Any]]:
    """:func:`mj_step_floor` for ``scenario`` as a function of ``steps``, its plant built
    once (so that floor passes between the runs of :func:`bench_arm_run` time only
    ``mj_step``)."""
    import mujoco

    from robq_sim.noise import NoiseModel
    from robq_sim.scenarios import load_scenario
    from robq_sim.scenarios.build import build_plant

    sc = load_scenario(scenario)
    plant = build_plant(sc, NoiseModel(sc.noise), 0)
    plant.reset([np.zeros(2)] * len(plant.axes))
    arm = plant.arm  # type: ignore[attr-defined]  # an arm scenario's plant
    m, d, nstep = arm.model, arm.data, int(arm.config.substeps)
    q0, v0, act0 = d.qpos.copy(), d.qvel.copy(), d.act.copy()

    def floor(steps: int) -> dict[str, Any]:
        per = []
        for _ in range(3):
            t0 = time.perf_counter()
            for _ in range(steps):
                d.qpos[:], d.qvel[:], d.act[:] = q0, v0, act0
                mujoco.mj_step(m, d, nstep)
            per.append((time.perf_counter() - t0) / steps * 1e6)
        return {"nstep": nstep, "us_per_control_step": float(np.median(per))}

    return floor


def _period_call(arm: Any) -> Callable[[], None]:
    """The plant's compiled control period as a call of no arguments (the servo plant's
    takes its saturation flags and no per-step control sequence, as a constant command's
    period does)."""
    from robq_sim.plants.servo import ServoPlant

    if isinstance(arm, ServoPlant):
        sat = np.zeros(arm.model.nu, dtype=bool)
        no_ctrl = np.zeros((0, arm.model.nu))
        return lambda: arm._physics_period(sat, no_ctrl)
    return arm._physics_period  # type: ignore[no-any-return]


def _period_timer(scenario: str) -> Callable[[int], float]:
    """The plant's own control period alone, as a function of ``steps``: its compiled
    physics call (``arm``: the ``nstep`` MuJoCo steps with the inverse-dynamics law's
    MuJoCo terms and the law at every one; ``arm-servo``: the ``nstep`` MuJoCo steps and
    the torque checks) from the same reset state as :func:`_floor_timer`, put back every
    call. us per control step (median of 3 passes). It is what the plant must do beyond
    raw ``mj_step`` whatever runs around it: floor / period bounds the loop share."""
    from robq_sim.noise import NoiseModel
    from robq_sim.scenarios import load_scenario
    from robq_sim.scenarios.build import build_plant

    sc = load_scenario(scenario)
    plant = build_plant(sc, NoiseModel(sc.noise), 0)
    plant.reset([np.zeros(2)] * len(plant.axes))
    arm = plant.arm  # type: ignore[attr-defined]  # an arm scenario's plant
    for _ in range(3):  # past the first periods, which go through the bindings
        arm.step(np.zeros(3))
    d = arm.data
    q0, v0, act0, ctrl0 = d.qpos.copy(), d.qvel.copy(), d.act.copy(), d.ctrl.copy()
    period = _period_call(arm)

    def timer(steps: int) -> float:
        per = []
        for _ in range(3):
            t0 = time.perf_counter()
            for _ in range(steps):
                d.qpos[:], d.qvel[:], d.act[:], d.ctrl[:] = q0, v0, act0, ctrl0
                period()
            per.append((time.perf_counter() - t0) / steps * 1e6)
        return float(np.median(per))

    return timer


def bench_arm_loop(steps: int = 1000, repeat: int = 3) -> dict[str, Any]:
    """The arm's inverse-dynamics inner loop alone: ``ArmPlant.step`` over the commands of a
    closed-loop ``arm`` run (seed 3), ``steps`` control steps of 10 physics steps; median and
    spread over ``repeat`` passes, in us per physics step."""
    from robq_sim.plants.arm import ArmPlant
    from robq_sim.runner import run

    table = run("arm", seed=3, steps=steps, figures=False, progress=False).table
    axis = np.asarray(table.column("axis").to_pylist())
    u = table.column("u_0").to_numpy()
    us = np.stack([u[axis == a][:steps] for a in ("X", "Y", "Z")], axis=1)
    plant = ArmPlant()
    n_phys = steps * plant.config.substeps
    per = []
    for _ in range(repeat):
        plant.reset(np.zeros((3, 2)))
        t0 = time.perf_counter()
        for uk in us:
            plant.step(uk)
        per.append((time.perf_counter() - t0) / n_phys * 1e6)
    return {"steps": steps, "physics_steps": n_phys, "median_us": float(np.median(per)),
            "min_us": float(np.min(per)), "max_us": float(np.max(per)), "repeat": repeat,
            "contact_steps": plant.contact_steps}


def _pair(v: tuple[float, float], fmt: str) -> str:
    return "/".join(format(x, fmt) for x in v if not math.isnan(x))


# --------------------------------------------------------------------------- driver
#: The sections run_benchmarks measures, in order (the progress bar counts them).
BENCH_SECTIONS = ("cvxpy_rebuild_clarabel", "cvxpy_param_clarabel", "cvxpy_param_scs", "fast",
                  "filter_step", "sweep", "filter_outputs", "agreement", "paper_run", "arm_run",
                  "arm_loop", "footprint")


def run_benchmarks(*, quick: bool = False, agreement_count: int = 1000, seed: int = 0,
                   progress: bool | None = None) -> dict:
    """Measure latencies (us per call), the n-sweep, the filter at p = 1..3, the agreement
    sweep and the two whole runs; ``quick`` does fewer of each (a smoke run for CI).
    ``progress``: a bar over the sections (None: on a terminal, see robq_sim.progress)."""
    from robq_sim.kernels import set_kernel_path
    from robq_sim.warmup import compile_kernels

    compile_kernels()  # the compiled paths are measured (and the child processes find them)
    set_kernel_path("compiled")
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

    lat["cvxpy_rebuild_clarabel"] = _latency(rebuild, steps[: 3 if quick else 30])
    done("cvxpy_rebuild_clarabel")
    clar = RobustSDPController("clarabel")
    lat["cvxpy_param_clarabel"] = _latency(clar.control, steps[: 30 if quick else 300])
    done("cvxpy_param_clarabel")
    scs = RobustSDPController("scs")
    lat["cvxpy_param_scs"] = _latency(scs.control, steps[: 10 if quick else 100])
    done("cvxpy_param_scs")
    fast = FastRobustController()
    lat["fast"] = _latency(fast.control, steps, repeat=3 if quick else 40)
    done("fast")

    from robq_sim.estimation import SetMembershipFilter

    filt = SetMembershipFilter(steps[0].xhat, steps[0].P, on_inconsistent="inflate")

    def fstep(args: dict[str, Any]) -> None:
        filt.estimate = args["est"]  # replay the recorded run step by step
        filt.step(args["u"], args["y"], A=args["A"], B=args["B"], C=args["C"], W=args["W"],
                  V=args["V"], check=False)  # as the runner calls it: inputs validated once

    lat["filter_step"] = _latency(fstep, fsteps[:100], repeat=2 if quick else 10)
    filter_n2 = bench_filter_n2(fsteps[:100], repeat=2 if quick else 10)
    filter_outputs_n2 = bench_filter_outputs(n=2, steps=30 if quick else 100,
                                             repeat=2 if quick else 10, seed=seed)
    done("filter_step")
    sweep = bench_sweep(20 if quick else 200, seed)
    done("sweep")
    filter_outputs = bench_filter_outputs(steps=30 if quick else 100, repeat=2 if quick else 10,
                                          seed=seed)
    done("filter_outputs")
    agreement = _agreement(min(agreement_count, 20) if quick else agreement_count, seed + 1)
    done("agreement")
    paper_run = bench_paper_run(3 if quick else 20)
    done("paper_run")
    arm_run = bench_arm_run(200 if quick else 1000)
    servo_run = bench_arm_run(200 if quick else 1000, "arm-servo")
    done("arm_run")
    arm_loop = bench_arm_loop(200 if quick else 1000, repeat=1 if quick else 3)
    done("arm_loop")
    servo_architectures = bench_servo_architectures(200 if quick else 1000, 1 if quick else 2)
    from robq_sim.bench.footprint import process_cost, row_memory

    rows_memory = row_memory(2000 if quick else 20000)
    process = process_cost(repeat=1 if quick else 3)
    done("footprint")
    bar.close()
    speedup = lat["cvxpy_param_clarabel"]["median_us"] / lat["fast"]["median_us"]
    return {
        "meta": {"quick": quick, "seed": seed, "python": platform.python_version(),
                 "machine": platform.machine(), "example2_steps": len(steps),
                 "fast_fallbacks": fast.fallbacks},
        "latency": lat,
        "sweep": sweep,
        "filter_outputs": filter_outputs,
        "filter_n2": filter_n2,
        "filter_outputs_n2": filter_outputs_n2,
        "agreement": agreement,
        "speedup_fast_vs_param_clarabel": speedup,
        "paper_run": paper_run,
        "arm_run": arm_run,
        "servo_run": servo_run,
        "arm_loop": arm_loop,
        "servo_architectures": servo_architectures,
        "row_memory": rows_memory,
        "process": process,
    }


_LABELS = {
    "cvxpy_rebuild_clarabel": "CVXPY rebuilt each step (Clarabel)",
    "cvxpy_param_clarabel": "CVXPY parametrised, Clarabel",
    "cvxpy_param_scs": "CVXPY parametrised, SCS",
    "fast": "fast (FastRobustController.control), warm",
    "filter_step": "set-membership filter step (Example 2: n=2, p=1)",
}


def _fmt_time(us: float) -> str:
    if us >= 1e6:
        return f"{us / 1e6:8.3f} s "
    if us >= 1e3:
        return f"{us / 1e3:8.3f} ms"
    return f"{us:8.1f} us"


def format_table(results: dict) -> str:
    """A plain-text table of the results of ``run_benchmarks``: every figure measured in
    that call, ratios taken within it."""
    lines = _latency_lines(results)
    lines += _sweep_lines(results.get("sweep"))
    lines += _filter_lines(results)
    lines += _agreement_lines(results)
    lines += _run_lines(results)
    lines.extend(servo_architecture_lines(results.get("servo_architectures")))
    lines += _footprint_lines(results)
    return "\n".join(lines)


def _latency_lines(results: dict) -> list[str]:
    """The per-step latency table and the fast backend's speed-up."""
    lines = [f"per-step latency on Example-2 steps ({results['meta']['example2_steps']} steps "
             f"of closed-loop runs)", f"{'':<46} {'median':>11} {'p99':>11} {'calls':>7}",
             "-" * 78]
    for key, row in results["latency"].items():
        lines.append(f"{_LABELS.get(key, key):<46} {_fmt_time(row['median_us']):>11} "
                     f"{_fmt_time(row['p99_us']):>11} {row['count']:>7d}")
    lines.append("-" * 78)
    lines.append(f"speed-up fast vs parametrised Clarabel (median): "
                 f"{results['speedup_fast_vs_param_clarabel']:.0f}x")
    return lines


def _sweep_lines(sw: dict[str, Any] | None) -> list[str]:
    """The n-sweep table (none without a sweep)."""
    if not sw:
        return []
    cnt = next(iter(sw.values()))["count"]
    lines = ["", "n-sweep: FastRobustController.control (cold: reset ahead of each call) vs "
             "CVXPY parametrised + Clarabel,", f"  {cnt} random well-posed instances per "
             "size, interleaved call by call; medians",
             f"{'n, m':<6} {'fast':>10} {'CVXPY':>10} {'ratio':>7}", "-" * 40]
    for row in sw.values():
        flag = f"  ({row['fast_fallbacks']} fallbacks)" if row["fast_fallbacks"] else ""
        flag += f"  ({row['cvxpy_failed']} CVXPY inaccurate)" if row["cvxpy_failed"] else ""
        lines.append(f"{row['n']:>2}, {row['m']:<2} {row['fast_median_us']:>8.1f}us "
                     f"{row['cvxpy_median_us']:>8.0f}us {row['ratio']:>6.1f}x{flag}")
    return lines


def _output_rows(rows: dict[str, dict[str, Any]]) -> list[str]:
    """One line per output count p of :func:`bench_filter_outputs`."""
    return [f"p = {row['p']}: {row['median_us']:8.1f} us  (p99 {row['p99_us']:.1f}, "
            f"{row['ratio_to_first']:.2f}x p = 1)" for row in rows.values()]


def _filter_lines(results: dict) -> list[str]:
    """The filter step: compiled against general at n = 2, and p = 1..3 at n = 2 and n = 6."""
    lines: list[str] = []
    fn2 = results.get("filter_n2")
    if fn2:
        c, g = fn2["compiled"]["median_us"], fn2["general"]["median_us"]
        lines += ["", "filter step, Example 2 (n = 2, p = 1, check=False), side by side in this run: "
                  f"compiled {c:.1f} us, general path {g:.1f} us ({g / c:.1f}x)"]
    fo2 = results.get("filter_outputs_n2")
    if fo2:
        lines += ["SetMembershipFilter.step, n = 2, p outputs (one compiled call: the scalar "
                  "fusion for p = 1, the whitened one for p >= 2), median us"]
        lines += _output_rows(fo2)
    fo = results.get("filter_outputs")
    if fo:
        lines += ["", "SetMembershipFilter.step, n = 6, p outputs (minimum volume, check=False, "
                  "compiled), median us", "-" * 78]
        lines += _output_rows(fo)
    return lines


def _agreement_lines(results: dict) -> list[str]:
    """The fast-vs-oracle agreement over random instances."""
    ag = results["agreement"]
    return ["",
            f"agreement over {ag['count']} random instances: worst |dlambda|/lambda = "
            f"{ag['worst_lam_rel']:.2e} (Clarabel); worst |du|/scale(u) = "
            f"{ag['worst_u_rel']:.2e} vs Clarabel, {ag['worst_u_rel_scs']:.2e} vs SCS "
            f"({ag['scs_failed']} SCS failures); worst certified gap = "
            f"{ag['worst_certified_gap_rel']:.2e}",
            f"  fast not certified: {ag['fast_not_optimal']}, oracle failed: "
            f"{ag['oracle_failed']}, fallbacks in the Example-2 run: "
            f"{results['meta']['fast_fallbacks']}"]


def _run_lines(results: dict) -> list[str]:
    """The whole runs: paper-example2, the two arm runs and the arm's inner loop alone."""
    lines = []
    pr = results.get("paper_run")
    if pr:
        lines.append(f"whole 30-step paper-example2 run, loop wall time (controller, plant, "
                     f"filter, table rows; files excluded): median {pr['median_wall_ms']:.2f} ms, "
                     f"max {pr['max_wall_ms']:.2f} ms over {pr['runs']} seeds; whole run call "
                     f"(table and metrics built) {pr['median_call_ms']:.2f} ms")
    ar = results.get("arm_run")
    if ar:
        lines.append(f"arm run (inverse dynamics), {ar['steps']} control steps = {ar['sim_s']:.1f} s "
                     f"simulated: {ar['wall_s']:.2f} s loop wall time (table rows included), "
                     f"{ar['realtime_factor']:.1f}x real time (containment "
                     f"{100 * ar['containment_rate']:.0f}%)" + _floor_text(ar))
    sr = results.get("servo_run")
    if sr:
        ratio = f"; {ar['wall_s'] / sr['wall_s']:.2f}x the inverse-dynamics run's speed" if ar else ""
        lines.append(f"arm run (joint servo, IK every step), {sr['steps']} control steps: "
                     f"{sr['wall_s']:.2f} s loop wall time (table rows included), "
                     f"{sr['realtime_factor']:.1f}x real time (containment "
                     f"{100 * sr['containment_rate']:.0f}%){ratio}" + _floor_text(sr))
    al = results.get("arm_loop")
    if al:
        lines.append(f"arm inner loop alone (ArmPlant.step, {al['physics_steps']} physics steps): "
                     f"{al['median_us']:.1f} us per physics step (median of {al['repeat']}, "
                     f"{al['min_us']:.1f}-{al['max_us']:.1f})")
    return lines


def _footprint_lines(results: dict) -> list[str]:
    """Memory per step, a whole process's cost and the campaign's throughput."""
    lines = []
    rm = results.get("row_memory")
    if rm:
        lines.append(f"memory held per step over the second half of a {rm['steps']}-step "
                     f"{rm['scenario']} run (tracemalloc + Arrow's pool): "
                     f"{rm['bytes_per_step']:.0f} B, {rm['ratio']:.2f}x the table's Arrow row "
                     f"({rm['arrow_row_bytes']:.0f} B)")
    pc = results.get("process")
    if pc:
        lines.append(f"a process of `robq-sim run {pc['scenario']} --steps {pc['steps']} "
                     f"--no-figures` (median of {pc['processes']}, the child's own usage): "
                     f"{pc['wall_s']:.2f} s wall, {pc['cpu_s']:.2f} s CPU, "
                     f"{pc['peak_rss_mib']:.0f} MiB peak RSS")
    rows = results.get("campaign_scaling") or ([results["campaign"]] if results.get("campaign")
                                               else [])
    lines.extend(campaign_text(cp) for cp in rows)
    if len(rows) > 1:
        lines.append(campaign_scaling_text(rows))
    return lines


def _floor_text(row: dict[str, Any]) -> str:
    fl = row.get("mj_step_floor")
    if not fl:
        return ""
    loop_us = row["wall_s"] / row["steps"] * 1e6
    return (f"\n  raw mujoco.mj_step(m, d, {fl['nstep']}) on the same model: "
            f"{fl['us_per_control_step']:.1f} us per control step; the whole loop "
            f"{loop_us:.1f} us per control step, {100 * fl['loop_share']:.1f}% of that "
            f"floor's speed"
            + (f" ({100 * fl['loop_share_range'][0]:.1f}-{100 * fl['loop_share_range'][1]:.1f}% "
               f"over {fl['rounds']} rounds, each beside its own floor passes)"
               if "loop_share_range" in fl else "")
            + (f" (per control step: {fl['us_in_plant']:.0f} us in the environment's step, "
               f"{fl['us_outside_plant']:.0f} us in the loops and the rows)"
               if "us_in_plant" in fl else "")
            + (f"\n  the plant's own control period alone (its compiled physics call, same "
               f"state): {fl['period_us']:.1f} us per control step, so a loop costing nothing "
               f"beyond it would reach {100 * fl['period_share']:.1f}% of the floor's speed"
               if "period_us" in fl else ""))


def bench_servo_architectures(steps: int = 1000, repeats: int = 2) -> dict[str, dict[str, float]]:
    """Whole closed loops side by side in this call: the inverse-dynamics ``arm`` run and the
    ``arm-servo`` run on each servo architecture (:func:`robq_sim.plants.servo_tuning.loop_speed`,
    seed 3, alternated, ``repeats`` rounds, the best kept: a case's first run in a process
    also pays its first calls), compute time, real-time factor and containment each."""
    from robq_sim.plants.servo import SERVO_ARCHITECTURES
    from robq_sim.plants.servo_tuning import loop_speed

    return loop_speed(steps=steps, repeats=repeats, architectures=SERVO_ARCHITECTURES)


def servo_architecture_lines(rows: dict[str, dict[str, float]] | None) -> list[str]:
    """One line per inner loop / servo architecture of :func:`bench_servo_architectures`."""
    if not rows:
        return []
    out = ["arm runs side by side (this call; compute time of the whole loop, the best of the rounds):"]
    for name, r in rows.items():
        out.append(f"  {name:<24} {r['compute_s']:.2f} s = {r['realtime_factor']:.1f}x real time "
                   f"(containment {100 * r['containment_rate']:.0f}%)")
    return out




def campaign_text(cp: dict[str, Any]) -> str:
    """The campaign throughput line (``campaign_throughput``'s result), measured in this call."""
    line = (f"campaign of {cp['n_runs']} paper-example2 runs on {cp['workers']} Dask workers "
            f"({cp.get('scheduler', 'LocalCluster')}, started and warmed first): "
            f"{cp['wall_s']:.1f} s wall, {cp['runs_per_s']:.1f} runs/s, {cp['ok']} ok")
    if cp.get("cpu_ms_per_run") is not None:
        by = cp.get("cpu_ms_per_run_by_process") or {}
        split = " + ".join(f"{k} {v:.2f}" for k, v in by.items())
        line += (f", {cp['cpu_ms_per_run']:.2f} ms CPU per run (client, scheduler, nannies, workers"
                 + (f": {split}" if split else "") + ")")
    if cp.get("overhead_ms_per_run") is not None:
        rounds = cp.get("rounds") or []
        lo_hi = cp.get("overhead_ms_range")
        spread = (f", median of {len(rounds)} rounds, {lo_hi[0]:.2f} to {lo_hi[1]:.2f}"
                  if rounds and lo_hi else "")
        line += (f"; one run alone in the workers {cp['run_cpu_ms']:.2f} ms CPU (timed between "
                 f"the rounds), so the campaign adds {cp['overhead_ms_per_run']:.2f} ms per run"
                 f"{spread}")
    if cp.get("outside_runs_ms_per_run") is not None:
        lo, hi = cp["outside_runs_ms_range"]
        line += (f"; outside the runs' own threads (Dask, streaming, the store; the same rounds) "
                 f"{cp['outside_runs_ms_per_run']:.2f} ms per run ({lo:.2f} to {hi:.2f})")
    return line


def campaign_scaling_text(rows: list[dict[str, Any]]) -> str:
    """Each campaign against the adjacent one of another worker count (rows 1-2, 3-4, ...
    when the counts alternate), and the median ratio, measured in this call."""
    pairs: list[tuple[int, int]] = []
    i = 1
    while i < len(rows):
        if rows[i]["workers"] != rows[i - 1]["workers"]:
            pairs.append((i - 1, i))
            i += 2
        else:
            i += 1
    if not pairs:
        return "no two adjacent campaigns with different worker counts"
    parts, ratios = [], []
    for a, b in pairs:
        lo, hi = sorted((rows[a], rows[b]), key=lambda cp: cp["workers"])
        r = hi["runs_per_s"] / lo["runs_per_s"]
        ratios.append(((hi["workers"], lo["workers"]), r))
        parts.append(f"campaigns {a + 1}-{b + 1}: {hi['workers']} workers / {lo['workers']}: "
                     f"{r:.2f}x the runs per second (wall), "
                     f"{hi['cpu_ms_per_run'] / lo['cpu_ms_per_run']:.2f}x the CPU per run")
    for counts in dict.fromkeys(c for c, _ in ratios):
        rs = [r for c, r in ratios if c == counts]
        if len(rs) > 1:
            parts.append(f"median {counts[0]} workers / {counts[1]} of {len(rs)} pairs: "
                         f"{float(np.median(rs)):.2f}x")
    return "; ".join(parts)

