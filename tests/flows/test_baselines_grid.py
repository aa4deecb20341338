"""The baselines (CQL, CQL+UDS, CDS+UDS, COMBO+CDS, BC) in the smoke grid on Hopper: the same flow,
cache, MLflow structure and report as the paper's variants; a second run computes nothing."""

import csv
import logging

import pytest

from combou_core.variants import BASELINES
from flows.cli import build_parser, _variants
from flows.flows import grid
from flows.tracking import Tracker
from pipeline.config import load_config

NAME = "t-baselines"


@pytest.fixture(scope="module")
def baselines_cfg():
    """The smoke profile with one dynamics and reward setting changed: combo_cds trains its own P[L+U]
    and R[L+U] rather than computing v2's for test_grid (which counts the models its grid computes in
    this session's shared store)."""
    return load_config("smoke", overrides=("dynamics.max_epochs=3", "reward.max_epochs=3"))


@pytest.fixture(scope="module")
def baselines_grid(baselines_cfg):
    return grid(baselines_cfg, ["Hopper-v5"], list(BASELINES), [0], name=NAME, progress=False)


def test_baselines_grid_runs_with_their_own_stages_and_tags(baselines_grid):
    out = baselines_grid
    assert not out.failed, [r.error for r in out.failed]
    assert sorted(r.variant for r in out.runs) == sorted(BASELINES)
    # Only combo_cds trains models: one P and one R, both on L∪U (v2's, at the same settings).
    by_stage = {}
    for s in out.stages:
        by_stage.setdefault(s["stage"], []).append(s["label"])
    assert by_stage["train_dynamics"] == ["hopper/s0/P[L+U]"] and by_stage["train_reward"] == ["hopper/s0/R[L+U]"]
    assert "label_unlabeled" not in by_stage
    assert by_stage["train_bc"] == ["hopper/bc/s0"]
    assert sorted(by_stage["train_combo"]) == sorted(f"hopper/{v}/s0" for v in BASELINES if v != "bc")
    tr = Tracker(NAME)
    children = [r for r in tr.client.search_runs([tr.experiment_id], max_results=100)
                if r.data.tags.get("combou.role") == "run"]
    tags = {c.data.tags["variant"]: c.data.tags for c in children}
    assert set(tags) == set(BASELINES)
    for v, t in tags.items():
        assert t["family"] == "baseline" and t["learner"] == ("bc" if v == "bc" else "combo")
        assert t["model_based"] == ("true" if v == "combo_cds" else "false")
        assert ("artifact.train_dynamics" in t) == (v == "combo_cds")
        assert ("artifact.train_bc" in t) == (v == "bc") and ("artifact.train_combo" in t) == (v != "bc")
    for c in children:
        m, v = c.data.metrics, c.data.tags["variant"]
        assert "eval/normalized_score" in m and "final/normalized_score" in m
        assert ("loss/bc" in m) == (v == "bc") and ("loss/conservative" in m) == (v != "bc")
        assert ("cds/kept_fraction" in m) == (v in ("cds_uds", "combo_cds"))
        assert ("rollout/transitions" in m) == (v == "combo_cds")
        assert [a.path for a in tr.client.list_artifacts(c.info.run_id, "models")]


def test_baselines_rerun_computes_nothing(baselines_grid, baselines_cfg, caplog):
    caplog.set_level(logging.INFO, logger="combou")
    again = grid(baselines_cfg, ["Hopper-v5"], list(BASELINES), [0], name=NAME, progress=False)
    assert not again.failed
    assert {s["how"] for s in again.stages} == {"cached"}
    assert len(again.stages) == len(baselines_grid.stages)
    assert sorted(r.metrics["final/normalized_score"] for r in again.runs) == \
           sorted(r.metrics["final/normalized_score"] for r in baselines_grid.runs)


def test_report_lists_the_baselines_with_the_papers_quoted_cql_uds(baselines_grid, tmp_path):
    from flows.report import write_report

    md, pngs = write_report(NAME, out_dir=str(tmp_path))
    for v in BASELINES:
        assert f"| {v.upper()} " in md
    cql_uds_row = next(line for line in md.splitlines() if line.startswith("| CQL_UDS "))
    assert "| 81.5* |" in cql_uds_row
    assert "CQL+UDS, quoted by the paper from Yu et al. 2022" in md
    rows = list(csv.DictReader(open(tmp_path / "runs.csv")))
    bc = next(r for r in rows if r["variant"] == "bc")
    assert bc["artifact_train_bc"] and not bc["artifact_train_combo"] and not bc["artifact_train_dynamics"]
    assert {p.name for p in pngs} == {"curves_hopper.png", "q_hopper.png"}


def test_variants_all_stays_the_papers_five_and_baselines_is_a_group():
    assert _variants(["all"]) == ["b1", "b2", "v1", "v2", "v3"]
    assert _variants(["baselines"]) == list(BASELINES)
    assert _variants(["all", "baselines"]) == ["b1", "b2", "v1", "v2", "v3", *BASELINES]
    args = build_parser().parse_args(["grid", "--variants", "baselines", "cql"])
    assert _variants(args.variants) == list(BASELINES)
