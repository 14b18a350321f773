"""Sweeps through one executor interface: a local process pool, or a Dask cluster.

An executor has ``map(function, tasks) -> list`` (results in the order of ``tasks``); every task
carries its own seed, so the results do not depend on where or in which order the tasks run.

``LocalExecutor(workers)``
    in this process for ``workers=1``, else a ``concurrent.futures.ProcessPoolExecutor``.
``DaskExecutor(address)``
    the same tasks on a Dask distributed cluster (``distributed.Client(address)``, e.g.
    ``tcp://10.0.0.5:8786``), for a sweep that outgrows one machine. Needs the optional extra
    ``pip install -e ".[cluster]"``; the workers need sunram_lab installed too.

``executor_for(workers=..., scheduler=...)`` picks one: the scheduler address when given, else the
local pool.
"""

from __future__ import annotations

import concurrent.futures
import os

__all__ = ["LocalExecutor", "DaskExecutor", "executor_for"]


class LocalExecutor:
    """Tasks on this machine: in-process (``workers=1``) or in a process pool.

    Parameters
    ----------
    workers : processes (None: ``os.cpu_count()``).
    """

    def __init__(self, workers: int | None = 1):
        n = os.cpu_count() or 1 if workers is None else int(workers)
        if n < 1:
            raise ValueError(f"workers: expected an integer >= 1, got {workers!r}")
        self.workers = n

    def map(self, function, tasks) -> list:
        """``[function(t) for t in tasks]``, in order."""
        tasks = list(tasks)
        if self.workers == 1 or len(tasks) <= 1:
            return [function(t) for t in tasks]
        with concurrent.futures.ProcessPoolExecutor(max_workers=self.workers) as pool:
            return list(
                pool.map(function, tasks, chunksize=max(1, len(tasks) // (4 * self.workers)))
            )

    def __repr__(self) -> str:
        return f"LocalExecutor(workers={self.workers})"


class DaskExecutor:
    """Tasks on a Dask distributed cluster.

    Parameters
    ----------
    address : the scheduler (``"tcp://host:8786"``), or a ``distributed.Client`` /
        ``LocalCluster`` already made (then it is not closed here).
    """

    def __init__(self, address):
        try:
            import distributed
        except ImportError as exc:  # the optional extra
            raise ImportError(
                "a Dask scheduler was asked for but dask.distributed is not installed: "
                'pip install -e ".[cluster]"'
            ) from exc
        self._own = False
        if isinstance(address, distributed.Client):
            self.client = address
        elif isinstance(address, str):
            self.client = distributed.Client(address)
            self._own = True
        else:  # a cluster object (LocalCluster, ...)
            self.client = distributed.Client(address)
            self._own = True

    def map(self, function, tasks) -> list:
        """``[function(t) for t in tasks]`` on the cluster, in order."""
        tasks = list(tasks)
        futures = self.client.map(function, tasks, pure=False)
        return self.client.gather(futures)

    def close(self) -> None:
        if self._own:
            self.client.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __repr__(self) -> str:
        return f"DaskExecutor({self.client.scheduler.address if self.client.scheduler else ''})"


def executor_for(workers: int | None = 1, scheduler: str | None = None):
    """The Dask executor for a scheduler address, else the local pool of ``workers``."""
    if scheduler:
        return DaskExecutor(scheduler)
    return LocalExecutor(workers)
