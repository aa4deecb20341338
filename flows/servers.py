"""Servers the project starts: loopback only unless told otherwise.

`combou ui` runs an MLflow server in the foreground. For the "same topology as the containers, as
processes on this machine" (docker/README.md), `start_mlflow_server`, `start_prefect_server`,
`start_dask_scheduler` and `start_dask_worker` start one server each as a subprocess in its own
session (process group), wait until it answers its health check, and return a `ManagedProcess` whose
`stop()` ends it and every process under it (SIGTERM to the group, then SIGKILL to what is left)
within a bounded time. `python -m flows.servers --root DIR` (`make topology`) starts all of them on
127.0.0.1 and prints the environment a grid needs to use them.

`flow_api_server` gives this process's own Prefect API server (`FlowAPIServer`), which grids and stage
reruns use when PREFECT_API_URL names none: started once per process and stopped at exit.

Every wait here is bounded; nothing binds anything but the host it is given (127.0.0.1 by default).
"""

from __future__ import annotations

import atexit
import contextlib
import errno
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

from . import mlflow_view, prefect_template
from .tracking import tracking_uri

LOOPBACK = "127.0.0.1"


def mlflow_server_command(host: str = LOOPBACK, port: int = 5000, backend_uri: str | None = None,
                          artifacts: str | None = None) -> list[str]:
    cmd = [sys.executable, "-m", "mlflow", "server", "--backend-store-uri", backend_uri or tracking_uri(),
           "--host", host, "--port", str(port), "--workers", "1"]
    if artifacts:
        cmd += ["--artifacts-destination", artifacts]
    return cmd


class _Stop(Exception):
    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


