"""A contact sheet of what the refiner sees: RGB, mask, depth, sharp edges and edges over RGB, per object.

Run ``python -m kspecpose.render.contact_sheet docs/images/render_contact_sheet.png``
(uses the builtin parts when ``kspecpose.objects.builtin`` is available, else
the sample meshes).
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

from kspecpose.render.renderer import Renderer
from kspecpose.render.rgb import render_rgb
from kspecpose.render.sample_meshes import look_at_rotation

COLUMNS = ("RGB", "mask", "depth", "edges", "edges on RGB")


def _depth_colour(depth: np.ndarray) -> np.ndarray:
    import matplotlib

    out = np.zeros(depth.shape + (3,), dtype=np.float32)
    m = depth > 0
    if m.any():
        lo, hi = depth[m].min(), depth[m].max()
        norm = (depth - lo) / max(hi - lo, 1e-6)
        out[m] = matplotlib.colormaps["viridis"](1.0 - norm[m])[:, :3]
    return out


def object_row(model: Any, size: int = 160, seed: int = 0, edge_width: float = 1.0) -> list[np.ndarray]:
    """The five panels (H, W, 3) float in [0, 1] of one object at a seeded random view."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=3)
    d[2] = abs(d[2]) + 0.3
    R = torch.from_numpy(look_at_rotation(d, up=rng.normal(size=3)))[None]
    f = 2.0 * size
    z = f * float(model.diameter) / (0.65 * size)
    center = np.asarray(model.center, dtype=np.float64)
    t = torch.from_numpy(np.array([0.0, 0.0, z]) - R[0].numpy() @ center)[None]
    K = torch.tensor([[f, 0.0, (size - 1) / 2], [0.0, f, (size - 1) / 2], [0.0, 0.0, 1.0]], dtype=torch.float64)
    models = {int(model.obj_id): model}
    out = Renderer(size, size, edge_width=edge_width).render(models, [model.obj_id], R, t, K)
    rgb = render_rgb(models, [model.obj_id], R, t, K, size, size, seed=seed).image.permute(1, 2, 0).numpy()
    mask = np.repeat(out.mask[0, 0].numpy()[..., None], 3, axis=2).astype(np.float32)
    edges = out.edges[0, 0].numpy()
    overlay = rgb.copy()
    overlay[edges > 0.5] = (0.1, 1.0, 0.2)
    return [rgb, mask, _depth_colour(out.depth[0, 0].numpy()), np.repeat(edges[..., None], 3, axis=2), overlay]


def contact_sheet(models: Mapping[int, Any] | list[Any], size: int = 160, seed: int = 0, pad: int = 4) -> np.ndarray:
    """Grid of :func:`object_row` panels, one row per model, with column titles and row names.

    Returns:
        (H, W, 3) uint8 image.
    """
    from PIL import Image, ImageDraw

    items = list(models.values()) if isinstance(models, Mapping) else list(models)
    rows = [object_row(m, size, seed + i) for i, m in enumerate(items)]
    title_h, label_w = 18, 90
    H = title_h + len(rows) * (size + pad) + pad
    W = label_w + len(COLUMNS) * (size + pad) + pad
    sheet = np.full((H, W, 3), 255, dtype=np.uint8)
    for r, panels in enumerate(rows):
        for c, p in enumerate(panels):
            y, x = title_h + pad + r * (size + pad), label_w + pad + c * (size + pad)
            sheet[y : y + size, x : x + size] = (np.clip(p, 0, 1) * 255).astype(np.uint8)
    img = Image.fromarray(sheet)
    draw = ImageDraw.Draw(img)
    for c, name in enumerate(COLUMNS):
        draw.text((label_w + pad + c * (size + pad) + 4, 3), name, fill=(0, 0, 0))
    for r, m in enumerate(items):
        draw.text((4, title_h + pad + r * (size + pad) + size // 2 - 6), f"{m.obj_id}: {m.name}"[:14], fill=(0, 0, 0))
    return np.asarray(img)


def default_models() -> dict[int, Any]:
    """The builtin parts if that module is present, else two sample meshes."""
    try:
        from kspecpose.objects import builtin_models

        return builtin_models()
    except ImportError:
        from kspecpose.render.sample_meshes import pulley_model, stepped_block_mesh
        from kspecpose.objects import ObjectModel

        return {1: pulley_model(3000), 2: ObjectModel.from_trimesh(stepped_block_mesh(), obj_id=2, name="block")}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("output", help="PNG path")
    parser.add_argument("--size", type=int, default=160)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    from PIL import Image

    Image.fromarray(contact_sheet(default_models(), args.size, args.seed)).save(args.output)
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
