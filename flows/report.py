"""`combou report`: the paper's Table 1 and Figures 3-4 from MLflow.

Reads an experiment's newest finished (or diverged) child run per (env, variant, seed) and writes, to
COMBOU_HOME/reports/<name>/ (or `--out`), all logged to the grid's parent run:

- `table1.md`: first the profile and its budget (epochs x steps, network sizes), saying plainly when that
  budget is too small to compare with the paper; then per env and variant, the final score (mean of the last `run.final_window` evaluations),
  the best evaluation, both as mean ± std over seeds, the interquartile mean of the final scores with
  a 95% stratified-bootstrap interval (rliable), and the paper's Table 1 beside them;
- `runs.csv`: one row per run (its profile and budget, final, best, returns, COMBO wall time, artifact keys, MLflow run id, and
  the sha256 of its policy and of its L and U files where this machine's artifact store has them: two
  runs with the same keys, made on other machines or by other code, are bit-identical exactly when
  these agree);
- `evals.csv`: every evaluation of every run (epoch, score, return, q/push_up), the curves' numbers;
- `curves_<env>.png`: eval/normalized_score against epoch per variant (smoothed; ± std over seeds where
  there is more than one seed);
- `q_<env>.png`: q/push_up per variant against ref/data_return (the labeled data's discounted
  Monte-Carlo return), the check that the critic is neither running away nor collapsing.
`report.md` is kept as a copy of `table1.md` with the figures linked, for older links; it also shows
each run's policy where the run has a GIF under its MLflow `videos/` (the grid's `render` stage, or
`combou render`; the first by name), copied to `videos/<env>-<variant>-s<seed>.gif` beside it.

For a grid with sweep axes (`combou grid --sweep ...`), runs are told apart by their sweep point too:
`table1.md` has a table per (env, sweep point) and, per env, one table of every point's final score by
variant; `runs.csv` a `sweep.<key>` column per axis; and per env and axis, `sweep_<env>_<axis>.png`
plots the final score against the swept value (one line per variant, mean ± std over seeds; log x where
the values span a decade or more; categorical values, like data sources, in the sweep's order: the
grid's definition, then its experiment's earlier launches') with
its numbers in `sweep_<env>.csv`.

A run that diverged (its train_combo stage stopped with a DivergenceError: Q beyond `combo.max_abs_q`
or a non-finite value) is a result, not a gap: it is listed per seed as diverged, with the epoch, kept
out of the mean, std and IQM (the table counts it beside the seeds), written to `runs.csv` with status
`diverged` and the evaluations it had, and drawn as a dashed line in the curves. Runs that failed for
any other reason (a crash, a kill) are not results and are left out; rerunning the grid retries them.

`--include DIR` adds the runs of an earlier report folder that this store lacks (a study spread
over machines, or one that outlived its MLflow store; `report_files.py`); the table marks them.
`--include-at POINT DIR` adds DIR's runs without a sweep point, of the grid's (env, variant, seed)s,
as runs of the sweep point POINT: a label-budget sweep's 10k point is the main grid's runs. Such a
run replaces an `--include` folder's copy of it (a rerun in the main grid's report reaches the sweep's);
a run of this store wins over both.

The collapse rule (`collapse=CollapseRule(...)`, off by default) is the paper's treatment of Hopper:
"we ignore the data points after the sudden decrease". Written out, for the envs it names: smooth a
run's evaluation curve (the figures' EMA), track its running best; the curve has collapsed at the
first evaluation whose smoothed score is below `fraction` × the running best, once that best is at
least `min_best`. That evaluation and every later one are dropped before the final and best scores
are taken. The table says where it was applied and how many evaluations it dropped.
"""

from __future__ import annotations

import csv
import logging
import re
import warnings
from collections import Counter, defaultdict
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from combou_core.errors import CombouError
from combou_core.variants import VARIANTS
from pipeline.store import ArtifactStore, combou_home

from .milestones import write_milestones
from .records import (ARTIFACT_STAGES, CONTENT_FIELDS, PAPER_GRADIENT_STEPS, RETURN_UNIT, RUNS_CSV_FIELDS, CollapseRule,
                      RunRecord, budget_of, mean_std, point_label, unit_of)
from .report_figures import plot_env
from .report_files import included_records, write_evals
from .sweep_report import axes_of, check_point, variant_order, write_sweep
from .sweep_report import points as sweep_points
from .tracking import Tracker, tracking_uri

