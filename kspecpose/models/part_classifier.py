"""``PartClassifier``: which part a detected box holds, from a full-resolution crop of the box.

Why a second stage beside the detector's identity head: the detector sees the image halved, on a stride-4 map, so
a 12 mm nut is 8-20 px tall there and the pulley_with_screw's screw head is 2-3 px; after a CPU-hour its identity
head is right for about 60 % of the boxes (docs/accuracy.md). A small classifier on a crop of the box at the image's
own resolution, resized to ``crop_size``, sees the nut at 4-8x more pixels and learns the five-way question in
minutes. It also has a "no part" class (label 0), trained on boxes of background, distractors and occluders, so that
the pipeline can drop a detector's false boxes.

Convention:
    Boxes are kspecpose's ``(x1, y1, x2, y2)`` (pixel centres at integers), in the pixels of the image given. The crop
    is the box's square (its longer side times ``pad``) about the box centre, so the part keeps its aspect ratio.
    Class ``0`` is "no part"; class ``j >= 1`` is ``obj_ids[j - 1]``.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from kornia.core.check import KORNIA_CHECK, KORNIA_CHECK_SHAPE
from torch import nn
from torchvision.ops import roi_align

from kspecpose.models.detector import detect_images, image_list

# Crops are normalised to roughly zero mean, unit spread, as the detector's input (padding is then neutral).
_MEAN, _STD = 0.45, 0.25


def square_boxes(boxes: torch.Tensor, pad: float = 1.2) -> torch.Tensor:
    """The square about each box's centre whose side is the box's longer side times ``pad``.

    Args:
        boxes: (N, 4) ``(x1, y1, x2, y2)``.
        pad: side of the square over the box's longer side.

    Returns:
        (N, 4) squares ``(x1, y1, x2, y2)``.

    Example:
        >>> square_boxes(torch.tensor([[10., 20., 30., 60.]]), pad=1.0)
        tensor([[ 0., 20., 40., 60.]])
    """
    KORNIA_CHECK_SHAPE(boxes, ["N", "4"])
    KORNIA_CHECK(pad > 0, f"square_boxes: pad must be > 0, got {pad}")
    c = 0.5 * (boxes[:, :2] + boxes[:, 2:])
    half = 0.5 * pad * (boxes[:, 2:] - boxes[:, :2]).amax(dim=1, keepdim=True).clamp_min(1.0)
    return torch.cat([c - half, c + half], dim=1)


def box_crops(image: torch.Tensor, boxes: torch.Tensor, size: int, pad: float = 1.2) -> torch.Tensor:
    """Square crops of the boxes of one image, resized to ``size`` (bilinear, 2x2 samples per crop pixel; outside the
    image is black).

    Args:
        image: (3, H, W) float RGB in ``[0, 1]``.
        boxes: (N, 4) ``(x1, y1, x2, y2)`` in the image's pixels (pixel centres at integers).
        size: crop side ``S``.
        pad: the crop's side over the box's longer side.

    Returns:
        (N, 3, S, S) crops.

    Example:
        >>> img = torch.zeros(3, 40, 60); img[:, 10:20, 30:40] = 1.0
        >>> c = box_crops(img, torch.tensor([[29.5, 9.5, 39.5, 19.5]]), size=8, pad=1.0)
        >>> c.shape, bool(c[..., 1:-1, 1:-1].min() > 0.99), bool(c.min() > 0.8)
        (torch.Size([1, 3, 8, 8]), True, True)
    """
    KORNIA_CHECK_SHAPE(image, ["3", "H", "W"])
    KORNIA_CHECK_SHAPE(boxes, ["N", "4"])
    KORNIA_CHECK(size >= 8, f"box_crops: size must be >= 8, got {size}")
    if boxes.shape[0] == 0:
        return image.new_zeros(0, 3, size, size)
    sq = square_boxes(boxes.to(image), pad)
    # torchvision's roi_align rather than kornia's crop_and_resize: one image and many boxes (a detector's 100) without
    # a per-box copy of the image, and its 2x2 samples per output pixel average a large box down instead of aliasing.
    # Its aligned=True boxes are pixel-edge coordinates (pixel u covers [u, u + 1]): ours + 0.5.
    return roi_align(image[None], [sq + 0.5], output_size=(size, size), spatial_scale=1.0, sampling_ratio=2, aligned=True)


class PartClassifier(nn.Module):
    """A torchvision ResNet18 (no pretrained weights) over box crops: "no part" or one of ``obj_ids``.

    Args:
        obj_ids: the known parts' obj_ids (class ``j`` is ``obj_ids[j - 1]``; class 0 is "no part").
        crop_size: crop side ``S`` the net is trained at.
        pad: crop side over the box's longer side.
        arch: a torchvision classification model builder name (``resnet18``, ``resnet34``, ...).

    Example:
        >>> net = PartClassifier([1, 2, 5], crop_size=32).eval()
        >>> net(torch.rand(2, 3, 32, 32)).shape
        torch.Size([2, 4])
        >>> p = net.classify(torch.rand(3, 48, 64), torch.tensor([[4., 4., 20., 30.]]))
        >>> p.shape, bool(torch.allclose(p.sum(1), torch.ones(1)))
        (torch.Size([1, 4]), True)
    """

    def __init__(self, obj_ids: Sequence[int], crop_size: int = 64, pad: float = 1.2, arch: str = "resnet18") -> None:
        super().__init__()
        import torchvision

        ids = [int(i) for i in obj_ids]
        KORNIA_CHECK(len(ids) >= 1 and len(set(ids)) == len(ids) and min(ids) >= 1, f"PartClassifier: obj_ids must be distinct and >= 1, got {ids}")
        KORNIA_CHECK(int(crop_size) >= 16, f"PartClassifier: crop_size must be >= 16, got {crop_size}")
        KORNIA_CHECK(float(pad) >= 1.0, f"PartClassifier: pad must be >= 1 (the whole box in the crop), got {pad}")
        self.obj_ids = ids
        self.crop_size = int(crop_size)
        self.pad = float(pad)
        self.arch = str(arch)
        builder = getattr(torchvision.models, self.arch, None)
        KORNIA_CHECK(callable(builder), f"PartClassifier: torchvision.models has no classifier {self.arch!r}")
        self.net = builder(weights=None, num_classes=len(ids) + 1)

    @property
    def num_classes(self) -> int:
        """Classes with "no part": ``len(obj_ids) + 1``."""
        return len(self.obj_ids) + 1

    def forward(self, crops: torch.Tensor) -> torch.Tensor:
        """(N, 3, S, S) crops in ``[0, 1]`` -> (N, len(obj_ids) + 1) logits."""
        KORNIA_CHECK_SHAPE(crops, ["N", "3", "H", "W"])
        return self.net((crops - _MEAN) / _STD)

    def crops(self, image: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
        """The net's input for the boxes of one image: (N, 3, S, S) (see :func:`box_crops`)."""
        return box_crops(image, boxes, self.crop_size, self.pad)

    @torch.no_grad()
    def classify(self, image: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
        """Class probabilities of the boxes of one image: (N, len(obj_ids) + 1), column 0 "no part", on the boxes'
        device (the crops are cut on the net's device and dtype, whatever the image's)."""
        if boxes.shape[0] == 0:
            return boxes.new_zeros(0, self.num_classes, dtype=torch.float32)
        p = next(self.parameters())
        return self(self.crops(image.to(p), boxes.to(p))).softmax(dim=1).float().to(boxes.device)

    def label_scores(self, probs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Classifier probabilities -> (label_scores, p_no_part).

        Args:
            probs: (N, len(obj_ids) + 1) from :meth:`classify`.

        Returns:
            label_scores: (N, max(obj_ids)) probabilities over the parts alone (renormalised without "no part"),
            column ``k`` for obj_id ``k + 1``, the form of :attr:`~kspecpose.models.detector.Detections.label_scores`;
            p_no_part: (N,) the probability that the box holds no part.
        """
        KORNIA_CHECK_SHAPE(probs, ["N", str(self.num_classes)])
        parts = probs[:, 1:]
        parts = parts / parts.sum(dim=1, keepdim=True).clamp_min(1e-12)
        out = probs.new_zeros(probs.shape[0], max(self.obj_ids))
        out[:, torch.tensor([i - 1 for i in self.obj_ids], device=probs.device)] = parts
        return out, probs[:, 0]


class IdentifiedDetector(nn.Module):
    """A detector whose boxes are labelled by a :class:`PartClassifier` (and dropped where it sees no part).

    Args:
        detector: anything with ``detect(images, score_threshold=None) -> list[Detections]`` (a ``DetectorModule``).
        classifier: the box classifier, trained on the same objects.
        combine: ``'classifier'`` (its probabilities alone) or ``'product'`` (times the detector's own
            ``label_scores`` where it has them, renormalised: two independent reads of the identity).
        no_part_threshold: boxes whose "no part" probability is above it are dropped (1.0 keeps every box).

    ``detect`` returns :class:`~kspecpose.models.detector.Detections` with the classifier's labels and
    ``label_scores`` (column ``k`` for obj_id ``k + 1``), so :class:`~kspecpose.pipeline.PoseEstimator` trusts the
    sure labels and verifies the unsure ones as it does for the detector's own.
    """

    class_agnostic = False

    def __init__(self, detector: nn.Module, classifier: PartClassifier, combine: str = "classifier", no_part_threshold: float = 1.0) -> None:
        super().__init__()
        KORNIA_CHECK(combine in ("classifier", "product"), f"IdentifiedDetector: combine must be 'classifier' or 'product', got {combine!r}")
        KORNIA_CHECK(0.0 <= no_part_threshold <= 1.0, f"IdentifiedDetector: no_part_threshold must be in [0, 1], got {no_part_threshold}")
        self.detector = detector
        self.classifier = classifier
        self.combine = combine
        self.no_part_threshold = float(no_part_threshold)

    @torch.no_grad()
    def detect(self, images: Sequence[torch.Tensor] | torch.Tensor, score_threshold: float | None = None) -> list:
        """The detector's boxes of B images, labelled by the classifier (see the class docstring)."""
        images_list = image_list(images)
        dets = detect_images(self.detector, images_list, score_threshold)
        self.classifier.eval()
        out = []
        for im, det in zip(images_list, dets):
            probs = self.classifier.classify(im.to(det.boxes.device), det.boxes.float())
            scores, no_part = self.classifier.label_scores(probs)
            if self.combine == "product" and det.label_scores is not None and len(det):
                own = det.label_scores.to(scores)
                c = min(own.shape[1], scores.shape[1])
                prod = scores.new_zeros(scores.shape)
                prod[:, :c] = scores[:, :c] * own[:, :c]
                ok = prod.sum(1, keepdim=True) > 1e-12  # disagreeing certainties: keep the classifier's
                scores = torch.where(ok, prod / prod.sum(1, keepdim=True).clamp_min(1e-12), scores)
            labels = scores.argmax(1) + 1 if len(det) else det.labels
            det = type(det)(det.boxes, det.scores, labels.long(), scores)
            out.append(det.select(no_part <= self.no_part_threshold) if len(det) else det)
        return out


__all__ = ["IdentifiedDetector", "PartClassifier", "box_crops", "square_boxes"]
