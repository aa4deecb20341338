"""A migrated, empty Prefect database to start new homes from.

A fresh PREFECT_HOME costs its API server ~8 s of schema migrations and block registration on first
boot (measured: 14.0 s to healthy against 6.2 s for a home that has its database; a home seeded from
the template: 6.2 s). So the first boot of a fresh home snapshots the server's database right after
it answers, before any flow has run, into the user cache, keyed by the Prefect version; later fresh
homes start from a copy. The template holds only the schema, its alembic version and the block types
Prefect registers at startup (no paths, nothing of a run). Only homes on Prefect's default sqlite
database take part. The template is an optimisation: any failure to read or write it falls back to
Prefect's own migrations.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import sqlite3
from importlib.metadata import version
from pathlib import Path

DB_NAME = "prefect.db"


def cache_dir() -> Path:
    """COMBOU_CACHE_DIR, else $XDG_CACHE_HOME/combou, else ~/.cache/combou."""
    if os.environ.get("COMBOU_CACHE_DIR"):
        return Path(os.environ["COMBOU_CACHE_DIR"]).expanduser()
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache").expanduser() / "combou"


def template_path() -> Path:
    return cache_dir() / f"prefect-{version('prefect')}.db"


def _default_database() -> bool:
    return not any(os.environ.get(k) for k in ("PREFECT_API_DATABASE_CONNECTION_URL",
                                                "PREFECT_SERVER_DATABASE_CONNECTION_URL"))


def _is_migrated(path: Path) -> bool:
    with contextlib.closing(sqlite3.connect(f"file:{path}?mode=ro", uri=True)) as con:
        return con.execute("SELECT count(*) FROM alembic_version").fetchone()[0] == 1


def _remove_database(path: Path) -> None:
    """A temporary database file and the -wal/-shm files sqlite may have made beside it."""
    for f in (path, Path(f"{path}-wal"), Path(f"{path}-shm")):
        f.unlink(missing_ok=True)


def seed(home: Path) -> str:
    """Give `home` a copy of the template if it has no database. Returns "existing" (it had one, or it
    does not use the default database), "seeded", or "fresh" (no usable template: Prefect migrates)."""
    db = home / DB_NAME
    if not _default_database() or db.exists():
        return "existing"
    tpl = template_path()
    if not tpl.is_file():
        return "fresh"
    tmp = home / f".{DB_NAME}.{os.getpid()}.tmp"
    try:
        home.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(tpl, tmp)
        if not _is_migrated(tmp):
            return "fresh"
        os.link(tmp, db)  # never replaces a database another launch created meanwhile
    except FileExistsError:
        return "existing"
    except (OSError, sqlite3.Error):
        return "fresh"
    finally:
        _remove_database(tmp)
    return "seeded"


def save(home: Path) -> bool:
    """Snapshot `home`'s database into the template (sqlite's online backup: consistent while the
    server runs), replacing it atomically. Returns whether a template was written."""
    tpl = template_path()
    tmp = tpl.with_name(f".{tpl.name}.{os.getpid()}.tmp")
    try:
        tpl.parent.mkdir(parents=True, exist_ok=True)
        with contextlib.closing(sqlite3.connect(f"file:{home / DB_NAME}?mode=ro", uri=True)) as src, \
                contextlib.closing(sqlite3.connect(tmp)) as dst:
            src.backup(dst)
            dst.execute("PRAGMA journal_mode=DELETE")  # one self-contained file (Prefect sets WAL again)
        if not _is_migrated(tmp):
            return False
        os.replace(tmp, tpl)
        return True
    except (OSError, sqlite3.Error):
        return False
    finally:
        _remove_database(tmp)