# The paper's Table 1 (D4RL normalized score, mean ± std; std None where the paper gives none).
PAPER = {
    ("walker2d", "b1"): (82.4, 10.2), ("hopper", "b1"): (39.9, 16.7),
    ("walker2d", "b2"): (-0.2, 0.0), ("hopper", "b2"): (29.7, 10.0),
    ("walker2d", "v1"): (100.8, 9.9), ("hopper", "v1"): (55.4, 9.3),
    ("walker2d", "v2"): (108.5, 1.6), ("hopper", "v2"): (66.5, 16.0),
    ("walker2d", "v3"): (106.1, 5.4), ("hopper", "v3"): (95.2, 8.4),
    # Quoted in the paper's text from Yu et al. 2022 ("How to Leverage Unlabeled Data in Offline RL"),
    # with the same 10k expert + 1M random transitions; no std given.
    ("hopper", "cql_uds"): (81.5, None),
}
PAPER_NOTES = {("hopper", "cql_uds"): "CQL+UDS, quoted by the paper from Yu et al. 2022 (10k expert + 1M random; no std)"}

def iqm_interval(finals: dict[str, list[float]], reps: int = 2000, seed: int = 0) -> dict[str, tuple[float, float, float]]:
    """Interquartile mean of each method's run scores and its 95% stratified-bootstrap interval (rliable)."""
    from rliable import library as rly
    from rliable import metrics

    scores = {k: np.asarray(v, dtype=float)[:, None] for k, v in finals.items() if v}  # runs x 1 task
    if not scores:
        return {}
    # arch's notice about rliable's use of `random_state`, and rliable's per-method log line (absl's
    # logger, which prints through the root logger the CLI sets to INFO)
    absl_logger = logging.getLogger("absl")
    level = absl_logger.level
    absl_logger.setLevel(logging.WARNING)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)
            point, ci = rly.get_interval_estimates(scores, lambda s: np.array([metrics.aggregate_iqm(s)]),
                                                   reps=reps, random_state=np.random.RandomState(seed))
    finally:
        absl_logger.setLevel(level)
    return {k: (float(point[k][0]), float(ci[k][0, 0]), float(ci[k][1, 0])) for k in scores}


def collect(name: str, parent_run_id: Optional[str] = None, unfinished: bool = False):
    """The grid's latest parent run and, per (env, variant, seed), the newest finished child run in the
    experiment (a later `stage --downstream` or a rerun of one variant replaces only its own rows);
    with `unfinished`, the newest child whatever its state (a run still training, or stopped midway)."""
    if not Path(tracking_uri().removeprefix("sqlite:///")).exists() and tracking_uri().startswith("sqlite:"):
        raise CombouError(f"no MLflow store at {tracking_uri()}: run `combou grid --name {name}` first")
    tr = Tracker(name, create=False)
    c = tr.client
    if parent_run_id is None:
        parents = c.search_runs([tr.experiment_id], "tags.`combou.role` = 'grid'", max_results=1,
                                order_by=["attributes.start_time DESC"])
        if not parents:
            raise CombouError(f"no grid in MLflow experiment {name!r} (store {tr.uri}): run `combou grid --name {name}` first")
        parent_run_id = parents[0].info.run_id
        filt = "tags.`combou.role` = 'run'"
    else:
        filt = f"tags.`mlflow.parentRunId` = '{parent_run_id}'"
    runs = c.search_runs([tr.experiment_id], filt, max_results=5000, order_by=["attributes.start_time DESC"])
    latest: dict = {}
    for r in runs:
        if not (unfinished or r.info.status == "FINISHED" or _diverged(r)):
            continue
        ident = (r.data.tags.get("env"), r.data.tags.get("variant"), r.data.tags.get("seed"), _sweep_tags(r))
        latest.setdefault(ident, r)
    return tr, parent_run_id, list(latest.values())


def earlier_definitions(tr: Tracker, parent: str) -> list[str]:
    """The sweep definitions of the experiment's other grid launches, newest first: the order of a
    sweep's values when the reported launch ran only some of its points."""
    grids = tr.client.search_runs([tr.experiment_id], "tags.`combou.role` = 'grid'", max_results=1000,
                                  order_by=["attributes.start_time DESC"])
    return [g.data.params["sweep"] for g in grids if g.info.run_id != parent and "sweep" in g.data.params]


