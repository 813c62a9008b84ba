"""Turn the rough net's bins and offset into a pose: rotation from the bins, translation from the box (SSD-6D style).

Convention (depth from the box):
    ``box`` is the square **crop box** in the full image that the net's input crop was cut from, built as the data
    module builds ``RoughBatch.box``: ``square_box(tight_box, pad)``, where ``tight_box`` is the object's projected
    2D box (the GT box in training, the detector's box at inference). So ``side(box) / pad`` is the projected
    extent ``max(w, h)`` of the object. The projected object origin is ``centre(box) + offset * side(box)``.

    1. First guess (``translation_from_box`` with ``diameter * pad``): the tight box spans the projected
       diameter, ``z0 = f * diameter * pad / side(box)``, ``t0`` on the ray through the projected origin.
    2. Depth refinement (``refine_depth=True``): the tight box of the *decoded rotation* is usually smaller than
       the diameter, so the model's convex-hull vertices are projected at ``(R, t)`` and ``z`` is scaled by
       ``extent / (side(box) / pad)`` (``t`` stays on the same ray), a few fixed-point steps. This is exact when
       the rotation is right and the tight box is the full (amodal) projected box; with a visible-only box of an
       occluded object the depth comes out too large, which the refiner has to absorb.

Convention (egocentric or allocentric bins):
    A crop looks the same wherever the object sits in the image only up to the rotation that turns the optical
    axis onto the object's ray (up to ~28 deg off-axis at a RealSense's 640x480). With ``allocentric=False`` (the
    data module's ``RoughBatch.vp/ipr``) the bins classify the camera-frame rotation ``R``; with
    ``allocentric=True`` they classify ``R_allo = R_ray^T R`` (:func:`ray_rotation`), what the crop shows, and
    decoding turns it back with the ray through the predicted centre.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from kornia.core.check import KORNIA_CHECK, KORNIA_CHECK_SHAPE
from kornia.geometry.conversions import axis_angle_to_rotation_matrix

from kspecpose.geometry import ViewpointBins, project_points, transform_points, translation_from_box
from kspecpose.geometry.crops import check_boxes
from kspecpose.models.rough_net import RoughPoseOutput
from kspecpose.objects import ObjectModel

DECODE_MODES = ("argmax", "topk_blend")


def extent_points(model: ObjectModel, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """(N, 3) points whose projection has the same 2D bounding box as the whole model: its convex-hull vertices (mm).

    trimesh caches the hull on the mesh, so repeated calls are cheap.
    """
    try:
        pts = model.mesh.convex_hull.vertices
    except Exception:  # flat or degenerate meshes: qhull fails, all vertices give the same box
        pts = model.vertices
    return torch.as_tensor(pts, dtype=torch.float64).to(dtype)


def stack_extent_points(models: Sequence[ObjectModel], dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """(B, N, 3) extent points of several models, padded to one N by repeating each model's first point.

    Repeated points do not change a bounding box, so the padding is harmless.
    """
    pts = [extent_points(m, dtype) for m in models]
    n = max(p.shape[0] for p in pts)
    return torch.stack([torch.cat([p, p[:1].expand(n - p.shape[0], 3)]) for p in pts])


def ray_rotation(ray: torch.Tensor) -> torch.Tensor:
    """The smallest rotation that turns the optical axis ``e_z`` onto ``ray``.

    Args:
        ray: (B, 3) directions in the camera frame (any length, ``z > 0``), e.g. ``t`` or ``K^-1 (u, v, 1)``.

    Returns:
        (B, 3, 3) rotations ``R_ray`` with ``R_ray e_z = ray / |ray|``.

    Example:
        >>> R = ray_rotation(torch.tensor([[3., 0., 4.]]))
        >>> torch.allclose(R @ torch.tensor([0., 0., 1.]), torch.tensor([[0.6, 0., 0.8]]), atol=1e-4)
        True
    """
    KORNIA_CHECK_SHAPE(ray, ["B", "3"])
    r = torch.nn.functional.normalize(ray, dim=-1)
    ez = torch.zeros_like(r)
    ez[:, 2] = 1.0
    axis = torch.linalg.cross(ez, r, dim=-1)
    sin = axis.norm(dim=-1, keepdim=True)
    angle = torch.atan2(sin, r[:, 2:3])
    # angle / sin -> 1 on the optical axis, where the axis is undefined but the rotation is the identity.
    scale = torch.where(sin > 1e-8, angle / sin.clamp(min=1e-8), torch.ones_like(sin))
    return axis_angle_to_rotation_matrix(axis * scale)


def egocentric_to_allocentric(R: torch.Tensor, ray: torch.Tensor) -> torch.Tensor:
    """``R_allo = R_ray^T R``: the rotation as a camera looking straight at the object would see it. (B, 3, 3)."""
    return ray_rotation(ray).transpose(-1, -2) @ R


def allocentric_to_egocentric(R_allo: torch.Tensor, ray: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`egocentric_to_allocentric`: ``R = R_ray R_allo``. (B, 3, 3)."""
    return ray_rotation(ray) @ R_allo


