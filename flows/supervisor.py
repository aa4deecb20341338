"""The process supervisor: one server or tool as a subprocess in its own session (process group),
watched until it answers its health check and stopped with every process under it.

`ManagedProcess` remembers every process seen under its child as (pid, create time), so `stop()`
also ends children that outlived their parent (SIGTERM to the group and to each, then SIGKILL to what
is left), within a bounded time; a pid reused since by an unrelated process is left alone
(`flows.procs.same_process`). `wait_all` and `stop_all` handle several at once. The health checks
(`http_ok`, `tcp_open`) and the port helpers are here too; the servers themselves are started by
`flows.ui_server` (`combou ui`), `flows.prefect_api` (a launch's own Prefect API server) and
`flows.topology` (`make topology`). Every wait is bounded.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Callable, Optional

import psutil

from . import procs

LOOPBACK = "127.0.0.1"


def free_port(host: str = LOOPBACK) -> int:
    """A port free on `host` now (another process may still take it before the server binds it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def console_script(name: str) -> str:
    """A console script of this interpreter's environment (`prefect`, `dask`), else from PATH."""
    p = Path(sys.executable).parent / name
    return str(p) if p.exists() else name


class ServerError(RuntimeError):
    """A server we started did not come up (the CLI prints it as one `error:` line, exit 1)."""


class ManagedProcess:
    """One subprocess in its own session (and process group), its output in `log`; it remembers every
    process seen under it, so `stop` and `living` also cover children that outlive their parent."""

    def __init__(self, name: str, cmd: list[str], env: dict[str, str], log: Optional[Path], url: str,
                 health: Optional[Callable[[], bool]] = None, cwd: Optional[Path] = None,
                 die_with_parent: bool = False):
        """`log` None: its output goes to our stderr (`combou ui` in the foreground)."""
        self.name, self.cmd, self.url, self.log = name, cmd, url, Path(log) if log else None
        self._log_file = None
        if self.log is not None:
            self.log.parent.mkdir(parents=True, exist_ok=True)
            self._log_file = open(self.log, "ab")
        self._health = health
        self.proc = subprocess.Popen(cmd, env=env, cwd=str(cwd) if cwd else None, stdin=subprocess.DEVNULL,
                                     stdout=sys.stderr.fileno() if self._log_file is None else self._log_file,
                                     stderr=subprocess.STDOUT,
                                     start_new_session=True,
                                     preexec_fn=_term_when_parent_dies if die_with_parent else None)
        self.pid = self.proc.pid
        self._seen: dict[int, float] = {}  # pid -> create time: the server and every descendant seen
        self.descendants()
        self._created = self._seen.get(self.pid)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.name!r}, pid={self.pid}, url={self.url!r})"

    # --- state ---------------------------------------------------------------------------------------
    def alive(self) -> bool:
        return self.proc.poll() is None

    def descendants(self) -> set[int]:
        """PIDs of the server and of all processes seen under it so far (refreshed now)."""
        found = []
        if self._pid_reused():
            return set(self._seen)
        with contextlib.suppress(psutil.Error):
            root = psutil.Process(self.pid)
            found = [root, *root.children(recursive=True)]
        found += self._session_members()
        for p in found:
            with contextlib.suppress(psutil.Error):
                self._seen.setdefault(p.pid, p.create_time())
        return set(self._seen)

    def _pid_reused(self) -> bool:
        """Whether our pid now names another process (ours exited and was reaped): then neither its
        process group nor its session id is ours any more."""
        if self.proc.returncode is None:  # not reaped: the pid (and so the group and session) is ours
            return False
        try:
            return not procs.created_at(psutil.Process(self.pid), self._created or 0.0)
        except psutil.Error:
            return False

    def _session_members(self) -> list:
        """Processes still in the session started for it (orphans re-parented to init included)."""
        out = []
        for p in psutil.process_iter():
            with contextlib.suppress(OSError, psutil.Error):
                if p.pid != self.pid and os.getsid(p.pid) == self.pid:
                    out.append(p)
        return out

    def wait(self, timeout: float, interval: float = 1.0) -> int:
        """Wait (bounded) for it to exit, noting its descendants meanwhile; its exit code. Past the
        timeout it is stopped and ServerError raised."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.descendants()
            with contextlib.suppress(subprocess.TimeoutExpired):
                return self.proc.wait(timeout=interval)
        self.stop()
        raise ServerError(f"{self.name} still ran after {timeout:.0f} s; log {self.log}:\n{self.log_tail()}")

    def log_tail(self, n: int = 4000) -> str:
        try:
            return self.log.read_bytes()[-n:].decode(errors="replace") if self.log else ""
        except OSError:
            return ""

    def healthy(self) -> bool:
        return bool(self._health and self._health())

    def wait_healthy(self, timeout: float = 120.0, interval: float = 0.5) -> "ManagedProcess":
        """Block until the health check passes; raise (after stopping it) if the server exits or the
        timeout passes first."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if not self.alive():
                self.stop()
                raise ServerError(f"{self.name} exited with code {self.proc.returncode} before it was healthy; "
                                  f"log {self.log}:\n{self.log_tail()}")
            self.descendants()
            if self.healthy():
                return self
            time.sleep(interval)
        self.stop()
        raise ServerError(f"{self.name} was not healthy at {self.url} after {timeout:.0f} s; log {self.log}:\n"
                          f"{self.log_tail()}")

    # --- stopping ------------------------------------------------------------------------------------
    def stop(self, timeout: float = 30.0) -> None:
        """SIGTERM to the process group and to every descendant seen, wait up to `timeout`, then
        SIGKILL whatever is left and wait (bounded) until it is gone. Idempotent."""
        self.descendants()
        self._signal(signal.SIGTERM)
        gone_by = time.monotonic() + timeout
        while time.monotonic() < gone_by and self.living():
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.proc.wait(timeout=0.2)
        if self.living():
            self._signal(signal.SIGKILL)
            psutil.wait_procs(self._handles(), timeout=10)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.proc.wait(timeout=5)  # reap our direct child
        if self._log_file is not None:
            self._log_file.close()

    def living(self) -> set[int]:
        """The processes seen under it, or still in its session, that run now (zombies count as gone)."""
        self.descendants()
        return {p.pid for p in self._handles()}

    def _handles(self) -> list:
        """psutil handles of the seen processes that still run and are the same processes (a pid
        reused by an unrelated process since is left alone)."""
        return [p for p in (procs.same_process(pid, created) for pid, created in self._seen.items()) if p]

    def _signal(self, sig: int) -> None:
        # The session started for it has pgid == its pid. Linux never hands out a pid still in use as a
        # process-group id, so while our child is unreaped, or unless its pid names a new process now,
        # this reaches only processes of our group (or nothing).
        if not self._pid_reused():
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(self.pid, sig)
        for p in self._handles():
            with contextlib.suppress(Exception):
                p.send_signal(sig)


