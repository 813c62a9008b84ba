"""Environment maps (what a specular part reflects) and background images, procedural or from files.

Everything is seeded. Environment maps are linear HDR equirectangular images
``(3, h, w)``: row 0 is straight up (elevation +90 deg), column 0 azimuth -180 deg.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from kornia.core.check import KORNIA_CHECK
from scipy.ndimage import gaussian_filter, zoom

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".exr", ".hdr")


def _value_noise(rng: np.random.Generator, h: int, w: int, cells: int) -> np.ndarray:
    """Smooth noise in [0, 1], (h, w), about ``cells`` features across."""
    g = rng.random((max(2, cells * h // w + 1), cells + 1))
    n = zoom(g, (h / g.shape[0], w / g.shape[1]), order=3, mode="grid-wrap")[:h, :w]
    return np.clip(n, 0.0, 1.0)


def procedural_environment(seed: int = 0, height: int = 128, width: int = 256) -> torch.Tensor:
    """A random studio/workshop-like HDR environment: sky/ground gradient, softboxes, lamps, clutter.

    Bright, compact emitters give the strong, view-dependent highlights that make
    metal parts look so different from one viewpoint to the next.

    Args:
        seed: random seed.
        height, width: equirectangular size (width = 2 * height).

    Returns:
        (3, height, width) float32 linear radiance, >= 0 (peaks well above 1).

    Example:
        >>> env = procedural_environment(3, 32, 64)
        >>> env.shape, bool(env.min() >= 0), bool(env.max() > 2)
        (torch.Size([3, 32, 64]), True, True)
    """
    rng = np.random.default_rng(seed)
    h, w = int(height), int(width)
    elev = (0.5 - (np.arange(h) + 0.5) / h) * np.pi  # +pi/2 (up) .. -pi/2
    azim = ((np.arange(w) + 0.5) / w - 0.5) * 2 * np.pi
    el, az = np.meshgrid(elev, azim, indexing="ij")

    # Mostly dark surroundings with compact bright emitters: high-contrast reflections.
    top = rng.uniform(0.05, 0.6) * (0.6 + 0.4 * rng.random(3))
    horizon = rng.uniform(0.03, 0.4) * (0.6 + 0.4 * rng.random(3))
    ground = rng.uniform(0.01, 0.15) * (0.5 + 0.5 * rng.random(3))
    s = np.clip(el / (np.pi / 2), -1, 1)[..., None]
    up_w = np.clip(s, 0, 1) ** rng.uniform(0.5, 2.0)
    down_w = np.clip(-s, 0, 1) ** 0.4
    env = horizon + (top - horizon) * up_w + (ground - horizon) * down_w

    # Clutter: walls, shelves, machines at medium brightness, modulated by smooth noise.
    for _ in range(rng.integers(4, 12)):
        a0 = rng.uniform(-np.pi, np.pi)
        da = rng.uniform(0.1, 1.2)
        e0, e1 = np.sort(rng.uniform(-1.2, 0.9, 2))
        inside = (np.angle(np.exp(1j * (az - a0))) % (2 * np.pi) < da) & (el > e0) & (el < e1)
        env[inside] = rng.uniform(0.01, 0.8) * (0.3 + 0.7 * rng.random(3))
    env *= (0.5 + _value_noise(rng, h, w, int(rng.integers(6, 24))))[..., None]

    # Softboxes / windows: large, very bright rectangles.
    for _ in range(rng.integers(1, 5)):
        a0 = rng.uniform(-np.pi, np.pi)
        da = rng.uniform(0.15, 0.7)
        e0 = rng.uniform(-0.3, 1.2)
        de = rng.uniform(0.1, 0.5)
        inside = (np.abs(np.angle(np.exp(1j * (az - a0)))) < da / 2) & (np.abs(el - e0) < de / 2)
        env[inside] = rng.uniform(3.0, 15.0) * (0.8 + 0.2 * rng.random(3))
    # Lamps: small, extremely bright spots.
    for _ in range(rng.integers(1, 5)):
        a0, e0 = rng.uniform(-np.pi, np.pi), rng.uniform(-0.2, 1.4)
        size = rng.uniform(0.03, 0.12)
        cosd = np.cos(el) * np.cos(e0) * np.cos(az - a0) + np.sin(el) * np.sin(e0)
        d = np.arccos(np.clip(cosd, -1, 1))
        env += (rng.uniform(10.0, 60.0) * np.exp(-0.5 * (d / size) ** 2))[..., None] * (0.8 + 0.2 * rng.random(3))
    # A little blur keeps tiny emitters from aliasing at low resolution.
    env = gaussian_filter(env, sigma=(0.6, 0.6, 0), mode=("nearest", "wrap", "nearest"))
    return torch.from_numpy(np.ascontiguousarray(env.transpose(2, 0, 1), dtype=np.float32))


def _read_image(path: Path) -> np.ndarray:
    from kspecpose.data.bop import read_image

    # Its error (a BopFormatError, a ValueError) names the file already.
    return read_image(path, bit_depth="auto")


def _pick_file(path: Path, seed: int, what: str) -> Path:
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not files:
            raise ValueError(f"{path}: no {what} images ({', '.join(IMAGE_SUFFIXES)}) in the folder")
        return files[int(np.random.default_rng(seed).integers(len(files)))]
    if not path.is_file():
        raise ValueError(f"{path}: {what} file or folder not found")
    return path


def load_environment(path: str | Path, seed: int = 0, height: int = 128, width: int = 256) -> torch.Tensor:
    """An environment map from an image file, or a seeded random image of a folder.

    LDR photos are linearised (gamma 2.2) and their brightest pixels boosted, so
    windows and lamps still produce highlights.

    Returns:
        (3, height, width) float32 linear radiance.

    Raises:
        ValueError: missing path, empty folder or unreadable image (names the file).
    """
    f = _pick_file(Path(path), seed, "environment")
    img = _read_image(f) ** 2.2
    img = zoom(img, (height / img.shape[0], width / img.shape[1], 1), order=1)[:height, :width]
    lum = img.mean(-1, keepdims=True)
    img = img * (1.0 + 8.0 * np.clip((lum - 0.6) / 0.4, 0, 1) ** 2)
    return torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1), dtype=np.float32))


def as_environment(environment: object, seed: int, height: int = 128, width: int = 256) -> torch.Tensor:
    """Normalise ``render_rgb``'s ``environment`` argument: None (procedural), a path, or a (3, h, w) tensor."""
    if environment is None:
        return procedural_environment(seed, height, width)
    if isinstance(environment, (str, Path)):
        return load_environment(environment, seed, height, width)
    env = torch.as_tensor(environment, dtype=torch.float32).detach().cpu()
    KORNIA_CHECK(env.dim() == 3 and env.shape[0] == 3, f"environment: expected a (3, h, w) tensor, got {tuple(env.shape)}")
    KORNIA_CHECK(bool(torch.isfinite(env).all()) and bool((env >= 0).all()), "environment: values must be finite and >= 0")
    return env


