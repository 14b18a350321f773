"""One executor interface: the local pool and a Dask cluster give the same results."""

from __future__ import annotations

import pytest

from sunram_lab.studies.closed_loop import ProcedureSettings, run_procedures
from sunram_lab.studies.sweep import DaskExecutor, LocalExecutor, executor_for

SEEDS = [3, 4]
COLUMNS = [
    "seed",
    "final_tip_error_mm",
    "target_error_mm",
    "path_error_mm",
    "reinsertions",
    "seconds",
]


def _square(x):
    return x * x


def test_local_pool_keeps_order():
    assert LocalExecutor(2).map(_square, range(7)) == [x * x for x in range(7)]
    assert LocalExecutor(1).map(_square, [3]) == [9]


def test_local_executor_rejects_zero_workers():
    with pytest.raises(ValueError, match="workers"):
        LocalExecutor(0)


def test_executor_for_picks_the_local_pool_without_a_scheduler():
    assert isinstance(executor_for(2, None), LocalExecutor)


def test_dask_local_cluster_gives_the_local_pools_results():
    distributed = pytest.importorskip("distributed")
    settings = ProcedureSettings()
    local = run_procedures(SEEDS, "open", settings, executor=LocalExecutor(2))
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=False, dashboard_address=None
    ) as cluster:
        with DaskExecutor(cluster) as executor:
            remote = run_procedures(SEEDS, "open", settings, executor=executor)
    assert local[COLUMNS].equals(remote[COLUMNS])
