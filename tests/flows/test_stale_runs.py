"""MLflow runs a launch leaves RUNNING when it dies without a handler (SIGKILL) are marked KILLED by the
next launch, `combou report` and `combou ui` (`flows.tracking.mark_stale_runs`), and only those; two
launches taking the same child run at once share one run (`Tracker.child` under the store lock)."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
from pathlib import Path

import psutil
import pytest

from flows import tracking
from flows.tracking import OWNERS_TAG, Tracker, mark_stale_runs

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def home(tmp_path, monkeypatch) -> Path:
    d = tmp_path / "home"
    monkeypatch.setenv("COMBOU_HOME", str(d))
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    return d


def status(t: Tracker, run_id: str) -> str:
    return t.client.get_run(run_id).info.status


def test_runs_whose_owner_is_gone_are_marked_killed_and_no_others(home, killed_launch):
    parent, child = killed_launch(home, "ident-killed")
    t = Tracker("stale")
    assert status(t, parent) == status(t, child) == "RUNNING"
    [owner] = t.client.get_run(child).data.tags[OWNERS_TAG].split()
    host, pid, created = owner.rsplit(":", 2)
    assert host == socket.gethostname() and not psutil.pid_exists(int(pid))

    me = psutil.Process()
    mine = t.start_parent("mine", {}, {})  # this process owns it: alive
    reused = t.start_parent("reused", {}, {})  # this pid, another create time: another process, gone
    t.set_tag(reused, OWNERS_TAG, f"{socket.gethostname()}:{me.pid}:{me.create_time() - 100:.2f}")
    remote = t.start_parent("remote", {}, {})  # another host's process: not ours to judge
    t.set_tag(remote, OWNERS_TAG, "elsewhere.example:1:1.00")
    shared = t.start_parent("shared", {}, {})  # two launches, one gone, one alive
    t.set_tag(shared, OWNERS_TAG, f"{owner} {tracking._owner()}")
    untagged = t.client.create_run(t.experiment_id, run_name="untagged").info.run_id  # not one of ours
    finished = t.start_parent("finished", {}, {})
    t.set_tag(finished, OWNERS_TAG, owner)
    t.finish(finished)

    assert sorted(mark_stale_runs()) == sorted([parent, child, reused])
    assert {r: status(t, r) for r in (parent, child, reused, mine, remote, shared, untagged, finished)} == {
        parent: "KILLED", child: "KILLED", reused: "KILLED", mine: "RUNNING", remote: "RUNNING",
        shared: "RUNNING", untagged: "RUNNING", finished: "FINISHED"}
    assert mark_stale_runs() == []  # nothing left to mark


def test_a_killed_launchs_child_run_is_continued_with_the_new_owner(home, killed_launch):
    parent, child = killed_launch(home, "ident-continue")
    mark_stale_runs()
    t = Tracker("stale")
    new_parent = t.start_parent("relaunch", {}, {})
    assert t.child(new_parent, "relaunch-child", "ident-continue", {}, {}) == child
    run = t.client.get_run(child)
    assert run.info.status == "RUNNING" and run.data.tags["mlflow.parentRunId"] == new_parent
    assert run.data.tags[OWNERS_TAG] == tracking._owner()  # the gone owner is not kept
    assert mark_stale_runs() == []  # its owner (this process) runs


def test_report_marks_stale_runs_first(home, killed_launch):
    """`combou report` marks them before it reads the experiment (which here has no finished grid:
    exit 2). `combou ui` does the same: tests/flows/test_signals.py's UI test."""
    from flows.cli import main

    parent, child = killed_launch(home, "ident-report")
    assert main(["report", "--name", "stale"]) == 2
    t = Tracker("stale")
    assert status(t, parent) == status(t, child) == "KILLED"


# Two launches that take the same 30 child runs at once (each waits for the other to be ready).
TAKER = """
import json, os, sys, time
from pathlib import Path
from flows.tracking import Tracker

t = Tracker("shared")
parent = t.start_parent(sys.argv[1], {}, {})
go = Path(sys.argv[2])
Path(f"{go}.{sys.argv[1]}").touch()
while not go.exists():
    time.sleep(0.01)
print(json.dumps([t.child(parent, f"run-{i}", f"ident-{i}", {}, {}) for i in range(30)]))
"""


def test_two_launches_taking_the_same_child_runs_at_once_share_one_run_each(home, tmp_path, launch_env):
    go = tmp_path / "go"
    procs = [subprocess.Popen([sys.executable, "-c", TAKER, name, str(go)], env=launch_env(home), cwd=ROOT,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for name in ("a", "b")]
    try:
        ready = all(_wait_for(Path(f"{go}.{n}"), p) for n, p in zip("ab", procs))
        go.touch()
        outs = [p.communicate(timeout=300) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait(30)
    assert ready and [p.returncode for p in procs] == [0, 0], [o[1][-3000:] for o in outs]
    a, b = (json.loads(o[0]) for o in outs)
    assert a == b  # the same run for each identity
    t = Tracker("shared")
    runs = t.client.search_runs([t.experiment_id], "tags.`combou.role` = 'run'", max_results=100)
    assert len(runs) == 30
    # Owned by the launches that took it (both, or the second alone once the first had exited).
    pids = {str(p.pid) for p in procs}
    for r in runs:
        owners = r.data.tags[OWNERS_TAG].split()
        assert 1 <= len(owners) <= 2 and {o.rsplit(":", 2)[1] for o in owners} <= pids, owners


def _wait_for(path: Path, proc, timeout: float = 300.0) -> bool:
    import time

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and not path.exists():
        if proc.poll() is not None:
            return False
        time.sleep(0.05)
    return path.exists()
