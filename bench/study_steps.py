"""Milliseconds per COMBO step for the study profile's candidates (net width × actions per kind ×
push-down reading × variant), on synthetic Hopper-shaped data, in one process at one thread. This is
the table the study profile's budget was sized from (results/README.md).

    OMP_WAIT_POLICY=PASSIVE OMP_NUM_THREADS=1 .venv/bin/python bench/study_steps.py [--steps 30]

Prints one line per candidate and a last JSON line (with the CPU model).
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--warmup", type=int, default=5)
    args = p.parse_args()
    import torch

    from combo_step import build_trainer
    from combou_core import precision
    from combou_core.combo import ComboTrainer
    from combou_core.variants import VARIANTS

    torch.set_num_threads(1)
    base = build_trainer("paper")  # synthetic L, U and a full model buffer
    rows = []
    for hidden, R, reading, var in itertools.product([(128, 128), (256, 256), (256, 256, 256)], [4, 10],
                                                     ["variant", "batch"], ["b1", "v3"]):
        cfg = base.cfg.replace(num_repeat=R, push_down_states=reading,
                               sac=base.cfg.sac.replace(actor_hidden=hidden, critic_hidden=hidden))
        tr = ComboTrainer(base.data, cfg, VARIANTS[var], None, seed=0)
        tr.model_buffer = base.model_buffer
        for _ in range(args.warmup):
            tr.train_step()
        t0 = time.perf_counter()
        for _ in range(args.steps):
            tr.train_step()
        ms = (time.perf_counter() - t0) / args.steps * 1000
        rows.append({"hidden": list(hidden), "num_repeat": R, "push_down_states": reading, "variant": var,
                     "ms_per_step": round(ms, 2), "steps_per_30_min": int(1800 / ms * 1000)})
        print(f"{'x'.join(map(str, hidden)):>12} R={R:<3} {reading:<8} {var}: {ms:6.1f} ms/step", flush=True)
    print(json.dumps({"cpu": precision.cpu_model(), "threads": 1, "torch": torch.__version__, "rows": rows}))


if __name__ == "__main__":
    main()
