"""The one dataset format: D4RL-compatible arrays in an HDF5 file, plus validation and episode helpers.

File layout (schema_version 1): top-level numeric datasets `observations` (N, obs) float32, `actions`
(N, act) float32, `next_observations` (N, obs) float32, `terminals` (N,) bool, `timeouts` (N,) bool and,
for labeled data only, `rewards` (N,) float32. Unlabeled data has NO `rewards` key (zeros would be read
as real rewards). File attrs: env_id, role, source, schema_version, and JSON strings provenance, policy,
episode_stats.

Episodes end at `terminals | timeouts` (terminals alone merge time-limited episodes into their
successors and give wrong returns). A last row with neither flag is the start of an episode that the
data cuts off: it counts as an episode but not as a complete one, so its partial return is left out of
return statistics.
"""

from __future__ import annotations

import functools
import json
import os
import tempfile
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Mapping, Optional, Union

import h5py
import numpy as np

from combou_core.envs import EnvError, env_spec, resolve_env_id, short_name
from combou_core.errors import CombouError
from pipeline.store import ArtifactStore, artifact_key

SCHEMA_VERSION = 1
ACTION_TOLERANCE = 1e-3
ROLES = ("labeled", "unlabeled")
REQUIRED_KEYS = ("observations", "actions", "next_observations", "terminals", "timeouts")
ARRAY_KEYS = ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")


class DataError(CombouError):
    """A dataset file or array set is malformed or does not fit its env; the message is one line."""


@functools.lru_cache(maxsize=None)
def _spec(env_id: str):
    return env_spec(env_id)  # builds a gym env: cache it, validation runs often


@dataclass
class Dataset:
    observations: np.ndarray
    actions: np.ndarray
    rewards: Optional[np.ndarray]
    next_observations: np.ndarray
    terminals: np.ndarray
    timeouts: np.ndarray
    env_id: str
    role: str = "labeled"
    source: str = ""
    provenance: dict = field(default_factory=dict)
    """Where the data came from (generator settings, imported file and its sha256, subsampling)."""
    policy: dict = field(default_factory=dict)
    """The behaviour policy (kind; for an expert, its file hash and card returns)."""
    episode_stats: dict = field(default_factory=dict)
    """Episode count/lengths/returns recorded when the data was collected or imported; kept (as
    information about the source) when rewards are dropped or rows subset."""

    def __post_init__(self):
        # Canonical dtypes; free when the arrays already have them.
        self.observations = np.asarray(self.observations, dtype=np.float32)
        self.actions = np.asarray(self.actions, dtype=np.float32)
        self.next_observations = np.asarray(self.next_observations, dtype=np.float32)
        if self.rewards is not None:
            self.rewards = np.asarray(self.rewards, dtype=np.float32)
        self.terminals = np.asarray(self.terminals).astype(bool, copy=False)
        self.timeouts = np.asarray(self.timeouts).astype(bool, copy=False)
        if self.role not in ROLES:
            raise DataError(f"dataset role must be one of {ROLES}, got {self.role!r}")

    def __len__(self) -> int:
        return int(self.observations.shape[0])

    @property
    def has_rewards(self) -> bool:
        return self.rewards is not None

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: getattr(self, k) for k in ARRAY_KEYS if getattr(self, k) is not None}

    def without_rewards(self) -> "Dataset":
        return replace(self, rewards=None, role="unlabeled")

    def subset(self, idx) -> "Dataset":
        """Rows `idx` in that order. Where two selected rows are not consecutive in the source and the
        first has no done flag, its episode is cut there: mark it a timeout so episodes stay separate."""
        idx = np.asarray(idx)
        idx = np.flatnonzero(idx) if idx.dtype == bool else idx.astype(np.int64)
        timeouts = self.timeouts[idx].copy()
        if len(idx) > 1:
            cut = np.diff(idx) != 1
            timeouts[:-1] |= cut & ~self.terminals[idx[:-1]]
        return replace(
            self,
            observations=self.observations[idx], actions=self.actions[idx],
            rewards=None if self.rewards is None else self.rewards[idx],
            next_observations=self.next_observations[idx], terminals=self.terminals[idx], timeouts=timeouts,
        )

    def summary(self) -> dict[str, Any]:
        starts, ends, complete = episode_bounds(self.terminals, self.timeouts)
        lengths = ends - starts
        # Statistics over complete episodes; only if none is complete, lengths over what there is.
        full_lengths = lengths[complete] if complete.any() else lengths
        out: dict[str, Any] = {
            "transitions": len(self), "episodes": int(len(starts)), "complete_episodes": int(complete.sum()),
            "has_rewards": self.has_rewards, "obs_dim": int(self.observations.shape[1]),
            "act_dim": int(self.actions.shape[1]),
            "return_mean": None, "return_std": None, "return_min": None, "return_max": None,
            "episode_length_mean": float(full_lengths.mean()) if len(full_lengths) else None,
            "source": self.source, "env_id": self.env_id, "role": self.role,
        }
        if self.has_rewards and complete.any():
            out.update(return_stats(episode_returns(self)))
        return out


