"""robq-sim's own LocalCluster runs with LOCAL_CLUSTER_CONFIG in its scheduler and its
worker processes; the settings of this process are left as they were, and an external
scheduler (and its workers) keeps its owner's."""

from __future__ import annotations

import dask
import distributed
import pytest

from robq_sim.campaign.execute import LOCAL_CLUSTER_CONFIG, dask_client


def _worker_settings() -> dict[str, object]:
    import dask as dask_in_worker

    return {k: dask_in_worker.config.get(k) for k in LOCAL_CLUSTER_CONFIG}


def _scheduler_steals(dask_scheduler) -> bool:  # type: ignore[no-untyped-def]
    return "stealing" in dask_scheduler.extensions


def test_own_cluster_runs_with_the_lean_settings() -> None:
    before = {k: dask.config.get(k) for k in LOCAL_CLUSTER_CONFIG}
    assert before != LOCAL_CLUSTER_CONFIG  # the defaults differ: the check below can fail
    with dask_client(None, 1, dashboard="none") as client:
        settings = list(client.run(_worker_settings).values())
        assert settings == [LOCAL_CLUSTER_CONFIG]
        assert client.run_on_scheduler(_scheduler_steals) is False
    assert {k: dask.config.get(k) for k in LOCAL_CLUSTER_CONFIG} == before


def test_an_external_scheduler_keeps_its_owners_settings() -> None:
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                                  host="127.0.0.1", dashboard_address=None,
                                  silence_logs=40) as cluster:
        defaults = {k: dask.config.get(k) for k in LOCAL_CLUSTER_CONFIG}
        with dask_client(cluster.scheduler_address, None) as client:
            assert list(client.run(_worker_settings).values()) == [defaults]
            assert client.run_on_scheduler(_scheduler_steals) is True


@pytest.fixture(scope="module")
def external_scheduler(tmp_path_factory):
    """A `dask scheduler` and a `dask worker` (its nanny and one worker process) of their
    own, on 127.0.0.1, as a user would start them."""
    import json
    import subprocess
    import sys
    import time

    d = tmp_path_factory.mktemp("dask")
    sfile = d / "scheduler.json"
    common = ["--no-dashboard"]
    procs = [subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_scheduler", "--host",
                               "127.0.0.1", "--port", "0", "--scheduler-file", str(sfile),
                               *common], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        deadline = time.monotonic() + 60
        while not sfile.exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        procs.append(subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker",
                                       "--scheduler-file", str(sfile), "--nthreads", "1",
                                       "--host", "127.0.0.1", *common],
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        yield json.loads(sfile.read_text())["address"]
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            p.wait(timeout=30)


def test_usage_counts_an_external_schedulers_own_processes(external_scheduler) -> None:
    """The scheduler and the nanny of external processes are read each in its own process
    (they burn CPU while the cluster is idle: the readings grow); a LocalCluster's run in
    this process and are counted once, as the client's."""
    import time

    from robq_sim.campaign.throughput import _usage

    with dask_client(external_scheduler, None) as client:
        client.wait_for_workers(1, timeout=60)
        a = _usage(client)
        time.sleep(1.5)
        b = _usage(client)
    assert a.shape == (4,) and (b >= a).all()
    assert a[1] > 0 and a[2] > 0 and a[3] > 0  # scheduler, nanny, worker: each counted
    assert b[1] > a[1] and b[2] > a[2]
    with dask_client(None, 1, dashboard="none") as client:
        own = _usage(client)
    assert own[1] == 0.0 and own[2] == 0.0 and own[3] > 0
