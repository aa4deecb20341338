"""Network building blocks: batched ensembles, the tanh-Gaussian actor, twin critics.

Every ensemble (dynamics members, reward members, twin critics) is one module whose members run in a
single batched matmul (`torch.baddbmm` over an (E, in, out) weight), never a Python loop over members.
On CPU the critic ensemble's forward and backward are written out by hand (`_ReluEnsembleQ`), in
cache-sized row chunks; elsewhere, and for every other ensemble, autograd runs the modules.
"""

from __future__ import annotations

import math
from typing import Optional, Sequence

import torch
from torch import nn
from torch.nn import functional as F

from .precision import current as current_precision
from .precision import matmul_precision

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
        return torch.baddbmm(bias, x, weight)


# Rows per chunk of the fused critic pass: each chunk's activations, E x rows x width float32, are ~2 MiB
# per intra-op thread, so a chunk's elementwise passes (bias, ReLU, its backward, bias sums) run on
# cache-resident data right after the GEMM that produced it. Measured, whole COMBO step at d3rlpy's
# settings (2 critics, 4096 rows x 256 x 256 per pass), alternating in one process: 1 thread 107.5 ms
# at 1-2 MiB, 109.2 at 4, 111.5 at 8; 2 threads 64.9 at 1 MiB, 63.2 at 2, 62.1 at 4 and 8.
_CHUNK_BYTES = 2 << 20


