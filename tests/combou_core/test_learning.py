"""End to end: COMBO (b1) learns InvertedPendulum-v5 from 5000 expert transitions collected here.

Recipe, measured on the loaded 2-core box: 64x64 actor and critics, actor_lr 1e-3, critic_lr 1e-3,
init_alpha 0.1, alpha_lr 1e-3, cql_weight 5, no actor cosine schedule, model rollouts of 1000 starts x
5 steps every 250 gradient steps (5 rounds kept), 250 steps per epoch, 5 evaluation episodes per
epoch. With critic_lr 1e-3 it reached the expert's 1000 at epochs 5-8 over seeds 0-4 (~5-9 s an epoch);
with the default critic_lr 3e-4 it took epochs 14-17 (seeds 0-2; neither gamma 0.95 nor tau 0.02
changed that), too close to the budget. The test stops at the first epoch with return >= 900 and
allows 20 epochs.
"""

from __future__ import annotations

import time

from combou_core.combo import ComboTrainer
from combou_core.config import ComboConfig, RolloutConfig
from combou_core.variants import VARIANTS

from core_testlib import PENDULUM

EPOCH_BUDGET = 20


def test_combo_b1_reaches_90_percent_of_expert_on_inverted_pendulum(pendulum_data, pendulum_combo_data):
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
    for m in trainer.run():
        returns.append(m["eval/return"])
        if m["eval/return"] >= 0.9 * expert_return:
            break
    elapsed = time.time() - t0
    assert returns[-1] >= 0.9 * expert_return, (
        f"COMBO b1 stayed below 90% of the expert ({0.9 * expert_return}) for {EPOCH_BUDGET} epochs: "
        f"returns by epoch {returns}")
    print(f"reached {returns[-1]} at epoch {len(returns)} in {elapsed:.0f} s; returns {returns}")
