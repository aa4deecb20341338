"""The smoke grid end to end: stages, caching, MLflow structure, stage reruns, report, bad input."""

import json
import logging
import time

import pytest

from combou_core import precision
from combou_core.errors import CombouError
from flows.cli import main
from flows.flows import grid
from flows.tracking import Tracker
from pipeline.config import load_config
from pipeline.store import ArtifactStore, file_digest

VARIANTS = ["b1", "b2", "v1", "v2", "v3"]


def _runs(name):
    tr = Tracker(name)
    return tr, tr.client.search_runs([tr.experiment_id], max_results=500)


@pytest.fixture(scope="module")
def first_grid(smoke_cfg):
    t0 = time.time()
    out = grid(smoke_cfg, ["Hopper-v5"], VARIANTS, [0], name="t-grid", progress=False)
    return out, time.time() - t0


def test_smoke_grid_runs_end_to_end_with_mlflow_structure(first_grid):
    out, _ = first_grid
    assert not out.failed, [r.error for r in out.failed]
    tr, runs = _runs("t-grid")
    parents = [r for r in runs if r.data.tags.get("combou.role") == "grid"]
    children = [r for r in runs if r.data.tags.get("combou.role") == "run"]
    assert len(parents) == 1 and len(children) == 5
    pid = parents[0].info.run_id
    assert {c.data.tags["mlflow.parentRunId"] for c in children} == {pid}
    assert sorted(c.data.tags["variant"] for c in children) == VARIANTS
    for c in children:
        assert c.data.tags["env"] == "hopper" and c.data.tags["seed"] == "0" and c.data.tags["profile"] == "smoke"
        assert c.info.status == "FINISHED"
        m = c.data.metrics
        for key in ("eval/normalized_score", "eval/return", "loss/critic", "loss/conservative", "q/data", "q/ood",
                    "final/normalized_score", "best/normalized_score", "dynamics/holdout_mse"):
            assert key in m, key
        hist = tr.client.get_metric_history(c.info.run_id, "eval/normalized_score")
        assert sorted(h.step for h in hist) == [1, 2, 3]  # step = epoch, each logged once
        assert c.data.params["combo.cql_weight"] == "5.0"
        assert [a.path for a in tr.client.list_artifacts(c.info.run_id, "models")]


def test_every_manifest_and_run_records_the_matmul_precision(first_grid, smoke_cfg, home):
    from pipeline.stages import TRAINING_STAGES, stage_precision
    from pipeline.store import ArtifactStore

    out, _ = first_grid
    store = ArtifactStore(home)
    for st in out.stages:
        recorded = store.get(st["stage"], st["key"]).manifest["matmul_precision"]
        assert recorded == stage_precision(st["stage"], smoke_cfg.run.matmul_precision, "cpu"), st["stage"]
        assert recorded == "highest" or st["stage"] in TRAINING_STAGES
    tr, runs = _runs("t-grid")
    for r in runs:
        assert "train_combo=" in r.data.tags["combou.matmul_precision"]  # resolved at the launch
        assert r.data.params["run.matmul_precision"] == "auto"  # the setting
        if r.data.tags.get("combou.role") == "run":  # and what each training stage ran with
            for stage in TRAINING_STAGES:
                art = store.get(stage, r.data.tags[f"artifact.{stage}"])
                assert r.data.tags[f"matmul_precision.{stage}"] == art.manifest["matmul_precision"]


def test_rerun_computes_nothing_and_shares_the_dynamics_model(first_grid, smoke_cfg, caplog):
    out, first_seconds = first_grid
    computed = [s for s in out.stages if s["how"] == "computed"]
    dyn = [s for s in computed if s["stage"] == "train_dynamics"]
    assert len(dyn) == 2  # one on L (b1), one on L∪U shared by b2, v1, v2 and v3
    assert sum("P[L+U]" in s["label"] for s in dyn) == 1
    # R[L] reads L alone: one model for b1, b2, v1 and v3 (v2's R is on L∪U); one split of L alone
    # (b1's, and R[L]'s), one of L∪U
    assert sorted(s["label"] for s in computed if s["stage"] == "train_reward") == ["hopper/s0/R[L+U]", "hopper/s0/R[L]"]
    assert sorted(s["label"] for s in out.stages if s["stage"] == "split") == ["hopper", "hopper/L"]
    caplog.set_level(logging.INFO, logger="combou")
    t0 = time.time()
    again = grid(smoke_cfg, ["Hopper-v5"], VARIANTS, [0], name="t-grid", progress=False)
    seconds = time.time() - t0
    assert {s["how"] for s in again.stages} == {"cached"}
    assert sum("cached" in r.message for r in caplog.records) == len(again.stages)
    assert seconds < 0.5 * first_seconds
    assert [r.metrics["final/normalized_score"] for r in again.runs] == \
           [r.metrics["final/normalized_score"] for r in out.runs]


