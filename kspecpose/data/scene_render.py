"""Rendering sampled scenes into annotated images: :class:`SceneRenderer` (the on-disk generator's) and the
on-the-fly training source :class:`SyntheticScenes` (the layouts and cameras: :mod:`kspecpose.data.scenes`).

Convention:
    Poses written out are object-to-camera (``R_m2c = R_w2c @ R_obj2w``), OpenCV camera, mm; boxes are BOP
    ``[x, y, w, h]`` in the annotations and continuous ``(x1, y1, x2, y2)`` on :class:`SceneImage`.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from kspecpose.data.bop import SceneImage, mask_bbox_xywh
from kspecpose.data.scenes import (
    DISTRACTOR_ID0,
    TABLE_ID,
    CameraSample,
    RenderedImage,
    SceneLayout,
    SceneParams,
    _hull_vertices,
    distractor_library,
    poses_in_camera,
    sample_camera,
    sample_layout,
    scene_materials,
    scene_rng,
    table_model,
)
from kspecpose.geometry import bop_bbox_to_box


class SceneRenderer:
    """Renders annotated images of sampled scenes; GL resources are created lazily (safe in workers).

    Args:
        models: ``{obj_id: ObjectModel}`` annotated parts.
        params: scene settings (image size, augmentation).
        backend: :class:`~kspecpose.render.Renderer` backend for masks and depth.
        distractors: render-only primitives (default :func:`distractor_library`).
    """

    def __init__(self, models: Mapping[int, Any], params: SceneParams, backend: str = "gl", distractors: Mapping[int, Any] | None = None) -> None:
        self.models = dict(models)
        clash = [i for i in self.models if i >= DISTRACTOR_ID0]
        if clash:
            raise ValueError(f"SceneRenderer: object ids {clash} collide with the render-only ids (>= {DISTRACTOR_ID0})")
        self.params = params
        self.backend = backend
        self.distractors = dict(distractor_library() if distractors is None else distractors)
        self.all_models = {**self.models, **self.distractors, TABLE_ID: table_model()}
        self._renderer: Any = None
        self._big_renderer: Any = None
        self._augment: Any = None

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_renderer"] = state["_big_renderer"] = None
        return state

    def _mask_renderer(self, big: bool = False) -> Any:
        from kspecpose.render import Renderer

        h, w = self.params.height, self.params.width
        if big:
            if self._big_renderer is None:
                self._big_renderer = Renderer(3 * h, 3 * w, backend=self.backend)
            return self._big_renderer
        if self._renderer is None:
            self._renderer = Renderer(h, w, backend=self.backend)
        return self._renderer

    @property
    def augment(self) -> Any:
        if self._augment is None:
            from kspecpose.data.augment import PhotometricAugment

            # render_rgb already varies the exposure; the camera adds a milder gain on top.
            self._augment = PhotometricAugment(**{"exposure_gain": (0.8, 1.25), **self.params.augment_params})
        return self._augment

    def sample_layout(self, rng: np.random.Generator) -> SceneLayout:
        return sample_layout(self.models, self.distractors, rng, self.params)

    def sample_camera(self, layout: SceneLayout, rng: np.random.Generator) -> CameraSample:
        return sample_camera(layout, rng, self.params, self.models)

    def render(self, layout: SceneLayout, cam: CameraSample, seed: int, scene_id: int = 0, im_id: int = 0) -> RenderedImage:
        """Render one image of ``layout`` from ``cam`` with BOP-exact annotations.

        Masks and depth come from the :class:`~kspecpose.render.Renderer` (one object
        per image, then z-buffer compositing, so every visible mask is exactly the
        frontmost part of that object's silhouette); the RGB from
        :func:`~kspecpose.render.render_rgb`. Like bop_toolkit, ``px_count_all`` and
        ``bbox_obj`` count the silhouette beyond the image border (a 3x canvas is
        rendered for truncated parts), and both boxes are ``[-1] * 4`` for parts with no
        visible pixel.
        """
        from kspecpose.render import render_rgb

        p = self.params
        h, w = p.height, p.width
        n = len(layout.obj_ids)
        R_o, t_o = poses_in_camera(layout.R_w, layout.t_w, cam)
        R_e, t_e = poses_in_camera(layout.extra_R_w, layout.extra_t_w, cam)
        ids = layout.obj_ids + layout.extra_ids
        R_all = torch.from_numpy(np.concatenate([R_o, R_e])).float()
        t_all = torch.from_numpy(np.concatenate([t_o, t_e])).float()
        K = torch.from_numpy(cam.K).float()

        out = self._mask_renderer().render(self.all_models, ids, R_all, t_all, K[None].expand(len(ids), 3, 3), edges=False)
        masks = out.mask[:, 0].bool()
        depth_each = torch.where(masks, out.depth[:, 0].float(), torch.full_like(out.depth[:, 0].float(), float("inf")))
        zmin = depth_each.amin(dim=0)
        visib = masks & (depth_each <= zmin[None])
        depth = torch.where(torch.isfinite(zmin), zmin, torch.zeros_like(zmin))

        mats = scene_materials(ids, np.random.default_rng(np.random.SeedSequence([int(seed), 7])))
        rgb = render_rgb(self.all_models, ids, R_all, t_all, K, h, w, materials=mats, seed=int(seed), supersample=int(p.supersample))
        image = rgb.image.float().clamp(0, 1)
        if p.augment:
            from kspecpose.data.augment import seeded_torch_rng

            with seeded_torch_rng(seed):
                image = self.augment(image)

        obj_masks, obj_visib = masks[:n], visib[:n]
        px_all = obj_masks.flatten(1).sum(1).tolist()
        bbox_obj = [mask_bbox_xywh(m.numpy()) for m in obj_masks]
        truncated = [k for k in range(n) if self._truncated(layout.obj_ids[k], R_o[k], t_o[k], cam.K)]
        if truncated:
            Kb = K.clone()
            Kb[0, 2] += w
            Kb[1, 2] += h
            big = self._mask_renderer(big=True).render(
                self.all_models, [layout.obj_ids[k] for k in truncated], R_all[truncated], t_all[truncated], Kb[None].expand(len(truncated), 3, 3), edges=False
            )
            for j, k in enumerate(truncated):
                mb = big.mask[j, 0].bool().numpy()
                px_all[k] = int(mb.sum())
                bbox_obj[k] = mask_bbox_xywh(mb, offset=(-w, -h))
        gt_info = []
        for k in range(n):
            px_vis = int(obj_visib[k].sum())
            all_k = int(px_all[k])
            gt_info.append(
                {
                    "bbox_obj": [int(x) for x in bbox_obj[k]] if px_vis > 0 else [-1, -1, -1, -1],
                    "bbox_visib": mask_bbox_xywh(obj_visib[k].numpy()) if px_vis > 0 else [-1, -1, -1, -1],
                    "px_count_all": all_k,
                    "px_count_valid": int((obj_masks[k] & (depth > 0)).sum()),
                    "px_count_visib": px_vis,
                    "visib_fract": float(px_vis / all_k) if all_k > 0 else 0.0,
                }
            )
        info_t = lambda key: torch.tensor([g[key] for g in gt_info], dtype=torch.float32).reshape(-1, 4)  # noqa: E731
        scene = SceneImage(
            image=image,
            K=K,
            obj_ids=torch.tensor(layout.obj_ids, dtype=torch.long),
            R=R_all[:n].clone(),
            t=t_all[:n].clone(),
            bbox_obj=bop_bbox_to_box(info_t("bbox_obj")),
            bbox_visib=bop_bbox_to_box(info_t("bbox_visib")),
            visib_fract=torch.tensor([g["visib_fract"] for g in gt_info], dtype=torch.float32),
            px_count_visib=torch.tensor([g["px_count_visib"] for g in gt_info], dtype=torch.long),
            depth=depth[None].float(),
            masks=obj_masks.clone(),
            masks_visib=obj_visib.clone(),
            scene_id=int(scene_id),
            im_id=int(im_id),
        )
        return RenderedImage(scene=scene, gt_info=gt_info, camera=cam)

    def _truncated(self, obj_id: int, R: np.ndarray, t: np.ndarray, K: np.ndarray) -> bool:
        pc = _hull_vertices(self.all_models[obj_id]) @ R.T + t
        if (pc[:, 2] <= 1e-3).any():
            return True
        uv = pc[:, :2] / pc[:, 2:3] * np.array([K[0, 0], K[1, 1]]) + K[:2, 2]
        w, h = self.params.width, self.params.height
        # One pixel of margin: a silhouette touching the border may continue beyond it.
        return bool((uv[:, 0] < 0.5).any() or (uv[:, 0] > w - 1.5).any() or (uv[:, 1] < 0.5).any() or (uv[:, 1] > h - 1.5).any())


class SyntheticScenes(Dataset):
    """On-the-fly synthetic source: item ``i`` renders one image of scene ``i``, seeded by ``(seed, i)``.

    Same scenes, same annotations and same :class:`SceneImage` items as a BOP folder
    written by :func:`kspecpose.data.generate.generate_dataset` would give (one image
    per scene), without the disk. Renderers are created lazily in each worker.

    Args:
        models: ``{obj_id: ObjectModel}``.
        num_images: dataset length.
        seed: base seed; use different seeds for train and val.
        params: :class:`SceneParams` (or a dict of its fields).
        backend: mask/depth renderer backend (``'gl'`` or ``'torch'``).
    """

    def __init__(
        self,
        models: Mapping[int, Any],
        num_images: int,
        seed: int = 0,
        params: SceneParams | Mapping[str, Any] | None = None,
        backend: str = "gl",
    ) -> None:
        if num_images < 1:
            raise ValueError(f"SyntheticScenes: num_images must be >= 1, got {num_images}")
        self.num_images = int(num_images)
        self.seed = int(seed)
        self.params = params if isinstance(params, SceneParams) else SceneParams(**dict(params or {}))
        self.scene_renderer = SceneRenderer(models, self.params, backend=backend)

    @property
    def models(self) -> dict[int, Any]:
        return self.scene_renderer.models

    def __len__(self) -> int:
        return self.num_images

    def rendered(self, index: int) -> RenderedImage:
        if not 0 <= index < self.num_images:
            raise IndexError(f"SyntheticScenes index {index} out of range [0, {self.num_images})")
        sr = self.scene_renderer
        rng = scene_rng(self.seed, index)
        layout = sr.sample_layout(rng)
        cam = sr.sample_camera(layout, scene_rng(self.seed, index, 0))
        return sr.render(layout, cam, seed=int(scene_rng(self.seed, index, 0, 1).integers(2**31)), scene_id=index, im_id=0)

    def __getitem__(self, index: int) -> SceneImage:
        return self.rendered(index).scene
