"""Pictures of annotated images: visible masks and boxes over the RGB, and image grids."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from PIL import Image, ImageDraw

from kspecpose.data.bop import SceneImage

# Tableau-like colours, one per object id (cycled).
PALETTE = np.array(
    [[31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189], [140, 86, 75], [227, 119, 194], [188, 189, 34], [23, 190, 207]],
    dtype=np.float32,
)


def overlay_annotations(scene: SceneImage, alpha: float = 0.45, boxes: bool = True, min_visib_fract: float = 0.0) -> np.ndarray:
    """The image with each instance's visible mask tinted by its object id and its visible box drawn.

    Args:
        scene: an annotated image (``masks_visib`` used if set).
        alpha: mask opacity.
        boxes: draw the ``bbox_visib`` boxes and obj_ids.
        min_visib_fract: skip instances less visible than this.

    Returns:
        (H, W, 3) uint8.

    Example:
        >>> import torch
        >>> s = SceneImage(image=torch.zeros(3, 8, 8), K=torch.eye(3), obj_ids=torch.tensor([1]), R=torch.eye(3)[None], t=torch.zeros(1, 3),
        ...                bbox_visib=torch.tensor([[1.5, 1.5, 5.5, 5.5]]), visib_fract=torch.ones(1), masks_visib=torch.ones(1, 8, 8, dtype=torch.bool))
        >>> overlay_annotations(s).shape
        (8, 8, 3)
    """
    img = scene.image.permute(1, 2, 0).clamp(0, 1).numpy().astype(np.float32) * 255.0
    keep = [g for g in range(scene.num_instances) if scene.visib_fract is None or float(scene.visib_fract[g]) >= max(min_visib_fract, 1e-9)]
    if scene.masks_visib is not None:
        for g in keep:
            m = scene.masks_visib[g].numpy()
            img[m] = (1 - alpha) * img[m] + alpha * PALETTE[(int(scene.obj_ids[g]) - 1) % len(PALETTE)]
    out = Image.fromarray(np.clip(img, 0, 255).astype(np.uint8))
    if boxes and scene.bbox_visib is not None:
        draw = ImageDraw.Draw(out)
        for g in keep:
            x1, y1, x2, y2 = (float(v) for v in scene.bbox_visib[g])
            c = tuple(int(v) for v in PALETTE[(int(scene.obj_ids[g]) - 1) % len(PALETTE)])
            draw.rectangle([x1 + 0.5, y1 + 0.5, x2 - 0.5, y2 - 0.5], outline=c, width=max(1, scene.width // 320))
            draw.text((x1 + 2, y1 + 1), str(int(scene.obj_ids[g])), fill=c)
    return np.asarray(out)


def image_grid(images: Sequence[np.ndarray], cols: int, tile_size: tuple[int, int] | None = None) -> np.ndarray:
    """Tile (H, W, 3) uint8 images row by row, resized to ``tile_size = (width, height)`` if given.

    Example:
        >>> image_grid([np.zeros((4, 6, 3), np.uint8)] * 3, cols=2).shape
        (8, 12, 3)
    """
    if not images:
        raise ValueError("image_grid: no images")
    tiles = [Image.fromarray(im) for im in images]
    if tile_size is not None:
        tiles = [t.resize(tile_size, Image.BILINEAR) for t in tiles]
    w, h = tiles[0].size
    rows = (len(tiles) + cols - 1) // cols
    grid = Image.new("RGB", (cols * w, rows * h))
    for k, t in enumerate(tiles):
        grid.paste(t, ((k % cols) * w, (k // cols) * h))
    return np.asarray(grid)
