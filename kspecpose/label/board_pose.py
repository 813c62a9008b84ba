"""Camera pose from a photo of the ChArUco board: OpenCV detection, planar PnP, Levenberg-Marquardt refinement.

Convention:
    The result is board-to-camera (``x_cam = R @ x_board + t``), mm, OpenCV camera;
    the board frame is the one of :mod:`kspecpose.label.board`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from kspecpose.label.board import BoardSpec, import_cv2


@dataclass
class BoardPose:
    """The board's pose in one image, or why there is none.

    Attributes:
        found: True when the pose passed every check.
        R: (3, 3) board-to-camera rotation; t: (3,) translation, mm (identity / zeros when not found).
        num_corners: ChArUco corners the pose was solved from (of :attr:`BoardSpec.num_corners`).
        num_rejected: detected corners dropped as outliers.
        num_markers: ArUco markers of the board's dictionary detected.
        rms_px: RMS reprojection error of the corners after refinement, px (inf when not solved).
        max_px: largest corner reprojection error, px.
        reason: why the image is skipped ("" when found).
    """

    found: bool
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))
    num_corners: int = 0
    num_markers: int = 0
    num_rejected: int = 0
    rms_px: float = float("inf")
    max_px: float = float("inf")
    reason: str = ""

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"found": self.found, "num_corners": self.num_corners, "num_markers": self.num_markers, "num_rejected": self.num_rejected, "reason": self.reason}
        if np.isfinite(self.rms_px):
            out.update(rms_px=round(float(self.rms_px), 4), max_px=round(float(self.max_px), 4))
        if self.found:
            out.update(R_b2c=[float(v) for v in self.R.reshape(9)], t_b2c=[float(v) for v in self.t.reshape(3)])
        return out


def intrinsics_matrix(K: Any) -> np.ndarray:
    """``[fx, fy, cx, cy]`` or 9 numbers (row-major 3x3) as a (3, 3) float64 matrix.

    Example:
        >>> intrinsics_matrix([600, 610, 320, 240])[:2].tolist()
        [[600.0, 0.0, 320.0], [0.0, 610.0, 240.0]]
    """
    try:
        k = np.asarray(K, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f"K: expected [fx, fy, cx, cy] or 9 numbers, got {K!r:.80}") from None
    if k.size == 4:
        k = np.array([k[0], 0.0, k[2], 0.0, k[1], k[3], 0.0, 0.0, 1.0])
    if k.size != 9:
        raise ValueError(f"K: expected [fx, fy, cx, cy] or 9 numbers, got {k.size} numbers")
    m = k.reshape(3, 3)
    if not np.isfinite(m).all() or m[0, 0] <= 0 or m[1, 1] <= 0 or not np.allclose(m[2], [0, 0, 1]):
        raise ValueError(f"K: expected finite fx, fy > 0 and last row [0, 0, 1], got {m.reshape(-1).tolist()}")
    return m


def check_intrinsics_for_image(K: np.ndarray, width: int, height: int, where: str, tolerance: float = 0.2) -> None:
    """Raise when K cannot belong to a ``width`` x ``height`` image: the principal point is more than
    ``tolerance`` of the image size from its centre (the usual sign of a K calibrated at another resolution)."""
    cx, cy = float(K[0, 2]), float(K[1, 2])
    if abs(cx - (width - 1) / 2) > tolerance * width or abs(cy - (height - 1) / 2) > tolerance * height:
        raise ValueError(
            f"K: principal point ({cx:.1f}, {cy:.1f}) does not fit the {width}x{height} image {where} "
            f"(expected near ({(width - 1) / 2:.1f}, {(height - 1) / 2:.1f})); was K calibrated at another image size?"
        )


def _gray(image: np.ndarray) -> np.ndarray:
    img = np.asarray(image)
    if img.dtype != np.uint8:
        img = np.clip(np.round(img.astype(np.float64) * 255.0), 0, 255).astype(np.uint8)
    if img.ndim == 3:
        img = import_cv2().cvtColor(np.ascontiguousarray(img[..., :3]), import_cv2().COLOR_RGB2GRAY)
    return img


def board_detector(spec: BoardSpec, K: np.ndarray | None = None, dist: np.ndarray | None = None) -> Any:
    """A ``cv2.aruco.CharucoDetector`` for ``spec`` (marker refinement on; K/dist help corner interpolation)."""
    cv2 = import_cv2()
    cp = cv2.aruco.CharucoParameters()
    cp.tryRefineMarkers = True
    if K is not None:
        cp.cameraMatrix = np.asarray(K, dtype=np.float64)
        cp.distCoeffs = np.zeros(5) if dist is None else np.asarray(dist, dtype=np.float64).reshape(-1)
    dp = cv2.aruco.DetectorParameters()
    dp.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    return cv2.aruco.CharucoDetector(spec.cv_board(), cp, dp)


def estimate_board_pose(
    image: np.ndarray,
    spec: BoardSpec,
    K: np.ndarray,
    dist: np.ndarray | None = None,
    min_corners: int = 6,
    max_error_px: float = 1.5,
    outlier_px: float = 1.0,
    detector: Any | None = None,
) -> BoardPose:
    """Detect the board and solve its pose: IPPE planar PnP on the ChArUco corners, then ``solvePnPRefineLM``.

    Args:
        image: (H, W, 3) RGB or (H, W) gray, uint8 or float in [0, 1].
        spec: the printed board.
        K: (3, 3) intrinsics; dist: OpenCV distortion coefficients or None.
        min_corners: fewer detected corners (or corners all on one line) -> not found.
        max_error_px: a larger RMS reprojection error after refinement -> not found (a wrong board
            config or a bad detection; never kept as a guess).
        outlier_px: corners reprojected further than this (and than 3 robust sigmas of the others)
            are dropped one at a time before the final refinement (e.g. a part lying on a corner).
        detector: a :func:`board_detector` to reuse across images.

    Returns:
        :class:`BoardPose`; ``found=False`` with a ``reason`` instead of raising.

    Example:
        >>> spec = BoardSpec(5, 4, 30.0, 22.0, "DICT_4X4_50")
        >>> K = np.array([[500., 0, 319.5], [0, 500., 239.5], [0, 0, 1]])
        >>> estimate_board_pose(np.full((480, 640), 255, np.uint8), spec, K).reason
        'no markers of the board found'
    """
    cv2 = import_cv2()
    K = np.asarray(K, dtype=np.float64)
    dist_v = np.zeros(5) if dist is None else np.asarray(dist, dtype=np.float64).reshape(-1)
    det = detector if detector is not None else board_detector(spec, K, dist)
    corners, ids, marker_corners, marker_ids = det.detectBoard(_gray(image))
    n_markers = 0 if marker_ids is None else len(marker_ids)
    n = 0 if ids is None else len(ids)
    if n_markers == 0:
        return BoardPose(False, reason="no markers of the board found")
    if n < max(4, int(min_corners)):
        return BoardPose(False, num_corners=n, num_markers=n_markers, reason=f"{n} board corners found, need {max(4, int(min_corners))}")
    obj, img = spec.cv_board().matchImagePoints(corners, ids)
    obj, img = obj.reshape(-1, 3).astype(np.float64), img.reshape(-1, 2).astype(np.float64)
    # Corners on one line (a single row of the board) leave the pose unconstrained.
    spread = np.linalg.svd(obj[:, :2] - obj[:, :2].mean(0), compute_uv=False)
    if spread[1] < 0.5 * spec.square_mm:
        return BoardPose(False, num_corners=n, num_markers=n_markers, reason="board corners found lie on one line")
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist_v, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        return BoardPose(False, num_corners=n, num_markers=n_markers, reason="solvePnP failed")
    keep = np.ones(len(obj), bool)
    while True:
        rvec, tvec = cv2.solvePnPRefineLM(obj[keep], img[keep], K, dist_v, rvec, tvec)
        proj, _ = cv2.projectPoints(obj, rvec, tvec, K, dist_v)
        err = np.linalg.norm(proj.reshape(-1, 2) - img, axis=1)
        # A part lying on a corner pulls its sub-pixel estimate away: drop such corners one at a
        # time (worst first) while they are far outside the others' spread.
        thr = max(float(outlier_px), 3.0 * 1.4826 * float(np.median(err[keep])))
        worst_k = int(np.argmax(np.where(keep, err, -1.0)))
        if err[worst_k] <= thr or keep.sum() <= max(4, int(min_corners)):
            break
        keep[worst_k] = False
    rms, worst = float(np.sqrt(np.mean(err[keep] ** 2))), float(err[keep].max())
    R = cv2.Rodrigues(rvec)[0]
    t = tvec.reshape(3).astype(np.float64)
    common = dict(num_corners=int(keep.sum()), num_markers=n_markers, num_rejected=int((~keep).sum()), rms_px=rms, max_px=worst)
    if not np.isfinite(rms) or rms > max_error_px:
        return BoardPose(False, **common, reason=f"reprojection error {rms:.2f} px > max_error_px={max_error_px:g} (does board.yaml match the printed board?)")
    if t[2] <= 0 or R[2, 2] <= 0:
        # z into the board must point away from the camera: the printed side faces it.
        return BoardPose(False, **common, reason="board pose behind the camera or seen from its back")
    return BoardPose(True, R=R, t=t, **common)
