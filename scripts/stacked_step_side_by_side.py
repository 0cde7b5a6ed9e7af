#!/usr/bin/env python
"""Time the environment's stacked step against its plain step, side by side in one process.

Usage: ``python scripts/stacked_step_side_by_side.py [--scenario NAME ...] [--steps N]
[--chunk N] [--in-loop]`` (default the ``arm`` and ``arm-servo`` scenarios, 1000 steps in chunks of
100). Two environments of the scenario, seeded alike, replay the commands of a closed-loop
run of it (seed 3), so that both step through the same states: one by
``Environment.step(list(U))``, the other by ``Environment.step_stacked(U)`` (the plain step
where it returns None: a reset's first two periods). Chunk by chunk, alternating which goes
first, each is timed over the same steps, and the plant's compiled period alone
(:func:`robq_sim.bench.timing._period_timer`, the figure the bench calls ``period_us``) is
timed between them. Prints per chunk and the medians: us per step of each, their ratio, and
each one's time beyond the period (the Python around it, with the read-outs and the
reading's compiled calls). At the end the two environments' MuJoCo states, step counts and
tracker streams are compared byte for byte.

A second pass (the same A/B chunks on two fresh environments) times the compiled calls
from inside: each call of the plain plant's fused step kernel, and of the bound stacked
step's two compiled calls (its period and its reading), is wrapped in two ``perf_counter``
reads, and the step's time less those calls' is the Python around them (the wrappers' own
cost, ~0.1 us a call, counted in it: an upper bound). A third figure is the stacked step's
Python outside the arm's period alone: the bound step's period call replaced by a no-op
returning its QUIET verdict (the read-outs stay those of the last period, so the draws and
the reading's compiled call still run), ``timeit``'s best of 5 x 20000 calls (warm caches:
a lower bound).

``--in-loop`` times the environment's steps inside closed-loop runs instead
(:func:`in_loop`): there MuJoCo's physics evicts the Python from the caches between steps,
so each line costs more than in the chunks above.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

__all__ = ["main"]


def _env(name: str, seed: int):  # type: ignore[no-untyped-def]
    from robq_sim.noise import NoiseModel
    from robq_sim.scenarios import load_scenario
    from robq_sim.scenarios.build import build_environment, build_plant

    sc = load_scenario(name)
    nm = NoiseModel(sc.noise)
    env = build_environment(sc, nm, build_plant(sc, nm, seed))
    env.seed(seed)
    env.reset()
    return env


def _commands(name: str, steps: int) -> np.ndarray:
    """(steps, L, 1) the controls u(k) of a closed-loop run of ``name`` (seed 3)."""
    from robq_sim.runner import run

    t = run(name, seed=3, steps=steps, figures=False, progress=False).table
    k = np.asarray(t.column("k").to_numpy(), dtype=int)
    u = np.asarray(t.column("u_0").to_numpy(zero_copy_only=False), dtype=float)
    L = int(k.size // (k.max() + 1))
    U = u.reshape(-1, L)[:-1][:steps]  # rows by k, then by axis; the last k has no control
    return np.ascontiguousarray(U[:, :, None])


def _warm(name: str, U: np.ndarray) -> None:
    """A few stacked steps on a throwaway environment: the kernels' first calls (loading
    their machine code) out of the timed chunks."""
    env = _env(name, 3)
    for u in U[:5]:
        if env.step_stacked(u) is None:
            env.step(list(u))


class _Inside:
    """Wraps compiled calls to sum their time (s) from inside the wrapper."""

    def __init__(self) -> None:
        self.s = 0.0

    def wrap(self, fn):  # type: ignore[no-untyped-def]
        perf = time.perf_counter

        def timed(*args):  # type: ignore[no-untyped-def]
            t0 = perf()
            out = fn(*args)
            self.s += perf() - t0
            return out

        return timed


def _instrument(env, inside: _Inside) -> None:  # type: ignore[no-untyped-def]
    """Time the plain ``env``'s arm's fused step kernel."""
    from robq_sim.plants import _arm_kernel
    from robq_sim.plants.servo import ServoPlant

    arm = env.plant.arm
    if isinstance(arm, ServoPlant):
        arm._step_kernel = inside.wrap(arm._step_kernel)
    else:  # the module's entry point, looked up at every call: patched for this plant only
        import types

        mod = types.SimpleNamespace(**{k: getattr(_arm_kernel, k) for k in dir(_arm_kernel)
                                       if not k.startswith("__")})
        mod.step_packed = inside.wrap(_arm_kernel.step_packed)
        arm._kernel = mod


def _bound_cells(env) -> dict:  # type: ignore[no-untyped-def]
    """The cells of ``env``'s bound stacked step (its compiled calls ``kern`` and ``read``)."""
    step = env._bound.step
    return dict(zip(step.__code__.co_freevars, step.__closure__ or (), strict=True))


