"""The plan of one run: every stage call an (env, variant, seed) run makes, with its key, before
anything runs.

A run's plan holds only the stages its variant reads: no dynamics model for a variant whose critic
batch has no model share, no reward model unless rollouts or U's labels need one. Nor does a stage
read more data than it uses: one that reads no U (b1's every stage, any R[L], v1's policy) takes a
split of L alone, so U's source and size are not in its key. `render` (videos of
the final policy) is planned only with `render.enabled`.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Iterator, Optional

from combou_core import precision
from combou_core.envs import resolve_env_id, short_name
from combou_core.errors import CombouError
from combou_core.variants import VariantSpec

from .config import PipelineConfig
from .dataset import DATASET_STAGE
from .expert import expert_paths
from .stages import FINAL_STAGES, POLICY_STAGES, TRAINING_STAGES, StageCall
from .store import ArtifactStore, file_digest


def policy_call(calls: dict[str, "StageCall"]) -> "StageCall":
    """The call in a plan (`plan_run`) that trains the run's policy."""
    return next(calls[s] for s in POLICY_STAGES if s in calls)


GENERATED_SOURCES = ("expert", "random", "medium", "medium-replay", "medium-expert")
"""Data sources made here (D4RL's kinds); any other source name is a stored dataset id."""


def _policy_digest(env_id: str, directory: Optional[Path], what: str, train: str) -> str:
    pt, _ = expert_paths(env_id, directory)
    if not pt.exists():
        raise CombouError(f"no {what} for {env_id} at {pt}: train one with "
                          f"`combou expert {train} --env {short_name(env_id)}` or use a dataset id")
    return file_digest(pt)  # another policy is another dataset


def generation_call(env_id: str, kind: str, n: int, seed: int, expert_dir: Optional[str] = None) -> StageCall:
    """Generate n transitions with the random policy, an expert (the shipped one unless `expert_dir`),
    the shipped medium policy, or both (medium-expert); or rebuild the medium policy's replay buffer
    (medium-replay: always the whole buffer, whatever n; the split draws from it). `combou data
    generate` and the pipeline share this call, so they share the artifact."""
    from .expert import MEDIUM_DIR

    cfg: dict[str, Any] = {"env": env_id, "kind": kind, "n": n, "seed": seed}
    if kind == "expert":
        cfg["expert_sha256"] = _policy_digest(env_id, Path(expert_dir) if expert_dir else None, "expert", "train")
        if expert_dir:
            cfg["expert_dir"] = str(Path(expert_dir).resolve())
    elif kind in ("medium", "medium-expert"):
        cfg["medium_sha256"] = _policy_digest(env_id, MEDIUM_DIR, "medium policy", "medium")
        if kind == "medium-expert":
            cfg["expert_sha256"] = _policy_digest(env_id, None, "expert", "train")
    elif kind == "medium-replay":
        from .generate import medium_replay_path

        _policy_digest(env_id, MEDIUM_DIR, "medium policy", "medium")
        path = medium_replay_path(env_id)
        if not path.exists():
            raise CombouError(f"no medium-replay record for {env_id} at {path}: "
                              f"`combou expert medium --env {short_name(env_id)}` writes it")
        size = medium_replay_size(env_id)
        if n > size:
            raise CombouError(f"medium-replay for {env_id} holds {size} transitions (the medium policy's replay "
                              f"buffer), {n} asked")
        cfg = {"env": env_id, "kind": kind, "n": size, "replay_sha256": file_digest(path)}
        return StageCall(DATASET_STAGE, cfg, label=f"{short_name(env_id)}-{kind}-{size}")
    elif kind != "random":
        raise CombouError(f"unknown data kind {kind!r}: choose from {', '.join(GENERATED_SOURCES)}")
    return StageCall(DATASET_STAGE, cfg, label=f"{short_name(env_id)}-{kind}-{n}-s{seed}")


def medium_replay_size(env_id: str) -> int:
    """Transitions in the shipped medium-replay record (its card says; the record itself is the check)."""
    from .expert import MEDIUM_DIR

    _, card = expert_paths(env_id, MEDIUM_DIR)
    if not card.exists():
        raise CombouError(f"no medium policy for {env_id} at {card}: train one with "
                          f"`combou expert medium --env {short_name(env_id)}`")
    return int(json.loads(card.read_text())["replay"]["transitions"])


def dataset_call(source: str, env_id: str, n: int, seed: int, store: ArtifactStore, role: str) -> StageCall:
    """A generated source (GENERATED_SOURCES) -> a generation call; anything else is a stored dataset
    id (checked now)."""
    if source in GENERATED_SOURCES:
        try:
            return generation_call(env_id, source, n, seed)
        except CombouError as e:
            raise CombouError(f"data.{role}_source {source} with data.n_{role} {n}: {e}") from None
    try:
        art = store.find(DATASET_STAGE, source)
    except KeyError as e:  # a typo of a source name lands here too: name both kinds
        raise CombouError(f"data.{role}_source {source!r}: not a generated source ({', '.join(GENERATED_SOURCES)}) "
                          f"and {e.args[0]} (`combou data list` lists the stored ones)") from None
    info = art.manifest.get("metrics", {})
    if info.get("env_id") not in (None, env_id):
        raise CombouError(f"dataset {source} is for {info['env_id']}, not {env_id}")
    if info.get("transitions", n) < n:
        raise CombouError(f"dataset {source} has {info['transitions']} transitions, {n} asked")
    if role == "labeled" and info.get("has_rewards") is False:
        raise CombouError(f"dataset {source} has no rewards: it cannot be the labeled source")
    return StageCall(DATASET_STAGE, dict(art.manifest.get("config", {})), label=art.manifest.get("name", source),
                     fixed_key=art.key)


