"""Shared fixtures for the combou_core tests: a small expert dataset on InvertedPendulum-v5 and a
dynamics and a reward ensemble trained on it once per session (about 10 s), plus cheap builders."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

from combou_core.buffers import TransitionBuffer
from combou_core.combo import ComboData
from combou_core.config import EnsembleConfig
from combou_core.dynamics import ProbabilisticEnsemble, train_ensemble
from combou_core.envs import termination_fn

PENDULUM = "InvertedPendulum-v5"
PD_GAINS = np.array([1.0, 10.0, 1.0, 1.0])
# The model settings of the measured recipe (see test_learning.py).
SMALL_ENSEMBLE = EnsembleConfig(hidden=(64, 64), weight_decay=(2.5e-5, 5e-5, 1e-4), max_epochs=20, epoch_size=None)


@pytest.fixture(autouse=True, scope="session")
def _one_thread():
    # The suite runs on a loaded 2-core machine; one intra-op thread is also what makes CPU runs
    # bit-for-bit repeatable from one process to the next.
    torch.set_num_threads(1)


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


@pytest.fixture(scope="session")
def pendulum_data():
    arrays, returns = collect_pd_episodes()
    return {"arrays": arrays, "returns": returns,
            "buffer": TransitionBuffer.from_arrays(arrays["obs"], arrays["act"], arrays["next_obs"],
                                                   arrays["done"], arrays["rew"])}


@pytest.fixture(scope="session")
def pendulum_models(pendulum_data):
    """Dynamics (Δs) and reward ensembles trained on the expert data, as in the measured recipe."""
    L = pendulum_data["buffer"]
    x = torch.cat([L.obs, L.act], 1)
    dyn = ProbabilisticEnsemble(5, 4, SMALL_ENSEMBLE)
    for _ in train_ensemble(dyn, x, L.next_obs - L.obs):
        pass
    rew = ProbabilisticEnsemble(5, 1, SMALL_ENSEMBLE)
    for _ in train_ensemble(rew, x, L.rew[:, None], name="reward"):
        pass
    return dyn, rew


@pytest.fixture(scope="session")
def pendulum_combo_data(pendulum_data, pendulum_models):
    dyn, rew = pendulum_models
    return ComboData(pendulum_data["buffer"], None, dyn, rew, termination_fn(PENDULUM), (-3.0,), (3.0,))


def tiny_combo_config(**changes):
    """A COMBO config small enough for a few-second test on the pendulum data."""
    from combou_core.config import ComboConfig, RolloutConfig

    base = ComboConfig()
    cfg = ComboConfig(sac=base.sac.replace(actor_hidden=(32, 32), critic_hidden=(32, 32), batch_size=64),
                      rollout=RolloutConfig(start_states=100, horizon=2, every=10, retain=2), num_repeat=2,
                      epochs=2, steps_per_epoch=20, eval_episodes=1, checkpoint_every=1)
    return cfg.replace(**changes)


def without_timings(history):
    """Metrics minus the wall-clock ones, for exact comparisons between runs."""
    return [{k: v for k, v in h.items() if not k.startswith("time/")} for h in history]
