"""Each bad input fails before any compute with its own one-line message, and leaves no file behind."""

import re
from dataclasses import replace

import h5py
import numpy as np
import pytest

import pipeline.dataset as dataset_mod
from pipeline.dataset import DataError, Dataset, read_dataset, write_dataset
from pipeline.importers import import_d4rl
from pipeline.split import split_labeled, split_labeled_unlabeled

N = 50


def arrays(**changes):
    """A small valid Hopper array set (11-dim obs, 3-dim actions in [-1, 1])."""
    rng = np.random.default_rng(0)
    a = {
        "observations": rng.normal(size=(N, 11)).astype(np.float32),
        "actions": rng.uniform(-1, 1, size=(N, 3)).astype(np.float32),
        "rewards": rng.normal(size=N).astype(np.float32),
        "next_observations": rng.normal(size=(N, 11)).astype(np.float32),
        "terminals": np.zeros(N, bool),
        "timeouts": np.zeros(N, bool),
    }
    a["terminals"][9] = a["timeouts"][29] = True
    a.update(changes)
    return {k: v for k, v in a.items() if v is not None}


def valid() -> Dataset:
    return Dataset(**arrays(), env_id="Hopper-v5", source="test")


@pytest.fixture
def dirs(tmp_path):
    src, out = tmp_path / "src", tmp_path / "out"
    src.mkdir()
    out.mkdir()
    return src, out


def files(d):
    return sorted(str(p.relative_to(d)) for p in d.rglob("*"))


def import_and_write(src, out, data: dict, fname="data.h5"):
    """Write `data` in D4RL layout, import it, and write the result to out/."""
    path = src / fname
    with h5py.File(path, "w") as f:
        for k, v in data.items():
            f[k] = v
    write_dataset(import_d4rl(path, "hopper"), out / "data.h5")


def expect(out, message, fn, *args):
    """fn(*args) raises DataError whose (single-line) message matches, and out/ stays empty."""
    with pytest.raises(DataError) as e:
        fn(*args)
    msg = str(e.value)
    assert "\n" not in msg
    assert re.search(message, msg), msg
    assert files(out) == []


def test_valid_data_passes(dirs):
    src, out = dirs
    import_and_write(src, out, arrays())
    assert files(out) == ["data.h5"]


def test_missing_key(dirs):
    src, out = dirs
    expect(out, r"^data\.h5: key 'actions': missing$", import_and_write, src, out, arrays(actions=None))


def test_length_mismatch(dirs):
    src, out = dirs
    bad = arrays(rewards=np.zeros(N - 1, np.float32))
    expect(out, r"^data\.h5: key 'rewards': 49 rows, but 'observations' has 50", import_and_write, src, out, bad)


def test_non_numeric_dtype(dirs):
    src, out = dirs
    bad = arrays(actions=np.array([["a", "b", "c"]] * N, dtype=h5py.string_dtype()))
    expect(out, r"^data\.h5: key 'actions': non-numeric dtype", import_and_write, src, out, bad)


def test_nan(dirs):
    src, out = dirs
    obs = arrays()["observations"]
    obs[7, 2] = np.nan
    expect(out, r"^data\.h5: key 'observations': 1 non-finite values \(NaN or inf\), first in row 7$",
           import_and_write, src, out, arrays(observations=obs))


def test_obs_dim_mismatch(dirs):
    src, out = dirs
    bad = arrays(observations=np.zeros((N, 12), np.float32))
    expect(out, r"^data\.h5: key 'observations': 12 columns, but Hopper-v5 observations have 11$",
           import_and_write, src, out, bad)


def test_action_dim_mismatch(dirs):
    src, out = dirs
    bad = arrays(actions=np.zeros((N, 4), np.float32))
    expect(out, r"^data\.h5: key 'actions': 4 columns, but Hopper-v5 actions have 3$", import_and_write, src, out, bad)


