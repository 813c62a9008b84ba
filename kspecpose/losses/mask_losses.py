"""Segmentation loss and IoU of the refiner's auxiliary mask branch."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from kornia.core.check import KORNIA_CHECK, KORNIA_CHECK_SHAPE

MASK_LOSS_KINDS = ("bce", "dice", "bce+dice")


def _match_size(logits: torch.Tensor, target: torch.Tensor, name: str) -> torch.Tensor:
    KORNIA_CHECK_SHAPE(logits, ["B", "1", "h", "w"])
    KORNIA_CHECK_SHAPE(target, ["B", "1", "H", "W"])
    KORNIA_CHECK(
        logits.shape[0] == target.shape[0], f"{name} and target batch sizes differ ({logits.shape[0]} vs {target.shape[0]})"
    )
    if logits.shape[-2:] != target.shape[-2:]:
        logits = F.interpolate(logits, size=target.shape[-2:], mode="bilinear", align_corners=False)
    return logits


def mask_loss(logits: torch.Tensor, target: torch.Tensor, kind: str = "bce", smooth: float = 1.0) -> torch.Tensor:
    """Binary mask loss on logits: BCE, soft Dice, or their sum.

    Lower-resolution logits are upsampled bilinearly to the target size.

    Args:
        logits: (B, 1, h, w) raw scores (no sigmoid).
        target: (B, 1, H, W) bool or float in [0, 1].
        kind: ``"bce"`` (mean over pixels), ``"dice"`` (``1 - (2|p t| + s) / (|p| + |t| + s)`` per image,
            mean over the batch) or ``"bce+dice"``.
        smooth: Dice smoothing ``s`` (keeps empty masks finite).

    Returns:
        () loss.

    Example:
        >>> target = torch.zeros(1, 1, 8, 8); target[..., 2:6, 2:6] = 1
        >>> float(mask_loss(20 * (2 * target - 1), target, "bce+dice")) < 1e-6
        True
    """
    KORNIA_CHECK(kind in MASK_LOSS_KINDS, f"kind: expected one of {MASK_LOSS_KINDS}, got {kind!r}")
    KORNIA_CHECK(logits.is_floating_point(), f"logits: expected a floating point tensor, got {logits.dtype}")
    logits = _match_size(logits, target, "logits")
    t = target.to(logits)
    KORNIA_CHECK(bool(((t >= 0) & (t <= 1)).all()), "target: values must be in [0, 1]")
    loss = logits.new_zeros(())
    if "bce" in kind:
        loss = loss + F.binary_cross_entropy_with_logits(logits, t)
    if "dice" in kind:
        p = torch.sigmoid(logits)
        inter = (p * t).sum(dim=(1, 2, 3))
        dice = (2.0 * inter + smooth) / (p.sum(dim=(1, 2, 3)) + t.sum(dim=(1, 2, 3)) + smooth)
        loss = loss + (1.0 - dice).mean()
    return loss


def mask_iou(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Intersection over union of binary masks, per image.

    Args:
        pred: (B, 1, h, w) bool mask, or float logits (foreground where ``logits > 0``, i.e.
            probability > 0.5; lower-resolution logits are upsampled bilinearly first).
        target: (B, 1, H, W) bool, or float (foreground where > 0.5).

    Returns:
        (B,) IoU in [0, 1]; 1 where both masks are empty.

    Example:
        >>> a = torch.zeros(1, 1, 4, 4, dtype=torch.bool); a[..., :2, :] = True
        >>> b = torch.zeros(1, 1, 4, 4, dtype=torch.bool); b[..., :, :2] = True
        >>> round(float(mask_iou(a, b)), 4)
        0.3333
    """
    if pred.dtype == torch.bool:
        KORNIA_CHECK(
            pred.shape == target.shape, f"pred (bool) and target shapes differ ({tuple(pred.shape)} vs {tuple(target.shape)})"
        )
        KORNIA_CHECK_SHAPE(pred, ["B", "1", "H", "W"])
        p = pred
    else:
        KORNIA_CHECK(pred.is_floating_point(), f"pred: expected bool or float logits, got {pred.dtype}")
        p = _match_size(pred.detach(), target, "pred") > 0
    t = target if target.dtype == torch.bool else target > 0.5
    t = t.to(p.device)
    inter = (p & t).sum(dim=(1, 2, 3)).float()
    union = (p | t).sum(dim=(1, 2, 3)).float()
    return torch.where(union > 0, inter / union.clamp(min=1.0), torch.ones_like(union))
