"""The user's photos: listed, read, checked against K, undistorted, and the board found in each."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from kspecpose.data.bop import IMAGE_EXTS
from kspecpose.label.board import BoardSpec
from kspecpose.label.board_pose import BoardPose, board_detector, check_intrinsics_for_image, estimate_board_pose


class LabelError(ValueError):
    """Input that ``kspecpose label`` cannot label; the message names the file or setting."""


@dataclass
class Photo:
    """One input image.

    Attributes:
        name: file name (sorted order gives the BOP im_id); path: the file.
        image: (H, W, 3) uint8 RGB (undistorted when distortion coefficients were given).
        undistorted: True when ``image`` differs from the file (it is then written as png).
    """

    name: str
    path: Path
    image: np.ndarray
    undistorted: bool = False


def list_images(images_dir: str | Path) -> list[Path]:
    """The photos in ``images_dir`` (png/jpg/tif, not recursive), sorted by name."""
    d = Path(images_dir)
    if not d.is_dir():
        raise LabelError(f"images={d}: folder not found")
    files = sorted(p for p in d.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTS and not p.name.startswith("."))
    if not files:
        raise LabelError(f"images={d}: no images ({', '.join(IMAGE_EXTS)})")
    return files


def load_photos(images_dir: str | Path, K: np.ndarray, dist: Sequence[float] | None = None) -> list[Photo]:
    """Read every photo as RGB uint8; all must have one size, and K must fit it (see :func:`check_intrinsics_for_image`).

    With ``dist`` (OpenCV distortion coefficients) the photos are undistorted with K kept,
    so the written BOP images match BOP's distortion-free ``cam_K``.
    """
    from kspecpose.data.bop import read_image_uint8

    out: list[Photo] = []
    for p in list_images(images_dir):
        try:
            img = read_image_uint8(p)
        except ValueError as exc:
            raise LabelError(f"{p}: could not read the image ({exc})") from None
        if out and img.shape != out[0].image.shape:
            raise LabelError(f"{p}: image is {img.shape[1]}x{img.shape[0]}, but {out[0].path.name} is {out[0].image.shape[1]}x{out[0].image.shape[0]}; one camera setting per run")
        if not out:
            check_intrinsics_for_image(K, img.shape[1], img.shape[0], str(p))
        undistorted = False
        if dist is not None and np.any(np.asarray(dist, np.float64) != 0):
            img = _undistort_uint8(img, K, dist)
            undistorted = True
        out.append(Photo(name=p.name, path=p, image=img, undistorted=undistorted))
    return out


def _undistort_uint8(img: np.ndarray, K: np.ndarray, dist: Sequence[float]) -> np.ndarray:
    # The package's one undistortion (kspecpose.geometry.distortion, as PoseEstimator.estimate(dist=) uses).
    from kornia.core.exceptions import BaseError

    from kspecpose.geometry.distortion import undistort_photo

    try:
        return undistort_photo(img, K, dist)
    except BaseError as exc:
        raise LabelError(f"dist: {exc}") from None


def detect_boards(
    photos: Sequence[Photo], spec: BoardSpec, K: np.ndarray, min_corners: int = 6, max_error_px: float = 1.5, outlier_px: float = 1.0, progress: bool = False, where: Any = ""
) -> list[BoardPose]:
    """The board pose in every photo (:func:`estimate_board_pose`); raises when it is found in none.

    Raises:
        LabelError: no photo shows the board (naming the board settings and, when markers of
            another dictionary or layout were seen, saying so).
    """
    from tqdm.auto import tqdm

    det = board_detector(spec, K)
    poses = [
        estimate_board_pose(ph.image, spec, K, None, min_corners=min_corners, max_error_px=max_error_px, outlier_px=outlier_px, detector=det)
        for ph in tqdm(photos, desc="board", disable=not progress)
    ]
    if not any(bp.found for bp in poses):
        reasons = sorted({bp.reason for bp in poses})
        raise LabelError(
            f"board={where or spec.describe()}: no ChArUco board ({spec.describe()}) found in any of the {len(photos)} images "
            f"in {photos[0].path.parent}: {'; '.join(reasons)}. Check that the board file matches the printed board."
        )
    return poses
