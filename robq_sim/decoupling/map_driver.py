"""The decoupling map's tasks on Dask distributed, stored as they finish, resumable.

A map is a set of independent tasks, each a key string. Every key starts with its slice,
``ROBOT/SERVO|`` (:class:`robq_sim.decoupling.workspace.ArmSpec`), so one store holds an
atlas of several robots and servo architectures; the rest of the key:

- ``pose|NAME|PAYLOAD``: the robot at a workspace pose with a payload (kinematics and the
  identification, :func:`robq_sim.decoupling.servo_map.identify_pose`), or the reason the
  pose is skipped;
- ``speed|NAME|PATH|FEED``: a path at a feed rate at that pose;
- ``closed|NAME|SEED|CONTROLLER``: a closed-loop run there holding the pose (a controller
  of :data:`robq_sim.decoupling.servo_map.CONTROLLERS`);
- ``sweep|NAME``: the coupling's amplitude sweep at the pose
  (:func:`robq_sim.decoupling.spectrum.coupling_vs_amplitude`);
- ``transfer|CASE|SEED|own`` and ``transfer|CASE|SEED|other``: the robust decoupled loop at a
  case's target (pose, payload) with the model and W identified there (own) or at the
  case's source (other);
- ``pathid|NAME|PATH|FEED``: the identification along a line or circle from the pose at a
  feed rate (mm/s), as ``robq-sim identify`` does for a path scenario, and
  ``closed|NAME|SEED|DESIGN|PATH|FEED``: a robust closed-loop run on that path with it.

Speed, path-identification and holding closed-loop tasks need their pose's identification,
so they run in a second phase with the stored pose results as their input; the path
closed-loop tasks in a third, with the stored path identification (a path the robot
cannot follow from the pose is skipped with the reason). Every finished task is written at once
as one row (key, kind, JSON result) of ``DIR/map.parquet/``, the campaign store's crash-safe
part files (:class:`robq_sim.campaign.store.PartStore`: hidden temporary file, fsync,
rename); running the map again skips every key stored as done ("ok", or "skipped" with
its reason) and runs the rest, including those stored with an error, so an interrupted map
resumes without redoing finished tasks. The cluster: an in-process LocalCluster (2 worker
processes, one thread each) by default, or the scheduler at ``scheduler``.
"""

from __future__ import annotations

import json
import time
import traceback
import uuid
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import pyarrow as pa

from robq_sim.campaign.execute import set_worker_env
from robq_sim.decoupling.report import jsonable
from robq_sim.errors import ConfigError, RobqError

__all__ = ["MapPlan", "MapRun", "read_map", "run_map", "slice_results", "task_key"]

_SCHEMA = pa.schema([("key", pa.string()), ("kind", pa.string()), ("status", pa.string()),
                     ("wall_s", pa.float64()), ("result", pa.string())])


class MapPlan(NamedTuple):
    """What a map runs: ``poses`` (PoseSpec, by name), ``payload_poses`` (names measured
    with every payload), ``speed_poses`` (names), ``paths``, ``closed_poses`` (names),
    ``seeds`` of the closed loop, the experiments' ``settings`` (MapSettings), and
    ``closed_paths``: closed-loop path cases (pose name, "line" | "circle", feed mm/s), run
    with every seed and both designs like the holding ones; ``arm`` the slice (ArmSpec;
    None: the UR5 joint PD), ``controllers`` run at every holding closed-loop pose,
    ``sweep_poses`` (names) with the amplitude sweep, ``transfer`` cases (label, source
    pose, source payload, target pose, target payload) run with ``transfer_seeds``."""

    poses: tuple[Any, ...]
    payload_poses: tuple[str, ...]
    speed_poses: tuple[str, ...]
    paths: tuple[str, ...]
    closed_poses: tuple[str, ...]
    seeds: tuple[int, ...]
    settings: Any
    closed_paths: tuple[tuple[str, str, float], ...] = ()
    arm: Any = None
    controllers: tuple[str, ...] = ("robust-decoupled", "robust-coupled")
    sweep_poses: tuple[str, ...] = ()
    transfer: tuple[tuple[str, str, str, str, str], ...] = ()
    transfer_seeds: tuple[int, ...] = ()

    @property
    def slice(self) -> str:
        """The key prefix of this plan's tasks ("ROBOT/SERVO")."""
        from robq_sim.decoupling.workspace import DEFAULT_ARM

        return (self.arm or DEFAULT_ARM).label


