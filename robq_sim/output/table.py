"""The trajectory table (one row per axis and step, Parquet) and the run summary (JSON)."""

from __future__ import annotations

import functools
import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from robq_sim.arrays import Array

__all__ = [
    "TrajectoryRecorder",
    "package_versions",
    "read_trajectory",
    "write_summary",
]


#: The distributions whose versions a summary records (robq-sim and the libraries whose
#: numbers a result depends on).
VERSIONED = ("robq-sim", "numpy", "scipy", "cvxpy", "clarabel", "scs", "pyarrow", "mujoco",
             "dm-control", "example-robot-data", "rerun-sdk")


def package_versions() -> dict[str, str]:
    """Versions of robq-sim and the libraries whose numbers a result depends on (a copy of
    a per-process cache).

    Returns
    -------
    dict
        Distribution name -> version, as ``importlib.metadata.version`` gives it, or
        "not installed".
    """
    return dict(_package_versions())


@functools.lru_cache(maxsize=1)
def _package_versions() -> dict[str, str]:
    found = _scan_versions(VERSIONED)
    out: dict[str, str] = {}
    for pkg in VERSIONED:
        v = found.get(_dist_key(pkg))
        if v is None:  # not in a plain directory of sys.path: importlib.metadata decides
            from importlib import metadata

            try:
                v = metadata.version(pkg)
            except metadata.PackageNotFoundError:
                v = "not installed"
        out[pkg] = v
    return out


def _dist_key(name: str) -> str:
    """A distribution name as importlib.metadata matches it (runs of -_. as one _, lower)."""
    import re

    return re.sub(r"[-_.]+", "_", name).lower()


def _scan_versions(names: Sequence[str]) -> dict[str, str | None]:
    """The ``Version`` header of each distribution's metadata file, taken from the first
    directory of ``sys.path`` that holds its ``.dist-info`` (or ``.egg-info``), as
    importlib.metadata takes it, without parsing every header (a tenth of its time and
    memory). Absent: not found in a plain directory (a zip entry, a custom finder)."""
    import sys

    want = {_dist_key(n) for n in names}
    found: dict[str, str | None] = {}
    for entry in sys.path:
        try:
            children = os.listdir(entry or ".")
        except OSError:
            continue
        for child in children:
            base, ext = os.path.splitext(child.lower())
            key = _dist_key(base.partition("-")[0])
            if ext not in (".dist-info", ".egg-info") or key not in want or key in found:
                continue
            path = os.path.join(entry or ".", child)
            if os.path.isdir(path):
                path = os.path.join(path, "METADATA" if ext == ".dist-info" else "PKG-INFO")
            version = _header_version(path)
            if version is not None:
                found[key] = version
        if len(found) == len(want):
            break
    return found


def _header_version(path: str) -> str | None:
    """The value of the ``Version:`` header of a core-metadata file (None: none, unreadable)."""
    try:
        with open(path, encoding="utf-8", errors="surrogateescape") as fh:
            for line in fh:
                if not line.strip():
                    return None  # the headers end
                if line[:8].lower() == "version:":
                    return line[8:].strip()
    except OSError:
        return None
    return None


#: The table's leading columns, in order (prefix + "_" for indexed families).
COLUMN_ORDER = ("axis", "k", "t", "x_", "y_", "xhat_", "P_", "W_", "V_", "u_", "lambda",
                "cost_bound", "stage_cost", "p", "q", "beta", "contained", "solve_ms", "filter_ms")


@functools.lru_cache(maxsize=4096)
def _column_rank(key: str) -> tuple[int, str]:
    for i, name in enumerate(COLUMN_ORDER):
        if name.endswith("_"):
            rest = key[len(name):]
            if key.startswith(name) and rest.replace("_", "").isdigit():
                return (i, "".join(f"{int(t):06d}" for t in rest.split("_")))
        elif key == name:
            return (i, "")
    return (len(COLUMN_ORDER), "")  # plant extras keep their order of appearance


