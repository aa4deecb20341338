"""The pipeline's stages as plain functions over the artifact store, and the plan of one run.

    dataset (L source, U source) -> split -> train_dynamics ┐
                                           -> train_reward ─┼-> label_unlabeled -> train_combo -> evaluate
                                                            └──────────────────────┘           └-> render
    model-free CQL (no model share in the critic batch):  split -> train_combo -> evaluate
    behaviour cloning:                                    split -> train_bc -> evaluate

A run's plan holds only the stages its variant reads: no dynamics model for a variant whose critic
batch has no model share, no reward model unless rollouts or U's labels need one. Nor does a stage
read more data than it uses: one that reads no U (b1's every stage, any R[L], v1's policy) takes a
split of L alone, so U's source and size are not in its key. `render` (videos of
the final policy) is planned only with `render.enabled`.

A `StageCall` is one stage with its config and its input calls; its key (the artifact key) hashes the
stage name and version, the config and the input keys, so a plan's keys are known before anything runs
and a grid can share every artifact that several runs need (the L∪U dynamics model serves b2, v1, v2
and v3 of one seed). `run_stage` computes a call under a cross-process file lock, or finds it cached.
Device and thread settings are not in the keys: they change speed, not the experiment. Nor is the
matmul precision under `auto`; an explicit `highest` or `bf16` is in the training stages' keys
(`combou_core/precision.py`). Every manifest records the precision its stage ran with.
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Optional

import numpy as np
import torch

from combou_core.buffers import TransitionBuffer
from combou_core.checkpoint import atomic_save, safe_load
from combou_core.bc import BCTrainer
from combou_core.combo import ComboData, ComboTrainer
from combou_core.config import BCConfig, CDSConfig, ComboConfig, EnsembleConfig
from combou_core.dynamics import ProbabilisticEnsemble, train_ensemble
from combou_core.envs import env_spec, resolve_env_id, short_name, termination_fn
from combou_core.errors import CombouError
from combou_core.evaluation import discounted_returns, evaluate, final_and_best
from combou_core.labeling import rewards_for
from combou_core.nets import TanhGaussianActor
from combou_core import precision
from combou_core.variants import VariantSpec

from .config import PipelineConfig
from .dataset import DATA_FILE, DATASET_STAGE, Dataset, read_dataset, write_dataset
from .expert import expert_paths
from .remote import mirror_from_env
from .store import Artifact, ArtifactStore, artifact_key, file_digest

log = logging.getLogger("combou")

STAGE_ORDER = ("dataset", "split", "train_dynamics", "train_reward", "label_unlabeled", "train_combo", "train_bc",
               "evaluate", "render")
FINAL_STAGES = ("evaluate", "render")  # the stages nothing reads: a run is done when they are
CHECKPOINT = "checkpoint.pt"
"""The file in a stage's scratch directory that an interrupted training stage resumes from."""
POLICY_STAGES = ("train_combo", "train_bc")
"""The stages that train a run's policy (one per plan): the run's MLflow identity and live metrics."""


def policy_call(calls: dict[str, "StageCall"]) -> "StageCall":
    """The call in a plan (`plan_run`) that trains the run's policy."""
    return next(calls[s] for s in POLICY_STAGES if s in calls)


@dataclass(frozen=True)
class StageCall:
    stage: str
    config: dict
    inputs: tuple[tuple[str, "StageCall"], ...] = ()
    label: str = ""
    fixed_key: Optional[str] = None  # an existing artifact (an imported dataset), not computed here

    @property
    def key(self) -> str:
        if self.fixed_key:
            return self.fixed_key
        return artifact_key(self.stage, STAGES[self.stage].version, self.config,
                            {name: call.key for name, call in self.inputs})

    def walk(self) -> Iterator["StageCall"]:
        """This call and all its upstream calls, inputs first."""
        for _, c in self.inputs:
            yield from c.walk()
        yield self


@dataclass
class StageContext:
    store: ArtifactStore
    device: str = "cpu"
    threads: int = 1
    matmul_precision: str = "highest"  # the setting (run.matmul_precision); each stage resolves it
    on_epoch: Optional[Callable[[str, dict], None]] = None  # (stage, metrics) for live tracking
    progress: bool = True

    def report(self, stage: str, metrics: dict) -> None:
        if self.on_epoch:
            self.on_epoch(stage, metrics)


