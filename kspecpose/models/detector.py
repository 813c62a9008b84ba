"""Stage 1 of the cascade: a torchvision object detector built from scratch or from a local weights file.

Nothing is ever downloaded: every torchvision builder is called with ``weights=None`` and
``weights_backbone=None``; pretrained weights, if wanted, come from a local file.

Candidates (speed: ``python benchmarks/detector.py``; the choice of the default: :func:`build_detector`):

* ``centernet_s4``: :class:`~kspecpose.models.centernet.CenterNet`, a small anchor-free heat-map detector on a
  stride-4 map, ours; the fastest to train from scratch on a CPU (``experiment=cpu_quick`` uses it).
* ``centernet_s8``: the same with its heads on the stride-8 map (cheaper, for larger parts).
* ``fcos_resnet18_fpn`` (default): FCOS, anchor-free, on a ResNet18 FPN with P3-P7 (stride-8 features for small
  parts); built here from torchvision parts, as ``fcos_resnet50_fpn`` but on the lighter backbone.
* ``retinanet_resnet18_fpn``: RetinaNet on the same backbone.
* ``fasterrcnn_mobilenet_v3_large_320_s16_fpn``: the fastest useful one: torchvision's mobile Faster R-CNN at
  320 px short side with 150 proposals, plus a stride-16 FPN level and anchors from 16 px (torchvision's reads
  only the two stride-32 stages, with anchors from 32 px).
* ``fasterrcnn_mobilenet_v3_large_320_fpn``, ``fasterrcnn_mobilenet_v3_large_fpn``: torchvision's mobile nets
  (320 px / full resolution with 1000 proposals).
* ``fcos_resnet50_fpn``, ``retinanet_resnet50_fpn``, ``retinanet_resnet50_fpn_v2``, ``fasterrcnn_resnet50_fpn``,
  ``fasterrcnn_resnet50_fpn_v2``: torchvision's own, slow on a CPU.

Convention:
    The rest of kspecpose puts pixel centres at integer coordinates: pixel ``(u, v)`` covers
    ``[u - .5, u + .5]``, so a box around the whole ``W``-wide image is ``[-0.5, W - 0.5]``. torchvision's
    detectors (and COCO) put pixel ``u`` at ``[u, u + 1]``: the same box is ``[0, W]``. Boxes are converted at
    the boundary of the torchvision model only, with :func:`boxes_to_torchvision` (``+0.5``, targets going in)
    and :func:`boxes_from_torchvision` (``-0.5``, detections coming out); :class:`Detections` always holds
    kspecpose boxes. Labels are obj_ids as they are (label 0 is torchvision's background), so ``num_classes``
    must exceed the largest obj_id.
"""

from __future__ import annotations

import inspect
import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import torch
from kornia.core.check import KORNIA_CHECK
from torch import nn

log = logging.getLogger(__name__)

DEFAULT_ARCH = "fcos_resnet18_fpn"


