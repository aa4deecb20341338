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
import logging
import math
import os
import socket
import time
from pathlib import Path
from typing import Any, Iterable, Optional

from filelock import FileLock

from combou_core.errors import CombouError
from pipeline.store import combou_home

from . import lifecycle, mlflow_view, procs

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
    with FileLock(db.parent / ".mlflow-init.lock"):  # an OS lock: dropped if its holder dies
        yield


def _store_missing(uri: str) -> bool:
    return uri.startswith("sqlite:") and not Path(uri.removeprefix("sqlite:///")).exists()


def grid_to_browse(name: Optional[str], uri: Optional[str] = None) -> Optional[tuple[str, str]]:
    """(grid name, experiment id) that `combou ui` opens: the grid `name`, or without one the grid whose
    latest launch started last; None when the store holds no grid yet. An unknown `name` is a
    CombouError naming the grids there. The experiment gets the UI's tags if it lacks them."""
    uri = uri or tracking_uri()
    if _store_missing(uri):  # reading it would create an empty store: say so instead
        if name is not None:
            raise CombouError(f"no grid {name!r}: no tracking store at {uri} yet (run a grid first)")
        return None
    client = _client(uri)
    if name is None:
        name = last_grid(client)
        if name is None:
            return None
    exp = client.get_experiment_by_name(name)
    if exp is None or exp.lifecycle_stage != "active":
        grids = sorted(e.name for e in client.search_experiments() if e.name != "Default")
        raise CombouError(f"no grid {name!r} in {uri}: " + (f"the grids there are {', '.join(grids)}" if grids
                                                            else "it holds no grid yet"))
    tracker = Tracker(name, uri, create=False)
    tracker.ensure_ui_tags()
    return name, tracker.experiment_id


def last_grid(client) -> Optional[str]:
    """The grid launched last: the experiment of the grid run that started last (None without one).
    `combou ui`, `evaluate` and `render` use it when no --name is given."""
    exps = client.search_experiments()
    latest = client.search_runs([e.experiment_id for e in exps], filter_string="tags.`combou.role` = 'grid'",
                                order_by=["attributes.start_time DESC"], max_results=1) if exps else []
    return client.get_experiment(latest[0].info.experiment_id).name if latest else None


OWNERS_TAG = "combou.owners"


def _owner(pid: Optional[int] = None) -> str:
    """`host:pid:create time` of a launch (this process by default): a pid alone may be reused."""
    return f"{socket.gethostname()}:{procs.mark_of(pid)}"


def _owner_alive(owner: str) -> bool:
    """Whether that launch still runs (`flows.procs.same_process`). An owner on another host, or a tag
    we cannot parse, counts as alive: only this host's processes can be checked."""
    try:
        host, pid, created = owner.rsplit(":", 2)
        pid_n, created_s = int(pid), float(created)
    except ValueError:
        return True
    return host != socket.gethostname() or procs.same_process(pid_n, created_s) is not None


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
                # Tagged so that MLflow's UI opens it as model training with our saved runs view.
                self.experiment_id = self.client.create_experiment(
                    experiment, artifact_location=artifact_root, tags=mlflow_view.experiment_tags())
            else:
                self.experiment_id = exp.experiment_id

    def ensure_ui_tags(self) -> None:
        """Give an experiment made before these tags existed the experiment kind and the saved runs view
        (a kind someone chose in the UI is kept)."""
        have = self.client.get_experiment(self.experiment_id).tags
        for key, value in mlflow_view.experiment_tags().items():
            if key not in have:
                self.client.set_experiment_tag(self.experiment_id, key, value)

    # --- runs ------------------------------------------------------------------------------------
    def start_parent(self, name: str, params: dict[str, Any], tags: dict[str, str]) -> str:
        run = self.client.create_run(self.experiment_id, run_name=name, tags={
            **tags, "combou.role": "grid", OWNERS_TAG: _owner()})
        lifecycle.track_run(run.info.run_id, self.uri)
        self.log_params(run.info.run_id, params)
        return run.info.run_id

    def child(self, parent_id: str, run_name: str, identity: str, params: dict[str, Any], tags: dict[str, str]) -> str:
        """A child run for `identity` (the run's train_combo or train_bc key). An unfinished child with the same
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

    @classmethod
    def of_runs(cls, uri: Optional[str] = None) -> "Tracker":
        """A tracker that logs to existing runs by id, whatever their experiment; it creates nothing."""
        tr = cls.__new__(cls)
        tr.uri, tr.experiment, tr.experiment_id = uri or tracking_uri(), None, None
        tr.client = _client(tr.uri)
        return tr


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
        if stage not in ("train_combo", "train_bc") or "epoch" not in metrics:  # the policy stages
            return
        self.pending.append(metrics)
        if len(self.pending) >= self.every or time.time() - self.last_flush > self.seconds:
            self.flush()

    def flush(self) -> None:
        if self.pending:
            self.tracker.log_history(self.run_id, self.pending)
            self.pending = []
        self.last_flush = time.time()
