"""Branched model rollouts with stand-in models whose outcome is known exactly."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from combou_core.rollout import rollout


class StepModel:
    """Δs = (1, 0): the first coordinate counts the steps taken."""

    def sample(self, sa):
        d = torch.zeros(sa.shape[0], 2)
        d[:, 0] = 1.0
        return d


class RewardModel:
    """A "draw" is 10·s[0] + 1, the elite mean 10·s[0]: the two reward estimates are told apart."""

    def sample(self, sa):
        return sa[:, :1] * 10 + 1

    def predict_mean(self, sa):
        return sa[:, :1] * 10


class ZeroActor(nn.Module):
    def forward(self, obs):
        return torch.zeros(obs.shape[0], 1), torch.zeros(obs.shape[0])


def test_rollout_follows_the_model_and_drops_terminated_branches():
    start = torch.tensor([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0], [-5.0, 3.0]])
    out, stats = rollout(start, ZeroActor(), StepModel(), RewardModel(), lambda s: s[:, 0] >= 3, horizon=4)
    # Branches that start at 0, 1, 2 terminate on reaching 3 after 3, 2, 1 steps; -5 runs all 4.
    assert stats["rollout/transitions"] == 3 + 2 + 1 + 4 == out.obs.shape[0]
    assert stats["rollout/mean_length"] == 10 / 4
    torch.testing.assert_close(out.next_obs[:, 0], out.obs[:, 0] + 1)
    torch.testing.assert_close(out.next_obs[:, 1], out.obs[:, 1])
    torch.testing.assert_close(out.rew, out.obs[:, 0] * 10 + 1)  # by default a draw from R
    assert torch.equal(out.done.bool(), out.next_obs[:, 0] >= 3)
    assert int(out.done.sum()) == 3  # each terminated branch has exactly one terminal transition
    assert not bool((out.obs[:, 0] >= 3).any())  # no transition starts from a terminal state
    assert stats["rollout/reward_mean"] == float(out.rew.mean())


def test_rollout_reward_elite_mean_uses_the_mean_prediction():
    start = torch.tensor([[0.0, 0.0], [1.0, 1.0]])
    out, _ = rollout(start, ZeroActor(), StepModel(), RewardModel(), lambda s: s[:, 0] >= 3, horizon=4,
                     reward="elite_mean")
    torch.testing.assert_close(out.rew, out.obs[:, 0] * 10)


def test_rollout_reward_setting_is_validated():
    from combou_core.config import ConfigError, RolloutConfig
    with pytest.raises(ConfigError, match=r"RolloutConfig.reward: must be one of \['sample', 'elite_mean'\], got 'mode'"):
        RolloutConfig(reward="mode")


def test_rollout_stops_when_every_branch_has_terminated():
    start = torch.zeros(3, 2) + 2.0
    out, stats = rollout(start, ZeroActor(), StepModel(), RewardModel(), lambda s: s[:, 0] >= 3, horizon=10)
    assert out.obs.shape[0] == 3 and stats["rollout/mean_length"] == 1.0


def test_rollout_with_the_real_ensembles(pendulum_combo_data):
    d = pendulum_combo_data
    torch.manual_seed(0)
    from combou_core.nets import TanhGaussianActor
    actor = TanhGaussianActor(4, 1, (8,), d.action_low, d.action_high)
    start = d.labeled.obs[:200]
    out, stats = rollout(start, actor, d.dynamics, d.reward_model, d.terminated, horizon=3)
    n = out.obs.shape[0]
    assert 200 <= n <= 600 and stats["rollout/transitions"] == n
    assert torch.equal(out.done.bool(), d.terminated(out.next_obs))
    assert bool(((out.act >= -3) & (out.act <= 3)).all())
    # The reward model learned r = 1 on the expert data (every logged step was alive).
    assert abs(float(d.reward_model.predict_mean(torch.cat([d.labeled.obs, d.labeled.act], 1)).mean()) - 1) < 0.01
    assert abs(float(out.rew.mean()) - 1) < 0.05  # the rollout's rewards are draws from that model
