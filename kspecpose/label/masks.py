"""BOP masks and ``scene_gt_info`` rows of labelled parts: rendered silhouettes, occlusion by each other."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from kspecpose.data.bop import mask_bbox_xywh


@dataclass
class InstanceMasks:
    """Masks of N posed parts in one image.

    Attributes:
        masks: (N, H, W) bool whole silhouettes (BOP ``mask/``).
        masks_visib: (N, H, W) bool visible parts (BOP ``mask_visib/``): not hidden by another labelled part.
        gt_info: N ``scene_gt_info.json`` rows (``bbox_obj``, ``bbox_visib``, ``px_count_*``, ``visib_fract``).
    """

    masks: np.ndarray
    masks_visib: np.ndarray
    gt_info: list[dict[str, Any]]


class InstanceMaskRenderer:
    """Renders :class:`InstanceMasks` with the project's :class:`~kspecpose.render.Renderer`.

    Like bop_toolkit, ``px_count_all`` and ``bbox_obj`` count the silhouette beyond the
    image border: parts whose mask touches the border are rendered again on a 3x canvas.

    Args:
        height, width: image size; backend: ``'torch'`` or ``'gl'``.

    Convention:
        Poses are object-to-camera, mm; K is OpenCV (pixel centres at integers).

    Example:
        >>> import trimesh
        >>> from kspecpose.objects import ObjectModel
        >>> cube = {1: ObjectModel.from_trimesh(trimesh.creation.box((20., 20., 20.)), obj_id=1)}
        >>> K = np.array([[40., 0., 15.5], [0., 40., 15.5], [0., 0., 1.]])
        >>> R, t = np.stack([np.eye(3)] * 2), np.array([[0., 0., 100.], [0., 0., 200.]])
        >>> out = InstanceMaskRenderer(32, 32, backend="torch")(cube, [1, 1], R, t, K)
        >>> out.gt_info[1]["px_count_visib"], out.gt_info[0]["visib_fract"]
        (0, 1.0)
    """

    def __init__(self, height: int, width: int, backend: str = "torch") -> None:
        from kspecpose.render import Renderer

        self.height, self.width = int(height), int(width)
        self.renderer = Renderer(self.height, self.width, backend=backend)
        self.big = Renderer(3 * self.height, 3 * self.width, backend=backend)

    def __call__(self, models: Mapping[int, Any], obj_ids: list[int], R: np.ndarray, t: np.ndarray, K: np.ndarray) -> InstanceMasks:
        """Masks of parts ``obj_ids`` (N,) at R (N, 3, 3), t (N, 3) mm seen with K (3, 3)."""
        n, h, w = len(obj_ids), self.height, self.width
        Rt = torch.from_numpy(np.asarray(R, np.float64))
        tt = torch.from_numpy(np.asarray(t, np.float64))
        Kt = torch.from_numpy(np.asarray(K, np.float64))
        out = self.renderer.render(models, obj_ids, Rt, tt, Kt[None].expand(n, 3, 3), edges=False)
        masks = out.mask[:, 0].bool()
        depth = torch.where(masks, out.depth[:, 0].double(), torch.full((n, h, w), float("inf"), dtype=torch.float64))
        visib = masks & (depth <= depth.amin(dim=0)[None])
        masks_np, visib_np = masks.cpu().numpy(), visib.cpu().numpy()
        px_all = [int(m.sum()) for m in masks_np]
        bbox_obj = [mask_bbox_xywh(m) for m in masks_np]
        border = [k for k, m in enumerate(masks_np) if m[0].any() or m[-1].any() or m[:, 0].any() or m[:, -1].any()]
        if border:
            Kb = Kt.clone()
            Kb[0, 2] += w
            Kb[1, 2] += h
            big = self.big.render(models, [obj_ids[k] for k in border], Rt[border], tt[border], Kb[None].expand(len(border), 3, 3), edges=False)
            for j, k in enumerate(border):
                mb = big.mask[j, 0].bool().cpu().numpy()
                px_all[k] = int(mb.sum())
                bbox_obj[k] = mask_bbox_xywh(mb, offset=(-w, -h))
        rows = []
        for k in range(n):
            vis = int(visib_np[k].sum())
            rows.append(
                {
                    "bbox_obj": bbox_obj[k] if vis > 0 else [-1, -1, -1, -1],
                    "bbox_visib": mask_bbox_xywh(visib_np[k]) if vis > 0 else [-1, -1, -1, -1],
                    "px_count_all": px_all[k],
                    # No depth sensor: every in-image silhouette pixel counts as valid.
                    "px_count_valid": int(masks_np[k].sum()),
                    "px_count_visib": vis,
                    "visib_fract": float(vis / px_all[k]) if px_all[k] > 0 else 0.0,
                }
            )
        return InstanceMasks(masks=masks_np, masks_visib=visib_np, gt_info=rows)
