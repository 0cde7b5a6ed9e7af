"""Campaign execution on Dask: batches of runs on workers, streamed back and stored.

Workers stream finished runs to the client through a Dask Queue, at most every
:data:`_STREAM_S` s (one message for the runs finished since the last), and return the
rest with the task; each message and each result is one pickled bytes object (one frame
for Dask to carry, where a list of runs is a dozen frames per run). A task's keys that
reached the client by neither way (a message lost with a failing queue) are run again in
a task of their own. The client writes what has arrived at most every :data:`_WRITE_S` s,
one part per dataset (see :mod:`robq_sim.campaign.store` for the layout). Running a spec
again skips the keys already stored.
"""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import math
import os
import pickle
import signal
import time
import uuid
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from robq_sim.campaign.spec import CampaignSpec, Key, load_spec
from robq_sim.campaign.store import (
    KEY_COLUMNS,
    METRIC_COLUMNS,
    RunWriter,
    add_recheck_columns,
    compact,
    key_list,
    read_results,
    write_json,
)
from robq_sim.errors import ConfigError, RobqError, RunInterrupted
from robq_sim.progress import progress_bar

__all__ = ["DEFAULT_DASHBOARD", "LOCAL_CLUSTER_CONFIG", "WORKER_ENV", "check_dashboard",
           "dask_client", "run_campaign", "runs_cpu", "set_worker_env"]

#: The environment of every Dask worker process: one BLAS thread (a worker is one core),
#: no rendering, a non-interactive matplotlib.
WORKER_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
               "MUJOCO_GL": "disable", "MPLBACKEND": "Agg"}


def set_worker_env() -> None:
    """Give this process :data:`WORKER_ENV` where a variable is unset (first thing in a
    Dask task: an external scheduler's workers did not start through :func:`dask_client`)."""
    for k, v in WORKER_ENV.items():
        os.environ.setdefault(k, v)
#: Rough seconds per 30-step run (measured on 2 cores), used only to size batches.
_EST_RUN_S = {"ofrmpc-qb": 2.0, "ofrmpc": 0.2, "lqg": 0.06, "robust": 0.005, "ce": 0.02}
#: A task holds about this many seconds of runs (at most :data:`_MAX_BATCH`): each task
#: costs the scheduler, the worker and the client some milliseconds of CPU, and a shorter
#: last task keeps the workers' finishing times close.
_TARGET_TASK_S = 0.5
_MAX_BATCH = 100
#: A worker sends its finished runs at most this often (s): one Queue message (a scheduler
#: round trip, 1-2 ms) for each run cost about a tenth of a 30-step run.
_STREAM_S = 0.25
#: The client writes a part per dataset at most this often (s), and between writes sleeps
#: until a task finishes or this time has passed: each part costs two fsyncs and a Parquet
#: file, the final compaction reads every part back, and each wake-up is a Queue round trip.
_WRITE_S = 0.5


# --------------------------------------------------------------------------- worker side


@functools.lru_cache(maxsize=16)
def _scenario(name: str, stamp: tuple[int, int] | None) -> Any:
    """The parsed scenario ``name``, once per worker process and file version (``stamp`` is
    a scenario file's (mtime_ns, size), None for a built-in name)."""
    from robq_sim.scenarios import load_scenario

    return load_scenario(name)


@functools.cache
def _builtin_names() -> frozenset[str]:
    from robq_sim.scenarios import builtin_scenarios

    return frozenset(builtin_scenarios())


def _file_stamp(name: str) -> tuple[int, int] | None:
    if name in _builtin_names():
        return None
    try:
        st = os.stat(name)
    except OSError:
        return None  # load_scenario names the missing file
    return (st.st_mtime_ns, st.st_size)


#: CPU time (s, of the calling thread) this process spent in :func:`_run_one`, and its calls:
#: what a campaign's runs themselves cost, read by the throughput benchmark
#: (:func:`runs_cpu`) so that the rest of a campaign's CPU is measured in the same rounds.
_RUNS_CPU = [0.0, 0]


def runs_cpu() -> tuple[float, int]:
    """CPU time (s) this process spent inside its campaign runs so far, and their number.

    Returns
    -------
    tuple of (float, int)
        Seconds of CPU (each run's own thread) and the runs.
    """
    return float(_RUNS_CPU[0]), int(_RUNS_CPU[1])