def _diverged(run) -> bool:
    """A FAILED run whose training stopped on a DivergenceError (a result: the method blew up)."""
    return run.info.status == "FAILED" and "DivergenceError" in run.data.tags.get("combou.error", "")


def _sweep_tags(run) -> tuple:
    return tuple(sorted((k.removeprefix("sweep."), v) for k, v in run.data.tags.items() if k.startswith("sweep.")))


def _history(tr: Tracker, run_id: str, key: str) -> tuple[np.ndarray, np.ndarray]:
    hist = sorted(tr.client.get_metric_history(run_id, key), key=lambda m: m.step)
    return np.array([m.step for m in hist]), np.array([m.value for m in hist], dtype=float)


_INPUT_STAGES = {"split": "split", "dynamics": "train_dynamics", "reward": "train_reward", "labels": "label_unlabeled"}
"""A manifest's input names and the stages they are artifacts of."""


def content_hashes(store: ArtifactStore, policy_stage: str, policy_key: str) -> dict[str, str]:
    """The first 16 hex digits of the sha256 of a run's policy.pt and of the L.h5 and U.h5 it was trained
    from, read from the manifests in `store` (blank where the store lacks the artifact, and U's where
    the run read no U). The policy's own split may hold L alone (v1 reads U only through its model),
    so U is looked for in every split the run's artifacts came from. Keys hash configs; these say
    whether two runs of one key also computed the same numbers."""
    out = dict.fromkeys(CONTENT_FIELDS, "")
    pol = store.get(policy_stage, policy_key, verify=False) if policy_key else None
    if pol is None:
        return out
    out["sha256_policy"] = pol.manifest["files"].get("policy.pt", {}).get("sha256", "")[:16]
    todo, seen = [pol], set()
    while todo:
        art = todo.pop()
        for name, key in art.manifest.get("inputs", {}).items():
            stage = _INPUT_STAGES.get(name)
            if stage is None or (stage, key) in seen:
                continue
            seen.add((stage, key))
            a = store.get(stage, key, verify=False)
            if a is None:
                continue
            if stage == "split":
                for f in ("L", "U"):
                    sha = a.manifest["files"].get(f"{f}.h5", {}).get("sha256", "")[:16]
                    if sha and (f == "U" or art is pol):  # L: the policy's own split's
                        out[f"sha256_{f}"] = sha
            else:
                todo.append(a)
    return out


def records(tr: Tracker, children) -> list[RunRecord]:
    store = ArtifactStore()
    out = []
    for r in children:
        env, variant, seed = r.data.tags.get("env"), r.data.tags.get("variant"), r.data.tags.get("seed")
        if not env or not variant:
            continue
        epochs, scores = _history(tr, r.info.run_id, "eval/normalized_score")
        ret_epochs, returns = _history(tr, r.info.run_id, "eval/return")
        unit = RunRecord.unit
        if not len(scores) and len(returns):  # no D4RL reference returns for this env: report returns
            epochs, scores, unit = ret_epochs, returns, RETURN_UNIT
        _, epoch_s = _history(tr, r.info.run_id, "time/epoch_s")
        _, eval_s = _history(tr, r.info.run_id, "time/eval_s")
        push_up = _history(tr, r.info.run_id, "q/push_up")
        _, ref = _history(tr, r.info.run_id, "ref/data_return")
        window = int(float(r.data.params.get("run.final_window", 10)))
        extra = {"profile": r.data.tags.get("profile", ""), "budget": budget_of(r.data.params)[0],
                 "combo_seconds": round(float(epoch_s.sum() + eval_s.sum()), 1),
                 **{f"artifact_{s}": r.data.tags.get(f"artifact.{s}", "") for s in ARTIFACT_STAGES},
                 "cpu": r.data.tags.get("cpu", "")}
        policy_stage = "train_bc" if extra["artifact_train_bc"] else "train_combo"
        extra.update(content_hashes(store, policy_stage, extra[f"artifact_{policy_stage}"]))
        rec = RunRecord(env, variant, int(seed), r.info.run_id, epochs, scores, returns, window, push_up=push_up,
                        ref_return=float(ref[-1]) if len(ref) else None, extra=extra, sweep=dict(_sweep_tags(r)),
                        error=r.data.tags.get("combou.error", "") if _diverged(r) else "", unit=unit)
        out.append(rec)
    return sorted(out, key=_order)


