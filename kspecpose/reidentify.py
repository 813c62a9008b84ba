"""A second identity look: a box whose answer verifies poorly under its label tries the parts it was not tried as.

A detector sure of a wrong label (a housing called a pulley) sends its box through the cascade of the wrong part
only, and the answer then verifies poorly: no pose of the wrong model explains the image. Below
``CascadeSettings.reidentify_below`` such a box is run again for the known objects it was not tried as (screened to
``identify_top`` by the coarse stage), and the better-verified answer is kept, with the loser as the runner-up.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import torch
from kornia.core.check import KORNIA_CHECK, KORNIA_CHECK_SHAPE

from kspecpose.coarse.second_look import add_stage_times, stage_steps
from kspecpose.coarse.verify import Verification
from kspecpose.estimates import Identity


def untried_candidates(tried: torch.Tensor, known: Sequence[int]) -> torch.Tensor:
    """The known objects each box was not yet tried as.

    Args:
        tried: (N, C) long obj_ids each box was verified as (-1: none).
        known: the M known obj_ids.

    Returns:
        (N, M) long: per row the untried obj_ids in ``known`` order, then -1.

    Example:
        >>> untried_candidates(torch.tensor([[2, -1], [1, 3]]), [1, 2, 3])
        tensor([[ 1,  3, -1],
                [ 2, -1, -1]])
    """
    KORNIA_CHECK_SHAPE(tried, ["N", "C"])
    known_t = torch.as_tensor(list(known), dtype=torch.long)
    left = ~(tried.cpu()[:, :, None] == known_t[None, None]).any(1)  # (N, M)
    out = torch.full((tried.shape[0], known_t.numel()), -1, dtype=torch.long)
    for i in range(tried.shape[0]):
        ids = known_t[left[i]]
        out[i, : ids.numel()] = ids
    return out


def merge_identity(old: Identity, rows: torch.Tensor, new: Identity) -> Identity:
    """``old`` with the boxes ``rows`` answered by ``new`` where ``new`` verifies better.

    Args:
        old: the identity of N boxes, with its cascade result; rows: (R,) long indices into them.
        new: the identity of those R boxes (the other candidates), with its cascade result.

    Returns:
        The merged :class:`~kspecpose.estimates.Identity`: a box whose new answer scores higher takes the new
        object, pose and verification, and the old object becomes its runner-up; elsewhere the new answer is the
        runner-up where it beats the old one. ``old`` is not modified.
    """
    KORNIA_CHECK(old.result is not None and new.result is not None, "merge_identity: both identities need their cascade results")
    rows = torch.as_tensor(rows, dtype=torch.long).reshape(-1).cpu()
    KORNIA_CHECK(new.obj_ids.numel() == rows.numel(), f"merge_identity: {new.obj_ids.numel()} new answers for {rows.numel()} rows")
    ids, scores = old.obj_ids.clone(), old.scores.clone()
    run_ids, run_scores = old.runner_up_ids.clone(), old.runner_up_scores.clone()
    wins = new.scores.cpu() > scores[rows]
    w_rows, w_sel = rows[wins], wins.nonzero().flatten()
    l_rows, l_sel = rows[~wins], (~wins).nonzero().flatten()
    # Winners: the old answer is now second best.
    run_ids[w_rows], run_scores[w_rows] = ids[w_rows], scores[w_rows]
    ids[w_rows], scores[w_rows] = new.obj_ids.cpu()[w_sel], new.scores.cpu()[w_sel]
    # Losers: the new answer is second best where it beats the old runner-up.
    beats = new.scores.cpu()[l_sel] > run_scores[l_rows]
    run_ids[l_rows[beats]] = new.obj_ids.cpu()[l_sel[beats]]
    run_scores[l_rows[beats]] = new.scores.cpu()[l_sel[beats]]
    res, again = old.result, new.result
    dev = res.R.device
    take, sel = w_rows.to(dev), w_sel.to(again.R.device)
    R, t = res.R.clone(), res.t.clone()
    R[take], t[take] = again.R[sel].to(R), again.t[sel].to(t)
    fields = {}
    for f in dataclasses.fields(Verification):
        v = getattr(res.verification, f.name).clone()
        v[take] = getattr(again.verification, f.name)[sel].to(v)
        fields[f.name] = v
    ver = Verification(**fields)
    # Each of the old result's stages takes the new run's pose of that stage, or of the last one before it (a part
    # without look-alike turns skips that stage), as the second look merges its run.
    idx = stage_steps(res.stages, again.stages)
    R_iters, t_iters = res.R_iters.clone(), res.t_iters.clone()
    R_iters[:, take], t_iters[:, take] = again.R_iters[idx][:, sel].to(R_iters), again.t_iters[idx][:, sel].to(t_iters)
    stage_s = list(res.stage_s)
    add_stage_times(res.stages, stage_s, again.stages, again.stage_s)
    n_hyp = None
    if res.n_hypotheses is not None:
        n_hyp = res.n_hypotheses.clone()
        if again.n_hypotheses is not None:
            n_hyp[rows] += again.n_hypotheses.cpu().to(n_hyp)
    result = dataclasses.replace(
        res, R=R, t=t, score=ver.score, verification=ver, R_iters=R_iters, t_iters=t_iters, stage_s=stage_s, n_hypotheses=n_hyp,
    )
    return Identity(obj_ids=ids, scores=scores, runner_up_ids=run_ids, runner_up_scores=run_scores, result=result)


__all__ = ["merge_identity", "untried_candidates"]
