"""Fibonacci-sphere viewpoint bins and in-plane rotation bins: the rough stage's codec."""

from __future__ import annotations

import math

import torch
from kornia.core.check import KORNIA_CHECK, KORNIA_CHECK_SHAPE
from torch import nn


def fibonacci_sphere(n: int, dtype: torch.dtype = torch.float32, device: torch.device | str | None = None) -> torch.Tensor:
    """Quasi-uniform unit vectors on the sphere (golden-angle spiral).

    Args:
        n: number of points, ``n >= 1``.

    Returns:
        (n, 3) unit vectors; ``z`` runs from near +1 to near -1.

    Example:
        >>> v = fibonacci_sphere(64)
        >>> v.shape, bool(torch.allclose(v.norm(dim=1), torch.ones(64)))
        (torch.Size([64, 3]), True)
    """
    KORNIA_CHECK(isinstance(n, int) and n >= 1, f"fibonacci_sphere: n must be a positive int, got {n!r}")
    i = torch.arange(n, dtype=torch.float64, device=device)
    z = 1.0 - (2.0 * i + 1.0) / n
    r = torch.sqrt((1.0 - z * z).clamp(min=0.0))
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    return torch.stack([r * torch.cos(phi), r * torch.sin(phi), z], dim=1).to(dtype)


def look_rotation(view_dir: torch.Tensor) -> torch.Tensor:
    """Canonical object-to-camera rotation whose optical axis is ``view_dir``.

    The camera looks along ``view_dir`` (object frame). Its image "up" follows the
    object's +z axis (or +x when the view is nearly parallel to z), so every
    viewpoint has one well-defined zero in-plane angle.

    Args:
        view_dir: (B, 3) unit vectors, camera-to-object direction in the object frame.

    Returns:
        (B, 3, 3) rotations ``R`` with ``R^T e_z = view_dir``.
    """
    KORNIA_CHECK_SHAPE(view_dir, ["B", "3"])
    v = torch.nn.functional.normalize(view_dir, dim=-1)
    ez = torch.zeros_like(v)
    ez[:, 2] = 1.0
    ex = torch.zeros_like(v)
    ex[:, 0] = 1.0
    ref = torch.where((v[:, 2:3].abs() > 0.99), ex, ez)
    x = torch.nn.functional.normalize(torch.linalg.cross(ref, v, dim=-1), dim=-1)
    y = torch.linalg.cross(v, x, dim=-1)
    # Rows of an object-to-camera rotation are the camera axes in object coordinates.
    return torch.stack([x, y, v], dim=1)


def rotation_about_z(theta: torch.Tensor) -> torch.Tensor:
    """(B,) angles -> (B, 3, 3) rotations about the camera's optical axis."""
    c, s = torch.cos(theta), torch.sin(theta)
    o, z = torch.ones_like(theta), torch.zeros_like(theta)
    return torch.stack([c, -s, z, s, c, z, z, z, o], dim=-1).reshape(-1, 3, 3)


