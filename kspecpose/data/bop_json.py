"""BOP annotation files: validated reading of ``scene_gt``, ``scene_camera``, ``scene_gt_info`` and ``models_info``
JSON, and the rows kspecpose writes into them.

Convention:
    Poses are BOP ``cam_R_m2c`` / ``cam_t_m2c`` (object-to-camera, mm); ``cam_K`` is the OpenCV 3 x 3 matrix, row-major.
    Every error names the file and the key path that is wrong (:class:`BopFormatError`).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from kspecpose.atomic import atomic_write_text


class BopFormatError(ValueError):
    """A BOP file that is missing, unreadable or malformed; the message names the file and the key."""


# --------------------------------------------------------------------------------------------- JSON
def load_json(path: str | Path) -> Any:
    """Parse a JSON file; syntax errors name the file, line and column."""
    p = Path(path)
    if not p.is_file():
        raise BopFormatError(f"{p}: file not found")
    try:
        with open(p, encoding="utf-8") as f:
            return json.load(f)
    except json.JSONDecodeError as exc:
        raise BopFormatError(f"{p}: invalid JSON at line {exc.lineno}, column {exc.colno}: {exc.msg}") from exc
    except UnicodeDecodeError as exc:
        raise BopFormatError(f"{p}: not UTF-8 text ({exc})") from exc


def save_json(path: str | Path, content: Mapping[Any, Any]) -> None:
    """Write a BOP JSON file atomically, one top-level key per line as bop_toolkit does."""
    p = Path(path)
    lines = []
    for k in sorted(content, key=lambda k: int(k)):
        lines.append(f'  "{int(k)}": {json.dumps(content[k], sort_keys=True)}')
    text = "{\n" + ",\n".join(lines) + "\n}\n" if lines else "{}\n"
    atomic_write_text(p, text)


def _where(path: Path, *keys: Any) -> str:
    parts = "".join(f"[{k}]" if isinstance(k, int) else f"['{k}']" for k in keys)
    return f"{path}: key {parts}" if parts else str(path)


def _int_keyed(content: Any, path: Path) -> dict[int, Any]:
    if not isinstance(content, dict):
        raise BopFormatError(f"{path}: expected a JSON object keyed by integer ids, got {type(content).__name__}")
    out = {}
    for k, v in content.items():
        try:
            out[int(k)] = v
        except (TypeError, ValueError):
            raise BopFormatError(f"{_where(path, k)}: expected an integer id as key") from None
    return out


def _get(entry: Any, key: str, path: Path, *where: Any) -> Any:
    if not isinstance(entry, dict):
        raise BopFormatError(f"{_where(path, *where)}: expected a JSON object, got {type(entry).__name__}")
    if key not in entry:
        raise BopFormatError(f"{_where(path, *where, key)}: missing (required)")
    return entry[key]


def _numbers(value: Any, n: int, path: Path, *where: Any) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise BopFormatError(f"{_where(path, *where)}: expected {n} numbers, got {value!r:.80}") from None
    if arr.size != n:
        raise BopFormatError(f"{_where(path, *where)}: expected {n} numbers, got {arr.size}")
    if not np.isfinite(arr).all():
        raise BopFormatError(f"{_where(path, *where)}: contains NaN or infinity")
    return arr


def _integer(value: Any, path: Path, *where: Any, minimum: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or float(value) != int(value):
        raise BopFormatError(f"{_where(path, *where)}: expected an integer, got {value!r:.80}")
    if minimum is not None and int(value) < minimum:
        raise BopFormatError(f"{_where(path, *where)}: expected an integer >= {minimum}, got {value}")
    return int(value)


def _number(value: Any, path: Path, *where: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise BopFormatError(f"{_where(path, *where)}: expected a finite number, got {value!r:.80}")
    return float(value)


def _list(value: Any, path: Path, *where: Any) -> list:
    if not isinstance(value, list):
        raise BopFormatError(f"{_where(path, *where)}: expected a JSON list, got {type(value).__name__}")
    return value


def load_scene_gt(path: str | Path) -> dict[int, list[dict[str, Any]]]:
    """Read and validate ``scene_gt.json``.

    Returns:
        ``{im_id: [{"obj_id": int, "cam_R_m2c": (3, 3) float64, "cam_t_m2c": (3,) float64 mm}, ...]}``.

    Raises:
        BopFormatError: naming the file and the key (e.g. ``['3'][1]['cam_t_m2c']``).
    """
    p = Path(path)
    out: dict[int, list[dict[str, Any]]] = {}
    for im_id, gts in _int_keyed(load_json(p), p).items():
        rows = []
        for i, gt in enumerate(_list(gts, p, str(im_id))):
            w = (str(im_id), i)
            rows.append(
                {
                    "obj_id": _integer(_get(gt, "obj_id", p, *w), p, *w, "obj_id", minimum=0),
                    "cam_R_m2c": _numbers(_get(gt, "cam_R_m2c", p, *w), 9, p, *w, "cam_R_m2c").reshape(3, 3),
                    "cam_t_m2c": _numbers(_get(gt, "cam_t_m2c", p, *w), 3, p, *w, "cam_t_m2c"),
                }
            )
        out[im_id] = rows
    return out


def load_scene_camera(path: str | Path) -> dict[int, dict[str, Any]]:
    """Read and validate ``scene_camera.json``.

    Returns:
        ``{im_id: {"cam_K": (3, 3), "depth_scale": float, ["cam_R_w2c": (3, 3), "cam_t_w2c": (3,)]}}``;
        ``depth_scale`` defaults to 1.0 when absent, as in bop_toolkit.
    """
    p = Path(path)
    out: dict[int, dict[str, Any]] = {}
    for im_id, cam in _int_keyed(load_json(p), p).items():
        w = (str(im_id),)
        K = _numbers(_get(cam, "cam_K", p, *w), 9, p, *w, "cam_K").reshape(3, 3)
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise BopFormatError(f"{_where(p, *w, 'cam_K')}: focal lengths fx, fy must be > 0, got {K[0, 0]}, {K[1, 1]}")
        entry: dict[str, Any] = {"cam_K": K, "depth_scale": 1.0}
        if "depth_scale" in cam:
            entry["depth_scale"] = _number(cam["depth_scale"], p, *w, "depth_scale")
            if entry["depth_scale"] <= 0:
                raise BopFormatError(f"{_where(p, *w, 'depth_scale')}: must be > 0, got {entry['depth_scale']}")
        if "cam_R_w2c" in cam:
            entry["cam_R_w2c"] = _numbers(cam["cam_R_w2c"], 9, p, *w, "cam_R_w2c").reshape(3, 3)
        if "cam_t_w2c" in cam:
            entry["cam_t_w2c"] = _numbers(cam["cam_t_w2c"], 3, p, *w, "cam_t_w2c")
        out[im_id] = entry
    return out


_GT_INFO_INT = ("px_count_all", "px_count_valid", "px_count_visib")


def load_scene_gt_info(path: str | Path) -> dict[int, list[dict[str, Any]]]:
    """Read and validate ``scene_gt_info.json``.

    Returns:
        ``{im_id: [{"bbox_obj": (4,) int64 xywh, "bbox_visib": (4,) int64, "px_count_all": int,
        "px_count_valid": int, "px_count_visib": int, "visib_fract": float}, ...]}``
        (``px_count_valid`` defaults to ``px_count_all`` when absent).
    """
    p = Path(path)
    out: dict[int, list[dict[str, Any]]] = {}
    for im_id, infos in _int_keyed(load_json(p), p).items():
        rows = []
        for i, info in enumerate(_list(infos, p, str(im_id))):
            w = (str(im_id), i)
            row: dict[str, Any] = {}
            for key in ("bbox_obj", "bbox_visib"):
                row[key] = _numbers(_get(info, key, p, *w), 4, p, *w, key).astype(np.int64)
            for key in _GT_INFO_INT:
                if key == "px_count_valid" and key not in info:
                    continue
                row[key] = _integer(_get(info, key, p, *w), p, *w, key, minimum=0)
            row.setdefault("px_count_valid", row["px_count_all"])
            vf = _number(_get(info, "visib_fract", p, *w), p, *w, "visib_fract")
            if not 0.0 <= vf <= 1.0 + 1e-6:
                raise BopFormatError(f"{_where(p, *w, 'visib_fract')}: expected a fraction in [0, 1], got {vf}")
            row["visib_fract"] = vf
            rows.append(row)
        out[im_id] = rows
    return out


def load_models_info(path: str | Path) -> dict[int, dict[str, Any]]:
    """Read and validate ``models_info.json`` (diameter, box and BOP symmetries per obj_id)."""
    p = Path(path)
    out: dict[int, dict[str, Any]] = {}
    for obj_id, info in _int_keyed(load_json(p), p).items():
        w = (str(obj_id),)
        entry = dict(info)
        entry["diameter"] = _number(_get(info, "diameter", p, *w), p, *w, "diameter")
        for i, s in enumerate(_list(info.get("symmetries_discrete", []), p, *w, "symmetries_discrete")):
            _numbers(s, 16, p, *w, "symmetries_discrete", i)
        for i, s in enumerate(_list(info.get("symmetries_continuous", []), p, *w, "symmetries_continuous")):
            _numbers(_get(s, "axis", p, *w, "symmetries_continuous", i), 3, p, *w, "symmetries_continuous", i, "axis")
            if "offset" in s:
                _numbers(s["offset"], 3, p, *w, "symmetries_continuous", i, "offset")
        out[obj_id] = entry
    return out


def models_info_symmetries(info: Mapping[str, Any]) -> dict[str, Any]:
    """The symmetry part of a ``models_info`` entry (what :func:`kspecpose.geometry.canonical_pose` takes)."""
    return {k: info[k] for k in ("symmetries_discrete", "symmetries_continuous") if info.get(k)}


def scene_gt_entry(obj_id: int, R: np.ndarray, t: np.ndarray) -> dict[str, Any]:
    """One ``scene_gt.json`` row from a pose (R (3, 3), t (3,) mm)."""
    return {
        "cam_R_m2c": [float(x) for x in np.asarray(R, dtype=np.float64).reshape(9)],
        "cam_t_m2c": [float(x) for x in np.asarray(t, dtype=np.float64).reshape(3)],
        "obj_id": int(obj_id),
    }


def scene_camera_entry(K: np.ndarray, depth_scale: float, R_w2c: np.ndarray | None = None, t_w2c: np.ndarray | None = None) -> dict[str, Any]:
    """One ``scene_camera.json`` row."""
    out: dict[str, Any] = {"cam_K": [float(x) for x in np.asarray(K, dtype=np.float64).reshape(9)], "depth_scale": float(depth_scale)}
    if R_w2c is not None and t_w2c is not None:
        out["cam_R_w2c"] = [float(x) for x in np.asarray(R_w2c, dtype=np.float64).reshape(9)]
        out["cam_t_w2c"] = [float(x) for x in np.asarray(t_w2c, dtype=np.float64).reshape(3)]
    return out
