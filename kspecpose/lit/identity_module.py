"""``IdentityModule``: the box classifier of stage 1 (which part a detected box holds) as a LightningModule.

It trains a :class:`~kspecpose.models.part_classifier.PartClassifier` on the same
:class:`~kspecpose.data.samples.DetectionBatch` batches as the detector (composited images for training, the
source's own images for validation): crops of every ground-truth box, jittered as a detector's boxes are, plus
crops of background boxes labelled "no part". It reads and writes no files.

Convention:
    Boxes are kspecpose's (pixel centres at integers); labels are obj_ids; class 0 of the net is "no part".
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import pytorch_lightning as pl
import torch
import torch.nn.functional as F
from kornia.core.check import KORNIA_CHECK
from torchvision.ops import box_iou

from kspecpose.lit.checkpoint_objects import object_set_or_none, save_object_set, verify_object_set
from kspecpose.lit.detector_module import _unpack
from kspecpose.lit.object_tensors import as_object_models
from kspecpose.lit.optimizers import OptimizerFactory, SchedulerFactory, net_optimizers
from kspecpose.models.part_classifier import PartClassifier


def jitter_boxes(boxes: torch.Tensor, shift: float, scale: float, generator: torch.Generator | None = None) -> torch.Tensor:
    """Boxes moved and resized at random, as a detector's boxes differ from the ground truth.

    Args:
        boxes: (N, 4) ``(x1, y1, x2, y2)``.
        shift: std of the centre's shift, as a fraction of the box's width and height.
        scale: std of the log of each side's scale factor.
        generator: random source (``None``: torch's global one).

    Returns:
        (N, 4) jittered boxes, at least 1 px wide and tall.

    Example:
        >>> b = torch.tensor([[10., 10., 30., 50.]])
        >>> torch.equal(jitter_boxes(b, 0.0, 0.0), b)
        True
    """
    if boxes.shape[0] == 0 or (shift == 0 and scale == 0):
        return boxes.clone()
    wh = (boxes[:, 2:] - boxes[:, :2]).clamp_min(1.0)
    c = 0.5 * (boxes[:, :2] + boxes[:, 2:])
    r = torch.randn(boxes.shape[0], 4, generator=generator).to(boxes)
    c = c + shift * wh * r[:, :2]
    wh = (wh * torch.exp(scale * r[:, 2:])).clamp_min(1.0)
    return torch.cat([c - 0.5 * wh, c + 0.5 * wh], dim=1)


def background_boxes(
    boxes: torch.Tensor, height: int, width: int, n: int, max_iou: float = 0.2, size_range: tuple[float, float] = (16.0, 200.0),
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Up to ``n`` random boxes inside the image that overlap no ground-truth box by more than ``max_iou``.

    Args:
        boxes: (M, 4) the image's ground-truth boxes.
        height, width: image size.
        n: boxes wanted.
        max_iou: largest IoU with a ground-truth box.
        size_range: the longer side, pixels (log-uniform); the aspect ratio is log-uniform in [1/2, 2].
        generator: random source.

    Returns:
        (K, 4) with ``K <= n`` (candidates that overlap a part are dropped, not redrawn).

    Example:
        >>> b = background_boxes(torch.tensor([[0., 0., 63., 47.]]), 48, 64, 4, max_iou=0.0)
        >>> b.shape[0]
        0
    """
    if n <= 0:
        return boxes.new_zeros(0, 4)
    k = 4 * n  # candidates: most land clear of the parts
    lo, hi = (float(v) for v in size_range)
    hi = min(hi, float(min(height, width)))
    lo = min(lo, hi)
    r = torch.rand(k, 4, generator=generator)
    side = torch.exp(torch.log(torch.tensor(lo)) + r[:, 0] * (torch.log(torch.tensor(hi)) - torch.log(torch.tensor(lo))))
    aspect = torch.exp((r[:, 1] - 0.5) * 2.0 * torch.log(torch.tensor(2.0)))
    w = torch.where(aspect >= 1, side, side * aspect)
    h = torch.where(aspect >= 1, side / aspect, side)
    x1 = r[:, 2] * (width - w).clamp_min(0) - 0.5
    y1 = r[:, 3] * (height - h).clamp_min(0) - 0.5
    cand = torch.stack([x1, y1, x1 + w, y1 + h], dim=1).to(boxes)
    if boxes.shape[0]:
        cand = cand[box_iou(cand, boxes.to(cand)).amax(dim=1) <= max_iou]
    return cand[:n]


class IdentityModule(pl.LightningModule):
    """Train a :class:`PartClassifier` on the crops of detection batches; validate its accuracy on ground-truth boxes.

    Args:
        net: the classifier; ``None`` builds one from ``net_config`` (how checkpoints are reloaded) or from ``objects``.
        optimizer: a factory ``params -> Optimizer`` (Hydra ``_partial_: true``); default ``AdamW(lr=1e-3)``.
        scheduler: a factory ``optimizer -> LRScheduler`` (``_partial_``) or ``None``.
        objects: ``obj_id -> ObjectModel``; its ids must be among the net's.
        crop_size, pad, arch: :class:`PartClassifier` settings when the net is built here.
        jitter_shift, jitter_scale: training box jitter (:func:`jitter_boxes`), like the detector's box errors.
        negatives_per_image: "no part" boxes per training image (:func:`background_boxes`).
        scheduler_interval: ``'epoch'`` or ``'step'``.
        net_config: :class:`PartClassifier` arguments, saved so that ``load_from_checkpoint(path)`` rebuilds the net.

    Logs:
        ``train/loss``, ``train/acc`` (every crop, "no part" included); per split ``<split>/loss``, ``<split>/acc``
        (ground-truth boxes: the right part among all classes), ``<split>/acc/obj_XX``.

    Example:
        >>> module = IdentityModule(PartClassifier([1, 2], crop_size=32))
        >>> images = [torch.rand(3, 48, 64)]
        >>> targets = [{"boxes": torch.tensor([[10., 10., 30., 25.]]), "labels": torch.tensor([2])}]
        >>> crops, labels = module.training_crops(images, targets)
        >>> crops.shape[1:], int(labels[0])
        (torch.Size([3, 32, 32]), 2)
    """

    def __init__(
        self,
        net: PartClassifier | None = None,
        optimizer: OptimizerFactory | None = None,
        scheduler: SchedulerFactory | None = None,
        objects: Mapping[int, Any] | None = None,
        crop_size: int = 64,
        pad: float = 1.2,
        arch: str = "resnet18",
        jitter_shift: float = 0.06,
        jitter_scale: float = 0.12,
        negatives_per_image: int = 1,
        scheduler_interval: str = "step",
        net_config: dict[str, Any] | None = None,
    ) -> None:
        super().__init__()
        objects = as_object_models(objects)
        KORNIA_CHECK(jitter_shift >= 0 and jitter_scale >= 0, f"IdentityModule: jitter must be >= 0, got {jitter_shift}, {jitter_scale}")
        KORNIA_CHECK(negatives_per_image >= 0, f"IdentityModule: negatives_per_image must be >= 0, got {negatives_per_image}")
        KORNIA_CHECK(scheduler_interval in ("epoch", "step"), f"scheduler_interval must be 'epoch' or 'step', got {scheduler_interval!r}")
        if net is None:
            if net_config is None:
                KORNIA_CHECK(bool(objects), "IdentityModule: give a net, a net_config or the objects to build one for")
                net_config = {"obj_ids": sorted(int(k) for k in objects), "crop_size": int(crop_size), "pad": float(pad), "arch": str(arch)}
            net = PartClassifier(**dict(net_config))
        net_config = {"obj_ids": list(net.obj_ids), "crop_size": net.crop_size, "pad": net.pad, "arch": net.arch}
        if objects:
            # A subset is fine (the pipeline keeps the known objects' labels); an object it never saw is not.
            ids = sorted(int(k) for k in objects)
            KORNIA_CHECK(set(ids) <= set(net.obj_ids), f"IdentityModule: the objects {ids} are not all among the classifier's {sorted(net.obj_ids)}")
        self.save_hyperparameters(ignore=["net", "objects", "optimizer", "scheduler"])
        self.net = net
        self.optimizer_factory = optimizer
        self.scheduler_factory = scheduler
        self.object_set = object_set_or_none(objects)
        lut = torch.full((max(net.obj_ids) + 1,), -1, dtype=torch.long)
        lut[torch.tensor(net.obj_ids)] = torch.arange(1, len(net.obj_ids) + 1)
        self.register_buffer("class_of_obj", lut, persistent=False)

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        save_object_set(checkpoint, self.object_set)

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        verify_object_set(checkpoint, self.object_set, "IdentityModule")

    def _classes(self, labels: torch.Tensor) -> torch.Tensor:
        labels = labels.long().to(self.class_of_obj.device)
        KORNIA_CHECK(
            bool(((labels >= 1) & (labels < self.class_of_obj.numel())).all()) and bool((self.class_of_obj[labels] >= 1).all()),
            f"IdentityModule: labels {sorted(set(labels.tolist()))} include obj_ids the classifier does not know ({self.net.obj_ids})",
        )
        return self.class_of_obj[labels]

    def training_crops(self, images: list[torch.Tensor], targets: list[Mapping[str, torch.Tensor]]) -> tuple[torch.Tensor, torch.Tensor]:
        """The crops of one training batch and their obj_ids (0 = "no part"): jittered GT boxes and background boxes."""
        hp = self.hparams
        crops, labels = [], []
        for im, t in zip(images, targets):
            boxes, lab = t["boxes"].float().to(im.device), t["labels"].long().to(im.device)
            pos = jitter_boxes(boxes, hp.jitter_shift, hp.jitter_scale)
            neg = background_boxes(boxes, im.shape[-2], im.shape[-1], int(hp.negatives_per_image))
            crops.append(self.net.crops(im, torch.cat([pos, neg])))
            labels.append(torch.cat([lab, lab.new_zeros(neg.shape[0])]))
        return torch.cat(crops), torch.cat(labels)

    def training_step(self, batch: Any, batch_idx: int) -> torch.Tensor | None:
        images, targets = _unpack(batch)
        crops, obj = self.training_crops(images, targets)
        if crops.shape[0] == 0:
            return None
        cls = torch.zeros_like(obj)
        cls[obj > 0] = self._classes(obj[obj > 0]).to(cls.device)
        logits = self.net(crops)
        loss = F.cross_entropy(logits, cls)
        self.log("train/loss", loss, prog_bar=True, batch_size=crops.shape[0])
        self.log("train/acc", (logits.argmax(1) == cls).float().mean(), batch_size=crops.shape[0])
        return loss

    def _eval_step(self, batch: Any, split: str) -> None:
        images, targets = _unpack(batch)
        crops = [self.net.crops(im, t["boxes"].float().to(im.device)) for im, t in zip(images, targets)]
        obj = torch.cat([t["labels"].long() for t in targets]).to(self.device)
        if obj.numel() == 0:
            return
        cls = self._classes(obj)
        logits = self.net(torch.cat(crops))
        n = cls.numel()
        right = (logits.argmax(1) == cls).float()
        self.log(f"{split}/loss", F.cross_entropy(logits, cls), batch_size=n)
        self.log(f"{split}/acc", right.mean(), prog_bar=split == "val", batch_size=n)
        for oid in sorted(set(obj.tolist())):
            sel = obj == oid
            self.log(f"{split}/acc/obj_{oid:02d}", right[sel].mean(), batch_size=int(sel.sum()))

    def validation_step(self, batch: Any, batch_idx: int) -> None:
        self._eval_step(batch, "val")

    def test_step(self, batch: Any, batch_idx: int) -> None:
        self._eval_step(batch, "test")

    def configure_optimizers(self) -> Any:
        return net_optimizers(self)


__all__ = ["IdentityModule", "background_boxes", "jitter_boxes"]
