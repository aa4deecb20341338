"""`combou`: the command line. Every user error is one line on stderr and exit code 2, before compute.

COMBOU_HOME is checked first, for every command (`check_home`); `--help` and `--version` need no home
and print before that check. Importing this module creates nothing.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import sys
import tempfile
from collections import Counter
from typing import Optional

from . import configure_environment

configure_environment()

import combou_core  # noqa: E402
from combou_core.errors import CombouError  # noqa: E402
from combou_core.variants import VARIANT_GROUPS, VARIANTS, resolve_variants  # noqa: E402
from pipeline.store import combou_home  # noqa: E402

from . import lifecycle  # noqa: E402
from .supervisor import ServerError  # noqa: E402


class _StageNames:
    """`pipeline.stages.STAGE_ORDER`, the stages `combou stage` can rerun, read when first needed (for
    `combou stage`'s parsing or help): that module imports torch, which `combou --help` does not."""

    def _names(self) -> tuple[str, ...]:
        from pipeline.stages import STAGE_ORDER

        return STAGE_ORDER

    def __iter__(self):
        return iter(self._names())

    def __contains__(self, name) -> bool:
        return name in self._names()

    def __len__(self) -> int:
        return len(self._names())


STAGE_NAMES = _StageNames()
LAST_GRID = "the grid launched last"
VARIANTS_HELP = (" | ".join(VARIANTS) + " | groups: " +
                 "; ".join(f"{g} = {' '.join(v)}" for g, v in VARIANT_GROUPS.items()))


def _variants(names: list[str]) -> list[str]:
    """Names and groups: `all` is the paper's five variants (as it always was), `baselines` the
    comparisons (CQL, CQL+UDS, CDS+UDS, COMBO+CDS, BC), `ablations` the rollout-start ablations;
    `all baselines` is both of the first two."""
    return resolve_variants(names)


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


def _config(args, sweep_ok: bool = False):
    from pipeline.config import load_config

    return load_config(args.profile, tuple(args.config or ()), tuple(args.set or ()), sweep_ok=sweep_ok)


def _sweep(args, cfg):
    """The launch's sweep (config files' [sweep] tables, then --sweep), every point validated now."""
    from pipeline.sweep import load_sweep

    sweep = load_sweep(tuple(args.config or ()), tuple(args.sweep or ()))
    sweep.points(cfg)
    return sweep


def _add_config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--profile", default="smoke",
                   help="smoke (3 epochs x 50 steps: a check that it runs) | cpu | study | budget (the study "
                        "on the paper's 1000-epoch schedule) | paper (pipeline/profiles/*.toml)")
    p.add_argument("--config", action="append", metavar="FILE",
                   help="TOML or YAML file merged over the profile (repeatable)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override, e.g. combo.cql_weight=1.0 (repeatable; applied after --config)")
    p.add_argument("--runner", default="local", help="where stages run: local (threads) | process | dask | ray")
    p.add_argument("--workers", type=int, default=None,
                   help="stages run at once (default: chosen for this machine, flows/parallelism.py)")
    p.add_argument("--address", default=None, help="Dask scheduler / Ray cluster address")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def _add_dry_run_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--dry-run", action="store_true",
                   help="say what would run (per run, each stage not cached: to compute, or resumes at epoch N) "
                        "and run nothing")


def check_home() -> None:
    """CombouError unless COMBOU_HOME can be used: a directory this process can write in, or one it
    can create in an existing directory. Probed with an unnamed temporary file: nothing is left."""
    home = combou_home()
    fix = "set COMBOU_HOME to a directory you can write (default: ./.combou in the current folder)"
    if home.exists() and not home.is_dir():
        raise CombouError(f"COMBOU_HOME {home} is not a directory; {fix}")
    where = home if home.exists() else home.parent
    if not where.exists():
        raise CombouError(f"COMBOU_HOME {home}: its parent {where} does not exist; create it, or {fix}")
    if not where.is_dir():
        raise CombouError(f"COMBOU_HOME {home}: {where} is not a directory; {fix}")
    try:
        with tempfile.TemporaryFile(dir=where):
            pass
    except OSError as e:
        raise CombouError(f"COMBOU_HOME {home} cannot be written ({where}: {e.strerror}); {fix}") from None