def test_actions_out_of_bounds(dirs):
    src, out = dirs
    act = arrays()["actions"]
    act[0, 0], act[1, 1], act[2, 2] = 1.5, -1.01, 1.002
    act[3, 0] = 1.0009  # within the tolerance
    expect(out, r"^data\.h5: key 'actions': 3 values outside the action bounds \[-1, 1\] \(tolerance 0\.001\)$",
           import_and_write, src, out, arrays(actions=act))


def test_non_boolean_terminals(dirs):
    src, out = dirs
    term = np.zeros(N, np.int64)
    term[[3, 4]] = [1, 2]
    expect(out, r"^data\.h5: key 'terminals': not boolean: 1 values other than 0/1", import_and_write, src, out,
           arrays(terminals=term))


def test_zero_one_float_terminals_are_accepted(dirs):
    src, out = dirs
    import_and_write(src, out, arrays(terminals=arrays()["terminals"].astype(np.float32)))
    assert files(out) == ["data.h5"]


def test_unknown_env_id(dirs):
    _, out = dirs
    ds = replace(valid(), env_id="NoSuchEnv-v0")
    expect(out, r"^data\.h5: env_id: unknown env 'NoSuchEnv-v0'", write_dataset, ds, out / "data.h5")


def test_not_hdf5(dirs):
    src, out = dirs
    (src / "data.h5").write_text("observations,actions\n1,2\n")
    expect(out, r"^data\.h5: not a readable HDF5 file", import_d4rl, src / "data.h5", "hopper")
    expect(out, r"^data\.h5: not a readable HDF5 file", read_dataset, src / "data.h5")


def test_split_labeled_source_without_rewards(dirs):
    _, out = dirs

    def split_and_write():
        lab, unl = split_labeled_unlabeled(valid().without_rewards(), valid(), n_labeled=10, n_unlabeled=10)
        write_dataset(lab, out / "L.h5")

    expect(out, r"^labeled source 'test' has no rewards", split_and_write)


def test_split_too_few_transitions(dirs):
    _, out = dirs

    def split_and_write(n_l, n_u):
        lab, unl = split_labeled_unlabeled(valid(), valid(), n_labeled=n_l, n_unlabeled=n_u)
        write_dataset(unl, out / "U.h5")

    expect(out, r"^labeled source 'test' has 50 transitions, 51 asked$", split_and_write, 51, 10)
    expect(out, r"^unlabeled source 'test' has 50 transitions, 1000 asked$", split_and_write, 10, 1000)


def test_split_roles(dirs):
    lab, unl = split_labeled_unlabeled(valid(), valid(), n_labeled=20, n_unlabeled=30)
    assert (len(lab), lab.role, lab.has_rewards) == (20, "labeled", True)
    assert (len(unl), unl.role, unl.rewards) == (30, "unlabeled", None)
    # A source without rewards can still be the unlabeled one.
    _, unl2 = split_labeled_unlabeled(valid(), valid().without_rewards(), n_labeled=20, n_unlabeled=30)
    assert unl2.rewards is None


def test_l_alone_is_the_l_of_a_split_with_u():
    """A variant that reads no U is planned on `split_labeled`: the same rows, whatever U would be."""
    alone = split_labeled(valid(), n_labeled=20, seed=3)
    for n_u in (5, 30):
        with_u, _ = split_labeled_unlabeled(valid(), valid(), n_labeled=20, n_unlabeled=n_u, seed=3)
        np.testing.assert_array_equal(alone.observations, with_u.observations)
        np.testing.assert_array_equal(alone.rewards, with_u.rewards)
        assert alone.provenance == with_u.provenance and alone.role == "labeled"
    with pytest.raises(DataError, match=r"^labeled source 'test' has 50 transitions, 51 asked$"):
        split_labeled(valid(), n_labeled=51)
    with pytest.raises(DataError, match=r"^labeled source 'test' has no rewards"):
        split_labeled(valid().without_rewards(), n_labeled=10)


def test_failed_write_leaves_no_temp_file(dirs, monkeypatch):
    _, out = dirs

    def boom(*a):
        raise OSError("disk full")

    monkeypatch.setattr(dataset_mod.os, "replace", boom)
    with pytest.raises(OSError):
        write_dataset(valid(), out / "data.h5")
    assert files(out) == []
