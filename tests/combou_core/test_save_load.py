"""Persistence: round trips give identical outputs, loads are weights-only, and interrupted runs
resume to exactly the uninterrupted result (COMBO, the ensembles, online SAC)."""

from __future__ import annotations

import copy
import os
import pickle
from pathlib import Path

import pytest
import torch

from combou_core.buffers import TransitionBuffer
from combou_core.checkpoint import atomic_save, safe_load
from combou_core.combo import ComboTrainer
from combou_core.config import EnsembleConfig, OnlineSACConfig, SACConfig
from combou_core.dynamics import ProbabilisticEnsemble, train_ensemble
from combou_core.nets import make_adam
from combou_core.online import OnlineRun
from combou_core.sac import SAC
from combou_core.variants import VARIANTS

from core_testlib import PENDULUM, tiny_combo_config, without_timings

TINY_ENSEMBLE = EnsembleConfig(ensemble_size=3, elites=2, hidden=(16, 16), weight_decay=(1e-5, 1e-5, 1e-5),
                               max_epochs=8, patience=20)


def ensemble_data(n: int = 600, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, 3, generator=g) * 3 + 1
    return x, x @ torch.randn(3, 2, generator=g) + 0.1 * torch.randn(n, 2, generator=g)


# --- round trips -------------------------------------------------------------------------------------
def test_ensemble_save_load_gives_identical_outputs(tmp_path):
    x, y = ensemble_data()
    model = ProbabilisticEnsemble(3, 2, TINY_ENSEMBLE.replace(max_epochs=3))
    list(train_ensemble(model, x, y))
    path = tmp_path / "dyn.pt"
    model.save(path)
    loaded = ProbabilisticEnsemble.load(path)
    assert loaded.cfg == model.cfg and (loaded.in_dim, loaded.out_dim) == (3, 2)
    for k, v in model.state_dict().items():  # normalizer, elites and holdout errors included
        assert torch.equal(v, loaded.state_dict()[k]), k
    assert not torch.equal(loaded.in_mean, torch.zeros(3))
    mean, logvar = model(x)
    mean2, logvar2 = loaded(x)
    assert torch.equal(mean, mean2) and torch.equal(logvar, logvar2)
    assert torch.equal(model.predict_mean(x), loaded.predict_mean(x))
    torch.manual_seed(0)
    s1 = model.sample(x)
    torch.manual_seed(0)
    assert torch.equal(s1, loaded.sample(x))


def test_sac_state_dict_round_trip(tmp_path):
    cfg = SACConfig(actor_hidden=(16,), critic_hidden=(16,))
    torch.manual_seed(0)
    a = SAC(3, 2, (-1.0, -2.0), (1.0, 2.0), cfg)
    atomic_save(a.state_dict(), tmp_path / "sac.pt")
    torch.manual_seed(1)  # different initial weights
    b = SAC(3, 2, (-1.0, -2.0), (1.0, 2.0), cfg)
    obs, act = torch.randn(20, 3), torch.rand(20, 2)
    assert not torch.equal(a.actor.act(obs), b.actor.act(obs))
    b.load_state_dict(safe_load(tmp_path / "sac.pt"))
    assert torch.equal(a.actor.act(obs), b.actor.act(obs))
    torch.manual_seed(2)
    sa = a.actor(obs)
    torch.manual_seed(2)
    sb = b.actor(obs)
    assert torch.equal(sa[0], sb[0]) and torch.equal(sa[1], sb[1])
    assert torch.equal(a.critic(obs, act), b.critic(obs, act))
    assert torch.equal(a.critic_target(obs, act), b.critic_target(obs, act))
    assert float(a.alpha) == float(b.alpha)
    actor = copy.deepcopy(b.actor)  # the actor alone round-trips too
    actor.load_state_dict(a.actor.state_dict())
    assert torch.equal(actor.act(obs), a.actor.act(obs))


