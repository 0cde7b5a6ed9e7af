"""The atlas' figures and report sections: coupling heatmaps over the workspace per robot and
servo architecture, coupling spectra, the amplitude sweep, controllers with their 95% CIs,
transfer, W's evidence, the sensitivity table.

Every figure is written at :data:`DPI` from a figure size chosen for its content, so its
pixel size is ``figsize x DPI`` (the report test reads it back); a colour that encodes a
value has a colour bar; tick labels are rotated or thinned where they would collide.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from robq_sim.output.rundir import save_figure

__all__ = ["DPI", "atlas_figures", "atlas_markdown"]

DPI = 100
AXES = ("X", "Y", "Z")
_PAIRS = [(i, j) for j in range(3) for i in range(3) if i != j]  # (responding, excited)


def _fmt(v: Any, spec: str = ".3g") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    if isinstance(v, str):
        return v
    return format(v, spec)


def _low_band(p: dict[str, Any], f_max: float = 2.0) -> float:
    sp = p.get("coupling_spectrum") or {}
    if not sp.get("freq_hz"):
        return math.nan
    f = np.asarray(sp["freq_hz"])
    return float(np.max(np.asarray(sp["max_relative_pct"])[f <= f_max]))


def _full_band(p: dict[str, Any]) -> float:
    sp = p.get("coupling_spectrum") or {}
    return float(np.max(sp["max_relative_pct"])) if sp.get("max_relative_pct") else math.nan


def atlas_figures(doc: dict[str, Any], out_dir: Path) -> list[str]:
    """Write the atlas figures into ``out_dir``; returns their file names."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written: list[str] = []

    def save(fig: Any, name: str) -> None:
        save_figure(fig, out_dir / name, dpi=DPI)
        plt.close(fig)
        written.append(name)

    slices: dict[str, Any] = doc.get("slices", {})
    if not slices:
        return written
    # ---- heatmap: slice x pose, low band and full band
    for band, fn, title in (("low", _low_band, "f <= 2 Hz"), ("full", _full_band, "0.1-49.9 Hz")):
        save(_heatmap_figure(plt, slices, fn, title), f"atlas_coupling_{band}_band.png")
    # ---- spectra at home (solid) and the farthest pose measured (dashed), per slice
    for lab, d in slices.items():
        ok = [p for p in d["poses"]
              if p.get("status") == "ok" and (p.get("coupling_spectrum") or {}).get("freq_hz")]
        if not ok:
            continue
        pick = [ok[0]] + ([ok[-1]] if len(ok) > 1 else [])
        save(_spectrum_figure(plt, lab, pick), f"spectrum_{lab.replace('/', '_')}.png")
    # ---- amplitude sweep
    sweeps = [(lab, p["name"], p["coupling_vs_amplitude"]) for lab, d in slices.items() for p in d["poses"]
              if p.get("status") == "ok" and p.get("coupling_vs_amplitude")]
    if sweeps:
        save(_sweep_figure(plt, sweeps), "coupling_vs_amplitude.png")
    # ---- controllers with CIs (the holding case at home of each slice)
    rows = [(lab, c) for lab, d in slices.items() for c in d.get("closed_loop_cases", [])
            if c.get("path") is None and c.get("controllers")]
    if rows:
        save(_controllers_figure(plt, rows), "controllers_ci.png")
    return written


