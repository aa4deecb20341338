"""Network building blocks: batched ensembles, the tanh-Gaussian actor, twin critics.

Every ensemble (dynamics members, reward members, twin critics) is one module whose members run in a
single batched matmul (`torch.baddbmm` over an (E, in, out) weight), never a Python loop over members.
"""

from __future__ import annotations

import math
from typing import Optional, Sequence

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

    def forward(self, x: torch.Tensor, members: Optional[torch.Tensor] = None) -> torch.Tensor:
        """`members` (indices) runs only those members: x is then (len(members), B, in) or (B, in)."""
        weight, bias = (self.weight, self.bias) if members is None else (self.weight[members], self.bias[members])
        if x.dim() == 2:  # shared input for all (selected) members
            x = x.unsqueeze(0).expand(weight.shape[0], -1, -1)
        if self.out_features == 1 and x.device.type == "cpu":
            return _EnsembleScalarHead.apply(x, weight, bias)
        return torch.baddbmm(bias, x, weight)


class _EnsembleScalarHead(torch.autograd.Function):
    """`baddbmm(bias, x, weight)` for a single output unit (the critics' Q head), on CPU.

    A batched matmul with one output column runs at ~1 GFLOP/s on CPU (measured: 4 ms forward, 11 ms
    backward for 2 x 3840 x 256); as matrix-vector products and a broadcast outer product the same
    numbers take ~1 ms forward and ~2 ms backward. Same math, float rounding aside.
    """

    @staticmethod
    def forward(ctx, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        E, B, _ = x.shape
        w = weight.squeeze(-1)  # (E, in)
        out = torch.empty(E, B, 1, dtype=x.dtype, device=x.device)  # not a view: callers may modify it in place
        for e in range(E):  # E matrix-vector products (BLAS-2); E is the critic count (2)
            torch.mv(x[e], w[e], out=out[e, :, 0])
        out.add_(bias)
        ctx.save_for_backward(x, weight)
        return out

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        x, weight = ctx.saved_tensors
        g = grad.squeeze(-1)  # (E, B)
        gx = gw = gb = None
        if ctx.needs_input_grad[0]:
            gx = grad * weight.transpose(1, 2)  # (E, B, 1) * (E, 1, in): outer products
        if ctx.needs_input_grad[1]:
            gw = torch.stack([torch.mv(x[e].t(), g[e]) for e in range(x.shape[0])]).unsqueeze(-1)
        if ctx.needs_input_grad[2]:
            gb = g.sum(1).view(-1, 1, 1)
        return gx, gw, gb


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
        self.act = {"relu": _relu_, "swish": F.silu}[activation]
        self.ensemble = ensemble

    def forward(self, x: torch.Tensor, members: Optional[torch.Tensor] = None) -> torch.Tensor:
        """(E, B, out); with `members` (indices), only those members: (len(members), B, out)."""
        for layer in self.layers[:-1]:
            x = self.act(layer(x, members))
        return self.layers[-1](x, members)


def _relu_(x: torch.Tensor) -> torch.Tensor:
    # In place on a linear layer's fresh output (its backward does not need it): no new activation buffer.
    return torch.relu_(x)


def mlp(in_dim: int, out_dim: int, hidden: Sequence[int]) -> nn.Sequential:
    dims = [in_dim, *hidden]
    mods: list[nn.Module] = []
    for a, b in zip(dims[:-1], dims[1:]):
        mods += [nn.Linear(a, b), nn.ReLU(inplace=True)]  # in place on the Linear's fresh output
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

    def forward(self, obs: torch.Tensor, repeat: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
        """A reparameterised sample and its log-density (shape (B,)). With `repeat` = R: R independent
        samples per row, row i's at i·R … i·R+R−1 (as for `obs.repeat_interleave(R, 0)`, same draws),
        from one trunk pass over the B distinct rows."""
        mean, log_std = self._dist(obs)
        if repeat != 1:
            mean, log_std = mean.repeat_interleave(repeat, 0), log_std.repeat_interleave(repeat, 0)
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


def make_adam(params, lr: float) -> torch.optim.Adam:
    """Adam; the fused kernel where torch has one for the parameters' device (CPU, CUDA): one pass
    over all parameters instead of ~10 ops per tensor (measured on CPU: 1.7 ms against 4.8 ms per step
    for the paper-size actor and critics). Same update rule, float rounding aside."""
    params = list(params)
    fused = all(p.device.type in ("cpu", "cuda") and p.dtype == torch.float32 for p in params)
    return torch.optim.Adam(params, lr=lr, fused=fused or None)


@torch.no_grad()
def soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """Polyak averaging target ← (1-τ)·target + τ·source, as one fused foreach op."""
    t = list(target.parameters())
    s = list(source.parameters())
    torch._foreach_lerp_(t, s, tau)
