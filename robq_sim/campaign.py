"""Campaigns: a grid of seeded runs (scenarios x controllers x noise x seeds) on Dask.

Spec (TOML; the built-in ``paper`` is ``robq_sim/campaigns/paper.toml``)::

    name = "mine"                          # optional (default: the file's stem)
    scenarios = ["paper-example1", "my.toml"]   # built-in names or paths (relative to the spec)
    controllers = ["robust", "ofrmpc", "ce"]
    noise = ["uniform", "adversarial"]
    seeds = 100                            # a count (seeds 0..99) or a list [3, 7, 11]
    backend = "fast"                       # optional: robust controller's backend
    solver = "clarabel"                    # optional: CVXPY solver
    steps = 30                             # optional: override every scenario's N

Storage (``DIR`` = the campaign directory), chosen so that ``kill -9`` at any moment
loses no finished run and leaves no corrupt file:

- ``DIR/results.parquet/``: a Parquet *dataset directory* of ``part-NNNNN.parquet``
  files, one row per run (key ``scenario, controller, noise, seed``; ``status`` is "ok"
  or the error text; J_o, containment, estimation errors, max lambda, median solve time
  in ms, steps, backend, solver, wall_s in s). Each part is written to a hidden
  ``.part-NNNNN.parquet.tmp``, fsync'ed and renamed (atomic on POSIX); readers ignore
  dot-files, so a part is either complete or absent. Runs are appended as they finish:
  workers stream each finished run to the client through a Dask Queue and the client
  writes what has arrived every ~0.1 s. At the end the parts are compacted into one
  (new part first, old parts removed after; duplicates in between are harmless because
  readers keep the last row of each key).
- ``DIR/steps.parquet/``: the same layout, one row per run, axis and step k:
  ``err_i = x_i - xhat_i``, ``stage_cost``, ``contained``. A run's steps part is written
  before its results row, so a results row always has its steps.
- ``DIR/campaign.json``: the spec and one entry per invocation (runs executed/skipped).

Read with :func:`read_results` / :func:`read_steps` (or ``pyarrow.parquet.read_table(DIR /
"results.parquet")``). Running a spec again skips the keys already stored.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import sys
import tempfile
import time
import tomllib
import uuid
import warnings
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from robq_sim.errors import ConfigError, RobqError

__all__ = [
    "KEY_COLUMNS",
    "PAPER_COSTS",
    "RESULT_SCHEMA",
    "CampaignSpec",
    "builtin_specs",
    "campaign_throughput",
    "compact",
    "load_spec",
    "parse_spec",
    "read_results",
    "read_steps",
    "run_campaign",
    "write_report",
]

#: The columns that identify one run.
KEY_COLUMNS = ("scenario", "controller", "noise", "seed")

#: One row of ``results.parquet`` per run.
RESULT_SCHEMA = pa.schema([
    ("scenario", pa.string()),
    ("controller", pa.string()),
    ("noise", pa.string()),
    ("seed", pa.int64()),
    ("status", pa.string()),
    ("J_o", pa.float64()),
    ("containment_rate", pa.float64()),
    ("mean_estimation_error", pa.float64()),
    ("max_estimation_error", pa.float64()),
    ("max_lambda", pa.float64()),
    ("median_solve_ms", pa.float64()),
    ("steps", pa.int64()),
    ("backend", pa.string()),
    ("solver", pa.string()),
    ("fallbacks", pa.int64()),
    ("wall_s", pa.float64()),
])

_METRICS = ("J_o", "containment_rate", "mean_estimation_error", "max_estimation_error",
            "max_lambda", "median_solve_ms")

#: The paper's reported total costs J_o (one unreported noise realisation each).
PAPER_COSTS: dict[str, dict[str, float]] = {
    "paper-example1": {"robust": 49.753, "ofrmpc": 55.324},
    "paper-example2": {"robust": 224.3114, "ofrmpc": 281.3348},
}

_SPEC_KEYS = {"name", "scenarios", "controllers", "noise", "seeds", "backend", "solver", "steps"}
_SOLVERS = ("clarabel", "scs")
_WORKER_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
               "MUJOCO_GL": "disable", "MPLBACKEND": "Agg"}
#: Rough seconds per 30-step run (measured on 2 cores), used only to size batches.
_EST_RUN_S = {"ofrmpc-qb": 2.0, "ofrmpc": 0.2, "lqg": 0.06, "robust": 0.03, "ce": 0.02}
_TARGET_TASK_S = 2.0
_MAX_BATCH = 20

Key = tuple[str, str, str, int]


# --------------------------------------------------------------------------- spec


@dataclass(frozen=True)
class CampaignSpec:
    """A validated campaign: the grid and the run options shared by every run.

    ``scenarios`` holds built-in names or absolute paths; ``seeds`` the seed list;
    ``steps`` None keeps each scenario's own N."""

    name: str
    scenarios: tuple[str, ...]
    controllers: tuple[str, ...]
    noise: tuple[str, ...]
    seeds: tuple[int, ...]
    backend: str = "fast"
    solver: str = "clarabel"
    steps: int | None = None
    source: str = ""

    def keys(self) -> list[Key]:
        """Every (scenario, controller, noise, seed) of the grid, in grid order."""
        return [(s, c, n, int(k)) for s in self.scenarios for c in self.controllers
                for n in self.noise for k in self.seeds]

    @property
    def n_runs(self) -> int:
        return len(self.scenarios) * len(self.controllers) * len(self.noise) * len(self.seeds)


def builtin_specs() -> list[str]:
    """Names of the campaign specs shipped in the package (``paper``)."""
    root = resources.files("robq_sim.campaigns")
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".toml"))


