"""Task runners: Prefect's own (threads, processes) and its Dask and Ray integrations.

    local    ThreadPoolTaskRunner(max_workers=workers): stages in threads of the flow's process.
             workers=1 (the default) runs one stage at a time. With workers > 1 the stages share
             torch's global RNG and its matmul precision flag, so concurrent stages are not
             bit-reproducible; use process/dask.
    process  ProcessPoolTaskRunner(max_workers=workers): spawned worker processes on this machine,
             which exit when the launching process is gone (`flows.lifecycle.worker_init`).
    dask     prefect_dask.DaskTaskRunner: a temporary LocalCluster of `workers` single-threaded worker
             processes, or the scheduler at `address` (tcp://host:8786) with its own workers.
    ray      prefect_ray.RayTaskRunner: a temporary local Ray instance, or the cluster at `address`
             (ray://host:10001). Needs the extra: pip install -e .[ray].

Threads. Each stage sets torch to `threads` intra-op threads (`run_stage`), and worker processes get
OMP_NUM_THREADS / MKL_NUM_THREADS = `threads` in their environment (this process's environment for
thread and process pools; the Nanny's `env` for a local Dask cluster; Ray's `runtime_env`), so
`workers × threads` should not exceed the cores of a machine. Workers of a remote Dask cluster take
their environment from wherever they were started (docker/compose.yaml sets it).

GPUs. When the grid's device is cuda, the stages that compute on it (GPU_STAGES) ask the engine for
one GPU each, so a worker runs at most as many of them at once as it has GPUs; the CPU stages (data
generation, split, evaluation) ask for none:
  - Dask: the task is submitted under `dask.annotate(resources={"GPU": 1})`; the scheduler only runs it
    on a worker started with `--resources GPU=1` (one such worker per GPU, each pinned with
    CUDA_VISIBLE_DEVICES). A temporary local cluster gives each of its workers {"GPU": 1} (all on the
    visible GPUs). If no worker of a remote cluster declares a GPU, nothing is annotated (a warning
    says so): annotated tasks would wait forever.
  - Ray: the task is submitted inside `prefect_ray.context.remote_options(num_gpus=1)`; Ray places it
    on a node with a free GPU and sets CUDA_VISIBLE_DEVICES for it.
  - threads / processes: no scheduling; every stage uses the device as given.
"""

from __future__ import annotations

import logging
import os
from typing import Any, Optional

from combou_core.errors import CombouError

RUNNERS = ("local", "process", "dask", "ray")
GPU_STAGES = frozenset({"train_dynamics", "train_reward", "label_unlabeled", "train_combo", "train_bc"})

log = logging.getLogger("combou")


def needs_gpu(parameters: dict[str, Any]) -> bool:
    """Whether a submitted stage task (parameters `call`, `settings`) computes on a GPU."""
    call, settings = parameters.get("call"), parameters.get("settings") or {}
    stage = getattr(call, "stage", None)
    return str(settings.get("device", "cpu")).startswith("cuda") and stage in GPU_STAGES


