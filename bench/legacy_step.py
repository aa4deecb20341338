"""The COMBO gradient step as it was before the performance work (commit 9aafcab), kept verbatim as a
free function over a ComboTrainer so bench/combo_step.py --ab can time old and new in one process,
alternating. Not used by the project."""

from __future__ import annotations

import types

import torch
from torch import nn
from torch.nn import functional as F

from combou_core.nets import EnsembleLinear, EnsembleMLP, _silu_, soft_update
from combou_core.sac import Batch


def _old_linear_forward(self, x):
    if x.dim() == 2:
        x = x.unsqueeze(0).expand(self.ensemble, -1, -1)
    return torch.baddbmm(self.bias, x, self.weight)


def _old_mlp_forward(self, x, members=None, frozen=False):
    # The old code had neither member selection nor frozen passes: the arguments today's callers pass
    # are accepted and ignored (members is always None in a COMBO step).
    swish = self.act is _silu_
    for layer in self.layers[:-1]:
        x = F.silu(layer(x)) if swish else F.relu(layer(x))
    return self.layers[-1](x)


def legacy_nets(trainer) -> None:
    """The original network code on this trainer's modules: baddbmm for every layer (the Q head too),
    out-of-place ReLU."""
    for m in list(trainer.agent.modules()):
        if isinstance(m, EnsembleLinear):
            m.forward = types.MethodType(_old_linear_forward, m)
        elif isinstance(m, EnsembleMLP):
            m.forward = types.MethodType(_old_mlp_forward, m)
        elif isinstance(m, nn.ReLU):
            m.inplace = False


def legacy_optimizers(trainer) -> None:
    """The original networks and optimizers (plain for-loop Adam)."""
    legacy_nets(trainer)
    a, cfg = trainer.agent, trainer.cfg.sac
    a.actor_opt = torch.optim.Adam(a.actor.parameters(), lr=cfg.actor_lr)
    a.critic_opt = torch.optim.Adam(a.critic.parameters(), lr=cfg.critic_lr)
    a.alpha_opt = torch.optim.Adam([a.log_alpha], lr=cfg.alpha_lr)


def sample_batch(tr):
    parts, slices, start = [], {}, 0
    buffers = {"L": tr.data.labeled, "U": tr.data.unlabeled, "model": tr.model_buffer}
    for src, n in tr.counts.items():
        parts.append(buffers[src].sample(n))
        slices[src] = slice(start, start + n)
        start += n
    return Batch(*(torch.cat(p) for p in zip(*parts))), slices


def conservative_loss(tr, batch, slices, q):
    cfg, v = tr.cfg, tr.variant
    R = cfg.num_repeat
    obs = torch.cat([batch.obs[slices[s]] for s in v.push_down])
    next_obs = torch.cat([batch.next_obs[slices[s]] for s in v.push_down])
    n = obs.shape[0]
    with torch.no_grad():
        obs_rep = obs.repeat_interleave(R, 0)
        acts, logps = tr.agent.actor(torch.cat([obs_rep, next_obs.repeat_interleave(R, 0)]))
        rand = tr.low + (tr.high - tr.low) * torch.rand(n * R, tr.low.shape[0], device=tr.device)
        all_act = torch.cat([rand, acts])
        correction = torch.cat([tr.log_uniform_density.expand(n * R), logps])
    q_all = tr.agent.critic(obs_rep.repeat(3, 1), all_act)
    E = q_all.shape[0]
    values = (q_all - correction).view(E, 3, n, R).permute(0, 2, 1, 3).reshape(E, n, 3 * R)
    t = cfg.temperature
    push_down = (t * torch.logsumexp(values / t, dim=-1)).mean(-1)
    push_up = torch.cat([q[:, slices[s]] for s in v.push_up], dim=1).mean(-1)
    loss = cfg.cql_weight * (push_down - push_up).sum()
    return loss, {"loss/conservative": loss.detach(), "q/ood": q_all.detach().mean(),
                  "q/push_down": push_down.detach().mean(), "q/push_up": push_up.detach().mean()}


def sac_update(self, batch, extra_critic_loss=None):
    with torch.no_grad():
        next_act, next_logp = self.actor(batch.next_obs)
        q_next = self.critic_target(batch.next_obs, next_act).min(0).values
        if not self.cfg.deterministic_backup:
            q_next = q_next - self.alpha * next_logp
        target = batch.rew + self.cfg.gamma * (1.0 - batch.done) * q_next
    q = self.critic(batch.obs, batch.act)
    td_loss = (q - target.unsqueeze(0)).pow(2).mean(1).sum()
    critic_loss = td_loss
    metrics = {}
    if extra_critic_loss is not None:
        extra, extra_metrics = extra_critic_loss(q)
        critic_loss = critic_loss + extra
        metrics.update(extra_metrics)
    self.critic_opt.zero_grad(set_to_none=True)
    critic_loss.backward()
    self.critic_opt.step()
    act_pi, logp = self.actor(batch.obs)
    q_pi = self.critic(batch.obs, act_pi).min(0).values
    actor_loss = (self.alpha * logp - q_pi).mean()
    self.actor_opt.zero_grad(set_to_none=True)
    actor_loss.backward(inputs=list(self.actor.parameters()))
    self.actor_opt.step()
    if self.cfg.auto_alpha:
        alpha_loss = -(self.log_alpha * (logp.detach() + self.target_entropy)).mean()
        self.alpha_opt.zero_grad(set_to_none=True)
        alpha_loss.backward()
        self.alpha_opt.step()
    soft_update(self.critic_target, self.critic, self.cfg.tau)
    metrics.update({
        "loss/critic": critic_loss.detach(), "loss/td": td_loss.detach(), "loss/actor": actor_loss.detach(),
        "q/data": q.detach().mean(), "alpha": self.alpha, "entropy": -logp.detach().mean(),
    })
    return metrics


def train_step(tr):
    batch, slices = sample_batch(tr)
    return sac_update(tr.agent, batch, lambda q: conservative_loss(tr, batch, slices, q))


# --- the model's sampling before the performance work: every member on every row --------------------
@torch.no_grad()
def legacy_sample(self, x):
    mean, logvar = self(x)
    b = x.shape[0]
    member = self.elites[torch.randint(len(self.elites), (b,), device=x.device)]
    rows = torch.arange(b, device=x.device)
    m, lv = mean[member, rows], logvar[member, rows]
    return m + (0.5 * lv).exp() * torch.randn_like(m)


@torch.no_grad()
def legacy_predict_mean(self, x, chunk=65536):
    outs = [self(x[i:i + chunk])[0][self.elites].mean(0) for i in range(0, x.shape[0], chunk)]
    return torch.cat(outs) if outs else x.new_zeros(0, self.out_dim)


def legacy_models(*models) -> None:
    """The original sample / predict_mean on these ProbabilisticEnsembles (all members computed)."""
    for m in models:
        m.sample = types.MethodType(legacy_sample, m)
        m.predict_mean = types.MethodType(legacy_predict_mean, m)
