"""The training-free cascade's second looks at a doubtful answer: from its own box, and with a wider search.

A detector's box is a few % off in centre and size, and the template stage places its templates in the box, so an
answer near the part gives a better box (the box of its projection) than the one it came from (:func:`second_look`).
An answer that verifies poorly from any box mostly had no hypothesis near the part, so a wider hypothesis set in the
same box is tried (:func:`wider_look`). Either way the better-verified answer is kept.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import torch
from kornia.core.check import KORNIA_CHECK, KORNIA_CHECK_SHAPE

from kspecpose.coarse.verify import Verification


def answer_boxes(
    models: Mapping[int, Any], R: torch.Tensor, t: torch.Tensor, K: torch.Tensor, obj_ids: torch.Tensor, height: int, width: int,
    fallback: torch.Tensor | None = None,
) -> torch.Tensor:
    """The tight box of each pose's projected model (all of it, occluded or not), clipped to the image.

    A detector's box is a few pixels too large or small and off-centre; the template's depth comes from the box, so
    the box of a first answer is a better box for a second search (``CascadeSettings.rebox_below``).

    Args:
        models: ``obj_id -> ObjectModel`` (its vertices give the box).
        R: (B, 3, 3), t: (B, 3) object-to-camera, mm; K: (B, 3, 3); obj_ids: (B,) long; height, width: image size.
        fallback: (B, 4) boxes for the poses that give none (a model point behind the camera, or a projection
            less than 2 px wide inside the image); ``None``: such a pose is an error.

    Returns:
        (B, 4) boxes ``(x1, y1, x2, y2)`` in image pixels.
    """
    from kspecpose.geometry import projected_box, transform_points

    KORNIA_CHECK_SHAPE(R, ["B", "3", "3"])
    KORNIA_CHECK_SHAPE(t, ["B", "3"])
    KORNIA_CHECK_SHAPE(K, ["B", "3", "3"])
    KORNIA_CHECK(t.shape[0] == R.shape[0] == K.shape[0], f"answer_boxes: R, t and K batch sizes differ ({R.shape[0]}, {t.shape[0]}, {K.shape[0]})")
    if fallback is not None:
        KORNIA_CHECK_SHAPE(fallback, ["B", "4"])
        KORNIA_CHECK(fallback.shape[0] == R.shape[0], f"answer_boxes: {fallback.shape[0]} fallback boxes for {R.shape[0]} poses")
    # Poses with no box of their own keep zeros here and take the fallback (or fail) below.
    out = torch.zeros(R.shape[0], 4, dtype=R.dtype, device=R.device)
    ok = torch.ones(R.shape[0], dtype=torch.bool, device=R.device)
    ids = torch.as_tensor(obj_ids).reshape(-1).cpu()
    for oid in ids.unique().tolist():
        rows = (ids == oid).nonzero().flatten().to(R.device)
        v = torch.as_tensor(models[int(oid)].vertices, dtype=R.dtype, device=R.device)
        front = (transform_points(R[rows], t[rows], v)[..., 2] > 1e-3).all(dim=1)
        ok[rows] = front
        if bool(front.any()):
            f = rows[front]
            out[f] = projected_box(v, R[f], t[f], K[f].to(R))
    lo = torch.tensor([-0.5, -0.5, -0.5, -0.5], dtype=R.dtype, device=R.device)
    hi = torch.tensor([width - 0.5, height - 0.5, width - 0.5, height - 0.5], dtype=R.dtype, device=R.device)
    out = torch.maximum(torch.minimum(out, hi), lo)
    ok &= ((out[:, 2:] - out[:, :2]) >= 2.0).all(dim=1)
    KORNIA_CHECK(fallback is not None or bool(ok.all()), "answer_boxes: a pose puts the part behind the camera or outside the image")
    if fallback is not None:
        out = torch.where(ok[:, None], out, fallback.to(R))
    return out


def stage_steps(stages: list[str], other: list[str]) -> list[int]:
    """For each of ``stages``, the index in ``other`` of the same stage, or of the last one before it that ``other``
    has (0 if none): where a second cascade run over some of the boxes, which can skip a stage (no part of those
    boxes has look-alike turns), gives each of the first run's per-stage poses.

    Example:
        >>> stage_steps(["template", "turns", "edge_align@160"], ["template", "edge_align@160"])
        [0, 0, 1]
    """
    theirs = stage_keys(other)
    step, idx = 0, []
    for key in stage_keys(stages):
        step = theirs.index(key) if key in theirs else step
        idx.append(step)
    return idx


def stage_keys(stages: list[str]) -> list[tuple[str, int]]:
    """Each stage name with how many times it came before: a fine crop of the coarse crop's size records a second
    ``edge_align@S``, and the two are told apart by their order.

    Example:
        >>> stage_keys(["template", "edge_align@96", "edge_align@96"])
        [('template', 0), ('edge_align@96', 0), ('edge_align@96', 1)]
    """
    seen: dict[str, int] = {}
    out = []
    for name in stages:
        out.append((name, seen.get(name, 0)))
        seen[name] = seen.get(name, 0) + 1
    return out


def add_stage_times(stages: list[str], stage_s: list[float], other: list[str], other_s: list[float]) -> None:
    """Adds a second run's stage times ``other_s`` to ``stage_s`` (in place), each to the same stage; a stage that
    ``stages`` lacks (a second run over other parts can have look-alike turns the first had not) goes to the last one
    before it.

    Example:
        >>> s = [1.0, 2.0]
        >>> add_stage_times(["template", "edge_align@160"], s, ["template", "turns", "edge_align@160"], [0.5, 0.25, 1.0])
        >>> s
        [1.75, 3.0]
    """
    ours, k = stage_keys(stages), 0
    for key, sec in zip(stage_keys(other), other_s):
        k = ours.index(key) if key in ours else k
        stage_s[k] += sec


def _doubtful(res: Any, cut: float, obj_ids: torch.Tensor, device: torch.device) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None:
    # The rows of ``res`` scored below ``cut`` (on the result's device and on the boxes'), and their ids; None: none.
    rows = (res.score < cut).nonzero().flatten()
    if cut <= 0 or rows.numel() == 0:
        return None
    return rows, rows.to(device), torch.as_tensor(obj_ids, dtype=torch.long).reshape(-1).cpu()[rows.cpu()]


@torch.no_grad()
def second_look(cascade: Any, res: Any, image: torch.Tensor, K: torch.Tensor, box: torch.Tensor, obj_ids: torch.Tensor) -> Any:
    """Answers scored below ``CascadeSettings.rebox_below``, searched for again from their own box.

    A box a few % off starts the templates off in depth and centre; a first answer near the part gives a better box
    (:func:`answer_boxes`, the box of its projection). Each doubtful answer is run through the cascade again from that
    box, and the better-verified of the two answers is kept. ``res`` is updated in place and returned.

    Args:
        cascade: the :class:`~kspecpose.coarse.TemplateCascade` that made ``res``.
        res: the cascade's result for these B boxes; image, K, box, obj_ids: as ``TemplateCascade.__call__``.
    """
    doubtful = _doubtful(res, float(cascade.settings.rebox_below), obj_ids, box.device)
    if doubtful is None:
        return res
    rows, r, ids = doubtful
    boxes2 = answer_boxes(cascade.models, res.R[rows], res.t[rows], K[r], ids, image.shape[-2], image.shape[-1], fallback=box[r])
    again = cascade._run(image[r], K[r], boxes2.to(box), ids, False)
    # Both answers verified in the view of the given box: the second run's own scores are of another crop.
    ver2 = cascade.verifier(cascade.verifier.view(image[r], K[r], box[r], memo=cascade.memo), torch.arange(len(rows)), ids, again.R, again.t)
    return keep_better_answers(res, rows, again, ver2)


@torch.no_grad()
def wider_look(
    cascade: Any, res: Any, image: torch.Tensor, K: torch.Tensor, box: torch.Tensor, obj_ids: torch.Tensor, exact_boxes: bool
) -> Any:
    """Answers scored below ``CascadeSettings.retry_below``, searched for again with a wider hypothesis set.

    A low score mostly means that no hypothesis started near the part: from GT boxes, the true pose verifies better
    than the answer in two thirds of the L-bracket's misses. The retry reads ``retry_templates`` template matches (at
    least ``n_templates``), ranked as the first run ranks them, and refines ``retry_hypotheses`` distinct ones that the
    first run did not try (those it picked from the same matches are left out), in the same box; the retry's answer
    replaces the first only where it verifies at least as well, so the score never falls.
    ``res`` is updated in place and returned.

    Args:
        cascade: the :class:`~kspecpose.coarse.TemplateCascade` that made ``res``.
        res: the cascade's result for these B boxes; image, K, box, obj_ids, exact_boxes: as ``TemplateCascade.__call__``.
    """
    st = cascade.settings
    doubtful = _doubtful(res, float(st.retry_below), obj_ids, box.device)
    if doubtful is None:
        return res
    rows, r, ids = doubtful
    # No tilts in the retry: from GT boxes they changed no answer there (+1 / -0 over two splits, docs/accuracy.md,
    # session 28) and cost a third of the tilts' time.
    wide = dataclasses.replace(st, n_templates=max(int(st.retry_templates), int(st.n_templates)),
                               n_hypotheses=int(st.retry_hypotheses), tilt_deg=())
    search = cascade._start(image[r], K[r], box[r], ids, exact_boxes, wide, novel=True)
    # After the coarse stage a new hypothesis that is not near the answer's score seldom overtakes it: the turns,
    # spins and fine crops (about two thirds of a run) go on only for the boxes where one is.
    go = (search.best_scores().cpu() >= res.score[rows].cpu() - float(st.retry_margin)).nonzero().flatten()
    # Every retried box is charged its coarse hypotheses here; from now on the search counts only what the boxes that
    # go on verify, which keep_better_answers adds.
    if res.n_hypotheses is not None:
        res.n_hypotheses[rows.cpu()] += search.n_verified
        search.n_verified.zero_()
    if go.numel() == 0:
        add_stage_times(res.stages, res.stage_s, search.stages, search.stage_s)
        return res
    if go.numel() < len(rows):
        search, rows, r = search.subset(go), rows[go.to(rows.device)], r[go.to(r.device)]
    again = cascade._finish(search, image[r], K[r], box[r], wide)
    # The same box, so the same view: the retry's verification compares with the first answer's as it stands.
    return keep_better_answers(res, rows, again, again.verification)


def keep_better_answers(res: Any, rows: torch.Tensor, again: Any, ver2: Verification) -> Any:
    """Where a second run over ``rows`` of ``res`` verifies at least as well (``ver2``, in the view of the given
    boxes), its answer, verification and per-stage poses replace the first's; ``res`` is updated and returned."""
    better = (ver2.score >= res.score[rows]).cpu()
    take, sel = rows[better.to(rows.device)], better.nonzero().flatten()
    res.R[take], res.t[take] = again.R[sel], again.t[sel]
    for f in dataclasses.fields(Verification):
        getattr(res.verification, f.name)[take] = getattr(ver2, f.name)[sel]
    res.score = res.verification.score
    # A subset of the boxes can skip a stage (no part of it has turns or spins): each of the first run's stages
    # takes the second run's pose of that stage, or of the last one before it.
    idx = stage_steps(res.stages, again.stages)
    res.R_iters[:, take], res.t_iters[:, take] = again.R_iters[idx][:, sel], again.t_iters[idx][:, sel]
    add_stage_times(res.stages, res.stage_s, again.stages, again.stage_s)
    if res.n_hypotheses is not None:
        res.n_hypotheses[rows.cpu()] += again.n_hypotheses
    return res


__all__ = ["add_stage_times", "answer_boxes", "keep_better_answers", "second_look", "stage_keys", "stage_steps", "wider_look"]
