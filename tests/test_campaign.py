"""Campaigns: the grid on Dask, skipping stored keys, recording failures, resuming, report."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
from scenario_texts import example2_toml

from robq_sim.campaign import (
    KEY_COLUMNS,
    CampaignSpec,
    campaign_throughput,
    load_spec,
    paired_ratio,
    read_results,
    read_steps,
    run_campaign,
    write_report,
)
from robq_sim.control import CONTROLLERS as REGISTRY
from robq_sim.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]


BACKEND = "fast"
#: Every registered controller runs in the grid (a controller that fails to import or to
#: run fails the test); 10-step scenarios and 5 seeds keep it short.
CONTROLLERS = ["robust", "ce", "lqg", "ofrmpc", "ofrmpc-qb"]


def _write_spec(path: Path, **kw: object) -> Path:
    doc = {"scenarios": ["paper-example1", "paper-example2"], "controllers": CONTROLLERS,
           "noise": ["uniform", "adversarial"], "seeds": 5, "steps": 10, "backend": BACKEND}
    doc.update(kw)
    lines = [f"{k} = {json.dumps(v)}" for k, v in doc.items() if v is not None]
    path.write_text("\n".join(lines) + "\n")
    return path


def _keys(table: pa.Table) -> list[tuple]:
    return list(zip(*(table.column(c).to_pylist() for c in KEY_COLUMNS), strict=True))


@pytest.fixture(scope="module")
def cluster():
    from distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=":0", silence_logs=40) as c:
        yield c.scheduler_address


@pytest.fixture(scope="module")
def grid(tmp_path_factory, cluster):
    d = tmp_path_factory.mktemp("grid")
    spec = _write_spec(d / "spec.toml")
    out = d / "out"
    first = run_campaign(spec, out, scheduler=cluster, progress=False)
    second = run_campaign(spec, out, scheduler=cluster, progress=False)
    return out, first, second


def test_grid_covers_every_registered_controller():
    assert sorted(CONTROLLERS) == sorted(REGISTRY)


def test_grid_runs_every_key_once(grid):
    out, first, _ = grid
    n = 2 * len(CONTROLLERS) * 2 * 5
    assert first.num_rows == n
    assert len(set(_keys(first))) == n
    assert set(first.column("status").to_pylist()) == {"ok"}
    assert first.schema.metadata[b"executed"] == str(n).encode()
    stored = pq.read_table(out / "results.parquet")  # a plain Parquet dataset directory
    assert stored.num_rows == n
    steps = read_steps(out)
    assert set(_keys(steps)) == set(_keys(first))
    assert steps.num_rows == n * 11  # k = 0..10 for one axis
    assert {"axis", "k", "err_0", "err_1", "stage_cost"} <= set(steps.column_names)
    assert np.all(np.isfinite(first.column("J_o").to_numpy()))
    assert set(first.column("controller").to_pylist()) == set(CONTROLLERS)


def test_rerun_executes_nothing(grid):
    _, first, second = grid
    assert second.schema.metadata[b"executed"] == b"0"
    assert second.schema.metadata[b"skipped"] == str(first.num_rows).encode()
    assert _keys(second) == _keys(first)


def test_failing_run_is_recorded_and_others_go_on(tmp_path, cluster):
    text = (ROOT / "robq_sim/scenarios/paper-example1.toml").read_text()
    # 1e3 x per step: beyond the divergence bound (6.7e7 x the problem's scale) at k = 3
    lines = [("A = [[1e3, 0.0], [0.0, 1e3]]" if ln.startswith("A =") else ln)
             for ln in text.splitlines()]
    bad = tmp_path / "diverge.toml"
    bad.write_text("\n".join(ln for ln in lines if not ln.startswith("name")) + "\n")
    spec = _write_spec(tmp_path / "spec.toml", scenarios=["paper-example1", "diverge.toml"],
                       controllers=["ce"], noise=["uniform"], seeds=3)
    table = run_campaign(spec, tmp_path / "out", scheduler=cluster, progress=False)
    assert table.num_rows == 6
    rows = table.to_pylist()
    good = [r for r in rows if r["scenario"] == "paper-example1"]
    broken = [r for r in rows if r["scenario"] != "paper-example1"]
    assert all(r["status"] == "ok" for r in good)
    assert all(r["status"].startswith("error: DivergenceError: axis x: diverged at k=") for r in broken)
    assert all(np.isnan(r["J_o"]) for r in broken)
    again = run_campaign(spec, tmp_path / "out", scheduler=cluster, progress=False,
                         retry_failed=True)
    assert again.schema.metadata[b"executed"] == b"3"
    assert read_results(tmp_path / "out").num_rows == 6


def test_resume_runs_only_missing_keys(tmp_path, cluster):
    out = tmp_path / "out"
    small = _write_spec(tmp_path / "small.toml", name="grow", scenarios=["paper-example2"],
                        controllers=["ce"], noise=["uniform"], seeds=[0, 2])
    run_campaign(small, out, scheduler=cluster, progress=False)
    # what kill -9 can leave behind: a half-written hidden part, and a steps part whose
    # results row never made it
    (out / "results.parquet" / ".part-00077.parquet.tmp").write_bytes(b"PAR1 garbage")
    steps = read_steps(out).filter(pc.field("seed") == 0)
    orphan = steps.set_column(steps.schema.get_field_index("seed"), "seed",
                              pa.array([1] * steps.num_rows, pa.int64()))
    pq.write_table(orphan, out / "steps.parquet" / "part-00050.parquet")
    assert read_results(out).num_rows == 2
    full = _write_spec(tmp_path / "full.toml", name="grow", scenarios=["paper-example2"],
                       controllers=["ce"], noise=["uniform"], seeds=4)
    table = run_campaign(full, out, scheduler=cluster, progress=False)
    assert table.schema.metadata[b"executed"] == b"2"
    assert [k[3] for k in _keys(table)] == [0, 1, 2, 3]
    assert not list((out / "results.parquet").glob(".*"))
    st = read_steps(out)
    assert st.num_rows == 4 * 11  # the orphan rows of seed 1 replaced by the real run
    assert len(set(_keys(st))) == 4


def test_default_local_cluster(tmp_path):
    spec = CampaignSpec(name="tiny", scenarios=("paper-example1",), controllers=("ce",),
                        noise=("boundary",), seeds=(0, 1, 2), steps=5, backend=BACKEND)
    table = run_campaign(spec, tmp_path, workers=1, progress=False)
    assert table.num_rows == 3
    assert set(table.column("status").to_pylist()) == {"ok"}
    meta = json.loads((tmp_path / "campaign.json").read_text())
    assert meta["invocations"][-1]["workers"] == 1


def test_kill9_loses_nothing_finished(tmp_path):
    out = tmp_path / "out"
    spec = _write_spec(tmp_path / "spec.toml", scenarios=["paper-example1"], controllers=["ce"],
                       noise=["uniform"], seeds=400, steps=30)
    script = textwrap.dedent(f"""
        from robq_sim.campaign import run_campaign
        run_campaign({str(spec)!r}, {str(out)!r}, workers=2, progress=False, batch_size=5)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 60
        while time.time() < deadline:
            parts = list((out / "results.parquet").glob("part-*.parquet"))
            if len(parts) >= 3 or proc.poll() is not None:
                break
            time.sleep(0.05)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)  # the campaign and its worker processes
        proc.wait()
    before = read_results(out)
    assert 0 < before.num_rows < 400, before.num_rows
    table = run_campaign(spec, out, workers=2, progress=False)
    assert table.num_rows == 400
    assert len(set(_keys(table))) == 400
    assert int(table.schema.metadata[b"executed"]) == 400 - before.num_rows
    assert read_steps(out).num_rows == 400 * 31