@dataclass(frozen=True)
class Stage:
    version: int
    compute: Callable[[StageCall, dict[str, Artifact], Path, StageContext, Path], dict]
    """compute(call, inputs, out_dir, ctx, scratch_dir) -> metrics; writes its files into out_dir."""


# --- helpers -------------------------------------------------------------------------------------
def _buffer(ds: Dataset, device: str, rewards: Optional[np.ndarray] = None) -> TransitionBuffer:
    rew = rewards if rewards is not None else ds.rewards
    return TransitionBuffer.from_arrays(ds.observations, ds.actions, ds.next_observations,
                                        ds.terminals.astype(np.float32), rew, device=device)


def _training_arrays(L: Dataset, U: Optional[Dataset], sources: list[str], target: str, device: str):
    """Inputs (s, a), targets (Δs or r) and the labeled-row mask over the chosen sources.
    Reward targets on U are 0 (UDS): R trains on U only in variants that zero U's rewards."""
    parts = [(L, True)] + ([(U, False)] if "U" in sources else [])
    xs, ys, src = [], [], []
    for ds, labeled in parts:
        xs.append(np.concatenate([ds.observations, ds.actions], 1))
        if target == "delta_obs":
            ys.append(ds.next_observations - ds.observations)
        else:
            ys.append((ds.rewards if labeled else np.zeros(len(ds), np.float32))[:, None])
        src.append(np.full(len(ds), labeled))
    t = lambda a, dt=torch.float32: torch.as_tensor(np.concatenate(a), dtype=dt, device=device)  # noqa: E731
    return t(xs), t(ys), t(src, torch.bool)


# --- stage functions -----------------------------------------------------------------------------
def compute_dataset(call, inputs, out, ctx, scratch) -> dict:
    from . import generate  # gymnasium-heavy; only when generating

    c = call.config
    if c["kind"] == "expert":
        ds = generate.generate_expert(c["env"], c["n"], c["seed"], expert_dir=c.get("expert_dir"), progress=ctx.progress)
    elif c["kind"] == "medium":
        ds = generate.generate_policy(c["env"], c["n"], c["seed"], progress=ctx.progress, kind="medium")
    elif c["kind"] == "medium-expert":
        ds = generate.generate_medium_expert(c["env"], c["n"], c["seed"], progress=ctx.progress)
    elif c["kind"] == "medium-replay":
        ds = generate.generate_medium_replay(c["env"])
    else:
        ds = generate.generate_random(c["env"], c["n"], c["seed"], progress=ctx.progress)
    write_dataset(ds, out / DATA_FILE)
    return ds.summary()


def compute_split(call, inputs, out, ctx, scratch) -> dict:
    from .split import split_labeled, split_labeled_unlabeled

    c = call.config
    lab = read_dataset(inputs["labeled"].file(DATA_FILE))
    if "unlabeled" not in inputs:  # the split of a variant that reads no U (plan_run): L alone
        L = split_labeled(lab, c["n_labeled"], c["seed"])
        write_dataset(L, out / "L.h5")
        return {"split/labeled": len(L), "split/unlabeled": 0, "split/u_shared_with": ""}
    unl = read_dataset(inputs["unlabeled"].file(DATA_FILE))
    L, U = split_labeled_unlabeled(lab, unl, c["n_labeled"], c["n_unlabeled"], c["seed"])
    write_dataset(L, out / "L.h5")
    same_u = _split_with_same_u(ctx.store, call)
    if same_u is not None:  # U depends only on its source, n_unlabeled and the seed: share the file
        try:
            os.link(same_u.file("U.h5"), out / "U.h5")
        except OSError:  # a file system without hard links
            same_u = None
    if same_u is None:
        write_dataset(U, out / "U.h5")
    return {"split/labeled": len(L), "split/unlabeled": len(U), "split/u_shared_with": same_u.key if same_u else ""}


