"""On-disk cache of a part's near symmetries, keyed by a hash of the mesh and the search's settings.

:func:`~kspecpose.objects.near_symmetries` takes 0.5-1.5 s per built-in part (more for a dense CAD mesh), and the
template cascade needs it before the first pose of each part, so a process that starts per image (``kspecpose
predict``, a robot cell's job) paid it again every time, after the templates had already come from their cache. The
result is a handful of axes: it is stored as JSON beside the edge templates (``allow_pickle`` never comes into it), written
atomically (:func:`~kspecpose.atomic.atomic_write_text`), and a file that cannot be read, was written for another key
or format, or fails the checks is searched again and rewritten, never trusted.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
from pathlib import Path
from typing import Any

from kspecpose.atomic import atomic_write_text
from kspecpose.objects.near_symmetry import NearSymmetry, near_symmetries
from kspecpose.objects.object_set import hash_mesh_bytes

log = logging.getLogger(__name__)

NEAR_SYMMETRY_FORMAT_VERSION = 1


class NearSymmetryCacheError(ValueError):
    """A near-symmetry cache file that cannot be used; the message names the file and the problem."""


def near_symmetry_cache_key(model: Any, **settings: Any) -> str:
    """SHA-256 over the mesh (vertex and face bytes), the search's keyword settings and the file format.

    Example:
        >>> import trimesh
        >>> from kspecpose.objects import ObjectModel
        >>> a = ObjectModel.from_trimesh(trimesh.creation.box((20., 20., 30.)), obj_id=1)
        >>> near_symmetry_cache_key(a, max_deviation=0.15) == near_symmetry_cache_key(a, max_deviation=0.15)
        True
        >>> near_symmetry_cache_key(a, max_deviation=0.15) == near_symmetry_cache_key(a, max_deviation=0.1)
        False
    """
    h = hashlib.sha256()
    h.update(f"kspecpose-near-symmetries-v{NEAR_SYMMETRY_FORMAT_VERSION}".encode())
    hash_mesh_bytes(h, model)
    h.update(json.dumps(settings, sort_keys=True, default=list).encode())
    return h.hexdigest()


def near_symmetry_cache_path(cache_dir: str | Path, key: str) -> Path:
    return Path(cache_dir) / f"near-symmetries-{key[:32]}.json"


def _entry(d: Any, where: str) -> NearSymmetry:
    def bad(msg: str) -> NearSymmetryCacheError:
        return NearSymmetryCacheError(f"{where}: {msg}")

    if not isinstance(d, dict) or set(d) != {"axis", "offset", "deviation_mm", "exact", "order"}:
        raise bad(f"an entry must have exactly axis, offset, deviation_mm, exact, order; got {d!r}")
    vec = {}
    for name in ("axis", "offset"):
        v = d[name]
        if not (isinstance(v, list) and len(v) == 3 and all(isinstance(x, (int, float)) and math.isfinite(x) for x in v)):
            raise bad(f"'{name}' must be 3 finite numbers, got {v!r}")
        vec[name] = tuple(float(x) for x in v)
    if abs(math.sqrt(sum(x * x for x in vec["axis"])) - 1.0) > 1e-3:
        raise bad(f"'axis' must be a unit vector, got {vec['axis']}")
    dev = d["deviation_mm"]
    if not (isinstance(dev, (int, float)) and math.isfinite(dev) and dev >= 0):
        raise bad(f"'deviation_mm' must be a finite number >= 0, got {dev!r}")
    if not isinstance(d["exact"], bool):
        raise bad(f"'exact' must be true or false, got {d['exact']!r}")
    order = d["order"]
    if not (isinstance(order, int) and not isinstance(order, bool) and (order == 0 or order >= 2)):
        raise bad(f"'order' must be 0 or an integer >= 2, got {order!r}")
    return NearSymmetry(vec["axis"], vec["offset"], float(dev), d["exact"], order)


def load_near_symmetries(path: str | Path, key: str) -> list[NearSymmetry]:
    """Read and validate a cache file.

    Raises:
        NearSymmetryCacheError: unreadable file, another key or format, or entries of the wrong form.
    """
    path = Path(path)
    where = f"near-symmetry cache {path}"
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise NearSymmetryCacheError(f"{where}: unreadable ({type(e).__name__}: {e})") from e
    if not isinstance(doc, dict) or not isinstance(doc.get("near_symmetries"), list):
        raise NearSymmetryCacheError(f"{where}: expected an object with a 'near_symmetries' list")
    if doc.get("format") != NEAR_SYMMETRY_FORMAT_VERSION:
        raise NearSymmetryCacheError(f"{where}: format {doc.get('format')!r}, expected {NEAR_SYMMETRY_FORMAT_VERSION}")
    if doc.get("key") != key:
        raise NearSymmetryCacheError(f"{where}: written for another mesh or settings (key mismatch)")
    return [_entry(d, where) for d in doc["near_symmetries"]]


def save_near_symmetries(path: str | Path, key: str, entries: list[NearSymmetry]) -> Path:
    """Write ``entries`` to ``path`` atomically, as JSON."""
    doc = {
        "format": NEAR_SYMMETRY_FORMAT_VERSION,
        "key": key,
        "near_symmetries": [
            {"axis": list(n.axis), "offset": list(n.offset), "deviation_mm": float(n.deviation_mm), "exact": bool(n.exact), "order": int(n.order)}
            for n in entries
        ],
    }
    return atomic_write_text(path, json.dumps(doc, indent=1) + "\n")


def load_or_find_near_symmetries(model: Any, cache_dir: str | Path, use_cache: bool = True, **settings: Any) -> list[NearSymmetry]:
    """:func:`~kspecpose.objects.near_symmetries` of ``model`` with ``settings``, from the cache when a valid file for this
    mesh and these settings exists, else searched (and cached).

    Args:
        model: :class:`~kspecpose.objects.ObjectModel`.
        cache_dir: folder of the cache files (the template cascade passes its edge templates' folder).
        use_cache: False searches every time and writes nothing.
        **settings: keyword arguments of :func:`~kspecpose.objects.near_symmetries` (``max_deviation``, ``n_points``, ...).

    Returns:
        The same list :func:`~kspecpose.objects.near_symmetries` returns (floats round-trip through JSON exactly).

    Example:
        >>> import tempfile, trimesh
        >>> from kspecpose.objects import ObjectModel
        >>> cyl = ObjectModel.from_trimesh(trimesh.creation.cylinder(radius=10, height=40, sections=32), obj_id=1)
        >>> d = tempfile.mkdtemp()
        >>> first = load_or_find_near_symmetries(cyl, d, n_points=300, n_reference=3000)
        >>> load_or_find_near_symmetries(cyl, d, n_points=300, n_reference=3000) == first
        True
    """
    if not use_cache:
        return near_symmetries(model, **settings)
    key = near_symmetry_cache_key(model, **settings)
    path = near_symmetry_cache_path(cache_dir, key)
    if path.exists():
        try:
            return load_near_symmetries(path, key)
        except NearSymmetryCacheError as e:
            log.warning("searching the near symmetries again: %s", e)
    found = near_symmetries(model, **settings)
    try:
        save_near_symmetries(path, key, found)
    except OSError as e:  # a read-only cache folder must not stop the pose search
        log.warning("could not write the near-symmetry cache %s: %s", path, e)
    return found


__all__ = [
    "NEAR_SYMMETRY_FORMAT_VERSION",
    "NearSymmetryCacheError",
    "load_near_symmetries",
    "load_or_find_near_symmetries",
    "near_symmetry_cache_key",
    "near_symmetry_cache_path",
    "save_near_symmetries",
]
