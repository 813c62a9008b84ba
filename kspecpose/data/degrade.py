"""Fixed camera degradations of a dataset's images, to measure how a method holds up on photos worse than its renders.

The generator's renders already carry mild, random photometric changes (:class:`~kspecpose.data.augment.PhotometricAugment`:
gain 0.6-1.4, noise 0.02 half the time, blur up to 1.2 px, JPEG). A real camera can be further off: an underexposed
frame, a noisy sensor at high gain, a lens out of focus, a moving conveyor, a strongly compressed stream. Each of
those is one :class:`Degradation` at one fixed strength here, so that a table of accuracy against degradation says
which one a method is sensitive to. Geometry is untouched: boxes, masks, K and the GT poses stay valid.
"""

from __future__ import annotations

import io
import json
import math
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from kornia.core.check import KORNIA_CHECK, KORNIA_CHECK_SHAPE
from kornia.filters import gaussian_blur2d, motion_blur

__all__ = ["DEGRADATIONS", "Degradation", "degrade_image", "degrade_split", "jpeg_roundtrip", "visible_foreground"]


@dataclass(frozen=True)
class Degradation:
    """One camera degradation, applied in this order: background clutter, exposure, defocus, motion, sensor noise,
    JPEG.

    Convention:
        Intensities are linear-ish display values in [0, 1]; ``gain`` multiplies them and ``gamma`` is applied
        after it (``out = (gain * x) ** gamma``), then the result is clipped to [0, 1]. ``noise_std`` is in the
        same units. ``blur_sigma`` and ``motion_px`` are in pixels of the image.

    Args:
        gain: exposure multiplier (< 1 underexposes).
        gamma: tone curve exponent.
        blur_sigma: Gaussian defocus sigma, px (0: none).
        motion_px: length of a linear motion blur, px (odd, >= 3; 0: none), at a random angle per image.
        noise_std: additive Gaussian sensor noise (0: none).
        jpeg_quality: JPEG quality 1-95 of a compression round trip (0: none).
        clutter: opacity in [0, 1] of a background dense in sharp edges
            (:func:`~kspecpose.render.environment.clutter_background`) laid over everything but the annotated
            parts' visible pixels (0: none). It is the scene, not the camera, so it comes first; it needs the
            split's ``mask_visib`` (``degrade_image``'s ``foreground``).
    """

    gain: float = 1.0
    gamma: float = 1.0
    blur_sigma: float = 0.0
    motion_px: int = 0
    noise_std: float = 0.0
    jpeg_quality: int = 0
    clutter: float = 0.0

    def __post_init__(self) -> None:
        KORNIA_CHECK(self.gain > 0 and math.isfinite(self.gain), f"Degradation.gain: expected > 0, got {self.gain}")
        KORNIA_CHECK(self.gamma > 0 and math.isfinite(self.gamma), f"Degradation.gamma: expected > 0, got {self.gamma}")
        KORNIA_CHECK(self.blur_sigma >= 0, f"Degradation.blur_sigma: expected >= 0 px, got {self.blur_sigma}")
        KORNIA_CHECK(
            self.motion_px == 0 or (self.motion_px >= 3 and self.motion_px % 2 == 1),
            f"Degradation.motion_px: expected 0 or an odd length >= 3 px, got {self.motion_px}",
        )
        KORNIA_CHECK(self.noise_std >= 0, f"Degradation.noise_std: expected >= 0, got {self.noise_std}")
        KORNIA_CHECK(0.0 <= self.clutter <= 1.0, f"Degradation.clutter: expected an opacity in [0, 1], got {self.clutter}")
        KORNIA_CHECK(0 <= self.jpeg_quality <= 95, f"Degradation.jpeg_quality: expected 0 (off) or 1-95, got {self.jpeg_quality}")


# Strengths a machine-vision camera reaches in practice: a frame at a third of its exposure, a sensor at high gain
# (noise 0.05 is about 13 grey levels), a lens a little out of focus, a part moving 9 px during the exposure, a
# stream at JPEG quality 30, and a photo with some of each.
DEGRADATIONS: dict[str, Degradation] = {
    "dark": Degradation(gain=0.33),
    "bright": Degradation(gain=1.8),
    "noise": Degradation(noise_std=0.05),
    "defocus": Degradation(blur_sigma=2.0),
    "motion": Degradation(motion_px=9),
    "jpeg": Degradation(jpeg_quality=30),
    "photo": Degradation(gain=0.6, gamma=1.1, blur_sigma=1.0, noise_std=0.03, jpeg_quality=60),
    # The renders' backgrounds are soft (1-2 % of a crop's off-part pixels are edges); a bench, a tray or a conveyor
    # in a photo is not. It reads the split's visible masks.
    "clutter": Degradation(clutter=1.0),
}