def test_report(grid):
    out, _, _ = grid
    path = write_report(out)
    text = path.read_text()
    assert path == out / "report.md"
    for section in ("## Findings", "## Beside the paper", "49.753", "281.3348",
                    "## Estimation error over time", "## Containment", "bootstrap"):
        assert section in text
    figs = {p.name for p in (out / "figures").glob("*.png")}
    assert {"cost_distributions.png", "containment.png", "estimation_error_paper-example1.png",
            "estimation_error_paper-example2.png"} <= figs
    assert "cost_ratio.png" in figs
    for variant in ("ofrmpc", "ofrmpc-qb"):  # robust paired with both variants on every seed
        assert f"| paper-example2 | uniform | {variant} | 5 |" in text


def test_report_without_results(tmp_path):
    with pytest.raises(ConfigError, match=r"results\.parquet"):
        write_report(tmp_path)


def test_paired_ratio_bootstrap():
    rng = np.random.default_rng(0)
    b = {s: float(v) for s, v in enumerate(rng.uniform(10, 20, 50))}
    a = {s: 0.8 * v for s, v in b.items()}
    a[99] = 1e9  # unpaired seeds are ignored
    r = paired_ratio(a, b)
    assert r["n"] == 50
    assert r["ratio"] == pytest.approx(0.8)
    assert r["lo"] == pytest.approx(0.8) and r["hi"] == pytest.approx(0.8)
    assert r["win"] == 1.0
    c = {s: v * rng.uniform(0.5, 1.5) for s, v in b.items()}
    r1, r2 = paired_ratio(c, b), paired_ratio(c, b)
    assert r1 == r2  # seeded
    assert r1["lo"] < r1["ratio"] < r1["hi"]


