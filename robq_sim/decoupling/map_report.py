"""The decoupling map's results: ``decoupling.json`` (assembled from the stored tasks), the
verdict per region, the figures and ``report.md``.

Verdict criteria (:data:`CRITERIA`), per region of poses (grid, shoulder, elbow, wrist):
the decoupled-axis assumption **holds** there when at every pose of the region

1. every off-axis response is below ``coupling_pct`` of the on-axis one (peak in time),
2. every axis' identified W covers its held-out residuals (validation max d'W^-1 d <= 1),

and, at the region's closed-loop cases, the decoupled loops (3) keep 100% containment and
(4) their J_o is at most ``jo_ratio`` times the coupled design's (median over the cases).
Otherwise it **does not hold**, with the numbers that failed. At speed: the feed rate at
which an axis' residual max d'W^-1 d passes 1 (log-interpolated between feeds). With a
payload: the change of (a, b) and of the coupling.
"""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from robq_sim.decoupling.report import jsonable
from robq_sim.output.rundir import save_figure, write_text

__all__ = ["CRITERIA", "INVERSE_DYNAMICS_STATEMENT", "assemble", "write_map_outputs"]

AXES = ("X", "Y", "Z")
#: The verdict's thresholds (module docstring): choices of this map, stated in the JSON.
CRITERIA = {"coupling_pct": 10.0, "W_validation_max": 1.0, "containment_rate": 1.0, "jo_ratio": 1.25}
INVERSE_DYNAMICS_STATEMENT = (
    "On the inverse-dynamics inner loop (inner_loop = \"inverse-dynamics\", the default) the "
    "assumption holds by construction: that loop computes M(q), J and the bias forces and imposes "
    "x'' = a (u - x) - b x' on each Cartesian axis with the given (a, b), so identification returns "
    "those (a, b) and the cross-coupling is at round-off level. Only the joint-servo robot, whose "
    "servos see only their own joint, can test the assumption.")


def _offdiag_max(M: Any) -> float:
    A = np.array(M, dtype=float)
    return float(np.max(A[~np.eye(3, dtype=bool)]))


def _crossing(feeds: list[float], vals: list[float | None]) -> float | str | None:
    """The feed at which vals pass 1 (log-log interpolation), "<first" / ">last" otherwise."""
    pts = [(f, v) for f, v in zip(feeds, vals, strict=True) if v is not None and v > 0]
    if not pts:
        return None
    if pts[0][1] > 1.0:
        return f"<{pts[0][0]:g}"
    for (f0, v0), (f1, v1) in itertools.pairwise(pts):
        if v0 <= 1.0 < v1:
            s = (0.0 - math.log(v0)) / (math.log(v1) - math.log(v0))
            return float(math.exp(math.log(f0) + s * (math.log(f1) - math.log(f0))))
    return f">{pts[-1][0]:g}"


def assemble(results: dict[str, dict[str, Any]], plan: Any, meta: dict[str, Any]) -> dict[str, Any]:
    """The ``decoupling.json`` object from the stored task results (module docstring)."""
    out: dict[str, Any] = {"inner_loop": "joint-servo"}
    poses = [_pose_entry(spec, results) for spec in plan.poses]
    by_name: dict[str, dict[str, Any]] = {spec.name: e for spec, e in zip(plan.poses, poses, strict=True)}
    out["poses"] = poses
    home = by_name.get("home", {})
    for n in AXES:  # today's top-level keys: the default pose
        if home.get("status") == "ok":
            out[n] = {**home["axes"][n], "cross_coupling_pct": max(
                home["cross_coupling_pct"][i][AXES.index(n)] for i in range(3) if i != AXES.index(n))}
        else:
            out[n] = {"status": home.get("status", "missing")}
    speeds, limits = _speeds(results, plan)
    out["speeds"] = speeds
    out["speed_limits"] = limits
    payloads = [_payload_entry(name, results) for name in plan.payload_poses]
    out["payloads"] = payloads
    cases = [(name, None, None) for name in plan.closed_poses] + list(plan.closed_paths)
    closed = _closed_loop(results, plan, cases, by_name)
    out["closed_loop"] = closed
    out["closed_loop_cases"] = _cases(results, plan, cases, by_name)
    out["transfer"] = _transfer(results, plan)
    out["closed_loop_skipped"] = [
        {"pose": name, "path": path, "feed_mm_s": float(feed), "status": rec["status"],
         "reason": rec["result"].get("reason", rec["status"])}
        for name, path, feed in plan.closed_paths
        if (rec := results.get(f"pathid|{name}|{path}|{feed:g}")) is not None and rec["status"] != "ok"]
    out["verdict"] = _verdict(poses, closed, limits, payloads)
    out["meta"] = meta
    return out


