"""Process identity and stopping, on psutil: the one place that says whether a (pid, create time) pair
still names the process it was noted for, and how a set of processes is ended.

A pid alone may be reused once its process is gone, so whatever remembers a process (a supervised
server's descendants, a launch's tree, the reaper's list, an MLflow run's owners) remembers it as
(pid, create time) and asks `same_process`. Create times on Linux count clock ticks (1/100 s), and the
marks written into environments and MLflow tags round them to 0.01 s, so one tolerance, CREATE_TIME_TOL_S,
covers every caller; two processes on one pid within that window would need the kernel to cycle through
the whole pid space in 20 ms.

It imports psutil and nothing of the project (`flows/reaper.py`, a script, starts with it).
"""

from __future__ import annotations

import contextlib
import os
import signal
import time
from typing import Iterable, Optional

import psutil

CREATE_TIME_TOL_S = 0.02


def running(p: psutil.Process) -> bool:
    """True while `p` runs (a zombie awaiting its parent's wait counts as gone)."""
    try:
        return p.is_running() and p.status() != psutil.STATUS_ZOMBIE
    except psutil.Error:
        return False


def created_at(p: psutil.Process, created: float) -> bool:
    """Whether the process behind handle `p` is the one created at `created` (within CREATE_TIME_TOL_S)."""
    try:
        return abs(p.create_time() - created) < CREATE_TIME_TOL_S
    except psutil.Error:
        return False


def same_process(pid: int, created: float) -> Optional[psutil.Process]:
    """The process `pid` if it runs and is the one created at `created`; None if it is gone, a
    zombie, or the pid now names another process."""
    try:
        p = psutil.Process(pid)
    except psutil.Error:
        return None
    return p if created_at(p, created) and running(p) else None


def pid_alive(pid: int) -> bool:
    """True while `pid` runs (a zombie awaiting its parent's wait counts as gone)."""
    try:
        return running(psutil.Process(pid))
    except psutil.Error:
        return False


def mark_of(pid: Optional[int] = None) -> str:
    """`pid:create time` of a process (this one by default), the create time rounded to 0.01 s."""
    p = psutil.Process(pid)
    return f"{p.pid}:{p.create_time():.2f}"


def kill(procs: Iterable[psutil.Process], sig: int) -> None:
    for p in procs:
        with contextlib.suppress(Exception):
            p.send_signal(sig)


def terminate(procs: list, grace: float) -> None:
    """SIGTERM, wait up to `grace` (reaping our own children), SIGKILL what is left, wait a little."""
    kill(procs, signal.SIGTERM)
    for timeout, last in ((grace, False), (5.0, True)):
        until = time.monotonic() + timeout
        while True:
            with contextlib.suppress(ChildProcessError, OSError):
                while os.waitpid(-1, os.WNOHANG)[0] > 0:  # reap: a zombie child would count as running
                    pass
            left = [p for p in procs if running(p)]
            if not left or time.monotonic() > until:
                break
            time.sleep(0.05)
        if not left or last:
            return
        kill(left, signal.SIGKILL)
        procs = left
