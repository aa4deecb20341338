"""What a signal to a launch does (flows/lifecycle.py), for every runner (local, process, and dask and
ray where their extras are installed), and what a rerun does afterwards; `combou expert train` under
SIGINT and SIGTERM; `combou ui` under SIGTERM.

Per runner, one home goes through the life of a preempted job: a smoke grid is held mid-COMBO
(COMBOU_HOLD_AFTER_EPOCH) after epoch 2 and gets SIGINT; the same command, relaunched, resumes from
epoch 2, is held after epoch 3 and gets SIGTERM; relaunched again, it resumes from epoch 3, is held after
epoch 4 and gets SIGKILL; the last relaunch resumes from epoch 4 and finishes. For each signal: the
launch exits within a bound (130 / 143 with one line saying how to resume, or killed), no process of
its tree (collected, by pid and create time, before the signal) runs afterwards, no partial artifact
is in the store, the checkpoint is on disk, the MLflow runs are KILLED (SIGINT, SIGTERM; RUNNING after
SIGKILL, when no handler runs, until the next launch marks them KILLED: their owner is gone), and the
next launch resumes from that checkpoint. The last one exits 0
with the metrics and history of an uninterrupted run, one MLflow child run with each epoch logged once.
A chain, not one home per signal: 4 launches per runner instead of 6 (each costs ~15 s of start-up on a
loaded 2-core machine), and every resume after a signal is still checked.

Every wait polls against a deadline (generous: a loaded machine); a signal is sent at a point the
launch reports (the hook's `held` file), never after a sleep. The upstream artifacts (datasets, split,
models) and the MLflow store of the uninterrupted reference run are copied into each home, so that the
launches compute only COMBO and the evaluation.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import psutil
import pytest

ROOT = Path(__file__).resolve().parents[2]
EPOCHS = 6  # COMBO checkpoints every epoch in the smoke profile: the epoch held at is on disk
PHASES = ((signal.SIGINT, 2), (signal.SIGTERM, 3), (signal.SIGKILL, 4))  # signal, epoch held at
GRID = ["-m", "flows.cli", "grid", "--envs", "hopper", "--variants", "b1", "--seeds", "0", "--quiet"] + [
    a for kv in (f"combo.epochs={EPOCHS}", "combo.steps_per_epoch=20", "data.n_labeled=1000", "data.n_unlabeled=2000",
                 "dynamics.max_epochs=2", "reward.max_epochs=2") for a in ("--set", kv)]
RUNNERS = ("local", "process", "dask", "ray")  # dask and ray: where their extras are installed
UPSTREAM = ("dataset", "split", "train_dynamics", "train_reward")
LAUNCH_S = 600  # start-up and COMBO up to the hold, or a whole rerun, on a loaded machine
STOP_S = 60  # from the signal to the launcher's exit (flows.lifecycle bounds it by 30 s)
GONE_S = 30  # from the launcher's exit until no process of its tree runs


def child_env(home: Path, **extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PREFECT_", "MLFLOW_"))
           and k not in ("COMBOU_REMOTE", "COMBOU_HOLD_AFTER_EPOCH")}
    env.update(COMBOU_HOME=str(home), OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONUNBUFFERED="1",
               COMBOU_MLFLOW_BATCH_EPOCHS="1", **extra)
    return env


def launch_ui(home: Path, *args: str, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
              **extra: str) -> tuple[subprocess.Popen, int]:
    """`combou ui ARGS` on a free loopback port in its own session: (the process, the port)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ui = subprocess.Popen([sys.executable, "-m", "flows.cli", "ui", *args, "--port", str(port)],
                          env=child_env(home, **extra), cwd=ROOT, stdout=stdout, stderr=stderr, text=True,
                          start_new_session=True)
    return ui, port


def poll(check, timeout: float, interval: float = 0.1):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        got = check()
        if got:
            return got
        time.sleep(interval)
    return check()


def running(tree: dict[int, float]) -> list[psutil.Process]:
    """The processes of `tree` (pid -> create time) that still run; zombies and reused pids are gone."""
    out = []
    for pid, created in tree.items():
        try:
            p = psutil.Process(pid)
            if abs(p.create_time() - created) < 1e-3 and p.status() != psutil.STATUS_ZOMBIE:
                out.append(p)
        except psutil.Error:
            pass
    return out


