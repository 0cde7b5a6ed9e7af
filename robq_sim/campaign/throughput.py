"""Campaign throughput: runs per second of a campaign of paper-example2 runs on Dask."""

from __future__ import annotations

import contextlib
import json
import math
import resource
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from robq_sim.campaign.execute import run_campaign
from robq_sim.campaign.spec import CampaignSpec
from robq_sim.errors import ConfigError

__all__ = ["campaign_throughput"]


def campaign_throughput(n_runs: int = 10000, *, controller: str = "robust", backend: str = "fast",
                        noise: str = "uniform", scheduler: str | None = None,
                        workers: int | None = None, out_dir: str | Path | None = None,
                        progress: bool | None = False) -> dict[str, Any]:
    """Runs per second of a campaign of ``n_runs`` paper-example2 runs (seeds 0..n-1).

    Wall time includes starting the cluster and writing results; ``out_dir`` None uses
    a temporary directory removed afterwards. Returns n_runs, wall_s (s), runs_per_s,
    mean_run_s (s, in the worker), workers, ok (runs with status ok), and cpu_ms_per_run:
    the CPU time of this process (client, and the scheduler of a LocalCluster) plus that of
    the LocalCluster's worker processes, per run (ms; None on an external ``scheduler``,
    whose workers are not ours to measure). On a shared machine it moves much less with
    the load than runs_per_s does."""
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
        cpu0 = time.process_time()
        kids0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        table = run_campaign(spec, root, scheduler=scheduler, workers=workers, progress=progress)
        wall = time.perf_counter() - t0
        kids1 = resource.getrusage(resource.RUSAGE_CHILDREN)  # the closed cluster's processes
        cpu = time.process_time() - cpu0 + (kids1.ru_utime + kids1.ru_stime
                                            - kids0.ru_utime - kids0.ru_stime)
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
        "cpu_ms_per_run": 1e3 * cpu / executed if scheduler is None and executed else None,
    }

