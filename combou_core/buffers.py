"""Transition storage as preallocated tensors with index sampling (no per-step numpy<->torch copies).

`TransitionBuffer` serves as a fixed dataset (L, U), as a ring buffer (the online replay and the model
buffer that keeps the last k rollouts), and as the unit the critic batch is assembled from.
"""

from __future__ import annotations

from typing import Optional

import numpy as np
import torch

from .sac import Batch


class TransitionBuffer:
    def __init__(self, capacity: int, obs_dim: int, act_dim: int, device: str | torch.device = "cpu"):
        self.capacity, self.obs_dim, self.act_dim = int(capacity), obs_dim, act_dim
        self.device = torch.device(device)
        kw = {"dtype": torch.float32, "device": self.device}
        self.obs = torch.zeros(capacity, obs_dim, **kw)
        self.act = torch.zeros(capacity, act_dim, **kw)
        self.rew = torch.zeros(capacity, **kw)
        self.next_obs = torch.zeros(capacity, obs_dim, **kw)
        self.done = torch.zeros(capacity, **kw)
        self.size = 0
        self.ptr = 0

    @classmethod
    def from_arrays(cls, obs, act, next_obs, done, rew=None, device="cpu") -> "TransitionBuffer":
        n = len(obs)
        buf = cls(n, obs.shape[1], act.shape[1], device)
        buf.add(obs, act, np.zeros(n, np.float32) if rew is None else rew, next_obs, done)
        return buf

    def add(self, obs, act, rew, next_obs, done) -> None:
        """Append a block of transitions (arrays or tensors), overwriting the oldest when full."""
        tensors = [torch.as_tensor(x, dtype=torch.float32).to(self.device) for x in (obs, act, rew, next_obs, done)]
        n = tensors[0].shape[0]
        if n == 0:
            return
        if n > self.capacity:  # keep only the newest `capacity`
            tensors = [t[-self.capacity:] for t in tensors]
            n = self.capacity
        idx = (self.ptr + torch.arange(n, device=self.device)) % self.capacity
        for store, t in zip((self.obs, self.act, self.rew, self.next_obs, self.done), tensors):
            store[idx] = t.reshape(store[idx].shape)
        self.ptr = (self.ptr + n) % self.capacity
        self.size = min(self.size + n, self.capacity)

    def sample_indices(self, n: int, generator: Optional[torch.Generator] = None) -> torch.Tensor:
        return torch.randint(0, self.size, (n,), device=self.device, generator=generator)

    def gather(self, idx: torch.Tensor) -> Batch:
        return Batch(self.obs[idx], self.act[idx], self.rew[idx], self.next_obs[idx], self.done[idx])

    def sample(self, n: int, generator: Optional[torch.Generator] = None) -> Batch:
        return self.gather(self.sample_indices(n, generator))

    def state_dict(self) -> dict:
        # Raw storage plus the write pointer: a restored buffer maps sampled indices to the same
        # transitions as the original, so a resumed run replays exactly.
        s = self.size
        return {"obs": self.obs[:s].cpu(), "act": self.act[:s].cpu(), "rew": self.rew[:s].cpu(),
                "next_obs": self.next_obs[:s].cpu(), "done": self.done[:s].cpu(),
                "ptr": torch.tensor(self.ptr)}

    def load_state_dict(self, state: dict) -> None:
        self.size = self.ptr = 0
        self.add(state["obs"], state["act"], state["rew"], state["next_obs"], state["done"])
        self.ptr = int(state["ptr"])
