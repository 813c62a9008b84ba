"""Automatic detection of an object's rotational symmetries, in BOP ``models_info`` form.

A rigid transform ``x -> R x + t`` is a symmetry when it maps the surface onto
itself. We score a candidate by the symmetric surface distance: surface samples
are moved by the transform (and by its inverse) and their distance to the
original surface is taken, approximated with a k-d tree over a dense sample
(point-to-plane distance to the nearest samples, so that the score does not
depend on the sampling density). The largest distance must stay below ``tol``.

Candidate axes pass through the centre of mass and come from the surface's
second-moment ("inertia") tensor: every rotation axis of a symmetric object is
one of its eigenvectors. When eigenvalues coincide (a hex nut is isotropic in its
plane, a cube everywhere) the eigenvectors say nothing, so directions taken from
the geometry (face normals, vertices, sharp-edge midpoints) are tried as well.
"""

from __future__ import annotations

import math
import warnings
from typing import Any

import numpy as np
import trimesh
from kornia.core.check import KORNIA_CHECK
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from kspecpose.objects.model import ObjectModel, bop_diameter, sample_surface

# Angles (deg) tried for a continuous symmetry: irrational-ish, far from small-order multiples.
_CONTINUOUS_TEST_DEG = (31.0, 137.5, 253.3)
# Eigenvalues of the second-moment tensor closer than this (relative to the largest) count as equal.
_DEGENERATE_REL = 2e-2


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    return Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle).as_matrix()


