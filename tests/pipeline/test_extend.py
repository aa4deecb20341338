"""A run as the prefix of a longer one: extending a finished run with a larger `combo.epochs` (the same
schedule) ends exactly where a run trained straight to that budget ends, computing only the new
epochs, also when the extension is killed and rerun; any other change is a run of its own."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from combou_core.variants import VARIANTS
from pipeline.config import load_config
from pipeline.extend import finished_prefix
from pipeline.plan import plan_run
from pipeline.runner import run_plan
from pipeline.stages import StageContext
from pipeline.store import ArtifactStore

ROOT = Path(__file__).resolve().parents[2]
BASE = ("combo.checkpoint_every=1", "combo.steps_per_epoch=40", "combo.schedule_epochs=4", "combo.eval_every=1")

SCRIPT = """
import json, sys
from combou_core.variants import VARIANTS
from pipeline.config import load_config
from pipeline.plan import plan_run
from pipeline.runner import run_plan
from pipeline.stages import StageContext
from pipeline.store import ArtifactStore
store = ArtifactStore()
calls = plan_run(load_config("smoke", overrides=tuple(json.loads(sys.argv[1]))), "hopper", VARIANTS["b1"], 0, store)
run_plan([calls["train_combo"]], StageContext(store, progress=False))
"""


def _calls(home: Path, epochs: int, *extra: str):
    store = ArtifactStore(home)
    return store, plan_run(load_config("smoke", overrides=BASE + (f"combo.epochs={epochs}",) + extra), "hopper",
                           VARIANTS["b1"], 0, store)


def _train(home: Path, epochs: int, *extra: str):
    store, calls = _calls(home, epochs, *extra)
    run_plan([calls["train_combo"]], StageContext(store, progress=False))
    art = store.get("train_combo", calls["train_combo"].key)
    return art, json.loads(art.file("history.json").read_text())


def _strip(history):
    return [{k: v for k, v in h.items() if not k.startswith("time/")} for h in history]


def _same_params(a, b) -> None:
    pa, pb = torch.load(a.file("agent.pt"), weights_only=True), torch.load(b.file("agent.pt"), weights_only=True)
    assert pa.keys() == pb.keys()
    for k in pa:
        assert torch.equal(pa[k], pb[k]), k


@pytest.fixture(scope="module")
def straight(tmp_path_factory):
    """A run trained straight to 4 epochs with schedule_epochs = 4, in a home of its own."""
    return _train(tmp_path_factory.mktemp("straight"), 4)


def test_extending_a_2_epoch_run_to_4_equals_the_straight_4_epoch_run(straight, tmp_path):
    home = tmp_path / "h"
    short, short_hist = _train(home, 2)
    assert [h["epoch"] for h in short_hist] == [1, 2]
    store, calls = _calls(home, 4)
    assert finished_prefix(store, "train_combo", calls["train_combo"].config,
                           {n: c.key for n, c in calls["train_combo"].inputs}).key == short.key
    long, long_hist = _train(home, 4)
    assert long.key != short.key and long.key == straight[0].key  # the key of the straight run
    assert _strip(long_hist) == _strip(straight[1])
    _same_params(long, straight[0])
    # Only epochs 3 and 4 were computed: the first two are the prefix's, wall-clock timings included.
    assert [h["time/epoch_s"] for h in long_hist[:2]] == [h["time/epoch_s"] for h in short_hist]
    assert [h["time/epoch_s"] for h in long_hist[2:]] != [h["time/epoch_s"] for h in straight[1][2:]]


def test_an_extension_killed_midway_resumes_and_still_matches(straight, tmp_path):
    home = tmp_path / "h"
    _train(home, 2)
    store, calls = _calls(home, 4)
    scratch = home / "scratch" / "train_combo" / calls["train_combo"].key
    env = {**os.environ, "COMBOU_HOME": str(home), "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1",
           "COMBOU_HOLD_AFTER_EPOCH": "3"}
    overrides = json.dumps(BASE + ("combo.epochs=4",))
    proc = subprocess.Popen([sys.executable, "-c", SCRIPT, overrides], env=env, cwd=tmp_path)
    deadline = time.time() + 300
    while not (scratch / "held").exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    assert (scratch / "held").exists(), "the extension did not reach epoch 3"
    proc.send_signal(signal.SIGKILL)
    proc.wait(30)
    assert store.get("train_combo", calls["train_combo"].key) is None
    assert int(torch.load(scratch / "checkpoint.pt", weights_only=True)["epoch"]) == 3
    long, long_hist = _train(home, 4)
    assert _strip(long_hist) == _strip(straight[1])
    _same_params(long, straight[0])


def test_a_run_with_other_settings_or_another_schedule_is_not_extended(tmp_path):
    home = tmp_path / "h"
    _train(home, 2)
    for extra in (("combo.cql_weight=1.0",), ("combo.schedule_epochs=8",)):
        store, calls = _calls(home, 4, *extra)
        c = calls["train_combo"]
        assert finished_prefix(store, "train_combo", c.config, {n: i.key for n, i in c.inputs}) is None, extra
    # Without schedule_epochs each run anneals over its own epochs: a 2-epoch run is no prefix of a 4.
    store = ArtifactStore(home)
    plain = lambda e: plan_run(load_config("smoke", overrides=(f"combo.epochs={e}",)), "hopper",  # noqa: E731
                               VARIANTS["b1"], 0, store)["train_combo"]
    run_plan([plain(2)], StageContext(store, progress=False))
    c = plain(4)
    assert finished_prefix(store, "train_combo", c.config, {n: i.key for n, i in c.inputs}) is None