def load_spec(path_or_name: str | Path | CampaignSpec) -> CampaignSpec:
    """A campaign spec by built-in name (``paper``) or TOML path, validated."""
    if isinstance(path_or_name, CampaignSpec):
        return path_or_name
    key = str(path_or_name)
    base: Path | None
    if key in builtin_specs():
        text = (resources.files("robq_sim.campaigns") / f"{key}.toml").read_text()
        source, base, stem = f"builtin:{key}", None, key
    else:
        path = Path(key)
        if not path.is_file():
            raise ConfigError(
                f"campaign spec: expected a built-in name {builtin_specs()} or a TOML file, "
                f"found {key!r}"
            )
        text = path.read_text()
        source, base, stem = str(path), path.resolve().parent, path.stem
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"campaign spec {key!r}: not valid TOML: {exc}") from exc
    return parse_spec(doc, source=source, base_dir=base, default_name=stem)


def _str_list(where: str, value: Any, allowed: Sequence[str] | None = None) -> tuple[str, ...]:
    if not isinstance(value, list) or not value or not all(isinstance(v, str) for v in value):
        raise ConfigError(f"{where}: expected a non-empty list of strings, found {value!r}")
    if len(set(value)) != len(value):
        raise ConfigError(f"{where}: expected distinct entries, found duplicates in {value!r}")
    if allowed is not None:
        for v in value:
            if v not in allowed:
                raise ConfigError(f"{where}: expected entries from {list(allowed)}, found {v!r}")
    return tuple(value)


def parse_spec(doc: Mapping[str, Any], *, source: str = "<dict>", base_dir: Path | None = None,
               default_name: str = "campaign") -> CampaignSpec:
    """Validate a parsed spec document (errors name the key, what was expected and found)."""
    from robq_sim.control import BACKENDS, CONTROLLERS
    from robq_sim.noise import NOISE_MODELS
    from robq_sim.scenarios import builtin_scenarios, load_scenario

    unknown = sorted(set(doc) - _SPEC_KEYS)
    if unknown:
        raise ConfigError(f"campaign spec: unknown key(s) {unknown}; expected some of "
                          f"{sorted(_SPEC_KEYS)}")
    for req in ("scenarios", "controllers", "noise", "seeds"):
        if req not in doc:
            raise ConfigError(f"campaign spec: {req}: missing (required)")
    name = doc.get("name", default_name)
    if not isinstance(name, str) or not name:
        raise ConfigError(f"name: expected a non-empty string, found {name!r}")
    raw_sc = _str_list("scenarios", doc["scenarios"])
    builtins = builtin_scenarios()
    scenarios: list[str] = []
    for i, s in enumerate(raw_sc):
        if s in builtins:
            scenarios.append(s)
            continue
        p = Path(s)
        if not p.is_absolute() and base_dir is not None:
            p = base_dir / p
        if not p.is_file():
            raise ConfigError(f"scenarios[{i}]: expected a built-in name {builtins} or a TOML "
                              f"file, found {s!r}")
        try:
            load_scenario(p)
        except ConfigError as exc:
            raise ConfigError(f"scenarios[{i}] ({s}): {exc}") from exc
        scenarios.append(str(p.resolve()))
    if len(set(scenarios)) != len(scenarios):
        raise ConfigError(f"scenarios: expected distinct entries, found duplicates in {raw_sc!r}")
    controllers = _str_list("controllers", doc["controllers"], sorted(CONTROLLERS))
    noise = _str_list("noise", doc["noise"], NOISE_MODELS)
    seeds_raw = doc["seeds"]
    if isinstance(seeds_raw, int) and not isinstance(seeds_raw, bool):
        if seeds_raw < 1:
            raise ConfigError(f"seeds: expected a count >= 1 or a list of seeds, found {seeds_raw!r}")
        seeds = tuple(range(seeds_raw))
    elif (isinstance(seeds_raw, list) and seeds_raw
          and all(isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in seeds_raw)):
        if len(set(seeds_raw)) != len(seeds_raw):
            raise ConfigError(f"seeds: expected distinct seeds, found duplicates in {seeds_raw!r}")
        seeds = tuple(seeds_raw)
    else:
        raise ConfigError(
            f"seeds: expected a count >= 1 or a non-empty list of whole numbers >= 0, "
            f"found {seeds_raw!r}"
        )
    backend = doc.get("backend", "fast")
    if backend not in BACKENDS:
        raise ConfigError(f"backend: expected one of {list(BACKENDS)}, found {backend!r}")
    solver = doc.get("solver", "clarabel")
    if solver not in _SOLVERS:
        raise ConfigError(f"solver: expected one of {list(_SOLVERS)}, found {solver!r}")
    steps = doc.get("steps")
    if steps is not None and (not isinstance(steps, int) or isinstance(steps, bool) or steps < 1):
        raise ConfigError(f"steps: expected a whole number >= 1, found {steps!r}")
    return CampaignSpec(name=name, scenarios=tuple(scenarios), controllers=controllers,
                        noise=noise, seeds=seeds, backend=backend, solver=solver, steps=steps,
                        source=source)


def _label(scenario: str) -> str:
    """A short name for a scenario key (paths by their stem)."""
    return Path(scenario).stem if ("/" in scenario or scenario.endswith(".toml")) else scenario


# --------------------------------------------------------------------------- storage


