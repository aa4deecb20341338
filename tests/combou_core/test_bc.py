"""Behaviour cloning: its loss decreases and its policy reproduces L's actions on a toy dataset (both
losses), the likelihood is the actor's own density, a resumed run equals the uninterrupted one."""

from __future__ import annotations

import pytest
import torch

from combou_core.bc import BCTrainer, bc_loss
from combou_core.buffers import TransitionBuffer
from combou_core.config import BCConfig, ConfigError
from combou_core.nets import TanhGaussianActor

LOW, HIGH = (-1.0, -2.0), (1.0, 2.0)


def toy_data(n: int = 2000, seed: int = 0) -> TransitionBuffer:
    """Actions a deterministic function of the state, inside the box: a = scale·tanh(W s) + bias."""
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, 3, generator=g)
    W = torch.tensor([[1.0, -0.5], [0.3, 0.8], [-0.7, 0.2]])
    scale, bias = (torch.tensor(HIGH) - torch.tensor(LOW)) / 2, (torch.tensor(HIGH) + torch.tensor(LOW)) / 2
    act = torch.tanh(obs @ W) * scale + bias
    return TransitionBuffer.from_arrays(obs, act, obs, torch.zeros(n), torch.zeros(n))


@pytest.mark.parametrize("loss", ["nll", "mse"])
def test_bc_loss_decreases_and_the_policy_matches_the_data_actions(loss):
    data = toy_data()
    cfg = BCConfig(loss=loss, lr=3e-3, actor_hidden=(64, 64), batch_size=128, epochs=10, steps_per_epoch=100,
                   eval_episodes=0)
    trainer = BCTrainer(data, cfg, LOW, HIGH, env_id=None, seed=0)
    before = float((trainer.actor.act(data.obs) - data.act).square().mean())
    history = list(trainer.run())
    losses = [h["loss/bc"] for h in history]
    assert losses[-1] < losses[0] - (1.0 if loss == "nll" else 0.5 * losses[0]), losses
    after = float((trainer.actor.act(data.obs) - data.act).square().mean())
    assert after < 0.01 and after < 0.05 * before, (before, after)  # the data's action variance is ~0.4-1.3
    assert history[-1]["bc/action_mse"] < 0.01
    assert all("eval/return" not in h for h in history)  # no env id: no evaluation


@torch.no_grad()
def test_bc_nll_is_minus_the_actors_log_density_of_the_action():
    torch.manual_seed(0)
    actor = TanhGaussianActor(3, 2, (16,), LOW, HIGH)
    obs = torch.randn(64, 3)
    mean, log_std = actor.dist(obs)
    act, logp = actor.sample(mean, log_std)  # draws with the density the actor reports for them
    assert torch.allclose(actor.log_prob(mean, log_std, act), logp, atol=1e-4)
    assert float(bc_loss(actor, obs, act, "nll")) == pytest.approx(-float(logp.mean()), abs=1e-4)
    edge = torch.tensor([[1.0, -2.0]]).expand(64, 2)  # actions on the box's edge stay finite
    assert torch.isfinite(bc_loss(actor, obs, edge, "nll"))
    greedy = torch.tanh(mean) * actor.action_scale + actor.action_bias
    assert float(bc_loss(actor, obs, act, "mse")) == pytest.approx(float((greedy - act).square().mean()), rel=1e-5)


def test_bc_resume_equals_the_uninterrupted_run(tmp_path):
    data = toy_data(500)
    cfg = BCConfig(actor_hidden=(16,), batch_size=32, epochs=4, steps_per_epoch=10, eval_episodes=0,
                   checkpoint_every=1)
    straight = BCTrainer(data, cfg, LOW, HIGH, None, seed=3)
    full = list(straight.run())
    ckpt = tmp_path / "bc.pt"
    first = BCTrainer(data, cfg, LOW, HIGH, None, seed=3, checkpoint=ckpt)
    for m in first.run():
        if m["epoch"] == 2:
            break
    resumed = BCTrainer(data, cfg, LOW, HIGH, None, seed=3, checkpoint=ckpt)
    assert resumed.resumed_from == 2 and resumed.step == 20
    list(resumed.run())
    strip = lambda hs: [{k: v for k, v in h.items() if not k.startswith("time/")} for h in hs]  # noqa: E731
    assert strip(resumed.history) == strip(full)
    for k, v in straight.actor.state_dict().items():
        assert torch.equal(v, resumed.actor.state_dict()[k]), k


@pytest.mark.parametrize("kwargs, message", [(dict(loss="l1"), "BCConfig.loss"), (dict(lr=0), "BCConfig.lr"),
                                             (dict(actor_hidden=()), "BCConfig.actor_hidden")])
def test_bc_config_validation(kwargs, message):
    with pytest.raises(ConfigError, match=message):
        BCConfig(**kwargs)
