"""Policy evaluation: N seeded episodes in parallel (a sync vector env), raw and normalized return."""

from __future__ import annotations

from typing import Callable, Optional

import gymnasium as gym
import numpy as np
import torch

from .envs import REF_RETURNS, normalized_score
from .nets import TanhGaussianActor
from .precision import matmul_precision


def evaluate(
    actor: TanhGaussianActor,
    env_id: str,
    episodes: int,
    seed: int,
    deterministic: bool = True,
    refs: Optional[tuple[float, float]] = None,
    on_frame: Optional[Callable[[int, np.ndarray], None]] = None,
) -> dict[str, float]:
    """Run `episodes` episodes (env i seeded `seed + i`) and return `eval/*` metrics.

    `on_frame(i, rgb)`, if given, receives episode i's frames as they are rendered (offscreen,
    `render_mode="rgb_array"`): one after the reset and one after each of its steps, so an episode of
    length L gives L + 1 frames. Rendering does not change the episodes or the metrics."""
    device = next(actor.parameters()).device
    render = {"render_mode": "rgb_array"} if on_frame is not None else {}
    envs = gym.make_vec(env_id, num_envs=episodes, vectorization_mode="sync", **render)
    try:
        obs, _ = envs.reset(seed=seed)
        returns = np.zeros(episodes)
        lengths = np.zeros(episodes, dtype=np.int64)
        running = np.ones(episodes, dtype=bool)
        _frames(envs, running, on_frame)
        while running.any():
            # Scores are measurements: the policy acts with fp32 products whatever precision trains it.
            with torch.no_grad(), matmul_precision("highest"):
                o = torch.as_tensor(obs, dtype=torch.float32, device=device)
                act = actor.act(o, deterministic=deterministic).cpu().numpy()
            obs, rew, term, trunc, _ = envs.step(act)
            returns += rew * running
            lengths += running
            _frames(envs, running, on_frame)  # the state each running episode's step reached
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


def _frames(envs, running: np.ndarray, on_frame) -> None:
    if on_frame is not None:
        for i in np.flatnonzero(running):
            on_frame(int(i), envs.envs[i].render())  # a sync vector env's sub-envs, rendered one by one


def discounted_returns(rewards: np.ndarray, terminals: np.ndarray, timeouts: np.ndarray, gamma: float) -> np.ndarray:
    """Each row's Monte-Carlo discounted return-to-go within its episode: the reference that Q at the
    data's (s, a) should approach. Rows are episodes in order; an episode ends at a terminal, a timeout
    or the last row. Past a cut (timeout or last row) the episode would have gone on: its tail is
    estimated as the episode's mean reward forever, r̄·γ^k/(1−γ), instead of counted as zero (which
    would make a 1000-step expert episode's last ~100 rows look worthless)."""
    rewards = np.asarray(rewards, dtype=np.float64)
    ends = np.asarray(terminals, bool) | np.asarray(timeouts, bool)
    out = np.empty_like(rewards)
    start = 0
    for end in list(np.flatnonzero(ends)) + ([len(rewards) - 1] if len(rewards) and not ends[-1] else []):
        r = rewards[start:end + 1]
        g = r.mean() / (1 - gamma) if not terminals[end] else 0.0
        for i in range(len(r) - 1, -1, -1):
            g = r[i] + gamma * g
            out[start + i] = g
        start = end + 1
    return out


def final_and_best(values, window: int) -> tuple[float, float]:
    """(mean of the last `window` evaluations, best evaluation): the run's final and best scores.
    Both are NaN when there is no evaluation."""
    v = np.asarray(values, dtype=float)
    if not len(v):
        return float("nan"), float("nan")
    return float(v[-window:].mean()), float(v.max())