class _PartStore:
    """A directory of ``part-NNNNN.parquet`` files, each written atomically."""

    def __init__(self, root: Path) -> None:
        self.root = root
        root.mkdir(parents=True, exist_ok=True)
        for tmp in root.glob(".part-*.tmp"):  # left by an interrupted writer
            with contextlib.suppress(OSError):
                tmp.unlink()
        nums = [n for n, _ in self.parts()]
        self._next = max(nums) + 1 if nums else 0

    def parts(self) -> list[tuple[int, Path]]:
        out = []
        for p in self.root.glob("part-*.parquet"):
            with contextlib.suppress(ValueError):
                out.append((int(p.name[5:-8]), p))
        return sorted(out)

    def append(self, table: pa.Table) -> Path:
        n = self._next
        self._next += 1
        final = self.root / f"part-{n:05d}.parquet"
        tmp = self.root / f".part-{n:05d}.parquet.tmp"
        with open(tmp, "wb") as fh:
            pq.write_table(table, fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, final)
        _fsync_dir(self.root)
        return final

    def read(self) -> pa.Table | None:
        """All parts concatenated, with a ``_part`` column (the part number)."""
        tables = []
        for n, p in self.parts():
            try:
                t = pq.read_table(p)
            except (OSError, pa.ArrowException) as exc:  # pragma: no cover - not written by us
                warnings.warn(f"{p}: unreadable part skipped ({exc})", stacklevel=2)
                continue
            tables.append(t.append_column("_part", pa.array(np.full(t.num_rows, n), pa.int64())))
        if not tables:
            return None
        return pa.concat_tables(tables, promote_options="default")

    def rewrite(self, table: pa.Table) -> None:
        """Replace every part by one holding ``table`` (new part first, then unlink)."""
        old = self.parts()
        self.append(table)
        for _, p in old:
            with contextlib.suppress(OSError):
                p.unlink()
        _fsync_dir(self.root)


def _fsync_dir(path: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _key_list(table: pa.Table) -> list[Key]:
    cols = [table.column(c).to_pylist() for c in KEY_COLUMNS]
    return [(a, b, c, int(d)) for a, b, c, d in zip(*cols, strict=True)]


def read_results(campaign_dir: str | Path) -> pa.Table:
    """The results table of a campaign directory (one row per key: the last written)."""
    store_dir = Path(campaign_dir) / "results.parquet"
    table = _PartStore(store_dir).read() if store_dir.is_dir() else None
    if table is None:
        return RESULT_SCHEMA.empty_table()
    keys = _key_list(table)
    last = {k: i for i, k in enumerate(keys)}
    table = table.take(pa.array(sorted(last.values()), pa.int64())).drop_columns(["_part"])
    return table.cast(RESULT_SCHEMA) if table.schema.names == RESULT_SCHEMA.names else table


def read_steps(campaign_dir: str | Path) -> pa.Table:
    """The per-step table (err_i = x_i - xhat_i, stage_cost, contained) of a campaign;
    for a key written more than once, only its last part's rows."""
    store_dir = Path(campaign_dir) / "steps.parquet"
    table = _PartStore(store_dir).read() if store_dir.is_dir() else None
    if table is None:
        return pa.table({c: pa.array([], t) for c, t in zip(
            KEY_COLUMNS, (pa.string(), pa.string(), pa.string(), pa.int64()), strict=True)})
    keys = _key_list(table)
    part = table.column("_part").to_numpy()
    last: dict[Key, int] = {}
    for k, p in zip(keys, part, strict=True):
        last[k] = max(last.get(k, -1), int(p))
    keep = np.fromiter((last[k] == p for k, p in zip(keys, part, strict=True)), bool, len(keys))
    return table.filter(pa.array(keep)).drop_columns(["_part"])


def compact(campaign_dir: str | Path) -> None:
    """Merge each dataset's parts into one (crash-safe: the merged part is written first)."""
    root = Path(campaign_dir)
    for name, reader in (("steps.parquet", read_steps), ("results.parquet", read_results)):
        store = _PartStore(root / name)
        if len(store.parts()) > 1:
            store.rewrite(reader(root))


def _write_json(path: Path, doc: Mapping[str, Any]) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w") as fh:
        json.dump(doc, fh, indent=2, default=str)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


# --------------------------------------------------------------------------- worker side


def _run_one(key: Key, cfg: Mapping[str, Any]) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """One run -> (results row, steps columns or None); never raises."""
    from robq_sim.runner import run

    scenario, controller, noise, seed = key
    row: dict[str, Any] = dict(zip(KEY_COLUMNS, key, strict=True))
    row.update({m: math.nan for m in _METRICS})
    row.update({"steps": cfg["steps"], "backend": cfg["backend"] if controller == "robust" else "",
                "solver": cfg["solver"], "fallbacks": None})
    steps_cols: dict[str, Any] | None = None
    t0 = time.perf_counter()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            res = run(scenario, seed=seed, controller=controller, backend=cfg["backend"],
                      solver=cfg["solver"], noise=noise, steps=cfg["steps"], out=None,
                      figures=False, progress=False)
        s = res.summary
        row["status"] = "ok"
        for m in _METRICS:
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
    names = table.column_names
    n = 0
    while f"x_{n}" in names and f"xhat_{n}" in names:
        n += 1
    rows = table.num_rows
    cols: dict[str, Any] = {c: [v] * rows for c, v in zip(KEY_COLUMNS, key, strict=True)}
    cols["axis"] = table.column("axis").to_pylist()
    cols["k"] = [int(v) for v in table.column("k").to_pylist()]
    for i in range(n):
        e = table.column(f"x_{i}").to_numpy() - table.column(f"xhat_{i}").to_numpy()
        cols[f"err_{i}"] = e.tolist()
    cols["stage_cost"] = table.column("stage_cost").to_numpy().tolist()
    cols["contained"] = [bool(v) for v in table.column("contained").to_pylist()]
    return cols


def _run_batch(keys: list[Key], cfg: Mapping[str, Any], queue_name: str | None) -> list[Any]:
    """Dask task: run each key, stream each finished run to the client's queue, and
    return them all (the client keeps whichever copy arrives first)."""
    for k, v in _WORKER_ENV.items():
        os.environ.setdefault(k, v)
    queue = None
    if queue_name is not None:
        with contextlib.suppress(Exception):
            from distributed import Queue

            queue = Queue(queue_name)
    out = []
    for key in keys:
        rec = _run_one(tuple(key), cfg)  # type: ignore[arg-type]
        if queue is not None:
            try:
                queue.put(list(rec))
            except Exception:  # the return value still carries it
                queue = None
        out.append(list(rec))
    return out


# --------------------------------------------------------------------------- client side


def _batches(keys: Sequence[Key], steps_of: Mapping[str, int], batch_size: int | None
             ) -> list[tuple[float, list[Key]]]:
    """Group by (scenario, controller, noise) and cut into tasks of about 2 s (at most
    20 runs), or of ``batch_size`` runs; returned slowest first (est. seconds, keys)."""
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


def _results_table(rows: Iterable[Mapping[str, Any]]) -> pa.Table:
    return pa.Table.from_pylist([dict(r) for r in rows], schema=RESULT_SCHEMA)


def _steps_table(cols: Sequence[Mapping[str, Any]]) -> pa.Table:
    return pa.concat_tables([pa.table(dict(c)) for c in cols], promote_options="default")


class _Writer:
    """Appends finished runs to both datasets (steps first), once per key."""

    def __init__(self, root: Path) -> None:
        self.results = _PartStore(root / "results.parquet")
        self.steps = _PartStore(root / "steps.parquet")
        self.written: set[Key] = set()

    def write(self, records: Iterable[Sequence[Any]]) -> int:
        fresh: dict[Key, tuple[dict[str, Any], dict[str, Any] | None]] = {}
        for row, st in records:
            key = (row["scenario"], row["controller"], row["noise"], int(row["seed"]))
            if key not in self.written and key not in fresh:
                fresh[key] = (row, st)
        if not fresh:
            return 0
        steps = [st for _, st in fresh.values() if st is not None]
        if steps:
            self.steps.append(_steps_table(steps))
        self.results.append(_results_table(r for r, _ in fresh.values()))
        self.written.update(fresh)
        return len(fresh)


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
    return meta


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
) -> pa.Table:
    """Run every (scenario, controller, noise, seed) of ``spec`` not yet in ``out_dir``.

    On an in-process LocalCluster (``workers`` processes, default 2, one thread each)
    or on the Dask scheduler at address ``scheduler``. Each finished run is appended to
    ``out_dir/results.parquet`` (and its steps to ``steps.parquet``) at once; failed
    runs are recorded with their error as ``status`` (``retry_failed`` runs those
    again). Returns the results of the spec's keys; the schema metadata ``executed``
    and ``skipped`` count this call's runs."""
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
    grid = meta.setdefault("grid", {"scenarios": [], "controllers": [], "noise": [], "seeds": []})
    for field in ("scenarios", "controllers", "noise", "seeds"):
        grid[field] = list(dict.fromkeys([*grid.get(field, []), *getattr(spec, field)]))

    _write_json(meta_path, meta)  # before running: a later call checks compatibility
    existing = read_results(root)
    done: set[Key] = set()
    if existing.num_rows:
        status = existing.column("status").to_pylist()
        done = {k for k, s in zip(_key_list(existing), status, strict=True)
                if s == "ok" or not retry_failed}
    todo = [k for k in spec.keys() if k not in done]
    t0 = time.perf_counter()
    writer = _Writer(root)
    executed = 0
    n_workers = None
    if todo:
        cfg = {"backend": spec.backend, "solver": spec.solver, "steps": spec.steps}
        batches = _batches(todo, _scenario_steps(spec), batch_size)
        bar = _bar(len(todo), progress, spec.name)
        try:
            with _client(scheduler, workers) as client:
                n_workers = len(client.scheduler_info().get("workers", {}))
                executed = _drive(client, batches, cfg, writer, bar)
        finally:
            if bar is not None:
                bar.close()
    compact(root)
    meta.setdefault("invocations", []).append({
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "executed": executed,
        "skipped": spec.n_runs - len(todo), "wall_s": round(time.perf_counter() - t0, 3),
        "workers": n_workers, "scheduler": scheduler or "LocalCluster",
    })
    _write_json(meta_path, meta)
    table = read_results(root)
    wanted = set(spec.keys())
    order = {k: i for i, k in enumerate(spec.keys())}
    idx = [(order[k], i) for i, k in enumerate(_key_list(table)) if k in wanted]
    table = table.take(pa.array([i for _, i in sorted(idx)], pa.int64()))
    return table.replace_schema_metadata({"executed": str(executed),
                                          "skipped": str(spec.n_runs - len(todo))})


