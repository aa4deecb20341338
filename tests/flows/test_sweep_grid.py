"""Sweep grids at the smoke profile: stages shared across points run once, MLflow runs carry their
sweep point (tags, names, the parent's definition), and the report plots final score per swept value."""

import csv
import os
from collections import Counter

import matplotlib.collections
import matplotlib.colors
import numpy as np
import pytest

from flows.flows import grid
from flows.report import collect, records, write_report
from flows.sweep_report import axes_of, merged_order, sweep_figure
from flows.tracking import Tracker
from pipeline.store import file_digest
from pipeline.sweep import load_sweep


def _stage_counts(out, how=None):
    return Counter(s["stage"] for s in out.stages if how is None or s["how"] == how)


@pytest.fixture(scope="module")
def cql_grid(smoke_cfg):
    # seed 7: no other test trains models for it, so every model stage here is computed by this grid
    sweep = load_sweep(sweeps=("combo.cql_weight=0.5,2",))
    return grid(smoke_cfg, ["hopper"], ["b1", "v3"], [7], name="t-sweep-cql", progress=False, sweep=sweep)


@pytest.fixture(scope="module")
def n_grid(smoke_cfg):
    sweep = load_sweep(sweeps=("data.n_labeled=500,5000",))
    return grid(smoke_cfg, ["hopper"], ["b1", "v3"], [8], name="t-sweep-n", progress=False, sweep=sweep)


@pytest.fixture(scope="module")
def u_grid(smoke_cfg):
    sweep = load_sweep(sweeps=("data.n_unlabeled=5000,20000",))
    return grid(smoke_cfg, ["hopper"], ["b1", "v3"], [9], name="t-sweep-u", progress=False, sweep=sweep)


def test_a_sweep_over_u_trains_a_variant_that_reads_no_u_once(u_grid):
    out = u_grid
    assert not out.failed, [r.error for r in out.failed]
    assert len(out.runs) == 4
    computed = [s for s in out.stages if s["how"] == "computed"]
    policies = sorted(s["label"] for s in computed if s["stage"] == "train_combo")
    # b1's policy serves both points (no point in its label); v3's, one each
    assert policies == ["hopper/b1/s9", "hopper/v3/s9 [n_unlabeled=20000]", "hopper/v3/s9 [n_unlabeled=5000]"]
    assert _stage_counts(out, "computed")["evaluate"] == 3
    # R[L] reads no U either: one model for b1 and both of v3's points; P[L+U] and the labels, one per point
    assert sorted(s["label"] for s in computed if s["stage"] == "train_reward") == ["hopper/s9/R[L]"]
    assert _stage_counts(out, "computed")["label_unlabeled"] == 2
    splits = {s["label"].split(" [")[0]: s for s in out.stages if s["stage"] == "split"}
    alone = splits.pop("hopper/L")
    assert not os.path.exists(os.path.join(alone["path"], "U.h5")) and int(alone["metrics"]["split/unlabeled"]) == 0
    (with_u,) = splits.values()  # v3's two splits share one label, with their points
    assert file_digest(os.path.join(alone["path"], "L.h5")) == file_digest(os.path.join(with_u["path"], "L.h5"))
    # MLflow: one run per point for b1 too, the same numbers, told apart by the point
    tr = Tracker("t-sweep-u")
    b1 = tr.client.search_runs([tr.experiment_id], "tags.variant = 'b1' and tags.`combou.role` = 'run'")
    assert sorted(r.info.run_name for r in b1) == ["hopper-b1-s9-n_unlabeled=20000", "hopper-b1-s9-n_unlabeled=5000"]
    assert len({r.data.tags["artifact.train_combo"] for r in b1}) == 1
    assert len({r.data.tags["combou.identity"] for r in b1}) == 2
    assert b1[0].data.metrics["final/normalized_score"] == b1[1].data.metrics["final/normalized_score"]
    assert {r.info.status for r in b1} == {"FINISHED"}


def test_a_cql_weight_sweep_computes_data_and_models_once(cql_grid):
    out = cql_grid
    assert not out.failed, [r.error for r in out.failed]
    assert len(out.runs) == 4  # 2 variants x 2 points
    keys = [s["key"] for s in out.stages]
    assert len(keys) == len(set(keys))  # each stage call submitted once, however many runs need it
    # two splits: L alone (b1's, and R[L]'s) and L∪U (v3's), both shared by the points
    assert _stage_counts(out) == {"dataset": 2, "split": 2, "train_dynamics": 2, "train_reward": 1,
                                  "label_unlabeled": 1, "train_combo": 4, "evaluate": 4}
    computed = _stage_counts(out, "computed")
    for stage, n in {"train_dynamics": 2, "train_reward": 1, "label_unlabeled": 1, "train_combo": 4, "evaluate": 4}.items():
        assert computed[stage] == n, stage