def _heatmap_figure(plt: Any, slices: dict[str, Any], fn: Any, title: str) -> Any:
    """The coupling heatmap of one band: a row per slice, a column per pose, each cell's value
    written in it ("skip" where the pose was not reached)."""
    names = list(dict.fromkeys(p["name"] for d in slices.values() for p in d["poses"]))
    labels = list(slices)
    M = np.full((len(labels), len(names)), np.nan)
    for r, lab in enumerate(labels):
        for p in slices[lab]["poses"]:
            if p.get("status") == "ok":
                M[r, names.index(p["name"])] = fn(p)
    fig, ax = plt.subplots(figsize=(max(7.5, 0.75 * len(names) + 3.0), 2.6 + 0.45 * len(labels)),
                           layout="constrained")
    vmax = float(np.nanmax(M)) if np.isfinite(M).any() else 1.0
    im = ax.imshow(M, aspect="auto", cmap="viridis", vmin=0.0, vmax=max(vmax, 1.0))
    ax.set_xticks(range(len(names)), names, rotation=40, ha="right", fontsize=8)
    ax.set_yticks(range(len(labels)), labels, fontsize=8)
    for r in range(M.shape[0]):
        for c in range(M.shape[1]):
            txt = "skip" if not np.isfinite(M[r, c]) else f"{M[r, c]:.3g}"
            colour = "w" if not np.isfinite(M[r, c]) or M[r, c] < 0.6 * vmax else "k"
            ax.text(c, r, txt, ha="center", va="center", fontsize=7, color=colour)
    fig.colorbar(im, ax=ax, label="max off-axis gain [%]")
    ax.set_title(f"coupling per robot / servo and pose, {title}\n"
                 "(% of the on-axis gain; skip: pose not reachable)", fontsize=9)
    return fig


def _spectrum_figure(plt: Any, lab: str, pick: list[dict[str, Any]]) -> Any:
    """One slice's coupling spectrum (gain ratio and phase per off-axis pair) at the poses
    ``pick`` (solid the first, dashed the second)."""
    fig, axs = plt.subplots(2, 1, figsize=(8.0, 6.0), sharex=True, layout="constrained")
    cmap = plt.get_cmap("tab10")
    for pi, p in enumerate(pick):
        sp = p["coupling_spectrum"]
        f = np.asarray(sp["freq_hz"])
        rel = np.asarray(sp["relative_pct"])
        ph = np.asarray(sp["phase_deg"])
        for c, (i, j) in enumerate(_PAIRS):
            ls = "-" if pi == 0 else "--"
            lbl = f"{AXES[j]}->{AXES[i]}" if pi == 0 else None
            axs[0].plot(f, rel[:, i, j], ls, color=cmap(c), lw=1.2, label=lbl)
            axs[1].plot(f, ph[:, i, j], ls, color=cmap(c), lw=1.0)
    axs[0].set_xscale("log")
    axs[0].set_yscale("log")
    axs[0].axhline(10.0, color="k", lw=0.8, ls=":", label="10 %")
    axs[0].axvline(2.0, color="0.5", lw=0.8, ls=":")
    axs[0].set_ylabel("|G_ij| / |G_jj| [%]")
    axs[0].legend(fontsize=7, ncol=4, loc="lower right")
    axs[0].grid(alpha=0.3, which="both")
    axs[1].set_ylabel("phase of G_ij [deg]")
    axs[1].set_xlabel("frequency [Hz] (command j -> position i)")
    axs[1].set_ylim(-185, 185)
    axs[1].set_yticks([-180, -90, 0, 90, 180])
    axs[1].grid(alpha=0.3, which="both")
    axs[0].set_title(f"{lab}: coupling spectrum, solid {pick[0]['name']}"
                     + (f", dashed {pick[-1]['name']}" if len(pick) > 1 else ""), fontsize=9)
    return fig


def _sweep_figure(plt: Any, sweeps: list[tuple[str, str, dict[str, Any]]]) -> Any:
    """Coupling against the multisine amplitude, and the departure from linearity."""
    fig, axs = plt.subplots(1, 2, figsize=(10.0, 4.0), layout="constrained")
    for lab, nm, sw in sweeps:
        a = sw["amplitude_mm"]
        axs[0].plot(a, sw["max_cross_pct_low_band"], "o-", label=f"{lab} {nm} f <= 2 Hz")
        axs[0].plot(a, sw["max_cross_pct"], "s--", label=f"{lab} {nm} all lines")
        axs[1].plot(a, sw["deviation_from_reference_pct"], "o-", label=f"{lab} {nm}")
    for ax in axs:
        ax.set_xscale("log")
        ax.set_xlabel("multisine amplitude [mm]")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
    axs[0].set_ylabel("max off-axis gain [%]")
    axs[1].set_ylabel("max |G(a) - G(1 mm)| [% of on-axis]")
    axs[0].set_title("coupling vs amplitude", fontsize=9)
    axs[1].set_title("departure from linearity", fontsize=9)
    return fig


