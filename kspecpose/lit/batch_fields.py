"""Field access that works for the batch dataclasses and for plain dicts (docstring examples, other projects)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch


def batch_field(batch: Any, name: str, owner: str, expected: str) -> torch.Tensor:
    """``batch.name`` or ``batch[name]``; a missing field raises ``KeyError`` naming ``owner`` and what it ``expected``."""
    value = batch.get(name) if isinstance(batch, Mapping) else getattr(batch, name, None)
    if value is None:
        raise KeyError(f"{owner}: the batch has no field {name!r} (expected {expected})")
    return value
