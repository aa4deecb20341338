"""Network building blocks: batched ensembles, the tanh-Gaussian actor, twin critics.

Every ensemble (dynamics members, reward members, twin critics) is one module whose members run in a
single batched matmul (`torch.baddbmm` over an (E, in, out) weight), never a Python loop over members.
"""

from __future__ import annotations

import math
from typing import Sequence

import torch
from torch import nn
from torch.nn import functional as F

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


class EnsembleLinear(nn.Module):
    """E independent linear layers applied in one batched matmul: (E, B, in) -> (E, B, out)."""

    def __init__(self, ensemble: int, in_features: int, out_features: int):
        super().__init__()
        self.ensemble, self.in_features, self.out_features = ensemble, in_features, out_features
        self.weight = nn.Parameter(torch.empty(ensemble, in_features, out_features))
        self.bias = nn.Parameter(torch.empty(ensemble, 1, out_features))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        # Same law as nn.Linear's default, drawn independently per member.
        bound = 1.0 / math.sqrt(self.in_features)
        nn.init.uniform_(self.weight, -bound, bound)
        nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() == 2:  # shared input for all members
            x = x.unsqueeze(0).expand(self.ensemble, -1, -1)
        return torch.baddbmm(self.bias, x, self.weight)


class EnsembleMLP(nn.Module):
    """An MLP ensemble: E members, each hidden layer an `EnsembleLinear`."""

    def __init__(
        self,
        ensemble: int,
        in_dim: int,
        out_dim: int,
        hidden: Sequence[int],
        activation: str = "relu",
    ):
        super().__init__()
        dims = [in_dim, *hidden, out_dim]
        self.layers = nn.ModuleList(EnsembleLinear(ensemble, a, b) for a, b in zip(dims[:-1], dims[1:]))
        self.act = {"relu": F.relu, "swish": F.silu}[activation]
        self.ensemble = ensemble

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for layer in self.layers[:-1]:
            x = self.act(layer(x))
        return self.layers[-1](x)


def mlp(in_dim: int, out_dim: int, hidden: Sequence[int]) -> nn.Sequential:
    dims = [in_dim, *hidden]
    mods: list[nn.Module] = []
    for a, b in zip(dims[:-1], dims[1:]):
        mods += [nn.Linear(a, b), nn.ReLU()]
    mods.append(nn.Linear(dims[-1], out_dim))
    return nn.Sequential(*mods)


class TanhGaussianActor(nn.Module):
    """π(a|s) = scale·tanh(u) + bias with u ~ N(μ(s), σ(s)); log-std clamped to [-5, 2]."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int], action_low, action_high):
        super().__init__()
        self.trunk = mlp(obs_dim, 2 * act_dim, hidden)
        low = torch.as_tensor(action_low, dtype=torch.float32)
        high = torch.as_tensor(action_high, dtype=torch.float32)
        self.register_buffer("action_scale", (high - low) / 2)
        self.register_buffer("action_bias", (high + low) / 2)
        self.act_dim = act_dim

    def _dist(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = self.trunk(obs).chunk(2, dim=-1)
        return mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """A reparameterised sample and its log-density (shape (B,))."""
        mean, log_std = self._dist(obs)
        std = log_std.exp()
        noise = torch.randn_like(mean)
        u = mean + std * noise
        # log N(u; μ, σ) summed over dims, then the tanh and scale Jacobians (numerically stable form).
        log_prob = (-0.5 * noise.pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        log_prob = log_prob - (2 * (math.log(2) - u - F.softplus(-2 * u))).sum(-1)
        log_prob = log_prob - torch.log(self.action_scale).sum()
        return torch.tanh(u) * self.action_scale + self.action_bias, log_prob

    @torch.no_grad()
    def act(self, obs: torch.Tensor, deterministic: bool = True) -> torch.Tensor:
        if deterministic:
            mean, _ = self._dist(obs)
            return torch.tanh(mean) * self.action_scale + self.action_bias
        return self.forward(obs)[0]


class CriticEnsemble(nn.Module):
    """E Q-functions Q_e(s, a) in one batched module; returns (E, B)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int], ensemble: int = 2):
        super().__init__()
        self.net = EnsembleMLP(ensemble, obs_dim + act_dim, 1, hidden, "relu")
        self.ensemble = ensemble

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([obs, act], dim=-1)).squeeze(-1)


@torch.no_grad()
def soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """Polyak averaging target ← (1-τ)·target + τ·source, as one fused foreach op."""
    t = list(target.parameters())
    s = list(source.parameters())
    torch._foreach_lerp_(t, s, tau)
