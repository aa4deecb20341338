"""Task runners: the same smoke grid on local, process and dask gives the same artifacts and the same
MLflow run structure; GPU stages ask Dask for a GPU; the ray runner without its extra is a clean error.

Each runner's grid runs in its own `combou grid` subprocess with its own COMBOU_HOME (Prefect reads its
settings at import, and each subprocess starts its own ephemeral Prefect server); the three run at once.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import pytest

from combou_core.errors import CombouError
from flows.runners import GPU_STAGES, dask_runner_class, make_task_runner, needs_gpu
from flows.supervisor import ManagedProcess, wait_all
from pipeline.stages import StageCall

GRID = ["grid", "--envs", "hopper", "--variants", "b1", "v1", "--seeds", "0", "--name", "eq", "--quiet",
        "--set", "combo.epochs=2"] + [
    a for kv in ("data.n_labeled=1000", "data.n_unlabeled=2000", "dynamics.max_epochs=2", "reward.max_epochs=2")
    for a in ("--set", kv)]  # the smoke profile, smaller still: these tests are about plumbing
RUNNERS = {"local": 1, "process": 2, "dask": 2}  # runner -> --workers
TIMEOUT_S = 900  # all three grids, at once, on a loaded 2-core machine


def combou_cmd() -> list[str]:
    exe = Path(sys.executable).parent / "combou"
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "flows.cli"]


def child_env(home: Path, **extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items()
           if k not in ("PREFECT_HOME", "PREFECT_API_URL", "MLFLOW_TRACKING_URI", "COMBOU_REMOTE")}
    env.update({"COMBOU_HOME": str(home), "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
                "PYTHONUNBUFFERED": "1", "PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS": "300", **extra})
    return env


def artifact_keys(home: Path) -> set[tuple[str, str]]:
    root = home / "artifacts"
    return {(d.parent.name, d.name) for d in root.glob("*/*") if not d.name.startswith(".")
            and (d / "manifest.json").exists()}


def without_timings(history: list[dict]) -> list[dict]:
    return [{k: v for k, v in rec.items() if not k.startswith("time/")} for rec in history]


def mlflow_runs(home: Path, experiment: str = "eq"):
    from mlflow.tracking import MlflowClient

    client = MlflowClient(f"sqlite:///{home / 'mlflow.db'}")
    exp = client.get_experiment_by_name(experiment)
    assert exp is not None, f"no experiment {experiment} in {home}"
    return client, client.search_runs([exp.experiment_id], max_results=100)


# --- the grids -----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def grids(tmp_path_factory) -> dict[str, dict]:
    root = tmp_path_factory.mktemp("runners")
    procs: dict[str, ManagedProcess] = {}
    out: dict[str, dict] = {}
    try:
        for kind, workers in RUNNERS.items():
            home = root / kind
            home.mkdir()
            cmd = combou_cmd() + GRID + ["--runner", kind, "--workers", str(workers)]
            procs[kind] = ManagedProcess(f"grid-{kind}", cmd, child_env(home), home / "grid.log", url="", cwd=home)
        codes = wait_all(list(procs.values()), TIMEOUT_S)
        for (kind, p), rc in zip(procs.items(), codes):
            out[kind] = {"home": root / kind, "rc": rc, "log": p.log_tail(6000), "proc": p}
    finally:
        for p in procs.values():
            p.stop(timeout=20)
    return out


def test_each_runner_finishes_and_leaves_no_process(grids):
    for kind, g in grids.items():
        assert g["rc"] == 0, f"{kind} grid failed:\n{g['log']}"
        assert "2 run(s)" in g["log"] and "stages: 11 computed" in g["log"], g["log"]
        p: ManagedProcess = g["proc"]
        assert len(p.descendants()) > 1, f"{kind}: no child process was seen (ephemeral server, workers)"
        assert not p.living(), f"{kind}: processes left running: {p.living()}"


def test_same_artifacts_on_every_runner(grids):
    homes = {k: g["home"] for k, g in grids.items()}
    keys = {k: artifact_keys(h) for k, h in homes.items()}
    ref = keys["local"]
    assert len(ref) == 11 and {s for s, _ in ref} >= {"dataset", "split", "train_dynamics", "train_reward",
                                                       "train_combo", "evaluate"}
    for kind, ks in keys.items():
        assert ks == ref, f"{kind} computed other artifacts than local: {ks ^ ref}"
    for stage, key in sorted(ref):
        manifests = {k: json.loads((h / "artifacts" / stage / key / "manifest.json").read_text())
                     for k, h in homes.items()}
        metrics = {k: {m: v for m, v in man["metrics"].items() if not m.startswith("time/")}
                   for k, man in manifests.items()}
        assert metrics["process"] == metrics["local"] == metrics["dask"], f"{stage} {key}: metrics differ"
        for name in manifests["local"]["files"]:
            if name == "history.json":  # holds per-epoch timings; compared without them below
                continue
            digests = {k: man["files"][name]["sha256"] for k, man in manifests.items()}
            assert len(set(digests.values())) == 1, f"{stage} {key} {name} differs across runners: {digests}"
        if stage in ("train_combo", "train_dynamics", "train_reward"):
            hist = {k: without_timings(json.loads((h / "artifacts" / stage / key / "history.json").read_text()))
                    for k, h in homes.items()}
            assert hist["local"] and hist["process"] == hist["local"] == hist["dask"], f"{stage} {key} history"


def test_same_run_structure_on_every_runner(grids):
    shapes = {}
    for kind, g in grids.items():
        client, runs = mlflow_runs(g["home"])
        parents = [r for r in runs if r.data.tags.get("combou.role") == "grid"]
        children = [r for r in runs if r.data.tags.get("combou.role") == "run"]
        assert len(parents) == 1 and len(children) == 2, kind
        assert {c.data.tags["mlflow.parentRunId"] for c in children} == {parents[0].info.run_id}
        assert all(r.info.status == "FINISHED" for r in runs), kind
        tags = sorted(tuple(sorted((t, c.data.tags[t]) for t in ("env", "variant", "seed", "profile", "grid")))
                      for c in children)
        finals = {c.data.tags["variant"]: {m: v for m, v in c.data.metrics.items() if m.startswith(("final", "best"))}
                  for c in children}
        keys = {c.data.tags["variant"]: sorted(m for m in c.data.metrics if not m.startswith("time/"))
                for c in children}
        steps = {c.data.tags["variant"]: [h.step for h in client.get_metric_history(c.info.run_id, "epoch")]
                 for c in children}
        shapes[kind] = (tags, finals, keys, steps)
    assert shapes["process"] == shapes["local"] == shapes["dask"]
    assert shapes["local"][3] == {"b1": [1, 2], "v1": [1, 2]}


# --- without subprocesses ------------------------------------------------------------------------
def test_ray_runner_without_its_extra_is_a_clean_error():
    try:
        import prefect_ray  # noqa: F401
        pytest.skip("prefect-ray is installed")
    except ImportError:
        pass
    with pytest.raises(CombouError, match=r"needs the extra: pip install -e \.\[ray\]"):
        make_task_runner("ray", 2)


def test_ray_runner_from_the_cli_fails_before_compute(capsys, home):
    try:
        import prefect_ray  # noqa: F401
        pytest.skip("prefect-ray is installed")
    except ImportError:
        pass
    from flows.cli import main

    before = set((home / "artifacts").glob("*/*")) if (home / "artifacts").exists() else set()
    assert main(GRID + ["--runner", "ray", "--name", "t-ray"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == "error: the ray runner needs the extra: pip install -e .[ray]"
    after = set((home / "artifacts").glob("*/*")) if (home / "artifacts").exists() else set()
    assert after == before


@pytest.mark.parametrize("kind, workers, address, message", [
    ("spark", 1, None, "unknown runner 'spark'"),
    ("process", 0, None, "--workers must be >= 1"),
    ("local", 1, "tcp://127.0.0.1:8786", "--address is for the dask and ray runners"),
])
def test_bad_runner_arguments(kind, workers, address, message):
    with pytest.raises(CombouError, match=message):
        make_task_runner(kind, workers, address)


def test_worker_threads_are_pinned(monkeypatch):
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        monkeypatch.delenv(var, raising=False)
    r = make_task_runner("dask", 2, threads=1)
    assert r.cluster_kwargs["env"]["OMP_NUM_THREADS"] == "1" and r.cluster_kwargs["threads_per_worker"] == 1
    assert r.cluster_kwargs["dashboard_address"] is None and r.cluster_kwargs["host"] == "127.0.0.1"
    assert "resources" not in r.cluster_kwargs and not r.gpu
    assert os.environ["OMP_NUM_THREADS"] == "1" and os.environ["MKL_NUM_THREADS"] == "1"  # thread/process pools
    dup = make_task_runner("dask", 2, threads=1, device="cuda").duplicate()
    assert dup.gpu and dup.cluster_kwargs["resources"] == {"GPU": 1}


def _params(stage: str, device: str) -> dict:
    return {"call": StageCall(stage, {}), "settings": {"device": device}}


def test_gpu_stages_are_annotated_for_dask(monkeypatch):
    import dask
    from prefect_dask import DaskTaskRunner

    assert needs_gpu(_params("train_combo", "cuda")) and needs_gpu(_params("train_dynamics", "cuda:1"))
    assert not needs_gpu(_params("dataset", "cuda")) and not needs_gpu(_params("train_combo", "cpu"))
    assert {"train_combo", "train_bc", "train_dynamics", "train_reward", "label_unlabeled"} == GPU_STAGES
    seen = []
    monkeypatch.setattr(DaskTaskRunner, "submit", lambda self, task, parameters, wait_for=None, dependencies=None:
                        seen.append((parameters["call"].stage, dict(dask.get_annotations()))))
    cls = dask_runner_class()
    gpu = cls(address="tcp://127.0.0.1:1", gpu=True)
    gpu._gpu_ok = True  # the cluster declares GPUs
    for stage in ("dataset", "train_combo", "evaluate", "train_reward"):
        gpu.submit(None, _params(stage, "cuda"))
    assert seen == [("dataset", {}), ("train_combo", {"resources": {"GPU": 1}}), ("evaluate", {}),
                    ("train_reward", {"resources": {"GPU": 1}})]
    seen.clear()
    cpu = cls(address="tcp://127.0.0.1:1", gpu=False)
    cpu.submit(None, _params("train_combo", "cpu"))
    nogpu = cls(address="tcp://127.0.0.1:1", gpu=True)

    class NoGpuClient:
        def scheduler_info(self):
            return {"workers": {"tcp://w": {"resources": {}}}}
    nogpu._client = NoGpuClient()
    nogpu.submit(None, _params("train_combo", "cuda"))  # would never be scheduled: not annotated
    assert seen == [("train_combo", {}), ("train_combo", {})]


def test_dask_scheduler_receives_the_gpu_annotation():
    """What the runner relies on: Client.submit (which PrefectDaskClient.submit calls) sends the current
    dask annotations to the scheduler as resource restrictions."""
    import time

    import dask
    from distributed import Client, LocalCluster

    # processes=False: in-process workers over the inproc transport (no socket at all).
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        with dask.annotate(resources={"GPU": 1}):
            fut = client.submit(sum, [1, 2], key="gpu-task")
        plain = client.submit(sum, [3, 4], key="cpu-task")
        assert plain.result(timeout=30) == 7
        deadline = time.monotonic() + 30
        state = None
        while time.monotonic() < deadline:
            state = client.run_on_scheduler(
                lambda dask_scheduler: (dask_scheduler.tasks["gpu-task"].resource_restrictions,
                                        dask_scheduler.tasks["gpu-task"].state))
            if state[1] == "no-worker":
                break
            time.sleep(0.2)
        assert state == ({"GPU": 1}, "no-worker")  # no worker has a GPU: it waits, it does not run
        fut.cancel()


def _stamp(seconds: float) -> tuple[float, float]:
    import time

    start = time.time()
    time.sleep(seconds)
    return start, time.time()


def test_tasks_that_wait_do_not_hold_back_a_free_worker():
    # Two tasks wait on a long one; a task submitted after them needs nothing. Prefect's process pool
    # waited in as many threads as it has workers, so the free task queued until the long one ended
    # (a seed batch's follower and its leader's evaluation kept a grid's other batch from starting).
    from prefect import flow, task

    long_task, waiter, free = (task(_stamp, name=n) for n in ("long", "waiter", "free"))

    @flow(task_runner=make_task_runner("process", 2))
    def waits():
        first = long_task.submit(4.0)
        waiting = [waiter.submit(0.0, wait_for=[first]) for _ in range(2)]
        other = free.submit(0.0)
        return first.result(), other.result(), [w.result() for w in waiting]

    (_, long_end), (free_start, _), waited = waits()
    assert free_start < long_end, "the task that needs nothing waited for the long one"
    assert all(start >= long_end for start, _ in waited)
