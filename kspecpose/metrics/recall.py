"""Success rates and accuracy-threshold curves of pose errors, thresholds as fractions of the object diameter."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from kornia.core.check import KORNIA_CHECK

from kspecpose.metrics.input_checks import check_per_sample


def _check_errors(errors: torch.Tensor, diameters: torch.Tensor | float) -> tuple[torch.Tensor, torch.Tensor]:
    KORNIA_CHECK(isinstance(errors, torch.Tensor), f"errors: expected a torch.Tensor, got {type(errors).__name__}")
    KORNIA_CHECK(errors.dim() == 1 and errors.numel() > 0, f"errors: expected a non-empty (B,) tensor, got {tuple(errors.shape)}")
    errors = errors.detach()
    if not errors.is_floating_point():
        errors = errors.double()
    KORNIA_CHECK(not bool(torch.isnan(errors).any()), "errors: has NaN values")
    d = check_per_sample(diameters, errors.shape[0], errors, "diameters")
    KORNIA_CHECK(bool((d > 0).all() and torch.isfinite(d).all()), "diameters: must be finite and > 0")
    return errors, d


def success_rate(errors: torch.Tensor, diameters: torch.Tensor | float, threshold_frac: float) -> torch.Tensor:
    """Fraction of poses whose error is below ``threshold_frac`` times the object diameter.

    The PoseCNN / BOP rule: a pose is correct if ``error < threshold_frac * diameter`` (strict).
    The paper uses ADD with 0.1 and ADD-S with 0.01.

    Args:
        errors: (B,) pose errors, e.g. from :func:`add` (mm).
        diameters: (B,) or a scalar, object diameters in the errors' unit.
        threshold_frac: threshold as a fraction of the diameter, > 0.

    Returns:
        () fraction in [0, 1].

    Example:
        >>> round(float(success_rate(torch.tensor([1., 5., 20.]), 100.0, 0.1)), 4)
        0.6667
    """
    KORNIA_CHECK(threshold_frac > 0, f"threshold_frac must be > 0, got {threshold_frac}")
    errors, d = _check_errors(errors, diameters)
    return (errors < threshold_frac * d).to(errors.dtype).mean()


@dataclass
class AUCCurve:
    """Accuracy-vs-threshold curve of pose errors and the area under it.

    Attributes:
        auc: () area under the curve over ``[0, max_frac]``, normalised to [0, 1] (1 = all errors 0).
        thresholds: (T,) thresholds as fractions of the diameter, ``linspace(0, max_frac, T)``.
        accuracy: (T,) success rate at each threshold (strict ``<``, as :func:`success_rate`).
    """

    auc: torch.Tensor
    thresholds: torch.Tensor
    accuracy: torch.Tensor


def auc_curve(
    errors: torch.Tensor, diameters: torch.Tensor | float, max_frac: float = 0.1, steps: int = 101
) -> AUCCurve:
    """Area under the accuracy-threshold curve (PoseCNN's ADD / ADD-S AUC), thresholds relative to the diameter.

    PoseCNN varies an absolute threshold from 0 to 10 cm; here the threshold is ``f * diameter``
    with ``f`` from 0 to ``max_frac`` so objects of different sizes weigh alike. The area is exact
    (not a sampled sum): ``mean_i max(0, 1 - (e_i / d_i) / max_frac)``, the integral of the step
    curve divided by ``max_frac``; ``steps`` only sets how densely the returned curve is sampled.

    Args:
        errors: (B,) pose errors; diameters: (B,) or a scalar, same unit.
        max_frac: the largest threshold, as a fraction of the diameter.
        steps: number of sampled thresholds in the returned curve, >= 2.

    Returns:
        :class:`AUCCurve`.

    Example:
        >>> round(float(auc_curve(torch.tensor([0., 5., 20.]), 100.0, max_frac=0.1).auc), 4)
        0.5
    """
    KORNIA_CHECK(max_frac > 0, f"max_frac must be > 0, got {max_frac}")
    KORNIA_CHECK(int(steps) >= 2, f"steps must be >= 2, got {steps}")
    errors, d = _check_errors(errors, diameters)
    rel = errors / d
    auc = (1.0 - rel / max_frac).clamp(min=0.0).mean()
    thresholds = torch.linspace(0.0, max_frac, int(steps), dtype=errors.dtype, device=errors.device)
    accuracy = (rel[None, :] < thresholds[:, None]).to(errors.dtype).mean(dim=1)
    return AUCCurve(auc=auc, thresholds=thresholds, accuracy=accuracy)