def test_buffer_state_dict_round_trip(tmp_path):
    buf = TransitionBuffer(50, 3, 2)
    for i in range(3):  # 80 rows into 50 slots: wrapped, ptr mid-buffer
        n = 30 if i < 2 else 20
        buf.add(torch.randn(n, 3), torch.randn(n, 2), torch.randn(n), torch.randn(n, 3), torch.rand(n) < 0.5)
    atomic_save(buf.state_dict(), tmp_path / "buf.pt")
    other = TransitionBuffer(50, 3, 2)
    other.load_state_dict(safe_load(tmp_path / "buf.pt"))
    assert (other.size, other.ptr) == (buf.size, buf.ptr) == (50, 30)
    idx = buf.sample_indices(100, torch.Generator().manual_seed(0))
    assert torch.equal(idx, other.sample_indices(100, torch.Generator().manual_seed(0)))
    for a, b in zip(buf.gather(idx), other.gather(idx)):
        assert torch.equal(a, b)
    more = (torch.randn(7, 3), torch.randn(7, 2), torch.randn(7), torch.randn(7, 3), torch.zeros(7))
    buf.add(*more)
    other.add(*more)  # the next write lands in the same slots
    assert torch.equal(buf.obs, other.obs) and torch.equal(buf.rew, other.rew)
    half = TransitionBuffer(50, 3, 2)  # a partly filled buffer round-trips too
    half.add(*more)
    again = TransitionBuffer(50, 3, 2)
    again.load_state_dict(half.state_dict())
    assert (again.size, again.ptr) == (7, 7) and torch.equal(again.obs[:7], half.obs[:7])


