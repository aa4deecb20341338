"""A grid whose COMBO runs differ only by seed, trained as one seed batch (run.batch_seeds): each run
has its own MLflow child run with every epoch logged once and its own artifact; stopped by SIGTERM
mid-batch, the next launch resumes all of them from their checkpoints, as one batch again."""

import signal
import subprocess
import sys
import time
from pathlib import Path

from combou_core.checkpoint import safe_load

ROOT = Path(__file__).resolve().parents[2]
SEEDS = ("0", "1", "2")


def test_a_seed_batch_grid_logs_each_run_and_resumes_all_of_them_after_sigterm(tmp_path, launch_env):
    home = tmp_path / "home"
    env = launch_env(home, COMBOU_MLFLOW_BATCH_EPOCHS="1")
    cmd = [sys.executable, "-m", "flows.cli", "grid", "--envs", "hopper", "--variants", "b1", "--seeds", *SEEDS,
           "--name", "batch", "--quiet", "--set", "combo.epochs=4", "--set", "combo.steps_per_epoch=30"]
    # run.batch_seeds left to the grid: one worker (the local runner), so one batch of the 3 seeds;
    # relaunched, the runs a batch began resume together.
    scratch = home / "scratch" / "train_combo"
    log = tmp_path / "first.log"
    with open(log, "w") as out:
        proc = subprocess.Popen(cmd, env={**env, "COMBOU_HOLD_AFTER_EPOCH": "2"}, cwd=ROOT, stdout=out,
                                stderr=subprocess.STDOUT, start_new_session=True)
    try:
        deadline = time.time() + 600
        while time.time() < deadline and proc.poll() is None and len(list(scratch.glob("*/held"))) < 3:
            time.sleep(0.2)
        assert len(list(scratch.glob("*/held"))) == 3, log.read_text()[-3000:]  # all three in one stage
        proc.send_signal(signal.SIGTERM)
        proc.wait(120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(30)
    assert "3 seeds as one batch" in log.read_text()
    assert [int(safe_load(d / "checkpoint.pt")["epoch"]) for d in sorted(scratch.iterdir())] == [2, 2, 2]
    assert not list((home / "artifacts").glob("train_combo/[!.]*"))  # nothing finished, no partial entry

    done = subprocess.run(cmd, env=env, cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert "3 seeds as one batch (" in done.stderr and "from epoch 2" in done.stderr

    from mlflow.tracking import MlflowClient

    from pipeline.store import ArtifactStore

    client = MlflowClient(f"sqlite:///{home / 'mlflow.db'}")
    exp = client.get_experiment_by_name("batch")
    runs = client.search_runs([exp.experiment_id], "tags.`combou.role` = 'run'")
    assert sorted(r.data.tags["seed"] for r in runs) == list(SEEDS)  # one run each, continued, not duplicated
    for r in runs:
        assert r.info.status == "FINISHED"
        for metric in ("eval/normalized_score", "loss/critic", "q/data"):
            steps = [m.step for m in client.get_metric_history(r.info.run_id, metric)]
            assert sorted(steps) == [1, 2, 3, 4], (r.data.tags["seed"], metric, steps)
    store = ArtifactStore(home)
    keys = sorted(r.data.tags["artifact.train_combo"] for r in runs)
    assert len(set(keys)) == 3
    for k in keys:
        art = store.get("train_combo", k)
        assert sorted(art.manifest["seed_batch"]) == keys  # trained (and resumed) as one batch
    losses = {r.data.tags["seed"]: r.data.metrics["loss/critic"] for r in runs}
    assert len(set(losses.values())) == 3  # three runs, not one copied


def test_a_run_that_fails_in_its_batch_fails_alone_and_the_others_finish(smoke_cfg, monkeypatch):
    import pipeline.batch
    from combou_core.checkpoint import DivergenceError
    from flows.flows import grid

    real = pipeline.batch.run_seed_batch
    planted = DivergenceError("combo diverged at epoch 2: q/data = nan (planted)")

    def leader_fails(*args, **kwargs):
        results = real(*args, **kwargs)
        return [planted, *results[1:]]  # the batch trained them all; its first member reports a divergence

    monkeypatch.setattr(pipeline.batch, "run_seed_batch", leader_fails)
    # Steps per epoch no other test uses: the flow tests' shared home may hold smoke cql runs of other
    # files (run.batch_seeds is in no key), which would be cache hits here and never batch.
    cfg = smoke_cfg.replace(run=smoke_cfg.run.replace(batch_seeds=2),
                            combo=smoke_cfg.combo.replace(steps_per_epoch=smoke_cfg.combo.steps_per_epoch + 7))
    out = grid(cfg, ["Hopper-v5"], ["cql"], [0, 1], name="t-seed-batch-fail", progress=False)
    by_seed = {r.seed: r for r in out.runs}
    assert by_seed[0].status == "FAILED" and "planted" in by_seed[0].error
    assert by_seed[1].status == "FINISHED" and "final/normalized_score" in by_seed[1].metrics
    # The follower's task ran after the failed leader and found its artifact, made by the batch.
    follower = [s for s in out.stages if s["stage"] == "train_combo" and s.get("how") == "cached"]
    assert len(follower) == 1 and "s1" in follower[0]["label"]


def test_a_seed_batch_grid_finishes_under_the_process_runner(smoke_cfg):
    # The process runner hands its spawned workers the upstream tasks' states, not their futures: the
    # follower's wait on its leader must not depend on Prefect's allow_failure, which only the local
    # runner honours (and which the process runner cannot even hash).
    from flows.flows import grid
    from pipeline.store import ArtifactStore

    cfg = smoke_cfg.replace(run=smoke_cfg.run.replace(batch_seeds=2),
                            combo=smoke_cfg.combo.replace(steps_per_epoch=smoke_cfg.combo.steps_per_epoch + 11))
    out = grid(cfg, ["Hopper-v5"], ["b1"], [0, 1], name="t-seed-batch-process", progress=False,
               runner="process", workers=1)
    assert [r.status for r in out.runs] == ["FINISHED", "FINISHED"], [r.error for r in out.runs]
    combo = [s for s in out.stages if s["stage"] == "train_combo"]
    assert sorted(s["how"] for s in combo) == ["cached", "computed"]  # the leader trained both
    store = ArtifactStore()
    keys = sorted(s["key"] for s in combo)
    assert [sorted(store.get("train_combo", k).manifest["seed_batch"]) for k in keys] == [keys, keys]
