"""Import D4RL HDF5 files and Minari dataset directories into the one Dataset format, with h5py alone.

Only numeric arrays and numeric/string scalars are read (never object data, which could unpickle).
Everything is validated against the target env before a Dataset is returned, so nothing downstream
(and no file) ever sees bad data.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any, Optional, Union

import h5py
import numpy as np

from pipeline.dataset import (DataError, Dataset, open_hdf5, read_numeric, recorded_episode_stats, take,
                              validate_dataset)
from pipeline.store import file_digest

D4RL_KEYS = ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")
MINARI_KEYS = ("observations", "actions", "rewards", "terminations", "truncations")


def _scalar(obj: h5py.Dataset) -> Any:
    """A numeric or string scalar's value, else None (arrays, object data, references are skipped)."""
    if obj.shape != ():
        return None
    if obj.dtype.kind in "biuf":
        return obj[()].item()
    if h5py.check_string_dtype(obj.dtype) is not None:
        return obj.asstr()[()]
    return None


def _attr_scalars(attrs: h5py.AttributeManager) -> dict:
    out = {}
    for k in attrs:
        try:
            v = attrs[k]
        except (OSError, TypeError):
            continue
        if isinstance(v, bytes):
            v = v.decode(errors="replace")
        elif isinstance(v, np.generic) and v.dtype.kind in "biuf":
            v = v.item()
        if isinstance(v, (str, int, float, bool)):
            out[k] = v
    return out


def _d4rl_metadata(f: h5py.File) -> dict:
    """Provenance worth keeping: file attrs and scalar entries/attrs of `metadata/` (e.g. algorithm)."""
    meta = _attr_scalars(f.attrs)
    group = f.get("metadata")
    if isinstance(group, h5py.Group):
        meta.update({f"metadata/{k}": v for k, v in _attr_scalars(group.attrs).items()})

        def visit(name: str, obj) -> None:
            if isinstance(obj, h5py.Dataset):
                v = _scalar(obj)
                if v is not None:
                    meta[f"metadata/{name}"] = v

        group.visititems(visit)
    return meta


def _rebuild_next_observations(arrays: dict) -> tuple[dict, np.ndarray]:
    """next_obs[i] = obs[i+1] within an episode. A done row's successor is the next episode's first obs,
    and the last row has none: those rows are dropped (Dataset.subset then marks the row before a drop
    as a timeout, since its episode now ends there). Returns the arrays and the kept row indices."""
    obs = arrays["observations"]
    done = arrays["terminals"].astype(bool) | arrays["timeouts"].astype(bool)
    keep = ~done
    keep[-1] = False
    nxt = np.empty_like(obs)
    nxt[:-1] = obs[1:]
    nxt[-1] = obs[-1]  # placeholder on a dropped row
    return {**arrays, "next_observations": nxt}, np.flatnonzero(keep)


def _finish(arrays: dict, env: str, name: str, source: str, provenance: dict, n: Optional[int],
            whole_episodes: bool, seed: int, keep: Optional[np.ndarray] = None) -> Dataset:
    has_rewards = arrays.get("rewards") is not None
    env_id = validate_dataset(arrays, env, name)
    ds = Dataset(**{k: arrays.get(k) for k in D4RL_KEYS}, env_id=env_id,
                 role="labeled" if has_rewards else "unlabeled", source=source, provenance=provenance)
    if keep is not None:
        ds = ds.subset(keep)
        if len(ds) == 0:
            raise DataError(f"{name}: no transitions left after dropping the steps without a next observation")
    ds = take(ds, n, whole_episodes, seed, what=name)
    ds.provenance = {**provenance, "n": n, "whole_episodes": whole_episodes, "seed": seed}
    ds.episode_stats = recorded_episode_stats(ds)
    return ds


def import_d4rl(path: Union[str, os.PathLike], env: str, n: Optional[int] = None, whole_episodes: bool = False,
                seed: int = 0) -> Dataset:
    """A D4RL-layout HDF5 file (top-level observations, actions, rewards, terminals, timeouts, optional
    next_observations; infos/ and metadata/ groups are not imported)."""
    path = Path(path).expanduser()
    name = path.name
    with open_hdf5(path, name) as f:
        arrays = {k: read_numeric(f, k, name) for k in D4RL_KEYS if k in f}
        meta = _d4rl_metadata(f)
    validate_dataset(arrays, env, name, require_next_observations=False)
    keep = None
    rebuilt = "next_observations" not in arrays
    if rebuilt:
        arrays, keep = _rebuild_next_observations(arrays)
    prov = {"format": "d4rl", "file": str(path.resolve()), "sha256": file_digest(path),
            "rebuilt_next_observations": rebuilt,
            "dropped_rows": 0 if keep is None else int(len(arrays["observations"]) - len(keep)),
            "metadata": meta}
    return _finish(arrays, env, name, f"d4rl:{name}", prov, n, whole_episodes, seed, keep)


# --- Minari ---------------------------------------------------------------------------------------
def minari_root() -> Path:
    return Path(os.environ.get("MINARI_DATASETS_PATH", "~/.minari/datasets")).expanduser()


