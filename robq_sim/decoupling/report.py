"""The decoupling report: ``report.md``, the figures and the console summary table."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from robq_sim.arrays import Array
from robq_sim.decoupling.coupling import CROSS_LIMIT_PCT, DEFAULT_STEP_MM
from robq_sim.decoupling.identification import AXES
from robq_sim.decoupling.residuals import quad_form
from robq_sim.output.rundir import save_figure
from robq_sim.scenarios import Scenario

__all__ = ["jsonable", "report_markdown", "summary_table", "write_figures"]



def jsonable(obj: Any) -> Any:
    """``obj`` with numpy values as plain Python ones and non-finite floats as None."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating | float):
        v = float(obj)
        return v if math.isfinite(v) else None
    return obj



def write_figures(out_dir: Path, result: dict[str, Any], traces: dict[str, Any],
                   resid: dict[str, dict[str, Array]], sc: Scenario, h: float) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written: list[str] = []

    def save(fig: Any, fname: str, title: str) -> None:
        fig.suptitle(title)
        fig.tight_layout()
        save_figure(fig, out_dir / fname, dpi=110)
        plt.close(fig)
        written.append(fname)

    fig, axs = plt.subplots(2, 3, figsize=(12.6, 5.6), squeeze=False)
    for c, name in enumerate(AXES):
        S, model = traces[name]["S"], traces[name]["model"]
        n = model.shape[0]
        t = np.arange(n) * h
        ax = axs[0][c]
        ax.plot(t, S[:n, c, 0], "k-", label="MuJoCo arm")
        ax.plot(t, model[:, 0], "C1--", label="continuous model (expm)")
        ax.set_title(f"axis {name}: {DEFAULT_STEP_MM:g} mm step")
        ax.set_ylabel("position [mm]")
        ax.grid(alpha=0.3)
        ax = axs[1][c]
        ax.plot(t, S[:n, c, 0] - model[:, 0], "C3-", label="on-axis: arm - model")
        for i in range(3):
            if i != c:
                ax.plot(t, S[:n, i, 0], lw=0.8, label=f"cross: axis {AXES[i]}")
        ax.set_xlabel("time [s]")
        ax.set_ylabel("deviation [mm]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    axs[0][0].legend(fontsize=7)
    save(fig, "step_responses.png", "arm step responses vs the decoupled model")

    fig, axs = plt.subplots(1, 2, figsize=(10.0, 3.8), squeeze=False)
    for name in AXES:
        rows = result[name]["sweep"]
        s = np.array([r["step_mm"] for r in rows])
        cc = np.array([max(r["cross_coupling_pct"], 1e-14) for r in rows])
        rm = np.array([max(r["rms_deviation_pct"], 1e-14) for r in rows])
        clipped = np.array([r["clip_count"] > 0 for r in rows])
        for ax, v, lab in ((axs[0][0], cc, "cross-coupling"), (axs[0][1], rm, "on-axis RMS deviation")):
            line, = ax.loglog(s, v, "o-", label=f"axis {name}")
            ax.loglog(s[clipped], v[clipped], "x", ms=10, color=line.get_color())
            ax.set_xlabel("step size [mm]")
            ax.set_ylabel(f"{lab} [% of step]")
            ax.grid(alpha=0.3, which="both")
    axs[0][0].axhline(CROSS_LIMIT_PCT, color="k", ls=":", label=f"{CROSS_LIMIT_PCT} % limit")
    axs[0][0].legend(fontsize=7)
    axs[0][1].legend(fontsize=7)
    save(fig, "cross_coupling_vs_step.png", "decoupling vs step size (x = torque clipped)")

    theta = np.linspace(0.0, 2.0 * np.pi, 200)
    circle = np.stack([np.cos(theta), np.sin(theta)])

    def ellipse(M: Array) -> Array:
        w, U = np.linalg.eigh(0.5 * (M + M.T))
        return (U * np.sqrt(np.clip(w, 0.0, None))) @ circle

    fig, axs = plt.subplots(2, 3, figsize=(12.6, 7.6), squeeze=False)
    for c, ax_spec in enumerate(sc.axes):
        name = ax_spec.name
        W = ax_spec.W(0)
        for r, method in enumerate(("zoh", "euler")):
            ax = axs[r][c]
            D = resid[name][method]
            ax.plot(D[:, 0], D[:, 1], ".", ms=3, color="C0" if method == "zoh" else "C3",
                    label=f"d(k), {method}")
            e = ellipse(W)
            ax.plot(e[0], e[1], "k-", label="paper W")
            fit = np.asarray(result[name]["fitted_W" if method == "zoh" else "fitted_W_euler"])
            e = ellipse(fit)
            ax.plot(e[0], e[1], "C2--", label=f"min-volume W ({method})")
            ax.set_title(f"axis {name}: {method} residuals, max d'W^-1 d = "
                         f"{result[name]['residual_max_' + method]:.3g}", fontsize=9)
            ax.set_xlabel("d_0 [mm]")
            ax.set_ylabel("d_1 [mm/s]")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
    save(fig, "residuals_phase_plane.png", "closed-loop residuals vs the W ellipse")

    fig, axs = plt.subplots(1, 3, figsize=(12.6, 3.4), squeeze=False)
    for c, ax_spec in enumerate(sc.axes):
        name = ax_spec.name
        Winv = np.linalg.inv(ax_spec.W(0))
        ax = axs[0][c]
        for method, col in (("zoh", "C0"), ("euler", "C3")):
            q = np.clip(quad_form(resid[name][method], Winv), 1e-16, None)
            ax.semilogy(q, ".", ms=3, color=col, label=method)
        ax.axhline(1.0, color="k", ls=":", label="bound (= 1)")
        ax.set_title(f"axis {name}: d(k)' W^-1 d(k)")
        ax.set_xlabel("step k")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    save(fig, "residuals_vs_k.png", "closed-loop residuals against the paper's W")
    return written


def _fmt(v: Any, spec: str = ".4g") -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float | int):
        return format(v, spec)
    return str(v)


