"""Termination functions vs gymnasium's own `terminated`, on real rollouts and on perturbed states;
env names and normalized scores."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch

from combou_core.envs import (REF_RETURNS, EnvError, env_spec, normalized_score, resolve_env_id, short_name,
                              termination_fn)


def random_rollouts(env_id: str, episodes: int, seed: int = 0):
    """next_obs and the env's terminated flag for every step of `episodes` random-action episodes."""
    env = gym.make(env_id)
    env.action_space.seed(seed)
    obs, flags = [], []
    try:
        for ep in range(episodes):
            env.reset(seed=seed + ep)
            while True:
                o2, _, te, tr, _ = env.step(env.action_space.sample())
                obs.append(o2)
                flags.append(te)
                if te or tr:
                    break
    finally:
        env.close()
    return np.asarray(obs), np.asarray(flags)


def perturbed_states(env_id: str, n: int, seed: int = 0):
    """Random states around the initial pose with z, the torso angle and the other joints pushed
    across their healthy limits; returns obs (as the env reports it) and the env's own is_healthy."""
    env = gym.make(env_id)
    u = env.unwrapped
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    obs, healthy = [], []
    z_lo, z_hi = u._healthy_z_range
    a_lo, a_hi = u._healthy_angle_range
    for i in range(n):
        qpos = u.init_qpos + rng.normal(0, 0.1, u.model.nq)
        qvel = rng.uniform(-10, 10, u.model.nv)
        kind = i % 5
        if kind == 1:  # z around both ends of its range
            qpos[1] = rng.choice([z_lo, z_hi]) + rng.normal(0, 0.05)
        elif kind == 2:  # torso angle around both ends
            qpos[2] = rng.choice([a_lo, a_hi]) + rng.normal(0, 0.05)
        elif kind == 3:  # one other joint beyond +-100 (Hopper's state range), now and then
            qpos[3 + rng.integers(u.model.nq - 3)] = rng.choice([-1, 1]) * rng.uniform(90, 110)
        elif kind == 4:  # exactly on a limit: gymnasium's inequalities are strict
            qpos[1 + rng.integers(2)] = rng.choice([z_lo, a_lo, a_hi])
        u.set_state(qpos, qvel)
        obs.append(u._get_obs())
        healthy.append(bool(u.is_healthy))
    env.close()
    return np.asarray(obs), np.asarray(healthy)


@pytest.mark.parametrize("env_id, episodes", [("Hopper-v5", 150), ("Walker2d-v5", 100)])
def test_termination_agrees_with_gymnasium_on_random_rollouts(env_id, episodes):
    next_obs, terminated = random_rollouts(env_id, episodes)
    assert terminated.sum() >= episodes * 0.9  # random actions fall: both outcomes are well covered
    assert (~terminated).sum() > 10 * terminated.sum()
    fn = termination_fn(env_id)
    for dtype in (torch.float32, torch.float64):
        pred = fn(torch.as_tensor(next_obs, dtype=dtype)).numpy()
        assert pred.dtype == np.bool_
        mismatch = np.flatnonzero(pred != terminated)
        assert mismatch.size == 0, f"{env_id}: {mismatch.size} mismatches, e.g. obs {next_obs[mismatch[:3]]}"


@pytest.mark.parametrize("env_id", ["Hopper-v5", "Walker2d-v5"])
def test_termination_agrees_with_gymnasium_at_and_beyond_the_limits(env_id):
    obs, healthy = perturbed_states(env_id, 1000)
    assert 100 < (~healthy).sum() < 900
    pred = termination_fn(env_id)(torch.as_tensor(obs, dtype=torch.float64)).numpy()
    assert np.array_equal(pred, ~healthy), np.flatnonzero(pred != ~healthy)[:10]
    # Leading batch dims are kept (e.g. (members, batch, obs)) and NaN states terminate.
    s = torch.as_tensor(obs[:6], dtype=torch.float32).view(2, 3, -1)
    assert termination_fn(env_id)(s).shape == (2, 3)
    nan = torch.as_tensor(obs[:1]).clone()
    nan[0, 0] = float("nan")
    assert bool(termination_fn(env_id)(nan)[0])


def test_ant_termination_agrees_with_gymnasium_at_its_inclusive_limits():
    """Ant's health check is inclusive in z and needs the whole state finite (unlike Hopper's)."""
    env = gym.make("Ant-v5")
    u = env.unwrapped
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    lo, hi = u._healthy_z_range
    obs, healthy = [], []
    for i in range(400):
        qpos = u.init_qpos + rng.normal(0, 0.1, u.model.nq)
        qvel = rng.normal(0, 1, u.model.nv)
        kind = i % 4
        if kind == 1:
            qpos[2] = rng.choice([lo, hi]) + rng.normal(0, 0.05)  # around both ends
        elif kind == 2:
            qpos[2] = rng.choice([lo, hi])  # exactly on them: healthy for Ant
        elif kind == 3 and i % 8 == 3:
            qvel[rng.integers(u.model.nv)] = np.nan
        u.set_state(qpos, qvel)
        obs.append(u._get_obs())
        healthy.append(bool(u.is_healthy))
    env.close()
    healthy = np.asarray(healthy)
    assert 50 < (~healthy).sum() < 350
    pred = termination_fn("Ant-v5")(torch.as_tensor(np.asarray(obs), dtype=torch.float64)).numpy()
    assert np.array_equal(pred, ~healthy), np.flatnonzero(pred != ~healthy)[:10]