def _bar(total: int, enabled: bool | None, desc: str) -> Any:
    if enabled is None:
        enabled = sys.stderr.isatty()
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="run", smoothing=0.05)


@contextlib.contextmanager
def _client(scheduler: str | None, workers: int | None) -> Any:
    from distributed import Client, LocalCluster

    if scheduler is not None:
        client = Client(scheduler)
        try:
            yield client
        finally:
            client.close()
        return
    old = {k: os.environ.get(k) for k in _WORKER_ENV}
    os.environ.update(_WORKER_ENV)  # inherited by the spawned worker processes
    try:
        cluster = LocalCluster(n_workers=workers or 2, threads_per_worker=1, processes=True,
                               dashboard_address=":0", silence_logs=logging.ERROR,
                               env=dict(_WORKER_ENV))
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    try:
        with Client(cluster) as client:
            yield client
    finally:
        cluster.close()


def _drive(client: Any, batches: Sequence[tuple[float, list[Key]]], cfg: Mapping[str, Any],
           writer: _Writer, bar: Any) -> int:
    """Submit the batches and write runs as they arrive; returns the runs written."""
    from distributed import Queue

    qname = f"robq-campaign-{uuid.uuid4().hex}"
    try:
        queue: Any = Queue(qname, client=client)
    except Exception:  # pragma: no cover - streaming is an optimisation only
        queue = None
    futures = {}
    for rank, (_, keys) in enumerate(batches):
        fut = client.submit(_run_batch, keys, dict(cfg), qname if queue is not None else None,
                            pure=False, priority=len(batches) - rank,
                            key=f"robq-batch-{qname[-8:]}-{rank}")
        futures[fut] = keys
    pending = set(futures)
    total = 0
    while pending:
        done = {f for f in pending if f.done()}
        records: list[Any] = []
        if queue is not None:
            with contextlib.suppress(Exception):
                records.extend(queue.get(batch=True))
        for f in done:
            try:
                records.extend(f.result())
            except Exception as exc:  # a lost worker or a broken task: record, go on
                msg = f"error: task failed: {type(exc).__name__}: {exc}"
                for key in futures[f]:
                    row = dict(zip(KEY_COLUMNS, key, strict=True))
                    row.update({m: math.nan for m in _METRICS})
                    row.update({"status": msg[:2000], "steps": cfg["steps"], "solver": cfg["solver"],
                                "backend": cfg["backend"] if key[1] == "robust" else "",
                                "fallbacks": None, "wall_s": math.nan})
                    records.append((row, None))
        pending -= done
        n = writer.write(records)
        total += n
        if bar is not None and n:
            bar.update(n)
        if not n and pending:
            time.sleep(0.1)
    if queue is not None:  # leave nothing behind on a long-lived scheduler
        with contextlib.suppress(Exception):
            queue.get(batch=True)
    return total


