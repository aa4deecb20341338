"""Milliseconds per gradient step of the baselines against b1 and v2, at the study profile's sizes
(128×128 nets, 4 actions of each kind, batch 256, the default batch-wide push-down), on synthetic
Hopper-shaped data, in one process at one thread. Rounds alternate over the methods so a load change
on a busy machine hits them all alike; the ratios to b1 are the figures to read.

    OMP_WAIT_POLICY=PASSIVE OMP_NUM_THREADS=1 .venv/bin/python bench/baseline_steps.py [--steps 20 --rounds 5]

Prints one line per method (median over rounds) and a last JSON line (with the CPU model).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--rounds", type=int, default=5)
    args = p.parse_args()
    import torch

    from combo_step import build_trainer
    from combou_core import precision
    from combou_core.bc import BCTrainer
    from combou_core.combo import ComboTrainer
    from combou_core.config import BCConfig, CDSConfig
    from combou_core.variants import VARIANTS

    torch.set_num_threads(1)
    base = build_trainer("paper")  # synthetic L, U and a full model buffer
    cfg = base.cfg.replace(num_repeat=4, push_down_states="batch",
                           sac=base.cfg.sac.replace(actor_hidden=(128, 128), critic_hidden=(128, 128)))
    model_free = dataclasses.replace(base.data, dynamics=None, reward_model=None)
    methods = {}
    for name, data, cds in [("b1", base.data, None), ("v2", base.data, None), ("cql", model_free, None),
                            ("cql_uds", model_free, None), ("cds_uds", model_free, CDSConfig()),
                            ("cds_uds[top_fraction]", model_free, CDSConfig(rule="top_fraction")),
                            ("combo_cds", base.data, CDSConfig())]:
        tr = ComboTrainer(data, cfg, VARIANTS[name.split("[")[0]], None, seed=0, cds=cds)
        if tr.model_buffer is not None:
            tr.model_buffer = base.model_buffer
        methods[name] = tr.train_step
    bc = BCTrainer(base.data.labeled, BCConfig(actor_hidden=(128, 128)), base.data.action_low, base.data.action_high,
                   None)
    methods["bc"] = bc.train_step
    times: dict[str, list[float]] = {k: [] for k in methods}
    for step in methods.values():  # warm-up
        for _ in range(3):
            step()
    for _ in range(args.rounds):
        for name, step in methods.items():
            t0 = time.perf_counter()
            for _ in range(args.steps):
                step()
            times[name].append((time.perf_counter() - t0) / args.steps * 1000)
    med = {k: statistics.median(v) for k, v in times.items()}
    rows = []
    for name, ms in med.items():
        rows.append({"method": name, "ms_per_step": round(ms, 2), "ratio_to_b1": round(ms / med["b1"], 3)})
        print(f"{name:>22}: {ms:6.2f} ms/step  ({ms / med['b1']:.2f} x b1)", flush=True)
    print(json.dumps({"cpu": precision.cpu_model(), "threads": 1, "torch": torch.__version__, "steps": args.steps,
                      "rounds": args.rounds, "rows": rows}))


if __name__ == "__main__":
    main()