class _ReluEnsembleQ(torch.autograd.Function):
    """An ensemble of ReLU MLPs with a one-unit head (the critics), forward and backward by hand, CPU.

    Same math as the module path, float rounding aside, with three savings:
      * rows run in cache-sized chunks (_CHUNK_BYTES), through forward and through backward;
      * the head runs as one-row GEMMs (Qᵀ = wᵀhᵀ, dwᵀ = dQᵀh; a one-column GEMM, Q = hw, runs at
        ~1 GFLOP/s on CPU), and its input gradient is never formed: the last hidden layer's gradient
        is the ReLU mask applied to the broadcast dL/dQ, and the head weights w are folded into that
        layer's weight, bias and input gradients (dL/dpre = mask·dL/dQ·w, so dW = (hᵀ mask·dL/dQ)·w
        and dh = (mask·dL/dQ)(W·w)ᵀ);
      * weight gradients are only computed for inputs that require them: `frozen` passes (the actor
        loss, where only dQ/da matters) hand in detached weights and pay for the input gradient only.
    Each chunk's activations are tensors of their own, (E, rows, width) and dense: oneDNN's batched
    GEMMs (the bf16 path, `combou_core/precision.py`) copy any operand that is not dense or a dense
    transpose, and slices of one (E, N, width) tensor are neither (measured: those copies took ~30% of
    the bf16 step).
    Inputs: x (N, in) shared by all members or (E, N, in), then W1, b1, ..., W_head, b_head as stored
    by EnsembleLinear. Output (E, N).
    """

    @staticmethod
    def forward(ctx, x: torch.Tensor, *params: torch.Tensor) -> torch.Tensor:
        Ws, bs = params[0::2], params[1::2]
        E = Ws[0].shape[0]
        xin = x.unsqueeze(0).expand(E, -1, -1) if x.dim() == 2 else x
        N = xin.shape[1]
        chunks = _row_chunks(N, E, Ws)
        bf16 = current_precision() == "bf16"  # the GEMM forms oneDNN's bf16 path runs fastest (below)
        w_head_t = Ws[-1].transpose(1, 2)  # (E, 1, H_L)
        acts: list[torch.Tensor] = []  # per chunk: its input, then each hidden layer's output
        q_parts = []
        for s, t in chunks:
            h = xin[:, s:t].contiguous()
            acts.append(h)
            for W, b in zip(Ws[:-1], bs[:-1]):
                h = _add_relu_(torch.bmm(h, W), b) if bf16 else torch.baddbmm(b, h, W).relu_()
                acts.append(h)
            q_parts.append(torch.baddbmm(bs[-1], w_head_t, h.transpose(1, 2)).view(E, t - s))  # Qᵀ = wᵀhᵀ
        q = torch.cat(q_parts, 1)  # (E, N); a new tensor, not a view, so callers may modify it in place
        ctx.shared_input, ctx.chunks, ctx.bf16 = x.dim() == 2, chunks, bf16
        ctx.save_for_backward(*acts, *params)
        return q

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_q: torch.Tensor):
        saved, chunks = ctx.saved_tensors, ctx.chunks
        # saved = per chunk (L+1) activations, then 2(L+1) params: len = C(L+1) + 2(L+1).
        L = len(saved) // (len(chunks) + 2) - 1
        n_acts = len(chunks) * (L + 1)
        params = saved[n_acts:]
        Ws = params[0::2]
        need = ctx.needs_input_grad  # (x, W1, b1, ..., W_head, b_head)
        E = grad_q.shape[0]
        w_head = Ws[-1].view(E, -1)
        scale = w_head.unsqueeze(1)  # (E, 1, H_L): the head weights, folded into the last hidden layer
        # Weight gradients sum over chunks. fp32: accumulating GEMMs (baddbmm_). bf16: the first chunk's
        # GEMM writes them, later chunks' go to a scratch tensor that is then added (oneDNN's
        # accumulating bf16 GEMM ran 362 GF/s against 432 for bmm + add_ at (2, 256, 1024) x (2, 1024, 256)).
        bf16 = ctx.bf16 and len(chunks) > 1
        gW = [(torch.empty_like if bf16 else torch.zeros_like)(W) if need[1 + 2 * i] else None
              for i, W in enumerate(Ws[:-1])]
        scratch = [torch.empty_like(W) if bf16 and need[1 + 2 * i] else None for i, W in enumerate(Ws[:-1])]
        gb = [torch.zeros(E, 1, W.shape[2], dtype=W.dtype, device=W.device) if need[2 + 2 * i] else None
              for i, W in enumerate(Ws[:-1])]
        W_t = [W.transpose(1, 2) for W in Ws[:-1]]
        W_t[-1] = (Ws[L - 1] * scale).transpose(1, 2)
        width = Ws[L - 1].shape[2]
        g_head = torch.zeros(E, 1, width, dtype=grad_q.dtype, device=grad_q.device) if need[2 * L + 1] else None
        gx_parts = []
        for c, (s, t) in enumerate(chunks):
            acts = saved[c * (L + 1):(c + 1) * (L + 1)]
            top = acts[-1]
            gq = grad_q[:, s:t].unsqueeze(1).contiguous()  # (E, 1, rows)
            if g_head is not None:
                # dwᵀ += dQᵀh, a one-row GEMM, always in fp32: AMX tiles are 16 rows high, and oneDNN's
                # bf16 path took 0.89 ms per 4096-row pass against 0.41 ms in fp32.
                with matmul_precision("highest"):
                    g_head.baddbmm_(gq, top)
            # dL/dpre of the last hidden layer, over w: the ReLU mask applied to the broadcast dL/dQ.
            g = torch.ops.aten.threshold_backward(gq.transpose(1, 2).expand(E, t - s, width), top, 0.0)
            for i in range(L - 1, -1, -1):  # layer i maps acts[i] -> acts[i + 1]
                h_in = acts[i]
                if gW[i] is not None:
                    if not bf16:
                        gW[i].baddbmm_(h_in.transpose(1, 2), g)
                    elif c == 0:
                        torch.bmm(h_in.transpose(1, 2), g, out=gW[i])
                    else:
                        gW[i].add_(torch.bmm(h_in.transpose(1, 2), g, out=scratch[i]))
                if gb[i] is not None:
                    gb[i] += g.sum(1, keepdim=True)
                if i > 0:
                    gh = torch.bmm(g, W_t[i])
                    g = torch.ops.aten.threshold_backward.grad_input(gh, h_in, 0.0, grad_input=gh)
                elif need[0]:
                    gx_parts.append(torch.bmm(g, W_t[0]))
        if gW[L - 1] is not None:
            gW[L - 1].mul_(scale)
        if gb[L - 1] is not None:
            gb[L - 1].mul_(scale)
        grads: list[Optional[torch.Tensor]] = []
        for i in range(L):
            grads += [gW[i], gb[i]]
        grads.append(None if g_head is None else g_head.transpose(1, 2))
        grads.append(grad_q.sum(1).view(E, 1, 1) if need[2 * L + 2] else None)
        gx = torch.cat(gx_parts, 1) if gx_parts else None
        if gx is not None and ctx.shared_input:
            gx = gx.sum(0)
        return (gx, *grads)


