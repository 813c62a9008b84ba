"""Lens distortion: a real camera's photo brought to the pinhole the rest of kspecpose assumes.

Every stage projects with ``K`` alone (the package convention), as BOP's distortion-free ``cam_K`` does. A photo from
a lens with distortion (OpenCV's Brown-Conrady coefficients from ``cv2.calibrateCamera``) has its outlines bent away
from where ``K`` puts them, by several pixels near the corners of a wide lens: more than the template verification's
tolerance. These functions undistort the image (and the boxes found in it) with ``K`` kept, so the poses found on the
result are the camera's true poses.

Convention:
    ``dist`` is OpenCV's coefficient vector ``(k1, k2, p1, p2[, k3[, k4, k5, k6[, s1, s2, s3, s4[, tx, ty]]]])``:
    4, 5, 8, 12 or 14 numbers, for pixel coordinates of the package convention (integer pixel centres). The
    undistorted image keeps the photo's size and ``K`` (``cv2.undistort`` without ``newCameraMatrix``); where no photo
    pixel maps, it is black.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from kornia.core.check import KORNIA_CHECK, KORNIA_CHECK_SHAPE
from kornia.geometry.calibration import undistort_image as _kornia_undistort_image
from kornia.geometry.calibration import undistort_points
from kornia.geometry.transform import remap
from kornia.utils import create_meshgrid

from kspecpose.geometry.camera import check_intrinsics

#: The coefficient counts of OpenCV's distortion models.
DIST_COEFF_COUNTS = (4, 5, 8, 12, 14)


def check_distortion(dist: torch.Tensor, batch: int | None = None, name: str = "dist") -> None:
    """Validate OpenCV distortion coefficients ``dist: (B, n)``, ``n`` in :data:`DIST_COEFF_COUNTS`, finite."""
    KORNIA_CHECK_SHAPE(dist, ["B", "N"])
    KORNIA_CHECK(dist.shape[-1] in DIST_COEFF_COUNTS,
                 f"{name}: expected {', '.join(map(str, DIST_COEFF_COUNTS))} coefficients (k1, k2, p1, p2[, k3, ...]), got {dist.shape[-1]}")
    KORNIA_CHECK(bool(torch.isfinite(dist).all()), f"{name}: has NaN or infinite values ({dist.tolist()})")
    if batch is not None:
        KORNIA_CHECK(dist.shape[0] == batch, f"{name}: {dist.shape[0]} coefficient sets for {batch} images")


def undistort_image(image: torch.Tensor, K: torch.Tensor, dist: torch.Tensor) -> torch.Tensor:
    """The photo a distortion-free camera with the same ``K`` would take (kornia's ``undistort_image``, checked).

    Args:
        image: (B, C, H, W) float image.
        K: (B, 3, 3) intrinsics of the photo (kept).
        dist: (B, n) OpenCV coefficients (see the module's convention).

    Returns:
        (B, C, H, W): each pixel read bilinearly at its distorted position in ``image``, zero where that lies off it.

    Example:
        >>> img = torch.rand(1, 3, 6, 8); K = torch.tensor([[[10., 0., 3.5], [0., 10., 2.5], [0., 0., 1.]]])
        >>> torch.allclose(undistort_image(img, K, torch.zeros(1, 5)), img, atol=1e-5)  # no distortion: the same photo
        True
    """
    KORNIA_CHECK_SHAPE(image, ["B", "C", "H", "W"])
    KORNIA_CHECK(image.is_floating_point(), f"undistort_image: expected a float image, got {image.dtype}")
    check_intrinsics(K, image.shape[0])
    check_distortion(dist, image.shape[0])
    return _kornia_undistort_image(image, K.to(image.dtype), dist.to(image.dtype))


def undistort_photo(image: np.ndarray, K: torch.Tensor | np.ndarray, dist: Sequence[float] | torch.Tensor) -> np.ndarray:
    """:func:`undistort_image` of one ``H x W x 3`` uint8 photo (as read from a file), back to uint8.

    Args:
        image: (H, W, 3) uint8; K: (3, 3); dist: (n,) OpenCV coefficients.

    Example:
        >>> photo = np.full((6, 8, 3), 200, np.uint8); K = np.array([[10., 0., 3.5], [0., 10., 2.5], [0., 0., 1.]])
        >>> bool((undistort_photo(photo, K, [0.0] * 4) == photo).all())
        True
    """
    # A read-only array (PIL's) is copied: torch warns on wrapping memory it may not write.
    arr = np.ascontiguousarray(image) if image.flags.writeable else np.array(image)
    x = torch.from_numpy(arr).permute(2, 0, 1)[None].float() / 255.0
    K_t = torch.as_tensor(np.asarray(K, np.float64), dtype=torch.float32).reshape(1, 3, 3)
    d = torch.as_tensor(np.asarray(dist, np.float64), dtype=torch.float32).reshape(1, -1)
    out = undistort_image(x, K_t, d)[0]
    return (out.clamp(0, 1) * 255.0).round().to(torch.uint8).permute(1, 2, 0).numpy()


def distort_image(image: torch.Tensor, K: torch.Tensor, dist: torch.Tensor, mode: str = "bilinear") -> torch.Tensor:
    """The photo a lens with ``dist`` takes of a scene whose distortion-free image is ``image``: the inverse of
    :func:`undistort_image` (for synthesising distorted photos from renders, and for checking the round trip).

    Args:
        image: (B, C, H, W) float distortion-free image (e.g. a render, or its masks with ``mode="nearest"``).
        K: (B, 3, 3) intrinsics; dist: (B, n) OpenCV coefficients.
        mode: ``"bilinear"`` or ``"nearest"`` sampling.

    Returns:
        (B, C, H, W): each pixel read at its undistorted position (kornia's ``undistort_points``, fixed-point
        iterations), zero off ``image``.

    Example:
        >>> K = torch.tensor([[[40., 0., 15.5], [0., 40., 11.5], [0., 0., 1.]]]); d = torch.tensor([[-0.2, 0.05, 0., 0.]])
        >>> v, u = torch.meshgrid(torch.arange(24.), torch.arange(32.), indexing="ij")
        >>> img = (0.5 + 0.5 * torch.sin(u / 3) * torch.cos(v / 4))[None, None]
        >>> bent = distort_image(img, K, d); back = undistort_image(bent, K, d)
        >>> err = lambda x: float((x - img)[..., 4:-4, 4:-4].abs().mean())  # away from the black rim
        >>> err(back) < err(bent) / 3  # the round trip undoes the distortion
        True
    """
    KORNIA_CHECK_SHAPE(image, ["B", "C", "H", "W"])
    KORNIA_CHECK(image.is_floating_point(), f"distort_image: expected a float image, got {image.dtype}")
    KORNIA_CHECK(mode in ("bilinear", "nearest"), f"distort_image: mode must be 'bilinear' or 'nearest', got {mode!r}")
    B, _, H, W = image.shape
    check_intrinsics(K, B)
    check_distortion(dist, B)
    grid = create_meshgrid(H, W, False, image.device, image.dtype).reshape(1, -1, 2).expand(B, -1, -1)
    ideal = undistort_points(grid, K.to(image.dtype), dist.to(image.dtype), num_iters=20)
    return remap(image, ideal[..., 0].reshape(B, H, W), ideal[..., 1].reshape(B, H, W), mode=mode, align_corners=True)


def undistort_boxes(boxes: torch.Tensor, K: torch.Tensor, dist: torch.Tensor) -> torch.Tensor:
    """Boxes found in a distorted photo, as the parts' boxes in its :func:`undistort_image`.

    A part touches each side of its tight box at one point, which the box alone does not give. Each side is moved as
    its middle point moves (undistorted), the point a round or convex part touches it at. The box of the whole
    undistorted outline would be looser: the lens bends the sides, and the corners (which a part rarely fills) move
    farthest; from exact boxes that looseness cost the training-free poses 1.5 points of ADD-S@0.1d and 4 of ADD@0.1d
    under a wide lens (``scripts/distortion_accuracy.py``, docs/accuracy.md session 34).

    Args:
        boxes: (B, 4) ``(x1, y1, x2, y2)`` in the photo's pixels; K: (B, 3, 3); dist: (B, n).

    Returns:
        (B, 4) the boxes in the undistorted image's pixels.

    Example:
        >>> K = torch.tensor([[[100., 0., 50.], [0., 100., 40.], [0., 0., 1.]]]); b = torch.tensor([[10., 5., 30., 20.]])
        >>> torch.allclose(undistort_boxes(b, K, torch.zeros(1, 4)), b, atol=1e-4)
        True
    """
    KORNIA_CHECK_SHAPE(boxes, ["B", "4"])
    B = boxes.shape[0]
    check_intrinsics(K, B)
    check_distortion(dist, B)
    x1, y1, x2, y2 = boxes.unbind(-1)
    xc, yc = 0.5 * (x1 + x2), 0.5 * (y1 + y2)
    mids = torch.stack([torch.stack([x1, yc], -1), torch.stack([xc, y1], -1), torch.stack([x2, yc], -1), torch.stack([xc, y2], -1)], 1)
    ideal = undistort_points(mids, K.to(boxes.dtype), dist.to(boxes.dtype), num_iters=20)  # (B, 4, 2)
    return torch.stack([ideal[:, 0, 0], ideal[:, 1, 1], ideal[:, 2, 0], ideal[:, 3, 1]], -1)


__all__ = ["DIST_COEFF_COUNTS", "check_distortion", "distort_image", "undistort_boxes", "undistort_image", "undistort_photo"]
