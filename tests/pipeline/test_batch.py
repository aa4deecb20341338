"""Seed batches over the store (pipeline/batch.py): the train_combo calls that differ only by seed,
trained as one batch, each written under its own key with its solo run's metrics."""

import json
import logging
import math
import shutil

import pytest

from combou_core.config import ConfigError
from combou_core.variants import VARIANTS
from pipeline.batch import BATCH_MARK, run_seed_batch, seed_batches
from pipeline.config import load_config
from pipeline.plan import plan_run
from pipeline.portable import export_runs, import_export
from pipeline.runner import run_plan
from pipeline.stages import CHECKPOINT, StageContext, combo_trainer
from pipeline.store import ArtifactStore

OVERRIDES = ("combo.epochs=3", "combo.checkpoint_every=1", "combo.steps_per_epoch=20")
SEEDS = (0, 1, 2)


def _calls(home, variant="b1", seeds=SEEDS, overrides=OVERRIDES):
    store = ArtifactStore(home)
    cfg = load_config("smoke", overrides=overrides)
    return store, [plan_run(cfg, "hopper", VARIANTS[variant], s, store) for s in seeds]


@pytest.fixture(scope="module")
def upstream(tmp_path_factory):
    """A store holding every input of train_combo for seeds 0-2 (data, splits, dynamics, reward)."""
    home = tmp_path_factory.mktemp("upstream")
    store, plans = _calls(home)
    run_plan([p[s] for p in plans for s in ("train_dynamics", "train_reward")], StageContext(store, progress=False))
    return home


@pytest.fixture(scope="module")
def solo_histories(upstream, tmp_path_factory):
    home = tmp_path_factory.mktemp("solo")
    shutil.copytree(upstream, home, dirs_exist_ok=True)
    store, plans = _calls(home)
    run_plan([p["train_combo"] for p in plans], StageContext(store, progress=False))
    return [json.loads(store.get("train_combo", p["train_combo"].key).file("history.json").read_text()) for p in plans]


def _close(got, want):
    assert [m["epoch"] for m in got] == [m["epoch"] for m in want]
    for g, w in zip(got, want):
        keys = [k for k in w if not k.startswith("time/")]
        assert [k for k in g if not k.startswith("time/")] == keys
        for k in keys:
            assert math.isclose(g[k], w[k], rel_tol=1e-4, abs_tol=1e-5), (g["epoch"], k, g[k], w[k])


def test_batch_seeds_must_be_a_positive_integer():
    with pytest.raises(ConfigError, match=r"^RunSettings.batch_seeds: must be an integer >= 1 or null, got 0$"):
        load_config("smoke", overrides=("run.batch_seeds=0",))
    assert load_config("smoke", overrides=("run.batch_seeds=3",)).run.batch_seeds == 3
    assert load_config("smoke").run.batch_seeds is None


def test_seed_batches_group_the_calls_that_differ_only_by_seed(tmp_path):
    _, b1 = _calls(tmp_path)
    _, cql = _calls(tmp_path, "cql", seeds=(1, 0))
    items = [("g", c) for p in b1 + cql for c in (p["split"], p["train_combo"])] + [("g", b1[0]["train_combo"])]
    got = [[(c.config["variant"]["name"], c.config["seed"]) for c in b] for b in seed_batches(items, 2)]
    assert got == [[("b1", 0), ("b1", 1)], [("b1", 2)], [("cql", 0), ("cql", 1)]]
    assert [len(b) for b in seed_batches(items, 3)] == [3, 2]
    assert [len(b) for b in seed_batches(items, 1)] == [1, 1, 1, 1, 1]
    # Another group of the caller's (a sweep point) is batched apart, and a call that serves both
    # groups is batched once, with the first.
    _, b1_more = _calls(tmp_path, seeds=(3,))
    two = [("point0", p["train_combo"]) for p in b1] + [("point1", b1[0]["train_combo"]),
                                                         ("point1", b1_more[0]["train_combo"])]
    assert [[c.config["seed"] for c in b] for b in seed_batches(two, 3)] == [[0, 1, 2], [3]]
    # Calls of one seed with other inputs (v3 at two sizes of U) never share a batch.
    _, v3_small = _calls(tmp_path, "v3", seeds=(0,))
    _, v3_big = _calls(tmp_path, "v3", seeds=(0,), overrides=OVERRIDES + ("data.n_unlabeled=5000",))
    same_seed = [("g", v3_small[0]["train_combo"]), ("g", v3_big[0]["train_combo"])]
    assert same_seed[0][1].key != same_seed[1][1].key
    assert [len(b) for b in seed_batches(same_seed, 3)] == [1, 1]
    # CDS variants and BC are not batched (the batched step implements neither).
    _, cds = _calls(tmp_path, "cds_uds")
    _, bc = _calls(tmp_path, "bc")
    assert seed_batches([("g", p["train_combo"]) for p in cds] + [("g", p["train_bc"]) for p in bc], 3) == []
    # The key of a batched call is the key of the call trained alone: batching is in no key.
    _, batched = _calls(tmp_path, overrides=OVERRIDES + ("run.batch_seeds=3",))
    assert [p["train_combo"].key for p in batched] == [p["train_combo"].key for p in b1]


