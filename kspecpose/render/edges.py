"""Rules for the edge image shared by both backends: depth tolerance, silhouettes, line widths.

An edge pixel is drawn where a model edge is sharp (or an occluding contour
for this pose) and visible: its camera depth is at most ``tol`` behind the
farthest surface in the 3x3 pixels around its centreline pixel (background
counts as infinitely far). The silhouette is added from the rendered labels:
an object pixel whose neighbour (within ``max(1, width / 2)`` px) is
background, or a different object farther away.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

# Tolerance = _TOL_DIAMETER * diameter + _TOL_PIXELS * (depth of one pixel's footprint), in mm.
_TOL_DIAMETER = 0.01
_TOL_PIXELS = 2.0


def edge_depth_tolerance(diameter: torch.Tensor, z_center: torch.Tensor, focal: torch.Tensor) -> torch.Tensor:
    """How far (mm) an edge may lie behind the surface and still count as visible.

    Covers float error and the half-pixel offset between a crease and the nearest
    pixel centre on its faces; a hidden edge lies a wall thickness behind.

    Args:
        diameter: (B,) model diameters, mm.
        z_center: (B,) camera depth of the model centre, mm.
        focal: (B,) focal length in px.

    Returns:
        (B,) tolerance in mm.

    Example:
        >>> round(float(edge_depth_tolerance(torch.tensor([100.]), torch.tensor([500.]), torch.tensor([500.]))), 4)
        3.0
    """
    return _TOL_DIAMETER * diameter + _TOL_PIXELS * z_center.abs().clamp(min=1e-3) / focal


def silhouette_radius(edge_width: float) -> float:
    """Neighbourhood radius (px) for the silhouette test: 4-neighbours for widths up to 2."""
    return max(1.0, 0.5 * float(edge_width))


def silhouette_offsets(edge_width: float) -> list[tuple[int, int]]:
    """Integer pixel offsets ``(dx, dy) != 0`` within :func:`silhouette_radius`."""
    r = silhouette_radius(edge_width)
    ri = int(r)
    return [(dx, dy) for dy in range(-ri, ri + 1) for dx in range(-ri, ri + 1) if 0 < dx * dx + dy * dy <= r * r + 1e-9]


def silhouette_from_labels(labels: torch.Tensor, depth: torch.Tensor, edge_width: float = 1.0) -> torch.Tensor:
    """Outline pixels of each labelled object, inside its mask (torch version of the GL pass).

    Args:
        labels: (B, H, W) integer labels, 0 = background.
        depth: (B, H, W) camera z, mm (any value where background).
        edge_width: line width in px.

    Returns:
        (B, H, W) bool.

    Example:
        >>> lab = torch.zeros(1, 5, 5, dtype=torch.long); lab[0, 1:4, 1:4] = 1
        >>> silhouette_from_labels(lab, lab.float())[0].int()
        tensor([[0, 0, 0, 0, 0],
                [0, 1, 1, 1, 0],
                [0, 1, 0, 1, 0],
                [0, 1, 1, 1, 0],
                [0, 0, 0, 0, 0]], dtype=torch.int32)
    """
    offs = silhouette_offsets(edge_width)
    r = max(max(abs(dx), abs(dy)) for dx, dy in offs)
    H, W = labels.shape[-2:]
    # Replicate padding = clamping neighbours to the image, as the GL pass does per tile.
    lp = F.pad(labels[:, None].float(), (r, r, r, r), mode="replicate")[:, 0]
    zp = F.pad(depth[:, None].float(), (r, r, r, r), mode="replicate")[:, 0]
    lab = labels.float()
    out = torch.zeros_like(labels, dtype=torch.bool)
    for dx, dy in offs:
        ln = lp[:, r + dy : r + dy + H, r + dx : r + dx + W]
        zn = zp[:, r + dy : r + dy + H, r + dx : r + dx + W]
        out |= (ln == 0) | ((ln != lab) & (zn > depth))
    return out & (labels > 0)
