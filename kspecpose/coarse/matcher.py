"""``TemplateMatcher``: training-free coarse pose from a crop and its box, by oriented chamfer matching.

For each crop: Canny edges (kornia), their line-normal angles, and one distance transform per
orientation channel (kornia). Every template of the object is placed into the box (scale from the
box, least squares over width and height) and all their points are read from the distance maps in
one gather; the truncated mean distance gives the score. The top-k templates become poses: the
rotation of the template's bin (tilted by the ray to the object when it is off the optical axis),
the translation from the box size and the template's centre offset, as ``translation_from_box``.
"""

from __future__ import annotations

import numbers
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from kornia.core.check import KORNIA_CHECK, KORNIA_CHECK_SHAPE
from kornia.geometry.conversions import axis_angle_to_rotation_matrix

from kspecpose.edges import edge_orientation, image_edges, oriented_distance_maps
from kspecpose.coarse.crop_memo import CropMemo, crop_keys
from kspecpose.coarse.template_cache import load_or_build_templates
from kspecpose.coarse.templates import EdgeTemplates, TemplateSettings, settings_from_dict
from kspecpose.geometry import crop_and_resize, crop_intrinsics, crop_scale, square_box, translation_from_box
from kspecpose.geometry.camera import check_intrinsics
from kspecpose.geometry.crops import check_boxes


@dataclass(frozen=True)
class MatchSettings:
    """How crops are matched (not part of the template cache key).

    Args:
        match_size: side in px of the square crop that edges are detected in.
        crop_pad: the crop is ``square_box(box, crop_pad)``, so a template slightly off the box still
            finds its edges.
        n_orientations: orientation channels of the directional chamfer (1 = plain chamfer).
        truncate: distances are cut at ``truncate * max(w, h)`` of the box (outliers and clutter
            cost the same bounded amount).
        canny_low, canny_high, canny_sigma: kornia Canny hysteresis thresholds and pre-blur.
        color_edges: Canny on the crop's colour gradient instead of its grey level
            (:func:`~kspecpose.edges.color.color_canny`).
        min_brightness: a crop darker than this at its bright end is brightened to it before Canny
            (:func:`~kspecpose.edges.exposure_gain`); 0: off.
        blur_reference: as ``VerifySettings.blur_reference``, for the template match; 0: off.
        deblur_nsr: as ``VerifySettings.deblur_nsr``, for the template match; 0: off.
        aspect_weight: penalty per unit of ``|log|`` mismatch between the box's aspect ratio and the
            template's.
        ray_correction: tilt each rotation by the ray to the object centre (templates are rendered on
            the optical axis; an object off the axis is seen from a direction rotated by that ray).
        search_shift: each template is also placed ``search_shift`` of the box's longer side off its centre, in x
            and y (a 3 x 3 grid), and keeps its best placement: a detector's box is off by about 4 % of its side.
        search_scale: likewise at ``1 +- search_scale`` of the box's size (3 scales): a detector's box is +-10 % off,
            and a visible box is smaller than the occluded part's whole silhouette. 0 and 0: the box as given.
    """

    match_size: int = 96
    crop_pad: float = 1.25
    n_orientations: int = 6
    truncate: float = 0.1
    canny_low: float = 0.1
    canny_high: float = 0.2
    canny_sigma: float = 1.0
    color_edges: bool = False
    min_brightness: float = 0.7
    blur_reference: float = 0.5
    deblur_nsr: float = 0.0
    aspect_weight: float = 0.5
    ray_correction: bool = True
    search_shift: float = 0.04
    search_scale: float = 0.08

    def __post_init__(self) -> None:
        KORNIA_CHECK(0.0 <= float(self.search_shift) < 0.5, f"MatchSettings.search_shift must be in [0, 0.5), got {self.search_shift}")
        KORNIA_CHECK(0.0 <= float(self.search_scale) < 0.5, f"MatchSettings.search_scale must be in [0, 0.5), got {self.search_scale}")
        KORNIA_CHECK(int(self.match_size) >= 16, f"MatchSettings.match_size must be >= 16 px, got {self.match_size}")
        KORNIA_CHECK(float(self.crop_pad) >= 1.0, f"MatchSettings.crop_pad must be >= 1, got {self.crop_pad}")
        KORNIA_CHECK(int(self.n_orientations) >= 1, f"MatchSettings.n_orientations must be >= 1, got {self.n_orientations}")
        KORNIA_CHECK(float(self.truncate) > 0, f"MatchSettings.truncate must be > 0, got {self.truncate}")
        KORNIA_CHECK(float(self.blur_reference) >= 0, f"MatchSettings.blur_reference must be >= 0 px (0: off), got {self.blur_reference}")
        KORNIA_CHECK(float(self.deblur_nsr) >= 0, f"MatchSettings.deblur_nsr must be >= 0 (0: off), got {self.deblur_nsr}")
        KORNIA_CHECK(float(self.aspect_weight) >= 0, f"MatchSettings.aspect_weight must be >= 0, got {self.aspect_weight}")

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "MatchSettings":
        return settings_from_dict(cls, d)