def _run_one(key: Key, cfg: Mapping[str, Any]) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """One run -> (results row, steps columns or None); never raises."""
    c0 = time.thread_time()
    try:
        return _run_one_timed(key, cfg)
    finally:
        _RUNS_CPU[0] += time.thread_time() - c0
        _RUNS_CPU[1] += 1


def _run_one_timed(key: Key, cfg: Mapping[str, Any]
                   ) -> tuple[dict[str, Any], dict[str, Any] | None]:
    from robq_sim.runner import run

    scenario, controller, noise, seed = key
    row: dict[str, Any] = dict(zip(KEY_COLUMNS, key, strict=True))
    row.update({m: math.nan for m in METRIC_COLUMNS})
    row.update({"steps": cfg["steps"], "backend": cfg["backend"] if controller == "robust" else "",
                "solver": cfg["solver"], "fallbacks": None})
    steps_cols: dict[str, Any] | None = None
    t0 = time.perf_counter()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            sc = _scenario(scenario, _file_stamp(scenario))
            res = run(sc, seed=seed, controller=controller, backend=cfg["backend"],
                      solver=cfg["solver"], noise=noise, steps=cfg["steps"], out=None,
                      figures=False, progress=False)
        s = res.summary
        row["status"] = "ok"
        for m in METRIC_COLUMNS:
            v = s.get(m, math.nan)
            row[m] = float(v) if v is not None else math.nan
        row["steps"] = int(s.get("steps", cfg["steps"] or 0))
        row["backend"] = str(s.get("backend", row["backend"]) or "")
        row["fallbacks"] = int(s.get("fallbacks", 0))
        steps_cols = _steps_columns(res.table, key)
    except Exception as exc:  # record every failure; the campaign goes on
        msg = str(exc).strip().replace("\n", " ")
        row["status"] = f"error: {type(exc).__name__}: {msg}"[:2000]
    row["wall_s"] = time.perf_counter() - t0
    return row, steps_cols


def _steps_columns(table: pa.Table, key: Key) -> dict[str, Any]:
    """The steps columns of one run: numbers as numpy arrays (one buffer each when pickled,
    where a list is one object per value), strings as lists (pickled once, then referenced)."""
    names = table.column_names
    n = 0
    while f"x_{n}" in names and f"xhat_{n}" in names:
        n += 1
    rows = table.num_rows
    cols: dict[str, Any] = {}
    for c, v in zip(KEY_COLUMNS, key, strict=True):
        cols[c] = np.full(rows, v, dtype=np.int64) if c == "seed" else [v] * rows
    cols["axis"] = table.column("axis").to_pylist()
    cols["k"] = table.column("k").to_numpy().astype(np.int64)
    for i in range(n):
        cols[f"err_{i}"] = table.column(f"x_{i}").to_numpy() - table.column(f"xhat_{i}").to_numpy()
    cols["stage_cost"] = table.column("stage_cost").to_numpy().astype(np.float64)
    cols["contained"] = table.column("contained").to_numpy(zero_copy_only=False).astype(bool)
    add_recheck_columns(cols, table, n)
    return cols


def _pack(runs: list[Any]) -> bytes:
    """Runs as one pickled bytes object (what a message or a task result carries)."""
    return pickle.dumps(runs, protocol=pickle.HIGHEST_PROTOCOL)


def _unpack(data: bytes) -> list[Any]:
    """The runs of a message or a task result (:func:`_pack`'s bytes)."""
    return list(pickle.loads(data))


def _run_batch(keys: list[Key], cfg: Mapping[str, Any], queue_name: str | None) -> bytes:
    """Dask task: run each key; send the runs finished since the last message to the
    client's queue at most every ``_STREAM_S`` s (one message, the runs packed); return the
    runs not sent (packed). A message the queue refused is returned with the rest."""
    set_worker_env()
    queue = None
    if queue_name is not None:
        with contextlib.suppress(Exception):
            from distributed import Queue

            queue = Queue(queue_name)
    out: list[Any] = []
    sent = 0
    last = time.perf_counter()
    for key in keys:
        out.append(list(_run_one(tuple(key), cfg)))  # type: ignore[arg-type]
        if queue is not None and time.perf_counter() - last >= _STREAM_S:
            try:
                queue.put(_pack(out[sent:]))
                sent = len(out)
            except Exception:  # the return value carries them
                queue = None
            last = time.perf_counter()
    return _pack(out[sent:])


# --------------------------------------------------------------------------- client side


