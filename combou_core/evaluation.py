"""Policy evaluation: N seeded episodes in parallel (a sync vector env), raw and normalized return."""

from __future__ import annotations

from typing import Optional

import gymnasium as gym
import numpy as np
import torch

from .envs import REF_RETURNS, normalized_score
from .nets import TanhGaussianActor


def evaluate(
    actor: TanhGaussianActor,
    env_id: str,
    episodes: int,
    seed: int,
    deterministic: bool = True,
    refs: Optional[tuple[float, float]] = None,
) -> dict[str, float]:
    """Run `episodes` episodes (env i seeded `seed + i`) and return `eval/*` metrics."""
    device = next(actor.parameters()).device
    envs = gym.make_vec(env_id, num_envs=episodes, vectorization_mode="sync")
    try:
        obs, _ = envs.reset(seed=seed)
        returns = np.zeros(episodes)
        lengths = np.zeros(episodes, dtype=np.int64)
        running = np.ones(episodes, dtype=bool)
        while running.any():
            with torch.no_grad():
                o = torch.as_tensor(obs, dtype=torch.float32, device=device)
                act = actor.act(o, deterministic=deterministic).cpu().numpy()
            obs, rew, term, trunc, _ = envs.step(act)
            returns += rew * running
            lengths += running
            running &= ~(term | trunc)  # each env's first episode only; later ones are ignored
    finally:
        envs.close()
    out = {"eval/return": float(returns.mean()), "eval/return_std": float(returns.std()),
           "eval/length": float(lengths.mean())}
    if refs is not None or env_id in REF_RETURNS:
        scores = [normalized_score(env_id, r, refs) for r in returns]
        out["eval/normalized_score"] = float(np.mean(scores))
        out["eval/normalized_score_std"] = float(np.std(scores))
    return out
