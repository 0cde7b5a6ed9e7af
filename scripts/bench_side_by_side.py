"""Time whole runs of two checkouts of robq-sim side by side: one process per checkout,
runs interleaved one for one (the order alternating), so both see the same machine load.

    git worktree add /tmp/robq-before 0fa3c49
    python scripts/bench_side_by_side.py /tmp/robq-before . --scenario paper-example2 --pairs 80
    python scripts/bench_side_by_side.py /tmp/robq-before . --scenario arm --steps 1000 --pairs 4

Prints, per checkout, the medians of the loop wall time (``summary["wall_s"]``), the
compute time and the whole ``run`` call (the scenario loaded once; no files written),
and the ratios: of the medians, and per pair (median and quartiles).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

import numpy as np

_CHILD = r"""
import json, sys, time
from robq_sim.runner import run
from robq_sim.scenarios import load_scenario
name, steps = sys.argv[1], int(sys.argv[2])
sc = load_scenario(name)
for line in sys.stdin:
    seed = int(line)
    t0 = time.perf_counter()
    r = run(sc, seed=seed, steps=steps if steps > 0 else None, figures=False, progress=False)
    call = time.perf_counter() - t0
    print(json.dumps({"call_ms": call * 1e3, "wall_ms": r.summary["wall_s"] * 1e3,
                      "compute_ms": r.summary["compute_s"] * 1e3}), flush=True)
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("before", help="source root of the first checkout")
    ap.add_argument("after", help="source root of the second checkout")
    ap.add_argument("--scenario", default="paper-example2")
    ap.add_argument("--steps", type=int, default=0, help="0: the scenario's own")
    ap.add_argument("--pairs", type=int, default=40)
    a = ap.parse_args()
    procs = {}
    for label, root in (("before", a.before), ("after", a.after)):
        env = dict(os.environ, PYTHONPATH=os.path.abspath(root), MUJOCO_GL="disable",
                   MPLBACKEND="Agg", PYTHONHASHSEED="0")
        procs[label] = subprocess.Popen([sys.executable, "-c", _CHILD, a.scenario, str(a.steps)],
                                        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                                        env=env, cwd=os.path.abspath(root))

    def one(label: str, seed: int) -> dict[str, float]:
        p = procs[label]
        assert p.stdin is not None and p.stdout is not None
        p.stdin.write(f"{seed}\n")
        p.stdin.flush()
        return json.loads(p.stdout.readline())

    for label in procs:  # warm-up: imports, caches, compiled kernels
        one(label, 0)
    res: dict[str, list[dict[str, float]]] = {label: [] for label in procs}
    for i in range(a.pairs):
        for label in (("before", "after") if i % 2 == 0 else ("after", "before")):
            res[label].append(one(label, i))
    for p in procs.values():
        assert p.stdin is not None
        p.stdin.close()
        p.wait()
    out = {}
    for field in ("wall_ms", "compute_ms", "call_ms"):
        b = np.array([r[field] for r in res["before"]])
        f = np.array([r[field] for r in res["after"]])
        ratio = b / f
        out[field] = {"before_median": float(np.median(b)), "after_median": float(np.median(f)),
                      "ratio_of_medians": float(np.median(b) / np.median(f)),
                      "pair_ratio_median": float(np.median(ratio)),
                      "pair_ratio_quartiles": [float(np.percentile(ratio, 25)),
                                               float(np.percentile(ratio, 75))]}
    print(json.dumps({"scenario": a.scenario, "steps": a.steps, "pairs": a.pairs, **out}, indent=1))


if __name__ == "__main__":
    main()