class _Column:
    """One scalar column: the raw value of every row so far (None where missing; the list
    may be shorter than the table, its tail then missing), converted once when the table
    is built. ``hint`` is the kind of a first value that :meth:`TrajectoryRecorder.truncate`
    cut away (the column keeps the kind that value gave it)."""

    __slots__ = ("hint", "values")

    def __init__(self, rows: int) -> None:
        self.values: list[Any] = [None] * rows
        self.hint: str | None = None


#: Per kind, the types a column of that kind stores as the conversion would (no check)
_FAST_TYPES = {"f": frozenset({float, np.float64, int}), "b": frozenset({bool, np.bool_}),
               "i": frozenset({int, np.int64}), "s": frozenset({str}), "o": frozenset()}
_NONE = type(None)
_INT64 = (-(2**63), 2**63)


def _kind_of(v: Any) -> str:
    """The column kind the first value fixes (the conversion rule of the table)."""
    if isinstance(v, str):
        return "s"
    if isinstance(v, (bool, np.bool_)):
        return "b"
    if isinstance(v, (int, np.integer)):
        return "i"
    return "f"


def _fits(kind: str, v: Any) -> bool:
    """Whether v is stored exactly as the table would convert it in a column of ``kind``."""
    t = type(v)
    if kind == "f":
        return t is float or t is np.float64 or (isinstance(v, (int, float, np.number))
                                                 and not isinstance(v, complex))
    if kind == "b":
        return t is bool or t is np.bool_
    if kind == "i":
        return (t is int and _INT64[0] <= v < _INT64[1]) or isinstance(v, np.signedinteger)
    return t is str


def _first_misfit(kind: str, vals: list[Any]) -> int:
    """Index of the first value (not None) that a column of ``kind`` cannot store as the
    conversion would, or len(vals)."""
    types = set(map(type, vals))
    types.discard(_NONE)
    fast = _FAST_TYPES[kind]
    if types <= fast and not (kind == "i" and int in types and not all(
            _INT64[0] <= v < _INT64[1] for v in vals if type(v) is int)):
        return len(vals)
    for i, v in enumerate(vals):
        if v is not None and not _fits(kind, v):
            return i
    return len(vals)


def _stored(kind: str, v: Any) -> Any:
    """A fitting value as its kind's column holds it, read back as a Python value (None for
    a missing value; a float column reads NaN as missing)."""
    if v is None:
        return None
    if kind == "f":
        x = float(v)
        return None if math.isnan(x) else x
    if kind == "b":
        return bool(v)
    if kind == "i":
        return int(v)
    return v


def _scalar_array(vals: list[Any], hint: str | None) -> pa.Array:
    """One scalar column's Arrow array: the kind of its first value that is not None (str,
    bool, int64, float64: None is null, NaN for a float); from the first value that kind
    cannot hold, the column is kept raw and converted by :func:`_convert`."""
    kind = hint
    if kind is None:
        first = next((v for v in vals if v is not None), None)
        kind = _kind_of(first) if first is not None else None
    if kind is None:
        return pa.array(np.full(len(vals), math.nan), type=pa.float64())
    bad = _first_misfit(kind, vals)
    if bad < len(vals):
        return _convert([_stored(kind, v) for v in vals[:bad]] + vals[bad:], kind)
    if kind == "f":
        return pa.array(np.array([math.nan if v is None else v for v in vals], dtype=np.float64),
                        type=pa.float64())
    if kind == "b":
        return pa.array([None if v is None else bool(v) for v in vals], type=pa.bool_())
    if kind == "i":
        return pa.array([None if v is None else int(v) for v in vals], type=pa.int64())
    return pa.array(vals, type=pa.string())


#: Rows a recorder buffers (numpy blocks and lists of raw values) before it converts them
#: to Arrow columns (8 B per float entry): 8192 rows of paper-example2 are ~10 MiB raw.
CHUNK_ROWS = 8192
#: Rows of converted chunks gathered into one Parquet row group when streaming to a file
#: (~13 MiB of paper-example2 rows: the writer's encoding buffers scale with it).
ROW_GROUP_ROWS = 65536


_F64 = pa.float64()