def tree_of(pid: int) -> dict[int, float]:
    root = psutil.Process(pid)
    tree = {}
    for p in [root, *root.children(recursive=True)]:
        try:
            tree[p.pid] = p.create_time()
        except psutil.Error:  # exited meanwhile
            pass
    return tree


def kill_tree(tree: dict[int, float]) -> None:
    for p in running(tree):
        try:
            p.kill()
        except psutil.Error:
            pass


def entries(home: Path, stage: str, hidden: bool = False) -> list[str]:
    d = home / "artifacts" / stage
    return sorted(p.name for p in d.iterdir() if p.name.startswith(".") == hidden) if d.exists() else []


def stage_results(home: Path) -> dict[str, dict]:
    """train_combo and evaluate: metrics without timings, and COMBO's history without timings."""
    out = {}
    for stage in ("train_combo", "evaluate"):
        [key] = entries(home, stage)
        man = json.loads((home / "artifacts" / stage / key / "manifest.json").read_text())
        out[stage] = {k: v for k, v in man["metrics"].items() if not k.startswith("time/")}
        if stage == "train_combo":
            history = json.loads((home / "artifacts" / stage / key / "history.json").read_text())
            out["history"] = [{k: v for k, v in h.items() if not k.startswith("time/")} for h in history]
    return out


def mlflow_client(home: Path):
    from mlflow.tracking import MlflowClient

    return MlflowClient(f"sqlite:///{home / 'mlflow.db'}")


def mlflow_runs(home: Path, experiment: str = "sig") -> dict[str, list]:
    client = mlflow_client(home)
    exp = client.get_experiment_by_name(experiment)
    runs = client.search_runs([exp.experiment_id], max_results=50) if exp else []
    return {role: [r for r in runs if r.data.tags.get("combou.role") == role] for role in ("grid", "run")}


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> dict:
    """One uninterrupted launch: its home (upstream artifacts, MLflow store) and its final results."""
    home = tmp_path_factory.mktemp("signals") / "reference"
    done = subprocess.run([sys.executable, *GRID, "--name", "reference"], env=child_env(home), cwd=ROOT,
                          capture_output=True, text=True, timeout=LAUNCH_S)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return {"home": home, "results": stage_results(home)}


def signal_and_watch(launch: subprocess.Popen, sig: signal.Signals, tree: dict[int, float], seen: dict) -> None:
    """Send `sig` to the launcher only (as `kill PID` or a scheduler does); record in `seen` how long it
    took to exit (`stopped_s`, bounded by STOP_S), its exit code, and what of its process tree still
    runs GONE_S later (`left`)."""
    t0 = time.monotonic()
    launch.send_signal(sig)
    try:
        launch.wait(timeout=STOP_S)
    except subprocess.TimeoutExpired:
        pass
    seen["stopped_s"], seen["returncode"] = time.monotonic() - t0, launch.poll()
    poll(lambda: not running(tree), GONE_S)
    seen["left"] = [(p.pid, " ".join(p.cmdline())) for p in running(tree)]


def end_launch(launch: subprocess.Popen, tree: dict[int, float]) -> None:
    """Whatever a check left running: the launcher, then its tree."""
    if launch.poll() is None:
        launch.kill()
        launch.wait(30)
    kill_tree(tree)


