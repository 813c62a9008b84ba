"""A small anchor-free CenterNet detector that trains from scratch in a CPU-hour.

Why a detector of our own beside torchvision's: the parts are 15-120 px tall in a 640x480 image, and a CPU-hour of
training buys a few thousand steps. torchvision's detectors either see the parts at stride 16-32 on a backbone sized
for ImageNet (the mobile Faster R-CNN, 0.5 s per training image on one thread) or cost 2.5 s per image (FCOS on
ResNet18). :class:`CenterNet` predicts, on a stride-4 map, one heat map per class (peaks at box centres, Gaussian
targets and the penalty-reduced focal loss of Zhou et al., "Objects as Points", 2019), the box's log-size and the
centre's sub-cell offset; decoding is a 3x3 max-pool peak search, no anchors and no RoI heads. The backbone is a
ResNet-style pyramid of torchvision ``BasicBlock`` s (16-192 channels) with a top-down path back to stride 4.

With ``identity_head=True`` the heat map is one "part" channel for every class (what is easy to learn from scratch:
where a part is) and a separate head classifies, at each peak, which part it is (cross-entropy at the box centres).
A box then has the recall of the class-agnostic detector and a label of its own, and the label's probabilities
(``label_scores``) say how sure it is, so the pipeline verifies only the look-alikes it cannot tell apart.

It speaks torchvision's detection API, so :class:`~kspecpose.lit.DetectorModule`, the benchmarks and
:class:`~kspecpose.pipeline.PoseEstimator` use it unchanged: ``net(images, targets)`` in training mode returns a dict
of losses, ``net(images)`` in eval mode a list of ``{'boxes', 'scores', 'labels'}`` dicts.

Convention:
    Boxes in and out are torchvision's (pixel ``u`` covers ``[u, u + 1]``; see
    :func:`~kspecpose.models.detector.boxes_to_torchvision`), in the pixels of the image as given. Labels are
    ``1 .. num_classes - 1`` (0 is the background, as in torchvision); heat map ``k`` holds label ``k + 1``
    (with ``identity_head``: the one heat map holds every label, and identity logit ``k`` is label ``k + 1``).
    A box centre ``c`` (pixels, after the resize) lies in output cell ``floor(c / stride)``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torch
import torch.nn.functional as F
from kornia.core.check import KORNIA_CHECK
from torch import nn
from torchvision.models.resnet import BasicBlock

# Images are normalised to roughly zero mean, unit spread before the first convolution (padding is then neutral).
_MEAN, _STD = 0.45, 0.25


def _conv_bn_relu(c_in: int, c_out: int, stride: int = 1, k: int = 3) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, k, stride, k // 2, bias=False), nn.BatchNorm2d(c_out), nn.ReLU(inplace=True))


def _stage(c_in: int, c_out: int) -> nn.Sequential:
    down = nn.Sequential(nn.Conv2d(c_in, c_out, 1, 2, bias=False), nn.BatchNorm2d(c_out))
    return nn.Sequential(BasicBlock(c_in, c_out, stride=2, downsample=down), BasicBlock(c_out, c_out))


def centre_heatmap_targets(
    boxes: Sequence[torch.Tensor], labels: Sequence[torch.Tensor], num_heat: int, size: tuple[int, int], stride: int, alpha: float = 0.54
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Training targets of a CenterNet head: Gaussian heat maps, and each box's centre cell, log-size and offset.

    The Gaussian of a box is elliptical, its spreads ``alpha * w / 6`` and ``alpha * h / 6`` (in cells, at least
    0.5), as in TTFNet; overlapping boxes of one class take the maximum. The centre cell is exactly 1.

    Args:
        boxes: B tensors (N_b, 4) ``(x1, y1, x2, y2)`` in torchvision pixels of the (resized) input.
        labels: B tensors (N_b,) in ``1 .. num_heat``.
        num_heat: heat-map channels (classes without the background).
        size: ``(h, w)`` of the output map; stride: pixels per output cell.
        alpha: the Gaussian's spread as a share of the box.

    Returns:
        heat: (B, num_heat, h, w) in [0, 1]; index: (M, 4) int64 ``(b, class, y, x)`` of every box's centre cell;
        log_size: (M, 2) ``log(w / stride), log(h / stride)``; offset: (M, 2) centre minus its cell, in [0, 1).

    Example:
        >>> heat, index, log_size, offset = centre_heatmap_targets([torch.tensor([[8., 8., 24., 16.]])],
        ...                                                       [torch.tensor([1])], 1, (8, 8), 4)
        >>> index.tolist(), float(heat[0, 0, 3, 4])
        ([[0, 0, 3, 4]], 1.0)
        >>> torch.allclose(offset, torch.tensor([[0.0, 0.0]])), torch.allclose(log_size.exp(), torch.tensor([[4.0, 2.0]]))
        (True, True)
    """
    h, w = size
    B = len(boxes)
    device = boxes[0].device if B else torch.device("cpu")
    heat = torch.zeros(B, num_heat, h, w, device=device)
    ys = torch.arange(h, device=device, dtype=torch.float32).view(h, 1)
    xs = torch.arange(w, device=device, dtype=torch.float32).view(1, w)
    index, log_size, offset = [], [], []
    for b, (bx, lb) in enumerate(zip(boxes, labels)):
        if bx.numel() == 0:
            continue
        bx = bx.float()
        wh = (bx[:, 2:] - bx[:, :2]).clamp(min=1e-3) / stride
        centre = (bx[:, :2] + bx[:, 2:]) / (2 * stride)
        cell = centre.floor().clamp(min=0)
        cell[:, 0].clamp_(max=w - 1)
        cell[:, 1].clamp_(max=h - 1)
        sigma = (alpha * wh / 6).clamp(min=0.5)
        for i in range(bx.shape[0]):
            cx, cy = cell[i]
            g = torch.exp(-((xs - cx) ** 2) / (2 * sigma[i, 0] ** 2) - ((ys - cy) ** 2) / (2 * sigma[i, 1] ** 2))
            k = int(lb[i]) - 1
            heat[b, k] = torch.maximum(heat[b, k], g)
            index.append(torch.stack([torch.tensor(b, device=device), torch.tensor(k, device=device), cy.long(), cx.long()]))
        log_size.append(wh.log())
        offset.append(centre - cell)
    if not index:
        z = torch.zeros(0, 2, device=device)
        return heat, torch.zeros(0, 4, dtype=torch.long, device=device), z, z.clone()
    return heat, torch.stack(index).long(), torch.cat(log_size), torch.cat(offset)


