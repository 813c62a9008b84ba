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
        >>> torch.allclose(out.flow[0, :, 1, 1], torch.tensor([1., 0.]), atol=1e-4), int(out.valid.sum())
        (True, 4)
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

    # Float32 is ample here (1e-4 px at 1 m) and halves the memory traffic of this per-pixel map.
    dtype = torch.float32
    dev = depth_src.device
    Kd = K.to(dev, torch.float64)
    R_rel = R_tgt.to(dev, torch.float64) @ R_src.to(dev, torch.float64).transpose(1, 2)
    t_rel = t_tgt.to(dev, torch.float64) - (R_rel @ t_src.to(dev, torch.float64)[..., None])[..., 0]
    # Target homogeneous pixel: K (R_rel z K^-1 [u, v, 1] + t_rel) = z M [u, v, 1] + b.
    M = (Kd @ R_rel @ torch.linalg.inv(Kd)).to(dtype)
    b = (Kd @ t_rel[..., None])[..., 0].to(dtype)
    z = depth_src[:, 0].to(dtype)
    u = torch.arange(W, device=dev, dtype=dtype)[None, None, :]
    v = torch.arange(H, device=dev, dtype=dtype)[None, :, None]

    def row(r: int) -> torch.Tensor:
        a = M[:, r, 0, None, None] * u + M[:, r, 1, None, None] * v + M[:, r, 2, None, None]
        return z * a + b[:, r, None, None]

    x2, y2, zq = row(0), row(1), row(2)
    front = zq > 1e-6
    zs = torch.where(front, zq, torch.ones_like(zq))
    u2, v2 = x2 / zs, y2 / zs
    valid = (z > 0) & front & (u2 > -0.5) & (u2 < W - 0.5) & (v2 > -0.5) & (v2 < H - 0.5)
    if depth_tgt is not None:
        ui = u2.round().clamp(0, W - 1).long()
        vi = v2.round().clamp(0, H - 1).long()
        dt = depth_tgt[:, 0].to(dtype)
        d_at = torch.gather(dt.reshape(B, -1), 1, (vi * W + ui).reshape(B, -1)).reshape(B, H, W)
        tol = 0.01 * z if occlusion_tol is None else torch.full_like(z, float(occlusion_tol))
        valid &= (d_at > 0) & (zq <= d_at + tol)
    flow = torch.stack([u2 - u, v2 - v], 1)
    flow = torch.where(valid[:, None], flow, torch.zeros_like(flow))
    return FlowOutput(flow=flow, valid=valid[:, None])