def summary_table(result: dict[str, Any]) -> str:
    head = (f"{'axis':<4} {'a_id':>9} {'a_paper':>8} {'b_id':>7} {'b_paper':>7} {'rms%':>8} "
            f"{'cross%':>9} {'res_euler':>9} {'res_zoh':>8} {'sat_mm':>6} {'holds':>5}")
    lines = [head]
    for n in AXES:
        e = result[n]
        lines.append(
            f"{n:<4} {e['identified_a']:9.2f} {e['paper_a']:8.1f} {e['identified_b']:7.2f} "
            f"{e['paper_b']:7.1f} {e['rms_deviation_pct']:8.2g} {e['cross_coupling_pct']:9.2g} "
            f"{e['residual_max_euler']:9.3g} {e['residual_max_zoh']:8.3g} "
            f"{_fmt(e['saturation_starts_mm'], 'g'):>6} {_fmt(e['holds']):>5}"
        )
    return "\n".join(lines)


def report_markdown(result: dict[str, Any]) -> str:
    """report.md of the inverse-dynamics decoupling study (a section per step of the study)."""
    meta = result["meta"]
    h_ms = meta["physics_dt_s"] * 1e3
    L: list[str] = []
    L.append("# Decoupling validation of the arm scenario\n")
    L.append(
        f"Seed {meta['seed']}, {'quick' if meta['quick'] else 'full'} run, controller backend "
        f"`{meta['backend']}`, physics step {h_ms:g} ms, control period "
        f"{meta['control_period_s'] * 1e3:g} ms, closed loop {meta['closed_loop_steps']} steps. "
        "States in mm and mm/s, commands in mm.\n"
    )
    L += _identification_section(result, h_ms)
    L += _sweep_section(result)
    L += _residuals_section(result)
    L += _fitted_w_section(result)
    L.append("## Figures\n")
    for f in meta.get("figures", []):
        L.append(f"- `{f}`")
    L.append("")
    return "\n".join(L)


