"""ComboConfig.cuda_graphs: validated everywhere; the captured step itself is checked only where CUDA
is available (skipped cleanly on CPU-only machines)."""

from __future__ import annotations

import pytest
import torch

from combou_core.buffers import TransitionBuffer
from combou_core.combo import ComboData, ComboTrainer
from combou_core.config import ComboConfig, ConfigError, EnsembleConfig
from combou_core.dynamics import ProbabilisticEnsemble
from combou_core.variants import VARIANTS

from core_testlib import tiny_combo_config

needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA graphs need a CUDA device")


def test_cuda_graphs_must_be_a_bool():
    with pytest.raises(ConfigError, match="ComboConfig.cuda_graphs"):
        ComboConfig(cuda_graphs="yes")
    assert ComboConfig().cuda_graphs is False
    assert ComboConfig.from_dict(ComboConfig(cuda_graphs=True).to_dict()).cuda_graphs is True


def test_cuda_graphs_are_refused_on_cpu(pendulum_combo_data):
    """The knob changes behaviour on CPU too: the trainer refuses it there, before any compute."""
    with pytest.raises(ConfigError, match="cuda_graphs: needs a CUDA device, got cpu"):
        ComboTrainer(pendulum_combo_data, tiny_combo_config(cuda_graphs=True), VARIANTS["b1"], None, device="cpu")
    ComboTrainer(pendulum_combo_data, tiny_combo_config(cuda_graphs=False), VARIANTS["b1"], None, device="cpu")


def cuda_data(n: int = 500, obs: int = 3, act: int = 1) -> ComboData:
    gen = torch.Generator().manual_seed(0)
    o, o2 = torch.randn(n, obs, generator=gen), torch.randn(n, obs, generator=gen)
    a, r = torch.rand(n, act, generator=gen) * 2 - 1, torch.randn(n, generator=gen)
    L = TransitionBuffer.from_arrays(o, a, o2, torch.zeros(n), r, device="cuda")
    ecfg = EnsembleConfig(ensemble_size=2, elites=1, hidden=(8,), weight_decay=(0.0, 0.0))
    dyn = ProbabilisticEnsemble(obs + act, obs, ecfg).cuda()
    rew = ProbabilisticEnsemble(obs + act, 1, ecfg).cuda()
    return ComboData(L, None, dyn, rew, lambda x: torch.zeros(x.shape[0], dtype=torch.bool, device=x.device),
                     (-1.0,), (1.0,))


@needs_cuda
def test_graphed_steps_train_and_recapture_when_a_buffer_grows():
    data = cuda_data()
    tr = ComboTrainer(data, tiny_combo_config(cuda_graphs=True), VARIANTS["b1"], None, seed=0, device="cuda")
    graph = tr._graph
    tr.do_rollout()
    outs, params = [], []
    for _ in range(graph.warmup + 4):  # warm-up steps, the capture, then replays
        outs.append(tr.train_step())
        params.append(torch.cat([p.detach().flatten() for p in tr.agent.critic.parameters()]).clone())
    assert graph.captures == 1
    for a, b in zip(params, params[1:]):  # every call, replays included, is one real update
        assert not torch.equal(a, b)
    losses = [float(o["loss/critic"]) for o in outs]
    assert all(torch.isfinite(torch.tensor(losses)))
    assert len(set(losses)) == len(losses)  # returned metrics are copies, not the graph's live outputs
    tr.do_rollout()  # the model buffer grows: its size bounds the index draw, so the graph is recaptured
    for _ in range(graph.warmup + 2):
        tr.train_step()
    assert graph.captures == 2


@needs_cuda
def test_graphed_run_follows_the_actor_lr_schedule_and_stays_close_to_eager():
    cfg = tiny_combo_config(eval_episodes=0, epochs=3, steps_per_epoch=15)
    runs = {}
    for graphs in (False, True):
        tr = ComboTrainer(cuda_data(), cfg.replace(cuda_graphs=graphs), VARIANTS["b1"], None, seed=0, device="cuda")
        runs[graphs] = list(tr.run())
        lr = tr.agent.actor_opt.param_groups[0]["lr"]
        assert float(lr) == pytest.approx(tr.sched.get_last_lr()[0], rel=1e-6)
    for e, g in zip(runs[False], runs[True]):  # different random draws, same learning problem
        assert g["loss/td"] == pytest.approx(e["loss/td"], rel=0.5, abs=0.5)
        assert g["q/data"] == pytest.approx(e["q/data"], rel=0.5, abs=0.5)
