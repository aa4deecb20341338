"""An optional mirror of the artifact store on an object store, through fsspec.

The store itself stays a local directory (COMBOU_HOME): stages read and write plain files there. With
`COMBOU_REMOTE` set to an fsspec URL (`s3://bucket/prefix` with s3fs installed, `gs://...` with gcsfs,
`file:///mnt/share/...`, `memory://...` in tests), a finished artifact is pushed to
`<remote>/artifacts/<stage>/<key>/` and a worker that lacks an artifact locally pulls it from there
before computing it, so machines with separate disks share work without a shared file system.

Layout and consistency: the same layout as the local store. A push uploads every file first and the
manifest last, so a reader that finds the manifest finds the files (object stores make each upload
atomic; the manifest is the commit mark). A pull downloads into a hidden temporary directory beside
the entry, checks every file's size and sha256 against the manifest, and renames the directory into
place, the same atomic step as a local write. Keys are content hashes, so two machines pushing the
same key push the same work: the first manifest wins and later pushes are skipped.

Not done here: no deletion or garbage collection on the remote, no locking across machines (two may
compute the same missing artifact at once; both results are valid, one is kept), and Prefect's own
cache records stay local (a stage found on the remote is reported as cached by the store, not Prefect).
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import warnings
from pathlib import Path
from typing import Any, Optional

from .store import MANIFEST, Artifact, ArtifactStore, CorruptArtifact

REMOTE_ENV = "COMBOU_REMOTE"


class RemoteMirror:
    def __init__(self, url: str, store: Optional[ArtifactStore] = None, **storage_options: Any):
        try:
            import fsspec
        except ImportError:  # pragma: no cover - fsspec comes with prefect and dask
            from combou_core.errors import CombouError

            raise CombouError(f"{REMOTE_ENV} needs fsspec: pip install fsspec") from None
        try:
            self.fs, root = fsspec.core.url_to_fs(url, **storage_options)
        except (ImportError, ValueError) as e:  # e.g. s3:// without s3fs
            from combou_core.errors import CombouError

            raise CombouError(f"{REMOTE_ENV}={url}: {e}") from None
        self.url = url
        self.root = root.rstrip("/")
        self.store = store or ArtifactStore()
        self._bad: set[tuple[str, str]] = set()  # remote entries found corrupt: the next push replaces them

    def __repr__(self) -> str:
        return f"RemoteMirror({self.url!r}, local={str(self.store.root)!r})"

    def path(self, stage: str, key: str, name: str = "") -> str:
        base = f"{self.root}/artifacts/{stage}/{key}"
        return f"{base}/{name}" if name else base

    def has(self, stage: str, key: str) -> bool:
        """Whether the remote holds a complete entry (its manifest is there)."""
        return bool(self.fs.exists(self.path(stage, key, MANIFEST)))

    def remote_manifest(self, stage: str, key: str) -> Optional[dict]:
        try:
            return json.loads(self.fs.cat_file(self.path(stage, key, MANIFEST)))
        except (FileNotFoundError, json.JSONDecodeError):
            return None

    def push(self, stage: str, key: str) -> bool:
        """Upload the complete local artifact (files, then the manifest). Returns False when the remote
        already holds the same entry."""
        art = self.store.get(stage, key, verify=False)
        if art is None:
            raise KeyError(f"{stage} {key} is not in the local store {self.store.root}")
        if (stage, key) not in self._bad:
            remote = self.remote_manifest(stage, key)
            if remote is not None and remote.get("files") == art.manifest.get("files"):
                return False
        for name in sorted(art.manifest["files"]):
            self.fs.put_file(str(art.file(name)), self.path(stage, key, name))
        self.fs.put_file(str(art.file(MANIFEST)), self.path(stage, key, MANIFEST))
        self._bad.discard((stage, key))
        return True

    def pull(self, stage: str, key: str) -> Optional[Artifact]:
        """The artifact from the local store, downloaded from the remote first if only the remote has
        it; None if neither holds a valid one (a corrupt remote entry warns and counts as absent)."""
        art = self.store.get(stage, key)
        if art is not None:
            return art
        try:
            raw = self.fs.cat_file(self.path(stage, key, MANIFEST))
        except FileNotFoundError:
            return None
        final = self.store.entry_dir(stage, key)
        final.parent.mkdir(parents=True, exist_ok=True)
        # Not the writer's ".<key>.tmp-" prefix: the writer removes those as stale under the key's lock,
        # and a pull may run without it.
        tmp = Path(tempfile.mkdtemp(dir=final.parent, prefix=f".{key}.pull-"))
        try:
            manifest = json.loads(raw)
            for name in manifest["files"]:
                dst = tmp / name
                dst.parent.mkdir(parents=True, exist_ok=True)
                self.fs.get_file(self.path(stage, key, name), str(dst))
            ArtifactStore._verify(tmp, manifest)
            (tmp / MANIFEST).write_bytes(raw)
            try:
                os.replace(tmp, final)
            except OSError:
                if self.store.get(stage, key) is None:  # not someone else's pull finishing first
                    raise
        except (CorruptArtifact, FileNotFoundError, json.JSONDecodeError, KeyError) as e:
            warnings.warn(f"remote entry {self.path(stage, key)} is unusable ({type(e).__name__}: {e}); "
                          "treating it as absent", stacklevel=2)
            self._bad.add((stage, key))
            return None
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        return self.store.get(stage, key)


def mirror_from_env(store: Optional[ArtifactStore] = None) -> Optional[RemoteMirror]:
    """The mirror named by COMBOU_REMOTE, or None when it is unset or empty."""
    url = os.environ.get(REMOTE_ENV, "").strip()
    return RemoteMirror(url, store) if url else None


def get_artifact(store: ArtifactStore, stage: str, key: str, verify: bool = True,
                 remote: Optional[RemoteMirror] = None) -> Optional[Artifact]:
    """`store.get`, falling back to the mirror (COMBOU_REMOTE unless `remote` is given)."""
    art = store.get(stage, key, verify=verify)
    if art is None:
        remote = remote or mirror_from_env(store)
        if remote is not None:
            art = remote.pull(stage, key)
    return art
