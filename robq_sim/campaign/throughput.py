"""Campaign throughput: runs per second of a campaign of paper-example2 runs on Dask, and
the CPU it costs per run in every process (client, scheduler, nannies, workers), against the same
runs timed alone in the same worker processes, interleaved round by round."""

from __future__ import annotations

import contextlib
import math
import os
import resource
import socket
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from robq_sim.campaign.execute import dask_client, run_campaign, runs_cpu
from robq_sim.campaign.spec import CampaignSpec
from robq_sim.errors import ConfigError

__all__ = ["campaign_throughput", "run_cpu_ms"]


def _cpu_s() -> float:
    """This process's CPU time (user + system), s."""
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


def _warm() -> float:
    """On a worker: import the run's code and run one 30-step run (the kernels loaded), so
    that start-up is not counted per run; returns the worker's CPU time."""
    from robq_sim.runner import run

    run("paper-example2", seed=0, figures=False, progress=False)
    return _cpu_s()


def _pid_cpu() -> tuple[str, int, float]:
    return socket.gethostname(), os.getpid(), _cpu_s()


def _proc_cpu_s(pid: int) -> float | None:
    """CPU time (user + system, s) of process ``pid`` of this host (None: unreadable)."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            fields = fh.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


def _worker_cpu(dask_worker: Any) -> tuple[str, int, float, int, float | None]:
    """On a worker: (host, pid, its CPU time, its parent's pid, the parent's CPU time when
    the parent is the worker's nanny, else None)."""
    ppid = os.getppid()
    nanny = _proc_cpu_s(ppid) if getattr(dask_worker, "nanny", None) else None
    return socket.gethostname(), os.getpid(), _cpu_s(), ppid, nanny


def _inside(client: Any) -> float:
    """CPU time (s) the workers have spent inside campaign runs so far (their own threads)."""
    return float(sum(cpu for cpu, _ in client.run(runs_cpu).values()))


def _usage(client: Any) -> np.ndarray:
    """CPU time so far (s) of this process (the client), the scheduler, the nannies and the
    workers, each read in its own process (a nanny by its worker, from /proc). A process
    counted once: a LocalCluster's scheduler and nannies run in this process (its figure
    holds them), the nannies of an external ``dask worker`` in processes of their own."""
    here = (socket.gethostname(), os.getpid())
    workers = list(client.run(_worker_cpu).values())
    s_host, s_pid, sched = client.run_on_scheduler(_pid_cpu)
    own = {here, (s_host, s_pid)}
    nannies = {(h, ppid): cpu for h, _, _, ppid, cpu in workers
               if cpu is not None and (h, ppid) not in own}
    return np.array([_cpu_s(), 0.0 if (s_host, s_pid) == here else float(sched),
                     float(sum(nannies.values())), float(sum(w[2] for w in workers))])


def run_cpu_ms(runs: int = 50, controller: str = "robust", backend: str = "fast",
               noise: str = "uniform", seeds: Sequence[int] | None = None) -> float:
    """CPU per 30-step paper-example2 run in this process, ms (warm).

    Parameters
    ----------
    runs : int, optional
        The runs timed (seeds 0..runs-1 unless ``seeds``).
    controller, backend, noise : str, optional
        As in the campaign.
    seeds : sequence of int, optional
        The seeds timed (then ``runs`` is ignored).

    Returns
    -------
    float
        The mean CPU time of one ``run`` call, ms.
    """
    from robq_sim.runner import run
    from robq_sim.scenarios import load_scenario

    todo = list(seeds) if seeds is not None else list(range(runs))
    sc = load_scenario("paper-example2")
    run(sc, seed=todo[0] if todo else 0, controller=controller, backend=backend, noise=noise,
        figures=False, progress=False)
    t0 = time.process_time()
    for s in todo:
        run(sc, seed=s, controller=controller, backend=backend, noise=noise, figures=False,
            progress=False)
    return 1e3 * (time.process_time() - t0) / max(len(todo), 1)


#: Runs timed alone on each worker before and after every round (seeds evenly spaced over
#: the campaign's).
ALONE_RUNS = 20


def _alone_ms(client: Any, seeds: Sequence[int], controller: str, backend: str,
              noise: str) -> float:
    """Mean CPU (ms) of one run timed alone in each worker process, over the workers."""
    per = client.run(run_cpu_ms, 0, controller, backend, noise, list(seeds))
    return float(np.mean(list(per.values())))


def campaign_throughput(n_runs: int = 10000, *, controller: str = "robust", backend: str = "fast",
                        noise: str = "uniform", scheduler: str | None = None,
                        workers: int | None = None, out_dir: str | Path | None = None,
                        progress: bool | None = False, rounds: int = 4) -> dict[str, Any]:
    """Runs per second of a campaign of ``n_runs`` paper-example2 runs (seeds 0..n-1), and
    the CPU it adds to each run, interleaved with the run alone.

    The cluster (a LocalCluster of ``workers`` processes, or the external ``scheduler``'s)
    is started, each worker warmed (imports, one run) and the client too (a campaign of one
    run per worker, not counted) first. The seeds are then cut into
    ``rounds`` campaigns (round r: seeds r, r + rounds, ...), each through
    :func:`run_campaign` against that scheduler into a directory of its own, and the CPU
    time of this process, the scheduler and every worker (each read in its own process) is
    taken before and after each. Before the first round and after every round,
    :data:`ALONE_RUNS` seeds spread over the range are timed alone in each worker (the same
    warm processes, no campaign around them); a round's overhead is its CPU per run minus
    the mean of the alone figures on either side of it.

    Parameters
    ----------
    n_runs : int, optional
        The runs (seeds 0..n_runs-1), over all rounds.
    controller, backend, noise : str, optional
        The runs' controller, backend and noise.
    scheduler : str, optional
        An external Dask scheduler's address; None starts a LocalCluster.
    workers : int, optional
        The LocalCluster's worker processes (default 2).
    out_dir : str or pathlib.Path, optional
        Where the campaigns are written, one subdirectory per round (None: a temporary
        directory, removed).
    progress : bool, optional
        A progress bar.
    rounds : int, optional
        The campaigns the seeds are cut into (default 4; at most ``n_runs``).

    Returns
    -------
    dict
        n_runs, executed, wall_s (the campaigns alone, s), runs_per_s, mean_run_s (s, in the
        worker), workers, ok, cpu_ms_per_run (every process, ms, all rounds), run_cpu_ms
        (one run alone in the workers, ms, mean of the interleaved figures),
        overhead_ms_per_run (the median over the rounds of CPU per run minus the run alone),
        overhead_ms_range (its min and max over the rounds), outside_runs_ms_per_run (the
        median over the rounds of CPU per run minus the CPU the workers' threads spent inside
        the runs in that round: Dask's and the campaign's machinery, measured in the same
        round, free of the noise of comparing two moments) and outside_runs_ms_range, rounds
        (per round: runs, wall_s, runs_per_s, cpu_ms_per_run, run_cpu_ms, overhead_ms,
        in_run_cpu_ms, outside_runs_ms), cpu_ms_per_run_by_process
        (client, scheduler, nannies, workers: a LocalCluster's scheduler and nannies are
        counted in the client, the process they run in).

    Raises
    ------
    ConfigError
        For ``n_runs`` or ``rounds`` not a whole number >= 1.
    """
    if not isinstance(n_runs, int) or n_runs < 1:
        raise ConfigError(f"n_runs: expected a whole number >= 1, found {n_runs!r}")
    if not isinstance(rounds, int) or isinstance(rounds, bool) or rounds < 1:
        raise ConfigError(f"rounds: expected a whole number >= 1, found {rounds!r}")
    rounds = min(rounds, n_runs)
    # every round a sample of the whole seed range (strided), as the runs timed alone are
    seed_sets = [tuple(range(r, n_runs, rounds)) for r in range(rounds)]
    alone_seeds = sorted({int(s) for s in np.linspace(0, n_runs - 1, min(ALONE_RUNS, n_runs))})

    from robq_sim.warmup import compile_kernels

    compile_kernels()  # the workers find them cached (and take the compiled path)
    per_round: list[dict[str, Any]] = []
    parts_total = np.zeros(4)
    executed = 0
    run_s: list[float] = []
    statuses: list[str] = []
    with contextlib.ExitStack() as stack:
        if out_dir is None:
            root = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="robq-tp-")))
        else:
            root = Path(out_dir)
        client = stack.enter_context(dask_client(scheduler, workers))
        address = client.scheduler.address
        client.run(_warm)
        n_workers = len(client.scheduler_info()["workers"])
        # and the client: a campaign of one run per worker (its imports and first writes
        # are not per run), not counted
        run_campaign(CampaignSpec(name="throughput-warm", scenarios=("paper-example2",),
                                  controllers=(controller,), noise=(noise,),
                                  seeds=tuple(range(n_runs, n_runs + n_workers)),
                                  backend=backend, source="campaign_throughput"),
                     root / "warm", scheduler=address, progress=False)
        alone = [_alone_ms(client, alone_seeds, controller, backend, noise)]
        for r, seeds in enumerate(seed_sets):
            spec = CampaignSpec(name=f"throughput-{n_runs}-{r}", scenarios=("paper-example2",),
                                controllers=(controller,), noise=(noise,), seeds=seeds,
                                backend=backend, source="campaign_throughput")
            cpu0, in0 = _usage(client), _inside(client)
            t0 = time.perf_counter()
            table = run_campaign(spec, root / f"round-{r}", scheduler=address,
                                 progress=progress)
            wall = time.perf_counter() - t0
            parts = _usage(client) - cpu0
            inside = _inside(client) - in0
            alone.append(_alone_ms(client, alone_seeds, controller, backend, noise))
            done = int(table.schema.metadata[b"executed"])
            per_run = 1e3 * float(parts.sum()) / done if done else math.nan
            base = 0.5 * (alone[r] + alone[r + 1])
            in_runs = 1e3 * inside / done if done else math.nan
            per_round.append({"runs": done, "wall_s": wall,
                              "runs_per_s": done / wall if wall > 0 else math.nan,
                              "cpu_ms_per_run": per_run, "run_cpu_ms": base,
                              "overhead_ms": per_run - base, "in_run_cpu_ms": in_runs,
                              "outside_runs_ms": per_run - in_runs})
            parts_total += parts
            executed += done
            run_s.extend(table.column("wall_s").to_numpy().tolist())
            statuses.extend(table.column("status").to_pylist())
    wall = sum(r["wall_s"] for r in per_round)
    over = [r["overhead_ms"] for r in per_round]
    outside = [r["outside_runs_ms"] for r in per_round]
    return {
        "n_runs": n_runs, "executed": executed, "wall_s": wall,
        "runs_per_s": executed / wall if wall > 0 else math.nan,
        "mean_run_s": float(np.nanmean(run_s)) if run_s else math.nan,
        "workers": n_workers, "scheduler": scheduler or "LocalCluster",
        "ok": sum(s == "ok" for s in statuses), "controller": controller, "backend": backend,
        "cpu_ms_per_run": 1e3 * float(parts_total.sum()) / executed if executed else math.nan,
        "run_cpu_ms": float(np.mean(alone)),
        "overhead_ms_per_run": float(np.median(over)),
        "overhead_ms_range": (float(np.min(over)), float(np.max(over))),
        "outside_runs_ms_per_run": float(np.median(outside)),
        "outside_runs_ms_range": (float(np.min(outside)), float(np.max(outside))),
        "rounds": per_round,
        "cpu_ms_per_run_by_process": dict(zip(("client", "scheduler", "nannies", "workers"),
                                              (1e3 * parts_total / max(executed, 1)).tolist(),
                                              strict=True)),
    }