def _identification_section(result: dict[str, Any], h_ms: float) -> list[str]:
    """Section 1: the open-loop identification of (a, b) per axis and its reading."""
    meta = result["meta"]
    L: list[str] = []
    L.append("## 1. Open-loop identification and step responses\n")
    L.append(
        f"Each axis is commanded alone from rest at the setpoint (others 0), read every {h_ms:g} ms: "
        f"a {DEFAULT_STEP_MM:g} mm step ({meta['step_record_s']:g} s) and a {DEFAULT_STEP_MM:g} mm "
        f"chirp 0.2-15 Hz held over the control period ({meta['chirp_record_s']:g} s). (a, b) are "
        "fitted by least squares on x'' = a (u - x) - b x' with x'' = (v(k+1) - v(k)) / h "
        "(both records pooled); the '10 ms ZOH' column fits the discrete model at the control "
        "rate to the chirp and converts it back with a matrix logarithm. RMS deviation: on-axis "
        "response minus the exact continuous response (matrix exponential) with the paper's (a, b), "
        "% of the step. Cross-coupling: largest |x| on another axis, % of the step.\n"
    )
    L.append("| axis | a id | a paper | a err % | b id | b paper | b err % | a (10 ms ZOH) | "
             "b (10 ms ZOH) | RMS dev % | cross % |")
    L.append("|---|---|---|---|---|---|---|---|---|---|---|")
    for n in AXES:
        e = result[n]
        ie = e["identification_error_pct"]
        L.append(
            f"| {n} | {e['identified_a']:.2f} | {e['paper_a']:g} | {ie['a']:+.3f} | "
            f"{e['identified_b']:.3f} | {e['paper_b']:g} | {ie['b']:+.3f} | "
            f"{e['identified_a_zoh_10ms']:.2f} ({ie['a_zoh_10ms']:+.2f} %) | "
            f"{e['identified_b_zoh_10ms']:.3f} ({ie['b_zoh_10ms']:+.2f} %) | "
            f"{e['rms_deviation_pct']:.3g} | {e['cross_coupling_pct']:.2g} |"
        )
    L.append("")
    L.append(
        "Reading: the inner loop imposes the law exactly at each physics step, so the 1 ms "
        "regression recovers it almost exactly. What the outer loop sees is that law integrated "
        f"by a semi-implicit {h_ms:g} ms step instead of the continuous flow; the 10 ms ZOH fit and "
        "the RMS deviation measure that physics-step discretisation error (order h b / 2 and "
        "h^2 a relative), not coupling.\n"
    )
    return L


def _sweep_section(result: dict[str, Any]) -> list[str]:
    """The step-size sweep: where torque saturation breaks the decoupling."""
    L: list[str] = []
    L.append("### Step-size sweep (where torque saturation breaks the decoupling)\n")
    L.append("| axis | step mm | cross % | RMS dev % | clips (joint x 1 ms) | status |")
    L.append("|---|---|---|---|---|---|")
    for n in AXES:
        for r in result[n]["sweep"]:
            st = r["status"] if len(r["status"]) < 60 else r["status"][:57] + "..."
            L.append(f"| {n} | {r['step_mm']:g} | {r['cross_coupling_pct']:.3g} | "
                     f"{r['rms_deviation_pct']:.3g} | {r['clip_count']} | {st} |")
    L.append("")
    for n in AXES:
        e = result[n]
        L.append(f"- axis {n}: torque clipping first at {_fmt(e['saturation_starts_mm'], 'g')} mm; "
                 f"cross-coupling >= {CROSS_LIMIT_PCT} % first at {_fmt(e['decoupling_breaks_mm'], 'g')} mm "
                 "(of the sizes tried; '-' = none).")
    L.append("\nBelow saturation the axes are decoupled to numerical precision (the inverse-dynamics "
             "inner loop cancels the arm's coupling exactly); once a joint torque is clipped the "
             "commanded Cartesian acceleration is no longer realised and the other axes move.\n")
    return L


