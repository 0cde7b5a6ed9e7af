"""How closely the arm holds each waypoint of `arm-waypoints` (the README's figures).

    python scripts/waypoint_hold.py --seed 1 --q-position 1.0

Runs the scenario (with Q = diag(q_position, 0.001) on [mm, mm/s] when --q-position is
given, else the file's Q), then prints the schedule (switch steps, duration) and, per
segment between switches, the largest |position deviation| per axis (um) from --settle
seconds after the switch to the next one, with the containment rate.
"""

from __future__ import annotations

import argparse
import itertools
import os
from dataclasses import replace

import numpy as np

os.environ.setdefault("MUJOCO_GL", "disable")
os.environ.setdefault("MPLBACKEND", "Agg")

from robq_sim.runner import run
from robq_sim.scenarios import load_scenario


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--q-position", type=float, default=None,
                    help="Q[0, 0] on the position (mm^-2); default: the scenario's")
    ap.add_argument("--settle", type=float, default=0.5, help="s after a switch before measuring")
    args = ap.parse_args()
    sc = load_scenario("arm-waypoints")
    if args.q_position is not None:
        Q = np.diag([args.q_position, 0.001])
        sc = replace(sc, axes=tuple(replace(ax, Q=Q) for ax in sc.axes))
    r = run(sc, seed=args.seed, figures=False, progress=False)
    t, s = r.table, r.summary
    axis = np.asarray(t.column("axis").to_pylist())
    k = t.column("k").to_numpy()
    names = list(dict.fromkeys(axis.tolist()))
    sp = np.stack([t.column(f"setpoint_{j}").to_numpy()[axis == names[0]] for j in range(3)], 1)
    ks = k[axis == names[0]]
    switches = [int(ks[i]) for i in range(1, len(ks)) if np.any(sp[i] != sp[i - 1])]
    print(f"arm-waypoints seed {args.seed}, Q = {np.array2string(sc.axes[0].Q.diagonal())} (diag): "
          f"{s['steps']} steps x {s['dt']} s = {s['steps'] * s['dt']:g} s; switches at k = {switches}; "
          f"containment {100 * s['containment_rate']:.1f}%")
    settle = round(args.settle / s["dt"])
    edges = [0, *switches, int(ks.max()) + 1]
    worst = 0.0
    for a, b in itertools.pairwise(edges):
        per = {}
        for nm in names:
            sel = (axis == nm) & (k >= a + settle) & (k < b)
            per[nm] = 1000.0 * float(np.max(np.abs(t.column("x_0").to_numpy()[sel])))
        worst = max(worst, *per.values())
        print(f"  k = {a}..{b - 1}: max |x - setpoint| from k = {a + settle}: "
              + ", ".join(f"{nm} {v:.1f} um" for nm, v in per.items()))
    print(f"  worst: {worst:.1f} um")


if __name__ == "__main__":
    main()
