"""Shared fixtures for the combou_core tests: a small expert dataset on InvertedPendulum-v5 and a
dynamics and a reward ensemble trained on it once per session (about 10 s). Plain helpers live in
core_testlib.py (re-exported here for older imports)."""

from __future__ import annotations

import pytest
import torch

from combou_core.buffers import TransitionBuffer
from combou_core.combo import ComboData
from combou_core.dynamics import ProbabilisticEnsemble, train_ensemble
from combou_core.envs import termination_fn

from core_testlib import (PD_GAINS, PENDULUM, SMALL_ENSEMBLE, collect_pd_episodes,  # noqa: F401
                          collect_random_transitions, tiny_combo_config, train_pendulum_models,
                          without_timings)


@pytest.fixture(autouse=True, scope="session")
def _one_thread():
    # The suite runs on a loaded 2-core machine; one intra-op thread is also what makes CPU runs
    # bit-for-bit repeatable from one process to the next.
    torch.set_num_threads(1)


@pytest.fixture(scope="session")
def pendulum_data():
    arrays, returns = collect_pd_episodes()
    return {"arrays": arrays, "returns": returns,
            "buffer": TransitionBuffer.from_arrays(arrays["obs"], arrays["act"], arrays["next_obs"],
                                                   arrays["done"], arrays["rew"])}


@pytest.fixture(scope="session")
def pendulum_models(pendulum_data):
    """Dynamics (Δs) and reward ensembles trained on the expert data, as in the measured recipe."""
    return train_pendulum_models(pendulum_data["buffer"])


@pytest.fixture(scope="session")
def pendulum_combo_data(pendulum_data, pendulum_models):
    dyn, rew = pendulum_models
    return ComboData(pendulum_data["buffer"], None, dyn, rew, termination_fn(PENDULUM), (-3.0,), (3.0,))


@pytest.fixture(scope="session")
def pendulum_unlabeled():
    """5000 random-policy transitions with reward 0 (UDS's labels for U)."""
    a = collect_random_transitions()
    return TransitionBuffer.from_arrays(a["obs"], a["act"], a["next_obs"], a["done"], None)


@pytest.fixture(scope="session")
def pendulum_uds_combo_data(pendulum_data, pendulum_unlabeled):
    """v2's routing on the pendulum: P on L∪U, R on L∪U with reward 0 on U, U in the critic's data."""
    L, U = pendulum_data["buffer"], pendulum_unlabeled
    x = torch.cat([torch.cat([L.obs, L.act], 1), torch.cat([U.obs, U.act], 1)])
    labeled = torch.cat([torch.ones(L.size, dtype=torch.bool), torch.zeros(U.size, dtype=torch.bool)])
    dyn = ProbabilisticEnsemble(5, 4, SMALL_ENSEMBLE)
    for _ in train_ensemble(dyn, x, torch.cat([L.next_obs - L.obs, U.next_obs - U.obs]), labeled):
        pass
    rew = ProbabilisticEnsemble(5, 1, SMALL_ENSEMBLE)
    for _ in train_ensemble(rew, x, torch.cat([L.rew, U.rew])[:, None], labeled, name="reward"):
        pass
    return ComboData(L, U, dyn, rew, termination_fn(PENDULUM), (-3.0,), (3.0,))