# --------------------------------------------------------------------------- throughput


def campaign_throughput(n_runs: int = 10000, *, controller: str = "robust", backend: str = "fast",
                        noise: str = "uniform", scheduler: str | None = None,
                        workers: int | None = None, out_dir: str | Path | None = None,
                        progress: bool | None = False) -> dict[str, Any]:
    """Runs per second of a campaign of ``n_runs`` paper-example2 runs (seeds 0..n-1).

    Wall time includes starting the cluster and writing results; ``out_dir`` None uses
    a temporary directory removed afterwards. Returns n_runs, wall_s (s), runs_per_s,
    mean_run_s (s, in the worker), workers, ok (runs with status ok)."""
    if not isinstance(n_runs, int) or n_runs < 1:
        raise ConfigError(f"n_runs: expected a whole number >= 1, found {n_runs!r}")
    spec = CampaignSpec(name=f"throughput-{n_runs}", scenarios=("paper-example2",),
                        controllers=(controller,), noise=(noise,), seeds=tuple(range(n_runs)),
                        backend=backend, source="campaign_throughput")
    with contextlib.ExitStack() as stack:
        if out_dir is None:
            root = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="robq-tp-")))
        else:
            root = Path(out_dir)
        t0 = time.perf_counter()
        table = run_campaign(spec, root, scheduler=scheduler, workers=workers, progress=progress)
        wall = time.perf_counter() - t0
        meta = json.loads((root / "campaign.json").read_text())
    run_s = table.column("wall_s").to_numpy()
    executed = int(table.schema.metadata[b"executed"])
    return {
        "n_runs": n_runs, "executed": executed, "wall_s": wall,
        "runs_per_s": executed / wall if wall > 0 else math.nan,
        "mean_run_s": float(np.nanmean(run_s)) if len(run_s) else math.nan,
        "workers": meta["invocations"][-1]["workers"],
        "ok": int(sum(s == "ok" for s in table.column("status").to_pylist())),
        "controller": controller, "backend": backend,
    }


# --------------------------------------------------------------------------- report


def _paired_ratio(a: Mapping[int, float], b: Mapping[int, float], *, n_boot: int = 2000,
                  seed: int = 20220) -> dict[str, float]:
    """mean(a)/mean(b) over the seeds both have, with a seeded percentile bootstrap
    (seeds resampled with replacement, ``n_boot`` times) 95% interval."""
    common = sorted(set(a) & set(b))
    if not common:
        return {"n": 0, "ratio": math.nan, "lo": math.nan, "hi": math.nan, "win": math.nan}
    x = np.array([a[s] for s in common])
    y = np.array([b[s] for s in common])
    ratio = float(x.mean() / y.mean())
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(common), size=(n_boot, len(common)))
    boot = x[idx].mean(axis=1) / y[idx].mean(axis=1)
    lo, hi = np.percentile(boot, [2.5, 97.5])
    return {"n": len(common), "ratio": ratio, "lo": float(lo), "hi": float(hi),
            "win": float(np.mean(x < y))}


def _verdict(r: Mapping[str, float]) -> str:
    if not r["n"]:
        return "no paired runs"
    if r["hi"] < 1.0:
        return f"robust lower by {100 * (1 - r['ratio']):.1f}%"
    if r["lo"] > 1.0:
        return f"robust higher by {100 * (r['ratio'] - 1):.1f}%"
    return "no clear difference (interval contains 1)"


def _fmt(v: float, digits: int = 4) -> str:
    return "n/a" if v is None or not np.isfinite(v) else f"{v:.{digits}g}"


