"""In-memory rough-stage samples for the rough tests: geometry-consistent targets, noise images, no data module."""

from __future__ import annotations

import torch
from scipy.spatial.transform import Rotation

from kspecpose.geometry import ViewpointBins, canonical_pose, crop_intrinsics, project_points, square_box, transform_points
from kspecpose.models.rough_decode import extent_points
from kspecpose.objects import ObjectModel

K_FULL = torch.tensor([[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]])


def random_poses(n: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    R = torch.from_numpy(Rotation.random(n, random_state=seed).as_matrix()).float()
    xy = (torch.rand(n, 2, generator=g) - 0.5) * 80.0
    z = 300.0 + 300.0 * torch.rand(n, 1, generator=g)
    return R, torch.cat([xy, z], dim=1)


def fake_rough_batch(
    model: ObjectModel,
    n: int,
    crop_size: int = 64,
    pad: float = 1.2,
    seed: int = 0,
    bins: ViewpointBins | None = None,
    R: torch.Tensor | None = None,
    t: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """A RoughBatch-like dict built the way the data module builds it (GT tight box, square crop box with pad)."""
    bins = bins or ViewpointBins(64, 60)
    if R is None or t is None:
        R, t = random_poses(n, seed)
    K = K_FULL.expand(n, 3, 3).clone()
    R_c, t_c = canonical_pose(R, t, model.symmetries)
    vp, ipr = bins.encode(R_c)
    uv = project_points(transform_points(R, t, extent_points(model)), K)
    box = square_box(torch.cat([uv.amin(1), uv.amax(1)], dim=1), pad)
    side = (box[:, 2:] - box[:, :2]).amax(dim=1, keepdim=True)
    offset = (project_points(t_c[:, None], K)[:, 0] - 0.5 * (box[:, :2] + box[:, 2:])) / side
    g = torch.Generator().manual_seed(seed + 1)
    return {
        "image": torch.rand(n, 3, crop_size, crop_size, generator=g),
        "K_crop": crop_intrinsics(K, box, crop_size),
        "box": box,
        "K": K,
        "R": R,
        "t": t,
        "R_canon": R_c,
        "t_canon": t_c,
        "vp": vp,
        "ipr": ipr,
        "offset": offset,
        "obj_id": torch.full((n,), model.obj_id, dtype=torch.long),
        "diameter": torch.full((n,), float(model.diameter)),
    }


class FakeRoughDataset(torch.utils.data.Dataset):
    """Samples of :func:`fake_rough_batch` one at a time (default_collate stacks the dicts)."""

    def __init__(self, model: ObjectModel, n: int, crop_size: int = 64, pad: float = 1.2, seed: int = 0) -> None:
        self.batch = fake_rough_batch(model, n, crop_size, pad, seed)

    def __len__(self) -> int:
        return self.batch["image"].shape[0]

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        return {k: v[i] for k, v in self.batch.items()}
