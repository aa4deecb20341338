"""SAC and its networks: the tanh-Gaussian density, TD targets, one update, entropy tuning, learning."""

from __future__ import annotations

import copy
import math

import pytest
import torch
from torch.distributions import Normal

from combou_core.config import SACConfig
from combou_core.nets import LOG_STD_MAX, LOG_STD_MIN, CriticEnsemble, TanhGaussianActor, soft_update
from combou_core.sac import SAC, Batch, ExtraCriticTerm

LOW, HIGH = (0.0, -1.0), (2.0, 3.0)  # scale (1, 2), bias (1, 1)
SMALL = SACConfig(actor_hidden=(16,), critic_hidden=(16,), batch_size=32)


def random_batch(n: int, obs_dim: int = 3, act_dim: int = 2, seed: int = 0) -> Batch:
    g = torch.Generator().manual_seed(seed)
    return Batch(torch.randn(n, obs_dim, generator=g), torch.rand(n, act_dim, generator=g),
                 torch.randn(n, generator=g), torch.randn(n, obs_dim, generator=g),
                 (torch.rand(n, generator=g) < 0.3).float())


def test_actor_log_prob_is_the_squashed_gaussian_density():
    torch.manual_seed(0)
    actor = TanhGaussianActor(3, 2, (16,), LOW, HIGH)
    obs = torch.randn(500, 3)
    torch.manual_seed(1)
    act, logp = actor(obs)
    mean, log_std = actor.dist(obs)
    torch.manual_seed(1)
    u = mean + log_std.exp() * torch.randn_like(mean)
    scale, bias = torch.tensor([1.0, 2.0]), torch.tensor([1.0, 1.0])
    ref = (Normal(mean, log_std.exp()).log_prob(u) - torch.log(1 - torch.tanh(u) ** 2) - torch.log(scale)).sum(-1)
    torch.testing.assert_close(logp, ref, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(act, torch.tanh(u) * scale + bias)
    assert logp.shape == (500,)
    low, high = torch.tensor(LOW), torch.tensor(HIGH)
    assert bool(((act >= low) & (act <= high)).all())
    det = actor.act(obs)
    torch.testing.assert_close(det, torch.tanh(mean) * scale + bias)
    assert not det.requires_grad


def test_actor_log_std_is_clamped():
    actor = TanhGaussianActor(2, 1, (4,), (-1.0,), (1.0,))
    with torch.no_grad():
        actor.trunk[-1].bias.copy_(torch.tensor([0.0, 50.0]))
        _, hi = actor.dist(torch.zeros(1, 2))
        actor.trunk[-1].bias.copy_(torch.tensor([0.0, -50.0]))
        _, lo = actor.dist(torch.zeros(1, 2))
    assert float(hi.max()) <= LOG_STD_MAX and float(lo.min()) >= LOG_STD_MIN


def test_critic_ensemble_and_soft_update():
    torch.manual_seed(0)
    critic = CriticEnsemble(3, 2, (8, 8), ensemble=3)
    out = critic(torch.randn(10, 3), torch.randn(10, 2))
    assert out.shape == (3, 10)
    target = copy.deepcopy(critic)
    with torch.no_grad():
        for p in critic.parameters():
            p.add_(1.0)
    before = [p.clone() for p in target.parameters()]
    soft_update(target, critic, 0.25)
    for b, t, s in zip(before, target.parameters(), critic.parameters()):
        torch.testing.assert_close(t, 0.75 * b + 0.25 * s)


@pytest.mark.parametrize("hidden, rows", [((8,), 5), ((16, 16, 16), 3000), ((64, 64), 2100)])
def test_fused_cpu_critic_matches_autograd(hidden, rows, monkeypatch):
    """The hand-written critic pass (row chunks, head folded into the last layer) gives autograd's
    values and gradients: for the weights, the biases, both inputs, and in a frozen pass."""
    import combou_core.nets as nets

    # Chunks of 700 rows at width 64 (2800 at width 16): several chunks, the last one partial at 3000.
    monkeypatch.setattr(nets, "_CHUNK_BYTES", -(-2 * 4 * 64 * 700 // torch.get_num_threads()))
    torch.manual_seed(0)
    critic = CriticEnsemble(11, 3, hidden, ensemble=2)
    weights_ = [layer.weight for layer in critic.net.layers[:-1]]
    assert len(nets._row_chunks(rows, 2, weights_)) == {5: 1, 3000: 2, 2100: 3}[rows]
    obs = torch.randn(rows, 11, requires_grad=True)
    act = torch.randn(rows, 3, requires_grad=True)
    weights = torch.linspace(-1, 1, rows)

    def run(fused: bool, frozen: bool = False):
        critic.net.fused_q = fused
        q = critic(obs, act, frozen=frozen)
        loss = (q.pow(2) * weights).sum() + 3 * q[1].sum()
        wrt = [obs, act] + ([] if frozen else list(critic.parameters()))
        return q, torch.autograd.grad(loss, wrt)

    q_ref, g_ref = run(False)
    q_fused, g_fused = run(True)
    torch.testing.assert_close(q_fused, q_ref, rtol=1e-5, atol=1e-5)
    assert len(g_fused) == 2 + 2 * (len(hidden) + 1)
    for a, b in zip(g_fused, g_ref):
        assert a.shape == b.shape
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
    _, g_frozen = run(True, frozen=True)
    for a, b in zip(g_frozen, g_ref[:2]):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
    critic.net.fused_q = True
    q = critic(obs, act, frozen=True)
    q.sum().backward()
    assert all(p.grad is None for p in critic.parameters())  # a frozen pass leaves the weights alone
    assert obs.grad is not None and act.grad is not None


@pytest.mark.parametrize("deterministic_backup", [False, True])
def test_td_target(deterministic_backup):
    torch.manual_seed(0)
    cfg = SMALL.replace(deterministic_backup=deterministic_backup, gamma=0.9, init_alpha=0.5)
    sac = SAC(3, 2, LOW, HIGH, cfg)
    batch = random_batch(64)
    torch.manual_seed(5)
    target = sac.td_target(batch)
    torch.manual_seed(5)
    with torch.no_grad():
        a, logp = sac.actor(batch.next_obs)
        q = sac.critic_target(batch.next_obs, a).min(0).values
    if not deterministic_backup:
        q = q - 0.5 * logp
    torch.testing.assert_close(target, batch.rew + 0.9 * (1 - batch.done) * q)
    done = batch.done.bool()
    torch.testing.assert_close(target[done], batch.rew[done])  # no bootstrap past a terminal state


def test_update_steps_every_part():
    torch.manual_seed(0)
    sac = SAC(3, 2, LOW, HIGH, SMALL.replace(tau=0.1))
    batch = random_batch(32)
    actor0 = [p.clone() for p in sac.actor.parameters()]
    critic0 = [p.clone() for p in sac.critic.parameters()]
    target0 = [p.clone() for p in sac.critic_target.parameters()]
    alpha0 = float(sac.alpha)
    calls = []
    rows_obs, rows_act = torch.randn(5, 3), torch.rand(5, 2)

    def extra_loss(q, q_rows):
        calls.append((q.shape, q_rows.shape))
        # The extra rows went through the same critics: their Q values are the critic's on those rows.
        torch.testing.assert_close(q_rows, sac.critic(rows_obs, rows_act))
        torch.testing.assert_close(q, sac.critic(batch.obs, batch.act))
        return q_rows.sum() * 0.0, {"extra/metric": torch.tensor(3.0)}

    m = sac.update(batch, lambda pi: ExtraCriticTerm(rows_obs, rows_act, extra_loss))
    assert calls == [((2, 32), (2, 5))]  # the batch's Q(s, a) and the extra rows', of every critic
    for k in ("loss/critic", "loss/td", "loss/actor", "q/data", "alpha", "entropy", "extra/metric"):
        assert isinstance(m[k], torch.Tensor) and not m[k].requires_grad, k
    assert all(not torch.equal(a, b) for a, b in zip(actor0, sac.actor.parameters()))
    assert all(not torch.equal(a, b) for a, b in zip(critic0, sac.critic.parameters()))
    for t0, t, c in zip(target0, sac.critic_target.parameters(), sac.critic.parameters()):
        torch.testing.assert_close(t, 0.9 * t0 + 0.1 * c)
        assert not t.requires_grad
    assert float(sac.alpha) != alpha0


@pytest.mark.parametrize("target_entropy, direction", [(10.0, 1), (-10.0, -1)])
def test_alpha_tracks_the_target_entropy(target_entropy, direction):
    torch.manual_seed(0)
    sac = SAC(3, 2, LOW, HIGH, SMALL.replace(target_entropy=target_entropy, alpha_lr=1e-2))
    a0 = float(sac.alpha)
    for i in range(5):
        sac.update(random_batch(32, seed=i))
    assert (float(sac.alpha) - a0) * direction > 0


def test_fixed_alpha_stays_fixed():
    sac = SAC(3, 2, LOW, HIGH, SMALL.replace(auto_alpha=False, init_alpha=0.3))
    sac.update(random_batch(32))
    assert float(sac.alpha) == pytest.approx(0.3)
    assert sac.target_entropy == -2.0


def test_sac_solves_a_one_step_bandit():
    """One state, reward −(a − 0.5)², every step terminal: the policy mean must move to 0.5."""
    torch.manual_seed(0)
    sac = SAC(1, 1, (-1.0,), (1.0,), SMALL.replace(critic_hidden=(32, 32), actor_lr=1e-2, critic_lr=1e-2,
                                                   init_alpha=0.01, auto_alpha=False, batch_size=64))
    obs = torch.ones(64, 1)
    for _ in range(200):
        act = torch.rand(64, 1) * 2 - 1
        sac.update(Batch(obs, act, -(act[:, 0] - 0.5) ** 2, obs, torch.ones(64)))
    best = float(sac.actor.act(obs[:1])[0, 0])
    assert abs(best - 0.5) < 0.1, best


def test_optimizer_state_round_trip():
    torch.manual_seed(0)
    a = SAC(3, 2, LOW, HIGH, SMALL)
    a.update(random_batch(32))
    b = SAC(3, 2, LOW, HIGH, SMALL)
    b.load_state_dict(a.state_dict())
    b.load_optim_state(copy.deepcopy(a.optim_state()))
    batch = random_batch(32, seed=9)
    torch.manual_seed(3)
    ma = a.update(batch)
    torch.manual_seed(3)
    mb = b.update(batch)
    assert {k: float(v) for k, v in ma.items()} == {k: float(v) for k, v in mb.items()}
    for (k, p), q in zip(a.state_dict().items(), b.state_dict().values()):
        assert torch.equal(p, q), k
    assert math.isfinite(float(ma["loss/actor"]))