def write_report(campaign_dir: str | Path) -> Path:
    """Write ``DIR/report.md`` and figures in ``DIR/figures/`` from a campaign directory;
    returns the report's path."""
    root = Path(campaign_dir)
    res = read_results(root)
    if res.num_rows == 0:
        raise ConfigError(f"campaign_dir: expected {root}/results.parquet with runs, found none")
    steps = read_steps(root)
    meta: dict[str, Any] = {}
    with contextlib.suppress(OSError, json.JSONDecodeError):
        meta = json.loads((root / "campaign.json").read_text())
    figdir = root / "figures"
    figdir.mkdir(exist_ok=True)

    rows = res.to_pylist()
    grid = meta.get("grid", {})

    def ordered(col: str, field: str) -> list[str]:  # the spec's order, then any others
        present = list(dict.fromkeys(r[col] for r in rows))
        return [v for v in grid.get(field, []) if v in present] + [
            v for v in present if v not in grid.get(field, [])]

    scen = ordered("scenario", "scenarios")
    ctrls = ordered("controller", "controllers")
    noises = ordered("noise", "noise")
    ok = [r for r in rows if r["status"] == "ok"]
    J: dict[tuple[str, str, str], dict[int, float]] = {}
    for r in ok:
        if r["J_o"] is not None and np.isfinite(r["J_o"]):
            J.setdefault((r["scenario"], r["controller"], r["noise"]), {})[r["seed"]] = r["J_o"]

    lines: list[str] = []
    add = lines.append
    add(f"# Campaign report: {meta.get('name', root.name)}")
    add("")
    add(f"{len(rows)} runs stored ({len(ok)} ok, {len(rows) - len(ok)} failed): scenarios "
        f"{', '.join(_label(s) for s in scen)}; controllers {', '.join(ctrls)}; noise "
        f"{', '.join(noises)}; {len({r['seed'] for r in rows})} seeds. Backend "
        f"{meta.get('backend', '?')}, solver {meta.get('solver', '?')}, steps "
        f"{meta.get('steps') or 'scenario default'}.")
    add("")

    # ---- ratios
    variants = [v for v in ("ofrmpc", "ofrmpc-qb") if v in ctrls]
    ratio_rows = []
    if "robust" in ctrls:
        for s in scen:
            for nz in noises:
                for v in variants:
                    r = _paired_ratio(J.get((s, "robust", nz), {}), J.get((s, v, nz), {}))
                    ratio_rows.append((s, nz, v, r))
    add("## Findings")
    add("")
    if ratio_rows:
        for s, nz, v, r in ratio_rows:
            add(f"- {_label(s)}, {nz} noise, robust / {v}: ratio of mean J_o = "
                f"{_fmt(r['ratio'])} [95% CI {_fmt(r['lo'])}, {_fmt(r['hi'])}] over {r['n']} "
                f"paired seeds; robust cheaper on {_fmt(100 * r['win'], 3)}% of seeds: "
                f"**{_verdict(r)}**.")
    else:
        add("- No robust-vs-OFRMPC comparison: the campaign lacks one of the controllers.")
    for s in scen:
        paper = PAPER_COSTS.get(_label(s))
        if paper:
            pr = paper["robust"] / paper["ofrmpc"]
            match = [r for s2, nz, v, r in ratio_rows if s2 == s and nz == "uniform"
                     and v == "ofrmpc" and r["n"]]
            if match:
                r = match[0]
                inside = r["lo"] <= pr <= r["hi"]
                add(f"- {_label(s)}: the paper's single-run ratio {pr:.4f} is "
                    f"{'inside' if inside else 'outside'} our 95% interval "
                    f"[{_fmt(r['lo'])}, {_fmt(r['hi'])}] (uniform noise, robust / ofrmpc).")
    n_fail = len(rows) - len(ok)
    if n_fail:
        add(f"- {n_fail} runs failed; see *Failures* below.")
    add("")
    add("Ratio method: for each scenario and noise model, the seeds where both controllers "
        "finished; ratio = mean over seeds of robust J_o / mean over the same seeds of the "
        "OFRMPC variant's J_o (paired by seed: the same seed gives both controllers the same "
        "x(0), w and v draws, except where adversarial noise reacts to the closed loop). The "
        "95% interval is the 2.5-97.5 percentile of 2000 bootstrap resamples of the seeds "
        "(with replacement; numpy default_rng(20220)). 'Robust cheaper on p% of seeds' "
        "counts seeds with J_robust < J_variant.")
    add("")
    if ratio_rows:
        add("| scenario | noise | robust / | pairs | ratio | 95% CI | robust cheaper | verdict |")
        add("|---|---|---|---:|---:|---|---:|---|")
        for s, nz, v, r in ratio_rows:
            add(f"| {_label(s)} | {nz} | {v} | {r['n']} | {_fmt(r['ratio'])} | "
                f"[{_fmt(r['lo'])}, {_fmt(r['hi'])}] | {_fmt(100 * r['win'], 3)}% | {_verdict(r)} |")
        add("")
        _ratio_figure(ratio_rows, noises, variants, figdir / "cost_ratio.png")
        add("![cost ratio](figures/cost_ratio.png)")
        add("")

    # ---- paper table
    add("## Beside the paper")
    add("")
    add("The paper reports one run per example, from a noise realisation it does not give "
        "(Example 1: proposed 49.753 vs OFRMPC 55.324; Example 2: 224.3114 vs 281.3348). "
        "Below, our distribution of J_o over seeds under uniform noise (the scenarios' own "
        "model); 'our runs below paper' is the share of our runs with a lower J_o than the "
        "paper's value.")
    add("")
    add("| scenario | controller | paper J_o | our median | our mean | 10%-90% | runs | "
        "our runs below paper |")
    add("|---|---|---:|---:|---:|---|---:|---:|")
    for s in scen:
        paper = PAPER_COSTS.get(_label(s), {})
        for c in ctrls:
            vals = np.array(list(J.get((s, c, "uniform"), {}).values()))
            pv = paper.get(c) if c != "ofrmpc-qb" else paper.get("ofrmpc")
            if not len(vals) and pv is None:
                continue
            q10, q50, q90 = (np.percentile(vals, [10, 50, 90]) if len(vals)
                             else (math.nan,) * 3)
            pct = 100 * float(np.mean(vals < pv)) if (pv is not None and len(vals)) else math.nan
            add(f"| {_label(s)} | {c} | {_fmt(pv, 7) if pv is not None else '-'} | {_fmt(q50)} | "
                f"{_fmt(float(vals.mean()) if len(vals) else math.nan)} | "
                f"{_fmt(q10)}-{_fmt(q90)} | {len(vals)} | "
                f"{_fmt(pct, 3) + '%' if np.isfinite(pct) else '-'} |")
    add("")
    add("(For ofrmpc-qb the paper column repeats the paper's OFRMPC value: the paper does not "
        "say which OFRMPC variant it ran.)")
    add("")

    # ---- cost distributions
    add("## Cost distributions")
    add("")
    _cost_figure(J, scen, ctrls, noises, figdir / "cost_distributions.png")
    add("![J_o per controller](figures/cost_distributions.png)")
    add("")
    add("| scenario | noise | " + " | ".join(f"{c} median J_o" for c in ctrls) + " |")
    add("|---|---|" + "---:|" * len(ctrls))
    for s in scen:
        for nz in noises:
            cells = []
            for c in ctrls:
                v = list(J.get((s, c, nz), {}).values())
                cells.append(_fmt(float(np.median(v))) if v else "n/a")
            add(f"| {_label(s)} | {nz} | " + " | ".join(cells) + " |")
    add("")

    # ---- estimation error
    add("## Estimation error over time")
    add("")
    add("Median and 10-90% band over seeds of x_i(k) - xhat_i(k) and of |x(k) - xhat(k)| per "
        "controller (the paper's Figures 3-4 for Example 1 and 8-9 for Example 2 show one run). "
        "For a linear plant the filter's error dynamics do not involve u, so with the same seed "
        "every controller sees the same estimation error unless the noise reacts to the loop "
        "(adversarial); the differences below measure that.")
    add("")
    if steps.num_rows:
        for s in scen:
            path = figdir / f"estimation_error_{_label(s)}.png"
            spread = _error_figure(steps, s, ctrls, noises, path)
            if spread is None:
                continue
            add(f"![estimation error {_label(s)}](figures/{path.name})")
            add("")
            if spread:
                add(f"Largest difference of |x - xhat| between two controllers at the same "
                    f"seed and k ({_label(s)}): " + "; ".join(
                        f"{nz} {_fmt(v, 3)}" for nz, v in spread.items()) + ".")
                add("")
    else:
        add("No per-step data stored.")
        add("")

    # ---- containment
    add("## Containment")
    add("")
    add("Containment rate = fraction of steps with x(k) inside E(xhat(k), P(k)); 'all' = runs "
        "with every step contained (the filter's guarantee under bounded noise).")
    add("")
    add("| scenario | controller | noise | mean rate | min rate | runs all contained |")
    add("|---|---|---|---:|---:|---:|")
    cont: dict[tuple[str, str, str], list[float]] = {}
    for r in ok:
        cont.setdefault((r["scenario"], r["controller"], r["noise"]), []).append(
            r["containment_rate"])
    for (s, c, nz), v in cont.items():
        a = np.array(v, dtype=float)
        add(f"| {_label(s)} | {c} | {nz} | {_fmt(float(np.nanmean(a)))} | "
            f"{_fmt(float(np.nanmin(a)))} | {int(np.sum(a >= 1.0))}/{len(a)} |")
    add("")
    _containment_figure(cont, scen, ctrls, noises, figdir / "containment.png")
    add("![containment](figures/containment.png)")
    add("")

    # ---- timings and failures
    add("## Run times")
    add("")
    add("| controller | runs | median wall per run [s] | median solve [ms] |")
    add("|---|---:|---:|---:|")
    for c in ctrls:
        w = [r["wall_s"] for r in ok if r["controller"] == c]
        sv = [r["median_solve_ms"] for r in ok if r["controller"] == c
              and r["median_solve_ms"] is not None and np.isfinite(r["median_solve_ms"])]
        add(f"| {c} | {len(w)} | {_fmt(float(np.median(w)) if w else math.nan)} | "
            f"{_fmt(float(np.median(sv)) if sv else math.nan)} |")
    add("")
    add("## Failures")
    add("")
    failed = [r for r in rows if r["status"] != "ok"]
    if not failed:
        add("None: every run finished with status ok.")
    else:
        groups: dict[tuple[str, str, str], list[dict[str, Any]]] = {}
        for r in failed:
            groups.setdefault((r["scenario"], r["controller"], r["noise"]), []).append(r)
        add("| scenario | controller | noise | failed | first error |")
        add("|---|---|---|---:|---|")
        for (s, c, nz), rs in groups.items():
            err = rs[0]["status"].replace("|", "/")[:200]
            add(f"| {_label(s)} | {c} | {nz} | {len(rs)} | {err} |")
    add("")
    add("Data: `results.parquet/` and `steps.parquet/` are Parquet dataset directories "
        "(read with `robq_sim.campaign.read_results` / `read_steps` or "
        "`pyarrow.parquet.read_table`).")
    path = root / "report.md"
    tmp = root / ".report.md.tmp"
    tmp.write_text("\n".join(lines) + "\n")
    os.replace(tmp, path)
    return path


