"""``CascadeResult``: the training-free cascade's verified poses, and how results over parts of a batch are put together.

A busy image gives the cascade many boxes (the identity runs every box as two parts), and the cascade's memory grows
with its batch (about 60 MB per box and candidate part, BENCHMARKS.md): :class:`~kspecpose.coarse.TemplateCascade`
poses at most ``CascadeSettings.max_boxes`` boxes at a time and joins their results here (:func:`concat_results`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import torch
from kornia.core.check import KORNIA_CHECK

from kspecpose.coarse.verify import Verification


@dataclass
class CascadeResult:
    """The verified pose of each of B boxes.

    Attributes:
        R: (B, 3, 3), t: (B, 3) object-to-camera, mm.
        score: (B,) calibrated verification score in [0, 1]; verification: all its terms.
        R_iters: (T, B, 3, 3), t_iters: (T, B, 3): the best hypothesis after each stage (0: the top
            template, then the coarse alignment, the look-alike turns, the tilts, the spins, and each fine crop size).
        stages: the T stage names.
        stage_s: (T,) wall seconds each stage took for the whole batch (the template match, each alignment with
            its verification, the spins' verification).
        n_hypotheses: (B,) long, hypotheses verified per box in all.
    """

    R: torch.Tensor
    t: torch.Tensor
    score: torch.Tensor
    verification: Verification
    R_iters: torch.Tensor
    t_iters: torch.Tensor
    stages: list[str] = field(default_factory=list)
    stage_s: list[float] = field(default_factory=list)
    n_hypotheses: torch.Tensor | None = None


def select_results(res: CascadeResult, rows: torch.Tensor) -> CascadeResult:
    """The rows ``rows`` ((M,) long) of a result: its boxes' poses, scores and per-stage poses, with the same stages.

    The stage times stay those of the whole batch (copies: the selection's lists are its own).
    """
    return dataclasses.replace(
        res, R=res.R[rows], t=res.t[rows], score=res.score[rows], verification=res.verification.select(rows),
        R_iters=res.R_iters[:, rows], t_iters=res.t_iters[:, rows], stages=list(res.stages), stage_s=list(res.stage_s),
        n_hypotheses=None if res.n_hypotheses is None else res.n_hypotheses[rows.cpu()],
    )


def put_results(res: CascadeResult, rows: torch.Tensor, sub: CascadeResult) -> CascadeResult:
    """Writes ``sub`` (a result of the same stages over the boxes ``rows`` of ``res``, e.g. a :func:`select_results`
    searched again) into those rows of ``res``, in place, its stage times added; returns ``res``."""
    KORNIA_CHECK(sub.stages == res.stages, f"put_results: stages {sub.stages} are not the result's {res.stages}")
    res.R[rows], res.t[rows] = sub.R, sub.t
    res.R_iters[:, rows], res.t_iters[:, rows] = sub.R_iters, sub.t_iters
    for f in dataclasses.fields(Verification):
        getattr(res.verification, f.name)[rows] = getattr(sub.verification, f.name)
    res.score = res.verification.score
    if res.n_hypotheses is not None and sub.n_hypotheses is not None:
        res.n_hypotheses[rows.cpu()] = sub.n_hypotheses
    res.stage_s = [a + b for a, b in zip(res.stage_s, sub.stage_s)]
    return res


def concat_results(parts: list[CascadeResult], stages: list[str]) -> CascadeResult:
    """The results of consecutive parts of a batch as one result, with those of ``stages`` that some part has.

    A part can skip a stage that another has (no box of it holds a part with look-alike turns): each stage of the
    joined result takes a part's pose of that stage, or of the last one before it that the part has
    (:func:`~kspecpose.coarse.second_look.stage_steps`), and the stage times are summed stage by stage.

    Args:
        parts: results over consecutive boxes, at least one.
        stages: every stage name a part can have, in order (``TemplateCascade.stage_names``); every part's stages
            must be among them, in their order.

    Example:
        >>> import torch
        >>> from kspecpose.coarse.verify import Verification
        >>> def part(n, names):
        ...     v = Verification(*(torch.full((n,), 0.5) for _ in range(5)))
        ...     T = len(names)
        ...     return CascadeResult(torch.eye(3).repeat(n, 1, 1), torch.zeros(n, 3), v.score, v,
        ...                          torch.eye(3).repeat(T, n, 1, 1), torch.zeros(T, n, 3), names, [1.0] * T)
        >>> r = concat_results([part(2, ["template", "turns", "fine"]), part(3, ["template", "fine"])], ["template", "turns", "fine"])
        >>> r.R.shape[0], r.R_iters.shape[:2], r.stage_s
        (5, torch.Size([3, 5]), [2.0, 1.0, 2.0])
    """
    from kspecpose.coarse.second_look import add_stage_times, stage_keys, stage_steps

    KORNIA_CHECK(len(parts) >= 1, "concat_results: no results to join")
    stages = list(stages)
    keys = stage_keys(stages)
    for p in parts:
        # A stage name can come twice (a fine crop of the coarse crop's size): names are matched with their order.
        where = [keys.index(k) for k in stage_keys(p.stages) if k in keys]
        KORNIA_CHECK(len(where) == len(p.stages) and where == sorted(where) and len(set(where)) == len(where),
                     f"concat_results: a part's stages {p.stages} are not among {stages} in their order")
    had = {k for p in parts for k in stage_keys(p.stages)}
    stages = [name for name, k in zip(stages, keys) if k in had]
    if len(parts) == 1 and parts[0].stages == stages:
        return parts[0]
    R_iters, t_iters, stage_s = [], [], [0.0] * len(stages)
    for p in parts:
        idx = stage_steps(stages, p.stages)
        R_iters.append(p.R_iters[idx])
        t_iters.append(p.t_iters[idx])
        add_stage_times(stages, stage_s, p.stages, p.stage_s)
    n_hyp = None if any(p.n_hypotheses is None for p in parts) else torch.cat([p.n_hypotheses for p in parts])
    ver = Verification.cat([p.verification for p in parts])
    return CascadeResult(
        R=torch.cat([p.R for p in parts]), t=torch.cat([p.t for p in parts]), score=ver.score, verification=ver,
        R_iters=torch.cat(R_iters, dim=1), t_iters=torch.cat(t_iters, dim=1), stages=stages, stage_s=stage_s,
        n_hypotheses=n_hyp,
    )


__all__ = ["CascadeResult", "concat_results", "put_results", "select_results"]