def test_an_n_labeled_sweep_shares_the_random_data_and_u(n_grid, home):
    out = n_grid
    assert not out.failed, [r.error for r in out.failed]
    datasets = [s for s in out.stages if s["stage"] == "dataset"]
    assert sorted(s["label"].split(" [")[0] for s in datasets) == [
        "hopper-expert-500-s0", "hopper-expert-5000-s0", "hopper-random-20000-s0"]
    # per point: splits of L alone and of L∪U, dynamics on L and on L∪U, one reward model, one labelling
    assert _stage_counts(out) == {"dataset": 3, "split": 4, "train_dynamics": 4, "train_reward": 2,
                                  "label_unlabeled": 2, "train_combo": 4, "evaluate": 4}
    assert _stage_counts(out, "computed")["train_dynamics"] == 4
    splits = [s for s in out.stages if s["stage"] == "split" and "/L" not in s["label"]]
    sizes = sorted(int(s["metrics"]["split/labeled"]) for s in splits)
    assert sizes == [500, 5000]
    # U depends on neither n_labeled nor L: both splits hold one file (a hard link), not two copies
    inodes = {os.stat(os.path.join(s["path"], "U.h5")).st_ino for s in splits}
    assert len(inodes) == 1


def test_sweep_runs_are_tagged_and_named_and_the_parent_holds_the_definition(cql_grid):
    tr = Tracker("t-sweep-cql")
    runs = tr.client.search_runs([tr.experiment_id], "tags.`combou.role` = 'run'")
    assert sorted(r.info.run_name for r in runs) == [
        "hopper-b1-s7-cql_weight=0.5", "hopper-b1-s7-cql_weight=2.0",
        "hopper-v3-s7-cql_weight=0.5", "hopper-v3-s7-cql_weight=2.0"]
    for r in runs:
        w = r.data.tags["sweep.combo.cql_weight"]
        assert r.info.run_name.endswith(f"cql_weight={w}")
        assert r.data.params["combo.cql_weight"] == w
    # the MLflow filter a user types in the UI
    picked = tr.client.search_runs([tr.experiment_id], "tags.`sweep.combo.cql_weight` = '0.5'")
    assert sorted(r.data.tags["variant"] for r in picked) == ["b1", "v3"]
    parent = tr.client.get_run(cql_grid.parent_run_id)
    assert parent.data.params["sweep"] == '{"combo.cql_weight":[0.5,2.0]}'
    assert {r.data.tags["mlflow.parentRunId"] for r in runs} == {cql_grid.parent_run_id}


def test_a_grid_without_a_sweep_keeps_its_names_and_tags(smoke_cfg, cql_grid):
    out = grid(smoke_cfg.replace(combo=smoke_cfg.combo.replace(cql_weight=2.0)), ["hopper"], ["b1"], [7],
               name="t-sweep-cql", progress=False)
    (run,) = out.runs
    r = Tracker("t-sweep-cql").client.get_run(run.run_id)
    assert r.info.run_name == "hopper-b1-s7"
    assert not [k for k in r.data.tags if k.startswith("sweep.")]
    assert r.data.tags["combou.identity"] == r.data.tags["artifact.train_combo"]
    assert "sweep" not in Tracker("t-sweep-cql").client.get_run(out.parent_run_id).data.params
    # the same model as the sweep's cql_weight=2.0 point: computed once, by the sweep
    assert {s["how"] for s in out.stages} == {"cached"}