def centre_focal_loss(logits: torch.Tensor, heat: torch.Tensor, index: torch.Tensor, beta: float = 4.0, gamma: float = 2.0) -> torch.Tensor:
    """CenterNet's penalty-reduced focal loss, normalised by the number of boxes.

    Args:
        logits: (B, C, h, w) heat-map logits; heat: (B, C, h, w) Gaussian targets; index: (M, 4) centre cells.

    Example:
        >>> heat = torch.zeros(1, 1, 4, 4); heat[0, 0, 1, 2] = 1.0
        >>> good = torch.full((1, 1, 4, 4), -8.0); good[0, 0, 1, 2] = 8.0
        >>> idx = torch.tensor([[0, 0, 1, 2]])
        >>> bool(centre_focal_loss(good, heat, idx) < centre_focal_loss(torch.zeros(1, 1, 4, 4), heat, idx))
        True
    """
    log_p = F.logsigmoid(logits)
    log_1p = F.logsigmoid(-logits)
    p = log_p.exp()
    pos = torch.zeros_like(heat, dtype=torch.bool)
    if index.numel():
        pos[index[:, 0], index[:, 1], index[:, 2], index[:, 3]] = True
    pos_loss = -(((1 - p) ** gamma) * log_p)[pos].sum()
    neg_loss = -(((1 - heat) ** beta) * (p**gamma) * log_1p)[~pos].sum()
    return (pos_loss + neg_loss) / max(int(pos.sum()), 1)