def _order(r: RunRecord) -> tuple:
    return (r.env, variant_order(r.variant), r.point, r.seed)


def _paper_cell(p) -> str:
    if p is None:
        return "—"
    return f"{p[0]:.1f} ± {p[1]:.1f}" if p[1] is not None else f"{p[0]:.1f}*"


def table_markdown(name: str, parent: str, recs: list[RunRecord], collapse: Optional[CollapseRule],
                   axes: Optional[list] = None) -> str:
    """Table 1: a table per env (per env and sweep point when the grid has sweep `axes`)."""
    envs = sorted({r.env for r in recs})
    windows = sorted({r.final_window for r in recs})
    lines = [f"# COMBOU report: {name}", "", *budget_lines(recs), "",
             f"Experiment `{name}`, newest finished run per (env, variant, seed{', sweep point' if axes else ''}); "
             f"logged to grid run `{parent}`. "
             f"**final** = mean normalized score of a run's last {'/'.join(map(str, windows))} evaluations, "
             "**best** = its best single evaluation; "
             + ("mean ± std over seeds (population std); " if _several_seeds(recs) else
                "one seed per method, so its value alone (no spread over seeds); ") +
             "**IQM** = interquartile mean of the final scores with its 95% stratified-bootstrap interval "
             "(rliable, 2000 resamples; — for a single seed). paper = the paper's Table 1 (final, mean ± std), "
             "or a number it quotes (marked *, with its source below the table). Every run is in `runs.csv`.", "",
             f"**{collapse.describe()}.**" if collapse else "No evaluations were dropped (the collapse rule is off).", "",
             _machines_line(recs), ""]
    groups = [(e, p) for e in envs for p in (sweep_points([r for r in recs if r.env == e], axes) if axes else [""])]
    for e, point in groups:
        by_v: dict[str, list[RunRecord]] = defaultdict(list)
        for r in recs:
            if r.env == e and r.point == point:
                by_v[r.variant].append(r)
        iqm = iqm_interval({v: [r.final for r in rs if not r.diverged] for v, rs in by_v.items()})
        lines += [f"## {e}" + (f": {point}" if point else ""), ""]
        if unit_of(recs, e) == RETURN_UNIT:
            lines += [f"Scores on {e} are episode returns, not normalized scores: D4RL has no reference returns "
                      "for it (`REF_RETURNS` in `combou_core/envs.py`).", ""]
        lines += ["| method | seeds | final | final IQM [95% CI] | best | paper | final per seed |",
                  "|---|---|---|---|---|---|---|"]
        for v in sorted(by_v, key=variant_order):
            rs = by_v[v]
            done = [r for r in rs if not r.diverged]
            n_div = len(rs) - len(done)
            p = PAPER.get((e, v))
            i = iqm.get(v)
            desc = VARIANTS[v].description if v in VARIANTS else ""
            per_seed = ", ".join(f"s{r.seed}: " + (f"✗ {r.diverged_at}" if r.diverged else f"{r.final:.1f}")
                                 + r.origin_mark
                                 + (f" (cut at eval {r.keep + 1})" if r.keep < len(r.scores) else "") for r in rs)
            lines.append(f"| {v.upper()} {desc} | {len(done)}" + (f" + {n_div} diverged" if n_div else "")
                         + f" | {mean_std([r.final for r in done])} | "
                         f"{f'{i[0]:.1f} [{i[1]:.1f}, {i[2]:.1f}]' if i and len(done) > 1 else '—'} | "
                         f"{mean_std([r.best for r in done])} | "
                         f"{_paper_cell(p)} | {per_seed} |")
        notes = [f"\\* {note}." for (pe, pv), note in PAPER_NOTES.items() if pe == e and pv in by_v]
        if any(r.diverged for rs in by_v.values() for r in rs):
            notes.append("✗ diverged: training stopped when Q passed `combo.max_abs_q` or a value became non-finite "
                         "(the error is in `runs.csv`); such runs are counted beside the seeds, kept out of the mean, "
                         "std and IQM, and drawn dashed in the curves.")
        for mark, what in (("†", "with its evaluation rows (curve and collapse rule as for the store's runs)"),
                           ("‡", "without evaluation rows there: its final and best as that report had them, "
                                 "no curve and no collapse rule")):
            sources = sorted({f"`{r.source}`" for rs in by_v.values() for r in rs if r.origin_mark == mark})
            if sources:
                notes.append(f"{mark} read from an earlier report ({', '.join(sources)}; `combou report --include`), "
                             f"not from this MLflow store, {what}.")
        lines += [""] + notes + ([""] if notes else [])
    return "\n".join(lines)