def _batches(keys: Sequence[Key], steps_of: Mapping[str, int], batch_size: int | None
             ) -> list[tuple[float, list[Key]]]:
    """Group by (scenario, controller, noise) and cut into tasks of about
    :data:`_TARGET_TASK_S` (at most :data:`_MAX_BATCH` runs), or of ``batch_size`` runs;
    returned slowest first (est. seconds, keys)."""
    groups: dict[tuple[str, str, str], list[Key]] = {}
    for k in keys:
        groups.setdefault(k[:3], []).append(k)
    out: list[tuple[float, list[Key]]] = []
    for (sc, ctrl, _), ks in groups.items():
        est = _EST_RUN_S.get(ctrl, 0.1) * steps_of.get(sc, 30) / 30.0
        size = batch_size or max(1, min(_MAX_BATCH, int(_TARGET_TASK_S / max(est, 1e-6))))
        for i in range(0, len(ks), size):
            chunk = ks[i:i + size]
            out.append((est * len(chunk), chunk))
    out.sort(key=lambda b: -b[0])
    return out


def _check_compatible(meta_path: Path, spec: CampaignSpec) -> dict[str, Any]:
    meta: dict[str, Any] = {}
    if meta_path.is_file():
        try:
            meta = json.loads(meta_path.read_text())
        except (OSError, json.JSONDecodeError):
            meta = {}
        for field in ("backend", "solver", "steps"):
            if field in meta and meta[field] != getattr(spec, field):
                raise ConfigError(
                    f"{meta_path.parent}: {field}: the directory holds runs with "
                    f"{field}={meta[field]!r}, found {field}={getattr(spec, field)!r} in the spec "
                    "(use another output directory)"
                )
        if "name" in meta and meta["name"] != spec.name:
            raise ConfigError(
                f"{meta_path.parent}: name: the directory holds the runs of spec {meta['name']!r}, "
                f"found spec {spec.name!r} (use another output directory, or the same name to "
                "extend that spec's grid)"
            )
        stored = meta.get("scenario_sha256", {})
        for sc, digest in _scenario_digests(spec).items():
            if sc in stored and stored[sc] != digest:
                raise ConfigError(
                    f"{meta_path.parent}: scenarios: {sc} changed since its runs were stored "
                    f"(sha256 {stored[sc][:12]}... then, {digest[:12]}... now); its keys would "
                    "mean different runs (use another output directory)"
                )
    return meta


def _scenario_digests(spec: CampaignSpec) -> dict[str, str]:
    """sha256 of each scenario file's bytes (built-ins by their packaged file)."""
    import hashlib
    from importlib import resources

    from robq_sim.scenarios import builtin_scenarios

    builtins = set(builtin_scenarios())
    out = {}
    for sc in spec.scenarios:
        try:
            data = ((resources.files("robq_sim.scenarios") / f"{sc}.toml").read_bytes()
                    if sc in builtins else Path(sc).read_bytes())
        except OSError:
            continue
        out[sc] = hashlib.sha256(data).hexdigest()
    return out


def _scenario_steps(spec: CampaignSpec) -> dict[str, int]:
    from robq_sim.scenarios import load_scenario

    out = {}
    for s in spec.scenarios:
        try:
            out[s] = spec.steps or load_scenario(s).steps
        except RobqError:
            out[s] = spec.steps or 30
    return out


