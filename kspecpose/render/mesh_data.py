"""Render-ready arrays of an ``ObjectModel``: triangles, edge lists with face normals, shading normals.

Both backends draw from the same :class:`MeshData`, so they agree on which
edges exist and which of them are sharp.
"""

from __future__ import annotations

import weakref
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np
import trimesh

from kspecpose.objects import ObjectModel
from kspecpose.objects.model import mesh_sharp_edges
from kspecpose.render.simplify import RENDER_MAX_FACES, render_mesh

# Edges between faces whose normals differ by less than this can never be occluding contours
# (both faces face the same way), so they are dropped from the candidate list.
_MIN_CONTOUR_ANGLE_RAD = 1e-4


class RenderInputError(ValueError):
    """Input to a renderer that cannot be rendered; the message names the field."""


@dataclass
class MeshData:
    """Arrays for rasterising one model, in the model frame (mm).

    Attributes:
        vertices: (V, 3) float32.
        faces: (F, 3) int32.
        edge_vertices: (E, 2) int32 vertex pairs of every drawable edge.
        edge_normals: (E, 2, 3) float32 unit normals of the two faces at each edge
            (zeros for boundary edges, which are always drawn).
        edge_sharp: (E,) bool, drawn whatever the view (the model's sharp and boundary
            edges); the others are drawn only where they are occluding contours.
        center: (3,) bounding-sphere centre; radius: its radius (mm).
        diameter: the model's BOP diameter (mm).
        sharp_angle_deg: the dihedral threshold the edges were classified with.
        closed: watertight, consistently wound with outward normals: back faces can
            never be visible, so a rasteriser may cull them.
    """

    vertices: np.ndarray
    faces: np.ndarray
    edge_vertices: np.ndarray
    edge_normals: np.ndarray
    edge_sharp: np.ndarray
    center: np.ndarray
    radius: float
    diameter: float
    sharp_angle_deg: float
    closed: bool = False
    _shading: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    # Per-device tensors of the torch backend, filled on first use.
    torch_cache: dict = field(default_factory=dict, repr=False)

    @property
    def num_faces(self) -> int:
        return int(len(self.faces))

    def shading_mesh(self, smooth_angle_deg: float = 30.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Vertices, normals and faces with vertices split at creases (smooth within, sharp across).

        Returns:
            (V', 3) float32 positions, (V', 3) float32 unit normals, (F, 3) int32 faces.
        """
        if self._shading is None:
            mesh = trimesh.Trimesh(self.vertices.astype(np.float64), self.faces, process=False)
            try:
                sm = trimesh.graph.smooth_shade(mesh, angle=np.radians(smooth_angle_deg))
                v, f, n = np.asarray(sm.vertices), np.asarray(sm.faces), np.asarray(sm.vertex_normals)
            except Exception:  # fall back to flat shading (one vertex per face corner)
                v = mesh.vertices[mesh.faces].reshape(-1, 3)
                f = np.arange(len(v)).reshape(-1, 3)
                n = np.repeat(mesh.face_normals, 3, axis=0)
            self._shading = (v.astype(np.float32), n.astype(np.float32), f.astype(np.int32))
        return self._shading


def model_render_mesh(model: ObjectModel, max_faces: int = RENDER_MAX_FACES) -> trimesh.Trimesh:
    """The mesh the renderers draw for ``model``: its own, decimated past ``max_faces`` faces
    (:func:`~kspecpose.render.simplify.render_mesh`).

    Raises:
        RenderInputError: the model has no faces or non-finite vertices.
    """
    name = f"model obj_id={getattr(model, 'obj_id', '?')} ({getattr(model, 'name', '?')})"
    verts, faces = np.asarray(model.mesh.vertices), np.asarray(model.mesh.faces)
    if len(verts) == 0 or len(faces) == 0 or faces.ndim != 2 or faces.shape[1] != 3:
        raise RenderInputError(f"{name}: the mesh is empty (no triangles to render)")
    if not np.isfinite(verts).all():
        raise RenderInputError(f"{name}: vertices contain NaN or infinity")
    diameter = float(getattr(model, "diameter", 0.0) or np.ptp(verts, axis=0).max())
    return render_mesh(model.mesh, diameter, max_faces, name=name)


def build_mesh_data(model: ObjectModel, sharp_angle_deg: float, max_faces: int = RENDER_MAX_FACES) -> MeshData:
    """Extract :class:`MeshData` from a model: its mesh, decimated past ``max_faces`` faces
    (:func:`~kspecpose.render.simplify.render_mesh`), and the sharp edges of that mesh.

    Args:
        model: the part.
        sharp_angle_deg: the dihedral angle from which an edge is sharp (drawn in every view).
        max_faces: the render mesh's face budget (0: the model's mesh as it is).

    Raises:
        RenderInputError: the model has no faces or non-finite vertices.
    """
    mesh = model_render_mesh(model, max_faces)
    verts = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    nv = len(verts)

    adj_edges = np.sort(np.asarray(mesh.face_adjacency_edges, dtype=np.int64).reshape(-1, 2), axis=1)
    adj_faces = np.asarray(mesh.face_adjacency, dtype=np.int64).reshape(-1, 2)
    adj_angles = np.asarray(mesh.face_adjacency_angles, dtype=np.float64).reshape(-1)
    fn = np.asarray(mesh.face_normals, dtype=np.float64)

    sharp = np.sort(np.asarray(mesh_sharp_edges(mesh, sharp_angle_deg), dtype=np.int64).reshape(-1, 2), axis=1)
    sharp_keys = sharp[:, 0] * nv + sharp[:, 1]
    adj_keys = adj_edges[:, 0] * nv + adj_edges[:, 1]
    adj_sharp = np.isin(adj_keys, sharp_keys)
    keep = adj_sharp | (adj_angles >= _MIN_CONTOUR_ANGLE_RAD)
    adj_edges, adj_faces, adj_sharp = adj_edges[keep], adj_faces[keep], adj_sharp[keep]
    normals = np.stack([fn[adj_faces[:, 0]], fn[adj_faces[:, 1]]], axis=1)

    # Sharp edges with no face pair (open boundaries): always drawn, no facing test.
    lone = sharp[~np.isin(sharp_keys, adj_keys)]
    edge_vertices = np.concatenate([adj_edges, lone], axis=0)
    edge_normals = np.concatenate([normals, np.zeros((len(lone), 2, 3))], axis=0)
    edge_sharp = np.concatenate([adj_sharp, np.ones(len(lone), dtype=bool)])
    # Sharp edges first: neighbouring shader invocations then take the same branch.
    order = np.argsort(~edge_sharp, kind="stable")
    edge_vertices, edge_normals, edge_sharp = edge_vertices[order], edge_normals[order], edge_sharp[order]

    lo, hi = verts.min(0), verts.max(0)
    center = 0.5 * (lo + hi)
    radius = float(np.linalg.norm(verts - center, axis=1).max())
    diameter = float(getattr(model, "diameter", 2 * radius) or 2 * radius)
    return MeshData(
        vertices=verts.astype(np.float32),
        faces=faces.astype(np.int32),
        edge_vertices=edge_vertices.astype(np.int32),
        edge_normals=edge_normals.astype(np.float32),
        edge_sharp=edge_sharp,
        center=center,
        radius=max(radius, 1e-6),
        diameter=diameter,
        sharp_angle_deg=float(sharp_angle_deg),
        closed=_is_closed(mesh),
    )


def _is_closed(mesh: trimesh.Trimesh) -> bool:
    try:
        return bool(mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0)
    except Exception:  # trimesh can fail on degenerate meshes; then never cull
        return False


class _Entry:
    __slots__ = ("ref", "mesh_id", "nv", "nf", "data")

    def __init__(self, model: ObjectModel, data: MeshData) -> None:
        try:
            self.ref = weakref.ref(model)
        except TypeError:
            self.ref = lambda: model
        self.mesh_id = id(model.mesh)
        self.nv = len(model.mesh.vertices)
        self.nf = len(model.mesh.faces)
        self.data = data

    def matches(self, model: ObjectModel) -> bool:
        return (
            self.ref() is model
            and self.mesh_id == id(model.mesh)
            and self.nv == len(model.mesh.vertices)
            and self.nf == len(model.mesh.faces)
        )


class MeshDataCache:
    """LRU cache of :class:`MeshData` keyed by model identity (id + mesh object + sizes).

    ``id(model)`` alone could be reused by a new model after the old one is
    garbage collected; the weak reference and the mesh identity rule that out.
    """

    def __init__(self, capacity: int = 64) -> None:
        self.capacity = capacity
        self._entries: OrderedDict[tuple[int, float], _Entry] = OrderedDict()

    def get(self, model: ObjectModel, sharp_angle_deg: float) -> MeshData:
        key = (id(model), float(sharp_angle_deg))
        e = self._entries.get(key)
        if e is not None and e.matches(model):
            self._entries.move_to_end(key)
            return e.data
        data = build_mesh_data(model, sharp_angle_deg)
        self._entries[key] = _Entry(model, data)
        self._entries.move_to_end(key)
        while len(self._entries) > self.capacity:
            self._entries.popitem(last=False)
        return data


mesh_data_cache = MeshDataCache()