@dataclass
class TemplateMatch:
    """Top-k template matches, best first. Shapes for one crop; a batch of B crops adds a leading B.

    Attributes:
        R: (k, 3, 3) object-to-camera rotations.
        t: (k, 3) translations, mm.
        scores: (k,) ``1 - truncated mean edge distance - aspect penalty``; 1 = every template point
            on an image edge of its orientation; higher is better.
        vp: (k,) long, ipr: (k,) long: the templates' bins in
            ``ViewpointBins(settings.n_viewpoints, settings.n_inplane)`` (the bin of the rotation as
            seen along the ray, i.e. of ``R`` for an object on the optical axis).
        template: (k,) long indices into the object's :class:`EdgeTemplates`.
        obj_id: () long (B,) for a batch.

    Convention:
        BOP ``cam_R_m2c`` / ``cam_t_m2c`` in the camera of the ``K`` given to the match.
    """

    R: torch.Tensor
    t: torch.Tensor
    scores: torch.Tensor
    vp: torch.Tensor
    ipr: torch.Tensor
    template: torch.Tensor
    obj_id: torch.Tensor

    def __getitem__(self, i: int) -> "TemplateMatch":
        """One crop's matches out of a batched result."""
        KORNIA_CHECK(self.scores.dim() == 2, "TemplateMatch: indexing needs a batched result (scores (B, k))")
        return TemplateMatch(self.R[i], self.t[i], self.scores[i], self.vp[i], self.ipr[i], self.template[i], self.obj_id[i])

    def __len__(self) -> int:
        return int(self.scores.shape[0])


