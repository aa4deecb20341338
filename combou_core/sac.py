"""Soft actor-critic: tanh-Gaussian actor, twin critics as one batched ensemble, target critics,
automatic entropy tuning and an optional deterministic backup. COMBO extends the critic loss.

`update` returns detached metric tensors and never calls `.item()`: the caller syncs once per epoch,
so the hot loop has no host-device synchronisation.
"""

from __future__ import annotations

import copy
from typing import Callable, NamedTuple, Optional, Sequence

import torch
from torch import nn

from .config import SACConfig
from .nets import CriticEnsemble, TanhGaussianActor, make_adam, soft_update


class Batch(NamedTuple):
    obs: torch.Tensor
    act: torch.Tensor
    rew: torch.Tensor  # (B,)
    next_obs: torch.Tensor
    done: torch.Tensor  # (B,) float, 1 where the transition terminated (not truncated)


class PolicyOnBatch(NamedTuple):
    """The actor's Gaussian, (mean, log-std), at the batch's states: one trunk pass per step over `obs`
    (its graph kept for the actor loss) and one over `next_obs` (no graph). The TD target, an extra
    term's samples and the actor loss all draw from these, so no state goes through the actor twice."""

    obs: tuple[torch.Tensor, torch.Tensor]
    next_obs: tuple[torch.Tensor, torch.Tensor]


class ExtraCriticTerm(NamedTuple):
    """A term added to the critic loss (COMBO's conservative term). Its rows (obs, act) go through the
    critics in the same pass as the batch's; `loss(q, q_rows)` gets both Q tensors, (E, B) and
    (E, rows), and returns (loss, metrics)."""

    obs: torch.Tensor
    act: torch.Tensor
    loss: Callable[[torch.Tensor, torch.Tensor], tuple[torch.Tensor, dict[str, torch.Tensor]]]


def batch_mean(x: torch.Tensor, weights: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Mean over the last (batch) dimension; with `weights`, the weighted mean."""
    if weights is None:
        return x.mean(-1)
    return (x * weights).sum(-1) / weights.sum().clamp_min(1e-8)


class SAC(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, action_low: Sequence[float], action_high: Sequence[float],
                 cfg: SACConfig, device: str | torch.device = "cpu"):
        super().__init__()
        self.cfg = cfg
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.actor = TanhGaussianActor(obs_dim, act_dim, cfg.actor_hidden, action_low, action_high)
        self.critic = CriticEnsemble(obs_dim, act_dim, cfg.critic_hidden, cfg.num_critics)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.log_alpha = nn.Parameter(torch.tensor(float(cfg.init_alpha)).log())
        self.target_entropy = float(cfg.target_entropy if cfg.target_entropy is not None else -act_dim)
        self.to(device)
        self.actor_opt = make_adam(self.actor.parameters(), cfg.actor_lr)
        self.critic_opt = make_adam(self.critic.parameters(), cfg.critic_lr)
        self.alpha_opt = make_adam([self.log_alpha], cfg.alpha_lr)

    @property
    def alpha(self) -> torch.Tensor:
        return self.log_alpha.exp().detach()

    def td_target(self, batch: Batch, next_dist: Optional[tuple[torch.Tensor, torch.Tensor]] = None) -> torch.Tensor:
        """r + γ(1 − done)·min_e Q_targ(s', a'), a' ~ π(·|s'); `next_dist`: the actor's `dist` at s'."""
        with torch.no_grad():
            if next_dist is None:
                next_dist = self.actor.dist(batch.next_obs)
            next_act, next_logp = self.actor.sample(*next_dist)
            q_next = self.critic_target(batch.next_obs, next_act).min(0).values
            if not self.cfg.deterministic_backup:
                q_next = q_next - self.alpha * next_logp
            return batch.rew + self.cfg.gamma * (1.0 - batch.done) * q_next

    def update(self, batch: Batch, extra: Optional[Callable[[PolicyOnBatch], ExtraCriticTerm]] = None,
               weights: Optional[torch.Tensor] = None,
               sources: Optional[dict[str, slice]] = None) -> dict[str, torch.Tensor]:
        """One gradient step on critics, actor and alpha. `extra` builds a term added to the critic
        loss from the step's `PolicyOnBatch`. `weights` (B,): per-row weights (Conservative Data
        Sharing's), making every mean over the batch a weighted mean; None is the plain mean.
        `sources`: the batch's rows per data source (COMBO's L, U, model); each gets its own TD loss
        and mean Q (`loss/td_<src>`, `q/<src>`), so a critic that fits the model's rows but not the
        real ones (or the reverse) shows. Returns detached metric tensors."""
        with torch.no_grad():
            next_dist = self.actor.dist(batch.next_obs)
        pi = PolicyOnBatch(self.actor.dist(batch.obs), next_dist)
        target = self.td_target(batch, pi.next_obs)
        term = extra(pi) if extra is not None else None
        if term is not None:
            # One critic pass over the batch and the extra rows (fewer, larger GEMMs; one backward).
            q_all = self.critic(torch.cat([batch.obs, term.obs]), torch.cat([batch.act, term.act]))
            q, q_rows = q_all[:, : batch.obs.shape[0]], q_all[:, batch.obs.shape[0]:]
        else:
            q = self.critic(batch.obs, batch.act)  # (E, B)
        td_err = (q - target.unsqueeze(0)).pow(2)  # (E, B)
        td_loss = batch_mean(td_err, weights).sum()
        critic_loss = td_loss
        metrics: dict[str, torch.Tensor] = {}
        with torch.no_grad():
            for src, rows in (sources or {}).items():
                w = weights[rows] if weights is not None else None
                metrics[f"loss/td_{src}"] = batch_mean(td_err[:, rows], w).sum()
                metrics[f"q/{src}"] = q[:, rows].mean()
        if term is not None:
            extra_loss, extra_metrics = term.loss(q, q_rows)
            critic_loss = critic_loss + extra_loss
            metrics.update(extra_metrics)
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_opt.step()

        # Actor: a fresh draw from the step's trunk pass at s (the actor has not changed since). Gradients
        # flow through Q into the actions only; `frozen` and `inputs=` keep the critic's weight
        # gradients from being computed at all.
        act_pi, logp = self.actor.sample(*pi.obs)
        q_pi = self.critic(batch.obs, act_pi, frozen=True).min(0).values
        actor_loss = batch_mean(self.alpha * logp - q_pi, weights)
        self.actor_opt.zero_grad(set_to_none=True)
        actor_loss.backward(inputs=list(self.actor.parameters()))
        self.actor_opt.step()

        if self.cfg.auto_alpha:
            # The loss −log α·(log π + H̄), averaged, has gradient −mean(log π + H̄) in log α: set it
            # directly rather than run an autograd pass for one scalar.
            self.log_alpha.grad = -batch_mean(logp.detach() + self.target_entropy, weights)
            self.alpha_opt.step()

        soft_update(self.critic_target, self.critic, self.cfg.tau)
        metrics.update({
            "loss/critic": critic_loss.detach(), "loss/td": td_loss.detach(), "loss/actor": actor_loss.detach(),
            "q/data": q.detach().mean(), "alpha": self.alpha, "entropy": -logp.detach().mean(),
        })
        return metrics

    def optim_state(self) -> dict:
        return {"actor_opt": self.actor_opt.state_dict(), "critic_opt": self.critic_opt.state_dict(),
                "alpha_opt": self.alpha_opt.state_dict()}

    def load_optim_state(self, state: dict) -> None:
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        self.alpha_opt.load_state_dict(state["alpha_opt"])
