"""COMBO's conservative term and trainer: the closed form, its knobs, its effect on Q, the guards."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from combou_core.checkpoint import DivergenceError
from combou_core.combo import ComboTrainer, batch_counts
from combou_core.config import RolloutConfig
from combou_core.sac import Batch
from combou_core.variants import VARIANTS

from core_testlib import PENDULUM, tiny_combo_config, without_timings


def trainer_for(data, **changes) -> ComboTrainer:
    return ComboTrainer(data, tiny_combo_config(**changes), VARIANTS["b1"], None, seed=0)


def test_batch_counts_largest_remainder():
    assert batch_counts({"L": 0.5, "model": 0.5}, 256) == {"L": 128, "model": 128}
    assert batch_counts({"L": 0.5, "U": 0.25, "model": 0.25}, 256) == {"L": 128, "U": 64, "model": 64}
    odd = batch_counts({"L": 0.5, "U": 0.25, "model": 0.25}, 255)
    assert odd == {"L": 127, "U": 64, "model": 64}  # remainders .5, .75, .75: the two .75s get the spare rows
    thirds = batch_counts({"a": 1 / 3, "b": 1 / 3, "c": 1 / 3}, 100)
    assert sum(thirds.values()) == 100 and sorted(thirds.values()) == [33, 33, 34]


class StateCritic(nn.Module):
    """Q_e(s, a) = (e + 1)·s[0], whatever the action: makes the conservative term computable by hand."""

    ensemble = 2

    def forward(self, obs, act):
        return torch.stack([obs[:, 0] * (e + 1) for e in range(self.ensemble)])


class StateActor(nn.Module):
    """Actions 0 with log π = s[1]: the π(s) and π(s') corrections are the states' second coordinate."""

    def dist(self, obs):
        return torch.zeros(obs.shape[0], 1), obs[:, 1:2]

    def sample(self, mean, log_std, repeat=1):
        return torch.zeros(mean.shape[0] * repeat, 1), log_std[:, 0].repeat_interleave(repeat)


@pytest.mark.parametrize("temperature,push_down_states", [(1.0, "variant"), (0.5, "variant"), (1.0, "batch")])
def test_conservative_loss_matches_the_formula_state_by_state(pendulum_combo_data, temperature, push_down_states):
    """T·logsumexp over each push-down state's own 3R values (uniform − log u, π(s) − log π(s),
    π(s') − log π(s')) minus the mean Q over push-up pairs, per critic, times cql_weight. A reshape that
    mixed states (OfflineRL-Kit's bug) would break the per-state grouping checked here."""
    R, w = 3, 2.5
    tr = trainer_for(pendulum_combo_data, num_repeat=R, cql_weight=w, temperature=temperature,
                     push_down_states=push_down_states)
    tr.agent.critic, tr.agent.actor = StateCritic(), StateActor()
    n = 6
    gen = torch.Generator().manual_seed(0)
    obs, next_obs = torch.randn(n, 4, generator=gen), torch.randn(n, 4, generator=gen)
    batch = Batch(obs, torch.zeros(n, 1), torch.zeros(n), next_obs, torch.zeros(n))
    slices = {"L": slice(0, 2), "model": slice(2, 6)}
    q = torch.arange(12, dtype=torch.float32).view(2, 6)
    loss, metrics = tr.conservative_loss(batch, slices, q)

    log_u = -math.log(6.0)  # uniform density on [-3, 3]
    T = temperature
    expected = 0.0
    for e in range(2):
        per_state = []
        # b1: the model rows 2-5 only ("variant"), or every row of the batch, L's too ("batch").
        for i in range(2 if push_down_states == "variant" else 0, 6):
            qi = (e + 1) * float(obs[i, 0])
            vals = [qi - log_u] * R + [qi - float(obs[i, 1])] * R + [qi - float(next_obs[i, 1])] * R
            per_state.append(T * math.log(sum(math.exp(v / T) for v in vals)))
        push_down = sum(per_state) / len(per_state)
        push_up = float(q[e, 0:2].mean())
        expected += w * (push_down - push_up)
    assert float(loss) == pytest.approx(expected, rel=1e-5)
    assert float(metrics["loss/conservative"]) == pytest.approx(expected, rel=1e-5)


class ActionCritic(nn.Module):
    """Q_e(s, a) = (e + 1)·(s[0] + a[0]): the sampled actions matter, so each repeat's values differ."""

    ensemble = 2

    def forward(self, obs, act):
        return torch.stack([(obs[:, 0] + act[:, 0]) * (e + 1) for e in range(self.ensemble)])


class RepeatActor(StateActor):
    """Repeat r of a state draws action 0.3·r with log π = s[1] + 0.1·r."""

    def sample(self, mean, log_std, repeat=1):
        r = torch.arange(repeat, dtype=torch.float32).repeat(mean.shape[0])
        return (0.3 * r)[:, None], log_std[:, 0].repeat_interleave(repeat) + 0.1 * r


@pytest.mark.parametrize("temperature", [1.0, 0.5])
def test_triplets_form_is_offlinerl_kits_logsumexp_over_each_repeats_three_values(pendulum_combo_data, temperature):
    """conservative_form = "triplets": per push-down state s and repeat r, T·logsumexp over (uniform_r −
    log u, π(s)_r − log π, π(s')_r − log π), averaged over r and the states (OfflineRL-Kit's cat along
    dim 1 of three (B·R, 1) columns); "full" on the same samples is the logsumexp over all 3R."""
    R, w, n = 3, 2.5, 6
    gen = torch.Generator().manual_seed(0)
    obs, next_obs = torch.randn(n, 4, generator=gen), torch.randn(n, 4, generator=gen)
    batch = Batch(obs, torch.zeros(n, 1), torch.zeros(n), next_obs, torch.zeros(n))
    slices = {"L": slice(0, 2), "model": slice(2, 6)}
    q = torch.arange(12, dtype=torch.float32).view(2, 6)
    out = {}
    for form in ("triplets", "full"):
        tr = trainer_for(pendulum_combo_data, num_repeat=R, cql_weight=w, temperature=temperature,
                         conservative_form=form)
        tr.agent.critic, tr.agent.actor = ActionCritic(), RepeatActor()
        torch.manual_seed(3)  # the same uniform draws for both forms
        term = tr.conservative_term(batch, slices)
        loss, _ = term.loss(q, tr.agent.critic(term.obs, term.act))
        uniform = term.act[: n * R, 0].view(n, R)  # row i·R + r: state i, repeat r
        out[form] = (float(loss), uniform)
    log_u, T = -math.log(6.0), temperature
    lse = lambda vals: T * math.log(sum(math.exp(v / T) for v in vals))  # noqa: E731
    uniform = out["triplets"][1]
    assert torch.equal(uniform, out["full"][1])
    expected = {"triplets": 0.0, "full": 0.0}
    for e in range(2):
        trip, full = [], []
        for i in range(n):  # push_down_states = "batch": every row
            s0 = float(obs[i, 0])
            vals = [[(e + 1) * (s0 + float(uniform[i, r])) - log_u,
                     (e + 1) * (s0 + 0.3 * r) - (float(obs[i, 1]) + 0.1 * r),
                     (e + 1) * (s0 + 0.3 * r) - (float(next_obs[i, 1]) + 0.1 * r)] for r in range(R)]
            trip.append(sum(lse(v) for v in vals) / R)
            full.append(lse([x for v in vals for x in v]))
        push_up = float(q[e, 0:2].mean())
        expected["triplets"] += w * (sum(trip) / n - push_up)
        expected["full"] += w * (sum(full) / n - push_up)
    assert out["triplets"][0] == pytest.approx(expected["triplets"], rel=1e-5)
    assert out["full"][0] == pytest.approx(expected["full"], rel=1e-5)
    assert out["triplets"][0] < out["full"][0] - 1.0  # the softer push-down: log 3 against log 3R per state


def test_logsumexp_runs_over_3_num_repeat_values(pendulum_combo_data, monkeypatch):
    for R in (1, 3, 7):
        tr = trainer_for(pendulum_combo_data, num_repeat=R)
        tr.do_rollout()
        batch, slices = tr.sample_batch()
        shapes = []
        real = torch.logsumexp

        def spy(x, dim, *a, **k):
            shapes.append((tuple(x.shape), dim))
            return real(x, dim, *a, **k)

        monkeypatch.setattr(torch, "logsumexp", spy)
        tr.conservative_loss(batch, slices, tr.agent.critic(batch.obs, batch.act))
        monkeypatch.undo()
        n_down = tr.cfg.sac.batch_size  # push_down_states = "batch" (the default): every row of the batch
        assert shapes == [((2, n_down, 3 * R), -1)]


def test_temperature_and_num_repeat_change_the_conservative_loss(pendulum_combo_data):
    """Same batch, same samples, one knob changed at a time. T·logsumexp(v/T) grows with T (its
    derivative is the softmax entropy), and a logsumexp over more values is larger."""
    tr = trainer_for(pendulum_combo_data)
    tr.do_rollout()
    torch.manual_seed(1)
    batch, slices = tr.sample_batch()
    q = tr.agent.critic(batch.obs, batch.act).detach()

    def loss_with(**changes):
        tr.cfg = tiny_combo_config(**changes)
        torch.manual_seed(2)
        return float(tr.conservative_loss(batch, slices, q)[0].detach())

    by_t = [loss_with(temperature=t) for t in (0.5, 1.0, 2.0)]
    assert by_t[0] < by_t[1] < by_t[2], by_t
    by_r = [loss_with(num_repeat=r) for r in (1, 10)]
    assert by_r[1] > by_r[0] + 1.0, by_r  # ≈ cql_weight 5 · 2 critics · log(30 / 3) ≈ 23 apart
    assert loss_with(cql_weight=0.0) == 0.0
    assert loss_with(cql_weight=4.0) == pytest.approx(2 * loss_with(cql_weight=2.0), rel=1e-6)


def test_conservative_term_trains_the_critics_only(pendulum_combo_data):
    tr = trainer_for(pendulum_combo_data)
    tr.do_rollout()
    batch, slices = tr.sample_batch()
    loss, _ = tr.conservative_loss(batch, slices, tr.agent.critic(batch.obs, batch.act))
    loss.backward()
    assert all(p.grad is None for p in tr.agent.actor.parameters())
    assert all(p.grad is not None for p in tr.agent.critic.parameters())


def q_gap(trainer: ComboTrainer, buffer, n: int = 2000) -> float:
    """Mean Q at the dataset's actions minus mean Q at uniform random actions, same states."""
    gen = torch.Generator().manual_seed(0)
    obs, act = buffer.obs[:n], buffer.act[:n]
    rand = torch.rand(n, 1, generator=gen) * 6 - 3
    with torch.no_grad():
        return float(trainer.agent.critic(obs, act).mean() - trainer.agent.critic(obs, rand).mean())


def test_cql_weight_pushes_q_up_at_data_and_down_at_random_actions(pendulum_data, pendulum_combo_data):
    gaps = {}
    for w in (0.0, 5.0):
        cfg = tiny_combo_config(cql_weight=w, num_repeat=5)
        cfg = cfg.replace(sac=cfg.sac.replace(batch_size=128, actor_hidden=(64, 64), critic_hidden=(64, 64)),
                          rollout=RolloutConfig(start_states=500, horizon=5, every=1000))
        tr = ComboTrainer(pendulum_combo_data, cfg, VARIANTS["b1"], None, seed=0)
        tr.do_rollout()
        for _ in range(100):
            tr.train_step()
        gaps[w] = q_gap(tr, pendulum_data["buffer"])
    assert gaps[5.0] > 0.3, gaps
    assert gaps[5.0] > gaps[0.0] + 0.5, gaps


def test_run_is_deterministic_on_cpu(pendulum_combo_data):
    histories = []
    for _ in range(2):
        tr = ComboTrainer(pendulum_combo_data, tiny_combo_config(), VARIANTS["b1"], PENDULUM, seed=3)
        histories.append(without_timings(list(tr.run())))
    assert len(histories[0]) == 2 and "eval/return" in histories[0][0]
    assert histories[0] == histories[1]


def test_run_yields_epoch_metrics(pendulum_combo_data):
    tr = ComboTrainer(pendulum_combo_data, tiny_combo_config(epochs=3, eval_every=2), VARIANTS["b1"], PENDULUM)
    seen = []
    hist = list(tr.run(progress=lambda e, n: seen.append((e, n))))
    assert [h["epoch"] for h in hist] == [1, 2, 3] and seen == [(1, 3), (2, 3), (3, 3)]
    assert ["eval/return" in h for h in hist] == [False, True, True]  # every 2nd epoch and the last
    for k in ("loss/critic", "loss/conservative", "q/data", "q/ood", "rollout/transitions"):
        assert k in hist[0]
    assert tr.step == 60 and tr.model_buffer.size > 0


@pytest.mark.parametrize("variant", ["b1", "v2"])
def test_td_loss_and_q_per_source_add_up_to_the_batch(pendulum_combo_data, pendulum_uds_combo_data, variant):
    """`loss/td_<src>` and `q/<src>` are each source's own rows: weighted by the source's row count they
    give back the batch's `loss/td` and `q/data` (the diagnostic a critic that fits the model's rows but
    not L's needs), and the sources are exactly the variant's batch sources."""
    data = pendulum_combo_data if variant == "b1" else pendulum_uds_combo_data
    tr = ComboTrainer(data, tiny_combo_config(), VARIANTS[variant], None, seed=0)
    tr.do_rollout()
    m = {k: float(v) for k, v in tr.train_step().items()}
    B = sum(tr.counts.values())
    assert {k for k in m if k.startswith("loss/td_")} == {f"loss/td_{s}" for s in tr.counts}
    assert set(tr.counts) == ({"L", "model"} if variant == "b1" else {"L", "U", "model"})
    td = sum(n * m[f"loss/td_{s}"] for s, n in tr.counts.items()) / B
    q = sum(n * m[f"q/{s}"] for s, n in tr.counts.items()) / B
    assert td == pytest.approx(m["loss/td"], rel=1e-5) and q == pytest.approx(m["q/data"], rel=1e-5, abs=1e-6)
    assert len({round(m[f"loss/td_{s}"], 6) for s in tr.counts}) == len(tr.counts)  # not one number copied


def test_absurd_learning_rate_raises_divergence_error(pendulum_combo_data):
    cfg = tiny_combo_config(epochs=5, eval_episodes=0)
    cfg = cfg.replace(sac=cfg.sac.replace(critic_lr=1e8))
    tr = ComboTrainer(pendulum_combo_data, cfg, VARIANTS["b1"], PENDULUM)
    with pytest.raises(DivergenceError, match=r"combo diverged at epoch [1-5]: (q/\w+|loss/\w+|parameter \S+)") as e:
        for _ in tr.run():
            pass
    assert "combo" in str(e.value) and "epoch" in str(e.value)


def test_the_actor_cosine_spans_schedule_epochs_not_the_runs_epochs(pendulum_combo_data):
    """A 2-epoch run with schedule_epochs = 8 ends with the actor's rate where an 8-epoch schedule is
    after 2 epochs (cos(π/4) of the way), not at zero as a 2-epoch schedule would leave it."""
    tr = trainer_for(pendulum_combo_data, epochs=2, schedule_epochs=8, eval_episodes=0)
    lr0 = tr.agent.actor_opt.param_groups[0]["lr"]
    list(tr.run())
    assert tr.agent.actor_opt.param_groups[0]["lr"] == pytest.approx(lr0 * (1 + math.cos(math.pi * 2 / 8)) / 2)
    short = trainer_for(pendulum_combo_data, epochs=2, eval_episodes=0)
    list(short.run())
    assert short.agent.actor_opt.param_groups[0]["lr"] == pytest.approx(0.0, abs=1e-12)


def test_a_checkpoint_without_its_model_buffer_is_refilled_to_its_size(pendulum_combo_data, tmp_path):
    """A portable export leaves the model buffer out: the resumed trainer rolls out `retain` rounds of
    its restored policy, so the buffer holds about what the uninterrupted run's held (rollouts that
    terminate early add fewer rows: more than `retain - 1` rounds' worth, at most the capacity)."""
    ckpt = tmp_path / "c.pt"
    tr = ComboTrainer(pendulum_combo_data, tiny_combo_config(), VARIANTS["b1"], None, seed=0, checkpoint=ckpt)
    list(tr.run())
    full = tr.model_buffer.size
    st = torch.load(ckpt, weights_only=True)
    st["model_buffer"] = {}
    torch.save(st, ckpt)
    back = ComboTrainer(pendulum_combo_data, tiny_combo_config(epochs=3), VARIANTS["b1"], None, seed=0, checkpoint=ckpt)
    cfg = tiny_combo_config().rollout
    per_round = cfg.start_states * cfg.horizon
    assert back.buffer_refilled and back.epoch == 2
    assert per_round * (cfg.retain - 1) < back.model_buffer.size <= min(full, per_round * cfg.retain)
    for p, q in zip(back.agent.parameters(), tr.agent.parameters()):
        assert torch.equal(p, q)