def _print_outcome(out) -> int:
    print(f"grid {out.name}: {len(out.runs)} run(s) in {out.seconds:.1f} s, MLflow parent run {out.parent_run_id}")
    for r in out.runs:
        key = next((k for k in ("final/normalized_score", "final/return") if k in r.metrics), None)
        s = f"{key} {r.metrics[key]:.1f}" if key else r.error  # final/return: no D4RL reference returns
        point = f" {r.sweep}" if r.sweep else ""
        print(f"  {r.env} {r.variant} seed {r.seed}{point}: {r.status.lower()}  {s}")
    computed = sum(1 for s in out.stages if s["how"] == "computed")
    cached = sum(1 for s in out.stages if s["how"] == "cached")
    print(f"stages: {computed} computed, {cached} cached, {len(out.stages) - computed - cached} failed or skipped")
    if out.failed:
        print(f"error: {len(out.failed)} run(s) failed; first: {out.failed[0].error}", file=sys.stderr)
        return 1
    return 0


def _print_dry_run(name: str, planned) -> int:
    """Per run, the stages that would not come from the cache; then the unique stage calls by state."""
    from pipeline.runner import CALL_STATES

    print(f"dry run of grid {name}: {len(planned)} run(s); nothing was computed, written or started")
    kinds = {}
    for r in planned:
        point = f" {r.sweep}" if r.sweep else ""
        todo = [f"{c.stage} {state}" for c, state in r.states if state.kind != "cached"]
        print(f"  {r.env} {r.variant} seed {r.seed}{point}: " + ("; ".join(todo) if todo else "every stage cached"))
        kinds.update({c.key: state.kind for c, state in r.states})
    counts = Counter(kinds.values())
    print(f"stage calls: {len(kinds)} (a shared one once): "
          + ", ".join(f"{counts[k]} {k}" for k in CALL_STATES if counts[k]))
    return 0


def cmd_grid(args) -> int:
    from .flows import grid
    from .grid_plan import dry_run

    sweeping = args.command == "grid"  # `run` is one point: no sweeps
    cfg = _config(args, sweep_ok=sweeping)
    sweep = _sweep(args, cfg) if sweeping else None
    envs, variants, seeds = _envs(args.envs), _variants(args.variants), _seeds(args.seeds)
    if args.dry_run:
        return _print_dry_run(args.name, dry_run(cfg, envs, variants, seeds, sweep))
    out = grid(cfg, envs, variants, seeds, name=args.name, runner=args.runner, workers=args.workers,
               address=args.address, progress=not args.quiet, sweep=sweep)
    return _print_outcome(out)


def cmd_run(args) -> int:
    args.envs, args.variants, args.seeds = [args.env], [args.variant], [args.seed]
    return cmd_grid(args)


def cmd_stage(args) -> int:
    from .flows import grid, rerun_stages, stage_line

    cfg = _config(args)
    envs = _envs([args.env])
    variants = _variants([args.variant] if args.variant else ["all"])
    seeds = _seeds([args.seed])
    if not args.force:
        raise CombouError("combou stage reruns a stage: add --force (cached stages are reused by run/grid anyway)")
    if args.downstream:
        out = grid(cfg, envs, variants, seeds, name=args.name, runner=args.runner, workers=args.workers,
                   address=args.address, force_stages=(args.stage_name,), downstream=True, progress=not args.quiet)
        return _print_outcome(out)
    for r in rerun_stages(cfg, envs, variants, seeds, args.stage_name, progress=not args.quiet):
        print(stage_line(r))
    return 0


def cmd_report(args) -> int:
    from pipeline.sweep import parse_point

    from .report import CollapseRule, write_report
    from .tracking import mark_stale_runs

    include_at = [(parse_point(point), folder) for point, folder in args.include_at]
    if any(e < 1 for e in args.at_epochs):
        raise CombouError(f"--at-epochs: epochs must be >= 1, got {args.at_epochs}")
    mark_stale_runs()  # a launch killed outright left its runs RUNNING

    collapse = None
    if args.drop_after_collapse:
        collapse = CollapseRule(tuple(_short(e) for e in args.collapse_envs), args.collapse_fraction,
                                args.collapse_min_best)
    md, pngs = write_report(args.name, args.out, collapse=collapse, include=args.include, include_at=include_at,
                            at_epochs=args.at_epochs)
    print(md)
    for p in pngs:
        print(p)
    return 0


