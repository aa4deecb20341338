"""How one launch ends: SIGINT and SIGTERM, the processes it started, and a launcher killed outright.

`combou grid`, `run` and `stage` run under `stop_on_signals()`. The first SIGINT or SIGTERM then, in
the launcher's main thread, whatever the flow was doing:
  1. prints one line on stderr: what arrived and how to resume (and nothing more: `_quiet_stderr`);
  2. ends every process the launch started but the Prefect API server (process-pool workers, a local
     Dask cluster's workers, after telling its nannies not to restart them, a local Ray instance's
     processes): SIGTERM, then SIGKILL
     after STOP_GRACE_S (COMBOU_STOP_GRACE_S, default 5 s); more sweeps end what started meanwhile;
  3. marks the launch's unfinished MLflow runs (the grid's parent run and its child runs) KILLED;
  4. stops the Prefect API server, then whatever is left;
  5. exits with 128 + the signal number (130 for SIGINT, 143 for SIGTERM) without unwinding the flow:
     Prefect's own SIGTERM handling would wait for the running stages to finish first.
A second SIGINT or SIGTERM meanwhile SIGKILLs the tree and exits at once. The whole stop is bounded
by STOP_TIMEOUT_S (COMBOU_STOP_TIMEOUT_S, default 30 s): past it, what is left is SIGKILLed.

Nothing is written on the way out. A stage writes its artifact into a temporary directory renamed into
place once complete (`pipeline.store`), so a stopped stage leaves none; its checkpoints stay in
COMBOU_HOME/scratch/<stage>/<key>/ (COMBO writes one every `combo.checkpoint_every` epochs), and a
rerun of the same command reuses every finished artifact, resumes from those checkpoints and continues
the KILLED MLflow child runs.

These launches first start their reaper (`flows/reaper.py`), a small process of its own that ends
whatever the launch started if the launcher exits without stopping it (SIGKILL): every runner's
processes are covered, Ray's included, whose dashboard agent would otherwise linger ~65 s.

`combou expert train` runs in one process and can checkpoint where it stands, so it runs under
`stop_at_checkpoint()` instead: the first SIGINT or SIGTERM prints one line and asks the training loop
to stop at its next episode end, where it checkpoints (the only point a resume is exact); the command
then exits 130 / 143. A second signal, or STOP_TIMEOUT_S without the loop stopping, exits at once (the
previous checkpoint stands); either way whatever process it started is ended first.

Process-pool workers run `worker_init`: they ignore SIGINT (a Ctrl-C at a terminal reaches the whole
foreground process group; the launcher ends its workers itself), exit at once on SIGTERM, and watch
their parent: once the launcher is gone, even by SIGKILL when no handler runs, they exit at once
(within WATCH_S), writing nothing more. Polling the parent pid is used instead of PR_SET_PDEATHSIG:
the pool spawns its workers from helper threads, and a parent-death signal fires when the creating
*thread* exits, not the process. (A local Dask cluster's workers watch their parent themselves; the
Prefect API server gets PR_SET_PDEATHSIG, being started from the main thread.)
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
import time
from typing import Iterator, Optional

from . import procs, reaper

COMMANDS = ("grid", "run", "stage")  # the CLI commands that run under `stop_on_signals`
CHECKPOINTING_COMMANDS = (("expert", "train"),)  # and those under `stop_at_checkpoint`
SIGNALS = (signal.SIGINT, signal.SIGTERM)
STOP_GRACE_S = float(os.environ.get("COMBOU_STOP_GRACE_S", "5"))
STOP_TIMEOUT_S = float(os.environ.get("COMBOU_STOP_TIMEOUT_S", "30"))
WATCH_S = 0.5

_lock = threading.Lock()
_active = False
_stopping: Optional[int] = None  # the first signal received
_hint_line = ""  # how to resume (made before any signal: the handler imports nothing)
_runs: dict[str, str] = {}  # MLflow run id -> tracking URI: the launch's runs not terminated yet
_seen: dict[int, float] = {}  # pid -> create time: every process seen under this one since install


def exit_code(signum: int) -> int:
    return 128 + int(signum)


# --- the launcher ----------------------------------------------------------------------------------
@contextlib.contextmanager
def stop_on_signals() -> Iterator[None]:
    """Run the block with SIGINT and SIGTERM handled as above (main thread only; elsewhere a no-op).
    The previous handlers are back afterwards."""
    global _active, _stopping, _hint_line
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    before = {s: signal.getsignal(s) for s in SIGNALS}
    _active, _stopping, _hint_line = True, None, _hint()
    watcher = _start_reaper()
    arm()
    try:
        yield
    finally:
        _active = False
        _dismiss(watcher)
        with _lock:
            _runs.clear()
            _seen.clear()
        for s, h in before.items():
            signal.signal(s, h if h is not None else signal.SIG_DFL)


class StopRequest:
    """Set by the first SIGINT or SIGTERM under `stop_at_checkpoint`: true once a stop is asked for."""

    def __init__(self) -> None:
        self.signum: Optional[int] = None

    def __call__(self) -> bool:
        return self.signum is not None

    __bool__ = __call__


@contextlib.contextmanager
def stop_at_checkpoint() -> Iterator[StopRequest]:
    """Run the block with SIGINT and SIGTERM asking it to stop at its next checkpoint (the module
    docstring); the caller checks the request it is given and exits with `exit_code(request.signum)`.
    Main thread only; elsewhere the request is never set. The previous handlers are back afterwards."""
    request = StopRequest()
    if threading.current_thread() is not threading.main_thread():
        yield request
        return
    def on_signal(signum, frame):
        if request.signum is not None:  # a second signal: at once
            try:
                procs.kill(_tree(), signal.SIGKILL)
            finally:
                _exit(exit_code(request.signum))
        request.signum = signum
        name = signal.Signals(signum).name
        again = " (Ctrl-C again stops at once, without it)" if signum == signal.SIGINT else ""
        _write(f"error: {name} received, stopping at the next checkpoint{again}; rerun the same command to "
               f"resume\n")
        timer = threading.Timer(STOP_TIMEOUT_S, _overdue, args=(signum,))
        timer.daemon = True
        timer.start()

    before = {s: signal.signal(s, on_signal) for s in SIGNALS}
    try:
        yield request
    finally:
        for s, h in before.items():
            signal.signal(s, h if h is not None else signal.SIG_DFL)
        if request:
            procs.terminate(_tree(), STOP_GRACE_S)
        with _lock:
            _seen.clear()


def _overdue(signum: int) -> None:
    _write(f"error: not stopped {STOP_TIMEOUT_S:g} s after {signal.Signals(signum).name}: exiting; the previous "
           f"checkpoint stands\n")
    procs.terminate(_tree(), 1.0)
    _exit(exit_code(signum))


_reaper_pid: Optional[int] = None
_mark = ""  # this launch's mark (flows.reaper.MARK) in the environment of what it starts


def _start_reaper():
    """The launch's reaper (flows/reaper.py), in its own session; its stdin is our pipe to dismiss it.
    The launch's mark goes into the environment first, for every process started from now on; only
    while this is the one thread (as in the CLI, before Prefect or MLflow is imported): a thread that
    read os.environ meanwhile could fail (MLflow's telemetry thread and Prefect's settings raced into a
    KeyError at start-up: b43fe33, `flows/__init__.py`)."""
    global _reaper_pid, _mark
    import subprocess

    mark = procs.mark_of()
    if threading.active_count() == 1:
        os.environ[reaper.MARK] = _mark = mark
    try:
        proc = subprocess.Popen([sys.executable, reaper.__file__, str(os.getpid()), mark],
                                stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, start_new_session=True)
    except OSError as e:
        _write(f"warning: no reaper for this launch ({e}); a SIGKILL may leave processes behind\n")
        return None
    _reaper_pid = proc.pid
    return proc


def _dismiss(watcher) -> None:
    """The launch ended by itself, its processes stopped: the reaper exits without reaping. The mark
    leaves the environment if it can safely (one thread)."""
    global _reaper_pid, _mark
    if threading.active_count() == 1 and _mark:
        os.environ.pop(reaper.MARK, None)
        _mark = ""
    if watcher is None:
        return
    with contextlib.suppress(OSError, ValueError):
        watcher.stdin.write(b"done")
        watcher.stdin.close()
    with contextlib.suppress(Exception):
        watcher.wait(5)
    _reaper_pid = None


def arm() -> None:
    """Put our handlers (back) in place. A flow calls this first thing: Prefect's flow engine installs
    its own SIGTERM handler for the run, which would cancel the stages by waiting for them to finish."""
    if _active and threading.current_thread() is threading.main_thread():
        for s in SIGNALS:
            signal.signal(s, _on_signal)


def track_run(run_id: str, uri: str) -> None:
    """An MLflow run of this launch: marked KILLED if the launch is stopped before it terminates."""
    with _lock:
        _runs[run_id] = uri


def untrack_run(run_id: str) -> None:
    with _lock:
        _runs.pop(run_id, None)


def _write(line: str) -> None:
    # os.write, not print: the main thread may have been interrupted inside a write to sys.stderr.
    with contextlib.suppress(OSError):
        os.write(2, line.encode(errors="replace"))


def _hint() -> str:
    from pipeline.store import combou_home

    return (f"rerun the same command to resume: finished stages are reused and train_combo continues from "
            f"its last checkpoint in {combou_home() / 'scratch'}")


def _on_signal(signum, frame) -> None:
    global _stopping
    if _stopping is not None:  # a second signal while stopping: at once
        try:
            procs.kill(_tree(), signal.SIGKILL)
        finally:
            _exit(exit_code(_stopping))
    _stopping = signum
    try:
        name = signal.Signals(signum).name
        again = " (Ctrl-C again stops at once)" if signum == signal.SIGINT else ""
        _write(f"error: {name} received, stopping{again}; {_hint_line}\n")
        _quiet_stderr()
        worker = threading.Thread(target=_shutdown, name="combou-stop", daemon=True)
        worker.start()
        worker.join(STOP_TIMEOUT_S)  # a lock wait: a second signal still runs its handler meanwhile
        if worker.is_alive():
            procs.kill(_tree(), signal.SIGKILL)
    finally:
        _exit(exit_code(signum))


def _quiet_stderr() -> None:
    """Nothing more from this process on stderr once the stop is announced: what we end on purpose
    makes the threads here complain (Ray's core worker about the tasks it loses, Prefect's about its
    API server), and the line above is what the user needs. Processes started earlier keep their own
    stderr (the reaper's line, a worker's)."""
    with contextlib.suppress(OSError):
        null = os.open(os.devnull, os.O_WRONLY)
        os.dup2(null, 2)
        os.close(null)


def _shutdown() -> None:
    """End the launch's processes (so that none writes to the store or MLflow any more), mark the
    runs, then stop the Prefect API server (last: Prefect's background threads here complain on stderr
    once it is gone). Every step is bounded and failure-tolerant."""
    deadline = time.monotonic() + max(1.0, STOP_TIMEOUT_S - 15.0)
    _no_dask_restarts()
    api = _api_server()
    for _ in range(3):  # a pool or a cluster may have started a process while we stopped the others
        api_pids = _pids_of(api)
        mine = [p for p in _tree() if p.pid not in api_pids]
        if not mine:
            break
        procs.terminate(mine, min(STOP_GRACE_S, max(0.5, deadline - time.monotonic())))
    _mark_killed()
    if api is not None:
        with contextlib.suppress(Exception):
            sys.modules[f"{__package__}.prefect_api"].stop_flow_api_server()  # SIGTERM, SIGKILL after 10 s
    left = _tree()
    if left:
        procs.terminate(left, 1.0)
    _release_pool_semaphores()


def _no_dask_restarts() -> None:
    """A local Dask cluster's nannies (objects in this process) restart a worker that dies: tell them
    not to (what the cluster's own shutdown does first), and silence the scheduler's complaints about
    the workers it loses, since we end them on purpose."""
    nanny = sys.modules.get("distributed.nanny")
    if nanny is None:
        return
    import logging

    logging.getLogger("distributed").setLevel(logging.CRITICAL)
    for n in list(getattr(nanny.Nanny, "_instances", ())):
        with contextlib.suppress(Exception):
            n.close_gracefully(reason="combou-stop")


def _pids_of(api) -> set[int]:
    with contextlib.suppress(Exception):
        if api is not None:
            return api.process.descendants()
    return set()


def _api_server():
    """This process's Prefect API server (`flows.prefect_api.FlowAPIServer`), if one runs (looked up,
    not imported: a launch that started none has not imported Prefect either)."""
    api = sys.modules.get(f"{__package__}.prefect_api")
    return getattr(api, "_PROCESS_SERVER", None) if api else None


def _release_pool_semaphores() -> None:
    """Run multiprocessing's own exit step, which `os._exit` skips: its finalizers unlink the named
    semaphores of the process pool's queues. Without it the resource tracker removes them itself once
    we are gone, with a warning about leaked semaphores on stderr."""
    util = sys.modules.get("multiprocessing.util")
    with contextlib.suppress(Exception):
        if util is not None:
            util._run_finalizers(0)  # exit priority >= 0: semaphores (0), queue closing (10); no joins


def _resource_tracker_pid() -> Optional[int]:
    """multiprocessing's resource tracker (started for the process pool's queues): it ignores SIGINT
    and SIGTERM by design and exits, removing what the pool left in /dev/shm, once this process has
    exited. Left alone, not killed."""
    mod = sys.modules.get("multiprocessing.resource_tracker")
    tracker = getattr(mod, "_resource_tracker", None) if mod else None
    return getattr(tracker, "_pid", None)


def _tree() -> list:
    """psutil handles of the processes under this one that still run: the descendants now, every one
    seen by an earlier call (a process whose parent we stopped is re-parented away from us, but it is
    still ours), whatever runs in the API server's session, and every process carrying the launch's
    mark (`flows.reaper.MARK`: one whose parent died before we ever saw it)."""
    import psutil

    with contextlib.suppress(psutil.Error):
        for p in psutil.Process().children(recursive=True):
            with contextlib.suppress(psutil.Error):
                _seen.setdefault(p.pid, p.create_time())
    for pid in _pids_of(_api_server()):
        with contextlib.suppress(psutil.Error):
            _seen.setdefault(pid, psutil.Process(pid).create_time())
    if _mark and os.environ.get(reaper.MARK) == _mark:
        for pid, created in reaper.marked(_mark).items():
            _seen.setdefault(pid, created)
    skip = (_resource_tracker_pid(), _reaper_pid)  # both end by themselves once we have exited
    found = (procs.same_process(pid, created) for pid, created in list(_seen.items()) if pid not in skip)
    return [p for p in found if p is not None]


def _mark_killed() -> None:
    with _lock:
        runs = dict(_runs)
    if not runs:
        return
    try:
        from mlflow.tracking import MlflowClient
    except Exception:  # noqa: BLE001
        return
    clients: dict[str, object] = {}
    for run_id, uri in runs.items():
        for attempt in range(3):  # a stage thread of this process may hold sqlite's write lock a moment
            try:
                client = clients.setdefault(uri, MlflowClient(uri))
                client.set_terminated(run_id, status="KILLED")  # type: ignore[attr-defined]
                break
            except Exception:  # noqa: BLE001 - best effort: the rerun continues the run either way
                time.sleep(0.2)


def _exit(code: int) -> None:
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    os._exit(code)


# --- workers --------------------------------------------------------------------------------------
def stage_setup(launcher_pid: int) -> None:
    """What every stage needs in whatever worker runs it (`stage_task` calls it first):
    - in a worker process (a process pool's, a Dask or Ray worker), the stages' own log lines
      ("resuming from epoch N") on stderr, as the launcher shows them: such a worker has no handler
      for them, or drops INFO (the launcher's own logging is the CLI's, left alone);
    - a thread lock for the progress bars. tqdm's default one holds a multiprocessing RLock, a named
      semaphore that a worker stopped by a signal leaves to multiprocessing's resource tracker, which
      removes it with a warning on stderr after the launch's last line. A stage's bars are written
      from threads of one process, never across processes."""
    import logging

    from tqdm import tqdm

    log = logging.getLogger("combou")
    if os.getpid() != launcher_pid and not log.handlers and (
            not log.hasHandlers() or log.getEffectiveLevel() > logging.INFO):
        handler = logging.StreamHandler()
        handler.setFormatter(logging.Formatter("%(message)s"))
        log.addHandler(handler)
        log.setLevel(logging.INFO)
        log.propagate = False
    if not hasattr(tqdm, "_lock"):
        tqdm.set_lock(threading.RLock())


def worker_init(launcher_pid: int) -> None:
    """Initializer of every process-pool worker (`flows.runners`): see the module docstring."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _worker_exit)
    threading.Thread(target=_watch_launcher, args=(launcher_pid,), name="combou-watch-launcher",
                     daemon=True).start()


def _worker_exit(signum, frame) -> None:
    """SIGTERM (from the launcher that stops): exit now, at the next bytecode boundary, with nothing
    more written to the store or MLflow; only the semaphores of the pool that Prefect's task engine
    opened in this worker are released (else the resource tracker warns about them)."""
    _release_pool_semaphores()
    os._exit(128 + signum)


def _watch_launcher(launcher_pid: int) -> None:
    while os.getppid() == launcher_pid:
        time.sleep(WATCH_S)
    _write(f"combou worker {os.getpid()}: the launcher (pid {launcher_pid}) is gone; exiting\n")
    _release_pool_semaphores()
    os._exit(1)
