"""`combou render` and `combou evaluate`: a stored policy, watched as a video or evaluated again.

A run is named by its MLflow run id or by ENV/VARIANT/SEED: the newest such child run in the grid's
MLflow experiment (`--name`), else the policy that the artifact store holds for that run of the
profile's plan (`--profile`, `--config`, `--set`, as for `combou run`; nothing to log to then). The
policy is the run's train_combo artifact (`policy.pt`, loaded weights-only), or the copy logged to its
MLflow run (`models/policy.pt`) when the store lacks it.

Both commands check everything (the run, the policy, the arguments, for `render` the OpenGL backend)
before they compute, and log nothing on bad input. Heavy libraries are imported inside the commands.
"""

from __future__ import annotations

import contextlib
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Optional

from combou_core.errors import CombouError

REF_HELP = "an MLflow run id, or ENV/VARIANT/SEED (e.g. hopper/v3/0): the newest such run of the grid"


@dataclass(frozen=True)
class StoredPolicy:
    env_id: str
    variant: str
    seed: int
    policy: Path
    run_id: Optional[str]
    """The MLflow run to log to; None when the policy was found in the artifact store only."""

    @property
    def label(self) -> str:
        from combou_core.envs import short_name

        return f"{short_name(self.env_id)}/{self.variant}/s{self.seed}"


def register(subparsers, last_grid: str) -> None:
    """`render` and `evaluate`; without --name they look in `last_grid` (the rule `combou ui` follows)."""
    r = subparsers.add_parser("render", help="an MP4 and a GIF of a stored policy, logged to its MLflow run")
    r.add_argument("run", metavar="RUN_ID|ENV/VARIANT/SEED", help=REF_HELP)
    r.add_argument("--episodes", type=int, default=1, help="episodes in the video")
    r.add_argument("--seed", type=int, default=None,
                   help="seed of the first episode (episode i: SEED + i); default the run's final evaluation's")
    r.add_argument("--out", default=None, help="the MP4 to write (the GIF goes beside it); default "
                   "COMBOU_HOME/videos/<run>/policy-seedS-epN.mp4")
    _lookup_args(r, last_grid)
    r.set_defaults(func=cmd_render)

    e = subparsers.add_parser("evaluate", help="evaluate a stored policy again; logged to its run as reeval/*")
    e.add_argument("run", metavar="RUN_ID|ENV/VARIANT/SEED", help=REF_HELP)
    e.add_argument("--episodes", type=int, default=10, help="episodes")
    e.add_argument("--seed", type=int, default=None,
                   help="seed of the first episode (episode i: SEED + i); default the run's final evaluation's, "
                        "so --episodes run.final_eval_episodes gives the evaluate stage's numbers again")
    _lookup_args(e, last_grid)
    e.set_defaults(func=cmd_evaluate)


def _lookup_args(p, last_grid: str) -> None:
    p.add_argument("--name", default=None,
                   help=f"grid name (MLflow experiment) to find ENV/VARIANT/SEED in (default: {last_grid})")
    p.add_argument("--profile", default=None, help="only runs of this profile; also the plan to find the "
                   "policy in the artifact store when MLflow has no such run (default smoke)")
    p.add_argument("--config", action="append", metavar="FILE", help="config file of that plan (as for `combou run`)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override of that plan (as for `combou run`)")


def _check_counts(args) -> None:
    if args.episodes < 1:
        raise CombouError(f"--episodes must be >= 1, got {args.episodes}")
    if args.seed is not None and args.seed < 0:
        raise CombouError(f"--seed must be >= 0, got {args.seed}")


def _check_writable(directory: Path) -> None:
    import os

    probe = directory.resolve()
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir() or not os.access(probe, os.W_OK):
        raise CombouError(f"cannot write the video to {directory}: {probe} is not a writable directory")


