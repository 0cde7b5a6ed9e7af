"""A 1-step process side by side: ``robq-sim run SCENARIO --steps 1 --no-figures`` under
two source trees, interleaved process by process, each child's own CPU time and peak RSS
(os.wait4), and its wall time (which the machine's load moves).

    python scripts/process_side_by_side.py BEFORE_TREE AFTER_TREE [--rounds 10]

Each tree is put first on PYTHONPATH; its numba cache must be warm (run it once first).
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time

CODE = "import sys; from robq_sim.cli import main; sys.exit(main())"


def one(tree: str, scenario: str, steps: int) -> tuple[float, float, float]:
    env = dict(os.environ, PYTHONPATH=tree, ROBQ_KERNELS="compiled")
    with tempfile.TemporaryDirectory(prefix="robq-sbs-") as tmp:
        cmd = [sys.executable, "-c", CODE, "run", scenario, "--steps", str(steps), "--no-figures",
               "--quiet", "--out", os.path.join(tmp, "r")]
        t0 = time.perf_counter()
        # cwd: ``-c`` puts the working directory first on the path, which may be a checkout
        proc = subprocess.Popen(cmd, env=env, cwd=tmp, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)
        _, status, ru = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - t0
        if os.waitstatus_to_exitcode(status) != 0:
            raise SystemExit(f"{tree}: exit {os.waitstatus_to_exitcode(status)}")
    return wall, ru.ru_utime + ru.ru_stime, ru.ru_maxrss / 1024.0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("before")
    ap.add_argument("after")
    ap.add_argument("--rounds", type=int, default=10)
    ap.add_argument("--scenario", default="paper-example2")
    ap.add_argument("--steps", type=int, default=1)
    a = ap.parse_args()
    res: dict[str, list[tuple[float, float, float]]] = {a.before: [], a.after: []}
    for _ in range(a.rounds):
        for tree in (a.before, a.after):
            res[tree].append(one(tree, a.scenario, a.steps))
    ratios = [b[1] / c[1] for b, c in zip(res[a.before], res[a.after], strict=True)]
    for tree, rows in res.items():
        w, c, r = (statistics.median(x[i] for x in rows) for i in range(3))
        print(f"{tree}: median wall {w:.2f} s, CPU {c:.3f} s, peak RSS {r:.0f} MiB "
              f"({a.rounds} processes)")
    print(f"CPU before/after per pair: median {statistics.median(ratios):.2f}x "
          f"(range {min(ratios):.2f}-{max(ratios):.2f}x)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