def _instrument_bound(env, inside: _Inside) -> None:  # type: ignore[no-untyped-def]
    """Time the bound stacked step's two compiled calls (the period, the reading)."""
    cells = _bound_cells(env)
    for key in ("kern", "read"):
        cells[key].cell_contents = inside.wrap(cells[key].cell_contents)


def compare(name: str, steps: int, chunk: int) -> None:
    from robq_sim.bench.timing import _period_timer

    U = _commands(name, steps + 2)
    assert U.shape[0] == steps + 2 and np.isfinite(U).all()
    _warm(name, U)
    plain, stacked = _env(name, 3), _env(name, 3)
    period_of = _period_timer(name)
    for k in range(2):  # a reset's first two periods are plain either way
        plain.step(list(U[k]))
        stacked.step(list(U[k]))
    rows = []
    perf = time.perf_counter
    for c, k0 in enumerate(range(2, steps + 2, chunk)):
        block = U[k0:k0 + chunk]
        t = {}
        for which in (("plain", "stacked") if c % 2 == 0 else ("stacked", "plain")):
            if which == "plain":
                step = plain.step
                t0 = perf()
                for u in block:
                    step(list(u))
                t["plain"] = (perf() - t0) / len(block) * 1e6
            else:
                sstep = stacked.step_stacked
                t0 = perf()
                for u in block:
                    if sstep(u) is None:
                        raise SystemExit(f"{name}: the stacked step returned None at k = {stacked.k}")
                t["stacked"] = (perf() - t0) / len(block) * 1e6
        t["period"] = period_of(len(block))
        rows.append(t)
        print(f"{name} chunk {c:2d}: plain {t['plain']:7.2f} us  stacked {t['stacked']:7.2f} us  "
              f"period {t['period']:6.2f} us  stacked/plain {t['stacked'] / t['plain']:.3f}")
    med = {key: statistics.median(r[key] for r in rows) for key in ("plain", "stacked", "period")}
    ratio = statistics.median(r["stacked"] / r["plain"] for r in rows)
    beyond_p = statistics.median(r["plain"] - r["period"] for r in rows)
    beyond_s = statistics.median(r["stacked"] - r["period"] for r in rows)
    da, db = plain.plant.arm.data, stacked.plant.arm.data  # type: ignore[attr-defined]
    same = (plain.k == stacked.k and all(getattr(da, f).tobytes() == getattr(db, f).tobytes()
                                         for f in ("qpos", "qvel", "act", "ctrl"))
            and plain._rng_v.bit_generator.state == stacked._rng_v.bit_generator.state)
    print(f"{name}: medians over {len(rows)} chunks of {chunk}: plain {med['plain']:.2f} us, stacked "
          f"{med['stacked']:.2f} us, period {med['period']:.2f} us; stacked/plain {ratio:.3f}; beyond "
          f"the period: plain {beyond_p:.2f} us, stacked {beyond_s:.2f} us; same states: {same}")
    _inside_pass(name, U, chunk)
    _noop_pass(name, U)


def _noop_pass(name: str, U: np.ndarray) -> None:
    """The stacked step's Python outside the arm's step (a no-op in its place)."""
    import timeit

    env = _env(name, 3)
    for u in U[:3]:
        if env.step_stacked(u) is None:
            env.step(list(u))
    cells = _bound_cells(env)
    quiet = cells["QUIET"].cell_contents
    cells["kern"].cell_contents = lambda *args: quiet  # the period done, nothing to take on
    u = U[3]
    n = 20000
    best = min(timeit.repeat(lambda: env.step_stacked(u), number=n, repeat=5)) / n * 1e6
    print(f"{name}: the stacked step with the arm's step a no-op: {best:.2f} us (best of 5 x {n})")


