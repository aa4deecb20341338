"""`combou ui`: the MLflow UI on the project's tracking store, in the foreground.

The server runs as a `ManagedProcess` (`flows.supervisor`): a session of its own, SIGTERMed if this
process dies even by SIGKILL, and stopped with every process under it (its uvicorn or gunicorn workers)
when this process gets SIGINT (Ctrl-C), SIGTERM or SIGHUP, so the port is free again. It binds the host
it is given, 127.0.0.1 by default: this machine only.
"""

from __future__ import annotations

import errno
import os
import signal
import socket
import sys
from typing import Optional

from combou_core.errors import CombouError

from . import mlflow_view
from .supervisor import LOOPBACK, ManagedProcess, http_ok
from .tracking import tracking_uri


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


def mlflow_ui(host: str = LOOPBACK, port: int = 5000, page: Optional[str] = None, open_browser: bool = False,
              ready_line: Optional[str] = None, health_timeout: float = 180.0) -> int:
    """`combou ui`: the MLflow server in the foreground, its output on this terminal. Says on stderr
    that it is waiting, and once the server answers prints `ready_line` (the grid's URL) on stdout and,
    with `open_browser`, opens `page` (default: the UI's front page) in the user's browser. The server's
    own output goes to stderr, so stdout holds our lines alone. SIGINT (Ctrl-C) is the normal way to
    stop it: one line, exit 0; SIGTERM or SIGHUP stop it the same way, said as an `error:` line with
    exit code 128 + the signal's number (143, 129), as for any process ended from outside."""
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
        print(f"starting the MLflow UI on {base} (store {tracking_uri()}); waiting for it to answer ...",
              file=sys.stderr, flush=True)
        srv = ManagedProcess("mlflow-ui", cmd, env, None, base, http_ok(f"{base}/health", b"OK"),
                             die_with_parent=True)
        srv.wait_healthy(timeout=health_timeout)
        print(ready_line or f"MLflow UI: {page}", flush=True)
        print("the MLflow UI answers; Ctrl-C stops it", file=sys.stderr, flush=True)
        if open_browser and not webbrowser.open(page):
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
        if e.signum == signal.SIGINT:  # Ctrl-C: how the user stops it
            print("the MLflow UI stopped (Ctrl-C)", file=sys.stderr, flush=True)
            return 0
        print(f"error: {signal.Signals(e.signum).name} received: the MLflow UI stopped", file=sys.stderr, flush=True)
        return 128 + e.signum
    finally:
        for s, h in before.items():
            signal.signal(s, h if h is not None else signal.SIG_DFL)
        if srv is not None:  # an exception of our own, or the server exited
            srv.stop(timeout=10)


def check_bindable(host: str, port: int) -> None:
    """CombouError (exit 2) naming the problem if a server cannot bind `host:port` now: a port out of
    range, an address not of this machine, a port another process holds. Probed with SO_REUSEADDR, as
    uvicorn binds, so a port a stopped server left in TIME_WAIT counts as free."""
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
