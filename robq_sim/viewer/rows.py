"""Trajectory rows as arrays: one :class:`AxisRows` per loop, for any run of consecutive
steps (a whole saved table, or the few steps a live stream has gathered)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pyarrow as pa
from numpy.typing import NDArray

from robq_sim.arrays import Array
from robq_sim.errors import InputError

__all__ = ["REQUIRED_COLUMNS", "AxisRows", "align", "check_columns", "column", "family", "parse_axes",
           "per_step", "split_coupled"]


#: Columns every trajectory table has (one row per loop and step).
REQUIRED_COLUMNS = ("axis", "k", "t", "x_0", "xhat_0", "P_0_0", "u_0", "lambda", "cost_bound")


@dataclass(frozen=True)
class AxisRows:
    """One loop's rows, sorted by k: k (N,), t (N,) s, x / xhat (N, n), P (N, n, n),
    y (N, p) (NaN at k = 0), V (N, p, p), u (N, m), lam / bound (N,), and the loop's C
    (p, n) from the summary when it has one. States in the run's units (mm, mm/s on the arm)."""

    name: str
    k: NDArray[np.int64]
    t: Array
    x: Array
    xhat: Array
    P: Array
    y: Array
    V: Array
    u: Array
    lam: Array
    bound: Array
    C: Array | None

    @property
    def n(self) -> int:
        return int(self.x.shape[1])


def family(cols: Sequence[str], prefix: str) -> list[str]:
    """Columns ``prefix_<i>`` in index order."""
    out = [c for c in cols if c.startswith(prefix + "_") and c[len(prefix) + 1:].isdigit()]
    return sorted(out, key=lambda c: int(c[len(prefix) + 1:]))


def column(table: pa.Table, name: str, sel: NDArray[np.bool_] | None = None) -> Array:
    """Column ``name`` as float64 (rows ``sel`` when given)."""
    a = np.asarray(table.column(name).to_numpy(zero_copy_only=False), dtype=float)
    return a if sel is None else a[sel]


def _matrix(table: pa.Table, prefix: str, rows: int, cols: int, sel: NDArray[np.bool_]) -> Array:
    out = np.full((int(np.count_nonzero(sel)), rows, cols), np.nan)
    names = set(table.column_names)
    for i in range(rows):
        for j in range(cols):
            if (c := f"{prefix}_{i}_{j}") in names:
                out[:, i, j] = column(table, c, sel)
    return out


def check_columns(table: pa.Table) -> None:
    """InputError naming the missing columns, or an empty table."""
    missing = [c for c in REQUIRED_COLUMNS if c not in table.column_names]
    if missing:
        raise InputError(f"trajectory table: expected columns {list(REQUIRED_COLUMNS)}, "
                         f"missing {missing} (found {len(table.column_names)} columns)")
    xs, xh = family(table.column_names, "x"), family(table.column_names, "xhat")
    if len(xh) != len(xs):
        raise InputError(f"trajectory table: expected as many xhat_i as x_i columns, "
                         f"found {len(xh)} and {len(xs)}")


def parse_axes(table: pa.Table, summary: dict[str, Any]) -> list[AxisRows]:
    """The table's rows per loop, in the order the loops first appear."""
    check_columns(table)
    cols = table.column_names
    names = table.column("axis").to_pylist()
    axis_arr = np.asarray(names, dtype=object)
    xs, xh, ys, us = family(cols, "x"), family(cols, "xhat"), family(cols, "y"), family(cols, "u")
    n, p = len(xs), len(ys)
    axes_info = summary.get("axes", {})
    k_all = np.asarray(table.column("k").to_numpy(), dtype=np.int64)
    out = []
    for name in dict.fromkeys(names):
        sel = axis_arr == name
        idx = np.argsort(k_all[sel], kind="stable")

        def stack(fam: list[str], sel: NDArray[np.bool_] = sel, idx: NDArray[Any] = idx) -> Array:
            if not fam:
                return np.zeros((len(idx), 0))
            return np.stack([column(table, c, sel) for c in fam], axis=1)[idx]

        C = axes_info.get(name, {}).get("C") if isinstance(axes_info, dict) else None
        out.append(AxisRows(
            name=str(name), k=k_all[sel][idx], t=column(table, "t", sel)[idx], x=stack(xs),
            xhat=stack(xh), P=_matrix(table, "P", n, n, sel)[idx], y=stack(ys),
            V=_matrix(table, "V", p, p, sel)[idx], u=stack(us),
            lam=column(table, "lambda", sel)[idx], bound=column(table, "cost_bound", sel)[idx],
            C=np.asarray(C, dtype=float) if C is not None else None,
        ))
    return out