def final_eval_seed(run_seed: int) -> int:
    """The seed of a run's final evaluation (its episode i: seed + i), apart from every training seed."""
    return 1_000_000 + run_seed


def plan_run(cfg: PipelineConfig, env: str, variant: VariantSpec, seed: int, store: ArtifactStore) -> dict[str, StageCall]:
    """Every stage call of one (env, variant, seed) run, by stage name."""
    env_id = resolve_env_id(env)
    name = short_name(env_id)
    cfg = cfg.for_env(name)
    # {} under `auto`; an explicit precision is part of every training stage's key.
    prec = {s: precision.key_entry(cfg.run.matmul_precision) for s in TRAINING_STAGES}
    d = cfg.data
    label = f"{name}/{variant.name}/s{seed}"
    lab = dataset_call(d.labeled_source, env_id, d.n_labeled, d.seed, store, "labeled")
    # Each stage reads the split of the data it uses: L alone unless it reads U. So U's source and
    # size are in no key of a stage that never sees U: b1, cql and bc train once per seed in a sweep
    # over U (and a grid of them makes no U), and R[L] is one model per seed for every variant.
    split_l = StageCall("split", {"n_labeled": d.n_labeled, "seed": d.seed}, (("labeled", lab),),
                        label=f"{name}/L")
    split = split_l  # the run's split: L and U where any of its stages reads U
    if variant.uses_unlabeled:
        unl = dataset_call(d.unlabeled_source, env_id, d.n_unlabeled, d.seed, store, "unlabeled")
        split = StageCall("split", {"n_labeled": d.n_labeled, "n_unlabeled": d.n_unlabeled, "seed": d.seed},
                          (("labeled", lab), ("unlabeled", unl)), label=f"{name}")

    def split_for(sources) -> StageCall:
        return split if "U" in sources else split_l

    calls: dict[str, StageCall] = {"dataset": lab, "split": split}
    policy_inputs: list[tuple[str, StageCall]] = [("split", split if variant.policy_reads_unlabeled else split_l)]
    if variant.dynamics_data:  # empty for a variant with no model share (CQL, BC)
        calls["train_dynamics"] = dyn = StageCall(
            "train_dynamics", {"model": cfg.dynamics.to_dict(), "sources": sorted(variant.dynamics_data), "seed": seed,
             **prec["train_dynamics"]}, (("split", split_for(variant.dynamics_data)),),
            label=f"{name}/s{seed}/P[{'+'.join(sorted(variant.dynamics_data))}]")
        policy_inputs.append(("dynamics", dyn))
    if variant.reward_data:
        calls["train_reward"] = rew = StageCall(
            "train_reward", {"model": cfg.reward.to_dict(), "sources": sorted(variant.reward_data), "seed": seed,
             **prec["train_reward"]}, (("split", split_for(variant.reward_data)),),
            label=f"{name}/s{seed}/R[{'+'.join(sorted(variant.reward_data))}]")
        policy_inputs.append(("reward", rew))
        if variant.u_rewards == "predicted":
            labels = StageCall("label_unlabeled", {"u_rewards": "predicted"}, (("split", split), ("reward", rew)),
                               label=f"{name}/s{seed}")
            calls["label_unlabeled"] = labels
            policy_inputs.append(("labels", labels))
    if variant.learner == "bc":
        policy = StageCall("train_bc", {"bc": cfg.bc.for_run(cfg.combo).to_dict(), "variant": variant.to_dict(),
                                        "env": env_id, "seed": seed}, tuple(policy_inputs), label=label)
        ev_input = ("policy", policy)
    else:
        combo_cfg = {"combo": cfg.combo.to_dict(), "variant": variant.to_dict(), "env": env_id, "seed": seed,
                     **prec["train_combo"]}
        if variant.u_filter == "cds":  # only the filtering variants' keys hold the filter's settings
            combo_cfg["cds"] = cfg.cds.to_dict()
        policy = StageCall("train_combo", combo_cfg, tuple(policy_inputs), label=label)
        ev_input = ("combo", policy)
    ev = StageCall("evaluate", {"env": env_id, "episodes": cfg.run.final_eval_episodes, "seed": final_eval_seed(seed),
                                "final_window": cfg.run.final_window}, (ev_input,), label=label)
    calls.update({policy.stage: policy, "evaluate": ev})
    if cfg.render.enabled:  # its own stage: evaluate's key (and every other) is the same either way
        calls["render"] = StageCall("render", {"env": env_id, "episodes": cfg.render.episodes,
                                               "seed": final_eval_seed(seed)}, (ev_input,), label=label)
    return calls


def calls_of(calls: dict[str, StageCall], stage: str) -> dict[str, StageCall]:
    """Every call of `stage` in one run's plan, by key: a run may read two splits (L alone, L∪U)."""
    return {c.key: c for c in plan_calls(calls) if c.stage == stage}


def plan_calls(calls: dict[str, StageCall]) -> Iterator[StageCall]:
    """Every stage call of one run's plan, inputs first (a call reached twice is yielded twice)."""
    for stage in FINAL_STAGES:
        if stage in calls:
            yield from calls[stage].walk()