def test_throughput_small(cluster):
    res = campaign_throughput(8, scheduler=cluster, backend=BACKEND)
    assert res["executed"] == 8 and res["ok"] == 8
    assert res["runs_per_s"] > 0
    from robq_sim.bench.timing import campaign_text

    line = campaign_text(res)
    assert f"{res['runs_per_s']:.1f} runs/s, 8 ok" in line and "before" not in line
    # CPU in every process (read in each), the run alone in the workers between the rounds,
    # and per round the difference; the median and the range over the rounds
    assert res["cpu_ms_per_run"] > 0 and res["run_cpu_ms"] > 0
    rounds = res["rounds"]
    assert len(rounds) == 4 and sum(r["runs"] for r in rounds) == 8
    for r in rounds:
        assert r["run_cpu_ms"] > 0
        assert r["overhead_ms"] == pytest.approx(r["cpu_ms_per_run"] - r["run_cpu_ms"])
    over = sorted(r["overhead_ms"] for r in rounds)
    assert res["overhead_ms_per_run"] == pytest.approx(0.5 * (over[1] + over[2]))
    assert res["overhead_ms_range"] == (over[0], over[-1])
    assert "ms CPU per run" in line and "the campaign adds" in line
    assert "median of 4 rounds" in line
    # the CPU outside the runs, from the runs' own CPU read in the workers in each round
    for r in rounds:
        assert 0 < r["in_run_cpu_ms"] < r["cpu_ms_per_run"]
        assert r["outside_runs_ms"] == pytest.approx(r["cpu_ms_per_run"] - r["in_run_cpu_ms"])
    outside = sorted(r["outside_runs_ms"] for r in rounds)
    assert res["outside_runs_ms_per_run"] == pytest.approx(0.5 * (outside[1] + outside[2]))
    assert res["outside_runs_ms_range"] == (outside[0], outside[-1])
    assert "outside the runs' own threads" in line


def test_throughput_rounds_must_be_a_whole_number():
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ConfigError, match="rounds: expected a whole number >= 1"):
            campaign_throughput(4, rounds=bad)  # type: ignore[arg-type]