# --- the commands ----------------------------------------------------------------------------------
def cmd_render(args) -> int:
    from combou_core.video import GIF_WIDTH, render_policy, require_gl, video_name
    from pipeline.plan import final_eval_seed
    from pipeline.stages import load_policy
    from pipeline.store import combou_home

    from .tracking import Tracker

    _check_counts(args)
    if args.out is not None and Path(args.out).suffix.lower() != ".mp4":
        raise CombouError(f"--out must name an .mp4 file, got {args.out!r}")
    with stored_policy(args) as ref:
        require_gl()
        seed = final_eval_seed(ref.seed) if args.seed is None else args.seed
        stem = video_name(seed, args.episodes)
        slug = ref.label.replace("/", "-") + (f"-{ref.run_id[:8]}" if ref.run_id else "")
        mp4 = Path(args.out) if args.out else combou_home() / "videos" / slug / f"{stem}.mp4"
        gif = mp4.with_suffix(".gif")
        _check_writable(mp4.parent)
        info = render_policy(load_policy(ref.policy, ref.env_id), ref.env_id, args.episodes, seed, mp4, gif)
        if ref.run_id:
            tracker = Tracker.of_runs()
            for f in (mp4, gif):
                tracker.log_artifact(ref.run_id, f, "videos")
    print(f"{ref.label}: {args.episodes} episode(s) from seed {seed}, {info['frames']} frames "
          f"{info['width']}x{info['height']} at {info['fps']} fps, returns "
          + ", ".join(f"{r:.1f}" for r in info["returns"]))
    print(f"video {mp4}")
    print(f"gif   {gif} ({info['gif_frames']} frames, {GIF_WIDTH} px wide at {info['gif_fps']:.1f} fps)")
    print(f"logged to MLflow run {ref.run_id} under videos/" if ref.run_id else
          "no MLflow run for this policy (found in the artifact store): nothing logged")
    return 0


def cmd_evaluate(args) -> int:
    from combou_core.evaluation import evaluate
    from pipeline.plan import final_eval_seed
    from pipeline.stages import load_policy

    from .tracking import Tracker

    _check_counts(args)
    with stored_policy(args) as ref:
        seed = final_eval_seed(ref.seed) if args.seed is None else args.seed
        ev = evaluate(load_policy(ref.policy, ref.env_id), ref.env_id, args.episodes, seed=seed)
    line = f"return {ev['eval/return']:.2f} ± {ev['eval/return_std']:.2f}"
    if "eval/normalized_score" in ev:
        line += f", normalized score {ev['eval/normalized_score']:.2f} ± {ev['eval/normalized_score_std']:.2f}"
    print(f"{ref.label}: {args.episodes} episode(s), seeds {seed}..{seed + args.episodes - 1}: {line} "
          f"(mean ± std over episodes), length {ev['eval/length']:.1f}")
    if not ref.run_id:
        print("no MLflow run for this policy (found in the artifact store): nothing logged")
        return 0
    metrics = {"reeval/return_mean": ev["eval/return"], "reeval/return_std": ev["eval/return_std"],
               "reeval/length_mean": ev["eval/length"], "reeval/episodes": args.episodes, "reeval/seed": seed}
    if "eval/normalized_score" in ev:
        metrics.update({"reeval/normalized_score_mean": ev["eval/normalized_score"],
                        "reeval/normalized_score_std": ev["eval/normalized_score_std"]})
    tracker = Tracker.of_runs()
    # One step per re-evaluation: the metric history keeps each one with its own episodes and seed.
    step = len(tracker.client.get_metric_history(ref.run_id, "reeval/return_mean"))
    tracker.log_metrics(ref.run_id, metrics, step=step)
    tracker.set_tag(ref.run_id, "reeval.last", f"step {step}: {args.episodes} episodes from seed {seed}")
    print(f"logged to MLflow run {ref.run_id} as reeval/* at step {step}")
    return 0


# --- finding the policy ----------------------------------------------------------------------------
def _store_client():
    """The MLflow client, or None when the sqlite store does not exist (opening it would create it)."""
    from .tracking import _client, tracking_uri

    uri = tracking_uri()
    if uri.startswith("sqlite:") and not Path(uri.removeprefix("sqlite:///")).exists():
        return None
    return _client(uri)


@contextlib.contextmanager
def stored_policy(args) -> Iterator[StoredPolicy]:
    """The policy `args.run` names (a temporary download is removed afterwards)."""
    tmp = Path(tempfile.mkdtemp(prefix="combou-policy-"))
    try:
        yield _find(args, tmp)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _find(args, tmp: Path) -> StoredPolicy:
    from .tracking import tracking_uri

    ref = args.run.strip()
    client = _store_client()
    if "/" not in ref:
        if client is None:
            raise CombouError(f"no MLflow store at {tracking_uri()}, so no run {ref!r}: run a grid first")
        return _from_run(client, _get_run(client, ref), tmp)
    env_id, variant, seed = _parse_triple(ref)
    if args.name is None and client is not None:
        from .tracking import last_grid

        args.name = last_grid(client)
    run = _newest_run(client, args.name, env_id, variant, seed, args.profile) if client and args.name else None
    if run is not None:
        return _from_run(client, run, tmp)
    return _from_store(args, env_id, variant, seed)


