"""Peak RSS (resource.getrusage ru_maxrss) of a paper-profile COMBO setup, on synthetic Hopper-shaped data:
1M U + 10k L as TransitionBuffers, the 1.25M-row model buffer (filled, so its pages are really
resident), the paper-size actor and critics (256x256x256) with their optimizers, and 7-member 4x200
dynamics and reward ensembles; then one 50,000 x 5 rollout into the model buffer and 20 gradient steps.
Variant v3 (the widest routing: rollouts start from L and U). Runs in a fresh process; the last line
printed is one JSON object.

    .venv/bin/python bench/memory.py [--no-rollout]
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))


def rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--no-rollout", action="store_true")
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    from benchlib import ACT_DIM, OBS_DIM, load_note, synthetic_arrays
    from combou_core.buffers import TransitionBuffer
    from combou_core.combo import ComboData, ComboTrainer
    from combou_core.config import ComboConfig, EnsembleConfig
    from combou_core.dynamics import ProbabilisticEnsemble
    from combou_core.variants import VARIANTS

    stages = {"imports": rss_mib()}
    t0 = time.time()
    bufs = []
    for n, seed in ((10_000, 0), (1_000_000, 1)):
        a = synthetic_arrays(n, seed=seed)
        bufs.append(TransitionBuffer.from_arrays(a["obs"], a["act"], a["next_obs"], a["done"], a["rew"]))
        del a
    L, U = bufs
    stages["L+U buffers"] = rss_mib()
    ens = EnsembleConfig()
    dyn = ProbabilisticEnsemble(OBS_DIM + ACT_DIM, OBS_DIM, ens)
    rew = ProbabilisticEnsemble(OBS_DIM + ACT_DIM, 1, ens)
    dyn.eval(), rew.eval()
    stages["ensembles"] = rss_mib()
    data = ComboData(L, U, dyn, rew, lambda o: torch.zeros(o.shape[0], dtype=torch.bool),
                     (-1.0,) * ACT_DIM, (1.0,) * ACT_DIM)
    cfg = ComboConfig()
    tr = ComboTrainer(data, cfg, VARIANTS["v3"], None, seed=0)
    stages["trainer (SAC, optimizers, empty model buffer)"] = rss_mib()
    cap = tr.model_buffer.capacity
    chunk = 250_000
    for i in range(0, cap, chunk):  # fill the model buffer so every page is touched
        m = synthetic_arrays(min(chunk, cap - i), seed=10 + i)
        tr.model_buffer.add(m["obs"], m["act"], m["rew"], m["next_obs"], m["done"])
    del m
    stages["model buffer filled (1.25M)"] = rss_mib()
    if not args.no_rollout:
        tr.do_rollout()
        stages["after a 50,000 x 5 rollout"] = rss_mib()
        for _ in range(20):
            tr.train_step()
        stages["after 20 gradient steps"] = rss_mib()
    peak = rss_mib()
    print(f"peak RSS by stage (MiB), {load_note()}, {time.time() - t0:.0f} s:")
    for k, v in stages.items():
        print(f"  {k:48} {v:8.0f}")
    print(json.dumps({"peak_rss_mib": peak, "peak_rss_gib": peak / 1024, "model_buffer_rows": cap,
                      "stages_mib": stages, "variant": "v3", "target_gib": 4.0}))


if __name__ == "__main__":
    main()
