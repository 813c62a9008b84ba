"""``ObjectModel``: one rigid part, loaded from a CAD mesh, in millimetres."""

from __future__ import annotations

import copy
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import trimesh
from scipy.spatial import ConvexHull, QhullError

log = logging.getLogger(__name__)

# Plausible part sizes (diameter, mm) when guessing units: from a 1 mm screw to a 3 m fixture.
_MM_RANGE = (1.0, 3000.0)
# File units -> mm. "auto" tells only mm from m (a factor of 1000 apart); inches and centimetres must be named.
UNIT_SCALE = {"mm": 1.0, "cm": 10.0, "in": 25.4, "m": 1000.0}
# Under this diameter (mm) an "auto" read warns: a part this small may be a file in inches or centimetres.
_SMALL_MM = 10.0


def mesh_sharp_edges(mesh: trimesh.Trimesh, min_angle_deg: float = 40.0) -> np.ndarray:
    """(E, 2) int64 vertex index pairs of a mesh's edges whose faces meet at a dihedral angle of at least
    ``min_angle_deg``, and of its boundary edges (one face only: open boundaries are visible outlines too).

    Example:
        >>> len(mesh_sharp_edges(trimesh.creation.box((1.0, 1.0, 1.0))))  # a cube's 12 edges; the faces' diagonals are flat
        12
    """
    adj = mesh.face_adjacency
    angles = np.degrees(mesh.face_adjacency_angles)
    sharp = mesh.face_adjacency_edges[angles >= min_angle_deg]
    # Edges used by exactly one face: open boundaries are visible outlines too.
    edges = np.sort(mesh.edges_sorted, axis=1)
    uniq, counts = np.unique(edges, axis=0, return_counts=True)
    boundary = uniq[counts == 1]
    out = np.concatenate([np.sort(sharp, axis=1), boundary], axis=0) if len(adj) else boundary
    return np.unique(out, axis=0).astype(np.int64)


class ObjectModelError(ValueError):
    """A mesh file or mesh that cannot be used as an object model; the message names the file."""


def bop_diameter(vertices: np.ndarray) -> float:
    """Maximum distance between any two vertices (BOP's ``diameter``), exact.

    The farthest pair of a point set lies on its convex hull; among the hull vertices the pair is found
    by :func:`max_pairwise_distance` (every candidate pair checked, none sampled).

    Example:
        >>> round(bop_diameter(trimesh.creation.box((30., 20., 10.)).vertices), 6) == round(float(np.sqrt(1400.)), 6)
        True
    """
    v = np.asarray(vertices, dtype=np.float64)
    if len(v) < 2:
        return 0.0
    try:
        pts = v[ConvexHull(v).vertices]
    except (QhullError, ValueError):  # flat or degenerate point sets have no 3D hull: use all points
        pts = np.unique(v, axis=0)
    return max_pairwise_distance(pts)


