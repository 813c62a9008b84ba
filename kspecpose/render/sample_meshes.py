"""Small procedural parts for renderer tests, benchmarks and the docs' contact sheet.

Not the project's builtin MISUMI parts (``kspecpose.objects.builtin``); these
only need to be quick to build and to have sharp edges, holes and self-occlusion.
"""

from __future__ import annotations

import numpy as np
import trimesh

from kspecpose.objects import ObjectModel


def pulley_mesh(sections: int = 64) -> trimesh.Trimesh:
    """A flanged pulley (bore 8 mm, flanges 40 mm, 20 mm long), about ``20.5 * sections`` faces.

    Example:
        >>> m = pulley_mesh(32)
        >>> bool(m.is_watertight), len(m.faces) > 500
        (True, True)
    """
    parts = [trimesh.creation.annulus(4.0, 8.0, 20.0, sections=sections), trimesh.creation.annulus(4.0, 14.0, 14.0, sections=sections)]
    for z in (-8.5, 8.5):
        flange = trimesh.creation.annulus(4.0, 20.0, 3.0, sections=sections)
        flange.apply_translation([0.0, 0.0, z])
        parts.append(flange)
    return trimesh.boolean.union(parts)


def pulley_model(faces: int = 1300, obj_id: int = 1) -> ObjectModel:
    """:func:`pulley_mesh` with roughly ``faces`` triangles, as an ``ObjectModel``."""
    sections = max(8, int(round(faces / 20.5)))
    return ObjectModel.from_trimesh(pulley_mesh(sections), obj_id=obj_id, name=f"pulley{sections}")


def stepped_block_mesh() -> trimesh.Trimesh:
    """A 30 x 20 x 10 mm block with a 10 mm step and a through hole: planar faces, concave creases."""
    base = trimesh.creation.box((30.0, 20.0, 10.0))
    step = trimesh.creation.box((10.0, 20.0, 10.0))
    step.apply_translation([10.0, 0.0, 10.0])
    hole = trimesh.creation.cylinder(3.0, 40.0, sections=24)
    hole.apply_translation([-7.0, 0.0, 0.0])
    return trimesh.boolean.difference([trimesh.boolean.union([base, step]), hole])


def box_model(size: tuple[float, float, float] = (20.0, 20.0, 20.0), obj_id: int = 1) -> ObjectModel:
    """An axis-aligned box centred at the origin."""
    return ObjectModel.from_trimesh(trimesh.creation.box(size), obj_id=obj_id, name="box")


def look_at_rotation(direction: np.ndarray, up: np.ndarray | None = None) -> np.ndarray:
    """Object-to-camera rotation that puts model direction ``direction`` towards the camera.

    The camera then sees the model from ``direction`` (the model's -direction points
    along the optical axis).

    Example:
        >>> R = look_at_rotation(np.array([0., 0., 1.]))
        >>> bool(np.allclose(R @ np.array([0., 0., 1.]), [0., 0., -1.], atol=1e-6))
        True
    """
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    z_cam = -d  # the camera looks along -direction in model coordinates
    up = np.array([0.0, 1.0, 0.0]) if up is None else np.asarray(up, dtype=np.float64)
    if abs(np.dot(up, z_cam)) > 0.99:
        up = np.array([1.0, 0.0, 0.0])
    x_cam = np.cross(up, z_cam)
    x_cam /= np.linalg.norm(x_cam)
    y_cam = np.cross(z_cam, x_cam)
    return np.stack([x_cam, y_cam, z_cam], axis=0)
