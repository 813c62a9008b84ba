"""Score a BOP19 results file (this library's, or any other method's) with the same tables as a live run.

``kspecpose evaluate mode=results results=FILE`` replays each image's estimates from the file instead of running
a cascade, and :func:`~kspecpose.evaluation.runner.evaluate_cascade` matches and scores them as it does the
detector's (:func:`~kspecpose.evaluation.runner.match_estimates`, bop_toolkit's rule), so CosyPose, MegaPose or
GDRNPP results on a kspecpose split get the same ADD / ADD-S / MSSD / by-size tables.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import torch

from kspecpose.estimates import PoseEstimate
from kspecpose.evaluation.starts import read_bop19_csv

log = logging.getLogger(__name__)


class ResultsReplay:
    """An estimator that returns a results file's estimates for each scene image.

    Args:
        path: a BOP19 results CSV (``scene_id,im_id,obj_id,score,R,t,time``; R row-major, t mm).
        obj_ids: the dataset's objects, or None: a row of another object is refused, naming the file.

    Raises:
        FileNotFoundError / ValueError: no such file, or a malformed row (the message names the file and line).

    Convention:
        Poses are read as BOP ``cam_R_m2c`` / ``cam_t_m2c`` (object-to-camera, mm). An image the file has no row
        for gets no estimate (its instances are missed), as in bop_toolkit. Each estimate's ``time_s`` is the
        row's image time divided among the image's estimates, so the image's total is the file's time.

    Example:
        >>> import tempfile, os
        >>> row = "0,3,1,0.9,1 0 0 0 1 0 0 0 1,0 0 500,0.25"
        >>> with tempfile.TemporaryDirectory() as d:
        ...     p = os.path.join(d, "r.csv")
        ...     _ = open(p, "w").write("scene_id,im_id,obj_id,score,R,t,time\\n" + row + "\\n")
        ...     replay = ResultsReplay(p)
        >>> from types import SimpleNamespace
        >>> [(e.obj_id, float(e.t[2]), e.time_s) for e in replay.estimate_scene(SimpleNamespace(scene_id=0, im_id=3))]
        [(1, 500.0, 0.25)]
    """

    def __init__(self, path: str | Path, obj_ids: Any = None) -> None:
        self.path = Path(path)
        self.results = read_bop19_csv(self.path)
        self._seen: set[tuple[int, int]] = set()
        if obj_ids is not None:
            known = {int(i) for i in obj_ids}
            unknown = sorted({r.obj_id for rows in self.results.values() for r in rows} - known)
            if unknown:
                raise ValueError(f"{self.path}: rows for obj_id {unknown}, which the dataset's models do not hold "
                                 f"(obj_ids {sorted(known)}): a results file of another dataset, or other ids")

    def estimate_scene(self, scene: Any) -> list[PoseEstimate]:
        """The file's estimates for ``scene`` (anything with ``scene_id`` and ``im_id``)."""
        key = (int(scene.scene_id), int(scene.im_id))
        self._seen.add(key)
        rows = self.results.get(key, [])
        out = []
        for r in rows:
            share = r.time_s / len(rows) if r.time_s >= 0 else -1.0
            out.append(PoseEstimate(r.obj_id, r.R, r.t, float(r.score), torch.zeros(4), r.R[None], r.t[None], time_s=share))
        return out

    def unused_images(self) -> list[tuple[int, int]]:
        """``(scene_id, im_id)`` of the file's images that no :meth:`estimate_scene` call asked for."""
        return sorted(set(self.results) - self._seen)

    def estimate(self, image: Any, K: Any, **kwargs: Any) -> list[PoseEstimate]:
        raise TypeError(f"ResultsReplay({self.path}) replays estimates per scene image: call estimate_scene(scene)")


__all__ = ["ResultsReplay"]
