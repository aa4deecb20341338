"""The ways of using unlabeled data U in COMBO, and the baselines they are compared with, declared as
data routing in one table.

Our reading of the paper (COMBOU, CS224R), one row per method; every column is a field, so another
reading or a new ablation is one more entry. The paper's five variants (`PAPER_VARIANTS`):

| variant | P trained on | R trained on       | U's rewards | critic batch (TD)   | push-down | push-up | rollout starts |
|---------|--------------|--------------------|-------------|---------------------|-----------|---------|----------------|
| b1      | L            | L                  | (U unused)  | ½ L, ½ model        | model     | L       | L              |
| b2      | L∪U          | L                  | R(s, a)     | ½ L, ¼ U, ¼ model   | model     | L∪U     | L∪U            |
| v1      | L∪U          | L                  | (U only P)  | ½ L, ½ model        | model     | L       | L              |
| v2 UDS  | L∪U          | L∪U, r = 0 on U    | 0           | ½ L, ¼ U, ¼ model   | model     | L∪U     | L∪U            |
| v3      | L∪U          | L                  | R(s, a)     | ½ L, ¼ U, ¼ model   | model∪U   | L       | L∪U            |

The baselines (`BASELINES`), the same trainer with other routing (`u_filter` and `learner` are the
two columns only they set; `to_dict` leaves a column at its default out, so the five rows above
serialize, and hash into artifact keys, exactly as before these columns existed):

| variant   | P, R, rollouts     | U's rewards | critic batch (TD)       | push-down | push-up | u_filter | learner |
|-----------|--------------------|-------------|-------------------------|-----------|---------|----------|---------|
| cql       | — (no model)       | (U unused)  | L                       | L         | L       | all      | combo   |
| cql_uds   | — (no model)       | 0           | ½ L, ½ U                | L∪U       | L∪U     | all      | combo   |
| cds_uds   | — (no model)       | 0           | ½ L, ½ U (CDS-kept)     | L∪U       | L∪U     | cds      | combo   |
| combo_cds | v2's (L∪U, L∪U r=0,| 0           | ½ L, ¼ U (CDS), ¼ model | model     | L∪U     | cds      | combo   |
|           |  starts L∪U)       |             |                         |           |         |          |         |
| bc        | — (no model)       | (U unused)  | L (the actor's batch)   | —         | —       | all      | bc      |

The filter's settings are configuration (`CDSConfig`, the pipeline's [cds] section), not columns.

The ablations (`ABLATIONS`) change one column of a paper row, the rollout starts, to tell apart the
two things b2, v2 and v3 do with U that b1 and v1 do not: put U's rows in the critic batch, and branch
rollouts from U's states (99% of L∪U's, so most model rows start there). On Walker2d every variant
that does both failed and both that do neither learned (results/README.md):

| variant    | as   | changed column          | U's rows in the critic batch | rollouts branch from U |
|------------|------|-------------------------|------------------------------|------------------------|
| v2_lstarts | v2   | rollout starts L        | yes (r = 0)                  | no                     |
| v1_ustarts | v1   | rollout starts L∪U      | no                           | yes                    |

Each reuses its paper row's dynamics and reward models (the same keys); only its policy is new.

A row with no model share in its critic batch has no dynamics model, reward model or rollouts: its
`dynamics_data`, `reward_data` and `rollout_starts` are empty, and its plan has no such stages.
Model-free CQL is COMBO with no model data: the critic batch is real data only, and the push-down
states are the batch's real states. `u_filter = "cds"`: U's rows enter the critic batch only where
the current critic rates them highly (`cds.py`, Conservative Data Sharing). `learner = "bc"`: no
critic at all; the actor is fit to L's actions (`bc.py`).

V3's formula in the paper is E_{(s,a)~L∪U}: Q is pushed down on U (pessimism about predicted rewards)
and pushed up on L only. B2 and V2 treat U as real data, so it is pushed up with L.

The push-down column is read only with `ComboConfig.push_down_states = "variant"`. The default,
"batch" (OfflineRL-Kit's `rho_s = "mix"`), pushes down at every state of the critic batch, so L's own
states are pushed down too; the push-up column holds either way. With "variant", v3 pushes Q(L) up
with nothing pushing down at L's states, and its critic ran away (results/README.md).
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Mapping, Sequence

from .errors import CombouError

SOURCES = ("L", "U", "model")
U_FILTERS = ("all", "cds")  # VariantSpec.u_filter
LEARNERS = ("combo", "bc")  # VariantSpec.learner


class VariantError(CombouError):
    pass


@dataclass(frozen=True)
class VariantSpec:
    name: str
    """Variant id used on the CLI and in tags."""
    description: str
    """One line for reports."""
    dynamics_data: tuple[str, ...]
    """Sources the dynamics model P is trained on; empty when the critic batch has no model share."""
    reward_data: tuple[str, ...]
    """Sources the reward model R is trained on (U with the rewards `u_rewards` gives it); empty when
    nothing needs R (no model share and U's rewards not predicted)."""
    u_rewards: str
    """What U's rewards are in COMBO: 'none' (U not in the critic's data), 'zero' or 'predicted' (by R)."""
    critic_batch: tuple[tuple[str, float], ...]
    """Share of each source in a critic minibatch (BC: the actor's minibatch); sums to 1."""
    push_down: tuple[str, ...]
    """Sources (parts of the minibatch) whose states the conservative term pushes Q down at."""
    push_up: tuple[str, ...]
    """Sources (parts of the minibatch) whose (s, a) the conservative term pushes Q up at."""
    rollout_starts: tuple[str, ...]
    """Real data model rollouts branch from; empty when the critic batch has no model share."""
    u_filter: str = "all"
    """Which of U's sampled rows enter the critic batch: 'all', or 'cds' (Conservative Data Sharing:
    only those the current critic rates at least as high as L's data; `cds.py`, `CDSConfig`)."""
    learner: str = "combo"
    """'combo' (the conservative actor-critic; with no model share, CQL) or 'bc' (behaviour cloning
    of the critic batch's actions, no critic: `bc.py`)."""

    def __post_init__(self):
        fr = dict(self.critic_batch)
        if not set(fr) <= set(SOURCES) or any(v < 0 for v in fr.values()):
            raise VariantError(f"variant {self.name}: critic_batch needs non-negative shares of {SOURCES}; got {fr}")
        if abs(sum(fr.values()) - 1.0) > 1e-6:
            raise VariantError(f"variant {self.name}: critic_batch shares must sum to 1; got {sum(fr.values())}")
        if self.learner not in LEARNERS:
            raise VariantError(f"variant {self.name}: learner must be one of {', '.join(LEARNERS)}; got {self.learner!r}")
        if self.u_filter not in U_FILTERS:
            raise VariantError(f"variant {self.name}: u_filter must be one of {', '.join(U_FILTERS)}; got {self.u_filter!r}")
        uses_model = fr.get("model", 0) > 0
        for field_name in ("dynamics_data", "rollout_starts"):
            srcs = getattr(self, field_name)
            if uses_model and (not srcs or not set(srcs) <= {"L", "U"}):
                raise VariantError(f"variant {self.name}: {field_name} must be a non-empty subset of L, U; got {srcs}")
            if not uses_model and srcs:
                raise VariantError(f"variant {self.name}: {field_name} must be empty with no model share in the "
                                   f"critic batch; got {srcs}")
        needs_r = uses_model or self.u_rewards == "predicted"
        if needs_r and not self.reward_data:
            raise VariantError(f"variant {self.name}: reward_data must include L (the only rewards there are)")
        if not needs_r and self.reward_data:
            raise VariantError(f"variant {self.name}: reward_data must be empty: nothing uses R (no model share, "
                               f"U's rewards not predicted); got {self.reward_data}")
        if self.reward_data:
            if not set(self.reward_data) <= {"L", "U"}:
                raise VariantError(f"variant {self.name}: reward_data must be a subset of L, U; got {self.reward_data}")
            if "L" not in self.reward_data:
                raise VariantError(f"variant {self.name}: reward_data must include L (the only rewards there are)")
        if self.u_rewards not in ("none", "zero", "predicted"):
            raise VariantError(f"variant {self.name}: u_rewards must be none, zero or predicted; got {self.u_rewards!r}")
        if "U" in self.reward_data and self.u_rewards != "zero":
            raise VariantError(f"variant {self.name}: R can train on U only with u_rewards = zero")
        if fr.get("U", 0) > 0 and self.u_rewards == "none":
            raise VariantError(f"variant {self.name}: U is in the critic batch but has no rewards (u_rewards = none)")
        if self.u_filter == "cds" and fr.get("U", 0) <= 0:
            raise VariantError(f"variant {self.name}: u_filter = cds filters U's rows, but U is not in the critic batch")
        if self.learner == "bc":
            if set(fr) != {"L"} or self.push_down or self.push_up or self.u_filter != "all":
                raise VariantError(f"variant {self.name}: learner = bc clones L's actions: critic_batch L only, "
                                   f"no push-down or push-up sources, u_filter all")
            return
        for field_name in ("push_down", "push_up"):
            srcs = getattr(self, field_name)
            missing = [s for s in srcs if fr.get(s, 0) <= 0]
            if not srcs or missing:
                raise VariantError(f"variant {self.name}: {field_name} sources {missing or srcs} are not in the critic batch")

    @property
    def batch_fractions(self) -> dict[str, float]:
        return {k: v for k, v in self.critic_batch if v > 0}

    @property
    def uses_model(self) -> bool:
        """A dynamics model, a reward model and rollouts: the critic batch has a model share."""
        return "model" in self.batch_fractions

    @property
    def policy_reads_unlabeled(self) -> bool:
        """Whether the policy stage reads U's rows: as critic-batch rows (they have rewards then, zero
        or predicted) or as rollout starts. The push sources are batch sources."""
        return self.u_rewards != "none" or "U" in self.batch_fractions or "U" in self.rollout_starts

    @property
    def uses_unlabeled(self) -> bool:
        """Whether any stage of the run reads U. One that does not (b1, cql, bc) is planned on a split
        of L alone: U's source and size are in none of its keys (pipeline/plan.py, plan_run)."""
        return self.policy_reads_unlabeled or "U" in self.dynamics_data or "U" in self.reward_data

    def to_dict(self) -> dict:
        """The routing as plain data (it enters train_combo's artifact key). Columns added after the
        first five rows (`u_filter`, `learner`) appear only when not at their defaults, so those rows'
        dicts, and keys, are what they were."""
        d = {"name": self.name, "dynamics_data": list(self.dynamics_data), "reward_data": list(self.reward_data),
             "u_rewards": self.u_rewards, "critic_batch": {k: v for k, v in self.critic_batch},
             "push_down": list(self.push_down), "push_up": list(self.push_up),
             "rollout_starts": list(self.rollout_starts)}
        for f in ("u_filter", "learner"):
            if getattr(self, f) != _DEFAULTS[f]:
                d[f] = getattr(self, f)
        return d

    @classmethod
    def from_dict(cls, d: Mapping, description: str = "") -> "VariantSpec":
        return cls(name=d["name"], description=description, dynamics_data=tuple(d["dynamics_data"]),
                   reward_data=tuple(d["reward_data"]), u_rewards=d["u_rewards"],
                   critic_batch=tuple((k, float(v)) for k, v in dict(d["critic_batch"]).items()),
                   push_down=tuple(d["push_down"]), push_up=tuple(d["push_up"]),
                   rollout_starts=tuple(d["rollout_starts"]), u_filter=d.get("u_filter", _DEFAULTS["u_filter"]),
                   learner=d.get("learner", _DEFAULTS["learner"]))


_DEFAULTS = {f.name: f.default for f in fields(VariantSpec) if f.name in ("u_filter", "learner")}
_HALF = (("L", 0.5), ("model", 0.5))
_QUARTERS = (("L", 0.5), ("U", 0.25), ("model", 0.25))
_REAL_HALVES = (("L", 0.5), ("U", 0.5))
_NO_MODEL: tuple[str, ...] = ()

VARIANTS: dict[str, VariantSpec] = {v.name: v for v in [
    VariantSpec("b1", "COMBO on L only", ("L",), ("L",), "none", _HALF, ("model",), ("L",), ("L",)),
    VariantSpec("b2", "naive reward prediction", ("L", "U"), ("L",), "predicted", _QUARTERS,
                ("model",), ("L", "U"), ("L", "U")),
    VariantSpec("v1", "U for dynamics only", ("L", "U"), ("L",), "none", _HALF, ("model",), ("L",), ("L",)),
    VariantSpec("v2", "UDS (zero reward on U)", ("L", "U"), ("L", "U"), "zero", _QUARTERS,
                ("model",), ("L", "U"), ("L", "U")),
    VariantSpec("v3", "reward prediction + pessimism on U", ("L", "U"), ("L",), "predicted", _QUARTERS,
                ("model", "U"), ("L",), ("L", "U")),
    # Baselines: the same trainer, other routing.
    VariantSpec("cql", "CQL on L (model-free)", _NO_MODEL, _NO_MODEL, "none", (("L", 1.0),), ("L",), ("L",),
                _NO_MODEL),
    VariantSpec("cql_uds", "CQL + UDS (model-free, zero reward on U)", _NO_MODEL, _NO_MODEL, "zero", _REAL_HALVES,
                ("L", "U"), ("L", "U"), _NO_MODEL),
    VariantSpec("cds_uds", "CDS + UDS (model-free, U kept by Q)", _NO_MODEL, _NO_MODEL, "zero", _REAL_HALVES,
                ("L", "U"), ("L", "U"), _NO_MODEL, u_filter="cds"),
    VariantSpec("combo_cds", "COMBO + CDS + UDS (U kept by Q)", ("L", "U"), ("L", "U"), "zero", _QUARTERS,
                ("model",), ("L", "U"), ("L", "U"), u_filter="cds"),
    VariantSpec("bc", "behaviour cloning on L", _NO_MODEL, _NO_MODEL, "none", (("L", 1.0),), (), (), _NO_MODEL,
                learner="bc"),
    # Ablations: a paper row with its rollout starts changed.
    VariantSpec("v1_ustarts", "U for dynamics and rollout starts (v1, rollouts from L∪U)", ("L", "U"), ("L",),
                "none", _HALF, ("model",), ("L",), ("L", "U")),
    VariantSpec("v2_lstarts", "UDS with rollouts from L only (v2, rollouts from L)", ("L", "U"), ("L", "U"),
                "zero", _QUARTERS, ("model",), ("L", "U"), ("L",)),
]}

PAPER_VARIANTS = ("b1", "b2", "v1", "v2", "v3")
"""The paper's five: `--variants all` (what a running study's command has always meant)."""
BASELINES = ("cql", "cql_uds", "cds_uds", "combo_cds", "bc")
"""The comparisons: `--variants baselines`."""
ABLATIONS = ("v1_ustarts", "v2_lstarts")
"""One column of a paper row changed (the rollout starts): `--variants ablations`."""
VARIANT_GROUPS = {"all": PAPER_VARIANTS, "baselines": BASELINES, "ablations": ABLATIONS}


def family(name: str) -> str:
    """The group a variant belongs to, for the `family` tag of its MLflow runs: paper, baseline or ablation."""
    return {**{v: "paper" for v in PAPER_VARIANTS}, **{v: "ablation" for v in ABLATIONS}}.get(name, "baseline")


def resolve_variants(names: Sequence[str]) -> list[str]:
    """Variant names and group names (`all`, `baselines`) -> variant names, in table order, each once."""
    wanted: set[str] = set()
    for n in names:
        key = n.lower()
        if key in VARIANT_GROUPS:
            wanted |= set(VARIANT_GROUPS[key])
        elif key in VARIANTS:
            wanted.add(key)
        else:
            groups = ", ".join(f"{g} ({' '.join(v)})" for g, v in VARIANT_GROUPS.items())
            raise VariantError(f"unknown variant {n!r}: choose from {', '.join(VARIANTS)}, or a group: {groups}")
    return [v for v in VARIANTS if v in wanted]


def get_variant(name: str) -> VariantSpec:
    try:
        return VARIANTS[name.lower()]
    except KeyError:
        raise VariantError(f"unknown variant {name!r}: choose from {', '.join(VARIANTS)}") from None
