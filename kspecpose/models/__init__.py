"""Plain ``nn.Module`` networks of the cascade (no Lightning, no I/O)."""

from __future__ import annotations

import importlib
from typing import Any

_LAZY = {
    "RoughPoseNet": "kspecpose.models.rough_net",
    "RoughPoseOutput": "kspecpose.models.rough_net",
    "decode_rough_pose": "kspecpose.models.rough_decode",
    "RoughPoseLoss": "kspecpose.models.rough_loss",
    "RoughLossOutput": "kspecpose.models.rough_loss",
    "rough_pose_loss": "kspecpose.models.rough_loss",
    "Detections": "kspecpose.models.detector",
    "FlowNetSimple": "kspecpose.models.flownet",
    "RefineNet": "kspecpose.models.refine_net",
    "RefineOutput": "kspecpose.models.refine_net",
    "build_detector": "kspecpose.models.detector",
    "CenterNet": "kspecpose.models.centernet",
    "PartClassifier": "kspecpose.models.part_classifier",
    "IdentifiedDetector": "kspecpose.models.part_classifier",
    "BoxRefiner": "kspecpose.models.box_refiner",
    "RefinedBoxDetector": "kspecpose.models.box_refiner",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'kspecpose.models' has no attribute {name!r}")