def centre_ray(box: torch.Tensor, offset: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """(B, 3) camera-frame ray ``K^-1 (u, v, 1)`` through the projected origin ``centre(box) + offset * side``."""
    side = (box[:, 2:] - box[:, :2]).amax(dim=1, keepdim=True)
    uv = 0.5 * (box[:, :2] + box[:, 2:]) + offset.to(box) * side
    return torch.linalg.solve(K.to(box), torch.cat([uv, torch.ones_like(uv[:, :1])], dim=1).unsqueeze(-1)).squeeze(-1)


def _project_to_so3(M: torch.Tensor) -> torch.Tensor:
    U, _, Vh = torch.linalg.svd(M)
    d = torch.det(U @ Vh)
    D = torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), d], dim=-1))
    return U @ D @ Vh


def rotation_from_logits(
    vp_logits: torch.Tensor,
    ipr_logits: torch.Tensor,
    bins: ViewpointBins,
    mode: str = "argmax",
    k: int = 4,
    max_angle_deg: float = 30.0,
    temperature: float = 1.0,
) -> torch.Tensor:
    """Rotation from viewpoint and in-plane logits.

    Args:
        vp_logits: (B, V); ipr_logits: (B, I); ``bins`` must have ``V`` viewpoints and ``I`` in-plane bins.
        mode: ``'argmax'``: the bin centre of the most likely viewpoint and in-plane bins.
            ``'topk_blend'``: the ``k`` most likely joint classes (``log p_vp + log p_ipr``), those within
            ``max_angle_deg`` of the best one averaged with softmax(score / temperature) weights and projected
            back onto SO(3): sub-bin resolution where neighbouring bins share the probability, while far modes
            (another answer altogether) are left out instead of being averaged in.

    Returns:
        (B, 3, 3) object-to-camera rotations.

    Example:
        >>> bins = ViewpointBins(64, 60)
        >>> R = rotation_from_logits(torch.randn(2, 64), torch.randn(2, 60), bins, mode="topk_blend")
        >>> bool(torch.allclose(R @ R.transpose(1, 2), torch.eye(3).expand(2, 3, 3), atol=1e-5))
        True
    """
    KORNIA_CHECK(mode in DECODE_MODES, f"decode mode must be one of {DECODE_MODES}, got {mode!r}")
    KORNIA_CHECK_SHAPE(vp_logits, ["B", str(bins.num_viewpoints)])
    KORNIA_CHECK_SHAPE(ipr_logits, [str(vp_logits.shape[0]), str(bins.num_inplane)])
    if mode == "argmax":
        return bins.decode(vp_logits.argmax(dim=1), ipr_logits.argmax(dim=1))
    KORNIA_CHECK(k >= 1 and temperature > 0, "topk_blend: k must be >= 1 and temperature > 0")
    B, I = ipr_logits.shape
    score = vp_logits.float().log_softmax(1)[:, :, None] + ipr_logits.float().log_softmax(1)[:, None, :]
    top, idx = score.reshape(B, -1).topk(min(k, score[0].numel()), dim=1)  # (B, k)
    Rk = bins.decode((idx // I).reshape(-1), (idx % I).reshape(-1)).reshape(B, -1, 3, 3)
    rel = Rk[:, :1].transpose(-1, -2) @ Rk
    cos = ((rel.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) / 2.0).clamp(-1.0, 1.0)
    near = cos >= math.cos(math.radians(max_angle_deg))  # the best candidate is always near itself
    w = torch.where(near, top / temperature, torch.full_like(top, -torch.inf)).softmax(dim=1)
    return _project_to_so3((w[:, :, None, None] * Rk).sum(1))


def translation_from_rough(
    R: torch.Tensor,
    offset: torch.Tensor,
    box: torch.Tensor,
    K: torch.Tensor,
    diameter: torch.Tensor | float,
    points: torch.Tensor | None = None,
    pad: float = 1.0,
    iters: int = 3,
) -> torch.Tensor:
    """Translation from the crop box, the predicted offset and (optionally) the decoded rotation's projected extent.

    See the module docstring for the convention.

    Args:
        R: (B, 3, 3) decoded rotation.
        offset: (B, 2) projected origin minus box centre, divided by the box side.
        box: (B, 4) square crop box ``(x1, y1, x2, y2)`` in the image of ``K``.
        K: (B, 3, 3) intrinsics of the full image.
        diameter: scalar or (B,) model diameters, mm.
        points: (N, 3) or (B, N, 3) extent points (:func:`extent_points`), or ``None`` for the diameter-only guess.
        pad: the factor the crop box was enlarged by around the object's tight box.
        iters: depth fixed-point steps when ``points`` is given.

    Returns:
        (B, 3) translation, mm.

    Example:
        >>> K = torch.tensor([[[500., 0., 320.], [0., 500., 240.], [0., 0., 1.]]])
        >>> box = torch.tensor([[270., 190., 370., 290.]])  # a 100 px crop box made with pad 1
        >>> t = translation_from_rough(torch.eye(3)[None], torch.zeros(1, 2), box, K, 100.0)
        >>> torch.allclose(t, torch.tensor([[0., 0., 500.]]), atol=1e-4)
        True
    """
    check_boxes(box)
    KORNIA_CHECK_SHAPE(R, ["B", "3", "3"])
    KORNIA_CHECK_SHAPE(K, [str(R.shape[0]), "3", "3"])
    KORNIA_CHECK(box.shape[0] == R.shape[0] and offset.shape[0] == R.shape[0], "R, offset, box batch sizes differ")
    KORNIA_CHECK(pad > 0 and iters >= 0, f"pad must be > 0 and iters >= 0, got pad={pad}, iters={iters}")
    diameter = torch.as_tensor(diameter, dtype=box.dtype, device=box.device).reshape(-1).expand(box.shape[0])
    KORNIA_CHECK(bool((diameter > 0).all()), "diameter must be > 0")
    t = translation_from_box(box, offset.to(box.dtype), K.to(box.dtype), diameter * pad)
    if points is None or iters == 0:
        return t
    target = (box[:, 2:] - box[:, :2]).amax(dim=1) / pad
    Rb, Kb, pts = R.to(t.dtype), K.to(t.dtype), points.to(t)
    for _ in range(iters):
        uv = project_points(transform_points(Rb, t, pts), Kb)
        extent = (uv.amax(dim=1) - uv.amin(dim=1)).amax(dim=1)
        # Projected size ~ 1 / z: scale z (along the same ray, so the projected origin stays put).
        scale = (extent / target).clamp(0.05, 20.0)
        t = t * scale[:, None]
    return t


def decode_rough_pose(
    out: RoughPoseOutput,
    box: torch.Tensor,
    K: torch.Tensor,
    model: ObjectModel | Sequence[ObjectModel],
    mode: str = "argmax",
    *,
    bins: ViewpointBins | None = None,
    pad: float = 1.0,
    allocentric: bool = False,
    refine_depth: bool = True,
    iters: int = 3,
    k: int = 4,
    max_angle_deg: float = 30.0,
    temperature: float = 1.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Pose from the rough net's output.

    Args:
        out: :class:`RoughPoseOutput` for B crops.
        box: (B, 4) the square crop boxes the crops were cut from (full-image pixels; see the module docstring).
        K: (B, 3, 3) or (3, 3) full-image intrinsics.
        model: one :class:`ObjectModel` for the whole batch, or a sequence of B (one per crop).
        mode: ``'argmax'`` or ``'topk_blend'`` (see :func:`rotation_from_logits`; ``k``, ``max_angle_deg``,
            ``temperature`` are its settings).
        bins: the codec the net was trained with (default ``ViewpointBins(V, I)`` from the logits' sizes).
        pad: the crop box's padding factor around the object's tight box (the data module's crop pad).
        allocentric: the bins classify the allocentric rotation (see the module docstring); it must match
            how the net was trained (``RoughPoseModule.hparams.allocentric``).
        refine_depth: scale the depth by the decoded rotation's projected extent (else diameter only).
        iters: depth refinement steps.

    Returns:
        R: (B, 3, 3), t: (B, 3) mm, object-to-camera.

    Example:
        >>> import trimesh
        >>> from kspecpose.geometry import crop_box_from_pose, square_box
        >>> model = ObjectModel.from_trimesh(trimesh.creation.box((20., 20., 20.)))
        >>> bins = ViewpointBins(64, 60)
        >>> K = torch.tensor([[[500., 0., 320.], [0., 500., 240.], [0., 0., 1.]]])
        >>> R_gt, t_gt = bins.decode(torch.tensor([5]), torch.tensor([7])), torch.tensor([[0., 0., 400.]])
        >>> uv = project_points(transform_points(R_gt, t_gt, extent_points(model)), K)
        >>> box = square_box(torch.cat([uv.amin(1), uv.amax(1)], 1), pad=1.5)
        >>> logits_vp = torch.nn.functional.one_hot(torch.tensor([5]), 64).float()
        >>> logits_ipr = torch.nn.functional.one_hot(torch.tensor([7]), 60).float()
        >>> R, t = decode_rough_pose(RoughPoseOutput(logits_vp, logits_ipr, torch.zeros(1, 2)), box, K, model, pad=1.5)
        >>> bool(torch.allclose(R, R_gt)), bool(torch.allclose(t, t_gt, atol=0.5))
        (True, True)
    """
    B = out.offset.shape[0]
    if K.dim() == 2:
        K = K[None].expand(B, 3, 3)
    KORNIA_CHECK_SHAPE(K, [str(B), "3", "3"])
    KORNIA_CHECK_SHAPE(box, [str(B), "4"])
    if isinstance(model, ObjectModel):
        models: list[ObjectModel] = [model] * B
    else:
        models = list(model)
        KORNIA_CHECK(len(models) == B, f"decode_rough_pose: {len(models)} models for a batch of {B}")
    if bins is None:
        bins = ViewpointBins(out.vp_logits.shape[1], out.ipr_logits.shape[1])
    R = rotation_from_logits(out.vp_logits, out.ipr_logits, bins.to(out.vp_logits.device), mode, k, max_angle_deg, temperature)
    if allocentric:
        R = allocentric_to_egocentric(R, centre_ray(box, out.offset, K))
    diameter = torch.tensor([float(m.diameter) for m in models], dtype=box.dtype, device=box.device)
    points = None
    if refine_depth:
        points = extent_points(models[0]) if all(m is models[0] for m in models) else stack_extent_points(models)
    t = translation_from_rough(R, out.offset, box, K, diameter, points=points, pad=pad, iters=iters)
    return R.to(box.dtype), t
