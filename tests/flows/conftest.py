"""Flow tests share one COMBOU_HOME (and so one Prefect database and one MLflow store) per session:
Prefect reads its settings at import and its ephemeral server starts once per process."""

import os
import tempfile
from pathlib import Path

import pytest

_HOME = Path(tempfile.mkdtemp(prefix="combou-flows-"))
os.environ["COMBOU_HOME"] = str(_HOME)
os.environ.pop("MLFLOW_TRACKING_URI", None)
os.environ.pop("PREFECT_API_URL", None)
for var in ("PREFECT_HOME",):
    os.environ.pop(var, None)


@pytest.fixture(scope="session")
def home() -> Path:
    return _HOME


@pytest.fixture(scope="session")
def smoke_cfg():
    from pipeline.config import load_config

    return load_config("smoke")
