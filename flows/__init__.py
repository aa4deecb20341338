"""Prefect flows and MLflow tracking over the pipeline's stages.

Prefect reads its settings when first imported, so they are set here, before anything imports it:
its home under COMBOU_HOME, no analytics (offline machines), and a generous ephemeral-server startup
timeout (the first flow on a cold machine takes 15-25 s to start its API server). Only environment
variables are set: importing the package creates nothing (the Prefect home is made by whatever starts
the API server, `flows.prefect_api`, once the CLI has checked that COMBOU_HOME can be used).
"""

import os

from pipeline.store import combou_home


def configure_environment() -> None:
    home = combou_home()
    os.environ.setdefault("PREFECT_HOME", str(home / "prefect"))
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "300")
    os.environ.setdefault("PREFECT_LOGGING_TO_API_WHEN_MISSING_FLOW", "ignore")
    # libgomp's default spin-waiting makes 2 torch threads 6-7x slower when the other core is busy
    # (bench/RESULTS.md); it is read when OpenMP starts, so it is set before torch is imported.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")  # our own log says what each stage did
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    os.environ.setdefault("GIT_PYTHON_REFRESH", "quiet")  # mlflow probes for git; none is needed
    # MLflow's telemetry client (offline here) sets and unsets _MLFLOW_TELEMETRY_SESSION_ID in
    # os.environ from its own thread; Prefect's settings iterate os.environ meanwhile, and the two
    # raced into a KeyError at start-up. Disabled, MLflow starts no such thread.
    os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")


configure_environment()
