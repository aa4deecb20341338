"""The `data` and `expert` sub-commands, driven through a parser built here (as the main CLI does)."""

import argparse
import json

import h5py
import pytest

import pipeline.expert as expert_mod
from combou_core.errors import CombouError
from pipeline.datacli import register
from pipeline.dataset import DataError, load_dataset_artifact
from pipeline.generate import generate_random
from pipeline.store import ArtifactStore


@pytest.fixture
def home(tmp_path, monkeypatch):
    d = tmp_path / "home"
    monkeypatch.setenv("COMBOU_HOME", str(d))
    return d


def run(argv, capsys) -> list[str]:
    p = argparse.ArgumentParser(prog="combou")
    register(p.add_subparsers())
    args = p.parse_args(argv)
    assert args.func(args) == 0
    return capsys.readouterr().out.strip().splitlines()


def write_d4rl(path, n=400):
    ds = generate_random("hopper", n, seed=5, progress=False)
    with h5py.File(path, "w") as f:
        for k, v in ds.arrays().items():
            f[k] = v
    return ds


def test_generate_list_show_and_reuse(home, capsys):
    out = run(["data", "generate", "--env", "hopper", "--kind", "random", "--n", "2000", "--seed", "0"], capsys)
    key = out[-1]
    ds = load_dataset_artifact(ArtifactStore(), key)
    assert len(ds) == 2000 and ds.source == "random" and ds.env_id == "Hopper-v5"
    again = run(["data", "generate", "--env", "hopper", "--kind", "random", "--n", "2000"], capsys)
    assert again[-1] == key and any("reusing" in line for line in again)
    listed = run(["data", "list"], capsys)
    assert len(listed) == 1
    assert listed[0].split()[:4] == [key, "hopper-random-2000-s0", "Hopper-v5", "2000"]
    assert "with rewards" in listed[0]
    info = json.loads("\n".join(run(["data", "show", key[:8], "--json"], capsys)))
    for k in ("transitions", "episodes", "has_rewards", "obs_dim", "act_dim", "return_mean", "return_std",
              "return_min", "return_max", "source"):
        assert k in info
    assert info["id"] == key and info["transitions"] == 2000 and info["has_rewards"] is True
    text = run(["data", "show", key], capsys)
    assert f"id: {key}" in text


def test_import_d4rl_and_minari_id(home, tmp_path, capsys, monkeypatch):
    write_d4rl(tmp_path / "h.hdf5")
    key = run(["data", "import", str(tmp_path / "h.hdf5"), "--format", "d4rl", "--env", "hopper", "--n", "300"],
              capsys)[-1]
    ds = load_dataset_artifact(ArtifactStore(), key)
    assert len(ds) == 300 and ds.source == "d4rl:h.hdf5"
    # A Minari directory found by id under MINARI_DATASETS_PATH.
    root = tmp_path / "minari" / "mujoco" / "hopper" / "tiny-v0" / "data"
    root.mkdir(parents=True)
    src = ds
    with h5py.File(root / "main_data.hdf5", "w") as f:
        g = f.create_group("episode_0")
        g["observations"] = src.observations[:11]
        g["actions"], g["rewards"] = src.actions[:10], src.rewards[:10]
        g["terminations"], g["truncations"] = [False] * 10, [False] * 9 + [True]
    (root / "metadata.json").write_text(json.dumps({"dataset_id": "mujoco/hopper/tiny-v0",
                                                   "env_spec": json.dumps({"id": "Hopper-v5"})}))
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    mkey = run(["data", "import", "mujoco/hopper/tiny-v0", "--format", "minari"], capsys)[-1]
    m = load_dataset_artifact(ArtifactStore(), mkey)
    assert len(m) == 10 and m.source == "minari:mujoco/hopper/tiny-v0" and m.timeouts[-1]
    assert len(run(["data", "list"], capsys)) == 2


def test_user_errors(home, tmp_path, capsys):
    p = argparse.ArgumentParser()
    register(p.add_subparsers())

    def call(argv):
        args = p.parse_args(argv)
        return args.func(args)

    with pytest.raises(DataError, match=r"^dataset 'nope': no dataset artifact matches 'nope'"):
        call(["data", "show", "nope"])
    write_d4rl(tmp_path / "h.hdf5")
    with pytest.raises(DataError, match=r"^h\.hdf5: --env is required for D4RL files$"):
        call(["data", "import", str(tmp_path / "h.hdf5"), "--format", "d4rl"])
    with pytest.raises(DataError, match=r"^h\.hdf5 has 400 transitions, 500 asked$"):
        call(["data", "import", str(tmp_path / "h.hdf5"), "--format", "d4rl", "--env", "hopper", "--n", "500"])
    with pytest.raises(DataError, match=r"Minari dataset 'mujoco/none-v0' not found"):
        call(["data", "import", "mujoco/none-v0", "--format", "minari"])
    with pytest.raises(CombouError, match=r"unknown env 'cheetah'"):
        call(["data", "generate", "--env", "cheetah", "--kind", "random", "--n", "10"])
    with pytest.raises(CombouError, match=r"no expert for"):
        call(["data", "generate", "--env", "hopper", "--kind", "expert", "--n", "10", "--expert-dir",
              str(tmp_path / "none")])
    assert [f for f in home.rglob("*") if f.is_file()] == []  # nothing stored, no temp files


def test_expert_train_uses_scratch_checkpoint(home, tmp_path, capsys, monkeypatch):
    calls = []

    def fake_train(env, steps, out_dir, checkpoint, seed=0, **kw):
        calls.append((env, steps, out_dir, checkpoint, seed))
        return {"eval_return": 1.0, "sampled_return": 2.0}

    monkeypatch.setattr(expert_mod, "train_expert", fake_train)
    run(["expert", "train", "--env", "hopper", "--steps", "123", "--seed", "3", "--out", str(tmp_path / "x")], capsys)
    env, steps, out_dir, ckpt, seed = calls[0]
    assert (env, steps, out_dir, seed) == ("Hopper-v5", 123, tmp_path / "x", 3)
    assert ckpt.parent == home / "scratch" / "expert" / "hopper-s3" and ckpt.parent.is_dir()
    run(["expert", "train", "--env", "walker2d"], capsys)
    assert calls[1][2] == expert_mod.SHIPPED_DIR and calls[1][1] == 1_000_000
