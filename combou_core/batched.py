"""K COMBO runs that differ only by seed, trained as one set of stacked tensors.

Each run is a solo `ComboTrainer`: its data, model buffer, dynamics and reward models, checkpoint,
history and epoch closing (evaluation, divergence guard, checkpoint) stay its own. The gradient step
of all K runs runs once, on stacked parameters:
  * the K actors as one `EnsembleMLP` of K members (run i is member i);
  * the K·E critics and their targets as one `CriticEnsemble` of K·E members (run i's are members
    E·i … E·i + E − 1; its TD target and actor loss take the minimum over those only);
  * log α as a (K,) vector;
  * one Adam per part over the stacked parameters: Adam is elementwise, so that is K independent
    Adams as long as nothing couples the runs (there is no global gradient-norm clipping; every loss
    is a sum of per-run losses, so run i's gradient is its solo loss's).
Run i draws from its own `torch.Generator` exactly the draws its solo run makes from the global
generator, in the same order (batch indices per source, the TD target's, the conservative term's and
the actor loss's noise; rollouts run the solo code on the run's stream). Each run therefore follows
its solo run to fp32 rounding (the GEMMs' shapes differ, so not bit for bit), and its checkpoint is a
solo checkpoint written by its own trainer: a run of a batch resumes alone, solo runs resume together.

The stacked tensors are the master copy while training; a run's trainer is brought up to date
(parameters, Adam state) before its rollouts (actor only) and at each epoch's end. A run that diverges
(`DivergenceError` at its epoch's end) leaves the batch; the others go on. Model rollouts run run by
run (each with its own models and buffer, every `rollout.every` steps, so their cost per step is
small). Not batched: variants with a CDS filter and CUDA graphs (the trainer refuses them).
On CUDA each run's generator lives on the device; the equality with solo runs is tested on CPU only
(no GPU was available when this was written, 2026-12-24).
"""

from __future__ import annotations

import contextlib
import time
import warnings
from typing import Callable, Iterator, Optional, Sequence

import torch
from torch import nn

from .checkpoint import DivergenceError, rng_state, set_rng_state
from .combo import ComboTrainer
from .errors import CombouError
from .nets import LOG_STD_MAX, LOG_STD_MIN, CriticEnsemble, EnsembleMLP, make_adam, soft_update
from .sac import Batch

# How a stacked tensor holds run i's solo tensor: (join the K solo tensors, take run i's back).
_Layout = tuple[Callable[[list[torch.Tensor]], torch.Tensor], Callable[[torch.Tensor, int], torch.Tensor]]


def _layouts(E: int) -> dict[str, _Layout]:
    return {
        # nn.Linear's (out, in) weight is member i's (in, out) weight, transposed.
        "linear_w": (lambda ts: torch.stack([t.t() for t in ts]), lambda s, i: s[i].t()),
        "linear_b": (lambda ts: torch.stack(ts).unsqueeze(1), lambda s, i: s[i, 0]),  # (out,) <-> (K, 1, out)
        "members": (lambda ts: torch.cat(ts), lambda s, i: s[E * i:E * (i + 1)]),  # E members per run
        "scalar": (lambda ts: torch.stack(ts), lambda s, i: s[i]),
    }