class MapRun(NamedTuple):
    """A finished map call: every stored result by key, and this call's counts and wall time."""

    results: dict[str, dict[str, Any]]
    executed: int
    skipped: int
    wall_s: float


def task_key(*parts: object) -> str:
    return "|".join(str(p) for p in parts)


# ----------------------------------------------------------------------------- worker side


def _pose_by_name(plan_poses: Sequence[Any], name: str) -> Any:
    for p in plan_poses:
        if p.name == name:
            return p
    raise ConfigError(f"pose: expected one of the map's poses, found {name!r}")


def run_task(key: str, spec: Any, settings: Any, ident: Mapping[str, Any] | None,
             arm: Any = None) -> dict[str, Any]:
    """One task (module docstring) -> its row; never raises (errors become its status)."""
    set_worker_env()
    # the task modules load here, outside the task's try: a broken install raises
    from robq_sim.decoupling import servo_map, spectrum  # noqa: F401
    from robq_sim.decoupling.workspace import DEFAULT_ARM, PAYLOADS, pose_plant

    arm = arm or DEFAULT_ARM
    t0 = time.perf_counter()
    c0 = time.process_time()
    parts = key.split("|")[1:]
    kind = parts[0]
    result: dict[str, Any] = {}
    status = "ok"
    try:
        if kind == "pose":
            payload = PAYLOADS[parts[2]]
        elif kind == "transfer":
            payload = PAYLOADS[ident["to_payload"]] if ident is not None else PAYLOADS["0kg"]
        else:
            payload = PAYLOADS["0kg"]
        plant, why = pose_plant(spec, payload, arm)
        if plant is None:
            status, result = "skipped", {"reason": why}
        else:
            status, result = _run_kind(kind, parts, plant, payload, settings, ident)
    except Exception as exc:  # every failure is recorded; the map goes on
        status = f"error: {type(exc).__name__}: {exc}"[:2000]
        result = {"traceback": traceback.format_exc()[-2000:]}
    result["cpu_s"] = time.process_time() - c0
    return {"key": key, "kind": kind, "status": status, "wall_s": time.perf_counter() - t0,
            "result": json.dumps(jsonable(result), allow_nan=True)}


def _run_kind(kind: str, parts: list[str], plant: Any, payload: Any, settings: Any,
              ident: Mapping[str, Any] | None) -> tuple[str, dict[str, Any]]:
    """(status, result) of one task of ``kind`` on its plant (raises on a failure)."""
    from robq_sim.decoupling.servo_map import closed_loop_case, identify_pose, speed_case
    from robq_sim.decoupling.spectrum import coupling_vs_amplitude

    status = "ok"
    if kind == "pose":
        status, result = _pose_task(parts, plant, payload, settings)
    elif kind == "sweep":
        result = {"coupling_vs_amplitude": coupling_vs_amplitude(plant, settings.sweep)}
    elif kind == "speed":
        assert ident is not None
        result = speed_case(plant, ident, parts[2], float(parts[3]), settings)
    elif kind == "pathid":
        try:
            result = {"identification": identify_pose(plant, settings, parts[2], float(parts[3]))}
        except RobqError as exc:  # the robot cannot follow the path from here: a finding
            status = "skipped"
            result = {"reason": f"the identification along the path failed: "
                                f"{type(exc).__name__}: {exc}"}
    elif kind == "closed":
        assert ident is not None
        path, feed = (parts[4], float(parts[5])) if len(parts) == 6 else (None, None)
        result = closed_loop_case(plant, ident, int(parts[2]), parts[3], settings,
                                  path=path, feed_mm_s=feed)
    elif kind == "transfer":
        assert ident is not None
        result = closed_loop_case(plant, ident[parts[3]], int(parts[2]), "robust-decoupled", settings)
    else:
        raise ConfigError(f"task: unknown kind {kind!r}")
    return status, result


