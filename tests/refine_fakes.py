"""Shared fixtures of the refine-stage tests: synthetic scenes rendered with the torch backend, no data module."""

from __future__ import annotations

import math

import torch
from kornia.geometry.conversions import axis_angle_to_rotation_matrix

from kspecpose.data.samples import RefineBatch
from kspecpose.geometry import crop_and_resize, crop_box_from_pose, crop_intrinsics
from kspecpose.render import Renderer, optical_flow

FULL = 128  # full image side
K_FULL = torch.tensor([[[300.0, 0.0, 63.5], [0.0, 300.0, 63.5], [0.0, 0.0, 1.0]]])


def random_poses(n: int, gen: torch.Generator, z: float = 250.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Random rotations and translations around (0, 0, z) mm."""
    aa = torch.randn(n, 3, generator=gen)
    aa = aa / aa.norm(dim=1, keepdim=True) * (torch.rand(n, 1, generator=gen) * math.pi)
    t = torch.cat([torch.randn(n, 2, generator=gen) * 5.0, z + torch.randn(n, 1, generator=gen) * 10.0], dim=1)
    return axis_angle_to_rotation_matrix(aa), t


def perturb(R: torch.Tensor, t: torch.Tensor, gen: torch.Generator, rot: float, xy: float, z: float):
    """Noisy start: rotation of ``rot`` rad about a random axis (camera frame), Gaussian translation noise."""
    axis = torch.randn(R.shape[0], 3, generator=gen)
    axis = axis / axis.norm(dim=1, keepdim=True) * rot
    noise = torch.randn(R.shape[0], 3, generator=gen) * torch.tensor([xy, xy, z])
    return axis_angle_to_rotation_matrix(axis) @ R, t + noise


def shaded_image(out) -> torch.Tensor:
    """A grey RGB picture of a render: flat object, bright edges (a stand-in for the real crop)."""
    img = 0.15 + 0.45 * out.mask.float() + 0.4 * out.edges.float()
    return img.clamp(0, 1).expand(-1, 3, -1, -1).contiguous()


def full_images(models, obj_ids, R, t, K=K_FULL, size=FULL) -> torch.Tensor:
    r = Renderer(size, size, backend="torch")
    return shaded_image(r.render(models, obj_ids, R, t, K.expand(R.shape[0], 3, 3)))


def lambert_images(models, obj_ids, R, t, K=K_FULL, size=FULL, supersample: int = 2) -> torch.Tensor:
    """Anti-aliased Lambert-shaded renders (normals from the depth map) over a dark background.

    Unlike :func:`shaded_image` nothing is drawn along the edges: they show only where the shading
    changes, as on a real part.
    """
    B, s = R.shape[0], supersample
    K_hi = K.expand(B, 3, 3).clone()
    K_hi[:, :2] *= s
    K_hi[:, :2, 2] += 0.5 * (s - 1)  # pixel centres stay at integers at the finer grid
    out = Renderer(size * s, size * s, backend="torch").render(models, obj_ids, R, t, K_hi, edges=False)
    z = out.depth[:, 0]
    v, u = torch.meshgrid(torch.arange(size * s, dtype=z.dtype), torch.arange(size * s, dtype=z.dtype), indexing="ij")
    fx, fy, cx, cy = (K_hi[:, i, j, None, None] for i, j in ((0, 0), (1, 1), (0, 2), (1, 2)))
    P = torch.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], dim=1)  # (B, 3, H, W) camera points
    du = P[..., :, 1:] - P[..., :, :-1]
    dv = P[..., 1:, :] - P[..., :-1, :]
    n = torch.cross(du[..., :-1, :], dv[..., :, :-1], dim=1)
    n = torch.nn.functional.pad(n, (0, 1, 0, 1), mode="replicate")
    n = n / n.norm(dim=1, keepdim=True).clamp_min(1e-9)
    light = torch.tensor([0.4, -0.5, -0.77])
    light = (light / light.norm())[None, :, None, None]
    shade = 0.15 + 0.8 * (n * light).sum(1, keepdim=True).abs()
    img = torch.where(out.mask, shade, torch.full_like(shade, 0.05))
    img = torch.nn.functional.avg_pool2d(img, s)
    return img.clamp(0, 1).expand(-1, 3, -1, -1).contiguous()


def refine_batch(models, obj_ids, R, t, R0, t0, crop_size: int = 64, pad: float = 1.5) -> RefineBatch:
    """A RefineBatch as the data module makes it, from renders (crop around the initial pose)."""
    B = R.shape[0]
    ids = torch.as_tensor(obj_ids).long()
    K = K_FULL.expand(B, 3, 3)
    diam = torch.tensor([float(models[int(i)].diameter) for i in ids])
    image = full_images(models, ids, R, t)
    box = crop_box_from_pose(t0, K, diam, pad)
    K_crop = crop_intrinsics(K, box, crop_size)
    crop = crop_and_resize(image, box, crop_size)
    r = Renderer(crop_size, crop_size, backend="torch")
    both = r.render(models, torch.cat([ids, ids]), torch.cat([R0, R]), torch.cat([t0, t]), torch.cat([K_crop, K_crop]))
    fl = optical_flow(both.depth[:B], R0, t0, R, t, K_crop, depth_tgt=both.depth[B:])
    return RefineBatch(
        image=crop,
        K_crop=K_crop,
        box=box,
        K=K.clone(),
        R_init=R0,
        t_init=t0,
        R=R,
        t=t,
        edges_init=both.edges[:B].float(),
        mask_init=both.mask[:B].float(),
        mask_visib=both.mask[B:].float(),
        flow=fl.flow.float(),
        flow_valid=fl.valid.bool(),
        obj_id=ids,
        diameter=diam,
    )


def split_batch(batch: RefineBatch) -> list[RefineBatch]:
    """One-sample RefineBatches (a Dataset's items) from a batch."""
    fields = batch.__dataclass_fields__
    return [RefineBatch(**{k: getattr(batch, k)[i : i + 1] for k in fields}) for i in range(batch.image.shape[0])]


def make_refine_batch(models, obj_id: int, n: int, seed: int, crop_size: int = 64, rot=0.15, xy=4.0, z=15.0) -> RefineBatch:
    """``n`` noisy-start refine samples of one object, rendered as the data module would."""
    gen = torch.Generator().manual_seed(seed)
    R, t = random_poses(n, gen)
    R0, t0 = perturb(R, t, gen, rot=rot, xy=xy, z=z)
    return refine_batch(models, torch.full((n,), obj_id), R, t, R0, t0, crop_size=crop_size)