def _scaling_row(workers: int, runs_per_s: float) -> dict[str, float]:
    return {"workers": workers, "runs_per_s": runs_per_s, "cpu_ms_per_run": 5.0}


def test_scaling_pairs_each_campaign_with_its_neighbour():
    """1, 2, 1, 2 workers: campaigns 1-2 and 3-4 are compared (not each against the first),
    and the median of the two ratios is given."""
    from robq_sim.bench.timing import campaign_scaling_text

    rows = [_scaling_row(1, 100.0), _scaling_row(2, 190.0), _scaling_row(1, 150.0),
            _scaling_row(2, 270.0)]
    text = campaign_scaling_text(rows)
    assert "campaigns 1-2: 2 workers / 1: 1.90x" in text
    assert "campaigns 3-4: 2 workers / 1: 1.80x" in text
    assert "median 2 workers / 1 of 2 pairs: 1.85x" in text
    # the order within a pair does not matter; equal neighbours are not paired
    text = campaign_scaling_text([_scaling_row(2, 200.0), _scaling_row(1, 100.0),
                                  _scaling_row(1, 120.0)])
    assert text == ("campaigns 1-2: 2 workers / 1: 2.00x the runs per second (wall), "
                    "1.00x the CPU per run")
    assert "no two adjacent" in campaign_scaling_text([_scaling_row(1, 1.0), _scaling_row(1, 2.0)])


def test_bench_only_extra_prints_the_campaign_line(monkeypatch, capsys):
    """--only-extra --campaign-runs prints the throughput (it printed only the JSON path)."""
    import robq_sim.campaign as campaign
    from robq_sim.cli import main

    fake = {"n_runs": 5, "executed": 5, "wall_s": 1.0, "runs_per_s": 5.0, "mean_run_s": 0.01,
            "workers": 2, "ok": 5, "cpu_ms_per_run": 3.0}
    monkeypatch.setattr(campaign, "campaign_throughput", lambda n, progress=None, **kw: fake)
    assert main(["bench", "--only-extra", "--campaign-runs", "5", "--quiet"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert out and out[-1].startswith("campaign of 5 paper-example2 runs on 2 Dask workers") and "5.0 runs/s" in out[-1]


def test_builtin_paper_spec():
    spec = load_spec("paper")
    assert spec.scenarios == ("paper-example1", "paper-example2")
    assert spec.controllers == ("robust", "ofrmpc", "ofrmpc-qb", "ce", "lqg")
    assert spec.noise == ("uniform", "boundary", "adversarial")
    assert spec.seeds == tuple(range(100))
    assert spec.n_runs == 3000 and len(spec.keys()) == 3000
    assert (spec.backend, spec.solver, spec.steps) == ("fast", "clarabel", None)


def test_spec_seed_list_and_relative_path(tmp_path):
    sc = tmp_path / "sub" / "mine.toml"
    sc.parent.mkdir()
    sc.write_text((ROOT / "robq_sim/scenarios/paper-example2.toml").read_text())
    spec = load_spec(_write_spec(tmp_path / "s.toml", scenarios=["sub/mine.toml"], seeds=[4, 9],
                                 name="mine"))
    assert spec.scenarios == (str(sc.resolve()),)
    assert spec.seeds == (4, 9)
    assert spec.name == "mine"


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"colour": "blue"}, r"unknown key\(s\) \['colour'\]"),
        ({"seeds": None}, "seeds: missing"),
        ({"seeds": 0}, "seeds: expected a count from 1 to 1000000"),
        ({"seeds": [1, -2]}, "seeds: expected .*found \\[1, -2\\]"),
        ({"seeds": [1, 1]}, "seeds: expected distinct"),
        ({"seeds": "ten"}, "seeds: expected .*found 'ten'"),
        ({"controllers": ["robust", "pid"]}, "controllers: expected entries from .*found 'pid'"),
        ({"controllers": []}, "controllers: expected a non-empty list"),
        ({"noise": ["pink"]}, "noise: expected entries from .*found 'pink'"),
        ({"scenarios": ["nowhere.toml"]}, r"scenarios\[0\]: expected a built-in name"),
        ({"scenarios": "paper-example1"}, "scenarios: expected a non-empty list"),
        ({"backend": "gpu"}, "backend: expected one of .*found 'gpu'"),
        ({"solver": "mosek"}, "solver: expected one of .*found 'mosek'"),
        ({"steps": 0}, "steps: expected a whole number >= 1, found 0"),
        ({"name": 3}, "name: expected a non-empty string, found 3"),
    ],
)
def test_spec_validation(tmp_path, change, match):
    with pytest.raises(ConfigError, match=match):
        load_spec(_write_spec(tmp_path / "bad.toml", **change))


