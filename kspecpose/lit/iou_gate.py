"""``IoUGateCallback``: the paper's training order (§V-B) as a Lightning callback.

Phase 1 trains only the flow and segmentation heads; once the validation mask IoU reaches the
threshold (85 % in the paper) the module switches to phase 2, pose plus the auxiliary losses.
"""

from __future__ import annotations

import logging
from typing import Any

import pytorch_lightning as pl
import torch
from kornia.core.check import KORNIA_CHECK

log = logging.getLogger(__name__)


class IoUGateCallback(pl.Callback):
    """Switch a :class:`~kspecpose.lit.RefinerModule` from phase 1 to phase 2 at a mask-IoU threshold.

    The phase lives in the module (a buffer in its state dict), so it survives checkpoints and
    resume; this callback only reads the metric and flips it.

    Args:
        threshold: the ``monitor`` value at which phase 1 ends (paper: 0.85).
        monitor: the validation metric to watch.
        switch: switch the module to phase 2 when the threshold is reached (``stage=refine``).
        stop_when_reached: stop training when the threshold is reached (``stage=refine_pretrain``:
            phase 1 only, the pre-trained flow and mask heads are the product).
        max_phase1_steps: with ``switch``, also open the gate at the first validation after this many training
            steps even if the threshold was not reached (a fixed training budget must leave the pose head
            time to train); ``None`` waits for the threshold as in the paper. Which of the two opened the gate
            is logged.

    The module must have ``phase`` (int) and ``set_phase(phase)``. The switch is logged (the Python
    logger and, when the trainer has loggers, a ``gate/phase`` metric); the module also logs
    ``train/phase`` every step.

    Example:
        >>> gate = IoUGateCallback(threshold=0.85)
        >>> gate.reached(0.86), gate.reached(0.5)
        (True, False)
    """

    def __init__(
        self,
        threshold: float = 0.85,
        monitor: str = "val/mask_iou",
        switch: bool = True,
        stop_when_reached: bool = False,
        max_phase1_steps: int | None = None,
    ) -> None:
        super().__init__()
        KORNIA_CHECK(0.0 < float(threshold) <= 1.0, f"IoUGateCallback: threshold must be in (0, 1], got {threshold}")
        self.threshold = float(threshold)
        self.monitor = monitor
        self.switch = bool(switch)
        self.stop_when_reached = bool(stop_when_reached)
        KORNIA_CHECK(
            max_phase1_steps is None or int(max_phase1_steps) > 0,
            f"IoUGateCallback: max_phase1_steps must be a positive step count or None, got {max_phase1_steps}",
        )
        self.max_phase1_steps = None if max_phase1_steps is None else int(max_phase1_steps)
        self.switched_at_step: int | None = None

    def reached(self, value: float) -> bool:
        """Whether a metric value passes the gate."""
        return float(value) >= self.threshold

    def on_validation_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        # Epoch-level metrics are only in callback_metrics once the validation epoch has ended.
        if trainer.sanity_checking or int(getattr(pl_module, "phase", 2)) != 1:
            return
        value = trainer.callback_metrics.get(self.monitor)
        if value is None:
            log.warning("IoUGateCallback: %s was not logged; the gate stays closed", self.monitor)
            return
        value = float(value.item() if torch.is_tensor(value) else value)
        out_of_steps = self.switch and self.max_phase1_steps is not None and int(trainer.global_step) >= self.max_phase1_steps
        if not self.reached(value) and not out_of_steps:
            return
        if self.switch:
            pl_module.set_phase(2)
            self.switched_at_step = int(trainer.global_step)
            why = f">= {self.threshold:.2f}" if self.reached(value) else f"< {self.threshold:.2f}, but max_phase1_steps={self.max_phase1_steps} is spent"
            log.info(
                "IoUGateCallback: %s = %.4f %s at epoch %d, step %d: phase 1 -> phase 2 (pose + aux losses)",
                self.monitor, value, why, trainer.current_epoch, trainer.global_step,
            )
            for logger in trainer.loggers:
                logger.log_metrics(
                    {"gate/phase": 2.0, "gate/mask_iou": value, "gate/by_threshold": float(self.reached(value))}, step=trainer.global_step
                )
        if self.stop_when_reached and self.reached(value):
            log.info("IoUGateCallback: %s = %.4f >= %.2f: phase 1 done, stopping", self.monitor, value, self.threshold)
            trainer.should_stop = True

    def state_dict(self) -> dict[str, Any]:
        return {"switched_at_step": self.switched_at_step}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.switched_at_step = state_dict.get("switched_at_step")
