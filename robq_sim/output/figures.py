"""Paper-style figures (Huang et al. 2022, Figures 1-12) from a trajectory table.

- ``states.png``: per axis the true state (black) over the estimate (blue) and its
  feasible interval xhat_i +- sqrt(P_ii) (band, from k = 1) (Figures 1-2); a position that
  settles away from the target is marked with its steady offset, computed from the run;
- ``errors.png``: the estimation errors x_i - xhat_i with their bounds +-sqrt(P_ii) from
  k = 1 (Figures 3-4, 8-9); the k = 0 prior is left out (it would set the range), as the
  figure says; a position bound below 1 mm is shown in um;
- ``feasible_sets.png``: the feasible sets E(xhat(k), P(k)) of (x1, x2) at a few steps
  spread over the run (k = 1 to the end, about evenly in log k), each panel about its own
  centre with its half-widths in the title, the true state as a dot and the box
  +-sqrt(P_ii) dashed (Figures 5, 10);
- ``control.png``: the control u(k) as a thin line over the run, and below it the last
  :data:`ZOOM_STEPS` steps as a step plot with markers, so a chattering u is readable
  (Figures 6, 11);
- ``cost_bound.png``: the one-step cost bound with the realised stage cost, and lambda in
  a panel of its own below (Figures 7, 12).

Long runs are decimated: where a panel has more than 2 x :data:`PANEL_COLUMNS` samples,
each series is drawn as its min/max envelope over :data:`PANEL_COLUMNS` columns (with the
column mean for u), and the figure's title says so; so the figures of any run take a few
seconds. States are numbered x1, x2, ... as in the paper (the table's columns are ``x_0``,
``x_1``).
"""

from __future__ import annotations

import os
import textwrap
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
import pyarrow as pa

if TYPE_CHECKING:
    from matplotlib.figure import Figure

os.environ.setdefault("MPLBACKEND", "Agg")

__all__ = ["FIGURE_DPI", "SteadyOffset", "build_figures", "steady_offset",
           "write_figures"]

#: Resolution of every PNG the project writes.
FIGURE_DPI = 110

#: Fraction of the run, at its end, over which a steady offset is measured (at least
#: :data:`_MIN_TAIL` rows).
TAIL_FRACTION = 0.1
_MIN_TAIL = 5
#: An offset is marked when its mean exceeds 3 standard deviations of the tail (so it is not
#: noise) and 2% of the largest |position| of the run (below that it is not visible at the
#: panel's scale, so it does not look like a bug).
_OFFSET_SIGMAS = 3.0
_OFFSET_VISIBLE = 0.02
#: Columns of a decimated panel (a 4.2 in panel at 110 dpi is ~460 px wide): above twice
#: this many samples a series is drawn as its min/max envelope per column.
PANEL_COLUMNS = 400
#: Steps shown in the zoom row of control.png.
ZOOM_STEPS = 60
#: Steps chosen for feasible_sets.png (at most; fewer on a short run).
SET_STEPS = 6


class SteadyOffset(NamedTuple):
    """Where a state settles: ``offset`` mean over the last ``duration`` (state units;
    ``duration`` in the time unit of the table's ``t``), ``spread`` its standard deviation."""

    offset: float
    spread: float
    duration: float


def steady_offset(t: np.ndarray, x: np.ndarray) -> SteadyOffset | None:
    """The steady offset of the samples ``x`` (N,) at times ``t`` (N,), or None where the run
    does not settle away from zero (offset within noise, or too small to see)."""
    ok = np.isfinite(x)
    t, x = t[ok], x[ok]
    if len(x) < 2 * _MIN_TAIL:
        return None
    n_tail = max(_MIN_TAIL, round(TAIL_FRACTION * len(x)))
    tail = x[-n_tail:]
    offset = float(np.mean(tail))
    spread = float(np.std(tail))
    if abs(offset) <= _OFFSET_SIGMAS * spread or abs(offset) <= _OFFSET_VISIBLE * np.max(np.abs(x)):
        return None
    return SteadyOffset(offset, spread, float(t[-1] - t[-n_tail]))