def interrupted_launch(home: Path, cmd: list[str], sig: signal.Signals, hold: int, log: Path) -> dict:
    """Launch held after epoch `hold`, collect its process tree, signal it; what was seen."""
    for stale in (home / "scratch" / "train_combo").glob("*/held"):  # the previous launch's
        stale.unlink()
    seen: dict = {"signal": sig.name, "hold": hold}
    tree: dict[int, float] = {}
    # Output to files, not pipes: a process left holding a pipe must fail an assertion, not hang the
    # test. Its own session: nothing it starts is in pytest's process group. The signal goes to the
    # launcher's pid only, as `kill PID` or a scheduler sends it.
    with open(log, "w") as err_f:
        launch = subprocess.Popen(cmd, env=child_env(home, COMBOU_HOLD_AFTER_EPOCH=str(hold)), cwd=ROOT,
                                  stdout=subprocess.DEVNULL, stderr=err_f, start_new_session=True)
    try:
        held = poll(lambda: launch.poll() is not None or list((home / "scratch" / "train_combo").glob("*/held")),
                    LAUNCH_S)
        if held is True or not held or launch.poll() is not None:
            seen["error"] = f"never held after epoch {hold} (exit {launch.poll()}):\n{log.read_text()[-3000:]}"
            return seen
        seen["scratch"] = held[0].parent
        tree = tree_of(launch.pid)
        seen["names"] = [" ".join(p.cmdline()) for p in running(tree)]
        signal_and_watch(launch, sig, tree, seen)
    finally:
        end_launch(launch, tree)
    seen["stderr"] = log.read_text()
    seen["combo"], seen["combo_tmp"] = entries(home, "train_combo"), entries(home, "train_combo", hidden=True)
    seen["evaluate"] = entries(home, "evaluate")
    seen["checkpoint"] = (seen["scratch"] / "checkpoint.pt").exists()
    runs = mlflow_runs(home)
    seen["statuses"] = {role: [r.info.status for r in sorted(rs, key=lambda r: r.info.start_time)]
                        for role, rs in runs.items()}
    return seen


@pytest.fixture(scope="module", params=RUNNERS)
def chain(request, reference, tmp_path_factory) -> dict:
    """SIGINT, SIGTERM, SIGKILL and a last relaunch, in one home, with one runner."""
    runner = request.param
    if runner in ("dask", "ray"):  # the extras: pip install -e .[dask] / .[ray]
        pytest.importorskip(f"prefect_{runner}")
    root = tmp_path_factory.mktemp(f"chain-{runner}")
    home = root / "home"
    for stage in UPSTREAM:
        shutil.copytree(reference["home"] / "artifacts" / stage, home / "artifacts" / stage)
    # An MLflow store that exists (its schema migrated: ~6 s less per launch); its "reference"
    # experiment is not the one these launches write to.
    shutil.copy(reference["home"] / "mlflow.db", home / "mlflow.db")
    cmd = [sys.executable, *GRID, "--name", "sig", "--runner", runner]
    phases: dict[str, dict] = {}
    for sig, hold in PHASES:
        seen = phases[sig.name] = interrupted_launch(home, cmd, sig, hold, root / f"{sig.name}.log")
        if "error" in seen:
            return {"runner": runner, "home": home, "phases": phases, "final": None}
    final = subprocess.run(cmd, env=child_env(home), cwd=ROOT, capture_output=True, text=True, timeout=LAUNCH_S)
    after = [phases[s.name] for s, _ in PHASES[1:]] + [{"stderr": final.stderr}]
    for (sig, _), nxt in zip(PHASES, after):
        phases[sig.name]["next_stderr"] = nxt["stderr"]  # the relaunch after this signal
    return {"runner": runner, "home": home, "phases": phases, "final": final}


@pytest.mark.parametrize("sig", [s for s, _ in PHASES], ids=lambda s: s.name)
def test_signal_mid_combo_ends_the_launch_and_the_next_launch_resumes(chain, sig):
    seen = chain["phases"].get(sig.name)
    assert seen is not None, f"an earlier launch of the chain failed: {chain['phases']}"
    assert "error" not in seen, seen["error"]
    names = seen["names"]
    assert any("uvicorn" in n and "prefect" in n for n in names), names  # the embedded Prefect API server
    if chain["runner"] in ("process", "dask"):  # a pool worker, a local Dask cluster's worker
        assert any("multiprocessing" in n and "spawn" in n for n in names), names
    if chain["runner"] == "ray":
        assert any("raylet" in n for n in names), names  # the local Ray instance
    assert seen["stopped_s"] < STOP_S, f"still running {STOP_S} s after {sig.name}"
    assert not seen["left"], f"left running after {sig.name}: {seen['left']}"
    err = seen["stderr"]
    if sig == signal.SIGKILL:
        assert seen["returncode"] == -signal.SIGKILL
    else:
        assert seen["returncode"] == 128 + sig, err[-3000:]
        # The stage log goes to stderr too: the last line, and the only one since the signal, is ours.
        lines = err.strip().splitlines()
        assert lines[-1].startswith(f"error: {sig.name} received, stopping"), err[-3000:]
        assert "rerun the same command to resume" in lines[-1], lines[-1]
        assert sum("received, stopping" in line for line in lines) == 1, err[-3000:]
    # No partial artifact (the stopped writer's temporary directory is hidden; the next one removes it).
    assert seen["combo"] == [] and seen["evaluate"] == [], seen
    assert seen["checkpoint"]
    status = "RUNNING" if sig == signal.SIGKILL else "KILLED"  # no handler runs on SIGKILL
    # The child run (one, continued by each launch) and this launch's parent run, the newest.
    assert seen["statuses"]["run"] == [status] and seen["statuses"]["grid"][-1] == status, seen["statuses"]
    # The relaunch of the same command resumed from this launch's checkpoint, and marked the runs this
    # launch left RUNNING (its parent run, the child run) KILLED: their owner is gone.
    nxt = seen["next_stderr"]
    assert f"train_combo hopper/b1/s0: resuming from epoch {seen['hold']}" in nxt, nxt[-3000:]
    assert ("MLflow: 2 RUNNING run(s) of a launch that is gone marked KILLED" in nxt) == (sig == signal.SIGKILL), \
        nxt[-3000:]