def mlflow_ui(host: str = LOOPBACK, port: int = 5000, page: Optional[str] = None, open_browser: bool = False) -> int:
    """`combou ui`: the MLflow server in the foreground, its output on this terminal. It runs in a
    session of its own (a `ManagedProcess`, SIGTERMed if this process dies even by SIGKILL), so SIGINT
    (Ctrl-C) or SIGTERM to this process ends it and every process under it (its uvicorn or gunicorn
    workers), and the port is free again; the exit code is then 130 or 143. With `open_browser`, `page`
    (default: the UI's front page) opens in the user's browser once the server answers."""
    import webbrowser

    env = {**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"}
    cmd = mlflow_server_command(host, port)
    base = mlflow_view.base_url(host, port)
    page = page or base

    def stop(signum, frame):
        raise _Stop(signum)

    before = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    srv = None
    try:
        print(f"MLflow UI on {base} (store {tracking_uri()}); Ctrl-C stops it", flush=True)
        srv = ManagedProcess("mlflow-ui", cmd, env, None, base, _http_ok(f"{base}/health", b"OK"),
                             die_with_parent=True)
        if open_browser:
            srv.wait_healthy(timeout=180)
            if not webbrowser.open(page):
                print(f"no browser found to open; open {page} by hand", file=sys.stderr, flush=True)
        return srv.wait(timeout=float("inf"), interval=5.0)  # noting its workers every 5 s
    except _Stop as e:
        first = e.signum  # `e` is unbound once the except block ends; the handler may run later
        if srv is not None:
            def at_once(signum, frame):  # a second signal while it stops
                srv._signal(signal.SIGKILL)
                os._exit(128 + first)

            for s in before:
                signal.signal(s, at_once)
            srv.stop(timeout=10)
            srv = None
        print(f"error: {signal.Signals(e.signum).name} received: the MLflow UI stopped", file=sys.stderr, flush=True)
        return 128 + e.signum
    finally:
        for s, h in before.items():
            signal.signal(s, h if h is not None else signal.SIG_DFL)
        if srv is not None:  # an exception of our own, or the server exited
            srv.stop(timeout=10)


# --- background servers ----------------------------------------------------------------------------
def free_port(host: str = LOOPBACK) -> int:
    """A port free on `host` now (another process may still take it before the server binds it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def check_bindable(host: str, port: int) -> None:
    """CombouError (exit 2) naming the problem if a server cannot bind `host:port` now: a port out of
    range, an address not of this machine, a port another process holds. Probed with SO_REUSEADDR, as
    uvicorn binds, so a port a stopped server left in TIME_WAIT counts as free."""
    from combou_core.errors import CombouError

    if not 1 <= port <= 65535:
        raise CombouError(f"--port {port}: must be in 1-65535")
    try:  # the family the address needs (127.0.0.1, ::1, a host name)
        family, _, _, _, addr = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)[0]
    except socket.gaierror as e:
        raise CombouError(f"--host {host}: not an address ({e.strerror})") from None
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(addr)
        except OSError as e:
            if e.errno == errno.EADDRINUSE:
                raise CombouError(f"port {port} on {host} is in use (another `combou ui` or server?): pass --port "
                                  f"with a free one") from None
            raise CombouError(f"cannot bind {host}:{port}: {e.strerror}") from None


def _bin(name: str) -> str:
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
        """`log` None: its output goes where ours does (`combou ui` in the foreground)."""
        self.name, self.cmd, self.url, self.log = name, cmd, url, Path(log) if log else None
        self._log_file = None
        if self.log is not None:
            self.log.parent.mkdir(parents=True, exist_ok=True)
            self._log_file = open(self.log, "ab")
        self._health = health
        self.proc = subprocess.Popen(cmd, env=env, cwd=str(cwd) if cwd else None, stdin=subprocess.DEVNULL,
                                     stdout=self._log_file, stderr=subprocess.STDOUT, start_new_session=True,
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
        import psutil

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
        import psutil

        if self.proc.returncode is None:  # not reaped: the pid (and so the group and session) is ours
            return False
        try:
            return abs(psutil.Process(self.pid).create_time() - (self._created or 0.0)) > 1e-3
        except psutil.Error:
            return False

    def _session_members(self) -> list:
        """Processes still in the session started for it (orphans re-parented to init included)."""
        import psutil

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
        import psutil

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
        return {p.pid for p in self._handles() if _running(p)}

    def _handles(self) -> list:
        """psutil handles of the seen processes that still exist and are the same processes (a pid
        reused by an unrelated process since is left alone)."""
        import psutil

        out = []
        for pid, created in self._seen.items():
            with contextlib.suppress(psutil.Error):
                p = psutil.Process(pid)
                if abs(p.create_time() - created) < 1e-3:
                    out.append(p)
        return out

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


ServerProcess = ManagedProcess  # an alias


def _term_when_parent_dies() -> None:
    """In the child, before exec: SIGTERM it when the process that started it dies (even by SIGKILL),
    so a server that belongs to one CLI launch never outlives it. Linux only; elsewhere a no-op."""
    if sys.platform.startswith("linux"):
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def _running(p) -> bool:
    import psutil

    try:
        return p.is_running() and p.status() != psutil.STATUS_ZOMBIE
    except psutil.Error:
        return False


def pid_alive(pid: int) -> bool:
    """True while `pid` runs (a zombie awaiting its parent's wait counts as gone)."""
    import psutil

    try:
        return psutil.Process(pid).status() != psutil.STATUS_ZOMBIE
    except psutil.Error:
        return False


def _http_ok(url: str, expect: Optional[bytes] = None, timeout: float = 3.0) -> Callable[[], bool]:
    def check() -> bool:
        try:
            with urllib.request.urlopen(url, timeout=timeout) as r:  # noqa: S310 - our own loopback server
                body = r.read()
                return r.status == 200 and (expect is None or expect in body)
        except (urllib.error.URLError, OSError, ValueError):
            return False
    return check


def _tcp_open(host: str, port: int) -> Callable[[], bool]:
    def check() -> bool:
        with contextlib.suppress(OSError), socket.create_connection((host, port), timeout=2):
            return True
        return False
    return check


def _quiet_env(extra: Optional[dict[str, str]] = None) -> dict[str, str]:
    env = {**os.environ, "PYTHONUNBUFFERED": "1", **(extra or {})}
    return env


def start_mlflow_server(root: Path, host: str = LOOPBACK, port: Optional[int] = None,
                        backend_uri: Optional[str] = None, artifacts: Optional[str] = None,
                        timeout: float = 180.0, wait: bool = True) -> ManagedProcess:
    """An MLflow tracking server: sqlite backend `root/mlflow.db` unless `backend_uri`, artifacts served
    by the server (proxied) from `root/mlartifacts` unless `artifacts`; one worker and no job runner
    (fastest to start, and it leaves no orphan process behind)."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    port = port or free_port(host)
    backend = backend_uri or f"sqlite:///{root / 'mlflow.db'}"
    dest = artifacts or str(root / "mlartifacts")
    cmd = mlflow_server_command(host, port, backend, dest) + ["--serve-artifacts"]
    env = _quiet_env({"MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false", "GIT_PYTHON_REFRESH": "quiet"})
    env.pop("MLFLOW_TRACKING_URI", None)
    url = f"http://{host}:{port}"
    srv = ManagedProcess("mlflow", cmd, env, root / "mlflow-server.log", url, _http_ok(f"{url}/health", b"OK"), cwd=root)
    return srv.wait_healthy(timeout) if wait else srv


def start_prefect_server(root: Path, host: str = LOOPBACK, port: Optional[int] = None,
                         database_url: Optional[str] = None, ui: bool = False, timeout: float = 180.0,
                         wait: bool = True) -> ManagedProcess:
    """A Prefect API server with its own PREFECT_HOME (`root`, sqlite database there unless
    `database_url`), analytics off; the UI only if asked (it is slow to start)."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    port = port or free_port(host)
    url = f"http://{host}:{port}"
    env = _quiet_env({"PREFECT_HOME": str(root), "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
                      "PREFECT_SERVER_UI_ENABLED": "true" if ui else "false",
                      "PREFECT_UI_API_URL": f"{url}/api", "PREFECT_LOGGING_LEVEL": "WARNING"})
    for var in ("PREFECT_API_URL", "PREFECT_PROFILES_PATH"):
        env.pop(var, None)
    if database_url:
        env["PREFECT_API_DATABASE_CONNECTION_URL"] = database_url
    cmd = [_bin("prefect"), "server", "start", "--host", host, "--port", str(port), "--analytics-off",
           "--ui" if ui else "--no-ui"]
    srv = ManagedProcess("prefect", cmd, env, root / "prefect-server.log", f"{url}/api",
                        _http_ok(f"{url}/api/health", b"true"), cwd=root)
    return srv.wait_healthy(timeout) if wait else srv


def start_dask_scheduler(root: Path, host: str = LOOPBACK, port: Optional[int] = None,
                         timeout: float = 120.0, wait: bool = True) -> ManagedProcess:
    """`dask scheduler` on host:port, no dashboard; its HTTP routes (health, metrics) on a free port of
    the same host (by default they bind :8787 on every interface, even with --no-dashboard)."""
    port = port or free_port(host)
    cmd = [_bin("dask"), "scheduler", "--host", host, "--port", str(port), "--no-dashboard",
           "--dashboard-address", f"{host}:0"]
    srv = ManagedProcess("dask-scheduler", cmd, _quiet_env(), Path(root) / "dask-scheduler.log",
                        f"tcp://{host}:{port}", _tcp_open(host, port), cwd=Path(root))
    return srv.wait_healthy(timeout) if wait else srv


def start_dask_worker(root: Path, scheduler: str, name: str = "worker-0", host: str = LOOPBACK, threads: int = 1,
                      resources: Optional[dict[str, float]] = None, env: Optional[dict[str, str]] = None,
                      timeout: float = 120.0, wait: bool = True) -> ManagedProcess:
    """One `dask worker` process with one thread (one stage at a time), torch/BLAS at `threads` threads,
    and optional resources (`{"GPU": 1}` for a worker that owns one GPU: pin it with CUDA_VISIBLE_DEVICES
    in `env`). Healthy once the scheduler lists it."""
    extra = {"OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads), **(env or {})}
    cmd = [_bin("dask"), "worker", scheduler, "--name", name, "--host", host, "--nthreads", "1",
           "--nworkers", "1", "--no-dashboard", "--dashboard-address", f"{host}:0", "--no-nanny"]
    if resources:
        cmd += ["--resources", " ".join(f"{k}={v}" for k, v in resources.items())]
    srv = ManagedProcess(f"dask-{name}", cmd, _quiet_env(extra), Path(root) / f"dask-{name}.log", scheduler,
                        _worker_registered(scheduler, name), cwd=Path(root))
    return srv.wait_healthy(timeout) if wait else srv


def _worker_registered(scheduler: str, name: str) -> Callable[[], bool]:
    def check() -> bool:
        from distributed import Client

        try:
            with Client(scheduler, timeout=5, set_as_default=False) as c:
                return any(w.get("name") == name for w in c.scheduler_info()["workers"].values())
        except (OSError, TimeoutError):
            return False
    return check


def wait_all(procs: list[ManagedProcess], timeout: float, interval: float = 0.5) -> list[int]:
    """Wait (bounded) for processes running at once, noting their descendants meanwhile; their exit
    codes. Past the timeout every one still running is stopped and ServerError raised."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        running = [p for p in procs if p.alive()]
        if not running:
            return [int(p.proc.returncode) for p in procs]
        for p in running:
            p.descendants()
        time.sleep(interval)
    late = [p for p in procs if p.alive()]
    for p in late:
        p.stop()
    raise ServerError(f"still running after {timeout:.0f} s: {', '.join(p.name for p in late)}")


def stop_all(servers: list[ManagedProcess], timeout: float = 30.0) -> None:
    """Stop servers in reverse start order (workers before their scheduler)."""
    for s in reversed(servers):
        s.stop(timeout)


# --- the Prefect API server of this process -----------------------------------------------------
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
        env = _quiet_env({"PREFECT_HOME": str(self.home), "PREFECT_UI_ENABLED": "0",
                          "PREFECT__SERVER_EPHEMERAL": "1", "PREFECT__SERVER_FINAL": "1"})
        self.process = ManagedProcess("prefect-api", cmd, env, self.home / "api-server.log", f"{url}/api",
                                      _http_ok(f"{url}/api/health", b"true"), cwd=self.home, die_with_parent=True)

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


def main(argv: Optional[list[str]] = None) -> int:
    """`python -m flows.servers --root DIR`: MLflow, Prefect, a Dask scheduler and N workers on loopback,
    until Ctrl-C."""
    import argparse

    p = argparse.ArgumentParser(prog="python -m flows.servers", description=main.__doc__)
    p.add_argument("--root", default=".combou/topology", help="server state (databases, logs)")
    p.add_argument("--host", default=LOOPBACK)
    p.add_argument("--mlflow-port", type=int, default=5000)
    p.add_argument("--prefect-port", type=int, default=4200)
    p.add_argument("--dask-port", type=int, default=8786)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--threads", type=int, default=1, help="torch/BLAS threads per Dask worker")
    args = p.parse_args(argv)
    root = Path(args.root).resolve()

    def interrupt(signum, frame):
        raise KeyboardInterrupt

    # Ctrl-C even when started in the background (which ignores SIGINT), and `kill` too: both stop all.
    signal.signal(signal.SIGINT, interrupt)
    signal.signal(signal.SIGTERM, interrupt)
    servers: list[ManagedProcess] = []
    try:
        print(f"starting MLflow, Prefect and Dask under {root} (logs there) ...", flush=True)
        ml = start_mlflow_server(root / "mlflow", args.host, args.mlflow_port, wait=False)
        pf = start_prefect_server(root / "prefect", args.host, args.prefect_port, ui=True, wait=False)
        servers += [ml, pf]
        sch = start_dask_scheduler(root / "dask", args.host, args.dask_port)
        servers.append(sch)
        clients = {"PREFECT_API_URL": pf.url, "MLFLOW_TRACKING_URI": ml.url}
        for i in range(args.workers):
            servers.append(start_dask_worker(root / "dask", sch.url, f"worker-{i}", args.host, args.threads,
                                             env=clients))
        ml.wait_healthy(180)
        pf.wait_healthy(180)
        base = pf.url.removesuffix("/api")
        print(f"\nMLflow  {ml.url}\nPrefect {base}\nDask    {sch.url} ({args.workers} workers)\n\n"
              f"export MLFLOW_TRACKING_URI={ml.url} PREFECT_API_URL={pf.url}\n"
              f"combou grid --envs hopper --variants all --runner dask --address {sch.url}\n\n"
              f"Ctrl-C stops them all.", flush=True)
        while all(s.alive() for s in servers):
            time.sleep(1)
        dead = [s for s in servers if not s.alive()]
        print(f"error: {dead[0].name} exited; log {dead[0].log}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 0
    except ServerError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    finally:
        stop_all(servers)


if __name__ == "__main__":
    sys.exit(main())
