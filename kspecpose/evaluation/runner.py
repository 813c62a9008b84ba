"""Run the cascade, or one refiner under the paper's noisy-init protocol, over a BOP split and collect errors."""

from __future__ import annotations

import logging
from collections import defaultdict
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from kspecpose.evaluation.errors import InstanceErrors, ObjectErrorTables, group_by_object, instance_errors
from kspecpose.refine.refiner import refine_in_boxes

log = logging.getLogger(__name__)


@dataclass
class NoiseProtocol:
    """The paper's ablation initialisation: GT + noise (rad, mm), see :func:`kspecpose.data.samples.perturb_pose`."""

    rot_sigma: float = 0.3
    xy_sigma: float = 10.0
    z_sigma: float = 80.0
    min_depth_ratio: float = 0.5


@dataclass
class ImageEstimates:
    """Every estimate the estimator returned for one image, unfiltered (false positives and duplicates too).

    Attributes:
        scene_id, im_id: BOP ids of the image.
        estimates: the :class:`~kspecpose.pipeline.PoseEstimate` list, as returned.
        time_s: wall time of the estimator on the whole image (BOP19's ``time``).
    """

    scene_id: int
    im_id: int
    estimates: list[Any]
    time_s: float


@dataclass
class CascadeEvaluation:
    """What :func:`evaluate_cascade` measured.

    Attributes:
        tables: per-object errors of the GT instances (each matched to at most one estimate).
        images: every image's estimates as the estimator returned them (what ``results_bop19.csv`` holds).
    """

    tables: ObjectErrorTables
    images: list[ImageEstimates]

    @property
    def num_estimates(self) -> int:
        return sum(len(i.estimates) for i in self.images)


def _check_annotations(dataset: Any, min_visib_fract: float) -> None:
    """Scoring needs ``scene_gt.json`` (and ``scene_gt_info.json`` to filter by visibility): refuse a split without."""
    check = getattr(dataset, "check_ground_truth", None)
    if callable(check):
        check(need_gt_info=min_visib_fract > 0)


def _usable(scene: Any, g: int, min_visib_fract: float) -> bool:
    if scene.visib_fract is None:
        if min_visib_fract > 0:
            raise ValueError(
                f"scene {scene.scene_id} image {scene.im_id}: no visible fractions (scene_gt_info.json) to apply "
                f"min_visib_fract={min_visib_fract}; set min_visib_fract=0 to score every instance"
            )
        return True
    return float(scene.visib_fract[g]) >= min_visib_fract


def _check_scored(parts: Mapping[int, list[InstanceErrors]], models: Mapping[int, Any], min_visib_fract: float, n: int) -> None:
    if not any(parts.values()):
        raise ValueError(
            f"no GT instance of objects {sorted(models)} with visib_fract >= {min_visib_fract} in the {n} images evaluated: "
            "nothing to score (check objects= and min_visib_fract=)"
        )


def predict_split(
    estimator: Any, dataset: Any, *, max_images: int | None = None, progress: bool = True, journal: Any | None = None,
    counts: Callable[[Any], Mapping[int, int]] | None = None,
) -> list[ImageEstimates]:
    """Run ``estimator.estimate`` on every image of a split (no ground truth needed: a BOP test split will do).

    Args:
        journal: an :class:`~kspecpose.evaluation.journal.EstimateJournal`: images it holds are read back, and each
            image estimated here is written to it (a long split resumes; ``kspecpose evaluate predict_only=true``).
        counts: ``scene -> {obj_id: n}``, each image's known contents (BOP19's targets), passed to
            ``estimator.estimate(counts=)``; an image with none gets no estimate. ``None``: not known.

    Returns:
        one :class:`ImageEstimates` per image, for :func:`~kspecpose.evaluation.report.write_bop19_csv`.
    """
    n = len(dataset) if max_images is None else min(len(dataset), int(max_images))
    out = []
    for idx in tqdm(range(n), desc="predict", disable=not progress):
        scene = dataset[idx]
        out.append(_read_or_estimate(journal, idx, scene, lambda: _estimate_image(estimator, scene, [], "detector", counts=counts)))
    return out


