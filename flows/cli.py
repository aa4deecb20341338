"""`combou`: the command line. Every user error is one line on stderr and exit code 2, before compute."""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import sys
from typing import Optional

from . import configure_environment

configure_environment()

from combou_core.errors import CombouError  # noqa: E402
from combou_core.variants import VARIANTS  # noqa: E402

from . import lifecycle  # noqa: E402
from .servers import ServerError  # noqa: E402

STAGE_NAMES = ("dataset", "split", "train_dynamics", "train_reward", "label_unlabeled", "train_combo", "evaluate")


def _variants(names: list[str]) -> list[str]:
    if names == ["all"] or "all" in names:
        return list(VARIANTS)
    out = []
    for n in names:
        if n.lower() not in VARIANTS:
            raise CombouError(f"unknown variant {n!r}: choose from {', '.join(VARIANTS)} or all")
        out.append(n.lower())
    return out


def _envs(names: list[str]) -> list[str]:
    from combou_core.envs import resolve_env_id

    return [resolve_env_id(n) for n in names]


def _short(name: str) -> str:
    from combou_core.envs import resolve_env_id, short_name

    return short_name(resolve_env_id(name))


def _seeds(seeds: list[int]) -> list[int]:
    if any(s < 0 for s in seeds):
        raise CombouError(f"seeds must be >= 0, got {seeds}")
    return seeds


def _config(args):
    from pipeline.config import load_config

    return load_config(args.profile, tuple(args.config or ()), tuple(args.set or ()))


