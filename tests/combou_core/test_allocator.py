"""combou_core.allocator: glibc's malloc thresholds fixed once per process, unless the user set their own."""

import ctypes
import platform

import pytest

from combou_core import allocator


@pytest.fixture
def fresh(monkeypatch):
    monkeypatch.setattr(allocator, "_applied", None)
    for var in ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "GLIBC_TUNABLES"):
        monkeypatch.delenv(var, raising=False)


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc only")
def test_applies_once_on_glibc(fresh, monkeypatch):
    assert allocator.keep_freed_memory() is True

    def no_libc(*a, **k):
        raise AssertionError("libc loaded a second time")

    monkeypatch.setattr(ctypes, "CDLL", no_libc)
    assert allocator.keep_freed_memory() is True  # cached: mallopt is not called again


@pytest.mark.parametrize("var, value", [("MALLOC_TRIM_THRESHOLD_", "1000"), ("MALLOC_MMAP_THRESHOLD_", "65536"),
                                        ("GLIBC_TUNABLES", "glibc.malloc.trim_threshold=1000")])
def test_a_users_own_malloc_settings_are_left_alone(fresh, monkeypatch, var, value):
    monkeypatch.setenv(var, value)

    def no_libc(*a, **k):
        raise AssertionError("mallopt must not be called over the user's settings")

    monkeypatch.setattr(ctypes, "CDLL", no_libc)
    assert allocator.keep_freed_memory() is False


def test_no_glibc_means_no_change(fresh, monkeypatch):
    def missing(*a, **k):
        raise OSError("libc.so.6: cannot open shared object file")

    monkeypatch.setattr(ctypes, "CDLL", missing)
    assert allocator.keep_freed_memory() is False


def test_a_gpu_trainer_changes_nothing(fresh, monkeypatch):
    def no_libc(*a, **k):
        raise AssertionError("mallopt must not be called for a non-CPU device")

    monkeypatch.setattr(ctypes, "CDLL", no_libc)
    assert allocator.keep_freed_memory("cuda:0") is False
    assert allocator._applied is None  # a later CPU trainer still applies them
