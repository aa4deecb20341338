"""K seed runs trained as one batch (batched.BatchedCombo): each run follows its solo run, its
checkpoint is a solo checkpoint, a diverging run leaves the batch, runs that cannot share one are refused."""

from __future__ import annotations

import math

import pytest
import torch

from combou_core.batched import BatchedCombo
from combou_core.checkpoint import safe_load
from combou_core.combo import ComboTrainer
from combou_core.config import CDSConfig
from combou_core.errors import CombouError
from combou_core.variants import VARIANTS

from core_testlib import PENDULUM, tiny_combo_config, without_timings

SEEDS = (0, 1, 2)
# fp32 tolerance: the batch's GEMMs have other shapes than the solo run's (the actors as one bmm, six
# critics per pass), so sums round differently; measured differences after 20 steps are ~1e-7 relative.
RTOL, ATOL = 1e-4, 1e-5


def solo(data, cfg, seed, variant="b1", checkpoint=None) -> ComboTrainer:
    return ComboTrainer(data, cfg, VARIANTS[variant], PENDULUM, seed=seed, checkpoint=checkpoint)


def batch(data, cfg, seeds=SEEDS, variant="b1", checkpoints=None) -> BatchedCombo:
    ck = checkpoints or [None] * len(seeds)
    return BatchedCombo([lambda s=s, c=c: solo(data, cfg, s, variant, c) for s, c in zip(seeds, ck)])


def run_batch(b: BatchedCombo) -> dict[int, list[dict]]:
    hist: dict[int, list[dict]] = {i: [] for i in range(len(b.runs))}
    for out in b.run():
        for i, m in out.items():
            hist[i].append(m)
    return hist


def assert_close_histories(got, want):
    got, want = without_timings(got), without_timings(want)
    assert [m["epoch"] for m in got] == [m["epoch"] for m in want]
    for g, w in zip(got, want):
        assert list(g) == list(w)  # the same metrics, in the same order
        for k in w:
            assert math.isclose(g[k], w[k], rel_tol=RTOL, abs_tol=ATOL), (g["epoch"], k, g[k], w[k])


def assert_close_agents(a, b):
    sa, sb = a.state_dict(), b.state_dict()
    assert list(sa) == list(sb)
    for k in sa:
        torch.testing.assert_close(sa[k], sb[k], rtol=RTOL, atol=ATOL, msg=k)


@pytest.mark.parametrize("variant", ["b1", "v2", "cql"])
def test_each_run_of_a_batch_of_three_follows_its_solo_run(pendulum_combo_data, pendulum_uds_combo_data, variant):
    # 4 epochs of 5 steps: the first 20 steps, metrics compared epoch by epoch (rollouts at steps 0 and 10).
    data = pendulum_uds_combo_data if variant != "b1" else pendulum_combo_data
    cfg = tiny_combo_config(epochs=4, steps_per_epoch=5, eval_episodes=1, eval_every=2)
    before = torch.get_rng_state()
    b = batch(data, cfg, variant=variant)
    assert torch.equal(torch.get_rng_state(), before)  # the caller's global stream is left as it was
    hist = run_batch(b)
    assert b.failed == {} and b.epoch == 4 and b.step == 20
    for i, seed in enumerate(SEEDS):
        alone = solo(data, cfg, seed, variant)
        want = list(alone.run())
        assert_close_histories(hist[i], want)
        assert "eval/return" in hist[i][1] and "loss/conservative" in hist[i][0]
        assert_close_agents(b.runs[i].agent, alone.agent)
        if alone.model_buffer is not None:
            assert b.runs[i].model_buffer.size == alone.model_buffer.size > 0
            torch.testing.assert_close(b.runs[i].model_buffer.obs, alone.model_buffer.obs, rtol=RTOL, atol=ATOL)
    # The runs differ from each other (their own seeds, not one run copied three times).
    assert hist[0][0]["loss/critic"] != hist[1][0]["loss/critic"] != hist[2][0]["loss/critic"]


@pytest.mark.parametrize("change", [
    {"conservative_form": "triplets"}, {"push_down_states": "variant"}, {"temperature": 0.5, "cql_weight": 1.0},
    {"sac": {"deterministic_backup": False, "auto_alpha": False}}, {"sac": {"num_critics": 3}},
    {"actor_lr_cosine": False},
], ids=lambda c: ",".join(f"{k}" if not isinstance(v, dict) else ",".join(v) for k, v in c.items()))
def test_every_branch_of_the_step_follows_the_solo_run(pendulum_combo_data, change):
    cfg = tiny_combo_config(epochs=2, steps_per_epoch=6, eval_episodes=0)
    change = dict(change)
    sac = change.pop("sac", None)
    cfg = cfg.replace(**change, **({"sac": cfg.sac.replace(**sac)} if sac else {}))
    hist = run_batch(batch(pendulum_combo_data, cfg, seeds=(3, 4)))
    for i, seed in enumerate((3, 4)):
        alone = solo(pendulum_combo_data, cfg, seed)
        assert_close_histories(hist[i], list(alone.run()))


