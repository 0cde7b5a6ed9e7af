"""The atlas' statistics and verdicts: controllers side by side with bootstrap CIs, transfer,
the verdict per (robot, servo, region) with its criteria, and the verdicts' sensitivity.

Paired bootstrap (:func:`paired_ci`): every controller of a closed-loop case runs on the
same seeds (the same x(0), tracker noise: :class:`robq_sim.environment.Environment`), so a
resample draws seeds with replacement and recomputes every controller's mean and every ratio
of means against ``robust-decoupled`` on the same draw; the 95% CI is the 2.5 / 97.5
percentiles over ``reps`` resamples (percentile bootstrap, seed ``BOOT_SEED``).

Verdict (:data:`ATLAS_CRITERIA`), per slice and region: the decoupled-axis assumption
**holds** in the region when

1. ``coupling_low_band_pct``: at every pose, every off-axis response at f <= 2 Hz (the
   low-speed band the paper's claim is about) is below this % of the on-axis one
   (the coupling spectrum's relative gain);
2. ``W_validation_max``: every axis' identified W covers its held-out residuals;
3. ``containment_rate``: the robust decoupled loops keep every true state in their sets
   (every seed of the region's closed-loop cases);
4. ``cost_ratio``: ignoring coupling costs at most this factor: J_o under the task weights
   of robust-decoupled over robust-coupled, the upper end of its 95% CI;
5. ``accuracy_ratio``: the same for the RMS tool error after settling (um).

3-5 apply where the region has closed-loop cases (else they are "not measured", listed).
:func:`sensitivity` re-decides each region with one threshold at a time scaled by
:data:`SENSITIVITY_FACTORS`, and gives the threshold at which the verdict flips (the
region's own statistic: a threshold above it passes).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

__all__ = [
    "ATLAS_CRITERIA",
    "BOOT_SEED",
    "METRICS",
    "RATE_CRITERIA",
    "SENSITIVITY_FACTORS",
    "atlas_entries",
    "controllers_table",
    "paired_ci",
    "sensitivity",
    "transfer_table",
]

#: The verdict's thresholds (module docstring): choices of this atlas, stated in the JSON.
ATLAS_CRITERIA = {"coupling_low_band_pct": 10.0, "W_validation_max": 1.0, "containment_rate": 1.0,
                  "cost_ratio": 1.25, "accuracy_ratio": 1.25}
#: Threshold scalings of the sensitivity table.
SENSITIVITY_FACTORS = (0.5, 0.8, 1.0, 1.25, 2.0)
#: Criteria that are rates (at most 1): a scaled threshold is capped at 1, since a rate
#: above 1 cannot be reached and would fail every region for no reason of its own.
RATE_CRITERIA = frozenset({"containment_rate"})
#: The bootstrap's random stream (a fixed seed: the CIs are reproducible).
BOOT_SEED = 20
#: The per-run metrics compared across controllers.
METRICS = ("J_o_task", "J_o_paper", "rms_um", "max_um", "containment_rate")
AXES = ("X", "Y", "Z")
REFERENCE = "robust-decoupled"


def paired_ci(values: Mapping[str, Sequence[float]], reference: str = REFERENCE, reps: int = 2000,
              seed: int = BOOT_SEED) -> dict[str, Any]:
    """Means and ratios to ``reference`` with paired bootstrap 95% CIs (module docstring).

    Parameters
    ----------
    values : mapping of str to sequence of float
        Name -> the per-seed values, all of one length, seed-aligned. A seed with a NaN
        anywhere (a failed run) is dropped from every name.
    reference : str, optional
        The name the ratios divide by (default ``"robust-decoupled"``; absent: no ratios).
    reps : int, optional
        Bootstrap resamples (default 2000).
    seed : int, optional
        The resampling's seed (default :data:`BOOT_SEED`).

    Returns
    -------
    dict
        Name -> {"mean", "ci95", "ratio", "ratio_ci95", "n"}.
    """
    names = list(values)
    M = np.array([np.asarray(values[n], dtype=float) for n in names])  # (C, S)
    ok = np.all(np.isfinite(M), axis=0)
    M = M[:, ok]
    out: dict[str, Any] = {}
    S = M.shape[1]
    if S == 0:
        return {n: {"mean": None, "ci95": None, "ratio": None, "ratio_ci95": None, "n": 0} for n in names}
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, S, (reps, S))
    boot = M[:, idx].mean(axis=2)  # (C, reps)
    mean = M.mean(axis=1)
    r = names.index(reference) if reference in names else None
    for i, n in enumerate(names):
        e: dict[str, Any] = {"mean": float(mean[i]), "n": int(S),
                             "ci95": np.percentile(boot[i], [2.5, 97.5]).tolist()}
        if r is not None and mean[r] != 0:
            with np.errstate(divide="ignore", invalid="ignore"):
                rb = boot[i] / boot[r]
            e["ratio"] = float(mean[i] / mean[r])
            fin = np.isfinite(rb)
            e["ratio_ci95"] = np.percentile(rb[fin], [2.5, 97.5]).tolist() if fin.any() else None
        else:
            e["ratio"], e["ratio_ci95"] = None, None
        out[n] = e
    return out


def controllers_table(runs: Mapping[str, Sequence[Mapping[str, Any]]]) -> dict[str, Any]:
    """One closed-loop case's ``controllers`` entry from its runs (controller -> the runs,
    seed-aligned): per controller ``J_o`` (task and paper weights), ``rms_um``, ``max_um``,
    ``containment`` (mean rate; ``min``), the steady ``offset_um`` per axis (mean over
    seeds), and ``ci95`` per metric with the paired ratio to robust-decoupled."""
    per_metric = {m: {c: [_num(r.get(m)) for r in rs] for c, rs in runs.items()} for m in METRICS}
    stats = {m: paired_ci(v) for m, v in per_metric.items()}
    out: dict[str, Any] = {}
    for c, rs in runs.items():
        cont = [_num(r.get("containment_rate")) for r in rs]
        off = np.array([r.get("offset_um") or [math.nan] * 3 for r in rs], dtype=float)
        out[c] = {
            "J_o": {"task": stats["J_o_task"][c]["mean"], "paper": stats["J_o_paper"][c]["mean"]},
            "rms_um": stats["rms_um"][c]["mean"], "max_um": stats["max_um"][c]["mean"],
            "containment": stats["containment_rate"][c]["mean"],
            "containment_min": float(np.nanmin(cont)) if np.isfinite(cont).any() else None,
            "offset_um_mean": np.nanmean(off, axis=0).tolist() if np.isfinite(off).any() else None,
            "abs_offset_um_mean": (np.nanmean(np.abs(off), axis=0).tolist()
                                   if np.isfinite(off).any() else None),
            "effort_share_paper": _mean([_num(r.get("effort_share_paper")) for r in rs]),
            "seeds": len(rs), "errors": sum(r.get("status", "ok") != "ok" for r in rs),
            "ci95": {m: {k: stats[m][c][k] for k in ("ci95", "ratio", "ratio_ci95")} for m in METRICS},
        }
        x0 = np.array([r.get("x0_um") or [math.nan] * 3 for r in rs], dtype=float)
        fin = np.all(np.isfinite(off) & np.isfinite(x0), axis=1)
        if fin.sum() >= 3:
            # the steady offset regressed on the start x(0) through the origin, per axis:
            # slope 1 = the start is kept, 0 = it is removed
            o, x = off[fin], x0[fin]
            out[c]["offset_vs_x0_slope"] = (np.sum(o * x, axis=0) / np.sum(x * x, axis=0)).tolist()
        g = np.array([r.get("u_over_xhat") or [math.nan] * 3 for r in rs], dtype=float)
        if np.isfinite(g).any():
            out[c]["u_over_xhat_median"] = np.nanmedian(g, axis=0).tolist()
        gains = next((r["pd_gains"] for r in rs if r.get("pd_gains")), None)
        if gains is not None:
            out[c]["pd_gains"] = gains
    return out


def _num(v: Any) -> float:
    return float(v) if isinstance(v, int | float) and not isinstance(v, bool) else math.nan


def _mean(v: Sequence[float]) -> float | None:
    a = np.asarray(v, dtype=float)
    return float(np.nanmean(a)) if np.isfinite(a).any() else None


def transfer_table(cases: Sequence[tuple[str, str, str, str, str]],
                   runs: Mapping[str, Mapping[str, Sequence[Mapping[str, Any]]]]) -> list[dict[str, Any]]:
    """Per transfer case (label, source pose, source payload, target pose, target payload):
    the robust decoupled loop at the target with the target's own model and W and with the
    source's, paired by seed: containment (mean, min), J_o (task) and rms_um with paired CIs
    and the ratio other / own."""
    out = []
    for label, src, src_pl, dst, dst_pl in cases:
        r = runs.get(label, {})
        own, other = list(r.get("own", [])), list(r.get("other", []))
        e: dict[str, Any] = {"case": label, "identified_at": {"pose": src, "payload": src_pl},
                             "run_at": {"pose": dst, "payload": dst_pl}, "seeds": len(own)}
        if not own or len(own) != len(other):
            e["status"] = "incomplete"
            out.append(e)
            continue
        e["status"] = "ok"
        for m in ("containment_rate", "J_o_task", "rms_um"):
            st = paired_ci({"own": [_num(x.get(m)) for x in own], "other": [_num(x.get(m)) for x in other]},
                           reference="own")
            e[m] = {"own": st["own"]["mean"], "other": st["other"]["mean"],
                    "other_over_own": st["other"]["ratio"], "ci95_other_over_own": st["other"]["ratio_ci95"]}
        e["containment_min_other"] = min((_num(x.get("containment_rate")) for x in other), default=None)
        e["runs_stopped_other"] = sum(x.get("status", "ok") != "ok" for x in other)
        out.append(e)
    return out


# ----------------------------------------------------------------------------- verdicts


def _region_stats(poses: Sequence[Mapping[str, Any]], cases: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """The statistic each criterion compares (None: not measured)."""
    low = []
    for p in poses:
        sp = p.get("coupling_spectrum") or {}
        if sp.get("freq_hz"):
            f = np.asarray(sp["freq_hz"])
            mx = np.asarray(sp["max_relative_pct"])
            low.append(float(np.max(mx[f <= 2.0])))
    wv = [max(p["axes"][n]["W_validation_max"] or math.inf for n in AXES) for p in poses]
    cont: list[float | None] = []
    cost: list[float] = []
    acc: list[float] = []
    for c in cases:
        ct = c.get("controllers") or {}
        if REFERENCE in ct and "robust-coupled" in ct:
            cont.append(ct[REFERENCE]["containment_min"])
            ci = ct["robust-coupled"]["ci95"]
            # decoupled over coupled = 1 / (coupled over decoupled): the CI's ends swap
            for m, dst in (("J_o_task", cost), ("rms_um", acc)):
                rc = ci[m]["ratio_ci95"]
                dst.append(1.0 / rc[0] if rc and rc[0] > 0 else math.inf)
    return {"coupling_low_band_pct": max(low) if low else None,
            "W_validation_max": max(wv) if wv else None,
            "containment_rate": min((x for x in cont if x is not None), default=None),
            "cost_ratio": max(cost) if cost else None,
            "accuracy_ratio": max(acc) if acc else None}


def _decide(stats: Mapping[str, float | None], crit: Mapping[str, float]) -> tuple[str, list[str], list[str]]:
    reasons, unmeasured = [], []
    for k, thr in crit.items():
        v = stats.get(k)
        if v is None:
            unmeasured.append(k)
            continue
        if k == "containment_rate":
            fails = v < thr
        else:
            fails = v >= thr if k == "coupling_low_band_pct" else v > thr
        if fails:
            reasons.append(f"{k} = {v:.4g} (threshold {thr:g})")
    return ("holds" if not reasons else "does not hold"), reasons, unmeasured


def atlas_entries(label: str, doc: Mapping[str, Any], crit: Mapping[str, float] = ATLAS_CRITERIA
                  ) -> list[dict[str, Any]]:
    """The atlas rows of one slice (its assembled document): robot, servo, region, verdict,
    reasons, the statistics, the criteria not measured there."""
    robot, servo = label.split("/", 1)
    out: list[dict[str, Any]] = []
    for reg in ("grid", "shoulder", "elbow", "wrist"):
        poses = [p for p in doc["poses"] if p["region"] == reg and p.get("status") == "ok"]
        skipped = [p["name"] for p in doc["poses"] if p["region"] == reg and p.get("status") != "ok"]
        cases = [c for c in doc.get("closed_loop_cases", []) if c.get("region") == reg]
        if not poses:
            out.append({"robot": robot, "servo": servo, "region": reg, "verdict": "not measured",
                        "reasons": [f"no pose measured (skipped: {', '.join(skipped) or 'none planned'})"]})
            continue
        st = _region_stats(poses, cases)
        verdict, reasons, unmeasured = _decide(st, crit)
        out.append({"robot": robot, "servo": servo, "region": reg, "verdict": verdict, "reasons": reasons,
                    "statistics": st, "not_measured": unmeasured, "poses": len(poses), "skipped": skipped,
                    "closed_loop_cases": len(cases)})
    return out


def sensitivity(atlas: Sequence[Mapping[str, Any]], crit: Mapping[str, float] = ATLAS_CRITERIA
                ) -> list[dict[str, Any]]:
    """Per atlas row and criterion, with that threshold scaled by each of
    :data:`SENSITIVITY_FACTORS` (the others at their values): ``criterion_by_factor`` (that
    criterion alone: pass / fail / not measured), ``verdict_by_factor`` (the region's
    verdict), ``threshold_by_factor`` (the scaled thresholds; a rate's, :data:`RATE_CRITERIA`,
    capped at 1) and ``flips_at`` (the region's statistic: the threshold where that
    criterion's pass turns to a fail)."""
    out = []
    for row in atlas:
        if "statistics" not in row:
            continue
        st = row["statistics"]
        for k, thr in crit.items():
            own, region, scaled = {}, {}, {}
            for f in SENSITIVITY_FACTORS:
                t = min(thr * f, 1.0) if k in RATE_CRITERIA else thr * f
                c2 = dict(crit)
                c2[k] = t
                scaled[f"{f:g}"] = t
                region[f"{f:g}"] = _decide(st, c2)[0]
                own[f"{f:g}"] = ("not measured" if st.get(k) is None
                                 else "pass" if not _decide({k: st[k]}, {k: t})[1] else "fail")
            out.append({"robot": row["robot"], "servo": row["servo"], "region": row["region"], "criterion": k,
                        "threshold": thr, "statistic": st.get(k), "criterion_by_factor": own,
                        "verdict_by_factor": region, "threshold_by_factor": scaled,
                        "flips_at": st.get(k)})
    return out
