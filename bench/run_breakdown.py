"""Where one run's wall time goes: a cpu-profile run (hopper, b1, seed 0) launched with `combou grid`'s
own code path (flows.flows.grid: Prefect flow, MLflow runs) in a fresh COMBOU_HOME, on 1 thread, in
one process (local runner, 1 worker), split into:

    data            generating the expert and random datasets, and the L/U split
    dynamics steps  the dynamics ensemble's gradient steps     | dynamics other: holdout checks, setup, saving
    reward steps    the reward ensemble's gradient steps       | reward other: the same for R
    COMBO steps     ComboTrainer.train_step                    | COMBO other: setup, checkpoints, saving
    rollouts        model rollouts into the model buffer
    evaluation      the per-epoch evaluations and the evaluate stage
    tracking        MLflow calls (runs, params, per-epoch metrics, artifacts)
    orchestration   the rest: imports, planning, the Prefect API server and flow, the store's locks,
                    manifests and file hashes

"gradient steps" are the three step rows; everything else is overhead of a run. Every row has its
wall time and this process's CPU time (the Prefect API server's own process is not in the CPU column).

    OMP_NUM_THREADS=1 .venv/bin/python bench/run_breakdown.py [--profile cpu] [--precision auto] [--set KEY=VALUE ...]
The last line printed is one JSON object.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import os
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

WALL, CPU = defaultdict(float), defaultdict(float)
_active: list[str] = []  # the innermost timed section owns the time (nested sections are subtracted)


@contextlib.contextmanager
def section(name: str):
    w0, c0 = time.perf_counter(), time.process_time()
    _active.append(name)
    try:
        yield
    finally:
        _active.pop()
        dw, dc = time.perf_counter() - w0, time.process_time() - c0
        WALL[name] += dw
        CPU[name] += dc
        if _active:  # the enclosing section did not spend this itself
            WALL[_active[-1]] -= dw
            CPU[_active[-1]] -= dc


def timed(name: str, fn):
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with section(name):
            return fn(*args, **kwargs)
    return wrapper


def timed_generator(name: str, fn):
    """Time each step of a generator (the epochs of a trainer), not the consumer's work in between."""
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        it = fn(*args, **kwargs)
        while True:
            with section(name):
                try:
                    item = next(it)
                except StopIteration:
                    return
            yield item
    return wrapper


def instrument() -> None:
    import combou_core.combo as combo
    import combou_core.dynamics as dynamics
    import flows.tracking as tracking
    import pipeline.stages as stages

    # Stage bodies: the data stages are "data", the evaluate stage is "evaluation".
    for stage, name in (("dataset", "data"), ("split", "data"), ("train_dynamics", "train_dynamics"),
                        ("train_reward", "train_reward"), ("label_unlabeled", "data"),
                        ("train_combo", "COMBO other"), ("evaluate", "evaluation")):
        st = stages.STAGES[stage]
        stages.STAGES[stage] = st.__class__(st.version, timed(name, st.compute))
    # Inside the ensembles' stages: epochs (steps + holdout), holdout checks.
    orig_train = stages.train_ensemble

    def train_ensemble(model, *args, name="dynamics", **kwargs):
        return timed_generator(f"{name} steps", orig_train)(model, *args, name=name, **kwargs)
    stages.train_ensemble = train_ensemble
    dynamics.ProbabilisticEnsemble.member_mse = timed("holdout", dynamics.ProbabilisticEnsemble.member_mse)
    # Inside COMBO: steps, rollouts, evaluations.
    combo.ComboTrainer.train_step = timed("COMBO steps", combo.ComboTrainer.train_step)
    combo.ComboTrainer.do_rollout = timed("rollouts", combo.ComboTrainer.do_rollout)
    combo.evaluate = timed("evaluation", combo.evaluate)
    # MLflow.
    for cls, names in ((tracking.Tracker, ("__init__", "start_parent", "child", "set_tag", "finish", "log_params",
                                           "log_history", "log_metrics", "log_artifact")),):
        for n in names:
            setattr(cls, n, timed("tracking", getattr(cls, n)))