def run_campaign(
    spec: CampaignSpec | str | Path,
    out_dir: str | Path,
    *,
    scheduler: str | None = None,
    workers: int | None = None,
    progress: bool | None = None,
    batch_size: int | None = None,
    retry_failed: bool = False,
    dashboard: str | None = None,
) -> pa.Table:
    """Run every (scenario, controller, noise, seed) of ``spec`` not yet in ``out_dir``.

    Each finished run is appended to ``out_dir/results.parquet`` (and its steps to
    ``steps.parquet``) at once, so an interrupted campaign resumes where it stopped; failed
    runs are recorded with their error as ``status``.

    Parameters
    ----------
    spec : CampaignSpec, str or pathlib.Path
        The spec, a built-in spec's name (``"paper"``) or a spec file.
    out_dir : str or pathlib.Path
        The campaign directory (created; one from another spec is refused).
    scheduler : str, optional
        The address of a running Dask scheduler; None starts an in-process LocalCluster.
    workers : int, optional
        The LocalCluster's worker processes (default 2, one thread each).
    progress : bool, optional
        A progress bar (None: only on a terminal).
    batch_size : int, optional
        Runs per Dask task (None: tasks of about 0.5 s, at most 100 runs, grouped by
        scenario, controller and noise).
    retry_failed : bool, optional
        Run the stored failed runs again (default False).
    dashboard : str, optional
        Where the LocalCluster's dashboard listens (``HOST:PORT``, or ``"none"``; default
        127.0.0.1, a free port).

    Returns
    -------
    pyarrow.Table
        The results of the spec's keys; the schema metadata ``executed`` and ``skipped``
        count this call's runs.

    Raises
    ------
    ConfigError
        For a bad spec, ``workers`` or ``batch_size``, or an ``out_dir`` holding another
        spec's campaign.
    """
    check_dashboard(dashboard)
    spec = load_spec(spec)
    if workers is not None and (not isinstance(workers, int) or isinstance(workers, bool)
                                or workers < 1):
        raise ConfigError(f"workers: expected a whole number >= 1, found {workers!r}")
    if batch_size is not None and (not isinstance(batch_size, int) or batch_size < 1):
        raise ConfigError(f"batch_size: expected a whole number >= 1, found {batch_size!r}")
    root = Path(out_dir)
    root.mkdir(parents=True, exist_ok=True)
    meta_path = root / "campaign.json"
    meta = _check_compatible(meta_path, spec)
    meta.update({"name": spec.name, "source": spec.source, "backend": spec.backend,
                 "solver": spec.solver, "steps": spec.steps})
    meta.setdefault("scenario_sha256", {}).update(_scenario_digests(spec))
    grid = meta.setdefault("grid", {"scenarios": [], "controllers": [], "noise": [], "seeds": []})
    for field in ("scenarios", "controllers", "noise", "seeds"):
        grid[field] = list(dict.fromkeys([*grid.get(field, []), *getattr(spec, field)]))

    write_json(meta_path, meta)  # before running: a later call checks compatibility
    existing = read_results(root)
    done: set[Key] = set()
    if existing.num_rows:
        status = existing.column("status").to_pylist()
        done = {k for k, s in zip(key_list(existing), status, strict=True)
                if s == "ok" or not retry_failed}
    todo = [k for k in spec.keys() if k not in done]
    t0 = time.perf_counter()
    writer = RunWriter(root)
    executed = 0
    n_workers = None
    if todo:
        cfg = {"backend": spec.backend, "solver": spec.solver, "steps": spec.steps}
        batches = _batches(todo, _scenario_steps(spec), batch_size)
        bar = progress_bar(len(todo), f"campaign {spec.name}", "run", enabled=progress)
        bar.set_postfix(failed=0)
        try:
            with dask_client(scheduler, workers, dashboard=dashboard) as client:
                n_workers = len(client.scheduler_info().get("workers", {}))
                executed = _drive(client, batches, cfg, writer, bar)
        except KeyboardInterrupt as exc:  # Ctrl-C / SIGTERM: every stored run is kept
            stop = exc if isinstance(exc, RunInterrupted) else RunInterrupted(signal.SIGINT)
            with _signals_ignored():  # let the store and campaign.json be finished
                compact(root)
                # counted from the store: the signal may have come between a part's rename
                # and the writer's own count
                stored = set(key_list(read_results(root)))
                n = len(stored & set(todo))
                total = len(stored & set(spec.keys()))
                meta.setdefault("invocations", []).append({
                    "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "executed": n,
                    "skipped": spec.n_runs - len(todo), "wall_s": round(time.perf_counter() - t0, 3),
                    "workers": n_workers, "scheduler": scheduler or "LocalCluster",
                    "interrupted": stop.signame,
                })
                write_json(meta_path, meta)
            raise RunInterrupted(stop.signum, detail=(
                f"; {n} new run{'s' if n != 1 else ''} stored in {root} ({total} of the spec's "
                f"{spec.n_runs}), run the same command again to resume")) from None
        finally:
            bar.close()
    compact(root)
    meta.setdefault("invocations", []).append({
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "executed": executed,
        "skipped": spec.n_runs - len(todo), "wall_s": round(time.perf_counter() - t0, 3),
        "workers": n_workers, "scheduler": scheduler or "LocalCluster",
    })
    write_json(meta_path, meta)
    table = read_results(root)
    wanted = set(spec.keys())
    order = {k: i for i, k in enumerate(spec.keys())}
    idx = [(order[k], i) for i, k in enumerate(key_list(table)) if k in wanted]
    table = table.take(pa.array([i for _, i in sorted(idx)], pa.int64()))
    return table.replace_schema_metadata({"executed": str(executed),
                                          "skipped": str(spec.n_runs - len(todo))})


