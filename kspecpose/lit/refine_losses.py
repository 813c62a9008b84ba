"""The refinement stage's loss settings (``conf/loss/*.yaml``) and one iteration's losses.

Kept apart from :class:`~kspecpose.lit.RefinerModule` so that the loss group's defaults and their validation have
one home that a config check, a notebook or another project's module can read without building the stage.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from kornia.core.check import KORNIA_CHECK
from omegaconf import DictConfig, OmegaConf

POSE_LOSSES = ("cosine", "l1")
# Multi-scale flow weights, finest (1/4) first: FlowNetS's weights in reverse. FlowNetS scores each level at
# its own resolution and weighs the coarsest most; here every level is upsampled to the crop and scored
# against the full-resolution target, and the finest flow is the one used, so it weighs most (it also
# learns markedly faster that way in short CPU runs).
FLOW_SCALE_WEIGHTS = (0.32, 0.08, 0.02, 0.01, 0.005)
_DEFAULT_LOSS: dict[str, Any] = {
    "name": "cosine",
    "symmetric": False,
    "n_points": 1000,
    "weights": {"pose": 1.0, "flow": 0.1, "mask": 1.0},
    "mask_kind": "bce",
    "flow_scale_weights": list(FLOW_SCALE_WEIGHTS),
    "normalize_by_diameter": True,
    "sym_step_deg": 5.0,
    "center": "origin",
}


def loss_settings(loss: Mapping[str, Any] | str | None) -> dict[str, Any]:
    """The loss group's settings merged over the defaults, validated.

    Args:
        loss: the ``loss`` config (``conf/loss/*.yaml``), a name (``'cosine'`` / ``'l1'``) or None.

    Example:
        >>> s = loss_settings({"name": "l1", "weights": {"flow": 0.5}})
        >>> s["name"], s["weights"]
        ('l1', {'pose': 1.0, 'flow': 0.5, 'mask': 1.0})
    """
    if isinstance(loss, DictConfig):
        loss = OmegaConf.to_container(loss, resolve=True)
    if isinstance(loss, str):
        loss = {"name": loss}
    given = dict(loss or {})
    unknown = sorted(set(given) - set(_DEFAULT_LOSS))
    KORNIA_CHECK(not unknown, f"loss config: unknown keys {unknown}; expected some of {sorted(_DEFAULT_LOSS)}")
    out = {**_DEFAULT_LOSS, **given}
    out["weights"] = {**_DEFAULT_LOSS["weights"], **dict(given.get("weights") or {})}
    bad_w = sorted(set(out["weights"]) - {"pose", "flow", "mask"})
    KORNIA_CHECK(not bad_w, f"loss.weights: unknown keys {bad_w}; expected pose, flow, mask")
    KORNIA_CHECK(out["name"] in POSE_LOSSES, f"loss.name must be one of {POSE_LOSSES}, got {out['name']!r}")
    KORNIA_CHECK(out["center"] in ("origin", "bbox"), f"loss.center must be 'origin' or 'bbox', got {out['center']!r}")
    KORNIA_CHECK(int(out["n_points"]) >= 1, f"loss.n_points must be >= 1, got {out['n_points']}")
    KORNIA_CHECK(
        len(out["flow_scale_weights"]) >= 1 and min(out["flow_scale_weights"]) >= 0 and sum(out["flow_scale_weights"]) > 0,
        "loss.flow_scale_weights: expected non-negative weights, finest scale first, with a positive sum",
    )
    return out


def pose_matching_loss(
    cfg: Mapping[str, Any],
    R: torch.Tensor,
    t: torch.Tensor,
    R_gt: torch.Tensor,
    t_gt: torch.Tensor,
    points: torch.Tensor,
    diameter: torch.Tensor,
    center: torch.Tensor | None = None,
    sym: Mapping[str, torch.Tensor] | None = None,
) -> torch.Tensor:
    """The pose term of :func:`loss_settings` ``cfg``: cosine or L1 point matching, optionally over symmetries.

    Args:
        R, R_gt: (B, 3, 3); t, t_gt: (B, 3) mm; points: (B, N, 3) model points, mm; diameter: (B,) mm;
        center: (B, 3) the cosine loss's centre where ``cfg['center']`` is ``'bbox'``;
        sym: ``sym_R`` (B, S, 3, 3), ``sym_t`` (B, S, 3), ``sym_mask`` (B, S) where ``cfg['symmetric']``.
    """
    from kspecpose.losses import cosine_point_matching_loss, point_matching_l1_loss

    sym = dict(sym or {})
    if cfg["name"] == "cosine":
        return cosine_point_matching_loss(R, t, R_gt, t_gt, points, center if cfg["center"] == "bbox" else None, **sym)
    if cfg["normalize_by_diameter"]:
        # L1 in diameters: the same pose error weighs alike for a nut and a housing.
        s = 1.0 / diameter.to(R)
        points, t, t_gt = points * s[:, None, None], t * s[:, None], t_gt * s[:, None]
        if sym:
            sym["sym_t"] = sym["sym_t"] * s[:, None, None]
    return point_matching_l1_loss(R, t, R_gt, t_gt, points, **sym)


def multiscale_flow_loss(
    flows: Sequence[torch.Tensor], flow_gt: torch.Tensor, valid: torch.Tensor, weights: Sequence[float]
) -> torch.Tensor:
    """EPE of each flow level (finest first) against the full-resolution target, weighted by ``weights`` (normalised)."""
    from kspecpose.losses import flow_epe_loss

    w = [float(x) for x in weights][: len(flows)]
    total = sum(w)
    return sum(wi / total * flow_epe_loss(f, flow_gt, valid) for wi, f in zip(w, flows) if wi > 0)


@dataclass
class RefineLossOutput:
    """One iteration's losses (``None`` for a term that is off in this phase or ablation).

    Attributes:
        total: () weighted sum that is optimised.
        pose: () point-matching loss; flow: () multi-scale EPE, px; mask: () segmentation loss.
    """

    total: torch.Tensor
    pose: torch.Tensor | None = None
    flow: torch.Tensor | None = None
    mask: torch.Tensor | None = None


__all__ = ["FLOW_SCALE_WEIGHTS", "POSE_LOSSES", "RefineLossOutput", "loss_settings", "multiscale_flow_loss", "pose_matching_loss"]
