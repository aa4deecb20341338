"""Medium policies and their data: training stops near the target return, the replay buffer is
recorded as actions and rebuilt exactly, and the shipped medium data sources hold what their cards say."""

import json

import numpy as np
import pytest
import torch

from combou_core.config import SACConfig
from combou_core.envs import env_spec
from combou_core.errors import CombouError
from combou_core.nets import TanhGaussianActor
from combou_core.online import OnlineRun
from combou_core.variants import VARIANTS
from pipeline.config import load_config
from pipeline.dataset import DataError, episode_returns
from pipeline.expert import EXPERT_SAC, MEDIUM_DIR, SHIPPED_DIR, forward_speed, save_expert, train_medium
from pipeline.generate import generate_expert, generate_medium_expert, generate_medium_replay, generate_policy
from pipeline.replay import record_buffer, replay_buffer
from pipeline.plan import plan_run
from pipeline.store import ArtifactStore

# The envs with a medium policy shipped in pipeline/experts/medium/ (each is checked against its card;
# with none shipped yet, the two tests below collect no case).
SHIPPED_MEDIUM = sorted(p.stem for p in MEDIUM_DIR.glob("*.json"))
FAST = EXPERT_SAC.replace(start_steps=300)


def test_a_recorded_buffer_replays_to_the_same_transitions(tmp_path):
    run = OnlineRun("Hopper-v5", FAST.replace(total_steps=700, eval_every=10_000, eval_episodes=1), seed=3)
    for _ in run.run():
        pass
    info = record_buffer(run, tmp_path / "r.npz")
    assert info["transitions"] == 700 and info["episodes"] > 5  # random and early SAC episodes are short
    got = replay_buffer(tmp_path / "r.npz", "Hopper-v5")
    b = run.buffer
    assert np.array_equal(got["observations"], b.obs[:700].numpy())
    assert np.array_equal(got["next_observations"], b.next_obs[:700].numpy())
    assert np.array_equal(got["rewards"], b.rew[:700].numpy())
    assert np.array_equal(got["terminals"], b.done[:700].numpy().astype(bool))
    assert info["bytes"] < 700 * 3 * 4 + 4096  # float32 actions and a little more, not the transitions


def test_a_replay_record_that_does_not_replay_is_refused(tmp_path):
    run = OnlineRun("Hopper-v5", FAST.replace(total_steps=200, eval_every=10_000, eval_episodes=1), seed=0)
    for _ in run.run():
        pass
    record_buffer(run, tmp_path / "r.npz")
    with np.load(tmp_path / "r.npz") as z:
        arrays = dict(z)
    arrays["episode_returns"][2] += 1.0
    np.savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(DataError, match="bad.npz: replayed episode 2 returns .* recorded .*cannot be rebuilt"):
        replay_buffer(tmp_path / "bad.npz", "Hopper-v5")
    with pytest.raises(DataError, match="replay buffer of Hopper-v5, not Walker2d-v5"):
        replay_buffer(tmp_path / "r.npz", "Walker2d-v5")


def test_train_medium_stops_at_the_target_and_keeps_the_nearest(tmp_path):
    """Against an expert card of return 60 the target is 20: the first qualifying evaluation passes it,
    training stops there, and the card, the actor and the replay record are written."""
    experts = tmp_path / "experts"
    spec = env_spec("Hopper-v5")
    torch.manual_seed(0)
    actor = TanhGaussianActor(spec.obs_dim, spec.act_dim, (16, 16), spec.action_low, spec.action_high)
    save_expert(actor, {"env_id": "Hopper-v5", "eval_return": 60.0,
                        "config": EXPERT_SAC.replace(sac=SACConfig(actor_hidden=(16, 16))).to_dict()}, experts, "hopper")
    out = tmp_path / "medium"
    card = train_medium("hopper", 5000, out, tmp_path / "ck.pt", expert_dir=experts, eval_every=500,
                        final_eval_episodes=3, sampled_eval_episodes=3, log=lambda s: None, cfg=FAST)
    assert card["target_return"] == pytest.approx(20.0)
    assert card["eval_return"] >= 20.0 and card["env_steps"] < 5000  # stopped at the crossing
    saved = json.loads((out / "hopper.json").read_text())
    assert saved == json.loads(json.dumps(card))
    assert saved["replay"]["transitions"] == card["env_steps"]
    assert saved["command"] == "combou expert medium --env hopper --max-steps 5000 --seed 0"
    assert len(replay_buffer(out / "hopper-replay.npz", "Hopper-v5")["actions"]) == card["env_steps"]


@pytest.mark.parametrize("env", SHIPPED_MEDIUM)
def test_shipped_medium_policy_moves(env):
    """Not the policy that stands still for 1000 steps (a third of the expert's return from the
    alive bonus alone): it moves forward at least MEDIUM_MIN_SPEED of the expert's velocity."""
    from pipeline.expert import load_expert

    card = json.loads((MEDIUM_DIR / f"{env}.json").read_text())
    medium, _ = load_expert(env, MEDIUM_DIR)
    expert, _ = load_expert(env)
    speed = forward_speed(medium, card["env_id"], 5, seed=1)
    assert speed >= card["min_speed_fraction"] * forward_speed(expert, card["env_id"], 5, seed=1) > 0.2


