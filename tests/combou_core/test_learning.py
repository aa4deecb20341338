"""End to end: COMBO (b1) learns InvertedPendulum-v5 from 5000 expert transitions collected here.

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

import time

import pytest
import torch

from combou_core import precision
from combou_core.combo import ComboData, ComboTrainer
from combou_core.config import ComboConfig, RolloutConfig
from combou_core.dynamics import ProbabilisticEnsemble, train_ensemble
from combou_core.envs import termination_fn
from combou_core.variants import VARIANTS

from core_testlib import PENDULUM, SMALL_ENSEMBLE

EPOCH_BUDGET = 20


def _models_in(prec: str, L) -> tuple[ProbabilisticEnsemble, ProbabilisticEnsemble]:
    """The conftest's dynamics and reward ensembles, trained at `prec`."""
    x = torch.cat([L.obs, L.act], 1)
    with precision.matmul_precision(prec):
        torch.manual_seed(0)
        dyn = ProbabilisticEnsemble(5, 4, SMALL_ENSEMBLE)
        for _ in train_ensemble(dyn, x, L.next_obs - L.obs):
            pass
        rew = ProbabilisticEnsemble(5, 1, SMALL_ENSEMBLE)
        for _ in train_ensemble(rew, x, L.rew[:, None], name="reward"):
            pass
    return dyn, rew


@pytest.mark.parametrize("prec", ["highest", pytest.param("bf16", marks=pytest.mark.skipif(
    not precision.amx_supported(), reason="no AMX: bf16 resolves to fp32 on this CPU"))])
def test_combo_b1_reaches_90_percent_of_expert_on_inverted_pendulum(prec, pendulum_data, pendulum_combo_data):
    if prec == "bf16":
        dyn, rew = _models_in("bf16", pendulum_data["buffer"])
        pendulum_combo_data = ComboData(pendulum_data["buffer"], None, dyn, rew, termination_fn(PENDULUM),
                                        (-3.0,), (3.0,))
    expert_return = sum(pendulum_data["returns"]) / len(pendulum_data["returns"])
    assert expert_return == 1000.0
    assert pendulum_data["buffer"].size == 5000
    base = ComboConfig()
    cfg = ComboConfig(
        sac=base.sac.replace(actor_hidden=(64, 64), critic_hidden=(64, 64), actor_lr=1e-3, critic_lr=1e-3,
                             init_alpha=0.1, alpha_lr=1e-3),
        rollout=RolloutConfig(start_states=1000, horizon=5, every=250, retain=5),
        epochs=EPOCH_BUDGET, steps_per_epoch=250, eval_episodes=5, cql_weight=5.0, actor_lr_cosine=False)
    trainer = ComboTrainer(pendulum_combo_data, cfg, VARIANTS["b1"], PENDULUM, seed=0)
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