# bop_toolkit's targets: the instances at least 10 % visible say how many estimates of an object an image may have.
TARGET_VISIB_FRACT = 0.1


def match_estimates(
    estimates: list[Any],
    obj_ids: torch.Tensor,
    R_gt: torch.Tensor,
    t_gt: torch.Tensor,
    points: Mapping[int, torch.Tensor],
    diameters: Mapping[int, float],
    *,
    visib_fract: torch.Tensor | None = None,
    count_visib_fract: float = TARGET_VISIB_FRACT,
    gate: float = 0.5,
) -> dict[int, Any]:
    """Assign estimates to GT instances as bop_toolkit's ``match_poses`` does, one matching for every metric.

    Per object: only the ``n`` best-scored estimates count, ``n`` being the image's instances of that object at
    least ``count_visib_fract`` visible (BOP19's targets: 10 %; all of them without visible fractions). In score
    order, each goes to the unmatched instance of that object it is closest to by ADD-S, and only where that error is
    below ``gate`` diameters. Otherwise the estimate is a false positive and takes no instance, so a false positive cannot push a
    right estimate onto another instance. bop_toolkit matches per metric and threshold (an estimate takes an
    instance only where it is right for it); one gate at half the diameter, the largest threshold of BOP19's MSSD
    and above every 0.1 d threshold (ADD-S <= ADD, ADD-S <= MSSD), keeps every match those would make at the
    thresholds the tables report.

    Args:
        estimates: objects with ``obj_id``, ``score``, ``R (3, 3)``, ``t (3,)`` mm (e.g. ``PoseEstimate``).
        obj_ids: (G,) the image's GT object ids; R_gt: (G, 3, 3); t_gt: (G, 3) mm.
        points: ``obj_id -> (N, 3)`` model points, mm; diameters: ``obj_id -> diameter``, mm.
        visib_fract: (G,) visible fractions, for the number of estimates counted per object.
        count_visib_fract: instances at least this visible count towards that number (lower it to score less
            visible instances, as :func:`evaluate_cascade` does for ``min_visib_fract`` below 0.1).
        gate: the largest ADD-S, in diameters, at which an estimate still takes an instance.

    Returns:
        ``{gt_index: estimate}`` for the matched instances.

    Example:
        >>> from types import SimpleNamespace as E
        >>> pts = {1: torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])}
        >>> gt_t = torch.tensor([[0.0, 0.0, 500.0], [40.0, 0.0, 500.0]])
        >>> right = E(obj_id=1, score=0.5, R=torch.eye(3), t=torch.tensor([40.0, 0.0, 500.0]))
        >>> stray = E(obj_id=1, score=0.9, R=torch.eye(3), t=torch.tensor([20.0, 90.0, 500.0]))  # on no part
        >>> m = match_estimates([stray, right], torch.tensor([1, 1]), torch.eye(3).expand(2, 3, 3), gt_t, pts, {1: 30.0})
        >>> sorted(m), m[1] is right
        ([1], True)
    """
    from kspecpose.metrics.pose_errors import add_s

    out: dict[int, Any] = {}
    for obj in sorted({int(e.obj_id) for e in estimates}):
        gts = [g for g in range(len(obj_ids)) if int(obj_ids[g]) == obj]
        if not gts or obj not in points:
            continue
        counted = [g for g in gts if visib_fract is None or float(visib_fract[g]) >= count_visib_fract]
        ests = sorted((e for e in estimates if int(e.obj_id) == obj), key=lambda e: -float(e.score))[: max(len(counted), 1)]
        R_e = torch.stack([e.R.reshape(3, 3).float() for e in ests])
        t_e = torch.stack([e.t.reshape(3).float() for e in ests])
        E_n, G_n = len(ests), len(gts)
        err = add_s(
            R_e.repeat_interleave(G_n, 0), t_e.repeat_interleave(G_n, 0),
            R_gt[gts].float().repeat(E_n, 1, 1), t_gt[gts].float().repeat(E_n, 1), points[obj].float(),
        ).reshape(E_n, G_n) / float(diameters[obj])
        taken: set[int] = set()
        for i, e in enumerate(ests):
            free = [j for j in range(G_n) if j not in taken]
            if not free:
                break
            j = min(free, key=lambda j: float(err[i, j]))
            if float(err[i, j]) < gate:
                taken.add(j)
                out[gts[j]] = e
    return out