def find_minari(path_or_id: Union[str, os.PathLike]) -> Path:
    """The dataset directory (holding data/main_data.hdf5) for a path or an id like 'mujoco/hopper/expert-v0'."""
    p = Path(path_or_id).expanduser()
    if p.name == "main_data.hdf5":  # accept the file itself
        p = p.parent.parent
    candidates = [p] if p.is_absolute() else [p, minari_root() / str(path_or_id)]
    for c in candidates:
        if (c / "data" / "main_data.hdf5").is_file():
            return c
    raise DataError(f"Minari dataset {str(path_or_id)!r} not found: no data/main_data.hdf5 at {p} or under "
                    f"{minari_root()} (set MINARI_DATASETS_PATH)")


def _episode_keys(f: h5py.File, name: str) -> list[str]:
    keys = [k for k in f if re.fullmatch(r"episode_\d+", k)]
    if not keys:
        raise DataError(f"{name}: no episode_<i> groups")
    return sorted(keys, key=lambda k: int(k.split("_")[1]))


def _read_episode(f: h5py.File, key: str, name: str) -> dict[str, np.ndarray]:
    ep = f[key]
    if not isinstance(ep, h5py.Group):
        raise DataError(f"{name}: key {key!r}: not a group")
    for k in MINARI_KEYS:
        if k not in ep:
            raise DataError(f"{name}: key '{key}/{k}': missing")
        if isinstance(ep[k], h5py.Group):  # dict/tuple spaces are stored as groups
            raise DataError(f"{name}: key '{key}/{k}': a group (only Box observation/action spaces are supported)")
    a = {k: read_numeric(f, f"{key}/{k}", name) for k in MINARI_KEYS}
    t = len(a["actions"])
    if len(a["observations"]) != t + 1:
        raise DataError(f"{name}: key '{key}/observations': {len(a['observations'])} rows, expected {t + 1} "
                        f"(one more than its {t} actions)")
    for k in ("rewards", "terminations", "truncations"):
        if len(a[k]) != t:
            raise DataError(f"{name}: key '{key}/{k}': {len(a[k])} rows, expected {t} (as actions)")
    return a


def import_minari(path_or_id: Union[str, os.PathLike], env: Optional[str] = None, n: Optional[int] = None,
                  whole_episodes: bool = False, seed: int = 0) -> Dataset:
    """A Minari dataset directory or id. `env` defaults to the env id in data/metadata.json."""
    root = find_minari(path_or_id)
    h5 = root / "data" / "main_data.hdf5"
    name = f"{root.name}/data/main_data.hdf5"
    meta: dict = {}
    mpath = root / "data" / "metadata.json"
    if mpath.is_file():
        try:
            meta = json.loads(mpath.read_text())
        except json.JSONDecodeError as e:
            raise DataError(f"{root.name}/data/metadata.json: not valid JSON ({e})") from None
    meta_env = None
    try:
        spec = meta.get("env_spec")
        meta_env = (json.loads(spec) if isinstance(spec, str) else spec or {}).get("id")
    except (json.JSONDecodeError, AttributeError):
        pass
    env = env or meta_env
    if env is None:
        raise DataError(f"{name}: no env id in data/metadata.json: pass --env")
    with open_hdf5(h5, name) as f:
        episodes = [_read_episode(f, k, name) for k in _episode_keys(f, name)]
    terminals, timeouts = [], []
    for i, ep in enumerate(episodes):
        term, trunc = ep["terminations"].astype(bool), ep["truncations"].astype(bool)
        if i < len(episodes) - 1 and len(trunc) and not (term[-1] or trunc[-1]):
            trunc = trunc.copy()
            trunc[-1] = True  # an episode stored without a done flag is cut there; keep it apart
        terminals.append(term)
        timeouts.append(trunc)
    # Flags are validated raw (a 2 in terminations must not pass for True) before the marking above counts.
    raw = {"terminals": np.concatenate([e["terminations"] for e in episodes]),
           "timeouts": np.concatenate([e["truncations"] for e in episodes])}
    arrays = {
        "observations": np.concatenate([e["observations"][:-1] for e in episodes]),
        "actions": np.concatenate([e["actions"] for e in episodes]),
        "rewards": np.concatenate([e["rewards"] for e in episodes]),
        "next_observations": np.concatenate([e["observations"][1:] for e in episodes]),
        **raw,
    }
    validate_dataset(arrays, env, name)
    arrays.update(terminals=np.concatenate(terminals), timeouts=np.concatenate(timeouts))
    dataset_id = meta.get("dataset_id", str(path_or_id))
    prov = {"format": "minari", "dataset_id": dataset_id, "dir": str(root.resolve()), "sha256": file_digest(h5),
            "metadata": {k: v for k, v in meta.items() if isinstance(v, (str, int, float, bool)) and k != "env_spec"},
            "metadata_env_id": meta_env, "episodes_in_file": len(episodes)}
    return _finish(arrays, env, name, f"minari:{dataset_id}", prov, n, whole_episodes, seed)