def _pose_task(parts: list[str], plant: Any, payload: Any, settings: Any) -> tuple[str, dict[str, Any]]:
    """(status, result) of a pose task: the kinematics and the identification, and at no
    payload (where the settings ask) the law probe and the coupling spectrum."""
    from robq_sim.decoupling.servo_map import identify_pose
    from robq_sim.decoupling.spectrum import coupling_spectrum
    from robq_sim.decoupling.workspace import kinematics

    kin = kinematics(plant)
    try:
        idn = identify_pose(plant, settings)
    except RobqError as exc:  # the robot cannot run the experiment here: a finding
        return "skipped", {"reason": f"the identification experiment failed at the pose: "
                                     f"{type(exc).__name__}: {exc}", "kinematics": kin}
    result = {"kinematics": kin, "position_m": plant.setpoint.tolist(),
              "payload": payload.describe(), "identification": idn}
    if getattr(settings, "spectrum", None) is not None and parts[2] == "0kg":
        from robq_sim.decoupling.servo_map import law_probe

        result["law_probe"] = law_probe(idn, settings)
        try:
            result["coupling_spectrum"] = coupling_spectrum(plant, settings.spectrum)
        except RobqError as exc:
            result["coupling_spectrum"] = {"status": f"error: {type(exc).__name__}: {exc}"}
    return "ok", result


# ----------------------------------------------------------------------------- client side


def read_map(out_dir: str | Path) -> dict[str, dict[str, Any]]:
    """Every stored task of a map directory: key -> {kind, status, wall_s, result (dict)};
    for a key stored twice, the last row."""
    from robq_sim.campaign.store import PartStore

    root = Path(out_dir) / "map.parquet"
    if not root.is_dir():
        return {}
    table = PartStore(root).read()
    if table is None:
        return {}
    out: dict[str, dict[str, Any]] = {}
    for row in table.drop_columns(["_part"]).to_pylist():
        out[row["key"]] = {"kind": row["kind"], "status": row["status"], "wall_s": row["wall_s"],
                           "result": json.loads(row["result"])}
    return out


def slice_results(results: Mapping[str, dict[str, Any]], label: str) -> dict[str, dict[str, Any]]:
    """The stored tasks of slice ``label`` ("ROBOT/SERVO"), keyed without the prefix."""
    pre = label + "|"
    return {k[len(pre):]: v for k, v in results.items() if k.startswith(pre)}


def _phase1(plan: MapPlan, stored: Mapping[str, dict[str, Any]]) -> list[tuple[str, Any, Any]]:
    from robq_sim.decoupling.workspace import PAYLOADS

    tasks = [(task_key("pose", p.name, "0kg"), p, None) for p in plan.poses]
    for name in plan.payload_poses:
        for pl in PAYLOADS:
            if pl != "0kg":
                tasks.append((task_key("pose", name, pl), _pose_by_name(plan.poses, name), None))
    for name in plan.sweep_poses:
        tasks.append((task_key("sweep", name), _pose_by_name(plan.poses, name), None))
    return tasks


def _ident(stored: Mapping[str, dict[str, Any]], name: str, payload: str = "0kg") -> Any:
    rec = stored.get(task_key("pose", name, payload))
    return None if rec is None or rec["status"] != "ok" else rec["result"]["identification"]


def _phase2(plan: MapPlan, stored: Mapping[str, dict[str, Any]]) -> list[tuple[str, Any, Any]]:
    """The tasks that need a pose's identification: speeds, closed loops, path
    identifications, then the transfer runs."""
    tasks = []
    path_poses = [c[0] for c in plan.closed_paths]
    for name in dict.fromkeys([*plan.speed_poses, *plan.closed_poses, *path_poses]):
        ident = _ident(stored, name)
        if ident is None:
            continue  # skipped or failed: the pose's own row says why
        tasks += _identified_pose_tasks(plan, name, _pose_by_name(plan.poses, name), ident)
    for label, src, src_pl, dst, dst_pl in plan.transfer:
        own, other = _ident(stored, dst, dst_pl), _ident(stored, src, src_pl)
        if own is None or other is None:
            continue
        arg = {"own": own, "other": other, "to_payload": dst_pl}
        for seed in plan.transfer_seeds:
            for which in ("own", "other"):
                tasks.append((task_key("transfer", label, seed, which), _pose_by_name(plan.poses, dst), arg))
    return tasks


