"""The deployment topology of docker/compose.yaml as processes on loopback: an MLflow tracking server,
a Prefect server and a Dask cluster of two worker processes, a smoke grid run through all three from a
separate `combou grid` process, and then nothing left running."""

from __future__ import annotations

import json
import os
import sys
import time
import urllib.request
from multiprocessing import resource_tracker
from pathlib import Path

import psutil
import pytest
import yaml

from flows.procs import pid_alive
from flows.supervisor import ManagedProcess, wait_all
from flows.topology import start_mlflow_server, start_prefect_server

ROOT = Path(__file__).resolve().parents[2]
GRID = ["grid", "--envs", "hopper", "--variants", "b1", "v1", "--seeds", "0", "--name", "topo", "--quiet",
        "--set", "combo.epochs=2"] + [
    a for kv in ("data.n_labeled=1000", "data.n_unlabeled=2000", "dynamics.max_epochs=2", "reward.max_epochs=2")
    for a in ("--set", kv)]  # the smoke profile, smaller still: these tests are about plumbing


def _combou() -> list[str]:
    exe = Path(sys.executable).parent / "combou"
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "flows.cli"]


def _env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items()
           if k not in ("PREFECT_HOME", "PREFECT_API_URL", "MLFLOW_TRACKING_URI", "COMBOU_REMOTE")}
    env.update({"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1",
                "PREFECT_SERVER_ANALYTICS_ENABLED": "false", **extra})
    return env


def _post(url: str, body: dict) -> list | dict:
    req = urllib.request.Request(url, data=json.dumps(body).encode(), headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=30) as r:  # noqa: S310 - our loopback server
        return json.loads(r.read())


def _children() -> set[int]:
    return {p.pid for p in psutil.Process().children(recursive=True) if p.status() != psutil.STATUS_ZOMBIE}


