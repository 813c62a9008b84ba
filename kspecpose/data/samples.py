"""Per-stage training samples (detection, rough pose, refinement) built from annotated scene images.

Every stage dataset wraps a *source*: any ``Dataset`` of :class:`~kspecpose.data.bop.SceneImage`
(a :class:`~kspecpose.data.bop.BopDataset` on disk, or
:class:`~kspecpose.data.scene_render.SyntheticScenes` rendered on the fly). A sample is a batch of one
(:mod:`kspecpose.data.batches`).

Convention:
    Poses object-to-camera, mm; boxes ``(x1, y1, x2, y2)`` continuous pixels;
    ``K_crop`` is the intrinsics of the ``S x S`` crop (:func:`kspecpose.geometry.crop_intrinsics`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import torch
from kornia.core.check import KORNIA_CHECK
from kornia.geometry.conversions import axis_angle_to_rotation_matrix
from torch.utils.data import Dataset

from kspecpose.data.batches import DetectionBatch, RefineBatch, RoughBatch
from kspecpose.data.bop import SceneImage, mask_bbox_xywh
from kspecpose.data.init_poses import INIT_KINDS, InitMixture, PoseErrorSamples
from kspecpose.geometry import (
    CROP_BOXES,
    ViewpointBins,
    bop_bbox_to_box,
    canonical_pose,
    crop_and_resize,
    crop_intrinsics,
    project_points,
    refine_crop_box,
    square_box,
)


# ------------------------------------------------------------------------------------ helpers
def sample_rng(seed: int, index: int, salt: int = 0) -> np.random.Generator:
    """The generator of one sample: a function of (seed, index) only, so any worker split gives the same data."""
    return np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, int(index), int(salt)]))


def perturb_pose(
    R: torch.Tensor,
    t: torch.Tensor,
    rng: np.random.Generator,
    rot_sigma: float = 0.3,
    xy_sigma: float = 10.0,
    z_sigma: float = 80.0,
    min_depth_ratio: float = 0.5,
    max_depth_ratio: float | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Noisy initial pose around a GT pose: the paper's ablation protocol.

    The rotation is perturbed by an angle ``~ N(0, rot_sigma)`` (radians) about a
    uniformly random axis, applied in the camera frame (``R_init = dR @ R``, the
    convention of :func:`kspecpose.geometry.apply_pose_delta`); the translation by
    ``N(0, xy_sigma)`` mm in x, y and ``N(0, z_sigma)`` mm in z. The paper states
    "variances" of 0.3, 0.01 and 0.08 but its code uses them as standard deviations
    in radians and metres, hence 0.3 rad, 10 mm and 80 mm. The depth is clipped to
    ``[min_depth_ratio, max_depth_ratio] * z_gt`` so the object stays in front of the camera.

    Args:
        R: (B, 3, 3); t: (B, 3) mm.
        rng: numpy generator.

    Returns:
        R_init: (B, 3, 3), t_init: (B, 3) in the dtype/device of the inputs.

    Example:
        >>> R, t = torch.eye(3)[None], torch.tensor([[0., 0., 300.]])
        >>> R0, t0 = perturb_pose(R, t, np.random.default_rng(0))
        >>> bool(t0[0, 2] >= 150.0), bool(torch.allclose(R0 @ R0.mT, torch.eye(3), atol=1e-5))
        (True, True)
    """
    KORNIA_CHECK(rot_sigma >= 0 and xy_sigma >= 0 and z_sigma >= 0, "perturb_pose: sigmas must be >= 0")
    KORNIA_CHECK(0.0 < min_depth_ratio <= 1.0, f"perturb_pose: min_depth_ratio must be in (0, 1], got {min_depth_ratio}")
    b = R.shape[0]
    axis = rng.normal(size=(b, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True).clip(min=1e-12)
    angle = rng.normal(0.0, rot_sigma, size=(b, 1)) if rot_sigma > 0 else np.zeros((b, 1))
    dR = axis_angle_to_rotation_matrix(torch.from_numpy(axis * angle).to(R.dtype)).to(R.device)
    noise = np.stack([rng.normal(0, xy_sigma, b), rng.normal(0, xy_sigma, b), rng.normal(0, z_sigma, b)], axis=1)
    t_init = t + torch.from_numpy(noise).to(t)
    lo = min_depth_ratio * t[:, 2]
    hi = max_depth_ratio * t[:, 2] if max_depth_ratio is not None else torch.full_like(lo, float("inf"))
    t_init = torch.cat([t_init[:, :2], torch.minimum(torch.maximum(t_init[:, 2:], lo[:, None]), hi[:, None])], dim=1)
    return dR @ R, t_init


def jitter_box(box: torch.Tensor, rng: np.random.Generator, shift: float = 0.1, scale: float = 0.15) -> torch.Tensor:
    """Move a box's centre by up to ``shift`` times its longer side and scale it by ``1 +- scale`` (uniform).

    The aspect ratio is kept, so a square box stays square.

    Args:
        box: (B, 4) boxes.

    Returns:
        (B, 4) boxes.
    """
    b = box.shape[0]
    c = 0.5 * (box[:, :2] + box[:, 2:])
    wh = box[:, 2:] - box[:, :2]
    side = wh.amax(dim=1, keepdim=True)
    dc = torch.from_numpy(rng.uniform(-shift, shift, size=(b, 2))).to(box) * side
    s = wh * torch.from_numpy(rng.uniform(1.0 - scale, 1.0 + scale, size=(b, 1))).to(box)
    c = c + dc
    return torch.cat([c - 0.5 * s, c + 0.5 * s], dim=1)


def _index_instances(source: Dataset, min_visib_fract: float, obj_ids: set[int]) -> list[tuple[int, int]] | None:
    fn = getattr(source, "instances", None)
    return fn(min_visib_fract, obj_ids=obj_ids) if callable(fn) else None


def _pick_instance(scene: SceneImage, rng: np.random.Generator, min_visib_fract: float, obj_ids: set[int] | None) -> int | None:
    """A random instance of the kept objects at least ``min_visib_fract`` visible (and not invisible), or ``None``.

    ``None`` (no such instance) makes the caller move on to the next image: the threshold is never lowered.
    """
    ok = torch.ones(scene.num_instances, dtype=torch.bool)
    if obj_ids is not None:
        ok &= torch.tensor([int(o) in obj_ids for o in scene.obj_ids], dtype=torch.bool)
    if scene.visib_fract is not None:
        ok &= scene.visib_fract >= max(min_visib_fract, 1e-6)
    cand = torch.nonzero(ok).flatten().tolist()
    return int(rng.choice(cand)) if cand else None


class _StageDataset(Dataset):
    """Shared indexing: per GT instance when the source can list them, else per image."""

    def __init__(self, source: Dataset, models: Mapping[int, Any], min_visib_fract: float, seed: int, augment: Callable | None) -> None:
        self.source = source
        self.models = dict(models)
        KORNIA_CHECK(len(self.models) > 0, f"{type(self).__name__}: no object models given")
        self.min_visib_fract = float(min_visib_fract)
        self.seed = int(seed)
        self.augment = augment
        self.obj_ids = set(self.models)
        self.index = _index_instances(source, self.min_visib_fract, self.obj_ids)

    def __len__(self) -> int:
        return len(self.index) if self.index is not None else len(self.source)  # type: ignore[arg-type]

    def _scene_and_instance(self, index: int, rng: np.random.Generator) -> tuple[SceneImage, int]:
        if not 0 <= index < len(self):
            raise IndexError(f"{type(self).__name__} index {index} out of range [0, {len(self)})")
        if self.index is not None:
            item, g = self.index[index]
            return self.source[item], g
        # An image with no usable instance is replaced by the next one, deterministically.
        for k in range(len(self.source)):  # type: ignore[arg-type]
            scene = self.source[(index + k) % len(self.source)]  # type: ignore[arg-type]
            g = _pick_instance(scene, rng, self.min_visib_fract, self.obj_ids)
            if g is not None:
                return scene, g
        raise RuntimeError(
            f"{type(self).__name__}: no image of the source has an instance of objects {sorted(self.obj_ids)} "
            f"with visib_fract >= {self.min_visib_fract} (min_visib_fract)"
        )

    def _augment(self, image: torch.Tensor, index: int) -> torch.Tensor:
        if self.augment is None:
            return image
        from kspecpose.data.augment import seeded_torch_rng

        with seeded_torch_rng(self.seed * 1_000_003 + index):
            return self.augment(image)

    def _model(self, obj_id: int) -> Any:
        if obj_id not in self.models:
            raise KeyError(f"{type(self).__name__}: no model for obj_id {obj_id} (have {sorted(self.models)})")
        return self.models[obj_id]


class DetectionDataset(_StageDataset):
    """Full images with the boxes and obj_id labels of their (sufficiently) visible instances.

    Args:
        source: dataset of :class:`SceneImage` (needs ``bbox_visib``/``visib_fract`` or ``bbox_obj``).
        models: ``{obj_id: ObjectModel}``; only these objects are labelled.
        min_visib_fract: instances less visible than this are left out.
        box_source: ``'visib'`` (visible part, clipped to the image) or ``'obj'`` (whole silhouette).
        augment: optional photometric augmentation (``(B, 3, H, W) -> same``).
        seed: base seed of the per-index augmentation.
        class_agnostic: label every part 1 ("part", for a class-agnostic detector) instead of its obj_id.
    """

    def __init__(
        self,
        source: Dataset,
        models: Mapping[int, Any],
        min_visib_fract: float = 0.1,
        box_source: str = "visib",
        augment: Callable | None = None,
        seed: int = 0,
        class_agnostic: bool = False,
    ) -> None:
        KORNIA_CHECK(box_source in ("visib", "obj"), f"box_source must be 'visib' or 'obj', got {box_source!r}")
        self.box_source = box_source
        self.class_agnostic = bool(class_agnostic)
        super().__init__(source, models, min_visib_fract, seed, augment)
        self.index = None  # one sample per image

    def __getitem__(self, index: int) -> DetectionBatch:
        if not 0 <= index < len(self):
            raise IndexError(f"DetectionDataset index {index} out of range [0, {len(self)})")
        scene = self.source[index]
        boxes = scene.bbox_visib if self.box_source == "visib" else scene.bbox_obj
        if boxes is None or scene.visib_fract is None:
            raise ValueError(f"scene {scene.scene_id} image {scene.im_id}: no boxes (scene_gt_info.json missing?)")
        keep = (scene.visib_fract >= max(self.min_visib_fract, 1e-6)) & torch.tensor(
            [int(o) in self.obj_ids for o in scene.obj_ids], dtype=torch.bool
        )
        b = boxes[keep].clone()
        if self.box_source == "visib":
            b[:, 0::2] = b[:, 0::2].clamp(-0.5, scene.width - 0.5)
            b[:, 1::2] = b[:, 1::2].clamp(-0.5, scene.height - 0.5)
        image = self._augment(scene.image, index)
        labels = scene.obj_ids[keep].long()
        labels = torch.ones_like(labels) if self.class_agnostic else labels
        return DetectionBatch(images=[image], targets=[{"boxes": b.float(), "labels": labels}])


class RoughPoseDataset(_StageDataset):
    """Square crops around a (GT or given) box with the rough stage's classification targets.

    The crop box is ``square_box(box, crop_pad)`` jittered by :func:`jitter_box`;
    targets are ``ViewpointBins.encode(canonical_pose(R, t, symmetries))`` and the
    offset of the projected canonical centre from the box centre over the box side.

    Args:
        source: dataset of :class:`SceneImage`.
        models: ``{obj_id: ObjectModel}`` (symmetries, diameter).
        crop_size: output side ``S``.
        n_viewpoints, n_inplane: :class:`ViewpointBins` sizes (64, 60 as in the paper).
        box_source: ``'visib'`` (what a detector sees) or ``'obj'`` (whole silhouette).
        box_fn: optional ``box_fn(scene, gt_idx) -> (4,)`` box (e.g. detections) replacing the GT box.
        crop_pad: square-box padding factor.
        jitter_shift, jitter_scale: crop jitter (fractions of the side); 0 for evaluation.
        min_visib_fract: instances less visible than this are skipped.
        augment: optional photometric augmentation of the crop.
        seed: base seed (jitter, instance choice, augmentation are functions of seed and index).
    """

    def __init__(
        self,
        source: Dataset,
        models: Mapping[int, Any],
        crop_size: int = 240,
        n_viewpoints: int = 64,
        n_inplane: int = 60,
        box_source: str = "visib",
        box_fn: Callable[[SceneImage, int], torch.Tensor] | None = None,
        crop_pad: float = 1.2,
        jitter_shift: float = 0.1,
        jitter_scale: float = 0.15,
        min_visib_fract: float = 0.3,
        augment: Callable | None = None,
        seed: int = 0,
    ) -> None:
        KORNIA_CHECK(box_source in ("visib", "obj"), f"box_source must be 'visib' or 'obj', got {box_source!r}")
        KORNIA_CHECK(crop_size >= 8, f"crop_size must be >= 8, got {crop_size}")
        super().__init__(source, models, min_visib_fract, seed, augment)
        self.crop_size = int(crop_size)
        self.bins = ViewpointBins(n_viewpoints, n_inplane)
        self.box_source = box_source
        self.box_fn = box_fn
        self.crop_pad = float(crop_pad)
        self.jitter_shift = float(jitter_shift)
        self.jitter_scale = float(jitter_scale)

    def _gt_box(self, scene: SceneImage, g: int) -> torch.Tensor:
        if self.box_fn is not None:
            return torch.as_tensor(self.box_fn(scene, g), dtype=torch.float32).reshape(1, 4)
        boxes = scene.bbox_visib if self.box_source == "visib" else scene.bbox_obj
        if boxes is None:
            raise ValueError(f"scene {scene.scene_id} image {scene.im_id}: no GT boxes (scene_gt_info.json missing?); pass box_fn")
        return boxes[g : g + 1].float()

    def __getitem__(self, index: int) -> RoughBatch:
        rng = sample_rng(self.seed, index, salt=1)
        scene, g = self._scene_and_instance(index, rng)
        obj_id = int(scene.obj_ids[g])
        model = self._model(obj_id)
        box = jitter_box(square_box(self._gt_box(scene, g), self.crop_pad), rng, self.jitter_shift, self.jitter_scale)
        K = scene.K[None].float()
        image = crop_and_resize(scene.image[None].float(), box, self.crop_size)
        image = self._augment(image, index)
        R, t = scene.R[g : g + 1].float(), scene.t[g : g + 1].float()
        R_c, t_c = canonical_pose(R, t, model.symmetries)
        vp, ipr = self.bins.encode(R_c)
        side = (box[:, 2:] - box[:, :2]).amax(dim=1, keepdim=True)
        centre = project_points(t_c[:, None], K)[:, 0]
        offset = (centre - 0.5 * (box[:, :2] + box[:, 2:])) / side
        return RoughBatch(
            image=image,
            K_crop=crop_intrinsics(K, box, self.crop_size),
            box=box,
            K=K,
            R=R,
            t=t,
            R_canon=R_c,
            t_canon=t_c,
            vp=vp.long(),
            ipr=ipr.long(),
            offset=offset,
            obj_id=torch.tensor([obj_id]),
            diameter=torch.tensor([float(model.diameter)]),
        )


class RefinePoseDataset(_StageDataset):
    """Crops around a noisy initial pose, with edges and mask rendered there and flow to the GT pose.

    The initial pose follows :func:`perturb_pose` (the paper's ablation protocol by
    default); the crop is ``refine_crop_box(t_init, K, diameter, crop_pad)`` (see ``crop_box``); the
    :class:`~kspecpose.render.Renderer` draws the object at the initial and GT poses
    in the crop (``K_crop``, ``S x S``); flow is
    :func:`~kspecpose.render.optical_flow` from the initial render to the GT pose,
    valid where the GT render sees the same surface.

    Args:
        source: dataset of :class:`SceneImage` with ``masks_visib`` (``BopDataset(load_masks=True)``), or a
            :class:`~kspecpose.data.bop.BopDataset` without them, which then reads only the sampled instance's mask.
        models: ``{obj_id: ObjectModel}``.
        crop_size: output side ``S``.
        crop_pad: crop padding around the projected diameter.
        rot_sigma: rotation noise std, radians; xy_sigma, z_sigma: translation noise std, mm.
        min_depth_ratio, max_depth_ratio: clip of ``z_init / z_gt``.
        min_visib_fract: instances less visible than this are skipped.
        augment: optional photometric augmentation of the RGB crop.
        seed: base seed.
        render_backend: ``'gl'`` or ``'torch'`` (:class:`~kspecpose.render.Renderer`).
        edge_width, sharp_angle_deg: edge rendering settings.
        init_mixture: where each start comes from (:class:`~kspecpose.data.init_poses.InitMixture`);
            ``None`` is the paper's noise alone (the sigmas above).
        init_errors: the measured errors that ``init_mixture.measured`` draws from.
        crop_box: ``'pose'``: the crop is ``crop_box_from_pose(t_init, ...)`` alone; ``'observed'``:
            :func:`~kspecpose.geometry.refine_crop_box` with the visible mask's box jittered like a detector's
            (``box_shift``, ``box_scale``, as :func:`jitter_box`), so the part is in its crop however far the start is.
    """

    def __init__(
        self,
        source: Dataset,
        models: Mapping[int, Any],
        crop_size: int = 240,
        crop_pad: float = 1.5,
        rot_sigma: float = 0.3,
        xy_sigma: float = 10.0,
        z_sigma: float = 80.0,
        min_depth_ratio: float = 0.5,
        max_depth_ratio: float | None = None,
        min_visib_fract: float = 0.3,
        augment: Callable | None = None,
        seed: int = 0,
        render_backend: str = "gl",
        edge_width: float = 1.0,
        sharp_angle_deg: float = 40.0,
        init_mixture: InitMixture | None = None,
        init_errors: PoseErrorSamples | None = None,
        crop_box: str = "pose",
        box_shift: float = 0.05,
        box_scale: float = 0.1,
    ) -> None:
        KORNIA_CHECK(crop_size >= 8, f"crop_size must be >= 8, got {crop_size}")
        KORNIA_CHECK(crop_box in CROP_BOXES, f"RefinePoseDataset: crop_box must be one of {CROP_BOXES}, got {crop_box!r}")
        KORNIA_CHECK(
            init_mixture is None or init_mixture.measured == 0 or init_errors is not None,
            "RefinePoseDataset: init_mixture.measured > 0 needs init_errors (measured PoseErrorSamples)",
        )
        self.init_mixture = init_mixture
        self.init_errors = init_errors
        super().__init__(source, models, min_visib_fract, seed, augment)
        self.crop_size = int(crop_size)
        self.crop_pad = float(crop_pad)
        self.crop_box = crop_box
        self.box_jitter = (float(box_shift), float(box_scale))
        self.noise = {
            "rot_sigma": float(rot_sigma),
            "xy_sigma": float(xy_sigma),
            "z_sigma": float(z_sigma),
            "min_depth_ratio": float(min_depth_ratio),
            "max_depth_ratio": None if max_depth_ratio is None else float(max_depth_ratio),
        }
        self.render_backend = render_backend
        self.edge_width = float(edge_width)
        self.sharp_angle_deg = float(sharp_angle_deg)
        self._renderer: Any = None

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_renderer"] = None  # GL contexts do not cross processes; each worker makes its own
        return state

    @property
    def renderer(self) -> Any:
        if self._renderer is None:
            from kspecpose.render import Renderer

            self._renderer = Renderer(
                self.crop_size, self.crop_size, backend=self.render_backend, edge_width=self.edge_width, sharp_angle_deg=self.sharp_angle_deg
            )
        return self._renderer

    def _initial_pose(self, R: torch.Tensor, t: torch.Tensor, rng: np.random.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        mix = self.init_mixture
        # The paper's protocol alone draws exactly what it always drew, so existing data sets stay the same.
        if mix is None or mix.kinds() == ("paper",):
            return perturb_pose(R, t, rng, **self.noise)
        kind = INIT_KINDS[int(rng.choice(len(INIT_KINDS), p=mix.probabilities()))]
        if kind == "measured":
            assert self.init_errors is not None
            return self.init_errors.sample(R, t, rng)
        if kind == "small":
            small = {"rot_sigma": mix.small_rot_sigma, "xy_sigma": mix.small_xy_sigma, "z_sigma": mix.small_z_sigma}
            return perturb_pose(R, t, rng, **small, min_depth_ratio=self.noise["min_depth_ratio"])
        return perturb_pose(R, t, rng, **self.noise)

    def _visible_mask(self, index: int, scene: SceneImage, g: int) -> torch.Tensor:
        """(H, W) bool visible mask of instance ``g``: from the scene, else read alone from the source."""
        if scene.masks_visib is not None:
            return scene.masks_visib[g]
        read = getattr(self.source, "read_instance_mask", None)
        if read is None or self.index is None:
            raise ValueError(
                f"scene {scene.scene_id} image {scene.im_id}: RefinePoseDataset needs visible masks; use a source that "
                "loads them (BopDataset(..., load_masks=True)) or one with read_instance_mask"
            )
        mask = read(self.index[index][0], g)
        if tuple(mask.shape) != (scene.height, scene.width):
            raise ValueError(
                f"scene {scene.scene_id} image {scene.im_id} instance {g}: visible mask is {tuple(mask.shape)}, "
                f"image is {(scene.height, scene.width)}"
            )
        return mask

    def __getitem__(self, index: int) -> RefineBatch:
        from kspecpose.render import optical_flow

        rng = sample_rng(self.seed, index, salt=2)
        scene, g = self._scene_and_instance(index, rng)
        mask_visib = self._visible_mask(index, scene, g)
        obj_id = int(scene.obj_ids[g])
        model = self._model(obj_id)
        K = scene.K[None].float()
        R, t = scene.R[g : g + 1].float(), scene.t[g : g + 1].float()
        R0, t0 = self._initial_pose(R, t, rng)
        observed = None
        if self.crop_box == "observed":
            seen = mask_bbox_xywh(mask_visib.numpy())
            # Drawn even for an empty mask, so that one sample's draws never depend on another's pixels.
            jitter = np.random.default_rng(int(rng.integers(2**63)))
            if seen[2] >= 0:  # [-1] * 4 for an empty mask: no observed box, the crop is the start's
                observed = jitter_box(bop_bbox_to_box(torch.tensor([seen], dtype=torch.float32)), jitter, *self.box_jitter)
        box = refine_crop_box(t0, K, float(model.diameter), pad=self.crop_pad, observed=observed)
        K_crop = crop_intrinsics(K, box, self.crop_size)
        image = self._augment(crop_and_resize(scene.image[None].float(), box, self.crop_size), index)
        mvis = crop_and_resize(mask_visib[None, None].float(), box, self.crop_size)
        out = self.renderer.render(self.models, [obj_id, obj_id], torch.cat([R0, R]), torch.cat([t0, t]), K_crop.expand(2, 3, 3))
        depth = out.depth.float()
        fl = optical_flow(depth[:1], R0, t0, R, t, K_crop, depth_tgt=depth[1:])
        return RefineBatch(
            image=image,
            K_crop=K_crop,
            box=box,
            K=K,
            R_init=R0,
            t_init=t0,
            R=R,
            t=t,
            edges_init=out.edges[:1].float(),
            mask_init=out.mask[:1].float(),
            mask_visib=(mvis > 0.5).float(),
            flow=fl.flow.float(),
            flow_valid=fl.valid.bool(),
            obj_id=torch.tensor([obj_id]),
            diameter=torch.tensor([float(model.diameter)]),
        )


__all__ = [
    "DetectionBatch",
    "DetectionDataset",
    "RefineBatch",
    "RefinePoseDataset",
    "RoughBatch",
    "RoughPoseDataset",
    "jitter_box",
    "perturb_pose",
    "sample_rng",
]
