"""``PoseEstimator``: the whole cascade (detect -> crop -> rough -> N refiner iterations [-> edge alignment])."""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from kornia.core.check import KORNIA_CHECK

from kspecpose.box_identity import BoxIdentity
from kspecpose.estimates import Identity, PoseEstimate, known_label_probs
from kspecpose.estimator_inputs import PoseEstimatorInputError, distortion_to_tensor, image_to_tensor, intrinsics_to_tensor
from kspecpose.occlusion import HIDDEN_BELOW, OcclusionCheck
from kspecpose.geometry import crop_and_resize, square_box
from kspecpose.known_counts import check_counts, fit_counts, runner_up_estimates
from kspecpose.models.detector import detect_images
from kspecpose.refine.refiner import refine_in_boxes

__all__ = [
    "Identity",
    "PoseEstimate",
    "PoseEstimator",
    "PoseEstimatorInputError",
    "image_to_tensor",
    "intrinsics_to_tensor",
    "known_label_probs",
]

log = logging.getLogger(__name__)


def _resolve_objects(objects: Any) -> dict[int, Any] | None:
    """:func:`~kspecpose.data.scenes.resolve_models`, except that ``None`` stays ``None`` (the checkpoints then say
    which objects they were trained on)."""
    from kspecpose.data.scenes import resolve_models

    return None if objects is None else resolve_models(objects)


