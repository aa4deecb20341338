"""The plan of a run (`pipeline.plan.plan_run`): which stages each variant needs, which artifacts
variants share, which settings enter which keys, and the five paper variants' keys pinned."""

from __future__ import annotations

import pytest

from combou_core.variants import ABLATIONS, BASELINES, PAPER_VARIANTS, VARIANTS
from pipeline.config import load_config
from pipeline.plan import plan_run, policy_call
from pipeline.store import ArtifactStore

MODEL_STAGES = {"train_dynamics", "train_reward", "label_unlabeled"}

# evaluate's key hashes its config and its inputs' keys, recursively: pinning it pins every stage of
# the run (dataset, split, dynamics, reward, labels, train_combo). These are the keys of the running
# study's cached artifacts (study profile) and of the smoke grid, computed before the baselines' rows
# and columns were added to the variant table: a change here invalidates every cached run. They
# changed once on purpose (c0af31d): a stage that reads no U takes a split of L alone, so b1's
# keys and the R[L] of b2, v1 and v3 lost U's source and size (v2's, all on L∪U, are as they were).
# Before it: study b1 b6c1fbbcfad5ab518696, b2 1c2db233d212f7f945ad, v1 aab715f50266a2fe6fa8,
# v3 acf93b2564bad68f834d; smoke b1 8145b21237043548fd37, b2 3f0319f2551178531bf3,
# v1 08cce986527f4fb6e829, v3 3483917730ea0054db45.
PINNED_EVALUATE_KEYS = {
    ("study", "b1"): "5301a5a20dff4bd294f7", ("study", "b2"): "7a5f6d520a93d7f7e593",
    ("study", "v1"): "2be0bfc778f1629f0e4f", ("study", "v2"): "4d06992de098e38d0751",
    ("study", "v3"): "f1e5d5cefa7893be8c48",
    ("smoke", "b1"): "9756e5abc5cc472d0a96", ("smoke", "b2"): "d61e9436812de1553b6d",
    ("smoke", "v1"): "7904a6c798e7237c4efc", ("smoke", "v2"): "14152e36f7d0b9218bd4",
    ("smoke", "v3"): "4b19e978d7c29d8e8683",
}


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    return ArtifactStore(tmp_path_factory.mktemp("store"))


def plan(store, variant, profile="smoke", overrides=(), seed=0):
    return plan_run(load_config(profile, overrides=tuple(overrides)), "hopper", VARIANTS[variant], seed, store)


@pytest.mark.parametrize("profile, variant", sorted(PINNED_EVALUATE_KEYS))
def test_paper_variants_keys_are_unchanged(store, profile, variant):
    assert plan(store, variant, profile)["evaluate"].key == PINNED_EVALUATE_KEYS[(profile, variant)]


@pytest.mark.parametrize("variant", ["cql", "cql_uds", "cds_uds", "bc"])
def test_model_free_plans_have_no_dynamics_reward_or_labeling_stage(store, variant):
    calls = plan(store, variant)
    stages = {c.stage for c in calls["evaluate"].walk()}  # everything the grid would schedule or wait for
    assert not stages & MODEL_STAGES and not set(calls) & MODEL_STAGES
    policy = "train_bc" if variant == "bc" else "train_combo"
    assert stages == {"dataset", "split", policy, "evaluate"} and policy_call(calls).stage == policy
    assert [name for name, _ in policy_call(calls).inputs] == ["split"]


def test_combo_cds_reuses_v2s_models_and_only_cds_rows_hash_the_cds_settings(store):
    cc, v2 = plan(store, "combo_cds"), plan(store, "v2")
    for stage in ("train_dynamics", "train_reward"):
        assert cc[stage].key == v2[stage].key
    assert cc["train_combo"].key != v2["train_combo"].key and "cds" in cc["train_combo"].config
    changed = ("cds.percentile=90",)
    for v in ("cds_uds", "combo_cds"):
        assert plan(store, v, overrides=changed)["train_combo"].key != plan(store, v)["train_combo"].key
    for v in ("v2", "cql_uds", "b1"):
        assert plan(store, v, overrides=changed)["evaluate"].key == plan(store, v)["evaluate"].key


@pytest.mark.parametrize("ablation, row", [("v1_ustarts", "v1"), ("v2_lstarts", "v2")])
def test_an_ablation_reuses_its_paper_rows_models_and_has_its_own_policy(store, ablation, row):
    a, p = plan(store, ablation), plan(store, row)
    assert set(a) == set(p)  # the same stages: v1_ustarts reads U's states without labeling U
    for stage in set(a) - {"train_combo", "evaluate"}:
        assert a[stage].key == p[stage].key
    assert a["train_combo"].key != p["train_combo"].key


def test_bc_takes_its_loss_from_bc_and_its_budget_from_combo(store):
    calls = plan(store, "bc")
    cfg = calls["train_bc"].config["bc"]
    smoke = load_config("smoke")
    assert (cfg["epochs"], cfg["steps_per_epoch"], cfg["eval_episodes"]) == \
           (smoke.combo.epochs, smoke.combo.steps_per_epoch, smoke.combo.eval_episodes)
    assert tuple(cfg["actor_hidden"]) == smoke.combo.sac.actor_hidden and cfg["loss"] == "nll"
    assert plan(store, "bc", overrides=("bc.loss=mse",))["train_bc"].key != calls["train_bc"].key
    assert plan(store, "bc", overrides=("combo.epochs=7",))["train_bc"].config["bc"]["epochs"] == 7
    # BC reads the split only, L's part: the split of every variant that reads no U.
    assert calls["split"].key == plan(store, "b1")["split"].key == plan(store, "cql")["split"].key


def test_every_variant_has_one_policy_stage_and_an_evaluation(store):
    for v in (*PAPER_VARIANTS, *BASELINES, *ABLATIONS):
        calls = plan(store, v)
        assert sum(s in calls for s in ("train_combo", "train_bc")) == 1
        assert calls["evaluate"].inputs[0][1] is policy_call(calls)


U_SETTINGS = [("data.unlabeled_source=expert",), ("data.n_unlabeled=7000",)]


@pytest.mark.parametrize("changed", U_SETTINGS)
def test_a_variant_that_reads_no_u_has_the_same_keys_whatever_u_is(store, changed):
    """b1, cql and bc read L alone: their split has no U input, so a sweep over U's source or size
    trains them once per seed; every variant that reads U gets new keys from the split on."""
    for v in (*PAPER_VARIANTS, *BASELINES, *ABLATIONS):
        base, other = plan(store, v), plan(store, v, overrides=changed)
        if VARIANTS[v].uses_unlabeled:
            assert dict(base["split"].inputs).keys() == {"labeled", "unlabeled"}
            assert base["split"].key != other["split"].key and base["evaluate"].key != other["evaluate"].key, v
        else:
            assert [n for n, _ in base["split"].inputs] == ["labeled"] and "n_unlabeled" not in base["split"].config
            assert {k: c.key for k, c in base.items()} == {k: c.key for k, c in other.items()}, v
    # R[L] reads no U: one model whatever U is, shared by every variant that trains it
    r_l = {plan(store, v, overrides=o)["train_reward"].key for v in ("b1", "b2", "v1", "v3") for o in [(), *U_SETTINGS]}
    assert len(r_l) == 1
    assert plan(store, "v2")["train_reward"].key != plan(store, "v2", overrides=U_SETTINGS[0])["train_reward"].key
    # L's size is still in every key
    for v in ("b1", "bc", "v3"):
        assert plan(store, v, overrides=("data.n_labeled=700",))["split"].key != plan(store, v)["split"].key
