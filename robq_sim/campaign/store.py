"""The campaign store: Parquet dataset directories of atomically written part files.

Storage (``DIR`` = the campaign directory), chosen so that ``kill -9`` at any moment
loses no finished run and leaves no corrupt file:

- ``DIR/results.parquet/``: a Parquet *dataset directory* of ``part-NNNNN.parquet``
  files, one row per run (key ``scenario, controller, noise, seed``; ``status`` is "ok"
  or the error text; J_o, containment, estimation errors, max lambda, median solve time
  in ms, steps, backend, solver, wall_s in s). Each part is written to a hidden
  ``.part-NNNNN.parquet.<random>.tmp``, fsync'ed and renamed (atomic on POSIX); readers ignore
  dot-files, so a part is either complete or absent. Runs are appended as they finish.
  At the end the parts are compacted into one (new part first, old parts removed after;
  duplicates in between are harmless because readers keep the last row of each key).
- ``DIR/steps.parquet/``: the same layout, one row per run, axis and step k:
  ``err_i = x_i - xhat_i``, ``stage_cost``, ``contained``, and what rechecks them from the
  store alone (``robq-sim verify DIR``): the set's shape ``P_i_j`` and the recorded
  ``cost_bound`` (:data:`RECHECK_COLUMNS`). A run's steps part is written before its
  results row, so a results row always has its steps.
- ``DIR/campaign.json``: the spec and one entry per invocation (runs executed/skipped).

Read with :func:`read_results` / :func:`read_steps` (or ``pyarrow.parquet.read_table(DIR /
"results.parquet")``).
"""

from __future__ import annotations

import contextlib
import json
import os
import warnings
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from robq_sim.campaign.spec import Key
from robq_sim.output.rundir import write_file

