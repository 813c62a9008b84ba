"""Colour edges: Canny on the colour gradient of an RGB image instead of on its grey level.

On specular metal the side of a part that reflects a bright environment can match its background in brightness
and still differ in hue (a copper-tinted highlight against a grey table). The grey level loses that outline; the
colour gradient (Di Zenzo's structure tensor of the three channels) keeps it. The magnitude is the channels' RMS
gradient along the direction of strongest change, so a grey image (three equal channels) gives the grey Canny's
magnitude and edges, and the thresholds keep their meaning.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from kornia.core.check import KORNIA_CHECK, KORNIA_CHECK_SHAPE
from kornia.filters import gaussian_blur2d, spatial_gradient


def color_gradient(image: torch.Tensor, sigma: float = 1.0, kernel_size: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The colour gradient of a blurred image: its magnitude and the direction of strongest change.

    Per channel the unnormalised Sobel gradient ``(g_u, g_v)`` of the Gaussian-blurred image (kornia Canny's); the
    structure tensor ``J = sum_c g_c g_c^T`` over the channels; the magnitude ``sqrt(lambda_max(J) / C)`` and the
    direction ``theta`` of its leading eigenvector.

    Args:
        image: (B, C, H, W) float image (C = 1 or 3).
        sigma: Gaussian pre-blur, px (0: none).
        kernel_size: blur window; ``None``: about ``6 sigma + 1``, odd.

    Returns:
        magnitude (B, 1, H, W) and theta (B, 1, H, W), the gradient direction ``atan2(n_v, n_u)`` in
        ``(-pi/2, pi/2]`` (a line's normal, modulo pi).

    Convention:
        ``u`` right, ``v`` down. For C = 1 the magnitude is ``|grad|`` and ``theta`` its direction modulo pi.

    Example:
        >>> img = torch.zeros(1, 3, 8, 8); img[:, 0, :, 4:] = 1.0  # a red step: the grey level sees 0.299 of it
        >>> mag, theta = color_gradient(img, sigma=0.0)
        >>> round(float(mag[0, 0, 4, 4]) / 4, 3), round(float(theta[0, 0, 4, 4]), 3)  # 4 = a unit step's Sobel
        (0.577, 0.0)
    """
    KORNIA_CHECK_SHAPE(image, ["B", "C", "H", "W"])
    KORNIA_CHECK(image.is_floating_point(), f"color_gradient: expected a float image, got {image.dtype}")
    x = image
    if sigma > 0:
        k = kernel_size or _kernel(sigma)
        x = gaussian_blur2d(x, (k, k), (sigma, sigma))
    g = spatial_gradient(x, mode="sobel", order=1, normalized=False)  # (B, C, 2, H, W)
    gu, gv = g[:, :, 0], g[:, :, 1]
    j11, j22, j12 = (gu * gu).sum(1, keepdim=True), (gv * gv).sum(1, keepdim=True), (gu * gv).sum(1, keepdim=True)
    half = 0.5 * (j11 - j22)
    lam = 0.5 * (j11 + j22) + torch.sqrt(half * half + j12 * j12)
    theta = 0.5 * torch.atan2(2.0 * j12, j11 - j22)
    return torch.sqrt(lam.clamp_min(0) / image.shape[1]), theta


def color_canny(image: torch.Tensor, low_threshold: float = 0.1, high_threshold: float = 0.2, sigma: float = 1.0) -> torch.Tensor:
    """Canny edges of the colour gradient (:func:`color_gradient`): non-maximum suppression along its direction and
    hysteresis, as kornia's ``canny`` does on the grey gradient (the same thresholds, in the same units).

    Args:
        image: (B, C, H, W) float image in [0, 1] (C = 1 or 3).
        low_threshold, high_threshold: hysteresis thresholds on the magnitude.
        sigma: Gaussian pre-blur, px.

    Returns:
        (B, 1, H, W) edge map in {0, 1}, the image's dtype.

    Example:
        >>> img = torch.full((1, 3, 16, 16), 0.5); img[:, 0, :, 8:] = 0.7; img[:, 2, :, 8:] = 0.2  # one grey level
        >>> int(color_canny(img)[0, 0, :, 7:9].sum()), int(color_canny(img.mean(1, keepdim=True)).sum())
        (16, 0)
    """
    KORNIA_CHECK_SHAPE(image, ["B", "C", "H", "W"])
    KORNIA_CHECK(0 < low_threshold <= high_threshold, f"color_canny: need 0 < low_threshold <= high_threshold, got {low_threshold}, {high_threshold}")
    mag, theta = color_gradient(image, sigma)
    eps = 1e-6
    padded = F.pad(torch.sqrt(mag * mag + eps), (1, 1, 1, 1))
    m = padded[..., 1:-1, 1:-1]
    # kornia's sectors of the gradient direction and its tie rules (strict on the left / upper neighbour).
    sector = (theta * (4 / math.pi)).round().remainder(4)
    is_0, is_2 = sector == 0, sector == 2
    diag = ~(is_0 | is_2)
    same = sector == 1
    keep = (
        (is_0 & (m > padded[..., 1:-1, :-2]) & (m >= padded[..., 1:-1, 2:]))
        | (is_2 & (m > padded[..., :-2, 1:-1]) & (m >= padded[..., 2:, 1:-1]))
        | (diag & same & (m > padded[..., :-2, :-2]) & (m > padded[..., 2:, 2:]))
        | (diag & ~same & (m > padded[..., :-2, 2:]) & (m > padded[..., 2:, :-2]))
    ) & (m > padded[..., :1, :1])
    m = m * keep
    low = (m > low_threshold).to(torch.uint8)
    strong = (m > high_threshold).to(torch.uint8)
    prev = strong ^ 1
    while (prev != strong).any():
        prev = strong
        p = F.pad(strong, (1, 1, 1, 1))
        h = p[..., 1:-1] | p[..., :-2] | p[..., 2:]
        strong = (h[..., 1:-1, :] | h[..., :-2, :] | h[..., 2:, :]) & low
    return strong.to(image.dtype)


def _kernel(sigma: float) -> int:
    # The Gaussian window of every Canny pre-blur here (kornia's canny takes it explicitly).
    return 2 * max(1, int(math.ceil(2.5 * sigma))) + 1