def degrade_image(
    image: torch.Tensor,
    degradation: Degradation,
    generator: torch.Generator | None = None,
    foreground: torch.Tensor | None = None,
) -> torch.Tensor:
    """Apply a degradation's clutter, exposure, blur and noise to a batch of images (JPEG is :func:`jpeg_roundtrip`'s).

    Args:
        image: (B, C, H, W) float in [0, 1].
        degradation: what to apply.
        generator: the random stream of the noise, the motion's angle and the clutter (reproducible runs).
        foreground: (B, 1, H, W) in [0, 1], where the annotated parts are visible (kept as they are); needed when
            ``degradation.clutter > 0``.

    Returns:
        (B, C, H, W) float in [0, 1].

    Example:
        >>> x = torch.full((1, 3, 8, 8), 0.6)
        >>> y = degrade_image(x, Degradation(gain=0.5))
        >>> torch.allclose(y, torch.full_like(x, 0.3))
        True
    """
    KORNIA_CHECK_SHAPE(image, ["B", "C", "H", "W"])
    KORNIA_CHECK(image.is_floating_point(), f"image: expected a float image in [0, 1], got {image.dtype}")
    d = degradation
    out = image
    if d.clutter > 0:
        KORNIA_CHECK(foreground is not None, "degrade_image: Degradation.clutter needs the parts' visible masks (foreground=)")
        KORNIA_CHECK_SHAPE(foreground, ["B", "1", "H", "W"])
        KORNIA_CHECK(foreground.shape[0] == image.shape[0] and foreground.shape[-2:] == image.shape[-2:],
                     f"degrade_image: foreground {tuple(foreground.shape)} does not match the image {tuple(image.shape)}")
        from kspecpose.render.environment import clutter_background

        H, W = image.shape[-2:]
        seeds = torch.randint(0, 2**31 - 1, (image.shape[0],), generator=generator)
        bg = torch.stack([clutter_background(H, W, seed=int(s)) for s in seeds]).to(image)
        if image.shape[1] == 1:
            bg = bg.mean(1, keepdim=True)
        keep = foreground.to(image).clamp(0.0, 1.0)
        out = keep * image + (1.0 - keep) * torch.lerp(image, bg, d.clutter)
    out = (out * d.gain).clamp(0.0, 1.0)
    if d.gamma != 1.0:
        out = out.pow(d.gamma)
    if d.blur_sigma > 0:
        k = 2 * math.ceil(3.0 * d.blur_sigma) + 1
        out = gaussian_blur2d(out, (k, k), (d.blur_sigma, d.blur_sigma), border_type="replicate")
    if d.motion_px:
        B = out.shape[0]
        angle = torch.rand(B, generator=generator, dtype=out.dtype).to(out.device) * 180.0
        out = motion_blur(out, d.motion_px, angle, torch.zeros_like(angle), border_type="replicate")
    if d.noise_std > 0:
        noise = torch.randn(out.shape, generator=generator, dtype=out.dtype).to(out.device)
        out = out + d.noise_std * noise
    return out.clamp(0.0, 1.0)


def jpeg_roundtrip(rgb: np.ndarray, quality: int) -> np.ndarray:
    """Compress an (H, W, 3) uint8 image to JPEG at ``quality`` and decode it again."""
    from PIL import Image

    KORNIA_CHECK(rgb.dtype == np.uint8 and rgb.ndim == 3, f"rgb: expected an (H, W, 3) uint8 array, got {rgb.dtype} {rgb.shape}")
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="JPEG", quality=int(quality))
    buf.seek(0)
    return np.asarray(Image.open(buf).convert("RGB"))


def _mask_visib_folder(rgb_dir: Path) -> Path:
    """The ``mask_visib`` folder beside a BOP scene's ``rgb`` folder; an error naming it where there is none."""
    folder = rgb_dir.parent / "mask_visib"
    KORNIA_CHECK(folder.is_dir(), f"{folder}: no mask_visib folder; Degradation.clutter needs the parts' visible masks")
    return folder


