"""The smoke grid end to end: stages, caching, MLflow structure, stage reruns, report, bad input."""

import json
import logging
import time

import pytest

from flows.cli import main
from flows.flows import grid
from flows.tracking import Tracker
from pipeline.config import load_config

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


def test_rerun_computes_nothing_and_shares_the_dynamics_model(first_grid, smoke_cfg, caplog):
    out, first_seconds = first_grid
    computed = [s for s in out.stages if s["how"] == "computed"]
    dyn = [s for s in computed if s["stage"] == "train_dynamics"]
    assert len(dyn) == 2  # one on L (b1), one on L∪U shared by b2, v1, v2 and v3
    assert sum("P[L+U]" in s["label"] for s in dyn) == 1
    caplog.set_level(logging.INFO, logger="combou")
    t0 = time.time()
    again = grid(smoke_cfg, ["Hopper-v5"], VARIANTS, [0], name="t-grid", progress=False)
    seconds = time.time() - t0
    assert {s["how"] for s in again.stages} == {"cached"}
    assert sum("cached" in r.message for r in caplog.records) == len(again.stages)
    assert seconds < 0.5 * first_seconds
    assert [r.metrics["final/normalized_score"] for r in again.runs] == \
           [r.metrics["final/normalized_score"] for r in out.runs]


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


def test_report_writes_table_and_png(first_grid, home):
    from flows.report import write_report

    md, pngs = write_report("t-grid")
    assert "| B1 COMBO on L only |" in md and "39.9 ± 16.7" in md
    assert pngs and pngs[0].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    tr, runs = _runs("t-grid")
    parent = max((r for r in runs if r.data.tags.get("combou.role") == "grid"), key=lambda r: r.info.start_time)
    assert {a.path for a in tr.client.list_artifacts(parent.info.run_id, "report")} >= {"report/report.md"}
