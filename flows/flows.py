"""The Prefect flow: a variant × env × seed grid as a DAG of stage tasks over the artifact store.

Every stage call's artifact key is known before anything runs (`pipeline.stages.plan_run`), so the
flow submits each unique stage once, however many runs need it, with its inputs as `wait_for`. The
Prefect cache key is the artifact key: a stage done before shows as Cached in Prefect. Identical
stages started by two flows at once compute once (SERIALIZABLE isolation with a file-system lock
manager, and the store's own file lock underneath).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Optional

from . import configure_environment

configure_environment()

from prefect import flow, task  # noqa: E402
from prefect.cache_policies import CacheKeyFnPolicy  # noqa: E402

from combou_core.envs import short_name  # noqa: E402
from combou_core.variants import VARIANTS, VariantSpec  # noqa: E402
from pipeline.config import PipelineConfig, flatten  # noqa: E402
from pipeline.stages import (TRAINING_STAGES, StageCall, StageContext, plan_run, run_stage,  # noqa: E402
                             stage_precision)
from pipeline.store import ArtifactStore, combou_home  # noqa: E402

from . import lifecycle  # noqa: E402
from .locks import ProcessSafeLockManager  # noqa: E402
from .servers import flow_api_server  # noqa: E402
from .tracking import EpochLogger, Tracker, tracking_uri  # noqa: E402

log = logging.getLogger("combou")


def _results_dir(home: str, kind: str = "results") -> Path:
    """Prefect's result files ("results") and its cache records ("cache"), kept apart: the same key in
    one directory would make the record overwrite the result."""
    d = Path(home) / f"prefect-{kind}"
    d.mkdir(parents=True, exist_ok=True)
    return d


def _stage_cache_key(task_ctx, params: dict) -> Optional[str]:
    """The artifact key. If the store no longer holds a valid artifact for it (deleted, forced or
    corrupt), Prefect's record is dropped first so the stage really runs again."""
    call: StageCall = params["call"]
    settings = params["settings"]
    key = f"{call.stage}-{call.key}"
    if settings.get("force") or ArtifactStore(Path(settings["home"])).get(call.stage, call.key) is None:
        (_results_dir(settings["home"], "cache") / key).unlink(missing_ok=True)
    return key


@task(persist_result=True, result_serializer="json", cache_expiration=None)
def stage_task(call: StageCall, settings: dict) -> dict:
    """Run one stage in whatever worker the task runner chose (thread, process, Dask or Ray worker)."""
    lifecycle.stage_setup()
    tracker_logger = None
    if settings.get("run_id"):
        tracker_logger = EpochLogger(settings["tracking_uri"], settings["experiment"], settings["run_id"])
    ctx = StageContext(ArtifactStore(Path(settings["home"])), settings["device"], settings["threads"],
                       matmul_precision=settings.get("matmul_precision", "highest"),
                       on_epoch=tracker_logger, progress=settings.get("progress", True))
    try:
        res = run_stage(call, ctx, force=settings.get("force", False))
    finally:
        if tracker_logger:
            tracker_logger.flush()
    out = asdict(res)
    out["metrics"] = {k: v for k, v in out["metrics"].items() if isinstance(v, (int, float, str))}
    return out


def _task_for(call: StageCall, home: str):
    results = _results_dir(home)
    policy = CacheKeyFnPolicy(cache_key_fn=_stage_cache_key).configure(
        key_storage=_results_dir(home, "cache"), lock_manager=ProcessSafeLockManager(lock_files_directory=Path(home) / "prefect-locks"),
        isolation_level="SERIALIZABLE")
    return stage_task.with_options(name=call.stage, task_run_name=f"{call.stage}[{call.label}]",
                                   cache_policy=policy, result_storage=results)


@dataclass
class RunOutcome:
    env: str
    variant: str
    seed: int
    run_id: str
    status: str
    metrics: dict = field(default_factory=dict)
    error: str = ""