_CI_METRICS = (("rms_um", "RMS tool error after settling [um]"), ("J_o_task", "J_o, task weights"),
               ("J_o_paper", "J_o, paper's weights"))


def _controllers_figure(plt: Any, rows: list[tuple[str, dict[str, Any]]]) -> Any:
    """Each controller's mean and paired 95% CI per metric, a row per (slice, case, law)."""
    ctrls = list(rows[0][1]["controllers"])
    height = 1.0 + 0.32 * len(ctrls) * len(rows)
    fig, axs = plt.subplots(1, 3, figsize=(13.0, max(3.5, height)), sharey=True, layout="constrained")
    ylabels = []
    y = 0.0
    for lab, case in rows:
        for c in ctrls:
            e = case["controllers"].get(c)
            if e is not None:
                _ci_points(axs, e, y, "C0" if c.startswith("robust") else "C1")
            ylabels.append(f"{lab} {case['pose']}: {c}")
            y += 1
        y += 0.5
    nc = len(ctrls)
    ticks = [i + 0.5 * k for k in range(len(rows)) for i in range(k * nc, (k + 1) * nc)]
    axs[0].set_yticks(ticks, ylabels, fontsize=7)
    axs[0].invert_yaxis()
    for ax, (_, title) in zip(axs, _CI_METRICS, strict=True):
        ax.set_xscale("log")
        ax.set_title(title, fontsize=9)
        ax.grid(alpha=0.3, which="both", axis="x")
    tb = rows[0][1].get("tracker_bound_um")
    if tb:
        axs[0].axvline(tb, color="k", ls=":", lw=0.8, label=f"tracker bound {tb:.3g} um")
        axs[0].legend(fontsize=7, loc="lower right")
    fig.suptitle(f"controllers on the same {rows[0][1]['controllers'][ctrls[0]]['seeds']} seeds: "
                 "mean and paired bootstrap 95% CI", fontsize=9)
    return fig


def _ci_points(axs: Any, e: dict[str, Any], y: float, colour: str) -> None:
    """One controller's mean and CI at height ``y`` on each metric's axis (where both exist)."""
    for ax, (m, _) in zip(axs, _CI_METRICS, strict=True):
        mean = (e["rms_um"] if m == "rms_um"
                else e["J_o"]["task" if m == "J_o_task" else "paper"])
        ci = e["ci95"][m]["ci95"] if e["ci95"][m] else None
        if mean is not None and ci is not None:
            ax.errorbar([mean], [y], xerr=[[mean - ci[0]], [ci[1] - mean]], fmt="o", ms=4,
                        capsize=3, color=colour)


def atlas_markdown(doc: dict[str, Any], figs: list[str]) -> list[str]:
    """The atlas sections of report.md (lines)."""
    L: list[str] = []
    if doc.get("atlas"):
        L += _verdict_section(doc)
    if doc.get("sensitivity"):
        L += _sensitivity_section(doc)
    for lab, d in doc.get("slices", {}).items():
        for case in d.get("closed_loop_cases", []):
            if not case.get("controllers"):
                continue
            L += _controllers_section(lab, case)
        L += _law_section(lab, d)
        if d.get("transfer"):
            L += _transfer_section(lab, d)
        ok = [p for p in d["poses"] if p.get("status") == "ok"]
        if ok:
            L += _w_evidence_section(lab, ok)
    return L


