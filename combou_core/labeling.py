"""U's rewards as the variant assigns them: absent, zero, or predicted by the reward model R."""

from __future__ import annotations

from typing import Optional

import torch

from .dynamics import ProbabilisticEnsemble
from .variants import VariantSpec


def unlabeled_rewards(variant: VariantSpec, obs: torch.Tensor, act: torch.Tensor,
                      reward_model: Optional[ProbabilisticEnsemble] = None) -> Optional[torch.Tensor]:
    """(N,) rewards for U's transitions, or None when the variant keeps U out of the critic's data."""
    if variant.u_rewards == "none":
        return None
    if variant.u_rewards == "zero":
        return torch.zeros(obs.shape[0], device=obs.device)
    if reward_model is None:
        raise ValueError(f"variant {variant.name} predicts U's rewards but no reward model was given")
    return reward_model.predict_mean(torch.cat([obs, act], -1)).squeeze(-1)
