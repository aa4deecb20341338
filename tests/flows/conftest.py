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


def cli_env(home: Path, **extra: str) -> dict[str, str]:
    """The environment of a CLI launched as a subprocess on `home`: this process's, without the
    Prefect and MLflow settings of the session's shared home, one torch thread."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PREFECT_", "MLFLOW_"))}
    env.update(COMBOU_HOME=str(home), OMP_NUM_THREADS="1", **extra)
    return env


@pytest.fixture(scope="session")
def launch_env():
    """cli_env, for tests that launch the CLI in a subprocess."""
    return cli_env


def wait_until_held(proc: subprocess.Popen, home: Path, timeout: float = 600) -> list[Path]:
    """The `held` files of COMBO stages stopped by COMBOU_HOLD_AFTER_EPOCH, once there is one; fails
    with the launch's output if it ends or the timeout passes first."""
    import time

    scratch, deadline, held = home / "scratch" / "train_combo", time.time() + timeout, []
    while time.time() < deadline and proc.poll() is None and not held:
        held = list(scratch.glob("*/held")) if scratch.exists() else []
        time.sleep(0.1)
    assert held and proc.poll() is None, proc.communicate()[0].decode()[-3000:]
    return held


@pytest.fixture(scope="session")
def held_launch():
    """wait_until_held, for tests that stop a launch at a COMBO epoch they choose."""
    return wait_until_held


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
        proc = subprocess.Popen([sys.executable, "-c", _OWNER, identity], env=cli_env(home), cwd=root,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            line = proc.stdout.readline()
            assert line, proc.stderr.read()[-3000:]
            return json.loads(line)
        finally:
            proc.send_signal(signal.SIGKILL)
            proc.wait(30)

    return launch
