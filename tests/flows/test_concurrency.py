"""Two `combou grid` processes started together on one COMBOU_HOME both finish, and each artifact is
computed once (the store's per-key file lock; Prefect's SERIALIZABLE isolation on top)."""

import re
import subprocess
import sys
from pathlib import Path


def test_two_concurrent_grids_compute_each_artifact_once(tmp_path, launch_env):
    env = launch_env(tmp_path / "home")
    cmd = [sys.executable, "-m", "flows.cli", "grid", "--envs", "hopper", "--variants", "b1", "v1", "--seeds", "0",
           "--name", "conc", "--quiet", "--set", "combo.epochs=2"]
    root = Path(__file__).resolve().parents[2]
    procs = [subprocess.Popen(cmd, env=env, cwd=root, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
             for _ in range(2)]
    outs = [p.communicate(timeout=900)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    computed = [m for out in outs for m in re.findall(r"^(\S+ \S+): computed", out, re.M)]
    cached = [m for out in outs for m in re.findall(r"^(\S+ \S+): cached", out, re.M)]
    # 2 datasets, 2 splits (L alone: b1's and R[L]'s; L∪U: v1's P[L+U]), 2 dynamics, reward, 2 combo, 2 eval
    assert len(computed) == len(set(computed)) == 11
    assert sorted(cached) == sorted(computed)
    manifests = list((tmp_path / "home" / "artifacts").glob("*/*/manifest.json"))
    assert len(manifests) == 11
