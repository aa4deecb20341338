"""Expert and medium policies: train with the core's online SAC, save as a small state_dict plus a JSON
card, load.

Shipped experts live in `pipeline/experts/<env>.pt` + `<env>.json`; medium policies (D4RL's sense: the
same SAC stopped at about a third of the expert's return) in `pipeline/experts/medium/`, each with the
compact record of its replay buffer up to that point (`<env>-replay.npz`, see `pipeline.replay`). The
card records the training config, the command that made it, env steps, and the evaluated return and
normalized score.

`combou expert train --set KEY=VALUE` overrides EXPERT_SAC's fields (`start_steps=1000`,
`sac.batch_size=128`, ...). A SIGINT or SIGTERM stops the training at the next episode end, with a
checkpoint there (`flows.lifecycle.stop_at_checkpoint`); the same command resumes it.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from pathlib import Path
from typing import Callable, Optional

import torch

from combou_core.checkpoint import atomic_save, safe_load
from combou_core.config import ConfigError, OnlineSACConfig, SACConfig
from combou_core.errors import CombouError
from combou_core.envs import env_spec, resolve_env_id, short_name
from combou_core.evaluation import evaluate
from combou_core.nets import TanhGaussianActor
from combou_core.online import OnlineRun
from combou_core import precision

SHIPPED_DIR = Path(__file__).parent / "experts"
MEDIUM_DIR = SHIPPED_DIR / "medium"
MEDIUM_FRACTION = 1 / 3
"""A medium policy's target: this share of the expert card's (deterministic) return, as D4RL's."""
MEDIUM_TOLERANCE = 0.02
"""Medium training stops at a policy within this share of the target (or above it)."""
MEDIUM_MIN_SPEED = 0.25
"""A medium policy must move: its mean forward velocity is at least this share of the expert's. On
the way to hopping, SAC on Hopper passes a policy that stands still for the whole 1000-step episode
and so collects a third of the expert's return from the alive bonus alone (seen here at 68k steps:
return 1011, 0.1 m travelled); its data would be one state repeated, not D4RL's medium data."""

# CleanRL's MuJoCo SAC settings (critic lr 1e-3) learn Hopper/Walker2d fastest per env step.
EXPERT_SAC = OnlineSACConfig(sac=SACConfig(critic_lr=1e-3))


class ExpertError(CombouError):
    pass


def _write_json(obj: dict, path: Path) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        json.dump(obj, f, indent=2, sort_keys=True)
    os.replace(tmp, path)


def save_expert(actor: TanhGaussianActor, card: dict, out_dir: Path, name: str) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_save(actor.state_dict(), out_dir / f"{name}.pt")
    _write_json(card, out_dir / f"{name}.json")


def expert_paths(env: str, directory: Optional[Path] = None) -> tuple[Path, Path]:
    name = short_name(resolve_env_id(env))
    d = Path(directory) if directory else SHIPPED_DIR
    return d / f"{name}.pt", d / f"{name}.json"


def load_expert(env: str, directory: Optional[Path] = None) -> tuple[TanhGaussianActor, dict]:
    """The expert actor for `env` (shipped unless `directory` is given) and its card."""
    pt, js = expert_paths(env, directory)
    if not pt.exists() or not js.exists():
        raise ExpertError(f"no expert for {env!r} at {pt}: train one with `combou expert train --env {env}`")
    card = json.loads(js.read_text())
    spec = env_spec(card["env_id"])
    hidden = tuple(card["config"]["sac"]["actor_hidden"])
    actor = TanhGaussianActor(spec.obs_dim, spec.act_dim, hidden, spec.action_low, spec.action_high)
    actor.load_state_dict(safe_load(pt))
    actor.eval()
    return actor, card


def expert_config(overrides: tuple[str, ...] = (), base: OnlineSACConfig = EXPERT_SAC) -> OnlineSACConfig:
    """`base` with `--set KEY=VALUE` overrides (keys as in the card's config: `start_steps`,
    `sac.actor_hidden`, ...), validated before anything runs."""
    from pipeline.config import check_types, parse_value, set_path

    d = base.to_dict()
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected KEY=VALUE, e.g. start_steps=1000")
        k, v = item.split("=", 1)
        if k.strip() == "total_steps":
            raise ConfigError("--set total_steps: use --steps")
        set_path(d, k.strip(), parse_value(v.strip()))
    try:
        return check_types(OnlineSACConfig.from_dict(d))
    except TypeError as e:
        raise ConfigError(f"config: {e}") from None


def config_overrides(cfg: OnlineSACConfig, base: OnlineSACConfig = EXPERT_SAC) -> list[str]:
    """The `--set` items that make `cfg` from `base` (total_steps aside: that is --steps)."""
    from pipeline.config import flatten

    mine, theirs = flatten(cfg.to_dict()), flatten(base.to_dict())
    return [f"{k}={json.dumps(v, separators=(',', ':'))}" for k, v in sorted(mine.items())
            if k != "total_steps" and v != theirs.get(k)]


