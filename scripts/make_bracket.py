"""Write the L-bracket that docs/accuracy.md uses as "a part it was not tuned on" (an OBJ in millimetres).

A 44 x 30 x 4 mm plate, a 4 mm wall along one long edge, a triangular rib between them near one end and a round
boss on the plate: no axis of revolution, no mirror plane that maps it to itself, and no hexagon, so it shares no
shape prior with the built-in parts. Built from trimesh primitives, so the check needs no file from outside the
project::

    python scripts/make_bracket.py /work/data/bracket.obj
    kspecpose generate objects=[/work/data/bracket.obj] output_dir=/work/data/unseen split=test \\
        num_scenes=20 images_per_scene=4 seed=1000
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import trimesh


def bracket() -> trimesh.Trimesh:
    """The bracket, in mm, centred near the origin."""
    plate = trimesh.creation.box((44.0, 30.0, 4.0))
    plate.apply_translation((0.0, 0.0, 2.0))
    wall = trimesh.creation.box((44.0, 4.0, 26.0))
    wall.apply_translation((0.0, -13.0, 13.0))
    # The rib: a right triangle in the y-z plane (wall face to plate top), extruded 4 mm along x, near one end.
    tri = np.array([[-11.0, 4.0], [4.0, 4.0], [-11.0, 20.0]])
    rib = trimesh.creation.extrude_triangulation(tri, np.array([[0, 1, 2]]), 4.0)
    # extrude_triangulation extrudes along z: map its (x, y, z) to the bracket's (y, z, x).
    rib.apply_transform(np.array([[0, 0, 1, 14.0], [1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 1]], dtype=float))
    boss = trimesh.creation.cylinder(radius=5.0, height=6.0, sections=32)
    boss.apply_translation((-9.0, 5.0, 7.0))
    parts = [plate, wall, rib, boss]
    try:
        mesh = trimesh.boolean.union(parts, engine="manifold")
    except Exception:  # noqa: BLE001 - no boolean engine: overlapping shells render the same
        mesh = trimesh.util.concatenate(parts)
    mesh.apply_translation(-mesh.bounding_box.centroid)
    return mesh


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path, help="the .obj to write")
    out = ap.parse_args().out
    mesh = bracket()
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp.obj")
    mesh.export(tmp)
    tmp.replace(out)
    print(f"{out}: {len(mesh.faces)} faces, extent {np.round(mesh.extents, 1).tolist()} mm, watertight {mesh.is_watertight}")


if __name__ == "__main__":
    main()