def _figure(nrows: int, ncols: int, w: float, h: float) -> Any:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w * ncols, h * nrows), constrained_layout=True)
    axes = fig.subplots(nrows, ncols, squeeze=False)
    return fig, axes


def _cost_figure(J: Mapping[tuple[str, str, str], Mapping[int, float]], scen: Sequence[str],
                 ctrls: Sequence[str], noises: Sequence[str], path: Path) -> None:
    fig, axes = _figure(len(scen), len(noises), 4.2, 3.2)
    for i, s in enumerate(scen):
        for j, nz in enumerate(noises):
            ax = axes[i][j]
            data = [np.array(list(J.get((s, c, nz), {}).values()), dtype=float) for c in ctrls]
            pos = [p for p, d in enumerate(data) if len(d)]
            if pos:
                ax.boxplot([data[p] for p in pos], positions=pos, widths=0.6, showfliers=True,
                           flierprops={"markersize": 2})
                if all(np.all(data[p] > 0) for p in pos):
                    ax.set_yscale("log")
            ax.set_xticks(range(len(ctrls)))
            ax.set_xticklabels(ctrls, rotation=30, fontsize=8)
            ax.set_title(f"{_label(s)} / {nz}", fontsize=9)
            paper = PAPER_COSTS.get(_label(s), {})
            if nz == "uniform":
                for c, color in (("robust", "tab:green"), ("ofrmpc", "tab:red")):
                    if c in paper:
                        ax.axhline(paper[c], color=color, ls="--", lw=0.8,
                                   label=f"paper {c}")
                if paper:
                    ax.legend(fontsize=7)
            if j == 0:
                ax.set_ylabel("J_o")
    fig.savefig(path, dpi=110)