def test_the_report_plots_final_score_against_the_swept_value(cql_grid, n_grid, tmp_path):
    for name, key, log_x in (("t-sweep-cql", "combo.cql_weight", False), ("t-sweep-n", "data.n_labeled", True)):
        out = tmp_path / name
        write_report(name, str(out))
        png = out / f"sweep_hopper_{key}.png"
        assert png.stat().st_size > 10_000
        rows = list(csv.DictReader(open(out / "sweep_hopper.csv")))
        assert sorted((r["variant"], r[f"sweep.{key}"]) for r in rows) == sorted(
            (v, x) for v in ("b1", "v3") for x in (("0.5", "2.0") if key == "combo.cql_weight" else ("500", "5000")))
        tr, parent, children = collect(name)
        recs = [r for r in records(tr, children) if key in r.sweep]
        axes = axes_of(recs, [tr.client.get_run(parent).data.params.get("sweep")])
        fig = sweep_figure(recs, "hopper", key, axes)
        ax = fig.axes[0]
        lines = ax.get_lines()
        assert [ln.get_label().split()[0] for ln in lines] == ["B1", "V3"]  # one line per variant
        for ln in lines:
            variant = ln.get_label().split()[0].lower()
            finals = {r.sweep[key]: r.final for r in recs if r.variant == variant}
            expect = [finals[v] for v in dict(axes)[key]]
            assert list(ln.get_ydata()) == pytest.approx(expect)  # one seed: the mean is the run's final
        # each seed's own final as a cross in its line's colour, at its swept value
        scatters = [c for c in ax.collections if isinstance(c, matplotlib.collections.PathCollection)]
        crosses = {ln.get_label().split()[0].lower(): c for ln, c in zip(lines, scatters, strict=True)}
        x_of = dict(zip(dict(axes)[key], lines[0].get_xdata()))
        for variant, c in crosses.items():
            expect = sorted((float(x_of[r.sweep[key]]), r.final) for r in recs if r.variant == variant)
            assert np.allclose(sorted(map(tuple, c.get_offsets().tolist())), expect)
            assert tuple(c.get_facecolor()[0][:3]) == pytest.approx(matplotlib.colors.to_rgb(
                next(ln for ln in lines if ln.get_label().lower().startswith(variant)).get_color()))
        assert (ax.get_xscale() == "log") == log_x  # 500 to 5000 spans a decade; 0.5 to 2 does not
        table = (out / "table1.md").read_text()
        assert f"## hopper: {key}=" in table and "## Sweep: final score at every point" in table
        overview = table.split("## Sweep: final score at every point")[1]
        cells = [c.strip() for ln in overview.splitlines() if ln.startswith(f"| {key}=") for c in ln.split("|")[2:-1]]
        assert len(cells) == 4 and all(c.endswith(" (1)") and "±" not in c for c in cells), cells  # one seed each
        runs_csv = list(csv.DictReader(open(out / "runs.csv")))
        assert sum(bool(r[f"sweep.{key}"]) for r in runs_csv) == 4  # (t-sweep-cql also has one unswept run)


