"""The variants as data routing: batch composition, push-down / push-up sets, rollout starts, and the
rewards U carries (`labeling.unlabeled_rewards`: none for b1/v1, 0 for v2, R's predictions for
b2/v3); the baselines' rows (model-free CQL rows have no model buffer, rollouts or models); the
table's new columns stay out of the five paper rows' dicts (their artifact keys)."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from combou_core.buffers import TransitionBuffer
from combou_core.combo import ComboData, ComboTrainer
from combou_core.config import ComboConfig, EnsembleConfig, RolloutConfig
from combou_core.dynamics import ProbabilisticEnsemble
from combou_core.labeling import unlabeled_rewards
from combou_core.variants import (ABLATIONS, BASELINES, PAPER_VARIANTS, SOURCES, VARIANTS, VariantError, VariantSpec,
                                   family, get_variant, resolve_variants)

OBS, ACT = 3, 1
U_MARK, MODEL_MARK = 7.0, -7.0  # U and model states are constant rows, L states are N(0, 1)
R = 2  # num_repeat

EXPECTED = {
    #        counts of 256                         push-down       push-up       U rewards    P on      R on
    "b1": ({"L": 128, "model": 128},             {"model"},      {"L"},        "none",      {"L"},      {"L"}),
    "b2": ({"L": 128, "U": 64, "model": 64},     {"model"},      {"L", "U"},   "predicted", {"L", "U"}, {"L"}),
    "v1": ({"L": 128, "model": 128},             {"model"},      {"L"},        "none",      {"L", "U"}, {"L"}),
    "v2": ({"L": 128, "U": 64, "model": 64},     {"model"},      {"L", "U"},   "zero",      {"L", "U"}, {"L", "U"}),
    "v3": ({"L": 128, "U": 64, "model": 64},     {"model", "U"}, {"L"},        "predicted", {"L", "U"}, {"L"}),
    "cql": ({"L": 256},                          {"L"},          {"L"},        "none",      set(),      set()),
    "cql_uds": ({"L": 128, "U": 128},            {"L", "U"},     {"L", "U"},   "zero",      set(),      set()),
    "cds_uds": ({"L": 128, "U": 128},            {"L", "U"},     {"L", "U"},   "zero",      set(),      set()),
    "combo_cds": ({"L": 128, "U": 64, "model": 64}, {"model"},   {"L", "U"},   "zero",      {"L", "U"}, {"L", "U"}),
    "v1_ustarts": ({"L": 128, "model": 128},     {"model"},      {"L"},        "none",      {"L", "U"}, {"L"}),
    "v2_lstarts": ({"L": 128, "U": 64, "model": 64}, {"model"},  {"L", "U"},   "zero",      {"L", "U"}, {"L", "U"}),
}
# Where rollouts branch from, for the rows with a model.
STARTS = {"b1": {"L"}, "v1": {"L"}, "v2_lstarts": {"L"}}  # every other model row: L ∪ U


def source_of(rows: torch.Tensor) -> list[str]:
    out = []
    for r in rows:
        if torch.all(r == U_MARK):
            out.append("U")
        elif torch.all(r == MODEL_MARK):
            out.append("model")
        else:
            out.append("L")
    return out


def make_trainer(variant: VariantSpec, with_u: bool = True, push_down_states: str = "variant") -> ComboTrainer:
    torch.manual_seed(0)
    n = 300
    L = TransitionBuffer.from_arrays(torch.randn(n, OBS), torch.rand(n, ACT) * 2 - 1, torch.randn(n, OBS),
                                     torch.zeros(n), torch.ones(n))
    ecfg = EnsembleConfig(ensemble_size=2, elites=1, hidden=(8,), weight_decay=(0.0, 0.0))
    reward_model = ProbabilisticEnsemble(OBS + ACT, 1, ecfg)
    u_obs, u_act = torch.full((n, OBS), U_MARK), torch.rand(n, ACT) * 2 - 1
    u_rew = unlabeled_rewards(variant, u_obs, u_act, reward_model)
    U = TransitionBuffer.from_arrays(u_obs, u_act, torch.full((n, OBS), U_MARK), torch.zeros(n), u_rew)
    data = ComboData(L, U if with_u else None, ProbabilisticEnsemble(OBS + ACT, OBS, ecfg), reward_model,
                     lambda s: torch.zeros(s.shape[:-1], dtype=torch.bool), (-1.0,), (1.0,))
    base = ComboConfig()
    cfg = ComboConfig(sac=base.sac.replace(actor_hidden=(16,), critic_hidden=(16,)), num_repeat=R,
                      rollout=RolloutConfig(start_states=50, horizon=2, every=10, retain=2),
                      epochs=1, steps_per_epoch=1, eval_episodes=0, push_down_states=push_down_states)
    trainer = ComboTrainer(data, cfg, variant, None, seed=0)
    if trainer.model_buffer is None:  # model-free (CQL)
        return trainer
    m = 200
    trainer.model_buffer.add(torch.full((m, OBS), MODEL_MARK), torch.rand(m, ACT) * 2 - 1,
                             torch.zeros(m), torch.full((m, OBS), MODEL_MARK), torch.zeros(m))
    return trainer


@pytest.mark.parametrize("push_down_states", ["variant", "batch"])
@pytest.mark.parametrize("name", list(EXPECTED))
def test_variant_routing(name, push_down_states):
    counts, push_down, push_up, u_rewards, p_data, r_data = EXPECTED[name]
    if push_down_states == "batch":  # every state of the critic batch, whatever the variant's column
        push_down = set(counts)
    v = VARIANTS[name]
    assert get_variant(name.upper()) is v
    assert (v.u_rewards, set(v.dynamics_data), set(v.reward_data)) == (u_rewards, p_data, r_data)
    assert v.uses_unlabeled == (name not in ("b1", "cql"))
    assert v.uses_model == ("model" in counts)

    trainer = make_trainer(v, push_down_states=push_down_states)
    assert trainer.counts == counts
    assert sum(trainer.counts.values()) == trainer.cfg.sac.batch_size

    # Rollouts branch from L for b1/v1/v2_lstarts, from L ∪ U for the others; CQL has no model to roll out.
    if v.uses_model:
        starts = source_of(trainer.start_obs)
        assert set(starts) == STARTS.get(name, {"L", "U"})
        assert len(starts) == 300 * len(STARTS.get(name, {"L", "U"}))  # all of each source's rows
    else:
        assert trainer.model_buffer is None and not hasattr(trainer, "start_obs")

    # The minibatch is assembled source by source.
    batch, slices = trainer.sample_batch()
    assert batch.obs.shape == (256, OBS)
    for src, sl in slices.items():
        assert set(source_of(batch.obs[sl])) == {src}
        assert sl.stop - sl.start == counts[src]
    # U's rows carry the variant's rewards: 0 (v2) or R's mean prediction at (s, a) (b2, v3).
    if "U" in slices:
        u = slices["U"]
        sa = torch.cat([batch.obs[u], batch.act[u]], 1)
        want = torch.zeros(counts["U"]) if u_rewards == "zero" else trainer.data.reward_model.predict_mean(sa).squeeze(-1)
        torch.testing.assert_close(batch.rew[u], want)
        assert u_rewards == "zero" or float(batch.rew[u].std()) > 0  # predictions vary with the action

    # Push-down: the states whose sampled actions the critic sees in the conservative term.
    seen = []
    hook = trainer.agent.critic.register_forward_hook(lambda mod, inp, out: seen.append(inp[0].detach()))
    q = torch.zeros(trainer.agent.critic.ensemble, 256)
    for src, value in (("L", 1.0), ("U", 10.0), ("model", 100.0)):
        if src in slices:
            q[:, slices[src]] = value
    _, metrics = trainer.conservative_loss(batch, slices, q)
    hook.remove()
    assert len(seen) == 1  # all 3R samples of all critics in one forward pass
    srcs = source_of(seen[0])
    assert set(srcs) == push_down
    for src in push_down:  # every push-down state of the batch, 3R times each
        assert srcs.count(src) == counts[src] * 3 * R
    want = torch.cat([batch.obs[slices[s]] for s in slices if s in push_down]).repeat(3 * R, 1)
    got_rows, got_n = torch.unique(seen[0], dim=0, return_counts=True)
    want_rows, want_n = torch.unique(want, dim=0, return_counts=True)
    assert torch.equal(got_rows, want_rows) and torch.equal(got_n, want_n)  # the same multiset of states

    # Push-up: the mean of Q(s, a) over the push-up rows of the batch.
    value = {"L": 1.0, "U": 10.0}
    expected_up = sum(counts[s] * value[s] for s in push_up) / sum(counts[s] for s in push_up)
    assert float(metrics["q/push_up"]) == pytest.approx(expected_up)

    # And a whole gradient step runs (with a real rollout into the model buffer where there is a model).
    if v.uses_model:
        trainer.do_rollout()
    out = trainer.train_step()
    assert all(bool(torch.isfinite(t)) for t in out.values())
    assert ("cds/kept_fraction" in out) == (v.u_filter == "cds")


def test_unlabeled_rewards_per_variant():
    torch.manual_seed(0)
    cfg = EnsembleConfig(ensemble_size=2, elites=1, hidden=(8,), weight_decay=(0.0, 0.0))
    model = ProbabilisticEnsemble(OBS + ACT, 1, cfg)
    obs, act = torch.randn(10, OBS), torch.randn(10, ACT)
    pred = model.predict_mean(torch.cat([obs, act], 1)).squeeze(-1)
    for name in ("b1", "v1"):
        assert unlabeled_rewards(VARIANTS[name], obs, act, model) is None
    assert torch.equal(unlabeled_rewards(VARIANTS["v2"], obs, act), torch.zeros(10))  # no model needed
    for name in ("b2", "v3"):
        out = unlabeled_rewards(VARIANTS[name], obs, act, model)
        assert out.shape == (10,) and torch.equal(out, pred)
        with pytest.raises(ValueError, match=f"variant {name} predicts U's rewards"):
            unlabeled_rewards(VARIANTS[name], obs, act)


@pytest.mark.parametrize("name", ["b2", "v2", "v3"])
def test_variants_with_u_need_unlabeled_data(name):
    with pytest.raises(ValueError, match=name):
        make_trainer(VARIANTS[name], with_u=False)


@pytest.mark.parametrize("name", ["b1", "v1"])
def test_variants_without_u_in_the_critic_run_without_unlabeled_data(name):
    trainer = make_trainer(VARIANTS[name], with_u=False)
    trainer.train_step()


def test_unknown_variant_names_the_choices():
    with pytest.raises(VariantError, match="b1, b2, v1, v2, v3") as e:
        get_variant("v9")
    assert "'v9'" in str(e.value)


def spec(**changes) -> VariantSpec:
    return dataclasses.replace(VARIANTS["v2"], **changes)


@pytest.mark.parametrize("changes, message", [
    (dict(critic_batch=(("L", 0.5), ("U", 0.3), ("model", 0.3))), "sum to 1"),
    (dict(critic_batch=(("L", 0.5), ("U", 0.25), ("real", 0.25))), "critic_batch needs"),
    (dict(critic_batch=(("L", 1.25), ("model", -0.25))), "non-negative"),
    (dict(u_rewards="none", reward_data=("L",)), "U is in the critic batch but has no rewards"),
    (dict(u_rewards="guessed"), "u_rewards must be"),
    (dict(reward_data=("U",)), "reward_data must include L"),
    (dict(reward_data=("L", "U"), u_rewards="predicted"), "R can train on U only with u_rewards = zero"),
    (dict(dynamics_data=()), "dynamics_data must be a non-empty subset"),
    (dict(rollout_starts=("L", "model")), "rollout_starts must be a non-empty subset"),
    (dict(push_down=("model", "U"), critic_batch=(("L", 0.5), ("model", 0.5)), u_rewards="none",
          reward_data=("L",)), "push_down sources \\['U'\\] are not in the critic batch"),
    (dict(push_up=()), "push_up sources"),
])
def test_variant_spec_validation(changes, message):
    with pytest.raises(VariantError, match=message):
        spec(**changes)


def test_variant_spec_round_trips_and_fractions():
    for name, v in VARIANTS.items():
        assert VariantSpec.from_dict(v.to_dict(), v.description) == v
        assert abs(sum(v.batch_fractions.values()) - 1) < 1e-9
        assert set(v.batch_fractions) <= set(SOURCES)
    zero_share = spec(critic_batch=(("L", 0.5), ("U", 0.25), ("model", 0.25), ))
    assert zero_share.batch_fractions == {"L": 0.5, "U": 0.25, "model": 0.25}
    dropped = dataclasses.replace(VARIANTS["b1"], critic_batch=(("L", 0.5), ("U", 0.0), ("model", 0.5)))
    assert dropped.batch_fractions == {"L": 0.5, "model": 0.5}  # a zero share is no source at all


@pytest.mark.parametrize("changes, message", [
    (dict(critic_batch=(("L", 0.5), ("U", 0.5)), dynamics_data=("L",)), "dynamics_data must be empty"),
    (dict(critic_batch=(("L", 0.5), ("U", 0.5)), dynamics_data=(), rollout_starts=("L",)), "rollout_starts must be empty"),
    (dict(critic_batch=(("L", 0.5), ("U", 0.5)), dynamics_data=(), rollout_starts=()),
     "reward_data must be empty: nothing uses R"),
    (dict(u_filter="cds", critic_batch=(("L", 0.5), ("model", 0.5)), u_rewards="none", reward_data=("L",),
          push_up=("L",)), "u_filter = cds filters U's rows, but U is not in the critic batch"),
    (dict(u_filter="maybe"), "u_filter must be one of all, cds"),
    (dict(learner="dqn"), "learner must be one of combo, bc"),
    (dict(learner="bc"), "learner = bc clones L's actions"),
])
def test_variant_spec_validation_of_the_new_columns(changes, message):
    with pytest.raises(VariantError, match=message):
        spec(**changes)


def test_model_free_rows_have_no_model_stages_and_bc_no_critic_routing():
    for name in ("cql", "cql_uds", "cds_uds", "bc"):
        v = VARIANTS[name]
        assert not v.uses_model and v.dynamics_data == v.reward_data == v.rollout_starts == ()
    assert VARIANTS["bc"].push_down == VARIANTS["bc"].push_up == () and VARIANTS["bc"].learner == "bc"
    assert VARIANTS["combo_cds"].uses_model and VARIANTS["combo_cds"].u_filter == "cds"
    # combo_cds is v2 (same P, R, rollouts, shares) with the filter on U: it reuses v2's models.
    v2, cc = VARIANTS["v2"].to_dict(), VARIANTS["combo_cds"].to_dict()
    assert {k: v for k, v in cc.items() if k not in ("name", "u_filter")} == {k: v for k, v in v2.items() if k != "name"}


def test_ablations_change_only_the_rollout_starts_of_their_paper_row():
    for name, row, starts in (("v1_ustarts", "v1", ["L", "U"]), ("v2_lstarts", "v2", ["L"])):
        a, p = VARIANTS[name].to_dict(), VARIANTS[row].to_dict()
        assert a["rollout_starts"] == starts != p["rollout_starts"]
        assert {k: v for k, v in a.items() if k not in ("name", "rollout_starts")} == \
               {k: v for k, v in p.items() if k not in ("name", "rollout_starts")}


def test_new_columns_stay_out_of_the_paper_rows_dicts():
    """The five rows' dicts are their artifact keys' input: exactly the eight keys they always had."""
    for name in PAPER_VARIANTS:
        assert sorted(VARIANTS[name].to_dict()) == sorted(["name", "dynamics_data", "reward_data", "u_rewards",
                                                          "critic_batch", "push_down", "push_up", "rollout_starts"])
    assert VARIANTS["cds_uds"].to_dict()["u_filter"] == "cds" and "learner" not in VARIANTS["cds_uds"].to_dict()
    assert VARIANTS["bc"].to_dict()["learner"] == "bc"


def test_variant_groups():
    assert resolve_variants(["all"]) == list(PAPER_VARIANTS) == ["b1", "b2", "v1", "v2", "v3"]
    assert resolve_variants(["baselines"]) == list(BASELINES) == ["cql", "cql_uds", "cds_uds", "combo_cds", "bc"]
    assert resolve_variants(["bc", "ALL", "b1"]) == ["b1", "b2", "v1", "v2", "v3", "bc"]  # table order, each once
    assert resolve_variants(["ablations"]) == list(ABLATIONS) == ["v1_ustarts", "v2_lstarts"]
    assert list(VARIANTS) == [*PAPER_VARIANTS, *BASELINES, *ABLATIONS]
    assert [family(v) for v in ("b1", "v3", "cql", "bc", "v1_ustarts", "v2_lstarts")] == \
           ["paper", "paper", "baseline", "baseline", "ablation", "ablation"]
    with pytest.raises(VariantError, match="unknown variant 'cql2'.*groups?: all \\(b1 b2 v1 v2 v3\\), baselines.*, ablations"):
        resolve_variants(["cql2"])



def test_cds_weights_reach_push_down_and_push_up():
    """With U's rows weighted 0, the conservative term is that of the L rows alone. A critic and actor
    whose values ignore the sampled actions (test_combo's) make the push-down exact."""
    from test_combo import StateActor, StateCritic

    trainer = make_trainer(VARIANTS["cds_uds"], push_down_states="batch")
    trainer.agent.critic, trainer.agent.actor = StateCritic(), StateActor()
    batch, slices = trainer.sample_batch()
    q = torch.zeros(2, 256)
    q[:, slices["L"]], q[:, slices["U"]] = 1.0, 10.0
    w = torch.ones(256)
    w[slices["U"]] = 0.0
    _, weighted = trainer.conservative_loss(batch, slices, q, weights=w)
    _, plain = trainer.conservative_loss(batch, slices, q)
    assert float(weighted["q/push_up"]) == pytest.approx(1.0)  # U's 10s are out
    assert float(plain["q/push_up"]) == pytest.approx(5.5)
    trainer.push_down, trainer.variant = ("L",), VARIANTS["cql"]  # the same batch's L rows, alone
    _, l_only = trainer.conservative_loss(batch, {"L": slices["L"]}, q[:, slices["L"]])
    assert float(weighted["q/push_down"]) == pytest.approx(float(l_only["q/push_down"]), rel=1e-5)
    assert float(plain["q/push_down"]) != pytest.approx(float(l_only["q/push_down"]), rel=1e-3)
