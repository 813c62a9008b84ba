"""Symmetry transforms as batched, padded sets, for metrics and losses that take a minimum over them."""

from __future__ import annotations

from collections.abc import Iterator, Sequence

import torch
from kornia.core.check import KORNIA_CHECK


def pad_symmetries(
    transforms: Sequence[tuple[torch.Tensor, torch.Tensor]],
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Stack per-sample symmetry sets of different sizes into padded tensors.

    Args:
        transforms: ``B`` pairs ``(R (S_b, 3, 3), t (S_b, 3))``, e.g. from
            :func:`kspecpose.geometry.symmetry_transforms` of each sample's object.

    Returns:
        sym_R: (B, S, 3, 3), sym_t: (B, S, 3) with ``S = max S_b`` (padding is the identity),
        sym_mask: (B, S) bool, True on real transforms.

    Example:
        >>> I = torch.eye(3)[None]
        >>> R, t, m = pad_symmetries([(I, torch.zeros(1, 3)), (I.repeat(2, 1, 1), torch.zeros(2, 3))])
        >>> R.shape, m.tolist()
        (torch.Size([2, 2, 3, 3]), [[True, False], [True, True]])
    """
    KORNIA_CHECK(len(transforms) > 0, "pad_symmetries: needs at least one (R, t) pair")
    for i, (R, t) in enumerate(transforms):
        KORNIA_CHECK(
            R.dim() == 3 and R.shape[1:] == (3, 3) and R.shape[0] >= 1,
            f"pad_symmetries: transforms[{i}] R must be (S, 3, 3) with S >= 1, got {tuple(R.shape)}",
        )
        KORNIA_CHECK(
            t.shape == (R.shape[0], 3), f"pad_symmetries: transforms[{i}] t must be ({R.shape[0]}, 3), got {tuple(t.shape)}"
        )
    R0 = transforms[0][0]
    B, S = len(transforms), max(R.shape[0] for R, _ in transforms)
    sym_R = torch.eye(3, dtype=R0.dtype, device=R0.device).repeat(B, S, 1, 1)
    sym_t = torch.zeros(B, S, 3, dtype=R0.dtype, device=R0.device)
    sym_mask = torch.zeros(B, S, dtype=torch.bool, device=R0.device)
    for b, (R, t) in enumerate(transforms):
        sym_R[b, : R.shape[0]] = R.to(sym_R)
        sym_t[b, : R.shape[0]] = t.to(sym_t)
        sym_mask[b, : R.shape[0]] = True
    return sym_R, sym_t, sym_mask


def batch_symmetries(
    sym_R: torch.Tensor | None,
    sym_t: torch.Tensor | None,
    sym_mask: torch.Tensor | None,
    batch: int,
    like: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Normalise the symmetry arguments of a metric or loss to padded per-sample sets.

    Args:
        sym_R: None (no symmetry: the identity only), (S, 3, 3) shared by the batch, or (B, S, 3, 3).
        sym_t: None (zero translations), (S, 3) or (B, S, 3) mm, matching ``sym_R``.
        sym_mask: None (all valid) or (B, S) bool; only with per-sample ``sym_R``.
        batch: the batch size ``B``.
        like: a tensor whose dtype and device the outputs take.

    Returns:
        R: (B, S, 3, 3), t: (B, S, 3), mask: (B, S) bool; every sample has at least one valid transform.
    """
    if sym_R is None:
        KORNIA_CHECK(sym_t is None and sym_mask is None, "sym_t / sym_mask given without sym_R")
        R = torch.eye(3, dtype=like.dtype, device=like.device).expand(batch, 1, 3, 3)
        return R, like.new_zeros(batch, 1, 3), torch.ones(batch, 1, dtype=torch.bool, device=like.device)
    KORNIA_CHECK(isinstance(sym_R, torch.Tensor), f"sym_R: expected a torch.Tensor, got {type(sym_R).__name__}")
    KORNIA_CHECK(
        sym_R.dim() in (3, 4) and sym_R.shape[-2:] == (3, 3) and sym_R.shape[-3] >= 1,
        f"sym_R: expected shape (S, 3, 3) or (B, S, 3, 3) with S >= 1, got {tuple(sym_R.shape)}",
    )
    S = sym_R.shape[-3]
    if sym_R.dim() == 3:
        KORNIA_CHECK(sym_mask is None, "sym_mask: only meaningful with per-sample sym_R (B, S, 3, 3)")
        sym_R = sym_R.expand(batch, S, 3, 3)
    KORNIA_CHECK(sym_R.shape[0] == batch, f"sym_R: batch size {sym_R.shape[0]} does not match the poses' {batch}")
    if sym_t is None:
        sym_t = sym_R.new_zeros(batch, S, 3)
    KORNIA_CHECK(isinstance(sym_t, torch.Tensor), f"sym_t: expected a torch.Tensor, got {type(sym_t).__name__}")
    if sym_t.dim() == 2:
        KORNIA_CHECK(sym_t.shape == (S, 3), f"sym_t: expected shape ({S}, 3) to match sym_R, got {tuple(sym_t.shape)}")
        sym_t = sym_t.expand(batch, S, 3)
    KORNIA_CHECK(sym_t.shape == (batch, S, 3), f"sym_t: expected shape ({batch}, {S}, 3), got {tuple(sym_t.shape)}")
    if sym_mask is None:
        mask = torch.ones(batch, S, dtype=torch.bool, device=like.device)
    else:
        KORNIA_CHECK(
            isinstance(sym_mask, torch.Tensor) and sym_mask.shape == (batch, S),
            f"sym_mask: expected a ({batch}, {S}) bool tensor, got {getattr(sym_mask, 'shape', type(sym_mask))}",
        )
        mask = sym_mask.to(device=like.device, dtype=torch.bool)
        KORNIA_CHECK(bool(mask.any(dim=1).all()), "sym_mask: every sample needs at least one valid transform")
    R, t = sym_R.to(like), sym_t.to(like)
    KORNIA_CHECK(bool(torch.isfinite(R).all() and torch.isfinite(t).all()), "sym_R / sym_t: non-finite values")
    return R, t, mask


def symmetric_gt_poses(
    R_gt: torch.Tensor, t_gt: torch.Tensor, sym_R: torch.Tensor, sym_t: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """All symmetric equivalents ``(R S_R, R S_t + t)`` of the GT poses.

    Args:
        R_gt: (B, 3, 3); t_gt: (B, 3); sym_R: (B, S, 3, 3); sym_t: (B, S, 3) model-frame transforms.

    Returns:
        R: (B, S, 3, 3), t: (B, S, 3).
    """
    R = R_gt[:, None] @ sym_R
    t = torch.einsum("bij,bsj->bsi", R_gt, sym_t) + t_gt[:, None]
    return R, t


def symmetric_gt_pose_chunks(
    R_gt: torch.Tensor,
    t_gt: torch.Tensor,
    sym_R: torch.Tensor,
    sym_t: torch.Tensor,
    num_points: int,
    chunk_elements: int,
) -> Iterator[tuple[torch.Tensor, torch.Tensor, int]]:
    """:func:`symmetric_gt_poses` in chunks over ``S``, sized so ``B * s * num_points * 3 <= chunk_elements``.

    Yields:
        R: (B * s, 3, 3), t: (B * s, 3) sample-major (sample ``b``'s ``s`` poses are contiguous, as
        ``repeat_interleave(s, dim=0)`` of a per-sample tensor), and ``s``.
    """
    B, S = sym_R.shape[:2]
    step = max(1, int(chunk_elements) // max(1, B * num_points * 3))
    for s0 in range(0, S, step):
        R, t = symmetric_gt_poses(R_gt, t_gt, sym_R[:, s0 : s0 + step], sym_t[:, s0 : s0 + step])
        s = R.shape[1]
        yield R.reshape(B * s, 3, 3), t.reshape(B * s, 3), s
