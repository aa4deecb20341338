"""Collect datasets in the gymnasium env: a uniform random policy, an expert's or a medium policy's
sampled actions, medium + expert episodes (medium-expert), or the medium policy's replay buffer
(medium-replay, rebuilt by `pipeline.replay`).

Rollouts run in a synchronous vector env with SAME_STEP autoreset: the step that ends an episode
returns the reset observation and puts the true final observation in infos["final_obs"], so every
transition gets its real next observation and none is a reset artefact (the default NEXT_STEP mode
would insert a dummy step after each done).

The file lays episodes out contiguously, in the order they finished. Collection stops once finished
episodes hold at least n transitions; the episode that crosses n is cut and ends the data without a
done flag. Episodes still running at that point are discarded.
"""

from __future__ import annotations

import json
import sys
from typing import Callable, Optional

import gymnasium as gym
import numpy as np
import torch
from tqdm import tqdm

from combou_core.envs import env_spec, resolve_env_id, short_name
from pipeline.dataset import DataError, Dataset, recorded_episode_stats, return_stats, validate_dataset
from pipeline.expert import expert_paths, load_expert
from pipeline.store import file_digest

NUM_ENVS = 8
Policy = Callable[[np.ndarray], np.ndarray]  # (E, obs_dim) float64 -> (E, act_dim)


def _check_n(n: int) -> None:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n <= 0:
        raise DataError(f"transition count must be a positive integer, got {n!r}")


def _versions() -> dict:
    import mujoco

    return {"gymnasium": gym.__version__, "mujoco": mujoco.__version__, "numpy": np.__version__}