def test_last_relaunch_ends_with_the_metrics_of_an_uninterrupted_run(chain, reference):
    final = chain["final"]
    assert final is not None, f"an earlier launch of the chain failed: {chain['phases']}"
    assert final.returncode == 0, final.stdout[-3000:] + final.stderr[-3000:]
    assert "stages: 2 computed, 4 cached" in final.stdout, final.stdout  # b1 reads no U: no U dataset
    home = chain["home"]
    assert stage_results(home) == reference["results"]
    assert entries(home, "train_combo", hidden=True) == []  # the stopped writers' temporary directories
    runs = mlflow_runs(home)
    [child] = runs["run"]  # continued by every launch, never duplicated
    assert child.info.status == "FINISHED"
    # SIGINT and SIGTERM: marked by the launch itself; SIGKILL: by the next launch.
    assert sorted(r.info.status for r in runs["grid"]) == ["FINISHED", "KILLED", "KILLED", "KILLED"]
    history = mlflow_client(home).get_metric_history(child.info.run_id, "eval/normalized_score")
    assert sorted(m.step for m in history) == list(range(1, EPOCHS + 1))


# --- combou expert train ----------------------------------------------------------------------------
# A tiny SAC (3000 env steps, 32x32 nets): learning starts at step 500, evaluations every 1000 steps.
# No periodic checkpoint (checkpoint_every past the end): the one a relaunch resumes from is the one
# written on the signal.
EXPERT = ["-m", "flows.cli", "expert", "train", "--env", "hopper", "--steps", "3000"] + [
    a for kv in ("start_steps=500", "eval_every=1000", "eval_episodes=2", "checkpoint_every=100000",
                 "sac.batch_size=64", "sac.actor_hidden=[32,32]", "sac.critic_hidden=[32,32]") for a in ("--set", kv)]
EXPERT_PHASES = ((signal.SIGINT, 1200), (signal.SIGTERM, 2200))  # signal, env step held at


def expert_outcome(out: Path) -> dict:
    from combou_core.checkpoint import safe_load

    return {"card": json.loads((out / "hopper.json").read_text()), "actor": safe_load(out / "hopper.pt")}


