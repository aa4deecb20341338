"""Random and expert data collection in the real env."""

import numpy as np
import pytest
import torch

from combou_core.config import SACConfig
from combou_core.envs import env_spec, termination_fn
from combou_core.nets import TanhGaussianActor
from pipeline.dataset import episode_bounds, episode_returns, recorded_episode_stats
from pipeline.expert import EXPERT_SAC, SHIPPED_DIR, save_expert
from pipeline.generate import generate_expert, generate_random


@pytest.fixture(scope="module")
def random_ds():
    return generate_random("hopper", 2000, seed=0, progress=False)


@pytest.fixture(scope="module")
def tiny_expert(tmp_path_factory):
    """An untrained small actor saved as an expert: fast, and its returns are whatever they are."""
    d = tmp_path_factory.mktemp("expert")
    spec = env_spec("Hopper-v5")
    cfg = EXPERT_SAC.replace(sac=SACConfig(actor_hidden=(16, 16)))
    torch.manual_seed(0)
    actor = TanhGaussianActor(spec.obs_dim, spec.act_dim, (16, 16), spec.action_low, spec.action_high)
    save_expert(actor, {"env_id": "Hopper-v5", "config": cfg.to_dict(), "sampled_return": 0.0, "eval_return": 0.0,
                        "env_steps": 0, "seed": 0, "command": "test"}, d, "hopper")
    return d


def test_random_hopper_episodes_are_short(random_ds):
    s = random_ds.summary()
    assert len(random_ds) == 2000
    assert 10 <= s["episode_length_mean"] <= 40


def test_next_observations_are_true_next_observations(random_ds):
    ds = random_ds
    done = ds.terminals | ds.timeouts
    # Inside an episode the next obs is the next row's obs ...
    inside = np.flatnonzero(~done[:-1])
    assert np.array_equal(ds.next_observations[inside], ds.observations[inside + 1])
    # ... and at a done it is the env's final obs, not the reset obs: the termination function
    # (derived from the env's healthy ranges) fires exactly on the terminal transitions.
    term = termination_fn("Hopper-v5")(torch.as_tensor(ds.next_observations)).numpy()
    assert np.array_equal(term, ds.terminals)
    assert ds.terminals.sum() > 50 and not ds.timeouts.any()  # random Hopper never hits the time limit


def test_random_is_seeded():
    a, b = (generate_random("hopper", 300, seed=1, progress=False) for _ in range(2))
    c = generate_random("hopper", 300, seed=2, progress=False)
    assert np.array_equal(a.observations, b.observations) and np.array_equal(a.actions, b.actions)
    assert not np.array_equal(a.actions, c.actions)


def test_random_bookkeeping_matches_the_stored_rows(random_ds):
    assert random_ds.episode_stats == pytest.approx(recorded_episode_stats(random_ds))


def test_expert_bookkeeping_matches_recomputation(tiny_expert):
    before = torch.random.get_rng_state()
    ds = generate_expert("hopper", 1500, seed=0, expert_dir=tiny_expert, progress=False)
    assert torch.equal(before, torch.random.get_rng_state())  # the caller's torch stream is untouched
    assert len(ds) == 1500 and ds.source == "expert" and ds.policy["deterministic"] is False
    rets = episode_returns(ds)
    _, ends, complete = episode_bounds(ds.terminals, ds.timeouts)
    st = ds.episode_stats
    assert st["complete_episodes"] == complete.sum() == len(rets) > 0
    assert st["episodes"] == len(ends)
    assert st["return_mean"] == pytest.approx(rets.mean(), rel=1e-5)
    assert st["return_std"] == pytest.approx(rets.std(), rel=1e-4)
    assert st["return_min"] == pytest.approx(rets.min(), rel=1e-5)
    assert st["return_max"] == pytest.approx(rets.max(), rel=1e-5)
    again = generate_expert("hopper", 1500, seed=0, expert_dir=tiny_expert, progress=False)
    assert np.array_equal(ds.actions, again.actions)  # sampled actions are seeded
    low, high = np.array(env_spec("Hopper-v5").action_low), np.array(env_spec("Hopper-v5").action_high)
    assert (ds.actions >= low).all() and (ds.actions <= high).all()


def test_expert_data_return_matches_card():
    """Data from the shipped expert has a mean return within 10% of its card's sampled return."""
    assert (SHIPPED_DIR / "hopper.pt").exists(), "the shipped Hopper expert is missing from pipeline/experts"
    from pipeline.expert import load_expert

    _, card = load_expert("hopper")
    ds = generate_expert("hopper", 16_000, seed=0, progress=False)
    rets = episode_returns(ds)
    assert len(rets) >= 8
    assert abs(rets.mean() - card["sampled_return"]) <= 0.1 * abs(card["sampled_return"])