class Payload:
    """Unpickling this runs code (it creates a file): what `weights_only` exists to refuse."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def test_safe_load_refuses_arbitrary_objects(tmp_path):
    marker = tmp_path / "pwned"
    torch.save({"weights": torch.zeros(2), "evil": Payload(marker)}, tmp_path / "evil.pt")
    with pytest.raises(pickle.UnpicklingError, match="[Ww]eights only load failed"):
        safe_load(tmp_path / "evil.pt")
    assert not marker.exists()
    atomic_save({"w": torch.ones(2), "n": 3, "s": "text", "l": [1.5]}, tmp_path / "ok.pt")
    ok = safe_load(tmp_path / "ok.pt")
    assert torch.equal(ok["w"], torch.ones(2)) and ok["n"] == 3 and ok["l"] == [1.5]


def test_atomic_save_never_leaves_a_partial_file(tmp_path):
    path = tmp_path / "sub" / "ckpt.pt"
    atomic_save({"v": torch.tensor(1)}, path)
    with pytest.raises(Exception):
        atomic_save({"v": torch.tensor(2), "bad": lambda: 0}, path)  # a lambda cannot be pickled
    assert int(safe_load(path)["v"]) == 1  # the old checkpoint is intact
    assert os.listdir(path.parent) == ["ckpt.pt"]  # and no temp file is left behind


# --- resuming ----------------------------------------------------------------------------------------
def test_combo_resume_equals_the_uninterrupted_run(pendulum_combo_data, tmp_path):
    cfg = tiny_combo_config(epochs=4, checkpoint_every=1, actor_lr_cosine=True)
    ckpt = tmp_path / "combo.pt"
    first = ComboTrainer(pendulum_combo_data, cfg, VARIANTS["b1"], PENDULUM, seed=1, checkpoint=ckpt)
    for m in first.run():
        if m["epoch"] == 2:
            break  # a crash after epoch 2
    resumed = ComboTrainer(pendulum_combo_data, cfg, VARIANTS["b1"], PENDULUM, seed=1, checkpoint=ckpt)
    assert resumed.resumed_from == 2 and resumed.step == 2 * cfg.steps_per_epoch
    rest = list(resumed.run())
    assert [m["epoch"] for m in rest] == [3, 4]

    straight = ComboTrainer(pendulum_combo_data, cfg, VARIANTS["b1"], PENDULUM, seed=1)
    full = list(straight.run())
    assert without_timings(resumed.history) == without_timings(full)
    assert without_timings(rest) == without_timings(full[2:])
    for k, v in straight.agent.state_dict().items():
        assert torch.equal(v, resumed.agent.state_dict()[k]), k
    assert resumed.sched.get_last_lr() == straight.sched.get_last_lr()


def test_train_ensemble_resume_equals_the_uninterrupted_run(tmp_path):
    x, y = ensemble_data()
    torch.manual_seed(0)  # the initial weights are the caller's: draw the same ones for every run
    straight = ProbabilisticEnsemble(3, 2, TINY_ENSEMBLE)
    full = list(train_ensemble(straight, x, y, seed=2))
    assert len(full) == TINY_ENSEMBLE.max_epochs

    ckpt = tmp_path / "dyn-train.pt"
    torch.manual_seed(0)
    crashed = ProbabilisticEnsemble(3, 2, TINY_ENSEMBLE)
    for m in train_ensemble(crashed, x, y, seed=2, checkpoint=ckpt, checkpoint_every=1):
        if m["epoch"] == 3:
            break
    fresh = ProbabilisticEnsemble(3, 2, TINY_ENSEMBLE)  # a new process: new model, same data and seed
    rest = list(train_ensemble(fresh, x, y, seed=2, checkpoint=ckpt, checkpoint_every=1))
    assert [m["epoch"] for m in rest] == list(range(4, TINY_ENSEMBLE.max_epochs + 1))
    assert rest == full[3:]
    assert torch.equal(fresh.holdout_mse, straight.holdout_mse)
    assert torch.equal(fresh.elites, straight.elites)
    for k, v in straight.state_dict().items():
        assert torch.equal(v, fresh.state_dict()[k]), k


def test_online_run_resume_equals_the_uninterrupted_run(tmp_path):
    # Checkpoints are taken at episode ends, so with checkpoint_every = eval_every a break at the first
    # evaluation would find no checkpoint yet (a trivial "resume" from scratch); checkpoint_every is half
    # of eval_every here so the break at the first evaluation resumes from a real mid-run checkpoint.
    cfg = OnlineSACConfig(sac=SACConfig(actor_hidden=(16, 16), critic_hidden=(16, 16), batch_size=32),
                          total_steps=600, start_steps=100, checkpoint_every=150, eval_every=300,
                          eval_episodes=1)
    straight = OnlineRun(PENDULUM, cfg, seed=4)
    full = list(straight.run())
    assert [h["step"] for h in full] == [300.0, 600.0]

    ckpt = tmp_path / "online.pt"
    crashed = OnlineRun(PENDULUM, cfg, seed=4, checkpoint=ckpt)
    for _ in crashed.run():
        break  # a crash at the first evaluation (step 300)
    resumed = OnlineRun(PENDULUM, cfg, seed=4, checkpoint=ckpt)
    assert resumed.resumed_from is not None and 150 <= resumed.resumed_from < 300
    list(resumed.run())
    assert without_timings(resumed.history) == without_timings(full)
    assert resumed.train_returns == straight.train_returns
    for k, v in straight.agent.state_dict().items():
        assert torch.equal(v, resumed.agent.state_dict()[k]), k


def test_online_run_asked_to_stop_checkpoints_at_the_episode_end_and_resumes_exactly(tmp_path):
    # No periodic checkpoint before the end (checkpoint_every > total_steps): the one resumed from is
    # the one taken because a stop was asked for, at step 250, at the end of the episode it was in.
    cfg = OnlineSACConfig(sac=SACConfig(actor_hidden=(16, 16), critic_hidden=(16, 16), batch_size=32),
                          total_steps=600, start_steps=100, checkpoint_every=10_000, eval_every=300,
                          eval_episodes=1)
    straight = OnlineRun(PENDULUM, cfg, seed=4)
    list(straight.run())

    ckpt = tmp_path / "online.pt"
    stopped = OnlineRun(PENDULUM, cfg, seed=4, checkpoint=ckpt)
    asked = []
    list(stopped.run(progress=lambda step, total: asked.append(step) if step == 250 else None,
                     should_stop=lambda: bool(asked)))
    assert stopped.stopped and 250 <= stopped.step < cfg.total_steps and ckpt.exists()
    assert stopped.episode == len(stopped.train_returns)  # at an episode end
    resumed = OnlineRun(PENDULUM, cfg, seed=4, checkpoint=ckpt)
    assert resumed.resumed_from == stopped.step
    list(resumed.run())
    assert not resumed.stopped
    assert without_timings(resumed.history) == without_timings(straight.history)
    assert resumed.train_returns == straight.train_returns
    for k, v in straight.agent.state_dict().items():
        assert torch.equal(v, resumed.agent.state_dict()[k]), k


def test_train_ensemble_resumes_a_checkpoint_with_the_older_optimizer_layout(tmp_path):
    """A checkpoint whose Adam state has one param group (before the decay moved into the optimizer)
    resumes the model and its epoch, with a warning that Adam's moments restart."""
    x, y = ensemble_data()
    ckpt = tmp_path / "dyn-train.pt"
    model = ProbabilisticEnsemble(3, 2, TINY_ENSEMBLE)
    for m in train_ensemble(model, x, y, seed=2, checkpoint=ckpt, checkpoint_every=1):
        if m["epoch"] == 2:
            break
    st = safe_load(ckpt)
    st["opt"] = make_adam(model.parameters(), TINY_ENSEMBLE.lr).state_dict()  # the older layout
    atomic_save(st, ckpt)
    fresh = ProbabilisticEnsemble(3, 2, TINY_ENSEMBLE)
    with pytest.warns(UserWarning, match="older layout"):
        rest = list(train_ensemble(fresh, x, y, seed=2, checkpoint=ckpt, checkpoint_every=1))
    assert [m["epoch"] for m in rest] == list(range(3, TINY_ENSEMBLE.max_epochs + 1))
