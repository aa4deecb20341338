"""Conservative Data Sharing (CDS) over unlabeled data: which of U's rows, with reward 0, enter a
critic batch (variants with `u_filter = "cds"`: `cds_uds` model-free, `combo_cds` with the model).

CDS (Yu et al. 2021, "Conservative Data Sharing for Multi-Task Offline Reinforcement Learning")
shares a transition (s, a) of another task's data D_j with task i where the conservative critic of
task i rates it at least as high as task i's own data. Its practical rule (the paper's hard filter):

    w_CDS(s, a) = 1[ Q̂^π(s, a) ≥ P_k%{ Q̂^π(s', a') : (s', a') ~ D_i } ]

with Q̂^π the conservative (CQL) critic of task i and P_k% the k-th percentile of its values on D_i.
CDS+UDS (Yu et al. 2022, "How to Leverage Unlabeled Data in Offline RL") applies it to unlabeled
data relabeled with reward 0: D_i is L, D_j is U. Here, per gradient step, Q̂ is the minimum over the
current critic ensemble (the value the actor maximizes, without gradient), the percentile is taken
over the batch's own L rows, and a U row's weight multiplies its TD error, its push-down and push-up
terms and its actor and α losses (`CDSConfig.weights`: "hard" 0/1 as above, or a "soft" sigmoid
around the same threshold). `CDSConfig.rule = "top_fraction"` is the public UTDS code's version
(its `agent/cql_cdsz.py`, as our field notes read it): draw `oversample` × the batch's U rows from U
and keep the 1/`oversample` with the highest Q, so the batch keeps its U share.
"""

from __future__ import annotations

from typing import Callable

import torch

from .config import CDSConfig
from .sac import Batch


@torch.no_grad()
def conservative_q(critic: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], obs: torch.Tensor,
                   act: torch.Tensor) -> torch.Tensor:
    """(N,) min over the critic ensemble of Q(s, a)."""
    return critic(obs, act).min(0).values


def percentile_weights(q_u: torch.Tensor, q_l: torch.Tensor, percentile: float, weights: str = "hard",
                       soft_scale: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
    """U rows' weights under the percentile rule, and the threshold (the `percentile`-th percentile of
    `q_l`, linearly interpolated): hard 1[q_u ≥ threshold], soft σ((q_u − threshold)/(soft_scale·std q_l))."""
    threshold = torch.quantile(q_l, percentile / 100.0)
    if weights == "hard":
        return (q_u >= threshold).to(q_u.dtype), threshold
    return torch.sigmoid((q_u - threshold) / (soft_scale * q_l.std().clamp_min(1e-6))), threshold


def top_rows(q_candidates: torch.Tensor, keep: int) -> torch.Tensor:
    """Indices of the `keep` candidates with the highest Q (rule top_fraction)."""
    return torch.topk(q_candidates, keep, sorted=False).indices


class UnlabeledFilter:
    """Applies `CDSConfig` to a critic batch assembled by `ComboTrainer.sample_batch`."""

    def __init__(self, cfg: CDSConfig):
        self.cfg = cfg

    def draws(self, counts: dict[str, int]) -> dict[str, int]:
        """Rows to draw per source: the batch's counts, with U oversampled for rule top_fraction."""
        if self.cfg.rule != "top_fraction":
            return dict(counts)
        return {k: n * self.cfg.oversample if k == "U" else n for k, n in counts.items()}

    def __call__(self, critic, batch: Batch, slices: dict[str, slice], n_u: int):
        """(batch, slices, weights or None, metrics). For top_fraction the returned batch holds only the
        kept `n_u` of U's candidates (no weights); for percentile, all rows with weights (B,)."""
        u, lab = slices["U"], slices["L"]
        n_l = lab.stop - lab.start
        rows = lambda x: torch.cat([x[lab], x[u]])  # noqa: E731  (one critic pass for both)
        q = conservative_q(critic, rows(batch.obs), rows(batch.act))
        q_l, q_u = q[:n_l], q[n_l:]
        metrics = {"cds/q_labeled": q_l.mean()}
        if self.cfg.rule == "top_fraction":
            keep = top_rows(q_u, n_u)
            idx = torch.cat([torch.arange(u.start, device=q_u.device), u.start + keep,
                             torch.arange(u.stop, batch.obs.shape[0], device=q_u.device)])
            batch = Batch(*(x[idx] for x in batch))
            slices = {k: _shift(s, u, n_u) for k, s in slices.items()}
            q_kept = q_u[keep]
            metrics.update({"cds/kept_fraction": q_u.new_full((), n_u / q_u.shape[0]),  # no host copy: graph-safe
                            "cds/threshold": q_kept.min(), "cds/q_kept": q_kept.mean()})
            return batch, slices, None, metrics
        w_u, threshold = percentile_weights(q_u, q_l, self.cfg.percentile, self.cfg.weights, self.cfg.soft_scale)
        weights = torch.ones(batch.obs.shape[0], device=q_u.device)
        weights[u] = w_u
        metrics.update({"cds/kept_fraction": w_u.mean(), "cds/threshold": threshold,
                        "cds/q_kept": (w_u * q_u).sum() / w_u.sum().clamp_min(1e-8)})
        return batch, slices, weights, metrics


def _shift(s: slice, u: slice, n_u: int) -> slice:
    """A source's slice once U's slice `u` has shrunk to `n_u` rows."""
    if s == u:
        return slice(u.start, u.start + n_u)
    if s.start >= u.stop:
        d = (u.stop - u.start) - n_u
        return slice(s.start - d, s.stop - d)
    return s
