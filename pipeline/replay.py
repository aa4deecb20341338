"""Medium-replay data: the replay buffer of the medium policy's SAC run, stored as its actions only.

MuJoCo is deterministic, and every episode of an online run starts from `env.reset(seed=
episode_seed(seed, k))`, so a buffer is fully given by the run's seed, its actions and its episode
lengths. `record_buffer` writes those (float32 actions: 12 bytes a Hopper step, ~20x smaller than the
transitions) and checks on the spot that replaying them rebuilds the buffer bit for bit;
`replay_buffer` rebuilds the transitions, and refuses (one line) when the replayed rewards drift from
the recorded ones by more than `RETURN_TOLERANCE` (another MuJoCo build, say). The file holds only
numeric arrays and is read with `allow_pickle=False`.
"""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np

from combou_core.online import OnlineRun, episode_seed
from pipeline.dataset import DataError

RETURN_TOLERANCE = 1e-3
"""Largest relative gap allowed between a replayed episode's return and the recorded one."""


def _episode_lengths(obs: np.ndarray, next_obs: np.ndarray, done: np.ndarray) -> np.ndarray:
    """Episode boundaries of a time-ordered buffer: a terminal, or a next obs that is not the next
    row's obs (a time-limit reset). The last episode may be cut."""
    n = len(obs)
    ends = done[:-1].astype(bool) | np.any(next_obs[:-1] != obs[1:], axis=1)
    cuts = np.flatnonzero(ends) + 1
    bounds = np.concatenate([[0], cuts, [n]])
    return np.diff(bounds)


def record_buffer(run: OnlineRun, path: Path) -> dict:
    """Write `run`'s replay buffer so far (it must not have wrapped) as actions + episode lengths;
    verify that replaying it gives the same transitions. Returns a summary for the policy card."""
    buf = run.buffer
    n = buf.size
    if n != run.step:
        raise DataError(f"replay buffer holds {n} of {run.step} steps (it wrapped): raise buffer_size")
    obs, act = buf.obs[:n].numpy(), buf.act[:n].numpy()
    rew, next_obs, done = buf.rew[:n].numpy(), buf.next_obs[:n].numpy(), buf.done[:n].numpy()
    lengths = _episode_lengths(obs, next_obs, done)
    returns = np.add.reduceat(rew.astype(np.float64), np.concatenate([[0], np.cumsum(lengths)[:-1]]))
    tmp = path.with_name(f".{path.name}.tmp.npz")
    np.savez_compressed(tmp, env_id=np.array(run.env_id), seed=np.array(run.seed), actions=act,
                        episode_lengths=lengths.astype(np.int64), episode_returns=returns)
    arrays = replay_buffer(tmp, run.env_id)
    for k, v in (("observations", obs), ("actions", act), ("rewards", rew), ("next_observations", next_obs)):
        if not np.array_equal(arrays[k], v):
            tmp.unlink()
            raise DataError(f"replaying the recorded actions does not rebuild the buffer's {k}")
    tmp.replace(path)
    return {"file": path.name, "transitions": int(n), "episodes": int(len(lengths)),
            "bytes": path.stat().st_size}


def replay_buffer(path: Path, env_id: str) -> dict[str, np.ndarray]:
    """The recorded buffer's transitions (D4RL arrays, time-ordered; the last episode may be cut)."""
    with np.load(path, allow_pickle=False) as z:
        rec_env, seed = str(z["env_id"]), int(z["seed"])
        actions, lengths, returns = z["actions"], z["episode_lengths"], z["episode_returns"]
    if rec_env != env_id:
        raise DataError(f"{path.name} is the replay buffer of {rec_env}, not {env_id}")
    n = int(lengths.sum())
    obs_dim = gym.make(env_id).observation_space.shape[0]
    out = {"observations": np.empty((n, obs_dim), np.float32), "actions": actions,
           "rewards": np.empty(n, np.float32), "next_observations": np.empty((n, obs_dim), np.float32),
           "terminals": np.zeros(n, bool), "timeouts": np.zeros(n, bool)}
    env = gym.make(env_id)
    i = 0
    try:
        for k, length in enumerate(lengths):
            o, _ = env.reset(seed=episode_seed(seed, k))
            start = i
            for _ in range(length):
                nxt, r, term, trunc, _ = env.step(actions[i])
                out["observations"][i], out["rewards"][i], out["next_observations"][i] = o, r, nxt
                out["terminals"][i], out["timeouts"][i] = term, trunc
                o, i = nxt, i + 1
            got = float(out["rewards"][start:i].astype(np.float64).sum())
            if abs(got - returns[k]) > RETURN_TOLERANCE * max(1.0, abs(returns[k])):
                raise DataError(f"{path.name}: replayed episode {k} returns {got:.3f}, recorded {returns[k]:.3f} "
                                "(another MuJoCo build?); the medium-replay data cannot be rebuilt here")
    finally:
        env.close()
    return out
