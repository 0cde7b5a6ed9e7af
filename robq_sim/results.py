"""The trajectory table (one row per axis and step, Parquet) and the run summary (JSON)."""

from __future__ import annotations

import functools
import json
import math
from collections.abc import Mapping
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from numpy.typing import NDArray

Array = NDArray[np.float64]

__all__ = [
    "TrajectoryRecorder",
    "package_versions",
    "read_trajectory",
    "write_summary",
]


def package_versions() -> dict[str, str]:
    """Versions of robq-sim and the libraries whose numbers a result depends on (a copy of
    a per-process cache: reading package metadata costs ~6 ms, half a short run)."""
    return dict(_package_versions())


@functools.lru_cache(maxsize=1)
def _package_versions() -> dict[str, str]:
    out: dict[str, str] = {}
    for pkg in ("robq-sim", "numpy", "scipy", "cvxpy", "clarabel", "scs", "pyarrow", "mujoco",
                "dm-control", "example-robot-data", "rerun-sdk"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "not installed"
    return out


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
    """One scalar column: values in a preallocated array of its kind ("f" float64, NaN
    for a missing value; "b" bool, "i" int64, "s" str, each with a validity mask; "o" a
    list of the raw values, for a column whose values do not share one kind). ``kind`` is
    None until the first value that is not None."""

    __slots__ = ("data", "fast", "kind", "valid")

    def __init__(self) -> None:
        self.kind: str | None = None
        self.data: Any = None
        self.valid: NDArray[np.bool_] | None = None
        self.fast: frozenset[type] = frozenset()  # types stored without a check


_KIND_DTYPES = {"f": np.float64, "b": np.bool_, "i": np.int64, "s": object}
#: Per kind, the types a column of that kind stores as the conversion would (no check)
_FAST_TYPES = {"f": frozenset({float, np.float64, int}), "b": frozenset({bool, np.bool_}),
               "i": frozenset({int, np.int64}), "s": frozenset({str}), "o": frozenset()}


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
        return (t is int and -(2**63) <= v < 2**63) or isinstance(v, np.signedinteger)
    return t is str


class TrajectoryRecorder:
    """Collects rows (dicts of scalars / small arrays, flattened to x_0, P_0_1, ...) into
    preallocated columns (numpy arrays, grown by doubling) and builds one Parquet table at
    the end. Column order: :data:`COLUMN_ORDER`, then the order of first appearance.

    Conversion (the same as a list of row dicts converted once): an array's entries are
    float64 columns; a scalar column takes the kind of its first value that is not None:
    str, bool, int64 (None is null) or float64 (None is NaN)."""

    def __init__(self, capacity: int = 64) -> None:
        self.rows = 0
        self._cap = max(int(capacity), 1)
        self._scalars: dict[str, _Column] = {}
        # (key, shape) -> (flat names, block (capacity, *shape) float64, NaN where not written)
        self._blocks: dict[tuple[str, tuple[int, ...]], tuple[list[str], Array]] = {}
        self._order: list[str] = []  # flat names in order of first appearance
        self._seen: set[str] = set()

    def _grow(self) -> None:
        cap = self._cap * 2
        for col in self._scalars.values():
            if col.kind == "o":
                col.data.extend([None] * (cap - self._cap))
            elif col.kind is not None:
                data = np.empty(cap, dtype=col.data.dtype)
                data[: self._cap] = col.data
                if col.kind == "f":
                    data[self._cap:] = math.nan
                col.data = data
                if col.valid is not None:
                    valid = np.zeros(cap, dtype=bool)
                    valid[: self._cap] = col.valid
                    col.valid = valid
        for key, (names, block) in self._blocks.items():
            nb = np.full((cap, *block.shape[1:]), math.nan)
            nb[: self._cap] = block
            self._blocks[key] = (names, nb)
        self._cap = cap

    def _name(self, name: str) -> None:
        if name not in self._seen:
            self._seen.add(name)
            self._order.append(name)

    def _block(self, key: str, val: Array) -> Array:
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
        block = np.full((self._cap, *shape), math.nan)
        self._blocks[(key, shape)] = (names, block)
        return block

    def _scalar(self, key: str) -> _Column:
        if any(key in names for names, _ in self._blocks.values()):
            raise ValueError(f"{key}: column {key!r} is also an array entry")
        self._name(key)
        col = self._scalars[key] = _Column()
        return col

    def append(self, row: Mapping[str, Any]) -> None:
        r = self.rows
        if r == self._cap:
            self._grow()
        blocks = self._blocks
        scalars = self._scalars
        for key, val in row.items():
            if isinstance(val, np.ndarray):
                entry = blocks.get((key, val.shape))
                block = self._block(key, val) if entry is None else entry[1]
                block[r] = val
                continue
            col = scalars.get(key)
            if col is None:
                col = self._scalar(key)
            if val is None:
                continue
            if type(val) in col.fast:
                try:
                    col.data[r] = val
                except OverflowError:  # an int beyond int64: kept raw
                    self._to_objects(col)
                    col.data[r] = val
                    continue
                if col.valid is not None:
                    col.valid[r] = True
                continue
            self._slow(col, r, val)
        self.rows = r + 1

    def _slow(self, col: _Column, r: int, val: Any) -> None:
        """Store a value whose type is not one the column takes without a check."""
        kind = col.kind
        if kind is None:
            kind = col.kind = _kind_of(val)
            col.fast = _FAST_TYPES[kind]
            col.data = np.empty(self._cap, dtype=_KIND_DTYPES[kind])
            if kind == "f":
                col.data[:] = math.nan
            else:
                col.valid = np.zeros(self._cap, dtype=bool)
        if kind == "o" or not _fits(kind, val):
            self._to_objects(col)
            col.data[r] = val
            return
        col.data[r] = val
        if col.valid is not None:
            col.valid[r] = True

    def truncate(self, rows: int) -> None:
        """Keep the first ``rows`` rows (the rest, including a row cut short while it was
        being appended, is cleared as if never written)."""
        keep = max(0, min(int(rows), self._cap))
        for col in self._scalars.values():
            if col.kind == "o":
                col.data[keep:] = [None] * (len(col.data) - keep)
            elif col.kind is not None:
                if col.kind == "f":
                    col.data[keep:] = math.nan
                if col.valid is not None:
                    col.valid[keep:] = False
        for _, block in self._blocks.values():
            block[keep:] = math.nan
        self.rows = min(self.rows, keep)

    def _to_objects(self, col: _Column) -> None:
        """Keep a column of mixed kinds as its raw values (None where missing)."""
        if col.kind == "o":
            return
        data = col.data
        if col.kind == "f":
            raw: list[Any] = [None if math.isnan(v) else v for v in data.tolist()]
        else:
            assert col.valid is not None
            raw = [v if ok else None for v, ok in zip(data.tolist(), col.valid.tolist(), strict=True)]
        col.kind, col.data, col.valid, col.fast = "o", raw, None, _FAST_TYPES["o"]

    def _arrays(self) -> dict[str, pa.Array]:
        n = self.rows
        out: dict[str, pa.Array] = {}
        for key, col in self._scalars.items():
            kind = col.kind
            if kind is None:
                out[key] = pa.array(np.full(n, math.nan), type=pa.float64())
            elif kind == "f":
                out[key] = pa.array(col.data[:n], type=pa.float64())
            elif kind == "o":
                out[key] = _convert(col.data[:n])
            else:
                assert col.valid is not None
                mask = ~col.valid[:n]
                typ = {"b": pa.bool_(), "i": pa.int64(), "s": pa.string()}[kind]
                vals = col.data[:n]
                if kind == "s":
                    out[key] = pa.array(vals.tolist(), type=typ, mask=mask)
                else:
                    out[key] = pa.array(vals, type=typ, mask=mask if mask.any() else None)
        flat: dict[str, Array] = {}
        for names, block in self._blocks.values():
            cols = block[:n].reshape(n, -1)
            for i, nm in enumerate(names):
                have = flat.get(nm)
                if have is None:
                    flat[nm] = cols[:, i].copy()
                else:  # the same name from an array of another shape: its rows are NaN here
                    np.copyto(have, cols[:, i], where=np.isnan(have))
        for nm, vals in flat.items():
            out[nm] = pa.array(vals, type=pa.float64())
        return out

    def table(self) -> pa.Table:
        arrays = self._arrays()
        return pa.table({key: arrays[key] for key in sorted(self._order, key=_column_rank)})

    def write(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(path.suffix + ".tmp")
        pq.write_table(self.table(), tmp)
        tmp.replace(path)


def _convert(col: list[Any]) -> pa.Array:
    """A column of raw values (None where missing) by the kind of its first value."""
    sample = next((v for v in col if v is not None), None)
    if isinstance(sample, str):
        return pa.array(col, type=pa.string())
    if isinstance(sample, (bool, np.bool_)):
        return pa.array([None if v is None else bool(v) for v in col], type=pa.bool_())
    if isinstance(sample, (int, np.integer)) and not isinstance(sample, bool):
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
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(_jsonable(summary), indent=2) + "\n")
    tmp.replace(path)
