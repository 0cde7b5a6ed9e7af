"""``robq-sim validate-decoupling --inner-loop joint-servo``: the decoupling map of the
joint-servo robot over its workspace, feed rates and payloads, with the coupled design
beside the decoupled one (:mod:`~robq_sim.decoupling.workspace`,
:mod:`~robq_sim.decoupling.servo_map`, :mod:`~robq_sim.decoupling.map_driver`,
:mod:`~robq_sim.decoupling.map_report`)."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any

from robq_sim.errors import ConfigError

__all__ = ["ATLAS_SEEDS", "atlas_plans", "estimate", "map_plan", "validate_decoupling_servo"]

#: Poses of the speed, payload and closed-loop experiments (a spread over the regions).
_SPEED_POSES = ("home", "grid-r0.65-p0-z0.30", "shoulder-x0.050")
_PAYLOAD_POSES = ("home", "grid-r0.35-p0-z0.30", "grid-r0.65-p0-z0.30", "grid-r0.50-p60-z0.05",
                  "shoulder-x0.050", "elbow-x0.74")
_CLOSED_POSES = ("home", "grid-r0.35-p0-z0.30", "grid-r0.65-p0-z0.30", "grid-r0.50-p60-z0.05",
                 "grid-r0.50-p-60-z0.55", "grid-r0.20-p120-z0.30", "grid-r0.80-p-60-z0.30",
                 "shoulder-x0.050", "shoulder-x0.030", "elbow-x0.78", "wrist-q5-0.35", "wrist-q5-0.20")
#: Closed-loop path cases (pose, path, feed mm/s): every feed on both paths at the home
#: pose, and a few at poses of other regions (paths they can follow from there).
_CLOSED_PATHS = (
    *(("home", p, f) for p in ("line", "circle") for f in (50.0, 200.0, 500.0)),
    ("grid-r0.65-p0-z0.30", "line", 200.0), ("grid-r0.65-p0-z0.30", "circle", 500.0),
    ("grid-r0.35-p0-z0.30", "line", 500.0), ("shoulder-x0.050", "line", 200.0))
#: Closed-loop seeds (the tracker's noise): the identification draws no noise (its only
#: random numbers are the multisine phases, from MapSettings.identification_seed), so no
#: closed-loop run reuses anything the identification saw.
_SEEDS = (1001, 1002)


def map_plan(quick: bool = False) -> Any:
    """The default map (full: 77 poses, 6 with a 5 kg payload, 2 paths x 8 feeds at 3 poses,
    closed loops holding 12 poses and on 10 path cases, x 2 seeds x 2 designs) or the quick
    one (8 poses, 1 payload pose, 2 paths x 3 feeds at 1 pose, closed loops holding 3 poses
    and on 2 path cases, x 1 seed x 2 designs)."""
    from robq_sim.decoupling.map_driver import MapPlan
    from robq_sim.decoupling.servo_map import MapSettings
    from robq_sim.decoupling.workspace import workspace_poses

    if quick:
        return MapPlan(tuple(workspace_poses(True)), ("home",), ("home",), ("line", "circle"),
                       ("home", "grid-r0.35-p60-z0.30", "shoulder-x0.030"), (1001,), MapSettings.quick(),
                       (("home", "line", 200.0), ("home", "circle", 500.0)))
    return MapPlan(tuple(workspace_poses(False)), _PAYLOAD_POSES, _SPEED_POSES, ("line", "circle"),
                   _CLOSED_POSES, _SEEDS, MapSettings(), _CLOSED_PATHS)


#: Closed-loop seeds of the atlas' controller comparison (20 paired seeds per case).
ATLAS_SEEDS = tuple(range(1001, 1021))
#: Seeds of the atlas' transfer cases (full, quick).
TRANSFER_SEEDS = (tuple(range(1001, 1011)), tuple(range(1001, 1006)))
#: Measured cost of one task: CPU seconds (``time.process_time`` in the task, one core of
#: this machine, rounded up from a quick UR5 joint-PD atlas: pose 5.5 s including a
#: worker's first imports, 2.4 s warm; sweep 1.1; closed-loop runs 0.23 on average over the
#: controllers; transfer 0.21). On idle cores a task's wall
#: time is its CPU time; on a shared machine it is longer (each task records both).
TASK_COST_S = {"pose": 5.0, "sweep": 1.1, "speed": 0.2, "closed": 0.3, "transfer": 0.2, "pathid": 6.0}
#: Start-up of a LocalCluster and the workers' first imports (s, wall).
STARTUP_S = 15.0


def atlas_plans(robots: tuple[str, ...], servos: tuple[str, ...], quick: bool = False) -> list[Any]:
    """The atlas: one plan per (robot, servo) slice, every slice the same experiments at its
    own poses (:func:`robq_sim.decoupling.workspace.atlas_poses`): per pose the identification
    and the coupling spectrum; at home the amplitude sweep, a 5 kg payload, a line and a
    circle at the feed rates; at home and shoulder-1 (quick: home) the controllers side by
    side on :data:`ATLAS_SEEDS` (the
    six of the comparison and the robust law with task design weights; the integrator
    option, ``robust-decoupled+i``, runs when a plan asks for it);
    transfer of the model and W from home to elbow-1 (quick: elbow-2) and from 0 kg to 5 kg
    at home on the transfer seeds."""
    from robq_sim.decoupling.map_driver import MapPlan
    from robq_sim.decoupling.servo_map import BASE_CONTROLLERS, MapSettings
    from robq_sim.decoupling.workspace import ArmSpec, atlas_poses

    plans = []
    for robot in robots:
        for servo in servos:
            arm = ArmSpec(robot, servo)
            poses = tuple(atlas_poses(arm, quick))
            far = "elbow-2" if quick else "elbow-1"
            plans.append(MapPlan(
                poses, ("home",), ("home",), ("line",) if quick else ("line", "circle"),
                ("home",) if quick else ("home", "shoulder-1"),
                ATLAS_SEEDS, MapSettings.atlas(quick), (), arm,
                (*BASE_CONTROLLERS, "robust-decoupled-taskQ"), ("home",),
                (("pose: home -> " + far, "home", "0kg", far, "0kg"),
                 ("payload: 0 kg -> 5 kg at home", "home", "0kg", "home", "5kg")),
                TRANSFER_SEEDS[1 if quick else 0]))
    return plans


def estimate(plans: list[Any], workers: int) -> dict[str, Any]:
    """The atlas' task counts and its wall-time estimate on ``workers`` idle cores (from
    :data:`TASK_COST_S`; every pose assumed reachable: an upper bound on the pose work)."""
    n = {k: 0 for k in TASK_COST_S}
    for pl in plans:
        n["pose"] += len(pl.poses) + len(pl.payload_poses)
        n["sweep"] += len(pl.sweep_poses)
        n["speed"] += len(pl.speed_poses) * len(pl.paths) * len(pl.settings.feeds_mm_s)
        n["closed"] += len(pl.closed_poses) * len(pl.seeds) * len(pl.controllers)
        n["transfer"] += 2 * len(pl.transfer) * len(pl.transfer_seeds)
        n["pathid"] += len(pl.closed_paths)
    core_s = sum(TASK_COST_S[k] * v for k, v in n.items())
    return {"tasks": n, "core_s": core_s, "workers": workers, "wall_s": STARTUP_S + core_s / workers}


def _names(given: tuple[str, ...] | list[str] | None, known: tuple[str, ...], what: str) -> tuple[str, ...]:
    if given is None:
        return known
    out = tuple(given)
    bad = [g for g in out if g not in known]
    if not out or bad:
        raise ConfigError(f"--{what}: expected some of {list(known)}, found {bad or list(out)}")
    return out


def validate_decoupling_servo(out_dir: Path, *, quick: bool = False, scheduler: str | None = None,
                              workers: int | None = None, progress: bool | None = None,
                              robots: tuple[str, ...] | list[str] | None = None,
                              servos: tuple[str, ...] | list[str] | None = None) -> dict[str, Any]:
    """Run (or resume) the atlas into ``out_dir`` and write ``decoupling.json``, ``report.md``
    and the figures there; ``map.json`` keeps one entry per call (tasks executed and taken
    from the store, wall time). ``robots`` and ``servos`` select the slices (default: every
    registered one). The top-level keys of today's map (X, Y, Z, poses, speeds, payloads,
    closed_loop, verdict) are the first slice's; ``slices`` holds every slice's, ``atlas``
    and ``sensitivity`` the verdicts. Returns the JSON object."""
    from robq_sim.decoupling.atlas import ATLAS_CRITERIA, atlas_entries, sensitivity
    from robq_sim.decoupling.map_driver import run_map, slice_results
    from robq_sim.decoupling.map_report import assemble, write_map_outputs
    from robq_sim.decoupling.workspace import registered_robots, registered_servos

    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise ConfigError(f"--out: expected a directory, found a file {out_dir}")
    rb = _names(robots, registered_robots(), "robots")
    sv = _names(servos, registered_servos(), "servo")
    if quick and robots is None:
        rb = ("ur5",) if "ur5" in rb else rb[:1]
    plans = atlas_plans(rb, sv, quick)
    est = estimate(plans, workers or 2)
    print(f"atlas: {len(plans)} slice(s) ({', '.join(p.slice for p in plans)}), "
          f"{sum(est['tasks'].values())} tasks, about {est['core_s'] / 60:.1f} core-min: "
          f"~{est['wall_s'] / 60:.1f} min on {est['workers']} idle cores (less if stored tasks resume)",
          file=sys.stderr)
    bar = None
    if progress if progress is not None else sys.stderr.isatty():
        from tqdm import tqdm

        bar = tqdm(desc="decoupling atlas", unit="task")
    t0 = time.perf_counter()
    start = time.time()
    try:
        res = run_map(plans, out_dir, scheduler=scheduler, workers=workers,
                      on_result=(lambda row: bar.update(1)) if bar is not None else None)
    finally:
        if bar is not None:
            bar.close()
    cost, cpu = _task_costs(res.results)
    meta = {
        "command": _command(quick, robots is not None, servos is not None, rb, sv), "quick": quick,
        "settings": plans[0].settings.describe(),
        "scheduler": scheduler or "LocalCluster",
        "robots": list(rb), "servos": list(sv), "estimate": est,
        "tasks": len(res.results), "executed": res.executed, "skipped_stored": res.skipped,
        "wall_s": time.perf_counter() - t0,
        "task_cost_s": {k: {"n": len(v), "mean": sum(v) / len(v), "total": sum(v)} for k, v in cost.items()},
        "task_cpu_s": {k: {"n": len(v), "mean": sum(v) / len(v), "total": sum(v)} for k, v in cpu.items()},
        "payload_model": "gravity compensation includes the payload (every body has gravcomp = 1); "
                         "servo gains unchanged",
    }
    meta["invocations"] = _log_call(out_dir / "map.json", {
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z", time.localtime(start)),
        "executed": res.executed, "skipped": res.skipped, "wall_s": round(res.wall_s, 3),
        "scheduler": scheduler or "LocalCluster", "slices": [p.slice for p in plans]})
    meta["wall_s_all_invocations"] = sum(i["wall_s"] for i in meta["invocations"])
    slices = {}
    for pl in plans:
        slices[pl.slice] = assemble(slice_results(res.results, pl.slice), pl, {})
    doc = dict(slices[plans[0].slice])
    doc["slices"] = slices
    atlas = [row for lab, d in slices.items() for row in atlas_entries(lab, d)]
    doc["atlas"] = atlas
    doc["atlas_criteria"] = ATLAS_CRITERIA
    doc["sensitivity"] = sensitivity(atlas)
    doc["meta"] = meta
    return write_map_outputs(doc, out_dir)


def _task_costs(results: dict[str, dict[str, Any]]) -> tuple[dict[str, list[float]], dict[str, list[float]]]:
    """The wall and CPU seconds of the stored tasks that ran to the end, by kind."""
    cost: dict[str, list[float]] = {}
    cpu: dict[str, list[float]] = {}
    for r in results.values():
        if r["status"] == "ok":
            cost.setdefault(r["kind"], []).append(r["wall_s"])
            if isinstance(r["result"].get("cpu_s"), float):
                cpu.setdefault(r["kind"], []).append(r["result"]["cpu_s"])
    return cost, cpu


def _command(quick: bool, robots_given: bool, servos_given: bool, rb: tuple[str, ...],
             sv: tuple[str, ...]) -> str:
    """The command line that reproduces the call."""
    cmd = "robq-sim validate-decoupling --inner-loop joint-servo" + (" --quick" if quick else "")
    if robots_given:
        cmd += " --robots " + " ".join(rb)
    if servos_given:
        cmd += " --servo " + " ".join(sv)
    return cmd


def _log_call(log_path: Path, call: dict[str, Any]) -> list[dict[str, Any]]:
    """Append this call to ``map.json`` (a missing or unreadable log starts afresh); returns
    every call it records."""
    from robq_sim.campaign.store import write_json

    log: dict[str, Any] = {}
    if log_path.is_file():
        try:
            log = json.loads(log_path.read_text())
        except (OSError, json.JSONDecodeError):
            log = {}
    log.setdefault("invocations", []).append(call)
    write_json(log_path, log)
    return log["invocations"]
