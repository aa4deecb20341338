"""The Prefect flow: a variant × env × seed grid (× sweep point) as a DAG of stage tasks over the
artifact store.

Every stage call's artifact key is known before anything runs (`pipeline.plan.plan_run`), so the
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
from collections import defaultdict
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Optional

from . import configure_environment

configure_environment()
with contextlib.suppress(OSError):  # Prefect makes its home on import, but not a missing COMBOU_HOME above it
    os.makedirs(os.environ["PREFECT_HOME"], exist_ok=True)

from prefect import flow, task  # noqa: E402
from prefect.cache_policies import CacheKeyFnPolicy  # noqa: E402
from prefect.futures import PrefectFuture  # noqa: E402
from prefect.states import Completed  # noqa: E402

from combou_core.envs import short_name  # noqa: E402
from combou_core.errors import CombouError  # noqa: E402
from combou_core.variants import VARIANTS, VariantSpec, family  # noqa: E402
from pipeline.batch import seed_batches  # noqa: E402
from pipeline.config import PipelineConfig, flatten  # noqa: E402
from pipeline.plan import calls_of, plan_calls, plan_run, policy_call  # noqa: E402
from pipeline.runner import run_stage  # noqa: E402
from pipeline.stages import POLICY_STAGES, TRAINING_STAGES, StageCall, StageContext, stage_precision  # noqa: E402
from pipeline.sweep import Sweep  # noqa: E402
from pipeline.store import MANIFEST, ArtifactStore, combou_home  # noqa: E402

from . import lifecycle  # noqa: E402
from .grid_plan import forced_keys, plan_grid, seed_batchable  # noqa: E402
from .locks import ProcessSafeLockManager  # noqa: E402
from .prefect_api import flow_api_server  # noqa: E402
from .run_finish import RunOutcome, finish_run, state_error  # noqa: E402
from .tracking import EpochLogger, Tracker, mark_stale_runs  # noqa: E402

log = logging.getLogger("combou")


def _results_dir(home: str, kind: str = "results") -> Path:
    """Prefect's result files ("results") and cache records ("cache"): one key in one directory clashes."""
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
    lifecycle.stage_setup(settings["launcher_pid"])
    tracker_logger = None
    if settings.get("run_id"):
        tracker_logger = EpochLogger(settings["tracking_uri"], settings["experiment"], settings["run_id"])
    ctx = StageContext(ArtifactStore(Path(settings["home"])), settings["device"], settings["threads"],
                       matmul_precision=settings.get("matmul_precision", "highest"),
                       on_epoch=tracker_logger, progress=settings.get("progress", True))
    try:
        if settings.get("batch"):
            res = _run_batch(call, settings, ctx)
        else:
            res = run_stage(call, ctx, force=settings.get("force", False))
    finally:
        if tracker_logger:
            tracker_logger.flush()
    out = asdict(res)
    out["metrics"] = {k: v for k, v in out["metrics"].items() if isinstance(v, (int, float, str))}
    return out


def _run_batch(call: StageCall, settings: dict, ctx: StageContext):
    """The seed batch led by `call` (settings["batch"]: the other members' calls, MLflow runs and force
    flags): each member's epochs go to its own MLflow run. A member that failed in the batch is left
    to its own task, which resumes it alone from its checkpoint; the leader's failure is raised."""
    from pipeline.batch import run_seed_batch

    members = [(call, ctx, settings.get("force", False))]
    loggers = []
    for m in settings["batch"]:
        lg = EpochLogger(settings["tracking_uri"], settings["experiment"], m["run_id"]) if m.get("run_id") else None
        loggers.append(lg)
        members.append((m["call"], StageContext(ctx.store, ctx.device, ctx.threads, ctx.matmul_precision,
                                                on_epoch=lg, progress=False), m["force"]))
    try:
        results = run_seed_batch([m[0] for m in members], [m[1] for m in members], [m[2] for m in members],
                                 join_solo=settings.get("batch_join_solo", True))
    finally:
        for lg in loggers:
            if lg:
                lg.flush()
    for (c, _, _), r in zip(members[1:], results[1:]):
        if isinstance(r, BaseException):
            log.warning("%s %s: failed in its seed batch (%s); its own task resumes it alone", c.stage, c.label, r)
    if isinstance(results[0], BaseException):
        raise results[0]
    return results[0]