class PoseEstimator(BoxIdentity):
    """The full cascade on one RGB image: detect, crop, rough pose, iterative refinement.

    Args:
        objects: ``obj_id -> ObjectModel``, built-in names or ids, mesh files, or a BOP models folder (as
            :meth:`from_checkpoints` takes them).
        detector: a ``DetectorModule`` (or any object with ``detect(images) -> list[Detections]``); ``None``
            means boxes must be given to :meth:`estimate`.
        rough: a ``RoughPoseModule``; ``'template'`` or a :class:`~kspecpose.coarse.TemplateCascade` for the
            training-free pose (template hypotheses -> batched edge alignment at rising crop sizes -> spins
            about a near-symmetry axis -> verification; no trained network); or a ``TemplateMatcher``
            (its top template only).
            With a class-agnostic detector (``detector.class_agnostic``), every box is first identified by running
            the training-free cascade of every known object in it and keeping the best-verified one
            (:meth:`identify`); the rough stage then takes that id (the ``'template'`` path reuses the winner's pose).
        template: settings of the ``'template'`` cascade: ``{"cascade": CascadeSettings fields,
            "verify": VerifySettings fields, "match": MatchSettings fields, "templates": TemplateSettings
            fields}`` (any subset; the defaults are the measured-best ones, ``conf/template/default.yaml``). The
            ``"verify"`` settings score every path's poses, a learned rough stage's too: e.g.
            ``{"verify": {"working_range": (150, 700)}}`` voids a pose whose depth lies outside the camera's
            working distance (``PoseEstimate.score`` 0), and the template path then tries that box as the other parts.
        guard: keep the pose before the refiner(s) where the verification does not score the refined one higher (a
            refiner then never returns a pose that explains the image worse than its start, and a tie keeps the start);
            False returns the refined pose.
        refiner: a :class:`~kspecpose.refine.Refiner` (its net already loaded), or ``None`` to stop at the rough pose.
        edge_refiner: an :class:`~kspecpose.refine.EdgeAlignRefiner` run after the refiner (or alone), or
            ``'edge_align'`` for one built here on the objects.
        score_threshold: detections below it are dropped.
        hidden_below: a pose less than this share of whose silhouette lies in front of the image's other poses is
            dropped (:class:`~kspecpose.occlusion.OcclusionCheck`: a box found twice, whole and in pieces, gives a
            piece posed behind the whole; only a pose nearer by half a diameter and verified at most 0.1 lower hides
            another); 0 keeps every pose. ``PoseEstimate.visible_fraction`` reports the share.
        device: where the nets run (default: CUDA when available, else CPU).

    Convention:
        Poses are object-to-camera, mm; ``K`` is the image's OpenCV intrinsics. They are the poses of each mesh's
        own frame, wherever its origin lies. Where every pose stage is built here (``rough='template'``, no learned
        refiner), a mesh whose origin lies away from the part (CAD in assembly coordinates) is posed internally
        re-centred on its bounding box (:attr:`stage_objects`, :meth:`ObjectModel.centered`), since the
        templates' depth and the alignment's rotations are about the origin, and its poses come back in its frame.
    """

    def __init__(
        self,
        objects: Mapping[int, Any],
        detector: Any | None = None,
        rough: Any = None,
        refiner: Any | None = None,
        edge_refiner: Any | None = None,
        score_threshold: float = 0.5,
        device: str | torch.device | None = None,
        template: Mapping[str, Any] | None = None,
        guard: bool = True,
        hidden_below: float = HIDDEN_BELOW,
    ) -> None:
        KORNIA_CHECK(rough is not None, "PoseEstimator: a rough stage (RoughPoseModule or 'template') is required")
        self.device = torch.device(device) if device is not None else torch.device("cuda" if torch.cuda.is_available() else "cpu")
        self.objects = _resolve_objects(objects) or {}
        KORNIA_CHECK(bool(self.objects), "PoseEstimator: no objects given")
        # The frames the stages pose in: see the class's Convention.
        builds_stages = isinstance(rough, str) and refiner is None and (edge_refiner is None or isinstance(edge_refiner, str))
        self._centres = _far_origins(self.objects) if builds_stages else {}
        if not builds_stages:
            for k, c in _far_origins(self.objects).items():
                if float(c.norm()) > 0.25 * float(self.objects[k].diameter):
                    # Learned stages pose each mesh about its origin, as they were trained; they cannot be re-centred here.
                    log.warning("object %d: its mesh origin lies %.0f mm from the part's centre (diameter %.0f mm); the learned "
                                "stages pose about the origin, which costs accuracy: re-centre the mesh (ObjectModel.centered) "
                                "before training, or pose it with rough='template'", k, float(c.norm()), float(self.objects[k].diameter))
        self.stage_objects = {k: (m.centered() if k in self._centres else m) for k, m in self.objects.items()}
        self.detector = detector.to(self.device).eval() if isinstance(detector, torch.nn.Module) else detector
        from kspecpose.coarse import PoseVerifier, TemplateCascade, TemplateMatcher

        if isinstance(rough, str):
            KORNIA_CHECK(rough == "template", f"rough: expected a RoughPoseModule, a TemplateMatcher or 'template', got {rough!r}")
            tc = dict(template or {})
            unknown = sorted(set(tc) - {"cascade", "verify", "match", "templates"})
            KORNIA_CHECK(not unknown, f"template: unknown group(s) {unknown}; expected cascade, verify, match, templates")
            matcher = TemplateMatcher(self.stage_objects, settings=tc.get("templates"), match_settings=tc.get("match"))
            rough = TemplateCascade(self.stage_objects, matcher, settings=tc.get("cascade"), verify=tc.get("verify"))
        elif isinstance(rough, TemplateMatcher) and refiner is None and edge_refiner is None:
            # A template alone is only bin-accurate: the bare matcher path ends with edge alignment.
            from kspecpose.refine import EdgeAlignRefiner

            edge_refiner = EdgeAlignRefiner(self.objects)
        if isinstance(edge_refiner, str):
            KORNIA_CHECK(edge_refiner == "edge_align", f"edge_refiner: expected an EdgeAlignRefiner or 'edge_align', got {edge_refiner!r}")
            from kspecpose.refine import EdgeAlignRefiner

            edge_refiner = EdgeAlignRefiner(self.stage_objects)
        # One verification for every path: the template group's settings (a working range too) score a learned pose.
        self.verifier = rough.verifier if isinstance(rough, TemplateCascade) else PoseVerifier(self.objects, dict(template or {}).get("verify"))
        self.rough = rough.to(self.device).eval() if isinstance(rough, torch.nn.Module) else rough
        self.refiner = refiner
        if refiner is not None and isinstance(getattr(refiner, "net", None), torch.nn.Module):
            refiner.net.to(self.device).eval()
        self.edge_refiner = edge_refiner
        self.score_threshold = float(score_threshold)
        self.guard = bool(guard)
        # 0 turns the check off; any other value goes through OcclusionCheck's range check (a negative share is refused).
        self.occlusion = OcclusionCheck(hidden_below) if float(hidden_below) != 0 else None
        self.class_agnostic = bool(getattr(detector, "class_agnostic", False))
        self._template = template
        self._identifier: Any = rough if isinstance(rough, TemplateCascade) else None

    # ------------------------------------------------------------------ loading
    @classmethod
    def from_checkpoints(
        cls,
        detector: str | Path | None = None,
        rough: str | Path | None = None,
        refiner: str | Path | None = None,
        objects: Any = None,
        n_iter: int | None = None,
        edge_align: bool = False,
        render_backend: str = "torch",
        device: str | torch.device | None = None,
        score_threshold: float | None = None,
        template: Mapping[str, Any] | None = None,
        identifier: str | Path | None = None,
        detector_inference: Mapping[str, Any] | None = None,
        hidden_below: float = HIDDEN_BELOW,
        box_refiner: str | Path | None = None,
    ) -> "PoseEstimator":
        """Build the cascade from stage checkpoints written by ``python train.py stage=S checkpoint_dir=DIR``.

        Args:
            detector, rough, refiner: ``.ckpt`` paths (``rough='template'`` for the training-free coarse stage;
                ``refiner=None`` stops at the rough pose).
            objects: ``obj_id -> ObjectModel``, built-in names, mesh files or a BOP models folder; default: the
                objects the checkpoints were trained on (built-in parts; others must be given), or all five
                built-in parts for checkpoints that do not record them.
            n_iter: refiner iterations (default: the checkpoint's test setting).
            edge_align: run :class:`~kspecpose.refine.EdgeAlignRefiner` after the refiner.
            score_threshold: detections below it are dropped; ``None``: the detector checkpoint's own
                (``model.score_threshold`` of its training config, chosen per recipe on a calibration split), 0.5
                without a detector.
            template: settings of the training-free cascade, and the verification of every path (see :class:`PoseEstimator`).
            identifier: an ``identify.ckpt`` (``python train.py stage=identify``): the box classifier that labels the
                detector's boxes (:class:`~kspecpose.models.part_classifier.IdentifiedDetector`) in place of the
                detector's own labels.
            detector_inference: how a CenterNet detector runs at test time
                (:meth:`~kspecpose.models.centernet.CenterNet.set_inference`: ``test_scales``, ``box_voting``,
                ``vote_iou``, ``test_flip``, ``nms_thresh``), in place of its checkpoint's settings.
            hidden_below: poses hidden behind the image's other poses are dropped (see :class:`PoseEstimator`).
            box_refiner: a ``box_refine.ckpt`` (``python train.py stage=box_refine``): the box refiner that reads each of the
                detector's boxes again at the image's own resolution
                (:class:`~kspecpose.models.box_refiner.RefinedBoxDetector`), before the box classifier labels them.

        Raises:
            ObjectSetMismatchError: ``objects`` holds an object a checkpoint was not trained on, or one with a
                different mesh or symmetries (the message names the checkpoint and the objects).
        """
        from kspecpose.lit.checkpoint_objects import checkpoint_models

        ckpts = [p for p in (detector, box_refiner, identifier, None if str(rough) == "template" else rough, refiner) if p is not None]
        models = checkpoint_models(ckpts, _resolve_objects(objects))
        map_location = torch.device("cpu")
        det = None
        if detector is not None:
            from kspecpose.lit import DetectorModule

            det = DetectorModule.load_from_checkpoint(_existing(detector, "detector"), map_location=map_location, objects=models)
            if detector_inference:
                KORNIA_CHECK(hasattr(det.net, "set_inference"),
                             f"from_checkpoints: detector_inference is for a CenterNet detector; {detector} holds a {type(det.net).__name__}")
                det.net.set_inference(**dict(detector_inference))
        if score_threshold is None:
            score_threshold = float(det.hparams.score_threshold) if det is not None else 0.5
        if box_refiner is not None:
            KORNIA_CHECK(det is not None, "from_checkpoints: box_refiner refines a detector's boxes; give the detector too")
            from kspecpose.lit import BoxRefinerModule
            from kspecpose.models.box_refiner import RefinedBoxDetector

            refiner_module = BoxRefinerModule.load_from_checkpoint(_existing(box_refiner, "box_refiner"), map_location=map_location, objects=models)
            # Boxes below the estimator's threshold are dropped after detection: they are not read again.
            det = RefinedBoxDetector(det, refiner_module.net, min_score=score_threshold)
        if identifier is not None:
            KORNIA_CHECK(det is not None, "from_checkpoints: identifier labels a detector's boxes; give the detector too")
            from kspecpose.lit import IdentityModule
            from kspecpose.models.part_classifier import IdentifiedDetector

            ident = IdentityModule.load_from_checkpoint(_existing(identifier, "identifier"), map_location=map_location, objects=models)
            det = IdentifiedDetector(det, ident.net)
        if rough is None:
            raise PoseEstimatorInputError("rough: give a rough.ckpt path or 'template'")
        if str(rough) == "template":
            rough_stage: Any = "template"
        else:
            from kspecpose.lit import RoughPoseModule

            rough_stage = RoughPoseModule.load_from_checkpoint(_existing(rough, "rough"), map_location=map_location, objects=models)
        ref = None
        if refiner is not None:
            from kspecpose.lit import RefinerModule

            module = RefinerModule.load_from_checkpoint(_existing(refiner, "refiner"), map_location=map_location, objects=models)
            ref = module.make_refiner(n_iter=n_iter, render_backend=render_backend)
        return cls(
            models, detector=det, rough=rough_stage, refiner=ref, edge_refiner="edge_align" if edge_align else None, device=device,
            score_threshold=score_threshold, template=template, hidden_below=hidden_below,
        )

    @classmethod
    def from_checkpoint_dir(cls, checkpoint_dir: str | Path, objects: Any = None, **kwargs: Any) -> "PoseEstimator":
        """``DIR/detect.ckpt``, ``DIR/rough.ckpt`` and ``DIR/refine.ckpt`` (the last two optional if absent), with
        ``DIR/box_refine.ckpt`` and ``DIR/identify.ckpt`` beside the detector where they exist."""
        d = Path(checkpoint_dir)
        if not d.is_dir():
            raise PoseEstimatorInputError(f"checkpoint dir {d} not found")
        det = d / "detect.ckpt"
        ident = d / "identify.ckpt"
        box_ref = d / "box_refine.ckpt"
        rough = kwargs.pop("rough", None) or d / "rough.ckpt"
        ref = d / "refine.ckpt"
        if not ref.is_file():
            log.warning("%s not found: the cascade stops at the rough pose (no refiner)", ref)
        return cls.from_checkpoints(
            detector=det if det.is_file() else None,
            identifier=ident if det.is_file() and ident.is_file() and "identifier" not in kwargs else kwargs.pop("identifier", None),
            box_refiner=box_ref if det.is_file() and box_ref.is_file() and "box_refiner" not in kwargs else kwargs.pop("box_refiner", None),
            rough=rough,
            refiner=ref if ref.is_file() else None,
            objects=objects,
            **kwargs,
        )

    # ---------------------------------------------------------------- inference
    @torch.no_grad()
    def detect(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(3, H, W) -> boxes (N, 4), scores (N,), obj_ids (N,) above the score threshold, known objects only
        (obj_id -1 for a class-agnostic detector's boxes: :meth:`identify` tells which)."""
        b, s, ids, _ = self._detections(image)
        return b, s, ids

    def _detections(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """:meth:`detect` and each box's probabilities over the known objects (N, M; columns in sorted obj_id
        order), or ``None`` when the detector gives none."""
        if self.detector is None:
            raise PoseEstimatorInputError("no detector: pass boxes= to estimate() or build the estimator with a detector")
        # The estimator's threshold decides: a DetectorModule would otherwise first cut at its own default, and a
        # lower estimator threshold (evaluate score_threshold=...) would never see the boxes between the two.
        det = detect_images(self.detector, [image.to(self.device)], 0.0)[0]
        # A box clipped to nothing at the image border (an untrained net's) holds no part to pose.
        keep = (det.scores >= self.score_threshold) & ((det.boxes[:, 2:] - det.boxes[:, :2]) >= 1.0).all(dim=1)
        if self.class_agnostic:  # labels say "part"; identify() tells which
            return det.boxes[keep].float(), det.scores[keep].float(), torch.full_like(det.labels[keep].long(), -1), None
        probs = None
        labels = det.labels.long()
        label_scores = getattr(det, "label_scores", None)
        if label_scores is not None:
            probs, labels, has_known = known_label_probs(label_scores, sorted(self.objects))
            keep = keep & has_known
        known = torch.tensor([int(i) in self.objects for i in labels.tolist()], dtype=torch.bool, device=labels.device)
        keep = keep & known
        return det.boxes[keep].float(), det.scores[keep].float(), labels[keep], None if probs is None else probs[keep]

    @torch.no_grad()
    def rough_poses(
        self, image: torch.Tensor, K: torch.Tensor, boxes: torch.Tensor, obj_ids: torch.Tensor, exact_boxes: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Rough poses (N, 3, 3), (N, 3) for N boxes in one image (``exact_boxes`` as :meth:`estimate`), of each
        mesh's own frame."""
        N = boxes.shape[0]
        Kb = K[None].expand(N, 3, 3).to(self.device)
        from kspecpose.coarse import TemplateCascade

        if isinstance(self.rough, TemplateCascade):
            res = self.rough(image[None].expand(N, -1, -1, -1).to(self.device), Kb, boxes.to(self.device), obj_ids.to(self.device),
                             exact_boxes=exact_boxes)
            return res.R, self._model_frame_t(obj_ids, res.R, res.t)
        if not isinstance(self.rough, torch.nn.Module):
            # A TemplateMatcher: the best template per box.
            imgs = image[None].expand(N, -1, -1, -1).to(self.device)
            res = self.rough.match(imgs, boxes.to(self.device), Kb, obj_ids.to(self.device), k=1, search=not exact_boxes)
            return res.R[:, 0], res.t[:, 0]
        hp = self.rough.hparams
        crop_box = square_box(boxes.to(self.device), float(hp.crop_pad))
        crops = crop_and_resize(image[None].expand(N, -1, -1, -1).to(self.device), crop_box, int(hp.crop_size))
        out = self.rough(crops)
        return self.rough.decode(out, crop_box, Kb, obj_ids.to(self.device))

    def _model_frame_t(self, obj_ids: torch.Tensor, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """Translations (..., 3) of poses of :attr:`stage_objects` as poses of the objects' own frames: ``t - R c``."""
        if not self._centres:
            return t
        c = torch.stack([self._centres.get(int(i), torch.zeros(3, dtype=torch.float64)) for i in obj_ids.reshape(-1).tolist()])
        c = c.reshape(*obj_ids.shape, 3).to(R)
        return t - (R @ c[..., None])[..., 0]

    def _identity_in_model_frames(self, identity: Identity) -> Identity:
        if not self._centres:
            return identity
        import dataclasses

        def move(res: Any, ids: torch.Tensor) -> Any:
            if res is None:
                return None
            return dataclasses.replace(res, t=self._model_frame_t(ids.cpu(), res.R, res.t),
                                       t_iters=self._model_frame_t(ids.cpu()[None].expand(res.R_iters.shape[0], -1), res.R_iters, res.t_iters))

        # A box without a runner-up repeats the winner's pose in runner_up_result: it moves with the winner's id.
        alt_ids = torch.where(identity.runner_up_ids >= 0, identity.runner_up_ids, identity.obj_ids)
        return dataclasses.replace(identity, result=move(identity.result, identity.obj_ids),
                                   runner_up_result=move(identity.runner_up_result, alt_ids))

    def _to_model_frame(self, e: PoseEstimate) -> PoseEstimate:
        if int(e.obj_id) not in self._centres:
            return e
        e.t = self._model_frame_t(torch.tensor(int(e.obj_id)), e.R, e.t)
        if e.R_iters.numel():
            e.t_iters = self._model_frame_t(torch.full(e.R_iters.shape[:1], int(e.obj_id)), e.R_iters, e.t_iters)
        return e

    @torch.no_grad()
    def estimate(
        self,
        image: Any,
        K: Any,
        boxes: Any | None = None,
        obj_ids: Sequence[int] | torch.Tensor | None = None,
        scores: Sequence[float] | torch.Tensor | None = None,
        exact_boxes: bool = False,
        dist: Sequence[float] | torch.Tensor | None = None,
        counts: Mapping[int, int] | None = None,
    ) -> list[PoseEstimate]:
        """Poses of the objects in one image.

        Args:
            image: ``H x W x 3`` uint8 array, or a ``(3, H, W)`` tensor (uint8, or float in [0, 1]).
            K: (3, 3) intrinsics.
            boxes: optional (N, 4) external boxes ``(x1, y1, x2, y2)`` (from your own detector); then
                ``obj_ids`` (N,) is required and the detector is skipped.
            obj_ids, scores: the external boxes' object ids and scores.
            exact_boxes: the external boxes are the parts' exact visible boxes (ground truth, as ``kspecpose evaluate
                boxes=gt``): the template stage places its templates in them as given. False (the default, and always
                for the detector's own boxes): it also searches a few % of shift and scale around each box.
            dist: the lens's OpenCV distortion coefficients ``(k1, k2, p1, p2[, k3, ...])`` (4, 5, 8, 12 or 14, as
                ``cv2.calibrateCamera`` gives them), or ``None`` for an undistorted image. The image is undistorted with
                ``K`` kept before anything else (:func:`kspecpose.geometry.distortion.undistort_image`), and external
                ``boxes`` (in the photo's pixels) with it; the poses are the camera's, and the estimates' boxes are
                those of the undistorted image, where the poses project with ``K`` alone.
            counts: the image's known contents, ``{obj_id: number of instances}`` (BOP19's test targets; a kitting
                tray's bill of materials), for the detector's boxes: every box is verified as the counted objects only,
                and at most ``n`` poses of each come back, the surest first; a box one past its object's count takes
                its runner-up object's pose where that object has an instance left, else it returns no pose (a
                duplicate, a piece of a part, a false detection; :func:`~kspecpose.known_counts.fit_counts`).
                ``None``: each box named on its own, as any known object.

        Returns:
            one :class:`PoseEstimate` per detection (empty when nothing is detected).

        Raises:
            PoseEstimatorInputError: bad image or K, boxes without obj_ids, or counts that are not ``{known obj_id:
                n >= 0}`` or come with external boxes (which carry their own obj_ids).
        """
        estimates = self._estimate(image, K, boxes, obj_ids, scores, exact_boxes, dist, counts)
        return [self._to_model_frame(e) for e in estimates]

    def _estimate(self, image: Any, K: Any, boxes: Any, obj_ids: Any, scores: Any, exact_boxes: bool, dist: Any,
                  counts: Mapping[int, int] | None) -> list[PoseEstimate]:
        """:meth:`estimate` with the poses of :attr:`stage_objects`."""
        import time

        start = time.perf_counter()
        x = image_to_tensor(image)
        Km = intrinsics_to_tensor(K, x.shape[-2], x.shape[-1])
        if counts is not None:
            if boxes is not None:
                raise PoseEstimatorInputError("counts: apply to the detector's boxes; external boxes carry their own obj_ids")
            try:
                counts = check_counts(counts, self.objects)
            except ValueError as e:
                raise PoseEstimatorInputError(str(e)) from None
        if boxes is not None:
            b = torch.as_tensor(boxes, dtype=torch.float32).reshape(-1, 4)
            if obj_ids is None:
                raise PoseEstimatorInputError("boxes given without obj_ids: pass one object id per box")
            raw = torch.as_tensor(obj_ids).reshape(-1)
            if raw.is_floating_point() and not bool((raw == raw.round()).all()):
                raise PoseEstimatorInputError(f"obj_ids: expected integer object ids, got {raw.tolist()}")
            ids = raw.to(torch.long)
            if ids.numel() != b.shape[0]:
                raise PoseEstimatorInputError(f"obj_ids: {ids.numel()} ids for {b.shape[0]} boxes")
            unknown = sorted({int(i) for i in ids.tolist()} - set(self.objects))
            if unknown:
                raise PoseEstimatorInputError(f"obj_ids: unknown object ids {unknown}; known: {sorted(self.objects)}")
            if not bool(torch.isfinite(b).all()) or not bool(((b[:, 2] > b[:, 0]) & (b[:, 3] > b[:, 1])).all()):
                raise PoseEstimatorInputError("boxes: expected finite (x1, y1, x2, y2) with x2 > x1 and y2 > y1")
            s = torch.ones(b.shape[0]) if scores is None else torch.as_tensor(scores, dtype=torch.float32).reshape(-1)
            probs = None
            exact = bool(exact_boxes)
        if dist is not None:
            from kspecpose.geometry.distortion import undistort_boxes, undistort_image

            d = distortion_to_tensor(dist)[None]
            x = undistort_image(x[None], Km[None], d)[0].clamp(0.0, 1.0)
            if boxes is not None:
                b = undistort_boxes(b, Km[None].expand(b.shape[0], 3, 3), d.expand(b.shape[0], -1))
        if boxes is None:
            b, s, ids, probs = self._detections(x)
            exact = False
        if b.shape[0] == 0:
            return []
        from kspecpose.coarse import TemplateCascade, keep_better

        start_ver = None
        # The cascade's memo, open for this image: the identity's crops are the second looks' and the guard view's.
        memo = self.rough.memo if isinstance(self.rough, TemplateCascade) else None
        with memo.active() if memo is not None else contextlib.nullcontext():
            identity = self._identify_detections(x, Km, b, ids, probs, counts)
            if identity is not None:
                ids = identity.obj_ids
            N = b.shape[0]
            Kb = Km[None].expand(N, 3, 3).to(self.device)
            imgs = x[None].expand(N, -1, -1, -1).to(self.device)
            if identity is not None and identity.result is not None and memo is not None:
                # The identity already ran this cascade for the winning object: its pose, given its second looks, is the answer.
                res = self.rough.look_again(identity.result, imgs, Kb, b.to(self.device), ids.to(self.device), exact)
            elif memo is not None:
                res = self.rough(imgs, Kb, b.to(self.device), ids.to(self.device), exact_boxes=exact)
            if memo is not None:
                R, t, R_iters, t_iters = res.R, res.t, res.R_iters, res.t_iters
                start_ver = res.verification
            else:
                R, t = self.rough_poses(x, Km, b, ids, exact)
                R_iters, t_iters = R[None], t[None]
            refining = self.refiner is not None or self.edge_refiner is not None
            view = self.verifier.view(imgs, Kb, b.to(self.device), memo=memo) if refining or start_ver is None else None
        if start_ver is None and (self.guard or not refining):
            # The cascade has verified its own poses; other starts are verified here (score, and the guard's base).
            start_ver = self.verifier(view, torch.arange(N), ids, R, t)
        R_in, t_in = R, t
        if self.refiner is not None:
            res = refine_in_boxes(self.refiner, imgs, Kb, ids.to(R.device), R, t, b)
            R, t = res.R, res.t
            # The refiner's step 0 is the pose it was given, the last of the coarse stage's steps.
            R_iters = torch.cat([R_iters, res.R_iters[1:].to(R_iters)])
            t_iters = torch.cat([t_iters, res.t_iters[1:].to(t_iters)])
        if self.edge_refiner is not None:
            res = self.edge_refiner(imgs, Kb, ids.to(R.device), R, t)
            R, t = res.R, res.t
            R_iters = torch.cat([R_iters, R[None]])
            t_iters = torch.cat([t_iters, t[None]])
        if not refining:
            verified = start_ver.score
        else:
            after = self.verifier(view, torch.arange(N), ids, R, t)
            verified = after.score
            if self.guard:
                # The refiners' own verification guards them: a refined pose that explains the image worse than
                # its start is dropped for the start (the step is still in R_iters / t_iters).
                R, t, worse = keep_better(start_ver, after, R_in, t_in, R, t)
                verified = torch.where(worse, start_ver.score, after.score)
        elapsed = (time.perf_counter() - start) / N
        label_prob = None
        if probs is not None:  # columns in sorted(self.objects) order, as known_label_probs made them
            col = torch.tensor([sorted(self.objects).index(int(i)) for i in ids.tolist()], dtype=torch.long)
            label_prob = probs.cpu().gather(1, col[:, None])[:, 0]
        bad = ~(torch.isfinite(R).flatten(1).all(1) & torch.isfinite(t).all(1))
        if bool(bad.any()):
            raise RuntimeError(f"PoseEstimator: the cascade produced non-finite poses for detections {bad.nonzero().flatten().tolist()}")
        estimates = [
            PoseEstimate(
                obj_id=int(ids[i]),
                R=R[i].cpu(),
                t=t[i].cpu(),
                score=float(verified[i]),
                detection_score=float(s[i]),
                box=b[i].cpu(),
                R_iters=R_iters[:, i].cpu(),
                t_iters=t_iters[:, i].cpu(),
                time_s=elapsed,
                runner_up_id=int(identity.runner_up_ids[i]) if identity is not None and int(identity.runner_up_ids[i]) >= 0 else None,
                runner_up_score=float(identity.runner_up_scores[i]) if identity is not None and int(identity.runner_up_ids[i]) >= 0 else None,
                label_prob=None if label_prob is None else float(label_prob[i]),
            )
            for i in range(N)
        ]
        kept = self._drop_hidden(estimates, ids, R, t, Km, tuple(x.shape[-2:]))
        if counts is None:
            return kept
        # The image's counts: at most n per object, the surest first; a box one past its object's count takes its
        # runner-up object's pose from the identity (without the second looks) where that object has one left.
        by_id = {id(e): a for e, a in zip(estimates, runner_up_estimates(identity, estimates))}
        fitted = fit_counts(kept, counts, [by_id[id(e)] for e in kept])
        primaries = {id(e) for e in kept}
        if self.occlusion is None or all(id(f) in primaries for f in fitted):
            return fitted
        # A box renamed to its runner-up has a new pose: the occlusion check again, on the poses that come back.
        return self._drop_hidden(fitted, torch.tensor([f.obj_id for f in fitted]), torch.stack([f.R for f in fitted]),
                                 torch.stack([f.t for f in fitted]), Km, tuple(x.shape[-2:]))

    def _drop_hidden(self, estimates: list[PoseEstimate], ids: torch.Tensor, R: torch.Tensor, t: torch.Tensor, K: torch.Tensor,
                     image_size: tuple[int, int]) -> list[PoseEstimate]:
        """The estimates that the image's other estimates do not hide, with their visible shares."""
        if self.occlusion is None:
            return estimates
        hidden, vis = self.occlusion(self.stage_objects, ids.cpu(), R.cpu(), t.cpu(), K.cpu(), image_size, scores=[e.score for e in estimates])
        for e, v in zip(estimates, vis.tolist()):
            e.visible_fraction = float(v)
        if bool(hidden.any()):
            log.debug("PoseEstimator: %d of %d poses hidden behind the image's others, dropped", int(hidden.sum()), len(estimates))
        return [e for e, h in zip(estimates, hidden.tolist()) if not h]


def _far_origins(objects: Mapping[int, Any]) -> dict[int, torch.Tensor]:
    """``obj_id -> c`` (3,) float64 mm: the bounding-box centre of each mesh whose origin lies more than 1e-3 of
    its diameter from it (the built-in parts are centred: none of them)."""
    out: dict[int, torch.Tensor] = {}
    for k, m in objects.items():
        if not (hasattr(m, "center") and hasattr(m, "centered")):
            continue
        c = torch.as_tensor(m.center, dtype=torch.float64).reshape(3)
        if float(c.norm()) > 1e-3 * float(m.diameter):
            out[int(k)] = c
    return out


def _existing(path: str | Path, what: str) -> str:
    p = Path(path)
    if not p.is_file():
        raise PoseEstimatorInputError(f"{what} checkpoint {p} not found")
    return str(p)


__all__ = ["Identity", "PoseEstimate", "PoseEstimator", "PoseEstimatorInputError", "image_to_tensor", "intrinsics_to_tensor", "known_label_probs"]
