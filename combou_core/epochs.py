"""The epoch loop that COMBO (`combo.ComboTrainer`) and behaviour cloning (`bc.BCTrainer`) share.

One epoch is `steps_per_epoch` gradient steps whose metrics are summed as tensors and read once (one
sync per epoch), then checked, evaluated every `eval_every` epochs (and at the last), appended to the
history, checkpointed with the RNG state every `checkpoint_every` epochs (and at the last), and
yielded. A trainer built on a checkpoint resumes from it and replays the uninterrupted run exactly.

A trainer supplies `train_step`, the policy it evaluates (`policy`), what its checkpoint holds beyond
the loop's own state (`_state` / `_restore`), and, where it needs them, two hooks: `_before_step`
(COMBO's model rollouts) and `_end_epoch` (COMBO's schedule and divergence guard).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Callable, Iterator, Optional

import torch

from .checkpoint import atomic_save, check_finite, rng_state, safe_load, set_rng_state
from .evaluation import evaluate


class EpochLoop:
    stage = "train"
    """The name in a divergence error ("combo diverged at epoch 3: ...")."""

    # Set by the trainer before `_start_loop`: cfg has epochs, steps_per_epoch, eval_every,
    # eval_episodes and checkpoint_every.
    cfg: Any
    env_id: Optional[str]
    seed: int
    eval_refs: Optional[tuple[float, float]]
    device: torch.device
    checkpoint: Optional[Path]
    reference_metrics: dict[str, float]

    def _start_loop(self) -> None:
        """The loop's state at epoch 0, or the checkpoint's where one exists (call last in __init__)."""
        self.epoch = 0
        self.step = 0
        self.history: list[dict[str, float]] = []
        self.resumed_from: Optional[int] = None
        if self.checkpoint and self.checkpoint.exists():
            st = safe_load(self.checkpoint, map_location=self.device)
            self._restore(st)
            self.epoch, self.step = int(st["epoch"]), int(st["step"])
            self.history = json.loads(st["history"])
            set_rng_state(st["rng"])
            self.resumed_from = self.epoch
            self._after_restore()

    # --- what a trainer supplies -------------------------------------------------------------------
    @property
    def policy(self) -> torch.nn.Module:
        raise NotImplementedError

    def train_step(self) -> dict[str, torch.Tensor]:
        raise NotImplementedError

    def _state(self) -> dict[str, Any]:
        """The trainer's part of a checkpoint (tensors and plain containers: it is loaded weights-only)."""
        raise NotImplementedError

    def _restore(self, st: dict[str, Any]) -> None:
        raise NotImplementedError

    def _after_restore(self) -> None:
        """Runs once a checkpoint is restored, RNG state included (COMBO refills a model buffer that a
        portable export left out)."""

    def _before_step(self) -> Optional[dict[str, float]]:
        """Runs before each gradient step; what it returns is reported with the epoch (the latest wins)."""
        return None

    def _end_epoch(self, metrics: dict[str, float]) -> None:
        """Runs once the epoch's step metrics are read, before evaluation; raises to stop a bad run."""
        check_finite(self.stage, self.epoch, metrics)

    # --- the loop ----------------------------------------------------------------------------------
    def _save(self) -> None:
        assert self.checkpoint is not None
        atomic_save({**self._state(), "epoch": self.epoch, "step": self.step, "rng": rng_state(),
                     "history": json.dumps(self.history)}, self.checkpoint)

    def run(self, progress: Optional[Callable[[int, int], None]] = None) -> Iterator[dict[str, float]]:
        """Train to `cfg.epochs`, yielding one metrics dict per epoch (key `epoch`, 1-based)."""
        cfg = self.cfg
        while self.epoch < cfg.epochs:
            t0 = time.time()
            acc: dict[str, torch.Tensor] = {}
            side: dict[str, float] = {}
            for _ in range(cfg.steps_per_epoch):
                side = self._before_step() or side
                for k, v in self.train_step().items():
                    acc[k] = acc[k] + v if k in acc else v
                self.step += 1
            yield self._close_epoch(acc, side, t0, progress)

    def _close_epoch(self, acc: dict[str, torch.Tensor], side: dict[str, float], t0: float,
                     progress: Optional[Callable[[int, int], None]] = None) -> dict[str, float]:
        """The epoch's end, once its steps ran: `acc` holds the step metrics summed over the epoch,
        `side` what `_before_step` last reported, `t0` the epoch's start. Checks, evaluates, records and
        checkpoints the epoch and returns its metrics (also called per run by `batched.BatchedCombo`)."""
        cfg = self.cfg
        self.epoch += 1
        metrics = {k: float(v) / cfg.steps_per_epoch for k, v in acc.items()}  # one sync per epoch
        self._end_epoch(metrics)
        metrics.update(side)
        metrics.update(self.reference_metrics)
        metrics["time/epoch_s"] = time.time() - t0
        if self.env_id and cfg.eval_episodes and (self.epoch % cfg.eval_every == 0 or self.epoch == cfg.epochs):
            te = time.time()
            metrics.update(evaluate(self.policy, self.env_id, cfg.eval_episodes,
                                    seed=self.seed * 100_000 + self.epoch * 100, refs=self.eval_refs))
            metrics["time/eval_s"] = time.time() - te
        metrics["epoch"] = self.epoch
        self.history.append(metrics)
        if self.checkpoint and (self.epoch % cfg.checkpoint_every == 0 or self.epoch == cfg.epochs):
            self._save()
        if progress:
            progress(self.epoch, cfg.epochs)
        return metrics