class _Ended(PrefectFuture):
    """Another task's future, seen as completed once that task has ended, however it ended: what a seed
    batch's follower waits for, so that it runs after its leader also when the leader's own run failed
    (the follower's run may have finished in the batch, or resumes alone). Prefect's `allow_failure`
    says this to the local runner only: the process runner hashes its wait list and hands its workers
    the upstream states, not the futures."""

    def __init__(self, future: PrefectFuture):
        self._future = future
        self._final_state = None

    @property
    def task_run_id(self):
        return self._future.task_run_id

    @property
    def state(self):
        state = self._future.state
        if state.is_final() and not state.is_completed():
            # with data: a completed state without any reads as a lost result (MissingResult)
            return Completed(message=f"upstream task ended {state.name}", data=state.name)
        return state

    def wait(self, timeout: Optional[float] = None) -> None:
        self._future.wait(timeout)
        if self._future.state.is_final():
            self._final_state = self.state

    def result(self, timeout: Optional[float] = None, raise_on_failure: bool = True) -> None:
        self.wait(timeout)

    def add_done_callback(self, fn) -> None:
        self._future.add_done_callback(lambda _: fn(self))


def _task_for(call: StageCall, home: str):
    results = _results_dir(home)
    policy = CacheKeyFnPolicy(cache_key_fn=_stage_cache_key).configure(
        key_storage=_results_dir(home, "cache"), lock_manager=ProcessSafeLockManager(lock_files_directory=Path(home) / "prefect-locks"),
        isolation_level="SERIALIZABLE")
    return stage_task.with_options(name=call.stage, task_run_name=f"{call.stage}[{call.label}]",
                                   cache_policy=policy, result_storage=results)


def stage_line(res: dict) -> str:
    """`STAGE LABEL: computed (S s) at PATH`, or `cached (computed WHEN in S s) at PATH` from its manifest."""
    head = f"{res['stage']} {res['label']}: {res['how']}"
    if res["how"] != "cached":  # a cached result's own seconds are the original computation's
        return f"{head} ({res['seconds']:.1f} s) at {res['path']}"
    with contextlib.suppress(OSError, ValueError, KeyError, TypeError):
        m = json.loads((Path(res["path"]) / MANIFEST).read_text())
        head += f" (computed {time.strftime('%Y-%m-%d %H:%M:%S', time.localtime(m['created']))} in {m['seconds']:.1f} s)"
    return f"{head} at {res['path']}"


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
         progress: bool = True, sweep: Optional[Sweep] = None) -> GridOutcome:
    """Plan the grid (raising on any bad input before compute starts), then run the flow. With a
    `sweep`, every (env, variant, seed) runs at each of its points (`cfg` is their base). `workers`
    None and `cfg.run.threads` None are chosen for this machine (flows/parallelism.py)."""
    from .parallelism import choose_batch_seeds, choose_parallelism, grid_width, usable_cores
    from .runners import make_task_runner

    store = ArtifactStore()
    sweep = sweep or Sweep()
    points = sweep.points(cfg)
    plans = plan_grid(points, envs, variants, seeds, store)
    force_keys = forced_keys(plans, force_stages, force_scope or {}, downstream)
    if any("render" in calls for calls in plans.values()):
        _require_gl()
    chosen = choose_parallelism(grid_width(plans), runner, cfg.run.device, usable_cores(), workers,
                                cfg.run.threads, address)
    task_runner = make_task_runner(runner, chosen[0], address, chosen[1], device=cfg.run.device)  # validates
    if (workers, cfg.run.threads) != chosen:
        log.info("%d worker(s) x %d thread(s) (flows/parallelism.py; --workers and run.threads set them)", *chosen)
    workers, threads = chosen
    groups = seed_batches(seed_batchable(plans), max(1, len(plans)))
    batch = choose_batch_seeds(cfg.run.batch_seeds, cfg.run.device, workers, [len(g) for g in groups])
    if batch > 1 and any(len(g) > 1 for g in groups):
        log.info("COMBO runs that differ only by seed train in batches of up to %d (run.batch_seeds)", batch)
    f = grid_flow.with_options(task_runner=task_runner, flow_run_name=f"{name}")
    runs = [list(k) for k in plans]
    with _flow_api(lambda: Tracker(name)):  # MLflow's import and store setup while the API boots
        return f(cfg_dict=cfg.to_dict(), runs=runs, name=name, force_keys=sorted(force_keys), progress=progress,
                 sweep_axes=[[k, list(v)] for k, v in sweep.axes], threads=threads, batch_seeds=batch)


def _require_gl() -> None:
    """The render stage needs offscreen OpenGL: checked (and MUJOCO_GL set, for the workers this process
    starts) before anything runs."""
    from combou_core.video import require_gl

    require_gl()


