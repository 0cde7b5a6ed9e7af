"""Paper-style figures (Huang et al. 2022, Figures 1-12) from a trajectory table.

- ``states.png``: true and estimated states per axis (Figures 1-2);
- ``errors.png``: estimation errors with their bounds +-sqrt(P_ii) (Figures 3-4, 8-9);
- ``feasible_sets.png``: feasible-set ellipses E(xhat(k), P(k)) in the phase plane with
  the true states (Figures 5, 10);
- ``control.png``: the control u(k) (Figures 6, 11);
- ``cost_bound.png``: the one-step cost bound and the realised stage cost (Figures 7, 12).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

os.environ.setdefault("MPLBACKEND", "Agg")

__all__ = ["write_figures"]


def _axis_frames(table: pa.Table) -> dict[str, dict[str, np.ndarray]]:
    axis = np.asarray(table.column("axis").to_pylist())
    cols = {c: table.column(c).to_numpy(zero_copy_only=False) for c in table.column_names if c != "axis"}
    out: dict[str, dict[str, np.ndarray]] = {}
    for name in dict.fromkeys(axis.tolist()):
        sel = axis == name
        out[name] = {c: v[sel] for c, v in cols.items()}
    return out


def _units(summary: Mapping[str, Any], n: int) -> list[str]:
    if summary.get("plant") == "arm" or summary.get("scenario") == "paper-example2":
        return ["position [mm]", "velocity [mm/s]"][:n] + [f"x_{i}" for i in range(2, n)]
    return [f"x_{i}" for i in range(n)]


def write_figures(table: pa.Table, summary: Mapping[str, Any], out_dir: Path) -> list[str]:
    """Write the figures into ``out_dir``; returns the file names written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    frames = _axis_frames(table)
    names = list(frames)
    first = frames[names[0]]
    n = sum(1 for c in first if c.startswith("x_") and c[2:].isdigit())
    m = sum(1 for c in first if c.startswith("u_") and c[2:].isdigit())
    labels = _units(summary, n)
    tlabel = "time [s]" if summary.get("dt", 1.0) != 1.0 else "step k"
    title = f"{summary.get('scenario')} / {summary.get('controller')} / seed {summary.get('seed')}"
    written: list[str] = []

    def save(fig: Any, fname: str) -> None:
        fig.suptitle(title)
        fig.tight_layout()
        fig.savefig(out_dir / fname, dpi=110)
        plt.close(fig)
        written.append(fname)

    cols = len(names)
    fig, axs = plt.subplots(n, cols, figsize=(4.2 * cols, 2.6 * n), squeeze=False)
    for c, name in enumerate(names):
        f = frames[name]
        for i in range(n):
            ax = axs[i][c]
            ax.plot(f["t"], f[f"x_{i}"], "k-", label="true")
            ax.plot(f["t"], f[f"xhat_{i}"], "C0--", label="estimate")
            ax.set_ylabel(labels[i])
            ax.set_title(f"axis {name}")
            ax.grid(alpha=0.3)
        axs[-1][c].set_xlabel(tlabel)
    axs[0][0].legend()
    save(fig, "states.png")

    fig, axs = plt.subplots(n, cols, figsize=(4.2 * cols, 2.6 * n), squeeze=False)
    for c, name in enumerate(names):
        f = frames[name]
        for i in range(n):
            ax = axs[i][c]
            err = f[f"x_{i}"] - f[f"xhat_{i}"]
            bnd = np.sqrt(np.clip(f[f"P_{i}_{i}"], 0, None))
            ax.fill_between(f["t"], -bnd, bnd, color="C1", alpha=0.25, label="bound +-sqrt(P_ii)")
            ax.plot(f["t"], err, "C3-", label="x - xhat")
            ax.set_ylabel(f"error {labels[i]}")
            ax.set_title(f"axis {name}")
            ax.grid(alpha=0.3)
        axs[-1][c].set_xlabel(tlabel)
    axs[0][0].legend()
    save(fig, "errors.png")

    if n >= 2:
        fig, axs = plt.subplots(1, cols, figsize=(4.6 * cols, 4.2), squeeze=False)
        theta = np.linspace(0, 2 * np.pi, 200)
        circle = np.stack([np.cos(theta), np.sin(theta)])
        for c, name in enumerate(names):
            f = frames[name]
            ax = axs[0][c]
            K = len(f["k"])
            cmap = plt.get_cmap("viridis")
            for r in range(K):
                P2 = np.array([[f["P_0_0"][r], f["P_0_1"][r]], [f["P_1_0"][r], f["P_1_1"][r]]])
                w, U = np.linalg.eigh(0.5 * (P2 + P2.T))
                L = U * np.sqrt(np.clip(w, 0, None))
                pts = L @ circle + np.array([[f["xhat_0"][r]], [f["xhat_1"][r]]])
                ax.plot(pts[0], pts[1], color=cmap(r / max(K - 1, 1)), lw=0.8, alpha=0.8)
            ax.plot(f["x_0"], f["x_1"], "k.-", ms=3, lw=0.6, label="true state")
            ax.set_xlabel(labels[0])
            ax.set_ylabel(labels[1])
            ax.set_title(f"axis {name}: feasible sets (colour = k)")
            ax.grid(alpha=0.3)
            ax.legend(loc="best")
        save(fig, "feasible_sets.png")

    fig, axs = plt.subplots(1, cols, figsize=(4.2 * cols, 3.0), squeeze=False)
    for c, name in enumerate(names):
        f = frames[name]
        for l_ in range(m):
            axs[0][c].step(f["t"], f[f"u_{l_}"], where="post", label=f"u_{l_}")
        axs[0][c].set_title(f"axis {name}: control")
        axs[0][c].set_xlabel(tlabel)
        axs[0][c].set_ylabel("u [mm]" if "mm" in labels[0] else "u")
        axs[0][c].grid(alpha=0.3)
    save(fig, "control.png")

    fig, axs = plt.subplots(1, cols, figsize=(4.2 * cols, 3.0), squeeze=False)
    for c, name in enumerate(names):
        f = frames[name]
        ax = axs[0][c]
        if np.any(np.isfinite(f["cost_bound"])):
            ax.semilogy(f["t"], f["cost_bound"], "C0-", label="cost bound (lambda + const)")
        if np.any(np.isfinite(f["lambda"])):
            ax.semilogy(f["t"], np.clip(f["lambda"], 1e-300, None), "C2:", label="lambda")
        ax.semilogy(f["t"], np.clip(f["stage_cost"], 1e-300, None), "k.", ms=3, label="stage cost")
        ax.set_title(f"axis {name}: one-step cost")
        ax.set_xlabel(tlabel)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    save(fig, "cost_bound.png")
    return written
