"""results/run_study.sh keeps running what it read when it started: lines added to the script while a step
runs (a commit or a pull in the checkout) are not run once the step ends. Bash reads a script as it goes,
so without the guard at its end the appended line below runs."""

from __future__ import annotations

import os
import shutil
import subprocess
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.skipif(not (shutil.which("bash") and shutil.which("git")), reason="needs bash and git")


def test_an_edit_of_the_script_during_a_step_does_not_run(tmp_path):
    repo = tmp_path / "checkout"
    (repo / "results").mkdir(parents=True)
    (repo / "bench").mkdir()  # the snapshot links bench/'s d3rlpy venv
    (repo / "bench" / "README.md").write_text("bench\n")
    script = repo / "results" / "run_study.sh"
    shutil.copy(ROOT / "results" / "run_study.sh", script)
    git = ["git", "-C", str(repo), "-c", "user.name=t", "-c", "user.email=t@t"]
    subprocess.run(git[:3] + ["init", "-q"], check=True)
    subprocess.run(git + ["add", "-A"], check=True)
    subprocess.run(git + ["commit", "-qm", "snapshot"], check=True)
    # The step's one command (`combou import ...`) is a stand-in that says it started and takes a while.
    started, appended_ran = tmp_path / "started", tmp_path / "appended-ran"
    fake_python = tmp_path / "python"
    fake_python.write_text(f"#!/bin/sh\ntouch {started}\nsleep 2\n")
    fake_python.chmod(0o755)
    env = {**os.environ, "STUDY": str(tmp_path / "study"), "PY": str(fake_python),
           "COMBOU_HOME": str(tmp_path / "home")}
    proc = subprocess.Popen(["bash", str(script), "budget-import"], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 30
        while not started.exists():
            assert proc.poll() is None, proc.communicate()[0]
            assert time.monotonic() < deadline, "the step never started"
            time.sleep(0.05)
        with open(script, "a") as f:
            f.write(f"touch {appended_ran}\n")
        out, _ = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 0, out
    assert "== run_study.sh budget-import" in out
    assert not appended_ran.exists(), "a line added to the script while its step ran was run"
