"""Content-addressed artifact store under COMBOU_HOME (default ./.combou).

An artifact is a directory `artifacts/<stage>/<key>/` holding its files and a `manifest.json`
(stage, version, config, inputs, metrics, timings, versions, and the size and sha256 of every file).
The key hashes the stage name, the stage version, its config and its inputs' keys, so the same work
always lands in the same place and a grid shares it.

Writes go to a temporary directory beside the final one and are renamed into place only when complete
(the manifest is written last): a crash or kill never leaves a visible partial entry. An entry whose
files do not match its manifest is treated as absent (with a warning) and recomputed.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import tempfile
import time
import uuid
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Optional

MANIFEST = "manifest.json"


def combou_home() -> Path:
    return Path(os.environ.get("COMBOU_HOME", "./.combou")).expanduser().resolve()


def artifact_key(stage: str, version: int, config: Any, inputs: dict[str, str]) -> str:
    blob = json.dumps({"stage": stage, "version": version, "config": config, "inputs": inputs},
                      sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:20]


def file_digest(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


class CorruptArtifact(RuntimeError):
    pass


@dataclass(frozen=True)
class Artifact:
    stage: str
    key: str
    path: Path
    manifest: dict

    def file(self, name: str) -> Path:
        return self.path / name

    @property
    def metrics(self) -> dict:
        return self.manifest.get("metrics", {})


class ArtifactStore:
    def __init__(self, root: Optional[Path] = None):
        self.root = Path(root) if root else combou_home()

    def entry_dir(self, stage: str, key: str) -> Path:
        return self.root / "artifacts" / stage / key

    def scratch_path(self, stage: str, key: str) -> Path:
        """Where `scratch_dir` is, without creating it (for readers that must write nothing)."""
        return self.root / "scratch" / stage / key

    def scratch_dir(self, stage: str, key: str) -> Path:
        """A per-key directory for checkpoints of an unfinished stage (survives kills; not an artifact)."""
        d = self.scratch_path(stage, key)
        d.mkdir(parents=True, exist_ok=True)
        return d

    def clear_scratch(self, stage: str, key: str, keep: tuple[str, ...] = ()) -> None:
        """Remove the key's scratch directory, or everything in it but the files named in `keep`."""
        d = self.scratch_path(stage, key)
        if not keep:
            shutil.rmtree(d, ignore_errors=True)
            return
        for p in d.iterdir() if d.is_dir() else ():
            if p.name not in keep:
                shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)

    def discard(self, stage: str, key: str) -> None:
        """Remove an entry (e.g. `--force`): renamed away first, so readers never see it half-deleted."""
        d = self.entry_dir(stage, key)
        if d.exists():
            self._discard(d)

    def lock_dir(self) -> Path:
        d = self.root / "locks"
        d.mkdir(parents=True, exist_ok=True)
        return d

    # --- reading -----------------------------------------------------------------------------------
    def get(self, stage: str, key: str, verify: bool = True) -> Optional[Artifact]:
        """The complete artifact, or None if absent or corrupt (a corrupt one is moved aside)."""
        d = self.entry_dir(stage, key)
        mpath = d / MANIFEST
        if not mpath.exists():
            return None
        try:
            manifest = json.loads(mpath.read_text())
            if verify:
                self._verify(d, manifest)
        except (CorruptArtifact, json.JSONDecodeError, KeyError, OSError) as e:
            warnings.warn(f"store entry {stage}/{key} is corrupt ({e}); recomputing it", stacklevel=2)
            self._discard(d)
            return None
        return Artifact(stage, key, d, manifest)

    @staticmethod
    def _verify(d: Path, manifest: dict) -> None:
        for name, info in manifest["files"].items():
            p = d / name
            if not p.exists():
                raise CorruptArtifact(f"missing file {name}")
            if p.stat().st_size != info["size"]:
                raise CorruptArtifact(f"{name} has {p.stat().st_size} bytes, manifest says {info['size']}")
            if file_digest(p) != info["sha256"]:
                raise CorruptArtifact(f"{name} sha256 mismatch")

    def _discard(self, d: Path) -> None:
        trash = self.root / "trash" / f"{d.name}-{uuid.uuid4().hex[:8]}"
        trash.parent.mkdir(parents=True, exist_ok=True)
        with contextlib.suppress(OSError):
            os.replace(d, trash)
            shutil.rmtree(trash, ignore_errors=True)

    def list(self, stage: str) -> list[Artifact]:
        d = self.root / "artifacts" / stage
        if not d.exists():
            return []
        out = []
        for p in sorted(d.iterdir()):
            a = self.get(stage, p.name, verify=False)
            if a is not None:
                out.append(a)
        return sorted(out, key=lambda a: a.manifest.get("created", 0))

    def find(self, stage: str, prefix: str) -> Artifact:
        """Look an artifact up by key or unique key prefix."""
        matches = [a for a in self.list(stage) if a.key.startswith(prefix)]
        if len(matches) != 1:
            what = "no" if not matches else f"{len(matches)}"
            raise KeyError(f"{what} {stage} artifact matches {prefix!r} in {self.root}")
        return self.get(stage, matches[0].key) or self._missing(stage, prefix)

    @staticmethod
    def _missing(stage: str, prefix: str):
        raise KeyError(f"{stage} artifact {prefix!r} is corrupt")

    # --- writing -----------------------------------------------------------------------------------
    @contextlib.contextmanager
    def writer(self, stage: str, key: str, manifest: dict) -> Iterator[Path]:
        """Yield a temp directory to fill; on success, write the manifest and rename into place.

        `manifest` may be updated by the caller inside the block (e.g. metrics) before it is written.
        """
        final = self.entry_dir(stage, key)
        final.parent.mkdir(parents=True, exist_ok=True)
        for stale in final.parent.glob(f".{key}.tmp-*"):  # left by a killed writer (callers hold the key's lock)
            shutil.rmtree(stale, ignore_errors=True)
        tmp = Path(tempfile.mkdtemp(dir=final.parent, prefix=f".{key}.tmp-"))
        t0 = time.time()
        try:
            yield tmp
            files = {}
            for p in sorted(tmp.rglob("*")):
                if p.is_file():
                    rel = str(p.relative_to(tmp))
                    files[rel] = {"size": p.stat().st_size, "sha256": file_digest(p)}
            manifest = {**manifest, "stage": stage, "key": key, "files": files, "created": time.time(),
                        "write_seconds": time.time() - t0}
            with open(tmp / MANIFEST, "w") as f:
                json.dump(manifest, f, indent=2, sort_keys=True, default=str)
                f.flush()
                os.fsync(f.fileno())
            if final.exists():  # someone else finished the same work first, or a corrupt leftover
                if self.get(stage, key) is not None:
                    shutil.rmtree(tmp, ignore_errors=True)
                    return
            os.replace(tmp, final)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
