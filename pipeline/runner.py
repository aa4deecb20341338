"""Running a plan: what a stage call would do now (`call_state`), and computing it under a
cross-process file lock or finding it cached (`run_stage`, `run_plan`), with the optional
object-store mirror (COMBOU_REMOTE).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from typing import Optional

import numpy as np
import torch
from filelock import FileLock

from combou_core.checkpoint import safe_load
from combou_core.errors import CombouError
from combou_core import precision

from .remote import mirror_from_env
from .stages import CHECKPOINT, POLICY_STAGES, STAGES, StageCall, StageContext, stage_precision
from .store import ArtifactStore


CALL_STATES = ("cached", "in the mirror", "resumes", "to compute")


@dataclass(frozen=True)
class CallState:
    """What running a stage call would do now (`call_state`): one of CALL_STATES, and for "resumes"
    the epoch its checkpoint holds (None where the checkpoint does not load)."""
    kind: str
    epoch: Optional[int] = None

    def __str__(self) -> str:
        if self.kind != "resumes":
            return self.kind
        return f"resumes at epoch {self.epoch}" if self.epoch is not None else "resumes from a checkpoint that does not load"


def call_state(call: StageCall, store: ArtifactStore, remote=None) -> CallState:
    """Read without writing anything: in the store; in COMBOU_REMOTE's mirror (pulled, not computed);
    an unfinished run's checkpoint in its scratch directory (loaded weights-only for its epoch); or none."""
    if store.get(call.stage, call.key, verify=False) is not None:  # verify=False: no hashing, no moving aside
        return CallState("cached")
    if remote is not None and remote.has(call.stage, call.key):
        return CallState("in the mirror")
    ckpt = store.scratch_path(call.stage, call.key) / CHECKPOINT
    if not ckpt.exists():
        return CallState("to compute")
    try:
        return CallState("resumes", int(safe_load(ckpt)["epoch"]))
    except Exception:  # noqa: BLE001  the stage itself reports an unreadable checkpoint; this only says so
        return CallState("resumes")


# --- running -------------------------------------------------------------------------------------
@dataclass
class StageResult:
    stage: str
    key: str
    path: str
    cached: bool
    seconds: float
    metrics: dict = field(default_factory=dict)


def input_artifacts(call: StageCall, store: ArtifactStore, remote) -> dict:
    """The call's input artifacts by name, from the store or the mirror; a CombouError naming one missing."""
    inputs = {}
    for name, c in call.inputs:
        a = store.get(c.stage, c.key) or (remote.pull(c.stage, c.key) if remote else None)
        if a is None:
            raise CombouError(f"{call.stage} {call.label}: input {name} ({c.stage} {c.key}) is not in the store")
        inputs[name] = a
    return inputs


def run_stage(call: StageCall, ctx: StageContext, force: bool = False) -> StageResult:
    """Compute `call` (its inputs must be in the store) or find it cached. `force` recomputes it."""
    store, t0 = ctx.store, time.time()
    key = call.key
    remote = mirror_from_env(store)  # COMBOU_REMOTE: an optional object-store mirror of the store
    if call.fixed_key:
        art = store.get(call.stage, key) or (remote.pull(call.stage, key) if remote else None)
        if art is None:
            raise CombouError(f"{call.stage} {key} is missing from the store {store.root}")
        return StageResult(call.stage, key, str(art.path), True, 0.0, art.metrics)
    with FileLock(store.lock_dir() / f"{call.stage}-{key}.lock"):  # blocks while another process computes it
        art = store.get(call.stage, key)
        if art is not None and force:
            store.discard(call.stage, key)
            store.clear_scratch(call.stage, key)  # a finished run's final state, which would resume it
            art = None
        if art is None and remote and not force:
            art = remote.pull(call.stage, key)
        if art is not None:
            return StageResult(call.stage, key, str(art.path), True, time.time() - t0, art.metrics)
        inputs = input_artifacts(call, store, remote)
        torch.set_num_threads(ctx.threads)
        # Every stage starts from a seed of its own key: results never depend on what ran before in
        # the worker (thread, process, Dask or Ray), only on the stage's config and inputs.
        torch.manual_seed(int(key[:15], 16))
        scratch = store.scratch_dir(call.stage, key)
        # A key that holds an explicit precision fixes the setting; the CPU decides what it resolves to.
        prec = stage_precision(call.stage, call.config.get("matmul_precision") or ctx.matmul_precision, ctx.device)
        manifest = {"version": STAGES[call.stage].version, "config": call.config, "name": call.label,
                    "inputs": {n: c.key for n, c in call.inputs}, "versions": _versions(),
                    "matmul_precision": prec, "matmul_products": precision.products(prec)}
        with store.writer(call.stage, key, manifest) as out, precision.matmul_precision(prec):
            metrics = STAGES[call.stage].compute(call, inputs, out, ctx, scratch)
            manifest["metrics"] = metrics
            manifest["seconds"] = time.time() - t0
        # A policy stage keeps its final state, for a longer run of its lineage to extend (extend.py).
        store.clear_scratch(call.stage, key, keep=(CHECKPOINT,) if call.stage in POLICY_STAGES else ())
        art = store.get(call.stage, key)
        assert art is not None
        if remote:
            remote.push(call.stage, key)
        return StageResult(call.stage, key, str(art.path), False, time.time() - t0, metrics)


def _versions() -> dict:
    import gymnasium

    import combou_core

    return {"combou": combou_core.__version__, "torch": torch.__version__, "numpy": np.__version__,
            "gymnasium": gymnasium.__version__, "pid": os.getpid(), "cpu": precision.cpu_model()}


def run_plan(calls: list[StageCall], ctx: StageContext, force_keys: frozenset[str] = frozenset()) -> list[StageResult]:
    """Run calls (and their upstream) in dependency order, each unique key once."""
    seen: set[str] = set()
    results = []
    for top in calls:
        for c in top.walk():
            if c.key not in seen:
                seen.add(c.key)
                results.append(run_stage(c, ctx, force=c.key in force_keys))
    return results