@pytest.fixture(scope="module")
def expert_chain(tmp_path_factory) -> dict:
    """An uninterrupted `expert train`; then, in another home, the same command stopped by SIGINT, its
    relaunch stopped by SIGTERM, and a last relaunch."""
    root = tmp_path_factory.mktemp("expert")
    ref = subprocess.run([sys.executable, *EXPERT, "--out", str(root / "ref-out")], env=child_env(root / "ref-home"),
                         cwd=ROOT, capture_output=True, text=True, timeout=LAUNCH_S)
    assert ref.returncode == 0, ref.stdout[-3000:] + ref.stderr[-3000:]
    home, out = root / "home", root / "out"
    cmd = [sys.executable, *EXPERT, "--out", str(out)]
    phases: dict[str, dict] = {}
    for sig, hold in EXPERT_PHASES:
        seen = phases[sig.name] = {"hold": hold}
        for stale in (home / "scratch" / "expert").glob("*/held"):
            stale.unlink()
        with open(root / f"{sig.name}.out", "w") as out_f, open(root / f"{sig.name}.err", "w") as err_f:
            launch = subprocess.Popen(cmd, env=child_env(home, COMBOU_HOLD_AFTER_STEP=str(hold)), cwd=ROOT,
                                      stdout=out_f, stderr=err_f, start_new_session=True)
        tree: dict[int, float] = {}
        try:
            held = poll(lambda: launch.poll() is not None or list((home / "scratch" / "expert").glob("*/held")),
                        LAUNCH_S)
            if held is True or not held or launch.poll() is not None:
                seen["error"] = f"never held (exit {launch.poll()}): {(root / f'{sig.name}.err').read_text()[-3000:]}"
                break
            seen["scratch"] = held[0].parent
            tree = tree_of(launch.pid)
            signal_and_watch(launch, sig, tree, seen)
        finally:
            end_launch(launch, tree)
        seen["stdout"], seen["stderr"] = (root / f"{sig.name}.out").read_text(), (root / f"{sig.name}.err").read_text()
        seen["files"] = sorted(p.name for d in (out, seen["scratch"]) if d.exists() for p in d.iterdir())
    final = None
    if all("error" not in p for p in phases.values()):
        final = subprocess.run(cmd, env=child_env(home), cwd=ROOT, capture_output=True, text=True, timeout=LAUNCH_S)
        after = [phases[s.name]["stdout"] for s, _ in EXPERT_PHASES[1:]] + [final.stdout]
        for (sig, _), nxt in zip(EXPERT_PHASES, after):
            phases[sig.name]["next_stdout"] = nxt
    return {"reference": expert_outcome(root / "ref-out"), "phases": phases, "final": final, "out": out}


@pytest.mark.parametrize("sig", [s for s, _ in EXPERT_PHASES], ids=lambda s: s.name)
def test_expert_train_stops_at_a_checkpoint_on_a_signal_and_the_next_launch_resumes_there(expert_chain, sig):
    import re

    seen = expert_chain["phases"].get(sig.name)
    assert seen is not None and "error" not in seen, expert_chain["phases"]
    assert seen["stopped_s"] < STOP_S and seen["returncode"] == 128 + sig, seen
    assert not seen["left"], seen["left"]
    err = seen["stderr"].strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"error: {sig.name} received, stopping at the next checkpoint"), err
    assert err[0].endswith("rerun the same command to resume"), err
    # It went on to the end of the episode it was in, checkpointed there, and said so.
    [step] = re.findall(r"^stopped at step (\d+), checkpointed in (?:.*)checkpoint\.pt; rerun", seen["stdout"], re.M)
    assert int(step) >= seen["hold"], seen["stdout"]
    assert "checkpoint.pt" in seen["files"] and not [f for f in seen["files"] if f.startswith(".")], seen["files"]
    assert f"resuming Hopper-v5 expert from step {step}" in seen["next_stdout"], seen["next_stdout"]


def test_expert_train_after_the_signals_ends_with_the_uninterrupted_expert(expert_chain):
    import torch

    final = expert_chain["final"]
    assert final is not None, expert_chain["phases"]
    assert final.returncode == 0, final.stdout[-3000:] + final.stderr[-3000:]
    got, ref = expert_outcome(expert_chain["out"]), expert_chain["reference"]
    assert got["card"] == ref["card"]
    assert got["actor"].keys() == ref["actor"].keys()
    for k, v in ref["actor"].items():
        assert torch.equal(v, got["actor"][k]), k


# A launcher whose child ignores SIGTERM: `flows.lifecycle` on its own, in a bare process (no flow).
STUBBORN = """
import subprocess, sys, time
from flows import lifecycle

with lifecycle.stop_on_signals():
    child = subprocess.Popen([sys.executable, "-c", "import signal, time; signal.signal(signal.SIGTERM, "
                              "signal.SIG_IGN); print(flush=True); time.sleep(600)"], stdout=subprocess.PIPE)
    child.stdout.readline()  # its SIGTERM handler is in place
    print(child.pid, flush=True)
    time.sleep(600)
"""


def stubborn_launch(tmp_path: Path, script: str = STUBBORN, **env: str):
    out = tmp_path / "out"
    with open(out, "w") as out_f, open(tmp_path / "err", "w") as err_f:
        proc = subprocess.Popen([sys.executable, "-c", script], env=child_env(tmp_path / "home", **env), cwd=ROOT,
                                stdout=out_f, stderr=err_f, start_new_session=True)
    pid = poll(lambda: out.read_text().strip() or proc.poll() is not None, LAUNCH_S)
    assert proc.poll() is None, (tmp_path / "err").read_text()
    return proc, tree_of(proc.pid), int(pid)


