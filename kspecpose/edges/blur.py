"""How blurred an image's edges are, and the gain that gives a blurred crop the edge contrast of a sharp one.

Canny's thresholds are absolute gradient magnitudes, and a step's peak gradient falls as the blur widens it: a unit
step blurred by a Gaussian of ``s`` px (the camera's blur and Canny's own pre-blur together) peaks at
``1 / (sqrt(2 pi) s)``. The thresholds were measured on crops of sharp renders, so on a softer photo (a lens a little
out of focus, a demosaiced or denoised frame) the inner edges of a small part fall below them first, and with them
the detail that fixes its tilt and depth. Measuring the blur and multiplying the crop by the ratio of the two peak
gradients puts every edge back at the contrast the thresholds were chosen for, as :func:`exposure_gain` does for an
underexposed crop.

The blur is read as Zhuo and Sim read a defocus map (Pattern Recognition 44, 2011): at an edge the gradient
magnitude after a Gaussian pre-blur ``s0`` and after a wider ``s1`` have the ratio
``R = sqrt((b^2 + s1^2) / (b^2 + s0^2))`` for a step of blur ``b``, which does not depend on the step's height, so
``b`` follows from ``R``. The median over a crop's Canny edges is its blur.

Convention:
    Blurs are Gaussian standard deviations in px of the image they are measured on; a crop resized by ``scale``
    (crop px per image px) has its image's blur times ``scale`` plus its resampling's.
"""

from __future__ import annotations

import torch
from kornia.color import rgb_to_grayscale
from kornia.core.check import KORNIA_CHECK, KORNIA_CHECK_SHAPE

# The most a blurred crop's gradients are raised by: about a Gaussian blur of 2.5 px at a crop's own scale, past
# which the inner detail is gone whatever the thresholds, and only noise would be raised.
MAX_BLUR_GAIN = 3.0

# The pre-blurs of the ratio, px, and the variance that the Sobel derivative adds to both (a unit step through a
# Gaussian pre-blur and kornia's normalised Sobel peaks as if blurred by sqrt(s^2 + this); fitted on blurred steps).
_S0, _S1 = 1.0, 2.0
_SOBEL_VAR = 0.5
# Fewer edge pixels than this give no estimate (0: as sharp as the reference, no gain).
_MIN_EDGE_PIXELS = 20
# A smaller gain moves a few edge pixels and costs a second Canny: below it the crop is left as it is. Half of a sharp
# split's crops read a little blurrier than the reference; this keeps three quarters of them untouched.
MIN_BLUR_GAIN = 1.1


def _gradient_magnitude(gray: torch.Tensor, sigma: float) -> torch.Tensor:
    from kspecpose.edges.maps import _gaussian_blur, _sobel

    gu, gv = _sobel(_gaussian_blur(gray, sigma))
    return torch.sqrt(gu * gu + gv * gv)


