"""Videos and re-evaluation of a stored policy (`combou render`, `combou evaluate`, the render stage),
on one smoke-profile run with `render.enabled` made once for the module."""

import ctypes.util
import math
import os
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import imageio.v2 as imageio
import imageio.v3 as iio
import numpy as np
import pytest

from combou_core.evaluation import evaluate
from combou_core.variants import VARIANTS
from combou_core.video import GIF_FPS, GIF_WIDTH
from flows.cli import main
from flows.flows import grid
from flows.tracking import Tracker
from pipeline.config import load_config
from pipeline.plan import final_eval_seed, plan_run
from pipeline.stages import load_policy
from pipeline.store import ArtifactStore

NAME = "t-video"
ENV = "Hopper-v5"


@pytest.fixture(scope="module")
def run():
    cfg = load_config("smoke", overrides=("render.enabled=true",))
    out = grid(cfg, [ENV], ["b1"], [0], name=NAME, progress=False)
    assert not out.failed, [r.error for r in out.failed]
    calls = plan_run(cfg, ENV, VARIANTS["b1"], 0, ArtifactStore())
    store = ArtifactStore()
    return {"run_id": out.runs[0].run_id, "parent": out.parent_run_id, "calls": calls,
            "policy": store.get("train_combo", calls["train_combo"].key).file("policy.pt")}


def _actor(run):
    return load_policy(run["policy"], ENV)


def _frames(path: Path) -> list[np.ndarray]:
    with imageio.get_reader(path, format="FFMPEG") as r:
        return [f for f in r]  # not list(r): its length hint is a guess from the duration


def _render_size() -> tuple[int, int, int]:
    env = gym.make(ENV, render_mode="rgb_array")
    env.reset(seed=0)
    shape = env.render().shape
    env.close()
    return shape


def _stride() -> int:
    return max(1, round(gym.make(ENV).metadata["render_fps"] / GIF_FPS))


def _written(home: Path) -> list[Path]:
    """What the commands could write: artifacts, videos, MLflow's artifact files, reports (not the
    databases' own journal files, nor the Prefect server's)."""
    return sorted(p for d in ("artifacts", "videos", "mlartifacts", "reports", "scratch") for p in (home / d).rglob("*"))


def _run_state(run_id: str) -> tuple:
    tr = Tracker.of_runs()
    r = tr.client.get_run(run_id)
    arts = sorted(a.path for a in tr.client.list_artifacts(run_id, "videos"))
    return dict(r.data.metrics), dict(r.data.tags), arts


def test_render_stage_adds_its_own_key_and_changes_no_other(run):
    for profile in ("study", "smoke"):
        off = plan_run(load_config(profile), ENV, VARIANTS["v3"], 1, ArtifactStore())
        on = plan_run(load_config(profile, overrides=("render.enabled=true", "render.episodes=2")), ENV,
                      VARIANTS["v3"], 1, ArtifactStore())
        assert "render" not in off and set(on) == set(off) | {"render"}
        assert {s: c.key for s, c in off.items()} == {s: c.key for s, c in on.items() if s != "render"}
        assert on["render"].config == {"env": ENV, "episodes": 2, "seed": final_eval_seed(1)}


def test_grid_renders_the_final_policy_and_logs_the_video(run):
    art = ArtifactStore().get("render", run["calls"]["render"].key)
    assert art is not None
    mp4, gif = art.file("policy-seed1000000-ep1.mp4"), art.file("policy-seed1000000-ep1.gif")
    frames = _frames(mp4)
    # The video is the final evaluation's first episode: one frame after the reset, one per step.
    length = evaluate(_actor(run), ENV, 1, seed=final_eval_seed(0))["eval/length"]
    assert len(frames) == length + 1
    assert {f.shape for f in frames} == {_render_size()}
    assert iio.imread(gif, index=None).shape[0] == math.ceil((length + 1) / _stride())
    _, _, logged = _run_state(run["run_id"])
    assert {"videos/policy-seed1000000-ep1.mp4", "videos/policy-seed1000000-ep1.gif"} <= set(logged)