def _about(R: np.ndarray, center: np.ndarray) -> np.ndarray:
    """4x4 of the rotation ``R`` about an axis through ``center``."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = center - R @ center
    return T


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _canonical_sign(axis: np.ndarray) -> np.ndarray:
    """Axes are undirected: make the largest component positive."""
    return axis if axis[np.argmax(np.abs(axis))] > 0 else -axis


class _SurfaceMatcher:
    """Symmetric point-to-surface distance of a transformed surface to the original one."""

    def __init__(self, mesh: trimesh.Trimesh, n_query: int, n_reference: int, seed: int, k: int = 8) -> None:
        rng = np.random.default_rng(seed)
        tri = np.asarray(mesh.vertices, dtype=np.float64)[np.asarray(mesh.faces)]
        self.ref, ref_face = sample_surface(tri, n_reference, rng)
        self.ref_normal = np.asarray(mesh.face_normals, dtype=np.float64)[ref_face]
        self.query, _ = sample_surface(tri, n_query, rng)
        self.tree = cKDTree(self.ref)
        # The exact point-to-surface queries read a CAD export's decimated copy (within 0.1 % of the diameter): on a
        # 140 000-face mesh they took 14 s of a cold start.
        from kspecpose.render.simplify import render_mesh

        self.mesh = render_mesh(mesh, float(np.ptp(np.asarray(mesh.vertices), axis=0).max()), name="symmetry detection")
        self.k = k
        # Lateral slack: how far an on-surface point may be from its nearest sample.
        d0, _ = self.tree.query(self.query, k=1)
        self.slack = 1.25 * float(d0.max())

    def _distances(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Cheap distance to the surface: point-to-plane of the nearest samples (lateral slack allowed),
        and a lower bound of the true distance (nearest sample minus the sampling gap)."""
        d, i = self.tree.query(x, k=self.k)
        diff = x[:, None, :] - self.ref[i]
        plane = np.abs(np.einsum("nkd,nkd->nk", diff, self.ref_normal[i]))
        return np.maximum(plane, d - self.slack).min(axis=1), d[:, 0] - self.slack

    def _exact(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(self.mesh.nearest.on_surface(x)[1], dtype=np.float64)

    def _check(self, x: np.ndarray, tol: float | None) -> float:
        """Largest distance of ``x`` to the surface; exact for the points the cheap distance doubts.

        Near sharp edges all nearest samples may lie on the other face, so the cheap distance can
        exceed the truth there; those points (above ``tol``, or the worst 64 without one) get the
        exact point-to-mesh distance, worst first, stopping at the first one above ``tol``.
        """
        d, lower = self._distances(x)
        if tol is not None and lower.max() > tol:
            return float(lower.max())
        order = np.argsort(-d)
        doubtful = order[:64] if tol is None else order[: int(np.sum(d > tol))]
        rest = np.delete(d, doubtful)
        worst = float(rest.max()) if len(rest) else 0.0
        start = 0
        for size in (8, 56, 256, len(doubtful)):
            if start >= len(doubtful):
                break
            worst = max(worst, float(self._exact(x[doubtful[start : start + size]]).max()))
            start += size
            if tol is not None and worst > tol:
                break
        return worst

    def error(self, T: np.ndarray, tol: float | None = None, n_first: int = 256) -> float:
        """Largest distance (mm) between the surface moved by ``T`` (and by ``T^-1``) and the surface.

        With ``tol`` given, the result is exact only up to the decision: it returns as soon as a
        point farther than ``tol`` is found (looking at ``n_first`` points first).
        """
        R, t = T[:3, :3], T[:3, 3]
        fwd = self.query @ R.T + t
        inv = (self.query - t) @ R  # R^T (x - t)
        if tol is not None and n_first < len(self.query):
            quick = max(self._check(fwd[:n_first], tol), self._check(inv[:n_first], tol))
            if quick > tol:
                return quick
        return max(self._check(fwd, tol), self._check(inv, tol))


def _surface_moments(mesh: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray]:
    """Area-weighted surface centroid (3,) and exact second-moment tensor (3, 3) about it."""
    tri = np.asarray(mesh.vertices, dtype=np.float64)[np.asarray(mesh.faces)]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    total = area.sum()
    centroid = (area[:, None] * tri.mean(axis=1)).sum(0) / total
    v = tri - centroid
    s = v.sum(axis=1)
    # E[x x^T] over a triangle = (sum_k v_k v_k^T + S S^T) / 12, S = v_0 + v_1 + v_2.
    second = np.einsum("f,fki,fkj->ij", area, v, v) + np.einsum("f,fi,fj->ij", area, s, s)
    return centroid, second / (12.0 * total)


def _direction_features(mesh: trimesh.Trimesh, center: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """(directions (N, 3), weights (N,)) per kind: face normals, vertices, sharp-edge midpoints."""
    feats = [(np.asarray(mesh.face_normals, dtype=np.float64), np.asarray(mesh.area_faces, dtype=np.float64))]
    v = np.asarray(mesh.vertices, dtype=np.float64) - center
    feats.append((v, (v**2).sum(1)))
    if len(mesh.face_adjacency):
        sharp = mesh.face_adjacency_edges[np.degrees(mesh.face_adjacency_angles) >= 30.0]
        if len(sharp):
            a, b = mesh.vertices[sharp[:, 0]], mesh.vertices[sharp[:, 1]]
            feats.append((0.5 * (a + b) - center, np.linalg.norm(b - a, axis=1)))
    return feats


def _top_bins(keys: np.ndarray, values: np.ndarray, weights: np.ndarray, k: int) -> list[np.ndarray]:
    """Group by ``keys`` rows; per group return the heaviest exact ``values`` row, heaviest groups first."""
    if len(keys) == 0:
        return []
    _, inv = np.unique(keys, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    group_w = np.bincount(inv, weights=weights)
    out = []
    for g in np.argsort(-group_w)[:k]:
        members = np.flatnonzero(inv == g)
        exact, inv2 = np.unique(np.round(values[members], 9), axis=0, return_inverse=True)
        w2 = np.bincount(inv2.reshape(-1), weights=weights[members])
        out.append(exact[np.argmax(w2)])
    return out


def _space_candidates(mesh: trimesh.Trimesh, center: np.ndarray, k: int = 16) -> list[np.ndarray]:
    """Undirected 3D axis candidates from the geometry (for isotropic second moments)."""
    out = []
    for dirs, w in _direction_features(mesh, center):
        n = np.linalg.norm(dirs, axis=1)
        ok = n > 1e-9 * max(1.0, n.max())
        d = dirs[ok] / n[ok, None]
        d = np.where((d[np.arange(len(d)), np.argmax(np.abs(d), axis=1)] < 0)[:, None], -d, d)
        out += _top_bins(np.round(d * 100.0), d, w[ok], k)
    return [_unit(x) for x in out]


def _plane_candidates(
    mesh: trimesh.Trimesh, center: np.ndarray, axis: np.ndarray, period: float, k: int = 12
) -> list[np.ndarray]:
    """Directions perpendicular to ``axis``, from the geometry, as angles modulo ``period`` (flip axes)."""
    e1 = _unit(np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0]))
    e2 = np.cross(axis, e1)
    phis = []
    for dirs, w in _direction_features(mesh, center):
        x, y = dirs @ e1, dirs @ e2
        r = np.hypot(x, y)
        ok = r > 1e-6 * max(1.0, r.max())
        phi = np.mod(np.arctan2(y[ok], x[ok]), period)
        phi = np.where(phi > period - 1e-9, 0.0, phi)
        phis += list(_top_bins(np.round(np.degrees(phi) * 4.0)[:, None], phi[:, None], w[ok], k))
    return [math.cos(p[0]) * e1 + math.sin(p[0]) * e2 for p in phis]


def _dedup_axes(axes: list[np.ndarray], cos_tol: float = 1 - 1e-7) -> list[np.ndarray]:
    out: list[np.ndarray] = []
    for a in axes:
        a = _canonical_sign(_unit(np.asarray(a, dtype=np.float64)))
        if all(abs(float(a @ b)) < cos_tol for b in out):
            out.append(a)
    return out


def _closure(generators: list[np.ndarray], max_size: int, t_tol: float) -> list[np.ndarray]:
    """All products of the generators (4x4), identity first."""
    group = [np.eye(4)]

    def known(T: np.ndarray) -> bool:
        return any(
            np.abs(T[:3, :3] - G[:3, :3]).max() < 1e-5 and np.abs(T[:3, 3] - G[:3, 3]).max() < t_tol for G in group
        )

    frontier = [np.eye(4)]
    while frontier and len(group) < max_size:
        new = []
        for A in frontier:
            for G in generators:
                T = G @ A
                if not known(T):
                    group.append(T)
                    new.append(T)
        frontier = new
    return group


def _clean(v: np.ndarray) -> list[float]:
    """Plain floats with round-off noise removed (-0.0 and 1e-17 become 0.0)."""
    v = np.round(np.asarray(v, dtype=np.float64).reshape(-1), 10)
    v[np.abs(v) < 1e-10] = 0.0
    return [float(x) for x in v]


def _as_bop(T: np.ndarray) -> list[float]:
    return _clean(T)


def _sort_key(T: np.ndarray) -> tuple:
    rv = Rotation.from_matrix(T[:3, :3]).as_rotvec()
    angle = float(np.linalg.norm(rv))
    axis = _canonical_sign(rv / angle) if angle > 1e-9 else np.zeros(3)
    return (round(angle, 6), *(-np.round(np.abs(axis), 6)), *np.round(axis, 6))


def symmetry_error(model: ObjectModel | trimesh.Trimesh, T: Any, n_points: int = 2000, seed: int = 0) -> float:
    """Symmetric surface distance (mm) between a model and itself moved by the 4x4 ``T``.

    Args:
        model: an :class:`ObjectModel` (or a ``trimesh.Trimesh`` in mm).
        T: (4, 4) or (16,) rigid transform ``x -> R x + t`` in the model frame, mm (a BOP
            ``symmetries_discrete`` entry).
        n_points: surface samples moved by ``T``.

    Returns:
        The largest distance from a moved sample (by ``T`` or ``T^-1``) to the surface.

    Example:
        >>> import trimesh
        >>> box = ObjectModel.from_trimesh(trimesh.creation.box((30, 20, 10)))
        >>> symmetry_error(box, [1, 0, 0, 0, 0, -1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1]) < 0.05
        True
    """
    mesh = _mesh_of(model)
    M = np.asarray(T, dtype=np.float64)
    KORNIA_CHECK(M.size == 16, f"symmetry_error: T must be a 4x4 or 16 numbers, got shape {M.shape}")
    return _SurfaceMatcher(mesh, n_points, 10 * n_points, seed).error(M.reshape(4, 4))


def _mesh_of(model: ObjectModel | trimesh.Trimesh) -> trimesh.Trimesh:
    if isinstance(model, ObjectModel):
        return model.mesh
    KORNIA_CHECK(
        isinstance(model, trimesh.Trimesh),
        f"model must be an ObjectModel or a trimesh.Trimesh, got {type(model).__name__}",
    )
    KORNIA_CHECK(len(model.faces) > 0, "model: the mesh has no faces")
    return model


def detect_symmetries(
    model: ObjectModel | trimesh.Trimesh,
    tol: float | None = None,
    *,
    max_order: int = 12,
    n_points: int = 1500,
    n_reference: int = 20000,
    seed: int = 0,
) -> dict[str, list]:
    """Find the rotational symmetries of an object's surface, in BOP ``models_info`` form.

    Tries the continuous and the n-fold rotations (n = 2 .. ``max_order``) about every
    candidate axis through the centre of mass, then the 180-degree flips about axes
    perpendicular to the main axis, and expands the generators that map the surface
    onto itself (symmetric surface distance below ``tol``) into the whole group.

    Args:
        model: an :class:`ObjectModel` (or a ``trimesh.Trimesh`` in mm).
        tol: largest allowed surface distance, mm; default 0.5 % of the diameter.
        max_order: highest discrete rotation order tried; higher orders count as continuous
            only if they pass the continuous test.
        n_points: surface samples moved by each candidate transform.
        n_reference: dense surface samples the moved ones are matched against.
        seed: sampling seed (the result is deterministic for a given seed).

    Returns:
        ``{"symmetries_discrete": [16 floats, ...], "symmetries_continuous": [{"axis": [3], "offset": [3]}, ...]}``:
        every non-identity element of the discrete group as a row-major 4x4 (BOP lists the whole group,
        not its generators); with a continuous axis, the discrete list keeps one flip (if any), since
        bop_toolkit composes each discrete entry with every continuous step.

    Convention:
        Model frame, mm. Transforms map model points ``x -> R x + t``; each rotation axis passes
        through the centre of mass (volume centre if the mesh is watertight, else the surface
        centroid), which is also the ``offset`` of continuous axes. A sphere (continuous about every
        axis) cannot be written in BOP form: it is reported as one continuous axis plus a flip, with a
        warning.

    Example:
        >>> import trimesh
        >>> box = ObjectModel.from_trimesh(trimesh.creation.box((30, 20, 10)))
        >>> sym = detect_symmetries(box)
        >>> len(sym["symmetries_discrete"]), len(sym["symmetries_continuous"])
        (3, 0)
    """
    mesh = _mesh_of(model)
    KORNIA_CHECK(isinstance(max_order, int) and max_order >= 2, f"max_order must be an int >= 2, got {max_order!r}")
    KORNIA_CHECK(n_points >= 16 and n_reference >= n_points, "need n_points >= 16 and n_reference >= n_points")
    diameter = model.diameter if isinstance(model, ObjectModel) else bop_diameter(mesh.vertices)
    tol = 0.005 * diameter if tol is None else float(tol)
    KORNIA_CHECK(tol > 0 and math.isfinite(tol), f"tol must be a positive number of mm, got {tol}")

    matcher = _SurfaceMatcher(mesh, n_points, n_reference, seed)
    surf_center, second = _surface_moments(mesh)
    center = np.asarray(mesh.center_mass, dtype=np.float64) if mesh.is_volume else surf_center
    w, V = np.linalg.eigh(second)
    close = np.abs(w[:, None] - w[None, :]) <= _DEGENERATE_REL * max(w.max(), 1e-12)

    def is_symmetry(T: np.ndarray) -> bool:
        return matcher.error(T, tol) <= tol

    # Candidate axes and, for each, the plane of perpendicular directions that the inertia cannot resolve.
    if close.all():
        axes = _dedup_axes(list(V.T) + _space_candidates(mesh, center))
        unique_axis = None
    else:
        axes = _dedup_axes(list(V.T))
        singles = [i for i in range(3) if close[i].sum() == 1]
        unique_axis = V[:, singles[0]] if len(singles) == 1 else None

    continuous: list[np.ndarray] = []
    orders: dict[int, int] = {}
    for ai, a in enumerate(axes):
        if all(is_symmetry(_about(_rotation(a, math.radians(d)), center)) for d in _CONTINUOUS_TEST_DEG):
            continuous.append(a)
            continue
        passing = [n for n in range(2, max_order + 1) if is_symmetry(_about(_rotation(a, 2 * math.pi / n), center))]
        orders[ai] = max(passing) if passing else 1

    flips: list[np.ndarray] = []
    generators: list[np.ndarray] = []
    for ai, n in orders.items():
        if n >= 2:
            generators.append(_about(_rotation(axes[ai], 2 * math.pi / n), center))
            if n == 2:
                flips.append(axes[ai])

    # Main axis, whose perpendicular flips the inertia cannot pin down: the continuous axis, else the
    # inertia's unique axis (with its order, possibly 1), else (isotropic) the highest-order axis.
    main: np.ndarray | None = None
    period: float | None = None
    if continuous:
        main = continuous[0]
    elif unique_axis is not None:
        ui = int(np.argmax([abs(float(a @ unique_axis)) for a in axes]))
        main, period = axes[ui], math.pi / orders[ui]
    elif close.all() and orders and max(orders.values()) >= 2:
        best = max(orders, key=lambda i: (orders[i], -i))
        main, period = axes[best], math.pi / orders[best]

    if main is not None:
        perpendicular_flips = [f for f in flips if abs(float(f @ main)) < 1e-6]
        if not perpendicular_flips:
            if period is None:  # continuous: every perpendicular flip is equivalent
                e1 = _unit(np.cross(main, [1.0, 0.0, 0.0] if abs(main[0]) < 0.9 else [0.0, 1.0, 0.0]))
                cands = [e1]
            else:
                cands = _dedup_axes(_plane_candidates(mesh, center, main, period))
            for f in cands:
                T = _about(_rotation(f, math.pi), center)
                if is_symmetry(T):
                    generators.append(T)
                    flips.append(f)
                    break

    sym: dict[str, list] = {"symmetries_discrete": [], "symmetries_continuous": []}
    if continuous:
        if len(continuous) > 1:
            warnings.warn(
                "detect_symmetries: continuous symmetry about several axes (sphere-like); BOP form keeps one axis",
                stacklevel=2,
            )
        a = _canonical_sign(main)
        sym["symmetries_continuous"].append({"axis": _clean(a), "offset": _clean(center)})
        perp = [f for f in flips if abs(float(f @ main)) < 1e-6]
        if perp:
            sym["symmetries_discrete"].append(_as_bop(_about(_rotation(perp[0], math.pi), center)))
        return sym

    group = _closure(generators, max_size=121, t_tol=1e-3 * max(diameter, 1.0))
    if len(group) > 120:
        warnings.warn("detect_symmetries: the symmetry group exceeds 120 elements; the list is truncated", stacklevel=2)
    elements = group[1:]
    failing = [T for T in elements if matcher.error(T, tol) > tol]
    if failing:
        warnings.warn(
            f"detect_symmetries: {len(failing)} composed transforms exceed tol={tol:g} mm; "
            "the part is near the tolerance, consider another tol",
            stacklevel=2,
        )
    sym["symmetries_discrete"] = [_as_bop(T) for T in sorted(elements, key=_sort_key)]
    return sym


def __getattr__(name: str) -> Any:
    # NearSymmetry and near_symmetries moved to kspecpose.objects.near_symmetry; the old import path still works
    # (imported on use, as that module imports this one's surface matcher).
    if name in ("NearSymmetry", "near_symmetries"):
        from kspecpose.objects import near_symmetry

        return getattr(near_symmetry, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