def test_a_cached_stage_line_says_when_its_artifact_was_computed(first_grid, home, caplog):
    caplog.set_level(logging.INFO, logger="combou")
    assert main(["run", "--env", "hopper", "--variant", "b1", "--seed", "0", "--name", "t-grid", "--quiet"]) == 0
    lines = [r.message for r in caplog.records if ": cached" in r.message]
    assert len(lines) >= 5  # dataset(s), split, models, policy, evaluation: all from the cache
    for line in lines:
        path = line.rsplit(" at ", 1)[1]
        m = json.loads((ArtifactStore(home).root / path / "manifest.json").read_text())
        when = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(m["created"]))
        assert f": cached (computed {when} in {m['seconds']:.1f} s) at {path}" in line, line


def test_a_stage_rerun_says_each_stage_once(first_grid, capsys, caplog):
    caplog.set_level(logging.INFO, logger="combou")
    assert main(["stage", "evaluate", "--env", "hopper", "--variant", "b1", "--seed", "0", "--force", "--quiet"]) == 0
    cap = capsys.readouterr()
    said = cap.out.splitlines() + cap.err.splitlines() + [r.message for r in caplog.records]
    lines = [ln for ln in said if ln.startswith("evaluate ")]
    assert len(lines) == 1 and ": computed (" in lines[0] and lines[0] in cap.out.splitlines(), said


def test_the_report_names_its_profile_and_budget_first(first_grid, tmp_path):
    import csv

    from flows.report import write_report

    md, _ = write_report("t-grid", out_dir=str(tmp_path / "p"))
    lines = (tmp_path / "p" / "table1.md").read_text().splitlines()
    budget = "3 epochs x 50 steps, actor 32x32, critic 32x32, models 64x64"  # pipeline/profiles/smoke.toml
    assert lines[2] == f"Profile **smoke**: {budget} (`profile`, `budget` in runs.csv)."
    assert lines[4].startswith("**This budget is too small to compare with the paper** (150 gradient steps per run, "
                               "0.015% of the paper's 1000 epochs x 1000 steps)")
    assert "one seed per method, so its value alone" in md and "mean ± std over seeds" not in md
    rows = list(csv.DictReader(open(tmp_path / "p" / "runs.csv")))
    assert rows and {(r["profile"], r["budget"]) for r in rows} == {("smoke", budget)}


def test_changing_cql_weight_reruns_only_combo_and_evaluation(first_grid):
    cfg = load_config("smoke", overrides=("combo.cql_weight=1.0",))
    out = grid(cfg, ["Hopper-v5"], ["b1"], [0], name="t-grid", progress=False)
    computed = sorted(s["stage"] for s in out.stages if s["how"] == "computed")
    assert computed == ["evaluate", "train_combo"]


def _created(home, stage):
    return {m.parent.name: json.loads(m.read_text())["created"]
            for m in (home / "artifacts" / stage).glob("*/manifest.json")}