def test_spec_file_errors(tmp_path):
    with pytest.raises(ConfigError, match="expected a built-in name"):
        load_spec(tmp_path / "missing.toml")
    bad = tmp_path / "broken.toml"
    bad.write_text("seeds = [1,\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_spec(bad)
    sc = tmp_path / "badsc.toml"
    sc.write_text("steps = 0\n")
    with pytest.raises(ConfigError, match=r"scenarios\[0\] \(badsc.toml\): steps"):
        load_spec(_write_spec(tmp_path / "s.toml", scenarios=["badsc.toml"]))


def test_incompatible_directory(tmp_path, cluster):
    out = tmp_path / "out"
    run_campaign(_write_spec(tmp_path / "a.toml", scenarios=["paper-example1"],
                             controllers=["ce"], noise=["uniform"], seeds=1, steps=3),
                 out, scheduler=cluster, progress=False)
    with pytest.raises(ConfigError, match="steps: the directory holds runs with steps=3, found"):
        run_campaign(_write_spec(tmp_path / "b.toml", scenarios=["paper-example1"],
                                 controllers=["ce"], noise=["uniform"], seeds=1, steps=4),
                     out, scheduler=cluster, progress=False)
    # the same settings under another spec's name: refused, naming both
    with pytest.raises(ConfigError, match=r"name: the directory holds the runs of spec 'a', found "
                                          r"spec 'b' \(use another output directory"):
        run_campaign(_write_spec(tmp_path / "b.toml", scenarios=["paper-example1"],
                                 controllers=["ce"], noise=["uniform"], seeds=1, steps=3),
                     out, scheduler=cluster, progress=False)
    # a scenario file whose content changed under the same path: its keys would lie
    sc = tmp_path / "mine.toml"
    sc.write_text(_MINE)
    out2 = tmp_path / "out2"
    spec = _write_spec(tmp_path / "m.toml", scenarios=["mine.toml"], controllers=["ce"],
                       noise=["uniform"], seeds=1, steps=3)
    run_campaign(spec, out2, scheduler=cluster, progress=False)
    sc.write_text(_MINE.replace("R = [[1.0]]", "R = [[2.0]]"))
    with pytest.raises(ConfigError, match=r"scenarios: .*mine.toml changed since its runs were stored"):
        run_campaign(spec, out2, scheduler=cluster, progress=False)


_MINE = example2_toml(3)


def test_bad_workers(tmp_path):
    spec = CampaignSpec(name="x", scenarios=("paper-example1",), controllers=("ce",),
                        noise=("uniform",), seeds=(0,))
    with pytest.raises(ConfigError, match="workers: expected a whole number >= 1, found 0"):
        run_campaign(spec, tmp_path, workers=0)


def _bits(table: pa.Table) -> dict[str, tuple[str, list[object]]]:
    """Each column's type and values, floats by their bit pattern (NaN included)."""
    import struct

    out = {}
    for name in table.column_names:
        col = table.column(name).combine_chunks()
        out[name] = (str(col.type), [struct.pack("<d", v).hex() if isinstance(v, float) else v
                                     for v in col.to_pylist()])
    return out


def test_steps_table_joined_by_column_is_the_tables_per_run_concatenated():
    """The store's steps part, built column by column for runs of one layout, holds the same
    types and bit patterns as one table per run concatenated (the definition); runs of
    different layouts take that definition itself, with the missing columns null."""
    from robq_sim.campaign import execute, store

    cfg = {"backend": BACKEND, "solver": "clarabel", "steps": 5}
    runs = [execute._run_one(("paper-example2", c, "uniform", s), cfg)[1]
            for s in range(3) for c in ("robust", "ce")]
    assert all(r is not None for r in runs)

    def per_run(cols):
        return pa.concat_tables([pa.table(dict(c)) for c in cols], promote_options="default")

    joined = store._steps_table(runs)
    assert joined.schema.equals(per_run(runs).schema)
    assert _bits(joined) == _bits(per_run(runs))
    assert joined.num_rows == 6 * 6
    odd = dict(runs[0])
    odd.pop("cost_bound")
    mixed = [*runs, odd]
    assert not store._same_layout(mixed)
    assert _bits(store._steps_table(mixed)) == _bits(per_run(mixed))
    assert store._steps_table(mixed).column("cost_bound").null_count == 6


def test_runs_whose_messages_are_lost_are_run_again(tmp_path, monkeypatch):
    """A queue that accepts every message and delivers none: each task returns only the
    runs it did not send, so the client finds the sent ones missing and runs them again in
    a task of their own; every key is stored once, with its steps (tamper: without the
    retry, the runs streamed are missing from the store)."""
    from distributed import LocalCluster, Queue

    from robq_sim.campaign import execute

    monkeypatch.setattr(execute, "_STREAM_S", 0.0)  # a message after every run
    monkeypatch.setattr(Queue, "put", lambda self, value, **kw: None)
    spec = CampaignSpec(name="lossy", scenarios=("paper-example2",), controllers=("ce",),
                        noise=("uniform",), seeds=tuple(range(6)), steps=4, backend=BACKEND)
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                      dashboard_address=None, silence_logs=40) as c:
        table = run_campaign(spec, tmp_path / "out", scheduler=c.scheduler_address,
                             progress=False, batch_size=3)
    assert _keys(table) == [("paper-example2", "ce", "uniform", s) for s in range(6)]
    assert set(table.column("status").to_pylist()) == {"ok"}
    assert read_steps(tmp_path / "out").num_rows == 6 * 5