@dataclass
class GridOutcome:
    name: str
    parent_run_id: str
    runs: list[RunOutcome]
    stages: list[dict]
    seconds: float

    @property
    def failed(self) -> list[RunOutcome]:
        return [r for r in self.runs if r.status != "FINISHED"]


def grid(cfg: PipelineConfig, envs: list[str], variants: list[str], seeds: list[int], name: str = "combou",
         runner: str = "local", workers: Optional[int] = None, address: Optional[str] = None,
         force_stages: tuple[str, ...] = (), force_scope: Optional[dict] = None, downstream: bool = False,
         progress: bool = True) -> GridOutcome:
    """Plan the grid (raising on any bad input before compute starts), then run the flow. `workers`
    None and `cfg.run.threads` None are chosen for this machine (flows/parallelism.py)."""
    from .parallelism import choose_parallelism, grid_width, usable_cores
    from .runners import make_task_runner

    store = ArtifactStore()
    specs = [VARIANTS[v] for v in variants]
    plans = {(e, v.name, s): plan_run(cfg, e, v, s, store) for e in envs for v in specs for s in seeds}
    force_keys = _force_keys(plans, force_stages, force_scope or {}, downstream)
    chosen = choose_parallelism(grid_width(plans), runner, cfg.run.device, usable_cores(), workers,
                                cfg.run.threads, address)
    if (workers, cfg.run.threads) != chosen:
        log.info("%d worker(s) x %d thread(s) (flows/parallelism.py; --workers and run.threads set them)", *chosen)
    workers, threads = chosen
    task_runner = make_task_runner(runner, workers, address, threads, device=cfg.run.device)
    f = grid_flow.with_options(task_runner=task_runner, flow_run_name=f"{name}")
    runs = [list(k) for k in plans]
    with _flow_api(lambda: Tracker(name)):  # MLflow's import and store setup while the API boots
        return f(cfg_dict=cfg.to_dict(), runs=runs, name=name, force_keys=sorted(force_keys), progress=progress,
                 threads=threads)


@contextlib.contextmanager
def _flow_api(meanwhile=None):
    """Everything has been validated: start this process's Prefect API server if it is not running
    (and PREFECT_API_URL names none), do `meanwhile` while it boots, and run the block against it."""
    api = flow_api_server()
    if meanwhile is not None:
        meanwhile()
    with api.ready() if api else contextlib.nullcontext():
        yield


def _force_keys(plans: dict, stages: tuple[str, ...], scope: dict, downstream: bool) -> set[str]:
    """Keys to recompute: the named stages of the runs in scope, plus (downstream) what reads them."""
    keys: set[str] = set()
    for (env, variant, seed), calls in plans.items():
        if any(scope.get(k) not in (None, v) for k, v in (("env", env), ("variant", variant), ("seed", seed))):
            continue
        keys |= {calls[s].key for s in stages if s in calls}
    if downstream and keys:
        changed = True
        while changed:
            changed = False
            for calls in plans.values():
                for c in calls["evaluate"].walk():
                    if c.key not in keys and any(i.key in keys for _, i in c.inputs):
                        keys.add(c.key)
                        changed = True
    return keys