@contextlib.contextmanager
def _flow_api(meanwhile=None):
    """Everything has been validated: start this process's Prefect API server if it is not running
    (and PREFECT_API_URL names none), do `meanwhile` while it boots, and run the block against it."""
    api = flow_api_server()
    if meanwhile is not None:
        meanwhile()
    with api.ready() if api else contextlib.nullcontext():
        yield


@flow(name="combou-grid", log_prints=True, persist_result=False)
def grid_flow(cfg_dict: dict, runs: list, name: str, force_keys: list[str], progress: bool = True,
              sweep_axes: Optional[list] = None, threads: int = 1, batch_seeds: int = 1) -> GridOutcome:
    lifecycle.arm()  # SIGINT/SIGTERM stop the launch, not Prefect's handler (which waits for the stages)
    t0 = time.time()
    logger = log  # plain logging: one line per stage, whatever Prefect's own log level
    cfg = PipelineConfig.from_dict(cfg_dict)
    sweep = Sweep(tuple((k, tuple(v)) for k, v in sweep_axes or ()))
    points = sweep.points(cfg)
    home = str(combou_home())
    store = ArtifactStore()
    plans = {(e, v, int(s), int(i)): plan_run(points[int(i)].config, e, VARIANTS[v], int(s), store)
             for e, v, s, i in runs}
    tracker = Tracker(name)
    mark_stale_runs(tracker.uri)  # the runs of a launch killed outright (SIGKILL) are not left RUNNING
    envs = sorted({k[0] for k in plans})
    variants = sorted({k[1] for k in plans})
    seeds = sorted({k[2] for k in plans})
    # What run.matmul_precision resolves to here, per training stage (each stage's manifest, and its
    # run's `matmul_precision.<stage>` tag at the end, record what the stage itself ran with).
    resolved = ",".join(f"{s}={stage_precision(s, cfg.run.matmul_precision, cfg.run.device)}" for s in TRAINING_STAGES)
    parent_params = flatten(cfg.to_dict())
    if sweep.axes:  # the whole definition, for the record and the report's axis order
        parent_params["sweep"] = sweep.definition()
    parent = tracker.start_parent(name, parent_params, {
        "profile": cfg.profile, "envs": ",".join(envs), "variants": ",".join(variants),
        "seeds": ",".join(map(str, seeds)), "combou.home": home, "combou.matmul_precision": resolved})
    base = {"home": home, "device": cfg.run.device, "threads": threads, "tracking_uri": tracker.uri,
            "experiment": name, "progress": progress, "launcher_pid": os.getpid(),
            "matmul_precision": cfg.run.matmul_precision}
    children: dict[tuple, str] = {}
    for (env, variant, seed, i), calls in plans.items():
        spec: VariantSpec = VARIANTS[variant]
        point = points[i]
        params = {**flatten(point.config.for_env(env).to_dict()),
                  **{f"variant.{k}": v for k, v in spec.to_dict().items()}, "env": env, "seed": seed}
        run_name = f"{short_name(env)}-{variant}-s{seed}" + (f"-{point.suffix}" if point.values else "")
        identity = policy_call(calls).key + (f"-{point.identity}" if point.values else "")
        children[(env, variant, seed, i)] = tracker.child(
            parent, run_name, identity, params,
            {"env": short_name(env), "variant": variant, "seed": str(seed), "profile": cfg.profile, "grid": name,
             "learner": spec.learner, "model_based": str(spec.uses_model).lower(),
             "family": family(variant),
             "combou.matmul_precision": resolved, **point.tags})

    # A stage's log line names the sweep points it serves when it does not serve them all.
    serves: dict[str, set] = defaultdict(set)
    for (_, _, _, i), calls in plans.items():
        for c in plan_calls(calls):
            serves[c.key].add(i)

    def shown(c: StageCall) -> str:
        mine = serves[c.key]
        if not sweep.axes or len(mine) == len(points):
            return c.label
        return f"{c.label} [{' | '.join(points[i].suffix for i in sorted(mine))}]"

    # Seed batches (run.batch_seeds): a batch's first member's task trains them all once every
    # member's inputs are in; the others' tasks follow it and find their artifacts made (or, where a
    # run failed in the batch, resume it alone).
    run_of = {}
    for run, calls in plans.items():
        run_of.setdefault(policy_call(calls).key, run)
    followers: dict[str, list[StageCall]] = {}
    leader_of: dict[str, StageCall] = {}
    for members in seed_batches(seed_batchable(plans), batch_seeds):
        if len(members) > 1:
            followers[members[0].key] = members[1:]
            leader_of.update({m.key: members[0] for m in members[1:]})

    futures: dict[str, Any] = {}
    calls_by_key: dict[str, StageCall] = {}

    def submit(c: StageCall, run: tuple) -> None:
        if c.key in futures:
            return
        for _, i in c.inputs:
            submit(i, run)
        run = run_of.get(c.key, run)
        settings = {**base, "force": c.key in force_keys,
                    "run_id": children[run] if c.stage in POLICY_STAGES else None}
        wait = [futures[i.key] for _, i in c.inputs]
        if c.key in followers:
            for m in followers[c.key]:
                for _, i in m.inputs:
                    submit(i, run_of[m.key])
                    wait.append(futures[i.key])
            settings["batch"] = [{"call": m, "run_id": children[run_of[m.key]], "force": m.key in force_keys}
                                 for m in followers[c.key]]
            # Left to the grid, a run begun alone (before batching existed) goes on alone, exactly.
            settings["batch_join_solo"] = cfg.run.batch_seeds is not None
        elif c.key in leader_of:
            submit(leader_of[c.key], run_of[leader_of[c.key].key])
            wait.append(_Ended(futures[leader_of[c.key].key]))
        futures[c.key] = _task_for(c, home).submit(c, settings, wait_for=wait)
        calls_by_key[c.key] = c

    for run, calls in plans.items():
        for c in plan_calls(calls):
            submit(c, run)

    # Stages are logged as they end, and a run is finished in MLflow (FINISHED with its final metrics,
    # or FAILED) as soon as all its stages have ended, not when the whole grid has.
    from prefect.futures import as_completed

    key_of = {fut: key for key, fut in futures.items()}
    pending = {run: {c.key for c in plan_calls(calls)} for run, calls in plans.items()}
    stages, finished = [], {}
    for fut in as_completed(list(futures.values())):
        key = key_of[fut]
        c = calls_by_key[key]
        fut.wait()  # done: records its final state on the future
        state = fut.state
        if state.is_completed():
            res = fut.result()
            how = "cached" if state.name == "Cached" or res["cached"] else "computed"
            stages.append({**res, "how": how, "label": shown(c)})
            logger.info("%s", stage_line(stages[-1]))
        else:
            stages.append({"stage": c.stage, "key": key, "label": shown(c), "how": state.name.lower(),
                           "error": state_error(state)})
        for run, keys in list(pending.items()):
            keys.discard(key)
            if not keys:  # the run's last stage
                del pending[run]
                finished[run] = finish_run(tracker, children[run], plans[run], futures, run, points[run[3]].suffix)
    outcomes = [finished[run] for run in plans]
    ok = all(r.status == "FINISHED" for r in outcomes)
    tracker.log_metrics(parent, {"grid/runs": len(outcomes), "grid/failed": sum(r.status != "FINISHED" for r in outcomes),
                                 "grid/seconds": time.time() - t0})
    tracker.finish(parent, "FINISHED" if ok else "FAILED")
    return GridOutcome(name, parent, outcomes, stages, time.time() - t0)


