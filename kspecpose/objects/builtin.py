"""The paper's five MISUMI parts as parametric CAD, at catalogue size in mm.

Each part is built from solids of revolution and primitives with trimesh, using
manifold3d as the boolean engine, so every mesh is watertight. The model frame
is centred on the part's bounding box with the main (turning) axis along +z.
The symmetries are written in by hand below and checked against
:func:`kspecpose.objects.detect_symmetries` in the tests.

Dimensions follow the catalogue numbers the paper names; details the paper does
not give (groove radius, hole positions, chamfers) are plausible choices, listed
in each builder.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import math
from collections.abc import Iterable

import numpy as np
import trimesh

from kspecpose.objects.model import ObjectModel

BUILTIN_NAMES: tuple[str, ...] = ("pulley", "housing", "nut", "shaft", "pulley_with_screw")
_OBJ_IDS = {name: i + 1 for i, name in enumerate(BUILTIN_NAMES)}
_CATALOGUE = {
    "pulley": "MISUMI MBRFA30-2-P6 round-belt pulley, P.D. 30",
    "housing": "MISUMI SBARB6200ZZ-30 flanged bearing housing",
    "nut": "MISUMI SLBNR6 hex nut M6",
    "shaft": "shaft D10 x 75 with a flat",
    "pulley_with_screw": "MISUMI MBRFA30-2-P6 pulley with its M4 set screw",
}

# Segment counts: multiples of 12 and 4 so that the tessellation keeps the parts' 6-fold / 4-fold / 2-fold
# symmetries exactly; 64-96 keeps the facet error of the largest circles below 0.02 mm.
_SEG_LARGE = 96
_SEG_SMALL = 48


# ------------------------------------------------------------------ declared symmetries (by hand)
def _rz(deg: float) -> list[float]:
    """Row-major 4x4 of a rotation about +z through the origin."""
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return [c, -s, 0.0, 0.0, s, c, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]


def _flip(deg: float) -> list[float]:
    """Row-major 4x4 of the 180-degree rotation about the axis (cos deg, sin deg, 0) through the origin."""
    c, s = math.cos(math.radians(2 * deg)), math.sin(math.radians(2 * deg))
    return [c, s, 0.0, 0.0, s, -c, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, 1.0]


_SYMMETRIES: dict[str, dict[str, list]] = {
    # The set-screw hole along +x breaks the turning symmetry; only the flip about the hole axis keeps it.
    "pulley": {"symmetries_discrete": [_flip(0)], "symmetries_continuous": []},
    # Four flange bolt holes, flange on one end: 4-fold about z, no flip.
    "housing": {"symmetries_discrete": [_rz(90), _rz(180), _rz(270)], "symmetries_continuous": []},
    # Hexagon with both faces chamfered: 6-fold about z plus the six flips (dihedral group D6, 12 elements).
    "nut": {
        "symmetries_discrete": [_rz(60), _rz(120), _rz(180), _rz(240), _rz(300)] + [_flip(30 * k) for k in range(6)],
        "symmetries_continuous": [],
    },
    # The flat (normal +x) along the whole length breaks the turning symmetry; the end-for-end flip about x keeps it.
    "shaft": {"symmetries_discrete": [_flip(0)], "symmetries_continuous": []},
    # The set screw sits in the hole along +x, its hex socket 2-fold about x: same as the pulley.
    "pulley_with_screw": {"symmetries_discrete": [_flip(0)], "symmetries_continuous": []},
}


# ------------------------------------------------------------------ geometry helpers
def _revolve(profile_rz: Iterable[tuple[float, float]], sections: int) -> trimesh.Trimesh:
    """Solid of revolution about z from a closed (r, z) profile (any orientation)."""
    p = np.asarray(list(profile_rz), dtype=np.float64)
    # trimesh wants a closed, counter-clockwise loop for outward normals.
    if 0.5 * np.sum(p[:, 0] * np.roll(p[:, 1], -1) - np.roll(p[:, 0], -1) * p[:, 1]) < 0:
        p = p[::-1]
    p = np.vstack([p, p[:1]])
    return trimesh.creation.revolve(p, sections=sections)


def _arc(center: tuple[float, float], radius: float, a0_deg: float, a1_deg: float, n: int) -> list[tuple[float, float]]:
    a = np.radians(np.linspace(a0_deg, a1_deg, n))
    return [(center[0] + radius * math.cos(t), center[1] + radius * math.sin(t)) for t in a]


def _rod(p0: tuple[float, ...], p1: tuple[float, ...], radius: float, sections: int) -> trimesh.Trimesh:
    """Cylinder from ``p0`` to ``p1``."""
    return trimesh.creation.cylinder(radius=radius, segment=np.array([p0, p1], dtype=np.float64), sections=sections)


def _difference(a: trimesh.Trimesh, *cut: trimesh.Trimesh) -> trimesh.Trimesh:
    return trimesh.boolean.difference([a, *cut], engine="manifold")


def _union(*parts: trimesh.Trimesh) -> trimesh.Trimesh:
    return trimesh.boolean.union(list(parts), engine="manifold")


def _intersection(*parts: trimesh.Trimesh) -> trimesh.Trimesh:
    return trimesh.boolean.intersection(list(parts), engine="manifold")


def _centered(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    lo, hi = mesh.bounds
    mesh.apply_translation(-0.5 * (lo + hi))
    return mesh


# ------------------------------------------------------------------ the parts
# Pulley MBRFA30-2-P6: OD 32 x 10 wide, P.D. 30 round-belt groove (R2, i.e. for a 4 mm belt centred on the
# pitch circle), 6 mm bore (P6), 0.5 mm chamfers; M4 set-screw hole (3.3 mm tap drill) along +x at mid-width.
_PULLEY_OD, _PULLEY_W, _PULLEY_BORE = 32.0, 10.0, 6.0
_PULLEY_PD, _GROOVE_R = 30.0, 2.0
_SCREW_HOLE_R = 1.65


def _pulley_body() -> trimesh.Trimesh:
    ro, hw, rb, ch = _PULLEY_OD / 2, _PULLEY_W / 2, _PULLEY_BORE / 2, 0.5
    rc = _PULLEY_PD / 2
    # The groove circle meets the rim where (ro - rc)^2 + z^2 = R^2.
    zg = math.sqrt(_GROOVE_R**2 - (ro - rc) ** 2)
    a = math.degrees(math.atan2(zg, ro - rc))
    profile = [(rb + 0.3, -hw), (ro - ch, -hw), (ro, -hw + ch), (ro, -zg)]
    profile += _arc((rc, 0.0), _GROOVE_R, -a, -360 + a, 25)[1:-1]
    profile += [(ro, zg), (ro, hw - ch), (ro - ch, hw), (rb + 0.3, hw), (rb, hw - 0.3), (rb, -hw + 0.3)]
    body = _revolve(profile, _SEG_LARGE)
    hole = _rod((0.0, 0.0, 0.0), (ro + 1.0, 0.0, 0.0), _SCREW_HOLE_R, 24)
    return _difference(body, hole)


def _pulley() -> trimesh.Trimesh:
    return _centered(_pulley_body())


def _pulley_with_screw() -> trimesh.Trimesh:
    # M4 x 6 hex-socket set screw, tip 0.2 mm off the bore, socket 2 mm across flats x 2 mm deep. Its radius is a
    # touch over the tap drill (the thread bites into the hole wall) so that the union is one solid.
    tip, length = _PULLEY_BORE / 2 + 0.2, 6.0
    screw = _rod((tip, 0.0, 0.0), (tip + length, 0.0, 0.0), _SCREW_HOLE_R + 0.1, 24)
    socket_r = 1.0 / math.cos(math.pi / 6)  # circumradius of a 2 mm A/F hexagon
    socket = _rod((tip + length - 2.0, 0.0, 0.0), (tip + length + 0.5, 0.0, 0.0), socket_r, 6)
    return _centered(_union(_pulley_body(), _difference(screw, socket)))


# Housing SBARB6200ZZ-30: 30 long; round flange 54 x 7 with four 4.5 mm bolt holes on a 46 mm pitch circle; body
# 38 diameter; bearing seat 30 x 9 deep (6200 bearing OD) at the flange end, 26 through bore; 0.5 mm chamfers.
def _housing() -> trimesh.Trimesh:
    L, rf, tf, rbody = 30.0, 27.0, 7.0, 19.0
    rseat, dseat, rbore, ch = 15.0, 9.0, 13.0, 0.5
    z0, z1 = -L / 2, L / 2
    profile = [
        (rseat + ch, z0),
        (rf - ch, z0),
        (rf, z0 + ch),
        (rf, z0 + tf),
        (rbody, z0 + tf),
        (rbody, z1 - ch),
        (rbody - ch, z1),
        (rbore + ch, z1),
        (rbore, z1 - ch),
        (rbore, z0 + dseat),
        (rseat, z0 + dseat),
        (rseat, z0 + ch),
    ]
    body = _revolve(profile, _SEG_LARGE)
    pcd_r, hole_r = 23.0, 2.25
    hole = _rod((pcd_r, 0.0, z0 - 1.0), (pcd_r, 0.0, z0 + tf + 1.0), hole_r, 24)
    holes = []
    for k in range(4):  # copies rotated by the symmetry itself, so the tessellation keeps it exactly
        h = hole.copy()
        h.apply_transform(trimesh.transformations.rotation_matrix(math.radians(45 + 90 * k), [0, 0, 1]))
        holes.append(h)
    return _centered(_difference(body, *holes))


# Nut SLBNR6: M6 hex nut, 10 across flats x 5 thick, 6 mm bore; both faces chamfered 30 degrees from a 9.5 mm
# circle, bore edges chamfered 0.3 mm.
def _nut() -> trimesh.Trimesh:
    s, h, rb = 10.0, 5.0, 3.0
    rcorner = s / 2 / math.cos(math.pi / 6)
    prism = trimesh.creation.cylinder(radius=rcorner, height=h, sections=6)  # corners at 0, 60, ... degrees
    r0, slope = 4.75, 1.0 / math.tan(math.radians(30))
    rmax = rcorner + 0.5
    dz = (rmax - r0) / slope
    bicone = _revolve(
        [(0.0, -h / 2), (r0, -h / 2), (rmax, -h / 2 + dz), (rmax, h / 2 - dz), (r0, h / 2), (0.0, h / 2)], _SEG_LARGE
    )
    bore = _revolve(
        [(0.0, -h / 2 - 1), (rb + 1.3, -h / 2 - 1), (rb, -h / 2 + 0.3)]
        + [(rb, h / 2 - 0.3), (rb + 1.3, h / 2 + 1), (0.0, h / 2 + 1)],
        _SEG_SMALL,
    )
    return _centered(_difference(_intersection(prism, bicone), bore))


# Shaft D10 x 75: 0.5 mm chamfers at both ends; a flat 1 mm deep (6 mm wide) along the whole length, normal +x.
def _shaft() -> trimesh.Trimesh:
    r, L, ch, depth = 5.0, 75.0, 0.5, 1.0
    profile = [(0.0, -L / 2), (r - ch, -L / 2), (r, -L / 2 + ch), (r, L / 2 - ch), (r - ch, L / 2), (0.0, L / 2)]
    body = _revolve(profile, _SEG_LARGE)
    cut = trimesh.creation.box(extents=(2 * depth + 2.0, 2 * r + 2.0, L + 2.0))
    cut.apply_translation((r - depth + (depth + 1.0), 0.0, 0.0))
    return _centered(_difference(body, cut))


_BUILDERS = {
    "pulley": _pulley,
    "housing": _housing,
    "nut": _nut,
    "shaft": _shaft,
    "pulley_with_screw": _pulley_with_screw,
}


@functools.lru_cache(maxsize=None)
def _cached(name: str) -> ObjectModel:
    mesh = _BUILDERS[name]()
    return ObjectModel.from_trimesh(
        mesh,
        units="mm",
        obj_id=_OBJ_IDS[name],
        name=name,
        source=f"builtin:{name}",
        symmetries=_SYMMETRIES[name],
    )


def builtin(name: str) -> ObjectModel:
    """One of the paper's five parts as an :class:`ObjectModel` (a fresh copy each call).

    Args:
        name: ``'pulley'`` (obj_id 1), ``'housing'`` (2), ``'nut'`` (3), ``'shaft'`` (4) or
            ``'pulley_with_screw'`` (5).

    Returns:
        The model with its hand-written BOP symmetries; ``models_info`` gives the BOP entry.

    Raises:
        ValueError: unknown name (the message lists the valid ones).

    Convention:
        Millimetres; model frame centred on the bounding box, main axis along +z; the pulley's
        set-screw hole points along +x, as does the shaft's flat.

    Example:
        >>> nut = builtin("nut")
        >>> nut.obj_id, round(nut.models_info["size_z"], 3), len(nut.symmetries["symmetries_discrete"])
        (3, 5.0, 11)
    """
    if name not in _BUILDERS:
        raise ValueError(f"unknown builtin object {name!r}; valid names: {', '.join(BUILTIN_NAMES)}")
    m = _cached(name)
    return dataclasses.replace(
        m, mesh=m.mesh.copy(), symmetries=copy.deepcopy(m.symmetries), origin_offset=m.origin_offset.copy()
    )


def builtin_models(names: Iterable[str] | None = None) -> dict[int, ObjectModel]:
    """Several built-in parts keyed by obj_id (all five by default).

    Example:
        >>> sorted(builtin_models(["nut", "pulley"]))
        [1, 3]
    """
    if isinstance(names, str):
        names = [names]
    models = [builtin(n) for n in (BUILTIN_NAMES if names is None else names)]
    return {m.obj_id: m for m in models}


def catalogue_name(name: str) -> str:
    """The catalogue description of a built-in part (for docs and logs)."""
    if name not in _CATALOGUE:
        raise ValueError(f"unknown builtin object {name!r}; valid names: {', '.join(BUILTIN_NAMES)}")
    return _CATALOGUE[name]