def _term_when_parent_dies() -> None:
    """In the child, before exec: SIGTERM it when the process that started it dies (even by SIGKILL),
    so a server that belongs to one CLI launch never outlives it. Linux only; elsewhere a no-op."""
    if sys.platform.startswith("linux"):
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def http_ok(url: str, expect: Optional[bytes] = None, timeout: float = 3.0) -> Callable[[], bool]:
    def check() -> bool:
        try:
            with urllib.request.urlopen(url, timeout=timeout) as r:  # noqa: S310 - our own loopback server
                body = r.read()
                return r.status == 200 and (expect is None or expect in body)
        except (urllib.error.URLError, OSError, ValueError):
            return False
    return check


def tcp_open(host: str, port: int) -> Callable[[], bool]:
    def check() -> bool:
        with contextlib.suppress(OSError), socket.create_connection((host, port), timeout=2):
            return True
        return False
    return check


def server_env(extra: Optional[dict[str, str]] = None) -> dict[str, str]:
    """This process's environment, unbuffered output, and `extra`: a server's environment."""
    return {**os.environ, "PYTHONUNBUFFERED": "1", **(extra or {})}


def wait_all(processes: list[ManagedProcess], timeout: float, interval: float = 0.5) -> list[int]:
    """Wait (bounded) for processes running at once, noting their descendants meanwhile; their exit
    codes. Past the timeout every one still running is stopped and ServerError raised."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        running = [p for p in processes if p.alive()]
        if not running:
            return [int(p.proc.returncode) for p in processes]
        for p in running:
            p.descendants()
        time.sleep(interval)
    late = [p for p in processes if p.alive()]
    for p in late:
        p.stop()
    raise ServerError(f"still running after {timeout:.0f} s: {', '.join(p.name for p in late)}")


def stop_all(servers: list[ManagedProcess], timeout: float = 30.0) -> None:
    """Stop servers in reverse start order (workers before their scheduler)."""
    for s in reversed(servers):
        s.stop(timeout)