def test_report_embeds_each_runs_gif(run, tmp_path):
    from flows.report import write_report

    md, _ = write_report(NAME, out_dir=str(tmp_path))
    assert "## Policies" in md and "![hopper-b1-s0](videos/hopper-b1-s0.gif)" in md
    assert (tmp_path / "report.md").read_text() == md
    gif = iio.imread(tmp_path / "videos" / "hopper-b1-s0.gif", index=None)
    assert gif.shape[2] == GIF_WIDTH and (tmp_path / "videos" / "hopper-b1-s0.gif").read_bytes()[:6] == b"GIF89a"


def test_render_command_writes_the_episodes_it_was_asked_for(run, tmp_path, capsys):
    out = tmp_path / "v" / "walk.mp4"
    assert main(["render", run["run_id"], "--episodes", "2", "--seed", "3", "--out", str(out)]) == 0
    lengths = [evaluate(_actor(run), ENV, 1, seed=3 + i)["eval/length"] for i in range(2)]
    frames = _frames(out)
    assert len(frames) == sum(n + 1 for n in lengths)
    assert {f.shape for f in frames} == {_render_size()}
    gif = iio.imread(out.with_suffix(".gif"), index=None)
    assert gif.shape[0] == sum(math.ceil((n + 1) / _stride()) for n in lengths)
    assert gif.shape[2] == GIF_WIDTH
    printed = capsys.readouterr().out
    assert f"{len(frames)} frames 480x480" in printed and f"logged to MLflow run {run['run_id']}" in printed
    _, _, logged = _run_state(run["run_id"])
    assert {"videos/walk.mp4", "videos/walk.gif"} <= set(logged)
    assert not list(out.parent.glob(".*partial*"))


def test_reevaluation_equals_a_direct_evaluation_and_logs_each_one(run, capsys):
    tr = Tracker.of_runs()
    rid = run["run_id"]
    assert main(["evaluate", rid, "--episodes", "3", "--seed", "7"]) == 0
    direct = evaluate(_actor(run), ENV, 3, seed=7)
    m = tr.client.get_run(rid).data.metrics
    assert m["reeval/return_mean"] == direct["eval/return"]
    assert m["reeval/return_std"] == direct["eval/return_std"]
    assert m["reeval/normalized_score_mean"] == direct["eval/normalized_score"]
    assert m["reeval/normalized_score_std"] == direct["eval/normalized_score_std"]
    out = capsys.readouterr().out
    assert f"return {direct['eval/return']:.2f} ± {direct['eval/return_std']:.2f}" in out
    assert f"normalized score {direct['eval/normalized_score']:.2f} ± {direct['eval/normalized_score_std']:.2f}" in out

    # By ENV/VARIANT/SEED, default seed: the evaluate stage's own episodes, so its numbers again.
    assert main(["evaluate", "hopper/b1/0", "--name", NAME, "--episodes", "2"]) == 0
    m = tr.client.get_run(rid).data.metrics
    assert m["reeval/return_mean"] == m["final_eval/return"]
    # Each re-evaluation is one step of the reeval/* histories, its episodes and seed beside it.
    hist = {k: sorted((h.step, h.value) for h in tr.client.get_metric_history(rid, f"reeval/{k}"))
            for k in ("episodes", "seed", "return_mean")}
    assert hist["episodes"] == [(0, 3.0), (1, 2.0)]
    assert hist["seed"] == [(0, 7.0), (1, float(final_eval_seed(0)))]
    assert hist["return_mean"] == [(0, direct["eval/return"]), (1, m["final_eval/return"])]
    assert tr.client.get_run(rid).data.tags["reeval.last"] == "step 1: 2 episodes from seed 1000000"


def test_a_policy_found_only_in_the_store_is_evaluated_and_nothing_is_logged(run, capsys):
    before = _run_state(run["run_id"])
    assert main(["evaluate", "hopper/b1/0", "--name", "no-such-grid", "--episodes", "2", "--seed", "5"]) == 0
    out = capsys.readouterr().out
    direct = evaluate(_actor(run), ENV, 2, seed=5)
    assert f"return {direct['eval/return']:.2f}" in out and "nothing logged" in out
    assert _run_state(run["run_id"]) == before