def chamfer_scores(
    dist: torch.Tensor,
    box: torch.Tensor,
    templates: EdgeTemplates,
    truncate: float = 0.1,
    aspect_weight: float = 0.5,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Oriented chamfer score of every template placed into every box, in one gather.

    Template ``j`` is scaled by ``s`` (least squares of its box ``(w, h)`` onto the crop box) and
    centred on the box; each point reads the distance map of its orientation channel at its nearest
    pixel (points off the map count as ``tau``). Cost = mean over valid points of
    ``min(d, tau) / tau`` with ``tau = truncate * max(w, h)``.

    Args:
        dist: (B, O, H, W) oriented distance maps (:func:`oriented_distance_maps`), px.
        box: (B, 4) ``(x1, y1, x2, y2)`` object boxes in the maps' pixel coordinates.
        templates: the object's :class:`EdgeTemplates` (T templates), on ``dist``'s device.
        truncate: truncation as a fraction of the box side.
        aspect_weight: weight of the ``|log|`` aspect-ratio mismatch.

    Returns:
        scores: (B, T), higher is better; scale: (B, T) template side in px of ``dist``.

    Example:
        >>> from kspecpose.coarse.templates import EdgeTemplates, TemplateSettings, settings_from_dict
        >>> pts = torch.tensor([[[-0.5, 0.0], [0.5, 0.0]]])  # two points, left and right edge
        >>> tpl = EdgeTemplates(pts, torch.zeros(1, 2), torch.ones(1, 2, dtype=torch.bool), torch.ones(1, 2),
        ...     torch.zeros(1, 2), torch.ones(1), torch.eye(3)[None], torch.zeros(1, dtype=torch.long),
        ...     torch.zeros(1, dtype=torch.long), torch.zeros(1, dtype=torch.long), torch.zeros(3), TemplateSettings(1, 1))
        >>> dist = torch.full((1, 1, 10, 10), 5.0); dist[..., 2] = 0.0; dist[..., 7] = 0.0
        >>> s, scale = chamfer_scores(dist, torch.tensor([[2., 0., 7., 5.]]), tpl)
        >>> round(float(s), 4), round(float(scale), 4)
        (1.0, 5.0)
    """
    KORNIA_CHECK_SHAPE(dist, ["B", "O", "H", "W"])
    check_boxes(box)
    KORNIA_CHECK(dist.shape[0] == box.shape[0], f"chamfer_scores: {dist.shape[0]} maps but {box.shape[0]} boxes")
    B, O, H, W = dist.shape
    pts = templates.points.to(dist)
    wh_t = templates.box_wh.to(dist)
    wh_b = (box[:, 2:] - box[:, :2]).to(dist)  # (B, 2)
    c_b = 0.5 * (box[:, :2] + box[:, 2:]).to(dist)
    scale = (wh_b @ wh_t.T) / wh_t.square().sum(1)[None]  # (B, T)
    tau = (truncate * wh_b.amax(1)).clamp(min=1.0)  # (B,)
    # Truncate on the maps (fewer elements than the points) and add a 1 px border holding tau:
    # points off the map are clamped onto the border, which saves an inside-the-map mask.
    t4 = tau.to(dist)[:, None, None, None]
    dpad = torch.nn.functional.pad(torch.minimum(dist, t4) - t4, (1, 1, 1, 1)) + t4
    Hp, Wp = H + 2, W + 2
    ch, weight = templates.lookup_tables(O, Hp * Wp)
    s3 = scale[..., None]  # (B, T, 1)
    # Flat indices in float32 (exact below 2**24), converted to long once.
    u = torch.addcmul((c_b[:, 0] + 1.5)[:, None, None], s3, pts[None, ..., 0]).floor_().clamp_(0, Wp - 1)
    v = torch.addcmul((c_b[:, 1] + 1.5)[:, None, None], s3, pts[None, ..., 1]).floor_().clamp_(0, Hp - 1)
    idx = v.mul_(Wp).add_(u).add_(ch).long()  # (B, T, P)
    d = torch.gather(dpad.reshape(B, -1), 1, idx.view(B, -1)).view(idx.shape)
    cost = torch.einsum("btp,tp->bt", d, weight.to(d)) / tau[:, None]
    aspect = torch.log((wh_b[:, 0:1] / wh_b[:, 1:2]) * (wh_t[None, :, 1] / wh_t[None, :, 0])).abs()
    return 1.0 - cost - aspect_weight * aspect, scale


def placement_boxes(box: torch.Tensor, shift: float = 0.0, scale: float = 0.0) -> torch.Tensor:
    """The boxes a template is tried in: the box itself first, then shifted and scaled copies of it.

    Args:
        box: (B, 4) ``(x1, y1, x2, y2)``.
        shift: offsets of ``-shift, 0, +shift`` times the box's longer side in x and in y (none at 0).
        scale: sizes of ``1 - scale, 1, 1 + scale`` times the box's, about its centre (none at 0).

    Returns:
        (B, P, 4) with ``P = (3 if shift else 1) ** 2 * (3 if scale else 1)``; ``[:, 0]`` is ``box``.

    Example:
        >>> p = placement_boxes(torch.tensor([[0., 0., 10., 20.]]), 0.1, 0.5)
        >>> p.shape
        torch.Size([1, 27, 4])
        >>> torch.allclose(p[0, [0, 1, -1]], torch.tensor([[0., 0., 10., 20.], [-2.5, -5., 12.5, 25.], [4.5, 7., 9.5, 17.]]))
        True
    """
    offs = [0.0, -float(shift), float(shift)] if shift > 0 else [0.0]
    scales = [1.0, 1.0 + float(scale), 1.0 - float(scale)] if scale > 0 else [1.0]
    c = 0.5 * (box[:, :2] + box[:, 2:])
    half = 0.5 * (box[:, 2:] - box[:, :2])
    side = (box[:, 2:] - box[:, :2]).amax(dim=1, keepdim=True)
    out = []
    for dy in offs:
        for dx in offs:
            for f in scales:
                cc = c + side * torch.tensor([dx, dy], dtype=box.dtype, device=box.device)
                out.append(torch.cat([cc - f * half, cc + f * half], dim=1))
    return torch.stack(out, dim=1)


def ray_rotation(direction: torch.Tensor) -> torch.Tensor:
    """(N, 3) directions -> (N, 3, 3) smallest rotations taking the optical axis ``e_z`` onto them.

    Example:
        >>> Q = ray_rotation(torch.tensor([[0.6, 0.0, 0.8]]))
        >>> torch.allclose(Q[0, :, 2], torch.tensor([0.6, 0.0, 0.8]))
        True
    """
    r = torch.nn.functional.normalize(direction, dim=-1)
    cross = torch.stack([-r[:, 1], r[:, 0], torch.zeros_like(r[:, 0])], dim=-1)  # e_z x r
    sin = cross.norm(dim=-1, keepdim=True)
    angle = torch.atan2(sin, r[:, 2:3])
    # angle / sin -> 1 as the ray nears the axis; the clamp only guards the exact axis (cross = 0).
    return axis_angle_to_rotation_matrix(cross * (angle / sin.clamp(min=1e-12)))


_POINTS_PER_GATHER = 1 << 22


def _as_id_list(obj_id: Any, n: int) -> list[int]:
    if isinstance(obj_id, torch.Tensor):
        ids = [int(i) for i in obj_id.reshape(-1).tolist()]
    elif isinstance(obj_id, numbers.Integral):
        ids = [int(obj_id)]
    else:
        ids = [int(i) for i in obj_id]
    if len(ids) == 1 and n > 1:
        ids = ids * n
    KORNIA_CHECK(len(ids) == n, f"obj_id: expected one id or {n}, got {len(ids)}")
    return ids


def _model_table(models: Any) -> dict[int, Any]:
    if isinstance(models, Mapping):
        return {int(k): v for k, v in models.items()}
    if hasattr(models, "mesh") and hasattr(models, "obj_id"):
        return {int(models.obj_id): models}
    KORNIA_CHECK(
        isinstance(models, Sequence) and not isinstance(models, (str, bytes)),
        f"models: expected a Mapping[int, ObjectModel], a sequence of ObjectModel or one model, got {type(models).__name__}",
    )
    return {int(m.obj_id): m for m in models}


class TemplateMatcher:
    """Coarse 6D pose without training: match a crop's edges against pre-rendered edge templates.

    Templates are built per object on first use (or read from the on-disk cache, keyed by the mesh
    and settings; see :func:`~kspecpose.coarse.load_or_build_templates`).

    Args:
        models: ``Mapping[int, ObjectModel]`` (obj_id -> model), a sequence of models, or one model.
        settings: :class:`TemplateSettings` (grid, template size, points per template), or a dict
            of its fields (as from a Hydra config).
        match_settings: :class:`MatchSettings` or a dict of its fields.
        cache_dir: template cache folder (default ``~/.cache/kspecpose/templates`` or
            ``$KSPECPOSE_CACHE_DIR/templates``).
        use_cache: False never reads or writes cache files.
        backend: renderer backend for building templates (``'gl'`` or ``'torch'``).

    Convention:
        Poses are BOP object-to-camera, mm; boxes ``(x1, y1, x2, y2)`` in continuous pixel
        coordinates (pixel centres at integers) and are the object's tight 2D box.

    Example:
        >>> import trimesh
        >>> from kspecpose.objects import ObjectModel
        >>> from kspecpose.render import Renderer
        >>> cube = ObjectModel.from_trimesh(trimesh.creation.box((20., 20., 30.)), obj_id=1)
        >>> m = TemplateMatcher([cube], TemplateSettings(8, 8, template_size=32, n_points=24),
        ...                     MatchSettings(match_size=48), use_cache=False, backend="torch")
        >>> K = torch.tensor([[400., 0., 31.5], [0., 400., 31.5], [0., 0., 1.]])
        >>> R, t = m.templates(1).R[:1], torch.tensor([[0., 0., 300.]])
        >>> edges = Renderer(64, 64, backend="torch").render([cube], [1], R, t, K).edges
        >>> res = m.match_edges(edges, torch.tensor([[8., 8., 56., 56.]]), K[None], 1, k=3)
        >>> res.R.shape, res.t.shape, res.scores.shape
        (torch.Size([1, 3, 3, 3]), torch.Size([1, 3, 3]), torch.Size([1, 3]))
    """

    def __init__(
        self,
        models: Any,
        settings: TemplateSettings | Mapping[str, Any] | None = None,
        match_settings: MatchSettings | Mapping[str, Any] | None = None,
        cache_dir: str | Path | None = None,
        use_cache: bool = True,
        backend: str = "gl",
    ) -> None:
        self.models = _model_table(models)
        KORNIA_CHECK(len(self.models) > 0, "TemplateMatcher: models is empty")
        if isinstance(settings, Mapping):
            settings = TemplateSettings.from_dict(settings)
        if isinstance(match_settings, Mapping):
            match_settings = MatchSettings.from_dict(match_settings)
        self.settings = settings or TemplateSettings()
        self.match_settings = match_settings or MatchSettings()
        self.cache_dir = cache_dir
        self.use_cache = bool(use_cache)
        self.backend = backend
        self._templates: dict[tuple[int, str], EdgeTemplates] = {}

    def __repr__(self) -> str:
        return f"TemplateMatcher(obj_ids={sorted(self.models)}, settings={self.settings}, match_settings={self.match_settings})"

    # ------------------------------------------------------------------ templates
    def templates(self, obj_id: int, device: torch.device | str = "cpu") -> EdgeTemplates:
        """The templates of ``obj_id`` on ``device`` (built or loaded on first use)."""
        obj_id = int(obj_id)
        KORNIA_CHECK(obj_id in self.models, f"obj_id {obj_id}: no model; the matcher has {sorted(self.models)}")
        dev = torch.device(device)
        key = (obj_id, str(dev))
        if key not in self._templates:
            cpu_key = (obj_id, "cpu")
            if cpu_key not in self._templates:
                self._templates[cpu_key] = load_or_build_templates(
                    self.models[obj_id], self.settings, self.cache_dir, self.use_cache, self.backend
                )
            self._templates[key] = self._templates[cpu_key].to(dev)
        return self._templates[key]

    def prepare(self, obj_ids: Sequence[int] | None = None) -> None:
        """Build or load the templates of ``obj_ids`` (default all) now rather than at the first match."""
        for i in obj_ids if obj_ids is not None else sorted(self.models):
            self.templates(i)

    # ------------------------------------------------------------------ matching
    def match(
        self, image: torch.Tensor, box: torch.Tensor, K: torch.Tensor, obj_id: Any, k: int = 5, search: bool = True,
        memo: CropMemo | None = None,
    ) -> TemplateMatch:
        """Match objects given their boxes in full images.

        Args:
            image: (B, C, H, W) float images in [0, 1] (C = 3 RGB or 1 grey), one per box, or (C, H, W)
                for a single box (then the result has no batch dimension).
            box: (B, 4) or (4,) tight object boxes ``(x1, y1, x2, y2)`` in the image.
            K: (B, 3, 3) or (3, 3) intrinsics of the image.
            obj_id: one id for all boxes, or (B,) ids.
            k: number of matches per box (at most the number of templates).
            search: try each template at the shifted and scaled placements of ``MatchSettings.search_shift`` /
                ``search_scale`` too (False: the boxes are exact, e.g. ground truth).
            memo: an active :class:`~kspecpose.coarse.crop_memo.CropMemo` reads back the edges of crops it has seen
                (the cascade's, for one call: the wider look and every candidate part of a box match the same crop).

        Returns:
            :class:`TemplateMatch` with (B, k, ...) fields, or (k, ...) for a single box.
        """
        single = box.dim() == 1
        if single:
            KORNIA_CHECK(image.dim() == 3, f"image: a single box needs a (C, H, W) image, got {tuple(image.shape)}")
            image, box = image[None], box[None]
        KORNIA_CHECK_SHAPE(image, ["B", "C", "H", "W"])
        KORNIA_CHECK(image.is_floating_point(), f"image: expected a float image in [0, 1], got {image.dtype}")
        check_boxes(box)
        B = box.shape[0]
        KORNIA_CHECK(image.shape[0] == B, f"image: {image.shape[0]} images for {B} boxes")
        K = K.to(box)
        if K.dim() == 2:
            K = K[None].expand(B, 3, 3)
        check_intrinsics(K, B)
        S = int(self.match_settings.match_size)
        crop_box = square_box(box, self.match_settings.crop_pad)
        crops = crop_and_resize(image, crop_box.to(image.dtype), S)
        K_crop = crop_intrinsics(K, crop_box, S)
        side = (crop_box[:, 2] - crop_box[:, 0])[:, None] / S
        # Continuous coordinates map as X' = (X - x1) / s - 0.5 (crop_intrinsics' convention).
        box_crop = (box - crop_box[:, [0, 1, 0, 1]]) / side - 0.5
        scale = crop_scale(crop_box, S)
        (dist,) = (memo or CropMemo()).rows(("match", id(self), self.match_settings, S), crops,
                                            lambda r: (self._crop_distance_maps(crops[r], scale[r]),), crop_keys(image, crop_box))
        res = self._match_distance_maps(dist, box_crop, K_crop, obj_id, k, search)
        return res[0] if single else res

    def match_crops(
        self, crops: torch.Tensor, box: torch.Tensor, K_crop: torch.Tensor, obj_id: Any, k: int = 5, search: bool = True,
        scale: torch.Tensor | None = None,
    ) -> TemplateMatch:
        """Match already cut crops (edges by kornia Canny).

        Args:
            crops: (B, C, S, S) float crops in [0, 1].
            box: (B, 4) object boxes in crop pixel coordinates.
            K_crop: (B, 3, 3) intrinsics of the crops.
            obj_id: one id or (B,) ids.
            search: as :meth:`match`.
            scale: (B,) crop px per image px, for ``blur_reference`` (``None``: no blur gain).

        Returns:
            Batched :class:`TemplateMatch`, (B, k, ...).
        """
        return self._match_distance_maps(self._crop_distance_maps(crops, scale), box, K_crop, obj_id, k, search)

    def _crop_distance_maps(self, crops: torch.Tensor, scale: torch.Tensor | None) -> torch.Tensor:
        # (B, O, S, S) oriented distance maps of the crops' Canny edges.
        ms = self.match_settings
        edges = image_edges(crops, ms.canny_low, ms.canny_high, ms.canny_sigma, color=bool(ms.color_edges),
                            min_brightness=float(ms.min_brightness), blur_reference=float(ms.blur_reference), scale=scale,
                            deblur_nsr=float(ms.deblur_nsr))
        return self._edge_distance_maps(edges)

    def _edge_distance_maps(self, edges: torch.Tensor) -> torch.Tensor:
        edges = edges.float()
        return oriented_distance_maps(edges, edge_orientation(edges, where=edges > 0.5), self.match_settings.n_orientations)

    def match_edges(
        self, edges: torch.Tensor, box: torch.Tensor, K_crop: torch.Tensor, obj_id: Any, k: int = 5, search: bool = True
    ) -> TemplateMatch:
        """Match binary edge maps (e.g. from another edge detector, or rendered).

        Args:
            edges: (B, 1, H, W) edge maps, > 0.5 = edge.
            box: (B, 4) object boxes in the maps' pixel coordinates.
            K_crop: (B, 3, 3) intrinsics of the maps.
            obj_id: one id or (B,) ids.
            search: as :meth:`match`.

        Returns:
            Batched :class:`TemplateMatch`, (B, k, ...).
        """
        KORNIA_CHECK_SHAPE(edges, ["B", "1", "H", "W"])
        return self._match_distance_maps(self._edge_distance_maps(edges), box, K_crop, obj_id, k, search)

    def _match_distance_maps(
        self, dist: torch.Tensor, box: torch.Tensor, K_crop: torch.Tensor, obj_id: Any, k: int, search: bool
    ) -> TemplateMatch:
        # match_edges on the edges' (B, O, H, W) oriented distance maps.
        check_boxes(box)
        B = dist.shape[0]
        KORNIA_CHECK(box.shape[0] == B, f"box: {box.shape[0]} boxes for {B} edge maps")
        KORNIA_CHECK(isinstance(k, int) and k >= 1, f"k must be a positive int, got {k!r}")
        K_crop = K_crop.to(dist.device, torch.float32)
        if K_crop.dim() == 2:
            K_crop = K_crop[None].expand(B, 3, 3)
        check_intrinsics(K_crop, B)
        ids = _as_id_list(obj_id, B)
        dev = dist.device
        box = box.to(dist)
        groups: dict[int, list[int]] = {}
        for b, i in enumerate(ids):
            groups.setdefault(i, []).append(b)
        tpls = {i: self.templates(i, dev) for i in groups}
        k = min(k, min(t.num_templates for t in tpls.values()))
        R = torch.empty(B, k, 3, 3, device=dev)
        t = torch.empty(B, k, 3, device=dev)
        scores = torch.empty(B, k, device=dev)
        vp = torch.empty(B, k, dtype=torch.long, device=dev)
        ipr = torch.empty_like(vp)
        tix = torch.empty_like(vp)
        ms = self.match_settings
        places = placement_boxes(box, float(ms.search_shift), float(ms.search_scale)) if search else box[:, None]  # (B, P, 4)
        P = places.shape[1]
        for i, rows in groups.items():
            tpl = tpls[i]
            # Crops per gather: a few million template points (times the placements) at a time bound the temporaries;
            # one crop of the default grid with its 27 placements is about 7 M points, the least a gather takes.
            step = max(1, _POINTS_PER_GATHER // (tpl.num_templates * tpl.points.shape[1] * P))
            for a in range(0, len(rows), step):
                sel = torch.tensor(rows[a : a + step], device=dev)
                n = len(sel)
                pl = places[sel]  # (n, P, 4)
                s_all, scale_all = chamfer_scores(
                    dist[sel].repeat_interleave(P, 0), pl.reshape(-1, 4), tpl, ms.truncate, ms.aspect_weight
                )
                # Each template at its best placement.
                s_all, p_best = s_all.view(n, P, -1).max(dim=1)  # (n, T)
                scale_all = scale_all.view(n, P, -1).gather(1, p_best[:, None])[:, 0]
                top_s, top_j = s_all.topk(k, dim=1)
                top_box = pl.gather(1, p_best.gather(1, top_j)[..., None].expand(n, k, 4))  # (n, k, 4)
                R[sel], t[sel] = self._poses(tpl, top_j, scale_all.gather(1, top_j), top_box, K_crop[sel])
                scores[sel], tix[sel] = top_s, top_j
                vp[sel], ipr[sel] = tpl.vp[top_j], tpl.ipr[top_j]
        return TemplateMatch(R, t, scores, vp, ipr, tix, torch.tensor(ids, dtype=torch.long, device=dev))

    def _poses(
        self, tpl: EdgeTemplates, j: torch.Tensor, scale: torch.Tensor, box: torch.Tensor, K: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(b, k) template indices, their scales in px and their (b, k, 4) boxes -> (b, k, 3, 3) R and (b, k, 3) t."""
        b, k = j.shape
        c = (0.5 * (box[..., :2] + box[..., 2:])).reshape(-1, 2)
        s = scale.reshape(-1, 1)
        square = torch.cat([c - 0.5 * s, c + 0.5 * s], dim=1)
        Kk = K[:, None].expand(b, k, 3, 3).reshape(-1, 3, 3)
        jj = j.reshape(-1)
        centre_cam = translation_from_box(square, tpl.center_offset[jj], Kk, tpl.extent_mm[jj])
        R = tpl.R[jj]
        if self.match_settings.ray_correction:
            R = ray_rotation(centre_cam) @ R
        t = centre_cam - R @ tpl.model_center.to(R)
        return R.view(b, k, 3, 3), t.view(b, k, 3)


__all__ = ["MatchSettings", "TemplateMatch", "TemplateMatcher", "chamfer_scores", "placement_boxes", "ray_rotation"]
