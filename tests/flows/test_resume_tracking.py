"""A grid killed (SIGKILL) during COMBO and launched again resumes from the checkpoint, continues the
same MLflow child run, and ends with every epoch logged exactly once. The killed run's Prefect locks
do not block the relaunch."""

import os
import signal
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_killed_grid_resumes_without_duplicate_metrics(tmp_path, launch_env, held_launch):
    home = tmp_path / "home"
    env = launch_env(home, COMBOU_MLFLOW_BATCH_EPOCHS="1")
    cmd = [sys.executable, "-m", "flows.cli", "run", "--env", "hopper", "--variant", "b1", "--seed", "0",
           "--name", "resume", "--quiet", "--set", "combo.epochs=8", "--set", "combo.steps_per_epoch=60"]
    # Its own session: the kill takes the whole process group, the embedded Prefect server included.
    # The stage holds after epoch 4 (checkpointed every epoch, logged every epoch): the kill lands
    # mid-stage however fast the CPU is.
    proc = subprocess.Popen(cmd, env={**env, "COMBOU_HOLD_AFTER_EPOCH": "4"}, cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, start_new_session=True)
    held = held_launch(proc, home)
    assert (held[0].parent / "checkpoint.pt").exists()
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(30)
    assert not list((home / "artifacts").glob("train_combo/[!.]*"))  # no partial entry

    done = subprocess.run(cmd, env=env, cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]

    from mlflow.tracking import MlflowClient

    client = MlflowClient(f"sqlite:///{home / 'mlflow.db'}")
    exp = client.get_experiment_by_name("resume")
    runs = client.search_runs([exp.experiment_id], "tags.`combou.role` = 'run'")
    assert len(runs) == 1  # the killed launch's child run was continued, not duplicated
    assert runs[0].info.status == "FINISHED"
    steps = [m.step for m in client.get_metric_history(runs[0].info.run_id, "eval/normalized_score")]
    assert sorted(steps) == list(range(1, 9))