#: Dask settings of robq-sim's own LocalCluster (never of an external scheduler: its
#: owner's). Measured idle on 2 cores, these cut the background CPU of the client process
#: (which holds the scheduler and the nannies) from ~42 to ~6 ms per second and of each
#: worker from ~38 to ~3: the event-loop health tick every 20 ms in each server, the
#: workers' statistical profiler (a stack sample every 10 ms), the system monitor every
#: 0.5 s, the nannies' and workers' memory check every 0.1 s, and work stealing (tasks are
#: queued on the scheduler and go to the first free thread, so there is little to steal).
#: A campaign's CPU that scales with its wall time, the more so on one worker.
LOCAL_CLUSTER_CONFIG: dict[str, Any] = {
    "distributed.admin.tick.interval": "1s",
    "distributed.worker.profile.enabled": False,
    "distributed.admin.system-monitor.interval": "5s",
    "distributed.admin.system-monitor.gil.enabled": False,
    "distributed.worker.memory.monitor-interval": "1s",
    "distributed.scheduler.work-stealing": False,
}

#: Where the LocalCluster's dashboard listens unless told: loopback, a free port.
DEFAULT_DASHBOARD = "127.0.0.1:0"


def check_dashboard(dashboard: str | None) -> str | None:
    """The dashboard address to use: ``None`` -> :data:`DEFAULT_DASHBOARD`; ``"none"`` ->
    no dashboard (None); else ``HOST:PORT`` (port 0..65535, 0: a free one), as given.

    Raises
    ------
    ConfigError
        ``dashboard`` is not ``HOST:PORT`` or ``none``.
    """
    if dashboard is None:
        return DEFAULT_DASHBOARD
    if not isinstance(dashboard, str):
        raise ConfigError(f"dashboard: expected HOST:PORT or 'none', found {dashboard!r}")
    if dashboard.strip().lower() == "none":
        return None
    host, sep, port = dashboard.rpartition(":")
    if not sep or not host or not port.isdigit() or int(port) > 65535:
        raise ConfigError(f"dashboard: expected HOST:PORT (e.g. 127.0.0.1:8787) or 'none', "
                          f"found {dashboard!r}")
    return dashboard


@contextlib.contextmanager
def dask_client(scheduler: str | None, workers: int | None, *,
                dashboard: str | None = None) -> Any:
    """A Dask client of the scheduler at ``scheduler``, or of a LocalCluster of ``workers``
    (default 2) single-threaded worker processes (BLAS single-threaded, no GL, started with
    SIGINT ignored so that the client shuts them down); the cluster closes with the block.
    The LocalCluster's scheduler and workers listen on 127.0.0.1 only, its dashboard at
    ``dashboard`` (see :func:`check_dashboard`: loopback unless another address is given);
    it runs under :data:`LOCAL_CLUSTER_CONFIG` (an external scheduler as its owner set it)."""
    import dask
    from distributed import Client, LocalCluster

    dashboard_address = check_dashboard(dashboard)
    if scheduler is not None:
        client = Client(scheduler)
        try:
            yield client
        finally:
            client.close()
        return
    old = {k: os.environ.get(k) for k in WORKER_ENV}
    os.environ.update(WORKER_ENV)  # inherited by the spawned worker processes
    try:
        # the workers start with SIGINT ignored (inherited): a Ctrl-C at the terminal, sent
        # to the whole process group, stops the client, which then closes the cluster
        with _signals_ignored((signal.SIGINT,)), dask.config.set(LOCAL_CLUSTER_CONFIG):
            cluster = LocalCluster(n_workers=workers or 2, threads_per_worker=1, processes=True,
                                   host="127.0.0.1", dashboard_address=dashboard_address,
                                   silence_logs=logging.ERROR,
                                   env=dict(WORKER_ENV))
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    quieted: dict[str, int] = {}
    try:
        with Client(cluster) as client:
            try:
                yield client
            except BaseException:
                # stopped (Ctrl-C, SIGTERM, an error): the teardown cancels the tasks in
                # flight, and the scheduler logs each key it can no longer gather; the caller
                # reports the stop in its own one line
                quieted = _quiet_distributed()
                raise
    finally:
        cluster.close()
        for name, level in quieted.items():
            logging.getLogger(name).setLevel(level)


