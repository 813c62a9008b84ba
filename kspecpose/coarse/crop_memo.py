"""``CropMemo``: the image side of a crop, computed once per cascade call.

One call of the training-free cascade crops each box at a few sizes and computes each crop's edges and distance
maps. The look-alike turns and a rod's tilts align at the coarse crop again, and the wider look (a second search in
the same box) crops every size again: about a third of those crops are ones the call has already seen
(``benchmarks/template_cascade.py``, BENCHMARKS.md). A memo keyed by the crop's own pixels reads them back; a
different image, box, size or device misses it and is computed afresh, so nothing a caller changes between two
crops can be served stale. Its callers put the settings the computation reads into the tag (the settings dataclass,
or the refiner's edge settings), so a changed setting misses too. It holds nothing between calls.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Hashable, Iterator, Sequence
from contextlib import contextmanager

import torch
from kornia.core.check import KORNIA_CHECK


def crop_digest(crop: torch.Tensor) -> str:
    """A digest of one crop's values, dtype and shape (equal crops, equal digests).

    Args:
        crop: (C, S, S) or any tensor.

    Example:
        >>> a = torch.zeros(3, 4, 4)
        >>> crop_digest(a) == crop_digest(a.clone()), crop_digest(a) == crop_digest(a + 1e-7)
        (True, False)
    """
    x = crop.detach().to("cpu").contiguous()
    h = hashlib.blake2b(digest_size=16)
    h.update(f"{x.dtype}{tuple(x.shape)}".encode())
    h.update((x.float() if x.dtype == torch.bfloat16 else x).numpy().tobytes())  # numpy has no bfloat16
    return h.hexdigest()


def crop_keys(image: torch.Tensor, crop_box: torch.Tensor) -> list[tuple[float, ...]]:
    """Per crop, where it was cut (the image's height and width, the crop's box): with the crop's pixels, what its
    valid mask and blur scale follow from, the ``keys`` of :meth:`CropMemo.rows`.

    Args:
        image: (B, C, H, W) the images cut; crop_box: (B, 4) the crops' boxes in them.

    Example:
        >>> crop_keys(torch.zeros(1, 3, 4, 6), torch.tensor([[0., 1., 2., 3.]]))
        [(4, 6, 0.0, 1.0, 2.0, 3.0)]
    """
    return [(*image.shape[-2:], *b) for b in crop_box.tolist()]


class CropMemo:
    """Per-row results of a function of a batch of crops, kept while :meth:`active`.

    Outside :meth:`active` it computes every row (no memory is kept). Rows are computed in one batch of the rows it
    has not seen, so a row's result is what a batch without the others gives: the image-side functions work per row
    (convolutions of a smaller batch may round differently in the last bits), except the opt-in deconvolution
    (``deblur_nsr > 0``), which pads a batch by its widest blur. While active it holds every row's results until the
    outermost ``with`` ends: a few MB per box at the cascade's default sizes.

    Example:
        >>> memo, calls = CropMemo(), []
        >>> def double(rows):
        ...     calls.append(rows.tolist())
        ...     return (crops[rows] * 2,)
        >>> crops = torch.arange(3.0).reshape(3, 1, 1, 1).expand(3, 1, 2, 2)
        >>> with memo.active():
        ...     _ = memo.rows("x2", crops, double)
        ...     out = memo.rows("x2", crops[[2, 0]], lambda r: double(torch.tensor([2, 0])[r]))
        >>> calls, out[0][:, 0, 0, 0].tolist()
        ([[0, 1, 2]], [4.0, 0.0])
    """

    def __init__(self) -> None:
        self._store: dict[tuple, tuple[torch.Tensor, ...]] | None = None

    @property
    def is_active(self) -> bool:
        return self._store is not None

    @contextmanager
    def active(self) -> Iterator["CropMemo"]:
        """Keep results until the outermost ``with`` ends (nested calls share the outer memo)."""
        outer = self._store is None
        if outer:
            self._store = {}
        try:
            yield self
        finally:
            if outer:
                self._store = None

    def rows(
        self,
        tag: Hashable,
        crops: torch.Tensor,
        compute: Callable[[torch.Tensor], Sequence[torch.Tensor]],
        keys: Sequence[Sequence[Hashable]] | None = None,
    ) -> tuple[torch.Tensor, ...]:
        """``compute``'s outputs for every row of ``crops``, the rows already seen read back.

        Args:
            tag: what is computed, with every setting it depends on (e.g. the crop size and the settings object).
            crops: (B, ...) the crops the results are a function of.
            compute: ``compute(rows)`` with rows a (R,) long tensor of row indices of ``crops`` -> a sequence of
                (R, ...) tensors.
            keys: per row, more values the result depends on beyond the crop's pixels (e.g. where the crop lies in
                its image), or ``None``.

        Returns:
            The outputs for all B rows, in row order.
        """
        KORNIA_CHECK(crops.dim() >= 1 and crops.shape[0] >= 1, f"CropMemo.rows: expected a batch of crops, got shape {tuple(crops.shape)}")
        B = crops.shape[0]
        if keys is not None:
            KORNIA_CHECK(len(keys) == B, f"CropMemo.rows: {len(keys)} keys for {B} crops")
        store = self._store
        if store is None:
            return tuple(compute(torch.arange(B)))
        host = crops.detach().to("cpu")  # one copy for the batch, not one per row
        device = str(crops.device)
        row_keys = [(tag, device, crop_digest(host[b]), *(tuple(keys[b]) if keys is not None else ())) for b in range(B)]
        missing = [b for b in range(B) if row_keys[b] not in store]
        # A batch that holds the same crop twice computes it once.
        first = list(dict.fromkeys(row_keys[b] for b in missing))
        if first:
            rows = torch.tensor([row_keys.index(k) for k in first], dtype=torch.long)
            out = tuple(compute(rows))
            KORNIA_CHECK(all(o.shape[0] == len(rows) for o in out),
                         f"CropMemo.rows: compute gave {[tuple(o.shape) for o in out]} for {len(rows)} rows")
            for j, k in enumerate(first):
                store[k] = tuple(o[j : j + 1] for o in out)
        parts = [store[k] for k in row_keys]
        return tuple(torch.cat([p[i] for p in parts]) for i in range(len(parts[0])))


__all__ = ["CropMemo", "crop_digest", "crop_keys"]
