"""The start-up race check: N back-to-back launches of the concurrency test's command pair (two
`combou grid` processes started together), each pair on a fresh COMBOU_HOME. Every launch must exit 0;
a failure prints its output's tail. Slow (about half a minute a pair), so a script, not a test.

    OMP_NUM_THREADS=1 .venv/bin/python bench/concurrency_soak.py [--pairs 20]

The last line is JSON: {"launches": 2N, "exit_0": k, "failures": [...]}.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CMD = [sys.executable, "-m", "flows.cli", "grid", "--envs", "hopper", "--variants", "b1", "v1", "--seeds", "0",
       "--name", "conc", "--quiet", "--set", "combo.epochs=2"]  # tests/flows/test_concurrency.py's pair


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--pairs", type=int, default=20)
    args = p.parse_args()
    ok, failures = 0, []
    for i in range(args.pairs):
        with tempfile.TemporaryDirectory(prefix="combou-soak-") as tmp:
            env = {k: v for k, v in os.environ.items() if not k.startswith(("PREFECT_", "MLFLOW_"))}
            env.update(COMBOU_HOME=str(Path(tmp) / "home"), OMP_NUM_THREADS="1")
            t0 = time.time()
            procs = [subprocess.Popen(CMD, env=env, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                      text=True) for _ in range(2)]
            outs = [pr.communicate(timeout=900)[0] for pr in procs]
            codes = [pr.returncode for pr in procs]
        ok += codes.count(0)
        for c, out in zip(codes, outs):
            if c != 0:
                failures.append({"pair": i, "exit": c, "tail": out[-1500:]})
                print(out[-1500:], file=sys.stderr)
        print(f"pair {i + 1}/{args.pairs}: exit codes {codes} ({time.time() - t0:.0f} s)", flush=True)
    print(json.dumps({"launches": 2 * args.pairs, "exit_0": ok, "failures": failures}))


if __name__ == "__main__":
    main()