def _scored(scene: Any, models: Mapping[int, Any], min_visib_fract: float) -> list[int]:
    # The GT instances of an image that are scored: of a known object and visible enough.
    return [g for g in range(scene.num_instances) if int(scene.obj_ids[g]) in models and _usable(scene, g, min_visib_fract)]


def _read_or_estimate(journal: Any | None, idx: int, scene: Any, estimate: Callable[[], ImageEstimates]) -> ImageEstimates:
    # Image ``idx``'s estimates from the journal, or estimated now and written to it (no journal: estimated).
    image = journal.get(idx, scene.scene_id, scene.im_id) if journal is not None else None
    if image is None:
        image = estimate()
        if journal is not None:
            journal.put(idx, image)
    return image


def _estimate_image(
    estimator: Any, scene: Any, keep: list[int], boxes: str, replay: bool = False, counts: Callable[[Any], Mapping[int, int]] | None = None
) -> ImageEstimates:
    # One image's estimates as evaluate_cascade scores them: from the GT visible boxes of ``keep`` (exact), or the
    # estimator's own detections (named to fit the image's counts where they are known), or a replayed results file's.
    import time

    from kspecpose.estimator_inputs import BlankImageError

    start = time.perf_counter()
    try:
        if boxes == "gt":
            if scene.bbox_visib is None:
                raise ValueError(f"scene {scene.scene_id} image {scene.im_id}: boxes='gt' needs scene_gt_info.json")
            ests = estimator.estimate(scene.image, scene.K, boxes=scene.bbox_visib[keep], obj_ids=scene.obj_ids[keep], exact_boxes=True)
        elif replay:
            ests = estimator.estimate_scene(scene)
        elif counts is not None:
            known = counts(scene)
            ests = estimator.estimate(scene.image, scene.K, counts=known) if known else []
        else:
            ests = estimator.estimate(scene.image, scene.K)
    except BlankImageError as exc:
        # A dropped or saturated frame in a real split has no pose to give: it scores as misses, and the run goes on.
        log.warning("scene %d image %d: %s; no estimates for it", scene.scene_id, scene.im_id, exc)
        ests = []
    elapsed = time.perf_counter() - start
    if replay:
        elapsed = sum(e.time_s for e in ests) if ests and all(e.time_s >= 0 for e in ests) else -1.0
    return ImageEstimates(scene.scene_id, scene.im_id, list(ests), elapsed)


def estimate_images(
    estimator: Any,
    dataset: Any,
    models: Mapping[int, Any],
    journal: Any,
    indices: list[int],
    *,
    boxes: str = "detector",
    min_visib_fract: float = 0.1,
    progress: bool = False,
    counts: Callable[[Any], Mapping[int, int]] | None = None,
) -> int:
    """Estimates the images ``indices`` of ``dataset`` that ``journal`` lacks and writes each to it, as
    :func:`evaluate_cascade` would (the share of one of ``kspecpose evaluate``'s ``workers``).

    Returns:
        the number of images estimated (those already in the journal are skipped; with ``boxes='gt'`` an image with
        no instance to score is written with no estimates).
    """
    if boxes == "gt":
        _check_annotations(dataset, min_visib_fract)  # the boxes are the annotations'; the detector needs none
    n = 0

    def estimate(scene: Any) -> ImageEstimates:
        nonlocal n
        keep = _scored(scene, models, min_visib_fract) if boxes == "gt" else []
        if boxes == "gt" and not keep:
            # Nothing to score here (evaluate_cascade skips it too): marked done, with no estimates.
            return ImageEstimates(scene.scene_id, scene.im_id, [], 0.0)
        n += 1
        return _estimate_image(estimator, scene, keep, boxes, counts=counts)

    for idx in tqdm(indices, desc="estimate", disable=not progress):
        scene = dataset[idx]
        _read_or_estimate(journal, idx, scene, lambda: estimate(scene))
    return n


