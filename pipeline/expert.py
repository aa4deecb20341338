"""Expert policies: train with the core's online SAC, save as a small state_dict plus a JSON card, load.

Shipped experts live in `pipeline/experts/<env>.pt` + `<env>.json`. The card records the training
config, the command that made it, env steps, and the evaluated return and normalized score.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Callable, Optional

import torch

from combou_core.checkpoint import atomic_save, safe_load
from combou_core.errors import CombouError
from combou_core.config import OnlineSACConfig, SACConfig
from combou_core.envs import env_spec, resolve_env_id, short_name
from combou_core.evaluation import evaluate
from combou_core.nets import TanhGaussianActor
from combou_core.online import OnlineRun
from combou_core import precision

SHIPPED_DIR = Path(__file__).parent / "experts"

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


def train_expert(
    env: str,
    steps: int,
    out_dir: Path,
    checkpoint: Path,
    seed: int = 0,
    final_eval_episodes: int = 20,
    log: Callable[[str], None] = print,
    cfg: OnlineSACConfig = EXPERT_SAC,
    matmul_precision: str = "auto",
) -> dict:
    """Train (resuming from `checkpoint` if present). After each evaluation that beats the best so
    far, the actor is re-evaluated on `final_eval_episodes` episodes and saved to `out_dir` with its card:
    a run stopped at any time leaves its best expert so far."""
    env_id = resolve_env_id(env)
    cfg = cfg.replace(total_steps=steps)
    prec = precision.resolve(matmul_precision, "online_sac")
    with precision.matmul_precision(prec):
        return _train(env_id, steps, out_dir, checkpoint, seed, final_eval_episodes, log, cfg, prec)


def _train(env_id, steps, out_dir, checkpoint, seed, final_eval_episodes, log, cfg, prec) -> dict:
    run = OnlineRun(env_id, cfg, seed=seed, checkpoint=checkpoint)
    if run.resumed_from:
        log(f"resuming {env_id} expert from step {run.resumed_from}")
    name = short_name(env_id)
    card_path = out_dir / f"{name}.json"
    best = json.loads(card_path.read_text())["eval_return"] if card_path.exists() and run.resumed_from else -float("inf")
    card: dict = {}
    for rec in run.run():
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
                    "command": f"combou expert train --env {name} --steps {steps} --seed {seed}",
                    "torch": torch.__version__,
                }
                save_expert(run.agent.actor, card, out_dir, name)
                log(f"saved expert: return {best:.1f} over {final_eval_episodes} episodes -> {out_dir / name}.pt")
    return card
