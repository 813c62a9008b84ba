"""Pose hypotheses: non-maximum suppression up to an object's symmetries, spins about a near-symmetry axis, and the
tilts of a rod-like part that keep its projected length."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import torch
from kornia.core.check import KORNIA_CHECK, KORNIA_CHECK_SHAPE
from kornia.geometry.conversions import axis_angle_to_rotation_matrix

from kspecpose.geometry import symmetry_transforms
from kspecpose.metrics import rotation_error_deg


def pose_nms(
    R: torch.Tensor,
    scores: torch.Tensor,
    symmetries: Mapping[str, Any] | None,
    min_angle_deg: float,
    k: int,
    taken: torch.Tensor | None = None,
    taken_deg: float | None = None,
) -> torch.Tensor:
    """Greedy non-maximum suppression of rotations in pose space, up to the object's symmetries.

    In score order, a rotation is kept unless it lies within ``min_angle_deg`` of a kept one or of any
    symmetric equivalent ``R_kept @ S`` of it (those look the same, so they are one hypothesis).

    Args:
        R: (N, 3, 3) rotations; scores: (N,) higher is better.
        symmetries: the object's BOP ``models_info`` entry, or None.
        min_angle_deg: suppression radius.
        k: at most this many are kept.
        taken: (M, 3, 3) rotations already tried (e.g. by a first search): they suppress like kept ones but are not
            returned, so only new hypotheses come back.
        taken_deg: suppression radius around ``taken`` (default ``min_angle_deg``).

    Returns:
        (M,) long indices into ``R``, M <= k, best first.

    Example:
        >>> Rz = lambda d: axis_angle_to_rotation_matrix(torch.tensor([[0., 0., math.radians(d)]]))[0]
        >>> R = torch.stack([Rz(0), Rz(5), Rz(180), Rz(90)])
        >>> pose_nms(R, torch.tensor([4., 3., 2., 1.]), None, 10.0, 5).tolist()
        [0, 2, 3]
        >>> flip = {"symmetries_discrete": [[-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]]}
        >>> pose_nms(R, torch.tensor([4., 3., 2., 1.]), flip, 10.0, 5).tolist()  # 180 deg about z is a twin
        [0, 3]
        >>> pose_nms(R, torch.tensor([4., 3., 2., 1.]), None, 10.0, 5, taken=R[:1]).tolist()  # only new ones
        [2, 3]
    """
    KORNIA_CHECK_SHAPE(R, ["N", "3", "3"])
    KORNIA_CHECK(scores.shape == R.shape[:1], f"pose_nms: {scores.shape} scores for {R.shape[0]} rotations")
    S_R, _ = symmetry_transforms(symmetries, 5.0, dtype=R.dtype, device=R.device)
    order = scores.argsort(descending=True)
    kept: list[int] = []
    kept_eq: list[torch.Tensor] = []
    taken_eq = None
    if taken is not None and taken.numel() > 0:
        KORNIA_CHECK_SHAPE(taken, ["M", "3", "3"])
        taken_eq = (taken.to(R)[:, None] @ S_R[None]).reshape(-1, 3, 3)
    taken_deg = float(min_angle_deg if taken_deg is None else taken_deg)
    for i in order.tolist():
        if len(kept) >= int(k):
            break
        if taken_eq is not None and bool((rotation_error_deg(R[i].expand_as(taken_eq), taken_eq) < taken_deg).any()):
            continue
        if kept_eq:
            eq = torch.cat(kept_eq)  # (M * S, 3, 3)
            if bool((rotation_error_deg(R[i].expand_as(eq), eq) < min_angle_deg).any()):
                continue
        kept.append(i)
        kept_eq.append(R[i] @ S_R)
    return torch.tensor(kept, dtype=torch.long, device=R.device)


def spin_poses(
    R: torch.Tensor,
    t: torch.Tensor,
    axis: torch.Tensor,
    offset: torch.Tensor,
    angles: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Every pose turned about a model-frame axis through ``offset`` by every angle.

    The model is turned first, ``x -> Rot (x - c) + c``, then posed: ``R' = R Rot``,
    ``t' = t + R (c - Rot c)``, so the turning axis stays where it was in the camera.

    Args:
        R: (N, 3, 3), t: (N, 3) poses, mm; axis: (3,) unit model-frame axis; offset: (3,) a point on it, mm;
        angles: (A,) radians.

    Returns:
        R: (N, A, 3, 3), t: (N, A, 3).

    Example:
        >>> R, t = torch.eye(3)[None], torch.tensor([[0., 0., 100.]])
        >>> Rs, ts = spin_poses(R, t, torch.tensor([0., 0., 1.]), torch.tensor([5., 0., 0.]), torch.tensor([0., math.pi]))
        >>> [round(x, 4) for x in ts[0, 1].tolist()]  # turned by pi about the line x = 5: the origin moves to x = 10
        [10.0, 0.0, 100.0]
    """
    KORNIA_CHECK_SHAPE(R, ["N", "3", "3"])
    KORNIA_CHECK_SHAPE(t, ["N", "3"])
    a = axis.to(R).reshape(1, 3) / axis.to(R).norm().clamp_min(1e-12)
    c = offset.to(R).reshape(3)
    rot = axis_angle_to_rotation_matrix(a * angles.to(R).reshape(-1, 1))  # (A, 3, 3)
    R2 = torch.einsum("nij,ajk->naik", R, rot)
    shift = c[None] - torch.einsum("aij,j->ai", rot, c)  # (A, 3)
    t2 = t[:, None] + torch.einsum("nij,aj->nai", R, shift)
    return R2, t2


