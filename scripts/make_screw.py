"""Write a socket-head cap screw tessellated as finely as a CAD export (an OBJ in metres), for checking the path a
user's own CAD file takes: units read as metres, a mesh of 140 000 faces decimated for the renderers, a 6-fold
symmetry found, and the training-free poses (docs/accuracy.md, session 29)::

    python scripts/make_screw.py /work/data/screw/cap_screw_m.obj
    kspecpose generate "objects=[/work/data/screw/cap_screw_m.obj]" output_dir=/work/data/screw split=test \\
        num_scenes=10 images_per_scene=4 seed=7000
    kspecpose evaluate mode=template boxes=gt data_root=/work/data/screw split=test

13 x 38 mm: a head of 13 mm with a chamfered top, a hexagonal socket 7.2 mm across the corners and 3 mm deep, and a
shank of 30 mm with an M8 x 1.25-like sawtooth thread (a revolved profile of 470 points x 720 sections).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import trimesh


def cap_screw(sections: int = 720) -> trimesh.Trimesh:
    """The screw, in mm, centred on its bounding box, its axis along z."""
    z = np.linspace(0.6, 30.0, 470)
    r = 4.0 - 0.54 * np.abs(((z / 1.25) % 1.0) - 0.5) * 2
    prof = np.concatenate([[[0.0, 0.0], [3.4, 0.0]], np.stack([r, z], 1), [[6.5, 30.0], [6.5, 37.3], [5.8, 38.0], [0.0, 38.0]]])
    body = trimesh.creation.revolve(prof, sections=sections)
    socket = trimesh.creation.cylinder(radius=3.6, height=5.0, sections=6)
    socket.apply_translation((0.0, 0.0, 36.0))
    body = trimesh.boolean.difference([body, socket], engine="manifold")
    body.apply_translation(-body.bounds.mean(0))
    return body


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("out", type=Path, help="the OBJ to write (metres)")
    ap.add_argument("--sections", type=int, default=720)
    a = ap.parse_args()
    mesh = cap_screw(a.sections)
    print(f"{len(mesh.faces)} faces, {mesh.extents.round(2).tolist()} mm, watertight {mesh.is_watertight}")
    mesh.apply_scale(0.001)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    mesh.export(a.out)
    print(f"wrote {a.out} (metres)")


if __name__ == "__main__":
    main()