class ViewpointBins(nn.Module):
    """Discretise rotations into (viewpoint, in-plane) classes, as SSD-6D and the paper do.

    A rotation ``R = Rz(theta) @ look_rotation(v)`` is described by its viewpoint
    ``v = R^T e_z`` (the direction from the camera toward the object centre,
    in the object frame) and the in-plane angle ``theta`` of the spin about the
    optical axis. ``v`` is binned to the nearest of ``n_viewpoints`` Fibonacci
    points and ``theta`` to ``n_inplane`` equal steps of ``2 pi / n_inplane``.

    Convention:
        ``R`` is object-to-camera (BOP ``cam_R_m2c``). The viewpoint ignores the
        object's offset from the optical axis: the rough stage works on crops,
        where the object is near the centre.

    Args:
        n_viewpoints: number of Fibonacci-sphere viewpoints (64 in the paper).
        n_inplane: number of in-plane bins (60 in the paper).

    Example:
        >>> bins = ViewpointBins(64, 60)
        >>> vp = torch.arange(64).repeat_interleave(60); ipr = torch.arange(60).repeat(64)
        >>> vp2, ipr2 = bins.encode(bins.decode(vp, ipr))
        >>> bool((vp2 == vp).all() and (ipr2 == ipr).all())
        True
    """

    viewpoints: torch.Tensor
    bin_rotations: torch.Tensor

    def __init__(self, n_viewpoints: int = 64, n_inplane: int = 60) -> None:
        super().__init__()
        KORNIA_CHECK(n_viewpoints >= 1 and n_inplane >= 1, "ViewpointBins: n_viewpoints and n_inplane must be >= 1")
        self.n_viewpoints = int(n_viewpoints)
        self.n_inplane = int(n_inplane)
        vps = fibonacci_sphere(self.n_viewpoints, dtype=torch.float64)
        self.register_buffer("viewpoints", vps.float(), persistent=False)
        self.register_buffer("bin_rotations", look_rotation(vps).float(), persistent=False)

    @property
    def num_viewpoints(self) -> int:
        return self.n_viewpoints

    @property
    def num_inplane(self) -> int:
        return self.n_inplane

    @property
    def num_classes(self) -> int:
        return self.n_viewpoints * self.n_inplane

    @property
    def inplane_step(self) -> float:
        """In-plane bin width in radians."""
        return 2.0 * math.pi / self.n_inplane

    def view_direction(self, R: torch.Tensor) -> torch.Tensor:
        """(B, 3, 3) -> (B, 3) camera-to-object direction in the object frame."""
        return R[:, 2, :]

    def encode_continuous(self, R: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Nearest viewpoint bin and the continuous in-plane angle relative to it.

        Returns:
            vp: (B,) long viewpoint index; theta: (B,) angle in ``[0, 2 pi)``.
        """
        KORNIA_CHECK_SHAPE(R, ["B", "3", "3"])
        v = self.view_direction(R)
        vp = (v @ self.viewpoints.to(R).T).argmax(dim=1)
        R0 = self.bin_rotations.to(R)[vp]
        Rz = R @ R0.transpose(-1, -2)
        theta = torch.atan2(Rz[:, 1, 0] - Rz[:, 0, 1], Rz[:, 0, 0] + Rz[:, 1, 1])
        return vp, torch.remainder(theta, 2.0 * math.pi)

    def encode(self, R: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Map rotations to their nearest (viewpoint, in-plane) class.

        Args:
            R: (B, 3, 3) object-to-camera rotations.

        Returns:
            vp: (B,) long in ``[0, n_viewpoints)``; ipr: (B,) long in ``[0, n_inplane)``.
        """
        vp, theta = self.encode_continuous(R)
        ipr = torch.round(theta / self.inplane_step).long() % self.n_inplane
        return vp, ipr

    def decode(self, vp: torch.Tensor, ipr: torch.Tensor) -> torch.Tensor:
        """Bin-centre rotation of each class.

        Args:
            vp: (B,) viewpoint indices; ipr: (B,) in-plane indices.

        Returns:
            (B, 3, 3) object-to-camera rotations (float32 on the indices' device).
        """
        KORNIA_CHECK_SHAPE(vp, ["B"])
        KORNIA_CHECK_SHAPE(ipr, ["B"])
        KORNIA_CHECK(bool(((vp >= 0) & (vp < self.n_viewpoints)).all()), f"vp out of range [0, {self.n_viewpoints})")
        KORNIA_CHECK(bool(((ipr >= 0) & (ipr < self.n_inplane)).all()), f"ipr out of range [0, {self.n_inplane})")
        R0 = self.bin_rotations.to(vp.device)[vp.long()]
        theta = ipr.to(R0.dtype) * self.inplane_step
        return rotation_about_z(theta) @ R0

    def decode_continuous(self, vp: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
        """Rotation of viewpoint bin ``vp`` spun by a continuous angle ``theta`` (B,) radians."""
        R0 = self.bin_rotations.to(theta.device, theta.dtype)[vp.long()]
        return rotation_about_z(theta) @ R0

    def viewpoint_neighbours(self, k: int = 6) -> torch.Tensor:
        """(n_viewpoints, k) indices of each viewpoint's k nearest other viewpoints."""
        d = self.viewpoints @ self.viewpoints.T
        d.fill_diagonal_(-2.0)
        return d.topk(min(k, self.n_viewpoints - 1), dim=1).indices

    def forward(self, R: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.encode(R)
