"""The CLI starts without its heavy dependencies: `combou --help` and `combou data list` import neither
torch nor Prefect nor MLflow (each command imports what it uses; bench/cli_start.py times them)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from test_signals import ROOT, child_env

HEAVY = ("torch", "prefect", "mlflow")
PROBE = """
import json, sys
from flows.cli import main
try:
    code = main(sys.argv[1:])
except SystemExit as e:  # argparse's --help
    code = e.code
print(json.dumps({"code": code, "heavy": sorted(m for m in sys.modules if m.split(".")[0] in %r)}))
""" % (HEAVY,)


@pytest.mark.parametrize("argv", [["--help"], ["data", "list"], ["ui", "--help"]])
def test_cli_command_imports_no_torch_prefect_or_mlflow(argv, tmp_path):
    out = subprocess.run([sys.executable, "-c", PROBE, *argv], env=child_env(tmp_path), cwd=ROOT,
                         capture_output=True, text=True, timeout=120)
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got == {"code": 0, "heavy": []}, out.stderr[-2000:]


def test_the_probe_sees_a_heavy_import(tmp_path):
    """The probe itself reports torch once something imported it, so an empty list above means what it says."""
    out = subprocess.run([sys.executable, "-c", PROBE.replace("from flows.cli import main",
                                                              "import torch\nfrom flows.cli import main"), "--help"],
                         env=child_env(tmp_path), cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert "torch" in json.loads(out.stdout.strip().splitlines()[-1])["heavy"]
