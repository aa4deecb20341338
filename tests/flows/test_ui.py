"""`combou ui`: the URL it prints opens the named grid's runs (its experiment, in the Model-training
view, with our saved runs view), the experiment is tagged for MLflow's UI when the tracker creates it,
and an unknown grid is one line and exit 2 before any server starts."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import urllib.request

import pytest

from flows import mlflow_view
from flows.cli import main
from flows.tracking import Tracker, grid_to_browse

from test_signals import launch_ui, poll

URL = re.compile(r"^grid (\S+): (http://127\.0\.0\.1:(\d+)/#/experiments/(\d+)/runs\?(\S+))$")


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """A home with two grids, `older` launched before `newer`, and a store made before the UI tags."""
    home = tmp_path_factory.mktemp("ui-home")
    uri = f"sqlite:///{home / 'mlflow.db'}"
    older = Tracker("older", uri)
    older.start_parent("older", {"a": 1}, {})
    newer = Tracker("newer", uri)
    newer.start_parent("newer", {"a": 1}, {})
    untagged = older.client.create_experiment("untagged", tags={mlflow_view.EXPERIMENT_KIND_TAG: "genai_development"})
    return {"home": home, "uri": uri, "older": older.experiment_id, "newer": newer.experiment_id,
            "untagged": untagged, "client": older.client}


def test_a_new_grid_experiment_is_tagged_for_the_model_training_view_and_the_runs_view(store):
    tags = store["client"].get_experiment(store["older"]).tags
    assert tags["mlflow.experimentKind"] == "custom_model_development"
    envelope = json.loads(tags["mlflow.sharedViewState.combou-runs"])  # the UI's saved-view envelope
    assert envelope["name"] == "COMBOU runs: scores" and isinstance(envelope["createdAt"], int)
    state = json.loads(envelope["state"])
    assert state["orderByKey"] == "metrics.`final/normalized_score`" and state["orderByAsc"] is False
    assert "metrics.`final/normalized_score`" in state["selectedColumns"]
    assert state["searchFilter"] == "tags.`combou.role` = 'run'"
    # the filter is one MLflow accepts: it finds a child run and not the grid's parent
    tr = Tracker("older", store["uri"], create=False)
    parent = store["client"].search_runs([store["older"]])[0].info.run_id
    child = tr.child(parent, "hopper-b1-s0", "key-1", {}, {})
    found = store["client"].search_runs([store["older"]], filter_string=state["searchFilter"])
    assert [r.info.run_id for r in found] == [child]


def test_grid_to_browse_names_the_grid_or_the_latest_one_and_tags_an_older_experiment(store):
    assert grid_to_browse("older", store["uri"]) == ("older", store["older"])
    assert grid_to_browse(None, store["uri"]) == ("newer", store["newer"])  # the grid launched last
    assert grid_to_browse("untagged", store["uri"]) == ("untagged", store["untagged"])
    tags = store["client"].get_experiment(store["untagged"]).tags
    assert tags["mlflow.experimentKind"] == "genai_development"  # a kind chosen before is kept
    assert "mlflow.sharedViewState.combou-runs" in tags  # the view it lacked is added


def test_runs_url_opens_the_experiments_runs_in_the_model_training_view():
    assert mlflow_view.runs_url("http://127.0.0.1:5000", "7") == (
        "http://127.0.0.1:5000/#/experiments/7/runs?workflowType=machine_learning&viewStateShareKey=combou-runs")
    assert mlflow_view.runs_url("http://127.0.0.1:5000", None) == "http://127.0.0.1:5000/#/experiments"
    assert mlflow_view.base_url("0.0.0.0", 5001) == "http://127.0.0.1:5001"


def test_ui_with_an_unknown_grid_exits_2_with_one_line(store, monkeypatch, capsys):
    monkeypatch.setenv("COMBOU_HOME", str(store["home"]))
    assert main(["ui", "--name", "nope", "--port", "1"]) == 2  # port 1: a server started would fail, exit 1
    out, err = capsys.readouterr()
    assert err == f"error: no grid 'nope' in sqlite:///{store['home']}/mlflow.db: the grids there are newer, older, untagged\n"
    assert out == ""


def test_ui_without_a_store_exits_2_and_creates_none(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("COMBOU_HOME", str(tmp_path))
    assert main(["ui", "--name", "demo", "--port", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"error: no grid 'demo': no tracking store at sqlite:///{tmp_path}/mlflow.db yet (run a grid first)"
    assert list(tmp_path.iterdir()) == []


def test_ui_prints_the_grids_url_opens_it_once_served_and_serves_that_experiment(store, tmp_path):
    opened = tmp_path / "opened"
    browser = tmp_path / "browser"  # what `webbrowser` runs for --open (BROWSER): notes the URL
    browser.write_text(f'#!/bin/sh\necho "$1" > {opened}.tmp && mv {opened}.tmp {opened}\n')
    browser.chmod(0o755)
    ui, port = launch_ui(store["home"], "--name", "older", "--open", stdout=subprocess.PIPE, BROWSER=str(browser))
    try:
        line = ui.stdout.readline().strip()
        m = URL.match(line)
        assert m, line
        assert (m[1], int(m[3]), m[4]) == ("older", port, store["older"])
        assert m[5] == "workflowType=machine_learning&viewStateShareKey=combou-runs"
        assert poll(lambda: opened.exists() or ui.poll() is not None, 300, 0.25) and opened.exists(), ui.poll()
        assert opened.read_text().strip() == m[2]
        # opened only once the server answered: the experiment in the URL is served at once
        api = f"http://127.0.0.1:{port}/api/2.0/mlflow/experiments/get?experiment_id={m[4]}"
        with urllib.request.urlopen(api, timeout=10) as r:
            exp = json.load(r)["experiment"]
        assert exp["name"] == "older"
        assert {t["key"]: t["value"] for t in exp["tags"]}["mlflow.experimentKind"] == "custom_model_development"
    finally:
        ui.send_signal(signal.SIGTERM)
        assert ui.wait(timeout=60) == 143


def test_ui_says_it_waits_prints_the_url_once_served_and_a_ctrl_c_is_a_normal_stop(store, tmp_path):
    err = tmp_path / "err"
    with open(err, "w") as errf:
        ui, port = launch_ui(store["home"], stdout=subprocess.PIPE, stderr=errf)
        try:
            m = URL.match(ui.stdout.readline().strip())
            assert m and m[1] == "newer", err.read_text()  # no --name: the grid launched last
            # said once the server answers: it answers now
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/health", timeout=10) as r:
                assert r.status == 200
            assert err.read_text().startswith(f"starting the MLflow UI on http://127.0.0.1:{port} ")
            assert "waiting for it to answer ..." in err.read_text().splitlines()[0]
        finally:
            ui.send_signal(signal.SIGINT)  # what Ctrl-C sends
            code = ui.wait(timeout=60)
    lines = err.read_text().splitlines()
    assert code == 0 and lines[-1] == "the MLflow UI stopped (Ctrl-C)", lines[-5:]
    assert not [ln for ln in lines if ln.startswith("error:")]
    assert ui.stdout.read() == ""  # stdout held the URL line alone
