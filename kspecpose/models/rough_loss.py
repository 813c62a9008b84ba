"""The rough stage's loss: ``L = L_vp + L_ipr + L_2Doff`` (cross-entropy, cross-entropy, MSE), paper §III-C.

Optional class weights, and label smoothing toward *neighbouring* bins only (the Fibonacci adjacency for
viewpoints, the circular order for in-plane angles): a near miss is a better answer than a far one, so the
smoothed mass goes where the neighbours are instead of being spread uniformly over all classes.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from kornia.core.check import KORNIA_CHECK, KORNIA_CHECK_SHAPE
from torch import nn

from kspecpose.geometry import ViewpointBins
from kspecpose.models.rough_net import RoughPoseOutput


@dataclass
class RoughLossOutput:
    """Total rough loss and its parts (all scalar tensors; ``loss`` is the weighted sum)."""

    loss: torch.Tensor
    vp: torch.Tensor
    ipr: torch.Tensor
    offset: torch.Tensor


def neighbour_soft_targets(
    target: torch.Tensor, num_classes: int, neighbours: torch.Tensor | None, smoothing: float
) -> torch.Tensor:
    """One-hot targets with ``smoothing`` of the mass moved evenly onto each class's neighbours.

    Args:
        target: (B,) long class indices.
        num_classes: ``C``.
        neighbours: (C, k) long neighbour indices per class, or ``None`` for plain one-hot.
        smoothing: fraction in ``[0, 1)`` given to the neighbours.

    Returns:
        (B, C) rows summing to 1.

    Example:
        >>> ring = torch.tensor([[1, 3], [2, 0], [3, 1], [0, 2]])
        >>> soft = neighbour_soft_targets(torch.tensor([0]), 4, ring, 0.2)
        >>> torch.allclose(soft, torch.tensor([[0.8, 0.1, 0., 0.1]]), atol=1e-4)
        True
    """
    KORNIA_CHECK_SHAPE(target, ["B"])
    KORNIA_CHECK(0.0 <= smoothing < 1.0, f"smoothing must be in [0, 1), got {smoothing}")
    KORNIA_CHECK(bool(((target >= 0) & (target < num_classes)).all()), f"target out of range [0, {num_classes})")
    q = F.one_hot(target.long(), num_classes).float()
    if neighbours is None or smoothing == 0.0 or neighbours.shape[1] == 0:
        return q
    KORNIA_CHECK_SHAPE(neighbours, [str(num_classes), "k"])
    nb = neighbours.to(target.device)[target.long()]  # (B, k)
    q = q * (1.0 - smoothing)
    return q.scatter_add(1, nb, torch.full(nb.shape, smoothing / nb.shape[1], device=q.device))


def circular_neighbours(n: int, radius: int = 1) -> torch.Tensor:
    """(n, 2 radius) indices of the ``radius`` bins on each side of every bin of a circular order.

    Example:
        >>> circular_neighbours(5, 1)
        tensor([[4, 1],
                [0, 2],
                [1, 3],
                [2, 4],
                [3, 0]])
    """
    KORNIA_CHECK(n >= 1 and radius >= 0, "circular_neighbours: n >= 1 and radius >= 0")
    radius = min(radius, (n - 1) // 2)
    steps = [s for r in range(1, radius + 1) for s in (-r, r)]
    if not steps:
        return torch.zeros(n, 0, dtype=torch.long)
    i = torch.arange(n)[:, None]
    steps_t = torch.tensor(sorted(steps))
    return (i + steps_t[None]) % n


def _full_precision(x: torch.Tensor) -> torch.Tensor:
    # Half-precision logits (mixed precision) are scored in float32; float64 stays float64 (gradcheck).
    return x if x.dtype in (torch.float32, torch.float64) else x.float()


def _weighted_soft_ce(logits: torch.Tensor, q: torch.Tensor, weight: torch.Tensor | None) -> torch.Tensor:
    # Mean normalised by the targets' total weight, so that hard targets give exactly F.cross_entropy(weight=...).
    logp = _full_precision(logits).log_softmax(dim=1)
    q = q.to(logp.dtype)
    wq = q if weight is None else q * weight.to(q)[None]
    return -(wq * logp).sum() / wq.sum().clamp(min=1e-12)


def rough_pose_loss(
    out: RoughPoseOutput,
    vp: torch.Tensor,
    ipr: torch.Tensor,
    offset: torch.Tensor,
    *,
    vp_weights: torch.Tensor | None = None,
    ipr_weights: torch.Tensor | None = None,
    vp_neighbours: torch.Tensor | None = None,
    ipr_neighbours: torch.Tensor | None = None,
    smoothing: float = 0.0,
    weights: Sequence[float] = (1.0, 1.0, 1.0),
) -> RoughLossOutput:
    """``L = w_vp CE(vp) + w_ipr CE(ipr) + w_off MSE(offset)`` with optional neighbour smoothing.

    Args:
        out: the net's prediction (``vp_logits (B, V)``, ``ipr_logits (B, I)``, ``offset (B, 2)``).
        vp: (B,) long viewpoint targets; ipr: (B,) long in-plane targets (from ``ViewpointBins.encode``
            of the *canonical* GT rotation).
        offset: (B, 2) target offset / box side.
        vp_weights: (V,) optional class weights; ipr_weights: (I,) likewise.
        vp_neighbours: (V, k) neighbour table (``ViewpointBins.viewpoint_neighbours(k)``);
            ipr_neighbours: (I, k') (:func:`circular_neighbours`). Used only when ``smoothing > 0``.
        smoothing: probability mass moved from the target onto its neighbours.
        weights: ``(w_vp, w_ipr, w_off)``; the paper uses ``(1, 1, 1)``.

    Returns:
        :class:`RoughLossOutput`.

    Example:
        >>> out = RoughPoseOutput(torch.zeros(2, 4), torch.zeros(2, 3), torch.zeros(2, 2))
        >>> r = rough_pose_loss(out, torch.tensor([0, 1]), torch.tensor([2, 0]), torch.zeros(2, 2))
        >>> round(float(r.loss), 4) == round(float(torch.log(torch.tensor(4.0)) + torch.log(torch.tensor(3.0))), 4)
        True
    """
    B, V = out.vp_logits.shape
    KORNIA_CHECK_SHAPE(out.ipr_logits, [str(B), "I"])
    KORNIA_CHECK_SHAPE(out.offset, [str(B), "2"])
    KORNIA_CHECK_SHAPE(vp, [str(B)])
    KORNIA_CHECK_SHAPE(ipr, [str(B)])
    KORNIA_CHECK_SHAPE(offset, [str(B), "2"])
    KORNIA_CHECK(len(weights) == 3, f"weights must be (w_vp, w_ipr, w_off), got {weights}")
    n_ipr = out.ipr_logits.shape[1]
    for name, w, n in (("vp_weights", vp_weights, V), ("ipr_weights", ipr_weights, n_ipr)):
        if w is not None:
            KORNIA_CHECK_SHAPE(w, [str(n)])
            KORNIA_CHECK(bool((w >= 0).all()) and float(w.sum()) > 0, f"{name} must be non-negative, not all zero")
    q_vp = neighbour_soft_targets(vp, V, vp_neighbours, smoothing)
    q_ipr = neighbour_soft_targets(ipr, n_ipr, ipr_neighbours, smoothing)
    l_vp = _weighted_soft_ce(out.vp_logits, q_vp, vp_weights)
    l_ipr = _weighted_soft_ce(out.ipr_logits, q_ipr, ipr_weights)
    pred_off = _full_precision(out.offset)
    l_off = F.mse_loss(pred_off, offset.to(pred_off))
    w_vp, w_ipr, w_off = (float(w) for w in weights)
    return RoughLossOutput(loss=w_vp * l_vp + w_ipr * l_ipr + w_off * l_off, vp=l_vp, ipr=l_ipr, offset=l_off)


class RoughPoseLoss(nn.Module):
    """Thin module around :func:`rough_pose_loss` that stores the settings and the neighbour tables.

    Args:
        n_viewpoints: number of viewpoint bins; n_inplane: number of in-plane bins.
        smoothing: mass moved onto neighbouring bins (0 = plain cross-entropy, the paper's).
        n_vp_neighbours: how many nearest Fibonacci viewpoints share the smoothed mass.
        ipr_radius: in-plane bins on each side that share it.
        vp_weights, ipr_weights: optional class weights (sequences of length V / I).
        weights: ``(w_vp, w_ipr, w_off)``.

    Example:
        >>> crit = RoughPoseLoss(64, 60, smoothing=0.1)
        >>> out = RoughPoseOutput(torch.randn(3, 64), torch.randn(3, 60), torch.zeros(3, 2))
        >>> crit(out, torch.tensor([0, 5, 63]), torch.tensor([0, 30, 59]), torch.zeros(3, 2)).loss.shape
        torch.Size([])
    """

    vp_neighbours: torch.Tensor
    ipr_neighbours: torch.Tensor

    def __init__(
        self,
        n_viewpoints: int = 64,
        n_inplane: int = 60,
        smoothing: float = 0.0,
        n_vp_neighbours: int = 6,
        ipr_radius: int = 1,
        vp_weights: Sequence[float] | torch.Tensor | None = None,
        ipr_weights: Sequence[float] | torch.Tensor | None = None,
        weights: Sequence[float] = (1.0, 1.0, 1.0),
    ) -> None:
        super().__init__()
        KORNIA_CHECK(0.0 <= smoothing < 1.0, f"RoughPoseLoss: smoothing must be in [0, 1), got {smoothing}")
        self.smoothing = float(smoothing)
        self.weights = tuple(float(w) for w in weights)
        bins = ViewpointBins(n_viewpoints, n_inplane)
        self.register_buffer("vp_neighbours", bins.viewpoint_neighbours(n_vp_neighbours), persistent=False)
        self.register_buffer("ipr_neighbours", circular_neighbours(n_inplane, ipr_radius), persistent=False)
        self.vp_weights: torch.Tensor | None
        self.ipr_weights: torch.Tensor | None
        self.register_buffer("vp_weights", None if vp_weights is None else torch.as_tensor(vp_weights, dtype=torch.float32))
        self.register_buffer("ipr_weights", None if ipr_weights is None else torch.as_tensor(ipr_weights, dtype=torch.float32))

    def forward(self, out: RoughPoseOutput, vp: torch.Tensor, ipr: torch.Tensor, offset: torch.Tensor) -> RoughLossOutput:
        return rough_pose_loss(
            out,
            vp,
            ipr,
            offset,
            vp_weights=self.vp_weights,
            ipr_weights=self.ipr_weights,
            vp_neighbours=self.vp_neighbours,
            ipr_neighbours=self.ipr_neighbours,
            smoothing=self.smoothing,
            weights=self.weights,
        )
