"""An image whose contents are known: how many instances of each part it holds, and the boxes named to fit them.

BOP19's task gives a method each test image's targets, the number of instances of each object in it
(``test_targets_bop19.json``: ``inst_count``), and a kitting cell or a sorted bin knows its contents the same way.
Such counts settle what verification alone cannot: where the pulley and the pulley_with_screw look alike (the screw
hidden), an image that holds only pulleys names every box a pulley, and an image that holds one of each gives each name
to one box. :meth:`~kspecpose.pipeline.PoseEstimator.estimate` takes them as ``counts=``; the boxes are then named
jointly (:func:`assign_counted`: the largest sum of verification scores with at most ``n`` boxes per object), and a box
left without a slot (a duplicate, a piece of a part, a false detection) returns no pose.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import torch
from kornia.core.check import KORNIA_CHECK, KORNIA_CHECK_SHAPE


def check_counts(counts: Any, known: Iterable[int], what: str = "counts") -> dict[int, int]:
    """``counts`` as ``{obj_id: n}`` with n >= 1, checked against the known objects.

    Args:
        counts: a mapping obj_id -> number of instances (0 entries are dropped).
        known: the estimator's obj_ids.
        what: the name the errors give the argument.

    Raises:
        ValueError: not a mapping, a negative or non-integer count, an unknown obj_id, or no instance at all.

    Example:
        >>> check_counts({1: 2, 5: 0, 3: 1}, [1, 3, 5])
        {1: 2, 3: 1}
    """
    if not isinstance(counts, Mapping):
        raise ValueError(f"{what}: expected a mapping obj_id -> number of instances, got {type(counts).__name__}")
    out: dict[int, int] = {}
    for k, v in counts.items():
        try:
            obj, n = int(k), int(v)
        except (TypeError, ValueError):
            raise ValueError(f"{what}: expected integer obj_id -> integer count, got {k!r}: {v!r}") from None
        if n != v or n < 0:
            raise ValueError(f"{what}[{obj}]: expected a count >= 0, got {v!r}")
        if n > 0:
            out[obj] = n
    unknown = sorted(set(out) - {int(i) for i in known})
    if unknown:
        raise ValueError(f"{what}: unknown obj_ids {unknown}; known: {sorted(int(i) for i in known)}")
    if not out:
        raise ValueError(f"{what}: no instance of any object (every count is 0); an image known to be empty needs no estimate")
    return dict(sorted(out.items()))


def assign_counted(scores: torch.Tensor, cand_ids: torch.Tensor, counts: Mapping[int, int]) -> torch.Tensor:
    """Names N boxes jointly: the largest sum of scores with at most ``counts[o]`` boxes named ``o``.

    Args:
        scores: (N, C) each box's verification score as each of its candidates (``-inf``: not verified).
        cand_ids: (N, C) long obj_ids of the candidates (-1: none).
        counts: ``{obj_id: n}`` (:func:`check_counts`).

    Returns:
        (N,) long: per box the column of ``cand_ids`` it is named by, -1 for a box left without a slot (more boxes
        than instances, or no candidate with a free slot). Ties go to the lower column, as the unconstrained choice.

    Example:
        >>> s = torch.tensor([[0.80, 0.70], [0.85, 0.84]])       # both boxes verify better as object 1
        >>> ids = torch.tensor([[1, 5], [1, 5]])
        >>> assign_counted(s, ids, {1: 1, 5: 1}).tolist()         # one of each: the second box loses least as object 5
        [0, 1]
        >>> assign_counted(s, ids, {1: 2}).tolist()
        [0, 0]
        >>> assign_counted(s, ids, {5: 1}).tolist()               # one instance for two boxes: the better one keeps it
        [-1, 1]
    """
    from scipy.optimize import linear_sum_assignment

    KORNIA_CHECK_SHAPE(scores, ["N", "C"])
    KORNIA_CHECK(tuple(cand_ids.shape) == tuple(scores.shape), f"assign_counted: cand_ids {tuple(cand_ids.shape)} != scores {tuple(scores.shape)}")
    N, C = scores.shape
    out = torch.full((N,), -1, dtype=torch.long)
    slots = [(obj, k) for obj, n in sorted(counts.items()) for k in range(int(n))]
    if N == 0 or not slots:
        return out
    s = scores.detach().cpu().double()
    ids = cand_ids.detach().cpu().long()
    forbidden = -1e9
    gain = torch.full((N, len(slots)), forbidden, dtype=torch.float64)
    col = torch.full((N, len(slots)), -1, dtype=torch.long)
    for j, (obj, k) in enumerate(slots):
        hit = (ids == obj) & torch.isfinite(s)
        has = hit.any(1)
        # The first column naming obj (a box lists an object once); a later slot of the same object is worth a hair
        # less, so that equal boxes fill an object's slots in order and the solution does not depend on the solver.
        first = torch.where(hit, torch.arange(C)[None].expand(N, C), C).amin(1)
        g = s.gather(1, first.clamp(max=C - 1)[:, None])[:, 0] - 1e-9 * k - 1e-12 * first.double()
        gain[:, j] = torch.where(has, g, torch.full_like(g, forbidden))
        col[:, j] = torch.where(has, first, torch.full_like(first, -1))
    rows, cols = linear_sum_assignment(gain.numpy(), maximize=True)
    for r, c in zip(rows.tolist(), cols.tolist()):
        if float(gain[r, c]) > forbidden / 2:
            out[r] = col[r, c]
    return out


def scene_counts(obj_ids: torch.Tensor, visib_fract: torch.Tensor | None, known: Iterable[int], min_visib_fract: float = 0.1) -> dict[int, int]:
    """An annotated image's targets as BOP19 counts them: its instances of the known objects at least ``min_visib_fract``
    visible (every instance without visible fractions).

    Example:
        >>> scene_counts(torch.tensor([1, 1, 5, 9]), torch.tensor([0.9, 0.05, 0.4, 1.0]), [1, 5])
        {1: 1, 5: 1}
    """
    known = {int(i) for i in known}
    out: dict[int, int] = {}
    for g, obj in enumerate(int(i) for i in obj_ids.tolist()):
        if obj in known and (visib_fract is None or float(visib_fract[g]) >= min_visib_fract):
            out[obj] = out.get(obj, 0) + 1
    return dict(sorted(out.items()))


def read_targets(path: str | Path) -> dict[tuple[int, int], dict[int, int]]:
    """A BOP ``test_targets_bop19.json``: ``{(scene_id, im_id): {obj_id: inst_count}}``.

    Raises:
        FileNotFoundError: no such file; ValueError: not a list of ``{scene_id, im_id, obj_id, inst_count}`` records.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no BOP targets file (test_targets_bop19.json) to read the image's counts from")
    try:
        rows = json.loads(p.read_text())
        out: dict[tuple[int, int], dict[int, int]] = {}
        for r in rows:
            key = (int(r["scene_id"]), int(r["im_id"]))
            n = int(r["inst_count"])
            if n < 0:
                raise ValueError(f"inst_count {n}")
            out.setdefault(key, {})
            out[key][int(r["obj_id"])] = out[key].get(int(r["obj_id"]), 0) + n
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{p}: expected a list of {{scene_id, im_id, obj_id, inst_count}} records ({e})") from None
    return out


__all__ = ["assign_counted", "check_counts", "read_targets", "scene_counts"]