def _axis_frames(table: pa.Table) -> dict[str, dict[str, np.ndarray]]:
    """Per loop, the columns the figures use (float arrays, sorted by k)."""
    want = [c for c in table.column_names
            if c in ("k", "t", "lambda", "cost_bound", "stage_cost")
            or any(c.startswith(f) and c[len(f):].replace("_", "").isdigit()
                   for f in ("x_", "xhat_", "P_", "u_"))]
    axis = np.asarray(table.column("axis").to_pylist(), dtype=object)
    cols = {c: np.asarray(table.column(c).to_numpy(zero_copy_only=False), dtype=float) for c in want}
    out: dict[str, dict[str, np.ndarray]] = {}
    for name in dict.fromkeys(axis.tolist()):
        sel = axis == name
        order = np.argsort(cols["k"][sel], kind="stable")
        out[str(name)] = {c: v[sel][order] for c, v in cols.items()}
    return out


def _units(summary: Mapping[str, Any], n: int) -> list[str]:
    """Axis labels of the n states: x1, x2, ... (the paper's numbering), with units where known."""
    if summary.get("plant") == "arm" or summary.get("scenario") == "paper-example2":
        return ["x1: position [mm]", "x2: velocity [mm/s]"][:n] + [f"x{i + 1}" for i in range(2, n)]
    return [f"x{i + 1}" for i in range(n)]


def _weights(summary: Mapping[str, Any], axis: str) -> tuple[float, float] | None:
    """(Q_11, R_11) of the axis from the summary, if stated."""
    spec = (summary.get("axes") or {}).get(axis) or {}
    try:
        return float(spec["Q"][0][0]), float(spec["R"][0][0])
    except (KeyError, IndexError, TypeError, ValueError):
        return None


def _offset_note(off: SteadyOffset, unit: str, weights: tuple[float, float] | None, tunit: str) -> str:
    text = f"steady offset {off.offset:+.3g}{unit}\n(mean of the last {off.duration:.3g}{tunit})"
    if weights is not None and weights[0] < weights[1]:
        text += (f"\nQ_11 = {weights[0]:g} < R_11 = {weights[1]:g}: the cost weights\nposition "
                 "little, so the control\nleaves the offset")
    return text


class _Envelope(NamedTuple):
    """A series decimated to columns: x (centre time), lo / hi (min / max), mean."""

    x: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    mean: np.ndarray


def _envelope(t: np.ndarray, y: np.ndarray, columns: int = PANEL_COLUMNS) -> _Envelope | None:
    """The min/max envelope of ``y`` (NaN ignored) over ``columns`` consecutive runs of
    samples, or None where there are at most 2 x ``columns`` samples (drawn as they are)."""
    n = len(y)
    if n <= 2 * columns:
        return None
    edges = np.linspace(0, n, columns + 1).astype(np.int64)
    starts = edges[:-1]
    ok = np.isfinite(y)
    with np.errstate(invalid="ignore"):
        lo = np.fmin.reduceat(np.where(ok, y, np.nan), starts)
        hi = np.fmax.reduceat(np.where(ok, y, np.nan), starts)
        cnt = np.add.reduceat(ok.astype(float), starts)
        mean = np.add.reduceat(np.where(ok, y, 0.0), starts) / np.where(cnt > 0, cnt, np.nan)
    x = 0.5 * (t[starts] + t[edges[1:] - 1])
    return _Envelope(x, lo, hi, mean)


