"""kspecpose: 6D pose of specular, textureless, symmetric parts from one RGB image.

Submodules are imported lazily so that ``import kspecpose`` has no side effects
(no GL context, no torch thread settings, no file access).
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

_LAZY = {
    "PoseEstimator": "kspecpose.pipeline",
    "PoseEstimate": "kspecpose.estimates",
    "ObjectModel": "kspecpose.objects",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'kspecpose' has no attribute {name!r}")
