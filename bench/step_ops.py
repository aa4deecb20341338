"""The aten calls of one COMBO gradient step, counted and attributed to the combou_core function that
made them: the step's fixed cost (calls that do not grow with the batch) in numbers that do not
depend on the machine's load, for the solo step and for K seed runs as one batch.

    .venv/bin/python bench/step_ops.py [--config cpu] [--runs 1 3] [--precision bf16] [--top 12]

Counts calls as the dispatcher sees them from Python (TorchDispatchMode: forward, backward and the
optimizers' fused kernels; a view or an in-place op is one call, the calls inside a kernel are not
counted). The last line printed is one JSON object {"solo": {...}, "K": {...}}: per step, "calls" and
"by_function" (the innermost combou_core function on the stack; "autograd/optim" where none is).
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
import traceback
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))


def count(step) -> dict:
    from torch.utils._python_dispatch import TorchDispatchMode

    where: collections.Counter = collections.Counter()

    class Count(TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            ours = [f for f in traceback.extract_stack() if "combou_core" in f.filename]
            where[f"{Path(ours[-1].filename).name}:{ours[-1].name}" if ours else "autograd/optim"] += 1
            return func(*args, **(kwargs or {}))

    with Count():
        step()
    return {"calls": sum(where.values()), "by_function": dict(where.most_common())}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="cpu", choices=("paper", "paper_v3", "d3rlpy", "cpu"))
    p.add_argument("--runs", type=int, nargs="*", default=[1, 3])
    p.add_argument("--precision", default="bf16", choices=("highest", "bf16"))
    p.add_argument("--top", type=int, default=12)
    args = p.parse_args()
    import torch

    torch.set_num_threads(1)
    from combo_step import build_trainer
    from combou_core.batched import BatchedCombo
    from combou_core.precision import matmul_precision

    steps = {"solo": build_trainer(args.config).train_step}
    for k in args.runs:
        steps[f"K={k}"] = BatchedCombo([lambda s=s: build_trainer(args.config, seed=s) for s in range(k)]).train_step
    out = {}
    with matmul_precision(args.precision):
        for name, step in steps.items():
            for _ in range(3):  # past the optimizers' lazy state and the first rollout-free steps
                step()
            out[name] = count(step)
            top = list(out[name]["by_function"].items())[: args.top]
            print(f"{args.config} {name}: {out[name]['calls']} aten calls a step; " + ", ".join(f"{k} {v}" for k, v in top))
    print(json.dumps(out))


if __name__ == "__main__":
    main()
