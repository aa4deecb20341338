"""What the MLflow UI shows of a grid: the URL of its runs table and the saved view that URL opens.

MLflow 3.x opens an experiment on its GenAI pages unless told otherwise. What the UI that ships with
MLflow reads (checked in 3.18's JS bundle, and in headless Chromium):
  - the experiment tag `mlflow.experimentKind` = `custom_model_development` (set when the tracker
    creates the experiment): the kind MLflow's own kind selector records. On its own it does not move
    the UI off GenAI: the sidebar's GenAI / Model training switch is a per-browser setting, GenAI at
    first, so the plain experiment URL still opens "Send your first trace";
  - `workflowType=machine_learning` in the URL: the "Model training" side, the runs table;
  - a saved view (MLflow >= 3.15 "Views" menu), stored on the server as the experiment tag
    `mlflow.sharedViewState.<id>` and opened by `viewStateShareKey=<id>` in the URL. Ours selects the
    score columns, sorts by `final/normalized_score` and filters to the per-run child runs, which the
    table then lists flat instead of folded under the grid's parent run.
There is no server-side *default* view or column setting: without `viewStateShareKey` the UI shows its
built-in columns (and whatever the browser remembers), so `combou ui` prints the URL with the key.
"""

from __future__ import annotations

import json
import time
from typing import Any, Optional
from urllib.parse import urlencode

EXPERIMENT_KIND_TAG = "mlflow.experimentKind"
EXPERIMENT_KIND = "custom_model_development"
SAVED_VIEW_PREFIX = "mlflow.sharedViewState."  # the UI's prefix for saved views (experiment tags)
RUNS_VIEW_ID = "combou-runs"
RUNS_VIEW_NAME = "COMBOU runs: scores"

SCORE_METRICS = {"final/normalized_score": 190, "best/normalized_score": 190, "final/return": 120}  # column widths
RUN_TAGS = ("env", "variant", "seed")


def column(kind: str, key: str) -> str:
    """A runs-table column id as the UI writes it: metrics.`final/normalized_score`."""
    return f"{kind}.`{key}`"


def runs_view_state() -> dict[str, Any]:
    """The view: search facets (filter, sort) and table state, keys as in the UI's own saved views.
    The listed columns come first in this order (the UI's own follow), scores wide enough to read."""
    columns = [column("metrics", m) for m in SCORE_METRICS] + [column("tags", t) for t in RUN_TAGS]
    return {
        "searchFilter": "tags.`combou.role` = 'run'",  # the (env, variant, seed) runs, not the grid's parent
        "orderByKey": column("metrics", "final/normalized_score"),
        "orderByAsc": False,
        "selectedColumns": columns,
        "columnOrder": columns,
        "columnWidths": {column("metrics", m): w for m, w in SCORE_METRICS.items()},
    }


def runs_view_tag(now_ms: Optional[int] = None) -> tuple[str, str]:
    """(key, value) of the experiment tag that stores the view: the UI's saved-view envelope, whose
    `state` is the view as a JSON string (the UI also accepts it gzip-compressed; plain is readable)."""
    now_ms = int(time.time() * 1000) if now_ms is None else now_ms
    envelope = {"name": RUNS_VIEW_NAME, "createdAt": now_ms, "updatedAt": now_ms,
                "state": json.dumps(runs_view_state())}
    return SAVED_VIEW_PREFIX + RUNS_VIEW_ID, json.dumps(envelope)


def experiment_tags() -> dict[str, str]:
    """Tags a new grid experiment gets: model training, and the saved runs view."""
    key, value = runs_view_tag()
    return {EXPERIMENT_KIND_TAG: EXPERIMENT_KIND, key: value}


def base_url(host: str, port: int) -> str:
    # A server bound to every interface is browsed on loopback.
    return f"http://{'127.0.0.1' if host in ('0.0.0.0', '::', '') else host}:{port}"


def runs_url(base: str, experiment_id: Optional[str]) -> str:
    """The grid's runs table in the Model-training view, with our saved view (the UI routes after
    `#`); without an experiment, the experiment list."""
    if experiment_id is None:
        return f"{base}/#/experiments"
    query = {"workflowType": "machine_learning", "viewStateShareKey": RUNS_VIEW_ID}
    return f"{base}/#/experiments/{experiment_id}/runs?{urlencode(query)}"
