"""``BudgetLR``: the learning rate falls to zero over the training budget (``max_time``, ``max_steps`` or epochs).

Why: on a CPU the budget is a time (``trainer.max_time``, "an hour of training"), not an epoch count, and with
``max_epochs=-1`` an epoch-based cosine never moves: the run ends at its full learning rate, where the weights of a
from-scratch detector still jump between checkpoints (docs/accuracy.md, session 7: mAP@0.5 0.44 at 10 minutes and
0.35 at 15). Decaying linearly to zero over whatever budget ends the run is the budget-aware schedule of Li, Yumer and
Ramanan ("Budgeted Training", ICLR 2020), and the last weights are then the annealed ones.
"""

from __future__ import annotations

import math
from typing import Any

import pytorch_lightning as pl
from kornia.core.check import KORNIA_CHECK


def budget_lr_factor(progress: float, warmup: float = 0.0, final: float = 0.0) -> float:
    """The learning-rate multiplier at ``progress`` (0 = start, 1 = end of the budget): linear to ``final``.

    Args:
        progress: the spent share of the budget (clipped to [0, 1]).
        warmup: the share of the budget over which the rate first rises linearly from 0.
        final: the multiplier at the end.

    Example:
        >>> [round(budget_lr_factor(p), 2) for p in (0.0, 0.5, 1.0)]
        [1.0, 0.5, 0.0]
        >>> round(budget_lr_factor(0.05, warmup=0.1, final=1.0), 2), round(budget_lr_factor(1.0, final=0.1), 2)
        (0.5, 0.1)
    """
    p = min(max(float(progress), 0.0), 1.0)
    f = final + (1.0 - final) * (1.0 - p)
    if warmup > 0.0 and p < warmup:
        f *= p / warmup
    return f


class BudgetLR(pl.Callback):
    """Set every parameter group's learning rate to ``base * budget_lr_factor(progress)`` before each step.

    ``progress`` is the larger of the spent shares of ``trainer.max_time`` (Lightning's ``Timer``, which resumes
    with the checkpoint) and of the step budget (``trainer.estimated_stepping_batches``, from ``max_steps`` or
    ``max_epochs``), so the rate reaches ``final`` when the first of them ends the run. With neither (``max_epochs=-1``
    and no ``max_time``) it refuses to start. It replaces a scheduler: configure none beside it.

    Args:
        warmup: share of the budget over which the rate rises from 0 (0: none).
        final: multiplier of the base rate at the end of the budget.

    Logs:
        ``train/lr`` (the first group's rate) every step.

    Example:
        >>> cb = BudgetLR(final=0.05)
        >>> cb.final, cb.warmup
        (0.05, 0.0)
    """

    def __init__(self, warmup: float = 0.0, final: float = 0.0) -> None:
        super().__init__()
        KORNIA_CHECK(0.0 <= warmup < 1.0, f"BudgetLR: warmup must be in [0, 1), got {warmup}")
        KORNIA_CHECK(0.0 <= final <= 1.0, f"BudgetLR: final must be in [0, 1], got {final}")
        self.warmup, self.final = float(warmup), float(final)
        self.base_lrs: list[float] | None = None

    @staticmethod
    def _timer(trainer: pl.Trainer) -> pl.callbacks.Timer | None:
        """Lightning's ``Timer`` of ``trainer.max_time`` (one with a duration: its ``time_remaining`` is not None)."""
        for cb in trainer.callbacks:
            if isinstance(cb, pl.callbacks.Timer) and cb.time_remaining("train") is not None:
                return cb
        return None

    def progress(self, trainer: pl.Trainer) -> float:
        """The spent share of the budget that ends first (time or steps), in [0, 1]."""
        shares = []
        timer = self._timer(trainer)
        if timer is not None:
            elapsed = timer.time_elapsed("train")
            shares.append(elapsed / max(elapsed + float(timer.time_remaining("train")), 1e-9))
        total = trainer.estimated_stepping_batches
        if total is not None and math.isfinite(float(total)) and float(total) > 0:
            shares.append(trainer.global_step / float(total))
        return min(max(shares), 1.0) if shares else 0.0

    def on_train_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        KORNIA_CHECK(
            not trainer.lr_scheduler_configs,
            "BudgetLR sets the learning rate itself: configure no scheduler beside it (model.scheduler=null)",
        )
        total = trainer.estimated_stepping_batches
        KORNIA_CHECK(
            self._timer(trainer) is not None or (total is not None and math.isfinite(float(total))),
            "BudgetLR needs a budget: trainer.max_time, trainer.max_steps or a finite trainer.max_epochs",
        )
        if self.base_lrs is None:  # not restored from a checkpoint
            self.base_lrs = [float(g["lr"]) for opt in trainer.optimizers for g in opt.param_groups]

    def on_train_batch_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule, batch: Any, batch_idx: int) -> None:
        if self.base_lrs is None:
            return
        f = budget_lr_factor(self.progress(trainer), self.warmup, self.final)
        groups = [g for opt in trainer.optimizers for g in opt.param_groups]
        for g, base in zip(groups, self.base_lrs):
            g["lr"] = base * f
        if groups:
            pl_module.log("train/lr", groups[0]["lr"], on_step=True, on_epoch=False, batch_size=1)

    def state_dict(self) -> dict[str, Any]:
        return {"base_lrs": self.base_lrs}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.base_lrs = state_dict.get("base_lrs")


__all__ = ["BudgetLR", "budget_lr_factor"]