def _split_with_same_u(store: ArtifactStore, call: StageCall) -> Optional[Artifact]:
    """A stored split whose U is this call's U (same unlabeled source, n_unlabeled and seed; only L
    differs, as in an n_labeled sweep), on the same file system; None if there is none."""
    unl = dict(call.inputs)["unlabeled"].key
    for art in store.list("split"):
        m = art.manifest
        if (m.get("inputs", {}).get("unlabeled") == unl and art.key != call.key
                and all(m.get("config", {}).get(k) == call.config[k] for k in ("n_unlabeled", "seed"))
                and art.file("U.h5").exists()):
            if os.stat(art.file("U.h5")).st_dev == os.stat(store.root).st_dev and store.get("split", art.key):
                return art
    return None


def _compute_ensemble(target: str, name: str):
    def compute(call, inputs, out, ctx, scratch) -> dict:
        c = call.config
        split = inputs["split"]
        L = read_dataset(split.file("L.h5"))
        U = read_dataset(split.file("U.h5")) if "U" in c["sources"] else None
        x, y, src = _training_arrays(L, U, c["sources"], target, ctx.device)
        torch.manual_seed(c["seed"])  # the initial weights are part of the experiment, not of process history
        model = ProbabilisticEnsemble(x.shape[1], y.shape[1], EnsembleConfig.from_dict(c["model"])).to(ctx.device)
        history: list[dict] = []
        epochs = _progress(lambda: train_ensemble(model, x, y, src, seed=c["seed"], checkpoint=scratch / CHECKPOINT,
                                                  name=name), model.cfg.max_epochs, 0, f"{name} {call.label}", ctx.progress)
        for m in epochs:  # the bar's total is max_epochs; early stopping ends it sooner
            history.append(m)
            ctx.report(call.stage, m)
        last = history[-1] if history else {}
        model.save(out / f"{name}.pt")
        (out / "history.json").write_text(json.dumps(history))
        return {**{k: v for k, v in last.items() if k != "epoch"}, f"{name}/epochs": last.get("epoch", 0),
                f"{name}/elite_holdout_mse": float(model.holdout_mse[model.elites].mean())}
    return compute


def compute_label(call, inputs, out, ctx, scratch) -> dict:
    c = call.config
    U = read_dataset(inputs["split"].file("U.h5"))
    rm = ProbabilisticEnsemble.load(inputs["reward"].file("reward.pt"), ctx.device)
    obs = torch.as_tensor(U.observations, device=ctx.device)
    act = torch.as_tensor(U.actions, device=ctx.device)
    r = rewards_for(c["u_rewards"], obs, act, rm, who="label_unlabeled")
    assert r is not None
    rewards = r.cpu().numpy().astype(np.float32)
    np.save(out / "rewards.npy", rewards, allow_pickle=False)
    return {"label/reward_mean": float(rewards.mean()), "label/reward_std": float(rewards.std())}


def compute_combo(call, inputs, out, ctx, scratch) -> dict:
    trainer = combo_trainer(call, inputs, ctx, scratch)
    _train(trainer, trainer.cfg.epochs, call, ctx, scratch, "COMBO")
    return save_combo(trainer, call, out)


def combo_trainer(call, inputs, ctx, scratch) -> ComboTrainer:
    """The call's COMBO trainer, resumed from the scratch directory's checkpoint if there is one (also
    built per run by a batch of seeds, `pipeline/batch.py`)."""
    c = call.config
    env_id = c["env"]
    spec = env_spec(env_id)
    variant = VariantSpec.from_dict(c["variant"])
    split = inputs["split"]
    L = read_dataset(split.file("L.h5"))
    u_buf = None
    if variant.policy_reads_unlabeled:
        U = read_dataset(split.file("U.h5"))
        rew = np.load(inputs["labels"].file("rewards.npy"), allow_pickle=False) if "labels" in inputs else None
        u_buf = _buffer(U, ctx.device, rew if rew is not None else np.zeros(len(U), np.float32))
    load = lambda name: (ProbabilisticEnsemble.load(inputs[name].file(f"{name}.pt"), ctx.device)  # noqa: E731
                         if name in inputs else None)  # model-free CQL has neither model
    data = ComboData(labeled=_buffer(L, ctx.device), unlabeled=u_buf, dynamics=load("dynamics"),
                     reward_model=load("reward"), terminated=termination_fn(env_id), action_low=spec.action_low,
                     action_high=spec.action_high)
    cfg = ComboConfig.from_dict(c["combo"])
    ref = {"ref/data_return": float(discounted_returns(L.rewards, L.terminals, L.timeouts, cfg.sac.gamma).mean())}
    return ComboTrainer(data, cfg, variant, env_id, seed=c["seed"], device=ctx.device,
                        checkpoint=scratch / CHECKPOINT, reference_metrics=ref,
                        cds=CDSConfig.from_dict(c["cds"]) if "cds" in c else None)