class CenterNet(nn.Module):
    """Anchor-free detector on a stride-4 (or 8) map: class heat maps, log-size and offset (torchvision's API).

    Args:
        num_classes: classes with torchvision's background 0 (``2`` for one "part" class).
        min_size, max_size: the image is scaled so that its short side is ``min_size`` unless its long side would
            pass ``max_size`` (torchvision's rule); ``480, 640`` keeps a 640x480 image as it is, ``240, 320`` halves it.
        width: channels of the stride-4 level; the deeper levels have 2x, 4x and 6x.
        stride: output stride, 4 or 8.
        score_thresh, nms_thresh, detections_per_img: post-processing (a peak's score is its heat; a per-class NMS
            at ``nms_thresh`` removes the rare second peak on one part).
        size_weight, offset_weight: weights of the L1 losses beside the focal loss.
        identity_head: one shared heat map and a per-cell identity classifier (see the module docstring); the
            detections then also carry ``label_scores`` (N, num_classes - 1), the softmax over labels ``1..``.
        identity_weight: weight of the identity cross-entropy.
        test_scales: at inference the image is also run at these multiples of ``min_size`` / ``max_size``, and the
            boxes of all scales are merged by the NMS: the larger scales find the small parts that the training
            resolution misses (docs/accuracy.md, detector section: session 13, 1.5, recall of 40-80 px parts 74.5 ->
            88.3 % on the L-bracket; session 20, 2.0, the nut's recall 77 -> 92 % on a held-out split), at about 7x
            the time of one scale. ``(1.0,)``: the training resolution only.
        box_voting: with several test scales (or ``test_flip``), each box kept by the merging NMS becomes the
            score-weighted mean of the boxes it overlaps by at least ``vote_iou`` (box voting, Gidaris and Komodakis,
            2015), and so do its ``label_scores``: every scale's reading of the part's size and identity counts,
            not only the highest peak's. False: the kept box as it is.
        vote_iou: IoU of a box with a kept box at which it votes.
        test_flip: at inference each test scale also runs on the mirrored image, its boxes mirrored back and merged
            with the others (2x the time).

    Example:
        >>> net = CenterNet(num_classes=2, min_size=48, max_size=64).eval()
        >>> out = net([torch.rand(3, 48, 64)])
        >>> sorted(out[0]), out[0]["boxes"].shape[1]
        (['boxes', 'labels', 'scores'], 4)
        >>> losses = net.train()([torch.rand(3, 48, 64)], [{"boxes": torch.tensor([[8., 8., 30., 40.]]), "labels": torch.tensor([1])}])
        >>> sorted(losses)
        ['loss_heatmap', 'loss_offset', 'loss_size']
    """

    def __init__(
        self,
        num_classes: int = 2,
        min_size: int = 480,
        max_size: int = 640,
        width: int = 32,
        stride: int = 4,
        score_thresh: float = 0.05,
        nms_thresh: float = 0.5,
        detections_per_img: int = 100,
        size_weight: float = 1.0,
        offset_weight: float = 1.0,
        identity_head: bool = False,
        identity_weight: float = 1.0,
        test_scales: Sequence[float] = (1.0, 1.5, 2.0),
        box_voting: bool = True,
        vote_iou: float = 0.6,
        test_flip: bool = False,
    ) -> None:
        super().__init__()
        KORNIA_CHECK(int(num_classes) >= 2, f"CenterNet: num_classes must be >= 2 (background + classes), got {num_classes}")
        KORNIA_CHECK(stride in (4, 8), f"CenterNet: stride must be 4 or 8, got {stride}")
        KORNIA_CHECK(int(width) >= 8, f"CenterNet: width must be >= 8, got {width}")
        self.num_classes = int(num_classes)
        self.min_size, self.max_size = int(min_size), int(max_size)
        self.stride = int(stride)
        self.score_thresh, self.nms_thresh, self.detections_per_img = float(score_thresh), float(nms_thresh), int(detections_per_img)
        self.size_weight, self.offset_weight = float(size_weight), float(offset_weight)
        self.identity_head, self.identity_weight = bool(identity_head), float(identity_weight)
        # One home for the test-time settings' checks: the constructor's and a trained net's changes.
        self.set_inference(test_scales=test_scales, box_voting=box_voting, vote_iou=vote_iou, test_flip=test_flip)
        c2, c3, c4, c5 = width, 2 * width, 4 * width, 6 * width
        self.stem = nn.Sequential(_conv_bn_relu(3, width // 2, 2), _conv_bn_relu(width // 2, c2, 2), BasicBlock(c2, c2))
        self.layer3, self.layer4, self.layer5 = _stage(c2, c3), _stage(c3, c4), _stage(c4, c5)
        d = c3  # top-down channels down to stride 8
        self.lat5, self.lat4, self.lat3 = nn.Conv2d(c5, d, 1), nn.Conv2d(c4, d, 1), nn.Conv2d(c3, d, 1)
        if self.stride == 4:
            self.reduce3, self.lat2 = nn.Conv2d(d, c2, 1), nn.Conv2d(c2, c2, 1)
            d_out = c2
        else:
            d_out = d
        self.smooth = _conv_bn_relu(d_out, d_out)
        num_heat = 1 if self.identity_head else self.num_classes - 1
        self.heat_head = nn.Sequential(nn.Conv2d(d_out, d_out, 3, 1, 1), nn.ReLU(inplace=True), nn.Conv2d(d_out, num_heat, 1))
        self.id_head = (
            nn.Sequential(nn.Conv2d(d_out, d_out, 3, 1, 1), nn.ReLU(inplace=True), nn.Conv2d(d_out, self.num_classes - 1, 1))
            if self.identity_head
            else None
        )
        self.box_head = nn.Sequential(nn.Conv2d(d_out, d_out, 3, 1, 1), nn.ReLU(inplace=True), nn.Conv2d(d_out, 4, 1))
        # A prior of 0.1 on every cell, as CenterNet: an untrained head neither floods nor starves the focal loss.
        nn.init.constant_(self.heat_head[-1].bias, -math.log((1 - 0.1) / 0.1))
        nn.init.normal_(self.box_head[-1].weight, std=1e-3)
        nn.init.zeros_(self.box_head[-1].bias)

    INFERENCE_SETTINGS = ("test_scales", "box_voting", "vote_iou", "test_flip", "nms_thresh")

    def set_inference(self, **settings: Any) -> "CenterNet":
        """Change how a trained net detects (``INFERENCE_SETTINGS``: the weights do not depend on them); returns self.

        Example:
            >>> CenterNet(min_size=48, max_size=64).set_inference(test_scales=[1.0], test_flip=True).test_scales
            (1.0,)
        """
        for key, value in settings.items():
            KORNIA_CHECK(key in self.INFERENCE_SETTINGS, f"CenterNet.set_inference: unknown setting {key!r}; expected one of {self.INFERENCE_SETTINGS}")
        if "test_scales" in settings:
            scales = tuple(float(f) for f in settings["test_scales"])
            KORNIA_CHECK(len(scales) >= 1 and all(f > 0 for f in scales), f"CenterNet: test_scales must be positive factors, got {scales}")
            self.test_scales = scales
        if "vote_iou" in settings:
            KORNIA_CHECK(0.0 < float(settings["vote_iou"]) <= 1.0, f"CenterNet: vote_iou must be in (0, 1], got {settings['vote_iou']}")
            self.vote_iou = float(settings["vote_iou"])
        if "nms_thresh" in settings:
            KORNIA_CHECK(0.0 < float(settings["nms_thresh"]) <= 1.0, f"CenterNet: nms_thresh must be in (0, 1], got {settings['nms_thresh']}")
            self.nms_thresh = float(settings["nms_thresh"])
        for key in ("box_voting", "test_flip"):
            if key in settings:
                setattr(self, key, bool(settings[key]))
        return self

    # ------------------------------------------------------------------ input
    def _scale(self, h: int, w: int, factor: float = 1.0) -> float:
        s = factor * self.min_size / min(h, w)
        return min(s, factor * self.max_size / max(h, w))

    def _batch(self, images: Sequence[torch.Tensor], factor: float = 1.0) -> tuple[torch.Tensor, list[float], list[tuple[int, int]]]:
        KORNIA_CHECK(len(images) > 0, "CenterNet: expected at least one image")
        scaled, scales, sizes = [], [], []
        for i, im in enumerate(images):
            KORNIA_CHECK(im.ndim == 3 and im.shape[0] == 3, f"CenterNet: images[{i}]: expected (3, H, W), got {tuple(im.shape)}")
            h, w = int(im.shape[1]), int(im.shape[2])
            s = self._scale(h, w, factor)
            if abs(s - 1.0) > 1e-6:
                im = F.interpolate(im[None], scale_factor=s, mode="bilinear", align_corners=False, antialias=s < 1, recompute_scale_factor=True)[0]
            scaled.append((im - _MEAN) / _STD)
            scales.append(s)
            sizes.append((h, w))
        div = 32
        H = max(int(im.shape[1]) for im in scaled)
        W = max(int(im.shape[2]) for im in scaled)
        H, W = -(-H // div) * div, -(-W // div) * div
        batch = scaled[0].new_zeros(len(scaled), 3, H, W)
        for b, im in enumerate(scaled):
            batch[b, :, : im.shape[1], : im.shape[2]] = im
        return batch, scales, sizes

    # ------------------------------------------------------------------ network
    def features(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """Heat-map logits (B, C, h, w), box maps (B, 4, h, w) (log-size x, y; offset x, y) and identity logits
        (B, num_classes - 1, h, w; ``None`` without ``identity_head``) of a normalised batch."""
        c2 = self.stem(x)
        c3 = self.layer3(c2)
        c4 = self.layer4(c3)
        c5 = self.layer5(c4)
        p = self.lat5(c5)
        p = self.lat4(c4) + F.interpolate(p, size=c4.shape[-2:], mode="nearest")
        p = self.lat3(c3) + F.interpolate(p, size=c3.shape[-2:], mode="nearest")
        if self.stride == 4:
            p = self.lat2(c2) + F.interpolate(self.reduce3(p), size=c2.shape[-2:], mode="nearest")
        p = self.smooth(p)
        return self.heat_head(p), self.box_head(p), None if self.id_head is None else self.id_head(p)

    def forward(self, images: Sequence[torch.Tensor], targets: Sequence[dict[str, torch.Tensor]] | None = None):  # noqa: ANN201
        if not self.training and (len(self.test_scales) > 1 or self.test_flip):
            return self._multiscale(list(images))
        batch, scales, sizes = self._batch(list(images), self.test_scales[0] if not self.training else 1.0)
        logits, box, ident = self.features(batch)
        if self.training:
            KORNIA_CHECK(targets is not None and len(targets) == len(images), "CenterNet: training needs one target dict per image")
            return self._losses(logits, box, ident, targets, scales)
        return self._decode(logits, box, ident, scales, sizes)

    @torch.no_grad()
    def _multiscale(self, images: list[torch.Tensor]) -> list[dict[str, torch.Tensor]]:
        # Every test scale's (and mirror's) detections of an image, merged by the same NMS as one scale's peaks,
        # the kept boxes voted on by the boxes they suppressed.
        from torchvision.ops import batched_nms, box_iou

        per_scale = []
        for f in self.test_scales:
            batch, scales, sizes = self._batch(images, f)
            per_scale.append(self._decode(*self.features(batch), scales, sizes))
            if self.test_flip:
                batch, scales, sizes = self._batch([im.flip(-1) for im in images], f)
                mirrored = self._decode(*self.features(batch), scales, sizes)
                for d, (_, W) in zip(mirrored, sizes):
                    d["boxes"] = torch.stack([W - d["boxes"][:, 2], d["boxes"][:, 1], W - d["boxes"][:, 0], d["boxes"][:, 3]], 1)
                per_scale.append(mirrored)
        out = []
        for b in range(len(images)):
            det = {k: torch.cat([d[b][k] for d in per_scale]) for k in per_scale[0][b]}
            if det["boxes"].shape[0] > 1:
                groups = torch.zeros_like(det["labels"]) if self.identity_head else det["labels"]
                order = batched_nms(det["boxes"], det["scores"], groups, self.nms_thresh)[: self.detections_per_img]
                kept = {k: v[order] for k, v in det.items()}
                if self.box_voting:
                    # (kept, all) weights: the score of every box of the same group that overlaps the kept one enough.
                    votes = (box_iou(kept["boxes"], det["boxes"]) >= self.vote_iou) & (groups[order][:, None] == groups[None])
                    # The kept box votes for itself even where its IoU is undefined (a box clipped to no area).
                    votes[torch.arange(len(order)), order] = True
                    w = votes.float() * det["scores"].clamp_min(1e-6)[None]
                    w = w / w.sum(1, keepdim=True)
                    H, W = images[b].shape[-2:]
                    voted = w @ det["boxes"]  # a mean of boxes inside the image, up to rounding
                    voted[:, 0::2] = voted[:, 0::2].clamp(0, W)
                    voted[:, 1::2] = voted[:, 1::2].clamp(0, H)
                    kept["boxes"] = voted
                    if "label_scores" in kept:
                        kept["label_scores"] = w @ det["label_scores"]
                        kept["labels"] = (kept["label_scores"].argmax(1) + 1).long()
                det = kept
            out.append(det)
        return out

    def _losses(
        self, logits: torch.Tensor, box: torch.Tensor, ident: torch.Tensor | None, targets: Sequence[dict[str, torch.Tensor]], scales: list[float]
    ) -> dict[str, torch.Tensor]:
        boxes = [t["boxes"].to(logits.device).float() * s for t, s in zip(targets, scales)]
        labels = [t["labels"].to(logits.device) for t in targets]
        for i, lb in enumerate(labels):
            if lb.numel():
                KORNIA_CHECK(
                    int(lb.min()) >= 1 and int(lb.max()) < self.num_classes,
                    f"CenterNet: targets[{i}]['labels'] must be in [1, {self.num_classes - 1}], got [{int(lb.min())}, {int(lb.max())}]",
                )
        heat_labels = [torch.ones_like(lb) for lb in labels] if ident is not None else labels
        heat, index, log_size, offset = centre_heatmap_targets(boxes, heat_labels, logits.shape[1], tuple(logits.shape[-2:]), self.stride)
        loss_heat = centre_focal_loss(logits.float(), heat, index)
        if index.numel():
            at = box[index[:, 0], :, index[:, 2], index[:, 3]].float()
            loss_size = F.l1_loss(at[:, :2], log_size)
            loss_offset = F.l1_loss(at[:, 2:].sigmoid(), offset)
        else:  # an image with no part: only the heat map learns (zero, but in the graph for DDP)
            loss_size = loss_offset = box.sum() * 0.0
        out = {"loss_heatmap": loss_heat, "loss_size": self.size_weight * loss_size, "loss_offset": self.offset_weight * loss_offset}
        if ident is not None:
            # centre_heatmap_targets lists the boxes image by image, in order: the same order as torch.cat(labels).
            if index.numel():
                loss_id = F.cross_entropy(ident[index[:, 0], :, index[:, 2], index[:, 3]].float(), torch.cat(labels).long() - 1)
            else:
                loss_id = ident.sum() * 0.0
            out["loss_identity"] = self.identity_weight * loss_id
        return out

    @torch.no_grad()
    def _decode(
        self, logits: torch.Tensor, box: torch.Tensor, ident: torch.Tensor | None, scales: list[float], sizes: list[tuple[int, int]]
    ) -> list[dict[str, torch.Tensor]]:
        from torchvision.ops import batched_nms

        heat = logits.float().sigmoid()
        peaks = heat * (F.max_pool2d(heat, 3, 1, 1) == heat)
        B, C, h, w = heat.shape
        k = min(self.detections_per_img, C * h * w)
        out = []
        for b in range(B):
            scores, flat = peaks[b].reshape(-1).topk(k)
            keep = scores >= self.score_thresh
            scores, flat = scores[keep], flat[keep]
            cls, cell = flat // (h * w), flat % (h * w)
            y, x = cell // w, cell % w
            size = box[b, :2, y, x].float().clamp(max=10.0).exp().T * self.stride  # (N, 2) w, h
            centre = (torch.stack([x, y], 1).float() + box[b, 2:, y, x].float().sigmoid().T) * self.stride
            boxes = torch.cat([centre - size / 2, centre + size / 2], 1) / scales[b]
            H, W = sizes[b]
            boxes[:, 0::2] = boxes[:, 0::2].clamp(0, W)
            boxes[:, 1::2] = boxes[:, 1::2].clamp(0, H)
            if ident is None:
                det = {"boxes": boxes, "scores": scores, "labels": (cls + 1).long()}
            else:
                # One heat map (cls is 0 throughout): the label comes from the identity head.
                probs = ident[b, :, y, x].float().softmax(0).T  # (N, num_classes - 1)
                det = {"boxes": boxes, "scores": scores, "labels": (probs.argmax(1) + 1).long(), "label_scores": probs}
            if boxes.shape[0] > 1 and self.nms_thresh < 1.0:
                # NMS per heat map: per class without the identity head, over all peaks with it (a part has one box
                # whatever its label).
                order = batched_nms(boxes, scores, cls, self.nms_thresh)
                det = {k: v[order] for k, v in det.items()}
            out.append(det)
        return out


def inference_settings_from_pairs(pairs: Sequence[str]) -> dict[str, Any]:
    """``KEY=VALUE`` strings (a command line's) as :meth:`CenterNet.set_inference` settings, each value read as YAML.

    Example:
        >>> inference_settings_from_pairs(["box_voting=false", "test_scales=[1, 1.5, 2]"])
        {'box_voting': False, 'test_scales': [1, 1.5, 2]}
    """
    import yaml

    out: dict[str, Any] = {}
    for pair in pairs:
        key, sep, value = str(pair).partition("=")
        KORNIA_CHECK(bool(sep) and bool(key), f"detector setting {pair!r}: expected KEY=VALUE, e.g. test_scales=[1,1.5,2]")
        KORNIA_CHECK(key in CenterNet.INFERENCE_SETTINGS, f"detector setting {key!r}: expected one of {CenterNet.INFERENCE_SETTINGS}")
        out[key] = yaml.safe_load(value)
    return out


__all__ = ["CenterNet", "centre_focal_loss", "centre_heatmap_targets", "inference_settings_from_pairs"]
