"""Square crops around objects, their intrinsics, and depth from box size."""

from __future__ import annotations

import torch
from kornia.core.check import KORNIA_CHECK, KORNIA_CHECK_SHAPE
from kornia.geometry.transform import crop_and_resize as _kornia_crop_and_resize


def _size_hw(size: int | tuple[int, int]) -> tuple[int, int]:
    if isinstance(size, int):
        return size, size
    h, w = size
    return int(h), int(w)


def check_boxes(box: torch.Tensor, name: str = "box") -> None:
    KORNIA_CHECK_SHAPE(box, ["B", "4"])
    KORNIA_CHECK(bool(torch.isfinite(box).all()), f"{name}: non-finite coordinates")
    KORNIA_CHECK(
        bool(((box[:, 2] > box[:, 0]) & (box[:, 3] > box[:, 1])).all()),
        f"{name}: expected (x1, y1, x2, y2) with x2 > x1 and y2 > y1",
    )


def bop_bbox_to_box(bbox: torch.Tensor) -> torch.Tensor:
    """BOP ``(x, y, w, h)`` boxes -> continuous ``(x1, y1, x2, y2)`` hugging the pixels.

    Convention:
        bop_toolkit's ``calc_2d_bbox`` writes ``w = x_max - x_min`` (not ``+ 1``): the box covers
        pixels ``x .. x + w`` inclusive, i.e. ``[x - 0.5, x + w + 0.5]`` with pixel centres at integers.

    Example:
        >>> box = bop_bbox_to_box(torch.tensor([[0., 0., 63., 47.]]))
        >>> torch.allclose(box, torch.tensor([[-0.5, -0.5, 63.5, 47.5]]))
        True
    """
    x, y, w, h = bbox.unbind(-1)
    return torch.stack([x - 0.5, y - 0.5, x + w + 0.5, y + h + 0.5], dim=-1)


