"""DeepIM-style decoupled pose update: rotate about the object centre, shift in the image, scale depth."""

from __future__ import annotations

import torch
from kornia.core.check import KORNIA_CHECK, KORNIA_CHECK_SHAPE
from kornia.geometry.conversions import axis_angle_to_rotation_matrix, rotation_matrix_to_axis_angle

from kspecpose.geometry.camera import check_intrinsics, check_pose


def _as_rotation_matrix(d_rot: torch.Tensor) -> torch.Tensor:
    if d_rot.dim() == 3:
        KORNIA_CHECK_SHAPE(d_rot, ["B", "3", "3"])
        return d_rot
    KORNIA_CHECK_SHAPE(d_rot, ["B", "3"])
    return axis_angle_to_rotation_matrix(d_rot)


def _project_centre(t: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    uvw = torch.einsum("bij,bj->bi", K, t)
    return uvw[:, :2] / uvw[:, 2:3]


def apply_pose_delta(
    R: torch.Tensor,
    t: torch.Tensor,
    d_rot: torch.Tensor,
    d_xy: torch.Tensor,
    d_z: torch.Tensor,
    K: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Apply a decoupled pose delta to object-to-camera poses.

    The rotation is applied in the camera frame about the object centre
    (``R' = dR @ R``, the centre stays put); the centre's projection moves by
    ``d_xy`` pixels; the centre's depth is multiplied by ``d_z``.

    Convention:
        Poses are object-to-camera (BOP), ``t`` in mm. ``d_xy`` is in pixels of
        the image that ``K`` describes (e.g. a crop's ``K_crop``). ``d_z`` is the
        ratio ``z_new / z_old`` (> 0).

    Args:
        R: (B, 3, 3) current rotation.
        t: (B, 3) current translation, mm, ``t_z > 0``.
        d_rot: (B, 3) axis-angle or (B, 3, 3) rotation, camera frame.
        d_xy: (B, 2) pixel shift of the projected centre.
        d_z: (B,) or (B, 1) depth ratio.
        K: (B, 3, 3) intrinsics.

    Returns:
        R_new: (B, 3, 3), t_new: (B, 3).

    Example:
        >>> R = torch.eye(3)[None]; t = torch.tensor([[0., 0., 500.]])
        >>> K = torch.tensor([[[500., 0., 120.], [0., 500., 120.], [0., 0., 1.]]])
        >>> R2, t2 = apply_pose_delta(R, t, torch.zeros(1, 3), torch.tensor([[10., 0.]]), torch.tensor([2.]), K)
        >>> torch.allclose(t2, torch.tensor([[20., 0., 1000.]]), atol=1e-4)
        True
    """
    check_pose(R, t)
    check_intrinsics(K, R.shape[0])
    dR = _as_rotation_matrix(d_rot)
    KORNIA_CHECK_SHAPE(d_xy, ["B", "2"])
    d_z = d_z.reshape(-1)
    KORNIA_CHECK(d_z.shape[0] == R.shape[0], f"d_z must have shape (B,) with B={R.shape[0]}, got {tuple(d_z.shape)}")
    R_new = dR @ R
    uv = _project_centre(t, K) + d_xy
    z_new = t[:, 2] * d_z
    ones = torch.ones_like(uv[:, :1])
    ray = torch.linalg.solve(K, torch.cat([uv, ones], dim=1).unsqueeze(-1)).squeeze(-1)
    t_new = ray / ray[:, 2:3] * z_new[:, None]
    return R_new, t_new


def pose_delta(
    R_src: torch.Tensor,
    t_src: torch.Tensor,
    R_tgt: torch.Tensor,
    t_tgt: torch.Tensor,
    K: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The delta that :func:`apply_pose_delta` needs to map ``src`` onto ``tgt``.

    Args:
        R_src, R_tgt: (B, 3, 3); t_src, t_tgt: (B, 3) mm; K: (B, 3, 3).

    Returns:
        d_rot: (B, 3) axis-angle (camera frame), d_xy: (B, 2) pixels, d_z: (B,) depth ratio.

    Example:
        >>> K = torch.tensor([[[500., 0., 120.], [0., 500., 120.], [0., 0., 1.]]])
        >>> R = torch.eye(3)[None]
        >>> d_rot, d_xy, d_z = pose_delta(R, torch.tensor([[0., 0., 500.]]), R, torch.tensor([[20., 0., 1000.]]), K)
        >>> torch.allclose(d_xy, torch.tensor([[10., 0.]]), atol=1e-4), round(float(d_z), 4)
        (True, 2.0)
    """
    check_pose(R_src, t_src, "src pose")
    check_pose(R_tgt, t_tgt, "target pose")
    check_intrinsics(K, R_src.shape[0])
    dR = R_tgt @ R_src.transpose(-1, -2)
    d_rot = rotation_matrix_to_axis_angle(dR)
    d_xy = _project_centre(t_tgt, K) - _project_centre(t_src, K)
    d_z = t_tgt[:, 2] / t_src[:, 2]
    return d_rot, d_xy, d_z
