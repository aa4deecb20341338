"""The HDF5 format, episode helpers, subsetting and the store round trip."""

import h5py
import numpy as np
import pytest

from pipeline.dataset import (ARRAY_KEYS, Dataset, episode_bounds, episode_returns, load_dataset_artifact,
                              read_dataset, save_dataset_artifact, take, write_dataset)
from pipeline.generate import generate_random
from pipeline.store import ArtifactStore

SUMMARY_KEYS = {"transitions", "episodes", "has_rewards", "obs_dim", "act_dim", "return_mean", "return_std",
                "return_min", "return_max", "episode_length_mean", "source", "env_id", "role"}


@pytest.fixture(scope="module")
def random_ds() -> Dataset:
    return generate_random("hopper", 2000, seed=0, progress=False)


def _same(a: Dataset, b: Dataset) -> None:
    for k in ARRAY_KEYS:
        x, y = getattr(a, k), getattr(b, k)
        assert (x is None) == (y is None), k
        if x is not None:
            assert x.dtype == y.dtype and np.array_equal(x, y), k


def test_round_trip_is_identical(random_ds, tmp_path):
    path = write_dataset(random_ds, tmp_path / "data.h5")
    back = read_dataset(path)
    _same(random_ds, back)
    assert (back.env_id, back.role, back.source) == ("Hopper-v5", "labeled", "random")
    assert back.provenance == random_ds.provenance and back.episode_stats == random_ds.episode_stats
    assert back.observations.dtype == np.float32 and back.terminals.dtype == bool
    assert [p.name for p in tmp_path.iterdir()] == ["data.h5"]  # no temp file left
    with h5py.File(path, "r") as f:
        assert f.attrs["schema_version"] == 1
        assert set(f.keys()) == set(ARRAY_KEYS)


def test_unlabeled_file_has_no_rewards_key(random_ds, tmp_path):
    u = random_ds.without_rewards()
    assert u.role == "unlabeled" and u.rewards is None
    write_dataset(u, tmp_path / "u.h5")
    with h5py.File(tmp_path / "u.h5", "r") as f:
        assert "rewards" not in f and f.attrs["role"] == "unlabeled"
    back = read_dataset(tmp_path / "u.h5")
    assert back.rewards is None and not back.summary()["has_rewards"]
    assert back.summary()["return_mean"] is None
    _same(u, back)


def test_episodes_split_on_terminals_or_timeouts():
    term = np.array([0, 0, 1, 0, 0, 0, 0, 0], bool)
    tout = np.array([0, 0, 0, 0, 1, 0, 0, 0], bool)
    starts, ends, complete = episode_bounds(term, tout)
    assert starts.tolist() == [0, 3, 5] and ends.tolist() == [3, 5, 8]
    assert complete.tolist() == [True, True, False]  # the last one is cut off
    ds = Dataset(np.zeros((8, 11)), np.zeros((8, 3)), np.arange(8.0), np.zeros((8, 11)), term, tout, "Hopper-v5")
    assert episode_returns(ds).tolist() == [3.0, 7.0]
    assert episode_returns(ds, include_partial=True).tolist() == [3.0, 7.0, 18.0]
    s = ds.summary()
    assert s["episodes"] == 3 and s["complete_episodes"] == 2 and s["episode_length_mean"] == 2.5
    assert s["return_mean"] == 5.0 and s["return_min"] == 3.0 and s["return_max"] == 7.0


def test_summary_keys(random_ds):
    s = random_ds.summary()
    assert SUMMARY_KEYS <= set(s)
    assert s["transitions"] == 2000 and s["obs_dim"] == 11 and s["act_dim"] == 3 and s["has_rewards"]


def test_subset_marks_cuts_as_timeouts(random_ds):
    starts, ends, _ = episode_bounds(random_ds.terminals, random_ds.timeouts)
    # Two rows from the middle of two different episodes: the first must end its episode.
    a, b = starts[0] + 1, starts[3] + 1
    sub = random_ds.subset([a, b])
    assert sub.timeouts.tolist() == [True, False]
    assert np.array_equal(sub.next_observations[0], random_ds.next_observations[a])


def test_take_first_and_whole_episodes(random_ds):
    first = take(random_ds, 500)
    assert len(first) == 500 and np.array_equal(first.observations, random_ds.observations[:500])
    w1, w2 = take(random_ds, 500, whole_episodes=True, seed=3), take(random_ds, 500, whole_episodes=True, seed=3)
    _same(w1, w2)
    assert len(w1) == 500
    assert not np.array_equal(w1.observations, first.observations)
    # Every episode but the last is whole, and each row's next obs is still its own.
    _, _, complete = episode_bounds(w1.terminals, w1.timeouts)
    assert complete[:-1].all()
    src = {r.tobytes(): i for i, r in enumerate(random_ds.observations)}
    rows = [src[r.tobytes()] for r in w1.observations]
    assert np.array_equal(w1.next_observations, random_ds.next_observations[rows])


def test_store_round_trip(random_ds, tmp_path):
    store = ArtifactStore(tmp_path / "home")
    config = {"env": "Hopper-v5", "kind": "random", "n": 2000, "seed": 0}
    key = save_dataset_artifact(store, random_ds, config)
    art = store.get("dataset", key)
    assert art.manifest["name"] == "hopper-random-2000-s0"
    assert art.metrics["transitions"] == 2000 and (art.path / "data.h5").is_file()
    _same(load_dataset_artifact(store, key[:6]), random_ds)
    assert save_dataset_artifact(store, random_ds, config) == key  # same config, same artifact