__all__ = [
    "KEY_COLUMNS",
    "METRIC_COLUMNS",
    "RECHECK_COLUMNS",
    "RESULT_SCHEMA",
    "PartStore",
    "RunWriter",
    "add_recheck_columns",
    "compact",
    "key_list",
    "read_results",
    "read_steps",
    "write_json",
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

#: The steps columns kept so that containment and the bound can be rechecked from the
#: store alone: P_i_j (the set's shape, n x n per row) and cost_bound (NaN for laws
#: without a bound). n = 2 adds 5 float64 columns to the 3 + n numeric ones.
RECHECK_COLUMNS = ("P_i_j", "cost_bound")


def add_recheck_columns(cols: dict[str, Any], table: pa.Table, n: int) -> None:
    """Add :data:`RECHECK_COLUMNS` of a run's trajectory ``table`` (n states) to ``cols``."""
    names = table.column_names
    for i in range(n):
        for j in range(n):
            c = f"P_{i}_{j}"
            if c in names:
                cols[c] = table.column(c).to_numpy().astype(np.float64)
    if "cost_bound" in names:
        cols["cost_bound"] = table.column("cost_bound").to_numpy().astype(np.float64)


#: The per-run metrics of a results row (NaN when the run failed).
METRIC_COLUMNS = ("J_o", "containment_rate", "mean_estimation_error", "max_estimation_error",
                  "max_lambda", "median_solve_ms")


class PartStore:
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
        return write_file(final, lambda fh: pq.write_table(table, fh), fsync=True)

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
    """Make a directory's renames and unlinks durable (best effort: not every OS allows it)."""
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def key_list(table: pa.Table) -> list[Key]:
    """The (scenario, controller, noise, seed) of every row of ``table``, in row order."""
    cols = [table.column(c).to_pylist() for c in KEY_COLUMNS]
    return [(a, b, c, int(d)) for a, b, c, d in zip(*cols, strict=True)]


def read_results(campaign_dir: str | Path) -> pa.Table:
    """The results table of a campaign directory (one row per key: the last written).

    Parameters
    ----------
    campaign_dir : str or pathlib.Path
        The campaign's ``--out`` directory.

    Returns
    -------
    pyarrow.Table
        One row per (scenario, controller, noise, seed): status, J_o, containment, ...
        (empty when nothing is stored).
    """
    store_dir = Path(campaign_dir) / "results.parquet"
    table = PartStore(store_dir).read() if store_dir.is_dir() else None
    if table is None:
        return RESULT_SCHEMA.empty_table()
    keys = key_list(table)
    last = {k: i for i, k in enumerate(keys)}
    table = table.take(pa.array(sorted(last.values()), pa.int64())).drop_columns(["_part"])
    return table.cast(RESULT_SCHEMA) if table.schema.names == RESULT_SCHEMA.names else table


def read_steps(campaign_dir: str | Path) -> pa.Table:
    """The per-step table of a campaign (err_i = x_i - xhat_i, stage_cost, contained).

    For a key written more than once, only its last part's rows.

    Parameters
    ----------
    campaign_dir : str or pathlib.Path
        The campaign's ``--out`` directory.

    Returns
    -------
    pyarrow.Table
        One row per run and step (empty when nothing is stored).
    """
    store_dir = Path(campaign_dir) / "steps.parquet"
    table = PartStore(store_dir).read() if store_dir.is_dir() else None
    if table is None:
        return pa.table({c: pa.array([], t) for c, t in zip(
            KEY_COLUMNS, (pa.string(), pa.string(), pa.string(), pa.int64()), strict=True)})
    ids = table.select([*KEY_COLUMNS, "_part"])
    if (ids.group_by([*KEY_COLUMNS, "_part"]).aggregate([]).num_rows
            == ids.group_by(list(KEY_COLUMNS)).aggregate([]).num_rows):
        return table.drop_columns(["_part"])  # no key in two parts: every row is kept
    keys = key_list(table)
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
        store = PartStore(root / name)
        if len(store.parts()) > 1:
            store.rewrite(reader(root))


def write_json(path: Path, doc: Mapping[str, Any]) -> None:
    """Write ``doc`` as JSON to ``path`` atomically (hidden temporary file, fsync, rename)."""
    text = json.dumps(doc, indent=2, default=str)
    write_file(path, lambda fh: fh.write(text.encode("utf-8")), fsync=True)


def _results_table(rows: Iterable[Mapping[str, Any]]) -> pa.Table:
    return pa.Table.from_pylist([dict(r) for r in rows], schema=RESULT_SCHEMA)


def _same_layout(cols: Sequence[Mapping[str, Any]]) -> bool:
    """Whether every run has the same columns, in the same order, each of one kind (a list,
    or a numpy array of one dtype) across the runs."""
    first = cols[0]
    names = list(first)
    kinds = [(type(v), getattr(v, "dtype", None)) for v in first.values()]
    return all(list(c) == names
               and all((type(v), getattr(v, "dtype", None)) == k
                       for v, k in zip(c.values(), kinds, strict=True))
               for c in cols[1:])


def _steps_table(cols: Sequence[Mapping[str, Any]]) -> pa.Table:
    """The runs' steps columns as one table: joined column by column when every run has
    the same layout (one conversion to Arrow, the same values and types as a table per run
    concatenated), else a table per run, concatenated with the columns promoted."""
    if cols and _same_layout(cols):
        joined: dict[str, Any] = {}
        for name, v in cols[0].items():
            if isinstance(v, np.ndarray):
                joined[name] = np.concatenate([c[name] for c in cols])
            else:
                joined[name] = [x for c in cols for x in c[name]]
        return pa.table(joined)
    return pa.concat_tables([pa.table(dict(c)) for c in cols], promote_options="default")


class RunWriter:
    """Appends finished runs to both datasets (steps first), once per key."""

    def __init__(self, root: Path) -> None:
        self.results = PartStore(root / "results.parquet")
        self.steps = PartStore(root / "steps.parquet")
        self.written: set[Key] = set()
        #: runs written with a status other than "ok"
        self.failed = 0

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
        self.failed += sum(1 for r, _ in fresh.values() if r["status"] != "ok")
        return len(fresh)