def cmd_ui(args) -> int:
    from .mlflow_view import base_url, runs_url
    from .tracking import grid_to_browse, mark_stale_runs
    from .ui_server import check_bindable, mlflow_ui

    check_bindable(args.host, args.port)  # a busy port or bad address: one line, exit 2, no server spew
    mark_stale_runs()  # a launch killed outright left its runs RUNNING: the UI shows them KILLED
    grid = grid_to_browse(args.name)  # an unknown grid fails here (exit 2), before any server starts
    page = runs_url(base_url(args.host, args.port), grid[1] if grid else None)
    line = f"grid {grid[0]}: {page}" if grid else f"no grid in the store yet; experiments: {page}"
    return mlflow_ui(args.host, args.port, page, open_browser=args.open, ready_line=line)


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """argparse's defaults in --help, but not where there is none to show (None, a flag's False) or
    where the help already says what the default is."""

    def _get_help_string(self, action):
        text = action.help or ""
        d = action.default
        if d is None or d is False or d is argparse.SUPPRESS or "default" in text or not action.option_strings:
            return text
        shown = " ".join(map(str, d)) if isinstance(d, (list, tuple)) else str(d)
        return f"{text} (default: {shown.replace('%', '%%')})"


def _formatted(parser: argparse.ArgumentParser) -> None:
    """`HelpFormatter` for the parser and every subcommand's parser under it."""
    parser.formatter_class = HelpFormatter
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                _formatted(sub)


