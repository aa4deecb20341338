"""Helpers shared by the combou_core tests (constants, data collection, tiny configs).

Tests import these from here rather than from conftest.py: `conftest` is not a unique module name
(tests/flows has one too), so `from conftest import ...` breaks when pytest is given several test
directories at once. This file's directory is on sys.path under pytest's default (prepend) import mode.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from combou_core.config import ComboConfig, EnsembleConfig, RolloutConfig

PENDULUM = "InvertedPendulum-v5"
PD_GAINS = np.array([1.0, 10.0, 1.0, 1.0])
# The model settings of the measured recipe (see test_learning.py).
SMALL_ENSEMBLE = EnsembleConfig(hidden=(64, 64), weight_decay=(2.5e-5, 5e-5, 1e-4), max_epochs=20, epoch_size=None)


def train_pendulum_models(L):
    """Dynamics (Δs) and reward ensembles of the measured recipe, trained on buffer `L`."""
    import torch

    from combou_core.dynamics import ProbabilisticEnsemble, train_ensemble

    x = torch.cat([L.obs, L.act], 1)
    dyn = ProbabilisticEnsemble(5, 4, SMALL_ENSEMBLE)
    for _ in train_ensemble(dyn, x, L.next_obs - L.obs):
        pass
    rew = ProbabilisticEnsemble(5, 1, SMALL_ENSEMBLE)
    for _ in train_ensemble(rew, x, L.rew[:, None], name="reward"):
        pass
    return dyn, rew


def collect_pd_episodes(episodes: int = 5, noise: float = 0.3, seed: int = 0):
    """The PD controller a = clip(K·obs + N(0, noise), -3, 3) on InvertedPendulum-v5 (return 1000)."""
    env = gym.make(PENDULUM)
    rng = np.random.default_rng(seed)
    cols: dict[str, list] = {k: [] for k in ("obs", "act", "rew", "next_obs", "done")}
    returns = []
    try:
        for ep in range(episodes):
            o, _ = env.reset(seed=ep)
            ret = 0.0
            while True:
                a = np.clip(np.dot(PD_GAINS, o) + rng.normal(0, noise), -3, 3).astype(np.float32)[None]
                o2, r, te, tr, _ = env.step(a)
                for k, v in zip(cols, (o, a, r, o2, te)):
                    cols[k].append(v)
                ret += r
                o = o2
                if te or tr:
                    break
            returns.append(ret)
    finally:
        env.close()
    arrays = {k: np.asarray(v, dtype=np.float32) for k, v in cols.items()}
    return arrays, returns


def collect_random_transitions(n: int = 5000, seed: int = 0):
    """n transitions of the uniform-random policy on InvertedPendulum-v5 (the unlabeled data of the
    baseline tests: episodes of a few steps, far from the PD expert's states); rewards are dropped
    by the caller."""
    env = gym.make(PENDULUM)
    rng = np.random.default_rng(seed)
    cols: dict[str, list] = {k: [] for k in ("obs", "act", "next_obs", "done")}
    try:
        o, _ = env.reset(seed=seed)
        episode = 0
        while len(cols["obs"]) < n:
            a = rng.uniform(-3, 3, size=1).astype(np.float32)
            o2, _, te, tr, _ = env.step(a)
            for k, v in zip(cols, (o, a, o2, te)):
                cols[k].append(v)
            o = o2
            if te or tr:
                episode += 1
                o, _ = env.reset(seed=seed + episode)
    finally:
        env.close()
    return {k: np.asarray(v, dtype=np.float32) for k, v in cols.items()}


def tiny_combo_config(**changes) -> ComboConfig:
    """A COMBO config small enough for a few-second test on the pendulum data."""
    base = ComboConfig()
    cfg = ComboConfig(sac=base.sac.replace(actor_hidden=(32, 32), critic_hidden=(32, 32), batch_size=64),
                      rollout=RolloutConfig(start_states=100, horizon=2, every=10, retain=2), num_repeat=2,
                      epochs=2, steps_per_epoch=20, eval_episodes=1, checkpoint_every=1)
    return cfg.replace(**changes)


def without_timings(history):
    """Metrics minus the wall-clock ones, for exact comparisons between runs."""
    return [{k: v for k, v in h.items() if not k.startswith("time/")} for h in history]
