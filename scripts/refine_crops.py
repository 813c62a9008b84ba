"""The refiner's evaluation crops, cut as a refiner checkpoint was trained.

One home for the crops that ``mask_iou_report.py``, ``refine_convergence.py``, ``refine_error_breakdown.py`` and
``refine_overfit.py`` score: the checkpoint's crop size, pad and crop box (``model.crop_size``, ``crop_pad``,
``crop_box``), the split's visible masks, and the paper's noise unless told otherwise. Imported by those scripts
(``scripts/`` is on the path when one of them runs).
"""

from __future__ import annotations

from typing import Any


def checkpoint_crops(hparams: Any, source: Any, *, seed: int, render_backend: str, crop_box: str | None = None,
                     **noise: float) -> Any:
    """A ``RefinePoseDataset`` of a split's instances, cut as the checkpoint with ``hparams`` was trained.

    Args:
        hparams: a ``RefinerModule``'s hparams (``crop_size``, ``crop_pad``, ``crop_box``).
        source: the split, ``BopDataset(data_root, split, load_masks=True)`` (read once by the caller, however many
            checkpoints it scores); its ``models`` are the crops' models.
        seed: the seed of the starts (the same seed gives the same starts for every checkpoint).
        render_backend: ``"gl"`` or ``"torch"``, as the training data were rendered.
        crop_box: overrides the checkpoint's crop box (``"pose"`` or ``"observed"``).
        noise: ``rot_sigma``, ``xy_sigma``, ``z_sigma`` (default: the paper's 0.3 rad, 10 mm, 80 mm).
    """
    from kspecpose.data import RefinePoseDataset

    return RefinePoseDataset(
        source, source.models, crop_size=int(hparams.crop_size),
        crop_pad=float(hparams.crop_pad), seed=seed, render_backend=render_backend,
        crop_box=crop_box or hparams.crop_box, **noise,
    )