def build_parser() -> argparse.ArgumentParser:
    from pipeline import datacli, portablecli

    from . import policycli

    p = argparse.ArgumentParser(prog="combou", description="COMBO with unlabeled data: pipeline, grids, reports. "
                                "State (artifacts, MLflow, Prefect) lives in COMBOU_HOME (default ./.combou).")
    p.add_argument("--version", action="version", version=f"combou {combou_core.__version__}")
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("run", help="one (env, variant, seed) run")
    r.add_argument("--env", required=True, help="hopper, walker2d or a gymnasium id")
    r.add_argument("--variant", required=True, help=" | ".join(VARIANTS))
    r.add_argument("--seed", type=int, default=0, help="the run's seed")
    r.add_argument("--name", default="combou", help="MLflow experiment (grid name)")
    _add_config_args(r)
    _add_dry_run_arg(r)
    r.set_defaults(func=cmd_run)

    g = sub.add_parser("grid", help="a variant x env x seed grid")
    g.add_argument("--envs", nargs="+", default=["hopper"], help="envs: hopper, walker2d or gymnasium ids")
    g.add_argument("--variants", nargs="+", default=["all"], help=VARIANTS_HELP)
    g.add_argument("--seeds", nargs="+", type=int, default=[0], help="seeds, one run per seed")
    g.add_argument("--name", default="combou", help="MLflow experiment (grid name)")
    g.add_argument("--sweep", action="append", metavar="KEY=V1,V2,...",
                   help="a config key as one more grid axis, e.g. data.n_labeled=1000,10000,100000 (repeatable: "
                        "the product of all; also a [sweep] table in --config)")
    _add_config_args(g)
    _add_dry_run_arg(g)
    g.set_defaults(func=cmd_grid)

    s = sub.add_parser("stage", help="rerun one stage from cache (and, with --downstream, what depends on it)")
    s.add_argument("stage_name", choices=STAGE_NAMES, metavar="NAME", help="one of: %(choices)s")
    s.add_argument("--env", required=True, help="hopper, walker2d or a gymnasium id")
    s.add_argument("--variant", default=None,
                   help="a variant or group (default: all, the paper's five); e.g. --variant bc for train_bc")
    s.add_argument("--seed", type=int, default=0, help="the run's seed")
    s.add_argument("--force", action="store_true", help="recompute even though the artifact is cached")
    s.add_argument("--downstream", action="store_true", help="also recompute every stage that reads it")
    s.add_argument("--name", default="combou", help="MLflow experiment (grid name) of --downstream's runs")
    _add_config_args(s)
    s.set_defaults(func=cmd_stage)

    rep = sub.add_parser("report", help="Table 1 and training curves from MLflow")
    rep.add_argument("--name", default="combou", help="grid name (MLflow experiment)")
    rep.add_argument("--out", default=None, help="directory (default COMBOU_HOME/reports/NAME)")
    rep.add_argument("--include", action="append", default=[], metavar="DIR",
                     help="also the runs of an earlier report folder (its runs.csv, evals.csv) that this store "
                          "lacks; repeatable (flows/report_files.py)")
    rep.add_argument("--include-at", nargs=2, action="append", default=[], metavar=("POINT", "DIR"),
                     help="also DIR's runs without a sweep point, of this grid's envs, variants and seeds, as runs of the "
                          "sweep point POINT (KEY=VALUE[,KEY=VALUE]), e.g. --include-at data.n_labeled=10000 "
                          "results/study: a sweep point that is another grid's default (it replaces an --include folder's copy of "
                          "the same run); repeatable")
    rep.add_argument("--at-epochs", nargs="+", type=int, default=[], metavar="EPOCH",
                     help="also read every run at these epochs (final and best up to each; the budget profile's "
                          "milestones: 100 300 1000) and plot the final score against the budget (flows/milestones.py)")
    rep.add_argument("--drop-after-collapse", action="store_true",
                     help="the paper's Hopper rule: drop evaluations after a sudden collapse (flows/report.py; off by default)")
    rep.add_argument("--collapse-envs", nargs="+", default=["hopper"], help="envs the rule applies to")
    rep.add_argument("--collapse-fraction", type=float, default=0.5,
                     help="collapse = smoothed score below this share of the run's running best")
    rep.add_argument("--collapse-min-best", type=float, default=20.0,
                     help="only once the running best is at least this (normalized score)")
    rep.set_defaults(func=cmd_report)

    ui = sub.add_parser("ui", help="the MLflow UI on the project's tracking store; prints the URL of a grid's runs")
    ui.add_argument("--name", default=None, help=f"grid (MLflow experiment) to show (default: {LAST_GRID})")
    ui.add_argument("--open", action="store_true", help="open the URL in the browser once the server answers")
    ui.add_argument("--host", default="127.0.0.1",
                    help="address to bind (default 127.0.0.1: this machine only; 0.0.0.0 serves every interface)")
    ui.add_argument("--port", type=int, default=5000, help="port to bind")
    ui.set_defaults(func=cmd_ui)

    policycli.register(sub, LAST_GRID)
    datacli.register(sub)
    portablecli.register(sub)
    _formatted(p)
    return p


def main(argv: Optional[list[str]] = None) -> int:
    # our progress lines (the "combou" loggers) at INFO; every library's INFO chatter (PyOpenGL's
    # OpenGL_accelerate line, alembic, mlflow, httpx, prefect) stays off stderr
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    logging.getLogger("combou").setLevel(logging.INFO)
    set_by_hand = bool(os.environ.get("COMBOU_HOME"))
    if set_by_hand:  # a home set by hand is checked first, --help and --version included:
        try:         # a misconfigured shell is told at once, in one line
            check_home()
        except CombouError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
    parser = build_parser()
    args = parser.parse_args(argv)  # --help and --version print and exit here: the default home is not needed
    # grid/run/stage: SIGINT and SIGTERM end the launch and every process it started; expert train:
    # they stop it at its next checkpoint (flows/lifecycle.py)
    if args.command in lifecycle.COMMANDS:
        stops = lifecycle.stop_on_signals()
    elif (args.command, getattr(args, f"{args.command}_command", None)) in lifecycle.CHECKPOINTING_COMMANDS:
        stops = lifecycle.stop_at_checkpoint()
    else:
        stops = contextlib.nullcontext()
    try:
        if not set_by_hand:  # (checked above when set by hand)
            check_home()  # a home that cannot be used: one line, exit 2, for every command
        with stops as stop:
            args.stop = stop  # a lifecycle.StopRequest for the commands that checkpoint on a signal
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