def _residuals_section(result: dict[str, Any]) -> list[str]:
    """Section 2: the closed-loop residuals against W, and the verdict per axis."""
    L: list[str] = []
    L.append("## 2. Closed-loop residuals d(k) = x(k+1) - A x(k) - B u(k)\n")
    L.append("From the robust closed loop with the paper's W = diag(9, 25) (true states). "
             "The bounded-disturbance assumption holds while d'W^-1 d <= 1.\n")
    L.append("| axis | model | max | p50 | p90 | p99 | fraction > 1 | k of max |")
    L.append("|---|---|---|---|---|---|---|---|")
    for n in AXES:
        e = result[n]
        for m in ("euler", "zoh"):
            p = e[f"residual_pct_{m}"]
            L.append(f"| {n} | {m} | {e[f'residual_max_{m}']:.3g} | {p['p50']:.2g} | {p['p90']:.2g} | "
                     f"{p['p99']:.2g} | {e[f'residual_fraction_over_1_{m}']:.3g} | "
                     f"{e[f'residual_argmax_k_{m}']} |")
    L.append("")
    L.append("`holds` = max residual of the scenario's own discretisation "
             f"({result['X']['scenario_discretisation']}) <= 1 and cross-coupling < {CROSS_LIMIT_PCT} % "
             "at the default step; `holds (Euler)` is the same test for the paper's Euler model.\n")
    L.append("| axis | holds | holds (Euler) |")
    L.append("|---|---|---|")
    for n in AXES:
        L.append(f"| {n} | {_fmt(result[n]['holds'])} | {_fmt(result[n]['holds_euler'])} |")
    L.append("")
    L.append("The residuals are largest in the first steps, where the state and the command move "
             "most: the model error is proportional to the motion (the Euler truncation error "
             "grows with a dt^2 and b dt), so the assumption is a statement about the operating "
             "range, not a constant noise floor.\n")
    return L


def _fitted_w_section(result: dict[str, Any]) -> list[str]:
    """Section 3: the tightest W the data support, and the rerun with it."""
    L: list[str] = []
    L.append("## 3. Tightest W the data support (minimum-volume centred ellipsoid)\n")
    L.append("max log det X s.t. d_i' X d_i <= 1, W_fit = X^-1, fitted to the ZOH residuals "
             "(rescaled so the largest d'W_fit^-1 d is exactly 1; a floor W_fit >= 1e-8 W keeps "
             "degenerate point sets bounded).\n")
    L.append("| axis | W_fit | method | support pts | floor active | sqrt(det W_fit / det W) |")
    L.append("|---|---|---|---|---|---|")
    for n in AXES:
        e = result[n]
        Wf = np.asarray(e["fitted_W"])
        info = e["fitted_W_info"]
        L.append(f"| {n} | [[{Wf[0, 0]:.3g}, {Wf[0, 1]:.3g}], [{Wf[1, 0]:.3g}, {Wf[1, 1]:.3g}]] | "
                 f"{info['method']} | {info['support_points']} | {_fmt(info['floor_active'])} | "
                 f"{info['volume_ratio_to_W']:.3g} |")
    L.append("")
    L.append("Rerun of the same seed with W = W_fit (per axis) next to the paper's W:\n")
    L.append("| axis | W | status | J_o | containment | mean est. error mm | max est. error | "
             "max d'W_fit^-1 d in rerun |")
    L.append("|---|---|---|---|---|---|---|---|")
    for n in AXES:
        e = result[n]
        for lab, key in (("paper", "closed_loop_paper_W"), ("fitted", "closed_loop_fitted_W")):
            r = e[key]
            st = str(r.get("status", ""))
            st = st if len(st) < 50 else st[:47] + "..."
            if key == "closed_loop_fitted_W" and r.get("on_inconsistent") == "inflate":
                st += " (on_inconsistent=inflate)"
            L.append(f"| {n} | {lab} | {st} | {_fmt(r.get('J_o'))} | {_fmt(r.get('containment_rate'))} | "
                     f"{_fmt(r.get('mean_estimation_error'))} | {_fmt(r.get('max_estimation_error'))} | "
                     f"{_fmt(r.get('residual_max_fittedW'))} |")
    L.append("")
    first = result["X"]["closed_loop_fitted_W"].get("first_attempt_error")
    if first:
        L.append(f"With the scenario's filter policy the fitted-W run failed: `{first}`; it was "
                 "rerun with on_inconsistent = inflate.\n")
    L.append("W_fit is fitted to one trajectory: a rerun changes the controller (it sees a smaller W), "
             "hence the trajectory and its residuals, so W_fit carries no guarantee off that data. "
             "A containment rate below 1 or a rerun residual above 1 is that gap made visible.\n")
    return L
