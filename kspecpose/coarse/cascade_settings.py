"""``CascadeSettings``: how the training-free cascade searches, apart from the cascade so that a config check or a
notebook reads the fields and their validation without building templates."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from kornia.core.check import KORNIA_CHECK

from kspecpose.coarse.templates import settings_from_dict


@dataclass(frozen=True)
class CascadeSettings:
    """How the training-free cascade searches (the template grid and the matching are the matcher's).

    Args:
        n_templates: template matches read per box before suppression.
        n_hypotheses: distinct hypotheses (pose NMS up to symmetry) refined per box.
        nms_deg: suppression radius of the pose NMS, degrees.
        n_keep: hypotheses kept after each verification.
        spin_step_deg: step of the spins about a near-symmetry axis (0 = no spins).
        max_spin_deviation: a part's axis counts as near-symmetric below this deviation (fraction of the
            diameter, :func:`~kspecpose.objects.near_symmetries`), for the spins and the turns.
        turn_orders: n-fold turns tried about the axes that are not near-continuous
            (:func:`~kspecpose.objects.near_symmetries` ``orders``); each kept hypothesis turned by the look-alike
            angles of every such axis is aligned at the coarse crop and verified beside it (() = none).
        tilt_deg: a rod-like part's kept hypotheses (after the turns) are also tried with the long axis turned this
            many degrees towards and away from the camera, at the depth that keeps its projected length
            (:func:`~kspecpose.coarse.hypotheses.tilt_poses`), aligned at the coarse crop and verified beside them
            (() = none; the wider look of ``retry_below`` tilts nothing). Seen from the side, a rod's outline gives its length and little of its depth: a farther,
            flatter pose fits where the lit side hides an outline, and no alignment tilts it back. Measured in
            docs/accuracy.md ("Session 28"): (15, 35) against (), GT boxes, the shaft's ADD-S@0.1d +3 / -0 on the
            built-in test split and +5 / -3 on a held-out one; (25,) +2 / -1, (15, 30, 45) +4 / -1.
        tilt_top: the best this many of each box's kept hypotheses are tilted.
        tilt_elongation: a part counts as rod-like when its extent along its main axis (the points' principal
            direction) is at least this many times its extent across.
        verify_templates: rank the ``n_templates`` matches by the verification instead of the matcher's chamfer score
            before the pose NMS (off by default: on a held-out split of the L-bracket it found 8 poses and lost 4 of
            105, on the built-in calib split it lost 5 and found 4, at about 1.5x the time; docs/accuracy.md).
        coarse_crop: crop side of the first EdgeAlign; coarse_outer, coarse_steps: its schedule.
        crop_sizes: crop sides of the fine EdgeAlign stages, rising; fine_outer, fine_steps: their schedule.
        max_upsample: a box is aligned only in the crops at most this many times finer than its pixels in the
            image (the coarse crop always): the rising sizes stop at the image's own resolution.
        align_pad: the alignment crops are ``square_box(box, align_pad)``: one crop per box and stage, so the
            edge maps are computed once and shared by all the box's hypotheses.
        align_box_weight: with exact boxes, EdgeAlign's cost per px by which the box reaches past the pose's outline
            (``EdgeAlignRefiner(box_weight=...)``); 0: off.
        align_color_edges: EdgeAlign aligns to the crop's colour edges (``EdgeAlignRefiner(color_edges=True)``)
            instead of its grey-level edges.
        align_min_brightness: EdgeAlign brightens a crop darker than this at its bright end before Canny
            (``EdgeAlignRefiner(min_brightness=...)``, as ``verify.min_brightness``); 0: off.
        align_blur_reference: EdgeAlign raises a blurred crop's gradients as ``verify.blur_reference`` does
            (``EdgeAlignRefiner(blur_reference=...)``); 0: off.
        align_deblur_nsr: EdgeAlign deconvolves a crop with a round blur as ``verify.deblur_nsr`` does
            (``EdgeAlignRefiner(deblur_nsr=...)``); 0: off.
        duel_top: at each choice (the hypotheses kept after a stage, and the answer), the best ``duel_top`` distinct
            hypotheses per box by verification are re-ranked by :func:`~kspecpose.coarse.duel.duel_scores`, on
            the edges where they differ (0, the default: by the verification alone; measured in docs/accuracy.md,
            no gain on a 304-instance split).
        fine_guard: a fine alignment that does not verify better than its start is undone for that hypothesis (off by
            default: no gain on the same split).
        identify_top: :meth:`PoseEstimator.identify <kspecpose.pipeline.PoseEstimator.identify>` runs the whole
            cascade for this many objects per box, the best by :meth:`TemplateCascade.coarse_scores`; 0 = every
            known object. With a detector that labels its boxes with probabilities (``Detections.label_scores``),
            the candidates are its best ``identify_top`` labels instead.
        label_trust: a detector label whose probability is at least this is taken as it is; a box below it is
            identified by verifying the detector's best ``identify_top`` labels (1.0: verify every box; 0.0:
            trust every label).
        rebox_below: with boxes that are not exact (a detector's), an answer whose calibrated score is below this is
            searched for again from the box of its own projection (:meth:`TemplateCascade.answer_boxes`), and the
            better-verified of the two answers is kept (0: never). A box a few % off starts the templates off in depth
            and centre; a first answer near the part gives a better box. Chosen on a held-out L-bracket split
            (docs/accuracy.md): 0.8 searches about a third of the detector's boxes twice.
        unsearched_hypotheses: with boxes that are not exact (a detector's), this many more distinct hypotheses per
            box from the templates placed in the box as given, beside the ``n_hypotheses`` of the placement search
            (``MatchSettings.search_shift`` / ``search_scale``), all aligned and verified alike (0: none). The search
            rescues a box a few % off and gives the wrong templates room in a good box; with both kinds of start the
            verification chooses. Measured on the L-bracket (docs/accuracy.md, detector section, session 22): 6 (as
            many as the searched) posed 24 more of 485 found boxes right and 10 fewer, at about 10 % more time, but end
            to end on the test split ADD-S@0.1d fell 62.6 -> 60.9 % while ADD and MSSD rose 1.4 and 2.1 points (on
            the held-out split all three rose 0.8-1.6). On the built-in parts (session 23) the poses under any id did
            not change (65.1 -> 65.2 %) at 1.2x the time, so it is off by default.
        retry_below: an answer whose calibrated score is below this (after the second look, for a detector's box) is
            searched for once more in the same box (:func:`kspecpose.coarse.second_look.wider_look`; 0: never):
            ``retry_templates`` template matches (at least ``n_templates``) give ``retry_hypotheses`` distinct
            hypotheses that the first run did not try, and the better-verified answer is kept. A low score mostly
            means the right pose was never among the hypotheses: from GT boxes, in 44 of the L-bracket's 67 misses the
            true pose verifies better than the answer. Measured in docs/accuracy.md ("Session 25"): with 0.8 (the
            default since session 25), GT boxes, ADD-S@0.1d +3.6 points on the L-bracket and on a held-out split of it
            and +2.1 on the built-in parts, at about 1.4x the time without it (0.95-1.01 s per object on the
            2-core CPU, at the 1.0 s target: the verification and the alignment were made faster first). 0 gives
            the time back.
        retry_templates, retry_hypotheses: the wider hypothesis set of ``retry_below``.
        retry_taken_deg: a match counts as new when it is more than this from each of the first run's hypotheses (up
            to symmetry); the new ones are still ``nms_deg`` apart. 10 rather than the NMS's 25: a better-placed
            template near a tried hypothesis comes back in (held-out L-bracket split, paired: +16 / -4 against +9 / -4).
        retry_margin: the retry goes on past its coarse stage (to the turns, spins and fine crops, about two thirds of
            its time) only for a box whose best new hypothesis there scores at least the answer's score minus this
            (1: always).
        reidentify_below: with a detector's labels, a box whose answer under the label(s) it was verified as scores
            below this is also run as the other known objects (the best ``identify_top`` by the coarse stage), and
            the better-verified answer is kept (:mod:`kspecpose.reidentify`; 0: never). A detector sure of a wrong
            label otherwise poses the part as another part.
        max_boxes: the cascade poses at most this many boxes at a time (0: all at once). Its memory grows by about
            60 MB per box and its speed hardly with the batch (BENCHMARKS.md, "Session 36"); the identity runs each
            box as two parts, so a busy bench of 99 detector boxes took 13 GB at once.
    """

    n_templates: int = 40
    n_hypotheses: int = 6
    nms_deg: float = 25.0
    n_keep: int = 2
    spin_step_deg: float = 20.0
    max_spin_deviation: float = 0.15
    turn_orders: tuple[int, ...] = (2, 3, 4, 6)
    tilt_deg: tuple[float, ...] = (15.0, 35.0)
    tilt_top: int = 2
    tilt_elongation: float = 2.0
    verify_templates: bool = False
    coarse_crop: int = 96
    coarse_outer: int = 2
    coarse_steps: int = 20
    crop_sizes: tuple[int, ...] = (160, 256)
    fine_outer: int = 2
    fine_steps: int = 15
    align_pad: float = 1.5
    max_upsample: float = 2.5
    align_box_weight: float = 0.3
    align_color_edges: bool = False
    align_min_brightness: float = 0.7
    align_blur_reference: float = 0.5
    align_deblur_nsr: float = 0.0
    duel_top: int = 0
    fine_guard: bool = False
    identify_top: int = 2
    label_trust: float = 0.6
    rebox_below: float = 0.8
    unsearched_hypotheses: int = 0
    retry_below: float = 0.8
    retry_templates: int = 80
    retry_hypotheses: int = 6
    retry_margin: float = 0.05
    retry_taken_deg: float = 10.0
    reidentify_below: float = 0.0
    max_boxes: int = 8

    def __post_init__(self) -> None:
        KORNIA_CHECK(int(self.n_templates) >= 1 and int(self.n_hypotheses) >= 1 and int(self.n_keep) >= 1,
                     "CascadeSettings: n_templates, n_hypotheses and n_keep must be >= 1")
        KORNIA_CHECK(int(self.duel_top) >= 0, f"CascadeSettings.duel_top must be >= 0, got {self.duel_top}")
        KORNIA_CHECK(int(self.identify_top) >= 0, f"CascadeSettings.identify_top must be >= 0, got {self.identify_top}")
        KORNIA_CHECK(0.0 <= float(self.label_trust) <= 1.0, f"CascadeSettings.label_trust must be in [0, 1], got {self.label_trust}")
        KORNIA_CHECK(float(self.rebox_below) >= 0.0, f"CascadeSettings.rebox_below must be >= 0, got {self.rebox_below}")
        KORNIA_CHECK(int(self.unsearched_hypotheses) >= 0,
                     f"CascadeSettings.unsearched_hypotheses must be >= 0, got {self.unsearched_hypotheses}")
        KORNIA_CHECK(0.0 <= float(self.retry_below) <= 1.0, f"CascadeSettings.retry_below must be in [0, 1], got {self.retry_below}")
        KORNIA_CHECK(int(self.retry_templates) >= 1 and int(self.retry_hypotheses) >= 1,
                     f"CascadeSettings: retry_templates and retry_hypotheses must be >= 1, got {self.retry_templates}, {self.retry_hypotheses}")
        KORNIA_CHECK(float(self.retry_taken_deg) >= 0.0, f"CascadeSettings.retry_taken_deg must be >= 0, got {self.retry_taken_deg}")
        KORNIA_CHECK(0.0 <= float(self.retry_margin) <= 1.0, f"CascadeSettings.retry_margin must be in [0, 1], got {self.retry_margin}")
        KORNIA_CHECK(0.0 <= float(self.reidentify_below) <= 1.0,
                     f"CascadeSettings.reidentify_below must be in [0, 1], got {self.reidentify_below}")
        KORNIA_CHECK(int(self.max_boxes) >= 0, f"CascadeSettings.max_boxes must be >= 0, got {self.max_boxes}")
        KORNIA_CHECK(float(self.spin_step_deg) >= 0, f"CascadeSettings.spin_step_deg must be >= 0, got {self.spin_step_deg}")
        KORNIA_CHECK(all(0.0 < float(a) < 90.0 for a in self.tilt_deg),
                     f"CascadeSettings.tilt_deg must be angles in (0, 90) deg, got {self.tilt_deg}")
        KORNIA_CHECK(int(self.tilt_top) >= 1, f"CascadeSettings.tilt_top must be >= 1, got {self.tilt_top}")
        KORNIA_CHECK(float(self.tilt_elongation) >= 1.0, f"CascadeSettings.tilt_elongation must be >= 1, got {self.tilt_elongation}")
        KORNIA_CHECK(all(int(s) >= 16 for s in self.crop_sizes) and int(self.coarse_crop) >= 16,
                     f"CascadeSettings: crop sizes must be >= 16 px, got {self.coarse_crop}, {self.crop_sizes}")

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "CascadeSettings":
        return settings_from_dict(cls, d)


__all__ = ["CascadeSettings"]
