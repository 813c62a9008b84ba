"""How :class:`~kspecpose.pipeline.PoseEstimator` names a detector's boxes: the training-free cascade of each candidate
part in the box, the best-verified kept.

A class-agnostic detector's boxes have no label, and a detector's label can be unsure (the pulley pair) or sure and
wrong; each such box is posed as every candidate part in one cascade batch, and the part whose verified pose scores
best is its identity (``PoseEstimate.runner_up_id`` the second). Kept apart from the estimator's stages so that the
pipeline reads as detect -> identify -> pose -> refine.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from kornia.core.check import KORNIA_CHECK

from kspecpose.coarse.cascade_result import select_results
from kspecpose.estimates import Identity


class BoxIdentity:
    """The box-identity methods of :class:`~kspecpose.pipeline.PoseEstimator`.

    Uses the estimator's ``objects`` (obj_id -> model), ``device``, ``rough`` (its rough stage), ``_template`` (the
    training-free cascade's settings) and ``_identifier`` (the cascade that identifies, built on first use).
    """

    objects: dict[int, Any]
    device: torch.device
    rough: Any
    _template: Any
    _identifier: Any

    def identify(
        self, image: torch.Tensor, K: torch.Tensor, boxes: torch.Tensor, candidates: torch.Tensor | None = None, exact_boxes: bool = False,
        counts: Mapping[int, int] | None = None,
    ) -> Identity:
        """Which known object each box holds: the training-free cascade of every object in every box, in one batch.

        Its poses (``Identity.result``, ``runner_up_result``) are of each mesh's own frame, as :meth:`estimate`'s
        (:meth:`_stage_identify` gives them in the frames the stages pose in).

        Args:
            image: (3, H, W) float in [0, 1]; K: (3, 3); boxes: (N, 4) ``(x1, y1, x2, y2)``, N >= 1.
            candidates: optional (N, C) obj_ids to verify per box (e.g. the detector's best labels), -1 for none;
                every row needs at least one. ``None``: every known object, screened as below.
            exact_boxes: the boxes are exact (ground truth); as :meth:`~kspecpose.coarse.TemplateCascade.__call__`.
            counts: the image's known contents ``{obj_id: n}`` (:mod:`kspecpose.known_counts`): the identity also
                keeps its runner-ups' poses (``Identity.runner_up_result``), which
                :func:`~kspecpose.known_counts.fit_counts` gives a box one past its object's count. The candidates
                should be the counted objects.

        With ``cascade.identify_top`` = k (default 2) of fewer than the candidates (every known object, or the given
        ones), every candidate is first screened by :meth:`~kspecpose.coarse.TemplateCascade.coarse_scores` and only
        the best k per box go through the whole cascade (about 2x faster for five objects; accuracy in
        docs/accuracy.md).

        Returns:
            :class:`Identity`: per box the object whose verified pose scores best (``CascadeResult.score``), the
            runner-up among the candidates, and the winner's cascade result.
        """
        return self._identity_in_model_frames(self._stage_identify(image, K, boxes, candidates, exact_boxes, counts))

    def _identity_in_model_frames(self, identity: Identity) -> Identity:
        """The identity's poses in each mesh's own frame (here the stages' frames are the meshes')."""
        return identity

    def _stage_identify(
        self, image: torch.Tensor, K: torch.Tensor, boxes: torch.Tensor, candidates: torch.Tensor | None = None, exact_boxes: bool = False,
        counts: Mapping[int, int] | None = None,
    ) -> Identity:
        """:meth:`identify` with the poses of the frames the stages pose in (what :meth:`_identify_detections` and
        the cascade's second looks take)."""
        from kspecpose.coarse import TemplateCascade, TemplateMatcher

        if self._identifier is None:
            tc = dict(self._template or {})
            matcher = TemplateMatcher(self.objects, settings=tc.get("templates"), match_settings=tc.get("match"))
            self._identifier = TemplateCascade(self.objects, matcher, settings=tc.get("cascade"), verify=tc.get("verify"))
        ids = torch.tensor(sorted(self.objects), dtype=torch.long)
        KORNIA_CHECK(boxes.shape[0] >= 1, "identify: no boxes")
        img, Kd, bx = image.to(self.device), K.to(self.device), boxes.to(self.device)
        with self._identifier.memo.active():
            # Every candidate of a box reads the same crops: their edges are computed once for the screen and the cascade.
            return self._identify(img, Kd, bx, ids, candidates, exact_boxes, counts)

    def _identify(
        self, img: torch.Tensor, Kd: torch.Tensor, bx: torch.Tensor, ids: torch.Tensor, candidates: torch.Tensor | None, exact_boxes: bool,
        counts: Mapping[int, int] | None = None,
    ) -> Identity:
        N, M = bx.shape[0], ids.numel()
        # Candidates per box, (N, C) indices into ids (-1: none): every object, or the best few by the cheap coarse
        # stage, or the given ones.
        top = int(self._identifier.settings.identify_top)
        cand = torch.arange(M).expand(N, M)
        if candidates is not None:
            candidates = torch.as_tensor(candidates, dtype=torch.long).cpu().reshape(N, -1)
            unknown = sorted({int(i) for i in candidates.reshape(-1).tolist() if i >= 0} - set(self.objects))
            KORNIA_CHECK(not unknown, f"identify: candidates hold unknown obj_ids {unknown}; known: {sorted(self.objects)}")
            KORNIA_CHECK(bool((candidates >= 0).any(1).all()), "identify: every box needs at least one candidate (-1 = none)")
            lookup = {int(i): j for j, i in enumerate(ids.tolist())}
            cand = torch.tensor([[lookup.get(int(i), -1) for i in row] for row in candidates.tolist()], dtype=torch.long)
        if 0 < top < cand.shape[1] and bool(((cand >= 0).sum(1) > top).any()):
            # The cheap coarse stage screens each box's candidates to the best `top`; ties (look-alike parts that verify
            # alike) keep the earlier candidate (the lower obj_id, or the detector's more likely label).
            sn, sc = (cand >= 0).nonzero(as_tuple=True)
            coarse = torch.full(cand.shape, -float("inf"))
            coarse[sn, sc] = self._identifier.coarse_scores(
                img[None].expand(sn.numel(), -1, -1, -1), Kd[None].expand(sn.numel(), 3, 3), bx[sn.to(bx.device)], ids[cand[sn, sc]],
                exact_boxes,
            ).cpu().float()
            order = torch.argsort(coarse, dim=1, descending=True, stable=True)[:, :top]
            cand = torch.where(torch.isfinite(coarse.gather(1, order)), cand.gather(1, order), torch.full_like(order, -1))
        C = cand.shape[1]
        # One cascade row per valid (box, candidate) pair, all in one batch.
        bn, bc = (cand >= 0).nonzero(as_tuple=True)
        L = bn.numel()
        # The parts are compared on the box as given; the winner's second look is the caller's (estimate).
        res = self._identifier(img[None].expand(L, -1, -1, -1), Kd[None].expand(L, 3, 3), bx[bn.to(bx.device)], ids[cand[bn, bc]],
                               exact_boxes, second_look=False)
        score = torch.full((N, C), -float("inf"))
        score[bn, bc] = res.score.cpu().float()
        raw = torch.zeros(N, C)
        raw[bn, bc] = res.verification.raw.cpu().float()
        pos = torch.full((N, C), -1, dtype=torch.long)
        pos[bn, bc] = torch.arange(L)
        # Ties (e.g. look-alike parts that verify alike) go to the raw score, then to the earlier candidate.
        order = torch.argsort(score + 1e-6 * raw, dim=1, descending=True, stable=True)
        n = torch.arange(N)
        best = order[:, 0]
        runner_ids = torch.full((N,), -1, dtype=torch.long)
        runner_scores = torch.zeros(N)
        runner_pos = pos[n, best]  # a box without a runner-up repeats its winner's row
        if C > 1:
            second = order[:, 1]
            has = torch.isfinite(score[n, second])
            runner_ids = torch.where(has, ids[cand[n, second].clamp(min=0)], runner_ids)
            runner_scores = torch.where(has, score[n, second], runner_scores)
            runner_pos = torch.where(has, pos[n, second], runner_pos)
        return Identity(
            obj_ids=ids[cand[n, best]],
            scores=score[n, best],
            runner_up_ids=runner_ids,
            runner_up_scores=runner_scores,
            result=select_results(res, pos[n, best].to(res.R.device)),
            runner_up_result=select_results(res, runner_pos.to(res.R.device)) if counts is not None else None,
        )

    def _identify_detections(
        self, x: torch.Tensor, K: torch.Tensor, b: torch.Tensor, ids: torch.Tensor, probs: torch.Tensor | None,
        counts: Mapping[int, int] | None = None,
    ) -> Identity | None:
        """The identity of the boxes whose label is missing (-1) or unsure (probability below ``label_trust``).

        A sure box keeps its label as its only candidate, so that the template path still gets every box's pose
        from one cascade batch; with a learned rough stage only the unsure boxes are verified. With the image's
        ``counts`` every box is verified as each counted object (the detector's likelier labels first).
        """
        from kspecpose.coarse import CascadeSettings, TemplateCascade

        if self._identifier is not None:
            settings = self._identifier.settings
        else:
            # The identity cascade's settings, without building its matcher when no box turns out unsure.
            settings = CascadeSettings.from_dict(dict(self._template or {}).get("cascade") or {})
        if counts is not None:
            counted = torch.tensor(sorted(counts), dtype=torch.long)
            cand = counted.expand(b.shape[0], -1).clone()
            if probs is not None:
                # Ties in the verification go to the earlier candidate: the detector's likelier label. A sure label of a
                # counted object is the box's only candidate, as without counts.
                col = torch.tensor([sorted(self.objects).index(int(i)) for i in counted.tolist()], dtype=torch.long)
                p = probs.cpu()[:, col]
                rank = torch.argsort(p, dim=1, descending=True, stable=True)
                cand = counted[rank]
                sure = p.gather(1, rank[:, :1])[:, 0] >= float(settings.label_trust)
                sure = sure & (cand[:, 0] == ids.cpu())
                cand[sure, 1:] = -1
            else:
                # A detector's label without probabilities is trusted, as without counts, where it is counted.
                sure = (ids.cpu()[:, None] == counted[None]).any(1)
                cand[sure, 0] = ids.cpu()[sure]
                cand[sure, 1:] = -1
            return self._stage_identify(x, K, b, candidates=cand, counts=counts)
        if probs is None:
            return self._stage_identify(x, K, b) if bool((ids < 0).any()) else None
        k = int(settings.identify_top)
        # identify_top 0 means every known object, as for a class-agnostic box.
        top_p, top_j = probs.cpu().topk(probs.shape[1] if k <= 0 else min(k, probs.shape[1]), dim=1)
        unsure = top_p[:, 0] < float(settings.label_trust)
        template_path = isinstance(self.rough, TemplateCascade)
        # A working range voids an answer placed outside it (a sure nut label on a box the detector got wrong gives
        # a nut's pose nowhere near the table): such a box is tried as the other parts too.
        ranged = template_path and self.rough.verifier.settings.working_range is not None
        # The template path with reidentify_below goes through the identity even when every label is sure: a sure
        # label whose answer verifies poorly is then tried as the other parts.
        if not bool(unsure.any()) and not (template_path and (float(settings.reidentify_below) > 0 or ranged)):
            return None
        order = torch.tensor(sorted(self.objects), dtype=torch.long)
        cand = torch.where(top_p > 0, order[top_j], torch.full_like(top_j, -1))
        cand[~unsure, 1:] = -1
        cand[:, 0] = ids.cpu()
        if template_path:
            return self._reidentify_doubtful(x, K, b, self._stage_identify(x, K, b, candidates=cand), cand, float(settings.reidentify_below), ranged)
        sub = unsure.nonzero().flatten()
        part = self._stage_identify(x, K, b[sub.to(b.device)], candidates=cand[sub])
        out_ids = ids.cpu().clone()
        out_ids[sub] = part.obj_ids
        runner_ids = torch.full_like(out_ids, -1)
        runner_ids[sub] = part.runner_up_ids
        runner_scores = torch.zeros(out_ids.shape[0])
        runner_scores[sub] = part.runner_up_scores
        scores = torch.ones(out_ids.shape[0])
        scores[sub] = part.scores
        return Identity(obj_ids=out_ids, scores=scores, runner_up_ids=runner_ids, runner_up_scores=runner_scores, result=None)

    def _reidentify_doubtful(
        self, x: torch.Tensor, K: torch.Tensor, b: torch.Tensor, identity: Identity, tried: torch.Tensor, cut: float, void_too: bool = False
    ) -> Identity:
        """Boxes whose answer verifies below ``cut`` (and with ``void_too`` those that verify 0: no pose of their
        candidates inside the working range explains them) tried as the known objects they were not tried as, the
        better kept (:mod:`kspecpose.reidentify`)."""
        from kspecpose.reidentify import merge_identity, untried_candidates

        if (cut <= 0 and not void_too) or identity.result is None:
            return identity
        doubtful = identity.scores < cut
        if void_too:
            doubtful = doubtful | (identity.scores <= 0)
        rows = doubtful.nonzero().flatten()
        if rows.numel() == 0:
            return identity
        others = untried_candidates(tried[rows], sorted(self.objects))
        has = (others >= 0).any(1)
        rows, others = rows[has], others[has]
        if rows.numel() == 0:
            return identity
        again = self._stage_identify(x, K, b[rows.to(b.device)], candidates=others)
        return merge_identity(identity, rows, again)


__all__ = ["BoxIdentity"]
