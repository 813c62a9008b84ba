"""``kspecpose label key=value ...``: photos of parts on a ChArUco board -> a BOP dataset (``conf/label.yaml``)."""

from __future__ import annotations

import logging
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from kspecpose.atomic import atomic_write

log = logging.getLogger(__name__)

REQUIRED = ("images", "K", "board", "output_dir")


@dataclass
class AlignOutcome:
    """The manual-alignment step's files, when it ran and stopped for confirmation."""

    overlay: Path
    part_poses: Path


def _container(value: Any) -> Any:
    return OmegaConf.to_container(value, resolve=True) if OmegaConf.is_config(value) else value


def _align(cfg: DictConfig, photos, poses, K, models, aliases, parts, out: Path):
    """The manual path: align every part of ``parts`` once in one photo; returns part poses, or stops for confirmation."""
    import numpy as np
    import torch

    from kspecpose.data.bop import write_image
    from kspecpose.label import LabelError, align_parts, save_part_poses
    from kspecpose.viz.overlay import draw_pose_overlay

    a = cfg.align
    try:
        boxes = np.asarray(_container(a.boxes), dtype=np.float64).reshape(-1, 4)
    except (TypeError, ValueError):
        raise LabelError(f"align.boxes: expected [[x1, y1, x2, y2], ...], got {_container(a.boxes)!r:.80}") from None
    if len(boxes) != len(parts):
        raise LabelError(f"align.boxes: {len(boxes)} boxes for {len(parts)} parts; give one box per entry of parts=, in order")
    if a.image is None:
        k = next(i for i, bp in enumerate(poses) if bp.found)
    elif str(a.image).isdigit():
        k = int(a.image)
        if k >= len(photos):
            raise LabelError(f"align.image: index {k} out of range (there are {len(photos)} photos)")
    else:
        names = [ph.name for ph in photos]
        if str(a.image) not in names:
            raise LabelError(f"align.image: no photo named {a.image!r} in images={cfg.images}")
        k = names.index(str(a.image))
    if not poses[k].found:
        raise LabelError(f"align.image: the board was not found in {photos[k].name} ({poses[k].reason}); pick another photo")
    obj_ids = [aliases[str(p)] for p in parts]
    found, est = align_parts(photos[k].image, K, poses[k].R, poses[k].t, models, obj_ids, boxes, templates=_container(a.templates), backend=str(cfg.backend))
    (out / "align").mkdir(parents=True, exist_ok=True)
    names = {i: str(p) for i, p in zip(obj_ids, parts)}
    save_part_poses(out / "align" / "part_poses.json", found, names)
    pic = draw_pose_overlay(photos[k].image, torch.from_numpy(K).float(), est, models, render_backend=str(cfg.backend))
    atomic_write(out / "align" / "overlay.png", lambda tmp: write_image(tmp, pic))
    if not bool(a.confirm):
        return AlignOutcome(out / "align" / "overlay.png", out / "align" / "part_poses.json")
    return found


def run(cfg: DictConfig):
    """Label as configured; returns a :class:`~kspecpose.label.LabelResult`, or :class:`AlignOutcome` when the
    manual alignment waits for confirmation. Everything is validated before anything is written."""
    from kspecpose.data.scenes import resolve_models
    from kspecpose.label import (
        LabelError,
        detect_boards,
        intrinsics_matrix,
        load_board,
        load_part_poses,
        load_photos,
        part_aliases,
        part_names_in_file,
        write_label_scene,
    )

    missing = [k for k in REQUIRED if OmegaConf.is_missing(cfg, k)]
    if missing:
        raise LabelError(f"missing setting(s): {', '.join(f'{k}=' for k in missing)} (see conf/label.yaml)")
    spec = load_board(cfg.board)
    K = intrinsics_matrix(_container(cfg.K))
    dist = _container(cfg.dist)
    parts = _container(cfg.parts)
    if cfg.part_poses is None and (parts is None or _container(cfg.align.boxes) is None):
        raise LabelError("part_poses: not given; give part_poses=FILE.json, or parts=[...] with align.boxes=[[x1,y1,x2,y2],...] to align them in one photo")
    models: dict[int, Any] = {}
    aliases: dict[str, int] = {}
    if parts is None and cfg.part_poses is not None:
        parts = part_names_in_file(cfg.part_poses)
    if parts is not None:
        parts = [parts] if isinstance(parts, (str, int)) else list(parts)
        try:
            models = resolve_models(parts)
        except ValueError as exc:
            raise LabelError(f"parts: {exc}") from None
        aliases = part_aliases(parts, models)
    part_list = load_part_poses(cfg.part_poses, aliases) if cfg.part_poses is not None else None
    photos = load_photos(cfg.images, K, dist)
    poses = detect_boards(photos, spec, K, int(cfg.min_corners), float(cfg.max_error_px), float(cfg.outlier_px), progress=bool(cfg.progress), where=cfg.board)
    for ph, bp in zip(photos, poses):
        if bp.found:
            log.info("%s: board pose from %d corners, rms %.3f px (max %.3f)", ph.name, bp.num_corners, bp.rms_px, bp.max_px)
        else:
            log.warning("%s: skipped: %s", ph.name, bp.reason)
    out = Path(cfg.output_dir)
    if part_list is None:
        aligned = _align(cfg, photos, poses, K, models, aliases, parts, out)
        if isinstance(aligned, AlignOutcome):
            return aligned
        part_list = aligned
    report = {"images_dir": str(cfg.images), "board_file": str(cfg.board), "part_poses_file": None if cfg.part_poses is None else str(cfg.part_poses)}
    return write_label_scene(
        out, photos, K, poses, part_list, models, spec, split=str(cfg.split), scene_id=int(cfg.scene_id), backend=str(cfg.backend), progress=bool(cfg.progress), extra_report=report
    )


def main(argv: list[str] | None = None) -> int:
    """Entry point: ``argv`` are Hydra overrides (``key=value``); returns the exit status."""
    from hydra.errors import HydraException

    from kspecpose.training import compose_config

    logging.basicConfig(level=logging.INFO, format="%(message)s")
    argv = list(sys.argv[1:] if argv is None else argv)
    if any(a in ("-h", "--help", "help") for a in argv):
        print("usage: kspecpose label images=DIR K=[fx,fy,cx,cy] board=board.yaml parts=[...] part_poses=FILE.json output_dir=OUT\n")
        print(OmegaConf.to_yaml(compose_config([], config_name="label")))
        return 0
    try:
        result = run(compose_config(argv, config_name="label"))
    except (ValueError, OSError, HydraException) as exc:
        # Config and data errors as one line (each names its file or setting), not a traceback.
        print(f"kspecpose label: error: {exc}", file=sys.stderr)
        return 2
    if isinstance(result, AlignOutcome):
        print(f"aligned the parts: check {result.overlay}, then rerun with align.confirm=true (or part_poses={result.part_poses})")
        return 0
    for name, reason in result.skipped:
        print(f"skipped {name}: {reason}")
    if result.already_complete:
        print(f"{result.scene_dir}: already labelled with these settings; nothing to do")
        return 0
    print(
        f"{result.scene_dir}: {len(result.labelled)} images labelled ({result.resumed} resumed), {len(result.skipped)} skipped, "
        f"in {result.seconds:.1f} s; check {result.contact_sheet}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
