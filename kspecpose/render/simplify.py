"""A render mesh of bounded size: CAD exports with hundreds of thousands of faces, decimated for the renderers.

A rasteriser's time grows with the triangles it draws. A CAD export tessellated finely (threads, fillets, a chord
tolerance of microns) has 100 000-1 000 000 faces, and on a CPU each render of such a part takes 0.1-1 s where a
5 000-face part takes 5 ms: the training-free cascade, which renders every hypothesis several times, went from about
1 s to about 12 s per object on a 330 000-face screw (docs/accuracy.md, session 29). At the crops it renders (96-256
px across 1.3-1.5 diameters) a pixel is 0.4-1.6 % of the part's diameter, so geometry finer than a tenth of that is
invisible to it.

:func:`render_mesh` keeps a mesh of at most ``max_faces`` faces as it is, and decimates a larger one by quadric
error (``fast_simplification``) to ``max_faces``, doubling the budget until the decimated surface lies within
``tolerance`` (a fraction of the diameter) of every one of a sample of points on the original. Where that never
holds, or the decimation is unavailable, the original is kept and a warning says so. Only the renders read the
decimated mesh; poses, metrics and model points keep the original.
"""

from __future__ import annotations

import logging
import math
import weakref
from collections import OrderedDict

import numpy as np
import trimesh

log = logging.getLogger(__name__)

# Faces a render mesh may have before it is decimated: the built-in parts have 1 000-5 000.
RENDER_MAX_FACES = 20_000
# How far, as a fraction of the diameter, the decimated surface may lie from the original's (0.04 mm on a 40 mm part;
# a pixel of the cascade's finest crop is 0.6 % of the diameter).
RENDER_TOLERANCE = 1e-3


def surface_deviation(original: trimesh.Trimesh, simplified: trimesh.Trimesh, n_points: int = 1000, seed: int = 0) -> float:
    """The largest distance, mm, from ``n_points`` points sampled on ``original`` to the surface of ``simplified``.

    Example:
        >>> s = trimesh.creation.icosphere(subdivisions=3, radius=10.0)
        >>> round(surface_deviation(s, s), 6)
        0.0
    """
    pts, _ = trimesh.sample.sample_surface(original, n_points, seed=seed)
    _, dist, _ = trimesh.proximity.closest_point(simplified, pts)
    return float(np.max(dist)) if len(dist) else 0.0


def render_mesh(mesh: trimesh.Trimesh, diameter: float, max_faces: int = RENDER_MAX_FACES, tolerance: float = RENDER_TOLERANCE,
                name: str = "mesh") -> trimesh.Trimesh:
    """``mesh`` if it has at most ``max_faces`` faces, else a decimated copy within ``tolerance * diameter`` of it.

    Args:
        mesh: the model's triangle mesh, mm.
        diameter: the model's diameter, mm.
        max_faces: the face budget (0: never decimate).
        tolerance: the largest surface deviation allowed, as a fraction of ``diameter``.
        name: what the warnings call the mesh (a file, an obj_id).

    Returns:
        A ``trimesh.Trimesh`` (the input itself where nothing is decimated).

    Example:
        >>> dense = trimesh.creation.icosphere(subdivisions=6, radius=10.0)      # 81 920 faces
        >>> light = render_mesh(dense, 20.0, max_faces=5000, tolerance=0.005)
        >>> len(light.faces) <= 20000, surface_deviation(dense, light) <= 0.1
        (True, True)
    """
    n = len(mesh.faces)
    if max_faces <= 0 or n <= max_faces:
        return mesh
    limit = float(tolerance) * float(diameter)
    # The renderers' cache, symmetry detection and near-symmetry detection all ask for the same mesh: decimate (or
    # learn that it cannot be decimated, which can take a minute) once.
    key = id(mesh)
    hit = _decimated.get(key)
    if hit is not None:
        ref, nf, budget, light, dev, exhausted = hit
        if ref() is mesh and nf == n and budget == int(max_faces) and dev <= limit and (light is not mesh or limit <= exhausted):
            _decimated.move_to_end(key)
            return light
    light, dev, exhausted = _decimate(mesh, limit, int(max_faces), name)
    _decimated[key] = (weakref.ref(mesh), n, int(max_faces), light, dev, exhausted)
    while len(_decimated) > _CACHE_SIZE:
        _decimated.popitem(last=False)
    return light


# id(mesh) -> (weak reference, faces, max_faces, the result, its deviation, the limit that could not be met or inf).
_decimated: OrderedDict[int, tuple] = OrderedDict()
_CACHE_SIZE = 32


def _decimate(mesh: trimesh.Trimesh, limit: float, max_faces: int, name: str) -> tuple[trimesh.Trimesh, float, float]:
    # The decimated copy, its deviation, and the limit it failed (inf where a failure does not depend on the limit);
    # the mesh itself (deviation 0) where none is made.
    n = len(mesh.faces)
    try:
        import fast_simplification
    except ImportError:
        log.warning("%s: %d faces, and fast_simplification is not installed: rendered undecimated (slow)", name, n)
        return mesh, 0.0, math.inf
    v = np.ascontiguousarray(mesh.vertices, dtype=np.float32)
    f = np.ascontiguousarray(mesh.faces, dtype=np.int32)
    budget, dev = max_faces, float("nan")
    while budget < n:
        sv, sf = fast_simplification.simplify(v, f, target_count=budget)
        if not 0 < len(sf) <= 2 * budget:
            # The decimation stalls on some meshes (it keeps most faces whatever the target): a larger budget only
            # repeats the wait.
            log.warning("%s: %d faces, and quadric decimation to %d kept %d: rendered undecimated (slow; decimate the "
                        "mesh before using it)", name, n, budget, len(sf))
            return mesh, 0.0, math.inf
        light = trimesh.Trimesh(np.asarray(sv, dtype=np.float64), np.asarray(sf, dtype=np.int64), process=True)
        dev = surface_deviation(mesh, light)
        if dev <= limit:
            log.info("%s: %d faces decimated to %d for rendering (surface within %.4f mm)", name, n, len(light.faces), dev)
            return light, dev, math.inf
        budget *= 2
    log.warning("%s: %d faces could not be decimated within %.4f mm (last try %.4f mm): rendered undecimated (slow)",
                name, n, limit, dev)
    return mesh, 0.0, limit


__all__ = ["RENDER_MAX_FACES", "RENDER_TOLERANCE", "render_mesh", "surface_deviation"]