def _bad_cases(run):
    rid = run["run_id"]
    return [
        (["evaluate", "0123456789abcdef0123456789abcdef"], "no MLflow run '0123456789abcdef0123456789abcdef'"),
        (["render", "not-a-run"], "no MLflow run 'not-a-run'"),
        (["evaluate", "cheetah/b1/0"], "unknown env 'cheetah'"),
        (["evaluate", "hopper/b9/0"], "unknown variant 'b9'"),
        (["render", "hopper/b1/x"], "the seed in 'hopper/b1/x' must be an integer"),
        (["evaluate", "hopper/b1"], "expected an MLflow run id or ENV/VARIANT/SEED"),
        (["evaluate", "hopper/b1/7", "--name", NAME], "no run hopper/b1/7 in MLflow experiment"),
        (["evaluate", rid, "--episodes", "0"], "--episodes must be >= 1, got 0"),
        (["render", rid, "--episodes", "-2"], "--episodes must be >= 1, got -2"),
        (["evaluate", rid, "--seed", "-1"], "--seed must be >= 0"),
        (["render", rid, "--out", "clip.avi"], "--out must name an .mp4 file"),
        (["render", rid, "--out", f"{run['policy']}/v.mp4"], "is not a writable directory"),
        (["evaluate", run["parent"]], "is a grid's parent run"),
    ]


def test_bad_input_is_one_line_exit_2_and_logs_nothing(run, home, capsys):
    before = _run_state(run["run_id"])
    files = _written(home)
    for argv, message in _bad_cases(run):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip()
        assert err.startswith("error: ") and "\n" not in err and message in err, (argv, err)
    assert _run_state(run["run_id"]) == before
    assert _written(home) == files


def test_no_offscreen_backend_is_named_before_anything_runs(run, home, monkeypatch, capsys):
    before = _run_state(run["run_id"])
    files = _written(home)
    monkeypatch.setenv("MUJOCO_GL", "glfw")
    assert main(["render", run["run_id"]]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "MUJOCO_GL=glfw cannot render offscreen" in err and "libegl1" in err
    # A grid with render.enabled stops before compute too (a new seed: nothing of it is cached).
    assert main(["run", "--env", "hopper", "--variant", "b1", "--seed", "3", "--name", "t-video-nogl",
                 "--set", "render.enabled=true", "--quiet"]) == 2
    assert "libegl1" in capsys.readouterr().err
    assert _run_state(run["run_id"]) == before and _written(home) == files


@pytest.mark.skipif(ctypes.util.find_library("OSMesa") is not None, reason="this machine has libOSMesa")
def test_a_missing_gl_library_names_its_debian_package(run, home, tmp_path):
    before = _run_state(run["run_id"])
    out = tmp_path / "x.mp4"
    env = {**os.environ, "MUJOCO_GL": "osmesa", "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    p = subprocess.run([sys.executable, "-m", "flows.cli", "render", run["run_id"], "--out", str(out)],
                       env=env, capture_output=True, text=True, timeout=300)
    err = p.stderr.strip()
    assert p.returncode == 2, err
    assert "\n" not in err and "MUJOCO_GL=osmesa" in err and "apt-get install libosmesa6" in err, err
    assert not out.exists() and not list(tmp_path.iterdir())
    assert _run_state(run["run_id"]) == before


def test_evaluate_without_a_name_looks_in_the_grid_launched_last(run, capsys):
    """`evaluate` and `render` follow `ui`'s rule for the default grid: the grid launched last."""
    from flows.tracking import grid_to_browse, last_grid

    later = f"{NAME}-later"
    cfg = load_config("smoke", overrides=("render.enabled=true",))
    out = grid(cfg, [ENV], ["b1"], [0], name=later, progress=False)  # the same run, cached, in a second grid
    assert not out.failed, [r.error for r in out.failed]
    tr = Tracker(later)
    assert last_grid(tr.client) == later == grid_to_browse(None)[0] and out.runs[0].run_id != run["run_id"]
    first = len(tr.client.get_metric_history(run["run_id"], "reeval/episodes"))
    assert main(["evaluate", "hopper/b1/0", "--episodes", "1"]) == 0
    assert tr.client.get_run(out.runs[0].run_id).data.metrics["reeval/episodes"] == 1.0  # logged to that grid's run
    assert len(tr.client.get_metric_history(run["run_id"], "reeval/episodes")) == first  # not to the first grid's