def _several_seeds(recs: list[RunRecord]) -> bool:
    return any(n > 1 for n in Counter((r.env, r.variant, r.point) for r in recs).values())


def budget_lines(recs: list[RunRecord]) -> list[str]:
    """The profile and training budget of the runs (the report's first lines), and whether that budget
    can be compared with the paper's 1000 epochs x 1000 gradient steps."""
    seen = Counter((r.extra.get("profile") or "not recorded", r.extra.get("budget") or "budget not recorded")
                   for r in recs)
    lines = ["Profile " + "; ".join(f"**{p}**: {b}" + (f" ({n} runs)" if len(seen) > 1 else "")
                                    for (p, b), n in seen.most_common()) + " (`profile`, `budget` in runs.csv)."]
    steps = [int(e) * int(k) for (_, b) in seen for e, k in re.findall(r"(\d+) epochs x (\d+) steps", b)]
    if not steps:
        return lines
    share = max(steps) / PAPER_GRADIENT_STEPS
    of_paper = f"{max(steps):,} gradient steps per run, {100 * share:.2g}% of the paper's 1000 epochs x 1000 steps"
    if share < 0.05:
        lines += ["", f"**This budget is too small to compare with the paper** ({of_paper}): these scores check that "
                      "every stage runs, they are not results. For results, train with `--profile study` or `paper`."]
    elif share < 1:
        lines += ["", f"A smaller budget than the paper's ({of_paper}): its column is a reference, not a like-for-like "
                      "comparison."]
    return lines


def _machines_line(recs: list[RunRecord]) -> str:
    """Which CPUs trained the policies: runs pooled from several machines say so, since one key gives
    other numbers on another CPU's kernels (seeds stay comparable, digits do not)."""
    cpus = Counter(r.extra.get("cpu") or "a CPU not recorded (made before runs recorded it)" for r in recs)
    return "Policies trained on: " + "; ".join(f"{n} run{'s' * (n > 1)} on {c}" for c, n in cpus.most_common()) \
        + " (`cpu` in runs.csv)."