def train_expert(
    env: str,
    steps: int,
    out_dir: Path,
    checkpoint: Path,
    seed: int = 0,
    final_eval_episodes: int = 20,
    log: Callable[[str], None] = print,
    cfg: OnlineSACConfig = EXPERT_SAC,
    should_stop: Optional[Callable[[], bool]] = None,
    matmul_precision: str = "auto",
) -> dict:
    """Train (resuming from `checkpoint` if present). After each evaluation that beats the best so
    far, the actor is re-evaluated on `final_eval_episodes` episodes and saved to `out_dir` with its card:
    a run stopped at any time leaves its best expert so far. Once `should_stop()` is true, training
    stops at the next episode end, checkpointed there."""
    env_id = resolve_env_id(env)
    cfg = cfg.replace(total_steps=steps)
    prec = precision.resolve(matmul_precision, "online_sac")
    with precision.matmul_precision(prec):
        return _train(env_id, steps, out_dir, checkpoint, seed, final_eval_episodes, log, cfg, prec, should_stop)


def _train(env_id, steps, out_dir, checkpoint, seed, final_eval_episodes, log, cfg, prec, should_stop=None) -> dict:
    run = OnlineRun(env_id, cfg, seed=seed, checkpoint=checkpoint)
    sets = "".join(f" --set {item}" for item in config_overrides(cfg))
    if run.resumed_from:
        log(f"resuming {env_id} expert from step {run.resumed_from}")
    name = short_name(env_id)
    card_path = out_dir / f"{name}.json"
    best = json.loads(card_path.read_text())["eval_return"] if card_path.exists() and run.resumed_from else -float("inf")
    card: dict = {}
    hold = int(os.environ.get("COMBOU_HOLD_AFTER_STEP", "0"))
    progress = _hold_at(hold, checkpoint.parent, should_stop) if hold else None
    for rec in run.run(progress, should_stop):
        log(f"{env_id} step {int(rec['step'])}: eval return {rec['eval/return']:.1f} "
            f"(normalized {rec.get('eval/normalized_score', float('nan')):.1f}), train return {rec['train/return']:.1f}")
        if rec["eval/return"] > best:
            with torch.random.fork_rng():  # card evaluations must not shift the training RNG stream
                full = evaluate(run.agent.actor, env_id, final_eval_episodes, seed=123_456)
                sampled = evaluate(run.agent.actor, env_id, final_eval_episodes, seed=654_321, deterministic=False)
            if full["eval/return"] > best:
                best = full["eval/return"]
                card = {
                    "env_id": env_id, "env_steps": int(rec["step"]), "seed": seed,
                    "eval_return": full["eval/return"], "eval_return_std": full["eval/return_std"],
                    "eval_normalized_score": full.get("eval/normalized_score"),
                    "eval_episodes": final_eval_episodes, "eval_policy": "deterministic (tanh of mean)",
                    "sampled_return": sampled["eval/return"], "sampled_return_std": sampled["eval/return_std"],
                    "config": cfg.to_dict(), "matmul_precision": prec,
                    "command": f"combou expert train --env {name} --steps {steps} --seed {seed}{sets}",
                    "torch": torch.__version__,
                }
                save_expert(run.agent.actor, card, out_dir, name)
                log(f"saved expert: return {best:.1f} over {final_eval_episodes} episodes -> {out_dir / name}.pt")
    if run.stopped:
        log(f"stopped at step {run.step}, checkpointed in {checkpoint}; rerun the same command to resume")
    return card


def forward_speed(actor: TanhGaussianActor, env_id: str, episodes: int, seed: int) -> float:
    """Mean forward velocity (the env's info["x_velocity"]) per step over `episodes` episodes of
    sampled actions."""
    import gymnasium as gym
    import numpy as np

    envs = gym.make_vec(env_id, num_envs=episodes, vectorization_mode="sync")
    try:
        obs, _ = envs.reset(seed=seed)
        running = np.ones(episodes, dtype=bool)
        total, steps = 0.0, 0
        while running.any():
            with torch.no_grad():
                act = actor.act(torch.as_tensor(obs, dtype=torch.float32), deterministic=False).numpy()
            obs, _, term, trunc, info = envs.step(act)
            total += float(np.sum(info["x_velocity"] * running))
            steps += int(running.sum())
            running &= ~(term | trunc)
    finally:
        envs.close()
    return total / max(steps, 1)


