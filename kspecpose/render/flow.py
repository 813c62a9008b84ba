"""Optical-flow ground truth between two poses of the same object, from the source depth."""

from __future__ import annotations

import torch
from kornia.core.check import KORNIA_CHECK, KORNIA_CHECK_SHAPE

from kspecpose.geometry.camera import check_intrinsics, check_pose
from kspecpose.render.output import FlowOutput


def optical_flow(
    depth_src: torch.Tensor,
    R_src: torch.Tensor,
    t_src: torch.Tensor,
    R_tgt: torch.Tensor,
    t_tgt: torch.Tensor,
    K: torch.Tensor,
    depth_tgt: torch.Tensor | None = None,
    occlusion_tol: float | None = None,
) -> FlowOutput:
    """Where each source pixel of an object goes when the object moves to the target pose.

    Source pixels are back-projected with ``depth_src``, mapped by
    ``T_tgt T_src^-1`` and projected with K.

    Args:
        depth_src: (B, 1, H, W) camera z (mm) of the render at the source pose, 0 = empty.
        R_src, t_src: (B, 3, 3), (B, 3) source pose (object-to-camera, mm).
        R_tgt, t_tgt: (B, 3, 3), (B, 3) target pose.
        K: (B, 3, 3) or (3, 3) intrinsics shared by both images.
        depth_tgt: optional (B, 1, H, W) render at the target pose; a pixel whose
            moved point lies behind the target surface (or lands on empty target
            pixels) is occluded there and marked invalid.
        occlusion_tol: allowed depth gap (mm) for the occlusion test; default
            1% of the source depth.

    Returns:
        :class:`FlowOutput`: ``flow`` (B, 2, H, W) px, 0 where invalid; ``valid``
        (B, 1, H, W): source depth > 0, target point in front of the camera and
        inside the image, and not occluded at the target (if ``depth_tgt``).

    Convention:
        Pixel centres at integers (as :func:`kspecpose.geometry.project_points`);
        ``flow[:, 0]`` is along u (x, right), ``flow[:, 1]`` along v (y, down).

    Example:
        >>> d = torch.zeros(1, 1, 4, 4); d[..., 1:3, 1:3] = 100.
        >>> K = torch.tensor([[100., 0., 1.5], [0., 100., 1.5], [0., 0., 1.]])
        >>> R = torch.eye(3)[None]; t0 = torch.tensor([[0., 0., 100.]]); t1 = torch.tensor([[1., 0., 100.]])
        >>> out = optical_flow(d, R, t0, R, t1, K)
        >>> out.flow[0, :, 1, 1].tolist(), int(out.valid.sum())
        ([1.0, 0.0], 4)
    """
    KORNIA_CHECK_SHAPE(depth_src, ["B", "1", "H", "W"])
    B, _, H, W = depth_src.shape
    check_pose(R_src, t_src, "R_src, t_src")
    check_pose(R_tgt, t_tgt, "R_tgt, t_tgt")
    KORNIA_CHECK(R_src.shape[0] == B and R_tgt.shape[0] == B, f"optical_flow: poses must have batch size {B} like depth_src")
    if K.dim() == 2:
        K = K[None].expand(B, 3, 3)
    check_intrinsics(K, B)
    KORNIA_CHECK(bool(torch.isfinite(depth_src).all()), "depth_src has non-finite values")
    if depth_tgt is not None:
        KORNIA_CHECK_SHAPE(depth_tgt, ["B", "1", "H", "W"])
        KORNIA_CHECK(tuple(depth_tgt.shape) == tuple(depth_src.shape), "depth_tgt must have the shape of depth_src")

    dtype = torch.float64
    dev = depth_src.device
    Kd = K.to(dev, dtype)
    z = depth_src[:, 0].to(dtype)
    v, u = torch.meshgrid(torch.arange(H, device=dev, dtype=dtype), torch.arange(W, device=dev, dtype=dtype), indexing="ij")
    fx, fy, cx, cy, s = Kd[:, 0, 0, None, None], Kd[:, 1, 1, None, None], Kd[:, 0, 2, None, None], Kd[:, 1, 2, None, None], Kd[:, 0, 1, None, None]
    y = (v - cy) / fy
    x = (u - cx - s * y) / fx
    pts = torch.stack([x * z, y * z, z], -1).reshape(B, -1, 3)  # (B, HW, 3) source camera frame
    Rs, ts = R_src.to(dev, dtype), t_src.to(dev, dtype)
    Rt, tt = R_tgt.to(dev, dtype), t_tgt.to(dev, dtype)
    R_rel = Rt @ Rs.transpose(1, 2)
    t_rel = tt - (R_rel @ ts[..., None])[..., 0]
    q = pts @ R_rel.transpose(1, 2) + t_rel[:, None]
    zq = q[..., 2]
    front = zq > 1e-6
    zs = torch.where(front, zq, torch.ones_like(zq))
    xq, yq = q[..., 0] / zs, q[..., 1] / zs
    u2 = (Kd[:, None, 0, 0] * xq + Kd[:, None, 0, 1] * yq + Kd[:, None, 0, 2]).reshape(B, H, W)
    v2 = (Kd[:, None, 1, 1] * yq + Kd[:, None, 1, 2]).reshape(B, H, W)
    front = front.reshape(B, H, W)
    valid = (z > 0) & front & (u2 > -0.5) & (u2 < W - 0.5) & (v2 > -0.5) & (v2 < H - 0.5)
    if depth_tgt is not None:
        ui = u2.round().clamp(0, W - 1).long()
        vi = v2.round().clamp(0, H - 1).long()
        dt = depth_tgt[:, 0].to(dtype)
        d_at = torch.gather(dt.reshape(B, -1), 1, (vi * W + ui).reshape(B, -1)).reshape(B, H, W)
        tol = 0.01 * z if occlusion_tol is None else torch.full_like(z, float(occlusion_tol))
        valid &= (d_at > 0) & (zq.reshape(B, H, W) <= d_at + tol)
    flow = torch.stack([u2 - u, v2 - v], 1)
    flow = torch.where(valid[:, None], flow, torch.zeros_like(flow))
    return FlowOutput(flow=flow.to(depth_src.dtype if depth_src.is_floating_point() else torch.float32), valid=valid[:, None])