def write_report(name: str = "combou", out_dir: Optional[str] = None, parent_run_id: Optional[str] = None,
                 collapse: Optional[CollapseRule] = None, include: Sequence[str] = (),
                 include_at: Sequence[tuple[dict, str]] = (), at_epochs: Sequence[int] = ()):
    tr, parent, children = collect(name, parent_run_id)
    recs = [r for r in records(tr, children) if len(r.scores) or r.diverged]  # diverged before a first evaluation too
    definition = tr.client.get_run(parent).data.params.get("sweep")
    if include or include_at:  # read before anything is written: `--out` may be one of them
        own = {r.ident for r in recs}
        recs = recs + included_records(include, own)
        if include_at and not recs:
            raise CombouError(f"grid {parent} in {name!r} has no finished runs with evaluations to report: "
                              "--include-at adds a point to the grid's own runs")
        grid_runs = {(r.env, r.variant, str(r.seed)) for r in recs}
        for point, folder in include_at:
            check_point(point, definition, name)
            got = included_records([folder], set(), at=point, only=grid_runs)
            if not got:
                raise CombouError(f"--include-at {point_label(point)} {folder}: no run there without a sweep point, "
                                  "of this grid's envs, variants and seeds")
            # The store's own run of that point wins; otherwise FOLDER's run replaces an `--include`
            # folder's copy of it, so that a rerun in the other grid's report reaches this one.
            got = [r for r in got if r.ident not in own]
            replaced = {r.ident for r in got}
            recs = [r for r in recs if r.ident not in replaced] + got
        recs = sorted(recs, key=_order)
    if collapse is not None:  # every run with its evaluations, the store's and the included ones
        for r in recs:
            if r.env in collapse.envs and not r.summary:
                r.keep = collapse.cut(r.scores)
    # At the milestones, runs still training count too: each is read only at the epochs it reached.
    at_recs = ([r for r in records(tr, collect(name, parent_run_id, unfinished=True)[2]) if len(r.scores)]
               if at_epochs else [])
    if at_recs:
        have = {r.ident for r in at_recs}
        at_recs = sorted(at_recs + [r for r in recs if r.ident not in have], key=_order)
    if not recs and not at_recs:
        raise CombouError(f"grid {parent} in {name!r} has no finished runs with evaluations to report")
    out = Path(out_dir) if out_dir else combou_home() / "reports" / name
    out.mkdir(parents=True, exist_ok=True)
    axes = axes_of(recs, [definition, *earlier_definitions(tr, parent)]) if any(r.sweep for r in recs) else []
    md = (table_markdown(name, parent, recs, collapse, axes) if recs else
          f"# {name}: no run has finished yet; the milestones below read the runs in progress\n")
    sweep_files: list[Path] = []
    if axes:
        overview, sweep_files = write_sweep([r for r in recs if r.sweep and not r.diverged], axes, out)
        md += "\n" + overview
    (out / "table1.md").write_text(md + "\n")
    with open(out / "runs.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=RUNS_CSV_FIELDS + tuple(f"sweep.{k}" for k, _ in axes))
        w.writeheader()
        for r in recs:
            w.writerow(r.row())
    write_evals(recs, out / "evals.csv")
    pngs = [p for p in sweep_files if p.suffix == ".png"]
    for e in sorted({r.env for r in recs if len(r.scores)}):  # not for an env of included summaries only
        for kind in ("curves", "q"):
            png = out / f"{kind}_{e}.png"
            plot_env(recs, e, kind, png, tuple(sweep_points(recs, axes)) if axes else ("",))
            pngs.append(png)
    if at_epochs:  # each run read at the budgets it reached (flows/milestones.py)
        milestones, budget_pngs = write_milestones(at_recs, sorted(at_epochs), PAPER, out)
        md += "\n" + milestones
        pngs = budget_pngs + pngs
    full = md + "\n" + "\n".join(f"![{p.stem}]({p.name})" for p in pngs) + "\n"
    gifs = policy_gifs(tr, recs, out / "videos")
    if gifs:
        full += "\n" + policies_markdown(gifs, out) + "\n"
    (out / "report.md").write_text(full)
    for p in [out / "table1.md", out / "runs.csv", out / "evals.csv", out / "report.md", *pngs,
              *([out / "milestones.md"] if at_epochs else []), *(f for f in sweep_files if f.suffix == ".csv")]:
        tr.log_artifact(parent, p, "report")
    for _, g in gifs:
        tr.log_artifact(parent, g, "report/videos")
    return full, pngs


def policy_gifs(tr: Tracker, recs: list[RunRecord], out: Path) -> list[tuple[RunRecord, Path]]:
    """Each run's first GIF under its MLflow videos/, copied to `out/<env>-<variant>-s<seed>.gif`."""
    import shutil
    import tempfile

    found = []
    for r in recs:
        if r.source:  # an included run: not in this store
            continue
        names = sorted(a.path for a in tr.client.list_artifacts(r.run_id, "videos") if a.path.endswith(".gif"))
        if not names:
            continue
        out.mkdir(parents=True, exist_ok=True)
        dst = out / f"{r.env}-{r.variant}-s{r.seed}.gif"
        with tempfile.TemporaryDirectory() as tmp:
            shutil.copyfile(tr.client.download_artifacts(r.run_id, names[0], tmp), dst)
        found.append((r, dst))
    return found


def policies_markdown(gifs: list[tuple[RunRecord, Path]], out: Path) -> str:
    lines = ["## Policies", "",
             "Each run's deterministic final policy: the first GIF logged under its MLflow `videos/` (the "
             "grid's `render` stage shows the first episode(s) of the final evaluation). "
             "`combou render RUN_ID` writes a full-size MP4 and logs it there too.", ""]
    for e in sorted({r.env for r, _ in gifs}):
        lines += [f"### {e}", "", "| run | policy |", "|---|---|"]
        for r, g in (x for x in gifs if x[0].env == e):
            lines.append(f"| {r.variant.upper()} seed {r.seed} | ![{g.stem}]({g.relative_to(out).as_posix()}) |")
        lines.append("")
    return "\n".join(lines)