def _series(ax: Any, t: np.ndarray, y: np.ndarray, *, color: Any, lw: float, label: str | None,
            zorder: float, ls: str = "-", fill: bool = True, alpha: float = 0.45,
            semilog: bool = False, mean: bool = False) -> bool:
    """Draw ``y`` against ``t``: the samples as a line, or on a long run the envelope (filled,
    or its two edges when ``fill`` is False; with ``mean`` the column mean as a line over
    it). Returns whether it was decimated."""
    env = _envelope(t, y)
    if env is None:
        (ax.semilogy if semilog else ax.plot)(t, y, ls, color=color, lw=lw, label=label,
                                              zorder=zorder)
        return False
    if semilog:
        ax.set_yscale("log")
    if fill:
        ax.fill_between(env.x, env.lo, env.hi, color=color, alpha=alpha, lw=0,
                        label=None if label is None else f"{label}, min/max per column",
                        zorder=zorder)
    else:
        ax.plot(env.x, env.lo, ls, color=color, lw=lw, label=label, zorder=zorder)
        ax.plot(env.x, env.hi, ls, color=color, lw=lw, zorder=zorder)
    if mean:
        ax.plot(env.x, env.mean, "-", color=color, lw=max(lw, 0.9), zorder=zorder + 0.5,
                label=None if label is None else f"{label}, column mean")
    return True


def _band(ax: Any, t: np.ndarray, lo: np.ndarray, hi: np.ndarray, *, color: Any, alpha: float,
          label: str | None, zorder: float = 1) -> bool:
    """A band between ``lo`` and ``hi`` (the envelope of both on a long run)."""
    elo, ehi = _envelope(t, lo), _envelope(t, hi)
    if elo is None or ehi is None:
        ax.fill_between(t, lo, hi, color=color, alpha=alpha, lw=0, label=label, zorder=zorder)
        return False
    ax.fill_between(elo.x, elo.lo, ehi.hi, color=color, alpha=alpha, lw=0, label=label,
                    zorder=zorder)
    return True


def _set_steps(k: np.ndarray, ok: np.ndarray, count: int = SET_STEPS) -> list[int]:
    """Row indices of up to ``count`` steps from k = 1 to the last usable row, about evenly
    spaced in log k (k = 1, ..., the end)."""
    rows = np.flatnonzero(ok & (k >= 1))
    if rows.size == 0:
        return []
    kk = k[rows]
    want = np.unique(np.round(np.geomspace(max(kk[0], 1.0), kk[-1], count)))
    picked = sorted({int(rows[min(int(np.searchsorted(kk, w)), len(rows) - 1)]) for w in want})
    return picked


def _ellipse(P2: np.ndarray, npts: int = 200) -> np.ndarray:
    """Boundary (2, npts) of E(0, P2)."""
    theta = np.linspace(0, 2 * np.pi, npts)
    w, U = np.linalg.eigh(0.5 * (P2 + P2.T))
    L = U * np.sqrt(np.clip(w, 0, None))
    return L @ np.stack([np.cos(theta), np.sin(theta)])


@dataclass
class _Page:
    """What every figure of one run shares: the per-axis frames, units, title and layout."""

    plt: Any
    frames: dict[str, dict[str, np.ndarray]]
    names: list[str]
    n: int
    m: int
    labels: list[str]
    in_mm: bool
    seconds: bool
    tlabel: str
    tunit: str
    title: str
    rows_per_axis: int
    decimated: bool
    dec_note: str

    @property
    def cols(self) -> int:
        """One column of panels per axis."""
        return len(self.names)

    def new(self, rows: int, height: float, width: float = 4.2, note: str = "",
            ncols: int | None = None) -> tuple[Figure, Any]:
        """A figure of rows x (one per axis) panels under the title (and the note)."""
        nc = self.cols if ncols is None else ncols
        fig, axs = self.plt.subplots(rows, nc, figsize=(width * nc, height * rows), squeeze=False,
                                     layout="constrained")
        lines = [self.title] + ([textwrap.fill(note, width=max(40, int(width * nc * 13)))] if note else [])
        fig.suptitle("\n".join(lines), fontsize=10 if not note else 9)
        return fig, axs

    def legend_below(self, fig: Figure, ax: Any, ncol: int = 4) -> None:
        """The legend of ``ax`` under the figure."""
        handles, texts = ax.get_legend_handles_labels()
        fig.legend(handles, texts, loc="outside lower center", ncol=ncol if self.cols > 1 else 2,
                   fontsize=8)

    def um_scale(self, i: int, f: dict[str, np.ndarray]) -> tuple[float, str]:
        """(factor, label) of state i for error-sized values: um where the bound after the
        prior is below 1 mm."""
        post = f[f"P_{i}_{i}"][f["k"] >= 1]
        finite = post[np.isfinite(post)]
        small = (self.in_mm and i == 0 and finite.size > 0
                 and float(np.sqrt(np.clip(finite, 0, None)).max()) < 1.0)
        return (1000.0, self.labels[i].replace("mm", "um")) if small else (1.0, self.labels[i])

    @property
    def plain_note(self) -> str:
        """The decimation note where the run is decimated, else nothing."""
        return self.dec_note if self.decimated else ""


