"""``PrecomputedSamples``: every sample of a stage dataset computed once and held in memory.

A refiner sample (read the scene image, crop, render the start, compute the flow) costs about 30 ms of CPU,
and the network step on a batch of 16 at ``cpu_quick`` sizes about 200 ms; so on a 2-core machine the loader
took most of the CPU, and the number of training steps, which is what decides the mask IoU there
(docs/accuracy.md), was set by the loader. The stage datasets are pure functions of ``(seed, index)``: every
epoch draws the same start for the same index. Computing each sample once and keeping it is therefore exact,
and ``variants`` adds further starts per instance (the base dataset reseeded), so the network sees
``variants`` different starts of every instance. Photometric augmentation stays per batch
(``PoseDataModule.on_after_batch_transfer``), so it still differs every epoch.

Memory: float crops are held as float16 and masks as bool, about 140 kB per refiner sample at 96 px
(760 MB for 4 starts of 1 360 instances) and 0.9 MB at 240 px.
"""

from __future__ import annotations

import copy
import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import fields
from typing import Any

import torch
from kornia.core.check import KORNIA_CHECK
from torch.utils.data import ConcatDataset, DataLoader, Dataset, Subset

log = logging.getLogger(__name__)

# Seed offset between variants: far from the train/val/test offsets of PoseDataModule.
_VARIANT_SEED_STEP = 7919


def reseeded(dataset: Dataset, offset: int) -> Dataset:
    """A shallow copy of a stage dataset (through any ``Subset`` wrappers) whose ``seed`` is ``seed + offset``."""
    if isinstance(dataset, Subset):
        return Subset(reseeded(dataset.dataset, offset), dataset.indices)
    KORNIA_CHECK(hasattr(dataset, "seed"), f"reseeded: {type(dataset).__name__} has no seed to change")
    out = copy.copy(dataset)
    out.seed = int(dataset.seed) + int(offset)  # type: ignore[attr-defined]
    if hasattr(out, "_renderer"):
        out._renderer = None  # type: ignore[attr-defined]  # a GL context is not shared between copies
    return out


def _compact(batch: Any) -> Any:
    """A copy of a batch with its float32 images and maps (4-D fields) as float16, to hold many crops."""
    out = copy.copy(batch)
    for f in fields(batch):
        v = getattr(batch, f.name)
        if torch.is_tensor(v) and v.dtype == torch.float32 and v.dim() == 4:
            setattr(out, f.name, v.to(torch.float16))
    return out


class PrecomputedSamples(Dataset):
    """Samples of ``dataset`` (and of ``variants - 1`` reseeded copies) computed once, held compactly.

    Args:
        dataset: a stage dataset whose items are batches of one (e.g. ``RefinePoseDataset``), or a ``Subset``.
        collate: the batch type's ``collate`` (e.g. ``RefineBatch.collate``).
        variants: how many differently seeded copies of each sample to hold (>= 1).
        num_workers: loader processes for the one-off computation.
        batch_size: samples per loader batch during the computation.
        progress: log progress every few seconds.

    ``len`` is ``variants * len(dataset)``; item ``i`` is variant ``i // len(dataset)`` of sample
    ``i % len(dataset)``, as a batch of one with the original dtypes.

    Example:
        >>> from dataclasses import dataclass
        >>> @dataclass
        ... class One:
        ...     x: torch.Tensor
        ...     @staticmethod
        ...     def collate(items): return One(torch.cat([b.x for b in items]))
        >>> class Few(Dataset):
        ...     seed = 0
        ...     def __len__(self): return 3
        ...     def __getitem__(self, i): return One(torch.full((1, 2), float(self.seed + i)))
        >>> cached = PrecomputedSamples(Few(), One.collate, variants=2, progress=False)
        >>> len(cached), cached[4].x.tolist()
        (6, [[7920.0, 7920.0]])
    """

    def __init__(
        self,
        dataset: Dataset,
        collate: Callable[[Sequence[Any]], Any],
        variants: int = 1,
        num_workers: int = 0,
        batch_size: int = 32,
        progress: bool = True,
    ) -> None:
        KORNIA_CHECK(int(variants) >= 1, f"PrecomputedSamples: variants must be >= 1, got {variants}")
        n = len(dataset)  # type: ignore[arg-type]
        KORNIA_CHECK(n > 0, "PrecomputedSamples: the dataset is empty")
        self.variants = int(variants)
        self.base_len = n
        parts = [dataset] + [reseeded(dataset, _VARIANT_SEED_STEP * r) for r in range(1, self.variants)]
        loader = DataLoader(ConcatDataset(parts), batch_size=int(batch_size), num_workers=int(num_workers), collate_fn=collate)
        chunks: list[Any] = []
        t0 = last = time.monotonic()
        done, total = 0, n * self.variants
        self._dtypes: dict[str, torch.dtype] = {}
        for batch in loader:
            if not self._dtypes:
                self._dtypes = {f.name: v.dtype for f in fields(batch) if torch.is_tensor(v := getattr(batch, f.name))}
            chunks.append(_compact(batch))
            done += next(v.shape[0] for v in vars(batch).values() if torch.is_tensor(v))
            if progress and time.monotonic() - last > 10:
                last = time.monotonic()
                log.info("precomputing samples: %d / %d (%.0f s)", done, total, last - t0)
        self._store = chunks[0] if len(chunks) == 1 else collate(chunks)
        if progress:
            log.info("precomputed %d samples (%d variants) in %.0f s", total, self.variants, time.monotonic() - t0)

    def __len__(self) -> int:
        return self.base_len * self.variants

    def __getitem__(self, index: int) -> Any:
        if not 0 <= index < len(self):
            raise IndexError(f"PrecomputedSamples index {index} out of range [0, {len(self)})")
        out = copy.copy(self._store)
        for f in fields(self._store):
            v = getattr(self._store, f.name)
            if torch.is_tensor(v):
                setattr(out, f.name, v[index : index + 1].to(self._dtypes[f.name]))
            elif isinstance(v, list):
                setattr(out, f.name, v[index : index + 1])
        return out


__all__ = ["PrecomputedSamples", "reseeded"]
