"""Pose error functions with the bop_toolkit definitions (``bop_toolkit_lib.pose_error``), batched in torch.

Convention:
    Poses are object-to-camera (BOP ``cam_R_m2c``, ``cam_t_m2c``): ``x_cam = R x + t``,
    ``R: (B, 3, 3)``, ``t: (B, 3)`` in mm; model points and symmetry translations in mm, model frame;
    errors in mm (pixels for :func:`mspd`, degrees for :func:`rotation_error_deg`). Arguments come in
    bop_toolkit order ``(R_est, t_est, R_gt, t_gt, [K,] points[, symmetries])``. ``points`` are
    ``(N, 3)`` shared by the batch or ``(B, N, 3)`` per sample; they are cast to the poses' dtype and device.
"""

from __future__ import annotations

import math

import torch
from kornia.core.check import KORNIA_CHECK

from kspecpose.geometry.camera import check_intrinsics, project_points, transform_points
from kspecpose.metrics.input_checks import check_points, check_pose_pair
from kspecpose.metrics.nearest_neighbours import nearest_distances
from kspecpose.metrics.symmetry_sets import batch_symmetries, symmetric_gt_pose_chunks


def add(
    R_est: torch.Tensor, t_est: torch.Tensor, R_gt: torch.Tensor, t_gt: torch.Tensor, points: torch.Tensor
) -> torch.Tensor:
    """ADD: mean distance between corresponding model points under the two poses (bop_toolkit ``add``).

    Args:
        R_est: (B, 3, 3); t_est: (B, 3) mm; R_gt: (B, 3, 3); t_gt: (B, 3) mm.
        points: (N, 3) or (B, N, 3) model points, mm.

    Returns:
        (B,) errors in mm. Differentiable.

    Example:
        >>> R = torch.eye(3)[None]; pts = torch.randn(100, 3)
        >>> round(float(add(R, torch.tensor([[3., 4., 0.]]), R, torch.zeros(1, 3), pts)), 4)
        5.0
    """
    B = check_pose_pair(R_est, t_est, R_gt, t_gt)
    points = check_points(points, B, R_est)
    # (R_e x + t_e) - (R_g x + t_g) is linear in the pose: one transform, no cancellation of large t.
    diff = transform_points(R_est - R_gt, t_est - t_gt, points)
    return torch.linalg.vector_norm(diff, dim=-1).mean(dim=-1)


def _is_rotation(R: torch.Tensor) -> bool:
    tol = 100.0 * torch.finfo(R.dtype).eps
    eye = torch.eye(3, dtype=R.dtype, device=R.device)
    ortho = (R.transpose(-1, -2) @ R - eye).abs().amax() <= tol
    return bool(ortho and (torch.linalg.det(R) > 0).all())


def add_s(
    R_est: torch.Tensor,
    t_est: torch.Tensor,
    R_gt: torch.Tensor,
    t_gt: torch.Tensor,
    points: torch.Tensor,
    *,
    backend: str = "auto",
    chunk_elements: int = 2**24,
) -> torch.Tensor:
    """ADD-S (ADI): mean over GT-posed points of the distance to the closest estimated-posed point.

    bop_toolkit ``adi``, computed exactly (no subsampling or approximate search), see
    :func:`kspecpose.metrics.nearest_neighbours.nearest_distances` for the two backends.
    When ``R_est`` is a rotation (to ``100 eps``), the GT points are mapped into the estimated model
    frame, ``R_est^T (R_gt x + t_gt - t_est)``, so that all samples sharing ``points`` query one
    reference set (one KD-tree, or one GEMM per chunk); otherwise both sets are posed as written.

    Args:
        R_est: (B, 3, 3); t_est: (B, 3) mm; R_gt: (B, 3, 3); t_gt: (B, 3) mm.
        points: (N, 3) or (B, N, 3) model points, mm.
        backend: ``"auto"`` (KD-tree on CPU without autograd, else torch), ``"torch"`` or ``"kdtree"``.
        chunk_elements: memory bound of the torch backend, in point pairs scored at once.

    Returns:
        (B,) errors in mm.

    Example:
        >>> pts = torch.tensor([[1., 0., 0.], [-1., 0., 0.]])
        >>> flip = torch.diag(torch.tensor([-1., -1., 1.]))[None]   # 180 deg about z maps the set onto itself
        >>> float(add_s(flip, torch.zeros(1, 3), torch.eye(3)[None], torch.zeros(1, 3), pts)) < 1e-4
        True
    """
    B = check_pose_pair(R_est, t_est, R_gt, t_gt)
    points = check_points(points, B, R_est)
    if _is_rotation(R_est):
        R_inv = R_est.transpose(-1, -2)
        R_rel = R_inv @ R_gt
        t_rel = (R_inv @ (t_gt - t_est)[..., None])[..., 0]
        queries, reference = transform_points(R_rel, t_rel, points), points
    else:
        queries = transform_points(R_gt, t_gt - t_est, points)
        reference = transform_points(R_est, torch.zeros_like(t_est), points)
    return nearest_distances(queries, reference, backend=backend, chunk_elements=chunk_elements).mean(dim=-1)


