"""``BoxRefinerModule``: the box refiner of stage 1c (each detected box read again) as a LightningModule.

It trains a :class:`~kspecpose.models.box_refiner.BoxRefiner` on the same
:class:`~kspecpose.data.samples.DetectionBatch` batches as the detector (composited images for training, the
source's own images for validation): each ground-truth visible box, jittered as a detector's boxes are, is cropped,
and the net reads the ground-truth box back. It reads and writes no files.

Convention:
    Boxes are kspecpose's ``(x1, y1, x2, y2)`` (pixel centres at integers). Errors are per side, as a fraction of the
    ground-truth box's longer side (the unit the template cascade's box terms use).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import pytorch_lightning as pl
import torch
import torch.nn.functional as F
from kornia.core.check import KORNIA_CHECK

from kspecpose.lit.checkpoint_objects import object_set_or_none, save_object_set, verify_object_set
from kspecpose.lit.detector_module import _unpack
from kspecpose.lit.identity_module import jitter_boxes
from kspecpose.lit.object_tensors import as_object_models
from kspecpose.lit.optimizers import OptimizerFactory, SchedulerFactory, net_optimizers
from kspecpose.models.box_refiner import BoxRefiner, crop_to_image_boxes, image_to_crop_boxes


def side_errors(boxes: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """Each side's absolute error as a fraction of the ground-truth box's longer side.

    Args:
        boxes, gt: (N, 4) ``(x1, y1, x2, y2)``.

    Returns:
        (N, 4) errors.

    Example:
        >>> side_errors(torch.tensor([[1., 0., 20., 10.]]), torch.tensor([[0., 0., 20., 10.]]))
        tensor([[0.0500, 0.0000, 0.0000, 0.0000]])
    """
    side = (gt[:, 2:] - gt[:, :2]).amax(dim=1, keepdim=True).clamp_min(1.0)
    return (boxes - gt).abs() / side


class BoxRefinerModule(pl.LightningModule):
    """Train a :class:`BoxRefiner` on jittered ground-truth boxes; validate its side error on the source's images.

    Args:
        net: the refiner; ``None`` builds one from ``net_config`` (how checkpoints are reloaded) or the settings below.
        optimizer: a factory ``params -> Optimizer`` (Hydra ``_partial_: true``); default ``AdamW(lr=1e-3)``.
        scheduler: a factory ``optimizer -> LRScheduler`` (``_partial_``) or ``None``.
        objects: ``obj_id -> ObjectModel`` the data holds (recorded in the checkpoint).
        crop_size, pad, arch, width: :class:`BoxRefiner` settings when the net is built here.
        jitter_shift, jitter_scale: training box jitter (:func:`~kspecpose.lit.identity_module.jitter_boxes`),
            wider than a detector's box errors so that the net sees every error it will meet.
        samples_per_box: jittered copies of each ground-truth box per training image.
        min_side: ground-truth boxes whose longer side is below this (px) are not trained on.
        scheduler_interval: ``'epoch'`` or ``'step'``.
        net_config: :class:`BoxRefiner` arguments, saved so that ``load_from_checkpoint(path)`` rebuilds the net.

    Logs:
        ``train/loss`` (L1 in fractions of the jittered box's longer side); per split ``<split>/side_err`` (the refined
        boxes' mean side error, fractions of the longer side), ``<split>/side_err_in`` (the jittered boxes' own,
        the same draw every epoch) and ``<split>/side_err/obj_XX``.

    Example:
        >>> module = BoxRefinerModule(BoxRefiner(crop_size=64))
        >>> images = [torch.rand(3, 48, 64)]
        >>> targets = [{"boxes": torch.tensor([[10., 10., 30., 25.]]), "labels": torch.tensor([2])}]
        >>> crops, rel = module.training_crops(images, targets)
        >>> crops.shape[1:], rel.shape
        (torch.Size([3, 64, 64]), torch.Size([2, 4]))
    """

    def __init__(
        self,
        net: BoxRefiner | None = None,
        optimizer: OptimizerFactory | None = None,
        scheduler: SchedulerFactory | None = None,
        objects: Mapping[int, Any] | None = None,
        crop_size: int = 96,
        pad: float = 1.5,
        arch: str = "resnet18",
        width: int = 64,
        jitter_shift: float = 0.06,
        jitter_scale: float = 0.12,
        samples_per_box: int = 2,
        min_side: float = 8.0,
        scheduler_interval: str = "step",
        net_config: dict[str, Any] | None = None,
    ) -> None:
        super().__init__()
        KORNIA_CHECK(jitter_shift >= 0 and jitter_scale >= 0,
                     f"BoxRefinerModule: jitter_shift and jitter_scale must be >= 0, got jitter_shift={jitter_shift}, jitter_scale={jitter_scale}")
        KORNIA_CHECK(int(samples_per_box) >= 1, f"BoxRefinerModule: samples_per_box must be >= 1, got {samples_per_box}")
        KORNIA_CHECK(float(min_side) >= 0, f"BoxRefinerModule: min_side must be >= 0 px, got {min_side}")
        KORNIA_CHECK(scheduler_interval in ("epoch", "step"),
                     f"BoxRefinerModule: scheduler_interval must be 'epoch' or 'step', got {scheduler_interval!r}")
        if net is None:
            net = BoxRefiner(**dict(net_config or {"crop_size": int(crop_size), "pad": float(pad), "arch": str(arch), "width": int(width)}))
        net_config = {"crop_size": net.crop_size, "pad": net.pad, "arch": net.arch, "width": net.width}
        self.save_hyperparameters(ignore=["net", "objects", "optimizer", "scheduler"])
        self.net = net
        self.optimizer_factory = optimizer
        self.scheduler_factory = scheduler
        self.object_set = object_set_or_none(as_object_models(objects))
        self._val_crops = 0

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        save_object_set(checkpoint, self.object_set)

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        verify_object_set(checkpoint, self.object_set, "BoxRefinerModule")

    def _pairs(
        self, images: list[torch.Tensor], targets: list[Mapping[str, torch.Tensor]], copies: int, generator: torch.Generator | None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Crops of jittered GT boxes: (crops, jittered boxes, GT boxes, labels), the boxes in image pixels."""
        hp = self.hparams
        crops, starts, gts, labels = [], [], [], []
        for im, t in zip(images, targets):
            gt, lab = t["boxes"].float().to(im.device), t["labels"].long().to(im.device)
            keep = (gt[:, 2:] - gt[:, :2]).amax(dim=1) >= float(hp.min_side)
            gt, lab = gt[keep].repeat(copies, 1), lab[keep].repeat(copies)
            start = jitter_boxes(gt, hp.jitter_shift, hp.jitter_scale, generator=generator)
            crops.append(self.net.crops(im, start))
            starts.append(start)
            gts.append(gt)
            labels.append(lab)
        if not crops:
            z = images[0].new_zeros(0, 4) if images else torch.zeros(0, 4)
            return z.new_zeros(0, 3, self.net.crop_size, self.net.crop_size), z, z, z.new_zeros(0, dtype=torch.long)
        return torch.cat(crops), torch.cat(starts), torch.cat(gts), torch.cat(labels)

    def training_crops(self, images: list[torch.Tensor], targets: list[Mapping[str, torch.Tensor]]) -> tuple[torch.Tensor, torch.Tensor]:
        """One training batch's crops (N, 3, S, S) and the GT boxes in them (N, 4), fractions of each crop."""
        crops, start, gt, _ = self._pairs(images, targets, int(self.hparams.samples_per_box), None)
        return crops, image_to_crop_boxes(gt, self.net.squares(start))

    def training_step(self, batch: Any, batch_idx: int) -> torch.Tensor | None:
        images, targets = _unpack(batch)
        crops, rel = self.training_crops(images, targets)
        if crops.shape[0] == 0:
            return None
        # In fractions of the jittered box's longer side (a crop is pad times that side): every box size weighs the same.
        loss = F.l1_loss(self.net(crops), rel) * self.net.pad
        self.log("train/loss", loss, prog_bar=True, batch_size=crops.shape[0])
        return loss

    def _eval_step(self, batch: Any, batch_idx: int, split: str) -> None:
        images, targets = _unpack(batch)
        # The same jitter every epoch, so that the curve compares like with like.
        g = torch.Generator().manual_seed(1000 + batch_idx)
        crops, start, gt, obj = self._pairs(images, targets, 1, g)
        if split == "val":
            self._val_crops += int(crops.shape[0])
        if crops.shape[0] == 0:
            return
        out = crop_to_image_boxes(self.net(crops), self.net.squares(start))
        err, err_in = side_errors(out, gt).mean(dim=1), side_errors(start, gt).mean(dim=1)
        n = err.numel()
        self.log(f"{split}/side_err", err.mean(), prog_bar=split == "val", batch_size=n)
        self.log(f"{split}/side_err_in", err_in.mean(), batch_size=n)
        for oid in sorted(set(obj.tolist())):
            sel = obj == oid
            self.log(f"{split}/side_err/obj_{oid:02d}", err[sel].mean(), batch_size=int(sel.sum()))

    def validation_step(self, batch: Any, batch_idx: int) -> None:
        self._eval_step(batch, batch_idx, "val")

    def on_validation_epoch_start(self) -> None:
        self._val_crops = 0

    def on_validation_epoch_end(self) -> None:
        # Without a box to read, val/side_err is never logged and the checkpoint callback fails on its monitor
        # with a message about logging; say what the data lack instead.
        if self._val_crops == 0 and not self.trainer.sanity_checking:
            raise ValueError(f"BoxRefinerModule: no validation box is at least model.min_side={float(self.hparams.min_side):g} px "
                             "on its longer side, so val/side_err cannot be measured: lower model.min_side, or validate on "
                             "images whose parts are larger")

    def test_step(self, batch: Any, batch_idx: int) -> None:
        self._eval_step(batch, batch_idx, "test")

    def configure_optimizers(self) -> Any:
        return net_optimizers(self)


__all__ = ["BoxRefinerModule", "side_errors"]
