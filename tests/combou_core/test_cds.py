"""Conservative Data Sharing: the filter keeps what its rule keeps on a hand-made critic (known Q
values -> known kept set), its weights reach the losses, and its settings are validated."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from combou_core.cds import UnlabeledFilter, percentile_weights, top_rows
from combou_core.config import CDSConfig, ConfigError, SACConfig
from combou_core.sac import SAC, Batch


class FirstCoordinateCritic(nn.Module):
    """Two critics, Q_1 = s[0] and Q_2 = s[0] + 1: the conservative (min) Q is s[0], whatever a is."""

    ensemble = 2

    def forward(self, obs, act):
        return torch.stack([obs[:, 0], obs[:, 0] + 1])


L_Q = [float(i) for i in range(10)]  # L rows with Q 0, 1, ..., 9: median 4.5, 90th percentile 8.1
U_Q = [-1.0, 4.5, 5.0, 8.0, 12.0, 3.0]


def batch_with_q(l_q, u_q) -> tuple[Batch, dict[str, slice]]:
    q = torch.tensor(l_q + u_q)
    obs = torch.stack([q, torch.zeros_like(q)], 1)
    n = len(q)
    batch = Batch(obs, torch.zeros(n, 1), torch.arange(n, dtype=torch.float32), obs, torch.zeros(n))
    return batch, {"L": slice(0, len(l_q)), "U": slice(len(l_q), n)}


@pytest.mark.parametrize("percentile, kept", [(50, {4.5, 5.0, 8.0, 12.0}), (90, {12.0}), (0, {4.5, 5.0, 8.0, 12.0, 3.0}),
                                              (100, {12.0})])
def test_percentile_rule_keeps_the_rows_at_or_above_the_percentile_of_q_on_l(percentile, kept):
    batch, slices = batch_with_q(L_Q, U_Q)
    flt = UnlabeledFilter(CDSConfig(rule="percentile", percentile=percentile))
    out, out_slices, w, m = flt(FirstCoordinateCritic(), batch, slices, n_u=len(U_Q))
    assert out is batch and out_slices == slices  # the percentile rule keeps every row, with weights
    assert torch.equal(w[slices["L"]], torch.ones(10))  # L's rows always count fully
    got = {q for q, wi in zip(U_Q, w[slices["U"]].tolist()) if wi == 1.0}
    assert got == kept
    assert set(w[slices["U"]].tolist()) <= {0.0, 1.0}
    assert float(m["cds/kept_fraction"]) == pytest.approx(len(kept) / len(U_Q))
    want_threshold = {0: 0.0, 50: 4.5, 90: 8.1, 100: 9.0}[percentile]
    assert float(m["cds/threshold"]) == pytest.approx(want_threshold)


def test_soft_weights_are_a_sigmoid_around_the_same_threshold():
    q_l, q_u = torch.tensor(L_Q), torch.tensor(U_Q)
    w, thr = percentile_weights(q_u, q_l, 50, "soft", soft_scale=2.0)
    std = float(q_l.std())
    want = [1 / (1 + math.exp(-(q - 4.5) / (2.0 * std))) for q in U_Q]
    assert float(thr) == pytest.approx(4.5)
    assert w.tolist() == pytest.approx(want, rel=1e-5)
    assert w[1] == pytest.approx(0.5)  # a row exactly at the threshold weighs one half


def test_top_fraction_rule_keeps_the_highest_q_of_the_oversampled_candidates():
    """UTDS's version: oversample x the batch's U rows drawn, the top 1/oversample kept; the batch
    shrinks back to its U share and the sources after U move up."""
    flt = UnlabeledFilter(CDSConfig(rule="top_fraction", oversample=3))
    assert flt.draws({"L": 10, "U": 2, "model": 4}) == {"L": 10, "U": 6, "model": 4}
    batch, slices = batch_with_q(L_Q, U_Q)
    model_rows = torch.full((4, 2), -50.0)  # after U, like the model share of combo_cds
    batch = Batch(torch.cat([batch.obs, model_rows]), torch.zeros(20, 1), torch.arange(20, dtype=torch.float32),
                  torch.cat([batch.obs, model_rows]), torch.zeros(20))
    slices["model"] = slice(16, 20)
    out, s2, w, m = flt(FirstCoordinateCritic(), batch, slices, n_u=2)
    assert w is None
    assert s2 == {"L": slice(0, 10), "U": slice(10, 12), "model": slice(12, 16)}
    assert sorted(out.obs[s2["U"], 0].tolist()) == [8.0, 12.0]
    assert torch.equal(out.obs[s2["L"], 0], torch.tensor(L_Q))
    assert torch.equal(out.obs[s2["model"]], model_rows)
    assert out.rew[s2["U"]].tolist() != [] and set(out.rew[s2["U"]].tolist()) <= set(range(10, 16))  # rows move whole
    assert float(m["cds/threshold"]) == 8.0 and float(m["cds/kept_fraction"]) == pytest.approx(1 / 3)
    assert set(top_rows(torch.tensor([3.0, 1.0, 7.0]), 2).tolist()) == {0, 2}


def test_zero_weight_rows_do_not_move_the_update_and_unit_weights_are_the_plain_mean():
    cfg = SACConfig(actor_hidden=(8,), critic_hidden=(8,))
    g = torch.Generator().manual_seed(0)
    obs, nxt = torch.randn(6, 3, generator=g), torch.randn(6, 3, generator=g)
    act, rew = torch.rand(6, 1, generator=g) * 2 - 1, torch.randn(6, generator=g)

    def step(batch, weights):
        torch.manual_seed(0)
        agent = SAC(3, 1, (-1.0,), (1.0,), cfg)
        torch.manual_seed(1)
        out = agent.update(batch, weights=weights)
        return agent, out

    base = Batch(obs, act, rew, nxt, torch.zeros(6))
    plain, m_plain = step(base, None)
    ones, m_ones = step(base, torch.ones(6))
    for k in ("loss/td", "loss/actor"):
        assert float(m_ones[k]) == pytest.approx(float(m_plain[k]), rel=1e-6)
    w = torch.tensor([1.0, 1.0, 1.0, 0.0, 0.0, 1.0])
    changed = Batch(obs, act, torch.where(w > 0, rew, rew + 100.0), nxt, torch.zeros(6))  # only dropped rows differ
    a, _ = step(base, w)
    b, _ = step(changed, w)
    for (k, p), (_, q) in zip(a.critic.state_dict().items(), b.critic.state_dict().items()):
        assert torch.allclose(p, q), k
    c, _ = step(changed, None)  # without the weights the changed rewards do move the critic
    assert not all(torch.allclose(p, q) for p, q in zip(a.critic.parameters(), c.critic.parameters()))


@pytest.mark.parametrize("kwargs, message", [
    (dict(rule="median"), "CDSConfig.rule"),
    (dict(percentile=101), "CDSConfig.percentile"),
    (dict(weights="fuzzy"), "CDSConfig.weights"),
    (dict(weights="soft", rule="top_fraction"), "soft weights need rule = percentile"),
    (dict(oversample=0), "CDSConfig.oversample"),
    (dict(soft_scale=-1.0), "CDSConfig.soft_scale"),
])
def test_cds_config_validation(kwargs, message):
    with pytest.raises(ConfigError, match=message):
        CDSConfig(**kwargs)
