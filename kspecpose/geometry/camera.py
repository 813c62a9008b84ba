"""Rigid transforms and pinhole projection of batched point sets."""

from __future__ import annotations

import torch
from kornia.core.check import KORNIA_CHECK, KORNIA_CHECK_SHAPE


def check_pose(R: torch.Tensor, t: torch.Tensor, name: str = "pose") -> None:
    """Validate a batched pose ``R: (B, 3, 3)``, ``t: (B, 3)`` with finite values."""
    KORNIA_CHECK_SHAPE(R, ["B", "3", "3"])
    KORNIA_CHECK_SHAPE(t, ["B", "3"])
    KORNIA_CHECK(R.shape[0] == t.shape[0], f"{name}: R and t batch sizes differ ({R.shape[0]} vs {t.shape[0]})")
    KORNIA_CHECK(bool(torch.isfinite(R).all()) and bool(torch.isfinite(t).all()), f"{name}: R or t has non-finite values")


def check_intrinsics(K: torch.Tensor, batch: int | None = None) -> None:
    """Validate a batched OpenCV camera matrix ``K: (B, 3, 3)``."""
    KORNIA_CHECK_SHAPE(K, ["B", "3", "3"])
    KORNIA_CHECK(bool(torch.isfinite(K).all()), "K has non-finite values")
    KORNIA_CHECK(bool((K[:, 0, 0] > 0).all() and (K[:, 1, 1] > 0).all()), "K: focal lengths fx, fy must be > 0")
    if batch is not None:
        KORNIA_CHECK(K.shape[0] == batch, f"K batch size {K.shape[0]} does not match the poses' {batch}")


def transform_points(R: torch.Tensor, t: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Map model points into the camera frame.

    Args:
        R: (B, 3, 3) object-to-camera rotation.
        t: (B, 3) object-to-camera translation in mm.
        points: (N, 3) shared model points, or (B, N, 3) per-sample points, in mm.

    Returns:
        (B, N, 3) points in the camera frame.

    Example:
        >>> R = torch.eye(3)[None]; t = torch.tensor([[0., 0., 100.]])
        >>> torch.allclose(transform_points(R, t, torch.zeros(1, 3)), torch.tensor([[[0., 0., 100.]]]), atol=1e-4)
        True
    """
    if points.dim() == 2:
        return points @ R.transpose(-1, -2) + t[:, None, :]
    return torch.einsum("bij,bnj->bni", R, points) + t[:, None, :]


def project_points(points_cam: torch.Tensor, K: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """Project camera-frame points with an OpenCV pinhole.

    Args:
        points_cam: (B, N, 3) points in the camera frame (mm).
        K: (B, 3, 3) intrinsics.

    Returns:
        (B, N, 2) pixel coordinates ``(u, v)``; pixel centres are integers.

    Example:
        >>> K = torch.tensor([[[100., 0., 32.], [0., 100., 24.], [0., 0., 1.]]])
        >>> uv = project_points(torch.tensor([[[10., 0., 100.]]]), K)
        >>> torch.allclose(uv, torch.tensor([[[42., 24.]]]), atol=1e-4)
        True
    """
    z = points_cam[..., 2:3].clamp(min=eps)
    xy = points_cam[..., :2] / z
    fx, fy = K[:, 0, 0, None], K[:, 1, 1, None]
    cx, cy = K[:, 0, 2, None], K[:, 1, 2, None]
    s = K[:, 0, 1, None]
    u = fx * xy[..., 0] + s * xy[..., 1] + cx
    v = fy * xy[..., 1] + cy
    return torch.stack([u, v], dim=-1)
