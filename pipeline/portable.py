"""Portable runs: `combou export` writes the small files that resuming a run needs to a folder (one
that can be committed or copied to another machine), `combou import` puts them into a store.

An export holds, for each run's plan:
- every stored artifact of the plan up to `max_artifact_mb` (default 20 MB): the expert data set, the
  split of L, the dynamics and reward models, U's labels, a finished run's policy and evaluation;
- each policy stage's checkpoint (`scratch/<stage>/<key>/checkpoint.pt`: the latest epoch of an
  unfinished run, the final state of a finished one; for a run a seed batch trained, the batch's keys,
  so that it resumes as a batch there too) without the COMBO model buffer (42 MB at the
  study and budget sizes, 210 MB at the paper's); a run resumed from it refills the buffer with
  `rollout.retain` rounds of its restored policy (`combou_core/combo.py`, `_after_restore`), so it goes
  on from the same parameters, optimizer state and RNG state, but its next batches draw from the
  current policy's rollouts instead of the last five rounds'. `--with-model-buffer` keeps the buffer,
  and the resumed run is then the uninterrupted one, bit for bit;
- the list of the artifacts left out (the 1M-transition random data set and the L∪U split), which the
  next launch regenerates from their keys' settings, with the digests they had here.

`export.json` lists every file with its size and sha256; an import checks all of them before it
writes anything, then moves each artifact into place whole (as the store's own writer does) and
writes a checkpoint only where the store has no later one of its own.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Iterable

from combou_core.checkpoint import atomic_save, safe_load
from combou_core.errors import CombouError

from .extend import BATCH_MARK, CHECKPOINT
from .store import MANIFEST, ArtifactStore, file_digest

FORMAT = "combou-export/1"
EXPORT_FILE = "export.json"
POLICY_STAGES = ("train_combo", "train_bc")


def _tree_size(files: dict) -> int:
    return sum(int(f["size"]) for f in files.values())


def export_runs(store: ArtifactStore, plans: Iterable[dict], out: Path, max_artifact_mb: float = 20.0,
                model_buffer: bool = False) -> dict:
    """Write the plans' portable state into `out` (created, or updated in place: an artifact already
    there is kept, checkpoints are replaced by the store's). `model_buffer` keeps the COMBO model
    buffer in the checkpoints: a resumed run then replays the uninterrupted one exactly. Returns the
    export's index."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    index = {"format": FORMAT, "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "artifacts": [], "checkpoints": [],
             "regenerate": []}
    seen: set[tuple[str, str]] = set()
    for calls in plans:
        for stage in ("evaluate", "render"):
            if stage not in calls:
                continue
            for call in calls[stage].walk():
                if (call.stage, call.key) in seen:
                    continue
                seen.add((call.stage, call.key))
                _export_call(store, call, out, index, max_artifact_mb, model_buffer)
    _merge_earlier(out, index)
    tmp = out / f".{EXPORT_FILE}.tmp"
    tmp.write_text(json.dumps(index, indent=1, sort_keys=True))
    os.replace(tmp, out / EXPORT_FILE)  # an export interrupted midway keeps its earlier, consistent index
    return index


def _merge_earlier(out: Path, index: dict) -> None:
    """Keep what an earlier export into the same folder listed and this one did not (other runs, other
    settings): one folder can collect a whole study, export by export."""
    path = out / EXPORT_FILE
    try:
        earlier = json.loads(path.read_text()) if path.exists() else {}
    except json.JSONDecodeError:
        earlier = {}
    if earlier.get("format") != FORMAT:
        return
    for part in ("artifacts", "checkpoints", "regenerate"):
        have = {(e["stage"], e["key"]) for e in index[part]}
        index[part] = [e for e in earlier.get(part, []) if (e["stage"], e["key"]) not in have] + index[part]


def _export_call(store: ArtifactStore, call, out: Path, index: dict, max_artifact_mb: float,
                 model_buffer: bool) -> None:
    art = store.get(call.stage, call.key)
    if art is not None:
        files = art.manifest["files"]
        entry = {"stage": call.stage, "key": call.key, "name": art.manifest.get("name", ""), "bytes": _tree_size(files)}
        if entry["bytes"] <= max_artifact_mb * 2**20:
            dest = out / "artifacts" / call.stage / call.key
            if not (dest / MANIFEST).exists():
                tmp = Path(tempfile.mkdtemp(dir=out, prefix=".export-"))
                shutil.copytree(art.path, tmp / "a")
                dest.parent.mkdir(parents=True, exist_ok=True)
                os.replace(tmp / "a", dest)
                shutil.rmtree(tmp, ignore_errors=True)
            entry["files"] = {n: dict(f) for n, f in files.items()}
            entry["files"][MANIFEST] = {"size": (dest / MANIFEST).stat().st_size, "sha256": file_digest(dest / MANIFEST)}
            index["artifacts"].append(entry)
        else:
            entry["sha256"] = {n: f["sha256"] for n, f in files.items()}
            index["regenerate"].append(entry)
    if call.stage in POLICY_STAGES:
        ckpt = store.scratch_path(call.stage, call.key) / CHECKPOINT
        if ckpt.exists():
            st = safe_load(ckpt)
            if st.get("model_buffer") and not model_buffer:
                st["model_buffer"] = {}  # refilled on resume (module docstring)
            dest = out / "scratch" / call.stage / call.key / CHECKPOINT
            atomic_save(st, dest)
            entry = {"stage": call.stage, "key": call.key, "epoch": int(st["epoch"]),
                     "model_buffer": bool(st.get("model_buffer")), "finished": art is not None,
                     "size": dest.stat().st_size, "sha256": file_digest(dest)}
            mark = ckpt.parent / BATCH_MARK
            if mark.exists():  # trained by a seed batch: it resumes (and extends) as one
                entry["seed_batch"] = json.loads(mark.read_text())
            index["checkpoints"].append(entry)


