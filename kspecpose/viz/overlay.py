"""Overlay of estimated poses on an image: visible sharp edges and object axes."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from PIL import Image, ImageDraw

from kspecpose.geometry import project_points, transform_points

_COLOURS = [(0, 255, 0), (255, 80, 0), (0, 180, 255), (255, 0, 200), (255, 230, 0), (120, 255, 200)]


def draw_pose_overlay(
    image: np.ndarray,
    K: torch.Tensor,
    estimates: Sequence[Any],
    models: Mapping[int, Any],
    render_backend: str = "torch",
    axis_frac: float = 0.5,
) -> np.ndarray:
    """Draw each estimate's rendered visible sharp edges and its x/y/z axes (red/green/blue).

    Args:
        image: H x W x 3 uint8.
        K: (3, 3) intrinsics.
        estimates: objects with ``obj_id``, ``R (3,3)``, ``t (3,)`` (e.g. :class:`~kspecpose.pipeline.PoseEstimate`).
        models: ``obj_id -> ObjectModel``.
        axis_frac: axis length as a fraction of the diameter.

    Returns:
        H x W x 3 uint8 picture.
    """
    from kspecpose.render import Renderer

    out = image.copy()
    H, W = out.shape[:2]
    if estimates:
        renderer = Renderer(H, W, backend=render_backend)
        R = torch.stack([e.R.float() for e in estimates])
        t = torch.stack([e.t.float() for e in estimates])
        ids = [int(e.obj_id) for e in estimates]
        Kb = K.float()[None].expand(len(estimates), 3, 3)
        visible = t[:, 2] > 0
        if bool(visible.any()):
            r = renderer.render(models, [i for i, v in zip(ids, visible.tolist()) if v], R[visible], t[visible], Kb[visible])
            for j, k in enumerate(visible.nonzero().flatten().tolist()):
                e = r.edges[j, 0].numpy() > 0.5
                out[e] = _COLOURS[k % len(_COLOURS)]
    pil = Image.fromarray(out)
    draw = ImageDraw.Draw(pil)
    for e in estimates:
        if float(e.t[2]) <= 0:
            continue
        L = axis_frac * float(models[int(e.obj_id)].diameter)
        pts = torch.tensor([[0.0, 0.0, 0.0], [L, 0.0, 0.0], [0.0, L, 0.0], [0.0, 0.0, L]])
        uv = project_points(transform_points(e.R.float()[None], e.t.float()[None], pts), K.float()[None])[0].tolist()
        for end, colour in zip(uv[1:], [(255, 0, 0), (0, 255, 0), (0, 0, 255)]):
            draw.line([tuple(uv[0]), tuple(end)], fill=colour, width=2)
        x1, y1, x2, y2 = [float(v) for v in e.box.tolist()] if getattr(e, "box", None) is not None and e.box.numel() == 4 else (0, 0, 0, 0)
        if x2 > x1:
            draw.rectangle([x1, y1, x2, y2], outline=(255, 255, 255), width=1)
    return np.asarray(pil)
