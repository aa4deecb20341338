"""A Prefect lock manager that survives killed processes.

Prefect's FileSystemLockManager writes a lock file per cache key and, for SERIALIZABLE transactions,
never expires it: a run killed while it held a key leaves a lock that blocks every later run forever.
Here each key is also guarded by an fcntl lock, which the OS drops when its process dies. Whoever holds
the fcntl lock knows any Prefect lock file left on that key is stale and removes it.
"""

from __future__ import annotations

import fcntl
import time
from pathlib import Path
from typing import Optional

from prefect.locking.filesystem import FileSystemLockManager


class ProcessSafeLockManager(FileSystemLockManager):
    def __init__(self, lock_files_directory: Path) -> None:
        super().__init__(lock_files_directory)
        self._os_locks: dict[tuple[str, str], object] = {}

    def acquire_lock(self, key: str, holder: str, acquire_timeout: Optional[float] = None,
                     hold_timeout: Optional[float] = None) -> bool:
        self._ensure_lock_files_directory_exists()
        f = open(self._lock_path_for_key(key).with_suffix(".flock"), "a")
        deadline = None if acquire_timeout is None else time.monotonic() + acquire_timeout
        while True:
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if deadline is not None and time.monotonic() > deadline:
                    f.close()
                    return False
                time.sleep(0.1)
        if not self.is_lock_holder(key, holder):  # a live holder would hold the OS lock: this one is dead
            self._locks.pop(key, None)
            self._lock_path_for_key(key).unlink(missing_ok=True)
        if super().acquire_lock(key, holder, acquire_timeout, hold_timeout):
            self._os_locks[(key, holder)] = f
            return True
        fcntl.flock(f, fcntl.LOCK_UN)
        f.close()
        return False

    def release_lock(self, key: str, holder: str) -> None:
        try:
            super().release_lock(key, holder)
        finally:
            f = self._os_locks.pop((key, holder), None)
            if f is not None:
                fcntl.flock(f, fcntl.LOCK_UN)
                f.close()
