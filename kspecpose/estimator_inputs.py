"""A user's image and camera matrix checked and converted for :class:`~kspecpose.pipeline.PoseEstimator`."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch


class PoseEstimatorInputError(ValueError):
    """An image or camera matrix the cascade cannot use; the message says which and what was expected."""


class BlankImageError(PoseEstimatorInputError):
    """An image with nothing to pose by: all black, or one flat value (a dropped or saturated frame)."""


def image_to_tensor(image: Any, name: str = "image") -> torch.Tensor:
    """A user image as (3, H, W) float32 in [0, 1].

    Accepts an ``H x W x 3`` uint8 array (numpy or torch) or a ``(3, H, W)`` tensor (uint8, or float in [0, 1]).

    Raises:
        PoseEstimatorInputError: wrong shape, dtype or value range, non-finite values, or an all-black or flat image.
    """
    if isinstance(image, np.ndarray):
        if image.ndim != 3 or image.shape[2] != 3:
            raise PoseEstimatorInputError(f"{name}: expected an H x W x 3 array, got shape {image.shape}")
        if image.dtype != np.uint8:
            raise PoseEstimatorInputError(f"{name}: expected dtype uint8 for an H x W x 3 array, got {image.dtype}")
        # A read-only array (PIL's, a memory map) is copied: torch warns on wrapping memory it may not write.
        arr = np.ascontiguousarray(image) if image.flags.writeable else np.array(image)
        x = torch.from_numpy(arr).permute(2, 0, 1).float() / 255.0
    elif torch.is_tensor(image):
        if image.dim() == 3 and image.shape[0] == 3:
            x = image
        elif image.dim() == 3 and image.shape[2] == 3 and image.dtype == torch.uint8:
            x = image.permute(2, 0, 1)
        else:
            raise PoseEstimatorInputError(f"{name}: expected a (3, H, W) tensor or an H x W x 3 uint8 tensor, got shape {tuple(image.shape)}")
        if x.dtype == torch.uint8:
            x = x.float() / 255.0
        elif x.is_floating_point():
            x = x.float()
            if not bool(torch.isfinite(x).all()):
                raise PoseEstimatorInputError(f"{name}: has NaN or infinite values")
            if float(x.min()) < -1e-3 or float(x.max()) > 1.0 + 1e-3:
                raise PoseEstimatorInputError(f"{name}: float images must be in [0, 1], got [{float(x.min()):.3g}, {float(x.max()):.3g}]")
        else:
            raise PoseEstimatorInputError(f"{name}: expected uint8 or float dtype, got {x.dtype}")
    else:
        raise PoseEstimatorInputError(f"{name}: expected a numpy array or torch tensor, got {type(image).__name__}")
    if x.shape[-1] < 16 or x.shape[-2] < 16:
        raise PoseEstimatorInputError(f"{name}: image too small ({x.shape[-2]}x{x.shape[-1]}); expected at least 16x16")
    if float(x.max()) <= 1.0 / 255.0:
        raise BlankImageError(f"{name}: the image is all black")
    if float(x.max() - x.min()) < 1.0 / 255.0:
        # A blank or clipped frame (a 16-bit file read as 8 bits saturates to white) has no edge to pose by.
        raise BlankImageError(f"{name}: the image is one flat value ({float(x.max()):.3g}): a blank or saturated frame")
    return x.contiguous()


def intrinsics_to_tensor(K: Any, height: int | None = None, width: int | None = None) -> torch.Tensor:
    """A user camera matrix as a validated (3, 3) float32 tensor (``fx, fy > 0``, finite, last row ``0 0 1``)."""
    try:
        k = torch.as_tensor(np.asarray(K, dtype=np.float64) if not torch.is_tensor(K) else K, dtype=torch.float32)
    except (TypeError, ValueError) as exc:
        raise PoseEstimatorInputError(f"K: expected a 3x3 matrix, could not convert ({exc})") from exc
    if k.shape != (3, 3):
        raise PoseEstimatorInputError(f"K: expected shape (3, 3), got {tuple(k.shape)}")
    if not bool(torch.isfinite(k).all()):
        raise PoseEstimatorInputError("K: has NaN or infinite values")
    if k[0, 0] <= 0 or k[1, 1] <= 0:
        raise PoseEstimatorInputError(f"K: focal lengths must be > 0, got fx={float(k[0, 0])}, fy={float(k[1, 1])}")
    if not torch.allclose(k[2], torch.tensor([0.0, 0.0, 1.0]), atol=1e-6):
        raise PoseEstimatorInputError(f"K: the last row must be [0, 0, 1], got {k[2].tolist()}")
    if height is not None and width is not None:
        cx, cy = float(k[0, 2]), float(k[1, 2])
        if not (-width <= cx <= 2 * width and -height <= cy <= 2 * height):
            raise PoseEstimatorInputError(f"K: principal point ({cx:.1f}, {cy:.1f}) is far outside the {width}x{height} image")
    return k


def distortion_to_tensor(dist: Any) -> torch.Tensor:
    """A user's OpenCV distortion coefficients as a validated (n,) float32 tensor, ``n`` in 4, 5, 8, 12, 14
    (``(k1, k2, p1, p2[, k3, ...])`` as ``cv2.calibrateCamera`` returns them; checked by
    :func:`kspecpose.geometry.distortion.check_distortion`)."""
    from kornia.core.exceptions import BaseError

    from kspecpose.geometry.distortion import check_distortion

    try:
        d = torch.as_tensor(np.asarray(dist, dtype=np.float64) if not torch.is_tensor(dist) else dist, dtype=torch.float32).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise PoseEstimatorInputError(f"dist: expected OpenCV's distortion coefficients, could not convert ({exc})") from exc
    try:
        check_distortion(d[None])
    except BaseError as exc:
        raise PoseEstimatorInputError(str(exc)) from None
    return d
