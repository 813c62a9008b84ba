"""Training losses: the paper's point-matching losses (L1 and cosine, optionally symmetric), flow and mask losses.

Convention: object-to-camera poses ``R (B, 3, 3)``, ``t (B, 3)`` in mm (BOP ``cam_R_m2c``), argument
order ``(R_pred, t_pred, R_gt, t_gt, points)``; flow in pixels; masks ``(B, 1, H, W)``.
"""

from kspecpose.losses.flow_loss import flow_epe_loss, upsample_flow
from kspecpose.losses.mask_losses import mask_iou, mask_loss
from kspecpose.losses.point_matching import (
    CosinePointMatchingLoss,
    PointMatchingL1Loss,
    cosine_point_matching_loss,
    point_matching_l1_loss,
)
from kspecpose.metrics.symmetry_sets import pad_symmetries

__all__ = [
    "CosinePointMatchingLoss",
    "PointMatchingL1Loss",
    "cosine_point_matching_loss",
    "flow_epe_loss",
    "mask_iou",
    "mask_loss",
    "pad_symmetries",
    "point_matching_l1_loss",
    "upsample_flow",
]