def _add_config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--profile", default="smoke", help="smoke | cpu | study | paper (pipeline/profiles/*.toml)")
    p.add_argument("--config", action="append", metavar="FILE", help="TOML or YAML file merged over the profile")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override, e.g. combo.cql_weight=1.0")
    p.add_argument("--runner", default="local", help="local | process | dask | ray")
    p.add_argument("--workers", type=int, default=None,
                   help="stages run at once (default: chosen for this machine, flows/parallelism.py)")
    p.add_argument("--address", default=None, help="Dask scheduler / Ray cluster address")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def _check_home() -> None:
    from pipeline.store import combou_home

    home = combou_home()
    probe = home
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir():
        raise CombouError(f"COMBOU_HOME {home} is not writable: {probe} is not a directory")
    if not os.access(probe, os.W_OK):
        raise CombouError(f"COMBOU_HOME {home} is not writable")


def _print_outcome(out) -> int:
    print(f"grid {out.name}: {len(out.runs)} run(s) in {out.seconds:.1f} s, MLflow parent run {out.parent_run_id}")
    for r in out.runs:
        score = r.metrics.get("final/normalized_score")
        s = f"final/normalized_score {score:.1f}" if score is not None else r.error
        print(f"  {r.env} {r.variant} seed {r.seed}: {r.status.lower()}  {s}")
    computed = sum(1 for s in out.stages if s["how"] == "computed")
    cached = sum(1 for s in out.stages if s["how"] == "cached")
    print(f"stages: {computed} computed, {cached} cached, {len(out.stages) - computed - cached} failed or skipped")
    if out.failed:
        print(f"error: {len(out.failed)} run(s) failed; first: {out.failed[0].error}", file=sys.stderr)
        return 1
    return 0


def cmd_grid(args) -> int:
    from .flows import grid

    cfg = _config(args)
    envs, variants, seeds = _envs(args.envs), _variants(args.variants), _seeds(args.seeds)
    _check_home()
    out = grid(cfg, envs, variants, seeds, name=args.name, runner=args.runner, workers=args.workers,
               address=args.address, progress=not args.quiet)
    return _print_outcome(out)


def cmd_run(args) -> int:
    args.envs, args.variants, args.seeds = [args.env], [args.variant], [args.seed]
    return cmd_grid(args)


def cmd_stage(args) -> int:
    from .flows import grid, rerun_stages

    cfg = _config(args)
    envs = _envs([args.env])
    variants = _variants([args.variant] if args.variant else ["all"])
    seeds = _seeds([args.seed])
    _check_home()
    if not args.force:
        raise CombouError("combou stage reruns a stage: add --force (cached stages are reused by run/grid anyway)")
    if args.downstream:
        out = grid(cfg, envs, variants, seeds, name=args.name, runner=args.runner, workers=args.workers,
                   address=args.address, force_stages=(args.stage_name,), downstream=True, progress=not args.quiet)
        return _print_outcome(out)
    for r in rerun_stages(cfg, envs, variants, seeds, args.stage_name, progress=not args.quiet):
        print(f"{r['stage']} {r['label']}: {r['how']} at {r['path']}")
    return 0


def cmd_report(args) -> int:
    from .report import CollapseRule, write_report

    collapse = None
    if args.drop_after_collapse:
        collapse = CollapseRule(tuple(_short(e) for e in args.collapse_envs), args.collapse_fraction,
                                args.collapse_min_best)
    md, pngs = write_report(args.name, args.out, collapse=collapse)
    print(md)
    for p in pngs:
        print(p)
    return 0


def cmd_ui(args) -> int:
    from .servers import mlflow_ui

    return mlflow_ui(args.host, args.port)


def build_parser() -> argparse.ArgumentParser:
    from pipeline import datacli

    p = argparse.ArgumentParser(prog="combou", description="COMBO with unlabeled data: pipeline, grids, reports")
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("run", help="one (env, variant, seed) run")
    r.add_argument("--env", required=True)
    r.add_argument("--variant", required=True, help=" | ".join(VARIANTS))
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--name", default="combou", help="MLflow experiment (grid name)")
    _add_config_args(r)
    r.set_defaults(func=cmd_run)

    g = sub.add_parser("grid", help="a variant x env x seed grid")
    g.add_argument("--envs", nargs="+", default=["hopper"])
    g.add_argument("--variants", nargs="+", default=["all"])
    g.add_argument("--seeds", nargs="+", type=int, default=[0])
    g.add_argument("--name", default="combou", help="MLflow experiment (grid name)")
    _add_config_args(g)
    g.set_defaults(func=cmd_grid)

    s = sub.add_parser("stage", help="rerun one stage from cache (and, with --downstream, what depends on it)")
    s.add_argument("stage_name", choices=STAGE_NAMES, metavar="NAME", help=" | ".join(STAGE_NAMES))
    s.add_argument("--env", required=True)
    s.add_argument("--variant", default=None, help="default: every variant's call of this stage")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--force", action="store_true", help="recompute even though the artifact is cached")
    s.add_argument("--downstream", action="store_true", help="also recompute every stage that reads it")
    s.add_argument("--name", default="combou")
    _add_config_args(s)
    s.set_defaults(func=cmd_stage)

    rep = sub.add_parser("report", help="Table 1 and training curves from MLflow")
    rep.add_argument("--name", default="combou", help="grid name (MLflow experiment)")
    rep.add_argument("--out", default=None, help="directory (default COMBOU_HOME/reports/NAME)")
    rep.add_argument("--drop-after-collapse", action="store_true",
                     help="the paper's Hopper rule: drop evaluations after a sudden collapse (flows/report.py; off by default)")
    rep.add_argument("--collapse-envs", nargs="+", default=["hopper"], help="envs the rule applies to")
    rep.add_argument("--collapse-fraction", type=float, default=0.5,
                     help="collapse = smoothed score below this share of the run's running best")
    rep.add_argument("--collapse-min-best", type=float, default=20.0,
                     help="only once the running best is at least this (normalized score)")
    rep.set_defaults(func=cmd_report)

    ui = sub.add_parser("ui", help="the MLflow UI on the project's tracking store")
    ui.add_argument("--host", default="127.0.0.1")
    ui.add_argument("--port", type=int, default=5000)
    ui.set_defaults(func=cmd_ui)

    datacli.register(sub)
    return p


def main(argv: Optional[list[str]] = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    for noisy in ("alembic", "mlflow", "httpx", "prefect"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    parser = build_parser()
    args = parser.parse_args(argv)
    # grid/run/stage: SIGINT and SIGTERM end the launch and every process it started (flows/lifecycle.py)
    stops = lifecycle.stop_on_signals() if args.command in lifecycle.COMMANDS else contextlib.nullcontext()
    try:
        with stops:
            return int(args.func(args) or 0)
    except CombouError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except ServerError as e:  # not the input's fault: exit 1
        print(f"error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("error: interrupted; rerun the same command to resume from the last checkpoint", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
