"""How many stages a grid runs at once (workers) and with how many torch threads each, when the
command line and the config leave them open (`combou grid` without `--workers`, `run.threads` null).

The rule, from bench/parallelism.py on a 2-core Intel Xeon (Sapphire Rapids, AMX; bench/RESULTS.md,
"Workers and threads"): a second intra-op thread makes a COMBO step cost more CPU than it saves in
wall time, at the cpu/study profiles' sizes and at the paper's, in fp32 and in bf16. So every worker
gets 1 thread, and a grid gets one worker per core, up to the number of stages it can run at once
(its width: its distinct dynamics and reward models, or its runs, whichever is more). A grid of a
single run still gets 2 workers: its dynamics and reward models train side by side.

The `local` runner keeps 1 worker: its stages are threads of one process, which share the GIL,
torch's random stream and the matmul precision flag; `process`, `dask` and `ray` get the rule.
A GPU grid keeps 1 worker (one device), and a remote cluster (`--address`) brings its own workers.

Seed batches (`run.batch_seeds`, `choose_batch_seeds`): COMBO runs that differ only by seed share one
batched step, which pays the step's fixed cost once for K runs but runs on one worker. On a GPU every
seed of a group goes in one batch; on CPU the batches are made as small as leaves no more of them than
there are workers (3 seeds on 2 workers: a batch of 2 and one run alone), so no core is left idle.
"""

from __future__ import annotations

import math
import os
from typing import Optional, Sequence


def usable_cores() -> int:
    """Cores this process may run on (its affinity mask, e.g. a container's CPU set)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def choose_parallelism(width: int, runner: str, device: str, cores: int, workers: Optional[int] = None,
                       threads: Optional[int] = None, address: Optional[str] = None) -> tuple[int, int]:
    """(workers, threads per worker); a value given (not None) is kept as it is."""
    threads = threads if threads is not None else 1
    if workers is None:
        if runner == "local" or str(device).startswith("cuda") or address:
            workers = 1
        else:
            workers = max(1, min(cores // threads, width))
    return workers, threads


def grid_width(plans: dict) -> int:
    """Stages a grid can run at once: its distinct dynamics + reward models (trained side by side),
    or its distinct policy runs (COMBO, CQL or BC), whichever is more. `plans`: plan_run's calls per
    run; model-free runs have no model stages."""
    from pipeline.plan import policy_call

    models = {calls[s].key for calls in plans.values() for s in ("train_dynamics", "train_reward") if s in calls}
    runs = {policy_call(calls).key for calls in plans.values()}
    return max(len(models), len(runs), 1)


def choose_batch_seeds(batch_seeds: Optional[int], device: str, workers: int, group_sizes: Sequence[int]) -> int:
    """Runs per seed batch: `batch_seeds` when given; else on a GPU the largest group (the seeds of
    one env, variant and sweep point), on CPU the smallest size that makes no more batches than
    `workers` (at most the largest group). `group_sizes`: the runs of each group."""
    if batch_seeds is not None:
        return batch_seeds
    largest = max(group_sizes, default=1)
    if str(device).startswith("cuda"):
        return largest
    for k in range(1, largest + 1):
        if sum(math.ceil(n / k) for n in group_sizes) <= max(1, workers):
            return k
    return largest