# ----------------------------------------------------------------------------------------- results
@dataclass
class Detections:
    """Detections in one image, in kspecpose's box convention (pixel centres at integers).

    Also the form in which boxes from an external detector enter the pipeline.

    Attributes:
        boxes: (N, 4) float ``(x1, y1, x2, y2)`` continuous pixels.
        scores: (N,) float confidence (``1.0`` for given boxes).
        labels: (N,) int64 obj_id.
        label_scores: ``None``, or (N, C) float: each box's probability of each label, column ``k`` for obj_id
            ``k + 1`` (a :class:`~kspecpose.models.centernet.CenterNet` with ``identity_head``); the pipeline
            verifies only the labels a box is unsure between.

    Example:
        >>> det = Detections(torch.tensor([[10., 20., 50., 60.]]), torch.tensor([0.9]), torch.tensor([3]))
        >>> len(det), det.labels.dtype
        (1, torch.int64)
        >>> len(Detections.empty())
        0
    """

    boxes: torch.Tensor
    scores: torch.Tensor
    labels: torch.Tensor
    label_scores: torch.Tensor | None = None

    def __post_init__(self) -> None:
        for name in ("boxes", "scores", "labels"):
            KORNIA_CHECK(torch.is_tensor(getattr(self, name)), f"Detections.{name}: expected a tensor, got {type(getattr(self, name)).__name__}")
        n = self.boxes.shape[0] if self.boxes.ndim == 2 else -1
        KORNIA_CHECK(self.boxes.ndim == 2 and self.boxes.shape[1] == 4, f"Detections.boxes: expected (N, 4), got {tuple(self.boxes.shape)}")
        KORNIA_CHECK(tuple(self.scores.shape) == (n,), f"Detections.scores: expected ({n},), got {tuple(self.scores.shape)}")
        KORNIA_CHECK(tuple(self.labels.shape) == (n,), f"Detections.labels: expected ({n},), got {tuple(self.labels.shape)}")
        KORNIA_CHECK(self.boxes.is_floating_point(), f"Detections.boxes: expected a float tensor, got {self.boxes.dtype}")
        KORNIA_CHECK(not self.labels.is_floating_point(), f"Detections.labels: expected integer obj_ids, got {self.labels.dtype}")
        if self.label_scores is not None:
            ls = self.label_scores
            KORNIA_CHECK(torch.is_tensor(ls) and ls.ndim == 2 and ls.shape[0] == n, f"Detections.label_scores: expected ({n}, C), got {tuple(getattr(ls, 'shape', ()))}")
            self.label_scores = ls.to(self.boxes.dtype)
        self.labels = self.labels.long()
        self.scores = self.scores.to(self.boxes.dtype)

    def __len__(self) -> int:
        return int(self.boxes.shape[0])

    @classmethod
    def empty(cls, device: torch.device | str | None = None) -> "Detections":
        """No detections."""
        return cls(torch.zeros(0, 4, device=device), torch.zeros(0, device=device), torch.zeros(0, dtype=torch.long, device=device))

    @classmethod
    def from_boxes(cls, boxes: torch.Tensor, labels: torch.Tensor | Sequence[int], scores: torch.Tensor | None = None) -> "Detections":
        """Detections from given boxes (e.g. the user's own detector), score 1 unless given.

        Args:
            boxes: (N, 4) kspecpose-convention boxes; labels: N obj_ids; scores: (N,) or None.
        """
        boxes = torch.as_tensor(boxes, dtype=torch.float32) if not torch.is_tensor(boxes) else boxes.float()
        labels = torch.as_tensor(labels, dtype=torch.long, device=boxes.device)
        if scores is None:
            scores = torch.ones(boxes.shape[0] if boxes.ndim == 2 else 0, device=boxes.device)
        return cls(boxes, torch.as_tensor(scores, device=boxes.device), labels)

    def select(self, keep: torch.Tensor) -> "Detections":
        """The detections at ``keep`` (a bool mask or indices)."""
        ls = None if self.label_scores is None else self.label_scores[keep]
        return Detections(self.boxes[keep], self.scores[keep], self.labels[keep], ls)

    def to(self, device: torch.device | str) -> "Detections":
        return Detections(**{f.name: None if getattr(self, f.name) is None else getattr(self, f.name).to(device) for f in fields(self)})


def image_list(images: Sequence[torch.Tensor] | torch.Tensor) -> list[torch.Tensor]:
    """B images as a list: one ``(B, 3, H, W)`` or ``(3, H, W)`` tensor split, a sequence as given.

    Example:
        >>> len(image_list(torch.zeros(2, 3, 8, 8))), len(image_list(torch.zeros(3, 8, 8)))
        (2, 1)
    """
    if torch.is_tensor(images):
        return list(images.unbind(0)) if images.ndim == 4 else [images]
    return list(images)


def detect_images(detector: Any, images: list[torch.Tensor], score_threshold: float | None = None) -> list[Any]:
    """``detector.detect(images, score_threshold=...)``, the threshold passed only where ``detect`` takes one (a
    user's detector may not): the detections of each image."""
    takes = "score_threshold" in inspect.signature(detector.detect).parameters
    return detector.detect(images, **({"score_threshold": score_threshold} if takes else {}))


# ----------------------------------------------------------------------------------------- boxes
def boxes_to_torchvision(boxes: torch.Tensor) -> torch.Tensor:
    """kspecpose boxes (pixel centres at integers) -> torchvision/COCO boxes (pixel ``u`` covers ``[u, u+1]``).

    Args:
        boxes: (..., 4) ``(x1, y1, x2, y2)``.

    Example:
        >>> box = boxes_to_torchvision(torch.tensor([[-0.5, -0.5, 63.5, 47.5]]))   # the whole 64x48 image
        >>> torch.allclose(box, torch.tensor([[0., 0., 64., 48.]]))
        True
    """
    KORNIA_CHECK(boxes.shape[-1] == 4, f"boxes: expected (..., 4), got {tuple(boxes.shape)}")
    return boxes + 0.5