# --- episodes --------------------------------------------------------------------------------------
def episode_bounds(terminals: np.ndarray, timeouts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(starts, ends (exclusive), complete) of the episodes, split at terminals OR timeouts."""
    done = np.asarray(terminals, dtype=bool) | np.asarray(timeouts, dtype=bool)
    n = len(done)
    ends = np.flatnonzero(done) + 1
    if n and (len(ends) == 0 or ends[-1] != n):
        ends = np.append(ends, n)  # trailing cut-off episode
    starts = np.concatenate([[0], ends[:-1]]).astype(np.int64) if len(ends) else np.zeros(0, np.int64)
    complete = done[ends - 1] if len(ends) else np.zeros(0, bool)
    return starts, ends, complete


def episode_returns(ds: Dataset, include_partial: bool = False) -> np.ndarray:
    """Undiscounted return of each complete episode (float64), plus the cut-off one if asked."""
    if ds.rewards is None:
        raise DataError(f"dataset {ds.source!r} has no rewards: episode returns are unknown")
    starts, ends, complete = episode_bounds(ds.terminals, ds.timeouts)
    if len(starts) == 0:
        return np.zeros(0)
    sums = np.add.reduceat(ds.rewards.astype(np.float64), starts)
    return sums if include_partial else sums[complete]


def return_stats(returns: np.ndarray) -> dict[str, Optional[float]]:
    if len(returns) == 0:
        return {"return_mean": None, "return_std": None, "return_min": None, "return_max": None}
    return {"return_mean": float(np.mean(returns)), "return_std": float(np.std(returns)),
            "return_min": float(np.min(returns)), "return_max": float(np.max(returns))}


def take(ds: Dataset, n: Optional[int], whole_episodes: bool = False, seed: int = 0, what: str = "dataset") -> Dataset:
    """`n` transitions: the first n, or whole episodes in a seeded random order until n are reached
    (only the last chosen episode is cut, so it ends the data as a cut-off episode). None: all."""
    if n is None:
        return ds
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n <= 0:
        raise DataError(f"{what}: transition count must be a positive integer, got {n!r}")
    if n > len(ds):
        raise DataError(f"{what} has {len(ds)} transitions, {n} asked")
    if not whole_episodes:
        return ds.subset(np.arange(n))
    starts, ends, complete = episode_bounds(ds.terminals, ds.timeouts)
    # Complete episodes first, the cut-off one only if they do not suffice (it would otherwise be
    # marked a timeout mid-file and pass for a complete episode).
    order = np.random.default_rng(seed).permutation(len(starts))
    order = np.concatenate([order[complete[order]], order[~complete[order]]])
    total = np.cumsum((ends - starts)[order])
    chosen = order[: int(np.searchsorted(total, n)) + 1]
    idx = np.concatenate([np.arange(starts[e], ends[e]) for e in chosen])[:n]
    return ds.subset(idx)


# --- validation ------------------------------------------------------------------------------------
def _fail(name: str, key: str, what: str) -> DataError:
    return DataError(f"{name}: key {key!r}: {what}")


def _fmt(x: float) -> str:
    return f"{x:g}"


def validate_dataset(data: Union[Dataset, Mapping[str, Any]], env_id: Optional[str] = None, name: str = "dataset",
                     require_rewards: bool = False, require_next_observations: bool = True) -> str:
    """Check arrays before any compute; return the resolved env id. Raises DataError (one line naming
    `name`, the key and the fault) on the first problem found. Importers that rebuild
    next_observations validate the other keys first with require_next_observations=False."""
    arrays = data.arrays() if isinstance(data, Dataset) else dict(data)
    if env_id is None and isinstance(data, Dataset):
        env_id = data.env_id
    try:
        env_id = resolve_env_id(str(env_id))
    except EnvError as e:
        raise DataError(f"{name}: env_id: {e}") from None
    spec = _spec(env_id)

    required = tuple(k for k in REQUIRED_KEYS if require_next_observations or k != "next_observations")
    required += ("rewards",) if require_rewards else ()
    for k in required:
        if k not in arrays or arrays[k] is None:
            raise _fail(name, k, "missing")
    present = [k for k in ARRAY_KEYS if arrays.get(k) is not None]
    for k in present:
        a = arrays[k] = np.asarray(arrays[k])
        if a.dtype.kind not in "biuf":
            raise _fail(name, k, f"non-numeric dtype {a.dtype} (numeric arrays only)")
    n = arrays["observations"].shape[0] if arrays["observations"].ndim else 0
    if n == 0:
        raise _fail(name, "observations", "no transitions")
    for k in present:
        a = arrays[k]
        want_ndim = 2 if k in ("observations", "actions", "next_observations") else 1
        if a.ndim != want_ndim:
            raise _fail(name, k, f"shape {a.shape}, expected {want_ndim} dimensions")
        if a.shape[0] != n:
            raise _fail(name, k, f"{a.shape[0]} rows, but 'observations' has {n} (lengths must match)")
    for k in present:
        a = arrays[k]
        if a.dtype.kind == "f":
            bad = ~np.isfinite(a)
            if bad.any():
                row = int(np.flatnonzero(bad.reshape(n, -1).any(axis=1))[0])
                raise _fail(name, k, f"{int(bad.sum())} non-finite values (NaN or inf), first in row {row}")
    for k in ("observations", "next_observations"):
        if k in present and arrays[k].shape[1] != spec.obs_dim:
            raise _fail(name, k, f"{arrays[k].shape[1]} columns, but {env_id} observations have {spec.obs_dim}")
    act = arrays["actions"]
    if act.shape[1] != spec.act_dim:
        raise _fail(name, "actions", f"{act.shape[1]} columns, but {env_id} actions have {spec.act_dim}")
    low, high = np.asarray(spec.action_low), np.asarray(spec.action_high)
    outside = int(((act < low - ACTION_TOLERANCE) | (act > high + ACTION_TOLERANCE)).sum())
    if outside:
        bounds = f"[{_fmt(low.min())}, {_fmt(high.max())}]" if len(set(low)) == 1 and len(set(high)) == 1 \
            else f"[{low.tolist()}, {high.tolist()}]"
        raise _fail(name, "actions", f"{outside} values outside the action bounds {bounds} (tolerance {ACTION_TOLERANCE:g})")
    for k in ("terminals", "timeouts"):
        a = arrays[k]
        if a.dtype.kind != "b":
            odd = ~((a == 0) | (a == 1))
            if odd.any():
                raise _fail(name, k, f"not boolean: {int(odd.sum())} values other than 0/1 "
                                     f"(e.g. {a[np.flatnonzero(odd)[0]]!r})")
    return env_id


# --- files -----------------------------------------------------------------------------------------
def write_dataset(ds: Dataset, path: Union[str, os.PathLike]) -> Path:
    """Validate, then write atomically: a temp file beside `path`, fsync, rename. Nothing is left on error."""
    path = Path(path)
    validate_dataset(ds, ds.env_id, path.name, require_rewards=ds.role == "labeled")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        with h5py.File(tmp, "w") as f:
            for k, a in ds.arrays().items():
                f.create_dataset(k, data=a)
            f.attrs.update({
                "env_id": ds.env_id, "role": ds.role, "source": ds.source, "schema_version": SCHEMA_VERSION,
                "provenance": json.dumps(ds.provenance, sort_keys=True, default=str),
                "policy": json.dumps(ds.policy, sort_keys=True, default=str),
                "episode_stats": json.dumps(ds.episode_stats, sort_keys=True, default=str),
            })
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def _attr_str(f: h5py.File, key: str, default: str = "") -> str:
    v = f.attrs.get(key, default)
    return v.decode() if isinstance(v, bytes) else str(v)


def _attr_json(f: h5py.File, name: str, key: str) -> dict:
    try:
        v = json.loads(_attr_str(f, key, "{}"))
    except json.JSONDecodeError:
        raise DataError(f"{name}: attr {key!r}: not valid JSON") from None
    return v if isinstance(v, dict) else {}


def read_numeric(f: h5py.File, key: str, name: str) -> np.ndarray:
    """A top-level numeric dataset; refuses groups and non-numeric (string/object/compound) data."""
    obj = f.get(key)
    if not isinstance(obj, h5py.Dataset):
        raise _fail(name, key, "is a group, expected an array")
    if obj.dtype.kind not in "biuf":
        raise _fail(name, key, f"non-numeric dtype {obj.dtype} (numeric arrays only)")
    return obj[()]


def open_hdf5(path: Path, name: str) -> h5py.File:
    if not path.is_file():
        raise DataError(f"{name}: no such file: {path}")
    try:
        return h5py.File(path, "r")
    except OSError as e:
        raise DataError(f"{name}: not a readable HDF5 file ({str(e).splitlines()[0]})") from None


def read_dataset(path: Union[str, os.PathLike]) -> Dataset:
    path = Path(path)
    name = path.name
    with open_hdf5(path, name) as f:
        version = f.attrs.get("schema_version")
        if version is None or int(version) != SCHEMA_VERSION:
            raise DataError(f"{name}: attr 'schema_version': {version!r}, this reader knows {SCHEMA_VERSION} "
                            f"(import D4RL/Minari files with `combou data import`)")
        arrays = {k: read_numeric(f, k, name) for k in ARRAY_KEYS if k in f}
        env_id, role = _attr_str(f, "env_id"), _attr_str(f, "role", "labeled")
        meta = dict(source=_attr_str(f, "source"), provenance=_attr_json(f, name, "provenance"),
                    policy=_attr_json(f, name, "policy"), episode_stats=_attr_json(f, name, "episode_stats"))
    if role not in ROLES:
        raise DataError(f"{name}: attr 'role': {role!r}, expected one of {ROLES}")
    env_id = validate_dataset(arrays, env_id, name, require_rewards=role == "labeled")
    return Dataset(**{k: arrays.get(k) for k in ARRAY_KEYS}, env_id=env_id, role=role, **meta)


def recorded_episode_stats(ds: Dataset) -> dict:
    """The `episode_stats` a producer records: counts and lengths over complete episodes, returns."""
    s = ds.summary()
    return {k: s[k] for k in ("episodes", "complete_episodes", "episode_length_mean",
                              "return_mean", "return_std", "return_min", "return_max")}


# --- the artifact store ----------------------------------------------------------------------------
DATASET_STAGE, DATASET_VERSION, DATA_FILE = "dataset", 1, "data.h5"


def dataset_key(config: dict) -> str:
    return artifact_key(DATASET_STAGE, DATASET_VERSION, config, {})


def dataset_name(ds: Dataset, config: dict) -> str:
    """A human name like 'hopper-random-1000000-s0' (the key, not the name, identifies the artifact)."""
    what = config.get("kind") or config.get("format") or ds.source.split(":")[0] or "data"
    return f"{short_name(ds.env_id)}-{what}-{len(ds)}-s{config.get('seed', 0)}"


def save_dataset_artifact(store: ArtifactStore, ds: Dataset, config: dict, name: Optional[str] = None) -> str:
    """Store `ds` as stage 'dataset' under the key of `config`; return the key (the id users see)."""
    key = dataset_key(config)
    if store.get(DATASET_STAGE, key) is not None:
        return key
    validate_dataset(ds, ds.env_id, DATA_FILE, require_rewards=ds.role == "labeled")
    manifest = {"version": DATASET_VERSION, "config": config, "inputs": {}, "name": name or dataset_name(ds, config),
                "metrics": ds.summary()}
    with store.writer(DATASET_STAGE, key, manifest) as tmp:
        write_dataset(ds, tmp / DATA_FILE)
    return key


def find_dataset_artifact(store: ArtifactStore, id_or_prefix: str):
    try:
        return store.find(DATASET_STAGE, id_or_prefix)
    except KeyError as e:
        raise DataError(f"dataset {id_or_prefix!r}: {e.args[0] if e.args else e}") from None


def load_dataset_artifact(store: ArtifactStore, id_or_prefix: str) -> Dataset:
    return read_dataset(find_dataset_artifact(store, id_or_prefix).file(DATA_FILE))