def box_to_bop_bbox(box: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`bop_bbox_to_box` (no rounding)."""
    x1, y1, x2, y2 = box.unbind(-1)
    return torch.stack([x1 + 0.5, y1 + 0.5, x2 - x1 - 1.0, y2 - y1 - 1.0], dim=-1)


def square_box(box: torch.Tensor, pad: float = 1.0) -> torch.Tensor:
    """Square box with the same centre and side ``pad * max(w, h)``.

    Args:
        box: (B, 4) ``(x1, y1, x2, y2)``.

    Returns:
        (B, 4) square boxes.

    Example:
        >>> box = square_box(torch.tensor([[0., 0., 10., 20.]]), pad=1.5)
        >>> torch.allclose(box, torch.tensor([[-10., -5., 20., 25.]]))
        True
    """
    KORNIA_CHECK_SHAPE(box, ["B", "4"])
    c = 0.5 * (box[:, :2] + box[:, 2:])
    side = pad * (box[:, 2:] - box[:, :2]).amax(dim=1, keepdim=True)
    return torch.cat([c - 0.5 * side, c + 0.5 * side], dim=1)


def crop_box_from_pose(t: torch.Tensor, K: torch.Tensor, diameter: torch.Tensor | float, pad: float = 1.5) -> torch.Tensor:
    """Square box around the projected object centre, sized from its projected diameter.

    ``side = pad * f * diameter / t_z`` with ``f = (fx + fy) / 2``, so that a pad
    of 1 spans the object's diameter at its centre depth.

    Args:
        t: (B, 3) object-to-camera translation, mm.
        K: (B, 3, 3) intrinsics.
        diameter: scalar or (B,) model diameters, mm.
        pad: padding factor (>= 1 keeps the whole object in view).

    Returns:
        (B, 4) square boxes ``(x1, y1, x2, y2)``.

    Example:
        >>> K = torch.tensor([[[500., 0., 320.], [0., 500., 240.], [0., 0., 1.]]])
        >>> box = crop_box_from_pose(torch.tensor([[0., 0., 500.]]), K, 100.0, pad=1.0)
        >>> torch.allclose(box, torch.tensor([[270., 190., 370., 290.]]), atol=1e-4)
        True
    """
    KORNIA_CHECK_SHAPE(t, ["B", "3"])
    KORNIA_CHECK_SHAPE(K, ["B", "3", "3"])
    KORNIA_CHECK(bool((t[:, 2] > 0).all()), "crop_box_from_pose: the object centre must be in front of the camera (t_z > 0)")
    diameter = torch.as_tensor(diameter, dtype=t.dtype, device=t.device).reshape(-1).expand(t.shape[0])
    uvw = torch.einsum("bij,bj->bi", K, t)
    c = uvw[:, :2] / uvw[:, 2:3]
    f = 0.5 * (K[:, 0, 0] + K[:, 1, 1])
    side = (pad * f * diameter / t[:, 2])[:, None]
    return torch.cat([c - 0.5 * side, c + 0.5 * side], dim=1)


CROP_BOXES = ("pose", "observed")
"""The refiner's crop kinds: around the pose alone, or grown to take in an observed box (:func:`refine_crop_box`)."""


def refine_crop_box(
    t: torch.Tensor,
    K: torch.Tensor,
    diameter: torch.Tensor | float,
    pad: float = 1.5,
    observed: torch.Tensor | None = None,
) -> torch.Tensor:
    """The refiner's crop: the pose's diameter box grown to take in where the part was seen (DeepIM's zoom).

    Without ``observed`` it is :func:`crop_box_from_pose` (``pad`` times the projected diameter around the projected
    centre). With it, the square box of ``pad`` times the longer side of the union of the pose's diameter box
    (``pad = 1``) and the observed box, centred on that union: the part is in its crop however far the pose is off,
    and where the observed box lies inside the pose's diameter box the crop is the same as without it.

    Convention:
        Boxes ``(x1, y1, x2, y2)`` in continuous pixels of the image ``K`` describes; ``observed`` is where the part
        is seen (a detector's box, or the GT visible box in training).

    Args:
        t: (B, 3) object-to-camera translation of the current pose, mm.
        K: (B, 3, 3) intrinsics.
        diameter: scalar or (B,) model diameters, mm.
        pad: padding factor.
        observed: optional (B, 4) boxes of the part in the image.

    Returns:
        (B, 4) square boxes.

    Example:
        >>> K = torch.tensor([[[500., 0., 320.], [0., 500., 240.], [0., 0., 1.]]])
        >>> t = torch.tensor([[0., 0., 500.]])
        >>> torch.allclose(refine_crop_box(t, K, 100.0, 1.5), crop_box_from_pose(t, K, 100.0, 1.5))
        True
        >>> box = refine_crop_box(t, K, 100.0, 1.0, observed=torch.tensor([[330., 230., 410., 250.]]))
        >>> torch.allclose(box, torch.tensor([[270., 170., 410., 310.]]), atol=1e-4)
        True
    """
    pose_box = crop_box_from_pose(t, K, diameter, pad=1.0 if observed is not None else pad)
    if observed is None:
        return pose_box
    check_boxes(observed, "refine_crop_box: observed")
    KORNIA_CHECK(observed.shape[0] == t.shape[0], f"refine_crop_box: {observed.shape[0]} observed boxes for {t.shape[0]} poses")
    obs = observed.to(pose_box)
    union = torch.cat([torch.minimum(pose_box[:, :2], obs[:, :2]), torch.maximum(pose_box[:, 2:], obs[:, 2:])], dim=1)
    return square_box(union, pad)


def projected_box(points: torch.Tensor, R: torch.Tensor, t: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Tight box of a model's projection at a pose: the box of its projected points (vertices give the exact one).

    Convention:
        Continuous pixel coordinates of the package (pixel centres at integers); the box spans the projected
        points' extremes, half a pixel wider on each side so that a single point covers its pixel.

    Args:
        points: (N, 3) model points, or (B, N, 3) per sample, mm.
        R: (B, 3, 3), t: (B, 3) object-to-camera, mm; every point in front of the camera.
        K: (B, 3, 3) intrinsics.

    Returns:
        (B, 4) boxes ``(x1, y1, x2, y2)``, not clipped to any image.

    Example:
        >>> K = torch.tensor([[[500., 0., 320.], [0., 500., 240.], [0., 0., 1.]]])
        >>> pts = torch.tensor([[-10., -5., 0.], [10., 5., 0.]])
        >>> box = projected_box(pts, torch.eye(3)[None], torch.tensor([[0., 0., 500.]]), K)
        >>> torch.allclose(box, torch.tensor([[309.5, 234.5, 330.5, 245.5]]), atol=1e-4)
        True
    """
    from kspecpose.geometry.camera import project_points, transform_points

    KORNIA_CHECK_SHAPE(R, ["B", "3", "3"])
    KORNIA_CHECK_SHAPE(t, ["B", "3"])
    KORNIA_CHECK_SHAPE(K, ["B", "3", "3"])
    KORNIA_CHECK(points.shape[-1] == 3 and points.dim() in (2, 3), f"projected_box: points must be (N, 3) or (B, N, 3), got {tuple(points.shape)}")
    cam = transform_points(R, t, points.to(R))
    KORNIA_CHECK(bool((cam[..., 2] > 0).all()), "projected_box: every point must be in front of the camera (z > 0)")
    uv = project_points(cam, K.to(R))
    return torch.cat([uv.amin(dim=1) - 0.5, uv.amax(dim=1) + 0.5], dim=1)


def crop_intrinsics(K: torch.Tensor, box: torch.Tensor, size: int | tuple[int, int] = 240) -> torch.Tensor:
    """Intrinsics of the image that :func:`crop_and_resize` makes from ``box``.

    Convention:
        Output pixel ``j`` covers ``[x1 + j s, x1 + (j + 1) s]`` in the source,
        ``s = (x2 - x1) / W_out``; pixel centres stay at integers in both images.

    Args:
        K: (B, 3, 3) source intrinsics.
        box: (B, 4) ``(x1, y1, x2, y2)`` source box.
        size: output side ``S`` or ``(H, W)``.

    Returns:
        (B, 3, 3) ``K_crop``.

    Example:
        >>> K = torch.tensor([[[500., 0., 320.], [0., 500., 240.], [0., 0., 1.]]])
        >>> K_crop = crop_intrinsics(K, torch.tensor([[270., 190., 370., 290.]]), 200)
        >>> torch.allclose(K_crop, torch.tensor([[[1000., 0., 99.5], [0., 1000., 99.5], [0., 0., 1.]]]), atol=1e-4)
        True
    """
    KORNIA_CHECK_SHAPE(K, ["B", "3", "3"])
    check_boxes(box)
    h, w = _size_hw(size)
    sx = (box[:, 2] - box[:, 0]) / w
    sy = (box[:, 3] - box[:, 1]) / h
    A = torch.zeros_like(K)
    A[:, 0, 0] = 1.0 / sx
    A[:, 1, 1] = 1.0 / sy
    A[:, 0, 2] = -box[:, 0] / sx - 0.5
    A[:, 1, 2] = -box[:, 1] / sy - 0.5
    A[:, 2, 2] = 1.0
    return A @ K


def box_in_crop(box: torch.Tensor, crop_box: torch.Tensor, size: int | tuple[int, int] = 240) -> torch.Tensor:
    """A box in the pixels of the crop that :func:`crop_and_resize` makes from ``crop_box``.

    Convention:
        The same map as :func:`crop_intrinsics`: ``u_crop = (u - x1) / s - 0.5``, pixel centres at integers in
        both images, so a box hugging source pixels hugs the crop's.

    Args:
        box: (B, 4) ``(x1, y1, x2, y2)`` in source pixels.
        crop_box: (B, 4) the crops in the source.
        size: crop side ``S`` or ``(H, W)``.

    Returns:
        (B, 4) the boxes in crop pixels.

    Example:
        >>> b = box_in_crop(torch.tensor([[280., 200., 360., 280.]]), torch.tensor([[270., 190., 370., 290.]]), 200)
        >>> torch.allclose(b, torch.tensor([[19.5, 19.5, 179.5, 179.5]]), atol=1e-4)
        True
    """
    check_boxes(box)
    check_boxes(crop_box, "crop_box")
    h, w = _size_hw(size)
    side = (crop_box[:, 2:] - crop_box[:, :2]).repeat(1, 2)
    out_side = torch.tensor([w, h, w, h], dtype=box.dtype, device=box.device)
    return (box - crop_box[:, :2].repeat(1, 2)) / side * out_side - 0.5


def crop_scale(crop_box: torch.Tensor, size: int) -> torch.Tensor:
    """Crop px per image px of square crop boxes resized to ``size`` px.

    Args:
        crop_box: (B, 4) ``x1, y1, x2, y2`` square boxes in image px.
        size: the crops' side, px.

    Returns:
        (B,) the enlargement (above 1 where a small box is cut up to ``size``).

    Example:
        >>> crop_scale(torch.tensor([[10.0, 20.0, 50.0, 60.0], [0.0, 0.0, 320.0, 320.0]]), 160).tolist()
        [4.0, 0.5]
    """
    KORNIA_CHECK_SHAPE(crop_box, ["B", "4"])
    KORNIA_CHECK(int(size) >= 1, f"size: expected a crop side >= 1 px, got {size}")
    side = (crop_box[:, 2] - crop_box[:, 0]).clamp_min(1e-6)
    return float(size) / side


def crop_and_resize(
    image: torch.Tensor,
    box: torch.Tensor,
    size: int | tuple[int, int] = 240,
    mode: str = "bilinear",
) -> torch.Tensor:
    """Crop boxes out of images and resize them, through kornia.

    Pixels outside the source image are zero. Use :func:`crop_intrinsics` for the
    matching ``K_crop``.

    Args:
        image: (B, C, H, W) images.
        box: (B, 4) ``(x1, y1, x2, y2)`` boxes, one per image.
        size: output side ``S`` or ``(H, W)``.
        mode: ``'bilinear'`` or ``'nearest'`` (for masks).

    Returns:
        (B, C, S, S) crops.

    Example:
        >>> img = torch.arange(16.).reshape(1, 1, 4, 4)
        >>> torch.allclose(crop_and_resize(img, torch.tensor([[-0.5, -0.5, 3.5, 3.5]]), 4), img, atol=1e-4)
        True
    """
    KORNIA_CHECK_SHAPE(image, ["B", "C", "H", "W"])
    check_boxes(box)
    KORNIA_CHECK(image.shape[0] == box.shape[0], f"crop_and_resize: {image.shape[0]} images but {box.shape[0]} boxes")
    h, w = _size_hw(size)
    sx = (box[:, 2] - box[:, 0]) / w
    sy = (box[:, 3] - box[:, 1]) / h
    # kornia maps the centres of the corner output pixels onto these source points.
    x0 = box[:, 0] + 0.5 * sx
    y0 = box[:, 1] + 0.5 * sy
    x1 = box[:, 2] - 0.5 * sx
    y1 = box[:, 3] - 0.5 * sy
    corners = torch.stack(
        [torch.stack([x0, y0], -1), torch.stack([x1, y0], -1), torch.stack([x1, y1], -1), torch.stack([x0, y1], -1)],
        dim=1,
    )
    out = _kornia_crop_and_resize(image, corners.to(image.dtype) if image.is_floating_point() else corners, (h, w), mode=mode)
    return out


def translation_from_box(
    box: torch.Tensor,
    offset: torch.Tensor,
    K: torch.Tensor,
    diameter: torch.Tensor | float,
) -> torch.Tensor:
    """Translation from a box and a 2D offset, with depth from the box size (SSD-6D style).

    Convention:
        ``box`` is a box whose side ``max(w, h)`` spans the object's projected
        diameter (a crop box made with ``pad = 1``, or a detection box rescaled
        to that); ``z = f * diameter / side`` with ``f = (fx + fy) / 2``. The
        projected object centre is the box centre plus ``offset * side``, so
        ``offset`` is normalised by the box side (the rough net's output).

    Args:
        box: (B, 4) ``(x1, y1, x2, y2)``.
        offset: (B, 2) centre offset / box side.
        K: (B, 3, 3) intrinsics.
        diameter: scalar or (B,) diameters, mm.

    Returns:
        (B, 3) object-to-camera translation, mm.

    Example:
        >>> K = torch.tensor([[[500., 0., 320.], [0., 500., 240.], [0., 0., 1.]]])
        >>> t = translation_from_box(torch.tensor([[270., 190., 370., 290.]]), torch.zeros(1, 2), K, 100.0)
        >>> torch.allclose(t, torch.tensor([[0., 0., 500.]]), atol=1e-4)
        True
    """
    check_boxes(box)
    KORNIA_CHECK_SHAPE(offset, ["B", "2"])
    KORNIA_CHECK_SHAPE(K, ["B", "3", "3"])
    diameter = torch.as_tensor(diameter, dtype=box.dtype, device=box.device).reshape(-1).expand(box.shape[0])
    side = (box[:, 2:] - box[:, :2]).amax(dim=1)
    f = 0.5 * (K[:, 0, 0] + K[:, 1, 1])
    z = f * diameter / side
    uv = 0.5 * (box[:, :2] + box[:, 2:]) + offset * side[:, None]
    ray = torch.linalg.solve(K, torch.cat([uv, torch.ones_like(uv[:, :1])], dim=1).unsqueeze(-1)).squeeze(-1)
    return ray / ray[:, 2:3] * z[:, None]
