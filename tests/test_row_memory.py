"""Rows held as Arrow columns: the recorder converts its buffer every ``chunk_rows`` rows
and, with a stream, writes row groups to the Parquet file as the run goes. Each table must
be the one of the same rows converted once (bit for bit), and a failed or interrupted
streamed run keeps its rows in the file."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
from table_helpers import assert_same_table
from test_divergence import _doc
from test_step_shortcuts import _LAYOUT, _random_rows, _reference_table
from test_table_hashes import PINNED, table_digest

import robq_sim.output.table as results
from robq_sim.errors import DivergenceError
from robq_sim.output.table import TrajectoryRecorder
from robq_sim.runner import run
from robq_sim.scenarios import parse_scenario


@pytest.mark.parametrize("chunk", [1, 2, 3, 7, 50])
@pytest.mark.parametrize("seed", range(4))
def test_converted_chunks_give_the_table_of_one_conversion(seed, chunk):
    # mixed kinds (a misfit keeps its chunk raw), columns that appear late or only once,
    # None before a column's first value: each chunk boundary must be invisible
    rng = np.random.default_rng(seed)
    rows = _random_rows(rng, int(rng.integers(1, 300)))
    rec = TrajectoryRecorder(capacity=int(rng.integers(1, 8)), chunk_rows=chunk)
    for row in rows:
        rec.append(row)
        assert rec.rows <= max(chunk, 1) or rec._retry  # the buffer stays one chunk
    assert rec.total_rows == len(rows)
    assert_same_table(rec.table(), _reference_table(rows))


def test_a_column_all_missing_in_early_chunks_takes_its_later_kind():
    # rows 0..9 lack "late" (missing: NaN if float, null otherwise); its first value, a
    # str at row 10, makes it a string column with nulls before, as one conversion does
    rows = [{"k": i} for i in range(10)] + [{"k": 10, "late": "a"}, {"k": 11, "late": None}]
    rows[3]["none_first"] = None
    rows[11]["none_first"] = True
    rec = TrajectoryRecorder(chunk_rows=3)
    for row in rows:
        rec.append(row)
    assert_same_table(rec.table(), _reference_table(rows))


@pytest.mark.parametrize("seed", range(3))
def test_layout_rows_across_chunks_give_the_row_by_row_table(seed):
    rng = np.random.default_rng(300 + seed)
    rec = TrajectoryRecorder(capacity=2, chunk_rows=int(rng.integers(2, 9)))
    merged = []
    for k in range(int(rng.integers(20, 100))):
        rows = []
        for _ in range(int(rng.integers(1, 4))):
            vals = [str(rng.choice(["X", "Y"])), k, rng.standard_normal(2),
                    rng.standard_normal((2, 2)), float(rng.standard_normal()),
                    bool(rng.uniform() < 0.5), None if k < 30 else float(k)]
            rows.append(vals)
        shared = {"tool": rng.standard_normal(3), "count": int(rng.integers(0, 5))}
        rec.append_layout(_LAYOUT, rows, shared)
        merged.extend({**dict(zip(_LAYOUT, vals, strict=True)), **shared} for vals in rows)
    assert_same_table(rec.table(), _reference_table(merged))


@pytest.mark.parametrize("late_column", [False, True])
def test_streamed_rows_give_the_file_of_one_conversion(tmp_path, monkeypatch, late_column):
    # row groups of 20 rows go to the file as they come; a column that appears after the
    # first row group (late_column) changes the schema: the file is then merged back
    monkeypatch.setattr(results, "ROW_GROUP_ROWS", 20)
    rows = [{"k": i, "x": np.array([i, -i], dtype=float), "s": "ab"[i % 2]} for i in range(95)]
    if late_column:
        rows[60]["late"] = 2.5
    rec = TrajectoryRecorder(chunk_rows=6)
    path = tmp_path / "trajectory.parquet"
    rec.stream_to(path)
    for row in rows:
        rec.append(row)
    assert rec.streaming and rec.total_rows == 95
    if not late_column:  # the rows streamed left memory
        assert rec._converted + rec.rows < 40
    rec.write(path)
    ref = _reference_table(rows)
    assert_same_table(pq.read_table(path), ref)
    if not late_column:
        assert pq.ParquetFile(path).metadata.num_row_groups >= 4
    assert not path.with_suffix(".parquet.tmp").exists()
    assert_same_table(rec.table(), ref)


def test_a_streamed_run_gives_the_pinned_table(tmp_path, monkeypatch):
    monkeypatch.setattr(results, "CHUNK_ROWS", 4)
    monkeypatch.setattr(results, "ROW_GROUP_ROWS", 8)
    r = run("paper-example2", seed=3, out=tmp_path / "r", figures=False, progress=False)
    assert pq.ParquetFile(tmp_path / "r" / "trajectory.parquet").metadata.num_row_groups > 1
    assert table_digest(r.table) == PINNED[("paper-example2", None, 3, None)]
    ref = run("paper-example2", seed=3, figures=False, progress=False)
    s = json.loads((tmp_path / "r" / "summary.json").read_text())
    for key in ("J_o", "containment_rate", "max_lambda", "mean_estimation_error"):
        assert s[key] == ref.summary[key], key


def test_a_streamed_run_that_diverges_keeps_its_rows(tmp_path, monkeypatch):
    monkeypatch.setattr(results, "CHUNK_ROWS", 2)
    monkeypatch.setattr(results, "ROW_GROUP_ROWS", 4)
    out = tmp_path / "x"
    with pytest.raises(DivergenceError) as info:
        run(parse_scenario(_doc([1.0, 0.0])), seed=2, controller="ce", out=out, figures=False,
            progress=False)
    t = pq.read_table(out / "trajectory.parquet")
    s = json.loads((out / "summary.json").read_text())
    assert info.value.k is not None and info.value.k > 8  # past two row groups
    assert t.column("k").to_pylist() == list(range(info.value.k))
    assert s["failed_at_step"] == info.value.k