class BatchedCombo:
    """K seed runs of one COMBO configuration trained together (see the module docstring).

    `builders`: one callable per run that builds its solo `ComboTrainer` (with its seed, checkpoint,
    data); a trainer seeds torch's global generator in its __init__ (or restores its checkpoint's
    RNG state), so the global generator's state right after each builder is that run's stream. The
    caller's global generator state is restored afterwards. Runs resumed from checkpoints must be at
    the same step."""

    def __init__(self, builders: Sequence[Callable[[], ComboTrainer]]):
        if not builders:
            raise CombouError("BatchedCombo: needs at least one run")
        outer = rng_state()
        self.runs: list[ComboTrainer] = []
        self.gens: list[torch.Generator] = []
        self._cpu_rng: list[torch.Tensor] = []  # each run's CPU stream when the device is not the CPU
        try:
            for build in builders:
                tr = build()
                self.runs.append(tr)
                g = torch.Generator(tr.device)
                g.set_state(torch.get_rng_state() if tr.device.type == "cpu" else torch.cuda.get_rng_state(tr.device))
                self.gens.append(g)
                self._cpu_rng.append(torch.get_rng_state())
        finally:
            set_rng_state(outer)
        first = self.runs[0]
        self.cfg, self.variant, self.device = first.cfg, first.variant, first.device
        for i, tr in enumerate(self.runs):
            why = None
            if tr.cfg != first.cfg:
                why = "its ComboConfig differs from run 0's"
            elif tr.variant != first.variant:
                why = f"its variant {tr.variant.name} is not run 0's {first.variant.name}"
            elif tr.device != first.device:
                why = f"its device {tr.device} is not run 0's {first.device}"
            elif (tr.step, tr.epoch) != (first.step, first.epoch):
                why = f"it is at epoch {tr.epoch} (step {tr.step}), run 0 at epoch {first.epoch} (step {first.step})"
            elif tr.u_filter is not None:
                why = "its variant filters U (CDS), which the batched step does not implement"
            elif tr._graph is not None:
                why = "ComboConfig.cuda_graphs is on, which the batched step does not implement"
            elif (tr.counts, tr.push_down) != (first.counts, first.push_down) or not (
                    torch.equal(tr.low, first.low) and torch.equal(tr.high, first.high)):
                why = "its batch layout or action box differs from run 0's"
            if why:
                raise CombouError(f"BatchedCombo: run {i} (seed {tr.seed}) cannot share the batch: {why}")
        self.step, self.epoch = first.step, first.epoch
        self.failed: dict[int, DivergenceError] = {}
        self._adopt(list(range(len(self.runs))))

    # --- stacking --------------------------------------------------------------------------------
    def _adopt(self, active: list[int]) -> None:
        """Stack the parameters and Adam states of runs `active` (their trainers are up to date)."""
        self.active = active
        agents = [self.runs[i].agent for i in active]
        a0, K = agents[0], len(active)
        s = a0.cfg
        self.E = s.num_critics
        lay = _layouts(self.E)
        outer = rng_state()  # the modules' initial draws are overwritten: leave no trace in the caller's stream
        self.actor = EnsembleMLP(K, a0.obs_dim, 2 * a0.act_dim, s.actor_hidden, "relu").to(self.device)
        self.critic = CriticEnsemble(a0.obs_dim, a0.act_dim, s.critic_hidden, K * self.E).to(self.device)
        self.critic_target = CriticEnsemble(a0.obs_dim, a0.act_dim, s.critic_hidden, K * self.E).to(self.device)
        self.critic_target.requires_grad_(False)
        self.log_alpha = nn.Parameter(torch.zeros(K, device=self.device))
        set_rng_state(outer)
        # (stacked parameter, its layout, each run's parameter) for every part; the actor's and the
        # critics' parameters are in the solo modules' parameters() order (weight, bias per layer).
        linears = [[m for m in a.actor.trunk if isinstance(m, nn.Linear)] for a in agents]
        actor_pairs = []
        for j, layer in enumerate(self.actor.layers):
            actor_pairs.append((layer.weight, "linear_w", [ls[j].weight for ls in linears]))
            actor_pairs.append((layer.bias, "linear_b", [ls[j].bias for ls in linears]))
        critic_pairs = [(p, "members", [list(a.critic.parameters())[k] for a in agents])
                        for k, p in enumerate(self.critic.parameters())]
        target_pairs = [(p, "members", [list(a.critic_target.parameters())[k] for a in agents])
                        for k, p in enumerate(self.critic_target.parameters())]
        alpha_pairs = [(self.log_alpha, "scalar", [a.log_alpha for a in agents])]
        self._pairs = actor_pairs + critic_pairs + target_pairs + alpha_pairs
        with torch.no_grad():
            for p, kind, solo in self._pairs:
                p.copy_(lay[kind][0]([t.detach() for t in solo]))
        self.actor_opt = make_adam(self.actor.parameters(), s.actor_lr)
        self.critic_opt = make_adam(self.critic.parameters(), s.critic_lr)
        self.alpha_opt = make_adam([self.log_alpha], s.alpha_lr)
        # (stacked optimizer, each run's optimizer, that part's pairs)
        self._opts = [(self.actor_opt, [a.actor_opt for a in agents], actor_pairs),
                      (self.critic_opt, [a.critic_opt for a in agents], critic_pairs),
                      (self.alpha_opt, [a.alpha_opt for a in agents], alpha_pairs)]
        for opt, solos, pairs in self._opts:
            opt.param_groups[0]["lr"] = solos[0].param_groups[0]["lr"]  # the cosine's current value
            for p, kind, ps in pairs:
                states = [so.state.get(q) for so, q in zip(solos, ps)]
                if any(st is None for st in states):
                    continue  # no step taken yet
                # Adam's `step` is one count for the whole tensor; its moments are elementwise.
                opt.state[p] = {k: v.clone() if k == "step" else lay[kind][0]([st[k] for st in states])
                                for k, v in states[0].items()}
        self._lay = lay

    def _write_back(self, actor_only: bool = False) -> None:
        """Copy the stacked parameters (and, unless `actor_only`, the Adam states) into each active
        run's trainer."""
        lay = self._lay
        with torch.no_grad():
            for p, kind, solo in (self._pairs[:2 * len(self.actor.layers)] if actor_only else self._pairs):
                for r, q in enumerate(solo):
                    q.copy_(lay[kind][1](p, r))
        if actor_only:
            return
        for opt, solos, pairs in self._opts:
            for p, kind, ps in pairs:
                st = opt.state.get(p)
                if not st:
                    continue
                for r, (so, q) in enumerate(zip(solos, ps)):
                    so.state[q] = {k: v.clone() if k == "step" else
                                   lay[kind][1](v, r).clone(memory_format=torch.contiguous_format)
                                   for k, v in st.items()}

    @contextlib.contextmanager
    def _stream(self, r: int) -> Iterator[None]:
        """Torch's global generators hold active run r's stream inside (for the solo code: rollouts, the
        checkpoint's RNG state)."""
        i = self.active[r]
        outer = rng_state()
        if self.device.type == "cpu":
            torch.set_rng_state(self.gens[i].get_state())
        else:
            torch.set_rng_state(self._cpu_rng[i])
            torch.cuda.set_rng_state(self.gens[i].get_state(), self.device)
        try:
            yield
        finally:
            if self.device.type == "cpu":
                self.gens[i].set_state(torch.get_rng_state())
            else:
                self._cpu_rng[i] = torch.get_rng_state()
                self.gens[i].set_state(torch.cuda.get_rng_state(self.device))
            set_rng_state(outer)

    # --- the step --------------------------------------------------------------------------------
    def _dist(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = self.actor(obs).chunk(2, dim=-1)
        return mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def _sample(self, mean: torch.Tensor, log_std: torch.Tensor, noise: torch.Tensor):
        # TanhGaussianActor.sample with the noise given (drawn from each run's generator).
        actor = self.runs[self.active[0]].agent.actor
        u = mean + log_std.exp() * noise
        return torch.tanh(u) * actor.action_scale + actor.action_bias, actor._log_density(u, log_std, noise)

    def _q(self, critic: CriticEnsemble, obs: torch.Tensor, act: torch.Tensor, frozen: bool = False) -> torch.Tensor:
        """(K, N, ·) states and actions -> (K, E, N): each run's rows through its own E critics."""
        x = torch.cat([obs, act], -1)
        K, N, D = x.shape
        x = x.unsqueeze(1).expand(K, self.E, N, D).reshape(K * self.E, N, D)
        return critic.net(x, frozen=frozen).view(K, self.E, N)

    def _draws(self):
        """Each active run's draws for one step, in its solo step's order, stacked over the runs."""
        first = self.runs[self.active[0]]
        B, A = self.cfg.sac.batch_size, first.agent.act_dim
        R = self.cfg.num_repeat
        n = sum(first.counts[s] for s in first.push_down)
        kw = {"device": self.device}
        batches, noise = [], []
        slices: dict[str, slice] = {}
        for i in self.active:
            g = self.gens[i]
            batch, slices = self.runs[i].sample_batch(g)
            batches.append(batch)
            noise.append((torch.randn(B, A, generator=g, **kw),          # the TD target's a' ~ π(·|s')
                          torch.randn(2 * n * R, A, generator=g, **kw),  # the conservative term's π draws
                          torch.rand(n * R, A, generator=g, **kw),       # ... and its uniform actions
                          torch.randn(B, A, generator=g, **kw)))         # the actor loss's a ~ π(·|s)
        return (Batch(*(torch.stack(x) for x in zip(*batches))), slices,
                [torch.stack(x) for x in zip(*noise)])

    def train_step(self) -> dict[str, torch.Tensor]:
        """One gradient step of every active run: SAC.update with ComboTrainer.conservative_term, a run
        axis in front. Returns (K,) metric tensors, detached."""
        cfg, s = self.cfg, self.cfg.sac
        first = self.runs[self.active[0]]
        batch, slices, (n_td, n_cons, u_cons, n_pi) = self._draws()
        K, R = len(self.active), cfg.num_repeat
        alpha = self.log_alpha.exp().detach()  # (K,)

        with torch.no_grad():
            next_mean, next_log_std = self._dist(batch.next_obs)
        mean, log_std = self._dist(batch.obs)
        with torch.no_grad():  # the TD target
            next_act, next_logp = self._sample(next_mean, next_log_std, n_td)
            q_next = self._q(self.critic_target, batch.next_obs, next_act).min(1).values
            if not s.deterministic_backup:
                q_next = q_next - alpha.unsqueeze(1) * next_logp
            target = batch.rew + s.gamma * (1.0 - batch.done) * q_next  # (K, B)

        rows = lambda x: torch.cat([x[:, slices[src]] for src in first.push_down], 1)  # noqa: E731
        with torch.no_grad():  # the conservative term's 3R actions per push-down state
            obs_down = rows(batch.obs)
            n = obs_down.shape[1]
            c_mean = torch.cat([rows(mean), rows(next_mean)], 1).repeat_interleave(R, 1)
            c_log_std = torch.cat([rows(log_std), rows(next_log_std)], 1).repeat_interleave(R, 1)
            acts, logps = self._sample(c_mean, c_log_std, n_cons)
            rand = first.low + (first.high - first.low) * u_cons
            all_act = torch.cat([rand, acts], 1)  # [uniform | π(s) | π(s')], each n·R rows
            correction = torch.cat([first.log_uniform_density.expand(K, n * R), logps], 1)
            obs_rep = obs_down.repeat_interleave(R, 1).repeat(1, 3, 1)

        Bn = batch.obs.shape[1]
        q_all = self._q(self.critic, torch.cat([batch.obs, obs_rep], 1), torch.cat([batch.act, all_act], 1))
        q, q_rows = q_all[..., :Bn], q_all[..., Bn:]  # (K, E, B), (K, E, 3nR)
        td_err = (q - target.unsqueeze(1)).pow(2)
        td_loss = td_err.mean(-1).sum(-1)  # (K,)
        metrics: dict[str, torch.Tensor] = {}
        with torch.no_grad():
            for src, sl in slices.items():
                metrics[f"loss/td_{src}"] = td_err[..., sl].mean(-1).sum(-1)
                metrics[f"q/{src}"] = q[..., sl].mean((1, 2))
        t = cfg.temperature
        by_kind = (q_rows - correction.unsqueeze(1)).view(K, self.E, 3, n, R)
        if cfg.conservative_form == "full":
            per_state = t * torch.logsumexp(by_kind.permute(0, 1, 3, 2, 4).reshape(K, self.E, n, 3 * R) / t, dim=-1)
        else:
            per_state = (t * torch.logsumexp(by_kind / t, dim=2)).mean(-1)
        push_down = per_state.mean(-1)  # (K, E)
        push_up = torch.cat([q[..., slices[src]] for src in first.variant.push_up], -1).mean(-1)
        conservative = cfg.cql_weight * (push_down - push_up).sum(-1)
        metrics.update({"loss/conservative": conservative.detach(), "q/ood": q_rows.detach().mean((1, 2)),
                        "q/push_down": push_down.detach().mean(-1), "q/push_up": push_up.detach().mean(-1)})
        critic_loss = td_loss + conservative
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.sum().backward()
        self.critic_opt.step()

        act_pi, logp = self._sample(mean, log_std, n_pi)
        q_pi = self._q(self.critic, batch.obs, act_pi, frozen=True).min(1).values
        actor_loss = (alpha.unsqueeze(1) * logp - q_pi).mean(-1)
        self.actor_opt.zero_grad(set_to_none=True)
        actor_loss.sum().backward(inputs=list(self.actor.parameters()))
        self.actor_opt.step()

        if s.auto_alpha:
            self.log_alpha.grad = -(logp.detach() + first.agent.target_entropy).mean(-1)
            self.alpha_opt.step()
        soft_update(self.critic_target, self.critic, s.tau)
        metrics.update({
            "loss/critic": critic_loss.detach(), "loss/td": td_loss.detach(), "loss/actor": actor_loss.detach(),
            "q/data": q.detach().mean((1, 2)), "alpha": self.log_alpha.exp().detach(),
            "entropy": -logp.detach().mean(-1),
        })
        return metrics

    # --- the loop --------------------------------------------------------------------------------
    def _rollouts(self) -> list[dict[str, float]]:
        self._write_back(actor_only=True)
        out = []
        for r, i in enumerate(self.active):
            with self._stream(r):
                out.append(self.runs[i].do_rollout())
        return out

    def run(self, progress: Optional[Callable[[int, int], None]] = None) -> Iterator[dict[int, dict[str, float]]]:
        """Train to `cfg.epochs`, yielding per epoch {run index: that run's metrics} for the runs that
        closed the epoch (a run that diverged is in `failed` from then on). `time/epoch_s` is the
        batched epoch's time."""
        cfg = self.cfg
        while self.active and self.epoch < cfg.epochs:
            t0 = time.time()
            acc: dict[str, torch.Tensor] = {}
            side: list[dict[str, float]] = [{} for _ in self.active]
            for _ in range(cfg.steps_per_epoch):
                if self.runs[self.active[0]].uses_model and self.step % cfg.rollout.every == 0:
                    side = self._rollouts()
                for k, v in self.train_step().items():
                    acc[k] = acc[k] + v if k in acc else v
                self.step += 1
            self.epoch += 1
            out = self._close_epoch(acc, side, t0)
            if progress:
                progress(self.epoch, cfg.epochs)
            yield out

    def _close_epoch(self, acc: dict[str, torch.Tensor], side: list[dict[str, float]], t0: float):
        self._write_back()
        out: dict[int, dict[str, float]] = {}
        kept = []
        for r, i in enumerate(self.active):
            tr = self.runs[i]
            tr.step = self.step
            try:
                # The cosine steps the run's own optimizer, which the batch never steps.
                with self._stream(r), warnings.catch_warnings():
                    warnings.filterwarnings("ignore", message="Detected call of `lr_scheduler.step")
                    out[i] = tr._close_epoch({k: v[r] for k, v in acc.items()}, side[r], t0)
                kept.append(i)
            except DivergenceError as e:
                self.failed[i] = e
        # The runs' cosines are one schedule: the stacked actor's rate is theirs.
        if kept and kept == self.active:
            self.actor_opt.param_groups[0]["lr"] = self.runs[kept[0]].agent.actor_opt.param_groups[0]["lr"]
        elif kept:
            self._adopt(kept)
        else:
            self.active = []
        return out
