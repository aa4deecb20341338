"""How long the CLI takes to start: `combou --help` and `combou data list`, each a fresh interpreter
(`python -m flows.cli ...`), on an empty temporary COMBOU_HOME; median and spread of REPS runs, after one
untimed warm-up (the OS file cache). Also `python -c pass`, the interpreter's own start, for scale, and
which heavy packages each command imported (`-X importtime`).

    python bench/cli_start.py [--reps 9] [--tree DIR]    # DIR: another checkout's CLI (a before/after)

Commands import what they use inside their functions (flows/cli.py, pipeline/datacli.py);
tests/flows/test_cli_start.py checks that these two import neither torch nor Prefect nor MLflow.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("torch", "prefect", "mlflow", "h5py", "gymnasium", "numpy")
COMMANDS = {"python -c pass": ["-c", "pass"], "combou --help": ["-m", "flows.cli", "--help"],
            "combou data list": ["-m", "flows.cli", "data", "list"]}


def cpu_model() -> str:
    try:
        for line in subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout.splitlines():
            if line.startswith("Model name:"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def run(argv: list[str], env: dict[str, str]) -> float:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, *argv], env=env, cwd=env["PYTHONPATH"], stdout=subprocess.DEVNULL,
                   stderr=subprocess.DEVNULL, check=True)
    return time.perf_counter() - t0


def heavy_imports(argv: list[str], env: dict[str, str]) -> list[str]:
    err = subprocess.run([sys.executable, "-X", "importtime", *argv], env=env, cwd=env["PYTHONPATH"],
                         capture_output=True, text=True).stderr
    names = {line.rsplit("|", 1)[-1].strip() for line in err.splitlines() if line.startswith("import time:")}
    return [h for h in HEAVY if h in names]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--reps", type=int, default=9)
    ap.add_argument("--tree", type=Path, default=ROOT, help="checkout whose CLI is timed (default: this one)")
    args = ap.parse_args()
    tree = args.tree.resolve()
    home = tempfile.mkdtemp(prefix="combou-cli-start-")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env.update(COMBOU_HOME=home, OMP_NUM_THREADS="1", PYTHONPATH=str(tree))
    print(f"CLI of {tree}; CPU: {cpu_model()}, {os.cpu_count()} cpus; load1 {os.getloadavg()[0]:.2f}; "
          f"Python {platform.python_version()}")
    print(f"{'command':<18} {'median s':>9} {'min s':>7} {'max s':>7}  heavy imports")
    for label, argv in COMMANDS.items():
        run(argv, env)  # warm-up
        times = [run(argv, env) for _ in range(args.reps)]
        heavy = ", ".join(heavy_imports(argv, env)) or "none"
        print(f"{label:<18} {statistics.median(times):>9.3f} {min(times):>7.3f} {max(times):>7.3f}  {heavy}")
    print(f"{args.reps} runs each after one warm-up; load1 after: {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