def _inside_pass(name: str, U: np.ndarray, chunk: int) -> None:
    """The second pass: the Python around the compiled calls, plain and stacked."""
    plain, stacked = _env(name, 3), _env(name, 3)
    ins_p, ins_s = _Inside(), _Inside()
    _instrument(plain, ins_p)
    for k in range(3):  # a reset's two plain periods, then the stacked step that binds
        plain.step(list(U[k]))
        if k < 2 or stacked.step_stacked(U[k]) is None:
            stacked.step(list(U[k]))
    _instrument_bound(stacked, ins_s)
    perf = time.perf_counter
    rows = []
    for c, k0 in enumerate(range(3, U.shape[0], chunk)):
        block = U[k0:k0 + chunk]
        t = {}
        for which in (("plain", "stacked") if c % 2 == 0 else ("stacked", "plain")):
            ins = ins_p if which == "plain" else ins_s
            ins.s = 0.0
            t0 = perf()
            if which == "plain":
                step = plain.step
                for u in block:
                    step(list(u))
            else:
                sstep = stacked.step_stacked
                for u in block:
                    sstep(u)
            total = perf() - t0
            t[which] = (total - ins.s) / len(block) * 1e6
            t[which + "_in"] = ins.s / len(block) * 1e6
        rows.append(t)
    med = {key: statistics.median(r[key] for r in rows) for key in rows[0]}
    print(f"{name}: inside the compiled calls: plain {med['plain_in']:.2f} us, stacked "
          f"{med['stacked_in']:.2f} us; the Python around them: plain {med['plain']:.2f} us, "
          f"stacked {med['stacked']:.2f} us (medians over {len(rows)} chunks)")


def in_loop(name: str, steps: int, runs: int = 5) -> None:
    """The environment's steps inside closed-loop runs (``run(name, seed=3, steps)``): the
    runner's wall time in them per step (``plant_s``, the bench's ``us_in_plant``), the plant
    kernels' own time (each compiled entry point the steps call wrapped in two
    ``perf_counter`` reads) and their difference, the Python in the steps (the wrappers' own
    cost counted in it: an upper bound); the run of the median difference of ``runs``."""
    from robq_sim.plants import _arm_kernel, _servo_kernel
    from robq_sim.runner import run

    inside = _Inside()
    saved = []
    for mod, key in ((_arm_kernel, "step_packed"), (_arm_kernel, "stacked_period"),
                     (_servo_kernel, "step_packed"), (_servo_kernel, "stacked_period"),
                     (_servo_kernel, "stacked_reading")):
        if hasattr(mod, key):  # (a tree without the bound step has no stacked_period)
            saved.append((mod, key, getattr(mod, key)))
            setattr(mod, key, inside.wrap(getattr(mod, key)))
    try:
        run(name, seed=3, steps=50, figures=False, progress=False)  # first calls, out of the runs
        rows = []
        for _ in range(runs):
            inside.s = 0.0
            r = run(name, seed=3, steps=steps, figures=False, progress=False)
            plant = r.summary["plant_s"] / steps * 1e6
            rows.append((plant - inside.s / steps * 1e6, plant))
    finally:
        for mod, key, fn in saved:
            setattr(mod, key, fn)
    rows.sort()
    py, plant = rows[len(rows) // 2]
    print(f"{name}: in closed-loop runs ({runs} of {steps} steps, the median): {plant:.1f} us a step in "
          f"the environment's steps, {plant - py:.1f} us of it in the plant's compiled calls, "
          f"{py:.2f} us of Python (range {rows[0][0]:.2f}-{rows[-1][0]:.2f})")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", nargs="*", default=["arm", "arm-servo"])
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--chunk", type=int, default=100)
    ap.add_argument("--in-loop", action="store_true",
                    help="time the environment's steps inside closed-loop runs instead")
    args = ap.parse_args(argv)
    for name in args.scenario:
        if args.in_loop:
            in_loop(name, args.steps)
        else:
            compare(name, args.steps, args.chunk)


if __name__ == "__main__":
    main()