def test_hopper_state_range_is_checked():
    fn = termination_fn("Hopper-v5")
    env = gym.make("Hopper-v5")
    o, _ = env.reset(seed=0)
    env.close()
    o = torch.as_tensor(o, dtype=torch.float32)
    assert not bool(fn(o[None])[0])
    for j in range(2, o.shape[0]):  # every coordinate after the angle is bounded by +-100
        s = o.clone()
        s[j] = 100.0
        assert bool(fn(s[None])[0]), j


def test_inverted_pendulum_termination_agrees_with_gymnasium():
    next_obs, terminated = random_rollouts("InvertedPendulum-v5", 200)
    assert terminated.sum() == 200
    fn = termination_fn("InvertedPendulum-v5")
    assert np.array_equal(fn(torch.as_tensor(next_obs, dtype=torch.float64)).numpy(), terminated)
    assert np.array_equal(fn(torch.as_tensor(next_obs, dtype=torch.float32)).numpy(), terminated)
    s = torch.zeros(5, 4, dtype=torch.float64)
    s[:, 1] = torch.tensor([0.2, -0.2, 0.2000001, -0.21, 0.0], dtype=torch.float64)
    s[4, 3] = float("inf")
    assert fn(s).tolist() == [False, False, True, True, True]  # |angle| > 0.2 or non-finite


def test_env_without_healthy_params_warns_and_never_terminates():
    with pytest.warns(UserWarning, match="Pendulum-v1: no healthy parameters"):
        fn = termination_fn("Pendulum-v1")
    s = torch.randn(7, 3) * 100
    out = fn(s)
    assert out.dtype == torch.bool and out.shape == (7,) and not bool(out.any())


class _ImageEnv(gym.Env):
    observation_space = gym.spaces.Box(0, 255, (8, 8, 3), dtype=np.uint8)
    action_space = gym.spaces.Box(-1.0, 1.0, (2,))


def _broken_env():
    raise ImportError("no physics here")


def test_env_names_specs_and_normalized_scores():
    assert resolve_env_id("hopper") == "Hopper-v5" and resolve_env_id("walker2d") == "Walker2d-v5"
    assert resolve_env_id("InvertedPendulum-v5") == "InvertedPendulum-v5"
    with pytest.raises(EnvError, match="hopper"):
        resolve_env_id("hoper")
    # A registered env COMBO cannot run is named with its space, not an IndexError later.
    with pytest.raises(EnvError, match=r"^env 'CartPole-v1': its action space is Discrete\(2\); COMBO needs a flat Box"):
        resolve_env_id("CartPole-v1")
    gym.register("combou-test/Image-v0", entry_point=_ImageEnv)
    gym.register("combou-test/Broken-v0", entry_point=_broken_env)
    try:
        with pytest.raises(EnvError, match=r"^env 'combou-test/Image-v0': its observation space is Box\(0, 255, \(8, 8, 3\)"):
            resolve_env_id("combou-test/Image-v0")
        with pytest.raises(EnvError, match=r"^env 'combou-test/Broken-v0' cannot be made: ImportError: no physics here$"):
            env_spec("combou-test/Broken-v0")
    finally:
        for k in ("combou-test/Image-v0", "combou-test/Broken-v0"):
            gym.registry.pop(k, None)
    assert short_name("Hopper-v5") == "hopper" and short_name("Pendulum-v1") == "Pendulum-v1"
    spec = env_spec("Hopper-v5")
    assert (spec.obs_dim, spec.act_dim, spec.action_low, spec.action_high, spec.max_episode_steps) == \
        (11, 3, (-1.0,) * 3, (1.0,) * 3, 1000)
    lo, hi = REF_RETURNS["Walker2d-v5"]
    assert normalized_score("Walker2d-v5", lo) == pytest.approx(0.0)
    assert normalized_score("Walker2d-v5", hi) == pytest.approx(100.0)
    assert normalized_score("X-v0", 5.0, refs=(0.0, 10.0)) == pytest.approx(50.0)
    assert normalized_score("HalfCheetah-v5", 12135.0) == pytest.approx(100.0)  # D4RL's expert return
    assert normalized_score("Ant-v5", -325.6) == pytest.approx(0.0)  # and its random one
    with pytest.raises(EnvError, match="no reference returns"):
        normalized_score("InvertedPendulum-v5", 1000.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the locomotion envs have healthy parameters: no warning
        termination_fn("Hopper-v5")
        never = termination_fn("HalfCheetah-v5")  # never terminates, by design: no warning either
    assert not bool(never(torch.full((4, 17), float("nan"))).any())