def per_step(table: pa.Table, first_axis: str) -> tuple[NDArray[np.int64], Array, NDArray[np.bool_],
                                                        NDArray[np.int64]]:
    """The steps of the table as the first loop's rows carry them: (k (N,), t (N,) s, the row
    selection of that loop, the order sorting it by k). Plant columns (qpos, tracker, ...)
    are read with ``column(table, name, sel)[order]``."""
    sel = np.asarray(table.column("axis").to_pylist(), dtype=object) == first_axis
    kk = np.asarray(table.column("k").to_numpy(), dtype=np.int64)[sel]
    order = np.argsort(kk, kind="stable")
    return kk[order], column(table, "t", sel)[order], sel, order


def align(k: NDArray[np.int64], src_k: NDArray[np.int64], values: Array) -> Array:
    """``values`` (len(src_k), ...), given on the sorted steps ``src_k``, placed on the sorted
    steps ``k`` (NaN where ``src_k`` has no row)."""
    out = np.full((len(k), *values.shape[1:]), np.nan)
    if len(k) == 0 or len(src_k) == 0:
        return out
    m = np.searchsorted(k, src_k)
    ok = (m < len(k)) & (k[np.clip(m, 0, len(k) - 1)] == src_k)
    out[m[ok]] = values[ok]
    return out


#: The families of per-loop columns (state, estimate, bounds, reading, command) that a
#: coupled arm loop stacks over the axes.
_VECTOR_FAMILIES = {"x": 2, "xhat": 2, "u": 1, "y": 1}
_MATRIX_FAMILIES = {"P": 2, "W": 2, "V": 1}


def split_coupled(table: pa.Table, names: Sequence[str] = ("X", "Y", "Z")) -> pa.Table:
    """A table of one coupled arm loop (axis "XYZ"; state [x, vx, y, vy, z, vz], reading (3,),
    command (3,)) as the three per-axis loops X, Y, Z it stacks: per axis its 2 states, its
    2x2 blocks of P and W, its reading, its V entry and its command; every other column
    (k, t, lambda, the plant's) is repeated. Any other table is returned unchanged."""
    if table.num_rows == 0 or set(table.column("axis").to_pylist()) != {"XYZ"}:
        return table
    cols = table.column_names
    sizes = {f: len(family(cols, f)) for f in ("x", "u", "y")}
    if sizes != {"x": 2 * len(names), "u": len(names), "y": len(names)}:
        return table
    fam_of = _family_of(cols)
    return pa.concat_tables([_axis_part(table, fam_of, j, nm) for j, nm in enumerate(names)])


def _family_of(cols: Sequence[str]) -> dict[str, str]:
    """The per-loop family ("x", "P", ...) of each column named FAMILY_i or FAMILY_i_j."""
    fam_of: dict[str, str] = {}
    for f in (*_VECTOR_FAMILIES, *_MATRIX_FAMILIES):
        for c in cols:
            rest = c[len(f) + 1:]
            if c.startswith(f + "_") and all(part.isdigit() for part in rest.split("_")) and rest:
                fam_of[c] = f
    return fam_of


def _axis_part(table: pa.Table, fam_of: dict[str, str], j: int, nm: str) -> pa.Table:
    """Axis ``j`` (named ``nm``) of a coupled table: the shared columns, then its own slice
    of each family renumbered from 0."""
    cols = table.column_names
    data: dict[str, Any] = {}
    for c in cols:
        if c == "axis":
            data[c] = pa.array([nm] * table.num_rows)
        elif c not in fam_of:
            data[c] = table.column(c)
    for f, w in _VECTOR_FAMILIES.items():
        for i in range(w):
            src = f"{f}_{w * j + i}"
            if src in cols:
                data[f"{f}_{i}"] = table.column(src)
    for f, w in _MATRIX_FAMILIES.items():
        for a in range(w):
            for b in range(w):
                src = f"{f}_{w * j + a}_{w * j + b}"
                if src in cols:
                    data[f"{f}_{a}_{b}"] = table.column(src)
    order = [*(c for c in cols if c not in fam_of), *(c for c in data if c in fam_of)]
    return pa.table({c: data[c] for c in order})
