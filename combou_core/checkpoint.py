"""Checkpoints: atomic writes, `weights_only` loads, RNG capture.

All randomness in the core draws from torch's global generator (and numpy is not used for sampling),
so the RNG state of a run is exactly torch's CPU (and CUDA) state, and a resumed run replays the same
stream as an uninterrupted one. (A seed batch, `batched.py`, draws each run's numbers from a generator
of the run's own and saves its state as that run's global state: the checkpoint is a solo run's.)
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any

import torch


def rng_state() -> dict[str, Any]:
    state = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def atomic_save(obj: Any, path: str | os.PathLike) -> None:
    """torch.save to a temp file in the same directory, fsync, then rename: never a half-written file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def safe_load(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> Any:
    """Load tensors and plain containers only: no arbitrary unpickling."""
    return torch.load(path, map_location=map_location, weights_only=True)


class DivergenceError(RuntimeError):
    """A loss, Q value or parameter became non-finite (or absurdly large)."""


def check_finite(stage: str, epoch: int, values: dict[str, float], max_abs: float = float("inf")) -> None:
    for name, v in values.items():
        if not (abs(v) < float("inf")) or v != v or abs(v) > max_abs:
            raise DivergenceError(f"{stage} diverged at epoch {epoch}: {name} = {v}")
