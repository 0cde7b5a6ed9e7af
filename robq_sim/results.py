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


def _column_rank(key: str) -> tuple[int, str]:
    for i, name in enumerate(COLUMN_ORDER):
        if name.endswith("_"):
            rest = key[len(name):]
            if key.startswith(name) and rest.replace("_", "").isdigit():
                return (i, "".join(f"{int(t):06d}" for t in rest.split("_")))
        elif key == name:
            return (i, "")
    return (len(COLUMN_ORDER), "")  # plant extras keep their order of appearance


class TrajectoryRecorder:
    """Collects rows (dicts of scalars / small arrays, flattened to x_0, P_0_1, ...) and
    writes them as one Parquet table. Column order is the order of first appearance."""

    def __init__(self) -> None:
        self.columns: dict[str, list[Any]] = {}
        self.rows = 0

    def append(self, row: Mapping[str, Any]) -> None:
        flat: dict[str, Any] = {}
        for key, val in row.items():
            if isinstance(val, np.ndarray):
                if val.ndim == 1:
                    for i, v in enumerate(val):
                        flat[f"{key}_{i}"] = float(v)
                elif val.ndim == 2:
                    for i in range(val.shape[0]):
                        for j in range(val.shape[1]):
                            flat[f"{key}_{i}_{j}"] = float(val[i, j])
                else:
                    raise ValueError(f"{key}: expected at most 2-D, found {val.shape}")
            else:
                flat[key] = val
        for key in flat:
            if key not in self.columns:
                self.columns[key] = [None] * self.rows
        for key, col in self.columns.items():
            col.append(flat.get(key))
        self.rows += 1

    def table(self) -> pa.Table:
        arrays = {}
        for key in sorted(self.columns, key=_column_rank):
            col = self.columns[key]
            sample = next((v for v in col if v is not None), None)
            if isinstance(sample, str):
                arrays[key] = pa.array(col, type=pa.string())
            elif isinstance(sample, (bool, np.bool_)):
                arrays[key] = pa.array([None if v is None else bool(v) for v in col], type=pa.bool_())
            elif isinstance(sample, (int, np.integer)) and not isinstance(sample, bool):
                arrays[key] = pa.array(col, type=pa.int64())
            else:
                arrays[key] = pa.array(
                    [math.nan if v is None else float(v) for v in col], type=pa.float64()
                )
        return pa.table(arrays)

    def write(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(path.suffix + ".tmp")
        pq.write_table(self.table(), tmp)
        tmp.replace(path)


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