def read_export(folder: Path) -> dict:
    """The export's index, after checking every file it lists (size, sha256) and each artifact's files
    against its own manifest: a CombouError naming the first problem, before anything is written."""
    folder = Path(folder)
    idx_path = folder / EXPORT_FILE
    if not folder.is_dir():
        raise CombouError(f"combou import {folder}: not a folder")
    if not idx_path.is_file():
        raise CombouError(f"combou import {folder}: not an export (no {EXPORT_FILE}; `combou export` writes one)")
    try:
        index = json.loads(idx_path.read_text())
    except json.JSONDecodeError as e:
        raise CombouError(f"combou import {folder}: {EXPORT_FILE} is not JSON ({e.msg}, line {e.lineno})") from None
    if not isinstance(index, dict) or index.get("format") != FORMAT:
        raise CombouError(f"combou import {folder}: {EXPORT_FILE} is not a {FORMAT} index")

    def check(path: Path, size: int, sha: str, what: str) -> None:
        if not path.is_file():
            raise CombouError(f"combou import {folder}: {what}: {path.relative_to(folder)} is missing")
        if path.stat().st_size != size or file_digest(path) != sha:
            raise CombouError(f"combou import {folder}: {what}: {path.relative_to(folder)} does not match "
                              f"{EXPORT_FILE} (size or sha256)")

    try:
        for a in index["artifacts"]:
            d = folder / "artifacts" / a["stage"] / a["key"]
            for name, f in a["files"].items():
                check(d / name, int(f["size"]), f["sha256"], f"{a['stage']} {a['key']}")
            manifest = json.loads((d / MANIFEST).read_text())
            if manifest.get("files") != {n: f for n, f in a["files"].items() if n != MANIFEST} \
                    or manifest.get("key") != a["key"] or manifest.get("stage") != a["stage"]:
                raise CombouError(f"combou import {folder}: {a['stage']} {a['key']}: its manifest does not match "
                                  f"{EXPORT_FILE}")
        for c in index["checkpoints"]:
            check(folder / "scratch" / c["stage"] / c["key"] / CHECKPOINT, int(c["size"]), c["sha256"],
                  f"{c['stage']} {c['key']} checkpoint")
    except (KeyError, TypeError) as e:
        raise CombouError(f"combou import {folder}: {EXPORT_FILE} lacks a field ({e})") from None
    return index


def import_export(store: ArtifactStore, folder: Path) -> dict[str, list]:
    """Import a checked export into `store`: what was imported, kept (already there, or a later
    checkpoint there) and left to regenerate."""
    folder = Path(folder)
    index = read_export(folder)
    done: dict[str, list] = {"artifacts": [], "kept": [], "checkpoints": [], "regenerate": index["regenerate"]}
    for a in index["artifacts"]:
        if store.get(a["stage"], a["key"]) is not None:
            done["kept"].append(a)
            continue
        final = store.entry_dir(a["stage"], a["key"])
        final.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(dir=final.parent, prefix=f".{a['key']}.tmp-"))
        try:
            for name in a["files"]:
                (tmp / name).parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(folder / "artifacts" / a["stage"] / a["key"] / name, tmp / name)
            shutil.rmtree(final, ignore_errors=True)  # a corrupt leftover (store.get said absent)
            os.replace(tmp, final)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        done["artifacts"].append(a)
    for c in index["checkpoints"]:
        mine = store.scratch_path(c["stage"], c["key"]) / CHECKPOINT
        theirs = folder / "scratch" / c["stage"] / c["key"] / CHECKPOINT
        if mine.exists() and _epoch(mine) >= int(c["epoch"]):
            done["kept"].append(c)
            continue
        if isinstance(c.get("seed_batch"), list):  # the mark first: a checkpoint without it goes on alone
            mine.parent.mkdir(parents=True, exist_ok=True)
            (mine.parent / BATCH_MARK).write_text(json.dumps([str(k) for k in c["seed_batch"]]))
        atomic_save(safe_load(theirs), mine)
        done["checkpoints"].append(c)
    return done


def _epoch(path: Path) -> int:
    try:
        return int(safe_load(path)["epoch"])
    except Exception:  # noqa: BLE001  an unreadable local checkpoint loses to the export's
        return -1


def describe(index: dict) -> list[str]:
    """Lines for the CLI: sizes of what an export holds and of what it leaves out."""
    mb = lambda n: f"{n / 2**20:.1f} MB"  # noqa: E731
    art = sum(a["bytes"] for a in index["artifacts"])
    ck = sum(c["size"] for c in index["checkpoints"])
    lines = [f"{len(index['artifacts'])} artifact(s), {mb(art)}; {len(index['checkpoints'])} checkpoint(s), {mb(ck)}"]
    for c in index["checkpoints"]:
        lines.append(f"  {c['stage']} {c['key']}: epoch {c['epoch']} ({'finished' if c['finished'] else 'running'}), "
                     f"{mb(c['size'])}")
    for r in index["regenerate"]:
        lines.append(f"  left out, regenerated by the next launch: {r['stage']} {r['name']} ({mb(r['bytes'])})")
    return lines
