"""MLflow tracking through an explicit `MlflowClient` (no fluent global state, so it is safe in
threads and worker processes). One parent run per grid launch, one child run per (env, variant, seed)
linked by an explicit parent run id. The runs a launch creates or continues are known to
`flows.lifecycle` until they terminate: a launch stopped by SIGINT or SIGTERM marks them KILLED.

Logging is idempotent: `log_history` logs only epochs after the last one the run already holds, so a
resumed stage, a cached stage and a live stage all end with each epoch logged exactly once.

A launcher killed by SIGKILL cannot mark its runs: every run records the launches working on it in
the tag `combou.owners` (`host:pid:create time`, one per launch), and `mark_stale_runs` (called by
every grid launch, `combou report` and `combou ui`) marks a RUNNING run KILLED once none of its owners
on this host runs any more (a pid that exists with another create time is another process).
"""

from __future__ import annotations

import contextlib
import fcntl
import logging
import math
import os
import socket
import time
from pathlib import Path
from typing import Any, Iterable, Optional

from combou_core.errors import CombouError
from pipeline.store import combou_home

from . import lifecycle

MAX_PARAM_LEN = 500
log = logging.getLogger("combou")


def tracking_uri() -> str:
    return os.environ.get("MLFLOW_TRACKING_URI") or f"sqlite:///{combou_home() / 'mlflow.db'}"


def _client(uri: Optional[str] = None):
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    from mlflow.tracking import MlflowClient

    return MlflowClient(uri or tracking_uri())


