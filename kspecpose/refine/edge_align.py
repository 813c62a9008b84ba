"""``EdgeAlignRefiner``: training-free pose refinement by aligning the model's edges to image edges.

The cost is a one-sided chamfer distance: the visible sharp-edge points and silhouette points of the
model, projected at the current pose, look up the distance transform of the crop's Canny edge map
(kornia ``canny`` and ``distance_transform``). The pose is a DeepIM-style delta (rotation about the
object centre, image-plane shift, log depth ratio, :func:`~kspecpose.geometry.apply_pose_delta`)
fitted by Adam, on a gradient chained by hand (no autograd graph: each step is small-tensor work). Every outer iteration re-renders the depth at the current pose to decide which
sharp-edge points are visible and where the silhouette runs, so occluded edges never pull.
Sharp edges are what stays stable on specular parts (paper §III-D), which makes them a natural
training-free cost.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import torch
import torch.nn.functional as F
from kornia.core.check import KORNIA_CHECK, KORNIA_CHECK_SHAPE
from kornia.filters import spatial_gradient

from kspecpose.edges import (
    binary_dilation,
    edge_orientation,
    image_edges,
    orientation_channel,
    oriented_distance_maps,
    sample_binned,
    sample_binned_grad,
    subpixel_edge_offsets,
)
from kspecpose.geometry import crop_and_resize, crop_box_from_pose, crop_intrinsics, crop_scale
from kspecpose.geometry.camera import check_intrinsics, project_points, transform_points
from kspecpose.geometry.pose_update import _project_centre
from kspecpose.refine.refiner import (
    LazyRenderer,
    RefinerResult,
    broadcast_intrinsics,
    check_initial_pose,
    model_diameters,
    model_lookup,
)


# (u, v) of the leftmost, topmost, rightmost and bottommost points, flattened: u0, v1, u2, v3.
_EXTREME_COORDS = torch.tensor([0, 3, 4, 7])


def _pixel_lookup(img: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    # Nearest-pixel read of a (B, 1, H, W) map at (B, P, 2); indices clamped (callers mask out-of-view points).
    H, W = img.shape[-2:]
    u = uv[..., 0].round().long().clamp(0, W - 1)
    v = uv[..., 1].round().long().clamp(0, H - 1)
    flat = img[:, 0].reshape(img.shape[0], -1)
    return torch.gather(flat, 1, v * W + u)


def _rotation_from_axis_angle(r: torch.Tensor) -> torch.Tensor:
    # (B, 3) axis-angle -> (B, 3, 3), Rodrigues' formula as I + A [r]x + B [r]x^2 with A = sin(th) / th and
    # B = (1 - cos(th)) / th^2 = 2 (sin(th / 2) / th)^2 (no cancellation near 0). kornia's conversion (the same matrix to
    # float rounding) evaluates a Taylor and a Rodrigues branch and blends them: three times the ops, in a loop of
    # a few hundred steps where each op's overhead is the cost. Differentiable at r = 0 (the first step's start).
    th = torch.sqrt((r * r).sum(-1) + 1e-20)
    a = torch.sin(th) / th
    h = torch.sin(0.5 * th) / th
    z = torch.zeros_like(th)
    x = torch.stack([z, -r[:, 2], r[:, 1], r[:, 2], z, -r[:, 0], -r[:, 1], r[:, 0], z], dim=-1).reshape(-1, 3, 3)
    return torch.eye(3, dtype=r.dtype, device=r.device) + a[:, None, None] * x + (2.0 * h * h)[:, None, None] * (x @ x)


def _left_jacobian_t(r: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    # J_l(r)^T q for (B, 3) r, q: J_l = I + b1 [r]x + b2 [r]x^2 is the derivative of the rotation vector's exponential
    # (d Exp(r) = [J_l dr]x Exp(r)), so a gradient q in the rotation's own (left) increment is J_l^T q in r.
    # b1 = (1 - cos th) / th^2 = 2 (sin(th / 2) / th)^2; b2 = (th - sin th) / th^3, by its series below 0.05 rad
    # (where float32 cancels).
    th2 = (r * r).sum(-1)
    th = torch.sqrt(th2 + 1e-20)
    h = torch.sin(0.5 * th) / th
    b1 = 2.0 * h * h
    small = th < 0.05
    safe = torch.where(small, torch.ones_like(th), th)
    b2 = torch.where(small, 1.0 / 6.0 - th2 / 120.0 + th2 * th2 / 5040.0, (safe - torch.sin(safe)) / safe**3)
    rq = torch.linalg.cross(r, q)
    return q - b1[:, None] * rq + b2[:, None] * torch.linalg.cross(r, rq)


def _delta_pose(rot, xy, logz, R0, z0, centre, K_inv, axes_cam, S: float):
    # EdgeAlign's pose at its descent parameters: R = Exp(r) R0, turned about the object centre and never about the
    # symmetry axis (r is rot off axes_cam); the centre moved in the image by xy (crop sides) and in depth by exp(logz).
    # Returns r, R, n = ray / ray_z, ray_z and t = n z0 exp(logz).
    r = rot - (rot * axes_cam).sum(-1, keepdim=True) * axes_cam
    uv = centre + xy * S
    ray = torch.einsum("bij,bj->bi", K_inv, torch.cat([uv, torch.ones_like(uv[:, :1])], dim=1))
    n = ray / ray[:, 2:3]
    return r, _rotation_from_axis_angle(r) @ R0, n, ray[:, 2], n * (z0 * torch.exp(logz))[:, None]


def _adam_update(p: torch.Tensor, g: torch.Tensor, m: torch.Tensor, v: torch.Tensor, lr: float, step: int,
                 betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8) -> None:
    # torch.optim.Adam's update of one parameter, op for op (the same numbers): the optimizer's own step (param groups,
    # hooks, checks) cost 1 ms of the 1.2 ms of each of the alignment's few-element steps.
    b1, b2 = betas
    m.lerp_(g, 1 - b1)
    v.mul_(b2).addcmul_(g, g, value=1 - b2)
    denom = (v.sqrt() / (1 - b2**step) ** 0.5).add_(eps)
    p.addcdiv_(m, denom, value=-(lr / (1 - b1**step)))


def _pad_stack(sets: list[torch.Tensor], width: int, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    n = max(1, max(len(s) for s in sets))
    out = like.new_zeros(len(sets), n, width)
    valid = torch.zeros(len(sets), n, dtype=torch.bool, device=like.device)
    for i, s in enumerate(sets):
        out[i, : len(s)] = s
        valid[i, : len(s)] = True
    return out, valid


class EdgeAlignRefiner:
    """Fit poses to an image's edges by gradient descent on a chamfer cost; no training.

    Args:
        models: ``obj_id -> ObjectModel`` mapping, or a sequence of models.
        renderer: a renderer (``.render(models, obj_ids, R, t, K) -> RenderOutput``) for the depth
            and mask that give visibility and silhouettes; default a
            :class:`kspecpose.render.Renderer` (``render_backend``) made on first use.
        render_backend: ``'torch'`` or ``'gl'``.
        crop_size: crop side ``S`` for full-image refinement (:meth:`__call__`).
        pad: crop box side = ``pad`` x projected diameter.
        n_outer: re-render (visibility, silhouette) iterations.
        n_steps: Adam steps per outer iteration.
        lr_rot: rotation step, radians. lr_xy: image shift step as a fraction of the crop side.
        lr_z: log-depth step.
        truncate: the distance cap, as a fraction of the crop side, shrinking from
            ``truncate[0]`` at the first outer iteration to ``truncate[1]`` at the last, so far
            edges pull first and near ones decide the end.
        n_edge_points: sharp-edge points per model (subsampled, seeded).
        n_silhouette: silhouette points per outer iteration.
        sharp_angle_deg: dihedral angle above which a mesh edge counts as sharp.
        canny_low, canny_high, canny_sigma: kornia ``canny`` settings for the image edge map.
        color_edges: Canny on the crop's colour gradient (:func:`~kspecpose.edges.color.color_canny`).
        min_brightness: a crop darker than this at its bright end is brightened to it before Canny
            (:func:`~kspecpose.edges.exposure_gain`: an underexposed photo aligns as a well-exposed one); 0: off.
        blur_reference: as ``VerifySettings.blur_reference``, for the crops whose scale is known (:meth:`distance_maps`'s
            ``scale``); 0: off.
        deblur_nsr: as ``VerifySettings.deblur_nsr`` (a crop with a round blur deconvolved instead of gained); 0: off.
        symmetric: ``True`` freezes the rotation about a model's continuous symmetry axis
            (it cannot be seen, so Adam would only drift along it); ``None`` does so for the models
            whose ``symmetries`` list a continuous axis; ``False`` never.
        visibility_tol: depth tolerance of the visibility test, as a fraction of the diameter.
        orientation_bins: directional chamfer matching: a model point is matched only to image
            edges of similar orientation (within about 1.5 bins of ``180 / orientation_bins`` degrees);
            1 turns it off. Dense edge maps (bolt holes, reflections) have far fewer false matches.
        box_weight: with exact boxes (``refine_crop(box=...)``), px of cost per px by which a box side reaches past
            the projected points beyond a 1-px slack: the box holds an outline that the image's edges may not show (a
            lit side as bright as the background), which would otherwise let the fit shrink away from it. 0: off.
        subpixel: distances to the image edges' sub-pixel positions (:func:`~kspecpose.edges.subpixel_edge_offsets`)
            rather than to their pixel centres, so the depth is set by the edges to a fraction of a pixel.

    Convention:
        Poses are object-to-camera, mm; ``K_crop`` is the crop's intrinsics (pixel centres at
        integers). The cost is in crop pixels, averaged over the points and capped.

    Example:
        >>> import trimesh
        >>> from kspecpose.objects import ObjectModel
        >>> from kspecpose.render import Renderer
        >>> cube = ObjectModel.from_trimesh(trimesh.creation.box((30.0, 30.0, 30.0)), obj_id=1)
        >>> K = torch.tensor([[[120.0, 0.0, 31.5], [0.0, 120.0, 31.5], [0.0, 0.0, 1.0]]])
        >>> R = torch.tensor([[[0.8, 0.0, 0.6], [0.0, 1.0, 0.0], [-0.6, 0.0, 0.8]]]); t = torch.tensor([[0.0, 0.0, 200.0]])
        >>> edges = Renderer(64, 64, backend="torch").render({1: cube}, [1], R, t, K).edges   # image edges at the true pose
        >>> ea = EdgeAlignRefiner({1: cube}, crop_size=64, n_outer=2, n_steps=20)
        >>> res = ea.refine_crop(torch.zeros(1, 3, 64, 64), K, [1], R, t + torch.tensor([[2.0, -1.0, 0.0]]), edge_map=edges)
        >>> bool((res.t - t)[:, :2].norm() < 1.0), bool(res.cost[-1] < res.cost[0]), res.cost.shape   # x, y: 2.2 mm -> < 1 mm
        (True, True, torch.Size([3, 1]))
    """

    def __init__(
        self,
        models: Mapping[int, Any] | Sequence[Any],
        renderer: Any | None = None,
        render_backend: str = "torch",
        crop_size: int = 240,
        pad: float = 1.5,
        n_outer: int = 4,
        n_steps: int = 30,
        lr_rot: float = 0.01,
        lr_xy: float = 0.003,
        lr_z: float = 0.005,
        truncate: tuple[float, float] = (0.1, 0.03),
        n_edge_points: int = 2000,
        n_silhouette: int = 400,
        sharp_angle_deg: float = 40.0,
        canny_low: float = 0.1,
        canny_high: float = 0.2,
        canny_sigma: float = 1.0,
        color_edges: bool = False,
        min_brightness: float = 0.7,
        blur_reference: float = 0.5,
        deblur_nsr: float = 0.0,
        symmetric: bool | None = None,
        visibility_tol: float = 0.02,
        orientation_bins: int = 8,
        subpixel: bool = True,
        box_weight: float = 0.0,
    ) -> None:
        KORNIA_CHECK(int(n_outer) >= 1 and int(n_steps) >= 0, "EdgeAlignRefiner: n_outer must be >= 1 and n_steps >= 0")
        KORNIA_CHECK(len(truncate) == 2 and min(truncate) > 0, f"EdgeAlignRefiner: truncate must be two fractions > 0, got {truncate}")
        self.models = model_lookup(models)
        self.crop_size = int(crop_size)
        self.pad = float(pad)
        self.n_outer = int(n_outer)
        self.n_steps = int(n_steps)
        self.lr_rot, self.lr_xy, self.lr_z = float(lr_rot), float(lr_xy), float(lr_z)
        self.truncate = (float(truncate[0]), float(truncate[1]))
        self.n_edge_points = int(n_edge_points)
        self.n_silhouette = int(n_silhouette)
        self.sharp_angle_deg = float(sharp_angle_deg)
        self.canny_low, self.canny_high, self.canny_sigma = float(canny_low), float(canny_high), float(canny_sigma)
        self.color_edges = bool(color_edges)
        KORNIA_CHECK(0.0 <= float(min_brightness) <= 1.0, f"EdgeAlignRefiner: min_brightness must be in [0, 1], got {min_brightness}")
        self.min_brightness = float(min_brightness)
        KORNIA_CHECK(float(blur_reference) >= 0.0, f"EdgeAlignRefiner: blur_reference must be >= 0 px (0: off), got {blur_reference}")
        self.blur_reference = float(blur_reference)
        KORNIA_CHECK(float(deblur_nsr) >= 0.0, f"EdgeAlignRefiner: deblur_nsr must be >= 0 (0: off), got {deblur_nsr}")
        self.deblur_nsr = float(deblur_nsr)
        self.symmetric = symmetric
        self.visibility_tol = float(visibility_tol)
        KORNIA_CHECK(int(orientation_bins) >= 1, f"EdgeAlignRefiner: orientation_bins must be >= 1, got {orientation_bins}")
        self.orientation_bins = int(orientation_bins)
        self.subpixel = bool(subpixel)
        KORNIA_CHECK(float(box_weight) >= 0, f"EdgeAlignRefiner: box_weight must be >= 0, got {box_weight}")
        self.box_weight = float(box_weight)
        self.renderer = LazyRenderer(self.crop_size, self.crop_size, render_backend, 1.0, self.sharp_angle_deg, renderer)
        self._edge_points: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}

    # ------------------------------------------------------------------ inputs
    def edge_map(self, crop: torch.Tensor, scale: torch.Tensor | None = None) -> torch.Tensor:
        """(B, 1, S, S) binary Canny edges of an RGB (or grey) crop in [0, 1]; ``scale``: (B,) crop px per image px."""
        KORNIA_CHECK_SHAPE(crop, ["B", "C", "H", "W"])
        return image_edges(crop if crop.shape[1] == 3 else crop[:, :1], self.canny_low, self.canny_high, self.canny_sigma,
                           color=self.color_edges and crop.shape[1] == 3, min_brightness=self.min_brightness,
                           blur_reference=self.blur_reference, scale=scale, deblur_nsr=self.deblur_nsr)

    def edge_settings(self) -> tuple:
        """What :meth:`distance_maps` of a crop depends on besides the crop (e.g. a memo's key)."""
        return (self.canny_low, self.canny_high, self.canny_sigma, self.color_edges, self.min_brightness,
                self.blur_reference, self.deblur_nsr, self.subpixel, self.orientation_bins)

    def distance_maps(
        self, crop: torch.Tensor | None, edge_map: torch.Tensor | None = None, valid: torch.Tensor | None = None,
        scale: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """(B, O, S, S) oriented distance maps of a crop's edges (Canny of ``crop`` unless ``edge_map`` is given), px.

        ``scale``: (B,) crop px per image px, for ``blur_reference`` (``None``: no blur gain).
        """
        offsets = None
        if edge_map is None:
            KORNIA_CHECK(crop is not None, "EdgeAlignRefiner: give a crop, an edge map or distance maps")
            KORNIA_CHECK_SHAPE(crop, ["B", "C", "H", "W"])
            edge_map = self.edge_map(crop.float(), scale)
            if self.subpixel:
                offsets = subpixel_edge_offsets(crop.float(), edge_map, self.canny_sigma, self.color_edges and crop.shape[1] == 3)
        KORNIA_CHECK_SHAPE(edge_map, ["B", "1", "H", "W"])
        if valid is not None:
            KORNIA_CHECK(valid.shape == edge_map.shape, f"valid: expected shape {tuple(edge_map.shape)}, got {tuple(valid.shape)}")
            # Canny fires on the step into the zero padding: keep only edges well inside the image.
            inside = ~binary_dilation(~(valid > 0.5), 2)
            edge_map = edge_map * inside
        S = float(max(edge_map.shape[-2:]))
        with torch.no_grad():
            on = (edge_map > 0.5).float()
            # A tighter structure-tensor window than the templates' (rho 1.5): the fit needs orientations right
            # next to corners, where a wide window mixes the two edges.
            return oriented_distance_maps(on, edge_orientation(on, rho=1.0, where=on > 0.5), self.orientation_bins, empty_distance=S, offsets=offsets)

    def model_edge_points(self, obj_id: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Points along a model's sharp edges and the edges' unit directions, both (P, 3), mm, model frame.

        Every ``diameter / 200`` mm along each edge, at most ``n_edge_points`` (seeded subsample).
        """
        if obj_id not in self._edge_points:
            m = self.models[obj_id]
            e = m.sharp_edges(self.sharp_angle_deg)
            v = torch.from_numpy(m.vertices).float()
            a, b = v[e[:, 0]], v[e[:, 1]]
            length = (b - a).norm(dim=1)
            n = torch.clamp(torch.ceil(length / (m.diameter / 200.0)), min=1).long()
            seg = torch.repeat_interleave(torch.arange(len(e)), n)
            # Midpoints of n equal pieces per edge: no point twice at a shared vertex.
            frac = (torch.arange(int(n.sum())) - torch.repeat_interleave(torch.cumsum(n, 0) - n, n) + 0.5) / n[seg]
            pts = a[seg] + (b - a)[seg] * frac[:, None]
            tangents = ((b - a) / length.clamp_min(1e-12)[:, None])[seg]
            if len(pts) > self.n_edge_points:
                keep = torch.randperm(len(pts), generator=torch.Generator().manual_seed(int(obj_id)))[: self.n_edge_points]
                pts, tangents = pts[keep], tangents[keep]
            self._edge_points[obj_id] = (pts, tangents)
        return self._edge_points[obj_id]

    def _symmetry_axes(self, ids: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        # (B, 3) unit model-frame axis of the frozen rotation, zeros where none is frozen.
        axes = like.new_zeros(len(ids), 3)
        if self.symmetric is False:
            return axes
        for i, oid in enumerate(ids.tolist()):
            cont = (self.models[oid].symmetries or {}).get("symmetries_continuous") or []
            if cont:
                a = torch.as_tensor(cont[0]["axis"], dtype=like.dtype, device=like.device).reshape(3)
                axes[i] = a / a.norm().clamp_min(1e-12)
        return axes

    def _points(
        self, ids: torch.Tensor, R: torch.Tensor, t: torch.Tensor, K: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """What to align at this pose: model-frame points (B, 3, M), weights (B, M) summing to 1 per
        sample, and each point's orientation bin (B, M), fixed until the next re-render."""
        r = self.renderer.render(self.models, ids, R, t, K, edges=False)
        depth = r.depth.to(t.dtype)
        mask = r.mask.to(t.dtype)
        H, W = depth.shape[-2:]
        diam = model_diameters(self.models, ids, t)
        nb = self.orientation_bins
        # Edge points on a silhouette project half on background: read the nearest object depth there.
        filled = torch.where(depth > 0, depth, F.max_pool2d(depth, 3, 1, 1))
        edge_sets, edge_bins = [], []
        for i, oid in enumerate(ids.tolist()):
            P, T = (x.to(t) for x in self.model_edge_points(oid))
            if len(P) == 0:
                edge_sets.append(P)
                edge_bins.append(P.new_zeros(0, 1))
                continue
            cam = transform_points(R[i : i + 1], t[i : i + 1], P)
            uv = project_points(cam, K[i : i + 1])
            inside = (uv[..., 0] > -0.5) & (uv[..., 0] < W - 0.5) & (uv[..., 1] > -0.5) & (uv[..., 1] < H - 0.5)
            d = _pixel_lookup(filled[i : i + 1], uv)
            vis = (inside & (d > 0) & (cam[..., 2] <= d + self.visibility_tol * diam[i]))[0]
            tip = project_points(transform_points(R[i : i + 1], t[i : i + 1], P[vis] + 0.01 * diam[i] * T[vis]), K[i : i + 1])
            tau = (tip - uv[:, vis])[0]
            normal = torch.atan2(tau[:, 1], tau[:, 0]) + 0.5 * math.pi
            edge_sets.append(P[vis])
            edge_bins.append(orientation_channel(normal, nb).to(t)[:, None])
        # Silhouette: mask pixels with a background neighbour, moved half a pixel outwards onto the
        # contour (else the fit grows the object by that much) and back-projected with their depth.
        g = spatial_gradient(mask, mode="sobel")[:, 0]  # (B, 2, H, W), points into the object
        inner = r.mask.bool()
        border = inner & binary_dilation(~inner, 1)
        K_inv = torch.linalg.inv(K)
        sil_sets, sil_bins = [], []
        for i in range(len(ids)):
            vu = border[i, 0].nonzero()
            if len(vu) > self.n_silhouette:
                vu = vu[torch.linspace(0, len(vu) - 1, self.n_silhouette, device=vu.device).round().long()]
            z = depth[i, 0][vu[:, 0], vu[:, 1]]
            n = g[i][:, vu[:, 0], vu[:, 1]].T  # (P, 2) inward normals (u, v)
            n = n / n.norm(dim=1, keepdim=True).clamp_min(1e-12)
            uv = torch.stack([vu[:, 1].to(t), vu[:, 0].to(t)], dim=-1) - 0.5 * n
            cam = (torch.cat([uv, torch.ones_like(z)[:, None]], dim=-1) @ K_inv[i].T) * z[:, None]
            sil_sets.append((cam - t[i]) @ R[i])  # R^T (x - t), row-vector form
            sil_bins.append(orientation_channel(torch.atan2(n[:, 1], n[:, 0]), nb).to(t)[:, None])
        e_pts, e_ok = _pad_stack(edge_sets, 3, t)
        s_pts, s_ok = _pad_stack(sil_sets, 3, t)
        e_bin, _ = _pad_stack(edge_bins, 1, t)
        s_bin, _ = _pad_stack(sil_bins, 1, t)
        pts = torch.cat([e_pts, s_pts], dim=1).transpose(1, 2).contiguous()
        bins = torch.cat([e_bin, s_bin], dim=1)[..., 0].long()
        # Each non-empty set gets half the weight: a long silhouette should not drown the inner edges.
        e_w = e_ok.to(t.dtype) / e_ok.sum(1, keepdim=True).clamp_min(1)
        s_w = s_ok.to(t.dtype) / s_ok.sum(1, keepdim=True).clamp_min(1)
        w = torch.cat([e_w, s_w], dim=1)
        return pts, w / w.sum(1, keepdim=True).clamp_min(1e-12), bins

    @staticmethod
    def _with_box_extremes(pts, w, bins, R, t, K, box: torch.Tensor, box_weight: float):
        # The box cost reads the outline's extent at four points: the leftmost, topmost, rightmost and bottommost of
        # the pose's points, chosen at each re-render and appended (weight 0 in the chamfer). Taking the extremes of
        # all points at every descent step instead made EdgeAlign a fifth slower. Returns the extended points and
        # the box terms (sign, offset) of _cost: sign * (u0, v1, u2, v3) + offset is box_weight x (reach - 1 px),
        # reach = (u0 - x1, v1 - y1, x2 - u2, y2 - v3).
        uv = project_points(torch.baddbmm(t[:, :, None], R, pts).transpose(1, 2), K)
        on = (w > 0)[..., None]
        lo = torch.where(on, uv, torch.full_like(uv, float("inf"))).argmin(1)
        hi = torch.where(on, uv, torch.full_like(uv, float("-inf"))).argmax(1)
        idx = torch.stack([lo[:, 0], lo[:, 1], hi[:, 0], hi[:, 1]], 1)  # (B, 4)
        ext = torch.gather(pts, 2, idx[:, None, :].expand(-1, 3, -1))
        bw = (box_weight * on[..., 0].any(1).to(t.dtype))[:, None]  # no points, no extent
        sign = torch.tensor([1.0, 1.0, -1.0, -1.0], dtype=box.dtype, device=box.device) * bw
        offset = (torch.cat([-box[:, :2], box[:, 2:]], 1) - 1.0) * bw
        return (torch.cat([pts, ext], 2), torch.cat([w, torch.zeros_like(w[:, :4])], 1),
                torch.cat([bins, torch.zeros_like(bins[:, :4])], 1), (sign, offset))

    @staticmethod
    def _cost(dist, pts, w, bins, R, t, K, cap: float, box_terms: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        # pts (B, 3, M), coordinate-major: R @ pts is several times faster on a CPU than (B, M, 3) @ R^T.
        uv = project_points(torch.baddbmm(t[:, :, None], R, pts).transpose(1, 2), K)
        d = sample_binned(dist, uv, bins, outside=cap).clamp(max=cap)
        cost = (w * d).sum(dim=1)
        if box_terms is None:
            return cost
        # The last four points are the outline's extremes (_with_box_extremes). The descent is small-tensor work:
        # few ops per step is what keeps it cheap.
        sign, offset = box_terms
        e = uv[:, -4:].reshape(-1, 8)[:, _EXTREME_COORDS]
        return cost + torch.addcmul(offset, e, sign).clamp_min(0).sum(1)

    # ------------------------------------------------------------------ refine
    def refine_crop(
        self,
        crop: torch.Tensor,
        K_crop: torch.Tensor,
        obj_ids: torch.Tensor | Sequence[int] | int,
        R: torch.Tensor,
        t: torch.Tensor,
        edge_map: torch.Tensor | None = None,
        valid: torch.Tensor | None = None,
        dist: torch.Tensor | None = None,
        box: torch.Tensor | None = None,
        scale: torch.Tensor | None = None,
    ) -> RefinerResult:
        """Refine poses on crops (e.g. the refine data's crops, or the learned refiner's last crop).

        Args:
            crop: (B, 3, S, S) RGB crop in [0, 1] (ignored where ``edge_map`` is given).
            K_crop: (B, 3, 3) the crop's intrinsics.
            obj_ids: (B,) object ids.
            R: (B, 3, 3), t: (B, 3) initial poses, mm.
            edge_map: (B, 1, S, S) image edges in [0, 1] to align to, instead of Canny on ``crop``.
            valid: (B, 1, S, S) where the crop lies inside its source image (> 0.5); edges near the
                rest (the border of zero padding) are dropped. ``None``: all of the crop.
            dist: (B, O, S, S) :meth:`distance_maps` computed already (e.g. one per box, shared by several
                hypotheses through ``expand``); then ``crop``, ``edge_map`` and ``valid`` are not read.
            box: (B, 4) the parts' exact visible boxes in crop pixels (continuous, pixel centres at integers), for
                ``box_weight``; ``None``: no box cost.
            scale: (B,) crop px per image px, for ``blur_reference`` (``None``: no blur gain).

        Returns:
            :class:`RefinerResult` with one entry per outer iteration and ``cost`` (N + 1, B),
            the capped chamfer cost in pixels; ``R, t`` is the pose of lowest cost seen.
        """
        ids = check_initial_pose(R, t, obj_ids, self.models)
        B = R.shape[0]
        check_intrinsics(K_crop, B)
        if dist is None:
            dist = self.distance_maps(crop, edge_map, valid, scale)
        KORNIA_CHECK_SHAPE(dist, ["B", "C", "H", "W"])
        KORNIA_CHECK(dist.shape[0] == B, f"EdgeAlignRefiner: {dist.shape[0]} distance maps for {B} poses")
        S = float(max(dist.shape[-2:]))
        R, t, K = R.detach().float(), t.detach().float(), K_crop.detach().float()
        axes = self._symmetry_axes(ids, t)
        cap_end = self.truncate[1] * S
        if box is not None:
            KORNIA_CHECK_SHAPE(box, ["B", "4"])
            box = box.detach().float()
        use_box = box is not None and self.box_weight > 0

        def points(R: torch.Tensor, t: torch.Tensor):
            pts, w, bins = self._points(ids, R, t, K)
            if not use_box:
                return pts, w, bins, None
            return self._with_box_extremes(pts, w, bins, R, t, K, box, self.box_weight)

        Rs, ts, costs = [R], [t], []
        # The descent chains its own gradient (_cost_grad): no autograd graph, whatever the caller's grad mode.
        with torch.no_grad():
            for k in range(self.n_outer):
                frac = k / max(1, self.n_outer - 1)
                cap = (self.truncate[0] + (self.truncate[1] - self.truncate[0]) * frac) * S
                pts, w, bins, terms = points(R, t)
                costs.append(self._cost(dist, pts, w, bins, R, t, K, cap_end, terms))
                R, t = self._descend(dist, pts, w, bins, R, t, K, axes, cap, S, terms)
                Rs.append(R)
                ts.append(t)
            pts, w, bins, terms = points(R, t)
            costs.append(self._cost(dist, pts, w, bins, R, t, K, cap_end, terms))
        cost = torch.stack(costs)
        R_iters, t_iters = torch.stack(Rs), torch.stack(ts)
        best = cost.argmin(dim=0)
        b = torch.arange(B, device=R.device)
        return RefinerResult(R=R_iters[best, b], t=t_iters[best, b], R_iters=R_iters, t_iters=t_iters, cost=cost)

    @staticmethod
    def _cost_grad(dist, pts, w, bins, R, t, K, cap: float, box_terms=None) -> tuple[torch.Tensor, torch.Tensor]:
        """The gradient of :meth:`_cost` (summed over the batch) in the camera-frame pose: (B, 3, 3) in ``R`` and
        (B, 3) in ``t``, chained by hand (the descent's steps are small-tensor work, where autograd's graph costs more
        than the arithmetic)."""
        cam = torch.baddbmm(t[:, :, None], R, pts)  # (B, 3, M)
        z = cam[:, 2].clamp(min=1e-6)
        x, y = cam[:, 0] / z, cam[:, 1] / z
        fx, fy, sk = K[:, 0, 0, None], K[:, 1, 1, None], K[:, 0, 1, None]
        u = fx * x + sk * y + K[:, 0, 2, None]
        v = fy * y + K[:, 1, 2, None]
        uv = torch.stack([u, v], -1)
        val, d_u, d_v = sample_binned_grad(dist, uv, bins, outside=cap)
        live = (w * (val <= cap).to(w.dtype))[..., None]  # the cap's clamp passes no gradient above it
        g_uv = live * torch.stack([d_u, d_v], -1)  # (B, M, 2)
        if box_terms is not None:
            # The box terms read the extremes' coordinates that _cost reads (_EXTREME_COORDS of the last four points).
            sign, offset = box_terms
            e = uv[:, -4:].reshape(-1, 8)[:, _EXTREME_COORDS]
            g_ext = torch.zeros_like(g_uv[:, -4:]).reshape(-1, 8)
            g_ext[:, _EXTREME_COORDS] = sign * (torch.addcmul(offset, e, sign) >= 0).to(sign.dtype)
            g_uv = torch.cat([g_uv[:, :-4], g_uv[:, -4:] + g_ext.reshape(-1, 4, 2)], 1)
        a, b = g_uv[..., 0] / z, g_uv[..., 1] / z
        g_cam = torch.stack([a * fx, a * sk + b * fy, -(a * (u - K[:, 0, 2, None]) + b * (v - K[:, 1, 2, None]))], 1)
        g_cam = g_cam * (cam[:, 2:3] >= 1e-6).to(g_cam.dtype)
        return torch.bmm(g_cam, pts.transpose(1, 2)), g_cam.sum(2)

    def _descend(self, dist, pts, w, bins, R0, t0, K, axes, cap: float, S: float, box_terms=None) -> tuple[torch.Tensor, torch.Tensor]:
        B = R0.shape[0]
        rot = R0.new_zeros(B, 3)
        xy = R0.new_zeros(B, 2)
        logz = R0.new_zeros(B)
        groups = [(rot, self.lr_rot), (xy, self.lr_xy), (logz, self.lr_z)]
        moments = [(torch.zeros_like(p), torch.zeros_like(p)) for p, _ in groups]
        axes_cam = torch.einsum("bij,bj->bi", R0, axes)
        # apply_pose_delta's update with what does not change hoisted out of the steps (its checks, the projected
        # centre, the solve with K): the steps are small-tensor work, where each op's overhead is the cost.
        K_inv = torch.linalg.inv(K)
        fixed = (R0, t0[:, 2], _project_centre(t0, K), K_inv, axes_cam, S)

        for i in range(self.n_steps):
            # Cosine decay: large steps find the basin, small ones settle without Adam's jitter.
            scale = 0.5 * (1.0 + math.cos(math.pi * i / max(1, self.n_steps)))
            r, R, n, ray_z, t = _delta_pose(rot, xy, logz, *fixed)
            g_R, g_t = self._cost_grad(dist, pts, w, bins, R, t, K, cap, box_terms)
            # R = Exp(r) R0: the rotation's increment is vee of the skew part of g_R R^T, then J_l^T, then the
            # projection off the symmetry axis.
            N = g_R @ R.transpose(1, 2)
            q = torch.stack([N[:, 2, 1] - N[:, 1, 2], N[:, 0, 2] - N[:, 2, 0], N[:, 1, 0] - N[:, 0, 1]], 1)
            g_r = _left_jacobian_t(r, q)
            g_rot = g_r - (g_r * axes_cam).sum(-1, keepdim=True) * axes_cam
            # t = n s with n = ray / ray_z (n_z = 1), ray = K^-1 (centre + xy S, 1), s = z0 exp(logz) = t_z.
            g_n = g_t * t[:, 2:3]
            g_ray = (g_n - F.pad((g_n * n).sum(-1, keepdim=True), (2, 0))) / ray_z[:, None]
            g_xy = S * torch.einsum("bij,bi->bj", K_inv[:, :, :2], g_ray)
            g_logz = (g_t * t).sum(-1)
            for (p, lr), (m, v), g in zip(groups, moments, (g_rot, g_xy, g_logz)):
                _adam_update(p, g, m, v, lr * scale, i + 1)
        _, R, _, _, t = _delta_pose(rot, xy, logz, *fixed)
        return R, t

    def __call__(
        self,
        image: torch.Tensor,
        K: torch.Tensor,
        obj_ids: torch.Tensor | Sequence[int] | int,
        R: torch.Tensor,
        t: torch.Tensor,
    ) -> RefinerResult:
        """Refine poses in full images: crop around each initial pose, then :meth:`refine_crop`.

        Args:
            image: (B, 3, H, W) RGB in [0, 1]; K: (B, 3, 3), (1, 3, 3) or (3, 3); obj_ids: (B,);
            R: (B, 3, 3), t: (B, 3) initial poses, mm.

        Returns:
            :class:`RefinerResult` (poses are camera-frame, so they hold for the full image).
        """
        KORNIA_CHECK_SHAPE(image, ["B", "3", "H", "W"])
        ids = check_initial_pose(R, t, obj_ids, self.models)
        B = R.shape[0]
        K = broadcast_intrinsics(K, B).to(t)
        box = crop_box_from_pose(t, K, model_diameters(self.models, ids, t), self.pad)
        crop = crop_and_resize(image.to(t), box, self.crop_size)
        valid = crop_and_resize(torch.ones_like(image[:, :1], dtype=t.dtype), box, self.crop_size)
        res = self.refine_crop(crop, crop_intrinsics(K, box, self.crop_size), ids, R, t, valid=valid,
                               scale=crop_scale(box, self.crop_size))
        res.boxes = box[None]
        return res
