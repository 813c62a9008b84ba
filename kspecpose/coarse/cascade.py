"""``TemplateCascade``: the training-free pose, as several hypotheses refined in one batch and one verified answer.

For each box::

    top templates ──► pose NMS up to symmetry ──► EdgeAlign (coarse crop) ──► verify, keep the best few
        ──► look-alike turns, a rod's tilts (each aligned at the coarse crop) ──► verify, keep the best few
        ──► spins about the near-symmetry axis ──► verify, keep the best few
        ──► EdgeAlign at rising crop sizes ──► verify ──► the best pose and its calibrated score

Every hypothesis is scored by the same :class:`~kspecpose.coarse.verify.PoseVerifier` at its own pose, so
templates, spins and stages compare directly. The near-symmetry axis of each part comes from
:func:`~kspecpose.objects.near_symmetries` (computed once per part): a pulley whose only asymmetry is a
set-screw hole has similar template scores at every spin about its axis, and only the verification at
a resolution where the hole is several pixels wide tells them apart. A part that looks like itself only
after a half turn (an L-bracket whose plate and wall swap, a boss apart) gets that turn of each kept
hypothesis as a hypothesis of its own: the template ranking and its pose NMS often keep only the
look-alike's neighbourhood (``scripts/miss_causes.py``), and no alignment turns a pose half-way round. A rod (a
shaft, a pin) seen from the side shows its length and hardly its depth: a farther, flatter pose fits as well where a
lit side hides an outline, so each kept hypothesis is also tried tilted out of the image plane at the depth that keeps
its projected length (:func:`~kspecpose.coarse.hypotheses.tilt_poses`).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
from kornia.core.check import KORNIA_CHECK

from kspecpose.coarse.duel import duel_scores
from kspecpose.coarse.hypotheses import pose_nms, rod_axis, spin_angles, spin_poses, tilt_poses
from kspecpose.coarse.cascade_result import CascadeResult, concat_results, put_results, select_results
from kspecpose.coarse.cascade_settings import CascadeSettings
from kspecpose.coarse.crop_memo import CropMemo, crop_keys
from kspecpose.coarse.matcher import TemplateMatcher
from kspecpose.coarse.verify import PoseVerifier, Verification, VerifySettings, VerifyView, keep_better
from kspecpose.geometry import box_in_crop, crop_and_resize, crop_intrinsics, crop_scale, square_box


@dataclass
class _Search:
    # A run between its coarse stage and the rest (``TemplateCascade._start`` / ``_finish``): the hypotheses of B boxes
    # with the box of each row (``owner``), and the stages recorded so far.
    ids: torch.Tensor
    view: Any
    owner: torch.Tensor
    R: torch.Tensor
    t: torch.Tensor
    ver: Verification | None
    stages: list[str]
    stage_s: list[float]
    R_iters: list[torch.Tensor]
    t_iters: list[torch.Tensor]
    n_verified: torch.Tensor
    clock: float
    exact: bool = False

    def best_scores(self) -> torch.Tensor:
        """(B,) calibrated score of each box's best hypothesis so far."""
        return self.ver.score[TemplateCascade._best(self.ver, self.owner, len(self.ids))]

    def subset(self, boxes: torch.Tensor) -> "_Search":
        """The search of some of its boxes only ((M,) long box indices, on the CPU), rows renumbered."""
        new = torch.full((len(self.ids),), -1, dtype=torch.long)
        new[boxes] = torch.arange(len(boxes))
        rows = (new[self.owner] >= 0).nonzero().flatten()
        view = VerifyView(*(getattr(self.view, f.name)[boxes.to(self.view.edges.device)] for f in dataclasses.fields(VerifyView)))
        return _Search(self.ids[boxes], view, new[self.owner[rows]], self.R[rows], self.t[rows], self.ver.select(rows),
                       list(self.stages), list(self.stage_s), [r[boxes] for r in self.R_iters], [t[boxes] for t in self.t_iters],
                       self.n_verified[boxes].clone(), self.clock, self.exact)


