"""Behaviour cloning on L (variant `bc`): the tanh-Gaussian actor COMBO trains, fit to L's actions by
maximum likelihood (`BCConfig.loss = "nll"`) or by squared error of its deterministic action
(`"mse"`), then evaluated exactly as COMBO's actor is (greedy actions, `evaluation.evaluate`).

The loop mirrors `ComboTrainer.run`: per-epoch metrics (`loss/bc`, `bc/action_mse`, `eval/*`,
`time/*`, `epoch`), checkpoints with the RNG state, and resumption to the uninterrupted result.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Callable, Iterator, Optional, Sequence

import torch

from .buffers import TransitionBuffer
from .checkpoint import atomic_save, check_finite, rng_state, safe_load, set_rng_state
from .config import BCConfig
from .evaluation import evaluate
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


class BCTrainer:
    def __init__(self, labeled: TransitionBuffer, cfg: BCConfig, action_low: Sequence[float],
                 action_high: Sequence[float], env_id: Optional[str], seed: int = 0,
                 device: str | torch.device = "cpu", checkpoint: Optional[str | Path] = None,
                 eval_refs: Optional[tuple[float, float]] = None):
        self.data, self.cfg, self.env_id, self.seed, self.eval_refs = labeled, cfg, env_id, seed, eval_refs
        self.device = torch.device(device)
        self.checkpoint = Path(checkpoint) if checkpoint else None
        torch.manual_seed(seed)
        self.actor = TanhGaussianActor(labeled.obs_dim, labeled.act_dim, cfg.actor_hidden, action_low,
                                       action_high).to(self.device)
        self.opt = make_adam(self.actor.parameters(), cfg.lr)
        self.epoch = 0
        self.step = 0
        self.history: list[dict[str, float]] = []
        self.resumed_from: Optional[int] = None
        if self.checkpoint and self.checkpoint.exists():
            self._load(safe_load(self.checkpoint, map_location=self.device))

    def train_step(self) -> dict[str, torch.Tensor]:
        b = self.data.sample(self.cfg.batch_size)
        loss = bc_loss(self.actor, b.obs, b.act, self.cfg.loss)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        with torch.no_grad():
            mse = (self.actor.act(b.obs) - b.act).square().mean()
        return {"loss/bc": loss.detach(), "bc/action_mse": mse}

    def run(self, progress: Optional[Callable[[int, int], None]] = None) -> Iterator[dict[str, float]]:
        """Train to `cfg.epochs`, yielding one metrics dict per epoch (key `epoch`, 1-based)."""
        cfg = self.cfg
        while self.epoch < cfg.epochs:
            t0 = time.time()
            acc: dict[str, torch.Tensor] = {}
            for _ in range(cfg.steps_per_epoch):
                for k, v in self.train_step().items():
                    acc[k] = acc[k] + v if k in acc else v
                self.step += 1
            self.epoch += 1
            metrics = {k: float(v) / cfg.steps_per_epoch for k, v in acc.items()}  # one sync per epoch
            check_finite("bc", self.epoch, metrics)
            metrics["time/epoch_s"] = time.time() - t0
            if self.env_id and cfg.eval_episodes and (self.epoch % cfg.eval_every == 0 or self.epoch == cfg.epochs):
                te = time.time()
                metrics.update(evaluate(self.actor, self.env_id, cfg.eval_episodes,
                                        seed=self.seed * 100_000 + self.epoch * 100, refs=self.eval_refs))
                metrics["time/eval_s"] = time.time() - te
            metrics["epoch"] = self.epoch
            self.history.append(metrics)
            if self.checkpoint and (self.epoch % cfg.checkpoint_every == 0 or self.epoch == cfg.epochs):
                atomic_save({"actor": self.actor.state_dict(), "optim": self.opt.state_dict(), "epoch": self.epoch,
                             "step": self.step, "rng": rng_state(), "history": json.dumps(self.history)},
                            self.checkpoint)
            if progress:
                progress(self.epoch, cfg.epochs)
            yield metrics

    def _load(self, st: dict) -> None:
        self.actor.load_state_dict(st["actor"])
        self.opt.load_state_dict(st["optim"])
        self.epoch, self.step = int(st["epoch"]), int(st["step"])
        self.history = json.loads(st["history"])
        set_rng_state(st["rng"])
        self.resumed_from = self.epoch