@pytest.mark.parametrize("duplicate", [False, True])
def test_read_steps_keeps_each_keys_last_part(tmp_path, duplicate):
    """Parts of distinct keys are read whole; a key written again keeps only its last
    part's rows (checked against the rows picked here key by key)."""
    from robq_sim.campaign.store import PartStore

    def part(seeds, value):
        n = len(seeds) * 3
        return pa.table({"scenario": ["s"] * n, "controller": ["c"] * n, "noise": ["u"] * n,
                         "seed": pa.array(np.repeat(seeds, 3), pa.int64()),
                         "k": pa.array(np.tile([0, 1, 2], len(seeds)), pa.int64()),
                         "v": pa.array(np.full(n, value))})

    store = PartStore(tmp_path / "steps.parquet")
    parts = [part([0, 1], 1.0), part([2], 2.0), part([1, 3] if duplicate else [3], 3.0)]
    for t in parts:
        store.append(t)
    got = read_steps(tmp_path)
    want_rows = []
    for i, t in enumerate(parts):
        for row in t.to_pylist():
            later = any(row["seed"] in u.column("seed").to_pylist() for u in parts[i + 1:])
            if not later:
                want_rows.append(row)
    assert got.to_pylist() == want_rows
    assert sum(t.num_rows for t in parts) == (15 if duplicate else 12) and got.num_rows == 12