def _children_cpu() -> float:
    import psutil

    total = 0.0
    for child in psutil.Process().children(recursive=True):
        try:
            t = child.cpu_times()
            total += t.user + t.system
        except psutil.Error:
            pass
    return total


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--profile", default="cpu")
    p.add_argument("--precision", default="auto", help="run.matmul_precision")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--keep", action="store_true", help="keep the temporary COMBOU_HOME")
    args = p.parse_args()
    t_start_w, t_start_c = time.perf_counter(), time.process_time()
    home = Path(tempfile.mkdtemp(prefix="combou-breakdown-"))
    os.environ["COMBOU_HOME"] = str(home)
    for k in ("PREFECT_HOME", "PREFECT_API_URL", "MLFLOW_TRACKING_URI"):
        os.environ.pop(k, None)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    with section("orchestration"):
        import torch

        torch.set_num_threads(1)
        from benchlib import cpu_info, load_note
        from combou_core.envs import resolve_env_id
        from flows.flows import grid
        from pipeline.config import load_config

        instrument()
        cfg = load_config(args.profile, overrides=(f"run.matmul_precision={args.precision}", "run.threads=1",
                                                   *args.set))
        load = load_note()
        out = grid(cfg, [resolve_env_id("hopper")], ["b1"], [0], name="breakdown", runner="local", workers=1,
                   progress=False)
    total_w, total_c = time.perf_counter() - t_start_w, time.process_time() - t_start_c
    assert not out.failed, out.failed[0].error
    server_c = _children_cpu()  # the Prefect API server this launch started (still up until exit)
    # The ensembles' stage time less their epochs is "other"; their epochs less holdout are steps.
    rows = {}
    for model in ("dynamics", "reward"):
        stage = f"train_{model}"
        rows[f"{model} steps"] = (WALL[f"{model} steps"], CPU[f"{model} steps"])
        rows[f"{model} other"] = (WALL[stage], CPU[stage])
    rows["holdout checks (dynamics + reward)"] = (WALL["holdout"], CPU["holdout"])
    for k in ("data", "COMBO steps", "rollouts", "evaluation", "COMBO other", "tracking", "orchestration"):
        rows[k] = (WALL[k], CPU[k])
    accounted = sum(w for w, _ in rows.values())
    rows["orchestration"] = (rows["orchestration"][0] + total_w - accounted,
                             rows["orchestration"][1] + total_c - sum(c for _, c in rows.values()))
    rows["Prefect API server (its own process)"] = (0.0, server_c)
    total_c += server_c
    grad = sum(rows[k][0] for k in ("dynamics steps", "reward steps", "COMBO steps"))
    grad_c = sum(rows[k][1] for k in ("dynamics steps", "reward steps", "COMBO steps"))
    cpu = cpu_info()
    print(f"one {args.profile}-profile run (hopper b1 s0), 1 thread, run.matmul_precision={args.precision}; "
          f"CPU {cpu['model']} (AMX {cpu['amx']}); machine at start: {load}, at end: {load_note()}")
    print(f"{'part':38} {'wall s':>8} {'share':>6} {'CPU s':>8} {'share':>6}")
    for k, (w, c) in rows.items():
        print(f"{k:38} {w:8.1f} {100 * w / total_w:5.1f}% {c:8.1f} {100 * c / total_c:5.1f}%")
    print(f"{'total':38} {total_w:8.1f} {100.0:5.1f}% {total_c:8.1f} {100.0:5.1f}%")
    print(f"gradient steps: {100 * grad / total_w:.1f}% of the run's wall time ({grad:.1f} s), "
          f"{100 * grad_c / total_c:.1f}% of its CPU time; everything else {100 * (1 - grad / total_w):.1f}% / "
          f"{100 * (1 - grad_c / total_c):.1f}%")
    print(json.dumps({"profile": args.profile, "precision": args.precision, "threads": 1, "cpu": cpu,
                      "total_s": total_w, "total_cpu_s": total_c, "gradient_steps_s": grad,
                      "non_gradient_share": 1 - grad / total_w, "non_gradient_cpu_share": 1 - grad_c / total_c,
                      "final_score": out.runs[0].metrics.get("final/normalized_score"),
                      "parts": {k: {"wall_s": round(w, 2), "cpu_s": round(c, 2)} for k, (w, c) in rows.items()}}))
    if not args.keep:
        import shutil

        shutil.rmtree(home, ignore_errors=True)


if __name__ == "__main__":
    main()