def tilt_poses(
    R: torch.Tensor,
    t: torch.Tensor,
    axis: torch.Tensor,
    centre: torch.Tensor,
    angles: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Every pose with its (model-frame) long axis tilted towards or away from the camera, at the depth that keeps
    the axis' projected length.

    A rod seen from the side shows its length and little else: turned ``delta`` out of the image plane and moved
    nearer by ``sin(phi + delta) / sin(phi)`` it projects almost the same outline (``phi``: the angle between the
    axis and the ray to its centre). Only the end faces tell the two apart, so both are hypotheses. The pose is
    turned about the camera-frame line through the centre perpendicular to the ray and to the axis (the axis' image
    direction is kept), then the centre is moved along its ray (its pixel is kept).

    Convention:
        Object-to-camera poses, mm; ``angle > 0`` turns the axis away from the ray (``phi`` grows). A pose whose axis
        lies within about 1 deg of the ray (no image direction, no length to keep) is returned unchanged.

    Args:
        R: (N, 3, 3), t: (N, 3) poses, mm; axis: (3,) model-frame long axis; centre: (3,) the part's middle on it,
            model frame, mm; angles: (A,) tilts, radians; ``phi + angle`` is kept within (1 deg, 179 deg).

    Returns:
        R: (N, A, 3, 3), t: (N, A, 3).

    Example:
        >>> R, t = torch.eye(3)[None], torch.tensor([[0., 0., 500.]])  # a rod along x, side-on at 500 mm
        >>> Rs, ts = tilt_poses(R, t, torch.tensor([1., 0., 0.]), torch.zeros(3), torch.tensor([-math.pi / 6]))
        >>> [round(x, 2) for x in ts[0, 0].tolist()]  # sin(60 deg) nearer, still on the optical axis
        [0.0, 0.0, 433.01]
        >>> round(float(Rs[0, 0, 2, 0]), 4)  # its x axis now 60 deg from the ray (z component cos 60 deg)
        0.5
    """
    KORNIA_CHECK_SHAPE(R, ["N", "3", "3"])
    KORNIA_CHECK_SHAPE(t, ["N", "3"])
    KORNIA_CHECK(angles.dim() == 1, f"tilt_poses: angles must be (A,), got {tuple(angles.shape)}")
    a_m = axis.to(R).reshape(3) / axis.to(R).norm().clamp_min(1e-12)
    c_m = centre.to(R).reshape(3)
    p = torch.einsum("nij,j->ni", R, c_m) + t  # (N, 3) camera-frame centre
    ray = p / p.norm(dim=1, keepdim=True).clamp_min(1e-12)
    a = torch.einsum("nij,j->ni", R, a_m)
    a = a * torch.where((a * ray).sum(1, keepdim=True) < 0, -1.0, 1.0)  # phi in [0, 90 deg]: +angle is "flatter"
    cross = torch.linalg.cross(ray, a)
    sin_phi = cross.norm(dim=1)
    u = cross / sin_phi.clamp_min(1e-12)[:, None]
    phi = torch.atan2(sin_phi, (a * ray).sum(1))  # (N,)
    lo, hi = math.radians(1.0), math.radians(179.0)
    delta = (phi[:, None] + angles.to(R)[None]).clamp(lo, hi) - phi[:, None]  # (N, A)
    delta = torch.where(sin_phi[:, None] > math.sin(lo), delta, torch.zeros_like(delta))
    Q = axis_angle_to_rotation_matrix((u[:, None] * delta[..., None]).reshape(-1, 3)).reshape(*delta.shape, 3, 3)
    R2 = Q @ R[:, None]
    scale = torch.sin(phi[:, None] + delta) / sin_phi.clamp_min(1e-12)[:, None]
    scale = torch.where(sin_phi[:, None] > math.sin(lo), scale, torch.ones_like(scale))
    p2 = p[:, None] * scale[..., None]
    t2 = p2 - torch.einsum("naij,j->nai", R2, c_m)
    return R2, t2


def rod_axis(points: torch.Tensor, elongation: float = 2.0) -> tuple[torch.Tensor, torch.Tensor] | None:
    """The long axis and middle of a rod-like part, or None where the part is not one.

    The axis is the principal direction of the points (largest spread); the part counts as rod-like when its extent
    along it is at least ``elongation`` times its extent along each other principal direction.

    Args:
        points: (P, 3) model-frame surface points, mm; elongation: >= 1.

    Returns:
        (axis (3,) unit, middle (3,): the centre of the points' extent in the principal frame, mm), float32; or None.

    Example:
        >>> rod = torch.tensor([[x, y, z] for x in (-30., 30.) for y in (-4., 4.) for z in (1., 9.)])
        >>> axis, middle = rod_axis(rod)
        >>> [abs(round(float(v), 3)) for v in axis], [abs(round(float(v), 3)) for v in middle]
        ([1.0, 0.0, 0.0], [0.0, 0.0, 5.0])
        >>> rod_axis(rod * torch.tensor([0.1, 1., 1.])) is None  # 6 x 8 x 8 mm: not a rod
        True
    """
    KORNIA_CHECK_SHAPE(points, ["P", "3"])
    KORNIA_CHECK(float(elongation) >= 1.0, f"rod_axis: elongation must be >= 1, got {elongation}")
    pts = points.double()
    mean = pts.mean(0)
    _, vecs = torch.linalg.eigh((pts - mean).T @ (pts - mean))  # ascending: the last column is the longest
    proj = (pts - mean) @ vecs
    lo, hi = proj.min(0).values, proj.max(0).values
    ext = hi - lo
    if not bool(ext[2] >= float(elongation) * ext[:2].max()):
        return None
    return vecs[:, 2].float(), (mean + vecs @ (0.5 * (lo + hi))).float()


def spin_angles(step_deg: float, period_deg: float = 360.0) -> torch.Tensor:
    """Angles ``0, step, 2 step, ...`` below ``period_deg``, radians.

    Example:
        >>> [round(math.degrees(a)) for a in spin_angles(90.0).tolist()]
        [0, 90, 180, 270]
    """
    KORNIA_CHECK(step_deg > 0, f"spin_angles: step must be > 0 deg, got {step_deg}")
    n = max(1, int(math.floor(period_deg / step_deg + 1e-9)))
    return torch.arange(n, dtype=torch.float64) * math.radians(step_deg)


__all__ = ["pose_nms", "rod_axis", "spin_angles", "spin_poses", "tilt_poses"]