def evaluate_cascade(
    estimator: Any,
    dataset: Any,
    models: Mapping[int, Any],
    *,
    boxes: str = "detector",
    max_images: int | None = None,
    min_visib_fract: float = 0.1,
    num_points: int = 1000,
    progress: bool = True,
    journal: Any | None = None,
    counts: Callable[[Any], Mapping[int, int]] | None = None,
) -> CascadeEvaluation:
    """Run ``estimator.estimate`` on every image and score each GT instance.

    Args:
        estimator: a :class:`~kspecpose.pipeline.PoseEstimator`, or a
            :class:`~kspecpose.evaluation.replay.ResultsReplay` (a results file's estimates, ``boxes='detector'``).
        dataset: a :class:`~kspecpose.data.bop.BopDataset` (items are ``SceneImage``).
        boxes: ``'detector'`` (the cascade's own; its estimates are matched to the GT instances by
            :func:`match_estimates`, as bop_toolkit matches them) or ``'gt'`` (GT visible boxes, to isolate the pose
            stages; each estimate is its box's instance; then only images with a GT instance to score are run).
        min_visib_fract: GT instances less visible than this are not scored (their estimates are still kept
            in :attr:`CascadeEvaluation.images`).
        journal: an :class:`~kspecpose.evaluation.journal.EstimateJournal`: the images it holds are read from it
            rather than estimated (a resumed run, or workers' shares, :func:`estimate_images`), and each image
            estimated here is written to it before it is scored. Not with a replayed results file.
        counts: with ``boxes='detector'``, ``scene -> {obj_id: n}``: each image's known contents (e.g.
            :func:`~kspecpose.known_counts.scene_counts`, BOP19's targets), passed to ``estimator.estimate(counts=)``.

    Returns:
        :class:`CascadeEvaluation`: per-object :class:`InstanceErrors` (steps are the rough pose, then each
        refiner iteration) and every estimate, unfiltered.

    Raises:
        BopFormatError: the split has no ``scene_gt.json`` (or no ``scene_gt_info.json`` while
            ``min_visib_fract > 0``); :func:`predict_split` runs without them.
        ValueError: no GT instance to score.
    """
    _check_annotations(dataset, min_visib_fract)
    parts: dict[int, list[InstanceErrors]] = defaultdict(list)
    images: list[ImageEstimates] = []
    n = len(dataset) if max_images is None else min(len(dataset), int(max_images))
    points = {i: m.sample_points(num_points, seed=0) for i, m in models.items()}
    diameters = {i: float(m.diameter) for i, m in models.items()}
    # A replayed results file (ResultsReplay) gives each image's estimates by its ids, and the file's time.
    replay = hasattr(estimator, "estimate_scene")
    if replay and boxes == "gt":
        raise ValueError("evaluate_cascade: a replayed results file has its own boxes; use boxes='detector'")
    if replay and journal is not None:
        raise ValueError("evaluate_cascade: a replayed results file is read as it is, without a journal")
    if counts is not None and (replay or boxes == "gt"):
        raise ValueError("evaluate_cascade: counts name the detector's boxes; GT boxes carry their ids and a results file its estimates")
    for idx in tqdm(range(n), desc="evaluate", disable=not progress):
        scene = dataset[idx]
        keep = _scored(scene, models, min_visib_fract)
        if boxes == "gt" and not keep:
            continue
        image = _read_or_estimate(journal, idx, scene, lambda: _estimate_image(estimator, scene, keep, boxes, replay, counts))
        images.append(image)
        ests = image.estimates
        if boxes == "gt":
            matched = {keep[i]: e for i, e in enumerate(ests)}
        else:
            matched = match_estimates(
                ests, scene.obj_ids, scene.R, scene.t, points, diameters,
                visib_fract=scene.visib_fract, count_visib_fract=min(min_visib_fract, TARGET_VISIB_FRACT),
            )
        steps = max((e.R_iters.shape[0] for e in ests), default=1)
        for g in keep:
            obj_id = int(scene.obj_ids[g])
            e = matched.get(g)
            if e is not None:
                Ri = torch.cat([e.R_iters, e.R_iters[-1:].expand(steps - e.R_iters.shape[0], 3, 3)])
                ti = torch.cat([e.t_iters, e.t_iters[-1:].expand(steps - e.t_iters.shape[0], 3)])
            else:
                Ri = scene.R[g].expand(steps, 3, 3)
                ti = scene.t[g].expand(steps, 3)
            parts[obj_id].append(
                instance_errors(
                    models[obj_id], Ri[:, None], ti[:, None], scene.R[g : g + 1], scene.t[g : g + 1], scene.K,
                    found=torch.tensor([e is not None]), scene_id=torch.tensor([scene.scene_id]), im_id=torch.tensor([scene.im_id]),
                    score=torch.tensor([e.score if e is not None else 0.0]), time_s=torch.tensor([e.time_s if e is not None else 0.0]),
                    image_width=scene.width, points=points[obj_id], box_side=_box_side(scene, g),
                )
            )
    _check_scored(parts, models, min_visib_fract, n)
    return CascadeEvaluation(group_by_object(parts), images)


