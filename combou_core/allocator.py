"""glibc malloc settings for CPU training loops.

A training step allocates and frees the same few-MB tensors thousands of times. glibc's default
thresholds adapt to the largest block freed so far, so after any larger allocation (a rollout, an
evaluation, a benchmark's GEMM timer) those tensors start coming from heap memory that is returned to
the OS on free and page-faulted back on the next step. Measured, COMBO step at d3rlpy's settings,
1 thread: 106-107 ms with fixed thresholds against 112-114 ms after such a disturbance with the
defaults. Fixed thresholds keep freed memory (up to `trim_bytes` at the top of the heap) for reuse.

Respects a user's own glibc settings (MALLOC_MMAP_THRESHOLD_, MALLOC_TRIM_THRESHOLD_, GLIBC_TUNABLES
with malloc entries) and does nothing off glibc.
"""

from __future__ import annotations

import ctypes
import os
import sys

import torch

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # from glibc's malloc.h
_applied: bool | None = None


def keep_freed_memory(device: str | torch.device = "cpu", trim_bytes: int = 512 << 20,
                      mmap_bytes: int = 32 << 20) -> bool:
    """For a trainer on `device`: on CPU, fix glibc's mmap threshold (blocks up to `mmap_bytes`,
    glibc's maximum 32 MiB, come from the heap) and trim threshold; elsewhere nothing. Idempotent;
    returns whether the settings are in effect."""
    global _applied
    if torch.device(device).type != "cpu":
        return False
    if _applied is not None:
        return _applied
    _applied = False
    own = any(k in os.environ for k in ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_"))
    if own or "malloc" in os.environ.get("GLIBC_TUNABLES", "") or not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
        libc.gnu_get_libc_version.restype = ctypes.c_char_p  # glibc only: musl has no such symbol
        if not libc.gnu_get_libc_version():
            return False
    except (OSError, AttributeError):
        return False
    _applied = bool(libc.mallopt(_M_MMAP_THRESHOLD, mmap_bytes)) and bool(libc.mallopt(_M_TRIM_THRESHOLD, trim_bytes))
    return _applied
