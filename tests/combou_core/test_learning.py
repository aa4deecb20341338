"""End to end: COMBO (b1) learns InvertedPendulum-v5 from 5000 expert transitions collected here, and
so does each baseline row (CQL, CQL+UDS, CDS+UDS, COMBO+CDS, with 5000 random transitions as U; BC).

Recipe, measured on the loaded 2-core box: 64x64 actor and critics, actor_lr 1e-3, critic_lr 1e-3,
init_alpha 0.1, alpha_lr 1e-3, cql_weight 5, no actor cosine schedule, model rollouts of 1000 starts x
5 steps every 250 gradient steps (5 rounds kept), 250 steps per epoch, 5 evaluation episodes per
epoch. With critic_lr 1e-3 it reached the expert's 1000 at epochs 5-8 over seeds 0-4 (~5-9 s an epoch);
with the default critic_lr 3e-4 it took epochs 14-17 (seeds 0-2; neither gamma 0.95 nor tau 0.02
changed that), too close to the budget. The test stops at the first epoch with return >= 900 and
allows 20 epochs. The bf16 case (on a CPU with AMX) trains the dynamics and reward ensembles and COMBO
with bf16 products (combou_core/precision.py) and must reach the same bar.
"""

from __future__ import annotations

import dataclasses
import time

import pytest
import torch

from combou_core import precision
from combou_core.bc import BCTrainer
from combou_core.combo import ComboData, ComboTrainer
from combou_core.config import BCConfig, ComboConfig, RolloutConfig
from combou_core.envs import termination_fn
from combou_core.variants import VARIANTS

from core_testlib import PENDULUM, train_pendulum_models

EPOCH_BUDGET = 20


def _models_in(prec: str, L) -> tuple:
    """The conftest's dynamics and reward ensembles, trained at `prec`."""
    with precision.matmul_precision(prec):
        torch.manual_seed(0)
        return train_pendulum_models(L)


@pytest.mark.parametrize("prec", ["highest", pytest.param("bf16", marks=pytest.mark.skipif(
    not precision.bf16_kernels(), reason="no bf16 kernels: bf16 resolves to fp32 on this CPU"))])
def test_combo_b1_reaches_90_percent_of_expert_on_inverted_pendulum(prec, pendulum_data, pendulum_combo_data):
    if prec == "bf16":
        dyn, rew = _models_in("bf16", pendulum_data["buffer"])
        pendulum_combo_data = ComboData(pendulum_data["buffer"], None, dyn, rew, termination_fn(PENDULUM),
                                        (-3.0,), (3.0,))
    expert_return = sum(pendulum_data["returns"]) / len(pendulum_data["returns"])
    assert expert_return == 1000.0
    assert pendulum_data["buffer"].size == 5000
    trainer = ComboTrainer(pendulum_combo_data, recipe(), VARIANTS["b1"], PENDULUM, seed=0)
    t0 = time.time()
    returns = []
    with precision.matmul_precision(prec):
        for m in trainer.run():
            assert precision.current() == prec  # the trainer runs (and keeps) the block's precision
            returns.append(m["eval/return"])
            if m["eval/return"] >= 0.9 * expert_return:
                break
    elapsed = time.time() - t0
    assert returns[-1] >= 0.9 * expert_return, (
        f"COMBO b1 stayed below 90% of the expert ({0.9 * expert_return}) for {EPOCH_BUDGET} epochs: "
        f"returns by epoch {returns}")
    print(f"{prec}: reached {returns[-1]} at epoch {len(returns)} in {elapsed:.0f} s; returns {returns}")


# --- the baselines, on the same data and recipe ------------------------------------------------------
def recipe(**changes) -> ComboConfig:
    """The measured b1 recipe (its rollout settings are unused by the model-free rows)."""
    base = ComboConfig()
    cfg = ComboConfig(
        sac=base.sac.replace(actor_hidden=(64, 64), critic_hidden=(64, 64), actor_lr=1e-3, critic_lr=1e-3,
                             init_alpha=0.1, alpha_lr=1e-3),
        rollout=RolloutConfig(start_states=1000, horizon=5, every=250, retain=5),
        epochs=EPOCH_BUDGET, steps_per_epoch=250, eval_episodes=5, cql_weight=5.0, actor_lr_cosine=False)
    return cfg.replace(**changes)


def first_epoch_at_90_percent(run, name: str) -> list[float]:
    t0 = time.time()
    returns = []
    for m in run():
        returns.append(m["eval/return"])
        if m["eval/return"] >= 900.0:
            break
    assert returns[-1] >= 900.0, (f"{name} stayed below 90% of the expert (900) for {len(returns)} epochs: "
                                  f"returns by epoch {returns}")
    print(f"{name}: reached {returns[-1]} at epoch {len(returns)} in {time.time() - t0:.0f} s; returns {returns}")
    return returns


@pytest.mark.parametrize("name", ["cql", "cql_uds", "cds_uds", "combo_cds"])
def test_baseline_reaches_90_percent_of_expert_on_inverted_pendulum(name, pendulum_combo_data, pendulum_uds_combo_data):
    """CQL on L; CQL+UDS and CDS+UDS on L plus 5000 random transitions with reward 0 (no model:
    ComboData without dynamics or reward model); COMBO+CDS with v2's models (P and R on L∪U)."""
    v = VARIANTS[name]
    data = pendulum_combo_data if name == "cql" else pendulum_uds_combo_data
    if not v.uses_model:
        data = dataclasses.replace(data, dynamics=None, reward_model=None)
    trainer = ComboTrainer(data, recipe(), v, PENDULUM, seed=0)
    assert (trainer.model_buffer is None) == (not v.uses_model)
    first_epoch_at_90_percent(trainer.run, name)
    if v.uses_model:
        assert trainer.model_buffer.size > 0
    if v.u_filter == "cds":  # the filter ran, and kept some but not all of U's rows
        kept = [h["cds/kept_fraction"] for h in trainer.history]
        assert all(0 < k < 1 for k in kept), kept


@pytest.mark.parametrize("loss", ["nll", "mse"])
def test_bc_reaches_90_percent_of_expert_on_inverted_pendulum(loss, pendulum_data):
    cfg = BCConfig(loss=loss, actor_hidden=(64, 64), batch_size=256, epochs=EPOCH_BUDGET, steps_per_epoch=250,
                   eval_episodes=5)
    trainer = BCTrainer(pendulum_data["buffer"], cfg, (-3.0,), (3.0,), PENDULUM, seed=0)
    first_epoch_at_90_percent(trainer.run, f"bc ({loss})")
