"""The pipeline's stages: one compute function per stage over the artifact store, and their registry.

    dataset (L source, U source) -> split -> train_dynamics ┐
                                           -> train_reward ─┼-> label_unlabeled -> train_combo -> evaluate
                                                            └──────────────────────┘           └-> render
    model-free CQL (no model share in the critic batch):  split -> train_combo -> evaluate
    behaviour cloning:                                    split -> train_bc -> evaluate

A `StageCall` is one stage with its config and its input calls; its key (the artifact key) hashes the
stage name and version, the config and the input keys, so a plan's keys are known before anything runs
and a grid can share every artifact that several runs need (the L∪U dynamics model serves b2, v1, v2
and v3 of one seed). Which calls a run makes is `pipeline.plan`; computing them under a cross-process
file lock, or finding them cached, is `pipeline.runner`. Device and thread settings are not in the
keys: they change speed, not the experiment. Nor is the matmul precision under `auto`; an explicit
`highest` or `bf16` is in the training stages' keys (`combou_core/precision.py`). Every manifest
records the precision its stage ran with.
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator, Optional

import numpy as np
import torch

from combou_core.buffers import TransitionBuffer
from combou_core.checkpoint import atomic_save, safe_load
from combou_core.bc import BCTrainer
from combou_core.combo import ComboData, ComboTrainer
from combou_core.config import BCConfig, CDSConfig, ComboConfig, EnsembleConfig
from combou_core.dynamics import ProbabilisticEnsemble, train_ensemble
from combou_core.envs import env_spec, termination_fn
from combou_core.evaluation import discounted_returns, evaluate, final_and_best
from combou_core.labeling import rewards_for
from combou_core.nets import TanhGaussianActor
from combou_core import precision
from combou_core.variants import VariantSpec

from .dataset import DATA_FILE, Dataset, read_dataset, write_dataset
from .extend import CHECKPOINT, start_from_prefix  # CHECKPOINT: the resume file; a run extends its prefix
from .store import Artifact, ArtifactStore, artifact_key

log = logging.getLogger("combou")

STAGE_ORDER = ("dataset", "split", "train_dynamics", "train_reward", "label_unlabeled", "train_combo", "train_bc",
               "evaluate", "render")
FINAL_STAGES = ("evaluate", "render")  # the stages nothing reads: a run is done when they are
POLICY_STAGES = ("train_combo", "train_bc")
"""The stages that train a run's policy (one per plan): the run's MLflow identity and live metrics."""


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
    start_from_prefix(ctx.store, call.stage, c, {n: a.key for n, a in inputs.items()}, scratch, cfg.eval_every)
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
    start_from_prefix(ctx.store, call.stage, c, {n: a.key for n, a in inputs.items()}, scratch, cfg.eval_every)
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
