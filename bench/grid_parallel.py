"""Does `--runner process --workers 2` run a grid's stages in parallel?

Runs a 4-run grid (b1, seeds 0-3, smoke profile with more COMBO epochs so each run's train_combo takes
tens of seconds) once in a fresh COMBOU_HOME, then compares the command's wall time with the sum of the
runs' train_combo stage seconds (from the store manifests, field "seconds"). A ratio under 1 means
runs overlapped; with 2 workers the floor is ~0.5 plus the fixed costs (imports, the ephemeral Prefect
server, data generation, worker start-up), which do not shrink with workers.

    OMP_NUM_THREADS=1 .venv/bin/python bench/grid_parallel.py [--epochs 40] [--runner process] [--workers 2]

Prints one JSON line: {"wall_s", "sum_run_s", "ratio", ...}. Timings mean little on a loaded machine.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runner", default="process")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--epochs", type=int, default=40, help="combo.epochs (3 in the smoke profile)")
    p.add_argument("--seeds", type=int, default=4)
    p.add_argument("--keep", action="store_true", help="keep the temporary COMBOU_HOME")
    args = p.parse_args()

    home = Path(tempfile.mkdtemp(prefix="combou-bench-grid-"))
    exe = Path(sys.executable).parent / "combou"
    cmd = [str(exe) if exe.exists() else sys.executable] + ([] if exe.exists() else ["-m", "flows.cli"]) + [
        "grid", "--envs", "hopper", "--variants", "b1", "--seeds", *map(str, range(args.seeds)),
        "--profile", "smoke", "--set", f"combo.epochs={args.epochs}", "--name", "bench-parallel", "--quiet",
        "--runner", args.runner, "--workers", str(args.workers)]
    env = {k: v for k, v in os.environ.items() if k not in ("PREFECT_HOME", "PREFECT_API_URL", "MLFLOW_TRACKING_URI")}
    env.update({"COMBOU_HOME": str(home), "OMP_NUM_THREADS": env.get("OMP_NUM_THREADS", "1"),
                "PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS": "300"})
    t0 = time.time()
    proc = subprocess.run(cmd, env=env, cwd=home, capture_output=True, text=True, timeout=3600)
    wall = time.time() - t0
    if proc.returncode != 0:
        print(proc.stdout[-3000:], proc.stderr[-3000:], file=sys.stderr)
        return proc.returncode
    combo = [json.loads(m.read_text()) for m in sorted((home / "artifacts" / "train_combo").glob("*/manifest.json"))]
    stages = [json.loads(m.read_text()) for m in (home / "artifacts").glob("*/*/manifest.json")]
    sum_run = sum(m["seconds"] for m in combo)
    grid = re.search(r"run\(s\) in ([0-9.]+) s", proc.stdout)
    out = {"wall_s": round(wall, 1), "sum_run_s": round(sum_run, 1), "ratio": round(wall / sum_run, 3),
           "runner": args.runner, "workers": args.workers, "runs": len(combo),
           "run_s": [round(m["seconds"], 1) for m in combo],
           "flow_s": float(grid.group(1)) if grid else None,
           "sum_all_stages_s": round(sum(m.get("seconds", 0.0) for m in stages), 1),
           "worker_pids": sorted({m["versions"]["pid"] for m in combo}),
           "load_avg_1m": round(os.getloadavg()[0], 2), "cpus": os.cpu_count()}
    print(json.dumps(out))
    if not args.keep:
        import shutil

        shutil.rmtree(home, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
