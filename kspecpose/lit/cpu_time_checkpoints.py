"""``CpuTimeCheckpoints``: save checkpoints after given CPU-minutes of training, then stop (learning curves on a CPU)."""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pytorch_lightning as pl
from kornia.core.check import KORNIA_CHECK


class CpuTimeCheckpoints(pl.Callback):
    """Write ``cpu_<MM.M>min.ckpt`` when the training process has used each of ``minutes`` of CPU time.

    CPU time (``time.process_time``: this process and all its threads) rather than wall time, so that runs on cores
    shared with other jobs compare by the work they did. With ``num_workers=0`` it includes making the data (a
    render or a composite), which is what a recipe costs; DataLoader worker processes are not counted.

    Args:
        dirpath: folder of the checkpoints (created).
        minutes: the CPU-minutes at which to save, rising.
        stop: stop training after the last one.

    Example:
        >>> cb = CpuTimeCheckpoints("/tmp/snap", minutes=[0.5, 1])
        >>> [round(m, 2) for m in cb.minutes]
        [0.5, 1.0]
    """

    def __init__(self, dirpath: str | Path, minutes: Sequence[float] = (3, 6, 10, 15), stop: bool = True) -> None:
        super().__init__()
        mins = [float(m) for m in minutes]
        KORNIA_CHECK(len(mins) > 0 and all(m > 0 for m in mins), f"CpuTimeCheckpoints: minutes must be > 0, got {mins}")
        KORNIA_CHECK(mins == sorted(mins), f"CpuTimeCheckpoints: minutes must rise, got {mins}")
        self.dirpath = Path(dirpath)
        self.minutes = mins
        self.stop = bool(stop)
        self._start: float | None = None
        self._next = 0
        self.saved: list[Path] = []

    def on_train_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self._start = time.process_time()

    def on_train_batch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule, outputs: Any, batch: Any, batch_idx: int) -> None:
        if self._start is None or self._next >= len(self.minutes):
            return
        used = (time.process_time() - self._start) / 60.0
        if used < self.minutes[self._next]:
            return
        self.dirpath.mkdir(parents=True, exist_ok=True)
        path = self.dirpath / f"cpu_{self.minutes[self._next]:04.1f}min.ckpt"
        tmp = path.with_name(path.name + ".tmp")
        trainer.save_checkpoint(str(tmp))
        if trainer.is_global_zero:
            os.replace(tmp, path)
        self.saved.append(path)
        print(f"CpuTimeCheckpoints: {path} after {used:.2f} CPU-min, step {trainer.global_step}, {time.strftime('%H:%M:%S')}", flush=True)
        # One save per batch: a mark passed in a long step is written at its end, the next at a later step.
        self._next += 1
        if self.stop and self._next >= len(self.minutes):
            trainer.should_stop = True


__all__ = ["CpuTimeCheckpoints"]
