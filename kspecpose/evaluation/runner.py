"""Run the cascade, or one refiner under the paper's noisy-init protocol, over a BOP split and collect errors."""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from kspecpose.evaluation.errors import InstanceErrors, ObjectErrorTables, group_by_object, instance_errors


@dataclass
class NoiseProtocol:
    """The paper's ablation initialisation: GT + noise (rad, mm), see :func:`kspecpose.data.samples.perturb_pose`."""

    rot_sigma: float = 0.3
    xy_sigma: float = 10.0
    z_sigma: float = 80.0
    min_depth_ratio: float = 0.5


def _usable(scene: Any, g: int, min_visib_fract: float) -> bool:
    if scene.visib_fract is None:
        return True
    return float(scene.visib_fract[g]) >= min_visib_fract


def match_estimates(estimates: list[Any], obj_ids: torch.Tensor, t_gt: torch.Tensor) -> dict[int, Any]:
    """Assign estimates to GT instances: per object, in score order, to the nearest unmatched GT centre.

    Returns:
        ``{gt_index: estimate}`` for the matched instances.
    """
    out: dict[int, Any] = {}
    for est in sorted(estimates, key=lambda e: -e.score):
        cands = [g for g in range(len(obj_ids)) if int(obj_ids[g]) == est.obj_id and g not in out]
        if not cands:
            continue
        d = torch.stack([(t_gt[g] - est.t).norm() for g in cands])
        out[cands[int(d.argmin())]] = est
    return out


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
) -> ObjectErrorTables:
    """Run ``estimator.estimate`` on every image and score each GT instance.

    Args:
        estimator: a :class:`~kspecpose.pipeline.PoseEstimator`.
        dataset: a :class:`~kspecpose.data.bop.BopDataset` (items are ``SceneImage``).
        boxes: ``'detector'`` (the cascade's own) or ``'gt'`` (GT visible boxes, to isolate the pose stages).
        min_visib_fract: GT instances less visible than this are not scored.

    Returns:
        per-object :class:`InstanceErrors`; steps are the rough pose, then each refiner iteration.
    """
    parts: dict[int, list[InstanceErrors]] = defaultdict(list)
    n = len(dataset) if max_images is None else min(len(dataset), int(max_images))
    points = {i: m.sample_points(num_points, seed=0) for i, m in models.items()}
    for idx in tqdm(range(n), desc="evaluate", disable=not progress):
        scene = dataset[idx]
        keep = [g for g in range(scene.num_instances) if int(scene.obj_ids[g]) in models and _usable(scene, g, min_visib_fract)]
        if not keep:
            continue
        if boxes == "gt":
            if scene.bbox_visib is None:
                raise ValueError(f"scene {scene.scene_id} image {scene.im_id}: boxes='gt' needs scene_gt_info.json")
            ests = estimator.estimate(scene.image, scene.K, boxes=scene.bbox_visib[keep], obj_ids=scene.obj_ids[keep])
            matched = {keep[i]: e for i, e in enumerate(ests)}
        else:
            ests = estimator.estimate(scene.image, scene.K)
            matched = match_estimates(ests, scene.obj_ids, scene.t)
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
    return group_by_object(parts)


def _box_side(scene: Any, g: int) -> torch.Tensor:
    if scene.bbox_visib is None:
        return torch.tensor([float("nan")])
    b = scene.bbox_visib[g].float()
    return (b[2:] - b[:2]).amax().reshape(1)


def evaluate_noisy_init(
    refine: Callable[..., Any],
    dataset: Any,
    models: Mapping[int, Any],
    *,
    noise: NoiseProtocol | None = None,
    seed: int = 0,
    max_images: int | None = None,
    min_visib_fract: float = 0.3,
    num_points: int = 1000,
    progress: bool = True,
) -> ObjectErrorTables:
    """Score a refiner from GT + noise starts (the paper's ablation protocol, §V-C).

    Args:
        refine: ``refine(image (B,3,H,W), K (B,3,3), obj_ids (B,), R (B,3,3), t (B,3)) -> RefinerResult``
            (a :class:`~kspecpose.refine.Refiner` or an :class:`~kspecpose.refine.EdgeAlignRefiner`).
        dataset: a BOP dataset of ``SceneImage`` items.
        noise: the noise protocol (default: the paper's 0.3 rad, 10 mm, 80 mm).
        seed: noise seed; the noise of instance ``g`` of image ``idx`` depends only on ``(seed, idx, g)``.

    Returns:
        per-object :class:`InstanceErrors`; step 0 is the noisy start.
    """
    import time

    from kspecpose.data.samples import perturb_pose

    noise = noise or NoiseProtocol()
    parts: dict[int, list[InstanceErrors]] = defaultdict(list)
    n = len(dataset) if max_images is None else min(len(dataset), int(max_images))
    points = {i: m.sample_points(num_points, seed=0) for i, m in models.items()}
    for idx in tqdm(range(n), desc="evaluate (noisy init)", disable=not progress):
        scene = dataset[idx]
        keep = [g for g in range(scene.num_instances) if int(scene.obj_ids[g]) in models and _usable(scene, g, min_visib_fract)]
        if not keep:
            continue
        rng = np.random.default_rng([seed, idx])
        R_gt, t_gt = scene.R[keep].float(), scene.t[keep].float()
        R0, t0 = perturb_pose(R_gt, t_gt, rng, noise.rot_sigma, noise.xy_sigma, noise.z_sigma, noise.min_depth_ratio)
        B = len(keep)
        start = time.perf_counter()
        res = refine(scene.image[None].expand(B, -1, -1, -1), scene.K[None].expand(B, 3, 3), scene.obj_ids[keep], R0, t0)
        per = (time.perf_counter() - start) / B
        for j, g in enumerate(keep):
            obj_id = int(scene.obj_ids[g])
            parts[obj_id].append(
                instance_errors(
                    models[obj_id], res.R_iters[:, j : j + 1], res.t_iters[:, j : j + 1], R_gt[j : j + 1], t_gt[j : j + 1], scene.K,
                    scene_id=torch.tensor([scene.scene_id]), im_id=torch.tensor([scene.im_id]), time_s=torch.tensor([per]),
                    image_width=scene.width, points=points[obj_id], box_side=_box_side(scene, g),
                )
            )
    return group_by_object(parts)
