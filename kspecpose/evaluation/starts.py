"""Poses from an earlier run as starts: read a ``results_bop19.csv`` and match its estimates to GT instances.

The refiner's convergence study starts it from the training-free path's poses, and
``scripts/measure_init_errors.py`` measures a stage's errors, both from the BOP19 results file a
``kspecpose evaluate`` run writes; this module is their one reader and matcher.
"""

from __future__ import annotations

import csv
import math
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from kornia.core.check import KORNIA_CHECK


@dataclass
class ResultPose:
    """One row of a BOP19 results file.

    Attributes:
        obj_id: object id; score: the estimate's score; R: (3, 3); t: (3,) mm (object-to-camera).
        time_s: the row's ``time`` (BOP19: the method's time for the whole image, s; -1 where unknown or absent).
    """

    obj_id: int
    score: float
    R: torch.Tensor
    t: torch.Tensor
    time_s: float = -1.0


def read_bop19_csv(path: str | Path) -> dict[tuple[int, int], list[ResultPose]]:
    """``{(scene_id, im_id): [ResultPose, ...]}`` from a BOP19 results CSV (``scene_id,im_id,obj_id,score,R,t,time``).

    Raises:
        FileNotFoundError: no such file. ValueError: a malformed row (the message names the file and line).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"results file {path} not found (kspecpose evaluate writes results_bop19.csv)")
    out: dict[tuple[int, int], list[ResultPose]] = defaultdict(list)
    with path.open() as f:
        reader = csv.DictReader(f)
        missing = [c for c in ("scene_id", "im_id", "obj_id", "score", "R", "t") if c not in (reader.fieldnames or [])]
        if missing:
            raise ValueError(f"{path}: missing column(s) {', '.join(missing)}; the header reads {reader.fieldnames} (a BOP19 "
                             "results CSV is comma-separated: scene_id,im_id,obj_id,score,R,t,time)")
        for line, row in enumerate(reader, start=2):
            try:
                R = torch.tensor([float(v) for v in row["R"].split()]).reshape(3, 3)
                t = torch.tensor([float(v) for v in row["t"].split()]).reshape(3)
                time_s = float(row["time"]) if row.get("time") not in (None, "") else -1.0
                score = float(row["score"])
                pose = ResultPose(int(row["obj_id"]), score, R, t, time_s)
            except (KeyError, ValueError, RuntimeError, AttributeError) as e:
                raise ValueError(f"{path}:{line}: expected scene_id, im_id, obj_id, score, 9 numbers of R and 3 of t ({e})") from e
            _check_result_row(path, line, score, R, t)
            out[(int(row["scene_id"]), int(row["im_id"]))].append(pose)
    return dict(out)


def _check_result_row(path: Path, line: int, score: float, R: torch.Tensor, t: torch.Tensor, tol: float = 1e-3) -> None:
    """A row's pose must be a pose: a finite score and translation, and a rotation (R R^T = I, det R = +1)."""
    if not math.isfinite(score) or not bool(torch.isfinite(R).all()) or not bool(torch.isfinite(t).all()):
        raise ValueError(f"{path}:{line}: the score, R and t must be finite numbers (a NaN score would rank the row anywhere)")
    Rd = R.double()
    off = float((Rd @ Rd.T - torch.eye(3, dtype=torch.float64)).abs().max())
    det = float(torch.linalg.det(Rd))
    if off > tol or abs(det - 1.0) > tol:
        raise ValueError(f"{path}:{line}: R is not a rotation (R R^T = I and det R = +1 to {tol:g}; off by {off:.3g}, det {det:.4g})")


def match_to_instances(
    estimates: list[ResultPose], obj_ids: torch.Tensor, t_gt: torch.Tensor, max_te_rel: float = 0.5
) -> dict[int, ResultPose]:
    """Assign estimates to GT instances: in score order, each to the unmatched instance of its object nearest in
    translation, if nearer than ``max_te_rel`` times that instance's depth.

    This is the starts' rule, not the evaluation's (:func:`~kspecpose.evaluation.runner.match_estimates`, bop_toolkit's):
    a start far off in rotation is still a start for the refiner to be measured from, so only the translation gates.

    Args:
        estimates: one image's rows. obj_ids: (G,) the image's GT ids; t_gt: (G, 3) mm.

    Returns:
        ``{instance index: ResultPose}``.

    Example:
        >>> e = [ResultPose(1, 0.9, torch.eye(3), torch.tensor([0., 0., 300.]))]
        >>> sorted(match_to_instances(e, torch.tensor([2, 1]), torch.tensor([[0., 0., 300.], [1., 0., 301.]])))
        [1]
    """
    KORNIA_CHECK(obj_ids.shape[0] == t_gt.shape[0], "match_to_instances: obj_ids and t_gt must have one row per instance")
    out: dict[int, ResultPose] = {}
    for est in sorted(estimates, key=lambda e: -e.score):
        cands = [g for g in range(len(obj_ids)) if int(obj_ids[g]) == est.obj_id and g not in out]
        if not cands:
            continue
        d = torch.stack([(t_gt[g].float() - est.t).norm() for g in cands])
        g = cands[int(d.argmin())]
        if float(d.min()) <= max_te_rel * float(t_gt[g, 2]):
            out[g] = est
    return out


def starts_from_results(path: str | Path, max_te_rel: float = 0.5) -> Callable[[Any, list[int]], tuple[torch.Tensor, torch.Tensor, list[int]]]:
    """Starts for :func:`~kspecpose.evaluation.runner.evaluate_noisy_init` from an earlier run's BOP19 results.

    The returned ``starts(scene, keep)`` gives, for the instances of ``keep`` that an estimate matches
    (:func:`match_to_instances`), the estimate's pose; unmatched instances are dropped.
    """
    results = read_bop19_csv(path)

    def starts(scene: Any, keep: list[int]) -> tuple[torch.Tensor, torch.Tensor, list[int]]:
        matched = match_to_instances(results.get((int(scene.scene_id), int(scene.im_id)), []), scene.obj_ids, scene.t, max_te_rel)
        kept = [g for g in keep if g in matched]
        if not kept:
            return torch.zeros(0, 3, 3), torch.zeros(0, 3), []
        return torch.stack([matched[g].R for g in kept]), torch.stack([matched[g].t for g in kept]), kept

    return starts


__all__ = ["ResultPose", "match_to_instances", "read_bop19_csv", "starts_from_results"]
