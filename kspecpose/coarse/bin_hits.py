"""Is a coarse rotation right up to symmetry and bin size? Helpers for tests and benchmarks of the matcher."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from kornia.core.check import KORNIA_CHECK_SHAPE

from kspecpose.geometry import ViewpointBins, symmetry_transforms
from kspecpose.metrics import rotation_error_deg


def _equivalents(R: torch.Tensor, symmetries: Mapping[str, Any] | None, max_step_deg: float) -> torch.Tensor:
    S_R, _ = symmetry_transforms(symmetries, max_step_deg, dtype=R.dtype, device=R.device)
    return torch.einsum("bij,sjk->bsik", R, S_R)  # (B, S, 3, 3)


def symmetric_rotation_error_deg(
    R_est: torch.Tensor,
    R_gt: torch.Tensor,
    symmetries: Mapping[str, Any] | None,
    max_step_deg: float = 5.0,
) -> torch.Tensor:
    """Smallest rotation error over the symmetric equivalents ``R_est @ S`` of the estimate, degrees.

    Args:
        R_est, R_gt: (B, 3, 3) object-to-camera rotations; symmetries: BOP entry or None.
        max_step_deg: discretisation of continuous symmetries.

    Returns:
        (B,) degrees.

    Example:
        >>> sym = {"symmetries_discrete": [[-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]]}
        >>> Rz180 = torch.diag(torch.tensor([-1., -1., 1.]))[None]
        >>> [round(x, 3) for x in symmetric_rotation_error_deg(Rz180, torch.eye(3)[None], sym).tolist()]
        [0.0]
    """
    KORNIA_CHECK_SHAPE(R_est, ["B", "3", "3"])
    KORNIA_CHECK_SHAPE(R_gt, ["B", "3", "3"])
    eq = _equivalents(R_est, symmetries, max_step_deg)
    B, S = eq.shape[:2]
    err = rotation_error_deg(eq.reshape(-1, 3, 3), R_gt[:, None].expand(B, S, 3, 3).reshape(-1, 3, 3))
    return err.view(B, S).amin(dim=1)


def within_one_bin(
    R_est: torch.Tensor,
    R_gt: torch.Tensor,
    bins: ViewpointBins,
    symmetries: Mapping[str, Any] | None,
    n_neighbours: int = 6,
    max_step_deg: float = 5.0,
) -> torch.Tensor:
    """Whether some symmetric equivalent of the estimate lies within one bin of the ground truth's bin.

    One bin: the viewpoint is the GT's or one of its ``n_neighbours`` nearest viewpoints, and the
    in-plane angle, measured in the GT viewpoint's frame so that neighbouring viewpoints compare,
    rounds to the GT's in-plane bin or one of the two next to it.

    Args:
        R_est, R_gt: (B, 3, 3); bins: the grid; symmetries: BOP entry or None.

    Returns:
        (B,) bool.

    Example:
        >>> bins = ViewpointBins(16, 12)
        >>> R = bins.decode(torch.tensor([3, 3]), torch.tensor([0, 5]))
        >>> within_one_bin(R, bins.decode(torch.tensor([3, 3]), torch.tensor([1, 1])), bins, None).tolist()
        [True, False]
    """
    KORNIA_CHECK_SHAPE(R_est, ["B", "3", "3"])
    KORNIA_CHECK_SHAPE(R_gt, ["B", "3", "3"])
    vp_g, ipr_g = bins.encode(R_gt)
    eq = _equivalents(R_est, symmetries, max_step_deg)
    B, S = eq.shape[:2]
    vp_e, _ = bins.encode(eq.reshape(-1, 3, 3))
    vp_e = vp_e.view(B, S)
    nb = bins.viewpoint_neighbours(n_neighbours).to(vp_g.device)[vp_g]  # (B, n)
    vp_ok = (vp_e == vp_g[:, None]) | (vp_e[..., None] == nb[:, None, :]).any(-1)
    R0 = bins.bin_rotations.to(eq)[vp_g]  # (B, 3, 3)
    Rz = eq @ R0[:, None].transpose(-1, -2)
    theta = torch.atan2(Rz[..., 1, 0] - Rz[..., 0, 1], Rz[..., 0, 0] + Rz[..., 1, 1])
    ipr_e = torch.round(theta / bins.inplane_step).long() % bins.num_inplane
    diff = (ipr_e - ipr_g[:, None]) % bins.num_inplane
    ipr_ok = torch.minimum(diff, bins.num_inplane - diff) <= 1
    return (vp_ok & ipr_ok).any(dim=1)


__all__ = ["symmetric_rotation_error_deg", "within_one_bin"]