def _quiet_distributed() -> dict[str, int]:
    """Silence Dask's loggers (below CRITICAL); returns their previous levels."""
    old = {}
    for name in ("distributed", "distributed.scheduler", "distributed.client", "distributed.worker",
                 "distributed.core", "distributed.nanny"):
        lg = logging.getLogger(name)
        old[name] = lg.level
        lg.setLevel(logging.CRITICAL)
    return old


@contextlib.contextmanager
def _signals_ignored(sigs: Sequence[int] = (signal.SIGINT, signal.SIGTERM)) -> Any:
    """Ignore ``sigs`` inside the block (main thread only; elsewhere a no-op)."""
    import threading

    old: dict[int, Any] = {}
    if threading.current_thread() is threading.main_thread():
        for sig in sigs:
            with contextlib.suppress(ValueError, OSError):
                old[sig] = signal.signal(sig, signal.SIG_IGN)
    try:
        yield
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)


def _failed_row(key: Key, cfg: Mapping[str, Any], msg: str) -> dict[str, Any]:
    """The results row of a run its task could not deliver (``msg``: the error)."""
    row: dict[str, Any] = dict(zip(KEY_COLUMNS, key, strict=True))
    row.update({m: math.nan for m in METRIC_COLUMNS})
    row.update({"status": msg[:2000], "steps": cfg["steps"], "solver": cfg["solver"],
                "backend": cfg["backend"] if key[1] == "robust" else "",
                "fallbacks": None, "wall_s": math.nan})
    return row


def _drive(client: Any, batches: Sequence[tuple[float, list[Key]]], cfg: Mapping[str, Any],
           writer: RunWriter, bar: Any) -> int:
    """Submit the batches and write runs as they arrive; returns the runs written."""
    from distributed import Queue, wait

    qname = f"robq-campaign-{uuid.uuid4().hex}"
    try:
        queue: Any = Queue(qname, client=client)
    except Exception:  # pragma: no cover - streaming is an optimisation only
        queue = None
    futures: dict[Any, list[Key]] = {}
    for rank, (_, keys) in enumerate(batches):
        fut = client.submit(_run_batch, keys, dict(cfg), qname if queue is not None else None,
                            pure=False, priority=len(batches) - rank,
                            key=f"robq-batch-{qname[-8:]}-{rank}")
        futures[fut] = keys
    pending = set(futures)
    total = 0
    records: list[Any] = []
    received: set[Key] = set()

    def arrived(runs: list[Any]) -> None:
        records.extend(runs)
        received.update((r["scenario"], r["controller"], r["noise"], int(r["seed"]))
                        for r, _ in runs)

    last_write = time.perf_counter()
    while pending:
        done = {f for f in pending if f.done()}
        if queue is not None:  # every message of a finished task is in the queue by now
            with contextlib.suppress(Exception):
                for message in queue.get(batch=True):
                    arrived(_unpack(message))
        for f in done:
            try:
                arrived(_unpack(f.result()))
            except Exception as exc:  # a lost worker or a broken task: record, go on
                msg = f"error: task failed: {type(exc).__name__}: {exc}"
                arrived([(_failed_row(k, cfg, msg), None) for k in futures[f]
                         if k not in received])
        pending -= done
        for f in done:
            missing = [k for k in futures[f] if k not in received]
            if missing:  # a message lost on the way: run them again, returned with the task
                retry = client.submit(_run_batch, missing, dict(cfg), None, pure=False,
                                      priority=len(batches) + 1,
                                      key=f"robq-retry-{qname[-8:]}-{len(futures)}")
                futures[retry] = missing
                pending.add(retry)
        n = 0
        if records and (not pending or time.perf_counter() - last_write >= _WRITE_S):
            n = writer.write(records)
            records = []
            last_write = time.perf_counter()
        total += n
        if n:
            bar.update(n)
            bar.set_postfix(failed=writer.failed)
        if pending:  # sleep until a task finishes or the next write is due (no busy polling)
            with contextlib.suppress(TimeoutError):
                wait(list(pending), timeout=_WRITE_S, return_when="FIRST_COMPLETED")
    if queue is not None:  # leave nothing behind on a long-lived scheduler
        with contextlib.suppress(Exception):
            queue.get(batch=True)
    return total
