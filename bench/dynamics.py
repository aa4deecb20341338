"""Dynamics-ensemble training and model rollouts at the paper's sizes, on synthetic Hopper-shaped data.

1. Seconds per epoch of the dynamics ensemble (7 members, 4x200 Swish, batch 256 per member) over
   1.01M transitions (1M "U" + 10k "L", balanced batches as in the paper profile). A full epoch is
   ~3,900 steps; this times `combou_core.dynamics.train_ensemble` for two epoch sizes (--steps and
   3x --steps steps, one epoch each) and extrapolates from the difference (the per-step time, free of
   the fixed split/normalizer/holdout cost, which is added once).
2. The same model written as a Python loop over 7 separate nn.Sequential members (same layers, loss,
   decay and one Adam over all parameters), same number of steps, alternating with the batched model.
3. A 50,000 x 5 model rollout (combou_core.rollout.rollout) with a paper-size actor (256x256x256) and
   paper-size dynamics and reward ensembles; branches never terminate (the worst case: 250k rows).
Every figure sits next to the float32 matmul rate (1024^2 mm and the ensemble's bmm shape) measured
in the same process. Each thread count runs in its own subprocess.

    .venv/bin/python bench/dynamics.py                 # 1 and 2 threads
    .venv/bin/python bench/dynamics.py --threads 1 --steps 100
The last line printed is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

N_U, N_L = 1_000_000, 10_000


class LoopEnsemble:
    """The baseline: E separate nn.Sequential members run one after another in Python."""

    def __init__(self, in_dim, out_dim, cfg):
        import torch
        from torch import nn

        from combou_core.nets import _silu_, make_adam

        class SiLU(nn.Module):  # the batched model's activation
            def forward(self, x):
                return _silu_(x)

        self.cfg, self.out_dim = cfg, out_dim
        self.members = []
        for _ in range(cfg.ensemble_size):
            dims = [in_dim, *cfg.hidden]
            mods = []
            for a, b in zip(dims[:-1], dims[1:]):
                mods += [nn.Linear(a, b), SiLU()]
            mods.append(nn.Linear(dims[-1], 2 * out_dim))
            self.members.append(nn.Sequential(*mods))
        self.max_logvar = nn.Parameter(torch.full((out_dim,), 0.5))
        self.min_logvar = nn.Parameter(torch.full((out_dim,), -10.0))
        # The same (fused) Adam as the batched model, with the same per-layer decay as L2 weight_decay.
        linears = [[mod for mod in m if isinstance(mod, nn.Linear)] for m in self.members]
        groups = [{"params": [lin[i].weight for lin in linears], "weight_decay": wd}
                  for i, wd in enumerate(cfg.weight_decay)]
        rest = [lin[i].bias for lin in linears for i in range(len(cfg.weight_decay))]
        groups.append({"params": rest + [self.max_logvar, self.min_logvar], "weight_decay": 0.0})
        self.opt = make_adam(groups, cfg.lr)
        self.in_mean = torch.zeros(in_dim)
        self.in_std = torch.ones(in_dim)

    def loss(self, x, y):
        """x, y: (E, B, ·) one bootstrap batch per member; same loss as ProbabilisticEnsemble.loss (the
        decay is in the optimizer)."""
        import torch.nn.functional as F

        total = 0.0
        for e, m in enumerate(self.members):
            out = m((x[e] - self.in_mean) / self.in_std)
            mean, logvar = out.split(self.out_dim, dim=-1)
            logvar = self.max_logvar - F.softplus(self.max_logvar - logvar)
            logvar = self.min_logvar + F.softplus(logvar - self.min_logvar)
            total = total + ((mean - y[e]).pow(2) * (-logvar).exp() + logvar).mean()
        return total + self.cfg.logvar_loss_coef * (self.max_logvar.sum() - self.min_logvar.sum())

    def step(self, x, y):
        loss = self.loss(x, y)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()


def worker(args) -> dict:
    import torch

    torch.set_num_threads(args.threads)
    from benchlib import ACT_DIM, OBS_DIM, GemmTimer, big_mm_gflops, linear_gemms, load_note, median, synthetic_arrays
    from combou_core.config import EnsembleConfig
    from combou_core.dynamics import ProbabilisticEnsemble, train_ensemble
    from combou_core.nets import TanhGaussianActor, make_adam
    from combou_core.rollout import rollout

    out = {"threads": args.threads, "load_start": load_note(), "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "default")}
    cfg = EnsembleConfig()
    E, B = cfg.ensemble_size, cfg.batch_size
    d = synthetic_arrays(N_U + N_L, seed=0)
    x = torch.from_numpy(d["obs"]), torch.from_numpy(d["act"])
    x = torch.cat(x, 1)
    y = torch.from_numpy(d["next_obs"] - d["obs"])
    source = torch.zeros(N_U + N_L, dtype=torch.bool)
    source[:N_L] = True
    # The ensemble's main GEMM (200x200 hidden layers over E x 256 rows), forward and backward layouts.
    gemm = GemmTimer(linear_gemms("dyn", [200, 200, 200], B, E, grad_w=True, grad_in=True))

    def rates():
        return {"mm1024_gflops": big_mm_gflops(), "ensemble_bmm_gflops": gemm.measure()["gflops"]}

    # 1. train_ensemble, two epoch sizes; the difference gives the per-step time.
    def run_epoch(steps: int) -> float:
        c = cfg.replace(epoch_size=steps * B, max_epochs=1)
        model = ProbabilisticEnsemble(OBS_DIM + ACT_DIM, OBS_DIM, c)
        t0 = time.perf_counter()
        for _ in train_ensemble(model, x, y, source=source, seed=0):
            pass
        return time.perf_counter() - t0

    run_epoch(5)  # warm-up
    r0 = rates()
    t_short, t_long = [], []
    for _ in range(args.rounds):
        t_short.append(run_epoch(args.steps))
        t_long.append(run_epoch(3 * args.steps))
    r1 = rates()
    per_step = (median(t_long) - median(t_short)) / (2 * args.steps)
    fixed = median(t_short) - args.steps * per_step
    n_train = (N_U - min(int(cfg.holdout_fraction * N_U), cfg.max_holdout)) + (
        N_L - min(int(cfg.holdout_fraction * N_L), cfg.max_holdout))
    steps_full = math.ceil(n_train / B)
    epoch_s = fixed + steps_full * per_step
    out["train"] = {"ms_per_step": 1e3 * per_step, "fixed_s": fixed, "steps_per_epoch": steps_full,
                    "epoch_s_extrapolated": epoch_s, "timed_steps": [args.steps, 3 * args.steps],
                    "t_short_s": t_short, "t_long_s": t_long, "rates_before": r0, "rates_after": r1}

    # 2. Batched ensemble step vs a Python loop over members: same data, alternating blocks.
    batched = ProbabilisticEnsemble(OBS_DIM + ACT_DIM, OBS_DIM, cfg)
    bopt = batched.optimizer()
    loop = LoopEnsemble(OBS_DIM + ACT_DIM, OBS_DIM, cfg)

    def batch():
        idx = torch.randint(x.shape[0], (E, B))
        return x[idx], y[idx]

    def batched_step():
        xb, yb = batch()
        loss = batched.loss(xb, yb)
        bopt.zero_grad(set_to_none=True)
        loss.backward()
        bopt.step()

    def loop_step():
        xb, yb = batch()
        loop.step(xb, yb)

    for f in (batched_step, loop_step):
        for _ in range(3):
            f()
    tb, tl = [], []
    for _ in range(args.rounds):
        for f, acc in ((batched_step, tb), (loop_step, tl)):
            t0 = time.perf_counter()
            for _ in range(args.steps):
                f()
            acc.append((time.perf_counter() - t0) / args.steps)
    ratio = median([a / b for a, b in zip(tl, tb)])
    out["batched_vs_loop"] = {"batched_ms_per_step": 1e3 * median(tb), "loop_ms_per_step": 1e3 * median(tl),
                              "loop_over_batched": ratio,
                              "batched_epoch_s": steps_full * median(tb), "loop_epoch_s": steps_full * median(tl),
                              "rates": rates()}

    # 3. Rollout 50,000 x 5.
    torch.manual_seed(0)
    actor = TanhGaussianActor(OBS_DIM, ACT_DIM, (256, 256, 256), (-1.0,) * ACT_DIM, (1.0,) * ACT_DIM)
    dyn = ProbabilisticEnsemble(OBS_DIM + ACT_DIM, OBS_DIM, cfg)
    rew = ProbabilisticEnsemble(OBS_DIM + ACT_DIM, 1, cfg)
    dyn.eval(), rew.eval()
    never = lambda o: torch.zeros(o.shape[0], dtype=torch.bool)  # noqa: E731
    start = x[torch.randint(x.shape[0], (args.rollout_starts,)), :OBS_DIM].contiguous()
    rollout(start[:1000], actor, dyn, rew, never, 2)  # warm-up
    rt, rt_legacy = [], []
    r2 = rates()
    import legacy_step

    dyn_old = ProbabilisticEnsemble(OBS_DIM + ACT_DIM, OBS_DIM, cfg)
    rew_old = ProbabilisticEnsemble(OBS_DIM + ACT_DIM, 1, cfg)
    dyn_old.load_state_dict(dyn.state_dict()), rew_old.load_state_dict(rew.state_dict())
    dyn_old.eval(), rew_old.eval()
    legacy_step.legacy_models(dyn_old, rew_old)  # every member on every row, as before
    for _ in range(max(1, args.rounds - 1)):
        t0 = time.perf_counter()
        res, stats = rollout(start, actor, dyn, rew, never, args.horizon)
        rt.append(time.perf_counter() - t0)
        if args.legacy_rollout:
            t0 = time.perf_counter()
            rollout(start, actor, dyn_old, rew_old, never, args.horizon)
            rt_legacy.append(time.perf_counter() - t0)
    out["rollout"] = {"start_states": args.rollout_starts, "horizon": args.horizon,
                      "transitions": int(stats["rollout/transitions"]), "seconds": median(rt), "runs_s": rt,
                      "legacy_seconds": median(rt_legacy) if rt_legacy else None, "legacy_runs_s": rt_legacy,
                      "rates": r2}
    out["load_end"] = load_note()
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    p.add_argument("--steps", type=int, default=100, help="short epoch (the long one is 3x); also the A/B block")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--rollout-starts", type=int, default=50_000)
    p.add_argument("--horizon", type=int, default=5)
    p.add_argument("--legacy-rollout", action="store_true",
                   help="also time the rollout with the pre-optimisation sampling (all members), alternating")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.worker:
        args.threads = args.threads[0]
        print(json.dumps(worker(args)))
        return
    results = {}
    for t in args.threads:
        cmd = [sys.executable, __file__, "--worker", "--threads", str(t), "--steps", str(args.steps),
               "--rounds", str(args.rounds), "--rollout-starts", str(args.rollout_starts),
               "--horizon", str(args.horizon)] + (["--legacy-rollout"] if args.legacy_rollout else [])
        proc = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ, OMP_NUM_THREADS=str(t)))
        if proc.returncode:
            sys.stderr.write(proc.stderr)
            raise SystemExit(f"worker for {t} thread(s) failed")
        results[str(t)] = json.loads(proc.stdout.strip().splitlines()[-1])
    for t, r in results.items():
        tr, ab, ro = r["train"], r["batched_vs_loop"], r["rollout"]
        print(f"--- {t} thread(s); machine {r['load_start']} -> {r['load_end']} (disturbed if load1 > threads)")
        print(f"dynamics epoch over 1.01M (extrapolated from {tr['timed_steps']} steps): {tr['epoch_s_extrapolated']:.1f} s "
              f"({tr['ms_per_step']:.1f} ms/step x {tr['steps_per_epoch']} + {tr['fixed_s']:.2f} s fixed); "
              f"mm1024 {tr['rates_before']['mm1024_gflops']:.1f}/{tr['rates_after']['mm1024_gflops']:.1f} GFLOP/s, "
              f"ensemble bmm {tr['rates_before']['ensemble_bmm_gflops']:.1f}/{tr['rates_after']['ensemble_bmm_gflops']:.1f}")
        print(f"batched {ab['batched_ms_per_step']:.1f} ms/step vs Python loop over members {ab['loop_ms_per_step']:.1f}: "
              f"{ab['loop_over_batched']:.2f}x (epoch {ab['batched_epoch_s']:.0f} s vs {ab['loop_epoch_s']:.0f} s); "
              f"mm1024 {ab['rates']['mm1024_gflops']:.1f} GFLOP/s")
        legacy = f" (before: every member on every row, alternating: {ro['legacy_seconds']:.2f} s)" if ro["legacy_seconds"] else ""
        print(f"rollout {ro['start_states']} x {ro['horizon']} ({ro['transitions']} transitions): {ro['seconds']:.2f} s{legacy}; "
              f"mm1024 {ro['rates']['mm1024_gflops']:.1f} GFLOP/s")
    first = results[str(args.threads[0])]
    print(json.dumps({
        "threads": args.threads[0],
        "dynamics_epoch_s": first["train"]["epoch_s_extrapolated"],
        "loop_over_batched": first["batched_vs_loop"]["loop_over_batched"],
        "rollout_s": first["rollout"]["seconds"],
        "matmul_gflops": first["train"]["rates_before"]["mm1024_gflops"],
        "by_threads": results,
    }))


if __name__ == "__main__":
    main()