def test_under_bf16_products_each_run_still_follows_its_solo_run(pendulum_combo_data):
    from combou_core.precision import bf16_kernels, current, matmul_precision

    if not bf16_kernels():
        pytest.skip("no bf16 GEMM kernels on this CPU: bf16 would run fp32")
    cfg = tiny_combo_config(epochs=4, steps_per_epoch=5, eval_episodes=0)
    with matmul_precision("bf16"):
        assert current() == "bf16"
        b = batch(pendulum_combo_data, cfg)
        hist = run_batch(b)
        for i, seed in enumerate(SEEDS):
            alone = solo(pendulum_combo_data, cfg, seed)
            assert_close_histories(hist[i], list(alone.run()))
            assert_close_agents(b.runs[i].agent, alone.agent)


def test_a_run_of_a_batch_resumes_alone_and_solo_runs_resume_as_a_batch(pendulum_combo_data, tmp_path):
    data = pendulum_combo_data
    cfg = tiny_combo_config(epochs=4, steps_per_epoch=5, eval_episodes=0, checkpoint_every=1)
    cks = [tmp_path / f"batched{s}.pt" for s in SEEDS]
    b = batch(data, cfg, checkpoints=cks)
    for out in b.run():
        if b.epoch == 2:
            break  # killed after epoch 2
    # Each checkpoint is a solo checkpoint: the keys, shapes and step of one written by a solo run.
    ref = tmp_path / "solo1.pt"
    for _ in solo(data, cfg.replace(epochs=2, schedule_epochs=4), 1, checkpoint=ref).run():
        pass
    mine, theirs = safe_load(cks[1]), safe_load(ref)
    assert set(mine) == set(theirs) and mine["step"] == theirs["step"] == 10

    def shapes(st):
        if isinstance(st, torch.Tensor):
            return tuple(st.shape)
        if isinstance(st, dict):
            return {k: shapes(v) for k, v in st.items() if k != "param_groups"}
        return type(st).__name__
    assert shapes(mine["agent"]) == shapes(theirs["agent"]) and shapes(mine["optim"]) == shapes(theirs["optim"])
    assert mine["sched"] == theirs["sched"] and mine["optim"]["actor_opt"]["param_groups"] == \
        theirs["optim"]["actor_opt"]["param_groups"]

    straight = solo(data, cfg, 1)
    full = list(straight.run())
    alone = solo(data, cfg, 1, checkpoint=cks[1])  # run 1 resumes alone
    assert alone.resumed_from == 2
    rest = list(alone.run())
    assert_close_histories(alone.history, full)
    assert_close_histories(rest, full[2:])
    assert_close_agents(alone.agent, straight.agent)
    assert alone.sched.get_last_lr() == straight.sched.get_last_lr()

    # Solo runs stopped at epoch 2 resume together.
    cks2 = [tmp_path / f"solo_then_batched{s}.pt" for s in SEEDS]
    for s, c in zip(SEEDS, cks2):
        for m in solo(data, cfg, s, checkpoint=c).run():
            if m["epoch"] == 2:
                break
    again = batch(data, cfg, checkpoints=cks2)
    assert [r.resumed_from for r in again.runs] == [2, 2, 2]
    hist = run_batch(again)
    assert [m["epoch"] for m in hist[1]] == [3, 4]
    assert_close_histories(again.runs[1].history, full)
    assert_close_agents(again.runs[1].agent, straight.agent)


def test_a_run_that_diverges_leaves_the_batch_and_the_others_go_on(pendulum_combo_data):
    cfg = tiny_combo_config(epochs=3, steps_per_epoch=5, eval_episodes=0)
    b = batch(pendulum_combo_data, cfg)
    with torch.no_grad():  # run 1's first critic layer (members 2 and 3 of the stacked six) becomes NaN
        b.critic.net.layers[0].weight[2:4] = float("nan")
    hist = run_batch(b)
    assert list(b.failed) == [1] and "combo diverged at epoch 1" in str(b.failed[1])
    assert [len(hist[i]) for i in range(3)] == [3, 0, 3] and b.active == [0, 2]
    for i in (0, 2):
        assert_close_histories(hist[i], list(solo(pendulum_combo_data, cfg, SEEDS[i]).run()))


def test_runs_that_cannot_share_a_batch_are_refused(pendulum_combo_data, pendulum_uds_combo_data, tmp_path):
    cfg = tiny_combo_config(epochs=2, steps_per_epoch=5, eval_episodes=0)
    ck = tmp_path / "one.pt"
    for _ in solo(pendulum_combo_data, cfg.replace(epochs=1), 1, checkpoint=ck).run():
        pass
    with pytest.raises(CombouError, match=r"run 1 \(seed 1\) cannot share the batch: it is at epoch 1 \(step 5\), "
                                          r"run 0 at epoch 0"):
        batch(pendulum_combo_data, cfg, seeds=(0, 1), checkpoints=[None, ck])
    with pytest.raises(CombouError, match="run 1 .* its ComboConfig differs"):
        BatchedCombo([lambda: solo(pendulum_combo_data, cfg, 0),
                      lambda: solo(pendulum_combo_data, cfg.replace(cql_weight=1.0), 1)])
    with pytest.raises(CombouError, match="run 0 .* filters U \\(CDS\\)"):
        BatchedCombo([lambda: ComboTrainer(pendulum_uds_combo_data, cfg, VARIANTS["cds_uds"], None, seed=0,
                                           cds=CDSConfig())])
    with pytest.raises(CombouError, match="needs at least one run"):
        BatchedCombo([])
