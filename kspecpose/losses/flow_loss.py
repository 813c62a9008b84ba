"""Optical-flow loss of the refiner's auxiliary flow branch."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from kornia.core.check import KORNIA_CHECK, KORNIA_CHECK_SHAPE


def upsample_flow(flow: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Bilinearly resize a flow field and rescale its values to the new pixel units.

    Args:
        flow: (B, 2, h, w) displacements ``(du, dv)`` in pixels of the ``h x w`` grid.
        size: target ``(H, W)``.

    Returns:
        (B, 2, H, W) displacements in pixels of the ``H x W`` grid (``du * W / w``, ``dv * H / h``).

    Example:
        >>> torch.allclose(upsample_flow(torch.ones(1, 2, 4, 4), (8, 16))[0, :, 0, 0], torch.tensor([4., 2.]))
        True
    """
    KORNIA_CHECK_SHAPE(flow, ["B", "2", "H", "W"])
    H, W = int(size[0]), int(size[1])
    h, w = flow.shape[-2:]
    if (h, w) == (H, W):
        return flow
    # align_corners=False matches the pixel-centre convention; displacements scale with the grid.
    up = F.interpolate(flow, size=(H, W), mode="bilinear", align_corners=False)
    scale = torch.tensor([W / w, H / h], dtype=flow.dtype, device=flow.device)
    return up * scale[None, :, None, None]


def flow_epe_loss(flow_pred: torch.Tensor, flow_gt: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
    """Mean end-point error ``|flow_pred - flow_gt|_2`` over valid pixels.

    A lower-resolution prediction (a decoder's coarse output) is upsampled to the GT size first
    with :func:`upsample_flow`. With no valid pixel the loss is 0 (still attached to the graph).

    Args:
        flow_pred: (B, 2, h, w) pixels (of its own grid).
        flow_gt: (B, 2, H, W) pixels, e.g. ``kspecpose.render.optical_flow(...).flow``.
        valid: (B, 1, H, W) bool (or 0/1 float, valid where > 0), or None for all pixels.

    Returns:
        () mean EPE in pixels of the GT grid.

    Example:
        >>> gt = torch.zeros(1, 2, 4, 4); pred = gt.clone(); pred[:, 0] = 3.0; pred[:, 1] = 4.0
        >>> round(float(flow_epe_loss(pred, gt, torch.ones(1, 1, 4, 4, dtype=torch.bool))), 4)
        5.0
    """
    KORNIA_CHECK_SHAPE(flow_pred, ["B", "2", "h", "w"])
    KORNIA_CHECK_SHAPE(flow_gt, ["B", "2", "H", "W"])
    KORNIA_CHECK(
        flow_pred.shape[0] == flow_gt.shape[0],
        f"flow_pred and flow_gt batch sizes differ ({flow_pred.shape[0]} vs {flow_gt.shape[0]})",
    )
    B, _, H, W = flow_gt.shape
    pred = upsample_flow(flow_pred, (H, W))
    gt = flow_gt.to(pred)
    if valid is None:
        return torch.linalg.vector_norm(pred - gt, dim=1).mean()
    KORNIA_CHECK(
        isinstance(valid, torch.Tensor) and valid.shape == (B, 1, H, W),
        f"valid: expected shape ({B}, 1, {H}, {W}), got {getattr(valid, 'shape', type(valid))}",
    )
    v = valid.to(pred.device) > 0
    # Invalid pixels may hold garbage GT (inf / NaN): zero the difference there before the norm, so
    # neither the value nor the gradient sees it (vector_norm's gradient at 0 is 0).
    diff = torch.where(v, pred - torch.where(v, gt, torch.zeros_like(gt)), torch.zeros_like(pred))
    epe = torch.linalg.vector_norm(diff, dim=1)  # (B, H, W)
    return epe.sum() / v.sum().clamp(min=1).to(epe.dtype)
