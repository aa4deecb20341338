"""U's rewards as the variant assigns them: absent, zero, or predicted by the reward model R."""

from __future__ import annotations

from typing import Optional

import torch

from .dynamics import ProbabilisticEnsemble
from .variants import VariantSpec


def rewards_for(mode: str, obs: torch.Tensor, act: torch.Tensor,
                reward_model: Optional[ProbabilisticEnsemble] = None, who: str = "") -> Optional[torch.Tensor]:
    """(N,) rewards for U's transitions under `mode` ('none', 'zero', 'predicted'); None for 'none'."""
    if mode == "none":
        return None
    if mode == "zero":
        return torch.zeros(obs.shape[0], device=obs.device)
    if reward_model is None:
        raise ValueError(f"{who or 'labeling'} predicts U's rewards but no reward model was given")
    return reward_model.predict_mean(torch.cat([obs, act], -1)).squeeze(-1)


def unlabeled_rewards(variant: VariantSpec, obs: torch.Tensor, act: torch.Tensor,
                      reward_model: Optional[ProbabilisticEnsemble] = None) -> Optional[torch.Tensor]:
    """(N,) rewards for U's transitions, or None when the variant keeps U out of the critic's data."""
    return rewards_for(variant.u_rewards, obs, act, reward_model, who=f"variant {variant.name}")
