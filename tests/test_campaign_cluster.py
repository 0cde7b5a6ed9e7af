"""robq-sim's own LocalCluster runs with LOCAL_CLUSTER_CONFIG in its scheduler and its
worker processes; the settings of this process are left as they were, and an external
scheduler (and its workers) keeps its owner's."""

from __future__ import annotations

import dask
import distributed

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