class TemplateCascade:
    """Training-free pose from a box: template hypotheses, batched edge alignment, verification.

    Args:
        models: ``obj_id -> ObjectModel``.
        matcher: a :class:`~kspecpose.coarse.TemplateMatcher` (default: one over ``models``).
        settings: :class:`CascadeSettings` or a dict of its fields.
        verify: :class:`~kspecpose.coarse.verify.VerifySettings` or a dict of its fields.
        render_backend: renderer of the alignment and the verification (default ``'gl'`` where headless
            OpenGL works, else ``'torch'``; GL renders the batches of hypotheses about 7x faster on a CPU).
        edge_align: extra keyword arguments of every :class:`~kspecpose.refine.EdgeAlignRefiner`.

    Convention:
        Poses object-to-camera in the image's camera, mm (BOP); boxes ``(x1, y1, x2, y2)`` in image pixels.
    """

    def __init__(
        self,
        models: Mapping[int, Any],
        matcher: Any | None = None,
        settings: CascadeSettings | Mapping[str, Any] | None = None,
        verify: VerifySettings | Mapping[str, Any] | None = None,
        render_backend: str | None = None,
        edge_align: Mapping[str, Any] | None = None,
    ) -> None:
        from kspecpose.coarse.matcher import TemplateMatcher
        from kspecpose.refine import EdgeAlignRefiner

        self.models = dict(models)
        if render_backend is None:
            from kspecpose.render import gl_available

            render_backend = "gl" if gl_available() else "torch"
        self.matcher = matcher if matcher is not None else TemplateMatcher(self.models)
        if isinstance(settings, Mapping):
            settings = CascadeSettings.from_dict(settings)
        self.settings = settings or CascadeSettings()
        self.verifier = PoseVerifier(self.models, verify, render_backend=render_backend)
        st, kw = self.settings, dict(edge_align or {})
        kw.setdefault("box_weight", float(st.align_box_weight))
        kw.setdefault("color_edges", bool(st.align_color_edges))
        kw.setdefault("min_brightness", float(st.align_min_brightness))
        kw.setdefault("blur_reference", float(st.align_blur_reference))
        kw.setdefault("deblur_nsr", float(st.align_deblur_nsr))
        self.coarse = EdgeAlignRefiner(self.models, render_backend=render_backend, crop_size=int(st.coarse_crop),
                                       n_outer=int(st.coarse_outer), n_steps=int(st.coarse_steps), **kw)
        self.fine = [
            EdgeAlignRefiner(self.models, render_backend=render_backend, crop_size=int(s), n_outer=int(st.fine_outer),
                             n_steps=int(st.fine_steps), **kw)
            for s in st.crop_sizes
        ]
        # The image side of each crop (edges, distance maps), kept for one call: the turns, the tilts and the wider
        # look crop the same boxes again.
        self.memo = CropMemo()
        self._axes: dict[int, tuple[torch.Tensor, torch.Tensor] | None] = {}
        self._turns: dict[int, list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]] = {}
        self._rods: dict[int, tuple[torch.Tensor, torch.Tensor] | None] = {}

    def near_axis(self, obj_id: int) -> tuple[torch.Tensor, torch.Tensor] | None:
        """The model-frame near-symmetry axis and a point on it of ``obj_id`` (None if it has none)."""
        obj_id = int(obj_id)
        if obj_id not in self._axes:
            from kspecpose.coarse.template_cache import default_cache_dir
            from kspecpose.objects.near_symmetry_cache import load_or_find_near_symmetries

            # Searched once per part and mesh, then read from beside the edge templates: a process started per image
            # would otherwise pay 0.5-1.5 s per part before its first pose.
            cache_dir = getattr(self.matcher, "cache_dir", None)
            ns = load_or_find_near_symmetries(
                self.models[obj_id], cache_dir if cache_dir is not None else default_cache_dir(), bool(getattr(self.matcher, "use_cache", True)),
                max_deviation=float(self.settings.max_spin_deviation), n_points=600, n_reference=6000,
                orders=tuple(int(o) for o in self.settings.turn_orders))
            # An exact axis needs no spins or turns: every one is the same pose up to symmetry.
            cont = [n for n in ns if not n.exact and n.order == 0]
            self._axes[obj_id] = (torch.tensor(cont[0].axis), torch.tensor(cont[0].offset)) if cont else None
            self._turns[obj_id] = self._new_turns(obj_id, [n for n in ns if not n.exact and n.order >= 2], self._axes[obj_id])
        return self._axes[obj_id]

    def rod_axis(self, obj_id: int) -> tuple[torch.Tensor, torch.Tensor] | None:
        """:func:`~kspecpose.coarse.hypotheses.rod_axis` of ``obj_id`` (``CascadeSettings.tilt_elongation``), cached."""
        obj_id = int(obj_id)
        if obj_id not in self._rods:
            self._rods[obj_id] = rod_axis(self.models[obj_id].sample_points(2000, seed=0), float(self.settings.tilt_elongation))
        return self._rods[obj_id]

    @staticmethod
    def _each(R: torch.Tensor, t: torch.Tensor, owner: torch.Tensor, ids: torch.Tensor, make: Any) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None:
        # (owner, R, t) of the poses that make(obj_id, R (1, 3, 3), t (1, 3)) -> ((A, 3, 3), (A, 3)) or None gives
        # each hypothesis: its turns, tilts or spins.
        o_l, R_l, t_l = [], [], []
        for i in range(len(owner)):
            out = make(int(ids[owner[i]]), R[i : i + 1], t[i : i + 1])
            if out is None or len(out[0]) == 0:
                continue
            o_l.append(owner[i].expand(len(out[0])))
            R_l.append(out[0])
            t_l.append(out[1])
        return (torch.cat(o_l), torch.cat(R_l), torch.cat(t_l)) if o_l else None

    def near_turns(self, obj_id: int) -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
        """The look-alike turns of ``obj_id``: (axis (3,), a point on it (3,), angles (A,) radians) per near n-fold
        axis, those that are the part's declared symmetries (``models_info``) left out."""
        self.near_axis(obj_id)
        return self._turns[int(obj_id)]

    def _new_turns(
        self, obj_id: int, near: list[Any], spin: tuple[torch.Tensor, torch.Tensor] | None
    ) -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
        from kornia.geometry.conversions import axis_angle_to_rotation_matrix

        from kspecpose.geometry import symmetry_transforms

        # A turn is new unless a declared symmetry (models_info), composed with the turns already taken and with
        # a spin about the near-continuous axis, gives it: the NMS or the spins already try that pose.
        known = symmetry_transforms(getattr(self.models[obj_id], "symmetries", None) or {}, 5.0)[0].float()
        spin_axis = spin[0].float() if spin is not None else None
        tol = math.sin(math.radians(5.0))
        out = []
        for n in near:
            axis = torch.tensor(n.axis, dtype=torch.float32)
            angles = torch.tensor(n.angles, dtype=torch.float32)
            rot = axis_angle_to_rotation_matrix(axis[None] * angles[:, None])
            new = []
            for r in rot:
                q = known.transpose(-1, -2) @ r  # (S, 3, 3): what is left of r after each known look-alike
                same = (q - torch.eye(3)).flatten(1).norm(dim=1) < 2 * tol
                if spin_axis is not None:
                    same |= (q @ spin_axis - spin_axis).norm(dim=1) < 2 * tol
                new.append(not bool(same.any()))
            new_t = torch.tensor(new)
            if bool(new_t.any()):
                out.append((axis, torch.tensor(n.offset, dtype=torch.float32), angles[new_t]))
                known = torch.cat([known] + [k for r in rot[new_t] for k in (known @ r, r @ known)])
        return out

    def _turned(self, R: torch.Tensor, t: torch.Tensor, owner: torch.Tensor, ids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None:
        # (owner, R, t) of every hypothesis turned by every look-alike angle of its part's near n-fold axes.
        def turns(obj_id: int, R1: torch.Tensor, t1: torch.Tensor):
            moved = [spin_poses(R1, t1, axis, offset, angles) for axis, offset, angles in self.near_turns(obj_id)]
            return (torch.cat([m[0][0] for m in moved]), torch.cat([m[1][0] for m in moved])) if moved else None

        return self._each(R, t, owner, ids, turns)

    def _tilted(self, R: torch.Tensor, t: torch.Tensor, owner: torch.Tensor, ids: torch.Tensor, st: CascadeSettings):
        # (owner, R, t) of the best tilt_top hypotheses of each box (the rows come best first per box) of a rod-like
        # part, tilted by +-each tilt_deg.
        if not st.tilt_deg:
            return None
        angles = torch.tensor([s * math.radians(float(a)) for a in st.tilt_deg for s in (1.0, -1.0)])
        rank = torch.tensor([int((owner[:i] == owner[i]).sum()) for i in range(len(owner))], dtype=torch.long)
        top = (rank < int(st.tilt_top)).nonzero().flatten()
        R, t, owner = R[top], t[top], owner[top]

        def tilts(obj_id: int, R1: torch.Tensor, t1: torch.Tensor):
            rod = self.rod_axis(obj_id)
            return None if rod is None else tuple(x[0] for x in tilt_poses(R1, t1, rod[0], rod[1], angles))

        return self._each(R, t, owner, ids, tilts)

    def _spun(self, R: torch.Tensor, t: torch.Tensor, owner: torch.Tensor, ids: torch.Tensor, st: CascadeSettings):
        # (owner, R, t) of every hypothesis spun about its part's near-symmetry axis by every spin step but 0.
        if float(st.spin_step_deg) <= 0:
            return None
        angles = spin_angles(float(st.spin_step_deg))[1:]

        def spins(obj_id: int, R1: torch.Tensor, t1: torch.Tensor):
            ax = self.near_axis(obj_id)
            return None if ax is None else tuple(x[0] for x in spin_poses(R1, t1, ax[0], ax[1], angles))

        return self._each(R, t, owner, ids, spins)

    def _select(self, ver: Verification, owner: torch.Tensor, B: int, n: int, R: torch.Tensor, ids: torch.Tensor) -> torch.Tensor:
        # Per box, the best n hypotheses by verification that are distinct up to symmetry.
        keep = []
        for b in range(B):
            rows = (owner == b).nonzero().flatten()
            if rows.numel() == 0:
                continue
            sym = getattr(self.models[int(ids[rows[0]])], "symmetries", None)
            sel = pose_nms(R[rows], ver.raw[rows], sym, 0.5 * float(self.settings.nms_deg), n)
            keep.append(rows[sel])
        return torch.cat(keep)

    def _choose(
        self, ver: Verification, owner: torch.Tensor, B: int, n: int, R: torch.Tensor, t: torch.Tensor, ids: torch.Tensor, view: Any
    ) -> torch.Tensor:
        # The kept rows, best first per box: the best duel_top distinct ones by verification, re-ranked by their duels.
        M = int(self.settings.duel_top)
        if M < 2:
            return self._select(ver, owner, B, n, R, ids)
        cand = self._select(ver, owner, B, max(M, n), R, ids)
        duel = duel_scores(self.verifier, view, owner[cand], ids[cand], R[cand], t[cand])
        keep = []
        for b in range(B):
            rows = (owner[cand] == b).nonzero().flatten()
            # Equal duels (a box with one hypothesis) keep the verification's order.
            order = torch.argsort(duel[rows].double() - 1e-9 * torch.arange(len(rows), dtype=torch.float64), descending=True)
            keep.append(cand[rows[order[:n]]])
        return torch.cat(keep)

    @staticmethod
    def _best(ver: Verification, owner: torch.Tensor, B: int) -> torch.Tensor:
        # (B,) row of the best-verified hypothesis of each box.
        s = ver.raw.double() + 1e-9 * torch.arange(len(owner), 0, -1, dtype=torch.float64)  # ties: the earlier
        best = torch.full((B,), -1, dtype=torch.long)
        top = torch.full((B,), -1.0, dtype=torch.float64)
        for i, b in enumerate(owner.tolist()):
            if s[i] > top[b]:
                top[b], best[b] = s[i], i
        return best

    def _hypotheses(
        self, image: torch.Tensor, K: torch.Tensor, box: torch.Tensor, ids: torch.Tensor, view: Any, exact_boxes: bool = False,
        st: CascadeSettings | None = None, novel: bool = False,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        # Distinct hypotheses per box, best template first: (owner, R, t) with owner the box of each row. A detector's
        # box gets those of the placement search, then those of the templates placed in it as given. ``novel`` (the
        # wider look, with the wider settings ``st``): the hypotheses that this cascade's own settings pick from the
        # same matches were tried by the first run, so they are left out and only new ones are refined.
        st = st or self.settings
        first_st = self.settings
        kinds = [(not exact_boxes, int(st.n_hypotheses), int(first_st.n_hypotheses))]
        if not exact_boxes and int(st.unsearched_hypotheses) > 0:
            kinds.append((False, int(st.unsearched_hypotheses), int(first_st.unsearched_hypotheses)))
        B = box.shape[0]
        syms = [getattr(self.models[int(ids[b])], "symmetries", None) for b in range(B)]
        nms, n_first_matches = float(st.nms_deg), int(first_st.n_templates)
        picks = []  # (matches, the selected rows of each box) of each kind
        for search, n, n_first in kinds:
            # A matcher of another kind (a user's) may not take the memo.
            memo = {"memo": self.memo} if isinstance(self.matcher, TemplateMatcher) else {}
            m = self.matcher.match(image, box, K, ids, k=int(st.n_templates), search=search, **memo)
            scores = m.scores
            if st.verify_templates:
                rows = torch.arange(B).repeat_interleave(m.R.shape[1])
                scores = self.verifier(view, rows, ids[rows], m.R.reshape(-1, 3, 3), m.t.reshape(-1, 3)).raw.reshape(B, -1)
            sels = []
            for b in range(B):
                if not novel:
                    sels.append(pose_nms(m.R[b], scores[b], syms[b], nms, n))
                    continue
                # The top matches are the first run's, in the same order, so its picks are found again.
                first = pose_nms(m.R[b, :n_first_matches], scores[b, :n_first_matches], syms[b], nms, n_first)
                sel = pose_nms(m.R[b], scores[b], syms[b], nms, n, taken=m.R[b, first], taken_deg=float(st.retry_taken_deg))
                sels.append(sel if sel.numel() > 0 else first[:1])  # nothing new: the first run's best again
            picks.append((m, sels))
        # Rows grouped by box, each box's searched hypotheses first (its first row is the stage-0 template).
        owner_l, R_l, t_l = [], [], []
        for b in range(B):
            for m, sels in picks:
                owner_l.append(torch.full((len(sels[b]),), b, dtype=torch.long))
                R_l.append(m.R[b, sels[b]])
                t_l.append(m.t[b, sels[b]])
        return torch.cat(owner_l), torch.cat(R_l), torch.cat(t_l)

    def _align(
        self, refiner: Any, image: torch.Tensor, K: torch.Tensor, box: torch.Tensor, ids: torch.Tensor,
        R: torch.Tensor, t: torch.Tensor, owner: torch.Tensor, limit: bool = True, exact: bool = False,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        # One crop around each box, its edge distance maps shared by all the box's hypotheses.
        st = self.settings
        S = int(refiner.crop_size)
        cb = square_box(box.to(image.dtype), float(st.align_pad))
        # A crop far finer than the image only magnifies blur: a box gets the stages up to max_upsample x its pixels.
        fine_enough = (S <= float(st.max_upsample) * (cb[:, 2] - cb[:, 0]).clamp_min(1.0)) | (not limit)
        rows = fine_enough[owner].nonzero().flatten()
        if rows.numel() == 0:
            return R, t
        crop = crop_and_resize(image, cb, S)
        scale = crop_scale(cb, S)

        def maps(r: torch.Tensor) -> tuple[torch.Tensor]:
            # Only the crops not read back need their valid mask (a full-image pass per crop).
            valid = crop_and_resize(torch.ones_like(image[r, :1]), cb[r], S)
            return (refiner.distance_maps(crop[r], valid=valid, scale=scale[r]),)

        (dist,) = self.memo.rows(("align", id(refiner), refiner.edge_settings(), S), crop, maps, crop_keys(image, cb))
        K_crop = crop_intrinsics(K.to(cb), cb, S)
        o = owner[rows]
        box_crop = box_in_crop(box.to(cb), cb, S)[o] if exact else None
        res = refiner.refine_crop(None, K_crop[o], ids[o], R[rows], t[rows], dist=dist[o], box=box_crop)
        R, t = R.clone(), t.clone()
        R[rows], t[rows] = res.R, res.t
        return R, t

    def answer_boxes(
        self, R: torch.Tensor, t: torch.Tensor, K: torch.Tensor, obj_ids: torch.Tensor, height: int, width: int,
        fallback: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """:func:`kspecpose.coarse.second_look.answer_boxes` of this cascade's models: (B, 4) boxes of the poses."""
        from kspecpose.coarse.second_look import answer_boxes

        return answer_boxes(self.models, R, t, K, obj_ids, height, width, fallback)

    @torch.no_grad()
    def coarse_scores(
        self, image: torch.Tensor, K: torch.Tensor, box: torch.Tensor, obj_ids: torch.Tensor, exact_boxes: bool = False
    ) -> torch.Tensor:
        """The calibrated verification of each box's best hypothesis after the coarse alignment: a cheap first look.

        The template match, the pose NMS and the coarse EdgeAlign with its verification are about a sixth of the
        cascade's time (the spins and the fine crops are the rest), so :meth:`PoseEstimator.identify
        <kspecpose.pipeline.PoseEstimator.identify>` screens every known object in a box with it and runs the
        whole cascade only for the best few.

        Args:
            image: (B, 3, H, W); K: (B, 3, 3); box: (B, 4); obj_ids: (B,) long; exact_boxes (as :meth:`__call__`).

        Returns:
            (B,) score in [0, 1].
        """
        ids = torch.as_tensor(obj_ids, dtype=torch.long).reshape(-1).cpu()
        with self.memo.active():
            return torch.cat([self._start(*self._rows(c, image, K, box), ids[c], exact_boxes, self.settings).best_scores()
                              for c in self._chunks(box.shape[0])])

    @torch.no_grad()
    def __call__(
        self, image: torch.Tensor, K: torch.Tensor, box: torch.Tensor, obj_ids: torch.Tensor, exact_boxes: bool = False,
        second_look: bool = True,
    ) -> CascadeResult:
        """Poses of B objects given their boxes.

        Args:
            image: (B, 3, H, W) float RGB in [0, 1] (the same image repeated for several boxes is fine).
            K: (B, 3, 3) intrinsics; box: (B, 4) tight boxes; obj_ids: (B,) long.
            exact_boxes: the boxes are the parts' exact visible boxes (ground truth): the templates are placed in them
                as given. False (a detector's boxes, a few % off in centre and size): the template match also tries
                the placements of ``MatchSettings.search_shift`` / ``search_scale``, and :meth:`second_look` follows.
            second_look: False leaves :meth:`second_look` out (the identity compares parts on the box as given: a
                second search from each candidate's own box would let a wrong part fit the box to itself).
        """
        ids = torch.as_tensor(obj_ids, dtype=torch.long).reshape(-1).cpu()
        KORNIA_CHECK(ids.numel() == box.shape[0], f"TemplateCascade: {ids.numel()} ids for {box.shape[0]} boxes")
        parts = []
        with self.memo.active():
            # At most max_boxes boxes at a time: the cascade's memory grows with its batch, its speed hardly does.
            for c in self._chunks(box.shape[0]):
                rows = self._rows(c, image, K, box)
                res = self._run(*rows, ids[c], exact_boxes)
                parts.append(self._look_again(res, *rows, ids[c], exact_boxes) if second_look else res)
        return parts[0] if len(parts) == 1 else concat_results(parts, self.stage_names())

    def stage_names(self) -> list[str]:
        """Every stage a run can record, in order (a batch skips the turns, tilts or spins where no part of it has them)."""
        st = self.settings
        return ["template", f"edge_align@{st.coarse_crop}", "turns", "tilts", "spins", *(f"edge_align@{s}" for s in st.crop_sizes)]

    def _chunks(self, B: int) -> list[torch.Tensor]:
        # Box indices (CPU) of each batch the cascade runs: B split evenly into batches of at most max_boxes.
        n = int(self.settings.max_boxes)
        return [torch.arange(B)] if n <= 0 or B <= n else list(torch.arange(B).tensor_split(-(-B // n)))

    @staticmethod
    def _rows(c: torch.Tensor, image: torch.Tensor, K: torch.Tensor, box: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        # The image, K and box rows of one batch; the whole batch as given (no copy) where it is one.
        if c.numel() == box.shape[0]:
            return image, K, box

        def rows(x: torch.Tensor) -> torch.Tensor:
            # One image repeated for every box (an expanded view) stays a view: slicing it copies nothing.
            if x.shape[0] > 0 and x.stride(0) == 0:
                return x[: c.numel()]
            return x[c.to(x.device)]

        return rows(image), rows(K), box[c.to(box.device)]

    def look_again(
        self, res: CascadeResult, image: torch.Tensor, K: torch.Tensor, box: torch.Tensor, obj_ids: torch.Tensor, exact_boxes: bool
    ) -> CascadeResult:
        """The doubtful answers of a first run searched for again: from their own box (a detector's box only,
        :meth:`second_look`), then with a wider hypothesis set (``CascadeSettings.retry_below``,
        :func:`kspecpose.coarse.second_look.wider_look`); ``res`` is updated and returned."""
        ids = torch.as_tensor(obj_ids, dtype=torch.long).reshape(-1).cpu()
        chunks = self._chunks(box.shape[0])
        with self.memo.active():  # called after an identity's cascade too, whose crops these are
            if len(chunks) == 1:
                return self._look_again(res, image, K, box, ids, exact_boxes)
            for c in chunks:
                # Each batch's looks on a copy of its rows (its stage times from 0), written back into res.
                cr = c.to(res.R.device)
                sub = select_results(res, cr)
                sub.stage_s = [0.0] * len(res.stages)
                put_results(res, cr, self._look_again(sub, *self._rows(c, image, K, box), ids[c], exact_boxes))
            return res

    def _look_again(
        self, res: CascadeResult, image: torch.Tensor, K: torch.Tensor, box: torch.Tensor, obj_ids: torch.Tensor, exact_boxes: bool
    ) -> CascadeResult:
        # look_again over one batch.
        from kspecpose.coarse.second_look import wider_look

        if not exact_boxes:
            res = self.second_look(res, image, K, box, obj_ids)
        return wider_look(self, res, image, K, box, obj_ids, exact_boxes)

    def second_look(self, res: CascadeResult, image: torch.Tensor, K: torch.Tensor, box: torch.Tensor, obj_ids: torch.Tensor) -> CascadeResult:
        """Answers scored below ``CascadeSettings.rebox_below``, searched for again from the box of their projection, the
        better-verified kept (:func:`kspecpose.coarse.second_look.second_look`; ``res`` is updated and returned)."""
        from kspecpose.coarse.second_look import second_look

        return second_look(self, res, image, K, box, obj_ids)

    def _run(
        self, image: torch.Tensor, K: torch.Tensor, box: torch.Tensor, obj_ids: torch.Tensor, exact_boxes: bool,
        st: CascadeSettings | None = None, novel: bool = False,
    ) -> CascadeResult:
        st = st or self.settings
        return self._finish(self._start(image, K, box, obj_ids, exact_boxes, st, novel), image, K, box, st)

    def _start(
        self, image: torch.Tensor, K: torch.Tensor, box: torch.Tensor, obj_ids: torch.Tensor, exact_boxes: bool,
        st: CascadeSettings, novel: bool = False,
    ) -> _Search:
        # The template hypotheses of each box, aligned at the coarse crop and verified: the first half of a run.
        clock = time.perf_counter()
        B = box.shape[0]
        ids = torch.as_tensor(obj_ids, dtype=torch.long).reshape(-1).cpu()
        KORNIA_CHECK(ids.numel() == B, f"TemplateCascade: {ids.numel()} ids for {B} boxes")
        view = self.verifier.view(image, K, box, exact=exact_boxes, memo=self.memo)
        owner, R, t = self._hypotheses(image, K, box, ids, view, exact_boxes, st, novel)
        first = torch.tensor([int((owner == b).nonzero()[0]) for b in range(B)])
        s = _Search(ids, view, owner, R, t, None, ["template"], [time.perf_counter() - clock], [R[first]], [t[first]],
                    torch.zeros(B, dtype=torch.long), time.perf_counter(), bool(exact_boxes))
        s.R, s.t = self._align(self.coarse, image, K, box, ids, R, t, owner, limit=False, exact=bool(exact_boxes))
        s.ver = self._verify(s, s.R, s.t, owner)
        self._record(s, f"edge_align@{st.coarse_crop}", s.ver, s.R, s.t, owner)
        return s

    def _verify(self, s: _Search, R: torch.Tensor, t: torch.Tensor, owner: torch.Tensor) -> Verification:
        s.n_verified.index_add_(0, owner, torch.ones_like(owner))
        return self.verifier(s.view, owner, s.ids[owner], R, t)

    def _record(self, s: _Search, name: str, ver: Verification, R: torch.Tensor, t: torch.Tensor, owner: torch.Tensor) -> None:
        best = self._best(ver, owner, len(s.ids))
        s.stages.append(name)
        s.stage_s.append(time.perf_counter() - s.clock)
        s.clock = time.perf_counter()
        s.R_iters.append(R[best])
        s.t_iters.append(t[best])

    def _finish(self, s: _Search, image: torch.Tensor, K: torch.Tensor, box: torch.Tensor, st: CascadeSettings) -> CascadeResult:
        # The second half of a run: keep the best few, their turns, tilts and spins, the fine crops, the verified answer.
        B, ids, view = len(s.ids), s.ids, s.view
        s.clock = time.perf_counter()

        def align(refiner: Any, R: torch.Tensor, t: torch.Tensor, owner: torch.Tensor, limit: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
            return self._align(refiner, image, K, box, ids, R, t, owner, limit, s.exact)

        owner, R, t, ver = s.owner, s.R, s.t, s.ver
        keep = self._choose(ver, owner, B, int(st.n_keep), R, t, ids[owner], view)
        owner, R, t, ver = owner[keep], R[keep], t[keep], ver.select(keep)

        def join(name: str, new: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None, aligned: bool) -> None:
            # New hypotheses (aligned at the coarse crop first, or not) verified beside the kept ones, then the best few.
            nonlocal owner, R, t, ver
            if new is None:
                return
            n_R, n_t = align(self.coarse, new[1], new[2], new[0], limit=False) if aligned else (new[1], new[2])
            ver = Verification.cat([ver, self._verify(s, n_R, n_t, new[0])])
            owner, R, t = torch.cat([owner, new[0]]), torch.cat([R, n_R]), torch.cat([t, n_t])
            self._record(s, name, ver, R, t, owner)
            keep = self._choose(ver, owner, B, int(st.n_keep), R, t, ids[owner], view)
            owner, R, t, ver = owner[keep], R[keep], t[keep], ver.select(keep)

        # The look-alike turns of the kept hypotheses, aligned like them; a rod's tilts out of the image plane at the
        # depth that keeps its length, aligned alike; spins about the near-symmetry axis (verified as they are: a
        # spin of a near-symmetric part moves few edges). After each, the best few of all.
        join("turns", self._turned(R, t, owner, ids), aligned=True)
        join("tilts", self._tilted(R, t, owner, ids, st), aligned=True)
        join("spins", self._spun(R, t, owner, ids, st), aligned=False)
        # Fine alignment at rising crop sizes; the last verification picks the answer.
        for size, refiner in zip(st.crop_sizes, self.fine):
            R_new, t_new = align(refiner, R, t, owner)
            ver_new = self._verify(s, R_new, t_new, owner)
            if st.fine_guard:
                # A finer alignment that verifies worse than its start (edges of a lit side pulling the outline in,
                # and the depth with it) is undone for that hypothesis.
                R, t, worse = keep_better(ver, ver_new, R, t, R_new, t_new)
                ver = Verification.where(worse, ver, ver_new)
            else:
                R, t, ver = R_new, t_new, ver_new
            self._record(s, f"edge_align@{size}", ver, R, t, owner)
        best = self._choose(ver, owner, B, 1, R, t, ids[owner], view) if int(st.duel_top) >= 2 else self._best(ver, owner, B)
        final = ver.select(best)
        return CascadeResult(
            R=R[best], t=t[best], score=final.score, verification=final,
            R_iters=torch.stack(s.R_iters), t_iters=torch.stack(s.t_iters), stages=s.stages, stage_s=s.stage_s,
            n_hypotheses=s.n_verified,
        )


__all__ = ["CascadeResult", "CascadeSettings", "TemplateCascade"]
