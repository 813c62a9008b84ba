"""The object set a stage checkpoint was trained on: written on save, checked on load, read without a module.

Every stage module stores :func:`~kspecpose.objects.object_set.object_set_entry` of its objects under
:data:`~kspecpose.objects.object_set.OBJECT_SET_KEY` in ``on_save_checkpoint`` and, in
``on_load_checkpoint``, refuses objects the checkpoint was not trained on. :func:`checkpoint_models`
does the same for a list of checkpoint files before any module is built (and rebuilds the trained
built-in parts when no objects are given).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from kspecpose.objects import ObjectModel
from kspecpose.objects.object_set import (
    OBJECT_SET_KEY,
    ObjectRecord,
    check_object_set,
    models_from_records,
    object_set_entry,
    records_from_entry,
)

log = logging.getLogger(__name__)


@dataclass
class CheckpointInfo:
    """What kspecpose keeps outside a checkpoint's state dict.

    Attributes:
        path: the file.
        objects: the objects it was trained on, or ``None`` for a checkpoint written before they were recorded.
        refine_phase: the refiner's training phase when it was saved (1: flow + mask only, pose head untrained;
            2: full), or ``None`` for other stages.
    """

    path: Path
    objects: list[ObjectRecord] | None
    refine_phase: int | None


def read_checkpoint_info(path: str | Path) -> CheckpointInfo:
    """Read a checkpoint's object set and refiner phase (tensors are memory-mapped, not read)."""
    p = Path(path)
    ckpt = torch.load(p, map_location="cpu", weights_only=True, mmap=True)
    entry = ckpt.get(OBJECT_SET_KEY)
    phase = ckpt.get("refine_phase")
    return CheckpointInfo(p, records_from_entry(entry, str(p)) if entry is not None else None, None if phase is None else int(phase))


def object_set_or_none(models: Mapping[int, ObjectModel] | None) -> dict[str, Any] | None:
    """The entry to save for a module's objects (``None`` without objects)."""
    if not models or not all(isinstance(m, ObjectModel) for m in models.values()):
        return None
    return object_set_entry(models)


def save_object_set(checkpoint: dict[str, Any], entry: dict[str, Any] | None) -> None:
    """``on_save_checkpoint`` part: store the entry (a module built without objects stores none)."""
    if entry is not None:
        checkpoint[OBJECT_SET_KEY] = entry


def verify_object_set(checkpoint: Mapping[str, Any], entry: dict[str, Any] | None, owner: str) -> None:
    """``on_load_checkpoint`` part: refuse a module's objects (its own entry) that the checkpoint was not trained on.

    Raises:
        ObjectSetMismatchError: naming the module and the differing objects.
    """
    saved = checkpoint.get(OBJECT_SET_KEY)
    if saved is None or entry is None:
        return
    where = f"{owner} checkpoint"
    check_object_set(records_from_entry(saved, where), records_from_entry(entry, owner), where)


def checkpoint_models(paths: Sequence[str | Path], objects: Mapping[int, ObjectModel] | None) -> dict[int, ObjectModel]:
    """The objects to build stages from ``paths`` with, checked against what each checkpoint was trained on.

    Args:
        paths: stage checkpoint files (missing ones are skipped; the loaders report them).
        objects: the objects asked for, or ``None``: the built-in parts the checkpoints name (all five built-ins
            for checkpoints that name none, as before they were recorded).

    Raises:
        ObjectSetMismatchError: naming the checkpoint and the differing ids, names and mesh hashes; or, with
            ``objects=None``, when a checkpoint was trained on parts that are not built-in.
    """
    infos = [read_checkpoint_info(p) for p in paths if Path(p).is_file()]
    recorded = [i for i in infos if i.objects is not None]
    for i in infos:
        if i.objects is None:
            log.warning("%s records no object set (written by an older kspecpose): cannot check which objects it was trained on", i.path)
    models = dict(objects) if objects is not None else None
    if models is None:
        if recorded:
            models = models_from_records(recorded[0].objects, str(recorded[0].path))  # type: ignore[arg-type]
        else:
            from kspecpose.objects import builtin_models

            if infos:
                log.warning("assuming the five built-in parts (pass objects= to choose)")
            models = dict(builtin_models(None))
    for i in recorded:
        check_object_set(i.objects, models, str(i.path))  # type: ignore[arg-type]
    return models


__all__ = ["CheckpointInfo", "checkpoint_models", "object_set_or_none", "read_checkpoint_info", "save_object_set", "verify_object_set"]
