"""A grid finishes each MLflow child run when that run's own stages have ended, not when the whole grid
has: in a sweep over combo.epochs, the 1-epoch point's run is FINISHED with its final score while the
3-epoch point's COMBO stage is still held after epoch 2 (COMBOU_HOLD_AFTER_EPOCH)."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_a_run_is_finished_while_the_rest_of_its_grid_still_trains(tmp_path, launch_env, held_launch):
    from mlflow.tracking import MlflowClient

    home = tmp_path / "home"
    env = launch_env(home, COMBOU_HOLD_AFTER_EPOCH="2")
    cmd = [sys.executable, "-m", "flows.cli", "grid", "--envs", "hopper", "--variants", "b1", "--seeds", "0",
           "--name", "early", "--quiet", "--workers", "2", "--sweep", "combo.epochs=1,3"]
    proc = subprocess.Popen(cmd, env=env, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            start_new_session=True)
    try:
        held_launch(proc, home)
        client = MlflowClient(f"sqlite:///{home / 'mlflow.db'}")
        exp = client.get_experiment_by_name("early")
        by_epochs, finish_deadline = {}, time.time() + 180  # the 1-epoch run's last stages take seconds
        while time.time() < finish_deadline and proc.poll() is None:
            runs = client.search_runs([exp.experiment_id], "tags.`combou.role` = 'run'")
            by_epochs = {r.data.tags["sweep.combo.epochs"]: r for r in runs}
            if by_epochs.get("1") is not None and by_epochs["1"].info.status == "FINISHED":
                break
            time.sleep(0.2)
        assert proc.poll() is None, proc.communicate()[0].decode()[-3000:]
        short, held = by_epochs["1"], by_epochs["3"]
        assert short.info.status == "FINISHED" and "final/normalized_score" in short.data.metrics
        assert held.info.status == "RUNNING" and "final/normalized_score" not in held.data.metrics
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(60)