def _missing(arrow_type: pa.DataType, n: int) -> pa.Array:
    """n missing values of a column of ``arrow_type``: NaN for float64, else null."""
    if pa.types.is_floating(arrow_type):
        return pa.array(np.full(n, math.nan), type=pa.float64())
    return pa.nulls(n, type=arrow_type)


class TrajectoryRecorder:
    """Collects rows (dicts of scalars / small arrays, flattened to x_0, P_0_1, ...) into
    columns and builds one table at the end. Column order: :data:`COLUMN_ORDER`, then the
    order of first appearance.

    The latest rows sit in a buffer (arrays: preallocated numpy blocks, grown by doubling;
    scalars: lists of the raw values); every ``chunk_rows`` rows the buffer is converted to
    Arrow columns and emptied, so the rows held cost about their Arrow size. With
    :meth:`stream_to`, converted rows beyond ``ROW_GROUP_ROWS`` go to a Parquet file as row
    groups and leave memory.

    Conversion (the same as a list of row dicts converted once): an array's entries are
    float64 columns; a scalar column takes the kind of its first value that is not None:
    str, bool, int64 (None is null) or float64 (None is NaN).

    Parameters
    ----------
    capacity : int, optional
        The rows first preallocated in the buffer (grown by doubling up to ``chunk_rows``).
    chunk_rows : int, optional
        The rows buffered before they are converted (None: :data:`CHUNK_ROWS`).
    """

    def __init__(self, capacity: int = 64, chunk_rows: int | None = None) -> None:
        self.rows = 0  # rows in the buffer (see total_rows)
        self._chunk = max(int(CHUNK_ROWS if chunk_rows is None else chunk_rows), 1)
        self._cap = max(min(int(capacity), self._chunk), 1)
        # converted rows: (rows, column -> array; None for a column all missing, kind unknown)
        self._chunks: list[tuple[int, dict[str, pa.Array | None]]] = []
        self._converted = 0  # rows in _chunks
        self._retry = 0  # buffer rows at which a flush that a misfit refused is tried again
        self._array_names: set[str] = set()
        self._types: dict[str, pa.DataType] = {}  # column -> type, once a chunk fixed it
        self._sink: pq.ParquetWriter | None = None
        self._sink_path: Path | None = None
        self._sink_file: Path | None = None  # where the streamed rows are now
        self._sink_rows = 0
        self._sink_schema: pa.Schema | None = None
        self._scalars: dict[str, _Column] = {}
        # (key, shape) -> (flat names, block (capacity, *shape) float64, NaN where not written)
        self._blocks: dict[tuple[str, tuple[int, ...]], tuple[list[str], Array]] = {}
        # key -> (shape, block) of the key's last array: the block a row of the same shape takes
        self._last: dict[str, tuple[tuple[int, ...], Array]] = {}
        # id(keys) -> (keys, the arrays' (position, shape, block), the scalars' (position, list))
        self._plans: dict[int, tuple[tuple[str, ...], tuple[Any, ...], tuple[Any, ...]]] = {}
        # the last shared values' keys and, per key, (array shape, block) or (None, list)
        self._shared_plan: tuple[tuple[str, ...], tuple[Any, ...]] | None = None
        self._order: list[str] = []  # flat names in order of first appearance
        self._seen: set[str] = set()

    @property
    def total_rows(self) -> int:
        """Every row so far: converted, streamed and buffered."""
        return self._sink_rows + self._converted + self.rows

    def _grow(self) -> None:
        cap = self._cap * 2
        for key, (names, block) in self._blocks.items():
            nb = np.full((cap, *block.shape[1:]), math.nan)
            nb[: self._cap] = block
            self._blocks[key] = (names, nb)
        self._last.clear()
        self._plans.clear()
        self._shared_plan = None
        self._cap = cap

    def _name(self, name: str) -> None:
        if name not in self._seen:
            self._seen.add(name)
            self._order.append(name)

    def _block(self, key: str, val: Array) -> Array:
        entry = self._blocks.get((key, val.shape))
        if entry is None:
            shape = val.shape
            if val.ndim == 1:
                names = [f"{key}_{i}" for i in range(shape[0])]
            elif val.ndim == 2:
                names = [f"{key}_{i}_{j}" for i in range(shape[0]) for j in range(shape[1])]
            else:
                raise ValueError(f"{key}: expected at most 2-D, found {val.shape}")
            for nm in names:
                if nm in self._scalars:
                    raise ValueError(f"{key}: column {nm!r} is also a scalar column")
                self._name(nm)
            self._array_names.update(names)
            entry = (names, np.full((self._cap, *shape), math.nan))
            self._blocks[(key, shape)] = entry
        self._last[key] = (val.shape, entry[1])
        return entry[1]

    def _scalar(self, key: str) -> _Column:
        if key in self._array_names:
            raise ValueError(f"{key}: column {key!r} is also an array entry")
        self._name(key)
        col = self._scalars[key] = _Column(self.rows)
        return col

    def append(self, row: Mapping[str, Any]) -> None:
        """Append one row (column name -> scalar or array of at most 2 dimensions).

        Parameters
        ----------
        row : mapping
            The row's values.

        Raises
        ------
        ValueError
            For an array of more than 2 dimensions, or a name that is both a scalar column
            and an array's entry.
        """
        if self.rows >= self._chunk:
            self._maybe_flush()
        r = self.rows
        if r == self._cap:
            self._grow()
        last = self._last
        scalars = self._scalars
        for key, val in row.items():
            if isinstance(val, np.ndarray):
                slot = last.get(key)
                if slot is not None and slot[0] == val.shape:
                    slot[1][r] = val
                else:
                    self._block(key, val)[r] = val
                continue
            col = scalars.get(key)
            if col is None:
                col = self._scalar(key)
            vals = col.values
            have = len(vals)
            if have != r:
                if have < r:  # rows without this key
                    vals.extend([None] * (r - have))
                else:  # a row cut short while it was being appended
                    del vals[r:]
            vals.append(val)
        self.rows = r + 1

    def append_rows(self, rows: Sequence[Mapping[str, Any]], shared: Mapping[str, Any]) -> None:
        """Append each of ``rows`` with the values ``shared`` after its own (the same table
        as appending ``{**row, **shared}`` row by row): a value shared by the rows (a
        plant's extras, one per step) is stored for all of them at once."""
        if not rows:
            return
        if self.rows and self.rows + len(rows) > self._chunk:
            self._maybe_flush()
        if not shared or any(not shared.keys().isdisjoint(row) for row in rows):
            for row in rows:
                self.append({**row, **shared})
            return
        r0, n = self.rows, len(rows)
        self.append(rows[0])  # its names first, then the shared ones: the order of appearance
        self._put_shared(shared, r0, n)
        for row in rows[1:]:  # the shared columns are not in these rows: append leaves them
            self.append(row)

    def append_layout(self, keys: tuple[str, ...], rows: Sequence[Sequence[Any]],
                      shared: Mapping[str, Any]) -> None:
        """:meth:`append_rows` of the rows ``dict(zip(keys, values))`` for each ``values``
        of ``rows`` (``keys`` distinct, the same tuple object from call to call): where
        each key's value has the kind and shape it had in the last row of that layout, it
        is stored without looking the column up again."""
        n = len(rows)
        if not n:
            return
        if shared and not shared.keys().isdisjoint(keys):
            self.append_rows([dict(zip(keys, vals, strict=True)) for vals in rows], shared)
            return
        if self.rows and self.rows + n > self._chunk:
            self._maybe_flush()
        r0 = self.rows
        while self._cap < r0 + n:  # the whole step fits: no block moves inside it
            self._grow()
        self._append_values(keys, rows[0])
        if shared:
            self._put_shared(shared, r0, n)
        for vals in rows[1:]:
            self._append_values(keys, vals)

    def reserve(self, n: int) -> int:
        """Make room for ``n`` more rows as :meth:`append_layout` does before a step's rows
        (a full buffer converted, a short one grown), without adding them.

        Parameters
        ----------
        n : int
            The rows about to be written (:meth:`commit` counts them).

        Returns
        -------
        int
            The buffer index of the first of them.
        """
        if self.rows and self.rows + n > self._chunk:
            self._maybe_flush()
        r0 = self.rows
        while self._cap < r0 + n:
            self._grow()
        return r0

    def steps_that_fit(self, n: int, steps: int) -> int:
        """How many of ``steps`` steps of ``n`` rows each go into the buffer from now on
        before :meth:`reserve` of a later one would convert it (at least 1: the next one,
        for which :meth:`reserve` was called).

        Parameters
        ----------
        n : int
            The rows of a step.
        steps : int
            The steps to place.

        Returns
        -------
        int
            The steps appended before the next conversion is tried.
        """
        rows = self.rows + n
        m = 1
        while m < steps and not (rows + n > self._chunk and rows >= self._retry):
            m += 1
            rows += n
        return m

    def grow_to(self, rows: int) -> None:
        """Grow the buffer (by doubling, as appends do) until it holds ``rows`` rows.

        Parameters
        ----------
        rows : int
            The rows it must hold.
        """
        while self._cap < rows:
            self._grow()

    @property
    def capacity(self) -> int:
        """The rows the buffer's blocks hold now (they are replaced when it grows)."""
        return self._cap

    def block_of(self, key: str, shape: tuple[int, ...]) -> Array | None:
        """The block (capacity, *shape) that a row's array of ``key`` and ``shape`` is
        stored in (``block[row] = value``; NaN where not written), or None when there is
        none yet. A block is replaced when the buffer grows (:attr:`capacity`).

        Parameters
        ----------
        key : str
            The array's column prefix.
        shape : tuple of int
            Its shape.

        Returns
        -------
        ndarray or None
            The block.
        """
        entry = self._blocks.get((key, shape))
        return None if entry is None else entry[1]

    def column_of(self, key: str) -> list[Any] | None:
        """The raw values of the scalar column ``key`` (a row's value is appended when the
        list holds the buffer's rows before it), or None when there is no such column.

        Parameters
        ----------
        key : str
            The column.

        Returns
        -------
        list or None
            The column's values.
        """
        col = self._scalars.get(key)
        return None if col is None else col.values

    def commit(self, n: int) -> None:
        """Count ``n`` rows written from :meth:`reserve`'s index into the stores of
        :meth:`block_of` and :meth:`column_of` (every column of the layout written for each
        row; shared values through :meth:`put_shared`).

        Parameters
        ----------
        n : int
            The rows written.
        """
        self.rows += n

    def put_shared(self, shared: Mapping[str, Any], r0: int, n: int) -> None:
        """Store ``shared`` for the rows r0 .. r0 + n - 1, as :meth:`append_layout` stores a
        step's shared values (its columns other than the rows' own).

        Parameters
        ----------
        shared : mapping
            Column -> value (scalar or array).
        r0, n : int
            The first row and the number of rows.
        """
        self._put_shared(shared, r0, n)

    def _append_values(self, keys: tuple[str, ...], values: Sequence[Any]) -> None:
        """One row of a layout (:meth:`append_layout`); the row's columns exist after the
        first row of the layout, which the general :meth:`append` stores. The layout's
        plan: its arrays (position, shape, block) and its scalars (position, list)."""
        r = self.rows
        entry = self._plans.get(id(keys))
        if r < self._cap and entry is not None and entry[0] is keys and len(values) == len(keys):
            ndarray = np.ndarray
            for i, shape, block in entry[1]:
                v = values[i]
                if type(v) is not ndarray or v.shape != shape:
                    break  # a value of another kind or shape: the general path stores the row
                block[r] = v
            else:
                for i, store in entry[2]:
                    v = values[i]
                    if isinstance(v, ndarray):
                        break
                    if len(store) != r:
                        if len(store) < r:
                            store.extend([None] * (r - len(store)))
                        else:
                            del store[r:]
                    store.append(v)
                else:
                    self.rows = r + 1
                    return
        self.append(dict(zip(keys, values, strict=True)))
        arrays: list[tuple[int, tuple[int, ...], Array]] = []
        scalars: list[tuple[int, list[Any]]] = []
        for i, (key, v) in enumerate(zip(keys, values, strict=True)):
            if isinstance(v, np.ndarray):
                shape, block = self._last[key]
                arrays.append((i, shape, block))
            else:
                scalars.append((i, self._scalars[key].values))
        self._plans[id(keys)] = (keys, tuple(arrays), tuple(scalars))

    def _put_shared(self, shared: Mapping[str, Any], r0: int, n: int) -> None:
        """Store ``shared`` for rows r0 .. r0 + n - 1 (their own columns are other ones)."""
        while self._cap < r0 + n:
            self._grow()
        keys = tuple(shared)
        plan = self._shared_plan
        if plan is not None and plan[0] == keys:  # the columns of the last call's values
            ndarray = np.ndarray
            for (shape, store), val in zip(plan[1], shared.values(), strict=True):
                if shape is None:
                    if isinstance(val, ndarray):
                        break
                    if len(store) != r0:
                        if len(store) < r0:
                            store.extend([None] * (r0 - len(store)))
                        else:
                            del store[r0:]
                    store.extend([val] * n)
                elif type(val) is ndarray and val.shape == shape:
                    store[r0:r0 + n] = val
                else:
                    break  # another kind or shape: the general path stores them all
            else:
                return
        last = self._last
        scalars = self._scalars
        stores: list[tuple[tuple[int, ...] | None, Any]] = []
        for key, val in shared.items():
            if isinstance(val, np.ndarray):
                slot = last.get(key)
                block = slot[1] if slot is not None and slot[0] == val.shape else self._block(key, val)
                block[r0:r0 + n] = val
                stores.append((val.shape, block))
                continue
            col = scalars.get(key)
            if col is None:
                col = self._scalar(key)
            vals = col.values
            if len(vals) != r0:
                if len(vals) < r0:
                    vals.extend([None] * (r0 - len(vals)))
                else:
                    del vals[r0:]
            vals.extend([val] * n)
            stores.append((None, vals))
        self._shared_plan = (keys, tuple(stores))

    def truncate(self, rows: int) -> None:
        """Keep the first ``rows`` rows of the buffer (the rest, including a row cut short
        while it was being appended, is cleared as if never written).

        Parameters
        ----------
        rows : int
            The buffered rows to keep (:attr:`rows` counts them; rows already converted
            stay).
        """
        keep = max(0, min(int(rows), self._cap))
        for col in self._scalars.values():
            vals = col.values
            if col.hint is None and len(vals) > keep and all(v is None for v in vals[:keep]):
                cut = next((v for v in vals[keep:] if v is not None), None)
                if cut is not None:  # the kind the cut value fixed stays the column's
                    col.hint = _kind_of(cut)
            del vals[keep:]
        for _, block in self._blocks.values():
            block[keep:] = math.nan
        self.rows = min(self.rows, keep)

    def _maybe_flush(self) -> None:
        if self.rows >= self._retry and not self.flush():
            self._retry = 2 * self.rows  # a misfit stays in the buffer: retry after doubling

    def flush(self) -> bool:
        """Convert the buffered rows to Arrow columns and empty the buffer.

        Returns
        -------
        bool
            False when a scalar column holds a value its kind cannot store as the
            conversion would (the rows then stay raw until the table is built).
        """
        n = self.rows
        if n == 0:
            return True
        kinds: dict[str, str | None] = {}
        for key, col in self._scalars.items():
            vals = col.values
            if len(vals) > n:
                del vals[n:]
            kind = col.hint
            if kind is None:
                first = next((v for v in vals if v is not None), None)
                kind = _kind_of(first) if first is not None else None
            if kind is not None and _first_misfit(kind, vals) < len(vals):
                return False
            kinds[key] = kind
        arrays: dict[str, pa.Array | None] = dict(self._arrays())
        for key, kind in kinds.items():
            if kind is None:
                arrays[key] = None  # all missing so far: typed when the column's kind is known
            else:
                self._types.setdefault(key, arrays[key].type)  # type: ignore[union-attr]
        for names, _ in self._blocks.values():
            for nm in names:
                self._types.setdefault(nm, pa.float64())
        self._chunks.append((n, arrays))
        self._converted += n
        for key, col in self._scalars.items():  # emptied in place: the layouts' plans hold them
            col.values.clear()
            col.hint = kinds[key]
        for _, block in self._blocks.values():
            block[:n] = math.nan
        self.rows = 0
        self._retry = 0
        if self._sink_path is not None and self._converted >= ROW_GROUP_ROWS:
            self._write_chunks()
        return True

    def _column_names(self) -> list[str]:
        return sorted(self._order, key=_column_rank)

    def _chunk_table(self, chunks: Sequence[tuple[int, Mapping[str, pa.Array | None]]],
                     names: Sequence[str]) -> pa.Table:
        """The converted chunks as one table of ``names`` (missing values typed); one chunk
        is the table of its arrays as they are (no chunked arrays to build)."""
        types = self._types
        if len(chunks) == 1:
            n, arrays = chunks[0]
            one = []
            for nm in names:
                t = types.get(nm, _F64)
                a = arrays.get(nm)
                if a is None:
                    a = _missing(t, n)
                elif a.type != t:
                    a = a.cast(t)
                one.append(a)
            return pa.Table.from_arrays(one, names=list(names))
        cols = []
        for nm in names:
            t = types.get(nm, _F64)
            parts = []
            for n, arrays in chunks:
                a = arrays.get(nm)
                if a is None:
                    a = _missing(t, n)
                elif a.type != t:
                    a = a.cast(t)
                parts.append(a)
            cols.append(pa.chunked_array(parts, type=t))
        return pa.table(dict(zip(names, cols, strict=True)))

    @property
    def streaming(self) -> bool:
        """True once rows went to the stream's file (:meth:`stream_to`)."""
        return self._sink_file is not None

    def stream_to(self, path: Path) -> None:
        """Write the converted rows to the Parquet file ``path`` as row groups of
        :data:`ROW_GROUP_ROWS` rows once that many are converted (from now on).

        Parameters
        ----------
        path : pathlib.Path
            The file (written to a fresh ``.NAME.<random>.tmp`` beside it, moved to
            ``path`` by :meth:`write`).
        """
        self._sink_path = path

    def _tmp(self, path: Path) -> Path:
        """A fresh file beside ``path`` for the stream (created exclusively: never a path
        a symlink already holds), named as rundir's leftovers are (``.NAME.<random>.tmp``)."""
        from robq_sim.output.rundir import FILE_MODE, temp_beside

        fd, tmp = temp_beside(path)
        os.close(fd)
        os.chmod(tmp, FILE_MODE)  # the mode open() would give, not mkstemp's 0600
        return Path(tmp)

    def _write_chunks(self) -> None:
        """The converted chunks to the stream's file; they leave memory."""
        assert self._sink_path is not None
        names = self._column_names()
        table = self._chunk_table(self._chunks, names)
        if self._sink is None:
            self._sink_path.parent.mkdir(parents=True, exist_ok=True)
            self._sink_schema = table.schema
            self._sink_file = self._tmp(self._sink_path)
            self._sink = pq.ParquetWriter(self._sink_file, table.schema)
        elif table.schema != self._sink_schema:
            return  # a new column or kind: kept in memory; write() merges the file back
        self._sink.write_table(table, row_group_size=ROW_GROUP_ROWS)
        self._sink_rows += self._converted
        self._chunks.clear()
        self._converted = 0

    def _arrays(self) -> dict[str, pa.Array]:
        n = self.rows
        out: dict[str, pa.Array] = {}
        for key, col in self._scalars.items():
            vals = col.values[:n]
            if len(vals) < n:
                vals = vals + [None] * (n - len(vals))
            out[key] = _scalar_array(vals, col.hint)
        flat: dict[str, Array] = {}
        for names, block in self._blocks.values():
            cols = block[:n].reshape(n, -1)
            for i, nm in enumerate(names):
                have = flat.get(nm)
                if have is None:
                    flat[nm] = cols[:, i].copy()
                else:  # the same name from an array of another shape: its rows are NaN here
                    np.copyto(have, cols[:, i], where=np.isnan(have))
        for nm, column in flat.items():
            out[nm] = pa.array(column, type=pa.float64())
        return out

    def _memory_table(self) -> pa.Table:
        """The converted chunks and the buffer (not the streamed rows), one chunk each."""
        names = self._column_names()
        chunks: list[tuple[int, Mapping[str, pa.Array | None]]] = list(self._chunks)
        if self.rows:
            buf = self._arrays()
            for nm, a in buf.items():
                self._types.setdefault(nm, a.type)
            chunks.append((self.rows, buf))
        return self._chunk_table(chunks, names)

    def table(self) -> pa.Table:
        """The table of every row so far (streamed rows read back from the file).

        Returns
        -------
        pyarrow.Table
            One contiguous chunk per column.
        """
        mem = self._memory_table()
        streamed = self._streamed_table(mem.schema)
        if streamed is not None:
            mem = pa.concat_tables([streamed, mem])
        return mem.combine_chunks()

    def _streamed_table(self, schema: pa.Schema) -> pa.Table | None:
        """The file's rows as columns of ``schema`` (a column the file lacks, or that was
        all missing when it was written, is missing there)."""
        if self._sink_file is None or not self._sink_rows:
            return None
        if self._sink is not None:
            self._sink.close()
            self._sink = None
        t = pq.read_table(self._sink_file)
        cols = []
        for f in schema:
            if f.name in t.column_names and t.schema.field(f.name).type == f.type:
                cols.append(t.column(f.name))
            else:
                cols.append(pa.chunked_array([_missing(f.type, t.num_rows)], type=f.type))
        return pa.table(dict(zip(schema.names, cols, strict=True)))

    def write(self, path: Path) -> None:
        """Write every row to the Parquet file ``path``, atomically and never through a symlink.

        Parameters
        ----------
        path : pathlib.Path
            The file.
        """
        from robq_sim.output.rundir import write_file

        path.parent.mkdir(parents=True, exist_ok=True)
        if self._sink is not None and path == self._sink_path:
            tmp = self._sink_file
            assert tmp is not None
            mem = self._memory_table()
            if mem.schema == self._sink_schema:  # the rest as the last row groups
                if mem.num_rows:
                    self._sink.write_table(mem, row_group_size=ROW_GROUP_ROWS)
                self._sink.close()
                self._sink = None
                tmp.replace(path)
                self._sink_file = path
                self._chunks.clear()
                self._converted = 0
                self._sink_rows += mem.num_rows
                self.truncate(0)
                return
        streamed = self._sink_file
        table = self.table()
        write_file(path, lambda fh: pq.write_table(table, fh))
        if streamed is not None:  # every row is in path now: it is the stream's file
            if streamed != path and streamed.exists():
                streamed.unlink()
            self._sink_file = path
            self._sink_rows = table.num_rows
            self._chunks.clear()
            self._converted = 0
            self.truncate(0)


def _convert(col: list[Any], kind: str) -> pa.Array:
    """A column of raw values (None where missing) by its kind (of its first value)."""
    if kind == "s":
        return pa.array(col, type=pa.string())
    if kind == "b":
        return pa.array([None if v is None else bool(v) for v in col], type=pa.bool_())
    if kind == "i":
        return pa.array(col, type=pa.int64())
    return pa.array([math.nan if v is None else float(v) for v in col], type=pa.float64())


def read_trajectory(path: str | Path) -> pa.Table:
    """Read ``trajectory.parquet`` (a run directory or the file)."""
    p = Path(path)
    if p.is_dir():
        p = p / "trajectory.parquet"
    return pq.read_table(p)


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None if math.isnan(obj) else ("inf" if obj > 0 else "-inf")
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    return obj


def write_summary(path: Path, summary: Mapping[str, Any]) -> None:
    from robq_sim.output.rundir import write_text

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_text(path, json.dumps(_jsonable(summary), indent=2) + "\n")
