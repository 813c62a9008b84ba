"""The stages' batches: :class:`RoughBatch`, :class:`RefineBatch`, :class:`DetectionBatch`.

A sample is a batch of one; ``Batch.collate`` concatenates samples and is the DataLoader's ``collate_fn``.

Convention:
    Poses object-to-camera, mm; boxes ``(x1, y1, x2, y2)`` continuous pixels;
    ``K_crop`` is the intrinsics of the ``S x S`` crop (:func:`kspecpose.geometry.crop_intrinsics`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import Any, TypeVar

import torch
from kornia.core.check import KORNIA_CHECK

T = TypeVar("T")


def _concat(cls: type[T], samples: Sequence[T]) -> T:
    KORNIA_CHECK(len(samples) > 0, f"{cls.__name__}.collate: empty list of samples")
    out = {}
    for f in fields(cls):  # type: ignore[arg-type]
        vals = [getattr(s, f.name) for s in samples]
        out[f.name] = [v for vs in vals for v in vs] if isinstance(vals[0], list) else torch.cat(vals, dim=0)
    return cls(**out)


class _BatchOps:
    def to(self: T, device: torch.device | str, non_blocking: bool = False) -> T:
        """A copy with every tensor on ``device``."""

        def move(v: Any) -> Any:
            if torch.is_tensor(v):
                return v.to(device, non_blocking=non_blocking)
            if isinstance(v, list):
                return [move(x) for x in v]
            if isinstance(v, dict):
                return {k: move(x) for k, x in v.items()}
            return v

        return type(self)(**{f.name: move(getattr(self, f.name)) for f in fields(self)})  # type: ignore[arg-type]

    def __len__(self) -> int:
        first = getattr(self, fields(self)[0].name)  # type: ignore[arg-type]
        return len(first)


@dataclass
class RoughBatch(_BatchOps):
    """Rough-stage batch. B = batch size, S = crop size.

    Attributes:
        image: (B, 3, S, S) float RGB crop in [0, 1].
        K_crop: (B, 3, 3) crop intrinsics.
        box: (B, 4) the square crop box in the full image.
        K: (B, 3, 3) full-image intrinsics.
        R, t: (B, 3, 3), (B, 3) mm ground truth.
        R_canon, t_canon: GT after ``canonical_pose(R, t, symmetries)``.
        vp, ipr: (B,) long ``ViewpointBins.encode(R_canon)`` targets.
        offset: (B, 2) (projected ``t_canon`` - box centre) / box side.
        obj_id: (B,) long.
        diameter: (B,) mm.
    """

    image: torch.Tensor
    K_crop: torch.Tensor
    box: torch.Tensor
    K: torch.Tensor
    R: torch.Tensor
    t: torch.Tensor
    R_canon: torch.Tensor
    t_canon: torch.Tensor
    vp: torch.Tensor
    ipr: torch.Tensor
    offset: torch.Tensor
    obj_id: torch.Tensor
    diameter: torch.Tensor

    @staticmethod
    def collate(samples: Sequence["RoughBatch"]) -> "RoughBatch":
        return _concat(RoughBatch, samples)


@dataclass
class RefineBatch(_BatchOps):
    """Refinement batch; the crop is taken around the *initial* pose. B = batch size, S = crop size.

    Attributes:
        image: (B, 3, S, S) RGB crop, box ``refine_crop_box(t_init, K, diameter, pad[, observed])``.
        K_crop: (B, 3, 3); box: (B, 4); K: (B, 3, 3).
        R_init, t_init: (B, 3, 3), (B, 3) noisy initial pose (mm).
        R, t: ground truth.
        edges_init, mask_init: (B, 1, S, S) float, rendered at the initial pose in the crop.
        mask_visib: (B, 1, S, S) float GT visible mask in the crop.
        flow: (B, 2, S, S) pixels, flow_valid: (B, 1, S, S) bool; optical flow from the
            initial render to the GT pose (crop pixels).
        obj_id: (B,) long; diameter: (B,) mm.
    """

    image: torch.Tensor
    K_crop: torch.Tensor
    box: torch.Tensor
    K: torch.Tensor
    R_init: torch.Tensor
    t_init: torch.Tensor
    R: torch.Tensor
    t: torch.Tensor
    edges_init: torch.Tensor
    mask_init: torch.Tensor
    mask_visib: torch.Tensor
    flow: torch.Tensor
    flow_valid: torch.Tensor
    obj_id: torch.Tensor
    diameter: torch.Tensor

    @staticmethod
    def collate(samples: Sequence["RefineBatch"]) -> "RefineBatch":
        return _concat(RefineBatch, samples)


@dataclass
class DetectionBatch(_BatchOps):
    """Detection batch (torchvision detection style).

    Attributes:
        images: B tensors (3, H, W) float in [0, 1].
        targets: B dicts with ``boxes`` (N, 4) float ``(x1, y1, x2, y2)`` and ``labels`` (N,) int64 obj_ids.
    """

    images: list[torch.Tensor]
    targets: list[dict[str, torch.Tensor]]

    @staticmethod
    def collate(samples: Sequence["DetectionBatch"]) -> "DetectionBatch":
        return _concat(DetectionBatch, samples)