@pytest.mark.parametrize("env", SHIPPED_MEDIUM)
def test_shipped_medium_policy_is_a_third_of_the_expert_and_its_data_matches_its_card(env):
    """The generated data's mean episode return is the card's sampled return within 10%, or within
    3 standard errors of the difference where the policy's returns vary too much for 10% to be
    resolvable on this much data: Walker2d's medium policy falls in some episodes (per-episode std
    65% of its mean, so 20k transitions give a standard error of ~9%; pooled over 332 episodes of
    four generated sets its data averaged 1108.1 against the card's 1108.8). Hopper's meets 10%."""
    card = json.loads((MEDIUM_DIR / f"{env}.json").read_text())
    expert = json.loads((SHIPPED_DIR / f"{env}.json").read_text())
    assert 0.25 <= card["eval_return"] / expert["eval_return"] <= 0.42
    ds = generate_policy(env, 20_000, seed=0, progress=False, kind="medium")
    rets = episode_returns(ds)
    assert len(rets) >= 10
    se = np.hypot(rets.std(ddof=1) / np.sqrt(len(rets)), card["sampled_return_std"] / np.sqrt(card["sampled_episodes"]))
    assert abs(rets.mean() - card["sampled_return"]) <= max(0.1 * abs(card["sampled_return"]), 3 * se)
    if env == "hopper":
        assert abs(rets.mean() - card["sampled_return"]) <= 0.1 * abs(card["sampled_return"])


@pytest.mark.parametrize("env", SHIPPED_MEDIUM)
def test_shipped_medium_replay_rebuilds_the_whole_buffer(env):
    card = json.loads((MEDIUM_DIR / f"{env}.json").read_text())
    ds = generate_medium_replay(env)
    s = ds.summary()
    assert s["transitions"] == card["replay"]["transitions"] == card["env_steps"]
    assert s["episodes"] == card["replay"]["episodes"]
    rets = episode_returns(ds)
    # the buffer runs from random warm-up episodes up to the medium policy's
    assert rets[:20].mean() < 0.2 * card["sampled_return"] < rets[-10:].mean()


@pytest.mark.skipif("hopper" not in SHIPPED_MEDIUM, reason="no hopper medium policy shipped yet (combou expert medium --env hopper)")
def test_medium_expert_is_medium_then_expert_episodes():
    ds = generate_medium_expert("hopper", 3000, seed=1, progress=False)
    med = generate_policy("hopper", 1500, seed=1, progress=False, kind="medium")
    exp = generate_expert("hopper", 1500, seed=1, progress=False)
    assert np.array_equal(ds.observations, np.concatenate([med.observations, exp.observations]))
    assert np.array_equal(ds.rewards, np.concatenate([med.rewards, exp.rewards]))
    assert ds.terminals[1499] or ds.timeouts[1499]  # the medium part's cut episode does not run into the expert's
    assert ds.source == "medium-expert" and ds.has_rewards


@pytest.mark.skipif("hopper" not in SHIPPED_MEDIUM, reason="no hopper medium policy shipped yet (combou expert medium --env hopper)")
def test_medium_replay_smaller_than_asked_fails_when_planned(tmp_path):
    size = json.loads((MEDIUM_DIR / "hopper.json").read_text())["replay"]["transitions"]
    cfg = load_config("smoke", overrides=("data.unlabeled_source=medium-replay", f"data.n_unlabeled={size + 1}"))
    with pytest.raises(CombouError, match=rf"data.unlabeled_source medium-replay with data.n_unlabeled {size + 1}: "
                                          rf"medium-replay for Hopper-v5 holds {size} transitions"):
        plan_run(cfg, "hopper", VARIANTS["v3"], 0, ArtifactStore(tmp_path))
    ok = load_config("smoke", overrides=("data.unlabeled_source=medium-replay", f"data.n_unlabeled={size}"))
    calls = plan_run(ok, "hopper", VARIANTS["v3"], 0, ArtifactStore(tmp_path))
    assert dict(calls["split"].inputs)["unlabeled"].config["n"] == size


def test_data_generate_medium_replay_is_the_pipelines_artifact(tmp_path, monkeypatch, capsys):
    """`combou data generate --kind medium-replay` (no --n: the whole buffer) stores the dataset the
    pipeline's `data.unlabeled_source=medium-replay` reads: one artifact, one id."""
    import argparse

    from pipeline.datacli import register

    monkeypatch.setenv("COMBOU_HOME", str(tmp_path / "home"))
    p = argparse.ArgumentParser(prog="combou")
    register(p.add_subparsers())
    args = p.parse_args(["data", "generate", "--env", "hopper", "--kind", "medium-replay"])
    assert args.func(args) == 0
    out = capsys.readouterr().out.strip().splitlines()
    size = json.loads((MEDIUM_DIR / "hopper.json").read_text())["replay"]["transitions"]
    assert out[0].startswith(f"stored {size} transitions")
    cfg = load_config("smoke", overrides=("data.unlabeled_source=medium-replay", "data.n_unlabeled=5000"))
    store = ArtifactStore(tmp_path / "home")
    calls = plan_run(cfg, "hopper", VARIANTS["v3"], 0, store)
    assert dict(calls["split"].inputs)["unlabeled"].key == out[-1]
    assert store.get("dataset", out[-1]) is not None


def test_a_replay_record_that_is_not_its_cards_is_refused(tmp_path, monkeypatch):
    import pipeline.expert as expert_mod

    run = OnlineRun("Hopper-v5", FAST.replace(total_steps=200, eval_every=10_000, eval_episodes=1), seed=0)
    for _ in run.run():
        pass
    info = record_buffer(run, tmp_path / "hopper-replay.npz")
    save_expert(run.agent.actor, {"env_id": "Hopper-v5", "replay": {**info, "transitions": 150}}, tmp_path, "hopper")
    monkeypatch.setattr(expert_mod, "MEDIUM_DIR", tmp_path)
    with pytest.raises(DataError, match="hopper-replay.npz holds 200 transitions, its medium card says 150"):
        generate_medium_replay("hopper")