def max_pairwise_distance(points: np.ndarray, block: int = 1 << 21) -> float:
    """Largest distance between two of ``points`` (N, 3), exact, without forming the N x N matrix.

    Points are visited by decreasing distance ``r`` from the box centre; a pair is at most
    ``r_i + r_j`` apart, so once ``r_i + r_max`` cannot beat the best pair found the search stops, and
    point ``i`` is only paired with points with ``r_j > best - r_i``. Distances of a block come from
    the Gram matrix; the few pairs within rounding of the block's maximum are recomputed directly.

    Example:
        >>> round(max_pairwise_distance(np.array([[0., 0., 0.], [3., 4., 0.], [1., 1., 1.]])), 6)
        5.0
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(p) < 2:
        return 0.0
    p = p - 0.5 * (p.min(axis=0) + p.max(axis=0))
    r = np.linalg.norm(p, axis=1)
    order = np.argsort(-r, kind="stable")
    p, r = p[order], r[order]
    sq = r * r
    # A lower bound to start from: the farthest point from the farthest point from p[0].
    j = int(np.argmax(np.sum((p - p[0]) ** 2, axis=1)))
    k = int(np.argmax(np.sum((p - p[j]) ** 2, axis=1)))
    best2 = float(np.sum((p[j] - p[k]) ** 2))
    tol = 64.0 * np.finfo(np.float64).eps * float(sq[0])
    i, n = 0, len(p)
    while i < n:
        best = best2**0.5
        if r[i] + r[0] <= best:
            break
        m = max(1, int(np.searchsorted(-r, -(best - r[i]), side="right")))
        rows = max(1, block // m)
        a = p[i : i + rows]
        d2 = sq[i : i + rows, None] + sq[None, :m] - 2.0 * (a @ p[:m].T)
        mx = float(d2.max())
        if mx >= best2 - tol:
            ii, jj = np.nonzero(d2 >= max(mx, best2) - tol)
            best2 = max(best2, float(np.sum((a[ii] - p[jj]) ** 2, axis=1).max()))
        i += rows
    return best2**0.5


def check_mm_size(model: "ObjectModel", where: str | None = None) -> None:
    """Refuse a mesh whose size is implausible in millimetres (a file in metres or microns read as mm).

    Raises:
        ObjectModelError: naming the file and its extent, when the diameter is outside 1..3000 mm.
    """
    d = float(model.diameter)
    if _MM_RANGE[0] <= d <= _MM_RANGE[1]:
        return
    ext = " x ".join(f"{x:g}" for x in model.mesh.extents)
    hint = "it looks like metres" if _MM_RANGE[0] / 1000.0 <= d < _MM_RANGE[0] else "no part is that size"
    raise ObjectModelError(
        f"{where or model.source or model.name}: extent {ext} (diameter {d:g}) read as millimetres, {hint}; "
        f"expected a diameter of {_MM_RANGE[0]:g}..{_MM_RANGE[1]:g} mm: convert the mesh to mm"
    )


def sample_surface(triangles: np.ndarray, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``n`` points uniform on a triangle soup (area-weighted), and the triangle each lies on.

    Args:
        triangles: (F, 3, 3) corner coordinates.

    Returns:
        points (n, 3) float64, face index (n,) int64.
    """
    tri = np.asarray(triangles, dtype=np.float64)
    area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    idx = rng.choice(len(tri), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    w = np.stack([1 - s, s * (1 - r2), s * r2], axis=1)
    return np.einsum("nk,nkd->nd", w, tri[idx]), idx.astype(np.int64)


def _shifted_symmetries(symmetries: dict[str, Any] | None, c: np.ndarray) -> dict[str, Any]:
    """BOP symmetries of a model expressed in its frame moved by ``-c`` (see :meth:`ObjectModel.centered`)."""
    out = copy.deepcopy(dict(symmetries or {}))
    c = np.asarray(c, dtype=np.float64).reshape(3)
    shifted = []
    for s in out.get("symmetries_discrete", []) or []:
        T = np.asarray(s, dtype=np.float64).reshape(4, 4)
        T[:3, 3] = T[:3, :3] @ c + T[:3, 3] - c
        shifted.append([float(v) for v in T.reshape(-1)])
    if "symmetries_discrete" in out:
        out["symmetries_discrete"] = shifted
    for s in out.get("symmetries_continuous", []) or []:
        s["offset"] = [float(v) for v in np.asarray(s.get("offset", [0.0, 0.0, 0.0]), dtype=np.float64).reshape(3) - c]
    return out


@dataclass
class ObjectModel:
    """A rigid object: triangle mesh in mm plus what pose estimation needs of it.

    Attributes:
        mesh: the watertight-or-not ``trimesh.Trimesh`` in mm, model frame.
        obj_id: BOP object id (int >= 1).
        name: human-readable name.
        source: the file it came from, if any.
        symmetries: BOP form, ``{"symmetries_discrete": [...], "symmetries_continuous": [...]}``.
        origin_offset: (3,) where the file's origin sits in the model frame (mm);
            zero unless the model was re-centred.

    Convention:
        Vertices in mm; the model frame is the file's frame (or re-centred with
        :meth:`centered`); poses map it into the OpenCV camera (BOP ``m2c``).
    """

    mesh: trimesh.Trimesh
    obj_id: int = 1
    name: str = "object"
    source: str | None = None
    symmetries: dict[str, Any] = field(default_factory=dict)
    origin_offset: np.ndarray = field(default_factory=lambda: np.zeros(3))
    _diameter: float | None = field(default=None, repr=False)

    # ------------------------------------------------------------------ loading
    @classmethod
    def from_file(
        cls,
        path: str | Path,
        units: str = "mm",
        obj_id: int = 1,
        name: str | None = None,
        symmetries: dict[str, Any] | None = None,
    ) -> "ObjectModel":
        """Load an OBJ, PLY or STL mesh through trimesh.

        Args:
            path: mesh file.
            units: ``'mm'``, ``'cm'``, ``'in'``, ``'m'`` (scaled by 1, 10, 25.4, 1000) or ``'auto'`` (metres if the
                diameter is below 1, else mm, with a warning below 10 mm, where a file in inches or centimetres
                would land; implausible sizes raise).

        Raises:
            ObjectModelError: missing, empty, corrupt or non-triangle file, or
                implausible size with ``units='auto'``; the message names the file.
        """
        p = Path(path)
        if not p.is_file():
            raise ObjectModelError(f"{p}: mesh file not found")
        if p.suffix.lower() not in (".obj", ".ply", ".stl"):
            raise ObjectModelError(f"{p}: unsupported mesh format {p.suffix!r}; expected .obj, .ply or .stl")
        try:
            loaded = trimesh.load(p, force="mesh", process=False)
        except Exception as exc:  # trimesh raises many types on bad files
            raise ObjectModelError(f"{p}: could not read mesh ({type(exc).__name__}: {exc})") from exc
        if not isinstance(loaded, trimesh.Trimesh):
            raise ObjectModelError(f"{p}: no triangle mesh found in the file")
        return cls.from_trimesh(
            loaded, units=units, obj_id=obj_id, name=name or p.stem, source=str(p), symmetries=symmetries
        )

    @classmethod
    def from_trimesh(
        cls,
        mesh: trimesh.Trimesh,
        units: str = "mm",
        obj_id: int = 1,
        name: str = "object",
        source: str | None = None,
        symmetries: dict[str, Any] | None = None,
    ) -> "ObjectModel":
        """Wrap a trimesh mesh: merges duplicate vertices, validates, converts units."""
        where = source or name
        if units not in (*UNIT_SCALE, "auto"):
            raise ObjectModelError(f"{where}: units must be one of {', '.join(UNIT_SCALE)} or 'auto', got {units!r}")
        if not isinstance(mesh, trimesh.Trimesh):
            raise ObjectModelError(f"{where}: expected a trimesh.Trimesh, got {type(mesh).__name__}")
        faces = np.asarray(mesh.faces)
        verts = np.asarray(mesh.vertices, dtype=np.float64)
        if len(verts) == 0 or len(faces) == 0:
            raise ObjectModelError(f"{where}: the mesh is empty (no vertices or faces)")
        if faces.ndim != 2 or faces.shape[1] != 3:
            raise ObjectModelError(f"{where}: faces must be triangles, got shape {faces.shape}")
        if not np.isfinite(verts).all():
            raise ObjectModelError(f"{where}: vertices contain NaN or infinity")
        m = trimesh.Trimesh(vertices=verts, faces=faces, process=False)
        m.merge_vertices()
        m.update_faces(m.nondegenerate_faces())
        m.remove_unreferenced_vertices()
        if len(m.faces) == 0:
            raise ObjectModelError(f"{where}: every face is degenerate")
        d = bop_diameter(m.vertices)
        if units == "auto":
            if _MM_RANGE[0] / 1000.0 <= d < _MM_RANGE[0]:
                units = "m"
                ext = " x ".join(f"{x:g}" for x in m.extents)
                log.warning("%s: extent %s (diameter %g) in file units: read as metres and scaled to mm", where, ext, d)
            elif _MM_RANGE[0] <= d <= _MM_RANGE[1]:
                units = "mm"
                if d < _SMALL_MM:
                    log.warning("%s: diameter %g in file units, read as mm; if the file is in inches or centimetres, "
                                "pass units='in' or 'cm' (kspecpose predict --units, generate units=)", where, d)
            else:
                raise ObjectModelError(
                    f"{where}: implausible size for units='auto' (diameter {d:g} in file units); "
                    f"expected {_MM_RANGE[0]:g}..{_MM_RANGE[1]:g} mm or the same in metres; pass units='mm' or 'm'"
                )
        if UNIT_SCALE[units] != 1.0:
            m.apply_scale(UNIT_SCALE[units])
            d *= UNIT_SCALE[units]
        if d <= 0:
            raise ObjectModelError(f"{where}: the mesh has zero size")
        sym = copy.deepcopy(symmetries or {})
        return cls(mesh=m, obj_id=int(obj_id), name=name, source=source, symmetries=sym, _diameter=d)

    # --------------------------------------------------------------- properties
    @property
    def vertices(self) -> np.ndarray:
        """(V, 3) float64 vertices, mm."""
        return np.asarray(self.mesh.vertices, dtype=np.float64)

    @property
    def faces(self) -> np.ndarray:
        """(F, 3) int64 triangle indices."""
        return np.asarray(self.mesh.faces, dtype=np.int64)

    @property
    def diameter(self) -> float:
        """BOP diameter: the largest vertex-to-vertex distance, mm."""
        if self._diameter is None:
            self._diameter = bop_diameter(self.vertices)
        return self._diameter

    @property
    def center(self) -> np.ndarray:
        """(3,) centre of the axis-aligned bounding box, mm (model frame)."""
        lo, hi = self.mesh.bounds
        return 0.5 * (lo + hi)

    def centered(self) -> "ObjectModel":
        """A copy re-centred on its bounding-box centre (records the old origin in ``origin_offset``).

        Convention:
            With ``c`` = :attr:`center`, a point ``x`` of this model is ``x - c`` of the copy, and a pose ``(R, t_c)``
            of the copy is ``(R, t_c - R c)`` of this model. The symmetries move with the frame: a discrete
            ``x -> R_s x + t_s`` becomes ``x -> R_s x + (R_s c + t_s - c)``, a continuous axis's offset ``o - c``.

        Example:
            >>> import trimesh
            >>> box = trimesh.creation.box((10.0, 20.0, 30.0))
            >>> _ = box.apply_translation([100.0, 0.0, 0.0])
            >>> c = ObjectModel.from_trimesh(box, obj_id=3).centered()
            >>> c.center.round(6).tolist(), c.origin_offset.tolist()
            ([0.0, 0.0, 0.0], [-100.0, 0.0, 0.0])
        """
        c = self.center
        m = self.mesh.copy()
        m.apply_translation(-c)
        out = copy.copy(self)
        out.mesh = m
        out.origin_offset = self.origin_offset - c
        out.symmetries = _shifted_symmetries(self.symmetries, c)
        return out

    # ------------------------------------------------------------------ samples
    def sample_points(self, n: int, seed: int = 0, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """(n, 3) points uniform on the surface (area-weighted), seeded, mm."""
        if n < 1:
            raise ValueError(f"sample_points: n must be >= 1, got {n}")
        pts, _ = sample_surface(self.vertices[self.faces], n, np.random.default_rng(seed))
        return torch.from_numpy(pts).to(dtype)

    def sharp_edges(self, min_angle_deg: float = 40.0) -> np.ndarray:
        """Edges whose two faces meet at a dihedral angle of at least ``min_angle_deg``.

        Boundary edges (one face only) count as sharp.

        Returns:
            (E, 2) int64 vertex index pairs.
        """
        return mesh_sharp_edges(self.mesh, min_angle_deg)

    def sharp_edge_points(self, min_angle_deg: float = 40.0, spacing: float | None = None) -> torch.Tensor:
        """(P, 3) points sampled along the sharp edges every ``spacing`` mm (default diameter/200)."""
        e = self.sharp_edges(min_angle_deg)
        if len(e) == 0:
            return torch.zeros(0, 3)
        spacing = spacing or self.diameter / 200.0
        a, b = self.vertices[e[:, 0]], self.vertices[e[:, 1]]
        n = np.maximum(1, np.ceil(np.linalg.norm(b - a, axis=1) / spacing)).astype(int)
        pts = [a[i] + (b[i] - a[i]) * np.linspace(0, 1, n[i] + 1)[:, None] for i in range(len(e))]
        return torch.from_numpy(np.unique(np.concatenate(pts), axis=0)).float()

    # ---------------------------------------------------------------- BOP info
    @property
    def models_info(self) -> dict[str, Any]:
        """The BOP ``models_info.json`` entry: diameter, bounding box and symmetries (mm)."""
        lo, hi = self.mesh.bounds
        info: dict[str, Any] = {
            "diameter": float(self.diameter),
            "min_x": float(lo[0]),
            "min_y": float(lo[1]),
            "min_z": float(lo[2]),
            "size_x": float(hi[0] - lo[0]),
            "size_y": float(hi[1] - lo[1]),
            "size_z": float(hi[2] - lo[2]),
        }
        for key in ("symmetries_discrete", "symmetries_continuous"):
            if self.symmetries.get(key):
                info[key] = copy.deepcopy(self.symmetries[key])
        return info

    def __repr__(self) -> str:
        return (
            f"ObjectModel(obj_id={self.obj_id}, name={self.name!r}, vertices={len(self.mesh.vertices)}, "
            f"faces={len(self.mesh.faces)}, diameter={self.diameter:.2f} mm)"
        )
