"""COMBO: SAC whose critic is pushed down at model-generated (s, a) and up at real (s, a).

Conservative term, per critic (OfflineRL-Kit's form, with its reshape bug fixed):
    cql_weight · ( T·logsumexp_{3R values}(Q(s, a_k)/T − log-density correction) over push-down states
                   − mean Q(s, a) over push-up pairs )
(`ComboConfig.conservative_form = "triplets"` keeps the bug: the logsumexp over each repeat's 3 values.)
with, per push-down state s (next state s'), R uniform actions (− log uniform density), R actions from
π(·|s) (− log π) and R actions from π(·|s') evaluated at Q(s, ·) (− log π). All 3R samples of all
critics go through the critic ensemble in one forward pass, together with the TD batch; the sampled
actions are detached (the conservative term trains the critics only).

Which data feeds the TD batch, the push-down and push-up sets, and the rollout starts is the variant's
routing (`variants.py`): the trainer only reads the table. `ComboConfig.push_down_states` = "batch"
(the default, OfflineRL-Kit's `rho_s = "mix"`) widens the push-down set to every state of the batch.
A variant with no model share in its batch is model-free CQL (no dynamics or reward model, no
rollouts, no model buffer); one with `u_filter = "cds"` passes each batch's U rows through
Conservative Data Sharing first (`cds.py`), whose weights make the batch means weighted means.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

import torch

from .allocator import keep_freed_memory
from .buffers import TransitionBuffer
from .checkpoint import DivergenceError, check_finite
from .cds import UnlabeledFilter
from .config import CDSConfig, ComboConfig, ConfigError
from .errors import CombouError
from .dynamics import ProbabilisticEnsemble
from .envs import TerminationFn
from .epochs import EpochLoop
from .rollout import rollout
from .sac import SAC, Batch, ExtraCriticTerm, PolicyOnBatch, batch_mean
from .variants import VariantSpec


@dataclass
class ComboData:
    """Everything COMBO trains from. `unlabeled` carries the rewards the variant assigns to U. The
    dynamics and reward models may be None for a variant with no model share (model-free CQL)."""

    labeled: TransitionBuffer
    unlabeled: Optional[TransitionBuffer]
    dynamics: Optional[ProbabilisticEnsemble]
    reward_model: Optional[ProbabilisticEnsemble]
    terminated: TerminationFn
    action_low: tuple[float, ...]
    action_high: tuple[float, ...]


def batch_counts(fractions: dict[str, float], batch_size: int) -> dict[str, int]:
    """Integer rows per source that sum to `batch_size` (largest remainder)."""
    raw = {k: v * batch_size for k, v in fractions.items()}
    counts = {k: int(math.floor(v)) for k, v in raw.items()}
    for k in sorted(raw, key=lambda k: raw[k] - counts[k], reverse=True)[: batch_size - sum(counts.values())]:
        counts[k] += 1
    return counts


class ComboTrainer(EpochLoop):
    stage = "combo"

    def __init__(self, data: ComboData, cfg: ComboConfig, variant: VariantSpec, env_id: Optional[str],
                 seed: int = 0, device: str | torch.device = "cpu", checkpoint: Optional[str | Path] = None,
                 eval_refs: Optional[tuple[float, float]] = None,
                 reference_metrics: Optional[dict[str, float]] = None, cds: Optional[CDSConfig] = None):
        """`reference_metrics`: constants logged with every epoch (e.g. `ref/data_return`, the data's
        Monte-Carlo discounted return, to read `q/push_up` against). `cds`: the filter's settings for a
        variant with `u_filter = "cds"` (default `CDSConfig()`); refused for any other variant."""
        self.data, self.cfg, self.variant, self.env_id, self.seed = data, cfg, variant, env_id, seed
        self.eval_refs = eval_refs
        self.reference_metrics = dict(reference_metrics or {})
        self.device = torch.device(device)
        keep_freed_memory(self.device)
        self.checkpoint = Path(checkpoint) if checkpoint else None
        L = data.labeled
        if "U" in variant.batch_fractions or "U" in variant.rollout_starts:
            if data.unlabeled is None:
                raise CombouError(f"variant {variant.name} needs unlabeled data (U), but none was given")
        if variant.learner != "combo":
            raise CombouError(f"variant {variant.name} is learned by {variant.learner}, not COMBO (bc.BCTrainer)")
        self.uses_model = variant.uses_model
        if self.uses_model and (data.dynamics is None or data.reward_model is None):
            raise CombouError(f"variant {variant.name} rolls out a model, but no dynamics or reward model was given")
        if cds is not None and variant.u_filter != "cds":
            raise ConfigError(f"variant {variant.name}: a CDS config was given, but the variant's u_filter is "
                              f"{variant.u_filter!r}")
        self.u_filter = UnlabeledFilter(cds or CDSConfig()) if variant.u_filter == "cds" else None
        torch.manual_seed(seed)
        self.agent = SAC(L.obs_dim, L.act_dim, data.action_low, data.action_high, cfg.sac, self.device)
        self.counts = batch_counts(variant.batch_fractions, cfg.sac.batch_size)
        # Rows drawn per source: the batch's counts, U oversampled when the filter keeps the top rows.
        self.draws = self.u_filter.draws(self.counts) if self.u_filter else self.counts
        # The batch's sources whose states are pushed down (ComboConfig.push_down_states).
        self.push_down = tuple(self.counts) if cfg.push_down_states == "batch" else variant.push_down
        r = cfg.rollout
        self.model_buffer: Optional[TransitionBuffer] = None
        if self.uses_model:
            self.model_buffer = TransitionBuffer(r.start_states * r.horizon * r.retain, L.obs_dim, L.act_dim, self.device)
            starts = [data.labeled if s == "L" else data.unlabeled for s in variant.rollout_starts]
            self.start_obs = torch.cat([b.obs[: b.size] for b in starts])  # type: ignore[union-attr]
        # Over the schedule's horizon, not the run's epochs: a shorter run is a prefix of the longer one.
        self.sched = (torch.optim.lr_scheduler.CosineAnnealingLR(self.agent.actor_opt, cfg.horizon)
                      if cfg.actor_lr_cosine else None)
        self.low = torch.tensor(data.action_low, device=self.device)
        self.high = torch.tensor(data.action_high, device=self.device)
        # Log-density of the uniform proposal over the action box.
        self.log_uniform_density = -torch.log(self.high - self.low).sum()
        self._start_loop()
        self._graph: Optional[_StepGraph] = None
        if cfg.cuda_graphs:
            if self.device.type != "cuda":
                raise ConfigError(f"ComboConfig.cuda_graphs: needs a CUDA device, got {self.device}")
            self._graph = _StepGraph(self._eager_step, self._graph_key, self.agent)

    # --- the batch and the conservative term ------------------------------------------------------
    def sample_batch(self, generator: Optional[torch.Generator] = None) -> tuple[Batch, dict[str, slice]]:
        """A critic minibatch assembled source by source, and each source's row slice in it (before the
        CDS filter, U's slice holds `draws["U"]` rows). `generator`: where the index draws come from
        (default: torch's global generator)."""
        parts, slices, start = [], {}, 0
        buffers = {"L": self.data.labeled, "U": self.data.unlabeled, "model": self.model_buffer}
        for src, n in self.draws.items():
            parts.append(buffers[src].sample(n, generator))  # type: ignore[union-attr]
            slices[src] = slice(start, start + n)
            start += n
        return Batch(*(torch.cat(p) for p in zip(*parts))), slices

    def conservative_term(self, batch: Batch, slices: dict[str, slice], pi: Optional[PolicyOnBatch] = None,
                          weights: Optional[torch.Tensor] = None) -> ExtraCriticTerm:
        """The conservative term: its 3R sampled actions per push-down state (detached), to go through
        the critics with the batch, and its loss on their Q values. `pi`: the step's actor outputs at
        the batch's states (`SAC.update` passes them); without it the actor runs here. `weights` (B,):
        the rows' CDS weights; the push-down and push-up means are then weighted means."""
        cfg, v = self.cfg, self.variant
        R = cfg.num_repeat
        rows = lambda x: torch.cat([x[slices[s]] for s in self.push_down])  # noqa: E731
        obs = rows(batch.obs)
        n = obs.shape[0]
        with torch.no_grad():
            if pi is None:
                pi = PolicyOnBatch(self.agent.actor.dist(batch.obs), self.agent.actor.dist(batch.next_obs))
            # π(·|s) and π(·|s'), R draws for each push-down state, from the batch's trunk outputs.
            mean = torch.cat([rows(pi.obs[0]), rows(pi.next_obs[0])])
            log_std = torch.cat([rows(pi.obs[1]), rows(pi.next_obs[1])])
            acts, logps = self.agent.actor.sample(mean, log_std, repeat=R)
            obs_rep = obs.repeat_interleave(R, 0)
            rand = self.low + (self.high - self.low) * torch.rand(n * R, self.low.shape[0], device=self.device)
            all_act = torch.cat([rand, acts])  # [uniform | π(s) | π(s')], each n·R rows
            correction = torch.cat([self.log_uniform_density.expand(n * R), logps])

        down_w = up_w = None
        if weights is not None:
            down_w, up_w = rows(weights), torch.cat([weights[slices[s]] for s in v.push_up])

        def loss(q: torch.Tensor, q_all: torch.Tensor):
            E = q_all.shape[0]  # q_all: (E, 3·n·R)
            t = cfg.temperature
            by_kind = (q_all - correction).view(E, 3, n, R)  # [uniform | π(s) | π(s')] × state × repeat
            if cfg.conservative_form == "full":  # the logsumexp runs over a state's 3R values
                values = by_kind.permute(0, 2, 1, 3).reshape(E, n, 3 * R)
                per_state = t * torch.logsumexp(values / t, dim=-1)
            else:  # "triplets": over the 3 kinds of each repeat index, then the mean over the R repeats
                per_state = (t * torch.logsumexp(by_kind / t, dim=1)).mean(-1)
            assert per_state.shape == (E, n), per_state.shape
            push_down = batch_mean(per_state, down_w)  # (E,)
            push_up = batch_mean(torch.cat([q[:, slices[s]] for s in v.push_up], dim=1), up_w)  # (E,)
            total = cfg.cql_weight * (push_down - push_up).sum()
            return total, {"loss/conservative": total.detach(), "q/ood": q_all.detach().mean(),
                           "q/push_down": push_down.detach().mean(), "q/push_up": push_up.detach().mean()}

        return ExtraCriticTerm(obs_rep.repeat(3, 1), all_act, loss)

    def conservative_loss(self, batch: Batch, slices: dict[str, slice], q: torch.Tensor,
                          weights: Optional[torch.Tensor] = None):
        """The conservative term alone, given the batch's Q(s, a): (loss, metrics). Training runs the
        term's rows in the batch's critic pass instead (`conservative_term`)."""
        term = self.conservative_term(batch, slices, weights=weights)
        return term.loss(q, self.agent.critic(term.obs, term.act))

    def train_step(self) -> dict[str, torch.Tensor]:
        if self._graph is not None:
            return self._graph.step()
        return self._eager_step()

    def _eager_step(self) -> dict[str, torch.Tensor]:
        batch, slices = self.sample_batch()
        if self.u_filter is None:
            return self.agent.update(batch, lambda pi: self.conservative_term(batch, slices, pi), sources=slices)
        batch, slices, weights, info = self.u_filter(self.agent.critic, batch, slices, self.counts["U"])
        out = self.agent.update(batch, lambda pi: self.conservative_term(batch, slices, pi, weights), weights,
                                sources=slices)
        return {**out, **info}

    def _graph_key(self) -> tuple[int, ...]:
        # The buffer sizes are the bounds of the index draws, baked into a captured graph.
        bufs = {"L": self.data.labeled, "U": self.data.unlabeled, "model": self.model_buffer}
        return tuple(bufs[s].size for s in self.counts)  # type: ignore[union-attr]

    def do_rollout(self) -> dict[str, float]:
        assert self.model_buffer is not None and self.data.dynamics is not None and self.data.reward_model is not None
        r = self.cfg.rollout
        idx = torch.randint(self.start_obs.shape[0], (r.start_states,), device=self.device)
        out, stats = rollout(self.start_obs[idx], self.agent.actor, self.data.dynamics, self.data.reward_model,
                             self.data.terminated, r.horizon, r.reward)
        self.model_buffer.add(*out)
        return stats

    # --- the epoch loop's hooks (epochs.EpochLoop.run) ----------------------------------------------
    @property
    def policy(self) -> torch.nn.Module:
        return self.agent.actor

    def _before_step(self) -> Optional[dict[str, float]]:
        # A rollout every `rollout.every` steps; its stats are reported with the epoch.
        if self.uses_model and self.step % self.cfg.rollout.every == 0:
            return self.do_rollout()
        return None

    def _end_epoch(self, metrics: dict[str, float]) -> None:
        if self.sched:
            self.sched.step()
        self._guard(metrics)

    def _state(self) -> dict:
        return {"agent": self.agent.state_dict(), "optim": self.agent.optim_state(),
                "sched": self.sched.state_dict() if self.sched else {},
                "model_buffer": self.model_buffer.state_dict() if self.model_buffer else {}}

    def _restore(self, st: dict) -> None:
        self.agent.load_state_dict(st["agent"])
        self.agent.load_optim_state(st["optim"])
        if self.sched:
            self.sched.load_state_dict(st["sched"])
        self.buffer_refilled = False
        if self.model_buffer is not None:
            if st["model_buffer"]:
                self.model_buffer.load_state_dict(st["model_buffer"])
            else:  # left out of a portable export (pipeline/portable.py): refilled in _after_restore
                self.buffer_refilled = True

    def _after_restore(self) -> None:
        # A checkpoint without its model buffer: `retain` rollout rounds of the restored policy refill
        # it to the size it had. The buffer then holds the current policy's rollouts instead of those
        # of the last `retain` rounds, and the refill's draws move the RNG stream on: the run goes on
        # soundly, but not bit for bit as the uninterrupted run would.
        if self.buffer_refilled:
            for _ in range(self.cfg.rollout.retain):
                self.do_rollout()

    def _guard(self, metrics: dict[str, float]) -> None:
        check_finite("combo", self.epoch, metrics)
        for k in ("q/data", "q/ood"):
            if k in metrics and abs(metrics[k]) > self.cfg.max_abs_q:
                raise DivergenceError(f"combo diverged at epoch {self.epoch}: {k} = {metrics[k]:.3g} "
                                      f"exceeds max_abs_q = {self.cfg.max_abs_q:g}")
        for name, p in self.agent.named_parameters():
            if not bool(torch.isfinite(p).all()):
                raise DivergenceError(f"combo diverged at epoch {self.epoch}: parameter {name} is not finite")


class _StepGraph:
    """One training step captured as a CUDA graph (ComboConfig.cuda_graphs) and replayed.

    Every call is exactly one training step: the first `warmup` calls after a (re)capture is due run
    eagerly on a side stream (as capture requires), the next captures the step and replays it. The
    graph is recaptured when `key()` changes (the buffer sizes that bound the index draws). Optimizers
    are switched to capturable mode with tensor learning rates, so the cosine schedule's updates reach
    the replayed graph. Returned metrics are copies (the graph's outputs are overwritten by each replay).
    """

    def __init__(self, step_fn: Callable[[], dict[str, torch.Tensor]], key: Callable[[], tuple],
                 agent, warmup: int = 3):
        self.step_fn, self.key, self.warmup = step_fn, key, warmup
        self.graph: Optional[torch.cuda.CUDAGraph] = None
        self.graph_key: Optional[tuple] = None
        self.outputs: dict[str, torch.Tensor] = {}
        self.pending = 0  # eager warm-up steps run since a capture became due
        self.captures = 0
        device = next(agent.parameters()).device
        for opt in (agent.actor_opt, agent.critic_opt, agent.alpha_opt):
            for group in opt.param_groups:
                group["capturable"] = True
                if not isinstance(group["lr"], torch.Tensor):
                    group["lr"] = torch.tensor(float(group["lr"]), device=device)
            for state in opt.state.values():  # steps restored from a checkpoint may sit on the CPU
                if "step" in state and isinstance(state["step"], torch.Tensor):
                    state["step"] = state["step"].to(device)

    def step(self) -> dict[str, torch.Tensor]:
        key = self.key()
        if self.graph is not None and key == self.graph_key:
            self.graph.replay()
            return {k: v.clone() for k, v in self.outputs.items()}
        if self.pending < self.warmup:  # warm up (a real training step) on a side stream
            self.graph = None
            self.pending += 1
            side = torch.cuda.Stream()
            side.wait_stream(torch.cuda.current_stream())
            with torch.cuda.stream(side):
                out = self.step_fn()
            torch.cuda.current_stream().wait_stream(side)
            return out
        self.pending = 0
        self.graph, self.graph_key = torch.cuda.CUDAGraph(), key
        with torch.cuda.graph(self.graph):
            self.outputs = self.step_fn()
        self.captures += 1
        self.graph.replay()  # capture records without running: this replay is the step itself
        return {k: v.clone() for k, v in self.outputs.items()}

