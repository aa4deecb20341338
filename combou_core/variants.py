"""The five ways of using unlabeled data U in COMBO, declared as data routing in one table.

Our reading of the paper (COMBOU, CS224R), one row per variant; every column is a field, so another
reading or a new ablation is one more entry:

| variant | P trained on | R trained on       | U's rewards | critic batch (TD)   | push-down | push-up | rollout starts |
|---------|--------------|--------------------|-------------|---------------------|-----------|---------|----------------|
| b1      | L            | L                  | (U unused)  | ½ L, ½ model        | model     | L       | L              |
| b2      | L∪U          | L                  | R(s, a)     | ½ L, ¼ U, ¼ model   | model     | L∪U     | L∪U            |
| v1      | L∪U          | L                  | (U only P)  | ½ L, ½ model        | model     | L       | L              |
| v2 UDS  | L∪U          | L∪U, r = 0 on U    | 0           | ½ L, ¼ U, ¼ model   | model     | L∪U     | L∪U            |
| v3      | L∪U          | L                  | R(s, a)     | ½ L, ¼ U, ¼ model   | model∪U   | L       | L∪U            |

V3's formula in the paper is E_{(s,a)~L∪U}: Q is pushed down on U (pessimism about predicted rewards)
and pushed up on L only. B2 and V2 treat U as real data, so it is pushed up with L.

The push-down column is read only with `ComboConfig.push_down_states = "variant"`. The default,
"batch" (OfflineRL-Kit's `rho_s = "mix"`), pushes down at every state of the critic batch, so L's own
states are pushed down too; the push-up column holds either way. With "variant", v3 pushes Q(L) up
with nothing pushing down at L's states, and its critic ran away (results/README.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

from .errors import CombouError

SOURCES = ("L", "U", "model")


class VariantError(CombouError):
    pass


@dataclass(frozen=True)
class VariantSpec:
    name: str
    """Variant id used on the CLI and in tags."""
    description: str
    """One line for reports."""
    dynamics_data: tuple[str, ...]
    """Sources the dynamics model P is trained on."""
    reward_data: tuple[str, ...]
    """Sources the reward model R is trained on (U with the rewards `u_rewards` gives it)."""
    u_rewards: str
    """What U's rewards are in COMBO: 'none' (U not in the critic's data), 'zero' or 'predicted' (by R)."""
    critic_batch: tuple[tuple[str, float], ...]
    """Share of each source in a critic minibatch; sums to 1."""
    push_down: tuple[str, ...]
    """Sources (parts of the minibatch) whose states the conservative term pushes Q down at."""
    push_up: tuple[str, ...]
    """Sources (parts of the minibatch) whose (s, a) the conservative term pushes Q up at."""
    rollout_starts: tuple[str, ...]
    """Real data model rollouts branch from."""

    def __post_init__(self):
        for field_name in ("dynamics_data", "reward_data", "rollout_starts"):
            srcs = getattr(self, field_name)
            if not srcs or not set(srcs) <= {"L", "U"}:
                raise VariantError(f"variant {self.name}: {field_name} must be a non-empty subset of L, U; got {srcs}")
        if "L" not in self.reward_data:
            raise VariantError(f"variant {self.name}: reward_data must include L (the only rewards there are)")
        if self.u_rewards not in ("none", "zero", "predicted"):
            raise VariantError(f"variant {self.name}: u_rewards must be none, zero or predicted; got {self.u_rewards!r}")
        if "U" in self.reward_data and self.u_rewards != "zero":
            raise VariantError(f"variant {self.name}: R can train on U only with u_rewards = zero")
        fr = dict(self.critic_batch)
        if not set(fr) <= set(SOURCES) or any(v < 0 for v in fr.values()):
            raise VariantError(f"variant {self.name}: critic_batch needs non-negative shares of {SOURCES}; got {fr}")
        if abs(sum(fr.values()) - 1.0) > 1e-6:
            raise VariantError(f"variant {self.name}: critic_batch shares must sum to 1; got {sum(fr.values())}")
        if fr.get("U", 0) > 0 and self.u_rewards == "none":
            raise VariantError(f"variant {self.name}: U is in the critic batch but has no rewards (u_rewards = none)")
        for field_name in ("push_down", "push_up"):
            srcs = getattr(self, field_name)
            missing = [s for s in srcs if fr.get(s, 0) <= 0]
            if not srcs or missing:
                raise VariantError(f"variant {self.name}: {field_name} sources {missing or srcs} are not in the critic batch")

    @property
    def batch_fractions(self) -> dict[str, float]:
        return {k: v for k, v in self.critic_batch if v > 0}

    @property
    def uses_unlabeled(self) -> bool:
        return "U" in self.dynamics_data or "U" in self.batch_fractions

    def to_dict(self) -> dict:
        return {"name": self.name, "dynamics_data": list(self.dynamics_data), "reward_data": list(self.reward_data),
                "u_rewards": self.u_rewards, "critic_batch": {k: v for k, v in self.critic_batch},
                "push_down": list(self.push_down), "push_up": list(self.push_up),
                "rollout_starts": list(self.rollout_starts)}

    @classmethod
    def from_dict(cls, d: Mapping, description: str = "") -> "VariantSpec":
        return cls(name=d["name"], description=description, dynamics_data=tuple(d["dynamics_data"]),
                   reward_data=tuple(d["reward_data"]), u_rewards=d["u_rewards"],
                   critic_batch=tuple((k, float(v)) for k, v in dict(d["critic_batch"]).items()),
                   push_down=tuple(d["push_down"]), push_up=tuple(d["push_up"]),
                   rollout_starts=tuple(d["rollout_starts"]))


_HALF = (("L", 0.5), ("model", 0.5))
_QUARTERS = (("L", 0.5), ("U", 0.25), ("model", 0.25))

VARIANTS: dict[str, VariantSpec] = {v.name: v for v in [
    VariantSpec("b1", "COMBO on L only", ("L",), ("L",), "none", _HALF, ("model",), ("L",), ("L",)),
    VariantSpec("b2", "naive reward prediction", ("L", "U"), ("L",), "predicted", _QUARTERS,
                ("model",), ("L", "U"), ("L", "U")),
    VariantSpec("v1", "U for dynamics only", ("L", "U"), ("L",), "none", _HALF, ("model",), ("L",), ("L",)),
    VariantSpec("v2", "UDS (zero reward on U)", ("L", "U"), ("L", "U"), "zero", _QUARTERS,
                ("model",), ("L", "U"), ("L", "U")),
    VariantSpec("v3", "reward prediction + pessimism on U", ("L", "U"), ("L",), "predicted", _QUARTERS,
                ("model", "U"), ("L",), ("L", "U")),
]}


def get_variant(name: str) -> VariantSpec:
    try:
        return VARIANTS[name.lower()]
    except KeyError:
        raise VariantError(f"unknown variant {name!r}: choose from {', '.join(VARIANTS)}") from None