@flow(name="combou-grid", log_prints=True, persist_result=False)
def grid_flow(cfg_dict: dict, runs: list, name: str, force_keys: list[str], progress: bool = True,
              threads: int = 1) -> GridOutcome:
    lifecycle.arm()  # SIGINT/SIGTERM stop the launch, not Prefect's handler (which waits for the stages)
    t0 = time.time()
    logger = log  # plain logging: one line per stage, whatever Prefect's own log level
    cfg = PipelineConfig.from_dict(cfg_dict)
    home = str(combou_home())
    store = ArtifactStore()
    plans = {(e, v, int(s)): plan_run(cfg, e, VARIANTS[v], int(s), store) for e, v, s in runs}
    tracker = Tracker(name)
    envs = sorted({k[0] for k in plans})
    variants = sorted({k[1] for k in plans})
    seeds = sorted({k[2] for k in plans})
    # What run.matmul_precision resolves to here, per training stage (each stage's manifest, and its
    # run's `matmul_precision.<stage>` tag at the end, record what the stage itself ran with).
    resolved = ",".join(f"{s}={stage_precision(s, cfg.run.matmul_precision, cfg.run.device)}" for s in TRAINING_STAGES)
    parent = tracker.start_parent(name, flatten(cfg.to_dict()), {
        "profile": cfg.profile, "envs": ",".join(envs), "variants": ",".join(variants),
        "seeds": ",".join(map(str, seeds)), "combou.home": home, "combou.matmul_precision": resolved})
    base = {"home": home, "device": cfg.run.device, "threads": threads, "tracking_uri": tracker.uri,
            "experiment": name, "progress": progress, "matmul_precision": cfg.run.matmul_precision}
    children: dict[tuple, str] = {}
    for (env, variant, seed), calls in plans.items():
        spec: VariantSpec = VARIANTS[variant]
        params = {**flatten(cfg.for_env(env).to_dict()), **{f"variant.{k}": v for k, v in spec.to_dict().items()},
                  "env": env, "seed": seed}
        children[(env, variant, seed)] = tracker.child(
            parent, f"{short_name(env)}-{variant}-s{seed}", calls["train_combo"].key, params,
            {"env": short_name(env), "variant": variant, "seed": str(seed), "profile": cfg.profile, "grid": name,
             "combou.matmul_precision": resolved})

    futures: dict[str, Any] = {}
    calls_by_key: dict[str, StageCall] = {}
    for run, calls in plans.items():
        for c in calls["evaluate"].walk():
            if c.key in futures:
                continue
            settings = {**base, "force": c.key in force_keys,
                        "run_id": children[run] if c.stage == "train_combo" else None}
            futures[c.key] = _task_for(c, home).submit(c, settings, wait_for=[futures[i.key] for _, i in c.inputs])
            calls_by_key[c.key] = c

    stages = []
    for key, fut in futures.items():
        fut.wait()
        c = calls_by_key[key]
        state = fut.state
        if state.is_completed():
            res = fut.result()
            how = "cached" if state.name == "Cached" or res["cached"] else "computed"
            logger.info("%s %s: %s (%.1f s) at %s", c.stage, c.label, how, res["seconds"], res["path"])
            stages.append({**res, "how": how, "label": c.label})
        else:
            stages.append({"stage": c.stage, "key": key, "label": c.label, "how": state.name.lower(),
                           "error": _state_error(state)})

    outcomes = [_finish_run(tracker, children[run], calls, futures, run) for run, calls in plans.items()]
    ok = all(r.status == "FINISHED" for r in outcomes)
    tracker.log_metrics(parent, {"grid/runs": len(outcomes), "grid/failed": sum(r.status != "FINISHED" for r in outcomes),
                                 "grid/seconds": time.time() - t0})
    tracker.finish(parent, "FINISHED" if ok else "FAILED")
    return GridOutcome(name, parent, outcomes, stages, time.time() - t0)


def _state_error(state) -> str:
    try:
        state.result(raise_on_failure=True)
    except BaseException as e:  # noqa: BLE001 - we report whatever the stage raised
        return f"{type(e).__name__}: {e}".splitlines()[0]
    return state.message or state.name


def _finish_run(tracker: Tracker, run_id: str, calls: dict, futures: dict, run: tuple) -> RunOutcome:
    env, variant, seed = run
    failed = [c for c in calls["evaluate"].walk() if not futures[c.key].state.is_completed()]
    if failed:
        first = failed[0]
        err = f"{first.stage} {first.label}: {_state_error(futures[first.key].state)}"
        tracker.set_tag(run_id, "combou.error", err[:5000])
        tracker.finish(run_id, "FAILED")
        return RunOutcome(env, variant, seed, run_id, "FAILED", error=err)
    with tracker.exclusive():  # a concurrent launch of the same grid finishes this run too
        return _log_finished_run(tracker, run_id, calls, run)


