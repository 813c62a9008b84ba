"""``BoxRefiner``: a detector's box moved onto the part's outline, from a full-resolution crop about the box.

Why: the CenterNet sees the image halved on a stride-4 map, so each side of its box is off by 3-4 % of the box's
longer side (docs/accuracy.md, detector section, session 37). The training-free cascade reads the depth from the
box and the edges, and for a rod a few pixels of box move the pose past a tenth of its diameter: the shaft posed
from its GT box as exact is right 77 % of the time, from the detector's box 43-50 %. A second look at the box's
own pixels, as Faster R-CNN's and Cascade R-CNN's box heads take one, reads each side again at the image's own
resolution.

How: a ResNet18 trunk (no pretrained weights) on a square crop about the box with room around it (``pad``), a
small feature pyramid back to stride 4, and one score map per side. Each side's position is the expectation of a
softmax over the map's columns (left, right) or rows (top, bottom) of its score map averaged along the other axis
(:func:`edge_soft_argmax`): sub-pixel, differentiable, and bounded by the crop.

Convention:
    Boxes are kspecpose's ``(x1, y1, x2, y2)`` (pixel centres at integers), in the pixels of the image given; a box
    that hugs pixels ``u0..u1`` is ``[u0 - 0.5, u1 + 0.5]``. The net's output is each side's position in the crop
    as a fraction of the crop's side, 0 at its left / top edge, 1 at its right / bottom edge.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from kornia.core.check import KORNIA_CHECK, KORNIA_CHECK_SHAPE
from torch import nn
from torchvision.ops import box_iou

from kspecpose.models.detector import detect_images, image_list
from kspecpose.models.part_classifier import _MEAN, _STD, box_crops, square_boxes


def edge_soft_argmax(scores: torch.Tensor) -> torch.Tensor:
    """Each side's position from its score map: the expectation of a softmax along the side's axis.

    Args:
        scores: (N, 4, h, w) logits of the left, top, right and bottom side's position. The left and right maps are
            averaged over rows and read along the columns, the top and bottom maps averaged over columns and read
            along the rows.

    Returns:
        (N, 4) ``(x1, y1, x2, y2)`` as fractions of the map's width / height (cell ``j`` of ``w`` at ``(j + 0.5) / w``).

    Example:
        >>> s = torch.full((1, 4, 4, 4), -1e4)
        >>> s[0, 0, :, 1] = 0; s[0, 2, :, 3] = 0; s[0, 1, 0] = 0; s[0, 3, 2] = 0
        >>> edge_soft_argmax(s)
        tensor([[0.3750, 0.1250, 0.8750, 0.6250]])
    """
    KORNIA_CHECK_SHAPE(scores, ["N", "4", "H", "W"])
    h, w = scores.shape[-2:]
    cols = (torch.arange(w, device=scores.device, dtype=scores.dtype) + 0.5) / w
    rows = (torch.arange(h, device=scores.device, dtype=scores.dtype) + 0.5) / h
    x = (scores[:, 0::2].mean(dim=2).softmax(dim=-1) * cols).sum(-1)  # (N, 2): left, right
    y = (scores[:, 1::2].mean(dim=3).softmax(dim=-1) * rows).sum(-1)  # (N, 2): top, bottom
    return torch.stack([x[:, 0], y[:, 0], x[:, 1], y[:, 1]], dim=1)


def crop_to_image_boxes(rel: torch.Tensor, squares: torch.Tensor) -> torch.Tensor:
    """Boxes given as fractions of square crops -> image pixels.

    Args:
        rel: (N, 4) ``(x1, y1, x2, y2)`` in ``[0, 1]`` of each crop.
        squares: (N, 4) the crops' squares in the image (:func:`~kspecpose.models.part_classifier.square_boxes`).

    Returns:
        (N, 4) boxes in the image.

    Example:
        >>> crop_to_image_boxes(torch.tensor([[0.25, 0.25, 0.75, 0.5]]), torch.tensor([[10., 20., 50., 60.]]))
        tensor([[20., 30., 40., 40.]])
    """
    KORNIA_CHECK_SHAPE(rel, ["N", "4"])
    KORNIA_CHECK_SHAPE(squares, ["N", "4"])
    side = (squares[:, 2:] - squares[:, :2]).repeat(1, 2)
    return squares[:, :2].repeat(1, 2) + rel * side


def image_to_crop_boxes(boxes: torch.Tensor, squares: torch.Tensor) -> torch.Tensor:
    """The inverse of :func:`crop_to_image_boxes`: image boxes as fractions of the crops' squares.

    Example:
        >>> image_to_crop_boxes(torch.tensor([[20., 30., 40., 40.]]), torch.tensor([[10., 20., 50., 60.]]))
        tensor([[0.2500, 0.2500, 0.7500, 0.5000]])
    """
    KORNIA_CHECK_SHAPE(boxes, ["N", "4"])
    KORNIA_CHECK_SHAPE(squares, ["N", "4"])
    side = (squares[:, 2:] - squares[:, :2]).repeat(1, 2).clamp_min(1e-6)
    return (boxes - squares[:, :2].repeat(1, 2)) / side


class BoxRefiner(nn.Module):
    """A box read again from a crop about it: a ResNet trunk, a feature pyramid to stride 4, four side maps.

    Args:
        crop_size: crop side ``S`` (a multiple of 16, the trunk's stride, and at least 32).
        pad: crop side over the box's longer side; room for a box that is too small by ``(pad - 1) / 2`` of its
            longer side on each side.
        arch: ``resnet18`` or ``resnet34`` (torchvision, no pretrained weights).
        width: channels of the pyramid.

    Example:
        >>> net = BoxRefiner(crop_size=64).eval()
        >>> net(torch.rand(2, 3, 64, 64)).shape
        torch.Size([2, 4])
        >>> b = net.refine(torch.rand(3, 48, 64), torch.tensor([[4., 4., 20., 30.]]))
        >>> b.shape, bool(torch.isfinite(b).all())
        (torch.Size([1, 4]), True)
    """

    def __init__(self, crop_size: int = 96, pad: float = 1.5, arch: str = "resnet18", width: int = 64) -> None:
        super().__init__()
        import torchvision

        KORNIA_CHECK(int(crop_size) >= 32 and int(crop_size) % 16 == 0, f"BoxRefiner: crop_size must be a multiple of 16 and >= 32, got {crop_size}")
        KORNIA_CHECK(float(pad) > 1.0, f"BoxRefiner: pad must be > 1 (room about the box), got {pad}")
        KORNIA_CHECK(arch in ("resnet18", "resnet34"), f"BoxRefiner: arch must be resnet18 or resnet34, got {arch!r}")
        KORNIA_CHECK(int(width) >= 8, f"BoxRefiner: width must be >= 8, got {width}")
        self.crop_size, self.pad, self.arch, self.width = int(crop_size), float(pad), str(arch), int(width)
        trunk = getattr(torchvision.models, arch)(weights=None)
        self.stem = nn.Sequential(trunk.conv1, trunk.bn1, trunk.relu, trunk.maxpool)
        self.layer1, self.layer2, self.layer3 = trunk.layer1, trunk.layer2, trunk.layer3
        self.lateral = nn.ModuleList([nn.Conv2d(c, width, 1) for c in (64, 128, 256)])
        self.head = nn.Sequential(nn.Conv2d(width, width, 3, padding=1), nn.BatchNorm2d(width), nn.ReLU(inplace=True), nn.Conv2d(width, 4, 1))

    def forward(self, crops: torch.Tensor) -> torch.Tensor:
        """(N, 3, S, S) crops in ``[0, 1]`` -> (N, 4) sides as fractions of the crop (see the module docstring)."""
        KORNIA_CHECK_SHAPE(crops, ["N", "3", "H", "W"])
        c1 = self.layer1(self.stem((crops - _MEAN) / _STD))
        c2 = self.layer2(c1)
        c3 = self.layer3(c2)
        p = self.lateral[2](c3)
        p = self.lateral[1](c2) + F.interpolate(p, size=c2.shape[-2:], mode="bilinear", align_corners=False)
        p = self.lateral[0](c1) + F.interpolate(p, size=c1.shape[-2:], mode="bilinear", align_corners=False)
        return edge_soft_argmax(self.head(p))

    def squares(self, boxes: torch.Tensor) -> torch.Tensor:
        """The crop squares of the boxes (N, 4) in the image."""
        return square_boxes(boxes, self.pad)

    def crops(self, image: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
        """The net's input for the boxes of one image: (N, 3, S, S) (see :func:`~kspecpose.models.part_classifier.box_crops`)."""
        return box_crops(image, boxes, self.crop_size, self.pad)

    def read_sides(self, crops: torch.Tensor, mirrored: bool = False) -> torch.Tensor:
        """(N, 3, S, S) crops -> (N, 4) sides as fractions of the crop; ``mirrored``: the mean of the crop's read
        and its left-right and up-down mirrors' reads, mapped back (a test-time average over the crop's symmetries)."""
        if not mirrored:
            return self(crops)
        n = crops.shape[0]
        r = self(torch.cat([crops, crops.flip(-1), crops.flip(-2)]))
        lr, ud = r[n : 2 * n], r[2 * n :]
        lr = torch.stack([1 - lr[:, 2], lr[:, 1], 1 - lr[:, 0], lr[:, 3]], dim=1)
        ud = torch.stack([ud[:, 0], 1 - ud[:, 3], ud[:, 2], 1 - ud[:, 1]], dim=1)
        return (r[:n] + lr + ud) / 3.0

    @torch.no_grad()
    def refine(self, image: torch.Tensor, boxes: torch.Tensor, mirrored: bool = False, min_iou: float = 0.5) -> torch.Tensor:
        """The boxes (N, 4) of one (3, H, W) image, each side read again from its crop (``mirrored``: see
        :meth:`read_sides`): (N, 4) in the image, on the boxes' device and dtype.

        A read whose sides cross (a crop with no part in it) or whose box overlaps the given one by IoU below
        ``min_iou`` (a read that jumped to a neighbouring part; training moves no box that far) keeps the given
        box. Reads are clipped to the image.
        """
        KORNIA_CHECK_SHAPE(image, ["3", "H", "W"])
        KORNIA_CHECK_SHAPE(boxes, ["N", "4"])
        if boxes.shape[0] == 0:
            return boxes.clone()
        p = next(self.parameters())
        im, b = image.to(p), boxes.to(p)
        out = crop_to_image_boxes(self.read_sides(self.crops(im, b), mirrored), self.squares(b))
        h, w = image.shape[-2:]
        lo, hi = out.new_tensor([-0.5, -0.5, -0.5, -0.5]), out.new_tensor([w - 0.5, h - 0.5, w - 0.5, h - 0.5])
        out = torch.maximum(torch.minimum(out, hi), lo)
        bad = (out[:, 2:] - out[:, :2] < 1.0).any(dim=1)
        bad = bad | (box_iou(out, b).diagonal() < float(min_iou))
        return torch.where(bad[:, None], b, out).to(boxes)


class RefinedBoxDetector(nn.Module):
    """A detector whose boxes are read again by a :class:`BoxRefiner` (labels, scores and probabilities kept).

    Args:
        detector: anything with ``detect(images[, score_threshold]) -> list[Detections]``.
        refiner: the trained box refiner.
        min_score: boxes scored below it are returned as the detector gave them (the pipeline asks for every box
            and drops those below its own threshold afterwards: reading those again would be wasted).
        mirrored: read each crop with its mirrors too (:meth:`BoxRefiner.read_sides`).

    It keeps the detector's ``class_agnostic`` flag, so :class:`~kspecpose.pipeline.PoseEstimator` identifies the
    boxes as it would the detector's own.
    """

    def __init__(self, detector: nn.Module, refiner: BoxRefiner, min_score: float = 0.0, mirrored: bool = False) -> None:
        super().__init__()
        KORNIA_CHECK(0.0 <= float(min_score) <= 1.0, f"RefinedBoxDetector: min_score must be in [0, 1], got {min_score}")
        self.detector = detector
        self.refiner = refiner
        self.min_score = float(min_score)
        self.mirrored = bool(mirrored)
        self.class_agnostic = bool(getattr(detector, "class_agnostic", False))

    @torch.no_grad()
    def detect(self, images: Sequence[torch.Tensor] | torch.Tensor, score_threshold: float | None = None) -> list:
        """The detector's detections of B images with each box read again (see the class docstring)."""
        images_list = image_list(images)
        dets = detect_images(self.detector, images_list, score_threshold)
        self.refiner.eval()
        out = []
        for im, det in zip(images_list, dets):
            sel = det.scores >= self.min_score
            if bool(sel.any()):
                boxes = det.boxes.clone()
                boxes[sel] = self.refiner.refine(im, det.boxes[sel].float(), mirrored=self.mirrored).to(boxes)
                det = type(det)(boxes, det.scores, det.labels, det.label_scores)
            out.append(det)
        return out


__all__ = ["BoxRefiner", "RefinedBoxDetector", "crop_to_image_boxes", "edge_soft_argmax", "image_to_crop_boxes"]
