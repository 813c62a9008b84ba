"""Clean grey test images for the matcher: Lambertian shading of a rendered depth map.

Matte shading shows the creases between faces as intensity steps and the silhouette against the
background, with none of the specular clutter: the easy case that template matching must solve.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from kornia.core.check import KORNIA_CHECK_SHAPE
from kornia.geometry.depth import depth_to_normals


def shade_depth(
    depth: torch.Tensor,
    K: torch.Tensor,
    light: tuple[float, float, float] = (-0.4, -0.5, -1.0),
    ambient: float = 0.15,
    background: float = 0.0,
) -> torch.Tensor:
    """Lambertian grey image of a depth map lit by a directional light.

    Args:
        depth: (B, 1, H, W) camera z in mm, 0 where empty (``RenderOutput.depth``).
        K: (B, 3, 3) intrinsics of the depth map.
        light: direction towards the light in the camera frame (x right, y down, z forward).
        ambient: grey level of unlit surfaces; background: grey level where depth is 0.

    Returns:
        (B, 1, H, W) float32 in [0, 1].

    Example:
        >>> K = torch.tensor([[[50., 0., 7.5], [0., 50., 7.5], [0., 0., 1.]]])
        >>> d = torch.zeros(1, 1, 16, 16); d[..., 4:12, 4:12] = 100.0
        >>> img = shade_depth(d, K)
        >>> img.shape, abs(float(img[0, 0, 0, 0])) < 1e-6, bool(img[0, 0, 8, 8] > 0.5)
        (torch.Size([1, 1, 16, 16]), True, True)
    """
    KORNIA_CHECK_SHAPE(depth, ["B", "1", "H", "W"])
    KORNIA_CHECK_SHAPE(K, ["B", "3", "3"])
    on = depth > 0
    # Fill the background with the nearest surface depth scale so that finite differences at the
    # silhouette do not tilt the border normals all the way round.
    z = torch.where(on, depth, depth.amax(dim=(2, 3), keepdim=True))
    n = depth_to_normals(z.float(), K.float())
    n = torch.where(n[:, 2:3] > 0, -n, n)  # face the camera: normals point to -z
    l_dir = F.normalize(torch.tensor(light, dtype=n.dtype, device=n.device), dim=0).view(1, 3, 1, 1)
    lambert = (n * l_dir).sum(1, keepdim=True).clamp(min=0.0)
    img = ambient + (1.0 - ambient) * lambert
    return torch.where(on, img, torch.full_like(img, background)).clamp(0.0, 1.0)


__all__ = ["shade_depth"]
