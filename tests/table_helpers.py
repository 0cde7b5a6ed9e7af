"""What the tests on trajectory tables share: two tables (or columns), or two results'
fields, compared bit for bit, and one column of a saved run's table rewritten."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq


def same_fields(a: object, b: object) -> bool:
    """Bit-for-bit equality of two NamedTuples' fields (arrays by dtype, shape and bytes,
    floats by repr so that NaN equals NaN and -0.0 differs from 0.0); the wall time
    ``solve_ms`` is skipped."""
    for name in a._fields:  # type: ignore[attr-defined]
        if name == "solve_ms":
            continue
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, np.ndarray):
            if not (isinstance(y, np.ndarray) and x.dtype == y.dtype and x.shape == y.shape
                    and x.tobytes() == y.tobytes()):
                return False
        elif isinstance(x, float):
            if not (isinstance(y, float) and repr(x) == repr(y)):
                return False
        elif x != y or type(x) is not type(y):
            return False
    return True


def assert_same_table(got: pa.Table, ref: pa.Table) -> None:
    """The same columns in the same order, the same schema, nulls in the same places and
    the values bit for bit (floats by their bytes, NaN included)."""
    assert got.column_names == ref.column_names
    assert got.schema == ref.schema
    for name in ref.column_names:
        assert_same_column(got.column(name), ref.column(name), name)


def assert_same_column(a: pa.ChunkedArray, b: pa.ChunkedArray, name: str) -> None:
    """Column ``name``: nulls in the same places, values bit for bit (floats by their
    bytes, NaN included)."""
    assert a.is_null().to_pylist() == b.is_null().to_pylist(), name
    if pa.types.is_floating(b.type):
        assert a.to_numpy().tobytes() == b.to_numpy().tobytes(), name
    else:
        assert a.to_pylist() == b.to_pylist(), name


def edit_column(run_dir: Path, name: str, fn: Callable[[np.ndarray], np.ndarray]) -> None:
    """Replace column ``name`` of ``run_dir/trajectory.parquet`` by ``fn`` of its values."""
    t = pq.read_table(run_dir / "trajectory.parquet")
    i = t.column_names.index(name)
    col = np.array(t.column(name).to_numpy(zero_copy_only=False))
    t = t.set_column(i, name, pa.array(fn(col)))
    pq.write_table(t, run_dir / "trajectory.parquet")
