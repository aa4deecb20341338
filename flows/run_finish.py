"""A grid run's end in MLflow: FAILED with the first failed stage's error, or FINISHED with its
history, final metrics, artifact keys, precision tags, videos and models logged."""

from __future__ import annotations

import json
from dataclasses import dataclass, field

from pipeline.plan import plan_calls, policy_call
from pipeline.store import ArtifactStore

from .tracking import Tracker


@dataclass
class RunOutcome:
    env: str
    variant: str
    seed: int
    run_id: str
    status: str
    metrics: dict = field(default_factory=dict)
    error: str = ""
    sweep: str = ""
    """The run's sweep point ('n_labeled=1000'), '' without a sweep."""


def state_error(state) -> str:
    try:
        state.result(raise_on_failure=True)
    except BaseException as e:  # noqa: BLE001 - we report whatever the stage raised
        return f"{type(e).__name__}: {e}".splitlines()[0]
    return state.message or state.name


def finish_run(tracker: Tracker, run_id: str, calls: dict, futures: dict, run: tuple, point: str) -> RunOutcome:
    env, variant, seed, _ = run
    failed = [c for c in plan_calls(calls) if not futures[c.key].state.is_completed()]
    if failed:
        first = failed[0]
        err = f"{first.stage} {first.label}: {state_error(futures[first.key].state)}"
        with tracker.exclusive():  # a concurrent launch of the same grid may tag this run too
            tracker.set_tag(run_id, "combou.error", err[:5000])
            tracker.finish(run_id, "FAILED")
        return RunOutcome(env, variant, seed, run_id, "FAILED", error=err, sweep=point)
    with tracker.exclusive():  # a concurrent launch of the same grid finishes this run too
        return _log_finished_run(tracker, run_id, calls, run, point)


def _log_finished_run(tracker: Tracker, run_id: str, calls: dict, run: tuple, point: str) -> RunOutcome:
    env, variant, seed, _ = run
    store = ArtifactStore()
    pol = policy_call(calls)
    policy = store.get(pol.stage, pol.key, verify=False)
    ev = store.get("evaluate", calls["evaluate"].key, verify=False)
    assert policy is not None and ev is not None
    models = [s for s in ("train_dynamics", "train_reward") if s in calls]  # none for CQL and BC
    for stage in models:
        art = store.get(stage, calls[stage].key, verify=False)
        if art is not None and art.file("history.json").exists():
            tracker.log_history(run_id, json.loads(art.file("history.json").read_text()),
                                marker=f"{stage.removeprefix('train_')}/epoch")
    history = json.loads(policy.file("history.json").read_text())
    tracker.log_history(run_id, history)
    final = json.loads(ev.file("eval.json").read_text())
    last_epoch = int(history[-1]["epoch"]) if history else 0
    tracker.log_metrics(run_id, final, step=last_epoch)
    for stage in (pol.stage, *models):
        tracker.set_tag(run_id, f"artifact.{stage}", calls[stage].key)
        art = policy if stage == pol.stage else store.get(stage, calls[stage].key, verify=False)
        if art is not None:  # artifacts made before the setting existed ran in fp32
            tracker.set_tag(run_id, f"matmul_precision.{stage}", art.manifest.get("matmul_precision", "highest"))
            tracker.set_tag(run_id, f"matmul_products.{stage}", art.manifest.get("matmul_products", "fp32"))
    cpu = policy.manifest.get("versions", {}).get("cpu")  # the CPU that trained the policy (finished it, if resumed elsewhere)
    if cpu:
        tracker.set_tag(run_id, "cpu", cpu)
    if "render" in calls:  # the videos of the final policy, under the names `combou render` gives them
        rendered = store.get("render", calls["render"].key, verify=False)
        assert rendered is not None
        logged = {a.path for a in tracker.client.list_artifacts(run_id, "videos")}
        for f in sorted(rendered.path.iterdir()):
            if f.suffix in (".mp4", ".gif") and f"videos/{f.name}" not in logged:
                tracker.log_artifact(run_id, f, "videos")
    if not tracker.client.list_artifacts(run_id, "models"):
        tracker.log_artifact(run_id, policy.file("policy.pt"), "models")
        for stage in models:
            art = store.get(stage, calls[stage].key, verify=False)
            if art is not None:
                tracker.log_artifact(run_id, art.file(f"{stage.removeprefix('train_')}.pt"), "models")
    tracker.finish(run_id, "FINISHED")
    return RunOutcome(env, variant, seed, run_id, "FINISHED", final, sweep=point)
