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
    ) -> None:
        super().__init__()
        KORNIA_CHECK(0.0 < float(threshold) <= 1.0, f"IoUGateCallback: threshold must be in (0, 1], got {threshold}")
        self.threshold = float(threshold)
        self.monitor = monitor
        self.switch = bool(switch)
        self.stop_when_reached = bool(stop_when_reached)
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
        if not self.reached(value):
            return
        if self.switch:
            pl_module.set_phase(2)
            self.switched_at_step = int(trainer.global_step)
            log.info(
                "IoUGateCallback: %s = %.4f >= %.2f at epoch %d, step %d: phase 1 -> phase 2 (pose + aux losses)",
                self.monitor, value, self.threshold, trainer.current_epoch, trainer.global_step,
            )
            for logger in trainer.loggers:
                logger.log_metrics({"gate/phase": 2.0, "gate/mask_iou": value}, step=trainer.global_step)
        if self.stop_when_reached:
            log.info("IoUGateCallback: %s = %.4f >= %.2f: phase 1 done, stopping", self.monitor, value, self.threshold)
            trainer.should_stop = True

    def state_dict(self) -> dict[str, Any]:
        return {"switched_at_step": self.switched_at_step}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.switched_at_step = state_dict.get("switched_at_step")
