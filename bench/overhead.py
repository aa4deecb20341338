"""Pipeline overhead: Prefect + MLflow time as a share of a cpu-profile COMBO stage.

Measures, in one process:
  * the cpu-profile COMBO stage itself for a few epochs (run_stage, no Prefect, no MLflow), giving
    seconds per epoch, from which the full stage (cpu profile: 40 epochs) is extrapolated;
  * MLflow: logging one epoch's metrics through the same EpochLogger path the flows use;
  * Prefect: three whole launches (`flows.flows.grid`) of the same run with every stage cached: the
    launch's API server start, the flow, its tasks and the MLflow run setup, i.e. everything but the
    stages' own compute. The first runs in a fresh home on an empty user cache, so it creates the
    Prefect and MLflow databases and the Prefect database template; the second finds them; the third
    gets new, empty databases (as a new home does) with the template present.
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
    os.environ["COMBOU_CACHE_DIR"] = str(home / "user-cache")  # no Prefect database template yet
    import torch

    torch.set_num_threads(1)
    from combou_core.variants import VARIANTS
    from pipeline.config import load_config
    from pipeline.plan import plan_run
    from pipeline.runner import run_plan, run_stage
    from pipeline.stages import StageContext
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

    # Prefect (+ MLflow's run setup): whole launches of this run with every stage cached, i.e. everything
    # a launch costs beyond its stages' compute: its API server's start, the flow and its tasks, the
    # MLflow parent and child runs. The first launch also creates the Prefect and MLflow databases of
    # this fresh home; the second finds them.
    from combou_core.envs import resolve_env_id
    from flows.flows import grid

    run_stage(calls["evaluate"], ctx)  # the launches below then find every stage cached
    from flows.prefect_api import stop_flow_api_server

    def launch() -> float:
        stop_flow_api_server()  # each launch as from a new `combou` process: its own API server start
        t0 = time.time()
        out = grid(cfg, [resolve_env_id("hopper")], ["v3"], [0], name="overhead-grid", progress=False)
        assert all(st["how"] == "cached" for st in out.stages), out.stages
        return time.time() - t0

    launches = {"first_ever": launch(),  # fresh databases and no template on this machine: makes it
                "again": launch()}
    # New, empty Prefect and MLflow databases (as in a new home), the template now in the user cache.
    os.environ["PREFECT_HOME"] = str(home / "prefect-2")
    os.environ["MLFLOW_TRACKING_URI"] = f"sqlite:///{home / 'mlflow-2' / 'mlflow.db'}"
    launches["fresh"] = launch()
    stop_flow_api_server()

    shares = {k: (mlflow_s + v) / full_stage_s for k, v in launches.items()}
    rows = [("cpu-profile COMBO epoch (measured)", per_epoch), ("full stage, 40 epochs (extrapolated)", full_stage_s),
            ("MLflow: 40 epochs logged one by one", mlflow_s),
            ("launch, all stages cached, fresh home, first on the machine", launches["first_ever"]),
            ("launch, all stages cached, again", launches["again"]),
            ("launch, all stages cached, fresh home", launches["fresh"])]
    for name, v in rows:
        print(f"{name:60s} {v:9.2f} s")
    print(f"Prefect + MLflow share of a cpu-profile COMBO stage: {100 * shares['again']:.2f}% per launch, "
          f"{100 * shares['fresh']:.2f}% for a fresh home's first, {100 * shares['first_ever']:.2f}% for the "
          f"machine's first (it makes the Prefect database template)")
    print(json.dumps({"stage_epoch_s": per_epoch, "full_stage_s": full_stage_s, "mlflow_s": mlflow_s,
                      "launch_s": launches, "overhead_share": shares["again"], "overhead_shares": shares,
                      "threads": 1}))


if __name__ == "__main__":
    main()
