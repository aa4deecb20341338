"""Our COMBO step vs d3rlpy 1.1.1's, at d3rlpy's default COMBO settings (256x256 actor and twin
critics, batch 256, conservative term on the 128 model rows, 10 action samples per kind), alternating
A/B/A/B: each round launches ours (bench/combo_step.py, project venv) then theirs (bench/d3rlpy_step.py,
bench/.venv-d3rlpy) as fresh subprocesses, and the float32 matmul rate is measured between them.
The ratio is theirs/ours per round (> 1: ours is faster), median over rounds.

    bash bench/setup_d3rlpy.sh            # once (~3 min): builds bench/.venv-d3rlpy
    .venv/bin/python bench/compare_d3rlpy.py --threads 1 --rounds 4 --steps 20 [--precision highest]
The last line printed is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(ROOT))
D3RLPY_PY = Path(os.environ.get("D3RLPY_VENV", HERE / ".venv-d3rlpy")) / "bin" / "python"


def available() -> bool:
    return D3RLPY_PY.exists()


def _run(cmd: list[str], threads: int) -> dict:
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), PYTHONWARNINGS="ignore")
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT)
    if proc.returncode:
        sys.stderr.write(proc.stderr[-4000:])
        raise RuntimeError(f"failed: {' '.join(cmd)}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def matmul_rate(threads: int) -> dict:
    import torch

    from benchlib import GemmTimer, big_mm_gflops, linear_gemms

    torch.set_num_threads(threads)
    # the d3rlpy-config step's main GEMM: 256x256 hidden layer of the conservative pass (2 x 1280 rows
    # in d3rlpy, 2 x 3840 batched here), forward and backward layouts
    t = GemmTimer(linear_gemms("h", [256, 256], 3840, 2, grad_w=True, grad_in=True))
    return {"step_shape_gflops": t.measure()["gflops"], "mm1024_gflops": big_mm_gflops()}


def compare(threads: int, rounds: int, steps: int, warmup: int = 5, precision: str = "auto",
            clock: str = "wall") -> dict:
    """`precision`: ours at this matmul precision (`auto`: what a run gets on this CPU; d3rlpy runs
    torch's default, fp32)."""
    import benchlib
    from combou_core.precision import resolve

    benchlib.use_clock(clock)  # the matmul rate measured between rounds too
    ours_precision = resolve(precision, "train_combo")
    ours_cmd = [sys.executable, str(HERE / "combo_step.py"), "--worker", "--threads", str(threads),
                "--configs", "d3rlpy", "--steps", str(steps), "--rounds", "1", "--warmup", str(warmup), "--no-flops",
                "--precisions", ours_precision, "--clock", clock]
    theirs_cmd = [str(D3RLPY_PY), str(HERE / "d3rlpy_step.py"), "--threads", str(threads), "--steps", str(steps),
                  "--rounds", "1", "--warmup", str(warmup), "--clock", clock]
    ours, theirs, ratios, rates = [], [], [], []
    for _ in range(rounds):
        rates.append(matmul_rate(threads))
        a = _run(ours_cmd, threads)["configs"]["d3rlpy"]["ms_per_step"]
        b = _run(theirs_cmd, threads)["ms_per_step"]
        ours.append(a)
        theirs.append(b)
        ratios.append(b / a)
    rates.append(matmul_rate(threads))
    from benchlib import load_note, median

    return {"threads": threads, "rounds": rounds, "steps_per_round": steps, "ours_precision": ours_precision,
            "clock": clock,
            "ours_ms": median(ours), "d3rlpy_ms": median(theirs), "ratio_vs_d3rlpy": median(ratios),
            "ours_rounds_ms": [round(x, 1) for x in ours], "d3rlpy_rounds_ms": [round(x, 1) for x in theirs],
            "ratio_rounds": [round(x, 3) for x in ratios],
            "matmul_gflops": median([r["step_shape_gflops"] for r in rates]),
            "mm1024_gflops": median([r["mm1024_gflops"] for r in rates]), "load_end": load_note(),
            "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "default")}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    p.add_argument("--rounds", type=int, default=4)
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--precision", default="auto", choices=("highest", "bf16", "auto"),
                   help="our matmul precision (combou_core/precision.py; d3rlpy runs fp32)")
    p.add_argument("--clock", choices=("wall", "cpu"), default="wall",
                   help="cpu: each process's CPU time (1 thread on a shared machine; on more threads it is "
                        "work, not speed)")
    args = p.parse_args()
    if not available():
        print(json.dumps({"ratio_vs_d3rlpy": None, "error": f"{D3RLPY_PY} missing: run bash bench/setup_d3rlpy.sh"}))
        return
    res = {}
    for t in args.threads:
        r = compare(t, args.rounds, args.steps, precision=args.precision, clock=args.clock)
        res[str(t)] = r
        print(f"{t} thread(s): ours ({r['ours_precision']}) {r['ours_ms']:.1f} ms/step, d3rlpy 1.1.1 {r['d3rlpy_ms']:.1f} ms/step -> "
              f"{r['ratio_vs_d3rlpy']:.2f}x (rounds {r['ratio_rounds']}); matmul {r['matmul_gflops']:.1f} GFLOP/s "
              f"(1024^2 mm {r['mm1024_gflops']:.1f}); {r['load_end']}")
    first = res[str(args.threads[0])]
    print(json.dumps({"threads": args.threads[0], "ratio_vs_d3rlpy": first["ratio_vs_d3rlpy"],
                      "ms_per_step": first["ours_ms"], "d3rlpy_ms_per_step": first["d3rlpy_ms"],
                      "matmul_gflops": first["matmul_gflops"], "by_threads": res}))


if __name__ == "__main__":
    main()
