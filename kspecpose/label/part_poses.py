"""Each part's pose on the board: read from a JSON file, or aligned once in one image (template match + EdgeAlign).

Convention:
    A part pose is object-to-board (``x_board = R @ x_obj + t``), mm, in the board frame of
    :mod:`kspecpose.label.board`; composed with a board-to-camera pose it gives BOP's
    object-to-camera ``cam_R_m2c = R_b2c @ R``, ``cam_t_m2c = R_b2c @ t + t_b2c``.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from kspecpose.atomic import atomic_write_text


class PartPoseError(ValueError):
    """A part pose file or entry that cannot be used; the message names the file and the entry."""


@dataclass
class PartOnBoard:
    """One labelled part instance.

    Attributes:
        obj_id: BOP object id.
        R: (3, 3) object-to-board rotation; t: (3,) translation, mm.
    """

    obj_id: int
    R: np.ndarray
    t: np.ndarray

    def to_json(self, name: str) -> dict[str, Any]:
        return {"obj": name, "R": [float(v) for v in self.R.reshape(9)], "t": [float(v) for v in self.t.reshape(3)]}


def part_aliases(parts: Sequence[str | int], models: Mapping[int, Any]) -> dict[str, int]:
    """What ``"obj"`` may say in a part pose file: the ``parts=`` entry itself, the model name or the obj_id.

    ``models`` must come from :func:`kspecpose.data.scenes.resolve_models` of ``parts``
    (mesh files get the ids after the built-in ones, in the order given).
    """
    from kspecpose.objects import BUILTIN_NAMES

    out: dict[str, int] = {}
    next_mesh = len(BUILTIN_NAMES) + 1
    for p in parts:
        s = str(p)
        if s.isdigit():
            out[s] = int(s)
        elif s.lower().endswith((".ply", ".obj", ".stl")):
            out[s] = next_mesh
            next_mesh += 1
        else:
            from kspecpose.objects import builtin

            out[s] = int(builtin(s).obj_id)
    for obj_id, m in models.items():
        out.setdefault(str(getattr(m, "name", obj_id)), int(obj_id))
        out.setdefault(str(obj_id), int(obj_id))
    return out


def _rotation(value: Any, where: str) -> np.ndarray:
    try:
        R = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise PartPoseError(f"{where}['R']: expected 9 numbers (row-major), got {value!r:.80}") from None
    if R.size != 9 or not np.isfinite(R).all():
        raise PartPoseError(f"{where}['R']: expected 9 finite numbers (row-major), got {R.size}")
    R = R.reshape(3, 3)
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
        raise PartPoseError(f"{where}['R']: not a rotation matrix (R R^T = I, det = +1 to 1e-4)")
    # Re-orthonormalise the printed digits so composed poses stay exact rotations.
    u, _, vt = np.linalg.svd(R)
    return u @ vt


def read_part_pose_entries(path: str | Path) -> list[Any]:
    """The raw entries of a part pose file (a non-empty JSON list); errors name the file."""
    p = Path(path)
    if not p.is_file():
        raise PartPoseError(f"{p}: part pose file not found")
    try:
        content = json.loads(p.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise PartPoseError(f"{p}: invalid JSON at line {exc.lineno}, column {exc.colno}: {exc.msg}") from None
    except UnicodeDecodeError as exc:
        raise PartPoseError(f"{p}: not UTF-8 text ({exc})") from None
    if not isinstance(content, list) or not content:
        raise PartPoseError(f"{p}: expected a non-empty JSON list of {{'obj', 'R', 't'}} entries")
    return content


def part_names_in_file(path: str | Path) -> list[str]:
    """The ``"obj"`` values of a part pose file, in first-seen order (the parts when ``parts=`` is not given)."""
    names = [str(e["obj"]) for e in read_part_pose_entries(path) if isinstance(e, dict) and "obj" in e]
    if not names:
        raise PartPoseError(f"{path}: no entry has an 'obj' key")
    return list(dict.fromkeys(names))


def load_part_poses(path: str | Path, aliases: Mapping[str, int]) -> list[PartOnBoard]:
    """Read ``[{"obj": PART, "R": 9 numbers row-major, "t": 3 numbers mm}, ...]`` (object-to-board).

    Args:
        path: the JSON file.
        aliases: ``"obj"`` value -> obj_id (:func:`part_aliases`).

    Raises:
        PartPoseError: missing or malformed file, unknown part, bad R or t; the message names
            the file and the entry index.
    """
    p = Path(path)
    content = read_part_pose_entries(p)
    out = []
    for i, entry in enumerate(content):
        where = f"{p}: entry [{i}]"
        if not isinstance(entry, dict) or not {"obj", "R", "t"} <= set(entry):
            raise PartPoseError(f"{where}: expected an object with keys 'obj', 'R', 't'")
        name = str(entry["obj"])
        if name not in aliases:
            raise PartPoseError(f"{where}['obj']: part {name!r} is not among parts= ({', '.join(sorted(aliases))})")
        try:
            t = np.asarray(entry["t"], dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            raise PartPoseError(f"{where}['t']: expected 3 numbers in mm, got {entry['t']!r:.80}") from None
        if t.size != 3 or not np.isfinite(t).all():
            raise PartPoseError(f"{where}['t']: expected 3 finite numbers in mm")
        out.append(PartOnBoard(obj_id=aliases[name], R=_rotation(entry["R"], where), t=t))
    return out


def save_part_poses(path: str | Path, parts: Sequence[PartOnBoard], names: Mapping[int, str]) -> None:
    """Write a part pose file (the format :func:`load_part_poses` reads) atomically."""
    p = Path(path)
    text = "[\n" + ",\n".join("  " + json.dumps(part.to_json(names[part.obj_id])) for part in parts) + "\n]\n"
    atomic_write_text(p, text)


def parts_in_camera(R_b2c: np.ndarray, t_b2c: np.ndarray, parts: Sequence[PartOnBoard]) -> tuple[np.ndarray, np.ndarray]:
    """Object-to-camera poses of the parts seen with the board at (R_b2c (3, 3), t_b2c (3,)).

    Returns:
        R: (N, 3, 3), t: (N, 3) mm.

    Example:
        >>> part = PartOnBoard(1, np.eye(3), np.array([10., 0., 0.]))
        >>> R, t = parts_in_camera(np.eye(3), np.array([0., 0., 500.]), [part])
        >>> t.tolist()
        [[10.0, 0.0, 500.0]]
    """
    R = np.stack([R_b2c @ p.R for p in parts])
    t = np.stack([R_b2c @ p.t + t_b2c for p in parts])
    return R, t


def part_on_board(R_b2c: np.ndarray, t_b2c: np.ndarray, obj_id: int, R_m2c: np.ndarray, t_m2c: np.ndarray) -> PartOnBoard:
    """The inverse of :func:`parts_in_camera` for one part: object-to-camera -> object-to-board."""
    return PartOnBoard(int(obj_id), R_b2c.T @ np.asarray(R_m2c, np.float64), R_b2c.T @ (np.asarray(t_m2c, np.float64) - t_b2c))


def align_parts(
    image: np.ndarray,
    K: np.ndarray,
    R_b2c: np.ndarray,
    t_b2c: np.ndarray,
    models: Mapping[int, Any],
    obj_ids: Sequence[int],
    boxes: Any,
    templates: Mapping[str, Any] | None = None,
    backend: str = "torch",
) -> tuple[list[PartOnBoard], list[Any]]:
    """Align each part once in one image (the training-free path: template match in the box, then EdgeAlign).

    Args:
        image: (H, W, 3) uint8 photo in which the board pose (R_b2c, t_b2c) was solved.
        K: (3, 3) intrinsics.
        obj_ids: (N,) one per box; boxes: (N, 4) ``(x1, y1, x2, y2)`` px, tight around each part.
        templates: :class:`~kspecpose.coarse.TemplateSettings` fields (coarser grids build faster).

    Returns:
        the part-on-board poses and the cascade's :class:`~kspecpose.pipeline.PoseEstimate` list (for the overlay).
    """
    import torch

    from kspecpose.coarse import TemplateMatcher
    from kspecpose.pipeline import PoseEstimator
    from kspecpose.refine import EdgeAlignRefiner

    sub = {int(i): models[int(i)] for i in obj_ids}
    matcher = TemplateMatcher(sub, settings=dict(templates or {}) or None, backend=backend)
    est = PoseEstimator(sub, rough=matcher, edge_refiner=EdgeAlignRefiner(sub), device="cpu")
    found = est.estimate(image, torch.as_tensor(K, dtype=torch.float32), boxes=torch.as_tensor(boxes, dtype=torch.float32), obj_ids=list(obj_ids))
    parts = [part_on_board(R_b2c, t_b2c, e.obj_id, e.R.double().numpy(), e.t.double().numpy()) for e in found]
    return parts, found
