"""Behaviour cloning on L (variant `bc`): the tanh-Gaussian actor COMBO trains, fit to L's actions by
maximum likelihood (`BCConfig.loss = "nll"`) or by squared error of its deterministic action
(`"mse"`), then evaluated exactly as COMBO's actor is (greedy actions, `evaluation.evaluate`).

The epoch loop is COMBO's (`epochs.EpochLoop`): per-epoch metrics (`loss/bc`, `bc/action_mse`,
`eval/*`, `time/*`, `epoch`), checkpoints with the RNG state, and resumption to the uninterrupted result.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional, Sequence

import torch

from .buffers import TransitionBuffer
from .config import BCConfig
from .epochs import EpochLoop
from .nets import TanhGaussianActor, make_adam


def deterministic_action(actor: TanhGaussianActor, mean: torch.Tensor) -> torch.Tensor:
    """scale·tanh(μ) + bias: the action `actor.act` takes, with its graph (act() runs without one)."""
    return torch.tanh(mean) * actor.action_scale + actor.action_bias


def bc_loss(actor: TanhGaussianActor, obs: torch.Tensor, act: torch.Tensor, kind: str) -> torch.Tensor:
    """The cloning loss on a batch: "nll" −mean log π(a|s), "mse" mean squared error of the
    deterministic action (over rows and action dims)."""
    mean, log_std = actor.dist(obs)
    if kind == "nll":
        return -actor.log_prob(mean, log_std, act).mean()
    if kind == "mse":
        return (deterministic_action(actor, mean) - act).square().mean()
    raise ValueError(f"bc loss must be nll or mse, got {kind!r}")


class BCTrainer(EpochLoop):
    stage = "bc"

    def __init__(self, labeled: TransitionBuffer, cfg: BCConfig, action_low: Sequence[float],
                 action_high: Sequence[float], env_id: Optional[str], seed: int = 0,
                 device: str | torch.device = "cpu", checkpoint: Optional[str | Path] = None,
                 eval_refs: Optional[tuple[float, float]] = None):
        self.data, self.cfg, self.env_id, self.seed, self.eval_refs = labeled, cfg, env_id, seed, eval_refs
        self.reference_metrics: dict[str, float] = {}
        self.device = torch.device(device)
        self.checkpoint = Path(checkpoint) if checkpoint else None
        torch.manual_seed(seed)
        self.actor = TanhGaussianActor(labeled.obs_dim, labeled.act_dim, cfg.actor_hidden, action_low,
                                       action_high).to(self.device)
        self.opt = make_adam(self.actor.parameters(), cfg.lr)
        self._start_loop()

    @property
    def policy(self) -> TanhGaussianActor:
        return self.actor

    def train_step(self) -> dict[str, torch.Tensor]:
        b = self.data.sample(self.cfg.batch_size)
        loss = bc_loss(self.actor, b.obs, b.act, self.cfg.loss)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        with torch.no_grad():
            mse = (self.actor.act(b.obs) - b.act).square().mean()
        return {"loss/bc": loss.detach(), "bc/action_mse": mse}

    def _state(self) -> dict:
        return {"actor": self.actor.state_dict(), "optim": self.opt.state_dict()}

    def _restore(self, st: dict) -> None:
        self.actor.load_state_dict(st["actor"])
        self.opt.load_state_dict(st["optim"])