def _page(table: pa.Table, summary: Mapping[str, Any]) -> _Page:
    """The shared layout of a run's figures, from its table and summary."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    frames = _axis_frames(table)
    names = list(frames)
    first = frames[names[0]]
    n = sum(1 for c in first if c.startswith("x_") and c[2:].isdigit())
    m = sum(1 for c in first if c.startswith("u_") and c[2:].isdigit())
    labels = _units(summary, n)
    seconds = summary.get("dt", 1.0) != 1.0
    title = f"{summary.get('scenario')} / {summary.get('controller')} / seed {summary.get('seed')}"
    rows_per_axis = len(first["k"])
    return _Page(plt=plt, frames=frames, names=names, n=n, m=m, labels=labels,
                 in_mm="[mm]" in labels[0], seconds=seconds,
                 tlabel="time [s]" if seconds else "step k", tunit=" s" if seconds else " steps",
                 title=title, rows_per_axis=rows_per_axis,
                 decimated=rows_per_axis > 2 * PANEL_COLUMNS,
                 dec_note=(f"{rows_per_axis} steps per axis: each series drawn as its min/max over "
                           f"{PANEL_COLUMNS} columns of ~{rows_per_axis / PANEL_COLUMNS:.0f} steps"))


def build_figures(table: pa.Table, summary: Mapping[str, Any]) -> dict[str, Figure]:
    """The figures as matplotlib Figures, by file name (the caller closes them); see the
    module docstring for what each shows and how long runs are decimated."""
    pg = _page(table, summary)
    figs: dict[str, Figure] = {}
    figs["states.png"] = _states_figure(pg, summary)
    figs["errors.png"] = _errors_figure(pg)
    if pg.n >= 2:
        figs["feasible_sets.png"] = _feasible_sets_figure(pg)
    figs["control.png"] = _control_figure(pg)
    figs["cost_bound.png"] = _cost_bound_figure(pg)
    return figs


def _states_figure(pg: _Page, summary: Mapping[str, Any]) -> Figure:
    """states.png (the arm's states are deviations from the Cartesian setpoint / reference)."""
    n, names, labels = pg.n, pg.names, pg.labels
    target = "setpoint (0)" if summary.get("plant") == "arm" else "target (0)"
    fig, axs = pg.new(n, 2.6, note=pg.plain_note)
    for c, name in enumerate(names):
        f = pg.frames[name]
        t, post = f["t"], f["k"] >= 1
        for i in range(n):
            ax = axs[i][c]
            ax.axhline(0.0, color="0.5", lw=0.8, ls=":", label=target)
            half = np.where(post, np.sqrt(np.clip(f[f"P_{i}_{i}"], 0, None)), np.nan)
            xh = f[f"xhat_{i}"]
            _band(ax, t, xh - half, xh + half, color="C1", alpha=0.22,
                  label="feasible interval xhat +- sqrt(P_ii), k >= 1")
            _series(ax, t, xh, color="C0", lw=0.8, label="estimate", zorder=2, alpha=0.45)
            _series(ax, t, f[f"x_{i}"], color="k", lw=1.1, label="true", zorder=3, alpha=0.85)
            ax.set_ylabel(labels[i])
            ax.set_title(f"axis {name}")
            ax.grid(alpha=0.3)
        off = steady_offset(f["t"], f["x_0"])
        if off is not None:
            note = _offset_note(off, " mm" if pg.in_mm else "", _weights(summary, name), pg.tunit)
            # a legend box with the note as its title: "best" keeps it off the data
            box = axs[0][c].legend(handles=[], title=note, loc="best", title_fontsize=7,
                                   framealpha=0.85)
            box.set_gid("steady-offset")
        axs[-1][c].set_xlabel(pg.tlabel)
    pg.legend_below(fig, axs[0][0])
    return fig


def _errors_figure(pg: _Page) -> Figure:
    """errors.png: from k = 1, the prior left out."""
    n, names, frames = pg.n, pg.names, pg.frames
    prior = [float(np.sqrt(max(frames[nm][f"P_{i}_{i}"][0], 0.0))) for nm in names for i in range(n)
             if len(frames[nm]["k"]) and frames[nm]["k"][0] == 0]
    prior_note = "from k = 1: the k = 0 prior" + (
        f" (half-widths up to {max(prior):.3g}{' mm' if pg.in_mm else ''})" if prior else "") + \
        " is left out, it would set the range"
    fig, axs = pg.new(n, 2.6, note=prior_note + (f"; {pg.dec_note}" if pg.decimated else ""))
    for c, name in enumerate(names):
        f = frames[name]
        sel = f["k"] >= 1
        t = f["t"][sel]
        for i in range(n):
            ax = axs[i][c]
            scale, label = pg.um_scale(i, f)
            err = scale * (f[f"x_{i}"] - f[f"xhat_{i}"])[sel]
            bnd = scale * np.sqrt(np.clip(f[f"P_{i}_{i}"], 0, None))[sel]
            _band(ax, t, -bnd, bnd, color="C1", alpha=0.3, label="bound +-sqrt(P_ii)")
            _series(ax, t, err, color="C3", lw=0.8, label="x - xhat", zorder=2, alpha=0.7)
            ax.set_ylabel(f"error {label}")
            ax.set_title(f"axis {name}")
            ax.grid(alpha=0.3)
        axs[-1][c].set_xlabel(pg.tlabel)
    pg.legend_below(fig, axs[0][0])
    return fig


def _feasible_sets_figure(pg: _Page) -> Figure:
    """feasible_sets.png: per axis a row of panels, each set about its own centre."""
    names, frames, cols = pg.names, pg.frames, pg.cols
    ok_rows = {nm: np.all(np.isfinite(np.stack([frames[nm][c] for c in
                                                ("P_0_0", "P_0_1", "P_1_0", "P_1_1", "x_0", "x_1",
                                                 "xhat_0", "xhat_1")])), axis=0) for nm in names}
    picks = {nm: _set_steps(frames[nm]["k"], ok_rows[nm]) for nm in names}
    ncol = max(1, max(len(p) for p in picks.values()))
    # a fixed grid (inches): constrained layout costs seconds on 18 small panels
    wi, hi, top, bottom, left = 2.45 * ncol, 2.5 * cols + 1.5, 1.0, 0.75, 0.55
    fig, axs = pg.plt.subplots(cols, ncol, figsize=(wi, hi), squeeze=False)
    fig.subplots_adjust(left=left / wi, right=1 - 0.1 / wi, top=1 - top / hi,
                        bottom=bottom / hi, wspace=0.32, hspace=0.55)
    fig.suptitle(f"{pg.title}\nfeasible sets E(xhat(k), P(k)) of (x1, x2), each about its own "
                 "centre xhat(k); the dot is the true state", fontsize=10, y=1 - 0.08 / hi,
                 va="top")
    for r, name in enumerate(names):
        f = frames[name]
        s0, l0 = pg.um_scale(0, f)
        u0 = l0.split("[")[-1].rstrip("]") if "[" in l0 else ""
        u1 = pg.labels[1].split("[")[-1].rstrip("]") if "[" in pg.labels[1] else ""
        for j in range(ncol):
            ax = axs[r][j]
            if j >= len(picks[name]):
                ax.set_visible(False)
                continue
            _set_panel(pg, ax, f, name, picks[name][j], s0, u0, u1)
            if j == 0:
                ax.set_ylabel(f"x2 - xhat2{(' [' + u1 + ']') if u1 else ''}", fontsize=8)
            if r == cols - 1 or j >= len(picks[names[min(r + 1, cols - 1)]]):
                ax.set_xlabel(f"x1 - xhat1{(' [' + u0 + ']') if u0 else ''}", fontsize=8)
    set_handles, set_texts = axs[0][0].get_legend_handles_labels()
    fig.legend(set_handles, set_texts, loc="lower center", ncol=4, fontsize=8, frameon=False)
    return fig


def _set_panel(pg: _Page, ax: Any, f: dict[str, np.ndarray], name: str, row: int, s0: float,
               u0: str, u1: str) -> None:
    """One panel of feasible_sets.png: the set of ``row`` about its centre, its box and the
    true state (x1 scaled by ``s0``)."""
    P2 = np.array([[f["P_0_0"][row], f["P_0_1"][row]], [f["P_1_0"][row], f["P_1_1"][row]]])
    S = np.diag([s0, 1.0])
    E = S @ _ellipse(P2)
    h = np.sqrt(np.clip(np.diag(P2), 0, None)) * np.array([s0, 1.0])
    d = np.array([f["x_0"][row] - f["xhat_0"][row], f["x_1"][row] - f["xhat_1"][row]]) * [s0, 1.0]
    ax.fill(E[0], E[1], color="C1", alpha=0.25, lw=0)
    ax.plot(E[0], E[1], color="C1", lw=1.2, label="E(xhat, P)")
    ax.plot([-h[0], h[0], h[0], -h[0], -h[0]], [-h[1], -h[1], h[1], h[1], -h[1]], "--",
            color="0.5", lw=0.7, label="+-sqrt(P_ii)")
    ax.plot([0], [0], "+", color="C0", ms=8, label="centre xhat")
    ax.plot([d[0]], [d[1]], "o", color="k", ms=4, label="true state x")
    ax.set_xlim(-1.2 * h[0] if h[0] > 0 else -1, 1.2 * h[0] if h[0] > 0 else 1)
    ax.set_ylim(-1.2 * h[1] if h[1] > 0 else -1, 1.2 * h[1] if h[1] > 0 else 1)
    when = f"t = {f['t'][row]:.4g} s" if pg.seconds else ""
    ax.set_title(f"{name}, k = {int(f['k'][row])}" + (f", {when}" if when else "")
                 + f"\n+-{h[0]:.3g}{(' ' + u0) if u0 else ''}, "
                 f"+-{h[1]:.3g}{(' ' + u1) if u1 else ''}", fontsize=8)
    ax.tick_params(labelsize=7)
    ax.ticklabel_format(axis="both", style="sci", scilimits=(-3, 4))
    ax.grid(alpha=0.3)


def _control_figure(pg: _Page) -> Figure:
    """control.png: the run, then its last ZOOM_STEPS steps."""
    m, rows_per_axis = pg.m, pg.rows_per_axis
    zoom = rows_per_axis > ZOOM_STEPS + 10
    fig, axs = pg.new(2 if zoom else 1, 2.6, note=pg.plain_note)
    for c, name in enumerate(pg.names):
        f = pg.frames[name]
        ax = axs[0][c]
        for l_ in range(m):
            u = f[f"u_{l_}"]
            col = f"C{l_}"
            lab = f"u{l_ + 1}" if m > 1 else "u"
            _series(ax, f["t"], u, color=col, lw=0.6, label=lab, zorder=2, alpha=0.35, mean=True)
        ax.set_title(f"axis {name}: control")
        ax.set_ylabel("u [mm]" if pg.in_mm else "u")
        ax.grid(alpha=0.3)
        if zoom:
            z = slice(max(0, rows_per_axis - ZOOM_STEPS - 1), None)
            axz = axs[1][c]
            for l_ in range(m):
                axz.step(f["t"][z], f[f"u_{l_}"][z], where="post", color=f"C{l_}", lw=0.8,
                         marker=".", ms=3)
            axz.set_title(f"axis {name}: the last {ZOOM_STEPS} steps", fontsize=9)
            axz.set_ylabel("u [mm]" if pg.in_mm else "u")
            axz.grid(alpha=0.3)
            ax.axvspan(f["t"][z][0], f["t"][-1], color="0.85", zorder=0)
        axs[-1][c].set_xlabel(pg.tlabel)
    if m > 1 or pg.decimated:
        pg.legend_below(fig, axs[0][0])
    return fig


def _cost_bound_figure(pg: _Page) -> Figure:
    """cost_bound.png: the bound and the realised stage cost; lambda below, on its own axis."""
    fig, axs = pg.new(2, 2.4, note=pg.plain_note)
    for c, name in enumerate(pg.names):
        f = pg.frames[name]
        ax, axl = axs[0][c], axs[1][c]
        t = f["t"]
        if np.any(np.isfinite(f["cost_bound"])):
            _series(ax, t, f["cost_bound"], color="C0", lw=1.2, label="bound (lambda + const)",
                    zorder=3, semilog=True, alpha=0.3, mean=True)
        stage = np.clip(f["stage_cost"], 1e-300, None)
        if _envelope(t, stage) is None:
            ax.semilogy(t, stage, "k.", ms=2.5, label="realised stage cost", zorder=2)
        else:
            _series(ax, t, stage, color="k", lw=0.6, label="realised stage cost", zorder=2,
                    semilog=True, alpha=0.3)
        ax.set_title(f"axis {name}: one-step cost")
        ax.set_ylabel("x(k+1)'Q x(k+1) + u(k)'R u(k)", fontsize=8)
        ax.grid(alpha=0.3)
        if np.any(np.isfinite(f["lambda"])):
            _series(axl, t, np.clip(f["lambda"], 1e-300, None), color="C3", lw=1.0,
                    label="lambda", zorder=2, semilog=True, alpha=0.3, mean=True)
        axl.set_title(f"axis {name}: lambda (SDP multiplier)", fontsize=9)
        axl.set_ylabel("lambda")
        axl.grid(alpha=0.3, which="both")
        axl.set_xlabel(pg.tlabel)
    handles: list[Any] = []
    texts: list[str] = []
    for a in (axs[0][0], axs[1][0]):
        hs, ts = a.get_legend_handles_labels()
        handles += hs
        texts += ts
    fig.legend(handles, texts, loc="outside lower center", ncol=3 if pg.cols > 1 else 2, fontsize=8)
    return fig


def write_figures(table: pa.Table, summary: Mapping[str, Any], out_dir: Path) -> list[str]:
    """Write the figures into ``out_dir`` (PNG, 110 dpi); returns the file names written."""
    import matplotlib.pyplot as plt

    from robq_sim.output.rundir import save_figure

    written: list[str] = []
    figs = build_figures(table, summary)
    try:
        for fname, fig in figs.items():
            save_figure(fig, Path(out_dir) / fname, dpi=FIGURE_DPI)
            written.append(fname)
    finally:  # a failed save (a full disk) leaves no figure open
        for fig in figs.values():
            plt.close(fig)
    return written
