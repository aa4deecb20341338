"""Milliseconds per COMBO gradient step (ComboTrainer.train_step: critics with the conservative term,
actor, entropy, target update) on synthetic Hopper-shaped data, against this CPU's FLOP floor.

For every config and thread count (each thread count in its own subprocess), at each matmul precision
(`--precisions`; default fp32, and bf16 on a CPU with AMX: combou_core/precision.py), the precisions
alternating round by round in one process:
  * ms per step (median of rounds) and steps/s;
  * the step's FLOPs counted analytically from the layer sizes, and checked with
    torch.utils.flop_counter.FlopCounterMode over one real step;
  * the floor: the time torch.mm / torch.bmm take for exactly the GEMMs of the step (every shape,
    forward and backward layouts), measured in the same process between the timing rounds;
    matmul_gflops = flops / floor; floor_ratio = step time / floor (paired per round, median). Each
    precision's floor is timed under that precision.

Configs: paper (ComboConfig() defaults but push_down_states="variant", variant b1: push-down on the
128 model rows), paper_v3 (v3: 192 push-down rows, model + U), d3rlpy (d3rlpy 1.1.1's COMBO defaults:
256x256 nets, b1, 10 samples), cpu (the cpu and study profiles' step: 128x128, 4 samples, push-down at
the whole batch; not in the default set).

`--clock cpu` times with this process's CPU time instead of the wall clock: on a shared machine a
1-thread step's CPU time leaves out the time other processes held the core.

The last JSON line holds, beside the first precision's figures under the old keys, "cpu": {"model",
"amx"} and "by_precision": {precision: {"ms_per_step", "floor_ratio", "floor_ms", "matmul_gflops"}}
for the first config (paper) at the first thread count; with `--runs K [K ...]`, "by_runs": {K:
{"ms_per_step" (the batched step of K seed runs, combou_core/batched.py), "ms_per_run_step" (/ K),
"per_run_over_solo[_fp32]" (paired per round with the solo step)}, "solo": {...}} for the cpu config at
the first precision (and "by_runs_by_precision" for every precision), timed alternating with the solo
step in the same worker.

    OMP_NUM_THREADS=1 .venv/bin/python bench/combo_step.py                  # all configs, 1 and 2 threads
    .venv/bin/python bench/combo_step.py --threads 1 --configs paper --rounds 5 [--clock cpu] [--precisions highest bf16]
    .venv/bin/python bench/combo_step.py --threads 1 --configs cpu --precisions bf16 highest --runs 1 3 --clock cpu
    .venv/bin/python bench/combo_step.py --ab                              # before/after (legacy step) A/B
    (with bench/.venv-d3rlpy present, the d3rlpy config is also raced against d3rlpy 1.1.1, alternating)
    .venv/bin/python bench/combo_step.py --worker --threads 1 --configs d3rlpy --steps 20 --rounds 1 --no-flops
                                                                      # one JSON line (used by compare_d3rlpy.py)
The last line printed is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

CONFIGS = ("paper", "paper_v3", "d3rlpy", "cpu")
DEFAULT_CONFIGS = ("paper", "paper_v3", "d3rlpy")


def build_trainer(name: str, seed: int = 0, n_labeled: int = 10_000, n_unlabeled: int = 100_000,
                  model_rows: int = 250_000):
    import torch

    from benchlib import ACT_DIM, OBS_DIM, synthetic_arrays
    from combou_core.buffers import TransitionBuffer
    from combou_core.combo import ComboData, ComboTrainer
    from combou_core.config import ComboConfig, EnsembleConfig
    from combou_core.dynamics import ProbabilisticEnsemble
    from combou_core.variants import VARIANTS

    # Push-down at the variant's rows (b1: the 128 model rows), as every figure in RESULTS.md was
    # measured and as d3rlpy does; the default "batch" reading pushes down at all 256 rows
    # (bench/study_steps.py times both).
    cfg = ComboConfig(push_down_states="variant")
    variant = VARIANTS["b1"]
    if name == "paper_v3":
        variant = VARIANTS["v3"]
    elif name == "d3rlpy":
        cfg = cfg.replace(sac=cfg.sac.replace(actor_hidden=(256, 256), critic_hidden=(256, 256)))
    elif name == "cpu":  # the cpu and study profiles' step: 128x128 nets, 4 actions per kind, batch-wide push-down
        cfg = ComboConfig(num_repeat=4)
        cfg = cfg.replace(sac=cfg.sac.replace(actor_hidden=(128, 128), critic_hidden=(128, 128)))
    elif name != "paper":
        raise SystemExit(f"unknown config {name}")
    la, ua, ma = (synthetic_arrays(n, seed=i) for i, n in enumerate((n_labeled, n_unlabeled, model_rows)))
    L = TransitionBuffer.from_arrays(la["obs"], la["act"], la["next_obs"], la["done"], la["rew"])
    U = TransitionBuffer.from_arrays(ua["obs"], ua["act"], ua["next_obs"], ua["done"], ua["rew"])
    tiny = EnsembleConfig(ensemble_size=1, elites=1, hidden=(8,), weight_decay=(0.0, 0.0))
    dyn = ProbabilisticEnsemble(OBS_DIM + ACT_DIM, OBS_DIM, tiny)
    rew = ProbabilisticEnsemble(OBS_DIM + ACT_DIM, 1, tiny)
    data = ComboData(L, U, dyn, rew, lambda o: torch.zeros(o.shape[0], dtype=torch.bool),
                     (-1.0,) * ACT_DIM, (1.0,) * ACT_DIM)
    tr = ComboTrainer(data, cfg, variant, None, seed=seed)
    tr.model_buffer.add(ma["obs"], ma["act"], ma["rew"], ma["next_obs"], ma["done"])
    return tr


def step_gemms(tr) -> list[tuple]:
    """Every matmul of one train_step, from the layer sizes (see benchlib.linear_gemms)."""
    from benchlib import linear_gemms

    cfg = tr.cfg
    s = cfg.sac
    obs, act = tr.agent.obs_dim, tr.agent.act_dim
    B, R, E = s.batch_size, cfg.num_repeat, s.num_critics
    n = sum(tr.counts[src] for src in tr.push_down)
    ad = [obs, *s.actor_hidden, 2 * act]
    cd = [obs + act, *s.critic_hidden, 1]
    g = []
    # The actor's trunk runs once over the batch's s' (no grad: the TD target and the conservative
    # term's π(s') draws) and once over its s (with grad: the conservative term's π(s) draws, the loss).
    g += linear_gemms("actor.next", ad, B, 1)
    g += linear_gemms("target_critic", cd, B, E)                     # Q_targ(s', a'), no grad
    g += linear_gemms("critic.td", cd, B, E, grad_w=True, grad_in=True)       # Q(s, a) of the batch
    g += linear_gemms("critic.cons", cd, 3 * n * R, E, grad_w=True, grad_in=True)  # 3R samples per state
    g += linear_gemms("actor.obs", ad, B, 1, grad_w=True, grad_in=True)
    g += linear_gemms("critic.actor_loss", cd, B, E, grad_in=True, grad_in_first=True)  # dQ/da only
    return g


def count_flops_once(tr, step_fn) -> int:
    """FlopCounterMode over one real step. It knows mm/addmm/bmm/baddbmm; the in-place accumulating
    baddbmm_ (the critics' chunked weight and bias gradients) is added here with the same 2·M·K·N rule."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    aten = torch.ops.aten

    def baddbmm_flop(self_shape, a_shape, b_shape, *args, out_shape=None, **kwargs) -> int:
        return 2 * a_shape[0] * a_shape[1] * a_shape[2] * b_shape[2]

    with FlopCounterMode(display=False, custom_mapping={aten.baddbmm_: baddbmm_flop}) as fc:
        step_fn()
    return int(fc.get_total_flops())


def head_dx_flops(tr) -> int:
    """The Q head's input gradients, which the analytic total counts as 2·M·N·1 GEMMs: the CPU critic
    path never forms them (the head weights are folded into the last hidden layer's gradients)."""
    from benchlib import gemm_flops

    return sum(gemm_flops(g) for g in step_gemms(tr) if g[0].startswith("critic") and g[6] == "nt" and g[4] == 1)


def worker(args) -> dict:
    """Each config's step at each precision, alternating the precisions round by round in this
    process (one trainer; the step's cost does not depend on the values), each round between two
    measurements of that precision's floor."""
    import torch

    torch.set_num_threads(args.threads)
    import benchlib
    from benchlib import GemmTimer, big_mm_gflops, busy_others, gemm_flops, load_note, median
    from combou_core.precision import matmul_precision

    benchlib.use_clock(args.clock)
    out = {"threads": args.threads, "torch": torch.__version__, "load_start": load_note(), "clock": args.clock,
           "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "default"),
           "busy_procs_start": busy_others(), "configs": {}}
    for name in args.configs:
        tr = build_trainer(name)
        if args.impl == "legacy":
            import legacy_step

            legacy_step.legacy_optimizers(tr)
            step = lambda: legacy_step.train_step(tr)  # noqa: E731
        else:
            step = tr.train_step
        gemms = step_gemms(tr)
        analytic = sum(gemm_flops(g) for g in gemms)
        # The floor's rate: the step's main GEMMs (hidden x hidden layers, ~97% of its FLOPs), forward
        # and both backward layouts, timed with torch.mm / torch.bmm; the narrow layers do not lower it.
        main = [g for g in gemms if min(g[3:6]) >= 64]
        counted = None if args.no_flops else count_flops_once(tr, step)
        timers, times, rates, last = {}, {}, {}, {}
        for p in args.precisions:
            with matmul_precision(p):
                for _ in range(args.warmup):
                    step()
                timers[p] = None if args.no_flops else GemmTimer(main)  # calibrated at this precision
            times[p], rates[p] = [], []

        def floor(p):
            if timers[p]:
                with matmul_precision(p):
                    last[p] = timers[p].measure()
                rates[p].append(last[p]["gflops"])

        for _ in range(args.rounds):
            for p in args.precisions:
                floor(p)
                with matmul_precision(p):
                    t0 = benchlib.clock()
                    for _ in range(args.steps):
                        step()
                    times[p].append((benchlib.clock() - t0) / args.steps)
        for p in args.precisions:  # one more floor after the last round so each round sits between two
            floor(p)
        by_precision = {}
        for p in args.precisions:
            rec = {"ms_per_step": 1e3 * median(times[p]), "ms_per_step_min": 1e3 * min(times[p]),
                   "ms_rounds": [round(1e3 * t, 2) for t in times[p]], "steps_per_s": 1.0 / median(times[p])}
            if timers[p]:
                floors = [analytic / (r * 1e9) for r in rates[p]]  # the step's FLOPs / the main-shape rate
                per_round = [t / (0.5 * (floors[i] + floors[i + 1])) for i, t in enumerate(times[p])]
                with matmul_precision(p):
                    big = big_mm_gflops()
                rec.update({
                    "floor_ms": 1e3 * median(floors), "matmul_gflops": median(rates[p]),
                    "floor_ratio": median(per_round), "floor_ratio_rounds": [round(x, 3) for x in per_round],
                    "per_shape_gflops": {k: round(v, 1) for k, v in last[p]["per_shape_gflops"].items()},
                    "big_mm_gflops_1024": big})
            by_precision[p] = rec
        first = args.precisions[0]
        rec = {
            **by_precision[first],  # today's keys: the first precision's figures (highest by default)
            "precision": first,
            "flops_analytic": analytic, "flops_counted": counted,
            # counted = analytic - the head's dx (never formed: folded into the layer below).
            "flops_check": None if counted is None else {
                "head_dx_folded": head_dx_flops(tr),
                "equal": counted == analytic - head_dx_flops(tr),
                "main_gemm_share": sum(gemm_flops(g) for g in main) / analytic},
            "push_down_rows": sum(tr.counts[s] for s in tr.push_down),
            "by_precision": by_precision,
        }
        out["configs"][name] = rec
    if args.runs and "cpu" in args.configs:
        out["by_runs"] = by_runs(args)
    out["load_end"] = load_note()
    out["busy_procs_end"] = busy_others()
    return out


def by_runs(args) -> dict:
    """The `cpu` config's step with K seed runs as one batch (combou_core/batched.py), for each K of
    `--runs`, at each precision, with the solo step (ComboTrainer.train_step) in the same rounds: the
    Ks, the solo step and the precisions alternate round by round in this process, and each round's
    batched figure is divided by the same round's solo figures (paired ratios, so a load that changes
    between rounds moves both). {precision: {K: {"ms_per_step" (the batched step of K runs),
    "ms_per_run_step" (that / K), "per_run_over_solo" (ms_per_run_step / the solo step at this
    precision), "per_run_over_solo_fp32" (/ the solo step in fp32, where fp32 is timed), ...}}}."""
    from benchlib import median
    import benchlib
    from combou_core.batched import BatchedCombo
    from combou_core.precision import matmul_precision

    solo = build_trainer("cpu")
    steps = {"solo": solo.train_step}
    for k in args.runs:
        steps[k] = BatchedCombo([lambda s=s: build_trainer("cpu", seed=s) for s in range(k)]).train_step
    times = {p: {k: [] for k in steps} for p in args.precisions}
    for p in args.precisions:
        with matmul_precision(p):
            for f in steps.values():
                for _ in range(args.warmup):
                    f()
    for _ in range(args.rounds):
        for p in args.precisions:
            with matmul_precision(p):
                for k, f in steps.items():
                    t0 = benchlib.clock()
                    for _ in range(args.steps):
                        f()
                    times[p][k].append((benchlib.clock() - t0) / args.steps)
    out = {}
    for p, by_k in times.items():
        out[p] = {"solo": {"ms_per_step": 1e3 * median(by_k["solo"]),
                           "ms_rounds": [round(1e3 * x, 2) for x in by_k["solo"]]}}
        for k in args.runs:
            t = by_k[k]
            rec = {"ms_per_step": 1e3 * median(t), "ms_per_run_step": 1e3 * median(t) / k,
                   "ms_rounds": [round(1e3 * x, 2) for x in t],
                   "per_run_over_solo": median([x / k / y for x, y in zip(t, by_k["solo"])])}
            if "highest" in times:
                rec["per_run_over_solo_fp32"] = median([x / k / y for x, y in zip(t, times["highest"]["solo"])])
            out[p][str(k)] = rec
    return out


def ab(args) -> dict:
    """Legacy (pre-optimisation) step vs the current one, same process, alternating blocks of steps."""
    import torch

    torch.set_num_threads(args.threads)
    import legacy_step
    from benchlib import load_note, median

    res = {"threads": args.threads, "load": load_note(), "configs": {}}
    for name in args.configs:
        old, new = build_trainer(name), build_trainer(name)
        legacy_step.legacy_optimizers(old)
        fns = {"legacy": lambda: legacy_step.train_step(old), "current": new.train_step}
        for f in fns.values():
            for _ in range(args.warmup):
                f()
        t = {k: [] for k in fns}
        for _ in range(args.rounds):
            for k, f in fns.items():
                t0 = time.perf_counter()
                for _ in range(args.steps):
                    f()
                t[k].append((time.perf_counter() - t0) / args.steps)
        ratios = [a / b for a, b in zip(t["legacy"], t["current"])]
        res["configs"][name] = {"legacy_ms": 1e3 * median(t["legacy"]), "current_ms": 1e3 * median(t["current"]),
                                "speedup": median(ratios), "speedup_rounds": [round(r, 3) for r in ratios]}
    return res


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    p.add_argument("--configs", nargs="+", default=list(DEFAULT_CONFIGS), choices=CONFIGS)
    p.add_argument("--precisions", nargs="+", default=None, choices=("highest", "bf16"),
                   help="matmul precisions, alternated in each worker (default: highest, and bf16 on a CPU with AMX)")
    p.add_argument("--steps", type=int, default=10, help="steps per timing round")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--warmup", type=int, default=5)
    p.add_argument("--impl", choices=("current", "legacy"), default="current")
    p.add_argument("--clock", choices=("wall", "cpu"), default="wall",
                   help="cpu: this process's CPU time (1 thread on a shared machine: preemption not counted)")
    p.add_argument("--no-flops", action="store_true", help="skip the FLOP count and the floor (timing only)")
    p.add_argument("--ab", action="store_true", help="alternate the legacy and current step in one process")
    p.add_argument("--d3rlpy-rounds", type=int, default=4,
                   help="alternating rounds against d3rlpy 1.1.1 (needs bench/.venv-d3rlpy; 0 skips)")
    p.add_argument("--runs", type=int, nargs="+", default=None, metavar="K",
                   help="also time the cpu config's step with K seed runs as one batch, for each K")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args()
    from benchlib import cpu_info

    cpu = cpu_info()
    args.precisions = args.precisions or (["highest", "bf16"] if cpu["bf16_kernels"] else ["highest"])

    if args.worker or args.ab:
        args.threads = args.threads[0]
        print(json.dumps(ab(args) if args.ab else worker(args)))
        return

    results = {}
    for t in args.threads:
        cmd = [sys.executable, __file__, "--worker", "--threads", str(t), "--configs", *args.configs,
               "--steps", str(args.steps), "--rounds", str(args.rounds), "--warmup", str(args.warmup),
               "--impl", args.impl, "--clock", args.clock, "--precisions", *args.precisions] + (["--no-flops"] if args.no_flops else []) \
            + (["--runs", *map(str, args.runs)] if args.runs else [])
        env = dict(os.environ, OMP_NUM_THREADS=str(t))
        proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
        if proc.returncode:
            sys.stderr.write(proc.stderr)
            raise SystemExit(f"worker for {t} thread(s) failed")
        results[t] = json.loads(proc.stdout.strip().splitlines()[-1])

    print(f"COMBO train_step, impl={args.impl}, torch {results[args.threads[0]]['torch']}, CPU {cpu['model']} "
          f"(AMX: {cpu['amx']}), OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', 'default')}; "
          f"{args.rounds} rounds x {args.steps} steps per precision; machine: "
          + "; ".join(f"{t} thr: {r['load_start']}, busy procs {r['busy_procs_start']}" for t, r in results.items()))
    hdr = (f"{'config':9} {'thr':>3} {'precision':>9} {'ms/step':>8} {'steps/s':>8} {'GFLOP':>7} {'counted':>7} "
           f"{'mm GF/s':>8} {'floor ms':>8} {'ratio':>6}")
    print(hdr)
    print("-" * len(hdr))
    for t, r in results.items():
        for name, c in r["configs"].items():
            cnt = f"{c['flops_counted'] / 1e9:7.3f}" if c["flops_counted"] else "      -"
            for prec, b in c["by_precision"].items():
                print(f"{name:9} {t:>3} {prec:>9} {b['ms_per_step']:8.1f} {b['steps_per_s']:8.2f} "
                      f"{c['flops_analytic'] / 1e9:7.3f} {cnt} {b.get('matmul_gflops', float('nan')):8.1f} "
                      f"{b.get('floor_ms', float('nan')):8.1f} {b.get('floor_ratio', float('nan')):6.3f}")
            if {"highest", "bf16"} <= set(c["by_precision"]):
                bp = c["by_precision"]
                print(f"{'':9} {'':>3} {'bf16/fp32':>9} {bp['bf16']['ms_per_step'] / bp['highest']['ms_per_step']:8.3f}")
    d3 = {}
    if args.d3rlpy_rounds and "d3rlpy" in args.configs:
        import compare_d3rlpy

        if compare_d3rlpy.available():
            for t in args.threads:
                # ours at the last precision benchmarked (bf16 on an AMX CPU); d3rlpy at torch's fp32
                d3[str(t)] = r = compare_d3rlpy.compare(t, args.d3rlpy_rounds, args.steps, precision=args.precisions[-1],
                                                        clock=args.clock)
                print(f"vs d3rlpy 1.1.1 at its settings, {t} thread(s), alternating A/B x {args.d3rlpy_rounds}: "
                      f"ours ({r['ours_precision']}) {r['ours_ms']:.1f} ms, d3rlpy {r['d3rlpy_ms']:.1f} ms -> {r['ratio_vs_d3rlpy']:.2f}x "
                      f"(rounds {r['ratio_rounds']}); matmul {r['matmul_gflops']:.1f} GFLOP/s")
        else:
            print("d3rlpy comparison skipped: bench/.venv-d3rlpy missing (bash bench/setup_d3rlpy.sh)")
    first = results[args.threads[0]]
    top_name = "paper" if "paper" in first["configs"] else next(iter(first["configs"]))
    top = first["configs"][top_name]
    first_d3 = d3.get(str(args.threads[0]))
    summary = {
        "config": top_name, "threads": args.threads[0], "ms_per_step": top["ms_per_step"],
        "floor_ratio": top.get("floor_ratio"), "matmul_gflops": top.get("matmul_gflops"),
        "flops": top["flops_analytic"], "flops_counted": top["flops_counted"],
        "ratio_vs_d3rlpy": first_d3["ratio_vs_d3rlpy"] if first_d3 else None,
        "by_threads": {str(t): r for t, r in results.items()},
        "vs_d3rlpy": d3 or None,
        "cpu": {"model": cpu["model"], "amx": cpu["amx"]},
        "by_precision": {p: {"ms_per_step": b["ms_per_step"], "floor_ratio": b.get("floor_ratio"),
                             "floor_ms": b.get("floor_ms"), "matmul_gflops": b.get("matmul_gflops")}
                         for p, b in top["by_precision"].items()},
    }
    if "by_runs" in first:
        summary["by_runs"] = first["by_runs"][args.precisions[0]]
        summary["by_runs_by_precision"] = first["by_runs"]
        for prec, by_k in first["by_runs"].items():
            print(f"cpu config, {args.threads[0]} thr, {prec}, solo step {by_k['solo']['ms_per_step']:.1f} ms; "
                  "K runs as one batch: " + "; ".join(
                      f"K={k} {r['ms_per_step']:.1f} ms/step, {r['ms_per_run_step']:.2f} ms/run-step "
                      f"({r['per_run_over_solo']:.3f}x the solo step"
                      + (f", {r['per_run_over_solo_fp32']:.3f}x the fp32 solo step" if "per_run_over_solo_fp32" in r else "")
                      + ")" for k, r in by_k.items() if k != "solo"))
    if {"highest", "bf16"} <= set(summary["by_precision"]):
        summary["bf16_over_highest"] = (top["by_precision"]["bf16"]["ms_per_step"]
                                        / top["by_precision"]["highest"]["ms_per_step"])
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
