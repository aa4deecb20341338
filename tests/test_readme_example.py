"""The README's example of the core alone (COMBO trained on arrays, no Prefect, no MLflow) runs as
printed: the block is read from README.md and run in a fresh interpreter that cannot import Prefect
or MLflow, so it shows the core needs neither."""

from __future__ import annotations

import math
import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# A fresh interpreter in which `import prefect` / `import mlflow` fail, then the README's block.
GUARD = """import sys
class _NoPipeline:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("prefect", "mlflow"):
            raise ImportError(f"the core example imported {name}")
sys.meta_path.insert(0, _NoPipeline())
"""


def readme_core_example() -> str:
    text = (ROOT / "README.md").read_text()
    section = text.split("## Install with pip", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```python\n(.*?)```", section, re.S)
    assert len(blocks) == 1, "one Python block in the README's pip section"
    return blocks[0]


def test_the_readme_core_example_trains_combo_on_arrays(tmp_path):
    code = readme_core_example()
    assert len(code.splitlines()) <= 20
    assert "combou_core" in code and "flows" not in code and "pipeline" not in code
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    out = subprocess.run([sys.executable, "-c", GUARD + code], cwd=tmp_path, env=env, capture_output=True,
                         text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    lines = out.stdout.split("\n")[:-1]
    assert [ln.split()[0] for ln in lines] == ["1", "2"], out.stdout  # one line per epoch, 2 epochs
    assert all(math.isfinite(float(ln.split()[1])) for ln in lines)  # q/push_up: a finite number
    assert list(tmp_path.iterdir()) == []  # it wrote nothing
