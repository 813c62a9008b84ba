"""An image whose contents are known: how many instances of each part it holds, and the boxes named to fit them.

BOP19's task gives a method each test image's targets, the number of instances of each object in it
(``test_targets_bop19.json``: ``inst_count``), and a kitting cell or a sorted bin knows its contents the same way.
Such counts settle what verification alone cannot: where the pulley and the pulley_with_screw look alike (the screw
hidden), an image that holds only pulleys names every box a pulley, and an image that holds one of each gives each name
to one box. :meth:`~kspecpose.pipeline.PoseEstimator.estimate` takes them as ``counts=``: each box is verified as the
counted objects only and posed as the best of them; once the image's poses are known (and those hidden behind others
dropped), :func:`fit_counts` keeps at most ``n`` per object, the surest first, gives a box one past its object's count
its runner-up object's pose where that object has an instance left, and drops the rest (a duplicate, a piece of a
part, a false detection).

Naming the boxes jointly before posing them (the largest sum of scores within the counts) was measured and lost:
a sum trades a sure box's name for a filled slot (docs/accuracy.md, session 37).
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from kornia.core.check import KORNIA_CHECK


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
            raise ValueError(f"{what}[{obj}]: expected a whole number >= 0, got {v!r}")
        if n > 0:
            out[obj] = n
    unknown = sorted(set(out) - {int(i) for i in known})
    if unknown:
        raise ValueError(f"{what}: unknown obj_ids {unknown}; known: {sorted(int(i) for i in known)}")
    if not out:
        raise ValueError(f"{what}: no instance of any object (every count is 0); an image known to be empty needs no estimate")
    return dict(sorted(out.items()))


def fit_counts(estimates: Sequence[Any], counts: Mapping[int, int], alternates: Sequence[Any | None] | None = None) -> list[Any]:
    """At most ``counts[o]`` estimates of each object ``o``, the surest first.

    In score order each estimate keeps its object while that object has an instance left. One past its object's
    count is replaced by its box's alternate (the same box posed as its runner-up object) where that object still has
    an instance left once every estimate has been placed, the surer alternates first; otherwise it is dropped, as is
    an estimate of an uncounted object.

    Args:
        estimates: objects with ``obj_id`` and ``score`` (e.g. ``PoseEstimate``).
        counts: ``{obj_id: n}`` (:func:`check_counts`).
        alternates: per estimate the alternate (same fields) or ``None``; ``None``: no alternates.

    Returns:
        the estimates and alternates kept, in the order of the boxes they came from.

    Example:
        >>> from types import SimpleNamespace as E
        >>> a, b = E(obj_id=5, score=0.85), E(obj_id=5, score=0.80)    # two boxes both surest as object 5 ...
        >>> b_as_1 = E(obj_id=1, score=0.79)                            # ... the second nearly as sure as object 1
        >>> [e.obj_id for e in fit_counts([a, b], {1: 1, 5: 1}, [None, b_as_1])]
        [5, 1]
        >>> [e.score for e in fit_counts([a, b], {5: 1})]              # one instance: the surer box keeps it
        [0.85]
    """
    alternates = list(alternates) if alternates is not None else [None] * len(estimates)
    KORNIA_CHECK(len(alternates) == len(estimates), f"fit_counts: {len(alternates)} alternates for {len(estimates)} estimates")
    left = {int(o): int(n) for o, n in counts.items()}
    kept: dict[int, Any] = {}
    over: list[int] = []
    for i in sorted(range(len(estimates)), key=lambda i: -float(estimates[i].score)):
        o = int(estimates[i].obj_id)
        if left.get(o, 0) > 0:
            left[o] -= 1
            kept[i] = estimates[i]
        else:
            over.append(i)
    for i in sorted((i for i in over if alternates[i] is not None), key=lambda i: -float(alternates[i].score)):
        o = int(alternates[i].obj_id)
        if left.get(o, 0) > 0:
            left[o] -= 1
            kept[i] = alternates[i]
    return [kept[i] for i in sorted(kept)]


def runner_up_estimates(identity: Any, estimates: Sequence[Any]) -> list[Any]:
    """Per estimate its box posed as its runner-up object (``Identity.runner_up_result``: the identity's cascade,
    without the second looks), for :func:`fit_counts`; ``None`` where the box has no runner-up.

    Args:
        identity: the :class:`~kspecpose.estimates.Identity` of the boxes the estimates came from (row ``i`` is
            estimate ``i``'s box), or ``None``.
        estimates: the :class:`~kspecpose.estimates.PoseEstimate` of each box.
    """
    from kspecpose.estimates import PoseEstimate

    alt = None if identity is None else identity.runner_up_result
    out: list[Any] = []
    for i, e in enumerate(estimates):
        rid = -1 if alt is None else int(identity.runner_up_ids[i])
        out.append(None if rid < 0 else PoseEstimate(
            obj_id=rid, R=alt.R[i].cpu(), t=alt.t[i].cpu(), score=float(alt.score[i]), box=e.box, R_iters=alt.R_iters[:, i].cpu(),
            t_iters=alt.t_iters[:, i].cpu(), time_s=e.time_s, detection_score=e.detection_score, runner_up_id=int(e.obj_id),
            runner_up_score=float(e.score), visible_fraction=e.visible_fraction,
        ))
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


__all__ = ["check_counts", "fit_counts", "read_targets", "runner_up_estimates", "scene_counts"]
