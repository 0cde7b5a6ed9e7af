"""Render docs/rerun.png: a matplotlib figure of what a run's Rerun recording contains.

No display (and no headless Rerun viewer) is needed: the figure is drawn from the same table
and summary that :func:`robq_sim.recording.record_run` logs, with the same geometry (the
MuJoCo scene's meshes posed by forward kinematics), the same magnified 3-D feasible set and
the same phase-plane ellipses. It is a figure of the recording's content, not a screenshot.

Usage::

    MUJOCO_GL=disable python scripts/render_recording_figure.py [RUN_DIR] [--out docs/rerun.png]
        [--step K]

Without RUN_DIR an arm run (seed 3, 300 steps, backend cvxpy) is made in a temporary folder.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "disable")
os.environ.setdefault("MPLBACKEND", "Agg")
# this checkout's package, whatever else is installed
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

__all__ = ["main", "render"]

_COLORS = {"X": "#e65046", "Y": "#46aa50", "Z": "#3c6edc", "x": "#3c6edc"}


def _arm_panel(ax3d, table, summary, axes, step: int, trail: int) -> dict:
    import mujoco
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    from robq_sim.plants.arm_model import TRACKER_BODY, scene_path
    from robq_sim.recording import _family, auto_feasible_set_scale

    model = mujoco.MjModel.from_xml_path(str(scene_path()))
    data = mujoco.MjData(model)
    first = np.asarray(table.column("axis").to_pylist(), dtype=object) == axes[0].name
    k_all = np.asarray(table.column("k").to_numpy())[first]
    row = int(np.flatnonzero(k_all == step)[0])
    qcols = _family(table.column_names, "qpos")
    data.qpos[:] = [float(table.column(c).to_numpy()[first][row]) for c in qcols]
    mujoco.mj_kinematics(model, data)
    light = np.array([0.4, -0.5, 0.8]) / np.linalg.norm([0.4, -0.5, 0.8])
    tracker_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, TRACKER_BODY)
    tracker = np.asarray(summary["arm"].get("tracker_position_m", model.body_pos[tracker_id]))
    for g in range(model.ngeom):
        if int(model.geom_type[g]) != int(mujoco.mjtGeom.mjGEOM_MESH) or model.geom_group[g] >= 3:
            continue  # meshes only, each once: the collision twins (group 3) are skipped
        mid = int(model.geom_dataid[g])
        va, vn = model.mesh_vertadr[mid], model.mesh_vertnum[mid]
        fa, fn = model.mesh_faceadr[mid], model.mesh_facenum[mid]
        v = model.mesh_vert[va:va + vn] @ data.geom_xmat[g].reshape(3, 3).T + data.geom_xpos[g]
        tri = v[model.mesh_face[fa:fa + fn]]
        nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
        shade = 0.45 + 0.5 * np.abs(nrm @ light)
        col = np.clip(np.outer(shade, [0.72, 0.75, 0.80]), 0, 1)
        ax3d.add_collection3d(Poly3DCollection(tri, facecolors=col, edgecolors="none"))
    # floor grid, tracker and its beam
    for c in np.linspace(-0.2, 2.0, 12):
        ax3d.plot([c, c], [-0.6, 0.8], [0, 0], color="0.85", lw=0.5)
    for c in np.linspace(-0.6, 0.8, 8):
        ax3d.plot([-0.2, 2.0], [c, c], [0, 0], color="0.85", lw=0.5)
    setpoint = np.asarray(summary["arm"]["setpoint_m"], dtype=float)
    dev = {key: np.stack([getattr(a, key)[:, 0] for a in axes], axis=1) for key in ("x", "xhat", "y")}
    P00 = np.stack([a.P[:, 0, 0] for a in axes], axis=1)
    pos_true = setpoint + dev["x"] * 1e-3
    ax3d.scatter(*tracker, color="#e69a1a", s=60, depthshade=False)
    ax3d.plot(*np.stack([tracker, pos_true[step]]).T, color="#fa3c3c", lw=0.8, alpha=0.6)
    # magnified feasible set (as in world/tool/feasible_set)
    scale = auto_feasible_set_scale(P00[1:])
    half = scale * np.sqrt(3.0) * np.sqrt(P00[step]) * 1e-3
    u, w = np.meshgrid(np.linspace(0, 2 * np.pi, 24), np.linspace(0, np.pi, 12))
    c = setpoint + dev["xhat"][step] * 1e-3
    ax3d.plot_wireframe(c[0] + half[0] * np.cos(u) * np.sin(w), c[1] + half[1] * np.sin(u) * np.sin(w),
                        c[2] + half[2] * np.cos(w), color="#f08c1e", lw=0.4)
    lo = max(0, step - trail + 1)
    ax3d.plot(*pos_true[lo:step + 1].T, color="#28c85a", lw=1.5)
    ax3d.scatter(*pos_true[step], color="#28c85a", s=12, depthshade=False)
    ax3d.set_xlim(-0.3, 2.1)
    ax3d.set_ylim(-0.7, 0.9)
    ax3d.set_zlim(0.0, 1.0)
    ax3d.set_box_aspect((2.4, 1.6, 1.0))
    ax3d.view_init(elev=22, azim=-60)
    ax3d.set_xlabel("x (m)")
    ax3d.set_ylabel("y (m)")
    ax3d.set_zlabel("z (m)")
    ax3d.set_title(f"world/: UR5 meshes, laser tracker (orange) and beam, step {step}",
                   fontsize=9)
    return {"scale": scale, "setpoint": setpoint, "dev": dev, "half": half, "center": c,
            "lo": lo}


def _tool_inset(ax, info, step: int) -> None:
    """Top view (x, y) of world/tool around the setpoint, mm: trails, points, feasible set."""
    sp, dev = info["setpoint"], info["dev"]
    lo = info["lo"]
    for key, col, lab in (("x", "#28c85a", "true"), ("xhat", "#f08c1e", "estimate"),
                          ("y", "#c83cc8", "measured")):
        d = dev[key][max(lo, 1):step + 1]
        ax.plot(d[:, 0], d[:, 1], color=col, lw=0.8, alpha=0.8)
        ax.plot(dev[key][step, 0], dev[key][step, 1], "o", color=col, ms=4, label=lab)
    th = np.linspace(0, 2 * np.pi, 100)
    c = (info["center"] - sp) * 1e3
    h = info["half"] * 1e3
    ax.fill(c[0] + h[0] * np.cos(th), c[1] + h[1] * np.sin(th), color="#f08c1e", alpha=0.25,
            label=f"feasible set x{info['scale']:g}")
    r = max(2.0 * float(np.max(h)), 1e-3)
    ax.set_xlim(c[0] - r, c[0] + r)
    ax.set_ylim(c[1] - r, c[1] + r)
    ax.set_aspect("equal")
    ax.set_xlabel("x - setpoint (mm)", fontsize=7)
    ax.set_ylabel("y - setpoint (mm)", fontsize=7)
    ax.tick_params(labelsize=6)
    ax.set_title("world/tool (top view, zoom)", fontsize=8)
    ax.legend(fontsize=6, loc="upper right")


def render(run_dir: Path, out: Path, step: int | None = None, trail: int = 100) -> Path:
    """Draw the figure of ``run_dir``'s recording content at ``step`` to ``out`` (PNG)."""
    import matplotlib.pyplot as plt
    import pyarrow.parquet as pq

    from robq_sim.recording import _ellipse, _parse_axes

    table = pq.read_table(run_dir / "trajectory.parquet")
    summary = json.loads((run_dir / "summary.json").read_text())
    axes = _parse_axes(table, summary)
    N = len(axes[0].k)
    step = min(N - 1, 30) if step is None else step
    arm = summary.get("plant") == "arm"
    fig = plt.figure(figsize=(15, 8.5), dpi=110)
    gs = fig.add_gridspec(2, 2 + len(axes), width_ratios=[1.6, 1.6] + [1] * len(axes),
                          height_ratios=[1, 1])
    info = None
    if arm:
        ax3d = fig.add_subplot(gs[:, :2], projection="3d")
        info = _arm_panel(ax3d, table, summary, axes, step, trail)
    # phase planes: ellipses every few steps (paper's Figs 5 and 10) and true states
    sample = np.unique(np.r_[np.linspace(1, N - 1, 8).astype(int), step])
    for j, a in enumerate(axes):
        ax = fig.add_subplot(gs[0, 2 + j] if arm else gs[0, j])
        for i in sample:
            e = _ellipse(a.xhat[i, :2], a.P[i, :2, :2], 64)
            ax.plot(e[:, 0], e[:, 1], color="#f08c1e", lw=1.6 if i == step else 0.6,
                    alpha=1.0 if i == step else 0.5)
        ax.plot(a.x[1:, 0], a.x[1:, 1], ".", color="#28c85a", ms=2)
        ax.plot(*a.x[step, :2], "o", color="#28c85a", ms=5, label="true")
        ax.plot(*a.xhat[step, :2], "+", color="#f08c1e", ms=8, label="estimate")
        unit = ("mm", "mm/s") if arm else ("", "")
        ax.set_xlabel(f"x_0 {unit[0]}")
        ax.set_ylabel(f"x_1 {unit[1]}")
        ax.set_title(f"axes/{a.name}/phase (k >= 1)", fontsize=9)
        ax.ticklabel_format(style="sci", scilimits=(-3, 3))
        if j == 0:
            ax.legend(fontsize=7)
    # signals: position error with +-sqrt(P_00), and tracker / measurement error
    ax_e = fig.add_subplot(gs[1, 2:] if arm else gs[1, : len(axes)])
    f = 1e3 if arm else 1.0
    end = min(N, 301)
    for a in axes:
        t = a.t[1:end]
        err = (a.x[1:end, 0] - a.xhat[1:end, 0]) * f
        bnd = np.sqrt(a.P[1:end, 0, 0]) * f
        ax_e.plot(t, err, color=_COLORS.get(a.name, "C0"), lw=1.0, label=f"{a.name} error_position")
        ax_e.plot(t, bnd, color=_COLORS.get(a.name, "C0"), lw=0.6, ls="--")
        ax_e.plot(t, -bnd, color=_COLORS.get(a.name, "C0"), lw=0.6, ls="--")
    ax_e.set_xlabel("sim_time (s)")
    ax_e.set_ylabel("x_0 - xhat_0 (um)" if arm else "x_0 - xhat_0")
    ax_e.set_title("signals/<axis>/error_position with error_position_bound_plus/minus "
                   f"(+-sqrt(P_0_0), dashed), k = 1..{end - 1}", fontsize=9)
    ax_e.axvline(axes[0].t[step], color="0.5", lw=0.8)
    ax_e.legend(fontsize=7, ncol=3)
    fig.suptitle(f"Content of the Rerun recording of run '{summary.get('scenario')}' "
                 f"(seed {summary.get('seed')}): a matplotlib figure, not a viewer screenshot",
                 fontsize=11)
    fig.tight_layout()
    if info is not None:
        _tool_inset(fig.add_axes((0.045, 0.06, 0.15, 0.26)), info, step)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run_dir", nargs="?", type=Path, help="a run directory (default: make an arm run)")
    p.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "docs" / "rerun.png")
    p.add_argument("--step", type=int, default=None, help="the step k shown (default 30)")
    args = p.parse_args(argv)
    if args.run_dir is None:
        from robq_sim.runner import run

        tmp = Path(tempfile.mkdtemp(prefix="robq-fig-"))
        run("arm", seed=3, steps=300, backend="cvxpy", out=tmp, figures=False, progress=False)
        args.run_dir = tmp
    print(render(args.run_dir, args.out, args.step))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