def test_stage_force_reruns_only_that_stage_then_downstream(first_grid, home, capsys):
    dyn_before = _created(home, "train_dynamics")
    assert main(["stage", "train_dynamics", "--env", "hopper", "--variant", "v3", "--seed", "0", "--force",
                 "--quiet"]) == 0
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("train_dynamics")]
    assert len(lines) == 1 and "computed" in lines[0] and "P[L+U]" in lines[0]
    assert main(["stage", "train_dynamics", "--env", "hopper", "--variant", "v3", "--seed", "0", "--force",
                 "--downstream", "--name", "t-grid", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "stages: 3 computed" in out  # dynamics, v3's COMBO and its evaluation
    dyn_after = _created(home, "train_dynamics")
    assert dyn_after.keys() == dyn_before.keys()
    assert sum(dyn_after[k] != dyn_before[k] for k in dyn_before) == 1  # only P[L+U]; b1's P[L] untouched
    # v1 reads two splits, L alone (its R[L] and its policy) and L∪U (its P[L+U]): both are its splits
    assert main(["stage", "split", "--env", "hopper", "--variant", "v1", "--seed", "0", "--force", "--quiet"]) == 0
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("split")]
    assert sorted(ln.split(":")[0] for ln in lines) == ["split hopper", "split hopper/L"]
    assert all("computed" in ln for ln in lines)


def test_report_writes_table_runs_csv_and_pngs(first_grid, home, tmp_path):
    import csv

    import numpy as np

    from flows.report import CollapseRule, write_report

    md, pngs = write_report("t-grid", out_dir=str(tmp_path / "r"))
    assert "| B1 COMBO on L only | 1 |" in md and "39.9 ± 16.7" in md and "final IQM [95% CI]" in md
    b1_row = next(ln for ln in md.splitlines() if ln.startswith("| B1 "))
    final, iqm, best = [c.strip() for c in b1_row.split("|")[3:6]]
    assert float(final) <= float(best) and iqm == "—"  # one seed: its value, no "± 0.0", no interval
    assert "No evaluations were dropped" in md
    assert f"Policies trained on: {len(VARIANTS)} runs on {precision.cpu_model()} (`cpu` in runs.csv)." in md
    assert {p.name for p in pngs} == {"curves_hopper.png", "q_hopper.png"}
    assert all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in pngs)
    assert (tmp_path / "r" / "table1.md").read_text().startswith("# COMBOU report: t-grid")
    rows = list(csv.DictReader(open(tmp_path / "r" / "runs.csv")))
    assert sorted(r["variant"] for r in rows) == VARIANTS
    tr, runs = _runs("t-grid")
    children = {r.info.run_id: r for r in runs if r.data.tags.get("combou.role") == "run"}
    for row in rows:  # the report's final and best are the evaluate stage's, recomputed from the history
        m = children[row["mlflow_run_id"]].data.metrics
        assert float(row["final"]) == pytest.approx(m["final/normalized_score"], abs=1e-3)
        assert float(row["best"]) == pytest.approx(m["best/normalized_score"], abs=1e-3)
        assert row["artifact_train_combo"] and float(row["combo_seconds"]) > 0
        assert float(row["ref_data_return"]) > 0  # L is expert data: its discounted return is positive
        # the content hashes are the files' own: the policy's, and L's and U's of the split it came from
        # (b1 reads no U: blank; v1's policy reads L alone, its U comes through the dynamics model's split)
        store = ArtifactStore()
        policy = store.get("train_combo", row["artifact_train_combo"])
        split = store.get("split", policy.manifest["inputs"]["split"])
        assert row["sha256_policy"] == file_digest(policy.file("policy.pt"))[:16]
        assert row["sha256_L"] == file_digest(split.file("L.h5"))[:16]
        if row["variant"] == "b1":
            assert row["sha256_U"] == "" and not split.file("U.h5").exists()
        else:
            dyn = store.get("train_dynamics", policy.manifest["inputs"]["dynamics"])
            full = store.get("split", dyn.manifest["inputs"]["split"])
            assert row["sha256_U"] == file_digest(full.file("U.h5"))[:16]
        # the machine that trained it, from the policy's manifest to the run's tag and the report's column
        assert row["cpu"] == policy.manifest["versions"]["cpu"] == precision.cpu_model() != ""
    assert len({r["sha256_policy"] for r in rows}) == len(rows) and len({r["sha256_L"] for r in rows}) == 1
    assert len({r["sha256_U"] for r in rows if r["variant"] != "b1"}) == 1
    parent = max((r for r in runs if r.data.tags.get("combou.role") == "grid"), key=lambda r: r.info.start_time)
    assert {a.path for a in tr.client.list_artifacts(parent.info.run_id, "report")} >= {"report/table1.md",
                                                                                       "report/runs.csv"}

    # The collapse rule, when asked for: each run keeps exactly the evaluations the rule keeps.
    rule = CollapseRule(("hopper",), fraction=0.999, min_best=-1e9)
    md, _ = write_report("t-grid", out_dir=str(tmp_path / "c"), collapse=rule)
    assert "collapse rule applied on hopper" in md
    for row in csv.DictReader(open(tmp_path / "c" / "runs.csv")):
        hist = sorted(tr.client.get_metric_history(row["mlflow_run_id"], "eval/normalized_score"), key=lambda h: h.step)
        scores = np.array([h.value for h in hist])
        keep = rule.cut(scores)
        assert int(row["dropped_after_collapse"]) == len(scores) - keep
        if keep:
            assert float(row["final"]) == pytest.approx(scores[:keep][-int(row["final_window"]):].mean(), abs=1e-3)