def _ratio_figure(ratio_rows: Sequence[tuple[str, str, str, Mapping[str, float]]],
                  noises: Sequence[str], variants: Sequence[str], path: Path) -> None:
    scen = list(dict.fromkeys(r[0] for r in ratio_rows))
    fig, axes = _figure(1, len(scen), 4.2, 3.4)
    for i, s in enumerate(scen):
        ax = axes[0][i]
        for j, v in enumerate(variants):
            off = (j - (len(variants) - 1) / 2) * 0.2
            pts = [(noises.index(nz), r) for s2, nz, v2, r in ratio_rows
                   if s2 == s and v2 == v and r["n"]]
            if pts:
                x = np.array([p for p, _ in pts]) + off
                y = np.array([r["ratio"] for _, r in pts])
                err = np.array([[r["ratio"] - r["lo"] for _, r in pts],
                                [r["hi"] - r["ratio"] for _, r in pts]])
                ax.errorbar(x, y, yerr=err, fmt="o", capsize=3, color=f"C{j}",
                            label=f"robust / {v}")
        paper = PAPER_COSTS.get(_label(s))
        if paper and "uniform" in noises:
            ax.plot([noises.index("uniform")], [paper["robust"] / paper["ofrmpc"]], "kx",
                    label="paper (one run)")
        ax.axhline(1.0, color="grey", lw=0.8)
        ax.set_xticks(range(len(noises)))
        ax.set_xticklabels(noises, fontsize=8)
        ax.set_title(f"{_label(s)}: ratio of mean J_o, bootstrap 95% CI", fontsize=9)
        if i == 0:
            ax.set_ylabel("robust / OFRMPC")
        ax.legend(fontsize=7)
    fig.savefig(path, dpi=110)


def _error_figure(steps: pa.Table, scenario: str, ctrls: Sequence[str], noises: Sequence[str],
                  path: Path) -> dict[str, float] | None:
    """Plot the error bands; returns per noise model the largest difference of
    |x - xhat| between two controllers at the same seed, axis and k (None: no data)."""
    sc = np.asarray(steps.column("scenario").to_pylist())
    sel = sc == scenario
    if not np.any(sel):
        return None
    sub = steps.filter(pa.array(sel))
    names = sub.column_names
    n = 0
    while f"err_{n}" in names:
        n += 1
    ctrl = np.asarray(sub.column("controller").to_pylist())
    nz = np.asarray(sub.column("noise").to_pylist())
    seed = sub.column("seed").to_numpy()
    axis = np.asarray(sub.column("axis").to_pylist())
    k = sub.column("k").to_numpy()
    sample = np.unique(np.char.add(seed.astype(str), np.char.add("/", axis)),
                       return_inverse=True)[1].ravel()
    S, K = int(sample.max()) + 1, int(k.max()) + 1
    errs = [sub.column(f"err_{i}").to_numpy(zero_copy_only=False).astype(float) for i in range(n)]
    norm = np.sqrt(np.sum(np.stack(errs) ** 2, axis=0)) if n else np.zeros(len(k))
    series = [*errs, norm]
    titles = [f"x_{i} - xhat_{i}" for i in range(n)] + ["|x - xhat|"]
    fig, axes = _figure(len(series), len(noises), 4.0, 2.4)
    colors = {c: f"C{i}" for i, c in enumerate(ctrls)}
    spread: dict[str, float] = {}
    for j, noise in enumerate(noises):
        norms = []
        for c in ctrls:
            m = (ctrl == c) & (nz == noise)
            if not np.any(m):
                continue
            for i, y in enumerate(series):
                grid = np.full((S, K), np.nan)
                grid[sample[m], k[m]] = y[m]
                if i == len(series) - 1:
                    norms.append(grid)
                rows = grid[np.any(np.isfinite(grid), axis=1)]
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", RuntimeWarning)
                    med = np.nanmedian(rows, axis=0)
                    lo, hi = np.nanpercentile(rows, [10, 90], axis=0)
                ax = axes[i][j]
                ax.plot(np.arange(K), med, color=colors[c], lw=1.2, label=c)
                ax.fill_between(np.arange(K), lo, hi, color=colors[c], alpha=0.15, lw=0)
        if len(norms) > 1:
            d = np.abs(np.stack(norms[1:]) - norms[0])
            spread[noise] = float(np.nanmax(d)) if np.any(np.isfinite(d)) else math.nan
        for i, t in enumerate(titles):
            ax = axes[i][j]
            ax.set_title(f"{_label(scenario)} / {noise}: {t}", fontsize=8)
            if i == len(series) - 1:
                ax.set_xlabel("k")
                ax.set_yscale("symlog", linthresh=1e-3)
        axes[0][j].legend(fontsize=7)
    fig.savefig(path, dpi=110)
    return spread


def _containment_figure(cont: Mapping[tuple[str, str, str], Sequence[float]],
                        scen: Sequence[str], ctrls: Sequence[str], noises: Sequence[str],
                        path: Path) -> None:
    fig, axes = _figure(1, len(scen), max(4.0, 0.9 * len(ctrls) * len(noises) / 2), 3.0)
    width = 0.8 / max(len(noises), 1)
    for i, s in enumerate(scen):
        ax = axes[0][i]
        for j, nz in enumerate(noises):
            vals = [float(np.nanmean(cont[(s, c, nz)])) if cont.get((s, c, nz)) else math.nan
                    for c in ctrls]
            ax.bar(np.arange(len(ctrls)) + (j - (len(noises) - 1) / 2) * width, vals, width,
                   label=nz)
        ax.set_xticks(range(len(ctrls)))
        ax.set_xticklabels(ctrls, rotation=30, fontsize=8)
        ax.set_ylim(0, 1.05)
        ax.set_title(f"{_label(s)}: mean containment rate", fontsize=9)
        ax.legend(fontsize=7)
    fig.savefig(path, dpi=110)
