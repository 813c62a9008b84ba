"""Iterative refinement: the learned ``Refiner`` loop and the training-free ``EdgeAlignRefiner``."""

from __future__ import annotations

import importlib
from typing import Any

_LAZY = {
    "Refiner": "kspecpose.refine.refiner",
    "RefinerResult": "kspecpose.refine.refiner",
    "EdgeAlignRefiner": "kspecpose.refine.edge_align",
    "refine_in_boxes": "kspecpose.refine.refiner",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'kspecpose.refine' has no attribute {name!r}")
