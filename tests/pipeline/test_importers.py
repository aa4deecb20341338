"""D4RL and Minari layouts, built here from real Hopper rollouts, import with the right rows."""

import json

import h5py
import numpy as np
import pytest

from pipeline.dataset import Dataset, episode_bounds
from pipeline.generate import generate_random
from pipeline.importers import import_d4rl, import_minari


@pytest.fixture(scope="module")
def source() -> Dataset:
    """Random Hopper data where every 5th episode end is turned into a timeout (as D4RL's time limit)."""
    ds = generate_random("hopper", 1000, seed=0, progress=False)
    ends = np.flatnonzero(ds.terminals)
    ds.timeouts[ends[::5]] = True
    ds.terminals[ends[::5]] = False
    return ds


def write_d4rl(ds: Dataset, path, next_obs: bool = True) -> None:
    with h5py.File(path, "w") as f:
        for k in ("observations", "actions", "rewards", "terminals", "timeouts"):
            f[k] = getattr(ds, k)
        if next_obs:
            f["next_observations"] = ds.next_observations
        f["infos/qpos"] = np.zeros((len(ds), 6))
        f["metadata/algorithm"] = "SAC"
        f["metadata/iteration"] = 7
        f["metadata/policy/fc0/weight"] = np.zeros((4, 4))
        f.attrs["note"] = "built by a test"


def write_minari(ds: Dataset, root, dataset_id: str = "mujoco/hopper/test-v0") -> list[tuple[int, int]]:
    """The complete episodes of `ds` as a Minari dataset; returns their (start, end) rows."""
    starts, ends, complete = episode_bounds(ds.terminals, ds.timeouts)
    eps = [(int(s), int(e)) for s, e, c in zip(starts, ends, complete) if c]
    (root / "data").mkdir(parents=True)
    with h5py.File(root / "data" / "main_data.hdf5", "w") as f:
        for i, (s, e) in enumerate(eps):
            g = f.create_group(f"episode_{i}")
            g.attrs.update(id=i, seed=0, total_steps=e - s)
            g["observations"] = np.concatenate([ds.observations[s:e], ds.next_observations[e - 1:e]])
            g["actions"] = ds.actions[s:e]
            g["rewards"] = ds.rewards[s:e]
            g["terminations"] = ds.terminals[s:e]
            g["truncations"] = ds.timeouts[s:e]
    meta = {"dataset_id": dataset_id, "total_episodes": len(eps), "total_steps": sum(e - s for s, e in eps),
            "env_spec": json.dumps({"id": "Hopper-v5", "max_episode_steps": 1000}), "ref_min_score": -20.0}
    (root / "data" / "metadata.json").write_text(json.dumps(meta))
    return eps


def test_d4rl_with_next_observations(source, tmp_path):
    write_d4rl(source, tmp_path / "hopper.hdf5")
    ds = import_d4rl(tmp_path / "hopper.hdf5", "hopper")
    assert len(ds) == len(source) and ds.source == "d4rl:hopper.hdf5" and ds.role == "labeled"
    for k in ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts"):
        assert np.array_equal(getattr(ds, k), getattr(source, k)), k
    assert ds.summary()["episodes"] == source.summary()["episodes"]
    assert ds.timeouts.sum() > 0 and ds.terminals.sum() > 0
    meta = ds.provenance["metadata"]
    assert meta["metadata/algorithm"] == "SAC" and meta["metadata/iteration"] == 7 and meta["note"] == "built by a test"
    assert not any("weight" in k for k in meta)  # arrays are not provenance
    assert not ds.provenance["rebuilt_next_observations"]


def test_d4rl_without_next_observations(source, tmp_path):
    write_d4rl(source, tmp_path / "old.hdf5", next_obs=False)
    ds = import_d4rl(tmp_path / "old.hdf5", "hopper")
    done = source.terminals | source.timeouts
    keep = ~done
    keep[-1] = False  # the last row has no successor
    assert len(ds) == keep.sum() and ds.provenance["dropped_rows"] == (~keep).sum()
    assert ds.provenance["rebuilt_next_observations"]
    # Rebuilt next obs equal the true ones; no transition points into the next episode.
    assert np.array_equal(ds.next_observations, source.next_observations[keep])
    assert np.array_equal(ds.observations, source.observations[keep])
    # Each episode ends where its last rebuildable step is: marked as a timeout, never merged.
    starts, ends, _ = episode_bounds(source.terminals, source.timeouts)
    lengths = ends - starts
    assert ds.summary()["episodes"] == int((lengths > 1).sum())
    assert not ds.terminals.any()


def test_d4rl_subsampling(source, tmp_path):
    write_d4rl(source, tmp_path / "hopper.hdf5")
    first = import_d4rl(tmp_path / "hopper.hdf5", "hopper", n=300)
    assert np.array_equal(first.observations, source.observations[:300])
    w = import_d4rl(tmp_path / "hopper.hdf5", "hopper", n=300, whole_episodes=True, seed=1)
    assert len(w) == 300 and w.provenance["whole_episodes"]
    _, _, complete = episode_bounds(w.terminals, w.timeouts)
    assert complete[:-1].all()
    w2 = import_d4rl(tmp_path / "hopper.hdf5", "hopper", n=300, whole_episodes=True, seed=1)
    assert np.array_equal(w.observations, w2.observations)


def _check_minari(ds: Dataset, source: Dataset, eps) -> None:
    rows = np.concatenate([np.arange(s, e) for s, e in eps])
    assert len(ds) == len(rows) and ds.summary()["episodes"] == len(eps) > 10
    for k in ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts"):
        assert np.array_equal(getattr(ds, k), getattr(source, k)[rows]), k


def test_minari_by_path(source, tmp_path):
    root = tmp_path / "test-v0"
    eps = write_minari(source, root)
    ds = import_minari(root)  # env from metadata.json
    assert ds.env_id == "Hopper-v5" and ds.source == "minari:mujoco/hopper/test-v0"
    _check_minari(ds, source, eps)  # also checks episode_10 sorts after episode_9


def test_minari_by_id(source, tmp_path, monkeypatch):
    root = tmp_path / "datasets"
    eps = write_minari(source, root / "mujoco" / "hopper" / "test-v0")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    monkeypatch.chdir(tmp_path)
    ds = import_minari("mujoco/hopper/test-v0", env="hopper")
    _check_minari(ds, source, eps)
    sub = import_minari("mujoco/hopper/test-v0", n=100, whole_episodes=True, seed=0)
    assert len(sub) == 100
