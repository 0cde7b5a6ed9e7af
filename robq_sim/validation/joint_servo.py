"""``robq-sim validate-decoupling --inner-loop joint-servo``: the decoupling map of the
joint-servo robot over its workspace, feed rates and payloads, with the coupled design
beside the decoupled one (:mod:`~robq_sim.validation.workspace`,
:mod:`~robq_sim.validation.servo_map`, :mod:`~robq_sim.validation.map_driver`,
:mod:`~robq_sim.validation.map_report`)."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any

from robq_sim.errors import ConfigError

__all__ = ["map_plan", "validate_decoupling_servo"]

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
    from robq_sim.validation.map_driver import MapPlan
    from robq_sim.validation.servo_map import MapSettings
    from robq_sim.validation.workspace import workspace_poses

    if quick:
        return MapPlan(tuple(workspace_poses(True)), ("home",), ("home",), ("line", "circle"),
                       ("home", "grid-r0.35-p60-z0.30", "shoulder-x0.030"), (1001,), MapSettings.quick(),
                       (("home", "line", 200.0), ("home", "circle", 500.0)))
    return MapPlan(tuple(workspace_poses(False)), _PAYLOAD_POSES, _SPEED_POSES, ("line", "circle"),
                   _CLOSED_POSES, _SEEDS, MapSettings(), _CLOSED_PATHS)


def validate_decoupling_servo(out_dir: Path, *, quick: bool = False, scheduler: str | None = None,
                              workers: int | None = None, progress: bool | None = None) -> dict[str, Any]:
    """Run (or resume) the map into ``out_dir`` and write ``decoupling.json``, ``report.md``
    and the figures there; ``map.json`` keeps one entry per call (tasks executed and taken
    from the store, wall time). Returns the JSON object."""
    from robq_sim.campaign.store import write_json
    from robq_sim.validation.map_driver import run_map
    from robq_sim.validation.map_report import assemble, write_map_outputs

    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise ConfigError(f"--out: expected a directory, found a file {out_dir}")
    plan = map_plan(quick)
    bar = None
    if progress if progress is not None else sys.stderr.isatty():
        from tqdm import tqdm

        bar = tqdm(desc="decoupling map", unit="task")
    t0 = time.perf_counter()
    start = time.time()
    try:
        res = run_map(plan, out_dir, scheduler=scheduler, workers=workers,
                      on_result=(lambda row: bar.update(1)) if bar is not None else None)
    finally:
        if bar is not None:
            bar.close()
    cost: dict[str, list[float]] = {}
    for r in res.results.values():
        if r["status"] == "ok":
            cost.setdefault(r["kind"], []).append(r["wall_s"])
    meta = {
        "command": "robq-sim validate-decoupling --inner-loop joint-servo" + (" --quick" if quick else ""),
        "quick": quick, "settings": plan.settings.describe(), "scheduler": scheduler or "LocalCluster",
        "tasks": len(res.results), "executed": res.executed, "skipped_stored": res.skipped,
        "wall_s": time.perf_counter() - t0,
        "task_cost_s": {k: {"n": len(v), "mean": sum(v) / len(v), "total": sum(v)} for k, v in cost.items()},
        "payload_model": "gravity compensation includes the payload (every body has gravcomp = 1); "
                         "servo gains unchanged",
    }
    log_path = out_dir / "map.json"
    log: dict[str, Any] = {}
    if log_path.is_file():
        try:
            log = json.loads(log_path.read_text())
        except (OSError, json.JSONDecodeError):
            log = {}
    log.setdefault("invocations", []).append({
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z", time.localtime(start)),
        "executed": res.executed, "skipped": res.skipped, "wall_s": round(res.wall_s, 3),
        "scheduler": scheduler or "LocalCluster"})
    write_json(log_path, log)
    meta["invocations"] = log["invocations"]
    meta["wall_s_all_invocations"] = sum(i["wall_s"] for i in log["invocations"])
    doc = assemble(res.results, plan, meta)
    return write_map_outputs(doc, out_dir)