def test_a_seed_batch_writes_each_run_under_its_own_key_with_its_solo_runs_metrics(upstream, solo_histories, tmp_path):
    home = tmp_path / "batched"
    shutil.copytree(upstream, home)
    store, plans = _calls(home)
    calls = [p["train_combo"] for p in plans]
    reported = [[] for _ in calls]
    ctxs = [StageContext(store, progress=False, on_epoch=lambda stage, m, r=r: r.append(m["epoch"])) for r in reported]
    results = run_seed_batch(calls, ctxs)
    assert [r.key for r in results] == [c.key for c in calls] and not any(r.cached for r in results)
    assert reported == [[1, 2, 3]] * 3  # each run's epochs reach its own tracker
    for c, want in zip(calls, solo_histories):
        art = store.get("train_combo", c.key)
        assert {"policy.pt", "agent.pt", "history.json"} <= set(art.manifest["files"])
        assert art.manifest["seed_batch"] == [x.key for x in calls]
        _close(json.loads(art.file("history.json").read_text()), want)
        # scratch keeps only the final state, as run_stage leaves it (for a longer run to extend), and
        # the mark that a batch trained it (so that the longer run is a batch's again)
        assert sorted(p.name for p in store.scratch_path("train_combo", c.key).iterdir()) == [CHECKPOINT, BATCH_MARK]
    # Run again: every member is found in the store, nothing is trained.
    again = run_seed_batch(calls, [StageContext(store, progress=False)] * 3)
    assert all(r.cached for r in again)


def _stop_after_first_epoch(store, call):
    """A solo run of `call` stopped after epoch 1: its checkpoint in its scratch directory."""
    import torch

    inputs = {n: store.get(up.stage, up.key) for n, up in call.inputs}
    torch.manual_seed(int(call.key[:15], 16))
    tr = combo_trainer(call, inputs, StageContext(store, progress=False), store.scratch_dir(call.stage, call.key))
    for _ in tr.run():
        break
    assert (store.scratch_path(call.stage, call.key) / CHECKPOINT).exists()


def test_members_resumed_at_other_epochs_train_apart_and_still_match(upstream, solo_histories, tmp_path):
    home = tmp_path / "resumed"
    shutil.copytree(upstream, home)
    store, plans = _calls(home)
    calls = [p["train_combo"] for p in plans]
    _stop_after_first_epoch(store, calls[1])
    reported = [[] for _ in calls]
    ctxs = [StageContext(store, progress=False, on_epoch=lambda stage, m, r=r: r.append(m["epoch"])) for r in reported]
    results = run_seed_batch(calls, ctxs)
    assert [r.cached for r in results] == [False] * 3
    assert store.get("train_combo", calls[0].key).manifest["seed_batch"] == [calls[0].key, calls[2].key]
    assert store.get("train_combo", calls[1].key).manifest["seed_batch"] == [calls[1].key]
    assert reported[1] == [1, 2, 3]  # the resumed run reports the epoch its checkpoint holds, then the rest
    for c, want in zip(calls, solo_histories):
        _close(json.loads(store.get("train_combo", c.key).file("history.json").read_text()), want)
    # A set of one trains as run_stage trains it: seed 1's run equals the solo run exactly.
    untimed = lambda hs: [{k: v for k, v in h.items() if not k.startswith("time/")} for h in hs]  # noqa: E731
    alone = json.loads(store.get("train_combo", calls[1].key).file("history.json").read_text())
    assert untimed(alone) == untimed(solo_histories[1])


