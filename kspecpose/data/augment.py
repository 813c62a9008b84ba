"""Photometric augmentations through kornia.augmentation: exposure, colour, blur and sensor noise."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import kornia.augmentation as KA
import torch
from kornia.core.check import KORNIA_CHECK, KORNIA_CHECK_SHAPE
from torch import nn


@contextlib.contextmanager
def seeded_torch_rng(seed: int | None) -> Iterator[None]:
    """Run a block with the global CPU torch RNG seeded, restoring the caller's RNG state afterwards.

    kornia.augmentation draws from the global RNG; this makes a per-sample seed reproducible
    without disturbing the training loop's stream. ``seed=None`` leaves the RNG untouched.
    """
    if seed is None:
        yield
        return
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(seed) % (2**63))
        yield


class PhotometricAugment(nn.Module):
    """Camera-like photometric changes for RGB images in [0, 1].

    In order: exposure (a gain and a gamma curve, ``RandomGamma``), colour jitter
    (contrast, saturation, hue, ``ColorJitter``), Gaussian or motion blur, and
    additive Gaussian sensor noise. Geometry is untouched, so boxes, masks and K
    stay valid. Setting a probability to 0 disables that step.

    Args:
        exposure_gain: range of the multiplicative exposure gain.
        gamma: range of the gamma exponent.
        exposure_p: probability of the exposure step.
        contrast, saturation, hue: ``ColorJitter`` strengths (hue in [0, 0.5]).
        color_p: probability of the colour step.
        blur_sigma: Gaussian blur sigma range in pixels; blur_p its probability.
        motion_blur_kernel: odd kernel size of the motion blur; motion_blur_p its probability.
        noise_std: standard deviation of the additive noise; noise_p its probability.

    Example:
        >>> aug = PhotometricAugment()
        >>> with seeded_torch_rng(0):
        ...     out = aug(torch.rand(2, 3, 32, 32))
        >>> out.shape, bool(out.min() >= 0 and out.max() <= 1)
        (torch.Size([2, 3, 32, 32]), True)
    """

    def __init__(
        self,
        exposure_gain: tuple[float, float] = (0.6, 1.4),
        gamma: tuple[float, float] = (0.8, 1.25),
        exposure_p: float = 0.8,
        contrast: float = 0.3,
        saturation: float = 0.3,
        hue: float = 0.03,
        color_p: float = 0.8,
        blur_sigma: tuple[float, float] = (0.1, 1.2),
        blur_p: float = 0.3,
        motion_blur_kernel: int = 5,
        motion_blur_p: float = 0.15,
        noise_std: float = 0.02,
        noise_p: float = 0.5,
    ) -> None:
        super().__init__()
        KORNIA_CHECK(motion_blur_kernel >= 3 and motion_blur_kernel % 2 == 1, f"motion_blur_kernel must be odd and >= 3, got {motion_blur_kernel}")
        for name, p in (("exposure_p", exposure_p), ("color_p", color_p), ("blur_p", blur_p), ("motion_blur_p", motion_blur_p), ("noise_p", noise_p)):
            KORNIA_CHECK(0.0 <= p <= 1.0, f"{name} must be a probability in [0, 1], got {p}")
        steps: list[nn.Module] = []
        if exposure_p > 0:
            steps.append(KA.RandomGamma(gamma=tuple(gamma), gain=tuple(exposure_gain), p=exposure_p))
        if color_p > 0:
            steps.append(KA.ColorJitter(contrast=contrast, saturation=saturation, hue=hue, p=color_p))
        if blur_p > 0:
            steps.append(KA.RandomGaussianBlur(kernel_size=5, sigma=tuple(blur_sigma), p=blur_p))
        if motion_blur_p > 0:
            steps.append(KA.RandomMotionBlur(kernel_size=motion_blur_kernel, angle=180.0, direction=(-1.0, 1.0), p=motion_blur_p))
        if noise_p > 0 and noise_std > 0:
            steps.append(KA.RandomGaussianNoise(mean=0.0, std=noise_std, p=noise_p))
        self.steps = nn.Sequential(*steps)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) or (3, H, W) float in [0, 1] -> same shape, clamped to [0, 1]."""
        single = images.dim() == 3
        x = images[None] if single else images
        KORNIA_CHECK_SHAPE(x, ["B", "3", "H", "W"])
        KORNIA_CHECK(x.is_floating_point(), f"PhotometricAugment expects float images in [0, 1], got {x.dtype}")
        out = self.steps(x).clamp(0.0, 1.0) if len(self.steps) else x
        return out[0] if single else out