def _identified_pose_tasks(plan: MapPlan, name: str, spec: Any, ident: Any) -> list[tuple[str, Any, Any]]:
    """One identified pose's speed, closed-loop and path-identification tasks."""
    tasks = []
    if name in plan.speed_poses:
        for path in plan.paths:
            for v in plan.settings.feeds_mm_s:
                tasks.append((task_key("speed", name, path, f"{v:g}"), spec, ident))
    if name in plan.closed_poses:
        for seed in plan.seeds:
            for ctrl in plan.controllers:
                tasks.append((task_key("closed", name, seed, ctrl), spec, ident))
    for pose, path, feed in plan.closed_paths:
        if pose == name:
            tasks.append((task_key("pathid", name, path, f"{feed:g}"), spec, None))
    return tasks


def _phase3(plan: MapPlan, stored: Mapping[str, dict[str, Any]]) -> list[tuple[str, Any, Any]]:
    tasks = []
    for name, path, feed in plan.closed_paths:
        rec = stored.get(task_key("pathid", name, path, f"{feed:g}"))
        if rec is None or rec["status"] != "ok":
            continue  # not reached or failed: its own row says why
        spec, ident = _pose_by_name(plan.poses, name), rec["result"]["identification"]
        for seed in plan.seeds:
            for ctrl in plan.controllers[:2]:
                tasks.append((task_key("closed", name, seed, ctrl, path, f"{feed:g}"), spec, ident))
    return tasks


def run_map(
    plan: MapPlan | Sequence[MapPlan],
    out_dir: str | Path,
    *,
    scheduler: str | None = None,
    workers: int | None = None,
    on_result: Callable[[dict[str, Any]], None] | None = None,
) -> MapRun:
    """Run every task of ``plan`` (one plan or several: an atlas of slices, all in one
    store, each phase of every slice submitted together) not yet stored in ``out_dir``
    (module docstring) and return all stored results (keys with their slice prefix).
    ``on_result(row)`` is called on the client for each new row after it is stored (a
    progress bar; an exception there stops the map, keeping what is stored)."""
    from robq_sim.campaign.store import PartStore

    plans = [plan] if isinstance(plan, MapPlan) else list(plan)
    if workers is not None and (not isinstance(workers, int) or isinstance(workers, bool) or workers < 1):
        raise ConfigError(f"workers: expected a whole number >= 1, found {workers!r}")
    root = Path(out_dir)
    root.mkdir(parents=True, exist_ok=True)
    store = PartStore(root / "map.parquet")
    t0 = time.perf_counter()
    stored = {k: v for k, v in read_map(root).items() if v["status"] in ("ok", "skipped")}
    executed = skipped = 0
    client_ctx = None
    try:
        for phase in (_phase1, _phase2, _phase3):
            todo = []
            for pl in plans:
                pre = pl.slice + "|"
                tasks = [(pre + key, spec, ident, pl) for key, spec, ident in
                         phase(pl, slice_results(stored, pl.slice))]
                new = [t for t in tasks if t[0] not in stored]
                skipped += len(tasks) - len(new)
                todo += new
            if not todo:
                continue
            if client_ctx is None:
                from robq_sim.campaign.execute import dask_client

                client_ctx = dask_client(scheduler, workers)
                client = client_ctx.__enter__()
            from distributed import as_completed

            futs = [client.submit(run_task, key, spec, pl.settings, ident, pl.arm, pure=False,
                                  key=f"robq-map-{uuid.uuid4().hex}") for key, spec, ident, pl in todo]
            for fut in as_completed(futs):
                row = fut.result()
                store.append(pa.Table.from_pylist([row], schema=_SCHEMA))
                stored[row["key"]] = {"kind": row["kind"], "status": row["status"],
                                      "wall_s": row["wall_s"], "result": json.loads(row["result"])}
                executed += 1
                if on_result is not None:
                    on_result(row)
    finally:
        if client_ctx is not None:
            client_ctx.__exit__(None, None, None)
    _compact(store)
    return MapRun(stored, executed, skipped, time.perf_counter() - t0)


def _compact(store: Any) -> None:
    """Merge the parts into one (crash-safe: the merged part is written first)."""
    if len(store.parts()) <= 1:
        return
    table = store.read()
    rows = table.drop_columns(["_part"]).to_pylist()
    last = {r["key"]: r for r in rows}
    store.rewrite(pa.Table.from_pylist(list(last.values()), schema=_SCHEMA))