def _muted_colour(rng: np.random.Generator, max_saturation: float = 0.5) -> np.ndarray:
    grey = rng.uniform(0.1, 0.9)
    sat = rng.uniform(0.0, max_saturation)
    return np.clip(grey + sat * (rng.random(3) - 0.5), 0.0, 1.0)


def procedural_background(height: int, width: int, seed: int = 0) -> torch.Tensor:
    """A random cluttered workshop-like background: gradients, boxes, stripes, texture noise.

    Returns:
        (3, height, width) float32 in [0, 1].

    Example:
        >>> bg = procedural_background(24, 32, seed=1)
        >>> bg.shape, bool(bg.min() >= 0 and bg.max() <= 1)
        (torch.Size([3, 24, 32]), True)
    """
    rng = np.random.default_rng(seed)
    h, w = int(height), int(width)
    yy, xx = np.mgrid[0:h, 0:w] / max(h, w)
    ang = rng.uniform(0, 2 * np.pi)
    grad = np.cos(ang) * xx + np.sin(ang) * yy
    c0, c1 = _muted_colour(rng), _muted_colour(rng)
    img = c0 + (c1 - c0) * grad[..., None]
    for _ in range(rng.integers(3, 10)):
        x0, y0 = rng.integers(0, w), rng.integers(0, h)
        x1, y1 = x0 + rng.integers(w // 10 + 1, w // 2 + 2), y0 + rng.integers(h // 10 + 1, h // 2 + 2)
        img[y0:y1, x0:x1] = img[y0:y1, x0:x1] * rng.uniform(0.2, 0.6) + _muted_colour(rng) * rng.uniform(0.4, 0.8)
    for _ in range(rng.integers(0, 6)):
        if rng.random() < 0.5:
            x = rng.integers(0, w)
            img[:, x : x + rng.integers(1, 4)] = _muted_colour(rng, 0.8)
        else:
            y = rng.integers(0, h)
            img[y : y + rng.integers(1, 4)] = _muted_colour(rng, 0.8)
    img = gaussian_filter(img, sigma=(rng.uniform(0.3, 2.0), rng.uniform(0.3, 2.0), 0))
    img *= (0.7 + 0.6 * _value_noise(rng, h, w, int(rng.integers(4, 16))))[..., None]
    img += rng.normal(0.0, rng.uniform(0.005, 0.03), img.shape)
    return torch.from_numpy(np.ascontiguousarray(np.clip(img, 0, 1).transpose(2, 0, 1), dtype=np.float32))


def clutter_background(height: int, width: int, seed: int = 0) -> torch.Tensor:
    """A random background dense in sharp edges, as a workbench, a tray or a conveyor is in a photo.

    :func:`procedural_background` (what the generator renders behind its scenes) is soft: after Canny only 1-2 % of
    a verification crop's pixels off the part are edges. A photo's bench holds other objects, a perforated sheet,
    cables, scratches and wood grain, with crisp outlines at every orientation and arcs as round as the parts'
    own. This draws such clutter: filled and outlined boxes at any angle, discs and rings, lines of 1-4 px, and
    sometimes a grid of holes or a grain, all of it a size relative to the image, lightly blurred as a lens would.

    Returns:
        (3, height, width) float32 in [0, 1].

    Example:
        >>> bg = clutter_background(48, 64, seed=1)
        >>> bg.shape, bool(bg.min() >= 0 and bg.max() <= 1)
        (torch.Size([3, 48, 64]), True)
    """
    from skimage.draw import disk, ellipse_perimeter, line_aa, polygon

    KORNIA_CHECK(height >= 8 and width >= 8, f"clutter_background: expected an image of at least 8 x 8 px, got {height} x {width}")
    rng = np.random.default_rng(seed)
    h, w = int(height), int(width)
    side = min(h, w)
    img = procedural_background(h, w, seed=int(rng.integers(2**31))).numpy().transpose(1, 2, 0).copy()
    if rng.random() < 0.35:  # wood grain or a brushed sheet: long, wavy stripes at one angle
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
        a = rng.uniform(0, np.pi)
        along, across = np.cos(a) * xx + np.sin(a) * yy, -np.sin(a) * xx + np.cos(a) * yy
        period = rng.uniform(0.02, 0.05) * side
        wave = np.sin(2 * np.pi * (across + 0.04 * side * np.sin(along / (0.2 * side))) / period)
        img *= (1.0 + rng.uniform(0.1, 0.35) * np.sign(wave))[..., None]
    if rng.random() < 0.3:  # a perforated sheet: a grid of holes over part of the image
        pitch = rng.uniform(0.03, 0.08) * side
        radius = pitch * rng.uniform(0.2, 0.4)
        y0, x0 = rng.uniform(0, h / 2), rng.uniform(0, w / 2)
        y1, x1 = y0 + rng.uniform(0.3, 0.8) * h, x0 + rng.uniform(0.3, 0.8) * w
        hole = _muted_colour(rng) * 0.3
        for cy in np.arange(y0, min(y1, h), pitch):
            for cx in np.arange(x0, min(x1, w), pitch):
                rr, cc = disk((cy, cx), radius, shape=(h, w))
                img[rr, cc] = hole
    for _ in range(int(rng.integers(10, 30))):  # boxes at any angle, filled or outlined
        cy, cx = rng.uniform(0, h), rng.uniform(0, w)
        hh, ww = rng.uniform(0.02, 0.25, 2) * side
        a = rng.uniform(0, np.pi)
        c, s = np.cos(a), np.sin(a)
        corners = np.array([[-ww, -hh], [ww, -hh], [ww, hh], [-ww, hh]]) / 2
        xs, ys = cx + corners[:, 0] * c - corners[:, 1] * s, cy + corners[:, 0] * s + corners[:, 1] * c
        rr, cc = polygon(ys, xs, shape=(h, w))
        colour = _muted_colour(rng, 0.6)
        if rng.random() < 0.7:
            img[rr, cc] = colour
        else:
            for k in range(4):
                _draw_line(img, ys[k], xs[k], ys[(k + 1) % 4], xs[(k + 1) % 4], colour, line_aa)
    for _ in range(int(rng.integers(5, 16))):  # discs, washers and rings: arcs as round as a pulley's
        cy, cx = rng.uniform(0, h), rng.uniform(0, w)
        ry = rng.uniform(0.01, 0.12) * side
        rx = ry * rng.uniform(0.4, 1.0)
        colour = _muted_colour(rng, 0.6)
        if rng.random() < 0.6:
            rr, cc = disk((cy, cx), ry, shape=(h, w))
            img[rr, cc] = colour
            if rng.random() < 0.5:
                rr, cc = disk((cy, cx), ry * rng.uniform(0.3, 0.6), shape=(h, w))
                img[rr, cc] = _muted_colour(rng, 0.6)
        else:
            rr, cc = ellipse_perimeter(int(cy), int(cx), max(1, int(ry)), max(1, int(rx)), rng.uniform(0, np.pi), shape=(h, w))
            img[rr, cc] = colour
    for _ in range(int(rng.integers(4, 12))):  # cables and scratches
        y0, x0, y1, x1 = rng.uniform(0, 1, 4) * [h, w, h, w]
        colour = _muted_colour(rng, 0.6)
        for k in range(int(rng.integers(1, 5))):
            _draw_line(img, y0 + k, x0, y1 + k, x1, colour, line_aa)
    img = gaussian_filter(img, sigma=(rng.uniform(0.4, 1.0), rng.uniform(0.4, 1.0), 0))
    img += rng.normal(0.0, rng.uniform(0.005, 0.02), img.shape)
    return torch.from_numpy(np.ascontiguousarray(np.clip(img, 0, 1).transpose(2, 0, 1), dtype=np.float32))


def _draw_line(img: np.ndarray, y0: float, x0: float, y1: float, x1: float, colour: np.ndarray, line_aa) -> None:
    h, w = img.shape[:2]
    rr, cc, val = line_aa(int(round(y0)), int(round(x0)), int(round(y1)), int(round(x1)))
    keep = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
    rr, cc, val = rr[keep], cc[keep], val[keep, None]
    img[rr, cc] = img[rr, cc] * (1 - val) + colour * val


def as_background(background: object, height: int, width: int, seed: int) -> torch.Tensor:
    """Normalise ``render_rgb``'s ``background``: None (procedural), a path, or a (3, H, W) tensor (resized)."""
    if background is None:
        return procedural_background(height, width, seed)
    if isinstance(background, (str, Path)):
        img = _read_image(_pick_file(Path(background), seed, "background"))
        bg = torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1)))
    else:
        bg = torch.as_tensor(background, dtype=torch.float32).detach().cpu()
    KORNIA_CHECK(bg.dim() == 3 and bg.shape[0] == 3, f"background: expected a (3, H, W) image, got {tuple(bg.shape)}")
    KORNIA_CHECK(bool(torch.isfinite(bg).all()), "background: non-finite values")
    if tuple(bg.shape[1:]) != (height, width):
        bg = torch.nn.functional.interpolate(bg[None].float(), size=(height, width), mode="bilinear", align_corners=False)[0]
    return bg.float().clamp(0, 1)
