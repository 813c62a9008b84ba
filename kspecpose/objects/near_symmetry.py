"""Near symmetries: turning axes about which a part is symmetric except for a small feature.

A pulley with a set-screw hole, a shaft with a flat, an L-bracket whose half turn swaps plate and wall: a pose
search must try the turns about such an axis, because only the feature tells them apart. The axes and their
scoring (the symmetric surface distance of :mod:`kspecpose.objects.symmetry_detection`) are the exact detector's;
this module reports the axes whose turns are close to, not within, a symmetry.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import trimesh

from kspecpose.objects.model import ObjectModel, bop_diameter
from kspecpose.objects.symmetry_detection import (
    _CONTINUOUS_TEST_DEG,
    _about,
    _canonical_sign,
    _clean,
    _dedup_axes,
    _mesh_of,
    _rotation,
    _surface_moments,
    _SurfaceMatcher,
)


@dataclass(frozen=True)
class NearSymmetry:
    """A turning axis about which the part is symmetric except for a small feature.

    Attributes:
        axis: (3,) unit axis, model frame; offset: (3,) a point on it (the centre of mass), mm.
        deviation_mm: the largest symmetric surface distance over the tested turns: how far the deciding
            feature (a set-screw hole, a flat, a boss) sits from the turned surface.
        exact: True when the turns are exact symmetries (deviation within ``tol``).
        order: 0 for a near-continuous axis (every turn looks alike); n >= 2 for a near n-fold one, where only the
            turns by multiples of 360/n degrees look alike (an L-bracket turned 180 degrees about the bisector of
            its L, plate and wall swapped, differs only by a boss).
    """

    axis: tuple[float, float, float]
    offset: tuple[float, float, float]
    deviation_mm: float
    exact: bool
    order: int = 0

    @property
    def angles(self) -> tuple[float, ...]:
        """The turns (radians, the identity left out) that look alike about a discrete axis; () for a continuous one."""
        return tuple(2.0 * math.pi * k / self.order for k in range(1, self.order)) if self.order >= 2 else ()


def near_symmetries(
    model: ObjectModel | trimesh.Trimesh,
    max_deviation: float = 0.15,
    tol: float | None = None,
    *,
    n_points: int = 1500,
    n_reference: int = 20000,
    seed: int = 0,
    orders: tuple[int, ...] = (),
) -> list[NearSymmetry]:
    """Axes of near symmetry: turning the part about them moves only a small feature.

    Each eigenvector of the surface's second-moment tensor (through the centre of mass, as in
    :func:`detect_symmetries`) is turned by a few unrelated angles; the largest symmetric surface
    distance is its deviation. An axis is reported when the deviation is at most ``max_deviation``
    times the diameter. Such parts (a pulley with a set-screw hole, a shaft with a flat) look alike at
    every spin about the axis except for the feature, so a pose search must try spins about it.

    With ``orders``, an axis that is not near-continuous is also tried as a near n-fold one (``order`` n, the
    largest of ``orders`` whose every turn by a multiple of 360/n deviates at most ``max_deviation``): a part
    that looks like itself turned half-way round, except for a small feature, is the look-alike flip a pose
    search must try as well.

    Args:
        model: an :class:`ObjectModel` (or a ``trimesh.Trimesh`` in mm).
        max_deviation: largest deviation reported, as a fraction of the diameter.
        tol: deviation up to which the axis is an exact symmetry (default 0.5 % of the diameter).
        orders: n-fold turns tried about the axes that are not near-continuous (e.g. ``(2, 3, 4, 6)``; () = none).

    Returns:
        :class:`NearSymmetry` entries, continuous ones first, each kind smallest deviation first (empty for a part
        with no such axis).

    Example:
        >>> import trimesh
        >>> cyl = trimesh.creation.cylinder(radius=10, height=40, sections=64)
        >>> flat = trimesh.creation.box((4, 30, 50), transform=trimesh.transformations.translation_matrix([10, 0, 0]))
        >>> shaft = ObjectModel.from_trimesh(cyl.difference(flat))
        >>> ns = near_symmetries(shaft)
        >>> len(ns) >= 1, abs(ns[0].axis[2]) > 0.99, ns[0].exact, 0.2 < ns[0].deviation_mm < 6
        (True, True, False, True)
    """
    mesh = _mesh_of(model)
    diameter = model.diameter if isinstance(model, ObjectModel) else bop_diameter(mesh.vertices)
    tol = 0.005 * diameter if tol is None else float(tol)
    matcher = _SurfaceMatcher(mesh, n_points, n_reference, seed)
    surf_center, second = _surface_moments(mesh)
    center = np.asarray(mesh.center_mass, dtype=np.float64) if mesh.is_volume else surf_center
    _, V = np.linalg.eigh(second)
    out: list[NearSymmetry] = []
    discrete: list[NearSymmetry] = []
    limit = max_deviation * diameter
    for a in _dedup_axes(list(V.T)):
        ax = tuple(_clean(_canonical_sign(a)))
        dev = max(matcher.error(_about(_rotation(a, math.radians(d)), center)) for d in _CONTINUOUS_TEST_DEG)
        if dev <= limit:
            out.append(NearSymmetry(ax, tuple(_clean(center)), float(dev), bool(dev <= tol)))
            continue
        for n in sorted({int(o) for o in orders if int(o) >= 2}, reverse=True):
            devs = [matcher.error(_about(_rotation(a, 2.0 * math.pi * k / n), center)) for k in range(1, n // 2 + 1)]
            # A turn by k/n and by (n-k)/n are inverses: the matcher's error is symmetric, so half the turns suffice.
            # The inertia axis through the centre of mass, as found: a trimmed-ICP refinement of the turn moved the
            # bracket's axis by 5 deg and did worse on a held-out split (docs/accuracy.md, "Look-alike turns").
            if max(devs) <= limit:
                discrete.append(NearSymmetry(ax, tuple(_clean(center)), float(max(devs)), bool(max(devs) <= tol), n))
                break
    return sorted(out, key=lambda n: n.deviation_mm) + sorted(discrete, key=lambda n: n.deviation_mm)


__all__ = ["NearSymmetry", "near_symmetries"]