@contextlib.contextmanager
def _store_lock(uri: str):
    """Exclusive use of a sqlite store across processes (its first use, and taking, tagging or
    finishing a run that two launches may share); a no-op for tracking servers."""
    if not uri.startswith("sqlite:"):
        yield
        return
    db = Path(uri.removeprefix("sqlite:///"))
    db.parent.mkdir(parents=True, exist_ok=True)
    with open(db.parent / ".mlflow-init.lock", "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


OWNERS_TAG = "combou.owners"


def _owner(pid: Optional[int] = None) -> str:
    """`host:pid:create time` of a launch (this process by default): a pid alone may be reused."""
    import psutil

    p = psutil.Process(pid)
    return f"{socket.gethostname()}:{p.pid}:{p.create_time():.2f}"


def _owner_alive(owner: str) -> bool:
    """Whether that launch still runs. An owner on another host, or one we cannot read, counts as
    alive: only this host's processes can be checked."""
    import psutil

    try:
        host, pid, created = owner.rsplit(":", 2)
        if host != socket.gethostname():
            return True
        p = psutil.Process(int(pid))
        return abs(p.create_time() - float(created)) < 0.05 and p.status() != psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return False
    except (ValueError, psutil.Error):
        return True


def _add_owner(owners: str) -> str:
    """The live owners of `owners` and this process."""
    me = _owner()
    return " ".join([o for o in owners.split() if o != me and _owner_alive(o)] + [me])


def mark_stale_runs(uri: Optional[str] = None) -> list[str]:
    """Mark KILLED every RUNNING run (all experiments) whose owners (`combou.owners`) are all gone: a
    launch that died without a handler running, e.g. by SIGKILL. Runs without the tag (started before
    it existed, or not by combou) are left alone. Returns the run ids marked."""
    uri = uri or tracking_uri()
    if uri.startswith("sqlite:") and not Path(uri.removeprefix("sqlite:///")).exists():
        return []  # no store yet: nothing to mark, and nothing created
    from mlflow.entities import ViewType

    marked: list[str] = []
    with _store_lock(uri):  # not while a launch is taking over a run (`Tracker.child`)
        client = _client(uri)
        ids = [e.experiment_id for e in _pages(client.search_experiments, view_type=ViewType.ACTIVE_ONLY)]
        for i in range(0, len(ids), 100):
            for r in _pages(client.search_runs, ids[i:i + 100], "attributes.status = 'RUNNING'"):
                owners = r.data.tags.get(OWNERS_TAG, "").split()
                if owners and not any(_owner_alive(o) for o in owners):
                    client.set_terminated(r.info.run_id, status="KILLED")
                    marked.append(r.info.run_id)
    if marked:
        log.info("MLflow: %d RUNNING run(s) of a launch that is gone marked KILLED: %s", len(marked), " ".join(marked))
    return marked


def _pages(search, *args, **kwargs):
    token = None
    while True:
        page = search(*args, page_token=token, **kwargs)
        yield from page
        token = page.token
        if not token:
            return


class Tracker:
    def __init__(self, experiment: str = "combou", uri: Optional[str] = None, create: bool = True):
        self.uri = uri or tracking_uri()
        self.experiment = experiment
        # Two launches on one sqlite store would race on its schema migration and on creating the
        # experiment: the first use of the store is serialized across processes.
        with _store_lock(self.uri):
            self.client = _client(self.uri)
            exp = self.client.get_experiment_by_name(experiment)
            if exp is None and not create:
                raise CombouError(f"no MLflow experiment {experiment!r} in {self.uri}")
            if exp is None:
                artifact_root = None
                if self.uri.startswith("sqlite:"):  # keep artifacts beside the database, not in the cwd
                    artifact_root = (Path(self.uri.removeprefix("sqlite:///")).parent / "mlartifacts").as_uri()
                self.experiment_id = self.client.create_experiment(experiment, artifact_location=artifact_root)
            else:
                self.experiment_id = exp.experiment_id

    # --- runs ------------------------------------------------------------------------------------
    def start_parent(self, name: str, params: dict[str, Any], tags: dict[str, str]) -> str:
        run = self.client.create_run(self.experiment_id, run_name=name, tags={
            **tags, "combou.role": "grid", OWNERS_TAG: _owner()})
        lifecycle.track_run(run.info.run_id, self.uri)
        self.log_params(run.info.run_id, params)
        return run.info.run_id

    def child(self, parent_id: str, run_name: str, identity: str, params: dict[str, Any], tags: dict[str, str]) -> str:
        """A child run for `identity` (the run's train_combo key). An unfinished child with the same
        identity (a killed or crashed launch, or a launch of the same grid running now) is continued,
        not duplicated: looked up and created under the store lock, so two launches cannot both
        create it."""
        with self.exclusive():
            found = self.client.search_runs(
                [self.experiment_id], filter_string=f"tags.`combou.identity` = '{identity}'",
                max_results=20, order_by=["attributes.start_time DESC"])
            for r in found:
                if r.info.status in ("RUNNING", "FAILED", "KILLED"):
                    self.set_tag(r.info.run_id, "mlflow.parentRunId", parent_id)
                    owners = r.data.tags.get(OWNERS_TAG, "") if r.info.status == "RUNNING" else ""
                    self.set_tag(r.info.run_id, OWNERS_TAG, _add_owner(owners))
                    self.client.update_run(r.info.run_id, status="RUNNING")
                    lifecycle.track_run(r.info.run_id, self.uri)
                    return r.info.run_id
            run = self.client.create_run(self.experiment_id, run_name=run_name, tags={
                **tags, "mlflow.parentRunId": parent_id, "combou.identity": identity, "combou.role": "run",
                OWNERS_TAG: _owner()})
        lifecycle.track_run(run.info.run_id, self.uri)
        self.log_params(run.info.run_id, params)
        return run.info.run_id

    def exclusive(self):
        """Hold the store against other launches (a sqlite store; nothing for a server): two grids
        started together on one home share their child runs, and each tags and finishes them."""
        return _store_lock(self.uri)

    def set_tag(self, run_id: str, key: str, value: str) -> None:
        """`client.set_tag`. On a run two launches share, call it under `exclusive()`: MLflow's sqlite
        store selects, then inserts, so two launches adding one new tag at once would fail on the
        UNIQUE constraint (2 of 40 launches of the concurrency pair did, before every such call was
        put under the lock)."""
        self.client.set_tag(run_id, key, value)

    def finish(self, run_id: str, status: str = "FINISHED") -> None:
        self.client.set_terminated(run_id, status=status)
        lifecycle.untrack_run(run_id)

    # --- data ------------------------------------------------------------------------------------
    def log_params(self, run_id: str, params: dict[str, Any]) -> None:
        from mlflow.entities import Param

        items = [Param(k, str(v)[:MAX_PARAM_LEN]) for k, v in sorted(params.items())]
        for i in range(0, len(items), 100):
            self.client.log_batch(run_id, params=items[i:i + 100])

    def last_step(self, run_id: str, key: str = "epoch") -> int:
        m = self.client.get_run(run_id).data.metrics
        return int(m[key]) if key in m else 0

    def log_history(self, run_id: str, history: Iterable[dict], step_key: str = "epoch",
                    marker: Optional[str] = None) -> int:
        """Log per-epoch dicts (step = their `epoch`) after the last one logged under `marker`
        (default: the step key itself); returns the number of epochs logged."""
        from mlflow.entities import Metric

        marker = marker or step_key
        done = self.last_step(run_id, marker)
        now = int(time.time() * 1000)
        metrics, n = [], 0
        for rec in history:
            step = int(rec[step_key])
            if step <= done:
                continue
            n += 1
            for k, v in rec.items():
                if isinstance(v, (int, float)) and math.isfinite(v) and k != step_key:
                    metrics.append(Metric(k, float(v), now, step))
            metrics.append(Metric(marker, float(step), now, step))  # written last: the resume marker
        for i in range(0, len(metrics), 1000):
            self.client.log_batch(run_id, metrics=metrics[i:i + 1000])
        return n

    def log_metrics(self, run_id: str, metrics: dict[str, float], step: int = 0) -> None:
        from mlflow.entities import Metric

        now = int(time.time() * 1000)
        items = [Metric(k, float(v), now, step) for k, v in metrics.items()
                 if isinstance(v, (int, float)) and math.isfinite(v)]
        if items:
            self.client.log_batch(run_id, metrics=items)

    def log_artifact(self, run_id: str, path: str | Path, artifact_path: Optional[str] = None) -> None:
        self.client.log_artifact(run_id, str(path), artifact_path)


class EpochLogger:
    """Buffers a stage's per-epoch metrics and logs them in batches (every `every` epochs or `seconds`)."""

    def __init__(self, uri: str, experiment: str, run_id: str, every: Optional[int] = None, seconds: float = 30.0):
        self.tracker = Tracker(experiment, uri)
        # COMBOU_MLFLOW_BATCH_EPOCHS: epochs per logging batch (default 10).
        every = every or int(os.environ.get("COMBOU_MLFLOW_BATCH_EPOCHS", "10"))
        self.run_id, self.every, self.seconds = run_id, every, seconds
        self.pending: list[dict] = []
        self.last_flush = time.time()

    def __call__(self, stage: str, metrics: dict) -> None:
        if stage != "train_combo" or "epoch" not in metrics:
            return
        self.pending.append(metrics)
        if len(self.pending) >= self.every or time.time() - self.last_flush > self.seconds:
            self.flush()

    def flush(self) -> None:
        if self.pending:
            self.tracker.log_history(self.run_id, self.pending)
            self.pending = []
        self.last_flush = time.time()
