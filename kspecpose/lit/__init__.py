"""LightningModules and callbacks wrapping each stage; reusable in other projects."""

from __future__ import annotations

import importlib
from typing import Any

_LAZY = {
    "RoughPoseModule": "kspecpose.lit.rough_module",
    "RefinerModule": "kspecpose.lit.refine_module",
    "IoUGateCallback": "kspecpose.lit.iou_gate",
    "DetectorModule": "kspecpose.lit.detector_module",
    "IdentityModule": "kspecpose.lit.identity_module",
    "BoxRefinerModule": "kspecpose.lit.box_refiner_module",
    "CpuTimeCheckpoints": "kspecpose.lit.cpu_time_checkpoints",
    "BudgetLR": "kspecpose.lit.budget_lr",
    "budget_lr_factor": "kspecpose.lit.budget_lr",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'kspecpose.lit' has no attribute {name!r}")
