"""Pipeline overhead: Prefect + MLflow time as a share of a cpu-profile COMBO stage.

Measures, in one process:
  * the cpu-profile COMBO stage itself for a few epochs (run_stage, no Prefect, no MLflow), giving
    seconds per epoch, from which the full stage (cpu profile: 40 epochs) is extrapolated;
  * MLflow: logging one epoch's metrics through the same EpochLogger path the flows use;
  * Prefect: the embedded server's start and one stage task's orchestration (submit -> result for a
    cached stage, i.e. everything but the stage's own compute).
Prints a table and a JSON line last. Usage: OMP_NUM_THREADS=1 .venv/bin/python bench/overhead.py [--epochs 2]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--epochs", type=int, default=2, help="cpu-profile COMBO epochs actually run")
    args = ap.parse_args()
    home = Path(tempfile.mkdtemp(prefix="combou-overhead-"))
    os.environ["COMBOU_HOME"] = str(home)
    import torch

    torch.set_num_threads(1)
    from combou_core.variants import VARIANTS
    from pipeline.config import load_config
    from pipeline.stages import StageContext, plan_run, run_plan, run_stage
    from pipeline.store import ArtifactStore

    store = ArtifactStore(home)
    full = load_config("cpu")
    cfg = load_config("cpu", overrides=(f"combo.epochs={args.epochs}", "data.n_unlabeled=20000",
                                        "dynamics.max_epochs=2", "reward.max_epochs=2"))
    calls = plan_run(cfg, "hopper", VARIANTS["v3"], 0, store)
    ctx = StageContext(store, progress=False)
    run_plan([calls["train_dynamics"], calls["train_reward"], calls["label_unlabeled"]], ctx)
    t0 = time.time()
    res = run_stage(calls["train_combo"], ctx)
    stage_s = time.time() - t0
    per_epoch = stage_s / args.epochs
    full_stage_s = per_epoch * full.combo.epochs

    # MLflow: the per-epoch logging the flows do (batched every 10 epochs; here: every epoch, worst case).
    from flows.tracking import EpochLogger, Tracker

    tr = Tracker("overhead")
    parent = tr.start_parent("overhead", {"a": 1}, {})
    child = tr.child(parent, "run", "identity", {"b": 2}, {})
    history = json.loads((Path(res.path) / "history.json").read_text())
    logger = EpochLogger(tr.uri, "overhead", child, every=1)
    t0 = time.time()
    for i in range(full.combo.epochs):
        logger("train_combo", {**history[-1], "epoch": i + 1})
    logger.flush()
    mlflow_s = time.time() - t0

    # Prefect: server start + one task's orchestration around a cached stage.
    from flows.flows import stage_flow

    t0 = time.time()
    stage_flow(calls=[calls["train_combo"]], force_keys=[], progress=False)
    first_flow_s = time.time() - t0
    t0 = time.time()
    stage_flow(calls=[calls["train_combo"]], force_keys=[], progress=False)
    flow_s = time.time() - t0
    tasks_per_run = len({c.key for c in calls["evaluate"].walk()})
    prefect_s = first_flow_s + flow_s / len(list(calls["train_combo"].walk())) * tasks_per_run

    share = (mlflow_s + prefect_s) / full_stage_s
    rows = [("cpu-profile COMBO epoch (measured)", per_epoch), ("full stage, 40 epochs (extrapolated)", full_stage_s),
            ("MLflow: 40 epochs logged one by one", mlflow_s), ("Prefect: first flow incl. server start", first_flow_s),
            ("Prefect: later flow of cached stages", flow_s)]
    for name, v in rows:
        print(f"{name:42s} {v:9.2f} s")
    print(f"Prefect + MLflow share of a cpu-profile COMBO stage: {100 * share:.2f}%")
    print(json.dumps({"stage_epoch_s": per_epoch, "full_stage_s": full_stage_s, "mlflow_s": mlflow_s,
                      "prefect_s": prefect_s, "overhead_share": share, "threads": 1}))


if __name__ == "__main__":
    main()