def _get_run(client, run_id: str):
    from mlflow.exceptions import MlflowException

    from .tracking import tracking_uri

    try:
        return client.get_run(run_id)
    except MlflowException:
        raise CombouError(f"no MLflow run {run_id!r} in {tracking_uri()}") from None


def _parse_triple(ref: str) -> tuple[str, str, int]:
    from combou_core.envs import resolve_env_id
    from combou_core.variants import VARIANTS

    parts = ref.split("/")
    if len(parts) != 3 or not all(parts):
        raise CombouError(f"expected an MLflow run id or ENV/VARIANT/SEED like hopper/v3/0, got {ref!r}")
    env, variant, seed = parts
    env_id = resolve_env_id(env)
    if variant.lower() not in VARIANTS:
        raise CombouError(f"unknown variant {variant!r} in {ref!r}: choose from {', '.join(VARIANTS)}")
    if not seed.isdigit():
        raise CombouError(f"the seed in {ref!r} must be an integer >= 0, got {seed!r}")
    return env_id, variant.lower(), int(seed)


def _newest_run(client, experiment: str, env_id: str, variant: str, seed: int, profile: Optional[str]):
    """The newest child run of (env, variant, seed) in the experiment: a finished one if there is one."""
    from combou_core.envs import short_name

    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        return None
    filt = (f"tags.`combou.role` = 'run' and tags.env = '{short_name(env_id)}' and tags.variant = '{variant}' "
            f"and tags.seed = '{seed}'" + (f" and tags.profile = '{profile}'" if profile else ""))
    runs = client.search_runs([exp.experiment_id], filt, max_results=50, order_by=["attributes.start_time DESC"])
    finished = [r for r in runs if r.info.status == "FINISHED"]
    return (finished or runs or [None])[0]


def _from_run(client, run, tmp: Path) -> StoredPolicy:
    from combou_core.envs import resolve_env_id
    from pipeline.store import ArtifactStore

    tags, run_id = run.data.tags, run.info.run_id
    if tags.get("combou.role") == "grid":
        raise CombouError(f"run {run_id} is a grid's parent run: name one of its child runs (one per env, variant, seed)")
    # The policy stage's key: its artifact tag once the run finished, else the run's identity (the key,
    # plus the sweep point's suffix in a sweep). BC's policy is train_bc's, every other learner's train_combo's.
    stage = "train_bc" if tags.get("learner") == "bc" else "train_combo"
    key = tags.get(f"artifact.{stage}") or (tags.get("combou.identity") or "").split("-")[0]
    if not key or not tags.get("env") or not tags.get("variant"):
        raise CombouError(f"run {run_id} is not a COMBOU run (it has no combou.identity, env and variant tags)")
    env_id = resolve_env_id(tags["env"])
    art = ArtifactStore().get(stage, key)
    if art is not None:
        policy = art.file("policy.pt")
    elif any(a.path == "models/policy.pt" for a in client.list_artifacts(run_id, "models")):
        policy = Path(client.download_artifacts(run_id, "models/policy.pt", str(tmp)))
    else:
        raise CombouError(f"run {run_id} ({tags['env']}/{tags['variant']}/s{tags.get('seed')}, {run.info.status}) has "
                          f"no policy yet: its {stage} artifact {key} is not in the store and none is logged to it")
    return StoredPolicy(env_id, tags["variant"], int(tags.get("seed", 0)), policy, run_id)


def _from_store(args, env_id: str, variant: str, seed: int) -> StoredPolicy:
    from combou_core.envs import short_name
    from combou_core.variants import VARIANTS
    from pipeline.config import load_config
    from pipeline.plan import plan_run, policy_call
    from pipeline.store import ArtifactStore

    from .tracking import tracking_uri

    profile = args.profile or "smoke"
    cfg = load_config(profile, tuple(args.config or ()), tuple(args.set or ()))
    store = ArtifactStore()
    pol = policy_call(plan_run(cfg, env_id, VARIANTS[variant], seed, store))
    art = store.get(pol.stage, pol.key)
    if art is None:
        env = short_name(env_id)
        where = f"MLflow experiment {args.name!r}" if args.name else "any grid"
        raise CombouError(f"no run {env}/{variant}/{seed} in {where} ({tracking_uri()}) and no "
                          f"policy for it under profile {profile} in {store.root}: train it with `combou run --env "
                          f"{env} --variant {variant} --seed {seed} --profile {profile}`")
    return StoredPolicy(env_id, variant, seed, art.file("policy.pt"), None)