def _pose_entry(spec: Any, results: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """One pose's entry: missing, skipped (with the reason) or its identification and
    kinematics, with whether the assumption holds there."""
    rec = results.get(f"pose|{spec.name}|0kg")
    entry: dict[str, Any] = {"name": spec.name, "region": spec.region,
                             "position_m": list(spec.position_m) if spec.position_m else None}
    if rec is None:
        entry.update({"status": "missing"})
    elif rec["status"] != "ok":
        entry.update({"status": "skipped" if rec["status"] == "skipped" else rec["status"],
                      "reason": rec["result"].get("reason", rec["status"])})
    else:
        _measured_pose(entry, spec, rec, results)
    return entry


def _measured_pose(entry: dict[str, Any], spec: Any, rec: dict[str, Any],
                   results: dict[str, dict[str, Any]]) -> None:
    """A measured pose's identification, kinematics, spectra and sweep into ``entry``."""
    r = rec["result"]
    idn = r["identification"]
    kin = r["kinematics"]
    entry.update({
        "status": "ok", "position_m": r["position_m"],
        "sigma_min": kin["sigma_min"], "sigma_min_J6": kin["sigma_min_J6"],
        "sigma_min_Jp": kin["sigma_min_Jp"], "manipulability": kin["manipulability"],
        "q": kin["q"], "q5": kin["q5"], "wrist_axis_distance_m": kin["wrist_axis_distance_m"],
        "reach_m": kin["reach_m"],
        "axes": {n: {k: idn["axes"][n][k] for k in
                     ("a", "b", "fit", "W", "W_validation_max", "paper_W_max", "paper_W_covers",
                      *_EVIDENCE) if k in idn["axes"][n]}
                 for n in AXES},
        "cross_coupling_pct": idn["cross_coupling_pct"],
        "cross_coupling_gain_pct": idn["cross_coupling_gain_pct"],
        "cross_coupling_max_pct": _offdiag_max(idn["cross_coupling_pct"]),
        "coupled": {k: idn["coupled"][k]
                    for k in ("W", "W_validation_max", "fit", "A_ratio", "B_ratio", "W_no_steps",
                              "W_no_steps_validation_max", "margin_evidence",
                              "margin_evidence_no_steps") if k in idn["coupled"]},
        "coupling_spectrum": r.get("coupling_spectrum"),
        "law_probe": r.get("law_probe"),
        "coupling_vs_amplitude": (sw["result"]["coupling_vs_amplitude"]
                                  if (sw := results.get(f"sweep|{spec.name}")) is not None
                                  and sw["status"] == "ok" else None),
        "clip_count": idn["clip_count"],
        "wall_s": rec["wall_s"],
    })
    entry["holds"] = bool(entry["cross_coupling_max_pct"] < CRITERIA["coupling_pct"] and all(
        (entry["axes"][n]["W_validation_max"] or math.inf) <= CRITERIA["W_validation_max"]
        for n in AXES))


def _speeds(results: dict[str, dict[str, Any]],
            plan: Any) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Each speed run's residual and tracking, and per (pose, path) with every feed measured
    the feed at which each axis' residual passes 1."""
    speeds = []
    limits = []
    feeds = list(plan.settings.feeds_mm_s)
    for name in plan.speed_poses:
        for path in plan.paths:
            rows = [results.get(f"speed|{name}|{path}|{v:g}") for v in feeds]
            for v, rec in zip(feeds, rows, strict=True):
                if rec is None:
                    continue
                r = rec["result"]
                speeds.append({"pose": name, "path": path, "feed_mm_s": v, "status": rec["status"],
                               "residual_max": r.get("residual_max"),
                               "tracking_max_mm": r.get("tracking_max_mm"),
                               "clip_count": r.get("clip_count"), "run_status": r.get("status")})
            if all(rec is not None and rec["status"] == "ok" for rec in rows):
                lim = {n: _crossing(feeds, [rec["result"]["residual_max"][n] for rec in rows])  # type: ignore[index]
                       for n in AXES}
                limits.append({"pose": name, "path": path, "feed_mm_s_where_residual_passes_1": lim})
    return speeds, limits


def _payload_entry(name: str, results: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """The change of (a, b) and of the coupling with the payload at one pose (or incomplete)."""
    r0, r5 = results.get(f"pose|{name}|0kg"), results.get(f"pose|{name}|5kg")
    if r0 is None or r5 is None or r0["status"] != "ok" or r5["status"] != "ok":
        return {"pose": name, "status": "incomplete"}
    i0, i5 = r0["result"]["identification"], r5["result"]["identification"]
    change = {n: {"a_pct": 100.0 * (i5["axes"][n]["a"] / i0["axes"][n]["a"] - 1.0),
                  "b_pct": 100.0 * (i5["axes"][n]["b"] / i0["axes"][n]["b"] - 1.0)} for n in AXES}
    return {
        "pose": name, "status": "ok", "payload": r5["result"]["payload"],
        "0kg": {n: {"a": i0["axes"][n]["a"], "b": i0["axes"][n]["b"]} for n in AXES},
        "5kg": {n: {"a": i5["axes"][n]["a"], "b": i5["axes"][n]["b"]} for n in AXES},
        "change": change,
        "cross_coupling_pct": {"0kg": i0["cross_coupling_pct"], "5kg": i5["cross_coupling_pct"]},
        "cross_coupling_max_pct": {"0kg": _offdiag_max(i0["cross_coupling_pct"]),
                                   "5kg": _offdiag_max(i5["cross_coupling_pct"])},
        "clip_count_5kg": i5["clip_count"],
    }


def _closed_loop(results: dict[str, dict[str, Any]], plan: Any, cases: list[Any],
                 by_name: dict[str, Any]) -> list[dict[str, Any]]:
    """The decoupled and the coupled run of each closed-loop case and seed, paired."""
    closed = []
    for name, path, feed in cases:
        tail = "" if path is None else f"|{path}|{feed:g}"
        for seed in plan.seeds:
            d = results.get(f"closed|{name}|{seed}|robust-decoupled{tail}")
            c = results.get(f"closed|{name}|{seed}|robust-coupled{tail}")
            if d is None or c is None:
                continue
            entry = _closed_pair(d, c, name, path, feed, seed, by_name)
            pid = results.get(f"pathid|{name}{tail}")
            if path is not None and pid is not None and pid["status"] == "ok":
                idn = pid["result"]["identification"]
                entry["W_validation_max"] = {**{n: idn["axes"][n]["W_validation_max"] for n in AXES},
                                             "coupled": idn["coupled"]["W_validation_max"]}
            closed.append(entry)
    return closed


def _closed_pair(d: dict[str, Any], c: dict[str, Any], name: str, path: Any, feed: Any, seed: int,
                 by_name: dict[str, Any]) -> dict[str, Any]:
    """One seed's decoupled (``d``) and coupled (``c``) run side by side, with their J_o ratio."""
    keys = ("status", "J_o", "containment_rate", "tracking_rms_mm", "tracking_final_rms_mm",
            "median_solve_ms", "steps")
    dd = {k: d["result"].get(k) for k in keys} if d["status"] == "ok" else {"status": d["status"]}
    cc = {k: c["result"].get(k) for k in keys} if c["status"] == "ok" else {"status": c["status"]}
    ratio = (dd["J_o"] / cc["J_o"]) if dd.get("J_o") and cc.get("J_o") else None
    return {"pose": name, "region": by_name.get(name, {}).get("region"), "seed": seed,
            "path": path, "feed_mm_s": None if feed is None else float(feed),
            "model": "identified at rest at the pose" if path is None else
                     "identified along the path at the feed rate",
            "decoupled": dd, "coupled": cc, "J_o_ratio_decoupled_to_coupled": ratio}


#: The identification's W evidence carried into each pose's axes (servo_map._w_evidence).
_EVIDENCE = ("W_no_steps", "W_no_steps_validation_max", "disturbance_mean", "disturbance_mean_in_W",
             "disturbance_mean_no_steps", "disturbance_mean_in_W_no_steps", "margin_evidence",
             "margin_evidence_no_steps")


def _cases(results: dict[str, dict[str, Any]], plan: Any, cases: list[Any],
           by_name: dict[str, Any]) -> list[dict[str, Any]]:
    """Per closed-loop case (pose, path, feed): every controller's runs over the plan's
    seeds side by side (:func:`robq_sim.decoupling.atlas.controllers_table`)."""
    from robq_sim.decoupling.atlas import controllers_table

    out = []
    ctrls = tuple(getattr(plan, "controllers", ("robust-decoupled", "robust-coupled")))
    for name, path, feed in cases:
        tail = "" if path is None else f"|{path}|{feed:g}"
        names = ctrls if path is None else ctrls[:2]
        runs: dict[str, list[dict[str, Any]]] = {}
        for c in names:
            rows = [results.get(f"closed|{name}|{seed}|{c}{tail}") for seed in plan.seeds]
            if any(r is None for r in rows):
                break
            runs[c] = [r["result"] if r["status"] == "ok" else {"status": r["status"]} for r in rows]  # type: ignore[index]
        else:
            if not runs:
                continue
            first = runs[names[0]][0]
            out.append({"pose": name, "region": by_name.get(name, {}).get("region"), "path": path,
                        "feed_mm_s": None if feed is None else float(feed), "seeds": list(plan.seeds),
                        "settle_s": first.get("settle_s"), "tracker_bound_um": first.get("tracker_bound_um"),
                        "controllers": controllers_table(runs)})
    return out


def _transfer(results: dict[str, dict[str, Any]], plan: Any) -> list[dict[str, Any]]:
    from robq_sim.decoupling.atlas import transfer_table

    cases = tuple(getattr(plan, "transfer", ()))
    runs: dict[str, dict[str, list[dict[str, Any]]]] = {}
    for label, *_ in cases:
        for which in ("own", "other"):
            rows = [results.get(f"transfer|{label}|{seed}|{which}") for seed in plan.transfer_seeds]
            if all(r is not None for r in rows):
                runs.setdefault(label, {})[which] = [r["result"] if r["status"] == "ok"  # type: ignore[index]
                                                     else {"status": r["status"]} for r in rows]  # type: ignore[index]
    return transfer_table(cases, runs)


def _verdict(poses: list[dict[str, Any]], closed: list[dict[str, Any]], limits: list[dict[str, Any]],
             payloads: list[dict[str, Any]]) -> dict[str, Any]:
    regions: dict[str, Any] = {}
    for reg in dict.fromkeys(p["region"] for p in poses):
        ok = [p for p in poses if p["region"] == reg and p.get("status") == "ok"]
        skipped = [p["name"] for p in poses if p["region"] == reg and p.get("status") != "ok"]
        cases = [c for c in closed if c["region"] == reg and c.get("path") is None]
        if not ok:
            regions[reg] = {"verdict": "not measured", "skipped": skipped}
            continue
        cpl = [p["cross_coupling_max_pct"] for p in ok]
        wv = [max(p["axes"][n]["W_validation_max"] or math.inf for n in AXES) for p in ok]
        paper = [all(p["axes"][n]["paper_W_covers"] for n in AXES) for p in ok]
        cont = [c["decoupled"].get("containment_rate") for c in cases]
        ratios = [c["J_o_ratio_decoupled_to_coupled"] for c in cases if c["J_o_ratio_decoupled_to_coupled"]]
        reasons = []
        if max(cpl) >= CRITERIA["coupling_pct"]:
            reasons.append(f"cross-coupling up to {max(cpl):.3g}% (>= {CRITERIA['coupling_pct']:g}%) "
                           f"at {sum(c >= CRITERIA['coupling_pct'] for c in cpl)} of {len(ok)} poses")
        if max(wv) > CRITERIA["W_validation_max"]:
            reasons.append(f"identified W misses held-out residuals (max d'W^-1 d {max(wv):.3g})")
        if cont and min(x if x is not None else 0.0 for x in cont) < CRITERIA["containment_rate"]:
            reasons.append(f"decoupled containment down to {min(x or 0.0 for x in cont):.4g}")
        if ratios and float(np.median(ratios)) > CRITERIA["jo_ratio"]:
            reasons.append(f"decoupled J_o {float(np.median(ratios)):.3g}x the coupled design's (median)")
        regions[reg] = {
            "verdict": "holds" if not reasons else "does not hold",
            "reasons": reasons,
            "poses": len(ok), "skipped": skipped,
            "cross_coupling_max_pct": {"min": min(cpl), "median": float(np.median(cpl)), "max": max(cpl)},
            "sigma_min_range": [min(p["sigma_min"] for p in ok), max(p["sigma_min"] for p in ok)],
            "W_validation_max": max(wv),
            "paper_W_covers_fraction": float(np.mean(paper)),
            "closed_loop_cases": len(cases),
            "decoupled_containment_min": min((x for x in cont if x is not None), default=None),
            "J_o_ratio_median": float(np.median(ratios)) if ratios else None,
        }
    speed = [{"pose": lim["pose"], "path": lim["path"], **lim["feed_mm_s_where_residual_passes_1"]}
             for lim in limits]
    pay = [{"pose": p["pose"], "a_change_pct": {n: p["change"][n]["a_pct"] for n in AXES},
            "b_change_pct": {n: p["change"][n]["b_pct"] for n in AXES},
            "coupling_max_pct_0kg": p["cross_coupling_max_pct"]["0kg"],
            "coupling_max_pct_5kg": p["cross_coupling_max_pct"]["5kg"]}
           for p in payloads if p["status"] == "ok"]
    on_paths = []
    for key in dict.fromkeys((c["path"], c["feed_mm_s"]) for c in closed if c.get("path") is not None):
        grp = [c for c in closed if (c.get("path"), c.get("feed_mm_s")) == key]
        row: dict[str, Any] = {"path": key[0], "feed_mm_s": key[1], "cases": len(grp),
                               "poses": sorted({c["pose"] for c in grp})}
        for design in ("decoupled", "coupled"):
            cont = [c[design].get("containment_rate") for c in grp]
            row[f"{design}_containment_min"] = min((x if x is not None else 0.0 for x in cont), default=None)
            row[f"{design}_errors"] = sum(c[design].get("status") != "ok" for c in grp)
        rs = [c["J_o_ratio_decoupled_to_coupled"] for c in grp if c["J_o_ratio_decoupled_to_coupled"]]
        row["J_o_ratio_median"] = float(np.median(rs)) if rs else None
        on_paths.append(row)
    return {"criteria": CRITERIA, "regions": regions, "speed": speed, "closed_loop_on_paths": on_paths,
            "payload": pay,
            "inverse_dynamics": INVERSE_DYNAMICS_STATEMENT}


# ----------------------------------------------------------------------------- figures, report


_MARKS = {"grid": "o", "shoulder": "s", "elbow": "^", "wrist": "D"}


def _figures(doc: dict[str, Any], out_dir: Path) -> list[str]:
    """Write the map's figures into ``out_dir``; returns their file names."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written: list[str] = []

    def save(fig: Any, name: str) -> None:
        fig.tight_layout()
        save_figure(fig, out_dir / name, dpi=110)
        plt.close(fig)
        written.append(name)

    ok = [p for p in doc["poses"] if p.get("status") == "ok"]
    bad = [p for p in doc["poses"] if p.get("status") != "ok" and p.get("position_m")]
    if ok:
        fig = _workspace_figure(plt, ok, bad)
        save_figure(fig, out_dir / "workspace_map.png", dpi=110)
        plt.close(fig)
        written.append("workspace_map.png")
        save(_sigma_min_figure(plt, ok), "coupling_vs_sigma_min.png")
    if doc["speeds"]:
        save(_residual_feed_figure(plt, doc["speeds"]), "residual_vs_feed.png")
    pairs = [c for c in doc["closed_loop"] if c["decoupled"].get("J_o") and c["coupled"].get("J_o")]
    if pairs:
        save(_jo_figure(plt, pairs), "jo_decoupled_vs_coupled.png")
    return written


def _workspace_figure(plt: Any, ok: list[dict[str, Any]], bad: list[dict[str, Any]]) -> Any:
    """The coupling over the tool positions, from above and from the side (skipped poses
    crossed out)."""
    cpl = np.array([p["cross_coupling_max_pct"] for p in ok])
    pos = np.array([p["position_m"] for p in ok])
    fig, axs = plt.subplots(1, 2, figsize=(11.5, 4.8))
    rho = np.hypot(pos[:, 0], pos[:, 1])
    for ax, (xs, ys, xl, yl) in zip(axs, ((pos[:, 0], pos[:, 1], "x [m]", "y [m]"),
                                          (rho, pos[:, 2], "distance from the base axis [m]", "z [m]")),
                                    strict=True):
        sc = None
        for reg, mk in _MARKS.items():
            sel = np.array([p["region"] == reg for p in ok])
            if sel.any():
                sc = ax.scatter(xs[sel], ys[sel], c=cpl[sel], cmap="viridis", marker=mk, s=60,
                                vmin=0, vmax=max(float(cpl.max()), 1.0), edgecolors="k", label=reg)
        if bad:
            b = np.array([p["position_m"] for p in bad])
            bx = b[:, 0] if xl.startswith("x") else np.hypot(b[:, 0], b[:, 1])
            by = b[:, 1] if xl.startswith("x") else b[:, 2]
            ax.scatter(bx, by, marker="x", c="r", s=40, label="skipped (unreachable/singular)")
        ax.set_xlabel(xl)
        ax.set_ylabel(yl)
        ax.grid(alpha=0.3)
        ax.set_aspect("equal", adjustable="datalim")
    axs[0].legend(fontsize=7, loc="best")
    if sc is not None:
        fig.colorbar(sc, ax=axs, label="max cross-coupling, peak [% of on-axis]")
    fig.suptitle("workspace map: coupling over the tool positions (tool down; wrist series tilted)")
    return fig


def _sigma_min_figure(plt: Any, ok: list[dict[str, Any]]) -> Any:
    """The coupling against sigma_min of the position Jacobian, by region."""
    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    for reg, mk in _MARKS.items():
        grp = [p for p in ok if p["region"] == reg]
        if grp:
            ax.scatter([p["sigma_min"] for p in grp], [p["cross_coupling_max_pct"] for p in grp],
                       marker=mk, label=reg)
    ax.axhline(CRITERIA["coupling_pct"], color="k", ls="--", lw=0.8, label="verdict threshold")
    ax.set_xscale("log")
    ax.set_xlabel("sigma_min of the position Jacobian, orientation held [m/rad]")
    ax.set_ylabel("max cross-coupling, peak [%]")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    return fig


def _residual_feed_figure(plt: Any, speeds: list[dict[str, Any]]) -> Any:
    """Each axis' max d'W^-1 d against the feed rate, a line per (pose, path)."""
    fig, axs = plt.subplots(1, 3, figsize=(13.0, 4.2), sharey=True)
    for j, n in enumerate(AXES):
        ax = axs[j]
        for key in dict.fromkeys((s["pose"], s["path"]) for s in speeds):
            rows = [s for s in speeds if (s["pose"], s["path"]) == key and s["residual_max"]]
            if rows:
                ax.plot([s["feed_mm_s"] for s in rows], [s["residual_max"][n] for s in rows], "o-",
                        label=f"{key[0]} {key[1]}", ms=3)
        ax.axhline(1.0, color="k", ls="--", lw=0.8)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_title(f"axis {n}")
        ax.set_xlabel("feed rate [mm/s]")
        ax.grid(alpha=0.3, which="both")
    axs[0].set_ylabel("max d' W^-1 d (W identified at rest)")
    axs[0].legend(fontsize=7)
    return fig


def _jo_figure(plt: Any, pairs: list[dict[str, Any]]) -> Any:
    """J_o of the three decoupled loops against the coupled design's, paired by seed; the
    path cases coloured by feed rate."""
    fig, ax = plt.subplots(figsize=(6.2, 5.2))
    xd = np.array([c["coupled"]["J_o"] for c in pairs])
    yd = np.array([c["decoupled"]["J_o"] for c in pairs])
    hold = np.array([c.get("path") is None for c in pairs])
    if hold.any():
        ax.scatter(xd[hold], yd[hold], marker="o", c="0.5", label="holding the pose")
    feeds = sorted({float(c["feed_mm_s"]) for c in pairs if c.get("path") is not None})
    cmap = plt.get_cmap("plasma")
    for path, mk in (("line", "^"), ("circle", "s")):
        for i, f in enumerate(feeds):
            sel = np.array([c.get("path") == path and c.get("feed_mm_s") == f for c in pairs])
            if sel.any():
                ax.scatter(xd[sel], yd[sel], marker=mk, color=cmap(0.85 * i / max(len(feeds) - 1, 1)),
                           edgecolors="k", label=f"{path} {f:g} mm/s")
    lo, hi = float(min(xd.min(), yd.min())), float(max(xd.max(), yd.max()))
    ax.plot([lo, hi], [lo, hi], "k--", lw=0.8, label="equal")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("coupled design J_o")
    ax.set_ylabel("three decoupled loops J_o")
    ax.set_title("paired by seed", fontsize=9)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)
    if feeds:
        _feed_colourbar(fig, ax, cmap, feeds)
    return fig


def _feed_colourbar(fig: Any, ax: Any, cmap: Any, feeds: list[float]) -> None:
    """The colours by feed rate, one step of the bar per feed."""
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import BoundaryNorm, ListedColormap

    steps = ListedColormap([cmap(0.85 * i / max(len(feeds) - 1, 1)) for i in range(len(feeds))])
    bar = fig.colorbar(ScalarMappable(BoundaryNorm(np.arange(len(feeds) + 1) - 0.5, len(feeds)),
                                      steps), ax=ax, ticks=range(len(feeds)))
    bar.set_ticklabels([f"{f:g}" for f in feeds])
    bar.set_label("feed rate [mm/s]")


def _fmt(v: Any, spec: str = ".3g") -> str:
    if v is None:
        return "n/a"
    if isinstance(v, str):
        return v
    return format(v, spec)


def _markdown(doc: dict[str, Any], figs: list[str]) -> str:
    """report.md of the map (the atlas' sections go in before its figures)."""
    L = ["# Does the decoupled-axis assumption hold? (joint-servo robots)", ""]
    meta = doc["meta"]
    L += [f"Command: `{meta.get('command', '')}`; {meta.get('tasks', 0)} tasks, map wall time "
          f"{_fmt(meta.get('wall_s'))} s (this call), {meta.get('executed', 0)} run now and "
          f"{meta.get('skipped_stored', 0)} taken from the store; "
          f"{_fmt(meta.get('wall_s_all_invocations'))} s over the {len(meta.get('invocations', []))} "
          "calls recorded in map.json.", ""]
    st = meta.get("settings", {})
    if st:
        L += _setup_lines(st)
    L += _region_lines(doc)
    if doc["verdict"]["speed"]:
        L += _speed_lines(doc)
    if doc["verdict"].get("closed_loop_on_paths"):
        L += _paths_lines(doc)
    if doc["verdict"]["payload"]:
        L += _payload_lines(doc)
    if doc["closed_loop"]:
        L += _closed_loop_lines(doc)
    if doc.get("closed_loop_skipped"):
        L += ["Closed-loop path cases not run: " + "; ".join(
            f"{c['pose']} {c['path']} {c['feed_mm_s']:g} mm/s ({c['reason']})"
            for c in doc["closed_loop_skipped"]), ""]
    L += ["## Figures", ""] + [f"![{f}]({f})" for f in figs] + [""]
    skipped = [p for p in doc["poses"] if p.get("status") != "ok"]
    if skipped:
        L += ["## Skipped poses", ""]
        L += [f"- {p['name']}: {p.get('reason', p.get('status'))}" for p in skipped]
    return "\n".join(L) + "\n"


def _setup_lines(st: dict[str, Any]) -> list[str]:
    """The experiment's setup, from the map's settings."""
    ex = st["experiment"]
    steps = ", command steps on each axis and on all three with every relative sign" \
        if ex["step_experiments"] else ""
    return [f"Setup: per pose the experiment of `robq-sim identify` (phase seed "
            f"{st['identification_seed']}): multisines of {ex['amplitude_mm']:g} mm over "
            f"{ex['band_hz']} Hz, period {ex['n_period']} x {st['dt']:g} s, {ex['periods']} periods, "
            f"on each axis alone and on all three ({ex['joint_experiments']} phase draws){steps}; "
            f"(a, b) fitted on each axis' own record, W = {ex['margin']:g} x the minimum-volume "
            "ellipsoid of the axis' one-step residuals over every fit experiment, validated on a "
            "held-out multisine on all three axes; speed paths with the per-axis model's feed-forward "
            f"(line {st['line_mm']:g} mm along (1, 1, 0), circle of radius {st['circle_radius_mm']:g} mm); "
            f"closed loops of at least {st['closed_loop_steps']} steps holding the pose or following a "
            f"path (the run's feed-forward; to its end and {st['closed_loop_settle_steps']} steps "
            f"beyond), x(0) per axis in E({st['xhat0']}, diag({st['P0']})) (mm, mm/s), "
            f"Q = {st['Q']:g} I, R = {st['R']:g}, the coupled loop's prior 3 x the block diagonal "
            "(it contains every per-axis start).", ""]


def _region_lines(doc: dict[str, Any]) -> list[str]:
    """The verdict per region (time-domain peak ratio), its criteria and the inverse-dynamics
    statement."""
    L = ["## Verdict per region by the time-domain peak ratio (the first slice; the atlas' verdict, "
         "by the low-band coupling spectrum and the closed-loop comparison, follows below)", "",
         "| region | verdict | poses | max coupling % (median) | sigma_min [m/rad] | paper W covers | "
         "closed-loop cases | decoupled containment | J_o decoupled / coupled | why |",
         "|---|---|---|---|---|---|---|---|---|---|"]
    for reg, v in doc["verdict"]["regions"].items():
        if v["verdict"] == "not measured":
            L.append(f"| {reg} | not measured | 0 | | | | | | | skipped: {', '.join(v['skipped'])} |")
            continue
        c = v["cross_coupling_max_pct"]
        L.append(f"| {reg} | **{v['verdict']}** | {v['poses']} | {_fmt(c['max'])} ({_fmt(c['median'])}) | "
                 f"{_fmt(v['sigma_min_range'][0])}-{_fmt(v['sigma_min_range'][1])} | "
                 f"{100 * v['paper_W_covers_fraction']:.0f}% | {v['closed_loop_cases']} | "
                 f"{_fmt(v['decoupled_containment_min'])} | {_fmt(v['J_o_ratio_median'])} | "
                 f"{'; '.join(v['reasons']) or '-'} |")
    L += ["", f"Criteria: {json.dumps(doc['verdict']['criteria'])} (see robq_sim/decoupling/map_report.py).",
          "", doc["verdict"]["inverse_dynamics"], ""]
    return L


def _speed_lines(doc: dict[str, Any]) -> list[str]:
    """The feed rate at which each axis' max d'W^-1 d passes 1."""
    L = ["## Speed: feed rate (mm/s) at which max d'W^-1 d passes 1", "",
         "| pose | path | X | Y | Z |", "|---|---|---|---|---|"]
    for s in doc["verdict"]["speed"]:
        L.append(f"| {s['pose']} | {s['path']} | " + " | ".join(_fmt(s[n], ".3g") for n in AXES) + " |")
    L.append("")
    return L


def _paths_lines(doc: dict[str, Any]) -> list[str]:
    """The closed loops on paths, per path and feed."""
    L = ["## Closed loop on paths (model and W identified along the path, out-of-sample seeds)", "",
         "| path | feed mm/s | cases | poses | containment min dec / coupled | "
         "runs stopped dec / coupled | J_o dec / coupled (median) |", "|---|---|---|---|---|---|---|"]
    for r in doc["verdict"]["closed_loop_on_paths"]:
        L.append(f"| {r['path']} | {r['feed_mm_s']:g} | {r['cases']} | {', '.join(r['poses'])} | "
                 f"{_fmt(r['decoupled_containment_min'])} / {_fmt(r['coupled_containment_min'])} | "
                 f"{r['decoupled_errors']} / {r['coupled_errors']} | {_fmt(r['J_o_ratio_median'])} |")
    L += ["", "A stopped run ended when its filter found a measurement inconsistent with the bounds "
          "(the identified W missed a disturbance); its containment is over the steps it ran.", ""]
    return L


def _payload_lines(doc: dict[str, Any]) -> list[str]:
    """The change of (a, b) and of the coupling with the payload."""
    L = ["## Payload (5 kg cylinder, see decoupling.json payloads)", "",
         "| pose | a change % X/Y/Z | b change % X/Y/Z | max coupling % 0 kg -> 5 kg |",
         "|---|---|---|---|"]
    for p in doc["verdict"]["payload"]:
        L.append(f"| {p['pose']} | " + "/".join(_fmt(p["a_change_pct"][n], ".2g") for n in AXES) + " | "
                 + "/".join(_fmt(p["b_change_pct"][n], ".2g") for n in AXES)
                 + f" | {_fmt(p['coupling_max_pct_0kg'])} -> {_fmt(p['coupling_max_pct_5kg'])} |")
    L.append("")
    return L


def _closed_loop_lines(doc: dict[str, Any]) -> list[str]:
    """Each out-of-sample closed-loop case, decoupled against coupled."""
    L = ["## Closed loop out of sample, decoupled vs coupled (paired by seed)", "",
         "| pose | task | seed | J_o dec | J_o coupled | containment dec / coupled | "
         "tracking RMS mm dec / coupled | solve ms dec / coupled |", "|---|---|---|---|---|---|---|---|"]
    for c in doc["closed_loop"]:
        d, cc = c["decoupled"], c["coupled"]
        task = "hold" if c.get("path") is None else f"{c['path']} {c['feed_mm_s']:g} mm/s"
        L.append(f"| {c['pose']} | {task} | {c['seed']} | {_fmt(d.get('J_o'))} | {_fmt(cc.get('J_o'))} | "
                 f"{_fmt(d.get('containment_rate'))} / {_fmt(cc.get('containment_rate'))} | "
                 f"{_fmt(d.get('tracking_rms_mm'))} / {_fmt(cc.get('tracking_rms_mm'))} | "
                 f"{_fmt(d.get('median_solve_ms'))} / {_fmt(cc.get('median_solve_ms'))} |")
    L.append("")
    return L


def write_map_outputs(doc: dict[str, Any], out_dir: Path) -> dict[str, Any]:
    """Write ``decoupling.json``, the figures and ``report.md``; returns the JSON object."""
    from robq_sim.decoupling.atlas_report import atlas_figures, atlas_markdown

    figs = _figures(doc, out_dir) + atlas_figures(doc, out_dir)
    doc["meta"]["figures"] = figs
    doc = jsonable(doc)
    write_text((out_dir / "decoupling.json"), json.dumps(doc, indent=1, allow_nan=False))
    md = _markdown(doc, figs)
    head, sep, tail = md.partition("## Figures\n")
    write_text((out_dir / "report.md"), head + "\n".join(atlas_markdown(doc, figs)) + "\n" + sep + tail)
    return doc