def collect(env_id: str, n: int, seed: int, policy: Policy, progress: bool = True, num_envs: int = NUM_ENVS,
            desc: str = "collect") -> tuple[dict[str, np.ndarray], dict]:
    """Roll `policy` out until finished episodes hold >= n transitions; return the first n rows (whole
    episodes in finishing order, the last one cut) and the episode stats tracked while collecting."""
    envs = gym.make_vec(env_id, num_envs=num_envs, vectorization_mode="sync",
                        vector_kwargs={"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP})
    steps: dict[str, list] = {k: [] for k in ("obs", "act", "rew", "next", "term", "trunc")}
    ep_len = np.zeros(num_envs, dtype=np.int64)
    ep_ret = np.zeros(num_envs, dtype=np.float64)
    finished: list[tuple[int, int, int, float]] = []  # (end step, env, length, return), in finishing order
    done_rows = 0
    bar = tqdm(total=n, desc=desc, unit="step", disable=not (progress and sys.stderr.isatty()))
    try:
        obs, _ = envs.reset(seed=seed)
        t = 0
        while done_rows < n:
            act = np.asarray(policy(obs), dtype=np.float32)
            nxt, rew, term, trunc, infos = envs.step(act)
            true_next = np.array(nxt, dtype=np.float64, copy=True)
            if "final_obs" in infos:
                for i in np.flatnonzero(infos["_final_obs"]):
                    true_next[i] = infos["final_obs"][i]
            for k, v in zip(steps, (obs, act, rew, true_next, term, trunc)):
                steps[k].append(np.asarray(v))
            ep_len += 1
            ep_ret += rew
            for i in np.flatnonzero(term | trunc):
                finished.append((t, int(i), int(ep_len[i]), float(ep_ret[i])))
                done_rows += int(ep_len[i])
                bar.update(min(int(ep_len[i]), n - bar.n))
                ep_len[i], ep_ret[i] = 0, 0.0
            obs = nxt
            t += 1
    finally:
        bar.close()
        envs.close()

    # (T, E, ...) -> each finished episode's rows, concatenated in finishing order.
    stacked = {k: np.stack(v) for k, v in steps.items()}
    rows_t, rows_e = [], []
    for end, env, length, _ in finished:
        rows_t.append(np.arange(end - length + 1, end + 1))
        rows_e.append(np.full(length, env))
    ti, ei = np.concatenate(rows_t)[:n], np.concatenate(rows_e)[:n]
    arrays = {
        "observations": stacked["obs"][ti, ei], "actions": stacked["act"][ti, ei],
        "rewards": stacked["rew"][ti, ei], "next_observations": stacked["next"][ti, ei],
        "terminals": stacked["term"][ti, ei], "timeouts": stacked["trunc"][ti, ei],
    }
    # Stats from the per-episode sums kept while stepping (a check on the stored rewards and flags).
    kept, total = [], 0
    for _, _, length, ret in finished:
        kept.append((min(length, n - total), length, ret))
        total += length
        if total >= n:
            break
    complete = [(length, ret) for used, length, ret in kept if used == length]
    stats = {
        "episodes": len(kept), "complete_episodes": len(complete),
        "episode_length_mean": float(np.mean([c[0] for c in complete])) if complete else None,
        **return_stats(np.array([c[1] for c in complete])),
    }
    return arrays, stats


def _dataset(env_id: str, arrays: dict, stats: Optional[dict], source: str, policy: dict, provenance: dict) -> Dataset:
    """The Dataset, validated; `stats` None: the episode stats are computed from its rows."""
    validate_dataset(arrays, env_id, f"generated {source} data", require_rewards=True)
    ds = Dataset(**arrays, env_id=env_id, role="labeled", source=source, provenance=provenance,
                 policy=policy, episode_stats=stats or {})
    if stats is None:
        ds.episode_stats = recorded_episode_stats(ds)
    return ds


def generate_random(env: str, n: int, seed: int = 0, progress: bool = True) -> Dataset:
    """n transitions of the uniform random policy (actions from numpy default_rng(seed))."""
    env_id = resolve_env_id(env)
    _check_n(n)
    spec = env_spec(env_id)
    low, high = np.asarray(spec.action_low), np.asarray(spec.action_high)
    rng = np.random.default_rng(seed)
    arrays, stats = collect(env_id, n, seed, lambda o: rng.uniform(low, high, size=(len(o), len(low))),
                            progress, desc=f"{env_id} random")
    prov = {"generator": "random", "env_id": env_id, "n": n, "seed": seed, "num_envs": NUM_ENVS, **_versions()}
    return _dataset(env_id, arrays, stats, "random", {"kind": "uniform random"}, prov)


def generate_policy(env: str, n: int, seed: int = 0, directory=None, progress: bool = True,
                    kind: str = "expert") -> Dataset:
    """n transitions of a shipped policy's sampled (not deterministic) actions, as D4RL's expert and
    medium sets: `kind` "expert" (pipeline/experts/) or "medium" (pipeline/experts/medium/), or the
    policy in `directory`."""
    from pipeline.expert import MEDIUM_DIR

    env_id = resolve_env_id(env)
    _check_n(n)
    directory = directory if directory is not None else (MEDIUM_DIR if kind == "medium" else None)
    # A private torch RNG stream: seeded sampling, and the caller's global stream is left untouched
    # (building the actor before loading its weights draws from it too).
    with torch.random.fork_rng(devices=[]):
        actor, card = load_expert(env_id, directory)
        if card.get("env_id") != env_id:
            raise DataError(f"{kind} card is for {card.get('env_id')!r}, not {env_id!r}")

        def policy(obs: np.ndarray) -> np.ndarray:
            return actor.act(torch.as_tensor(obs, dtype=torch.float32), deterministic=False).numpy()

        torch.manual_seed(seed)
        arrays, stats = collect(env_id, n, seed, policy, progress, desc=f"{env_id} {kind}")
    pt, _ = expert_paths(env_id, directory)
    info = {"kind": kind, "deterministic": False, "file": str(pt), "sha256": file_digest(pt),
            **{k: card.get(k) for k in ("env_steps", "seed", "eval_return", "sampled_return", "command")}}
    prov = {"generator": kind, "env_id": env_id, "n": n, "seed": seed, "num_envs": NUM_ENVS,
            "torch": torch.__version__, **_versions()}
    return _dataset(env_id, arrays, stats, kind, info, prov)


def generate_expert(env: str, n: int, seed: int = 0, expert_dir=None, progress: bool = True) -> Dataset:
    """n transitions of the expert's sampled (not deterministic) actions, as D4RL's expert sets."""
    return generate_policy(env, n, seed, expert_dir, progress, kind="expert")


def generate_medium_expert(env: str, n: int, seed: int = 0, progress: bool = True) -> Dataset:
    """D4RL's medium-expert: n // 2 medium transitions, then n - n // 2 expert ones, all with rewards.
    The medium part's last (cut) episode ends with a timeout flag, so the two never merge."""
    med = generate_policy(env, n // 2, seed, progress=progress, kind="medium")
    exp = generate_policy(env, n - n // 2, seed, progress=progress, kind="expert")
    timeouts = med.timeouts.copy()
    timeouts[-1] |= not med.terminals[-1]
    arrays = {k: np.concatenate([getattr(med, k), getattr(exp, k)])
              for k in ("observations", "actions", "rewards", "next_observations", "terminals")}
    arrays["timeouts"] = np.concatenate([timeouts, exp.timeouts])
    prov = {"generator": "medium-expert", "env_id": med.env_id, "n": n, "seed": seed,
            "parts": {"medium": med.provenance, "expert": exp.provenance}}
    return _dataset(med.env_id, arrays, None, "medium-expert",
                    {"kind": "medium-expert", "medium": med.policy, "expert": exp.policy}, prov)


def generate_medium_replay(env: str) -> Dataset:
    """The shipped medium policy's replay buffer: every transition its SAC run collected up to the
    medium checkpoint, in time order (uniform-random warm-up steps first); the last episode is cut."""
    from pipeline.expert import MEDIUM_DIR
    from pipeline.replay import replay_buffer

    env_id = resolve_env_id(env)
    pt, card_path = expert_paths(env_id, MEDIUM_DIR)
    path = medium_replay_path(env_id)
    if not path.exists() or not card_path.exists():
        raise DataError(f"no medium-replay record for {env_id} at {path}: train one with "
                        f"`combou expert medium --env {short_name(env_id)}`")
    card = json.loads(card_path.read_text())
    arrays = replay_buffer(path, env_id)
    if len(arrays["actions"]) != card.get("replay", {}).get("transitions"):  # both are written by one run
        raise DataError(f"{path.name} holds {len(arrays['actions'])} transitions, its medium card says "
                        f"{card.get('replay', {}).get('transitions')}: rerun `combou expert medium --env {short_name(env_id)}`")
    info = {"kind": "medium-replay", "file": str(path), "sha256": file_digest(path), "policy_sha256": file_digest(pt),
            **{k: card.get(k) for k in ("env_steps", "seed", "eval_return", "sampled_return", "command")}}
    prov = {"generator": "medium-replay", "env_id": env_id, "n": len(arrays["actions"]), **_versions()}
    return _dataset(env_id, arrays, None, "medium-replay", info, prov)


def medium_replay_path(env: str):
    from pipeline.expert import MEDIUM_DIR

    return MEDIUM_DIR / f"{short_name(resolve_env_id(env))}-replay.npz"
