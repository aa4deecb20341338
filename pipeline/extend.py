"""A policy run as the prefix of a longer one (`ComboConfig.schedule_epochs`).

A finished train_combo or train_bc run keeps its final checkpoint in its scratch directory (the
epoch loop's last save: parameters, Adam's and the schedule's state, the model buffer, the RNG state
and the history). A call for the same settings with a larger `epochs` (all else equal: the schedule's
horizon, every other setting and every input key) starts from the longest such finished run instead
of from epoch 0, and so ends with exactly the metrics of a run trained straight to its budget. Any
other difference is another lineage: a new run from scratch, never a mix.

What the final state costs: the COMBO model buffer dominates it, `rollout.start_states × horizon ×
retain` rows of (s, a, r, s', done): 250k rows, 42 MB for the study and budget profiles on Walker2d
(17 + 6 + 1 + 17 + 1 floats); 1.25M rows, 210 MB at the paper's settings. The nets and Adam's state
are under 2 MB at 128×128.
"""

from __future__ import annotations

import copy
import json
import logging
import shutil
from pathlib import Path
from typing import Optional

from combou_core.checkpoint import atomic_save, safe_load

from .store import Artifact, ArtifactStore

log = logging.getLogger("combou")

CHECKPOINT = "checkpoint.pt"
"""The file in a stage's scratch directory that a training stage resumes from (and, once the stage is
done, its final state)."""
BATCH_MARK = "seed_batch.json"
"""In a run's scratch directory beside its checkpoint: the run was (last) trained by a seed batch, whose
members' keys it lists (pipeline/batch.py). It stays with a finished run's final state, goes with it
into an extension and into an export, so that the runs a batch began go on as a batch."""
SECTION = {"train_combo": "combo", "train_bc": "bc"}
"""The config section that holds `epochs`, per extendable stage."""


def epochs_of(stage: str, config: dict) -> int:
    return int(config[SECTION[stage]]["epochs"])


def lineage(stage: str, config: dict) -> dict:
    """The config less its `epochs`, with the schedule's horizon written out: two calls of one lineage
    are the same run cut at different budgets. A COMBO run without `schedule_epochs` anneals over its
    own epochs, so its horizon (and lineage) moves with them: such runs never extend each other."""
    out = copy.deepcopy(config)
    sec = out[SECTION[stage]]
    epochs = sec.pop("epochs")
    if stage == "train_combo":
        sec["schedule_epochs"] = sec.get("schedule_epochs") or epochs
    return out


def finished_prefix(store: ArtifactStore, stage: str, config: dict, inputs: dict[str, str]) -> Optional[Artifact]:
    """The finished run of this lineage with the most epochs below `config`'s that kept its final
    state, or None."""
    if stage not in SECTION:
        return None
    want, epochs = lineage(stage, config), epochs_of(stage, config)
    best: Optional[Artifact] = None
    for art in store.list(stage):
        m = art.manifest
        if m.get("inputs") != inputs or not isinstance(m.get("config"), dict):
            continue
        try:
            theirs = epochs_of(stage, m["config"])
            same = lineage(stage, m["config"]) == want
        except (KeyError, TypeError, ValueError):
            continue
        if same and theirs < epochs and (store.scratch_path(stage, art.key) / CHECKPOINT).exists():
            if best is None or theirs > epochs_of(stage, best.manifest["config"]):
                best = art
    return best


def start_from_prefix(store: ArtifactStore, stage: str, config: dict, inputs: dict[str, str], scratch: Path,
                      eval_every: int) -> Optional[int]:
    """Seed `scratch`'s checkpoint with the final state of the longest finished prefix (when the call
    has no checkpoint of its own yet); the epoch it starts from, or None.

    A run evaluates at its last epoch whatever `eval_every` says; the longer run does not evaluate
    there unless the epoch is a multiple of it, so that evaluation leaves the copied history (it draws
    no random number: the policy is deterministic and the envs are seeded by epoch)."""
    if (scratch / CHECKPOINT).exists():
        return None
    prefix = finished_prefix(store, stage, config, inputs)
    if prefix is None:
        return None
    st = safe_load(store.scratch_path(stage, prefix.key) / CHECKPOINT)
    epoch = int(st["epoch"])
    if epoch % eval_every:
        history = json.loads(st["history"])
        history[-1] = {k: v for k, v in history[-1].items() if not (k.startswith("eval/") or k == "time/eval_s")}
        st["history"] = json.dumps(history)
    mark = store.scratch_path(stage, prefix.key) / BATCH_MARK
    if mark.exists():  # before the checkpoint: a checkpoint without its mark would go on alone
        scratch.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(mark, scratch / BATCH_MARK)
    atomic_save(st, scratch / CHECKPOINT)
    log.info("%s: extends %s from epoch %d", stage, prefix.key, epoch)
    return epoch
