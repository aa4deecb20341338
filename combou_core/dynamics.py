"""Probabilistic MLP ensembles: the dynamics model P(Δs | s, a) and the reward model R(r | s, a).

One class serves both (they stay separate models, as the paper decouples them). Each member predicts
a Gaussian mean and a soft-bounded log-variance; members run in one batched matmul. Training follows
OfflineRL-Kit / MBPO: standardized inputs, Gaussian NLL plus 0.01·(Σ max_logvar − Σ min_logvar) plus
per-layer weight decay, a holdout split, per-member best snapshots, early stopping and elites.

Two data sources (L and U) can be balanced: every minibatch then holds `labeled_fraction` of L, drawn
with replacement, i.e. L is upsampled (the paper's "balance by up-sampling").
"""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path
from typing import Iterator, Optional

import torch
from torch import nn
from torch.nn import functional as F

from .allocator import keep_freed_memory
from .checkpoint import atomic_save, check_finite, rng_state, safe_load, set_rng_state
from .config import EnsembleConfig
from .nets import EnsembleMLP, make_adam


class ProbabilisticEnsemble(nn.Module):
    def __init__(self, in_dim: int, out_dim: int, cfg: EnsembleConfig):
        super().__init__()
        self.cfg, self.in_dim, self.out_dim = cfg, in_dim, out_dim
        self.net = EnsembleMLP(cfg.ensemble_size, in_dim, 2 * out_dim, cfg.hidden, "swish")
        self.max_logvar = nn.Parameter(torch.full((out_dim,), 0.5))
        self.min_logvar = nn.Parameter(torch.full((out_dim,), -10.0))
        self.register_buffer("in_mean", torch.zeros(in_dim))
        self.register_buffer("in_std", torch.ones(in_dim))
        self.register_buffer("elites", torch.arange(cfg.elites))
        self.register_buffer("holdout_mse", torch.full((cfg.ensemble_size,), float("nan")))  # best, per member

    def set_normalizer(self, x: torch.Tensor) -> None:
        self.in_mean.copy_(x.mean(0))
        self.in_std.copy_(x.std(0).clamp_min(1e-6))

    def forward(self, x: torch.Tensor, members: Optional[torch.Tensor] = None) -> tuple[torch.Tensor, torch.Tensor]:
        """x: (B, in) or (E, B, in) raw inputs -> mean, logvar of shape (E, B, out). With `members`
        (indices), only those members run: x (B, in) or (len(members), B, in), outputs (len(members), B, out)."""
        out = self.net((x - self.in_mean) / self.in_std, members)
        mean, logvar = out.split(self.out_dim, dim=-1)
        logvar = self.max_logvar - F.softplus(self.max_logvar - logvar)
        logvar = self.min_logvar + F.softplus(logvar - self.min_logvar)
        return mean, logvar

    @torch.no_grad()
    def sample(self, x: torch.Tensor) -> torch.Tensor:
        """One draw per row from a uniformly chosen elite member's Gaussian: (B, out).

        Each row goes through its chosen member only (rows grouped by member, the groups padded to the
        largest and run as one batched pass over the elites): ~1/E of the work of running every
        member on every row. Same draws as computing all members and picking one."""
        b = x.shape[0]
        k = torch.randint(len(self.elites), (b,), device=x.device)  # which elite serves each row
        order = torch.argsort(k, stable=True)
        counts = torch.bincount(k, minlength=len(self.elites))
        starts = torch.cumsum(counts, 0) - counts
        k_sorted = k[order]
        pos = torch.arange(b, device=x.device) - starts[k_sorted]  # row's slot within its group
        width = int(counts.max()) if b else 0
        slots = order.new_zeros(len(self.elites), width)  # padding slots reuse row 0 (results dropped)
        slots[k_sorted, pos] = order
        mean_g, logvar_g = self(x[slots], members=self.elites)  # (n_elites, width, out)
        m = torch.empty(b, self.out_dim, dtype=x.dtype, device=x.device)
        lv = torch.empty_like(m)
        m[order] = mean_g[k_sorted, pos]
        lv[order] = logvar_g[k_sorted, pos]
        return m + (0.5 * lv).exp() * torch.randn_like(m)

    @torch.no_grad()
    def predict_mean(self, x: torch.Tensor, chunk: int = 65536) -> torch.Tensor:
        """Mean prediction averaged over the elites (only they run), in chunks (for labeling large
        datasets): (B, out)."""
        outs = [self(x[i:i + chunk], members=self.elites)[0].mean(0) for i in range(0, x.shape[0], chunk)]
        return torch.cat(outs) if outs else x.new_zeros(0, self.out_dim)

    def decay_loss(self) -> torch.Tensor:
        """Σ_layers wd·½‖W‖²: the per-layer weight decay as a loss value (training applies its gradient
        in `optimizer()` instead)."""
        return sum(wd * 0.5 * layer.weight.pow(2).sum()
                   for wd, layer in zip(self.cfg.weight_decay, self.net.layers))

    def loss(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """Gaussian NLL (without constants), per member averaged, summed over members, plus the logvar
        bounds term. The weight decay is not in it: `optimizer()` applies it."""
        mean, logvar = self(x)
        inv_var = (-logvar).exp()
        nll = ((mean - y).pow(2) * inv_var + logvar).mean(dim=(1, 2)).sum()
        return nll + self.cfg.logvar_loss_coef * (self.max_logvar.sum() - self.min_logvar.sum())

    def optimizer(self) -> torch.optim.Adam:
        """Adam for `loss`, with each layer's weight decay as that weight's L2 `weight_decay`: Adam adds
        wd·W to the gradient, which is the gradient of `decay_loss`, so the update is the same as for
        `loss + decay_loss` (float rounding aside), without its per-step autograd ops (~1.8 ms of a
        31 ms step on 2 threads, measured)."""
        weights = [layer.weight for layer in self.net.layers]
        rest = [p for p in self.parameters() if all(p is not w for w in weights)]
        groups = [{"params": [w], "weight_decay": wd} for w, wd in zip(weights, self.cfg.weight_decay)]
        return make_adam(groups + [{"params": rest, "weight_decay": 0.0}], self.cfg.lr)

    @torch.no_grad()
    def member_mse(self, x: torch.Tensor, y: torch.Tensor, chunk: int = 65536) -> torch.Tensor:
        """Holdout MSE of each member's mean: (E,)."""
        total = torch.zeros(self.cfg.ensemble_size, device=x.device)
        for i in range(0, x.shape[0], chunk):
            mean, _ = self(x[i:i + chunk])
            total += (mean - y[i:i + chunk]).pow(2).mean(-1).sum(-1)
        return total / max(1, x.shape[0])

    # --- persistence -------------------------------------------------------------------------------
    def save(self, path: str | Path) -> None:
        atomic_save({"state_dict": self.state_dict(), "config": json.dumps(self.cfg.to_dict()),
                     "in_dim": self.in_dim, "out_dim": self.out_dim}, path)

    @classmethod
    def load(cls, path: str | Path, device: str | torch.device = "cpu") -> "ProbabilisticEnsemble":
        blob = safe_load(path, map_location=device)
        model = cls(int(blob["in_dim"]), int(blob["out_dim"]), EnsembleConfig.from_dict(json.loads(blob["config"])))
        model.load_state_dict(blob["state_dict"])
        return model.to(device)


class _Source:
    """One data source (L or U) split into train and holdout."""

    def __init__(self, x: torch.Tensor, y: torch.Tensor, cfg: EnsembleConfig, gen: torch.Generator):
        n = x.shape[0]
        n_hold = min(int(cfg.holdout_fraction * n), cfg.max_holdout)
        if n - n_hold < 1:
            raise ValueError(f"need at least 2 transitions to train an ensemble, got {n}")
        perm = torch.randperm(n, generator=gen).to(x.device)
        self.x_hold, self.y_hold = x[perm[:n_hold]], y[perm[:n_hold]]
        self.x, self.y = x[perm[n_hold:]], y[perm[n_hold:]]


def train_ensemble(
    model: ProbabilisticEnsemble,
    x: torch.Tensor,
    y: torch.Tensor,
    source: Optional[torch.Tensor] = None,
    seed: int = 0,
    checkpoint: Optional[str | Path] = None,
    checkpoint_every: int = 5,
    name: str = "dynamics",
) -> Iterator[dict[str, float]]:
    """Train in place; yields per-epoch metrics `{name}/holdout_mse`, `{name}/train_loss`, `epoch`.

    `source` (bool, True = labeled) marks L and U rows; with `cfg.labeled_fraction` set and both present,
    each minibatch draws that share from L. Ends with every member at its best holdout snapshot and
    the elites set. With `checkpoint`, state is saved every `checkpoint_every` epochs and a rerun resumes.
    """
    cfg = model.cfg
    device = x.device
    keep_freed_memory(device)
    gen = torch.Generator().manual_seed(seed)  # split only; sampling uses the global stream (checkpointed)
    if source is None:
        source = torch.ones(x.shape[0], dtype=torch.bool, device=device)
    sources = [_Source(x[m], y[m], cfg, gen) for m in (source, ~source) if int(m.sum()) > 0]
    if cfg.labeled_fraction is not None and len(sources) == 2:
        weights = [cfg.labeled_fraction, 1.0 - cfg.labeled_fraction]
    else:  # proportional: equivalent to one pooled source
        total = sum(s.x.shape[0] for s in sources)
        weights = [s.x.shape[0] / total for s in sources]
    model.set_normalizer(torch.cat([s.x for s in sources]))
    E, B = cfg.ensemble_size, cfg.batch_size
    epoch_size = cfg.epoch_size or sum(s.x.shape[0] for s in sources)
    steps = math.ceil(epoch_size / B)
    counts = _split_counts(B, weights)
    opt = model.optimizer()

    def holdout() -> torch.Tensor:
        per = [model.member_mse(s.x_hold, s.y_hold) if s.x_hold.shape[0] else None for s in sources]
        parts = [(w, p) for w, p in zip(weights, per) if p is not None]
        if not parts:  # tiny data: fall back to training error
            parts = [(w, model.member_mse(s.x, s.y)) for w, s in zip(weights, sources)]
        wsum = sum(w for w, _ in parts)
        return sum(w * p for w, p in parts) / wsum

    torch.manual_seed(seed)
    best = holdout()
    best_state = {k: v.clone() for k, v in model.state_dict().items()}
    epoch, since = 0, 0
    if checkpoint and Path(checkpoint).exists():
        st = safe_load(checkpoint, map_location=device)
        model.load_state_dict(st["model"])
        try:
            opt.load_state_dict(st["opt"])
        except ValueError:  # saved before the decay moved into the optimizer's param groups
            warnings.warn(f"{name}: the checkpoint's optimizer state has an older layout; the model and "
                          f"its epoch resume, Adam's moments restart", stacklevel=2)
        best, best_state = st["best"], st["best_state"]
        epoch, since = int(st["epoch"]), int(st["since"])
        set_rng_state(st["rng"])
    while epoch < cfg.max_epochs and since < cfg.patience:
        model.train()
        loss_sum = torch.zeros((), device=device)
        for _ in range(steps):
            xb, yb = [], []
            for s, c in zip(sources, counts):
                if c:
                    idx = torch.randint(s.x.shape[0], (E, c), device=device)  # bootstrap per member
                    xb.append(s.x[idx])
                    yb.append(s.y[idx])
            loss = model.loss(torch.cat(xb, 1), torch.cat(yb, 1))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            loss_sum += loss.detach()
        epoch += 1
        with torch.no_grad():  # the decay's value at the epoch's end (its gradient is in the optimizer)
            train_loss = float(loss_sum) / steps + float(model.decay_loss())
        cur = holdout()
        improved = (best - cur) / best.clamp_min(1e-12) > cfg.improvement
        if bool(improved.any()):
            since = 0
            for k, v in model.state_dict().items():
                if v.dim() > 0 and v.shape[0] == E and k.startswith("net."):
                    best_state[k][improved] = v[improved]
            best = torch.where(improved, cur, best)
        else:
            since += 1
        metrics = {"epoch": epoch, f"{name}/holdout_mse": float(cur.min()),
                   f"{name}/holdout_mse_mean": float(cur.mean()), f"{name}/train_loss": train_loss}
        check_finite(name, epoch, {k: v for k, v in metrics.items() if k != "epoch"})
        if checkpoint and epoch % checkpoint_every == 0:
            atomic_save({"model": model.state_dict(), "opt": opt.state_dict(), "best": best,
                         "best_state": best_state, "epoch": epoch, "since": since, "rng": rng_state()}, checkpoint)
        yield metrics
    # Each member back to its best snapshot; the logvar bounds are shared and keep their final value.
    final = model.state_dict()
    for k, v in best_state.items():
        if k.startswith("net."):
            final[k] = v
    model.load_state_dict(final)
    model.elites.copy_(torch.argsort(best)[: cfg.elites])
    model.holdout_mse.copy_(best)
    model.eval()


def _split_counts(batch: int, weights: list[float]) -> list[int]:
    counts = [int(round(batch * w)) for w in weights]
    counts[-1] = batch - sum(counts[:-1])
    return counts