@flow(name="combou-stage", log_prints=True, persist_result=False)
def stage_flow(calls: list, force_keys: list[str], progress: bool = True, device: str = "cpu", threads: int = 1,
               matmul_precision: str = "highest") -> list[dict]:
    """Run the given stage calls (their inputs come from cache), forcing `force_keys`."""
    lifecycle.arm()
    home = str(combou_home())
    base = {"home": home, "device": device, "threads": threads, "progress": progress, "run_id": None,
            "launcher_pid": os.getpid(), "matmul_precision": matmul_precision}
    out, futures = [], {}
    for top in calls:
        for c in top.walk():
            if c.key not in futures:
                futures[c.key] = (c, _task_for(c, home).submit(
                    c, {**base, "force": c.key in force_keys}, wait_for=[futures[i.key][1] for _, i in c.inputs]))
    for key, (c, fut) in futures.items():  # the CLI prints their lines (`stage_line`) once they are all done
        res = fut.result()
        how = "cached" if fut.state.name == "Cached" or res["cached"] else "computed"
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
                targets.update(calls_of(plan_run(cfg, e, VARIANTS[v], s, store), stage))
    if targets and stage == "render":
        _require_gl()
    if not targets:
        if stage == "render":
            raise CombouError("stage render is planned only with render.enabled: add --set render.enabled=true")
        raise CombouError(f"stage {stage} is not part of these runs (label_unlabeled runs for b2 and v3 only; "
                          f"train_dynamics and train_reward not for cql, cql_uds, cds_uds, bc; train_bc for bc only)")
    with _flow_api():
        results = stage_flow(calls=list(targets.values()), force_keys=sorted(targets), progress=progress,
                             device=cfg.run.device, threads=cfg.run.threads or 1,
                             matmul_precision=cfg.run.matmul_precision)
    return [r for r in results if r["key"] in targets]