def _log_finished_run(tracker: Tracker, run_id: str, calls: dict, run: tuple) -> RunOutcome:
    env, variant, seed = run
    store = ArtifactStore()
    combo = store.get("train_combo", calls["train_combo"].key, verify=False)
    ev = store.get("evaluate", calls["evaluate"].key, verify=False)
    assert combo is not None and ev is not None
    for stage, marker in (("train_dynamics", "dynamics/epoch"), ("train_reward", "reward/epoch")):
        art = store.get(stage, calls[stage].key, verify=False)
        if art is not None and art.file("history.json").exists():
            tracker.log_history(run_id, json.loads(art.file("history.json").read_text()), marker=marker)
    history = json.loads(combo.file("history.json").read_text())
    tracker.log_history(run_id, history)
    final = json.loads(ev.file("eval.json").read_text())
    last_epoch = int(history[-1]["epoch"]) if history else 0
    tracker.log_metrics(run_id, final, step=last_epoch)
    for stage in ("train_combo", "train_dynamics", "train_reward"):
        tracker.set_tag(run_id, f"artifact.{stage}", calls[stage].key)
        art = combo if stage == "train_combo" else store.get(stage, calls[stage].key, verify=False)
        if art is not None:  # artifacts made before the setting existed ran in fp32
            tracker.set_tag(run_id, f"matmul_precision.{stage}", art.manifest.get("matmul_precision", "highest"))
    if not tracker.client.list_artifacts(run_id, "models"):
        tracker.log_artifact(run_id, combo.file("policy.pt"), "models")
        for stage, fname in (("train_dynamics", "dynamics.pt"), ("train_reward", "reward.pt")):
            art = store.get(stage, calls[stage].key, verify=False)
            if art is not None:
                tracker.log_artifact(run_id, art.file(fname), "models")
    tracker.finish(run_id, "FINISHED")
    return RunOutcome(env, variant, seed, run_id, "FINISHED", final)


@flow(name="combou-stage", log_prints=True, persist_result=False)
def stage_flow(calls: list, force_keys: list[str], progress: bool = True, device: str = "cpu", threads: int = 1,
               matmul_precision: str = "highest") -> list[dict]:
    """Run the given stage calls (their inputs come from cache), forcing `force_keys`."""
    lifecycle.arm()
    logger = log  # plain logging: one line per stage, whatever Prefect's own log level
    home = str(combou_home())
    base = {"home": home, "device": device, "threads": threads, "progress": progress, "run_id": None,
            "matmul_precision": matmul_precision}
    out, futures = [], {}
    for top in calls:
        for c in top.walk():
            if c.key not in futures:
                futures[c.key] = (c, _task_for(c, home).submit(
                    c, {**base, "force": c.key in force_keys}, wait_for=[futures[i.key][1] for _, i in c.inputs]))
    for key, (c, fut) in futures.items():
        res = fut.result()
        how = "cached" if fut.state.name == "Cached" or res["cached"] else "computed"
        logger.info("%s %s: %s at %s", c.stage, c.label, how, res["path"])
        out.append({**res, "how": how, "label": c.label})
    return out


def rerun_stages(cfg: PipelineConfig, envs: list[str], variants: list[str], seeds: list[int], stage: str,
                 progress: bool = True) -> list[dict]:
    """Recompute `stage` for the given runs (every distinct call of it), reusing all other artifacts."""
    store = ArtifactStore()
    targets: dict[str, StageCall] = {}
    for e in envs:
        for v in variants:
            for s in seeds:
                calls = plan_run(cfg, e, VARIANTS[v], s, store)
                if stage in calls:
                    targets[calls[stage].key] = calls[stage]
    if not targets:
        from combou_core.errors import CombouError

        raise CombouError(f"stage {stage} is not part of these runs (label_unlabeled runs for b2 and v3 only)")
    with _flow_api():
        results = stage_flow(calls=list(targets.values()), force_keys=sorted(targets), progress=progress,
                             device=cfg.run.device, threads=cfg.run.threads or 1,
                             matmul_precision=cfg.run.matmul_precision)
    return [r for r in results if r["key"] in targets]
