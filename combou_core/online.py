"""Online SAC in a gymnasium env: trains the expert policies that produce the labeled data.

Checkpoints are taken at episode ends (after `checkpoint_every` steps have passed), and episode k's
reset seed is a function of (seed, k): a resumed run is the uninterrupted run, step for step. A run
asked to stop (`run(should_stop=...)`, e.g. on a signal) stops at the next episode end, checkpointed.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Callable, Iterator, Optional

import gymnasium as gym
import torch

from .allocator import keep_freed_memory
from .buffers import TransitionBuffer
from .checkpoint import atomic_save, check_finite, rng_state, safe_load, set_rng_state
from .config import OnlineSACConfig
from .envs import env_spec
from .evaluation import evaluate
from .sac import SAC


def episode_seed(seed: int, episode: int) -> int:
    return (seed * 1_000_003 + episode) % (2**31)


class OnlineRun:
    """State of an online SAC run; `run()` yields evaluation metrics and leaves the trained agent."""

    def __init__(self, env_id: str, cfg: OnlineSACConfig, seed: int = 0, checkpoint: Optional[str | Path] = None,
                 device: str = "cpu"):
        self.env_id, self.cfg, self.seed = env_id, cfg, seed
        self.checkpoint = Path(checkpoint) if checkpoint else None
        keep_freed_memory(device)
        spec = env_spec(env_id)
        torch.manual_seed(seed)
        self.agent = SAC(spec.obs_dim, spec.act_dim, spec.action_low, spec.action_high, cfg.sac, device)
        self.buffer = TransitionBuffer(min(cfg.buffer_size, cfg.total_steps), spec.obs_dim, spec.act_dim, device)
        self.low = torch.tensor(spec.action_low)
        self.high = torch.tensor(spec.action_high)
        self.step = 0
        self.episode = 0
        self.history: list[dict[str, float]] = []
        self.train_returns: list[float] = []
        self.resumed_from: Optional[int] = None
        self.stopped = False  # `run` returned early on `should_stop`
        self._metrics_acc: dict[str, torch.Tensor] = {}
        if self.checkpoint and self.checkpoint.exists():
            self._load(safe_load(self.checkpoint))

    # --- checkpointing -------------------------------------------------------------------------
    def _save(self) -> None:
        assert self.checkpoint is not None
        atomic_save({
            "agent": self.agent.state_dict(), "optim": self.agent.optim_state(), "buffer": self.buffer.state_dict(),
            "step": self.step, "episode": self.episode, "rng": rng_state(),
            "history": [dict(h) for h in self.history], "train_returns": list(self.train_returns),
            "metrics_acc": dict(self._metrics_acc),
        }, self.checkpoint)

    def _load(self, state: dict) -> None:
        self.agent.load_state_dict(state["agent"])
        self.agent.load_optim_state(state["optim"])
        self.buffer.load_state_dict(state["buffer"])
        self.step, self.episode = int(state["step"]), int(state["episode"])
        self.history = [dict(h) for h in state["history"]]
        self.train_returns = list(state["train_returns"])
        self._metrics_acc = dict(state["metrics_acc"])
        set_rng_state(state["rng"])
        self.resumed_from = self.step

    # --- training ------------------------------------------------------------------------------
    def run(self, progress: Optional[Callable[[int, int], None]] = None,
            should_stop: Optional[Callable[[], bool]] = None) -> Iterator[dict[str, float]]:
        """Train to `total_steps`, yielding each evaluation. Once `should_stop()` is true, stop at the
        next episode end (checkpointed, `stopped` set): only there can a resume be exact."""
        cfg = self.cfg
        env = gym.make(self.env_id)
        device = self.buffer.device
        next_ckpt = (self.step // cfg.checkpoint_every + 1) * cfg.checkpoint_every
        next_eval = (self.step // cfg.eval_every + 1) * cfg.eval_every
        obs, _ = env.reset(seed=episode_seed(self.seed, self.episode))
        ep_return, t0 = 0.0, time.time()
        metrics_acc = self._metrics_acc
        try:
            while self.step < cfg.total_steps:
                if self.step < cfg.start_steps:
                    act = self.low + (self.high - self.low) * torch.rand(len(self.low))
                else:
                    o = torch.as_tensor(obs, dtype=torch.float32, device=device).unsqueeze(0)
                    act = self.agent.actor.act(o, deterministic=False)[0].cpu()
                next_obs, rew, term, trunc, _ = env.step(act.numpy())
                self.buffer.add(obs[None], act[None], [rew], next_obs[None], [float(term)])
                ep_return += float(rew)
                obs = next_obs
                self.step += 1
                if self.step >= cfg.start_steps and self.buffer.size >= cfg.sac.batch_size:
                    m = self.agent.update(self.buffer.sample(cfg.sac.batch_size))
                    for k, v in m.items():
                        metrics_acc[k] = metrics_acc.get(k, 0.0) + v
                if progress:
                    progress(self.step, cfg.total_steps)
                if self.step >= next_eval or self.step == cfg.total_steps:
                    next_eval += cfg.eval_every
                    ev = evaluate(self.agent.actor, self.env_id, cfg.eval_episodes, seed=10_000 + self.step)
                    n_upd = max(1, min(cfg.eval_every, self.step - cfg.start_steps))
                    train = {k: float(v) / n_upd for k, v in metrics_acc.items()}
                    metrics_acc.clear()
                    recent = self.train_returns[-10:]
                    rec = {"step": float(self.step), **ev, **train,
                           "train/return": sum(recent) / len(recent) if recent else float("nan"),
                           "time/elapsed_s": time.time() - t0}
                    check_finite("expert", self.step, {k: v for k, v in train.items()})
                    self.history.append(rec)
                    yield rec
                if term or trunc:
                    self.train_returns.append(ep_return)
                    ep_return = 0.0
                    self.episode += 1
                    stopping = should_stop is not None and should_stop()
                    if self.checkpoint and self.step >= next_ckpt:
                        next_ckpt += cfg.checkpoint_every
                        self._save()
                    elif self.checkpoint and stopping:
                        self._save()
                    if stopping:
                        self.stopped = True
                        return
                    obs, _ = env.reset(seed=episode_seed(self.seed, self.episode))
        finally:
            env.close()
        if self.checkpoint:
            self._save()
