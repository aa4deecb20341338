"""The compose topology (docker/compose.yml) as processes on this machine: MLflow, Prefect, a Dask
scheduler and its workers, each a `ManagedProcess` (`flows.supervisor`) that answers its health check
before it is returned. `python -m flows.topology --root DIR` (`make topology`) starts all of them on
127.0.0.1 and prints the environment a grid needs to use them, until Ctrl-C stops them all.
"""

from __future__ import annotations

import signal
import sys
import time
from pathlib import Path
from typing import Callable, Optional

from .supervisor import (LOOPBACK, ManagedProcess, ServerError, console_script, free_port, http_ok, server_env,
                         stop_all, tcp_open)
from .ui_server import mlflow_server_command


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
    env = server_env({"MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false", "GIT_PYTHON_REFRESH": "quiet"})
    env.pop("MLFLOW_TRACKING_URI", None)
    url = f"http://{host}:{port}"
    srv = ManagedProcess("mlflow", cmd, env, root / "mlflow-server.log", url, http_ok(f"{url}/health", b"OK"), cwd=root)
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
    env = server_env({"PREFECT_HOME": str(root), "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
                      "PREFECT_SERVER_UI_ENABLED": "true" if ui else "false",
                      "PREFECT_UI_API_URL": f"{url}/api", "PREFECT_LOGGING_LEVEL": "WARNING"})
    for var in ("PREFECT_API_URL", "PREFECT_PROFILES_PATH"):
        env.pop(var, None)
    if database_url:
        env["PREFECT_API_DATABASE_CONNECTION_URL"] = database_url
    cmd = [console_script("prefect"), "server", "start", "--host", host, "--port", str(port), "--analytics-off",
           "--ui" if ui else "--no-ui"]
    srv = ManagedProcess("prefect", cmd, env, root / "prefect-server.log", f"{url}/api",
                        http_ok(f"{url}/api/health", b"true"), cwd=root)
    return srv.wait_healthy(timeout) if wait else srv


def start_dask_scheduler(root: Path, host: str = LOOPBACK, port: Optional[int] = None,
                         timeout: float = 120.0, wait: bool = True) -> ManagedProcess:
    """`dask scheduler` on host:port, no dashboard; its HTTP routes (health, metrics) on a free port of
    the same host (by default they bind :8787 on every interface, even with --no-dashboard)."""
    port = port or free_port(host)
    cmd = [console_script("dask"), "scheduler", "--host", host, "--port", str(port), "--no-dashboard",
           "--dashboard-address", f"{host}:0"]
    srv = ManagedProcess("dask-scheduler", cmd, server_env(), Path(root) / "dask-scheduler.log",
                        f"tcp://{host}:{port}", tcp_open(host, port), cwd=Path(root))
    return srv.wait_healthy(timeout) if wait else srv


def start_dask_worker(root: Path, scheduler: str, name: str = "worker-0", host: str = LOOPBACK, threads: int = 1,
                      resources: Optional[dict[str, float]] = None, env: Optional[dict[str, str]] = None,
                      timeout: float = 120.0, wait: bool = True) -> ManagedProcess:
    """One `dask worker` process with one thread (one stage at a time), torch/BLAS at `threads` threads,
    and optional resources (`{"GPU": 1}` for a worker that owns one GPU: pin it with CUDA_VISIBLE_DEVICES
    in `env`). Healthy once the scheduler lists it."""
    extra = {"OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads), **(env or {})}
    cmd = [console_script("dask"), "worker", scheduler, "--name", name, "--host", host, "--nthreads", "1",
           "--nworkers", "1", "--no-dashboard", "--dashboard-address", f"{host}:0", "--no-nanny"]
    if resources:
        cmd += ["--resources", " ".join(f"{k}={v}" for k, v in resources.items())]
    srv = ManagedProcess(f"dask-{name}", cmd, server_env(extra), Path(root) / f"dask-{name}.log", scheduler,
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


def main(argv: Optional[list[str]] = None) -> int:
    """`python -m flows.topology --root DIR`: MLflow, Prefect, a Dask scheduler and N workers on loopback,
    until Ctrl-C."""
    import argparse

    p = argparse.ArgumentParser(prog="python -m flows.topology", description=main.__doc__)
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
