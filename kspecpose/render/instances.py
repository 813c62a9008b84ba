"""Per-pose render parameters shared by the backends: depth range, edge tolerance, labels."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from kspecpose.render.edges import edge_depth_tolerance
from kspecpose.render.mesh_data import MeshData

# The depth range hugs the bounding sphere; near never drops below this fraction of far
# (24-bit depth precision) nor below _NEAR_MIN_MM.
_SPHERE_MARGIN = 1.05
_NEAR_FRACTION = 1e-3
_NEAR_MIN_MM = 1e-2


@dataclass
class InstanceParams:
    """Per-instance values (N instances), float64 on the poses' device.

    Attributes:
        R: (N, 3, 3); t: (N, 3) mm; K: (N, 3, 3).
        near, far: (N,) clipping depths, mm (shared by all instances of a scene).
        tol: (N,) edge depth tolerance, mm.
        label: (N,) float labels written to the label channel (1.. ; 0 = background).
        tile: (N,) long, which output image each instance goes to.
    """

    R: torch.Tensor
    t: torch.Tensor
    K: torch.Tensor
    near: torch.Tensor
    far: torch.Tensor
    tol: torch.Tensor
    label: torch.Tensor
    tile: torch.Tensor


def instance_params(
    meshes: list[MeshData], R: torch.Tensor, t: torch.Tensor, K: torch.Tensor, scene: bool
) -> InstanceParams:
    """Depth ranges, tolerances, labels and tile indices for ``N`` posed meshes.

    Args:
        meshes: N mesh data, one per pose.
        R: (N, 3, 3); t: (N, 3) mm; K: (N, 3, 3).
        scene: all instances share one image (common depth range, labels 1..N)
            instead of one image each (label 1).
    """
    dev = R.device
    R, t, K = R.double(), t.double(), K.double()
    c = torch.from_numpy(np.array([m.center for m in meshes], dtype=np.float64).reshape(-1, 3)).to(dev)
    r = torch.tensor([m.radius for m in meshes], dtype=torch.float64, device=dev).reshape(-1)
    diam = torch.tensor([m.diameter for m in meshes], dtype=torch.float64, device=dev).reshape(-1)
    zc = (R[:, 2, :] * c).sum(-1) + t[:, 2]
    near = zc - _SPHERE_MARGIN * r
    far = zc + _SPHERE_MARGIN * r
    if scene and len(meshes):
        near = near.min().expand_as(near).clone()
        far = far.max().expand_as(far).clone()
    behind = far <= 0
    near = torch.maximum(torch.maximum(near, _NEAR_FRACTION * far), torch.full_like(near, _NEAR_MIN_MM))
    far = torch.where(behind, torch.full_like(far, 2.0), torch.maximum(far, 2.0 * near))
    near = torch.where(behind, torch.ones_like(near), near)
    focal = 0.5 * (K[:, 0, 0] + K[:, 1, 1])
    tol = edge_depth_tolerance(diam, zc, focal)
    n = len(meshes)
    idx = torch.arange(n, device=dev)
    label = (idx + 1).double() if scene else torch.ones(n, dtype=torch.float64, device=dev)
    tile = torch.zeros(n, dtype=torch.long, device=dev) if scene else idx
    return InstanceParams(R=R, t=t, K=K, near=near, far=far, tol=tol, label=label, tile=tile)


def group_by_mesh(meshes: list[MeshData], indices=None) -> list[list[int]]:
    """Instance indices grouped by mesh (first-seen order): one draw per group.

    Example:
        >>> a, b = object(), object()
        >>> group_by_mesh([a, b, a])
        [[0, 2], [1]]
    """
    groups: dict[int, list[int]] = {}
    for i in range(len(meshes)) if indices is None else indices:
        groups.setdefault(id(meshes[int(i)]), []).append(int(i))
    return list(groups.values())