@pytest.mark.parametrize("second", [False, True], ids=["grace-then-sigkill", "second-ctrl-c"])
def test_a_child_that_ignores_sigterm_is_killed_after_the_grace_or_at_once_on_a_second_signal(tmp_path, second):
    grace = 60.0 if second else 1.0
    proc, tree, child = stubborn_launch(tmp_path, COMBOU_STOP_GRACE_S=str(grace), COMBOU_STOP_TIMEOUT_S="120")
    assert child in tree
    try:
        t0 = time.monotonic()
        proc.send_signal(signal.SIGINT)
        if second:
            assert poll(lambda: "received, stopping" in (tmp_path / "err").read_text(), STOP_S)
            proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=STOP_S) == 130
        took = time.monotonic() - t0
        assert poll(lambda: not running(tree), GONE_S), running(tree)
        if second:
            assert took < grace / 2, took  # well before the grace would have run out
        else:
            assert took >= grace, took  # SIGTERM first; SIGKILL only once the grace ran out
        err = (tmp_path / "err").read_text().strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: SIGINT received, stopping (Ctrl-C again stops at once)")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(30)
        kill_tree(tree)


def test_a_launcher_killed_outright_leaves_no_process_behind(tmp_path):
    """SIGKILL to a launcher whose child ignores SIGTERM, runs in a session of its own and never looks
    at its parent (as a local Ray instance's dashboard agent behaves): the launch's reaper ends it."""
    script = STUBBORN.replace('stdout=subprocess.PIPE)', 'stdout=subprocess.PIPE, start_new_session=True)')
    proc, tree, child = stubborn_launch(tmp_path, script)
    assert child in tree and any("reaper.py" in " ".join(p.cmdline()) for p in running(tree)), tree
    try:
        proc.send_signal(signal.SIGKILL)
        assert proc.wait(timeout=STOP_S) == -signal.SIGKILL
        assert poll(lambda: not running(tree), GONE_S), ([(p.pid, p.cmdline()) for p in running(tree)], (tmp_path / "err").read_text())  # the child, the reaper
        err = (tmp_path / "err").read_text()
        assert f"combou reaper: the launcher (pid {proc.pid}) is gone; ended 1 process(es) it left: {child} (" in err, err
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(30)
        kill_tree(tree)


def test_ui_sigterm_ends_the_mlflow_server_and_frees_the_port(tmp_path, killed_launch):
    # Runs a launch killed by SIGKILL left RUNNING: the UI marks them KILLED before it serves them.
    parent, child = killed_launch(tmp_path / "home", "ident-ui")
    log = tmp_path / "ui.log"
    with open(log, "w") as err_f:
        ui, port = launch_ui(tmp_path / "home", stderr=err_f)
    tree: dict[int, float] = {}

    def healthy() -> bool:
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/health", timeout=2) as r:
                return r.status == 200
        except OSError:
            return ui.poll() is not None  # exited: stop polling, the assertion below says so

    try:
        assert poll(healthy, LAUNCH_S, 0.25) and ui.poll() is None, log.read_text()[-3000:]
        tree = tree_of(ui.pid)
        assert len(tree) >= 2, tree  # the CLI, `mlflow server` (and its uvicorn worker)
        assert [mlflow_client(tmp_path / "home").get_run(r).info.status for r in (parent, child)] == ["KILLED"] * 2
        ui.send_signal(signal.SIGTERM)
        assert ui.wait(timeout=STOP_S) == 143, log.read_text()[-3000:]
        lines = log.read_text().strip().splitlines()
        assert lines[-1] == "error: SIGTERM received: the MLflow UI stopped", lines
        assert "MLflow: 2 RUNNING run(s) of a launch that is gone marked KILLED" in log.read_text(), lines
        assert poll(lambda: not running(tree), GONE_S), running(tree)
    finally:
        if ui.poll() is None:
            ui.kill()
            ui.wait(30)
        kill_tree(tree)
    with socket.socket() as s:  # bound as a server binds it (SO_REUSEADDR): only a listener would hold it
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", port))
        s.listen()
