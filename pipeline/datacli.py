"""CLI sub-commands for the data layer: `data generate|import|list|show` and `expert train`.

The main CLI calls `register(subparsers)`; each handler takes the parsed args and returns an exit code.
Handlers import what they use (torch, h5py, gymnasium) themselves, so that `combou --help` and
`combou data list` start without them (bench/cli_start.py).
User errors are raised as CombouError subclasses (the main CLI prints them as one line, exit 2).
Commands that make a dataset print its id (the artifact key) as the last line of stdout.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

from pipeline.store import ArtifactStore, file_digest


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if v <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v}")
    return v


def register(subparsers) -> None:
    data = subparsers.add_parser("data", help="generate, import and inspect datasets")
    dsub = data.add_subparsers(dest="data_command", metavar="COMMAND", required=True)

    g = dsub.add_parser("generate", help="collect a dataset in the env (random or expert policy)")
    g.add_argument("--env", required=True, help="hopper, walker2d or a gymnasium id")
    g.add_argument("--kind", required=True, choices=("random", "expert", "medium", "medium-replay", "medium-expert"),
                   help="the policy that collects it: %(choices)s")
    g.add_argument("--n", type=_positive_int, default=None,
                   help="transitions (default 1000000; medium-replay: the whole buffer)")
    g.add_argument("--seed", type=int, default=0, help="seed of the env and the policy's noise")
    g.add_argument("--expert-dir", type=Path, default=None, help="expert directory (default: shipped experts)")
    g.set_defaults(func=cmd_generate)

    i = dsub.add_parser("import", help="import a D4RL HDF5 file or a Minari dataset (path or id)")
    i.add_argument("path", help="file, directory, or Minari id like mujoco/hopper/expert-v0")
    i.add_argument("--format", required=True, choices=("d4rl", "minari"), help="the file's format: %(choices)s")
    i.add_argument("--env", default=None, help="target env (required for d4rl; minari defaults to its metadata)")
    i.add_argument("--n", type=_positive_int, default=None, help="keep this many transitions (default all)")
    i.add_argument("--whole-episodes", action="store_true", help="take whole episodes in a seeded random order")
    i.add_argument("--seed", type=int, default=0, help="seed of the random order (--n, --whole-episodes)")
    i.set_defaults(func=cmd_import)

    ls = dsub.add_parser("list", help="list stored datasets")
    ls.set_defaults(func=cmd_list)

    sh = dsub.add_parser("show", help="summary of a stored dataset")
    sh.add_argument("id", help="dataset id or a unique prefix")
    sh.add_argument("--json", action="store_true", help="the whole summary as JSON")
    sh.set_defaults(func=cmd_show)

    ex = subparsers.add_parser("expert", help="expert policies")
    esub = ex.add_subparsers(dest="expert_command", metavar="COMMAND", required=True)
    t = esub.add_parser("train", help="train an expert with online SAC (resumable)")
    t.add_argument("--env", required=True, help="hopper, walker2d or a gymnasium id")
    t.add_argument("--steps", type=_positive_int, default=1_000_000, help="environment steps in all")
    t.add_argument("--seed", type=int, default=0, help="seed of the training run")
    t.add_argument("--out", type=Path, default=None, help="output directory (default: the shipped experts)")
    t.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override the SAC settings, e.g. start_steps=1000 or sac.batch_size=128")
    t.add_argument("--matmul-precision", default="auto",
                   help="highest | bf16 | auto: the SAC updates' float32 matmuls (combou_core/precision.py)")
    t.set_defaults(func=cmd_expert_train)
    m = esub.add_parser("medium", help="train a medium policy: the expert's SAC stopped near a third of its return")
    m.add_argument("--env", required=True, help="hopper, walker2d or a gymnasium id")
    m.add_argument("--max-steps", type=_positive_int, default=300_000, help="stop here if the target is not reached")
    m.add_argument("--seed", type=int, default=0, help="seed of the training run")
    m.add_argument("--out", type=Path, default=None, help="output directory (default: the shipped medium policies)")
    m.set_defaults(func=cmd_expert_medium)


def _store_or_reuse(store: ArtifactStore, config: dict, make, name=None) -> int:
    from pipeline.dataset import DATASET_STAGE, dataset_key, save_dataset_artifact

    key = dataset_key(config)
    art = store.get(DATASET_STAGE, key)
    if art is not None:
        print(f"reusing stored dataset {art.manifest.get('name')}")
    else:
        ds = make()
        key = save_dataset_artifact(store, ds, config, name)
        s = ds.summary()
        ret = "" if s["return_mean"] is None else f", return {s['return_mean']:.1f} ± {s['return_std']:.1f}"
        print(f"stored {s['transitions']} transitions, {s['episodes']} episodes{ret}")
    print(key)
    return 0


def cmd_generate(args) -> int:
    from combou_core.envs import resolve_env_id
    from pipeline import expert as expert_mod
    from pipeline.plan import generation_call  # the pipeline's own stage
    from pipeline.runner import run_stage
    from pipeline.stages import StageContext

    env_id = resolve_env_id(args.env)
    if args.kind == "expert":
        expert_mod.load_expert(env_id, args.expert_dir)  # fails early, with the hint to train one
    n = args.n
    if n is None:
        from pipeline.plan import medium_replay_size

        n = medium_replay_size(env_id) if args.kind == "medium-replay" else 1_000_000
    call = generation_call(env_id, args.kind, n, args.seed, args.expert_dir)
    res = run_stage(call, StageContext(ArtifactStore()))
    if res.cached:
        print(f"reusing stored dataset {call.label} ({res.path})")
    else:
        s = res.metrics
        ret = "" if s.get("return_mean") is None else f", return {s['return_mean']:.1f} ± {s['return_std']:.1f}"
        print(f"stored {s['transitions']} transitions, {s['episodes']} episodes{ret}")
    print(res.key)
    return 0


def cmd_import(args) -> int:
    from combou_core.envs import resolve_env_id, short_name
    from pipeline.dataset import DataError
    from pipeline.importers import find_minari, import_d4rl, import_minari

    env_id = resolve_env_id(args.env) if args.env else None
    opts = dict(n=args.n, whole_episodes=args.whole_episodes, seed=args.seed)
    if args.format == "d4rl":
        path = Path(args.path).expanduser()
        if env_id is None:
            raise DataError(f"{path.name}: --env is required for D4RL files")
        if not path.is_file():
            raise DataError(f"{path.name}: no such file: {path}")
        digest, stem = file_digest(path), path.stem

        def make():
            return import_d4rl(path, env_id, **opts)
    else:
        root = find_minari(args.path)
        digest, stem = file_digest(root / "data" / "main_data.hdf5"), root.name

        def make():
            return import_minari(root, env_id, **opts)
    # Keyed by content, not by path: the same file anywhere is the same dataset.
    config = {"format": args.format, "sha256": digest, "env": env_id, **opts}
    name = f"{short_name(env_id) if env_id else 'minari'}-{args.format}-{stem}-{args.n or 'all'}-s{args.seed}"
    return _store_or_reuse(ArtifactStore(), config, make, name)


def cmd_list(args) -> int:
    from pipeline.dataset import DATASET_STAGE

    store = ArtifactStore()
    arts = store.list(DATASET_STAGE)
    if not arts:
        print(f"no datasets in {store.root}", file=sys.stderr)
    for a in arts:
        m = a.metrics
        rewards = "with rewards" if m.get("has_rewards") else "without rewards"
        print(f"{a.key}  {a.manifest.get('name', '?')}  {m.get('env_id', '?')}  "
              f"{m.get('transitions', '?')} transitions  {rewards}")
    return 0


def cmd_show(args) -> int:
    from pipeline.dataset import find_dataset_artifact

    a = find_dataset_artifact(ArtifactStore(), args.id)
    info = {"id": a.key, "name": a.manifest.get("name"), **a.metrics, "config": a.manifest.get("config")}
    if args.json:
        print(json.dumps(info, indent=2, sort_keys=True))
    else:
        for k, v in info.items():
            print(f"{k}: {v}")
    return 0


def cmd_expert_train(args) -> int:
    from combou_core.envs import resolve_env_id, short_name
    from combou_core.precision import check_setting
    from pipeline import expert as expert_mod

    env_id = resolve_env_id(args.env)
    check_setting(args.matmul_precision, "--matmul-precision")
    out = Path(args.out) if args.out is not None else expert_mod.SHIPPED_DIR
    cfg = expert_mod.expert_config(tuple(args.set or ()))
    store = ArtifactStore()
    # The checkpoint lives in the store's scratch space, so a stopped or killed run resumes where it
    # stopped; other settings than the default ones train (and resume) apart.
    sets = expert_mod.config_overrides(cfg)
    key = f"{short_name(env_id)}-s{args.seed}" + (f"-{hashlib.sha256(' '.join(sets).encode()).hexdigest()[:10]}"
                                                   if sets else "")
    ckpt = store.scratch_dir("expert", key) / "checkpoint.pt"
    stop = getattr(args, "stop", None)  # set by SIGINT / SIGTERM under the main CLI
    card = expert_mod.train_expert(env_id, args.steps, out, ckpt, seed=args.seed, cfg=cfg,
                                   should_stop=stop, matmul_precision=args.matmul_precision)
    if stop:
        return 128 + stop.signum
    if card:
        print(f"expert {env_id}: eval return {card['eval_return']:.1f}, sampled return "
              f"{card['sampled_return']:.1f} -> {out / short_name(env_id)}.pt")
    else:
        print(f"no new best expert for {env_id} in this run (see {out})")
    return 0


def cmd_expert_medium(args) -> int:
    from combou_core.envs import resolve_env_id, short_name
    from pipeline import expert as expert_mod

    env_id = resolve_env_id(args.env)
    out = Path(args.out) if args.out is not None else expert_mod.MEDIUM_DIR
    store = ArtifactStore()
    ckpt = store.scratch_dir("expert", f"{short_name(env_id)}-medium-s{args.seed}") / "checkpoint.pt"
    card = expert_mod.train_medium(env_id, args.max_steps, out, ckpt, seed=args.seed)
    if not card:
        print(f"no medium policy for {env_id} in this run (no evaluation reached half the target)")
        return 0
    print(f"medium {env_id}: eval return {card['eval_return']:.1f} (target {card['target_return']:.1f}) at step "
          f"{card['env_steps']}, sampled return {card['sampled_return']:.1f}, replay buffer "
          f"{card['replay']['transitions']} transitions -> {out / short_name(env_id)}.pt")
    return 0
