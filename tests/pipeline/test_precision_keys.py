"""The matmul precision and the artifact keys: a setting never changes the keys of fp32 runs or of
parts whose bf16 parity is shown; bf16 without shown parity is another experiment, with its own keys."""

from __future__ import annotations

import pytest

from combou_core import precision
from combou_core.variants import VARIANTS
from pipeline.config import load_config
from pipeline.plan import plan_run
from pipeline.stages import TRAINING_STAGES
from pipeline.store import ArtifactStore

# Keys of artifacts a store made before the setting existed holds (the study profile's, computed with
# the code of commit 26c3d56): a change that moved them would recompute a whole study. The profile
# then rolled out 1 step on Walker2d (5 since 118dffa: other walker2d COMBO keys, on purpose), so
# the walker2d key is checked with that setting given explicitly. Commit c0af31d moved these on purpose:
# b1's stages and every R[L] read a split of L alone (tests/pipeline/test_plan.py has the old keys).
STUDY_THEN = ('env_overrides={"walker2d": {"combo.rollout.horizon": 1}}',)
STUDY_KEYS = {("hopper", "b1", 0, "train_dynamics"): "4bf99a87fe11b4848414",
              ("hopper", "b1", 0, "train_reward"): "b6bc4802ff8d6be8cf4b",
              ("hopper", "b1", 0, "train_combo"): "35ff78f8b9754349fe8a",
              ("hopper", "v3", 0, "label_unlabeled"): "e27086bbd2f78b2052b8",
              ("walker2d", "v3", 1, "train_combo"): "53383ca0938c383fd253"}


def _keys(tmp_path, setting: str, profile: str = "study", overrides: tuple[str, ...] = ()) -> dict:
    cfg = load_config(profile, overrides=(f"run.matmul_precision={setting}", *overrides))
    store = ArtifactStore(tmp_path)
    return {(e, v, s, stage): c.key for e in ("hopper", "walker2d") for v in ("b1", "v3") for s in (0, 1)
            for stage, c in plan_run(cfg, e, VARIANTS[v], s, store).items()}


@pytest.mark.parametrize("kernels", [False, True])
def test_auto_keeps_the_keys_of_existing_artifacts_on_every_cpu(kernels, tmp_path, monkeypatch):
    monkeypatch.setattr(precision, "bf16_kernels", lambda: kernels)
    keys = _keys(tmp_path, "auto", overrides=STUDY_THEN)
    for k, key in STUDY_KEYS.items():
        assert keys[k] == key, k


@pytest.mark.parametrize("kernels", [False, True])
def test_an_explicit_precision_gets_keys_of_its_own(kernels, tmp_path, monkeypatch):
    """`highest` and `bf16` asked for are a comparison that can be rerun: each keeps its own training
    keys (and what reads them), apart from each other and from `auto`'s; the data's keys are shared."""
    monkeypatch.setattr(precision, "bf16_kernels", lambda: kernels)
    auto, fp32, bf16 = _keys(tmp_path, "auto"), _keys(tmp_path, "highest"), _keys(tmp_path, "bf16")
    for k in auto:
        stage = k[3]
        moved = stage in TRAINING_STAGES or stage in ("label_unlabeled", "evaluate")  # and what reads them
        assert (auto[k] != fp32[k]) == moved and (auto[k] != bf16[k]) == moved and (fp32[k] != bf16[k]) == moved, k