def save_combo(trainer: ComboTrainer, call, out: Path) -> dict:
    """A trained COMBO run's files (policy, agent, history) and its last epoch's metrics."""
    _save_policy(trainer.agent.actor, trainer.cfg.sac.to_dict(), env_spec(call.config["env"]), out)
    atomic_save(trainer.agent.state_dict(), out / "agent.pt")
    (out / "history.json").write_text(json.dumps(trainer.history))
    return {k: v for k, v in trainer.history[-1].items()} if trainer.history else {}


def compute_bc(call, inputs, out, ctx, scratch) -> dict:
    c = call.config
    env_id = c["env"]
    spec = env_spec(env_id)
    L = read_dataset(inputs["split"].file("L.h5"))
    cfg = BCConfig.from_dict(c["bc"])
    trainer = BCTrainer(_buffer(L, ctx.device), cfg, spec.action_low, spec.action_high, env_id, seed=c["seed"],
                        device=ctx.device, checkpoint=scratch / CHECKPOINT)
    _train(trainer, cfg.epochs, call, ctx, scratch, "BC")
    _save_policy(trainer.actor, {"actor_hidden": list(cfg.actor_hidden)}, spec, out)
    (out / "history.json").write_text(json.dumps(trainer.history))
    return {k: v for k, v in trainer.history[-1].items()} if trainer.history else {}


def _train(trainer, epochs: int, call: StageCall, ctx: StageContext, scratch: Path, name: str) -> None:
    """Run a policy trainer (COMBO or BC) to the end, reporting each epoch; a resumed trainer first
    reports the epochs its checkpoint holds (the tracker skips those it already has)."""
    if trainer.resumed_from:
        log.info("%s %s: resuming from epoch %d", call.stage, call.label, trainer.resumed_from)
        for m in trainer.history:
            ctx.report(call.stage, m)
    hold = int(os.environ.get("COMBOU_HOLD_AFTER_EPOCH", "0"))
    for m in _progress(trainer.run, epochs, trainer.epoch, f"{name} {call.label}", ctx.progress):
        ctx.report(call.stage, m)
        if hold and m["epoch"] == hold:
            _hold(scratch)


def _save_policy(actor: TanhGaussianActor, config: dict, spec, out: Path) -> None:
    """policy.pt: the actor's weights and the config holding its `actor_hidden` (`load_policy`)."""
    atomic_save({"state_dict": actor.state_dict(), "config": json.dumps(config),
                 "obs_dim": spec.obs_dim, "act_dim": spec.act_dim}, out / "policy.pt")


def _hold(scratch: Path) -> None:
    """A test hook (COMBOU_HOLD_AFTER_EPOCH=N): after epoch N is checkpointed and reported, write
    `held` into the stage's scratch directory and wait to be killed, so kill/resume tests stop the
    stage at a point they choose instead of after a sleep that assumes the CPU's speed."""
    (scratch / "held").write_text(str(os.getpid()))
    while True:
        time.sleep(0.1)


def _progress(run, total: int, done: int, desc: str, enabled: bool):
    from tqdm import tqdm

    bar = tqdm(total=total, initial=done, desc=desc, unit="epoch", disable=not enabled or None, leave=False)
    try:
        for m in run():
            bar.update(1)
            shown = {k.split("/")[-1]: m[k] for k in ("eval/normalized_score", "dynamics/holdout_mse",
                                                       "reward/holdout_mse") if k in m}
            if shown:
                bar.set_postfix({k: f"{v:.3g}" for k, v in shown.items()})
            yield m
    finally:
        bar.close()


