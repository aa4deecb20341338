"""This process's own Prefect API server (`FlowAPIServer`), which grids and stage reruns use when
PREFECT_API_URL names none: started once per process (`flow_api_server`) and stopped at exit, on
127.0.0.1. Its home (PREFECT_HOME, under COMBOU_HOME) is created when it starts, not before.
"""

from __future__ import annotations

import atexit
import contextlib
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Optional

from . import prefect_template
from .supervisor import LOOPBACK, ManagedProcess, ServerError, free_port, http_ok, server_env


class FlowAPIServer:
    """The Prefect API server that this process's flows (`grid`, `stage`) run against when
    PREFECT_API_URL names none: the same server Prefect would start itself (uvicorn over
    `prefect.server.api.server:create_app`, no UI, sqlite under PREFECT_HOME, loopback), but started by
    us, so that the launch can do other work while it boots (~8-11 s here, mostly its imports) and so
    that this process never imports the server package (~2.7 s). `ready()` waits for it and points
    Prefect at it; `stop()` ends it (`flow_api_server` stops it at exit). It is a `ManagedProcess` (its
    own session, stopped with everything under it) that is SIGTERMed if the launching process dies,
    even by SIGKILL. A home without a database starts from `prefect_template` (skipping ~8 s of
    migrations); the first such home on a machine makes that template."""

    def __init__(self, home: Optional[Path] = None, host: str = LOOPBACK):
        import importlib.util

        self.home, self.host = Path(home or os.environ["PREFECT_HOME"]), host
        self.home.mkdir(parents=True, exist_ok=True)  # its sqlite database and log go here
        spec = importlib.util.find_spec("prefect")
        assert spec is not None and spec.submodule_search_locations, "prefect is not installed"
        self._app_dir = str(Path(list(spec.submodule_search_locations)[0]).parent)
        self.database = prefect_template.seed(self.home)  # "seeded", "fresh" or "existing"
        self._spawn()

    @property
    def proc(self) -> subprocess.Popen:
        return self.process.proc

    @property
    def url(self) -> str:
        return self.process.url

    def _spawn(self) -> None:
        port = free_port(self.host)  # free now; if another process takes it first, `wait_healthy` respawns
        url = f"http://{self.host}:{port}"
        cmd = [sys.executable, "-m", "uvicorn", "--app-dir", self._app_dir, "--factory",
               "prefect.server.api.server:create_app", "--host", self.host, "--port", str(port),
               "--log-level", "error", "--lifespan", "on"]
        env = server_env({"PREFECT_HOME": str(self.home), "PREFECT_UI_ENABLED": "0",
                          "PREFECT__SERVER_EPHEMERAL": "1", "PREFECT__SERVER_FINAL": "1"})
        self.process = ManagedProcess("prefect-api", cmd, env, self.home / "api-server.log", f"{url}/api",
                                      http_ok(f"{url}/api/health", b"true"), cwd=self.home, die_with_parent=True)

    def wait_healthy(self, timeout: float, spawns: int = 3) -> None:
        """Until it answers its health check; a server that exits first (say, its port was taken in
        the meantime) is started again on another port, `spawns` times in all."""
        deadline = time.monotonic() + timeout
        while not self.process.healthy():
            if not self.process.alive():
                self.process.stop()  # reaps it and closes its log
                spawns -= 1
                if spawns <= 0:
                    raise ServerError(f"the Prefect API server exited with code {self.proc.returncode}; "
                                      f"see {self.process.log}")
                self._spawn()
            elif time.monotonic() > deadline:
                self.stop()
                raise ServerError(f"the Prefect API server did not answer at {self.url} within {timeout:.0f} s "
                                  f"(PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS); see {self.process.log}")
            time.sleep(0.1)

    @contextlib.contextmanager
    def ready(self):
        """Wait (bounded by PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS) until it answers, then run
        the block with Prefect's API URL set to it: in this thread's settings, in the environment (for
        spawned workers) and in Prefect's process-global settings, which threads without a settings
        context of their own read (the process pool's message forwarder: without it, it started a
        temporary API server of Prefect's own, a process no signal of ours knew about)."""
        from prefect.context import refresh_global_settings_context
        from prefect.settings import PREFECT_API_URL, temporary_settings

        self.wait_healthy(float(os.environ.get("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "300")))
        if self.database == "fresh":  # migrated just now, no flow has run yet: the next fresh home's start
            prefect_template.save(self.home)
            self.database = "existing"
        before = os.environ.get("PREFECT_API_URL")
        os.environ["PREFECT_API_URL"] = self.url
        refresh_global_settings_context()
        try:
            with temporary_settings({PREFECT_API_URL: self.url}):
                try:
                    yield self
                finally:
                    _drain_prefect_workers()
        finally:
            if before is None:
                os.environ.pop("PREFECT_API_URL", None)
            else:
                os.environ["PREFECT_API_URL"] = before
            refresh_global_settings_context()

    def stop(self, timeout: float = 10.0) -> None:
        """SIGTERM to it and its group, SIGKILL after `timeout` (`ManagedProcess.stop`); idempotent."""
        self.process.stop(timeout)


def _drain_prefect_workers(timeout: float = 30.0) -> None:
    """Prefect sends a flow's events and logs from background workers bound to the API URL; they must
    have sent everything before that server stops (else they retry against a closed port at exit)."""
    from prefect.events.worker import EventsWorker
    from prefect.logging.handlers import APILogWorker

    for worker in (EventsWorker, APILogWorker):
        worker.drain_all(timeout=timeout, at_exit=False)


_PROCESS_SERVER: Optional[FlowAPIServer] = None


def flow_api_server(home: Optional[Path] = None) -> Optional[FlowAPIServer]:
    """This process's `FlowAPIServer`: started on first use (it boots from then on) and reused by later
    flows, as Prefect reuses its own ephemeral server; stopped at exit. None when PREFECT_API_URL names
    a server."""
    global _PROCESS_SERVER
    if os.environ.get("PREFECT_API_URL"):
        return None
    home = Path(home or os.environ["PREFECT_HOME"])
    server = _PROCESS_SERVER
    if server is not None and (server.home != home or server.proc.poll() is not None):
        server.stop()
        server = None
    if server is None:
        server = _PROCESS_SERVER = FlowAPIServer(home)
        atexit.register(server.stop)
    return server


def stop_flow_api_server() -> None:
    """Stop this process's `FlowAPIServer`, if one runs; the next flow starts a new one."""
    global _PROCESS_SERVER
    if _PROCESS_SERVER is not None:
        _PROCESS_SERVER.stop()
        _PROCESS_SERVER = None