def thread_env(threads: int) -> dict[str, str]:
    return {"OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads), "OPENBLAS_NUM_THREADS": str(threads)}


def _process_pool_runner_class():
    from prefect.task_runners import ProcessPoolTaskRunner

    class ProcessPoolRunner(ProcessPoolTaskRunner):
        """Prefect's process pool, with a thread per task to wait for its upstream tasks. Prefect waits in
        a thread pool as wide as the process pool, so tasks that wait on a long one (an evaluation on
        its COMBO run, a seed batch's follower on its leader) held every thread and the next runs'
        stages queued behind them with worker processes idle: a grid of two seed batches on two
        workers trained one batch at a time. Waiting costs a thread, not a process."""

        WAITING_THREADS = 256

        def __enter__(self):
            super().__enter__()
            narrow = getattr(self, "_resolver_executor", None)
            if narrow is not None:  # Prefect 3.9: ThreadPoolExecutor(max_workers=max_workers)
                from concurrent.futures import ThreadPoolExecutor

                self._resolver_executor = ThreadPoolExecutor(max_workers=self.WAITING_THREADS)
                narrow.shutdown(wait=False)
            return self

    return ProcessPoolRunner


def make_task_runner(kind: str, workers: int = 1, address: Optional[str] = None, threads: int = 1,
                     device: str = "cpu"):
    if kind not in RUNNERS:
        raise CombouError(f"unknown runner {kind!r}: choose from {', '.join(RUNNERS)}")
    if workers < 1:
        raise CombouError(f"--workers must be >= 1, got {workers}")
    if threads < 1:
        raise CombouError(f"run.threads must be >= 1, got {threads}")
    if address and kind in ("local", "process"):
        raise CombouError(f"--address is for the dask and ray runners, not {kind}")
    cores = os.cpu_count() or 1
    if not address and workers * threads > cores:
        log.warning("%d workers x %d threads > %d cores: stages will slow each other down", workers, threads, cores)
    # Thread and process pools inherit this process's environment (spawned workers copy it).
    for k, v in thread_env(threads).items():
        os.environ.setdefault(k, v)
    gpu = str(device).startswith("cuda")
    if kind == "local":
        from prefect.task_runners import ThreadPoolTaskRunner

        return ThreadPoolTaskRunner(max_workers=workers)
    if kind == "process":
        from .lifecycle import worker_init

        # Each worker ignores SIGINT (the launcher stops it) and exits once the launcher is gone, even
        # killed by SIGKILL (flows/lifecycle.py).
        return _process_pool_runner_class()(max_workers=workers, initializer=worker_init, initargs=(os.getpid(),))
    if kind == "dask":
        cls = dask_runner_class()
        logging.getLogger("distributed").setLevel(logging.WARNING)  # the cluster's start/stop chatter
        if address:
            return cls(address=address, gpu=gpu)
        # No dashboard; the scheduler's own HTTP routes (health, metrics) on a free loopback port, not
        # :8787 (where two grids at once would collide).
        kwargs: dict[str, Any] = {"n_workers": workers, "threads_per_worker": 1, "processes": True,
                                  "dashboard_address": None, "scheduler_kwargs": {"dashboard_address": "127.0.0.1:0"},
                                  "host": "127.0.0.1", "env": thread_env(threads)}
        if gpu:
            kwargs["resources"] = {"GPU": 1}
        return cls(cluster_kwargs=kwargs, gpu=gpu)
    cls = ray_runner_class()
    init: dict[str, Any] = {"runtime_env": {"env_vars": thread_env(threads)}}
    if address:
        return cls(address=address, init_kwargs=init, gpu=gpu)
    return cls(init_kwargs={**init, "num_cpus": workers * threads}, gpu=gpu)


class _GpuFlag:
    """The `gpu` setting both engine runners carry; Prefect duplicates and compares runners, so the
    flag must survive `duplicate()` and count in `==`."""

    def __init__(self, *args, gpu: bool = False, **kwargs):
        super().__init__(*args, **kwargs)
        self.gpu = gpu

    def duplicate(self):  # the flow engine runs a duplicate: keep our settings
        new = super().duplicate()
        new.gpu = self.gpu
        return new

    def __eq__(self, other: object) -> bool:
        return super().__eq__(other) and getattr(other, "gpu", None) == self.gpu


_CLASSES: dict[str, type] = {}


def dask_runner_class() -> type:
    """DaskTaskRunner that asks for a GPU per GPU stage (see the module docstring)."""
    if "dask" in _CLASSES:
        return _CLASSES["dask"]
    try:
        import dask
        from prefect_dask import DaskTaskRunner
    except ImportError:
        raise CombouError("the dask runner needs the extra: pip install -e .[dask]") from None

    class CombouDaskTaskRunner(_GpuFlag, DaskTaskRunner):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            self._gpu_ok: Optional[bool] = None

        def _cluster_has_gpus(self) -> bool:
            if self._gpu_ok is None:
                info = self.client.scheduler_info()
                slots = sum(float(w.get("resources", {}).get("GPU", 0)) for w in info.get("workers", {}).values())
                self._gpu_ok = slots > 0
                if not self._gpu_ok:
                    log.warning("device is cuda but no Dask worker declares a GPU (start workers with "
                                "--resources GPU=1): GPU stages are scheduled like CPU stages")
            return self._gpu_ok

        def submit(self, task, parameters, wait_for=None, dependencies=None):
            if self.gpu and needs_gpu(parameters) and self._cluster_has_gpus():
                # Client.submit merges dask's current annotations into the task it sends the scheduler.
                with dask.annotate(resources={"GPU": 1}):
                    return super().submit(task, parameters, wait_for=wait_for, dependencies=dependencies)
            return super().submit(task, parameters, wait_for=wait_for, dependencies=dependencies)

    _CLASSES["dask"] = CombouDaskTaskRunner
    return CombouDaskTaskRunner


def ray_runner_class() -> type:
    """RayTaskRunner that asks for a GPU per GPU stage (see the module docstring)."""
    if "ray" in _CLASSES:
        return _CLASSES["ray"]
    try:
        from prefect_ray import RayTaskRunner
        from prefect_ray.context import remote_options
    except ImportError:
        raise CombouError("the ray runner needs the extra: pip install -e .[ray]") from None

    class CombouRayTaskRunner(_GpuFlag, RayTaskRunner):
        def submit(self, task, parameters, wait_for=None, dependencies=None):
            if self.gpu and needs_gpu(parameters):
                # RayTaskRunner.submit reads the remote options of the current context.
                with remote_options(num_gpus=1):
                    return super().submit(task, parameters, wait_for=wait_for, dependencies=dependencies)
            return super().submit(task, parameters, wait_for=wait_for, dependencies=dependencies)

    _CLASSES["ray"] = CombouRayTaskRunner
    return CombouRayTaskRunner