def test_grid_through_mlflow_prefect_and_dask_servers_on_loopback(tmp_path):
    from distributed import LocalCluster
    from mlflow.tracking import MlflowClient

    home = tmp_path / "home"
    before = _children()
    started: list[ManagedProcess] = []
    cluster = None
    worker_pids: set[int] = set()
    try:
        ml = start_mlflow_server(tmp_path / "mlflow", wait=False)
        pf = start_prefect_server(tmp_path / "prefect", wait=False)
        started += [ml, pf]
        worker_env = _env(COMBOU_HOME=str(home), PREFECT_API_URL=pf.url, MLFLOW_TRACKING_URI=ml.url,
                          PREFECT_HOME=str(tmp_path / "worker-prefect"))
        cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                               scheduler_kwargs={"dashboard_address": "127.0.0.1:0"}, host="127.0.0.1",
                               env=worker_env)
        worker_pids = {w.process.pid for w in cluster.workers.values()}
        assert len(worker_pids) == 2 and cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        ml.wait_healthy(240)
        pf.wait_healthy(240)
        for s in (ml, pf):
            assert s.url.startswith("http://127.0.0.1:")

        grid = ManagedProcess("grid", _combou() + GRID + ["--runner", "dask", "--address", cluster.scheduler_address],
                              _env(COMBOU_HOME=str(home), PREFECT_API_URL=pf.url, MLFLOW_TRACKING_URI=ml.url),
                              tmp_path / "grid.log", url="", cwd=tmp_path)
        started.append(grid)
        assert wait_all([grid], 600) == [0], grid.log_tail()
        assert "2 run(s)" in grid.log_tail(), grid.log_tail()

        # MLflow, through the server: one parent, two children with metrics and model artifacts.
        client = MlflowClient(ml.url)
        exp = client.get_experiment_by_name("topo")
        assert exp is not None and exp.artifact_location.startswith("mlflow-artifacts:")
        runs = client.search_runs([exp.experiment_id], max_results=50)
        parents = [r for r in runs if r.data.tags.get("combou.role") == "grid"]
        children = [r for r in runs if r.data.tags.get("combou.role") == "run"]
        assert len(parents) == 1 and len(children) == 2
        assert {c.data.tags["mlflow.parentRunId"] for c in children} == {parents[0].info.run_id}
        assert sorted(c.data.tags["variant"] for c in children) == ["b1", "v1"]
        for c in children:
            assert c.info.status == "FINISHED"
            assert {"final/normalized_score", "eval/normalized_score", "loss/critic"} <= set(c.data.metrics)
            assert [h.step for h in client.get_metric_history(c.info.run_id, "epoch")] == [1, 2]
            models = {Path(a.path).name for a in client.list_artifacts(c.info.run_id, "models")}
            assert "policy.pt" in models
        served = list((tmp_path / "mlflow" / "mlartifacts").rglob("policy.pt"))
        assert len(served) == 2  # uploaded through the server into its artifacts destination

        # The store: every computed artifact, each computed by a Dask worker, not the flow's process.
        combos = sorted((home / "artifacts" / "train_combo").glob("*/manifest.json"))
        assert len(combos) == 2
        manifests = [json.loads(m.read_text()) for m in (home / "artifacts").glob("*/*/manifest.json")]
        assert len(manifests) == 11
        assert {m["versions"]["pid"] for m in manifests} <= worker_pids
        assert all((home / "artifacts" / "train_combo" / m.parent.name / "policy.pt").exists() for m in combos)

        # Prefect, through its API: the flow run and its eleven stage task runs, all completed.
        flows = _post(f"{pf.url}/flow_runs/filter", {"flow_runs": {"name": {"any_": ["topo"]}}})
        assert len(flows) == 1 and flows[0]["state_type"] == "COMPLETED", flows
        deadline = time.monotonic() + 60  # task-run states reach the API as events: allow them a moment
        tasks: list = []
        while time.monotonic() < deadline:
            tasks = _post(f"{pf.url}/task_runs/filter", {"flow_runs": {"id": {"any_": [flows[0]["id"]]}}})
            if len(tasks) == 11 and all(t["state_type"] == "COMPLETED" for t in tasks):
                break
            time.sleep(1)
        assert sorted(t["state_type"] for t in tasks) == ["COMPLETED"] * 11, [(t["name"], t["state_type"]) for t in tasks]
    finally:
        if cluster is not None:
            cluster.close(timeout=60)
        for s in reversed(started):
            s.stop(timeout=30)

    seen = set().union(*(s.descendants() for s in started)) | worker_pids
    assert len(seen) > 4
    deadline = time.monotonic() + 30  # Dask's nannies reap their workers asynchronously
    while time.monotonic() < deadline and ([p for p in seen if pid_alive(p)] or _children() - before):
        time.sleep(0.5)
    assert [p for p in seen if pid_alive(p)] == []
    left = _children() - before
    tracker = resource_tracker._resource_tracker
    if tracker._pid in left:  # multiprocessing's helper, started for the cluster's spawned workers; it
        left.discard(tracker._pid)  # would live as long as this process: stop it (it restarts on demand)
        tracker._stop()
    assert not left, [psutil.Process(p).cmdline() for p in left if psutil.pid_exists(p)]


# --- the compose file, statically (no container engine here) ---------------------------------------
@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load((ROOT / "docker" / "compose.yaml").read_text())


def test_compose_publishes_ports_on_loopback_only(compose):
    services = compose["services"]
    assert {"postgres", "mlflow", "prefect", "dask-scheduler", "dask-worker", "runner"} <= set(services)
    published = []
    for name, svc in services.items():
        for port in svc.get("ports", []):
            published.append((name, str(port)))
            assert str(port).startswith("127.0.0.1:"), f"{name} publishes {port} beyond loopback"
    assert ("mlflow", "127.0.0.1:5000:5000") in published and ("prefect", "127.0.0.1:4200:4200") in published


def test_compose_wires_the_runner_to_the_servers(compose):
    s = compose["services"]
    env = s["runner"]["environment"]
    assert env["PREFECT_API_URL"] == "http://prefect:4200/api" and env["MLFLOW_TRACKING_URI"] == "http://mlflow:5000"
    cmd = " ".join(map(str, s["runner"]["command"]))
    assert "--runner dask" in cmd and "--address tcp://dask-scheduler:8786" in cmd
    assert "postgresql" in " ".join(map(str, s["mlflow"]["command"]))
    assert s["prefect"]["environment"]["PREFECT_API_DATABASE_CONNECTION_URL"].startswith("postgresql+asyncpg://")
    assert "${DASK_WORKERS" in str(s["dask-worker"]["deploy"]["replicas"])
    home = "combou-home"
    for name in ("dask-worker", "runner"):
        assert any(str(v).startswith(f"{home}:") for v in s[name]["volumes"]), name
    init = ROOT / "docker" / "postgres-init.sql"
    assert "CREATE DATABASE mlflow" in init.read_text() and "CREATE DATABASE prefect" in init.read_text()