def load_policy(path: Path, env_id: str) -> TanhGaussianActor:
    blob = safe_load(path)
    hidden = tuple(json.loads(blob["config"])["actor_hidden"])  # a SACConfig (COMBO) or BC's widths
    spec = env_spec(env_id)
    actor = TanhGaussianActor(spec.obs_dim, spec.act_dim, hidden, spec.action_low, spec.action_high)
    actor.load_state_dict(blob["state_dict"])
    return actor.eval()


def compute_evaluate(call, inputs, out, ctx, scratch) -> dict:
    c = call.config
    policy = inputs["combo"] if "combo" in inputs else inputs["policy"]  # train_combo's or train_bc's
    history = json.loads(policy.file("history.json").read_text())
    actor = load_policy(policy.file("policy.pt"), c["env"])
    ev = evaluate(actor, c["env"], c["episodes"], seed=c["seed"])
    metrics = {f"final_eval/{k.split('/', 1)[1]}": v for k, v in ev.items()}
    scores = [h["eval/normalized_score"] for h in history if "eval/normalized_score" in h]
    returns = [h["eval/return"] for h in history if "eval/return" in h]
    if returns:  # an env without D4RL reference returns has returns only
        final_r, best_r = final_and_best(returns, c["final_window"])
        metrics.update({"final/return": final_r, "best/return": best_r})
    if scores:
        final, best = final_and_best(scores, c["final_window"])
        metrics.update({"final/normalized_score": final, "best/normalized_score": best})
    (out / "eval.json").write_text(json.dumps(metrics, indent=2))
    return metrics


def compute_render(call, inputs, out, ctx, scratch) -> dict:
    from combou_core.video import render_policy, video_name  # imageio, PIL, OpenGL: only when rendering

    c = call.config
    policy = inputs["combo"] if "combo" in inputs else inputs["policy"]  # train_combo's or train_bc's
    actor = load_policy(policy.file("policy.pt"), c["env"])
    stem = video_name(c["seed"], c["episodes"])
    info = render_policy(actor, c["env"], c["episodes"], c["seed"], out / f"{stem}.mp4", out / f"{stem}.gif")
    (out / "render.json").write_text(json.dumps(info, indent=2))
    return {"render/frames": info["frames"], "render/return": float(np.mean(info["returns"]))}


# The stages whose GEMMs run at `run.matmul_precision`; the others (data, labels, evaluation) in fp32.
TRAINING_STAGES = ("train_dynamics", "train_reward", "train_combo")


def stage_precision(stage: str, setting: str, device: str) -> str:
    """The matmul precision `stage` runs with here: `highest` or `bf16`."""
    return precision.resolve(setting, stage, device) if stage in TRAINING_STAGES else "highest"


STAGES: dict[str, Stage] = {
    "dataset": Stage(1, compute_dataset),
    "split": Stage(1, compute_split),
    "train_dynamics": Stage(1, _compute_ensemble("delta_obs", "dynamics")),
    "train_reward": Stage(1, _compute_ensemble("reward", "reward")),
    "label_unlabeled": Stage(1, compute_label),
    "train_combo": Stage(1, compute_combo),
    "train_bc": Stage(1, compute_bc),
    "evaluate": Stage(1, compute_evaluate),
    "render": Stage(1, compute_render),
}


# --- planning ------------------------------------------------------------------------------------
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


CALL_STATES = ("cached", "in the mirror", "resumes", "to compute")


@dataclass(frozen=True)
class CallState:
    """What running a stage call would do now (`call_state`): one of CALL_STATES, and for "resumes"
    the epoch its checkpoint holds (None where the checkpoint does not load)."""
    kind: str
    epoch: Optional[int] = None

    def __str__(self) -> str:
        if self.kind != "resumes":
            return self.kind
        return f"resumes at epoch {self.epoch}" if self.epoch is not None else "resumes from a checkpoint that does not load"


