"""Validation of the tensors shared by the pose metrics and losses."""

from __future__ import annotations

import torch
from kornia.core.check import KORNIA_CHECK

from kspecpose.geometry.camera import check_pose


def check_pose_pair(
    R_est: torch.Tensor, t_est: torch.Tensor, R_gt: torch.Tensor, t_gt: torch.Tensor, est: str = "est"
) -> int:
    """Validate an estimated and a ground-truth batched pose of equal batch size; return ``B``."""
    for name, x in ((f"R_{est}", R_est), (f"t_{est}", t_est), ("R_gt", R_gt), ("t_gt", t_gt)):
        KORNIA_CHECK(isinstance(x, torch.Tensor), f"{name}: expected a torch.Tensor, got {type(x).__name__}")
        KORNIA_CHECK(x.is_floating_point(), f"{name}: expected a floating point tensor, got {x.dtype}")
    check_pose(R_est, t_est, f"{est} pose")
    check_pose(R_gt, t_gt, "gt pose")
    KORNIA_CHECK(
        R_est.shape[0] == R_gt.shape[0],
        f"{est} and gt poses have different batch sizes ({R_est.shape[0]} vs {R_gt.shape[0]})",
    )
    return R_est.shape[0]


def check_points(points: torch.Tensor, batch: int, like: torch.Tensor, name: str = "points") -> torch.Tensor:
    """Validate model points ``(N, 3)`` (shared) or ``(B, N, 3)`` (per sample), return them in ``like``'s dtype/device."""
    KORNIA_CHECK(isinstance(points, torch.Tensor), f"{name}: expected a torch.Tensor, got {type(points).__name__}")
    KORNIA_CHECK(
        points.dim() in (2, 3) and points.shape[-1] == 3,
        f"{name}: expected shape (N, 3) or (B, N, 3), got {tuple(points.shape)}",
    )
    KORNIA_CHECK(points.shape[-2] >= 1, f"{name}: needs at least one point, got shape {tuple(points.shape)}")
    if points.dim() == 3:
        KORNIA_CHECK(
            points.shape[0] == batch, f"{name}: batch size {points.shape[0]} does not match the poses' {batch}"
        )
    points = points.to(dtype=like.dtype, device=like.device)
    KORNIA_CHECK(bool(torch.isfinite(points).all()), f"{name}: has non-finite values")
    return points


def check_per_sample(x: torch.Tensor | float, batch: int, like: torch.Tensor, name: str) -> torch.Tensor:
    """A scalar or ``(B,)`` value as a ``(B,)`` tensor in ``like``'s dtype/device."""
    x = torch.as_tensor(x, dtype=like.dtype, device=like.device)
    KORNIA_CHECK(x.dim() <= 1, f"{name}: expected a scalar or shape (B,), got {tuple(x.shape)}")
    x = x.expand(batch) if x.dim() == 0 else x
    KORNIA_CHECK(x.shape[0] == batch, f"{name}: expected {batch} values, got {x.shape[0]}")
    return x
