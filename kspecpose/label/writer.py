"""Propagate the parts' board poses to every photo and write one BOP scene, atomically and resumably.

The scene is built in a hidden ``.{scene_id:06d}.partial`` folder beside its final place;
each finished image leaves a small record there, so a killed run resumes where it
stopped (with the same settings), and the folder is renamed into place only when complete.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from kspecpose.atomic import atomic_write_text
from kspecpose.data.bop import (
    save_json,
    scene_camera_entry,
    scene_gt_entry,
    write_image,
    write_mask,
)
from kspecpose.label.board import BoardSpec
from kspecpose.label.board_pose import BoardPose
from kspecpose.label.masks import InstanceMaskRenderer
from kspecpose.label.part_poses import PartOnBoard, parts_in_camera
from kspecpose.label.photos import LabelError, Photo

REPORT = "kspecpose_label.json"
CONTACT_SHEET = "contact_sheet.jpg"


@dataclass
class LabelResult:
    """What ``kspecpose label`` wrote.

    Attributes:
        scene_dir: the BOP scene folder (``OUT/{split}/{scene_id:06d}``).
        labelled: ``(im_id, file name, rms_px)`` of the labelled photos.
        skipped: ``(file name, reason)`` of the photos without a usable board pose.
        resumed: images taken from an interrupted earlier run; already_complete: the scene
            existed with the same settings and was left as it was.
        seconds: wall time.
    """

    scene_dir: Path
    labelled: list[tuple[int, str, float]] = field(default_factory=list)
    skipped: list[tuple[str, str]] = field(default_factory=list)
    resumed: int = 0
    already_complete: bool = False
    seconds: float = 0.0

    @property
    def contact_sheet(self) -> Path:
        return self.scene_dir / CONTACT_SHEET


def _settings_key(photos: Sequence[Photo], K: np.ndarray, spec: BoardSpec, poses: Sequence[BoardPose], parts: Sequence[PartOnBoard], backend: str) -> str:
    content = {
        "images": [[ph.name, list(ph.image.shape), ph.path.stat().st_size, ph.path.stat().st_mtime_ns, ph.undistorted] for ph in photos],
        "K": np.round(K, 9).reshape(-1).tolist(),
        "board": spec.to_dict(),
        "found": [bp.found for bp in poses],
        "parts": [[p.obj_id, np.round(p.R, 9).reshape(-1).tolist(), np.round(p.t, 6).tolist()] for p in parts],
        "backend": backend,
    }
    return hashlib.sha1(json.dumps(content, sort_keys=True).encode()).hexdigest()


def _write_json(path: Path, content: Any) -> None:
    atomic_write_text(path, json.dumps(content, indent=1))


@dataclass
class _Posed:
    obj_id: int
    R: Any
    t: Any


def draw_label_tile(photo: Photo, K: np.ndarray, bp: BoardPose, obj_ids: Sequence[int], R: np.ndarray | None, t: np.ndarray | None, models: Mapping[int, Any], spec: BoardSpec, backend: str) -> np.ndarray:
    """One contact-sheet tile: the parts' rendered edges and axes, the board axes, and the image's verdict."""
    import cv2
    import torch
    from PIL import Image, ImageDraw

    from kspecpose.viz.overlay import draw_pose_overlay

    img = photo.image.copy()
    if bp.found and R is not None and t is not None:
        rvec = cv2.Rodrigues(bp.R)[0]
        cv2.drawFrameAxes(img, K, np.zeros(5), rvec, bp.t.reshape(3, 1), 2.0 * spec.square_mm, 2)
        posed = [_Posed(i, torch.from_numpy(r), torch.from_numpy(tt)) for i, r, tt in zip(obj_ids, R, t)]
        img = draw_pose_overlay(img, torch.from_numpy(K), posed, models, render_backend=backend)
        text, colour = f"{photo.name}: {bp.num_corners} corners, rms {bp.rms_px:.2f} px", (255, 255, 255)
    else:
        text, colour = f"{photo.name}: SKIPPED, {bp.reason}", (255, 60, 60)
    pil = Image.fromarray(img)
    draw = ImageDraw.Draw(pil)
    draw.rectangle([0, 0, pil.width, 14], fill=(0, 0, 0))
    draw.text((3, 1), text[:110], fill=colour)
    return np.asarray(pil)


def write_label_scene(
    output_dir: str | Path,
    photos: Sequence[Photo],
    K: np.ndarray,
    board_poses: Sequence[BoardPose],
    parts: Sequence[PartOnBoard],
    models: Mapping[int, Any],
    spec: BoardSpec,
    split: str = "test",
    scene_id: int = 1,
    backend: str = "torch",
    progress: bool = False,
    extra_report: Mapping[str, Any] | None = None,
) -> LabelResult:
    """Write the BOP scene: images, ``scene_camera`` / ``scene_gt`` / ``scene_gt_info``, masks, contact sheet and report.

    Also the dataset's ``models/`` folder (for :class:`~kspecpose.data.bop.BopDataset` and
    ``kspecpose evaluate``). Photos whose ``board_poses`` entry is not found are listed
    in the report and left out of the scene.

    Args:
        photos: the photos; ``board_poses``: one per photo (board-to-camera).
        parts: part instances (object-to-board); models: ``{obj_id: ObjectModel}`` covering them.

    Raises:
        LabelError: the scene folder already holds a labelling made with other settings.
    """
    from tqdm.auto import tqdm

    from kspecpose.data.generate import write_models
    from kspecpose.data.visualize import image_grid

    start = time.perf_counter()
    root = Path(output_dir)
    split_dir = root / split
    final = split_dir / f"{int(scene_id):06d}"
    key = _settings_key(photos, K, spec, board_poses, parts, backend)
    result = LabelResult(scene_dir=final)
    for im_id, (ph, bp) in enumerate(zip(photos, board_poses)):
        if bp.found:
            result.labelled.append((im_id, ph.name, float(bp.rms_px)))
        else:
            result.skipped.append((ph.name, bp.reason))
    if final.is_dir():
        old = json.loads((final / REPORT).read_text()) if (final / REPORT).is_file() else {}
        if old.get("settings_key") != key:
            raise LabelError(f"{final}: already holds a labelling made from other images or settings; use another output_dir (or delete it)")
        result.already_complete = True
        result.seconds = time.perf_counter() - start
        return result
    used = sorted({p.obj_id for p in parts})
    try:
        write_models(root / "models", {i: models[i] for i in used})
    except ValueError as exc:
        raise LabelError(str(exc)) from None
    partial = split_dir / f".{int(scene_id):06d}.partial"
    if (partial / "settings_key").is_file() and (partial / "settings_key").read_text().strip() != key:
        shutil.rmtree(partial)
    for sub in ("rgb", "mask", "mask_visib", "done"):
        (partial / sub).mkdir(parents=True, exist_ok=True)
    (partial / "settings_key").write_text(key)

    h, w = photos[0].image.shape[:2]
    masker = InstanceMaskRenderer(h, w, backend=backend)
    obj_ids = [p.obj_id for p in parts]
    scene_gt, scene_camera, scene_gt_info, tiles, per_image = {}, {}, {}, [], []
    for im_id, (ph, bp) in enumerate(tqdm(list(zip(photos, board_poses)), desc="label", disable=not progress)):
        per_image.append({"im_id": im_id, "file": ph.name, **bp.to_json()})
        if not bp.found:
            tiles.append(draw_label_tile(ph, K, bp, obj_ids, None, None, models, spec, backend))
            continue
        R, t = parts_in_camera(bp.R, bp.t, parts)
        record_path = partial / "done" / f"{im_id:06d}.json"
        if record_path.is_file():
            record = json.loads(record_path.read_text())
            result.resumed += 1
        else:
            m = masker(models, obj_ids, R, t, K)
            ext = ".png" if ph.undistorted else ph.path.suffix.lower()
            dst = partial / "rgb" / f"{im_id:06d}{ext}"
            if ph.undistorted:
                write_image(dst, ph.image)
            else:
                shutil.copyfile(ph.path, dst)
            for g in range(len(parts)):
                write_mask(partial / "mask" / f"{im_id:06d}_{g:06d}.png", m.masks[g])
                write_mask(partial / "mask_visib" / f"{im_id:06d}_{g:06d}.png", m.masks_visib[g])
            record = {
                "scene_gt": [scene_gt_entry(o, r, tt) for o, r, tt in zip(obj_ids, R, t)],
                "scene_camera": scene_camera_entry(K, 1.0, bp.R, bp.t),
                "scene_gt_info": m.gt_info,
            }
            # Written last: its presence means the image's files are complete.
            _write_json(record_path, record)
        scene_gt[im_id], scene_camera[im_id], scene_gt_info[im_id] = record["scene_gt"], record["scene_camera"], record["scene_gt_info"]
        tiles.append(draw_label_tile(ph, K, bp, obj_ids, R, t, models, spec, backend))
    save_json(partial / "scene_gt.json", scene_gt)
    save_json(partial / "scene_camera.json", scene_camera)
    save_json(partial / "scene_gt_info.json", scene_gt_info)
    cols = min(4, len(tiles))
    tile_w = min(w, 480)
    write_image(partial / CONTACT_SHEET, image_grid(tiles, cols=cols, tile_size=(tile_w, int(round(h * tile_w / w)))))
    report = {
        "settings_key": key,
        "board": spec.to_dict(),
        "K": K.reshape(-1).tolist(),
        "parts": [p.to_json(getattr(models[p.obj_id], "name", str(p.obj_id))) for p in parts],
        "images": per_image,
        "skipped": [{"file": n, "reason": r} for n, r in result.skipped],
        **dict(extra_report or {}),
    }
    _write_json(partial / REPORT, report)
    shutil.rmtree(partial / "done")
    (partial / "settings_key").unlink()
    os.rename(partial, final)
    result.seconds = time.perf_counter() - start
    return result