def test_report_writes_every_evaluation_and_includes_an_earlier_reports_runs(first_grid, home, tmp_path, capsys):
    import csv

    from flows.report import write_report

    write_report("t-grid", out_dir=str(tmp_path / "a"))
    rows = list(csv.DictReader(open(tmp_path / "a" / "runs.csv")))
    evals = list(csv.DictReader(open(tmp_path / "a" / "evals.csv")))
    tr, _ = _runs("t-grid")
    for row in rows:  # evals.csv holds each run's whole eval/normalized_score history
        hist = sorted(tr.client.get_metric_history(row["mlflow_run_id"], "eval/normalized_score"), key=lambda h: h.step)
        mine = [e for e in evals if e["mlflow_run_id"] == row["mlflow_run_id"]]
        assert [(int(e["epoch"]), float(e["normalized_score"])) for e in mine] == [(h.step, h.value) for h in hist]
        assert row["source"] == "store"

    # Two earlier reports of runs this store lacks (other seeds): one with evals.csv, one without (and,
    # as reports before the column, without `cpu`).
    def earlier(folder, seed, with_evals, env="hopper"):
        folder.mkdir()
        with open(folder / "runs.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=[k for k in rows[0] if with_evals or k != "cpu"], extrasaction="ignore")
            w.writeheader()
            for row in rows:
                w.writerow({**row, "env": env, "seed": seed, "final": float(row["final"]) + (0 if with_evals else 1000)})
        if with_evals:
            with open(folder / "evals.csv", "w", newline="") as f:
                w = csv.DictWriter(f, fieldnames=list(evals[0]))
                w.writeheader()
                w.writerows({**e, "seed": seed} for e in evals)

    earlier(tmp_path / "b", 7, True)
    earlier(tmp_path / "c", 8, False, env="walker2d")
    md, _ = write_report("t-grid", out_dir=str(tmp_path / "d"), include=[str(tmp_path / "b"), str(tmp_path / "c")])
    got = {(r["variant"], int(r["seed"])): r for r in csv.DictReader(open(tmp_path / "d" / "runs.csv"))}
    assert len(got) == 3 * len(rows)
    for row in rows:
        v = row["variant"]
        assert got[(v, 0)]["source"] == "store"
        # with evaluation rows: final and best recomputed from them, so the same as the store's run
        assert float(got[(v, 7)]["final"]) == pytest.approx(float(row["final"]), abs=1e-3)
        assert got[(v, 7)]["source"] == str(tmp_path / "b")
        # without: runs.csv's own numbers, as they were
        assert float(got[(v, 8)]["final"]) == pytest.approx(float(row["final"]) + 1000, abs=1e-3)
    # † for a run read with its evaluation rows, ‡ for one read as its numbers alone, each with its note
    hop, walk = (next(ln for ln in md.split(f"## {e}")[1].splitlines() if ln.startswith("| B1 "))
                 for e in ("hopper", "walker2d"))
    assert "s7: " in hop and "†" in hop and "‡" not in hop and "s8: " in walk and "‡" in walk and "†" not in walk
    assert f"† read from an earlier report (`{tmp_path / 'b'}`; " in md and "with its evaluation rows" in md
    assert f"‡ read from an earlier report (`{tmp_path / 'c'}`; " in md and "no curve and no collapse rule" in md
    assert (f"Policies trained on: {2 * len(rows)} runs on {precision.cpu_model()}; {len(rows)} runs on a CPU "
            "not recorded (made before runs recorded it)") in md
    assert {got[(v, 8)]["cpu"] for v in VARIANTS} == {""}
    assert "| B1 COMBO on L only | 2 |" in md and "## walker2d" in md
    # an env whose runs all lack evaluation rows gets no (empty) figure
    assert (tmp_path / "d" / "curves_hopper.png").exists() and not (tmp_path / "d" / "curves_walker2d.png").exists()
    d_evals = list(csv.DictReader(open(tmp_path / "d" / "evals.csv")))
    assert len(d_evals) == 2 * len(evals)  # the store's runs and b's; c's runs have none

    # A report that includes its own folder is unchanged by it (the study's results/ is kept this way).
    before = (tmp_path / "d" / "runs.csv").read_text()
    write_report("t-grid", out_dir=str(tmp_path / "d"), include=[str(tmp_path / "d")])
    assert (tmp_path / "d" / "runs.csv").read_text() == before

    # A folder with no runs.csv: one line, exit 2, nothing written.
    capsys.readouterr()
    assert main(["report", "--name", "t-grid", "--out", str(tmp_path / "e"), "--include", str(tmp_path / "nope")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no runs.csv in" in err[0] and not (tmp_path / "e").exists()


def test_report_lists_a_diverged_run_apart_from_the_mean(first_grid, smoke_cfg, tmp_path):
    import csv

    from flows.report import write_report

    # b2 as in the first grid (its stages cached), then b1 with a Q bound so low that it diverges
    grid(smoke_cfg, ["Hopper-v5"], ["b2"], [0], name="t-div", progress=False)
    out = grid(load_config("smoke", overrides=("combo.max_abs_q=1e-9",)), ["Hopper-v5"], ["b1"], [0], name="t-div",
               progress=False)
    assert [r.variant for r in out.failed] == ["b1"] and "DivergenceError" in out.failed[0].error
    md, _ = write_report("t-div", out_dir=str(tmp_path))
    b1 = next(ln for ln in md.splitlines() if ln.startswith("| B1 "))
    assert "| 0 + 1 diverged | — |" in b1 and "s0: ✗ diverged at epoch 1" in b1
    b2 = next(ln for ln in md.splitlines() if ln.startswith("| B2 "))
    assert "| 1 |" in b2 and "✗" not in b2
    rows = {r["variant"]: r for r in csv.DictReader(open(tmp_path / "runs.csv"))}
    assert rows["b1"]["status"] == "diverged" and "max_abs_q" in rows["b1"]["error"] and rows["b1"]["final"] == ""
    assert rows["b2"]["status"] == "finished" and rows["b2"]["error"] == "" and float(rows["b2"]["final"]) == float(rows["b2"]["final"])


def test_collapse_rule_cuts_at_the_first_sudden_drop():
    import numpy as np

    from flows.report import CollapseRule, RunRecord

    scores = np.array([5, 30, 60, 80, 82, 81, 10, 5, 70, 90], dtype=float)
    rule = CollapseRule(fraction=0.5, min_best=20)
    keep = rule.cut(scores)
    assert keep == 7  # smoothed: best 70.7 at index 5, 46.4 at 6 (kept: the EMA lags), 29.9 < 0.5 x 70.7 at 7
    rec = RunRecord("hopper", "b1", 0, "r", np.arange(10), scores, scores * 30, final_window=3, keep=keep)
    assert rec.final == pytest.approx(np.mean([82, 81, 10])) and rec.best == 82
    assert CollapseRule(min_best=1000).cut(scores) == 10  # a best below min_best never counts as a collapse
    with pytest.raises(CombouError, match="collapse fraction"):
        CollapseRule(fraction=1.5)


def test_report_scores_an_env_without_reference_returns_by_its_returns(home, tmp_path):
    """InvertedPendulum has no D4RL reference returns: its runs log eval/return only, and the report
    (table, curves, evals.csv, and a report that includes it) scores them by return, saying so."""
    import csv

    from flows.report import write_report

    cfg = load_config("smoke", overrides=("data.labeled_source=random",))
    out = grid(cfg, ["InvertedPendulum-v5"], ["b1"], [0], name="t-pendulum", progress=False)
    assert not out.failed, [r.error for r in out.failed]
    tr, runs = _runs("t-pendulum")
    child = next(r for r in runs if r.data.tags.get("combou.role") == "run")
    returns = [h.value for h in sorted(tr.client.get_metric_history(child.info.run_id, "eval/return"),
                                       key=lambda h: h.step)]
    assert returns and not tr.client.get_metric_history(child.info.run_id, "eval/normalized_score")
    window = cfg.run.final_window
    assert child.data.metrics["final/return"] == pytest.approx(sum(returns[-window:]) / len(returns[-window:]))
    assert child.data.metrics["best/return"] == pytest.approx(max(returns))

    md, pngs = write_report("t-pendulum", out_dir=str(tmp_path / "a"))
    assert "Scores on InvertedPendulum-v5 are episode returns, not normalized scores" in md
    row = next(csv.DictReader(open(tmp_path / "a" / "runs.csv")))
    assert int(row["final_window"]) == window
    assert float(row["final"]) == pytest.approx(sum(returns[-window:]) / len(returns[-window:]), abs=1e-3)
    assert float(row["best"]) == pytest.approx(max(returns), abs=1e-3) and row["final"] == row["final_return"]
    evals = list(csv.DictReader(open(tmp_path / "a" / "evals.csv")))
    assert [float(e["return"]) for e in evals] == pytest.approx(returns)
    assert {e["normalized_score"] for e in evals} == {""}  # no normalized score is made up
    assert tmp_path / "a" / "curves_InvertedPendulum-v5.png" in pngs

    # Read back as `--include` reads an earlier report folder: still scored by return.
    from flows.report_files import included_records

    (rec,) = included_records([str(tmp_path / "a")], set())
    assert rec.unit == "episode return" and list(rec.scores) == pytest.approx(returns)
    assert rec.final == pytest.approx(float(row["final"]), abs=1e-3)