def call_state(call: StageCall, store: ArtifactStore, remote=None) -> CallState:
    """Read without writing anything: in the store; in COMBOU_REMOTE's mirror (pulled, not computed);
    an unfinished run's checkpoint in its scratch directory (loaded weights-only for its epoch); or none."""
    if store.get(call.stage, call.key, verify=False) is not None:  # verify=False: no hashing, no moving aside
        return CallState("cached")
    if remote is not None and remote.has(call.stage, call.key):
        return CallState("in the mirror")
    ckpt = store.scratch_path(call.stage, call.key) / CHECKPOINT
    if not ckpt.exists():
        return CallState("to compute")
    try:
        return CallState("resumes", int(safe_load(ckpt)["epoch"]))
    except Exception:  # noqa: BLE001  the stage itself reports an unreadable checkpoint; this only says so
        return CallState("resumes")


# --- running -------------------------------------------------------------------------------------
@contextmanager
def _file_lock(path: Path):
    with open(path, "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)  # blocks while another process computes the same artifact
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


@dataclass
class StageResult:
    stage: str
    key: str
    path: str
    cached: bool
    seconds: float
    metrics: dict = field(default_factory=dict)


def run_stage(call: StageCall, ctx: StageContext, force: bool = False) -> StageResult:
    """Compute `call` (its inputs must be in the store) or find it cached. `force` recomputes it."""
    store, t0 = ctx.store, time.time()
    key = call.key
    remote = mirror_from_env(store)  # COMBOU_REMOTE: an optional object-store mirror of the store
    if call.fixed_key:
        art = store.get(call.stage, key) or (remote.pull(call.stage, key) if remote else None)
        if art is None:
            raise CombouError(f"{call.stage} {key} is missing from the store {store.root}")
        return StageResult(call.stage, key, str(art.path), True, 0.0, art.metrics)
    with _file_lock(store.lock_dir() / f"{call.stage}-{key}.lock"):
        art = store.get(call.stage, key)
        if art is not None and force:
            store.discard(call.stage, key)
            art = None
        if art is None and remote and not force:
            art = remote.pull(call.stage, key)
        if art is not None:
            return StageResult(call.stage, key, str(art.path), True, time.time() - t0, art.metrics)
        inputs = {}
        for name, c in call.inputs:
            a = store.get(c.stage, c.key) or (remote.pull(c.stage, c.key) if remote else None)
            if a is None:
                raise CombouError(f"{call.stage} {call.label}: input {name} ({c.stage} {c.key}) is not in the store")
            inputs[name] = a
        torch.set_num_threads(ctx.threads)
        # Every stage starts from a seed of its own key: results never depend on what ran before in
        # the worker (thread, process, Dask or Ray), only on the stage's config and inputs.
        torch.manual_seed(int(key[:15], 16))
        scratch = store.scratch_dir(call.stage, key)
        # A key that holds an explicit precision fixes the setting; the CPU decides what it resolves to.
        prec = stage_precision(call.stage, call.config.get("matmul_precision") or ctx.matmul_precision, ctx.device)
        manifest = {"version": STAGES[call.stage].version, "config": call.config, "name": call.label,
                    "inputs": {n: c.key for n, c in call.inputs}, "versions": _versions(),
                    "matmul_precision": prec}
        with store.writer(call.stage, key, manifest) as out, precision.matmul_precision(prec):
            metrics = STAGES[call.stage].compute(call, inputs, out, ctx, scratch)
            manifest["metrics"] = metrics
            manifest["seconds"] = time.time() - t0
        store.clear_scratch(call.stage, key)
        art = store.get(call.stage, key)
        assert art is not None
        if remote:
            remote.push(call.stage, key)
        return StageResult(call.stage, key, str(art.path), False, time.time() - t0, metrics)


def _versions() -> dict:
    import gymnasium

    import combou_core

    return {"combou": combou_core.__version__, "torch": torch.__version__, "numpy": np.__version__,
            "gymnasium": gymnasium.__version__, "pid": os.getpid(), "cpu": precision.cpu_model()}


def run_plan(calls: list[StageCall], ctx: StageContext, force_keys: frozenset[str] = frozenset()) -> list[StageResult]:
    """Run calls (and their upstream) in dependency order, each unique key once."""
    seen: set[str] = set()
    results = []
    for top in calls:
        for c in top.walk():
            if c.key not in seen:
                seen.add(c.key)
                results.append(run_stage(c, ctx, force=c.key in force_keys))
    return results
