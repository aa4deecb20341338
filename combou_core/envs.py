"""Environments: short names, D4RL reference returns, normalized score and termination functions.

Termination functions are derived from the gymnasium env's own healthy parameters (read off the
unwrapped env), so they agree with its `terminated` flag by construction; tests check that on real
rollouts.
"""

from __future__ import annotations

import functools
import warnings
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable, Optional

import gymnasium as gym

if TYPE_CHECKING:  # torch is imported where termination functions are made: `combou data list` needs none
    import torch

from .errors import CombouError

# Short names used on the CLI and in tags.
ENV_IDS = {"hopper": "Hopper-v5", "walker2d": "Walker2d-v5"}

# D4RL's reference returns (d4rl/infos.py: REF_MIN_SCORE, REF_MAX_SCORE of its random and expert
# policies) for the normalized score, for the four locomotion tasks D4RL scores (a user's imported
# halfcheetah or ant data is scored as D4RL scores it). Any other env is reported in returns.
REF_RETURNS = {
    "Hopper-v5": (-20.272305, 3234.3),
    "Walker2d-v5": (1.629008, 4592.3),
    "HalfCheetah-v5": (-280.178953, 12135.0),
    "Ant-v5": (-325.6, 3879.7),
}


class EnvError(CombouError):
    """Unknown env or an env the data does not fit."""


def resolve_env_id(name: str) -> str:
    """'hopper' -> 'Hopper-v5'; a registered gymnasium id passes through."""
    if name in ENV_IDS:
        return ENV_IDS[name]
    if name in gym.registry:
        env_spec(name)  # an env COMBO cannot run (discrete actions, image observations) fails here, by name
        return name
    raise EnvError(f"unknown env {name!r}: use one of {sorted(ENV_IDS)} or a registered gymnasium id")


def short_name(env_id: str) -> str:
    for k, v in ENV_IDS.items():
        if v == env_id:
            return k
    return env_id


def normalized_score(env_id: str, ret: float, refs: Optional[tuple[float, float]] = None) -> float:
    """D4RL normalized score 100·(R − R_random)/(R_expert − R_random)."""
    refs = refs or REF_RETURNS.get(env_id)
    if refs is None:
        raise EnvError(f"no reference returns for {env_id!r}: pass (random, expert) returns explicitly")
    lo, hi = refs
    return 100.0 * (ret - lo) / (hi - lo)


@dataclass(frozen=True)
class EnvSpec:
    env_id: str
    obs_dim: int
    act_dim: int
    action_low: tuple[float, ...]
    action_high: tuple[float, ...]
    max_episode_steps: Optional[int]


@functools.lru_cache(maxsize=None)  # an EnvSpec is frozen; making an env costs ~50 ms
def env_spec(env_id: str) -> EnvSpec:
    """The dimensions and action bounds of `env_id`; EnvError if its spaces are not flat Boxes (the
    dynamics model, the actor and the critic all take flat float vectors)."""
    try:
        env = gym.make(env_id)
    except Exception as e:  # noqa: BLE001 - a missing extra (Atari ROMs, box2d) or a broken registration
        detail = str(e).splitlines()[0] if str(e) else ""
        raise EnvError(f"env {env_id!r} cannot be made: {type(e).__name__}" + (f": {detail}" if detail else "")) from None
    try:
        obs_space, act_space = env.observation_space, env.action_space
        for what, space in (("observation", obs_space), ("action", act_space)):
            if not (isinstance(space, gym.spaces.Box) and len(space.shape) == 1):
                raise EnvError(f"env {env_id!r}: its {what} space is {space}; COMBO needs a flat Box (continuous "
                               f"vectors)")
        return EnvSpec(env_id, int(obs_space.shape[0]), int(act_space.shape[0]),
                       tuple(float(x) for x in act_space.low), tuple(float(x) for x in act_space.high),
                       env.spec.max_episode_steps if env.spec else None)
    finally:
        env.close()


TerminationFn = Callable[["torch.Tensor"], "torch.Tensor"]
# MuJoCo envs whose step() never sets `terminated` (only the time limit ends an episode).
NEVER_TERMINATE = ("HalfCheetahEnv", "SwimmerEnv")


def _within(x: torch.Tensor, lo: float, hi: float) -> torch.Tensor:
    return (x > lo) & (x < hi)  # strict, like gymnasium; NaN compares False, so NaN is unhealthy


def termination_fn(env_id: str) -> TerminationFn:
    """A function next_obs (B, obs_dim) -> terminated (B,) bool matching the env's `terminated`."""
    import torch

    env = gym.make(env_id)
    u = env.unwrapped
    env.close()
    name = type(u).__name__
    if name == "InvertedPendulumEnv":  # gymnasium hard-codes |angle| > 0.2 in step()
        return lambda s: ~(torch.isfinite(s).all(-1) & (s[..., 1].abs() <= 0.2))
    never = lambda s: torch.zeros(s.shape[:-1], dtype=torch.bool, device=s.device)  # noqa: E731
    if name in NEVER_TERMINATE:
        return never
    if name == "AntEnv":  # gymnasium: isfinite(state).all() and min_z <= z <= max_z, inclusive (obs[0] = z)
        lo, hi = u._healthy_z_range
        return lambda s: ~(torch.isfinite(s).all(-1) & (s[..., 0] >= lo) & (s[..., 0] <= hi))
    if not getattr(u, "_terminate_when_unhealthy", False) or not hasattr(u, "_healthy_z_range"):
        warnings.warn(f"{env_id}: no healthy parameters known; model rollouts never terminate", stacklevel=2)
        return never
    if not getattr(u, "_exclude_current_positions_from_observation", True):
        raise EnvError(f"{env_id}: termination needs observations without the x position")
    z_lo, z_hi = u._healthy_z_range
    angle = getattr(u, "_healthy_angle_range", None)
    state = getattr(u, "_healthy_state_range", None)

    def terminated(s: torch.Tensor) -> torch.Tensor:
        # Observation layout of the MuJoCo locomotion envs: obs[0] = z (qpos[1]), obs[1] = torso angle
        # (qpos[2]); state_vector()[2:] = obs[1:].
        healthy = _within(s[..., 0], z_lo, z_hi)
        if angle is not None:
            healthy &= _within(s[..., 1], *angle)
        if state is not None:
            healthy &= _within(s[..., 1:], *state).all(-1)
        return ~healthy

    return terminated