def boxes_from_torchvision(boxes: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`boxes_to_torchvision` (``-0.5``).

    Example:
        >>> box = boxes_from_torchvision(torch.tensor([[0., 0., 64., 48.]]))
        >>> torch.allclose(box, torch.tensor([[-0.5, -0.5, 63.5, 47.5]]))
        True
    """
    KORNIA_CHECK(boxes.shape[-1] == 4, f"boxes: expected (..., 4), got {tuple(boxes.shape)}")
    return boxes - 0.5


# ----------------------------------------------------------------------------------------- builders
def _frcnn_kwargs(score_thresh: float, nms_thresh: float, detections_per_img: int, roi_samples: int) -> dict[str, Any]:
    return {
        "box_score_thresh": score_thresh,
        "box_nms_thresh": nms_thresh,
        "box_detections_per_img": detections_per_img,
        "box_batch_size_per_image": roi_samples,
    }


def _one_stage_kwargs(score_thresh: float, nms_thresh: float, detections_per_img: int, roi_samples: int) -> dict[str, Any]:
    return {"score_thresh": score_thresh, "nms_thresh": nms_thresh, "detections_per_img": detections_per_img}


def _torchvision_builder(name: str) -> Callable[..., nn.Module]:
    def build(num_classes: int, **kwargs: Any) -> nn.Module:
        import torchvision.models.detection as tvd

        return getattr(tvd, name)(weights=None, weights_backbone=None, num_classes=num_classes, **kwargs)

    return build


def _resnet18_p3p7(one_stage: str) -> Callable[..., nn.Module]:
    def build(num_classes: int, **kwargs: Any) -> nn.Module:
        import torchvision.models.detection as tvd
        from torchvision.models.detection.backbone_utils import resnet_fpn_backbone
        from torchvision.ops.feature_pyramid_network import LastLevelP6P7

        # Same layout as torchvision's fcos/retinanet_resnet50_fpn (P3-P7 from C3-C5), on the lighter ResNet18.
        backbone = resnet_fpn_backbone(
            backbone_name="resnet18",
            weights=None,
            norm_layer=nn.BatchNorm2d,
            trainable_layers=5,
            returned_layers=[2, 3, 4],
            extra_blocks=LastLevelP6P7(256, 256),
        )
        return getattr(tvd, one_stage)(backbone, num_classes, **kwargs)

    return build


def _mobilenet_320_s16(num_classes: int, **kwargs: Any) -> nn.Module:
    import torchvision.models.detection as tvd
    from torchvision.models.detection.anchor_utils import AnchorGenerator
    from torchvision.models.detection.backbone_utils import mobilenet_backbone

    # torchvision's mobile FPN reads the two stride-32 stages only; adding the stride-16 stage (returned layer 3)
    # gives small parts finer anchors at little cost (the FPN level is 1/4 the size of a stride-8 one).
    backbone = mobilenet_backbone(
        backbone_name="mobilenet_v3_large", weights=None, fpn=True, norm_layer=nn.BatchNorm2d, trainable_layers=6, returned_layers=[3, 5]
    )
    anchors = AnchorGenerator(((16, 32, 64), (64, 128, 256), (128, 256, 512)), ((0.5, 1.0, 2.0),) * 3)
    defaults = {"rpn_pre_nms_top_n_test": 150, "rpn_post_nms_top_n_test": 150, "rpn_score_thresh": 0.05}  # as the _320 net
    return tvd.FasterRCNN(backbone, num_classes, rpn_anchor_generator=anchors, **{**defaults, **kwargs})


def _centernet(stride: int) -> Callable[..., nn.Module]:
    def build(num_classes: int, **kwargs: Any) -> nn.Module:
        from kspecpose.models.centernet import CenterNet

        return CenterNet(num_classes, stride=stride, **kwargs)

    return build


@dataclass(frozen=True)
class _Arch:
    build: Callable[..., nn.Module]
    family: str  # 'fasterrcnn' | 'fcos' | 'retinanet' | 'centernet'
    backbone: str  # 'mobilenet' | 'resnet' | 'centernet'
    min_size: int
    max_size: int


_ARCHS: dict[str, _Arch] = {
    "centernet_s4": _Arch(_centernet(4), "centernet", "centernet", 480, 640),
    "centernet_s8": _Arch(_centernet(8), "centernet", "centernet", 480, 640),
    "fasterrcnn_mobilenet_v3_large_320_fpn": _Arch(_torchvision_builder("fasterrcnn_mobilenet_v3_large_320_fpn"), "fasterrcnn", "mobilenet", 320, 640),
    "fasterrcnn_mobilenet_v3_large_320_s16_fpn": _Arch(_mobilenet_320_s16, "fasterrcnn", "mobilenet", 320, 640),
    "fasterrcnn_mobilenet_v3_large_fpn": _Arch(_torchvision_builder("fasterrcnn_mobilenet_v3_large_fpn"), "fasterrcnn", "mobilenet", 480, 640),
    "fasterrcnn_resnet50_fpn": _Arch(_torchvision_builder("fasterrcnn_resnet50_fpn"), "fasterrcnn", "resnet", 480, 640),
    "fasterrcnn_resnet50_fpn_v2": _Arch(_torchvision_builder("fasterrcnn_resnet50_fpn_v2"), "fasterrcnn", "resnet", 480, 640),
    "fcos_resnet18_fpn": _Arch(_resnet18_p3p7("FCOS"), "fcos", "resnet", 480, 640),
    "fcos_resnet50_fpn": _Arch(_torchvision_builder("fcos_resnet50_fpn"), "fcos", "resnet", 480, 640),
    "retinanet_resnet18_fpn": _Arch(_resnet18_p3p7("RetinaNet"), "retinanet", "resnet", 480, 640),
    "retinanet_resnet50_fpn": _Arch(_torchvision_builder("retinanet_resnet50_fpn"), "retinanet", "resnet", 480, 640),
    "retinanet_resnet50_fpn_v2": _Arch(_torchvision_builder("retinanet_resnet50_fpn_v2"), "retinanet", "resnet", 480, 640),
}

DETECTOR_ARCHS: tuple[str, ...] = tuple(_ARCHS)

# The parameters whose shape depends on num_classes: left out when a weights file has another class count.
_CLASS_HEADS = {
    "fasterrcnn": ("roi_heads.box_predictor.",),
    "fcos": ("head.classification_head.cls_logits.",),
    "retinanet": ("head.classification_head.cls_logits.",),
    "centernet": ("heat_head.2.", "id_head.2."),
}


def _check_kwargs(family: str, kwargs: dict[str, Any], mapped: set[str]) -> None:
    """torchvision hands unknown keywords on to its image transform, which ignores them: refuse them here."""
    import inspect

    import torchvision.models.detection as tvd

    from kspecpose.models.centernet import CenterNet

    cls = {"fasterrcnn": tvd.FasterRCNN, "fcos": tvd.FCOS, "retinanet": tvd.RetinaNet, "centernet": CenterNet}[family]
    known = {n for n, p in inspect.signature(cls.__init__).parameters.items() if p.kind is p.POSITIONAL_OR_KEYWORD} - {"self", "backbone", "num_classes"}
    if family != "centernet":
        known |= {"fixed_size", "size_divisible"}  # GeneralizedRCNNTransform's own
    known -= {"stride"}  # set by the arch's name
    bad = sorted(set(kwargs) - known)
    KORNIA_CHECK(not bad, f"build_detector: unknown keyword(s) {bad} for {cls.__name__}; known: {', '.join(sorted(known))}")
    twice = sorted(set(kwargs) & (mapped | {"min_size", "max_size"}))
    KORNIA_CHECK(
        not twice, f"build_detector: set {twice} through score_thresh, nms_thresh, detections_per_img, roi_samples_per_image, min_size, max_size"
    )


def _set_anchor_sizes(model: nn.Module, anchor_sizes: Sequence[Any]) -> None:
    from torchvision.models.detection.anchor_utils import AnchorGenerator
    from torchvision.models.detection.rpn import RPNHead

    old = model.rpn.anchor_generator
    n_levels = len(old.sizes)
    sizes = [tuple(int(s) for s in a) if isinstance(a, Sequence) else None for a in anchor_sizes]
    if all(s is None for s in sizes):  # one flat list of sizes, used on every level
        sizes = [tuple(int(s) for s in anchor_sizes)] * n_levels
    KORNIA_CHECK(
        len(sizes) == n_levels and all(s is not None and len(s) > 0 and min(s) > 0 for s in sizes),
        f"anchor_sizes: expected positive sizes, one list for all {n_levels} levels or one per level, got {list(anchor_sizes)}",
    )
    ratios = old.aspect_ratios[:1] * n_levels
    gen = AnchorGenerator(tuple(sizes), tuple(ratios))  # type: ignore[arg-type]
    model.rpn.anchor_generator = gen
    n_anchors = gen.num_anchors_per_location()
    KORNIA_CHECK(len(set(n_anchors)) == 1, f"anchor_sizes: every level needs the same number of sizes, got {sizes}")
    if n_anchors[0] != model.rpn.head.cls_logits.out_channels:
        model.rpn.head = RPNHead(model.backbone.out_channels, n_anchors[0])


def _freeze_backbone(model: nn.Module, backbone: str, trainable_layers: int) -> None:
    """Freeze all but the last ``trainable_layers`` backbone stages and their batch norms (torchvision's rule)."""
    from torchvision.ops.misc import FrozenBatchNorm2d

    KORNIA_CHECK(backbone != "centernet", "trainable_backbone_layers: not supported for the CenterNet archs (train all layers)")
    body = model.backbone.body
    if backbone == "resnet":
        KORNIA_CHECK(0 <= trainable_layers <= 5, f"trainable_backbone_layers: expected 0..5 for a ResNet, got {trainable_layers}")
        train = ["layer4", "layer3", "layer2", "layer1", "conv1"][:trainable_layers] + (["bn1"] if trainable_layers == 5 else [])
        for name, p in body.named_parameters():
            if not any(name.startswith(layer) for layer in train):
                p.requires_grad_(False)
    else:
        blocks = list(body.children())
        stages = [0] + [i for i, b in enumerate(blocks) if getattr(b, "_is_cn", False)] + [len(blocks) - 1]
        KORNIA_CHECK(
            0 <= trainable_layers <= len(stages),
            f"trainable_backbone_layers: expected 0..{len(stages)} for a MobileNet, got {trainable_layers}",
        )
        freeze_before = len(blocks) if trainable_layers == 0 else stages[len(stages) - trainable_layers]
        for b in blocks[:freeze_before]:
            for p in b.parameters():
                p.requires_grad_(False)

    # Fine-tuning with small batches: keep the loaded statistics, as torchvision does for pretrained backbones.
    def convert(module: nn.Module) -> None:
        for name, child in module.named_children():
            if isinstance(child, nn.BatchNorm2d):
                frozen = FrozenBatchNorm2d(child.num_features, eps=child.eps)
                with torch.no_grad():
                    frozen.weight.copy_(child.weight)
                    frozen.bias.copy_(child.bias)
                    frozen.running_mean.copy_(child.running_mean)  # type: ignore[arg-type]
                    frozen.running_var.copy_(child.running_var)  # type: ignore[arg-type]
                setattr(module, name, frozen)
            else:
                convert(child)

    convert(body)


def _read_state_dict(path: Path) -> dict[str, torch.Tensor]:
    if not path.is_file():
        raise FileNotFoundError(f"build_detector: weights file {path} not found")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unreadable file gets the same clear message
        raise ValueError(f"build_detector: cannot read weights file {path}: {e}") from e
    if isinstance(obj, dict) and isinstance(obj.get("state_dict"), dict):
        # A Lightning checkpoint of DetectorModule: the detector is its ``net``.
        sd = obj["state_dict"]
        obj = {k[len("net.") :]: v for k, v in sd.items() if k.startswith("net.")} or sd
    elif isinstance(obj, dict) and isinstance(obj.get("model"), dict):  # torchvision reference scripts
        obj = obj["model"]
    if not isinstance(obj, dict) or not all(torch.is_tensor(v) for v in obj.values()):
        raise ValueError(f"build_detector: {path} holds no state dict (expected a dict of tensors, a Lightning checkpoint or {{'model': ...}})")
    return obj


def _load_weights(model: nn.Module, path: Path, family: str) -> None:
    sd = _read_state_dict(path)
    own = model.state_dict()
    heads = _CLASS_HEADS[family]
    skipped = [k for k, v in sd.items() if k in own and own[k].shape != v.shape and k.startswith(heads)]
    bad = [f"{k} {tuple(v.shape)} (model: {tuple(own[k].shape)})" for k, v in sd.items() if k in own and own[k].shape != v.shape and k not in skipped]
    if bad:
        raise ValueError(f"build_detector: weights {path} do not fit the architecture: {', '.join(bad[:5])}")
    sd = {k: v for k, v in sd.items() if k not in skipped}
    missing, unexpected = model.load_state_dict(sd, strict=False)
    # FrozenBatchNorm2d checkpoints (torchvision's pretrained models) carry no num_batches_tracked.
    missing = [k for k in missing if not k.endswith("num_batches_tracked") and not k.startswith(heads)]
    if missing or unexpected:
        raise ValueError(
            f"build_detector: weights {path} do not match the architecture: "
            f"missing {missing[:5]}{'...' if len(missing) > 5 else ''}, unexpected {unexpected[:5]}{'...' if len(unexpected) > 5 else ''}"
        )
    if skipped:
        log.info("build_detector: %s has another class count; left the class head at random: %s", path, skipped)


def build_detector(
    arch: str = DEFAULT_ARCH,
    num_classes: int = 6,
    weights: str | Path | None = None,
    min_size: int | None = None,
    max_size: int | None = None,
    trainable_backbone_layers: int | None = None,
    anchor_sizes: Sequence[Any] | None = None,
    score_thresh: float = 0.05,
    nms_thresh: float = 0.5,
    detections_per_img: int = 100,
    roi_samples_per_image: int = 128,
    **kwargs: Any,
) -> nn.Module:
    """A torchvision detection model, randomly initialised or loaded from a local file; never downloads.

    Why ``fcos_resnet18_fpn`` is the default: the detector is trained from scratch, often on a CPU, so what counts
    is the accuracy reached for the CPU time spent, then the inference speed. Trained for the same 400 CPU
    seconds (one thread; batch 4, AdamW 1e-3, flips) on the same 240 synthetic 320x240 images of the five
    built-in parts, and evaluated on 40 others, mAP@0.5 / recall@100 were: FCOS-ResNet18 0.100 / 0.145 (576 images
    seen), mobile Faster R-CNN with the stride-16 level 0.048 / 0.100 (1032 images), torchvision's mobile
    Faster R-CNN 0.011 / 0.011 (1064 images); one run each, so trust the factors of 2 and 9, not the digits.
    Most parts there are small (64% of the boxes under 32x32 px), where
    stride-8 features and dense one-stage training pay off. The price is speed: at 640x480, one CPU thread,
    FCOS-ResNet18 takes about 0.8 s per image against 0.13 s for the mobile Faster R-CNN (train step 2.5 s
    against 0.6 s per image); the ResNet50 nets take 1.2-1.5 s (``python benchmarks/detector.py``). For a CPU-hour of
    training, ``centernet_s4`` at half resolution (``min_size=240, max_size=320``; ``experiment=cpu_quick``) learns
    far faster than any of these (docs/accuracy.md, session 7: mAP@0.5 0.44 after 15 CPU-minutes against 0.06 for
    the mobile Faster R-CNN) and infers in about 70 ms per 640x480 image on one thread.

    Args:
        arch: one of :data:`DETECTOR_ARCHS`.
        num_classes: number of classes including torchvision's background 0: ``max(obj_id) + 1``
            (labels are obj_ids; 6 for the built-in parts 1..5).
        weights: ``None`` (random init, from scratch) or a local file: a state dict of this architecture,
            a torchvision reference-script checkpoint (``{'model': ...}``) or a ``DetectorModule`` Lightning
            checkpoint. A class head of another size (e.g. COCO's 91) is left at random.
        min_size, max_size: torchvision's resize (the short side to ``min_size`` unless the long side would
            exceed ``max_size``; torchvision also enlarges smaller images); ``None`` = the arch's default (320/640
            for the ``_320`` nets, else 480/640: 640x480 images unscaled).
        trainable_backbone_layers: with ``weights``: train only the last this-many backbone stages (0..5 for a
            ResNet, 0..6 for MobileNetV3) and freeze the batch norms of the backbone; ``None`` trains all.
            Without weights it must be ``None`` (freezing random layers helps nothing).
        anchor_sizes: Faster R-CNN only: anchor sides in (resized) pixels, one list used on every feature
            level or one list per level; default the arch's own (torchvision's ``(32, 64, 128, 256, 512)`` on every
            level; ``(16, 32, 64)``, ``(64, 128, 256)``, ``(128, 256, 512)`` for the ``_s16`` net).
        score_thresh, nms_thresh, detections_per_img: post-processing of the detections (per-class NMS);
            mapped onto each family's own keyword names.
        roi_samples_per_image: Faster R-CNN only (one-stage archs ignore it): proposals sampled per image for
            the box head's loss (torchvision's ``box_batch_size_per_image``, 512 there). The box head and its
            RoIAlign backward dominate a CPU training step; 128 halves the step's time, and with a handful
            of parts per image a quarter of 128 still holds every positive.
        **kwargs: further keyword arguments of the torchvision model class (e.g. ``rpn_post_nms_top_n_test``).

    Returns:
        The torchvision model (``FasterRCNN``, ``FCOS`` or ``RetinaNet``); its ``build_config`` attribute holds
        the arguments that rebuild it (without ``weights``).

    Convention:
        The model speaks torchvision's box convention; see :func:`boxes_to_torchvision`.

    Example:
        >>> net = build_detector(num_classes=3, min_size=64, max_size=96).eval()
        >>> out = net([torch.rand(3, 48, 64)])
        >>> sorted(out[0]), net.build_config["arch"]
        (['boxes', 'labels', 'scores'], 'fcos_resnet18_fpn')
    """
    KORNIA_CHECK(arch in _ARCHS, f"build_detector: arch must be one of {', '.join(DETECTOR_ARCHS)}, got {arch!r}")
    KORNIA_CHECK(int(num_classes) >= 2, f"build_detector: num_classes must be >= 2 (background + obj_ids), got {num_classes}")
    KORNIA_CHECK(
        trainable_backbone_layers is None or weights is not None,
        "build_detector: trainable_backbone_layers needs weights (a local file); from scratch every layer trains",
    )
    KORNIA_CHECK(
        anchor_sizes is None or _ARCHS[arch].family == "fasterrcnn", f"build_detector: anchor_sizes applies to Faster R-CNN only, not {arch}"
    )
    KORNIA_CHECK(0.0 <= score_thresh < 1.0 and 0.0 < nms_thresh <= 1.0 and detections_per_img >= 1, "build_detector: bad post-processing settings")
    spec = _ARCHS[arch]
    min_size = int(min_size or spec.min_size)
    max_size = int(max_size or spec.max_size)
    KORNIA_CHECK(0 < min_size <= max_size, f"build_detector: expected 0 < min_size <= max_size, got {min_size}, {max_size}")
    KORNIA_CHECK(int(roi_samples_per_image) >= 1, f"build_detector: roi_samples_per_image must be >= 1, got {roi_samples_per_image}")
    post = (_frcnn_kwargs if spec.family == "fasterrcnn" else _one_stage_kwargs)(
        float(score_thresh), float(nms_thresh), int(detections_per_img), int(roi_samples_per_image)
    )
    _check_kwargs(spec.family, kwargs, set(post))
    model = spec.build(int(num_classes), min_size=min_size, max_size=max_size, **post, **kwargs)
    if anchor_sizes is not None:
        _set_anchor_sizes(model, anchor_sizes)
    if weights is not None:
        _load_weights(model, Path(weights), spec.family)
        if trainable_backbone_layers is not None:
            _freeze_backbone(model, spec.backbone, int(trainable_backbone_layers))
    model.build_config = {  # type: ignore[assignment]
        "arch": arch,
        "num_classes": int(num_classes),
        "min_size": min_size,
        "max_size": max_size,
        "anchor_sizes": None if anchor_sizes is None else _plain(anchor_sizes),
        "score_thresh": float(score_thresh),
        "nms_thresh": float(nms_thresh),
        "detections_per_img": int(detections_per_img),
        "roi_samples_per_image": int(roi_samples_per_image),
        **{k: _plain(v) for k, v in kwargs.items()},
    }
    return model


def _plain(v: Any) -> Any:
    """Hydra's ListConfig and tuples -> lists, so configs pickle under ``torch.load(weights_only=True)``."""
    if isinstance(v, (str, bytes)):
        return v
    if isinstance(v, Sequence) or type(v).__name__ == "ListConfig":
        return [_plain(x) for x in v]
    return v


__all__ = ["DEFAULT_ARCH", "DETECTOR_ARCHS", "Detections", "boxes_from_torchvision", "boxes_to_torchvision", "build_detector", "detect_images",
           "image_list"]
