"""What the results-file scripts share: a split with its models' points, the files' estimates, and the matching.

``pose_under_any_id.py``, ``score_reliability.py`` and ``unmatched_instances.py`` read a BOP19 results file
against a split; they match its estimates exactly as ``kspecpose evaluate`` does (:func:`match_scene`), so their
counts agree with the evaluation's tables. Imported by those scripts (``scripts/`` is on the path when one runs).
"""

from __future__ import annotations

from typing import Any

from kspecpose.data.bop import BopDataset
from kspecpose.evaluation import ResultsReplay, match_estimates
from kspecpose.evaluation.runner import TARGET_VISIB_FRACT
from kspecpose.metrics import add_s


def open_split(data_root: str, split: str, results: list[str], n_points: int) -> tuple[BopDataset, list[ResultsReplay], dict, dict]:
    """The split, one :class:`ResultsReplay` per results file, and ``obj_id -> points`` / ``obj_id -> diameter``."""
    ds = BopDataset(data_root, split)
    points = {i: m.sample_points(n_points, seed=0) for i, m in ds.models.items()}
    diameters = {i: float(m.diameter) for i, m in ds.models.items()}
    return ds, [ResultsReplay(r) for r in results], points, diameters


def count_visib_fract(min_visib: float) -> float:
    """Instances at least this visible set an image's number of counted estimates, as ``kspecpose evaluate`` sets it."""
    return min(min_visib, TARGET_VISIB_FRACT)


def match_scene(ests: list[Any], scene: Any, points: dict, diameters: dict, min_visib: float) -> dict[int, Any]:
    """``{instance: estimate}`` as :func:`~kspecpose.evaluation.runner.evaluate_cascade` matches one image."""
    return match_estimates(
        ests, scene.obj_ids, scene.R, scene.t, points, diameters, visib_fract=scene.visib_fract, count_visib_fract=count_visib_fract(min_visib)
    )


def adds_in_diameters(e: Any, scene: Any, g: int, points: dict, diameters: dict) -> float:
    """ADD-S of estimate ``e`` against instance ``g`` of ``scene``, scored with that instance's part, in diameters."""
    o = int(scene.obj_ids[g])
    R, t = e.R.reshape(1, 3, 3).float(), e.t.reshape(1, 3).float()
    return float(add_s(R, t, scene.R[g : g + 1].float(), scene.t[g : g + 1].float(), points[o])) / diameters[o]


__all__ = ["adds_in_diameters", "count_visib_fract", "match_scene", "open_split"]
