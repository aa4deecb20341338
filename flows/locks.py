"""A Prefect lock manager that survives killed processes.

Prefect's FileSystemLockManager writes a lock file per cache key and, for SERIALIZABLE transactions,
never expires it: a run killed while it held a key leaves a lock that blocks every later run forever.
Here each key is also guarded by an OS file lock (`filelock`, flock on Linux), which the OS drops when
its process dies. Whoever holds the OS lock knows any Prefect lock file left on that key is stale and
removes it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

from filelock import FileLock, Timeout
from prefect.locking.filesystem import FileSystemLockManager


class ProcessSafeLockManager(FileSystemLockManager):
    def __init__(self, lock_files_directory: Path) -> None:
        super().__init__(lock_files_directory)
        self._os_locks: dict[tuple[str, str], FileLock] = {}

    def acquire_lock(self, key: str, holder: str, acquire_timeout: Optional[float] = None,
                     hold_timeout: Optional[float] = None) -> bool:
        self._ensure_lock_files_directory_exists()
        os_lock = FileLock(self._lock_path_for_key(key).with_suffix(".flock"), poll_interval=0.1)
        try:
            os_lock.acquire(timeout=-1 if acquire_timeout is None else acquire_timeout)
        except Timeout:
            return False
        if not self.is_lock_holder(key, holder):  # a live holder would hold the OS lock: this one is dead
            self._locks.pop(key, None)
            self._lock_path_for_key(key).unlink(missing_ok=True)
        if super().acquire_lock(key, holder, acquire_timeout, hold_timeout):
            self._os_locks[(key, holder)] = os_lock
            return True
        os_lock.release()
        return False

    def release_lock(self, key: str, holder: str) -> None:
        try:
            super().release_lock(key, holder)
        finally:
            os_lock = self._os_locks.pop((key, holder), None)
            if os_lock is not None:
                os_lock.release()
