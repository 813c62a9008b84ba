"""``DetectorModule``: stage 1 of the cascade (2D detection of the parts) as a self-contained LightningModule.

It trains a torchvision detector (:func:`~kspecpose.models.detector.build_detector`) on
:class:`~kspecpose.data.samples.DetectionBatch` batches and validates it with COCO mAP
(``torchmetrics.detection.MeanAveragePrecision``, pycocotools backend by default). It reads and writes no files.

Convention:
    Batches and :class:`~kspecpose.models.detector.Detections` use kspecpose's boxes (pixel centres at integer
    coordinates); the module shifts them by ``+0.5`` into the torchvision model and by ``-0.5`` out of it
    (:func:`~kspecpose.models.detector.boxes_to_torchvision`). Labels are obj_ids.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import pytorch_lightning as pl
import torch
from kornia.core.check import KORNIA_CHECK
from torch import nn
from torchmetrics.detection import MeanAveragePrecision

from kspecpose.lit.checkpoint_objects import object_set_or_none, save_object_set, verify_object_set
from kspecpose.lit.object_tensors import as_object_models
from kspecpose.lit.optimizers import OptimizerFactory, SchedulerFactory, net_optimizers
from kspecpose.models.detector import Detections, boxes_from_torchvision, boxes_to_torchvision, build_detector


# The MeanAveragePrecision results logged as <split>/<key>.
_MAP_KEYS = ("map", "map_50", "map_75", "map_small", "map_medium", "map_large", "mar_100")


def detector_num_classes(net: nn.Module) -> int:
    """Class count (with background) of a torchvision FasterRCNN, FCOS or RetinaNet.

    Example:
        >>> detector_num_classes(build_detector(num_classes=4))
        4
    """
    roi = getattr(net, "roi_heads", None)
    if roi is not None:
        return int(roi.box_predictor.cls_score.out_features)
    head = getattr(getattr(net, "head", None), "classification_head", None)
    if head is not None:
        return int(head.num_classes)
    from kspecpose.models.centernet import CenterNet

    if isinstance(net, CenterNet):
        return net.num_classes
    raise TypeError(f"detector_num_classes: {type(net).__name__} is not a torchvision FasterRCNN, FCOS or RetinaNet, nor a CenterNet")


def _unpack(batch: Any) -> tuple[list[torch.Tensor], list[dict[str, torch.Tensor]]]:
    if isinstance(batch, Mapping):
        images, targets = batch.get("images"), batch.get("targets")
    elif isinstance(batch, (tuple, list)) and len(batch) == 2:
        images, targets = batch
    else:
        images, targets = getattr(batch, "images", None), getattr(batch, "targets", None)
    if images is None or targets is None:
        raise KeyError(f"DetectorModule: expected a DetectionBatch (images, targets), got {type(batch).__name__}")
    KORNIA_CHECK(len(images) == len(targets), f"DetectorModule: {len(images)} images but {len(targets)} targets")
    return list(images), list(targets)


def check_images(images: Sequence[torch.Tensor] | torch.Tensor) -> list[torch.Tensor]:
    """Validate detector input: B float RGB tensors ``(3, H, W)`` in ``[0, 1]`` (or one ``(B, 3, H, W)`` tensor).

    Example:
        >>> len(check_images(torch.rand(2, 3, 8, 8)))
        2
    """
    if torch.is_tensor(images):
        KORNIA_CHECK(images.ndim in (3, 4), f"images: expected (3, H, W), (B, 3, H, W) or a list, got {tuple(images.shape)}")
        images = [images] if images.ndim == 3 else list(images.unbind(0))
    out = []
    for i, im in enumerate(images):
        KORNIA_CHECK(torch.is_tensor(im), f"images[{i}]: expected a tensor, got {type(im).__name__}")
        KORNIA_CHECK(im.ndim == 3 and im.shape[0] == 3, f"images[{i}]: expected (3, H, W) RGB, got {tuple(im.shape)}")
        KORNIA_CHECK(im.is_floating_point(), f"images[{i}]: expected float in [0, 1] (uint8 / 255), got {im.dtype}")
        KORNIA_CHECK(im.shape[1] >= 8 and im.shape[2] >= 8, f"images[{i}]: too small ({im.shape[1]}x{im.shape[2]})")
        KORNIA_CHECK(bool(torch.isfinite(im).all()), f"images[{i}]: has NaN or inf values")
        lo, hi = float(im.min()), float(im.max())
        KORNIA_CHECK(lo >= -1e-3 and hi <= 1.0 + 1e-3, f"images[{i}]: values in [{lo:g}, {hi:g}], expected [0, 1] (uint8 / 255)")
        out.append(im)
    return out


class DetectorModule(pl.LightningModule):
    """Train a torchvision detector on obj_id-labelled boxes; validate with COCO mAP; :meth:`detect` for inference.

    Args:
        net: a torchvision FasterRCNN / FCOS / RetinaNet or a :class:`~kspecpose.models.centernet.CenterNet`, usually from :func:`build_detector`; ``None`` builds one
            from ``net_config`` (how checkpoints are reloaded).
        optimizer: a factory ``params -> Optimizer`` (Hydra ``_partial_: true``); default ``AdamW(lr=1e-3)``.
            Only parameters that require gradients are given (a partly frozen backbone stays frozen).
        scheduler: a factory ``optimizer -> LRScheduler`` (``_partial_``) or ``None``.
        objects: ``obj_id -> ObjectModel``; only its ids are used, to check that ``num_classes > max(obj_id)``.
        score_threshold: default minimum score of :meth:`detect` (mAP is computed on all of the net's detections).
        min_box_size: GT boxes narrower or lower than this (pixels) are left out of training (torchvision rejects
            empty boxes, and a 1-pixel sliver at the image border teaches nothing).
        class_metrics: also log per-object results (``val/map/obj_XX``, ``val/mar_100/obj_XX``); slower.
        map_backend: ``'pycocotools'`` or ``'faster_coco_eval'`` (torchmetrics' COCO evaluators).
        scheduler_interval: ``'epoch'`` or ``'step'``; scheduler_monitor: metric for ``ReduceLROnPlateau``.
        net_config: :func:`build_detector` arguments; filled in from ``net.build_config`` and saved, so that
            ``DetectorModule.load_from_checkpoint(path)`` rebuilds the net without being given one.
        class_agnostic: one foreground class, label 1 ("part"), for every object (``num_classes=2``); recorded in
            the checkpoint, so that :class:`~kspecpose.pipeline.PoseEstimator` identifies each box by template
            verification instead of reading its label.

    Logs:
        ``train/loss`` and its parts ``train/loss_<name>`` (torchvision's loss names, e.g. ``loss_classifier``,
        ``loss_box_reg``, ``loss_objectness``, ``loss_rpn_box_reg`` or ``classification``, ``bbox_regression``,
        ``bbox_ctrness``); per split (``val``, ``test``, each with its own metric) ``<split>/map``,
        ``<split>/map_50``, ``<split>/map_75``, ``<split>/map_small|medium|large``, ``<split>/mar_100`` (COCO's -1
        where the split has no GT box of that kind).

    Checkpoints:
        The hyperparameters hold ``net_config`` and the settings as plain values, the state dict the net's
        weights (prefix ``net.``; :func:`build_detector` reads such a file as ``weights``). Reload with
        ``DetectorModule.load_from_checkpoint(path)``.

    Example:
        >>> module = DetectorModule(build_detector(num_classes=3, min_size=64, max_size=96))
        >>> images = [torch.rand(3, 48, 64), torch.rand(3, 64, 64)]
        >>> targets = [{"boxes": torch.tensor([[10., 10., 30., 25.]]), "labels": torch.tensor([2])},
        ...            {"boxes": torch.zeros(0, 4), "labels": torch.zeros(0, dtype=torch.long)}]
        >>> losses = module.compute_loss(images, targets)
        >>> sum(losses.values()).backward()
        >>> dets = module.detect(images, score_threshold=0.0)
        >>> len(dets), dets[0].boxes.shape[1]
        (2, 4)
    """

    def __init__(
        self,
        net: nn.Module | None = None,
        optimizer: OptimizerFactory | None = None,
        scheduler: SchedulerFactory | None = None,
        objects: Mapping[int, Any] | None = None,
        score_threshold: float = 0.5,
        min_box_size: float = 1.0,
        class_metrics: bool = False,
        map_backend: str = "pycocotools",
        scheduler_interval: str = "epoch",
        scheduler_monitor: str | None = None,
        net_config: dict[str, Any] | None = None,
        class_agnostic: bool = False,
    ) -> None:
        super().__init__()
        KORNIA_CHECK(0.0 <= score_threshold <= 1.0, f"score_threshold must be in [0, 1], got {score_threshold}")
        KORNIA_CHECK(min_box_size >= 0.0, f"min_box_size must be >= 0, got {min_box_size}")
        KORNIA_CHECK(scheduler_interval in ("epoch", "step"), f"scheduler_interval must be 'epoch' or 'step', got {scheduler_interval!r}")
        KORNIA_CHECK(map_backend in ("pycocotools", "faster_coco_eval"), f"map_backend must be 'pycocotools' or 'faster_coco_eval', got {map_backend!r}")
        if net is None:
            KORNIA_CHECK(net_config is not None, "DetectorModule: give a net or a net_config to build one")
            net = build_detector(**dict(net_config))
        self.num_classes = detector_num_classes(net)
        # Plain values only: checkpoints must load under torch.load(weights_only=True) (Lightning's resume).
        net_config = getattr(net, "build_config", None) or (dict(net_config) if net_config is not None else None)
        self.save_hyperparameters(ignore=["net", "objects", "optimizer", "scheduler"])
        self.net = net
        self.optimizer_factory = optimizer
        self.scheduler_factory = scheduler
        objects = as_object_models(objects)
        self.obj_ids = sorted(int(k) for k in objects) if objects else None
        self.object_set = object_set_or_none(objects)
        if class_agnostic:
            KORNIA_CHECK(
                self.num_classes == 2,
                f"DetectorModule: class_agnostic needs a net with num_classes=2 (background + part), got {self.num_classes}: "
                "set model.net.num_classes=2",
            )
        elif self.obj_ids:
            KORNIA_CHECK(
                self.obj_ids[0] >= 1 and self.obj_ids[-1] < self.num_classes,
                f"DetectorModule: obj_ids {self.obj_ids} need num_classes >= {self.obj_ids[-1] + 1} (label 0 is the "
                f"background), the net has {self.num_classes}: set model.net.num_classes={self.obj_ids[-1] + 1}",
            )

        def metric() -> MeanAveragePrecision:
            return MeanAveragePrecision(box_format="xyxy", iou_type="bbox", class_metrics=class_metrics, backend=map_backend)

        self.split_metrics = nn.ModuleDict({"val": metric(), "test": metric()})

    @property
    def class_agnostic(self) -> bool:
        """True when every detection is labelled 1 ("part") whatever the object (see the ``class_agnostic`` argument)."""
        return bool(self.hparams.get("class_agnostic", False))

    def setup(self, stage: str) -> None:
        # Class-agnostic labels (all 1) on a per-class net would silently train "everything is obj_id 1".
        dm = getattr(self.trainer, "datamodule", None) if self._trainer is not None else None
        data_agnostic = getattr(dm, "detect_class_agnostic", None)
        KORNIA_CHECK(
            data_agnostic is None or bool(data_agnostic) == self.class_agnostic,
            f"DetectorModule: data.detect_class_agnostic={bool(data_agnostic)} but model.class_agnostic={self.class_agnostic}: set both "
            "(with model.net.num_classes=2 for a class-agnostic detector)",
        )

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        save_object_set(checkpoint, self.object_set)

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        verify_object_set(checkpoint, self.object_set, "DetectorModule")

    # ------------------------------------------------------------------ inference
    @torch.no_grad()
    def detect(
        self,
        images: Sequence[torch.Tensor] | torch.Tensor,
        score_threshold: float | None = None,
        nms_iou: float | None = None,
    ) -> list[Detections]:
        """Detect the parts in B images.

        Args:
            images: B float RGB tensors (3, H, W) in [0, 1] (sizes may differ), or one (B, 3, H, W) tensor.
            score_threshold: keep detections scoring at least this; ``None`` = the module's ``score_threshold``.
            nms_iou: if set, a class-agnostic NMS at this IoU after the net's per-class NMS (look-alike parts
                otherwise get one box per class at the same place).

        Returns:
            B :class:`Detections` (kspecpose box convention, labels = obj_ids), sorted by decreasing score,
            on the images' device.
        """
        from torchvision.ops import nms

        images = check_images(images)
        thr = float(self.hparams.score_threshold if score_threshold is None else score_threshold)
        was_training = self.net.training
        self.net.eval()
        try:
            raw = self.net([im.to(self.device) for im in images])
        finally:
            self.net.train(was_training)
        out = []
        for im, r in zip(images, raw):
            det = Detections(boxes_from_torchvision(r["boxes"].float()), r["scores"].float(), r["labels"], r.get("label_scores"))
            det = det.select(torch.argsort(det.scores, descending=True))
            det = det.select(det.scores >= thr)
            if nms_iou is not None and len(det) > 1:
                det = det.select(torch.sort(nms(det.boxes, det.scores, float(nms_iou))).values)
            out.append(det.to(im.device))
        return out

    def forward(self, images: Sequence[torch.Tensor] | torch.Tensor) -> list[Detections]:
        """Same as :meth:`detect` with the default threshold."""
        return self.detect(images)

    def predict_step(self, batch: Any, batch_idx: int, dataloader_idx: int = 0) -> list[Detections]:
        images = batch if torch.is_tensor(batch) or (isinstance(batch, list) and batch and torch.is_tensor(batch[0])) else _unpack(batch)[0]
        return self.detect(images)

    # ------------------------------------------------------------------ training
    def _torchvision_targets(self, targets: Sequence[Mapping[str, torch.Tensor]]) -> list[dict[str, torch.Tensor]]:
        out = []
        for i, t in enumerate(targets):
            boxes, labels = t.get("boxes"), t.get("labels")
            KORNIA_CHECK(boxes is not None and labels is not None, f"targets[{i}]: needs 'boxes' and 'labels'")
            KORNIA_CHECK(boxes.ndim == 2 and boxes.shape[1] == 4, f"targets[{i}]['boxes']: expected (N, 4), got {tuple(boxes.shape)}")
            KORNIA_CHECK(tuple(labels.shape) == (boxes.shape[0],), f"targets[{i}]['labels']: expected ({boxes.shape[0]},), got {tuple(labels.shape)}")
            labels = labels.long()
            if labels.numel():
                lo, hi = int(labels.min()), int(labels.max())
                KORNIA_CHECK(
                    lo >= 1 and hi < self.num_classes,
                    f"targets[{i}]['labels']: obj_ids must be in [1, {self.num_classes - 1}] for num_classes={self.num_classes}, "
                    f"got [{lo}, {hi}] (set model.net.num_classes to the largest obj_id + 1)",
                )
            wh = boxes[:, 2:] - boxes[:, :2]
            keep = (wh >= max(float(self.hparams.min_box_size), 1e-3)).all(dim=1)
            out.append({"boxes": boxes_to_torchvision(boxes[keep].float()), "labels": labels[keep]})
        return out

    def compute_loss(self, images: Sequence[torch.Tensor], targets: Sequence[Mapping[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
        """torchvision's loss dict for one batch (kspecpose boxes in), with the net in training mode; no logging."""
        was_training = self.net.training
        self.net.train()
        try:
            return self.net(list(images), self._torchvision_targets(targets))
        finally:
            self.net.train(was_training)

    def training_step(self, batch: Any, batch_idx: int) -> torch.Tensor:
        images, targets = _unpack(batch)
        losses = self.compute_loss(images, targets)
        loss = torch.stack(list(losses.values())).sum()
        B = len(images)
        self.log("train/loss", loss, prog_bar=True, batch_size=B)
        self.log_dict({f"train/{k if k.startswith('loss') else 'loss_' + k}": v for k, v in losses.items()}, batch_size=B)
        return loss

    def _eval_step(self, batch: Any, split: str) -> None:
        images, targets = _unpack(batch)
        dets = self.detect(images, score_threshold=0.0)
        preds = [{"boxes": d.boxes, "scores": d.scores, "labels": d.labels} for d in dets]
        gts = [{"boxes": t["boxes"].float().to(self.device), "labels": t["labels"].long().to(self.device)} for t in targets]
        self.split_metrics[split].update(preds, gts)

    def _log_epoch_metrics(self, split: str) -> None:
        metric = self.split_metrics[split]
        if not metric.update_called:
            return
        res = metric.compute()
        out = {f"{split}/{k}": res[k].float() for k in _MAP_KEYS if k in res}
        if self.hparams.class_metrics and res["classes"].numel() > 0:
            classes = res["classes"].reshape(-1).tolist()
            for key in ("map", "mar_100"):
                for oid, v in zip(classes, res[f"{key}_per_class"].reshape(-1)):
                    out[f"{split}/{key}/obj_{int(oid):02d}"] = v.float()
        metric.reset()
        # compute() already gathered every rank's detections: the values agree, and the (no-op) mean keeps Lightning
        # from warning about unsynced epoch-level logs under DDP.
        self.log_dict(out, sync_dist=True)

    def validation_step(self, batch: Any, batch_idx: int) -> None:
        self._eval_step(batch, "val")

    def on_validation_epoch_end(self) -> None:
        self._log_epoch_metrics("val")

    def test_step(self, batch: Any, batch_idx: int) -> None:
        self._eval_step(batch, "test")

    def on_test_epoch_end(self) -> None:
        self._log_epoch_metrics("test")

    def configure_optimizers(self) -> Any:
        return net_optimizers(self, self.hparams.scheduler_monitor)


__all__ = ["DetectorModule", "Detections", "check_images", "detector_num_classes"]
