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

import math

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
    b2, on, _ = _edge_blur_squared(image, edges)
    b2 = torch.where(on, b2, torch.full_like(b2, float("nan"))).flatten(1)
    enough = on.flatten(1).sum(1) >= _MIN_EDGE_PIXELS
    out = torch.where(enough, b2.nanmedian(dim=1).values.nan_to_num(0.0).sqrt(), torch.zeros_like(b2[:, 0]))
    return out.to(image.dtype)


def _edge_blur_squared(image: torch.Tensor, edges: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    # Per pixel: the squared blur the gradient ratio implies (B, 1, H, W), where it is read (edge pixels with a
    # gradient), and the gradient's direction (B, 1, H, W), rad.
    from kspecpose.edges.maps import _gaussian_blur, _sobel

    gray = (rgb_to_grayscale(image) if image.shape[1] == 3 else image).float()
    m0 = _gradient_magnitude(gray, _S0)
    gu, gv = _sobel(_gaussian_blur(gray, _S1))
    m1 = torch.sqrt(gu * gu + gv * gv)
    on = (edges > 0.5) & (m1 > 1e-4)
    r2 = (m0 / m1.clamp_min(1e-4)).square()
    # R^2 = (b^2 + s1^2 + c) / (b^2 + s0^2 + c), solved for b^2; a ratio at or below 1 (a line, not a step, or noise)
    # is a very wide blur, and the median decides.
    b2 = ((_S1**2 - r2 * _S0**2) / (r2 - 1.0).clamp_min(1e-3) - _SOBEL_VAR).clamp(0.0, 100.0)
    return b2, on, torch.atan2(gv, gu)


# The largest ratio of a blur's covariance eigenvalues that deblur_round deconvolves as round. On GT-box verification
# crops of the built-in test split it is at most 1.76 for 90 % of the crops of a 2 px defocus and at most 1.95 for only
# 10 % of those of a 9 px motion blur (a session script, docs/accuracy.md session 32).
ROUND_BLUR_RATIO = 2.0
# Orientation bins of the blur's covariance fit, and the edge pixels a bin needs to count.
_COV_BINS = 4
_MIN_BIN_PIXELS = 8


def estimate_blur_covariance(image: torch.Tensor, edges: torch.Tensor) -> torch.Tensor:
    """The blur of each image's edges as a 2 x 2 covariance, px^2: a defocus is round, a motion blur long.

    A step whose gradient points along the unit ``n`` is blurred by the variance ``n^T C n`` of the blur ``C``, so the
    median squared blur of the edge pixels in each of four gradient directions (0, 45, 90 and 135 deg) fixes ``C``'s
    three entries by least squares. With edges in fewer than three of the directions the blur is taken as round, the
    median over all edges (:func:`estimate_blur` squared).

    Args:
        image: (B, 3, H, W) RGB or (B, 1, H, W) grey in [0, 1].
        edges: (B, 1, H, W) the image's edge pixels.

    Returns:
        (B, 2, 2) symmetric positive semi-definite covariances in px^2, axes ``(u, v)``; 0 for an image with fewer
        than 20 edge pixels.

    Example:
        >>> from kornia.filters import gaussian_blur2d
        >>> disc = torch.zeros(1, 1, 96, 96); vv, uu = torch.meshgrid(torch.arange(96.), torch.arange(96.), indexing="ij")
        >>> disc[0, 0] = (((uu - 47.5) ** 2 + (vv - 47.5) ** 2) < 30 ** 2).float()
        >>> soft = gaussian_blur2d(disc, (25, 25), (3.0, 1.0), border_type="replicate")   # wider along u
        >>> from kspecpose.edges import image_edges
        >>> C = estimate_blur_covariance(soft, image_edges(soft, 0.03, 0.06))[0]
        >>> ev = torch.linalg.eigvalsh(C)
        >>> bool(ev[1] > 3 * ev[0]), round(float(ev.sum().sqrt()), 1)   # 3^2 + 1^2 = 10 px^2
        (True, 3.2)
    """
    KORNIA_CHECK_SHAPE(image, ["B", "C", "H", "W"])
    KORNIA_CHECK(image.shape[1] in (1, 3), f"image: expected 1 (grey) or 3 (RGB) channels, got {image.shape[1]}")
    KORNIA_CHECK_SHAPE(edges, ["B", "1", "H", "W"])
    B = image.shape[0]
    b2, on, theta = _edge_blur_squared(image, edges)
    b2, on, theta = b2.flatten(1), on.flatten(1), theta.flatten(1)
    nan = torch.full_like(b2, float("nan"))
    # Gradient directions modulo pi, binned about 0, 45, 90 and 135 deg.
    k = torch.remainder(torch.round(theta / (math.pi / _COV_BINS)).long(), _COV_BINS)
    med, cnt = [], []
    for j in range(_COV_BINS):
        sel = on & (k == j)
        med.append(torch.where(sel, b2, nan).nanmedian(dim=1).values)
        cnt.append(sel.sum(1))
    med, cnt = torch.stack(med, 1), torch.stack(cnt, 1)  # (B, 4)
    ang = torch.arange(_COV_BINS, dtype=torch.float32, device=image.device) * (math.pi / _COV_BINS)
    c, s = torch.cos(ang), torch.sin(ang)
    A = torch.stack([c * c, s * s, 2 * c * s], 1)  # (4, 3): n^T C n = Cuu c^2 + Cvv s^2 + 2 Cuv c s
    used = cnt >= _MIN_BIN_PIXELS
    w = used.float()
    Aw = A[None] * w[..., None]
    sol = torch.linalg.lstsq(Aw, (med.nan_to_num(0.0) * w)[..., None]).solution[..., 0]  # (B, 3)
    C = torch.stack([torch.stack([sol[:, 0], sol[:, 2]], -1), torch.stack([sol[:, 2], sol[:, 1]], -1)], 1)
    # Positive semi-definite: a noisy fit may dip below 0 in its thin direction.
    ev, V = torch.linalg.eigh(C)
    C = V @ torch.diag_embed(ev.clamp_min(0.0)) @ V.transpose(1, 2)
    iso = torch.where(on, b2, nan).nanmedian(dim=1).values.nan_to_num(0.0)
    round_ = torch.eye(2, device=image.device)[None] * iso[:, None, None]
    C = torch.where((used.sum(1) >= 3)[:, None, None], C, round_)
    enough = on.sum(1) >= _MIN_EDGE_PIXELS
    return torch.where(enough[:, None, None], C, torch.zeros_like(C)).reshape(B, 2, 2).to(image.dtype)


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


def deconvolve_gaussian(image: torch.Tensor, sigma: torch.Tensor | float, nsr: float) -> torch.Tensor:
    """Wiener deconvolution of images blurred by Gaussians of known standard deviation (or covariance).

    ``X = conj(H) Y / (|H|^2 + nsr)`` per image with the Gaussian's transfer function ``H`` (real, so
    ``conj(H) = H``), the image reflected past its borders by ``4 sigma + 4`` px first so that the periodic transform
    does not ring at them; clipped to [0, 1].

    Args:
        image: (B, C, H, W) in [0, 1].
        sigma: (B,) or a number, px, a round blur; or (B, 2, 2) covariances in px^2, axes ``(u, v)``, a long one
            (:func:`estimate_blur_covariance`). An image with no blur comes back unchanged.
        nsr: the noise-to-signal power ratio the filter assumes (> 0): smaller restores more of the detail and
            raises more of the noise.

    Returns:
        (B, C, H, W) the deconvolved images.

    Example:
        >>> from kornia.filters import gaussian_blur2d
        >>> step = torch.zeros(1, 1, 48, 48); step[..., 24:] = 1.0
        >>> soft = gaussian_blur2d(step, (17, 17), (2.0, 2.0), border_type="reflect")
        >>> sharp = deconvolve_gaussian(soft, 2.0, 1e-3)
        >>> bool((sharp - step).abs()[..., 8:40].mean() < 0.5 * (soft - step).abs()[..., 8:40].mean())
        True
    """
    KORNIA_CHECK_SHAPE(image, ["B", "C", "H", "W"])
    KORNIA_CHECK(float(nsr) > 0.0, f"nsr: expected a noise-to-signal ratio > 0, got {nsr}")
    B = image.shape[0]
    sig = torch.as_tensor(sigma, dtype=torch.float32, device=image.device)
    if sig.dim() == 3:
        KORNIA_CHECK_SHAPE(sig, ["B", "2", "2"])
        C = sig
    else:
        C = torch.eye(2, device=image.device)[None] * sig.expand(B).clamp_min(0.0).square()[:, None, None]
    KORNIA_CHECK(C.shape[0] == B and bool(torch.isfinite(C).all()), f"sigma: expected {B} finite blurs, got {C.tolist()}")
    largest = torch.linalg.eigvalsh(C).amax(1).clamp_min(0.0).sqrt() if B else torch.zeros(0)
    p = int(4.0 * float(largest.max()) + 4) if B else 4
    p = min(p, image.shape[-2] - 1, image.shape[-1] - 1)
    x = torch.nn.functional.pad(image.float(), (p, p, p, p), mode="reflect")
    H, W = x.shape[-2:]
    fy = torch.fft.fftfreq(H, device=image.device)[:, None]
    fx = torch.fft.rfftfreq(W, device=image.device)[None, :]
    Cb = C.reshape(B, 1, 2, 2, 1, 1)
    quad = Cb[:, :, 0, 0] * fx.square() + 2.0 * Cb[:, :, 0, 1] * fx * fy + Cb[:, :, 1, 1] * fy.square()
    otf = torch.exp(-2.0 * math.pi**2 * quad)
    y = torch.fft.irfft2(torch.fft.rfft2(x) * otf / (otf.square() + float(nsr)), s=(H, W))
    y = y[..., p : H - p, p : W - p].clamp(0.0, 1.0)
    # No blur has otf 1 and still divides by 1 + nsr: return those images as they came.
    return torch.where((largest > 0).reshape(B, 1, 1, 1), y, image.float()).to(image.dtype)


def deblur_round(
    image: torch.Tensor,
    edges: torch.Tensor,
    blur: torch.Tensor,
    scale: torch.Tensor | float,
    reference: float,
    nsr: float,
    max_ratio: float = ROUND_BLUR_RATIO,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Deconvolve the images whose blur is round by the blur beyond a sharp image's.

    A defocus blurs a step the same way whatever its direction, and a Gaussian of the measured blur (its median,
    :func:`estimate_blur`) deconvolves it: edges that a blur of 2 px merged part again. A motion blur is long: its
    covariance (:func:`estimate_blur_covariance`) has one axis more than ``max_ratio`` times the other, a round
    Gaussian would ring across the sharp direction, and those images are left for the gain (:func:`blur_gain`).

    Args:
        image: (B, C, H, W) in [0, 1]; edges: (B, 1, H, W) its edge pixels (where the blur is read).
        blur: (B,) the images' measured blur (:func:`estimate_blur`), px of ``image``.
        scale: (B,) or a number, px of ``image`` per px of its source image.
        reference: the sharp images' blur, px of the source image (subtracted in quadrature).
        nsr: the Wiener filter's noise-to-signal ratio (:func:`deconvolve_gaussian`).
        max_ratio: the largest ratio of the covariance's eigenvalues that counts as round.

    Returns:
        ``(deblurred (B, C, H, W), round (B,) bool)``; the images that are not round come back unchanged.

    Example:
        >>> from kornia.filters import gaussian_blur2d, motion_blur
        >>> disc = torch.zeros(1, 1, 96, 96); vv, uu = torch.meshgrid(torch.arange(96.), torch.arange(96.), indexing="ij")
        >>> disc[0, 0] = 0.2 + 0.6 * (((uu - 47.5) ** 2 + (vv - 47.5) ** 2) < 30 ** 2).float()
        >>> x = torch.cat([gaussian_blur2d(disc, (17, 17), (2.0, 2.0)), motion_blur(disc, 9, 30.0, 0.0)])
        >>> from kspecpose.edges import image_edges
        >>> e = image_edges(x, 0.03, 0.06)
        >>> _, is_round = deblur_round(x, e, estimate_blur(x, e), 1.0, 0.5, 1e-3)
        >>> is_round.tolist()
        [True, False]
    """
    KORNIA_CHECK(float(max_ratio) >= 1.0, f"max_ratio: expected >= 1, got {max_ratio}")
    B = image.shape[0]
    blur = torch.as_tensor(blur, dtype=torch.float32, device=image.device).reshape(B)
    scale = torch.as_tensor(scale, dtype=torch.float32, device=image.device).expand(B)
    ev = torch.linalg.eigvalsh(estimate_blur_covariance(image, edges).float())
    # Below 0.05 px^2 an axis is as sharp as a render: the floor keeps a sharp crop's noise from reading as long.
    is_round = ev[:, 1] <= float(max_ratio) * ev[:, 0].clamp_min(0.05)
    beyond = (blur.square() - (scale * float(reference)).square()).clamp_min(0.0).sqrt()
    out = image.clone()
    if bool(is_round.any()):
        out[is_round] = deconvolve_gaussian(image[is_round], beyond[is_round], nsr)
    return out, is_round


__all__ = [
    "MAX_BLUR_GAIN",
    "MIN_BLUR_GAIN",
    "ROUND_BLUR_RATIO",
    "blur_gain",
    "deblur_round",
    "deconvolve_gaussian",
    "estimate_blur",
    "estimate_blur_covariance",
]
