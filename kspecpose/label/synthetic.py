"""Synthetic photos of parts on a printed ChArUco board, with exact poses: for tests and for trying ``kspecpose label``.

The board texture is OpenCV's own drawing, warped into each view by the exact
homography of the board plane (rendered at 2x and area-downsampled); the parts are
shaded by :func:`~kspecpose.render.render_rgb` over it; then blur and sensor noise.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from kspecpose.label.board import BoardSpec, import_cv2, board_image
from kspecpose.label.part_poses import PartOnBoard, parts_in_camera

# The z-up frame look_at expects, from the board frame (z into the board): a half turn about x.
BOARD_TO_UP = np.diag([1.0, -1.0, -1.0])


@dataclass
class BoardPhotos:
    """Rendered views. V = number of views.

    Attributes:
        images: V (H, W, 3) uint8 RGB.
        K: (3, 3) intrinsics.
        R_b2c: (V, 3, 3), t_b2c: (V, 3) mm, the true board-to-camera poses.
        hidden: indices of the views where the board is covered (no pose should be found).
    """

    images: list[np.ndarray]
    K: np.ndarray
    R_b2c: np.ndarray
    t_b2c: np.ndarray
    hidden: list[int]


def part_resting_on_board(model: Any, x_mm: float, y_mm: float, yaw_deg: float = 0.0, stable_index: int = 0) -> PartOnBoard:
    """A part lying in one of its stable poses on the board with its footprint centred at board ``(x_mm, y_mm)``.

    Example:
        >>> import trimesh
        >>> from kspecpose.objects import ObjectModel
        >>> cube = ObjectModel.from_trimesh(trimesh.creation.box((20., 20., 20.)), obj_id=3)
        >>> p = part_resting_on_board(cube, 50.0, 40.0)
        >>> [round(float(v), 6) + 0.0 for v in (p.R @ cube.vertices.T).T.max(0) + p.t]  # touches the board (z = 0)
        [60.0, 50.0, 0.0]
    """
    from kspecpose.data.scenes import rotation_z, stable_poses

    rests, _ = stable_poses(model)
    R_up = rotation_z(math.radians(yaw_deg)) @ rests[min(stable_index, len(rests) - 1)]
    R = BOARD_TO_UP @ R_up
    v = model.vertices @ R.T
    lo, hi = v.min(0), v.max(0)
    t = np.array([x_mm - 0.5 * (lo[0] + hi[0]), y_mm - 0.5 * (lo[1] + hi[1]), -hi[2]])
    return PartOnBoard(int(model.obj_id), R, t)


def board_view(spec: BoardSpec, distance_mm: float, elevation_deg: float, azimuth_deg: float, roll_deg: float = 0.0, target_mm: Sequence[float] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Board-to-camera pose of a camera ``distance_mm`` from a board point (default its centre), above the board."""
    from kspecpose.data.scenes import look_at

    w, h = spec.size_mm
    target_b = np.array([w / 2, h / 2, 0.0]) if target_mm is None else np.array([*target_mm[:2], 0.0])
    el, az = math.radians(elevation_deg), math.radians(azimuth_deg)
    target = BOARD_TO_UP @ target_b
    eye = target + distance_mm * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    R_u2c, t_u2c = look_at(eye, target, math.radians(roll_deg))
    return R_u2c @ BOARD_TO_UP, t_u2c


def warp_board(spec: BoardSpec, R_b2c: np.ndarray, t_b2c: np.ndarray, K: np.ndarray, background: np.ndarray, margin_mm: float = 8.0, px_per_mm: float = 6.0) -> np.ndarray:
    """The printed board (white margin ``margin_mm``) seen by camera K at the pose, over ``background`` (H, W, 3) uint8."""
    cv2 = import_cv2()
    h, w = background.shape[:2]
    tex = cv2.cvtColor(board_image(spec, px_per_mm, margin_mm), cv2.COLOR_GRAY2RGB)
    m = round(margin_mm * px_per_mm)
    # Texture pixel u (centre) shows board x = (u + 0.5 - m) / px_per_mm (see board_image).
    A = np.array([[1 / px_per_mm, 0, (0.5 - m) / px_per_mm], [0, 1 / px_per_mm, (0.5 - m) / px_per_mm], [0, 0, 1]])
    # 2x supersampling: low-res pixel u is the mean of high-res pixels 2u, 2u + 1, centred at 2u + 0.5.
    K2 = np.array([[2 * K[0, 0], 0, 2 * K[0, 2] + 0.5], [0, 2 * K[1, 1], 2 * K[1, 2] + 0.5], [0, 0, 1]])
    H = K2 @ np.column_stack([R_b2c[:, 0], R_b2c[:, 1], t_b2c]) @ A
    big = cv2.resize(background, (2 * w, 2 * h), interpolation=cv2.INTER_NEAREST)
    big = cv2.warpPerspective(tex, H, (2 * w, 2 * h), dst=big, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_TRANSPARENT)
    return cv2.resize(big, (w, h), interpolation=cv2.INTER_AREA)


def render_board_photos(
    spec: BoardSpec,
    models: Mapping[int, Any],
    parts: Sequence[PartOnBoard],
    K: np.ndarray,
    width: int,
    height: int,
    views: Sequence[tuple[float, float, float, float]],
    hidden: Sequence[int] = (),
    blur_sigma: float = 0.6,
    noise_sigma: float = 2.0,
    seed: int = 0,
) -> BoardPhotos:
    """Photos of ``parts`` on the board from ``views`` = ``(distance_mm, elevation_deg, azimuth_deg, roll_deg)``.

    In the ``hidden`` views a grey cloth covers the board (the parts stay visible).
    ``noise_sigma`` is in 8-bit grey levels.
    """
    import torch

    from kspecpose.render import render_rgb

    cv2 = import_cv2()
    rng = np.random.default_rng(seed)
    ids = [p.obj_id for p in parts]
    images, Rs, ts = [], [], []
    for v, (dist, el, az, roll) in enumerate(views):
        R_bc, t_bc = board_view(spec, dist, el, az, roll)
        table = np.clip(rng.normal(120, 6, (height, width, 3)), 0, 255).astype(np.uint8)
        table = cv2.GaussianBlur(table, (0, 0), 2.0)
        bg = table if v in hidden else warp_board(spec, R_bc, t_bc, K, table)
        R, t = parts_in_camera(R_bc, t_bc, parts)
        rgb = render_rgb(
            models, ids, torch.from_numpy(R).float(), torch.from_numpy(t).float(), torch.from_numpy(K).float(), height, width,
            background=torch.from_numpy(bg).permute(2, 0, 1).float() / 255.0, seed=seed + v, supersample=2,
        )
        img = rgb.image.permute(1, 2, 0).numpy().astype(np.float64) * 255.0
        if blur_sigma > 0:
            img = cv2.GaussianBlur(img, (0, 0), blur_sigma)
        img = img + rng.normal(0, noise_sigma, img.shape)
        images.append(np.clip(np.round(img), 0, 255).astype(np.uint8))
        Rs.append(R_bc)
        ts.append(t_bc)
    return BoardPhotos(images=images, K=np.asarray(K, np.float64), R_b2c=np.stack(Rs), t_b2c=np.stack(ts), hidden=sorted(int(h) for h in hidden))