def _verdict_section(doc: dict[str, Any]) -> list[str]:
    """The verdict per robot, servo and region, with its statistics."""
    crit = doc.get("atlas_criteria", {})
    L = ["## Atlas: verdict per robot, servo and region", "",
         f"Criteria (robq_sim/decoupling/atlas.py): {crit}. Coupling is the largest off-axis "
         "gain of the 3 x 3 frequency response at f <= 2 Hz (the low-speed band); cost and accuracy "
         "are the upper 95% CI ends of robust-decoupled over robust-coupled (task-weighted J_o, RMS "
         "tool error); a criterion without data in the region is listed as not measured.", "",
         "| robot | servo | region | verdict | low-band coupling % | W held-out max | containment | "
         "cost ratio (CI hi) | accuracy ratio (CI hi) | reasons | not measured |",
         "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in doc["atlas"]:
        st = r.get("statistics", {})
        L.append(f"| {r['robot']} | {r['servo']} | {r['region']} | **{r['verdict']}** | "
                 f"{_fmt(st.get('coupling_low_band_pct'))} | {_fmt(st.get('W_validation_max'))} | "
                 f"{_fmt(st.get('containment_rate'))} | {_fmt(st.get('cost_ratio'))} | "
                 f"{_fmt(st.get('accuracy_ratio'))} | {'; '.join(r.get('reasons', [])) or '-'} | "
                 f"{', '.join(r.get('not_measured', [])) or '-'} |")
    L.append("")
    return L


def _sensitivity_section(doc: dict[str, Any]) -> list[str]:
    """Each criterion, and the region's verdict, as one threshold is scaled."""
    fac = list(doc["sensitivity"][0]["verdict_by_factor"])
    L = ["## Sensitivity: each criterion, and the region's verdict, as one threshold is scaled", "",
         "Cell: that criterion alone (pass / fail) / the region's verdict (holds / no) with the "
         "threshold times the column's factor, the other thresholds at their values; a rate's "
         "threshold (containment) is capped at 1, which a rate cannot exceed.", "",
         "| robot/servo | region | criterion | threshold | statistic (flips at) | "
         + " | ".join(f"x{f}" for f in fac) + " |", "|---|---|---|---|---|" + "---|" * len(fac)]
    short = {"holds": "holds", "does not hold": "no", "pass": "pass", "fail": "fail", "not measured": "-"}
    for s in doc["sensitivity"]:
        cells = [f"{short[a]} / {short[b]}" for a, b in
                 zip(s["criterion_by_factor"].values(), s["verdict_by_factor"].values(), strict=True)]
        L.append(f"| {s['robot']}/{s['servo']} | {s['region']} | {s['criterion']} | {s['threshold']:g} | "
                 f"{_fmt(s['statistic'])} | " + " | ".join(cells) + " |")
    L.append("")
    return L


def _controllers_section(lab: str, case: dict[str, Any]) -> list[str]:
    """One closed-loop case's controllers side by side, with their CIs and the pd gains."""
    task = ("holding the pose" if case["path"] is None
            else f"{case['path']} {case['feed_mm_s']:g} mm/s")
    L = [f"## Controllers side by side: {lab}, {case['pose']}, {task}", "",
         f"{len(case['seeds'])} paired seeds ({case['seeds'][0]}..{case['seeds'][-1]}); tool error "
         f"after {case['settle_s']:g} s against the tracker's own error bound "
         f"{_fmt(case['tracker_bound_um'])} um; J_o under task weights (Q = diag(1, 0.001), R = 1) "
         "and the paper's (Q = 0.001 I, R = 1); [95% CI]; ratio to robust-decoupled [95% CI], "
         "paired "
         "bootstrap over seeds.", "",
         "| controller | RMS um | max um | J_o task | J_o paper | containment (min) | "
         "effort share (paper J_o) | |offset| um X/Y/Z | J_o task / robust-decoupled |",
         "|---|---|---|---|---|---|---|---|---|"]
    for c, e in case["controllers"].items():
        L.append(_controller_row(c, e))
    pd = case["controllers"].get("pd", {}).get("pd_gains")
    if pd:
        L.append("")
        L.append(f"pd gains: kp = {pd['kp']:g}, kd = {pd['kd_s']:g} s, by the rule: {pd['rule']}.")
    L.append("")
    return L


def _controller_row(c: str, e: dict[str, Any]) -> str:
    """One controller's row: each statistic with its 95% CI, and J_o's ratio to robust-decoupled."""
    ci = e["ci95"]

    def cell(v: Any, m: str, ci: dict[str, Any] = ci) -> str:
        b = ci[m]["ci95"]
        return f"{_fmt(v)} [{_fmt(b[0])}, {_fmt(b[1])}]" if b else _fmt(v)

    rt = ci["J_o_task"]
    ratio = (f"{_fmt(rt['ratio'])} [{_fmt(rt['ratio_ci95'][0])}, {_fmt(rt['ratio_ci95'][1])}]"
             if rt.get("ratio_ci95") else _fmt(rt.get("ratio")))
    off = e.get("abs_offset_um_mean") or [None] * 3
    return (f"| {c} | {cell(e['rms_um'], 'rms_um')} | {cell(e['max_um'], 'max_um')} | "
            f"{cell(e['J_o']['task'], 'J_o_task')} | {cell(e['J_o']['paper'], 'J_o_paper')} | "
            f"{_fmt(e['containment'])} ({_fmt(e['containment_min'])}) | "
            f"{_fmt(e.get('effort_share_paper'))} | {'/'.join(_fmt(o, '.3g') for o in off)} | "
            f"{ratio} |")


def _transfer_section(lab: str, d: dict[str, Any]) -> list[str]:
    """Model and W identified at one place, run at another."""
    L = [f"## Transfer: {lab} (model and W identified at one place, run at another)", "",
         "| case | seeds | containment own / other (min other) | J_o task other/own [CI] | "
         "RMS um other/own [CI] | runs stopped |", "|---|---|---|---|---|---|"]
    for t in d["transfer"]:
        if t.get("status") != "ok":
            L.append(f"| {t['case']} | {t['seeds']} | incomplete | | | |")
            continue
        j, r, c = t["J_o_task"], t["rms_um"], t["containment_rate"]
        L.append(f"| {t['case']} | {t['seeds']} | {_fmt(c['own'])} / {_fmt(c['other'])} "
                 f"({_fmt(t['containment_min_other'])}) | {_fmt(j['other_over_own'])} "
                 f"{_ci(j['ci95_other_over_own'])} | {_fmt(r['other_over_own'])} "
                 f"{_ci(r['ci95_other_over_own'])} | "
                 f"{t['runs_stopped_other']} |")
    L.append("")
    return L


def _w_evidence_section(lab: str, ok: list[dict[str, Any]]) -> list[str]:
    """W with and without the command steps, and its margin from held-out data, per measured pose."""
    L = [f"## W with and without the command steps, and its margin from held-out data: {lab}", "",
         "c_q: the smallest factor on the minimum-volume ellipsoid of the fit residuals that "
         "covers a fraction q of the held-out residuals [moving-block bootstrap 95% CI; a "
         "bootstrap of an extreme cannot exceed the sample's, so c_1's upper end is a lower-side "
         "statement]. The margin in use is 1.2.", "",
         "| pose | axis | W vel. entry with / without steps | held-out max with / without | "
         "c_1 with steps [CI] | c_0.99 [CI] | c_1 without steps [CI] | mean d in W units |",
         "|---|---|---|---|---|---|---|---|"]
    for p in ok:
        for n in (*AXES, "coupled"):
            ax = p["coupled"] if n == "coupled" else p["axes"][n]
            if ax.get("margin_evidence"):
                L.append(_w_evidence_row(p["name"], n, ax))
    L.append("")
    return L


def _w_evidence_row(pose: str, n: str, ax: dict[str, Any]) -> str:
    """One axis' (or the coupled model's) W evidence row at one pose."""
    me: dict[str, Any] = ax["margin_evidence"]
    mn = ax.get("margin_evidence_no_steps")
    W = np.asarray(ax["W"])
    Wn = np.asarray(ax["W_no_steps"]) if ax.get("W_no_steps") else np.full_like(W, np.nan)
    vel = (f"{W[1, 1]:.4g} / {Wn[1, 1]:.4g}" if n != "coupled" else "6-D")
    return (f"| {pose} | {n} | {vel} | {_fmt(ax.get('W_validation_max'))} / "
            f"{_fmt(ax.get('W_no_steps_validation_max'))} | {_fmt(me['c']['1.0'])} "
            f"{_ci(me['ci95']['1.0'])} | {_fmt(me['c']['0.99'])} "
            f"{_ci(me['ci95']['0.99'])} | "
            f"{_fmt(mn['c']['1.0']) if mn else 'n/a'} "
            f"{_ci(mn['ci95']['1.0']) if mn else ''} | "
            f"{_fmt(ax.get('disturbance_mean_in_W'))} |")


def _law_section(lab: str, d: dict[str, Any]) -> list[str]:
    """Why the robust law holds the arm off the setpoint (measured: the law's decision per
    unit offset, the offsets' dependence on x(0), its effort, the disturbance's mean)."""
    home = next((p for p in d["poses"] if p.get("status") == "ok" and p.get("law_probe")), None)
    case = next((c for c in d.get("closed_loop_cases", [])
                 if c.get("path") is None and c.get("controllers")), None)
    if home is None or case is None:
        return []
    lp, ct = home["law_probe"], case["controllers"]
    rd, hold = ct.get("robust-decoupled"), ct.get("hold")
    if rd is None or hold is None:
        return []
    L = [f"## The robust law's hold on the arm: {lab}, {home['name']}", "",
         "In closed loop, the least-squares gain of u on the estimate's position after settling "
         "(median over seeds, X/Y/Z; 1 keeps an offset, 0 is u = 0, < 0 pulls back): "
         + "; ".join(f"{c} " + "/".join(_fmt(v, ".2f") for v in e["u_over_xhat_median"])
                     for c, e in ct.items() if e.get("u_over_xhat_median")) + ".", "",
         "The law's decision u for an estimate xhat = (x, 0) at rest with P = the start set (the "
         "first steps' set; the settled set is smaller), as a gain "
         "u / x per axis at x = " + ", ".join(f"{x:g}" for x in lp["x_mm"]) + " mm (1: the law keeps the "
         "offset, cancelling the servo's own position stiffness in x'' = a (u - x) - b x'; 0: u = 0; "
         "< 0: it pulls back):", "",
         "| axis | identified W, paper's weights | identified W, task weights | paper's W, paper's weights | "
         "paper's W, task weights |", "|---|---|---|---|---|"]
    for n in AXES:
        row = lp[n]
        cells = [", ".join(f"{g:.2f}" for g in row[k]["gain"]) for k in
                 ("identified_W/paper_weights", "identified_W/task_weights", "paper_W/paper_weights",
                  "paper_W/task_weights")]
        L.append(f"| {n} | " + " | ".join(cells) + " |")
    slope = rd.get("offset_vs_x0_slope") or [None] * 3
    mean_in_w = [home["axes"][n].get("disturbance_mean_in_W") for n in AXES]
    L += ["", f"Closed loop ({case['controllers']['robust-decoupled']['seeds']} seeds): the steady offset "
          "regressed on the start x(0) has slope " + "/".join(_fmt(v, ".2f") for v in slope)
          + " (X/Y/Z; hold: "
          + "/".join(_fmt(v, ".2f") for v in (hold.get("offset_vs_x0_slope") or [None] * 3))
          + f"); the law's u'Ru is {_fmt(rd.get('effort_share_paper'), '.0%')} of its J_o under the paper's "
          f"weights; RMS error {_fmt(rd['rms_um'])} um against hold's {_fmt(hold['rms_um'])} um"
          + (f" and {_fmt(ct['robust-decoupled-taskQ']['rms_um'])} um for the same law designed with the "
             "task weights" if "robust-decoupled-taskQ" in ct else "")
          + (f" ({_fmt(ct['robust-decoupled+i']['rms_um'])} um with the integrator option)"
             if "robust-decoupled+i" in ct else "")
          + ". The identified disturbance's mean, in units of its W (sqrt(m' W^-1 m)), is "
          + "/".join(_fmt(v, ".2g") for v in mean_in_w) + ": a centred W hides no offset here.", ""]
    return L


def _ci(b: Any) -> str:
    return f"[{_fmt(b[0])}, {_fmt(b[1])}]" if b else ""
