"""Flow tests share one COMBOU_HOME (and so one Prefect database and one MLflow store) per session:
Prefect reads its settings at import and its ephemeral server starts once per process."""

import json
import os
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

_HOME = Path(tempfile.mkdtemp(prefix="combou-flows-"))
os.environ["COMBOU_HOME"] = str(_HOME)
os.environ.pop("MLFLOW_TRACKING_URI", None)
os.environ.pop("PREFECT_API_URL", None)
for var in ("PREFECT_HOME",):
    os.environ.pop(var, None)


@pytest.fixture(scope="session")
def home() -> Path:
    return _HOME


@pytest.fixture(scope="session")
def smoke_cfg():
    from pipeline.config import load_config

    return load_config("smoke")


# A launch that starts a parent run and a child run (experiment "stale"), says their ids, then waits.
_OWNER = """
import json, sys, time
from flows.tracking import Tracker

t = Tracker("stale")
parent = t.start_parent("owner", {}, {})
child = t.child(parent, "owner-child", sys.argv[1], {}, {})
print(json.dumps([parent, child]), flush=True)
time.sleep(600)
"""


@pytest.fixture
def killed_launch():
    """f(home, identity) -> [parent run id, child run id] of a launch killed by SIGKILL in `home` (so
    nothing marked its runs: they are RUNNING, their owner gone)."""
    root = Path(__file__).resolve().parents[2]

    def launch(home: Path, identity: str) -> list[str]:
        env = {k: v for k, v in os.environ.items() if not k.startswith(("PREFECT_", "MLFLOW_"))}
        env.update(COMBOU_HOME=str(home), OMP_NUM_THREADS="1")
        proc = subprocess.Popen([sys.executable, "-c", _OWNER, identity], env=env, cwd=root,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            line = proc.stdout.readline()
            assert line, proc.stderr.read()[-3000:]
            return json.loads(line)
        finally:
            proc.send_signal(signal.SIGKILL)
            proc.wait(30)

    return launch