def estimate_blur(image: torch.Tensor, edges: torch.Tensor) -> torch.Tensor:
    """The median Gaussian blur, px, of each image's edges (the gradient ratio at two pre-blurs).

    Args:
        image: (B, 3, H, W) RGB or (B, 1, H, W) grey in [0, 1].
        edges: (B, 1, H, W) the image's edge pixels (e.g. :func:`~kspecpose.edges.image_edges`), where it is read.

    Returns:
        (B,) blur in px, >= 0; 0 for an image with fewer than 20 edge pixels (nothing to read).

    Convention:
        The blur is what a sharp step would have to be blurred by to look as the image's edges do, in the image's
        own px: a render's anti-aliasing reads about 0.5-0.8 px, and a crop enlarged k times reads k times its image's.

    Example:
        >>> from kornia.filters import gaussian_blur2d
        >>> step = torch.zeros(1, 1, 64, 64); step[..., 32:] = 1.0
        >>> soft = gaussian_blur2d(step, (21, 21), (2.0, 2.0), border_type="replicate")
        >>> edges = torch.zeros_like(step); edges[..., 8:56, 31:33] = 1.0
        >>> abs(float(estimate_blur(soft, edges)[0]) - 2.0) < 0.2
        True
    """
    KORNIA_CHECK_SHAPE(image, ["B", "C", "H", "W"])
    KORNIA_CHECK(image.shape[1] in (1, 3), f"image: expected 1 (grey) or 3 (RGB) channels, got {image.shape[1]}")
    KORNIA_CHECK_SHAPE(edges, ["B", "1", "H", "W"])
    KORNIA_CHECK(edges.shape[0] == image.shape[0] and edges.shape[-2:] == image.shape[-2:],
                 f"edges: expected {(image.shape[0], 1, *image.shape[-2:])} like the image, got {tuple(edges.shape)}")
    gray = (rgb_to_grayscale(image) if image.shape[1] == 3 else image).float()
    m0 = _gradient_magnitude(gray, _S0)
    m1 = _gradient_magnitude(gray, _S1)
    on = (edges > 0.5) & (m1 > 1e-4)
    r2 = (m0 / m1.clamp_min(1e-4)).square()
    # R^2 = (b^2 + s1^2 + c) / (b^2 + s0^2 + c), solved for b^2; a ratio at or below 1 (a line, not a step, or noise)
    # is a very wide blur, and the median decides.
    b2 = (_S1**2 - r2 * _S0**2) / (r2 - 1.0).clamp_min(1e-3) - _SOBEL_VAR
    b2 = torch.where(on, b2.clamp(0.0, 100.0), torch.full_like(b2, float("nan"))).flatten(1)
    enough = on.flatten(1).sum(1) >= _MIN_EDGE_PIXELS
    out = torch.where(enough, b2.nanmedian(dim=1).values.nan_to_num(0.0).sqrt(), torch.zeros_like(b2[:, 0]))
    return out.to(image.dtype)


def blur_gain(
    blur: torch.Tensor,
    scale: torch.Tensor | float,
    reference: float,
    canny_sigma: float = 1.0,
    max_gain: float = MAX_BLUR_GAIN,
) -> torch.Tensor:
    """The gain that gives an edge of a crop blurred by ``blur`` the peak gradient of one blurred by the reference.

    Args:
        blur: (B,) the crops' measured blur (:func:`estimate_blur`), crop px.
        scale: (B,) or a number, crop px per image px (above 1 where a small part's crop is enlarged).
        reference: the blur, image px, of the sharp images the thresholds were measured on; a crop no blurrier than
            the reference at its scale gets gain 1 (0: no gain at all).
        canny_sigma: Canny's pre-blur, crop px.
        max_gain: the largest gain.

    Returns:
        (B, 1, 1, 1) gains in [1, max_gain]; a gain below ``MIN_BLUR_GAIN`` (1.1) is 1.

    Example:
        >>> g = blur_gain(torch.tensor([0.5, 2.0, 4.0]), 2.0, 0.5)
        >>> [round(x, 3) for x in g.flatten().tolist()]
        [1.0, 1.483, 2.646]
    """
    KORNIA_CHECK(float(reference) >= 0.0, f"reference: expected a blur >= 0 px, got {reference}")
    KORNIA_CHECK(float(max_gain) >= 1.0, f"max_gain: expected >= 1, got {max_gain}")
    KORNIA_CHECK(float(canny_sigma) >= 0.0, f"canny_sigma: expected >= 0 px, got {canny_sigma}")
    blur = torch.as_tensor(blur)
    KORNIA_CHECK(blur.dim() == 1, f"blur: expected (B,), got {tuple(blur.shape)}")
    if float(reference) <= 0.0:
        return torch.ones(blur.shape[0], 1, 1, 1, dtype=blur.dtype, device=blur.device)
    scale = torch.as_tensor(scale, dtype=blur.dtype, device=blur.device).expand_as(blur)
    KORNIA_CHECK(bool((scale > 0).all()) and bool(torch.isfinite(scale).all()), "scale: expected crop px per image px > 0")
    c2 = float(canny_sigma) ** 2 + _SOBEL_VAR
    ref = (scale * float(reference)).square()
    gain = torch.sqrt((blur.square() + c2) / (ref + c2))
    gain = torch.where(gain < MIN_BLUR_GAIN, torch.ones_like(gain), gain)
    return gain.clamp(1.0, float(max_gain)).reshape(-1, 1, 1, 1)


__all__ = ["MAX_BLUR_GAIN", "MIN_BLUR_GAIN", "blur_gain", "estimate_blur"]