def _guarded(
    verifier: Any, images: torch.Tensor, K: torch.Tensor, boxes: torch.Tensor, ids: torch.Tensor, R_iters: torch.Tensor, t_iters: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Append the guarded pose: the last iteration where it verifies better than the start, else the start."""
    view = verifier.view(images, K, boxes.float())
    idx = torch.arange(images.shape[0])
    from kspecpose.coarse.verify import keep_better

    before = verifier(view, idx, ids, R_iters[0], t_iters[0])
    after = verifier(view, idx, ids, R_iters[-1], t_iters[-1])
    R, t, _ = keep_better(before, after, R_iters[0], t_iters[0], R_iters[-1], t_iters[-1])
    return torch.cat([R_iters, R[None]]), torch.cat([t_iters, t[None]])


def _box_side(scene: Any, g: int) -> torch.Tensor:
    if scene.bbox_visib is None:
        return torch.tensor([float("nan")])
    b = scene.bbox_visib[g].float()
    return (b[2:] - b[:2]).amax().reshape(1)


def _observed_boxes(scene: Any, keep: list[int], t0: torch.Tensor, models: Mapping[int, Any]) -> torch.Tensor:
    """The GT visible boxes of the scored instances; an instance with no visible pixel (BOP writes its box as -1s)
    has no observed box, so it gets its start's own diameter box, and its crop is the start's."""
    from kspecpose.geometry import crop_box_from_pose

    boxes = scene.bbox_visib[keep].float().clone()
    bad = ~((boxes[:, 2] > boxes[:, 0]) & (boxes[:, 3] > boxes[:, 1]) & torch.isfinite(boxes).all(dim=1))
    if bool(bad.any()):
        diam = torch.tensor([float(models[int(scene.obj_ids[g])].diameter) for g in keep])
        own = crop_box_from_pose(t0.float(), scene.K[None].float().expand(len(keep), 3, 3), diam, pad=1.0)
        boxes[bad] = own[bad]
    return boxes


def evaluate_noisy_init(
    refine: Callable[..., Any],
    dataset: Any,
    models: Mapping[int, Any],
    *,
    noise: NoiseProtocol | None = None,
    seed: int = 0,
    starts: Callable[[Any, list[int]], tuple[torch.Tensor, torch.Tensor, list[int]]] | None = None,
    verifier: Any | None = None,
    max_images: int | None = None,
    min_visib_fract: float = 0.3,
    num_points: int = 1000,
    progress: bool = True,
) -> ObjectErrorTables:
    """Score a refiner from GT + noise starts (the paper's ablation protocol, §V-C), or from given starts.

    Args:
        refine: ``refine(image (B,3,H,W), K (B,3,3), obj_ids (B,), R (B,3,3), t (B,3)) -> RefinerResult``
            (a :class:`~kspecpose.refine.Refiner` or an :class:`~kspecpose.refine.EdgeAlignRefiner`).
        dataset: a BOP dataset of ``SceneImage`` items.
        noise: the noise protocol (default: the paper's 0.3 rad, 10 mm, 80 mm).
        seed: noise seed; the noise of instance ``g`` of image ``idx`` depends only on ``(seed, idx, g)``.
        starts: instead of GT + noise, ``starts(scene, keep) -> (R0 (B,3,3), t0 (B,3), kept)`` for the scored
            instances ``keep`` (e.g. :func:`~kspecpose.evaluation.starts.starts_from_results`, the poses of an
            earlier stage); instances it leaves out of ``kept`` are not scored.
        verifier: a :class:`~kspecpose.coarse.PoseVerifier`; then one more step keeps each refined pose only where
            it verifies better than its start, in the GT visible box (what ``PoseEstimator(guard=True)`` does).

    Returns:
        per-object :class:`InstanceErrors`; step 0 is the start, then each refiner iteration (and the guarded pose).

    Raises:
        BopFormatError: the split has no ``scene_gt.json`` (or ``scene_gt_info.json`` with ``min_visib_fract > 0``).
        ValueError: no GT instance to score.
    """
    import time

    from kspecpose.data.samples import perturb_pose

    noise = noise or NoiseProtocol()
    _check_annotations(dataset, min_visib_fract)
    parts: dict[int, list[InstanceErrors]] = defaultdict(list)
    n = len(dataset) if max_images is None else min(len(dataset), int(max_images))
    points = {i: m.sample_points(num_points, seed=0) for i, m in models.items()}
    for idx in tqdm(range(n), desc="evaluate (noisy init)", disable=not progress):
        scene = dataset[idx]
        keep = _scored(scene, models, min_visib_fract)
        if not keep:
            continue
        if starts is not None:
            R0, t0, keep = starts(scene, keep)
            if not keep:
                continue
        else:
            rng = np.random.default_rng([seed, idx])
            R_gt, t_gt = scene.R[keep].float(), scene.t[keep].float()
            R0, t0 = perturb_pose(R_gt, t_gt, rng, noise.rot_sigma, noise.xy_sigma, noise.z_sigma, noise.min_depth_ratio)
        R_gt, t_gt = scene.R[keep].float(), scene.t[keep].float()
        B = len(keep)
        start = time.perf_counter()
        images, K, ids = scene.image[None].expand(B, -1, -1, -1), scene.K[None].expand(B, 3, 3), scene.obj_ids[keep]
        # The GT visible box stands in for the detector's, as the paper crops by the detection.
        boxes = _observed_boxes(scene, keep, t0, models) if scene.bbox_visib is not None else None
        res = refine_in_boxes(refine, images, K, ids, R0, t0, boxes)
        R_iters, t_iters = res.R_iters, res.t_iters
        if verifier is not None:
            R_iters, t_iters = _guarded(verifier, images, K, scene.bbox_visib[keep], ids, R_iters, t_iters)
        per = (time.perf_counter() - start) / B
        for j, g in enumerate(keep):
            obj_id = int(scene.obj_ids[g])
            parts[obj_id].append(
                instance_errors(
                    models[obj_id], R_iters[:, j : j + 1], t_iters[:, j : j + 1], R_gt[j : j + 1], t_gt[j : j + 1], scene.K,
                    scene_id=torch.tensor([scene.scene_id]), im_id=torch.tensor([scene.im_id]), time_s=torch.tensor([per]),
                    image_width=scene.width, points=points[obj_id], box_side=_box_side(scene, g),
                )
            )
    _check_scored(parts, models, min_visib_fract, n)
    return group_by_object(parts)
