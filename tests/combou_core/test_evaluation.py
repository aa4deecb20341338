"""Policy evaluation with stand-in policies whose returns are known."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from combou_core.evaluation import evaluate

from core_testlib import PD_GAINS, PENDULUM


class FixedPolicy(nn.Module):
    def __init__(self, fn):
        super().__init__()
        self.dummy = nn.Parameter(torch.zeros(1))
        self.fn = fn
        self.calls = []

    def act(self, obs, deterministic=True):
        self.calls.append(deterministic)
        return self.fn(obs)


def test_pd_controller_scores_the_full_episode():
    gains = torch.tensor(PD_GAINS, dtype=torch.float32)
    policy = FixedPolicy(lambda o: (o @ gains).clamp(-3, 3)[:, None])
    out = evaluate(policy, PENDULUM, episodes=2, seed=0)
    assert out["eval/return"] == 1000.0 and out["eval/length"] == 1000.0 and out["eval/return_std"] == 0.0
    assert "eval/normalized_score" not in out  # no reference returns for this env
    assert set(policy.calls) == {True}


def test_each_env_counts_its_first_episode_only_and_scores_are_normalized():
    gains = torch.tensor(PD_GAINS, dtype=torch.float32)

    def balance_first_push_second(o):  # env 0 balances for 1000 steps, env 1 falls within a few
        a = (o @ gains).clamp(-3, 3)[:, None]
        a[1] = 3.0
        return a

    policy = FixedPolicy(balance_first_push_second)
    out = evaluate(policy, PENDULUM, episodes=2, seed=0, refs=(0.0, 1000.0))
    fall = 2 * out["eval/length"] - 1000  # length of env 1's first episode
    assert 1 <= fall < 20
    # InvertedPendulum pays 1 per step and 0 on the terminal step; env 1's later episodes (it is
    # auto-reset while env 0 runs on) are not counted.
    assert out["eval/return"] == pytest.approx((1000 + fall - 1) / 2)
    assert out["eval/return_std"] == pytest.approx((1000 - fall + 1) / 2)
    assert out["eval/normalized_score"] == pytest.approx(out["eval/return"] / 10)
    again = evaluate(policy, PENDULUM, episodes=2, seed=0, refs=(0.0, 1000.0))
    assert again == out  # seeded resets: the same numbers twice


def test_discounted_returns_by_episode_with_the_tail_of_a_cut_estimated():
    import numpy as np

    from combou_core.evaluation import discounted_returns

    g = 0.5
    # Episode 1 ends at a terminal (rows 0-2), episode 2 at a timeout (rows 3-4), episode 3 at the last row.
    rew = np.array([1.0, 2.0, 4.0, 2.0, 2.0, 3.0])
    term = np.array([0, 0, 1, 0, 0, 0], bool)
    tout = np.array([0, 0, 0, 0, 1, 0], bool)
    out = discounted_returns(rew, term, tout, g)
    assert out[:3] == pytest.approx([1 + g * 2 + g * g * 4, 2 + g * 4, 4.0])  # nothing after a terminal
    # After a cut the episode goes on at its mean reward: 2 + 0.5·2 + 0.25·(2 / (1 − 0.5)).
    assert out[3:5] == pytest.approx([2 + g * 2 + g * g * 4, 2 + g * 4])
    assert out[5] == pytest.approx(3 + g * 6)
    assert discounted_returns(np.array([]), np.array([], bool), np.array([], bool), g).shape == (0,)


def test_rendered_evaluation_hands_out_each_episodes_frames_and_scores_the_same():
    from combou_core.video import GLUnavailable, require_gl

    try:
        require_gl()
    except GLUnavailable as e:
        pytest.skip(str(e))
    policy = FixedPolicy(lambda o: torch.full((o.shape[0], 1), 3.0))  # both envs fall within a few steps
    frames: dict[int, list] = {0: [], 1: []}
    out = evaluate(policy, PENDULUM, episodes=2, seed=4, on_frame=lambda i, f: frames[i].append(f))
    assert out == evaluate(policy, PENDULUM, episodes=2, seed=4)  # rendering changes no episode
    # One frame after the reset and one per step of each env's first episode, none after it ends.
    assert len(frames[0]) + len(frames[1]) == 2 * out["eval/length"] + 2 and min(map(len, frames.values())) >= 2
    assert {f.shape for fs in frames.values() for f in fs} == {(480, 480, 3)}
    assert len({f.tobytes() for f in frames[0]}) > 1  # the pendulum moves