def _symmetric_max_errors(
    R_est: torch.Tensor,
    t_est: torch.Tensor,
    R_gt: torch.Tensor,
    t_gt: torch.Tensor,
    points: torch.Tensor,
    sym_R: torch.Tensor | None,
    sym_t: torch.Tensor | None,
    sym_mask: torch.Tensor | None,
    K: torch.Tensor | None,
    chunk_elements: int,
) -> torch.Tensor:
    B = R_est.shape[0]
    sR, st, mask = batch_symmetries(sym_R, sym_t, sym_mask, B, R_est)
    N = points.shape[-2]
    est = transform_points(R_est, t_est, points)  # (B, N, 3)
    if K is not None:
        est = project_points(est, K)
    errs = []
    for R_s, t_s, s in symmetric_gt_pose_chunks(R_gt, t_gt, sR, st, N, chunk_elements):
        pts = points if points.dim() == 2 else points.repeat_interleave(s, dim=0)
        gt = transform_points(R_s, t_s, pts)
        if K is not None:
            gt = project_points(gt, K.repeat_interleave(s, dim=0))
        errs.append(torch.linalg.vector_norm(est[:, None] - gt.reshape(B, s, N, -1), dim=-1).amax(dim=-1))
    err = torch.cat(errs, dim=1).masked_fill(~mask, math.inf)
    return err.amin(dim=1)


def mssd(
    R_est: torch.Tensor,
    t_est: torch.Tensor,
    R_gt: torch.Tensor,
    t_gt: torch.Tensor,
    points: torch.Tensor,
    sym_R: torch.Tensor | None = None,
    sym_t: torch.Tensor | None = None,
    *,
    sym_mask: torch.Tensor | None = None,
    chunk_elements: int = 2**24,
) -> torch.Tensor:
    """MSSD: Maximum Symmetry-aware Surface Distance (bop_toolkit ``mssd``).

    ``min over symmetries S of max over points x of |(R_est x + t_est) - (R_gt S)(x)|``, where the
    GT pose composed with ``S = (S_R, S_t)`` is ``(R_gt S_R, R_gt S_t + t_gt)``.

    Args:
        R_est: (B, 3, 3); t_est: (B, 3) mm; R_gt: (B, 3, 3); t_gt: (B, 3) mm.
        points: (N, 3) or (B, N, 3) model points, mm.
        sym_R: None (no symmetry), (S, 3, 3) or (B, S, 3, 3), e.g. from
            :func:`kspecpose.geometry.symmetry_transforms` (which includes the identity).
        sym_t: None (zeros), (S, 3) or (B, S, 3) mm.
        sym_mask: (B, S) bool for padded per-sample sets (see :func:`pad_symmetries`).
        chunk_elements: memory bound, in coordinates held at once.

    Returns:
        (B,) errors in mm.

    Example:
        >>> from kspecpose.geometry import symmetry_transforms
        >>> sR, st = symmetry_transforms({"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}, 90.0)
        >>> Rz90 = torch.tensor([[[0., -1., 0.], [1., 0., 0.], [0., 0., 1.]]])
        >>> pts = torch.tensor([[1., 0., 0.], [0., 1., 0.], [-1., 0., 0.], [0., -1., 0.]])
        >>> mssd(Rz90, torch.zeros(1, 3), torch.eye(3)[None], torch.zeros(1, 3), pts, sR, st).abs() < 1e-6
        tensor([True])
    """
    B = check_pose_pair(R_est, t_est, R_gt, t_gt)
    points = check_points(points, B, R_est)
    return _symmetric_max_errors(R_est, t_est, R_gt, t_gt, points, sym_R, sym_t, sym_mask, None, chunk_elements)


