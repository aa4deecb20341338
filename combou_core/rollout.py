"""Branched model rollouts: from real start states, h steps of the learned dynamics under the current
policy, a random elite per sample and step, rewards from the reward model (by default a random elite
too), terminated branches dropped. Everything is batched tensors; no per-transition Python objects."""

from __future__ import annotations

import torch

from .dynamics import ProbabilisticEnsemble
from .envs import TerminationFn
from .nets import TanhGaussianActor
from .sac import Batch


@torch.no_grad()
def rollout(
    start_obs: torch.Tensor,
    actor: TanhGaussianActor,
    dynamics: ProbabilisticEnsemble,
    reward_model: ProbabilisticEnsemble,
    terminated: TerminationFn,
    horizon: int,
    reward: str = "sample",
) -> tuple[Batch, dict[str, float]]:
    """All transitions of the rollout, concatenated; a branch stops after the step that terminates it.
    `reward` is `RolloutConfig.reward`: a draw from a random elite of R, or the mean over its elites."""
    obs = start_obs
    chunks: list[Batch] = []
    lengths = torch.zeros((), device=obs.device)
    for _ in range(horizon):
        if obs.shape[0] == 0:
            break
        act, _ = actor(obs)
        sa = torch.cat([obs, act], -1)
        next_obs = obs + dynamics.sample(sa)
        rew = (reward_model.sample(sa) if reward == "sample" else reward_model.predict_mean(sa)).squeeze(-1)
        done = terminated(next_obs)
        chunks.append(Batch(obs, act, rew, next_obs, done.float()))
        lengths += obs.shape[0]
        obs = next_obs[~done]
    out = Batch(*(torch.cat(parts) for parts in zip(*chunks)))
    stats = {"rollout/transitions": float(out.obs.shape[0]),
             "rollout/mean_length": float(lengths) / max(1, start_obs.shape[0]),
             "rollout/reward_mean": float(out.rew.mean()) if out.rew.numel() else 0.0}
    return out, stats
