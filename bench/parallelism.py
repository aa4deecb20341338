"""Workers × threads on this CPU: what backs `flows/parallelism.py`'s rule (1 thread per worker).

For the cpu/study profiles' COMBO step ("cpu": 128x128 nets, 4 actions per kind) and the paper's,
at each matmul precision, in one process alternating 1 and 2 intra-op threads round by round:
  * wall ms per step (a single run's speed; meaningful only with the other cores idle);
  * CPU ms per step (all threads' CPU time): what a step costs the machine. When every core has work
    (a grid with at least as many runs as cores), throughput is cores / CPU time per step, so
    `cores` workers × 1 thread beat 1 worker × `cores` threads whenever the threaded step costs more
    CPU than the single-threaded one: threads_cpu_over_1 > 1.

    OMP_WAIT_POLICY=PASSIVE .venv/bin/python bench/parallelism.py [--configs cpu paper] [--rounds 5]
The last line printed is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--configs", nargs="+", default=["cpu", "paper"])
    p.add_argument("--threads", type=int, default=2, help="the threaded arm (against 1)")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--warmup", type=int, default=3)
    args = p.parse_args()
    import torch

    from benchlib import busy_others, cpu_info, load_note, median
    from combo_step import build_trainer
    from combou_core.precision import matmul_precision
    from flows.parallelism import choose_parallelism, usable_cores

    cpu = cpu_info()
    precisions = ["highest", "bf16"] if cpu["bf16_kernels"] else ["highest"]
    out = {"cpu": cpu, "cores": usable_cores(), "torch": torch.__version__, "load_start": load_note(),
           "busy_procs_start": busy_others(), "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "default"),
           "configs": {}}
    for name in args.configs:
        tr = build_trainer(name)
        rec = {}
        for prec in precisions:
            arms = {1: {"wall": [], "cpu": []}, args.threads: {"wall": [], "cpu": []}}
            with matmul_precision(prec):
                for t in arms:
                    torch.set_num_threads(t)
                    for _ in range(args.warmup):
                        tr.train_step()
                for _ in range(args.rounds):
                    for t, acc in arms.items():
                        torch.set_num_threads(t)
                        w0, c0 = time.perf_counter(), time.process_time()
                        for _ in range(args.steps):
                            tr.train_step()
                        acc["wall"].append(1e3 * (time.perf_counter() - w0) / args.steps)
                        acc["cpu"].append(1e3 * (time.process_time() - c0) / args.steps)
            one, many = arms[1], arms[args.threads]
            rec[prec] = {
                "wall_ms": {str(t): round(median(a["wall"]), 2) for t, a in arms.items()},
                "cpu_ms": {str(t): round(median(a["cpu"]), 2) for t, a in arms.items()},
                "threads_cpu_over_1": median(many["cpu"]) / median(one["cpu"]),
                "threads_wall_speedup": median(one["wall"]) / median(many["wall"]),
            }
            r = rec[prec]
            print(f"{name:6} {prec:8} 1 thread: {r['wall_ms']['1']:7.1f} ms wall, {r['cpu_ms']['1']:7.1f} ms CPU | "
                  f"{args.threads} threads: {r['wall_ms'][str(args.threads)]:7.1f} ms wall, "
                  f"{r['cpu_ms'][str(args.threads)]:7.1f} ms CPU -> CPU per step x{r['threads_cpu_over_1']:.2f}, "
                  f"wall speedup x{r['threads_wall_speedup']:.2f}", flush=True)
        out["configs"][name] = rec
        torch.set_num_threads(1)
    out["load_end"] = load_note()
    out["busy_procs_end"] = busy_others()
    cores = usable_cores()
    out["rule"] = {f"{runs} run(s)": choose_parallelism(runs, "process", "cpu", cores) for runs in (1, 2, 5, 10)}
    print(f"CPU {cpu['model']} (AMX {cpu['amx']}), {cores} usable cores; {out['load_end']}; "
          f"rule (process runner): {out['rule']}")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
