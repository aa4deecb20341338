"""Seed batches: the train_combo calls of a grid that differ only by seed, trained as one batch.

`seed_batches` groups a grid's train_combo calls by the grid's (env, variant, sweep point) and by
everything in their config but the seed (their inputs differ, as each seed has its own models) and
cuts each group into batches of distinct seeds. `run_seed_batch` computes one batch as `run_stage`
computes one call: under every member's lock, members already in the store (or the mirror) are
found, not computed, and each computed member gets its own artifact under its own key, with the
files and manifest fields it gets when trained alone (and `seed_batch`, the keys trained together),
and its own checkpoint in its own scratch directory. Members resumed at different epochs cannot
share a step: each set at one epoch is trained as its own batch (a set of one alone). A member whose
run diverges is reported as failed; the others go on.
"""

from __future__ import annotations

import json
import logging
import os
import time
from collections import defaultdict
from contextlib import ExitStack
from typing import Hashable, Iterable, Optional, Sequence, Union

import torch
from filelock import FileLock

from combou_core import precision
from combou_core.batched import BatchedCombo
from combou_core.checkpoint import DivergenceError, rng_state, set_rng_state

from .extend import BATCH_MARK, CHECKPOINT
from .remote import mirror_from_env
from .runner import StageResult, _versions, input_artifacts
from .stages import STAGES, StageCall, StageContext, _hold, _train, combo_trainer, save_combo, stage_precision

log = logging.getLogger("combou")

BATCHED_STAGES = ("train_combo",)


def batchable(call: StageCall) -> bool:
    """Whether a call can train in a seed batch: a train_combo call whose variant does not filter U
    (CDS) and that does not capture CUDA graphs (`BatchedCombo` implements neither)."""
    c = call.config
    return (call.stage in BATCHED_STAGES and c["variant"].get("u_filter", "all") != "cds"
            and not c["combo"].get("cuda_graphs", False))


def seed_group(call: StageCall) -> str:
    """What members of one seed batch share: the call's stage and config without its seed."""
    return json.dumps([call.stage, {k: v for k, v in call.config.items() if k != "seed"}], sort_keys=True)


def seed_batches(calls: Iterable[tuple[Hashable, StageCall]], size: int) -> list[list[StageCall]]:
    """The distinct `batchable` calls among `calls`, each given with the caller's group (the grid's
    (env, variant, sweep point)), grouped by that and by `seed_group` in order of first appearance
    (a call that serves several groups goes with the first), each group in seed order and cut into
    batches of at most `size`. Calls of one seed in a group (the same config, other inputs) go to
    different batches."""
    if size < 1:
        raise ValueError(f"batch size must be >= 1, got {size}")
    groups: dict[tuple, list[StageCall]] = defaultdict(list)
    seen: set[str] = set()
    for where, c in calls:
        if batchable(c) and c.key not in seen:
            seen.add(c.key)
            groups[(where, seed_group(c))].append(c)
    out = []
    for members in groups.values():
        members.sort(key=lambda c: c.config["seed"])
        batches: list[list[StageCall]] = []
        for c in members:  # the first batch with room and without this seed
            b = next((b for b in batches if len(b) < size and all(x.config["seed"] != c.config["seed"] for x in b)), None)
            if b is None:
                batches.append([c])
            else:
                b.append(c)
        out += batches
    return out


def run_seed_batch(calls: Sequence[StageCall], ctxs: Sequence[StageContext],
                   force: Optional[Sequence[bool]] = None,
                   join_solo: bool = True) -> list[Union[StageResult, BaseException]]:
    """Compute (or find) every call of one seed batch; `ctxs[i]` is call i's context (its store is
    the batch's, its `on_epoch` the run's tracker). `join_solo` False: a run resumed from a checkpoint
    that a solo run wrote (one started before batching, or with run.batch_seeds = 1) goes on alone,
    so that it continues exactly as it began; runs that a batch started (`BATCH_MARK` in their
    scratch directory) resume together either way. Returns per call its StageResult, or the error
    its run failed with (a `DivergenceError`); any other error is raised."""
    if not calls or len(calls) != len(ctxs):
        raise ValueError("run_seed_batch: needs one context per call, and at least one call")
    groups = {seed_group(c) for c in calls}
    if len(groups) != 1 or not batchable(calls[0]):
        raise ValueError(f"run_seed_batch: {[c.label for c in calls]} are not {BATCHED_STAGES} calls differing only by seed")
    force = list(force or [False] * len(calls))
    store, t0 = ctxs[0].store, time.time()
    remote = mirror_from_env(store)
    results: dict[int, Union[StageResult, BaseException]] = {}
    with ExitStack() as locks:
        for c in sorted(calls, key=lambda c: c.key):  # one order for every process: no lock cycles
            locks.enter_context(FileLock(store.lock_dir() / f"{c.stage}-{c.key}.lock"))
        todo = []
        for i, c in enumerate(calls):
            art = store.get(c.stage, c.key)
            if art is not None and force[i]:
                store.discard(c.stage, c.key)
                store.clear_scratch(c.stage, c.key, keep=(CHECKPOINT, BATCH_MARK))  # the final state, for a longer run to extend
                art = None
            if art is None and remote and not force[i]:
                art = remote.pull(c.stage, c.key)
            if art is not None:
                results[i] = StageResult(c.stage, c.key, str(art.path), True, time.time() - t0, art.metrics)
            else:
                todo.append(i)
        built = {i: _build(calls[i], ctxs[i], remote) for i in todo}
        sets: dict[object, list[int]] = defaultdict(list)  # runs that can share a step: one epoch
        for i in todo:
            tr = built[i][0]
            started_solo = tr.resumed_from is not None and not (built[i][2] / BATCH_MARK).exists()
            sets[("alone", i) if started_solo and not join_solo else tr.epoch].append(i)
        for members in sets.values():
            results.update(_train_set(calls, ctxs, members, built, remote, t0))
    return [results[i] for i in range(len(calls))]


