"""The workers × threads rule of `combou grid` without --workers (flows/parallelism.py)."""

from __future__ import annotations

import pytest

from combou_core.variants import VARIANTS
from flows.parallelism import choose_batch_seeds, choose_parallelism, grid_width, usable_cores
from pipeline.config import load_config
from pipeline.plan import plan_run
from pipeline.store import ArtifactStore


@pytest.mark.parametrize("width, cores, expected", [
    (1, 2, (1, 1)),      # nothing to run beside it: one worker, one thread
    (2, 2, (2, 1)),      # one run: its dynamics and reward models side by side
    (10, 2, (2, 1)),     # more runs than cores: one worker per core, 1 thread each
    (3, 16, (3, 1)),     # fewer runs than cores: no idle workers, still 1 thread each
    (40, 16, (16, 1)),
])
def test_one_worker_per_core_up_to_the_grid_width_and_one_thread_each(width, cores, expected):
    assert choose_parallelism(width, "process", "cpu", cores) == expected
    assert choose_parallelism(width, "dask", "cpu", cores) == expected


def test_given_values_are_kept_and_threads_share_the_cores():
    assert choose_parallelism(10, "process", "cpu", 8, workers=3) == (3, 1)
    assert choose_parallelism(10, "process", "cpu", 8, threads=2) == (4, 2)  # 8 cores / 2 threads
    assert choose_parallelism(10, "process", "cpu", 8, workers=5, threads=4) == (5, 4)


def test_threads_of_one_process_a_gpu_and_a_remote_cluster_keep_one_worker():
    assert choose_parallelism(10, "local", "cpu", 8) == (1, 1)
    assert choose_parallelism(10, "process", "cuda", 8) == (1, 1)
    assert choose_parallelism(10, "dask", "cpu", 8, address="tcp://10.0.0.1:8786") == (1, 1)


def test_grid_width_counts_models_and_runs(tmp_path):
    cfg = load_config("smoke")
    store = ArtifactStore(tmp_path)
    one = {("hopper", "b1", 0): plan_run(cfg, "hopper", VARIANTS["b1"], 0, store)}
    assert grid_width(one) == 2  # P and R of one seed
    # b1 and b2 of one seed: P[L], R[L], P[L+U], R[L+U] -> 4 models; 2 runs
    two = {("hopper", v, 0): plan_run(cfg, "hopper", VARIANTS[v], 0, store) for v in ("b1", "b2")}
    models = {c[s].key for c in two.values() for s in ("train_dynamics", "train_reward")}
    assert grid_width(two) == max(len(models), 2)
    seeds = {("hopper", "b1", s): plan_run(cfg, "hopper", VARIANTS["b1"], s, store) for s in range(5)}
    assert grid_width(seeds) == 10  # 5 seeds x (P, R)


def test_usable_cores_is_positive():
    assert usable_cores() >= 1


@pytest.mark.parametrize("groups, workers, expected", [
    ([3], 2, 2),            # 3 seeds on 2 cores: a batch of 2 and a run alone
    ([3], 1, 3),            # one worker: all three at once
    ([3], 4, 1),            # a core per run: nothing gained by batching
    ([3, 3, 3, 3], 2, 3),   # more groups than workers: whole groups
    ([2, 5], 3, 3),         # 2 + 5 in batches of 3: 1 + 2 batches
    ([], 2, 1),
])
def test_the_grids_seed_batches_leave_no_more_batches_than_workers(groups, workers, expected):
    assert choose_batch_seeds(None, "cpu", workers, groups) == expected


def test_a_gpu_batches_every_seed_of_a_group_and_a_given_size_is_kept():
    assert choose_batch_seeds(None, "cuda", 1, [3, 5]) == 5
    assert choose_batch_seeds(1, "cuda", 1, [3, 5]) == 1
    assert choose_batch_seeds(4, "cpu", 8, [3]) == 4
