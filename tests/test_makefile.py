"""`make demo` and `make topology` use COMBOU_HOME when it is set, as `combou` itself does, and say
where they write; without it, ./.combou in the checkout. Read from `make -n` (nothing runs)."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.skipif(not shutil.which("make"), reason="no make here")


def _planned(target: str, **env: str) -> list[str]:
    base = {k: v for k, v in os.environ.items() if k != "COMBOU_HOME"}
    out = subprocess.run(["make", "-n", target], cwd=ROOT, env={**base, **env}, capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0, out.stderr
    return out.stdout.splitlines()


def test_make_demo_honours_combou_home(tmp_path):
    home = tmp_path / "store"
    lines = _planned("demo", COMBOU_HOME=str(home))
    runs = [ln for ln in lines if "bin/combou " in ln and not ln.startswith("echo")]
    assert len(runs) == 2 and all(ln.startswith(f"COMBOU_HOME={home} ") for ln in runs), lines  # grid, report
    assert any(f"the store is {home}" in ln for ln in lines) and any(f"Wrote to {home}:" in ln for ln in lines)


def test_make_demo_defaults_to_the_checkouts_combou():
    lines = _planned("demo")
    assert [ln for ln in lines if "bin/combou " in ln and not ln.startswith("echo")][0].startswith(f"COMBOU_HOME={ROOT}/.combou ")


def test_make_topology_keeps_its_state_under_combou_home(tmp_path):
    lines = _planned("topology", COMBOU_HOME=str(tmp_path))
    assert any(f"-m flows.topology --root {tmp_path}/topology" in ln for ln in lines), lines
