"""Image edges, edge orientations, orientation-split distance transforms and their lookups: the one home
of edge maps, used by the template matcher, the edge-alignment refiner and the pose verifier.

Templates (rendered edge lines), renders and images (Canny edges) get their orientations from the same
function, :func:`edge_orientation`, so every side of a chamfer score measures angles the same way.
Orientations are taken modulo pi: on specular metal the contrast of an edge flips with the
reflected environment, so only the line's direction carries information, not its polarity.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import torch
import torch.nn.functional as F
from kornia.color import rgb_to_grayscale
from kornia.contrib import distance_transform
from kornia.core.check import KORNIA_CHECK, KORNIA_CHECK_SHAPE
from kornia.filters import canny, gaussian_blur2d, spatial_gradient

from kspecpose.edges.color import _kernel, color_canny, color_gradient


# Up to this side a blur runs as two matrix products; above it, kornia's convolution is the cheaper of the two.
_BANDED_MAX_SIDE = 512


@functools.lru_cache(maxsize=16)
def _taps(sigma: float, ksize: int) -> torch.Tensor:
    # (ksize,) float64 kornia's normalised 1-D Gaussian.
    r = ksize // 2
    k = torch.exp(-(torch.arange(-r, r + 1, dtype=torch.float64) ** 2) / (2.0 * sigma**2))
    return k / k.sum()


@functools.lru_cache(maxsize=64)
def _blur_matrix(n: int, sigma: float, ksize: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    # (n, n) banded matrix of kornia's 1-D Gaussian (window ksize), with replicate borders folded into the edge columns.
    r = ksize // 2
    k = _taps(sigma, ksize)
    rows = torch.arange(n).repeat_interleave(ksize)
    cols = (torch.arange(n)[:, None] + torch.arange(-r, r + 1)[None]).clamp(0, n - 1).reshape(-1)
    M = torch.zeros(n, n, dtype=torch.float64).index_put_((rows, cols), k.repeat(n), accumulate=True)
    return M.to(dtype=dtype, device=device)


def _gaussian_blur(x: torch.Tensor, sigma: float) -> torch.Tensor:
    """kornia's ``gaussian_blur2d(x, (k, k), (sigma, sigma), border_type="replicate")`` with ``k = _kernel(sigma)``.

    On crops the separable blur is computed as ``M_H x M_W^T`` with banded matrices: the same sums (to float
    rounding, about 1e-7), about 8x faster on a CPU than kornia's per-channel convolutions, which were a quarter of
    the training-free cascade's time (BENCHMARKS.md, session 16).
    """
    ksize = _kernel(sigma)
    H, W = x.shape[-2:]
    if max(H, W) > _BANDED_MAX_SIDE:
        return gaussian_blur2d(x, (ksize, ksize), (sigma, sigma), border_type="replicate")
    MH = _blur_matrix(H, float(sigma), ksize, x.dtype, x.device)
    MW = MH if W == H else _blur_matrix(W, float(sigma), ksize, x.dtype, x.device)
    return MH @ (x @ MW.T)


def _sobel(y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    # kornia's spatial_gradient(y, "sobel", normalized=True) with replicate borders, as shifted sums: the same
    # numbers to float rounding, without a convolution (which took as long as the two blurs of the structure tensor).
    p = F.pad(y, (1, 1, 1, 1), mode="replicate")
    sv = p[..., :-2, :] + 2.0 * p[..., 1:-1, :] + p[..., 2:, :]
    su = p[..., :, :-2] + 2.0 * p[..., :, 1:-1] + p[..., :, 2:]
    return (sv[..., 2:] - sv[..., :-2]) * 0.125, (su[..., 2:, :] - su[..., :-2, :]) * 0.125


def edge_orientation(
    edges: torch.Tensor, sigma: float = 1.0, rho: float = 1.5, where: torch.Tensor | None = None
) -> torch.Tensor:
    """Normal direction of edge lines from the structure tensor of an edge map, modulo pi.

    The map is blurred (``sigma``), its Sobel gradients' outer products averaged (``rho``), and the
    dominant eigenvector taken: across a line that is the line's normal, whichever side is brighter.

    Args:
        edges: (B, 1, H, W) edge map (binary or soft, any polarity).
        sigma: pre-blur in px, so that 1 px lines have a gradient.
        rho: integration scale of the structure tensor in px.
        where: (B, 1, H, W) bool, the pixels whose angle is wanted (usually the edge pixels), or ``None`` for
            all. The structure tensor's blur down the columns is then summed at those pixels only (the same
            numbers to float rounding, 1.3-2x faster on maps where they are a few % of the pixels, as edges
            are); the angle is 0 elsewhere.

    Returns:
        (B, 1, H, W) angle ``atan2(n_v, n_u)`` of the line normal in ``[0, pi)``, pixel axes
        ``u`` right, ``v`` down (meaningless off the lines).

    Example:
        >>> e = torch.zeros(1, 1, 9, 9); e[..., 4] = 1.0  # a vertical line: normal along u
        >>> theta = edge_orientation(e)[0, 0, 4, 4]  # 0 or pi, the same direction modulo pi
        >>> round(float(torch.cos(2 * theta)), 4)
        1.0
        >>> at = edge_orientation(e, where=e > 0.5)  # only on the line
        >>> round(float(torch.cos(2 * at[0, 0, 4, 4])), 4), float(at[0, 0, 4, 0])
        (1.0, 0.0)
    """
    KORNIA_CHECK_SHAPE(edges, ["B", "1", "H", "W"])
    x = edges.float()
    if where is not None:
        KORNIA_CHECK(where.shape == edges.shape and where.dtype == torch.bool,
                     f"edge_orientation: where must be a bool tensor of shape {tuple(edges.shape)}, got {where.dtype} {tuple(where.shape)}")
    if sigma > 0:
        x = _gaussian_blur(x, sigma)
    if where is None:
        g = spatial_gradient(x, mode="sobel", order=1)  # (B, 1, 2, H, W): d/du, d/dv
        gu, gv = g[:, :, 0], g[:, :, 1]
        J = torch.cat([gu * gu, gu * gv, gv * gv], dim=1)
        if rho > 0:
            J = _gaussian_blur(J, rho)
        theta = 0.5 * torch.atan2(2.0 * J[:, 1:2], J[:, 0:1] - J[:, 2:3])
        return torch.remainder(theta, math.pi)
    B, _, H, W = x.shape
    if max(H, W) > _BANDED_MAX_SIDE:
        return torch.where(where, edge_orientation(edges, sigma, rho), torch.zeros_like(x))
    gu, gv = _sobel(x)
    out = torch.zeros_like(x)
    b, _, v, u = where.nonzero(as_tuple=True)
    if b.numel() == 0:
        return out
    J = torch.cat([gu * gu, gu * gv, gv * gv], dim=1)  # (B, 3, H, W)
    if rho > 0:
        # The blur along u over the whole map (one matrix product, as the dense blur's first half), then along v
        # only at the wanted pixels: a window of rows each, replicate borders as the blur's.
        ksize = _kernel(rho)
        k = _taps(float(rho), ksize).to(dtype=x.dtype, device=x.device)
        r = ksize // 2
        J = J @ _blur_matrix(W, float(rho), ksize, x.dtype, x.device).T
        rows = (v[:, None] + torch.arange(-r, r + 1, device=x.device)).clamp(0, H - 1)  # (n, k)
        flat = (b[:, None] * H + rows) * W + u[:, None]
        Jn = J.permute(0, 2, 3, 1).reshape(-1, 3).index_select(0, flat.reshape(-1)).reshape(-1, ksize, 3)
        Jn = torch.einsum("nkc,k->nc", Jn, k)
    else:
        Jn = J[b, :, v, u]
    out[b, 0, v, u] = torch.remainder(0.5 * torch.atan2(2.0 * Jn[:, 1], Jn[:, 0] - Jn[:, 2]), math.pi)
    return out


# The most an underexposed image is brightened by before its edges are found: a frame at a quarter of its exposure
# still reads as a well-exposed one, while the noise of a nearly black crop is not raised into edges.
MAX_EXPOSURE_GAIN = 4.0


def exposure_gain(image: torch.Tensor, min_brightness: float, max_gain: float = MAX_EXPOSURE_GAIN) -> torch.Tensor:
    """The gain that lifts each image's bright end (its 99th-percentile grey level) to ``min_brightness``.

    Canny's thresholds are absolute gradient magnitudes, and every gradient scales with the exposure: at a third of
    the exposure most of an outline falls below them. Lifting a dark image to a brightness floor before Canny makes
    the edges of an underexposed frame those of a well-exposed one; an image already as bright is left as it is (gain 1),
    so the thresholds keep the meaning they were measured with.

    Args:
        image: (B, C, H, W) in [0, 1].
        min_brightness: the floor of the 99th-percentile grey level (0: no gain).
        max_gain: the largest gain.

    Returns:
        (B, 1, 1, 1) gains in [1, max_gain].

    Example:
        >>> img = torch.full((2, 1, 8, 8), 0.2); img[1] = 0.9
        >>> [round(g, 4) for g in exposure_gain(img, 0.6).flatten().tolist()]
        [3.0, 1.0]
    """
    KORNIA_CHECK_SHAPE(image, ["B", "C", "H", "W"])
    KORNIA_CHECK(0.0 <= float(min_brightness) <= 1.0, f"min_brightness: expected a grey level in [0, 1], got {min_brightness}")
    KORNIA_CHECK(float(max_gain) >= 1.0, f"max_gain: expected >= 1, got {max_gain}")
    if float(min_brightness) <= 0.0:
        return image.new_ones(image.shape[0], 1, 1, 1)
    gray = rgb_to_grayscale(image) if image.shape[1] == 3 else image.mean(1, keepdim=True)
    bright = torch.quantile(gray.flatten(1).float(), 0.99, dim=1).to(image.dtype)
    gain = float(min_brightness) / bright.clamp_min(1e-6)
    return gain.clamp(1.0, float(max_gain)).reshape(-1, 1, 1, 1)


def image_edges(
    image: torch.Tensor,
    low_threshold: float = 0.1,
    high_threshold: float = 0.2,
    sigma: float = 1.0,
    color: bool = False,
    min_brightness: float = 0.0,
    blur_reference: float = 0.0,
    scale: torch.Tensor | float | None = None,
    deblur_nsr: float = 0.0,
) -> torch.Tensor:
    """Binary Canny edges of an image (kornia), on its grey level or on its colour gradient.

    Args:
        image: (B, 3, H, W) RGB or (B, 1, H, W) grey, float in [0, 1].
        low_threshold, high_threshold: hysteresis thresholds on the gradient magnitude.
        sigma: Gaussian pre-blur in px.
        color: Canny on the RGB colour gradient (:func:`~kspecpose.edges.color.color_canny`: outlines that differ in
            hue but not in brightness) instead of the grey level; the same as grey for a grey image.
        min_brightness: an image whose 99th-percentile grey level is below this is brightened to it first
            (:func:`exposure_gain`, at most ``MAX_EXPOSURE_GAIN`` times), so that an underexposed photo gives the
            edges of a well-exposed one; 0 leaves every image as it is.
        blur_reference: an image whose edges are blurrier (:func:`~kspecpose.edges.blur.estimate_blur`) than a sharp
            one's of this blur, px of the source image, has its gradients raised to a sharp edge's peak
            (:func:`~kspecpose.edges.blur.blur_gain`) and its edges found again, so that a soft photo keeps the inner
            edges a sharp render shows; an image no blurrier keeps its first edges exactly. 0 (or ``scale`` None): off.
        scale: (B,) or a number, px of ``image`` per px of its source image (a crop enlarged k times: k).
        deblur_nsr: with ``blur_reference``, an image whose blur is round (a defocus, not a motion:
            :func:`~kspecpose.edges.blur.deblur_round`) is deconvolved by the blur beyond the reference (a Wiener filter
            of this noise-to-signal ratio) instead of having its gradients raised, which separates the nearby edges that
            a wide blur merges; a long blur keeps the gain. 0: the gain for every blurred image.

    Returns:
        (B, 1, H, W) float edge map in {0, 1}.

    Example:
        >>> img = torch.zeros(1, 1, 16, 16); img[..., 8:] = 1.0
        >>> e = image_edges(img)
        >>> e.shape, bool(e[0, 0, :, 8].all()), int(e.sum())
        (torch.Size([1, 1, 16, 16]), True, 16)
    """
    KORNIA_CHECK_SHAPE(image, ["B", "C", "H", "W"])
    KORNIA_CHECK(image.shape[1] in (1, 3), f"image: expected 1 (grey) or 3 (RGB) channels, got {image.shape[1]}")
    KORNIA_CHECK(image.is_floating_point(), f"image: expected a float image in [0, 1], got {image.dtype}")
    KORNIA_CHECK(float(deblur_nsr) >= 0.0, f"deblur_nsr: expected a noise-to-signal ratio >= 0 (0: off), got {deblur_nsr}")
    if float(min_brightness) > 0.0:
        image = image * exposure_gain(image, min_brightness)
    edges = _canny(image, low_threshold, high_threshold, sigma, color)
    if float(blur_reference) > 0.0 and scale is not None:
        from kspecpose.edges.blur import blur_gain, estimate_blur

        blur = estimate_blur(image, edges)
        # A crop blurred past its thresholds has too few edges to read its blur from: read it at a third of them.
        faint = blur <= 0.0
        if bool(faint.any()):
            blur[faint] = estimate_blur(image[faint], _canny(image[faint], low_threshold / 3.0, high_threshold / 3.0, sigma, color))
        gain = blur_gain(blur, scale, float(blur_reference), sigma).to(image.dtype)
        soft = gain.flatten() > 1.0
        if bool(soft.any()):
            edges = edges.clone()
            idx = soft.nonzero().flatten()
            if float(deblur_nsr) > 0.0:
                from kspecpose.edges.blur import deblur_round

                sharp, is_round = deblur_round(image[idx], edges[idx], blur[idx], torch.as_tensor(scale, dtype=blur.dtype, device=blur.device).expand_as(blur)[idx],
                                               float(blur_reference), float(deblur_nsr))
                if bool(is_round.any()):
                    edges[idx[is_round]] = _canny(sharp[is_round], low_threshold, high_threshold, sigma, color)
                idx = idx[~is_round]
            if len(idx):
                edges[idx] = _canny(image[idx] * gain[idx], low_threshold, high_threshold, sigma, color)
    return edges


def _canny(image: torch.Tensor, low: float, high: float, sigma: float, color: bool) -> torch.Tensor:
    if color:
        return color_canny(image, low, high, sigma)
    gray = rgb_to_grayscale(image) if image.shape[1] == 3 else image
    k = _kernel(sigma)
    _, edges = canny(gray, low, high, kernel_size=(k, k), sigma=(sigma, sigma))
    return (edges > 0).to(image.dtype)


def subpixel_edge_offsets(image: torch.Tensor, edges: torch.Tensor, sigma: float = 1.0, color: bool = False) -> torch.Tensor:
    """Sub-pixel position of each edge pixel's edge, as an offset from the pixel centre along the gradient.

    The gradient magnitude of the blurred grey image (Canny's own) is read at the pixel and one pixel either
    side along the gradient; the vertex of the parabola through the three gives the edge's position, within
    half a pixel. Without it a step edge lands on whichever of its two pixels Canny keeps, so the edge
    moves by half a pixel with the contrast's polarity, which a depth fit reads as a 1 % scale error at 100 px.

    Args:
        image: (B, 3, H, W) RGB or (B, 1, H, W) grey in [0, 1]; edges: (B, 1, H, W) its edge map.
        sigma: the Canny pre-blur, px.
        color: read the colour gradient's magnitude and direction (:func:`~kspecpose.edges.color.color_gradient`,
            for edges of ``image_edges(..., color=True)``) instead of the grey level's.

    Returns:
        (B, 2, H, W) offsets ``(du, dv)`` in px, zero off the edges.

    Example:
        >>> img = torch.zeros(1, 1, 16, 16); img[..., 8:] = 1.0   # the step lies at u = 7.5
        >>> e = image_edges(img)
        >>> off = subpixel_edge_offsets(img, e)
        >>> u = torch.arange(16.)[None, None, None].expand(1, 1, 16, 16) + off[:, :1]
        >>> round(float(u[e > 0.5].mean()), 2)
        7.5
    """
    KORNIA_CHECK_SHAPE(image, ["B", "C", "H", "W"])
    KORNIA_CHECK_SHAPE(edges, ["B", "1", "H", "W"])
    if color:
        mag, theta = color_gradient(image.float(), sigma)
        n = torch.cat([torch.cos(theta), torch.sin(theta)], dim=1)  # the parabola's vertex is the same either way along it
    else:
        gray = rgb_to_grayscale(image) if image.shape[1] == 3 else image[:, :1]
        k = _kernel(sigma)
        g = spatial_gradient(gaussian_blur2d(gray.float(), (k, k), (sigma, sigma)), mode="sobel", order=1)[:, 0]  # (B, 2, H, W)
        mag = g.norm(dim=1, keepdim=True)
        n = g / mag.clamp_min(1e-12)
    B, _, H, W = mag.shape
    vv, uu = torch.meshgrid(torch.arange(H, dtype=mag.dtype), torch.arange(W, dtype=mag.dtype), indexing="ij")

    def at(sign: float) -> torch.Tensor:
        u = uu[None] + sign * n[:, 0]
        v = vv[None] + sign * n[:, 1]
        grid = torch.stack([2 * u / max(W - 1, 1) - 1, 2 * v / max(H - 1, 1) - 1], dim=-1)
        return F.grid_sample(mag, grid, mode="bilinear", padding_mode="border", align_corners=True)

    m0, mm, mp = mag, at(-1.0), at(1.0)
    curv = mm - 2 * m0 + mp
    # Vertex of the parabola through (-1, mm), (0, m0), (1, mp); only at a peak (negative curvature).
    delta = torch.where(curv < -1e-9, 0.5 * (mm - mp) / curv.clamp(max=-1e-9), torch.zeros_like(m0)).clamp(-0.5, 0.5)
    return torch.where(edges > 0.5, delta, torch.zeros_like(delta)) * n


def orientation_channel(theta: torch.Tensor, n_orientations: int) -> torch.Tensor:
    """Index of the orientation channel whose centre ``c * pi / n`` is nearest to ``theta`` (mod pi)."""
    step = math.pi / n_orientations
    return torch.remainder(torch.round(theta / step).long(), n_orientations)


def _channel_membership(theta: torch.Tensor, n: int) -> torch.Tensor:
    # (...) angles -> (..., n) bool: channel c holds the angles within one channel width of its centre c * pi / n, so
    # each angle lands in its two nearest channels.
    step = math.pi / n
    centres = torch.arange(n, device=theta.device, dtype=theta.dtype) * step
    diff = torch.remainder(theta[..., None] - centres + 0.5 * math.pi, math.pi) - 0.5 * math.pi
    return diff.abs() <= step * (1.0 + 1e-4)


def _orientation_channels(on: torch.Tensor, theta: torch.Tensor | None, n: int) -> torch.Tensor:
    # (B, 1, H, W) bool edge pixels -> (B, n, H, W) bool, each pixel in the channels of _channel_membership. Only the
    # edge pixels' angles are compared: edges are a few % of a map, and the dense comparison was most of the time.
    if n == 1:
        return on
    out = torch.zeros((on.shape[0], n) + tuple(on.shape[2:]), dtype=torch.bool, device=on.device)
    b, _, v, u = on.nonzero(as_tuple=True)
    e, c = _channel_membership(theta[b, 0, v, u], n).nonzero(as_tuple=True)
    out[b[e], c, v[e], u[e]] = True
    return out


def binary_dilation(mask: torch.Tensor, radius: int) -> torch.Tensor:
    """True where any pixel of the ``(2 radius + 1)``-square around a pixel (inside the map) is True.

    The same as ``F.max_pool2d(mask.float(), 2 * radius + 1, 1, radius) > 0.5``, as shifted ORs of bytes in two
    passes: CPU max pooling of float maps was a tenth of the training-free cascade's time.

    Args:
        mask: (B, C, H, W) bool; radius: >= 0 px.

    Returns:
        (B, C, H, W) bool.

    Example:
        >>> m = torch.zeros(1, 1, 5, 5, dtype=torch.bool); m[0, 0, 0, 2] = True
        >>> binary_dilation(m, 1)[0, 0].int().tolist()[:3]
        [[0, 1, 1, 1, 0], [0, 1, 1, 1, 0], [0, 0, 0, 0, 0]]
    """
    KORNIA_CHECK_SHAPE(mask, ["B", "C", "H", "W"])
    KORNIA_CHECK(mask.dtype == torch.bool, f"binary_dilation: expected a bool mask, got {mask.dtype}")
    KORNIA_CHECK(int(radius) >= 0, f"binary_dilation: radius must be >= 0, got {radius}")
    out = mask
    for dim in (-1, -2):
        L = out.shape[dim]
        acc = out.clone()
        for s in range(1, min(int(radius), L - 1) + 1):
            ahead = acc.narrow(dim, s, L - s)
            ahead |= out.narrow(dim, 0, L - s)
            behind = acc.narrow(dim, 0, L - s)
            behind |= out.narrow(dim, s, L - s)
        out = acc
    return out


def oriented_distance_maps(
    edges: torch.Tensor,
    theta: torch.Tensor | None = None,
    n_orientations: int = 8,
    empty_distance: float | None = None,
    offsets: torch.Tensor | None = None,
) -> torch.Tensor:
    """Distance transforms of the edge pixels split by orientation (directional chamfer maps).

    Channel ``c`` holds the distance to the nearest edge pixel whose orientation lies within one
    channel width (``pi / n_orientations``) of the channel centre ``c * pi / n_orientations``, so a
    template point read in its nearest channel accepts image edges up to 1.5 channel widths off
    its own orientation. Distances are exact Euclidean: scipy's ``distance_transform_edt`` on the CPU
    (measured 70x faster than kornia's iterative ``distance_transform`` for 8 x 160 x 160 maps on 2 cores,
    where the kornia one took most of a match), kornia's on other devices.

    Args:
        edges: (B, 1, H, W) binary edge map.
        theta: (B, 1, H, W) edge normal angles in ``[0, pi)``; ``None``: :func:`edge_orientation` of ``edges``.
        n_orientations: number of orientation channels (>= 1; 1 = plain chamfer).
        empty_distance: distance written into channels with no edge pixel at all (kornia returns
            zeros there, which would read as a perfect match); default ``H + W``.
        offsets: (B, 2, H, W) sub-pixel edge positions (:func:`subpixel_edge_offsets`): then each pixel
            holds its distance to the nearest edge's sub-pixel line element (the tangent line, within half
            a pixel along it) instead of to the edge pixel's centre (CPU only; ignored elsewhere).

    Returns:
        (B, n_orientations, H, W) distances in px.

    Example:
        >>> e = torch.zeros(1, 1, 9, 9); e[..., 4] = 1.0
        >>> d = oriented_distance_maps(e, edge_orientation(e), 4)
        >>> round(float(d[0, 0, 4, 1]), 3), round(float(d[0, 2, 4, 1]), 3)  # a normal-along-u line lives in channel 0
        (3.0, 18.0)
    """
    KORNIA_CHECK_SHAPE(edges, ["B", "1", "H", "W"])
    if theta is not None:
        KORNIA_CHECK_SHAPE(theta, ["B", "1", "H", "W"])
    KORNIA_CHECK(int(n_orientations) >= 1, f"n_orientations must be >= 1, got {n_orientations}")
    n = int(n_orientations)
    H, W = edges.shape[-2:]
    on = edges > 0.5
    if n > 1 and theta is None:
        theta = edge_orientation(on.float(), where=on)
    channels = _orientation_channels(on, theta, n).float()
    if offsets is not None:
        KORNIA_CHECK_SHAPE(offsets, ["B", "2", "H", "W"])
        if theta is None:
            theta = edge_orientation(on.float(), where=on)
    dist = _distance_transform(channels, offsets, theta if offsets is not None else None)
    empty = channels.flatten(2).amax(dim=2) == 0  # (B, n)
    fill = float(H + W) if empty_distance is None else float(empty_distance)
    return torch.where(empty[..., None, None], torch.full_like(dist, fill), dist)


def oriented_distance_at(
    edges: torch.Tensor,
    theta: torch.Tensor,
    query: torch.Tensor,
    query_theta: torch.Tensor,
    n_orientations: int = 8,
    max_distance: float = 3.0,
) -> torch.Tensor:
    """:func:`oriented_distance_maps` read at a few query pixels, searched only up to ``max_distance``.

    Equal to reading ``oriented_distance_maps(edges, theta, n_orientations)`` in each query's own orientation
    channel (:func:`orientation_channel` of ``query_theta``) wherever that distance is at most ``max_distance``;
    farther (or with no edge of that orientation) it reads ``H + W``. A score that stops counting edges beyond a
    few px needs no whole distance transform: the verifier reads the model edges of 34 hypotheses this way in
    a tenth of the time of 34 x 8 scipy transforms.

    Args:
        edges: (B, 1, H, W) binary edge map; theta: (B, 1, H, W) its normal angles in ``[0, pi)``.
        query: (B, 1, H, W) bool pixels to read; query_theta: (B, 1, H, W) their normal angles.
        n_orientations: orientation channels; max_distance: search radius in px.

    Returns:
        (B, 1, H, W) distances in px at the query pixels, 0 elsewhere.

    Example:
        >>> e = torch.zeros(1, 1, 9, 9); e[..., 4] = 1.0
        >>> q = torch.zeros(1, 1, 9, 9, dtype=torch.bool); q[0, 0, 4, 2] = q[0, 0, 4, 8] = True
        >>> d = oriented_distance_at(e, edge_orientation(e), q, torch.zeros(1, 1, 9, 9), 4, 3.0)
        >>> round(float(d[0, 0, 4, 2]), 3), round(float(d[0, 0, 4, 8]), 3)  # 2 px; 4 px is beyond the search
        (2.0, 18.0)
    """
    KORNIA_CHECK_SHAPE(edges, ["B", "1", "H", "W"])
    for name, x in (("theta", theta), ("query", query), ("query_theta", query_theta)):
        KORNIA_CHECK(x.shape == edges.shape, f"oriented_distance_at: {name} must have the shape {tuple(edges.shape)}, got {tuple(x.shape)}")
    KORNIA_CHECK(int(n_orientations) >= 1 and float(max_distance) >= 0, "oriented_distance_at: n_orientations >= 1, max_distance >= 0")
    n = int(n_orientations)
    B, _, H, W = edges.shape
    channels = _orientation_channels(edges > 0.5, theta, n)
    r = math.floor(float(max_distance))
    dy, dx = torch.meshgrid(torch.arange(-r, r + 1), torch.arange(-r, r + 1), indexing="ij")
    dy, dx = dy.flatten(), dx.flatten()
    delta = torch.sqrt((dy * dy + dx * dx).to(torch.float32))
    inside = delta <= float(max_distance) + 1e-6
    dy, dx, delta = dy[inside].to(edges.device), dx[inside].to(edges.device), delta[inside].to(edges.device)
    padded = F.pad(channels.to(torch.uint8), (r, r, r, r))
    b, _, v, u = query.nonzero(as_tuple=True)
    ch = orientation_channel(query_theta[b, 0, v, u], n) if n > 1 else torch.zeros_like(b)
    hit = padded[b[:, None], ch[:, None], v[:, None] + r + dy, u[:, None] + r + dx] > 0  # (Q, K)
    far = float(H + W)
    d = torch.where(hit, delta, torch.full_like(delta, far)).amin(1)  # (Q,): K >= 1, the (0, 0) offset is always in
    out = torch.zeros((B, 1, H, W), dtype=d.dtype, device=edges.device)
    out[b, 0, v, u] = d
    return out


def _distance_transform(channels: torch.Tensor, offsets: torch.Tensor | None = None, theta: torch.Tensor | None = None) -> torch.Tensor:
    """(B, C, H, W) binary sources -> Euclidean distance of every pixel to the nearest source, px.

    With ``offsets`` (B, 2, H, W) and ``theta`` (B, 1, H, W) (CPU only): the distance to the nearest source's
    sub-pixel line element, the edge point moved by its offset and extended half a pixel either way along the
    edge's tangent (so that a chain of edge pixels reads as a line).
    """
    if channels.device.type != "cpu":
        return distance_transform(channels)
    from scipy.ndimage import distance_transform_edt

    src = (channels.detach() > 0.5).numpy()
    B, C, H, W = src.shape
    out = np.zeros(src.shape, dtype=np.float32)
    if offsets is not None:
        off = offsets.detach().float().numpy()
        th = theta.detach().float().numpy()[:, 0]
        vv, uu = np.mgrid[0:H, 0:W].astype(np.float32)
    for b in range(B):
        if offsets is not None:
            # Each channel reads its nearest sources' offsets and normals by flat index: the cosines once per crop,
            # not once per channel, and one 1-D take instead of two-index gathers (the same values).
            off_u, off_v = off[b, 0].ravel(), off[b, 1].ravel()
            cos_t, sin_t = np.cos(th[b]).ravel(), np.sin(th[b]).ravel()
        for c in range(C):
            if not src[b, c].any():
                continue
            if offsets is None:
                out[b, c] = distance_transform_edt(~src[b, c])
                continue
            iy, ix = distance_transform_edt(~src[b, c], return_distances=False, return_indices=True)
            flat = iy * W + ix
            dx = uu - (ix + off_u.take(flat))
            dy = vv - (iy + off_v.take(flat))
            nx, ny = cos_t.take(flat), sin_t.take(flat)
            dn = dx * nx + dy * ny
            dt = np.maximum(np.abs(dy * nx - dx * ny) - 0.5, 0.0)
            out[b, c] = np.sqrt(dn * dn + dt * dt)
    return torch.from_numpy(out).to(channels.dtype)


def sample_binned(dist: torch.Tensor, uv: torch.Tensor, bins: torch.Tensor, outside: float) -> torch.Tensor:
    """Bilinear lookup of (B, C, H, W) maps at (B, P, 2) pixels, each point in its own channel ``bins`` (B, P).

    Four gathers per point instead of ``grid_sample`` over all channels: the cost is one channel's, whatever ``C``.
    Differentiable in ``uv``; values past the border are the border's (``outside`` beyond half a pixel).

    Convention:
        Pixel centres at integers (pixel ``(u, v)`` covers ``[u - .5, u + .5]``).

    Example:
        >>> d = torch.arange(8.).reshape(1, 2, 1, 4)
        >>> v = sample_binned(d, torch.tensor([[[1.5, 0.], [1.5, 0.], [9., 0.]]]), torch.tensor([[0, 1, 1]]), outside=-1.)
        >>> [round(x, 4) for x in v[0].tolist()]
        [1.5, 5.5, -1.0]
    """
    fu, fv, corner, inside = _bilinear_corners(dist, uv, bins)
    c00, c01, c10, c11 = corner(0), corner(1), corner(2), corner(3)
    val = (1 - fv) * ((1 - fu) * c00 + fu * c01) + fv * ((1 - fu) * c10 + fu * c11)
    return torch.where(inside, val, torch.full_like(val, outside))


def _bilinear_corners(dist: torch.Tensor, uv: torch.Tensor, bins: torch.Tensor):
    # What a bilinear read of (B, C, H, W) at (B, P, 2) in channels (B, P) needs: the fractions past the clamped
    # lower corner (differentiable in uv), the four corner values (a function of 0-3: (0,0), (0,1), (1,0), (1,1) as
    # (dv, du)) and where the point lies on the maps.
    B, C, H, W = dist.shape
    u = uv[..., 0].clamp(0, W - 1)
    v = uv[..., 1].clamp(0, H - 1)
    u0 = u.detach().floor().clamp(max=W - 2 if W > 1 else 0)
    v0 = v.detach().floor().clamp(max=H - 2 if H > 1 else 0)
    fu, fv = (u - u0).to(dist.dtype), (v - v0).to(dist.dtype)
    base = bins * (H * W) + v0.long() * W + u0.long()
    flat = dist.reshape(B, C * H * W)
    du, dv = (1 if W > 1 else 0), (W if H > 1 else 0)
    offsets = (0, du, dv, dv + du)

    def corner(k: int) -> torch.Tensor:
        return torch.gather(flat, 1, base + offsets[k])

    inside = (uv[..., 0] >= -0.5) & (uv[..., 0] <= W - 0.5) & (uv[..., 1] >= -0.5) & (uv[..., 1] <= H - 0.5)
    return fu, fv, corner, inside


def sample_binned_grad(
    dist: torch.Tensor, uv: torch.Tensor, bins: torch.Tensor, outside: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`sample_binned` and its derivatives in ``u`` and ``v``, without autograd.

    For a descent that chains the gradient by hand (``EdgeAlignRefiner``'s steps, where autograd's graph costs more
    than the arithmetic). The derivatives are those autograd gives :func:`sample_binned`: zero where a point lies
    off the maps or on the far side of the border clamp.

    Args:
        dist: (B, C, H, W); uv: (B, P, 2) pixels; bins: (B, P) long channels; outside: the value off the maps.

    Returns:
        value, d value / du, d value / dv: each (B, P).

    Example:
        >>> d = torch.arange(8.).reshape(1, 2, 1, 4) ** 2
        >>> val, du, dv = sample_binned_grad(d, torch.tensor([[[1.5, 0.], [9., 0.]]]), torch.tensor([[1, 1]]), outside=-1.)
        >>> [round(x, 4) for x in val[0].tolist()], [round(x, 4) for x in du[0].tolist()]
        ([30.5, -1.0], [11.0, 0.0])
    """
    uv = uv.detach()
    fu, fv, corner, inside = _bilinear_corners(dist, uv, bins)
    c00, c01, c10, c11 = corner(0), corner(1), corner(2), corner(3)
    top, bottom = (1 - fu) * c00 + fu * c01, (1 - fu) * c10 + fu * c11
    val = (1 - fv) * top + fv * bottom
    H, W = dist.shape[-2:]
    on_u = inside & (uv[..., 0] >= 0) & (uv[..., 0] <= W - 1)
    on_v = inside & (uv[..., 1] >= 0) & (uv[..., 1] <= H - 1)
    zero = torch.zeros_like(val)
    d_u = torch.where(on_u, (1 - fv) * (c01 - c00) + fv * (c11 - c10), zero)
    d_v = torch.where(on_v, bottom - top, zero)
    return torch.where(inside, val, torch.full_like(val, outside)), d_u, d_v


def sample_map(dist: torch.Tensor, uv: torch.Tensor, outside: float) -> torch.Tensor:
    """Bilinear lookup of a (B, 1, H, W) map at (B, P, 2) pixel coordinates; ``outside`` off the image.

    Example:
        >>> d = torch.arange(4.).reshape(1, 1, 1, 4)
        >>> [round(x, 4) for x in sample_map(d, torch.tensor([[[1.5, 0.], [9., 0.]]]), outside=-1.)[0].tolist()]
        [1.5, -1.0]
    """
    return sample_binned(dist[:, :1], uv, torch.zeros(uv.shape[:2], dtype=torch.long, device=uv.device), outside)


__all__ = [
    "MAX_EXPOSURE_GAIN",
    "binary_dilation",
    "edge_orientation",
    "exposure_gain",
    "image_edges",
    "orientation_channel",
    "oriented_distance_maps",
    "sample_binned",
    "sample_binned_grad",
    "sample_map",
    "subpixel_edge_offsets",
]
