"""Reliability of stages over the store: kill and resume, corrupt entries, divergence.

Stages run through `pipeline.runner` directly (no Prefect), in-process or in a subprocess that the
test kills with SIGKILL."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from combou_core.checkpoint import DivergenceError
from combou_core.variants import VARIANTS
from pipeline.config import load_config
from pipeline.plan import plan_run
from pipeline.runner import run_plan
from pipeline.stages import StageContext
from pipeline.store import ArtifactStore

ROOT = Path(__file__).resolve().parents[2]
OVERRIDES = ("combo.epochs=6", "combo.checkpoint_every=1", "combo.steps_per_epoch=60")

SCRIPT = """
import json, sys
from combou_core.variants import VARIANTS
from pipeline.config import load_config
from pipeline.plan import plan_run
from pipeline.runner import run_plan
from pipeline.stages import StageContext
from pipeline.store import ArtifactStore
store = ArtifactStore()
cfg = load_config("smoke", overrides=tuple(json.loads(sys.argv[1])))
calls = plan_run(cfg, "hopper", VARIANTS["b1"], 0, store)
run_plan([calls["train_combo"]], StageContext(store, progress=False))
"""


def _plan(home: Path, overrides=OVERRIDES):
    store = ArtifactStore(home)
    return store, plan_run(load_config("smoke", overrides=overrides), "hopper", VARIANTS["b1"], 0, store)


@pytest.fixture(scope="module")
def upstream(tmp_path_factory):
    """A store holding everything train_combo needs (data, split, dynamics, reward)."""
    home = tmp_path_factory.mktemp("upstream")
    store, calls = _plan(home)
    run_plan([calls["train_dynamics"], calls["train_reward"]], StageContext(store, progress=False))
    return home


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def _history(home: Path) -> list:
    store, calls = _plan(home)
    art = store.get("train_combo", calls["train_combo"].key)
    assert art is not None
    return json.loads(art.file("history.json").read_text())


def _no_partial_entry(home: Path) -> None:
    d = home / "artifacts" / "train_combo"
    entries = [p for p in d.iterdir() if not p.name.startswith(".")] if d.exists() else []
    assert entries == [], "a killed stage left a visible store entry"


def test_killed_stage_resumes_to_the_same_metrics(upstream, tmp_path):
    ref = _copy(upstream, tmp_path / "ref")
    store, calls = _plan(ref)
    run_plan([calls["train_combo"]], StageContext(store, progress=False))
    expected = _history(ref)

    home = _copy(upstream, tmp_path / "killed")
    env = {**os.environ, "COMBOU_HOME": str(home), "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    ckpt = home / "scratch" / "train_combo" / calls["train_combo"].key / "checkpoint.pt"
    proc = subprocess.Popen([sys.executable, "-c", SCRIPT, json.dumps(OVERRIDES)], env=env, cwd=tmp_path)
    deadline = time.time() + 240
    while not ckpt.exists() and proc.poll() is None and time.time() < deadline:
        _no_partial_entry(home)
        time.sleep(0.05)
    assert ckpt.exists() and proc.poll() is None, "the stage finished or failed before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait(30)
    _no_partial_entry(home)

    subprocess.run([sys.executable, "-c", SCRIPT, json.dumps(OVERRIDES)], env=env, cwd=tmp_path, check=True,
                   timeout=600)
    resumed = _history(home)
    assert [h["epoch"] for h in resumed] == list(range(1, 7))
    drop = ("time/epoch_s", "time/eval_s")
    strip = lambda hs: [{k: v for k, v in h.items() if k not in drop} for h in hs]  # noqa: E731
    assert strip(resumed) == strip(expected)
    # Once the artifact is stored, scratch keeps only the final state (for a longer run to extend).
    assert sorted(p.name for p in ckpt.parent.iterdir()) == ["checkpoint.pt"]
    assert int(torch.load(ckpt, weights_only=True)["epoch"]) == 6


def test_corrupt_entry_is_detected_and_recomputed(upstream, tmp_path):
    home = _copy(upstream, tmp_path / "corrupt")
    store, calls = _plan(home)
    art = store.get("train_reward", calls["train_reward"].key)
    model = art.file("reward.pt")
    good_size = model.stat().st_size
    with open(model, "r+b") as f:
        f.truncate(good_size // 2)
    with pytest.warns(UserWarning, match="corrupt"):
        results = run_plan([calls["train_reward"]], StageContext(store, progress=False))
    reward = [r for r in results if r.stage == "train_reward"][0]
    assert reward.cached is False
    assert store.get("train_reward", calls["train_reward"].key).file("reward.pt").stat().st_size == good_size
    assert [r.cached for r in results if r.stage != "train_reward"] == [True] * (len(results) - 1)


def test_planted_nan_stops_the_stage_with_a_named_error(upstream, tmp_path):
    home = _copy(upstream, tmp_path / "nan")
    store, calls = _plan(home, OVERRIDES + ("combo.sac.critic_lr=1e12",))
    with pytest.raises(DivergenceError, match=r"combo diverged at epoch \d+: \S+"):
        run_plan([calls["train_combo"]], StageContext(store, progress=False))
    assert store.get("train_combo", calls["train_combo"].key) is None
    _no_partial_entry(home)


def test_manifests_record_the_matmul_precision(upstream, tmp_path):
    from combou_core import precision

    home = _copy(upstream, tmp_path / "h")
    store, calls = _plan(home)
    for stage in ("dataset", "split", "train_dynamics", "train_reward"):
        assert store.get(stage, calls[stage].key).manifest["matmul_precision"] == "highest", stage
    if not precision.bf16_kernels():
        pytest.skip("no bf16 kernels: bf16 resolves to fp32 on this CPU")
    # bf16 asked for explicitly: its own key, computed in bf16, and recorded so.
    cfg = load_config("smoke", overrides=OVERRIDES + ("run.matmul_precision=bf16",))
    bf16 = plan_run(cfg, "hopper", VARIANTS["b1"], 0, store)["train_reward"]
    assert bf16.key != calls["train_reward"].key and bf16.config["matmul_precision"] == "bf16"
    ctx = StageContext(store, progress=False, matmul_precision="bf16")
    run_plan([bf16], ctx, force_keys=frozenset({bf16.key}))
    art = store.get("train_reward", bf16.key)
    assert art.manifest["matmul_precision"] == "bf16"
    assert precision.current() == "highest"  # the stage's context has ended