def _add_relu_(x: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """relu(x + bias) in place, in one pass over a bf16 GEMM's fresh (cache-resident) output. Per (2,
    1024, 256) chunk, 1 thread, Intel Xeon (Sapphire Rapids): bmm + this 0.72 ms against
    baddbmm + relu_ 0.97 ms (oneDNN's bias-initialised bf16 accumulation is slow). fp32 keeps
    baddbmm + relu_: its arithmetic stays what it was, and on the AMD Zen 1 this form measured 1%
    slower in fp32 (bench/RESULTS.md, set S4)."""
    return torch.ops.aten._add_relu_(x, bias)


def _row_chunks(n: int, ensemble: int, weights) -> list[tuple[int, int]]:
    width = max(W.shape[2] for W in weights)
    rows = max(64, _CHUNK_BYTES * torch.get_num_threads() // (4 * ensemble * width))
    return [(s, min(s + rows, n)) for s in range(0, n, rows)]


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
        self.act = {"relu": _relu_, "swish": _silu_}[activation]
        self.ensemble = ensemble
        # ReLU members with a one-unit head (the critics) run through _ReluEnsembleQ on CPU.
        self.fused_q = activation == "relu" and out_dim == 1 and len(hidden) > 0

    def forward(self, x: torch.Tensor, members: Optional[torch.Tensor] = None, frozen: bool = False) -> torch.Tensor:
        """(E, B, out); with `members` (indices), only those members: (len(members), B, out).

        `frozen`: the weights are constants for this pass (gradients reach the inputs only). Only the
        fused CPU critic path acts on it; elsewhere autograd's `backward(inputs=...)` prunes instead."""
        if self.fused_q and members is None and x.device.type == "cpu":
            params = [p for layer in self.layers for p in (layer.weight, layer.bias)]
            if frozen:
                params = [p.detach() for p in params]
            return _ReluEnsembleQ.apply(x, *params).unsqueeze(-1)
        for layer in self.layers[:-1]:
            x = self.act(layer(x, members))
        return self.layers[-1](x, members)


class _SiLUKeepDerivative(torch.autograd.Function):
    """y = x·σ(x) whose forward also forms dy/dx = σ + y(1 − σ) while σ is in cache, in x's buffer;
    the backward is then one multiply. torch's silu backward recomputes σ, an exp per element, which
    is compute-bound on this CPU. Dynamics step (7 × 4×200, batch 256), alternating processes: 1
    thread 49.1-49.3 → 46.9 ms, 2 threads 31.2 → 29.3 (with the decay moved into Adam as well)."""

    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:
        s = torch.sigmoid(x)
        y = x * s
        ctx.save_for_backward(torch.mul(y, s, out=x).neg_().add_(y).add_(s))  # σ + y − yσ, in place of x
        return y

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        (dydx,) = ctx.saved_tensors
        return grad * dydx


def _silu_(x: torch.Tensor) -> torch.Tensor:
    """SiLU of a linear layer's fresh output, which it consumes (its buffer is reused: nothing else
    holds it, and the layer's backward does not need it)."""
    if x.requires_grad and x.device.type == "cpu":
        return _SiLUKeepDerivative.apply(x)
    return F.silu(x)  # inference, and GPUs (where silu's fused backward is one cheap kernel)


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

    def dist(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The Gaussian's mean and clamped log-std at `obs` (one trunk pass), for `sample`."""
        mean, log_std = self.trunk(obs).chunk(2, dim=-1)
        return mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def forward(self, obs: torch.Tensor, repeat: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
        """A reparameterised sample and its log-density (shape (B,)); see `sample`."""
        return self.sample(*self.dist(obs), repeat=repeat)

    def sample(self, mean: torch.Tensor, log_std: torch.Tensor, repeat: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
        """A reparameterised sample from `dist`'s output and its log-density (shape (B,)). With
        `repeat` = R: R independent samples per row, row i's at i·R … i·R+R−1 (as for
        `obs.repeat_interleave(R, 0)`, same draws), from the B rows' one trunk pass."""
        if repeat != 1:
            mean, log_std = mean.repeat_interleave(repeat, 0), log_std.repeat_interleave(repeat, 0)
        noise = torch.randn_like(mean)
        u = mean + log_std.exp() * noise
        return torch.tanh(u) * self.action_scale + self.action_bias, self._log_density(u, log_std, noise)

    def log_prob(self, mean: torch.Tensor, log_std: torch.Tensor, action: torch.Tensor,
                 eps: float = 1e-6) -> torch.Tensor:
        """log π(a|s) of given actions (B, act_dim) under `dist`'s output, shape (B,): the density
        `sample` reports for its own draws. Actions on the box's edge are moved in by `eps` (in tanh
        units), where atanh is finite."""
        y = ((action - self.action_bias) / self.action_scale).clamp(-1 + eps, 1 - eps)
        u = torch.atanh(y)
        return self._log_density(u, log_std, (u - mean) / log_std.exp())

    def _log_density(self, u: torch.Tensor, log_std: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        # log N(u; μ, σ) − log|d tanh(u)/du| − log scale, summed over dims, with the Gaussian's and the
        # tanh Jacobian's constants (−½log 2π and −2 log 2 per dim) taken out of the per-element sum:
        # log(1 − tanh²u) = 2(log 2 − u − softplus(−2u)), the numerically stable form.
        per_dim = 2 * (u + F.softplus(-2 * u)) - log_std - 0.5 * noise.square()
        const = self.act_dim * (0.5 * math.log(2 * math.pi) + 2 * math.log(2)) + torch.log(self.action_scale).sum()
        return per_dim.sum(-1) - const

    @torch.no_grad()
    def act(self, obs: torch.Tensor, deterministic: bool = True) -> torch.Tensor:
        if deterministic:
            mean, _ = self.dist(obs)
            return torch.tanh(mean) * self.action_scale + self.action_bias
        return self.forward(obs)[0]


class CriticEnsemble(nn.Module):
    """E Q-functions Q_e(s, a) in one batched module; returns (E, B)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int], ensemble: int = 2):
        super().__init__()
        self.net = EnsembleMLP(ensemble, obs_dim + act_dim, 1, hidden, "relu")
        self.ensemble = ensemble

    def forward(self, obs: torch.Tensor, act: torch.Tensor, frozen: bool = False) -> torch.Tensor:
        """`frozen`: only dQ/d(obs, act) is wanted (the actor loss); see EnsembleMLP.forward."""
        return self.net(torch.cat([obs, act], dim=-1), frozen=frozen).squeeze(-1)


def make_adam(params, lr: float) -> torch.optim.Adam:
    """Adam over parameters or param groups; the fused kernel where torch has one for the parameters'
    device (CPU, CUDA): one pass over all parameters instead of ~10 ops per tensor (measured on CPU:
    1.7 ms against 4.8 ms per step for the paper-size actor and critics). Same update rule, float
    rounding aside."""
    params = list(params)
    tensors = [p for g in params for p in g["params"]] if params and isinstance(params[0], dict) else params
    fused = all(p.device.type in ("cpu", "cuda") and p.dtype == torch.float32 for p in tensors)
    return torch.optim.Adam(params, lr=lr, fused=fused or None)


@torch.no_grad()
def soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """Polyak averaging target ← (1-τ)·target + τ·source, as one fused foreach op."""
    t = list(target.parameters())
    s = list(source.parameters())
    torch._foreach_lerp_(t, s, tau)