def mspd(
    R_est: torch.Tensor,
    t_est: torch.Tensor,
    R_gt: torch.Tensor,
    t_gt: torch.Tensor,
    K: torch.Tensor,
    points: torch.Tensor,
    sym_R: torch.Tensor | None = None,
    sym_t: torch.Tensor | None = None,
    *,
    sym_mask: torch.Tensor | None = None,
    chunk_elements: int = 2**24,
) -> torch.Tensor:
    """MSPD: Maximum Symmetry-aware Projection Distance in pixels (bop_toolkit ``mspd``).

    As :func:`mssd` with the distance taken between the pinhole projections of the points.

    Args:
        R_est: (B, 3, 3); t_est: (B, 3) mm; R_gt: (B, 3, 3); t_gt: (B, 3) mm.
        K: (B, 3, 3) or (3, 3) OpenCV intrinsics.
        points: (N, 3) or (B, N, 3) model points, mm; they must lie in front of the camera
            (depths are clamped at 1e-6 mm, where bop_toolkit would divide by them as they are).
        sym_R, sym_t, sym_mask, chunk_elements: as in :func:`mssd`.

    Returns:
        (B,) errors in pixels.

    Example:
        >>> K = torch.tensor([[100., 0., 32.], [0., 100., 32.], [0., 0., 1.]])
        >>> R = torch.eye(3)[None]; pts = torch.zeros(1, 3)
        >>> round(float(mspd(R, torch.tensor([[10., 0., 1000.]]), R, torch.tensor([[0., 0., 1000.]]), K, pts)), 4)
        1.0
    """
    B = check_pose_pair(R_est, t_est, R_gt, t_gt)
    KORNIA_CHECK(isinstance(K, torch.Tensor), f"K: expected a torch.Tensor, got {type(K).__name__}")
    K = K.to(R_est)
    if K.dim() == 2:
        K = K.expand(B, 3, 3)
    check_intrinsics(K, B)
    points = check_points(points, B, R_est)
    return _symmetric_max_errors(R_est, t_est, R_gt, t_gt, points, sym_R, sym_t, sym_mask, K, chunk_elements)


def rotation_error_deg(R_est: torch.Tensor, R_gt: torch.Tensor) -> torch.Tensor:
    """Angle of the relative rotation ``R_est R_gt^T`` in degrees (bop_toolkit ``re``).

    Computed as ``atan2(|sin|, cos)`` from the antisymmetric part and the trace, which equals
    bop_toolkit's ``acos((tr - 1) / 2)`` for rotation matrices but stays accurate near 0 deg and 180 deg.

    Args:
        R_est: (B, 3, 3); R_gt: (B, 3, 3).

    Returns:
        (B,) angles in [0, 180] degrees.

    Example:
        >>> Rz90 = torch.tensor([[[0., -1., 0.], [1., 0., 0.], [0., 0., 1.]]])
        >>> round(float(rotation_error_deg(Rz90, torch.eye(3)[None])), 4)
        90.0
    """
    check_pose_pair(R_est, torch.zeros_like(R_est[:, 0]), R_gt, torch.zeros_like(R_gt[:, 0]))
    M = R_est @ R_gt.transpose(-1, -2)
    cos = 0.5 * (M.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0)
    vee = torch.stack([M[:, 2, 1] - M[:, 1, 2], M[:, 0, 2] - M[:, 2, 0], M[:, 1, 0] - M[:, 0, 1]], dim=-1)
    sin = 0.5 * torch.linalg.vector_norm(vee, dim=-1)
    return torch.rad2deg(torch.atan2(sin, cos))


def translation_error(t_est: torch.Tensor, t_gt: torch.Tensor) -> torch.Tensor:
    """Euclidean distance between translations (bop_toolkit ``te``).

    Args:
        t_est: (B, 3) mm; t_gt: (B, 3) mm.

    Returns:
        (B,) errors in mm.

    Example:
        >>> round(float(translation_error(torch.tensor([[3., 4., 0.]]), torch.zeros(1, 3))), 4)
        5.0
    """
    for name, t in (("t_est", t_est), ("t_gt", t_gt)):
        KORNIA_CHECK(
            isinstance(t, torch.Tensor) and t.dim() == 2 and t.shape[1] == 3,
            f"{name}: expected shape (B, 3), got {getattr(t, 'shape', type(t))}",
        )
    KORNIA_CHECK(t_est.shape == t_gt.shape, f"t_est and t_gt shapes differ ({tuple(t_est.shape)} vs {tuple(t_gt.shape)})")
    return torch.linalg.vector_norm(t_est - t_gt, dim=-1)
