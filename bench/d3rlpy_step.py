"""Milliseconds per d3rlpy 1.1.1 COMBO update on synthetic Hopper-shaped data (obs 11, act 3).

Runs in bench/.venv-d3rlpy (bash bench/setup_d3rlpy.sh), never in the project's venv:

    bench/.venv-d3rlpy/bin/python bench/d3rlpy_step.py --threads 1 --steps 20 --rounds 3

What is timed: `COMBO(dynamics=ProbabilisticEnsembleDynamics()).update(batch)` with d3rlpy's defaults
(256x256 actor and twin critics, batch 256, real_ratio 0.5 so the conservative term runs on the 128
"generated" rows, 10 action samples, temperature update on), i.e. one critic update (TD + conservative
term), one actor update, one temperature update and the target syncs. The minibatches
(TransitionMiniBatch: 128 "real" rows then 128 "generated" rows, as d3rlpy's iterator builds them) are
built before the clock starts and cycled, so d3rlpy's Python-side batch assembly is NOT counted
(generous to d3rlpy); its numpy->torch conversion inside update() is counted. The last line is JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))


def make_batches(n_batches: int, batch_size: int, seed: int = 0):
    import numpy as np
    from d3rlpy.dataset import Transition, TransitionMiniBatch

    from benchlib import ACT_DIM, OBS_DIM, synthetic_arrays

    data = synthetic_arrays(n_batches * batch_size, seed=seed)
    batches = []
    for b in range(n_batches):
        ts = []
        for i in range(b * batch_size, (b + 1) * batch_size):
            ts.append(Transition([OBS_DIM], ACT_DIM, data["obs"][i], data["act"][i], float(data["rew"][i]),
                                 data["next_obs"][i], float(data["done"][i])))
        batches.append(TransitionMiniBatch(ts))
    assert np.asarray(batches[0].observations).shape == (batch_size, OBS_DIM)
    return batches


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--steps", type=int, default=20, help="updates per timing round")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--warmup", type=int, default=5)
    p.add_argument("--clock", choices=("wall", "cpu"), default="wall", help="cpu: this process's CPU time")
    args = p.parse_args()
    clock = time.process_time if args.clock == "cpu" else time.perf_counter

    import torch

    torch.set_num_threads(args.threads)
    warnings.filterwarnings("ignore")
    import d3rlpy

    from benchlib import ACT_DIM, OBS_DIM, load_note, median

    torch.manual_seed(0)
    algo = d3rlpy.algos.COMBO(dynamics=d3rlpy.dynamics.ProbabilisticEnsembleDynamics())
    algo.create_impl((OBS_DIM,), ACT_DIM)
    batches = make_batches(8, algo.batch_size)
    k = 0

    def step():
        nonlocal k
        algo.update(batches[k % len(batches)])
        k += 1

    for _ in range(args.warmup):
        step()
    times = []
    for _ in range(args.rounds):
        t0 = clock()
        for _ in range(args.steps):
            step()
        times.append((clock() - t0) / args.steps)
    out = {"impl": "d3rlpy", "d3rlpy": d3rlpy.__version__, "torch": torch.__version__, "threads": args.threads, "clock": args.clock,
           "ms_per_step": 1e3 * median(times), "ms_rounds": [round(1e3 * t, 2) for t in times],
           "steps_per_s": 1.0 / median(times), "load": load_note(),
           "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "default")}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