@pytest.mark.parametrize("join_solo", [False, True])
def test_runs_begun_alone_go_on_alone_unless_asked_and_a_batchs_runs_resume_together(upstream, tmp_path, join_solo):
    home = tmp_path / "begun"
    shutil.copytree(upstream, home)
    store, plans = _calls(home)
    calls = [p["train_combo"] for p in plans]
    for c in calls[:2]:  # seeds 0 and 1 begun as solo runs (no batch mark), stopped at epoch 1
        _stop_after_first_epoch(store, c)
    # Seed 2 begun by a batch (its mark), stopped at epoch 1 as well.
    _stop_after_first_epoch(store, calls[2])
    (store.scratch_path(calls[2].stage, calls[2].key) / BATCH_MARK).write_text(json.dumps([calls[2].key]))
    run_seed_batch(calls, [StageContext(store, progress=False)] * 3, join_solo=join_solo)
    together = [store.get("train_combo", c.key).manifest["seed_batch"] for c in calls]
    if join_solo:
        assert together == [[c.key for c in calls]] * 3
    else:
        assert together == [[c.key] for c in calls]


EXTENDED = ("combo.checkpoint_every=1", "combo.steps_per_epoch=20", "combo.schedule_epochs=4")


def _batch_to(home, epochs, caplog=None):
    """Seeds 0 and 1 of the EXTENDED lineage to `epochs`, as the grid's choice trains them (join_solo
    False): their calls, and the histories they end with."""
    store, plans = _calls(home, seeds=(0, 1), overrides=EXTENDED + (f"combo.epochs={epochs}",))
    calls = [p["train_combo"] for p in plans]
    if caplog is not None:
        caplog.clear()
    run_seed_batch(calls, [StageContext(store, progress=False)] * 2, join_solo=False)
    return store, plans, [json.loads(store.get("train_combo", c.key).file("history.json").read_text()) for c in calls]


def test_a_batchs_runs_extend_as_a_batch_also_in_another_home(upstream, tmp_path, caplog):
    caplog.set_level(logging.INFO, logger="combou")
    straight = tmp_path / "straight"
    shutil.copytree(upstream, straight)
    _, _, want = _batch_to(straight, 4)
    home = tmp_path / "extended"
    shutil.copytree(upstream, home)
    _, short_plans, short = _batch_to(home, 2)
    store, plans, got = _batch_to(home, 4, caplog)
    # Both extend their 2-epoch prefix and train on as one batch, ending where the straight batch ends.
    assert caplog.text.count("extends") == 2 and "2 seeds as one batch" in caplog.text and "from epoch 2" in caplog.text
    keys = [p["train_combo"].key for p in plans]
    for k, g, w, s in zip(keys, got, want, short):
        assert store.get("train_combo", k).manifest["seed_batch"] == keys
        assert [m["epoch"] for m in g] == [1, 2, 3, 4] and g[:2] == s  # the prefix's epochs, as they were
        _close(g, w)
    # Exported and imported into an empty home, the 2-epoch runs extend there as one batch too.
    index = export_runs(store, short_plans, tmp_path / "export")
    assert [c["seed_batch"] for c in index["checkpoints"]] == [[c["key"] for c in index["checkpoints"]]] * 2
    moved = tmp_path / "moved"
    import_export(ArtifactStore(moved), tmp_path / "export")
    store, plans, got = _batch_to(moved, 4, caplog)
    assert "2 seeds as one batch" in caplog.text and "from epoch 2" in caplog.text
    assert [store.get("train_combo", p["train_combo"].key).manifest["seed_batch"] for p in plans] == [keys] * 2
