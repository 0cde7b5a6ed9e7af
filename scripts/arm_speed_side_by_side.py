#!/usr/bin/env python
"""Time the arm's inverse-dynamics loop against an earlier commit's, side by side in one process.

Usage: ``python scripts/arm_speed_side_by_side.py [--before REV] [--repeats N] [--steps N]``
(default REV 8cc39ed, the commit before the compiled inner loop; 5 repeats; 1000 control
steps = 10 s, 10,000 physics steps). REV's ``robq_sim/plants/arm.py`` is read with ``git show``
and loaded as a module beside the current one; everything else is the current code. Two
figures, alternating before/after within each repeat so that both see the same machine load:

- plant: ``ArmPlant.step`` driven by the commands of a closed-loop ``arm`` run (seed 3);
- run: the whole ``arm`` scenario (``runner.run``, seed 3, fast backend): its compute time,
  with the before plant patched into the runner's arm adapter.

Prints each repeat, the median of each, and the paired ratio before/after (median, min, max).
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import ModuleType
from typing import Any

__all__ = ["main"]

REPO = Path(__file__).resolve().parents[1]


def _load_before(rev: str, tmp: Path) -> ModuleType:
    src = subprocess.run(["git", "-C", str(REPO), "show", f"{rev}:robq_sim/plants/arm.py"],
                         check=True, capture_output=True, text=True).stdout
    path = tmp / "arm_before.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location("arm_before", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["arm_before"] = mod
    spec.loader.exec_module(mod)
    return mod


def _time_plant(cls: Any, us: Any) -> float:
    plant = cls()
    plant.reset([[0.0, 0.0]] * 3)
    t0 = time.perf_counter()
    for u in us:
        plant.step(u)
    return time.perf_counter() - t0


def _time_run(cls: Any, steps: int) -> float:
    from robq_sim.plants import arm_run
    from robq_sim.runner import run

    saved = arm_run.ArmPlant
    arm_run.ArmPlant = cls
    try:
        r = run("arm", seed=3, steps=steps, figures=False, progress=False)
    finally:
        arm_run.ArmPlant = saved
    return float(r.summary["compute_s"])


def main(argv: list[str] | None = None) -> int:
    """Measure and print; returns the exit code."""
    os.environ.setdefault("MUJOCO_GL", "disable")
    sys.path.insert(0, str(REPO))
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--before", default="8cc39ed", help="git revision of the 'before' arm.py")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--steps", type=int, default=1000, help="control steps (10 physics each)")
    args = parser.parse_args(argv)

    import numpy as np

    from robq_sim.plants.arm import ArmPlant
    from robq_sim.runner import run

    with tempfile.TemporaryDirectory() as tmp:
        before = _load_before(args.before, Path(tmp))
        table = run("arm", seed=3, steps=args.steps, figures=False, progress=False).table
        axis = np.asarray(table.column("axis").to_pylist())
        u = table.column("u_0").to_numpy()
        us = np.stack([u[axis == a][: args.steps] for a in ("X", "Y", "Z")], axis=1)
        _time_plant(ArmPlant, us[:20])  # warm-up (the kernel's cache load)
        _time_plant(before.ArmPlant, us[:20])
        rows: dict[str, list[tuple[float, float]]] = {"plant": [], "run": []}
        for i in range(args.repeats):
            b, a = _time_plant(before.ArmPlant, us), _time_plant(ArmPlant, us)
            rows["plant"].append((b, a))
            rb, ra = _time_run(before.ArmPlant, args.steps), _time_run(ArmPlant, args.steps)
            rows["run"].append((rb, ra))
            print(f"repeat {i}: plant {b:.3f} s -> {a:.3f} s ({b / a:.2f}x); "
                  f"run compute {rb:.3f} s -> {ra:.3f} s ({rb / ra:.2f}x)", flush=True)
    n_phys = 10 * args.steps
    for name, pairs in rows.items():
        bs, as_ = [p[0] for p in pairs], [p[1] for p in pairs]
        ratios = [p[0] / p[1] for p in pairs]
        print(f"{name}: before median {statistics.median(bs):.3f} s "
              f"({statistics.median(bs) / n_phys * 1e6:.1f} us per physics step), "
              f"after median {statistics.median(as_):.3f} s "
              f"({statistics.median(as_) / n_phys * 1e6:.1f} us per physics step); "
              f"ratio median {statistics.median(ratios):.2f}x "
              f"(min {min(ratios):.2f}x, max {max(ratios):.2f}x, {len(ratios)} pairs)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