def _build(call: StageCall, ctx: StageContext, remote):
    """(trainer, the RNG state its construction left, its scratch directory): built as run_stage builds
    it, from a seed of its own key (the trainer then seeds itself or restores its checkpoint's state)."""
    store = ctx.store
    inputs = input_artifacts(call, store, remote)
    scratch = store.scratch_dir(call.stage, call.key)
    torch.set_num_threads(ctx.threads)
    torch.manual_seed(int(call.key[:15], 16))
    trainer = combo_trainer(call, inputs, ctx, scratch)
    return trainer, rng_state(), scratch


def _train_set(calls, ctxs, members: list[int], built, remote, t0: float) -> dict[int, Union[StageResult, BaseException]]:
    """Train runs `members` (built, at one epoch) to the end, alone or as one batch, and store each."""
    store = ctxs[0].store
    c0 = calls[members[0]]
    prec = stage_precision(c0.stage, c0.config.get("matmul_precision") or ctxs[members[0]].matmul_precision,
                           ctxs[members[0]].device)
    out: dict[int, Union[StageResult, BaseException]] = {}
    with precision.matmul_precision(prec):
        if len(members) == 1:
            (i,) = members
            trainer, rng, scratch = built[i]
            set_rng_state(rng)  # the stream the trainer's construction left, as in run_stage
            try:
                _train(trainer, trainer.cfg.epochs, calls[i], ctxs[i], scratch, "COMBO")
            except DivergenceError as e:
                return {i: e}
            trainers = {i: trainer}
        else:
            for i in members:  # these runs' checkpoints are a batch's from now on
                (built[i][2] / BATCH_MARK).write_text(json.dumps([calls[j].key for j in members]))

            def resume(i):  # each run's stream is the one its construction left
                return lambda: (set_rng_state(built[i][1]), built[i][0])[1]

            batch = BatchedCombo([resume(i) for i in members])
            trainers = dict(zip(members, batch.runs))
            log.info("%s: %d seeds as one batch (%s) from epoch %d", c0.stage, len(members),
                     ", ".join(calls[i].label for i in members), batch.epoch)
            for i, tr in trainers.items():  # a resumed run first reports the epochs its checkpoint holds
                for m in tr.history:
                    ctxs[i].report(calls[i].stage, m)
            hold = int(os.environ.get("COMBOU_HOLD_AFTER_EPOCH", "0"))
            for epoch_metrics in batch.run():
                for r, m in epoch_metrics.items():
                    ctxs[members[r]].report(calls[members[r]].stage, m)
                if hold and batch.epoch == hold:
                    for i in members:
                        (built[i][2] / "held").write_text(str(os.getpid()))
                    _hold(built[members[0]][2])
            for r, e in batch.failed.items():
                out[members[r]] = e
                del trainers[members[r]]
        for i, tr in trainers.items():
            c = calls[i]
            manifest = {"version": STAGES[c.stage].version, "config": c.config, "name": c.label,
                        "inputs": {n: up.key for n, up in c.inputs}, "versions": _versions(),
                        "matmul_precision": prec, "matmul_products": precision.products(prec),
                        "seed_batch": [calls[j].key for j in members]}
            with store.writer(c.stage, c.key, manifest) as d:
                manifest["metrics"] = save_combo(tr, c, d)
                manifest["seconds"] = time.time() - t0
            store.clear_scratch(c.stage, c.key, keep=(CHECKPOINT, BATCH_MARK))  # the final state, for a longer run to extend
            art = store.get(c.stage, c.key)
            assert art is not None
            if remote:
                remote.push(c.stage, c.key)
            out[i] = StageResult(c.stage, c.key, str(art.path), False, time.time() - t0, manifest["metrics"])
    return out