def train_medium(
    env: str,
    max_steps: int,
    out_dir: Path,
    checkpoint: Path,
    seed: int = 0,
    expert_dir: Optional[Path] = None,
    fraction: float = MEDIUM_FRACTION,
    tolerance: float = MEDIUM_TOLERANCE,
    min_speed: float = MEDIUM_MIN_SPEED,
    eval_every: int = 2_000,
    final_eval_episodes: int = 20,
    sampled_eval_episodes: int = 100,
    log: Callable[[str], None] = print,
    cfg: OnlineSACConfig = EXPERT_SAC,
) -> dict:
    """The expert's SAC, stopped near `fraction` of the expert card's return (the target).

    Every `eval_every` env steps whose quick evaluation is at least half the target, the actor is
    evaluated on `final_eval_episodes` episodes (and with sampled actions, as its data will be, on
    `sampled_eval_episodes`: a medium policy's returns vary more than an expert's, and the card's
    sampled return is what its data is checked against). A candidate slower than `min_speed` × the
    expert's forward velocity is passed over (MEDIUM_MIN_SPEED says why). The one nearest the target
    is saved to `out_dir` with its card and the record of the replay buffer so far (medium-replay).
    Training stops at the first candidate within `tolerance` of the target or above it, or at
    `max_steps`; the nearest one seen is kept, so the checkpoint just below the target wins over a
    jump far past it."""
    from .replay import record_buffer

    env_id = resolve_env_id(env)
    name = short_name(env_id)
    _, expert_card_path = expert_paths(env_id, expert_dir)
    if not expert_card_path.exists():
        raise ExpertError(f"no expert card at {expert_card_path}: the medium target is a share of its return")
    expert_card = json.loads(expert_card_path.read_text())
    target = fraction * expert_card["eval_return"]
    expert_actor, _ = load_expert(env_id, expert_dir)
    with torch.random.fork_rng():
        expert_speed = forward_speed(expert_actor, env_id, 5, seed=777)
    log(f"{env_id}: target return {target:.1f}, expert forward velocity {expert_speed:.2f}")
    cfg = cfg.replace(total_steps=max_steps, eval_every=eval_every)
    run = OnlineRun(env_id, cfg, seed=seed, checkpoint=checkpoint)
    if run.resumed_from:
        log(f"resuming {env_id} medium policy from step {run.resumed_from}")
    card_path = out_dir / f"{name}.json"
    best_gap = float("inf")
    if card_path.exists() and run.resumed_from:
        best_gap = abs(json.loads(card_path.read_text())["eval_return"] - target)
    card: dict = {}
    for rec in run.run():
        log(f"{env_id} step {int(rec['step'])}: eval return {rec['eval/return']:.1f} (target {target:.1f})")
        if rec["eval/return"] < 0.5 * target:
            continue
        with torch.random.fork_rng():  # card evaluations must not shift the training RNG stream
            full = evaluate(run.agent.actor, env_id, final_eval_episodes, seed=123_456)
            sampled = evaluate(run.agent.actor, env_id, sampled_eval_episodes, seed=654_321, deterministic=False)
            speed = forward_speed(run.agent.actor, env_id, 5, seed=777)
        gap = abs(full["eval/return"] - target)
        log(f"  {final_eval_episodes}-episode return {full['eval/return']:.1f}, sampled {sampled['eval/return']:.1f}, "
            f"forward velocity {speed:.2f}")
        if speed < min_speed * expert_speed:
            continue
        if gap < best_gap:
            best_gap = gap
            card = {
                "env_id": env_id, "level": "medium", "env_steps": int(rec["step"]), "seed": seed,
                "target_return": target, "target_fraction": fraction, "target_tolerance": tolerance,
                "forward_velocity": speed, "expert_forward_velocity": expert_speed, "min_speed_fraction": min_speed,
                "expert_eval_return": expert_card["eval_return"],
                "eval_return": full["eval/return"], "eval_return_std": full["eval/return_std"],
                "eval_normalized_score": full.get("eval/normalized_score"),
                "eval_episodes": final_eval_episodes, "eval_policy": "deterministic (tanh of mean)",
                "sampled_return": sampled["eval/return"], "sampled_return_std": sampled["eval/return_std"],
                "sampled_episodes": sampled_eval_episodes, "config": cfg.to_dict(),
                "command": f"combou expert medium --env {name} --max-steps {max_steps} --seed {seed}",
                "torch": torch.__version__,
            }
            out_dir.mkdir(parents=True, exist_ok=True)
            # the card is written last: the replay record and the policy it describes are in place first
            card["replay"] = record_buffer(run, out_dir / f"{name}-replay.npz")
            save_expert(run.agent.actor, card, out_dir, name)
            log(f"saved medium policy: return {full['eval/return']:.1f} at step {int(rec['step'])} -> {out_dir / name}.pt")
        if full["eval/return"] >= target * (1 - tolerance):
            break
    return card


def _hold_at(step: int, where: Path, should_stop: Optional[Callable[[], bool]]) -> Callable[[int, int], None]:
    """A test hook (COMBOU_HOLD_AFTER_STEP=N, as pipeline.stages' COMBOU_HOLD_AFTER_EPOCH): after env
    step N, write `held` beside the checkpoint and wait until a stop is asked for, so signal tests
    stop the training at a point they choose instead of after a sleep."""
    def progress(done: int, total: int) -> None:
        if done == step:
            (where / "held").write_text(str(os.getpid()))
            while not (should_stop and should_stop()):
                time.sleep(0.05)
    return progress
