"""On-disk cache of edge templates, keyed by a hash of the mesh, its symmetries and the settings.

Files are ``.npz`` archives read with ``allow_pickle=False`` (a cache file can never run code),
written to a temporary file in the cache folder and moved into place with ``os.replace``, so a
reader sees either the old file or the complete new one. A file that cannot be read, was written
for another key or format, or fails the shape and range checks is rebuilt, never trusted.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from kspecpose.atomic import atomic_write
from kspecpose.objects.object_set import hash_mesh_bytes
from kspecpose.coarse.templates import (
    TEMPLATE_FORMAT_VERSION,
    EdgeTemplates,
    TemplateSettings,
    build_templates,
)

log = logging.getLogger(__name__)

CACHE_ENV = "KSPECPOSE_CACHE_DIR"


class TemplateCacheError(ValueError):
    """A template cache file that cannot be used; the message names the file and the problem."""


def default_cache_dir() -> Path:
    """``$KSPECPOSE_CACHE_DIR/templates``, else ``~/.cache/kspecpose/templates``."""
    root = os.environ.get(CACHE_ENV)
    base = Path(root) if root else Path.home() / ".cache" / "kspecpose"
    return base / "templates"


def template_cache_key(model: Any, settings: TemplateSettings) -> str:
    """SHA-256 over the mesh (vertex and face bytes), the BOP symmetries, the settings and the file format.

    Example:
        >>> import trimesh
        >>> from kspecpose.objects import ObjectModel
        >>> a = ObjectModel.from_trimesh(trimesh.creation.box((20., 20., 20.)), obj_id=1)
        >>> b = ObjectModel.from_trimesh(trimesh.creation.box((20., 20., 21.)), obj_id=1)
        >>> s = TemplateSettings()
        >>> template_cache_key(a, s) == template_cache_key(a, s), template_cache_key(a, s) == template_cache_key(b, s)
        (True, False)
    """
    h = hashlib.sha256()
    h.update(f"kspecpose-edge-templates-v{TEMPLATE_FORMAT_VERSION}".encode())
    hash_mesh_bytes(h, model)
    h.update(json.dumps(getattr(model, "symmetries", None) or {}, sort_keys=True, default=float).encode())
    h.update(json.dumps(settings.to_dict(), sort_keys=True).encode())
    return h.hexdigest()


def template_cache_path(cache_dir: str | Path, key: str) -> Path:
    return Path(cache_dir) / f"edge-templates-{key[:32]}.npz"


def save_templates(path: str | Path, templates: EdgeTemplates) -> Path:
    """Write ``templates`` to ``path`` atomically (temporary file in the same folder + ``os.replace``)."""
    path = Path(path)
    meta = {"format": TEMPLATE_FORMAT_VERSION, "key": templates.key, "settings": templates.settings.to_dict()}
    arrays = {name: getattr(templates, name).detach().cpu().numpy() for name in EdgeTemplates.TENSOR_FIELDS}

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as fh:
            np.savez(fh, meta=np.asarray(json.dumps(meta, sort_keys=True)), **arrays)
            fh.flush()
            os.fsync(fh.fileno())

    return atomic_write(path, write)


_DTYPES = {
    "points": np.float32,
    "normals": np.float32,
    "valid": np.bool_,
    "box_wh": np.float32,
    "center_offset": np.float32,
    "extent_mm": np.float32,
    "R": np.float32,
    "vp": np.int64,
    "ipr": np.int64,
    "bin_template": np.int64,
    "model_center": np.float32,
}


def _check_arrays(a: dict[str, np.ndarray], settings: TemplateSettings, where: str) -> None:
    def bad(msg: str) -> TemplateCacheError:
        return TemplateCacheError(f"{where}: {msg}")

    for name, dt in _DTYPES.items():
        if a[name].dtype != dt:
            raise bad(f"'{name}' has dtype {a[name].dtype}, expected {np.dtype(dt)}")
        if a[name].dtype != np.bool_ and not np.isfinite(a[name]).all():
            raise bad(f"'{name}' has non-finite values")
    T = a["points"].shape[0] if a["points"].ndim == 3 else -1
    P = int(settings.n_points)
    shapes = {
        "points": (T, P, 2),
        "normals": (T, P),
        "valid": (T, P),
        "box_wh": (T, 2),
        "center_offset": (T, 2),
        "extent_mm": (T,),
        "R": (T, 3, 3),
        "vp": (T,),
        "ipr": (T,),
        "bin_template": (settings.num_bins,),
        "model_center": (3,),
    }
    if T < 1:
        raise bad(f"'points' has shape {a['points'].shape}, expected (T >= 1, {P}, 2)")
    for name, shape in shapes.items():
        if a[name].shape != shape:
            raise bad(f"'{name}' has shape {a[name].shape}, expected {shape}")
    if not a["valid"].any(axis=1).all():
        raise bad("a template has no valid point")
    if not (a["extent_mm"] > 0).all():
        raise bad("'extent_mm' must be > 0")
    if not ((a["vp"] >= 0) & (a["vp"] < settings.n_viewpoints)).all() or not ((a["ipr"] >= 0) & (a["ipr"] < settings.n_inplane)).all():
        raise bad("'vp' / 'ipr' out of the bin range")
    if not ((a["bin_template"] >= 0) & (a["bin_template"] < T)).all():
        raise bad(f"'bin_template' must index the {T} templates")
    R = a["R"].astype(np.float64)
    if np.abs(R @ R.transpose(0, 2, 1) - np.eye(3)).max() > 1e-3 or np.abs(np.linalg.det(R) - 1.0).max() > 1e-3:
        raise bad("'R' holds matrices that are not rotations")


def load_templates(path: str | Path, key: str, settings: TemplateSettings) -> EdgeTemplates:
    """Read and validate a cache file.

    Raises:
        TemplateCacheError: unreadable or truncated file, another key / format / settings, or arrays
            with wrong dtypes, shapes, ranges or non-finite values.
    """
    path = Path(path)
    where = f"template cache {path}"
    try:
        with np.load(path, allow_pickle=False) as z:
            files = set(z.files)
            missing = sorted(({"meta"} | set(_DTYPES)) - files)
            if missing:
                raise TemplateCacheError(f"{where}: missing array(s) {missing}")
            meta = json.loads(str(z["meta"][()]))
            arrays = {name: np.asarray(z[name]) for name in _DTYPES}
    except TemplateCacheError:
        raise
    except (OSError, ValueError, EOFError, KeyError, TypeError, zipfile.BadZipFile, json.JSONDecodeError) as e:
        raise TemplateCacheError(f"{where}: unreadable ({type(e).__name__}: {e})") from e
    if not isinstance(meta, dict):
        raise TemplateCacheError(f"{where}: 'meta' is not a JSON object")
    if meta.get("format") != TEMPLATE_FORMAT_VERSION:
        raise TemplateCacheError(f"{where}: format {meta.get('format')!r}, expected {TEMPLATE_FORMAT_VERSION}")
    if meta.get("key") != key:
        raise TemplateCacheError(f"{where}: written for another mesh or settings (key mismatch)")
    if meta.get("settings") != settings.to_dict():
        raise TemplateCacheError(f"{where}: settings {meta.get('settings')} differ from {settings.to_dict()}")
    _check_arrays(arrays, settings, where)
    tensors = {name: torch.from_numpy(arr.copy()) for name, arr in arrays.items()}
    return EdgeTemplates(**tensors, settings=settings, key=key, origin="cache")


def load_or_build_templates(
    model: Any,
    settings: TemplateSettings | None = None,
    cache_dir: str | Path | None = None,
    use_cache: bool = True,
    backend: str = "gl",
) -> EdgeTemplates:
    """The templates of ``model``: from the cache when a valid file for this mesh and settings exists,
    else built (and cached).

    A changed mesh, symmetry entry or setting gives another key, hence another file; a file that fails
    to load or validate is rebuilt and overwritten, and ``origin`` says why.

    Args:
        model: :class:`~kspecpose.objects.ObjectModel`.
        settings: :class:`TemplateSettings`.
        cache_dir: folder of the cache files (default :func:`default_cache_dir`).
        use_cache: False builds every time and writes nothing.
        backend: renderer backend for building.

    Returns:
        :class:`EdgeTemplates` (CPU) with ``key`` set and ``origin`` one of ``'cache'``, ``'built'``,
        ``'rebuilt: <reason>'``.
    """
    settings = settings or TemplateSettings()
    key = template_cache_key(model, settings)
    if not use_cache:
        tpl = build_templates(model, settings, backend=backend)
        tpl.key = key
        return tpl
    path = template_cache_path(cache_dir if cache_dir is not None else default_cache_dir(), key)
    origin = "built"
    if path.exists():
        try:
            return load_templates(path, key, settings)
        except TemplateCacheError as e:
            log.warning("rebuilding edge templates: %s", e)
            origin = f"rebuilt: {e}"
    tpl = build_templates(model, settings, backend=backend)
    tpl.key = key
    tpl.origin = origin
    try:
        save_templates(path, tpl)
    except OSError as e:  # a read-only cache folder must not stop matching
        log.warning("could not write the template cache %s: %s", path, e)
    return tpl


__all__ = [
    "CACHE_ENV",
    "TemplateCacheError",
    "default_cache_dir",
    "load_or_build_templates",
    "load_templates",
    "save_templates",
    "template_cache_key",
    "template_cache_path",
]
