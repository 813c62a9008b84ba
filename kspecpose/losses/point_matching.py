"""Point-matching pose losses of the refiner: the paper's L_3Dpm (L1) and L_cpm (cosine), optionally symmetric.

Convention:
    Poses are object-to-camera (BOP): ``x_cam = R x + t``, ``R: (B, 3, 3)``, ``t: (B, 3)`` mm.
    ``points`` are model points ``(N, 3)`` shared by the batch or ``(B, N, 3)`` per sample (same ``N``),
    cast to the poses' dtype and device. Symmetries are model-frame transforms ``x -> S_R x + S_t``
    (:func:`kspecpose.geometry.symmetry_transforms`); the GT pose composed with one is
    ``(R S_R, R S_t + t)``. The symmetric loss of a sample is the minimum over its symmetries of
    its loss against each equivalent GT pose; the batch loss is the mean over samples.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from kornia.core.check import KORNIA_CHECK
from torch import nn

from kspecpose.geometry.camera import transform_points
from kspecpose.metrics.input_checks import check_points, check_pose_pair
from kspecpose.metrics.symmetry_sets import batch_symmetries, symmetric_gt_pose_chunks, symmetric_gt_poses

PerSampleLoss = Callable[[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None], torch.Tensor]


def _l1_per_sample(R_p, t_p, R_g, t_g, points, center):  # noqa: ANN001, ARG001 (shared signature)
    # (R' x + t') - (R x + t) is linear in the pose difference.
    diff = transform_points(R_p - R_g, t_p - t_g, points)
    return diff.abs().sum(dim=-1).mean(dim=-1)


def _cosine_per_sample(R_p, t_p, R_g, t_g, points, center, eps: float = 1e-6):  # noqa: ANN001
    c_cam = t_g if center is None else transform_points(R_g, t_g, center[:, None, :])[:, 0]  # (B, 3): R c + t
    V = transform_points(R_g, t_g, points) - c_cam[:, None]
    V_p = transform_points(R_p, t_p, points) - c_cam[:, None]
    # sqrt(|v|^2 + eps^2) is smooth at v = 0: no NaN in the value or the gradient for points at the centre.
    norms = torch.sqrt(((V * V).sum(-1) + eps**2) * ((V_p * V_p).sum(-1) + eps**2))
    return (-(V * V_p).sum(-1) / norms).mean(dim=-1)


def _check_center(center: torch.Tensor | None, B: int, like: torch.Tensor) -> torch.Tensor | None:
    if center is None:
        return None
    center = torch.as_tensor(center).to(like)
    KORNIA_CHECK(center.shape in ((3,), (B, 3)), f"center: expected shape (3,) or ({B}, 3), got {tuple(center.shape)}")
    KORNIA_CHECK(bool(torch.isfinite(center).all()), "center: has non-finite values")
    return center.expand(B, 3)


def _repeat(x: torch.Tensor, s: int) -> torch.Tensor:
    return x.repeat_interleave(s, dim=0)


def _point_matching(
    per_sample: PerSampleLoss,
    R_pred: torch.Tensor,
    t_pred: torch.Tensor,
    R_gt: torch.Tensor,
    t_gt: torch.Tensor,
    points: torch.Tensor,
    center: torch.Tensor | None,
    sym_R: torch.Tensor | None,
    sym_t: torch.Tensor | None,
    sym_mask: torch.Tensor | None,
    chunk_elements: int,
) -> torch.Tensor:
    B = check_pose_pair(R_pred, t_pred, R_gt, t_gt, est="pred")
    points = check_points(points, B, R_pred)
    center = _check_center(center, B, R_pred)
    if sym_R is None and sym_t is None and sym_mask is None:
        return per_sample(R_pred, t_pred, R_gt, t_gt, points, center).mean()
    sR, st, mask = batch_symmetries(sym_R, sym_t, sym_mask, B, R_pred)
    # The minimum's gradient is the gradient of the winning branch, so pick the winner without autograd
    # (chunked over S) and differentiate only that one: memory O(B N) instead of O(B S N).
    with torch.no_grad():
        scores = []
        for R_s, t_s, s in symmetric_gt_pose_chunks(R_gt, t_gt, sR, st, points.shape[-2], chunk_elements):
            pts = points if points.dim() == 2 else _repeat(points, s)
            c = None if center is None else _repeat(center, s)
            scores.append(per_sample(_repeat(R_pred, s), _repeat(t_pred, s), R_s, t_s, pts, c).reshape(B, s))
        best = torch.cat(scores, dim=1).masked_fill(~mask, math.inf).argmin(dim=1)
    b = torch.arange(B, device=R_pred.device)
    R_best, t_best = symmetric_gt_poses(R_gt, t_gt, sR[b, best][:, None], st[b, best][:, None])
    return per_sample(R_pred, t_pred, R_best[:, 0], t_best[:, 0], points, center).mean()


def point_matching_l1_loss(
    R_pred: torch.Tensor,
    t_pred: torch.Tensor,
    R_gt: torch.Tensor,
    t_gt: torch.Tensor,
    points: torch.Tensor,
    *,
    sym_R: torch.Tensor | None = None,
    sym_t: torch.Tensor | None = None,
    sym_mask: torch.Tensor | None = None,
    chunk_elements: int = 2**24,
) -> torch.Tensor:
    """The paper's L_3Dpm: mean over batch and points of ``|(R x + t) - (R' x + t')|_1``.

    Args:
        R_pred: (B, 3, 3); t_pred: (B, 3) mm, the predicted pose ``P'``.
        R_gt: (B, 3, 3); t_gt: (B, 3) mm, the ground truth ``P``.
        points: (N, 3) or (B, N, 3) model points, mm.
        sym_R: None (not symmetric), (S, 3, 3) shared, or (B, S, 3, 3) per sample.
        sym_t: None (zeros), (S, 3) or (B, S, 3) mm.
        sym_mask: (B, S) bool, False on padding (see :func:`kspecpose.metrics.pad_symmetries`).
        chunk_elements: memory bound of the no-grad search over symmetries.

    Returns:
        () loss in mm (L1 norm per point: the sum of the absolute x, y, z differences).

    Example:
        >>> R = torch.eye(3)[None]; pts = torch.randn(10, 3)
        >>> round(float(point_matching_l1_loss(R, torch.tensor([[1., -2., 0.]]), R, torch.zeros(1, 3), pts)), 4)
        3.0
    """
    return _point_matching(
        _l1_per_sample, R_pred, t_pred, R_gt, t_gt, points, None, sym_R, sym_t, sym_mask, chunk_elements
    )


def cosine_point_matching_loss(
    R_pred: torch.Tensor,
    t_pred: torch.Tensor,
    R_gt: torch.Tensor,
    t_gt: torch.Tensor,
    points: torch.Tensor,
    center: torch.Tensor | None = None,
    *,
    sym_R: torch.Tensor | None = None,
    sym_t: torch.Tensor | None = None,
    sym_mask: torch.Tensor | None = None,
    eps: float = 1e-6,
    chunk_elements: int = 2**24,
) -> torch.Tensor:
    """The paper's L_cpm: mean over batch and points of ``-cos(V, V')``.

    ``V = (R x + t) - (R c + t)`` and ``V' = (R' x + t') - (R c + t)``: both vectors start at the
    GT position of the model centre ``c``, so a translation error only changes directions (the
    paper's point: translation weighs less than in L_3Dpm). ``-1`` at the true pose, ``>= -1`` always.
    Norms are ``sqrt(|v|^2 + eps^2)``, so a point at the centre (or predicted onto it) contributes
    ~0 instead of NaN, with finite gradients.

    Args:
        R_pred, t_pred, R_gt, t_gt, points: as :func:`point_matching_l1_loss`.
        center: None (the model origin), (3,) or (B, 3) model centre ``c``, mm (e.g. ``ObjectModel.center``).
        sym_R, sym_t, sym_mask, chunk_elements: as :func:`point_matching_l1_loss`.
        eps: mm, guards zero-length vectors.

    Returns:
        () loss in [-1, 1].

    Example:
        >>> R = torch.eye(3)[None]; t = torch.tensor([[0., 0., 500.]])
        >>> pts = torch.tensor([[10., 0., 0.], [0., 10., 0.]])
        >>> round(float(cosine_point_matching_loss(R, t, R, t, pts)), 4)
        -1.0
    """
    def per_sample(R_p, t_p, R_g, t_g, pts, c):  # noqa: ANN001, ANN202
        return _cosine_per_sample(R_p, t_p, R_g, t_g, pts, c, eps)

    KORNIA_CHECK(eps > 0, f"eps must be > 0, got {eps}")
    return _point_matching(per_sample, R_pred, t_pred, R_gt, t_gt, points, center, sym_R, sym_t, sym_mask, chunk_elements)


class _PointMatchingLoss(nn.Module):
    def __init__(self, symmetric: bool = False) -> None:
        super().__init__()
        self.symmetric = bool(symmetric)

    def _symmetries(self, sym_R, sym_t, sym_mask):  # noqa: ANN001, ANN202
        if not self.symmetric:
            return None, None, None
        KORNIA_CHECK(sym_R is not None, f"{type(self).__name__}(symmetric=True) needs sym_R (and sym_t) in forward")
        return sym_R, sym_t, sym_mask

    def extra_repr(self) -> str:
        return f"symmetric={self.symmetric}"


class PointMatchingL1Loss(_PointMatchingLoss):
    """:func:`point_matching_l1_loss` as a module.

    Args:
        symmetric: if True, ``forward`` needs ``sym_R`` (and ``sym_t``) and takes the minimum over them;
            if False, symmetry arguments are ignored (so one call site serves both settings).

    Example:
        >>> loss = PointMatchingL1Loss()
        >>> R = torch.eye(3)[None]
        >>> round(float(loss(R, torch.tensor([[1., 0., 0.]]), R, torch.zeros(1, 3), torch.randn(5, 3))), 4)
        1.0
    """

    def forward(
        self,
        R_pred: torch.Tensor,
        t_pred: torch.Tensor,
        R_gt: torch.Tensor,
        t_gt: torch.Tensor,
        points: torch.Tensor,
        sym_R: torch.Tensor | None = None,
        sym_t: torch.Tensor | None = None,
        sym_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        sR, st, sm = self._symmetries(sym_R, sym_t, sym_mask)
        return point_matching_l1_loss(R_pred, t_pred, R_gt, t_gt, points, sym_R=sR, sym_t=st, sym_mask=sm)


class CosinePointMatchingLoss(_PointMatchingLoss):
    """:func:`cosine_point_matching_loss` as a module.

    Args:
        symmetric: as :class:`PointMatchingL1Loss`.
        eps: mm, guards zero-length vectors.

    Example:
        >>> loss = CosinePointMatchingLoss(symmetric=True)
        >>> R = torch.eye(3)[None]; pts = torch.tensor([[1., 0., 0.], [-1., 0., 0.]])
        >>> flip = torch.diag(torch.tensor([-1., -1., 1.]))
        >>> syms = torch.stack([torch.eye(3), flip])
        >>> out = loss(flip[None], torch.zeros(1, 3), R, torch.zeros(1, 3), pts, sym_R=syms, sym_t=torch.zeros(2, 3))
        >>> round(float(out), 4)
        -1.0
    """

    def __init__(self, symmetric: bool = False, eps: float = 1e-6) -> None:
        super().__init__(symmetric)
        self.eps = float(eps)

    def forward(
        self,
        R_pred: torch.Tensor,
        t_pred: torch.Tensor,
        R_gt: torch.Tensor,
        t_gt: torch.Tensor,
        points: torch.Tensor,
        center: torch.Tensor | None = None,
        sym_R: torch.Tensor | None = None,
        sym_t: torch.Tensor | None = None,
        sym_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        sR, st, sm = self._symmetries(sym_R, sym_t, sym_mask)
        return cosine_point_matching_loss(
            R_pred, t_pred, R_gt, t_gt, points, center, sym_R=sR, sym_t=st, sym_mask=sm, eps=self.eps
        )

    def extra_repr(self) -> str:
        return f"symmetric={self.symmetric}, eps={self.eps}"
