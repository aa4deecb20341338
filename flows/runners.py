"""Task runners: Prefect's own (threads, processes) and its Dask and Ray integrations.

Each stage sets torch to `threads` intra-op threads, so `workers × threads` should not exceed the
cores of a machine: the default local runner runs one stage at a time.
"""

from __future__ import annotations

import os
from typing import Optional

from combou_core.errors import CombouError

RUNNERS = ("local", "process", "dask", "ray")


def make_task_runner(kind: str, workers: int = 1, address: Optional[str] = None, threads: int = 1):
    if kind not in RUNNERS:
        raise CombouError(f"unknown runner {kind!r}: choose from {', '.join(RUNNERS)}")
    if workers < 1:
        raise CombouError(f"--workers must be >= 1, got {workers}")
    # Worker processes inherit these, so BLAS/OpenMP do not oversubscribe the cores either.
    os.environ.setdefault("OMP_NUM_THREADS", str(threads))
    os.environ.setdefault("MKL_NUM_THREADS", str(threads))
    if kind == "local":
        from prefect.task_runners import ThreadPoolTaskRunner

        return ThreadPoolTaskRunner(max_workers=workers)
    if kind == "process":
        from prefect.task_runners import ProcessPoolTaskRunner

        return ProcessPoolTaskRunner(max_workers=workers)
    if kind == "dask":
        try:
            from prefect_dask import DaskTaskRunner
        except ImportError:
            raise CombouError("the dask runner needs the extra: pip install -e .[dask]") from None
        if address:
            return DaskTaskRunner(address=address)
        return DaskTaskRunner(cluster_kwargs={"n_workers": workers, "threads_per_worker": 1,
                                              "processes": True, "dashboard_address": None})
    try:
        from prefect_ray import RayTaskRunner
    except ImportError:
        raise CombouError("the ray runner needs the extra: pip install -e .[ray]") from None
    return RayTaskRunner(address=address) if address else RayTaskRunner(init_kwargs={"num_cpus": workers})
