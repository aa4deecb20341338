"""Servers the project starts: loopback only unless told otherwise."""

from __future__ import annotations

import os
import subprocess
import sys

from .tracking import tracking_uri


def mlflow_server_command(host: str = "127.0.0.1", port: int = 5000, backend_uri: str | None = None,
                          artifacts: str | None = None) -> list[str]:
    cmd = [sys.executable, "-m", "mlflow", "server", "--backend-store-uri", backend_uri or tracking_uri(),
           "--host", host, "--port", str(port), "--workers", "1"]
    if artifacts:
        cmd += ["--artifacts-destination", artifacts]
    return cmd


def mlflow_ui(host: str = "127.0.0.1", port: int = 5000) -> int:
    env = {**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"}
    cmd = mlflow_server_command(host, port)
    print(f"MLflow UI on http://{host}:{port} (store {tracking_uri()}); Ctrl-C stops it", flush=True)
    return subprocess.call(cmd, env=env)