def visible_foreground(image_path: Path) -> torch.Tensor:
    """(1, 1, H, W) the union of a BOP image's ``mask_visib/<image>_*.png`` (where its annotated parts are seen)."""
    from PIL import Image

    folder = _mask_visib_folder(image_path.parent)
    masks = sorted(folder.glob(f"{image_path.stem}_*.png"))
    with Image.open(image_path) as im:
        W, H = im.size
    union = np.zeros((H, W), dtype=bool)
    for m in masks:
        a = np.asarray(Image.open(m)) > 127
        KORNIA_CHECK(a.shape == (H, W), f"{m}: mask of {a.shape[1]} x {a.shape[0]} px for an image of {W} x {H}")
        union |= a
    return torch.from_numpy(union)[None, None].float()


def _degrade_file(src: Path, dst: Path, degradation: Degradation, seed: int) -> None:
    from PIL import Image

    rgb = np.asarray(Image.open(src).convert("RGB"))
    x = torch.from_numpy(rgb.copy()).permute(2, 0, 1)[None].float() / 255.0
    g = torch.Generator().manual_seed(seed)
    fg = visible_foreground(src) if degradation.clutter > 0 else None
    y = degrade_image(x, degradation, g, foreground=fg)
    out = (y[0].permute(1, 2, 0).numpy() * 255.0 + 0.5).astype(np.uint8)
    if degradation.jpeg_quality:
        out = jpeg_roundtrip(out, degradation.jpeg_quality)
    # Written in the source's format and file name, since the dataset's readers find the image by its name: PNG is
    # lossless, and a JPEG source is written at quality 100 without chroma subsampling (0.1 grey levels on average,
    # at most 3 on a built-in image), so the degradation's own JPEG step above is the only compression that matters.
    fmt = "JPEG" if src.suffix.lower() in (".jpg", ".jpeg") else "PNG"
    Image.fromarray(out).save(dst, format=fmt, **({"quality": 100, "subsampling": 0} if fmt == "JPEG" else {}))


def degrade_split(
    data_root: str | Path,
    split: str,
    out_split: str,
    degradation: Degradation,
    seed: int = 0,
    progress: bool = True,
) -> Path:
    """Write a copy of a BOP split whose RGB images carry ``degradation``; everything else is copied as it is.

    The copy is built in a hidden folder beside it and moved into place when it is whole, so a reader never sees
    a half-written split; a finished split is left as it is (delete it to rebuild). The degradation and seed are
    recorded in ``<out_split>/degradation.json``.

    Args:
        data_root: the dataset's root (holding ``split``).
        split: the source split, e.g. ``"test"``.
        out_split: the new split's name, e.g. ``"test_dark"``.
        degradation: what to apply to every image.
        seed: the noise's seed; each image draws its own stream from it and its index.
        progress: show a progress bar.

    Returns:
        the new split's folder.
    """
    root = Path(data_root)
    src = root / split
    KORNIA_CHECK(src.is_dir(), f"degrade_split: no split folder {src}")
    KORNIA_CHECK(out_split != split and "/" not in out_split, f"degrade_split: out_split must be a new folder name, got {out_split!r}")
    dst = root / out_split
    if (dst / "degradation.json").is_file():
        return dst
    KORNIA_CHECK(not dst.exists(), f"degrade_split: {dst} exists but is not a finished degraded split; remove it first")
    tmp = root / f".{out_split}.partial"
    if tmp.exists():
        shutil.rmtree(tmp)
    images = sorted(p for p in src.glob("*/rgb/*") if p.suffix.lower() in (".png", ".jpg", ".jpeg"))
    KORNIA_CHECK(len(images) > 0, f"degrade_split: no images under {src}/*/rgb/")
    if degradation.clutter > 0:  # checked before anything is written, once per scene folder
        for rgb_dir in sorted({p.parent for p in images}):
            _mask_visib_folder(rgb_dir)
    # Everything but the RGB images is copied (hard links where the file system allows them: they are not changed).
    shutil.copytree(src, tmp, ignore=lambda d, names: names if Path(d).name == "rgb" else [], copy_function=_link_or_copy)
    iterator = images
    if progress:
        from tqdm import tqdm

        iterator = tqdm(images, desc=f"degrade {out_split}", unit="img")
    for i, path in enumerate(iterator):
        out = tmp / path.relative_to(src)
        out.parent.mkdir(parents=True, exist_ok=True)
        _degrade_file(path, out, degradation, seed * 1_000_003 + i)
    (tmp / "degradation.json").write_text(json.dumps({"source_split": split, "seed": seed, **asdict(degradation)}, indent=2))
    tmp.rename(dst)
    return dst


def _link_or_copy(src: str, dst: str) -> None:
    try:
        Path(dst).hardlink_to(src)
    except OSError:
        shutil.copy2(src, dst)