def test_a_sweep_report_takes_another_grids_runs_as_one_of_its_points(n_grid, tmp_path, capsys):
    from flows.cli import main

    own = tmp_path / "own"
    write_report("t-sweep-n", str(own))
    rows = list(csv.DictReader(open(own / "runs.csv")))
    evals = list(csv.DictReader(open(own / "evals.csv")))
    # A grid without a sweep, as a report folder: the 500-label runs with their sweep cells blank, as if
    # that grid ran n_labeled 1000 by default; a b2 run and a seed-5 run (a variant and a seed this sweep
    # lacks); and a run of another sweep (a sweep cell set), which is not a run of the default.
    main_grid = tmp_path / "main"
    main_grid.mkdir()
    base = [r for r in rows if r["sweep.data.n_labeled"] == "500"]
    assert sorted(r["variant"] for r in base) == ["b1", "v3"]
    with open(main_grid / "runs.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows({**r, "sweep.data.n_labeled": ""} for r in base)
        w.writerow({**base[0], "variant": "b2", "sweep.data.n_labeled": ""})
        w.writerow({**base[0], "seed": "5", "sweep.data.n_labeled": ""})
        w.writerow({**base[0], "seed": "9", "sweep.data.n_labeled": "7"})
    with open(main_grid / "evals.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(evals[0]))
        w.writeheader()
        w.writerows({**e, "sweep": ""} for e in evals if e["sweep"] == "data.n_labeled=500")

    out = tmp_path / "with-default"
    assert main(["report", "--name", "t-sweep-n", "--out", str(out),
                 "--include-at", "data.n_labeled=1000", str(main_grid)]) == 0
    got = list(csv.DictReader(open(out / "sweep_hopper.csv")))
    assert [(r["variant"], r["sweep.data.n_labeled"]) for r in got] == [
        (v, n) for n in ("500", "1000", "5000") for v in ("b1", "v3")]  # numeric order, not the definition's
    at = {r["variant"]: r for r in got if r["sweep.data.n_labeled"] == "1000"}
    for r in base:  # the included runs' finals, recomputed from their evaluation rows (curves kept)
        assert float(at[r["variant"]]["final_mean"]) == pytest.approx(float(r["final"]), abs=1e-3)
    runs_csv = list(csv.DictReader(open(out / "runs.csv")))
    included = [r for r in runs_csv if r["source"] == str(main_grid)]
    assert sorted((r["variant"], r["sweep.data.n_labeled"]) for r in included) == [("b1", "1000"), ("v3", "1000")]
    assert len([e for e in csv.DictReader(open(out / "evals.csv")) if e["sweep"] == "data.n_labeled=1000"]) == len(
        [e for e in evals if e["sweep"] == "data.n_labeled=500"])

    # Again over its own folder, as results/run_study.sh keeps a report: the same runs, none twice.
    before = (out / "runs.csv").read_text()
    assert main(["report", "--name", "t-sweep-n", "--out", str(out), "--include", str(out),
                 "--include-at", "data.n_labeled=1000", str(main_grid)]) == 0
    assert (out / "runs.csv").read_text() == before
    # ... and once the other grid's runs are rerun (their scores 7 higher), its report's new runs replace
    # the folder's old copies at that point; the other points keep the store's runs.
    with open(main_grid / "evals.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(evals[0]))
        w.writeheader()
        w.writerows({**e, "sweep": "", "normalized_score": float(e["normalized_score"]) + 7}
                    for e in evals if e["sweep"] == "data.n_labeled=500")
    assert main(["report", "--name", "t-sweep-n", "--out", str(out), "--include", str(out),
                 "--include-at", "data.n_labeled=1000", str(main_grid)]) == 0
    after = {(r["variant"], r["sweep.data.n_labeled"]): r for r in csv.DictReader(open(out / "runs.csv"))}
    for r in rows:
        n = r["sweep.data.n_labeled"]
        assert float(after[(r["variant"], n)]["final"]) == pytest.approx(float(r["final"]), abs=1e-3)
        if n == "500":
            assert float(after[(r["variant"], "1000")]["final"]) == pytest.approx(float(r["final"]) + 7, abs=1e-3)
    assert len(after) == len(rows) + 2

    others = tmp_path / "others"  # only runs this sweep has no (env, variant, seed) for
    others.mkdir()
    with open(others / "runs.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerow({**base[0], "variant": "b2", "sweep.data.n_labeled": ""})
    capsys.readouterr()
    for point, folder, message in (
            ("combo.cql_weight=2", main_grid, "grid 't-sweep-n' sweeps data.n_labeled; give a value for each"),
            ("data.n_labeled=1000", others, "no run there without a sweep point, of this grid's envs, variants and seeds")):
        bad = tmp_path / f"bad-{point}"
        assert main(["report", "--name", "t-sweep-n", "--out", str(bad), "--include-at", point, str(folder)]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("error: ") and "\n" not in err and message in err, err
        assert not bad.exists()
    # a sweep launched but with no run finished yet: the grid's state, not the folder's, is the error
    tr = Tracker("t-sweep-none")
    tr.client.create_run(tr.experiment_id, tags={"combou.role": "grid"})
    assert main(["report", "--name", "t-sweep-none", "--out", str(tmp_path / "none"), "--include-at",
                 "data.n_labeled=1000", str(main_grid)]) == 2
    err = capsys.readouterr().err.strip()
    assert "in 't-sweep-none' has no finished runs with evaluations to report: --include-at adds a point" in err, err
    assert not (tmp_path / "none").exists()


def test_a_categorical_axis_keeps_the_first_launchs_order_when_a_later_one_ran_some_points(home, tmp_path):
    """A U-quality sweep launched over random, medium, medium-replay, then again over its two unfinished
    points: the report's axis stays random, medium, medium-replay (not the later launch's order followed
    by the rest by name). The runs are made with the MLflow client: the order is the report's alone."""
    import json

    assert merged_order([["m", "mr"], ["r", "m", "mr"], ["x", "r"]]) == ["x", "r", "m", "mr"]
    assert merged_order([["b"], ["a", "c"]]) == ["b", "a", "c"] and merged_order([]) == []
    tr = Tracker("t-sweep-order")
    key = "data.unlabeled_source"
    # (the launch's definition, the points it finished): the first finished random only
    for values, finished in ((["random", "medium", "medium-replay"], ["random"]),
                             (["medium", "medium-replay"], ["medium", "medium-replay"])):
        parent = tr.client.create_run(tr.experiment_id, tags={"combou.role": "grid"}).info.run_id
        tr.client.log_param(parent, "sweep", json.dumps({key: values}))
        for v in finished:
            run = tr.client.create_run(tr.experiment_id, tags={
                "combou.role": "run", "mlflow.parentRunId": parent, "env": "hopper", "variant": "v3", "seed": "0",
                f"sweep.{key}": v}).info.run_id
            for epoch, score in ((1, 10.0), (2, 20.0 + len(v))):
                tr.client.log_metric(run, "eval/normalized_score", score, step=epoch)
            tr.client.set_terminated(run)
    out = tmp_path / "r"
    write_report("t-sweep-order", str(out))
    assert [r[f"sweep.{key}"] for r in csv.DictReader(open(out / "sweep_hopper.csv"))] == [
        "random", "medium", "medium-replay"]
    table = (out / "table1.md").read_text()
    assert table.index(f"## hopper: {key}=random") < table.index(f"## hopper: {key}=medium\n") < table.index(
        f"## hopper: {key}=medium-replay")
    # on the later launch's definition alone, the old reading: its order, then the rest by name
    tr_, parent, children = collect("t-sweep-order")
    recs = records(tr_, children)
    assert axes_of(recs, [tr_.client.get_run(parent).data.params["sweep"]]) == [
        (key, ["medium", "medium-replay", "random"])]


def _file_states(d):
    return {p: (p.stat().st_size, p.stat().st_mtime_ns) for p in d.rglob("*") if p.is_file()}


def test_a_dry_run_says_what_would_run_and_runs_nothing(n_grid, smoke_cfg, home, capsys):
    """`--dry-run` on the n_labeled sweep: its runs all cached; a new seed's stages to compute, its
    COMBO resuming from a checkpoint put in its scratch directory; no file of the home written. (Seed
    11: no test trains it.)"""
    from combou_core.checkpoint import atomic_save
    from combou_core.variants import VARIANTS
    from pipeline.plan import calls_of, plan_run
    from pipeline.store import ArtifactStore

    sweep = load_sweep(sweeps=("data.n_labeled=500,5000",))
    at_5000 = sweep.points(smoke_cfg)[1].config
    combo = next(iter(calls_of(plan_run(at_5000, "hopper", VARIANTS["v3"], 11, ArtifactStore()), "train_combo").values()))
    ckpt = home / "scratch" / "train_combo" / combo.key / "checkpoint.pt"
    ckpt.parent.mkdir(parents=True)
    atomic_save({"epoch": 3, "step": 30}, ckpt)
    try:
        _check_dry_runs(smoke_cfg, sweep, home, capsys)
    finally:  # a stand-in, not a checkpoint a trainer could resume from
        ckpt.unlink()


def _check_dry_runs(smoke_cfg, sweep, home, capsys):
    from flows.cli import main
    from flows.grid_plan import dry_run

    before = _file_states(home)
    argv = ["grid", "--envs", "hopper", "--variants", "b1", "v3", "--name", "t-sweep-n", "--sweep",
            "data.n_labeled=500,5000", "--quiet", "--dry-run", "--seeds"]
    assert main(argv + ["8"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "dry run of grid t-sweep-n: 4 run(s); nothing was computed, written or started"
    assert sorted(lines[1:5]) == sorted(f"  Hopper-v5 {v} seed 8 n_labeled={n}: every stage cached"
                                        for v in ("b1", "v3") for n in (500, 5000))
    assert lines[5].startswith("stage calls: ") and lines[5].endswith(" cached")  # and nothing else
    assert main(argv + ["11"]) == 0
    out = capsys.readouterr().out
    assert ("Hopper-v5 v3 seed 11 n_labeled=5000: train_dynamics to compute; train_reward to compute; "
            "label_unlabeled to compute; train_combo resumes at epoch 3; evaluate to compute") in out
    assert ("Hopper-v5 b1 seed 11 n_labeled=500: train_dynamics to compute; train_reward to compute; "
            "train_combo to compute; evaluate to compute") in out
    # seed 11's models: P[L] (b1) and P[L+U] (v3) at each point, and one R[L] (both read it) at each; the
    # data is the sweep's, cached
    planned = dry_run(smoke_cfg, ["hopper"], ["b1", "v3"], [11], sweep)
    kinds = Counter({c.key: (c.stage, s.kind) for r in planned for c, s in r.states}.values())
    assert kinds[("train_combo", "resumes")] == 1 and kinds[("train_combo", "to compute")] == 3
    assert kinds[("train_dynamics", "to compute")] == 4 and kinds[("train_reward", "to compute")] == 2
    assert {k for stage, k in kinds if stage in ("dataset", "split")} == {"cached"}
    assert _file_states(home) == before  # no artifact, MLflow run, lock or Prefect file
