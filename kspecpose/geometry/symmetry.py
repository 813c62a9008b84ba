"""Object symmetries in BOP ``models_info.json`` form, and canonical poses."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from kornia.core.check import KORNIA_CHECK
from kornia.geometry.conversions import axis_angle_to_rotation_matrix

from kspecpose.geometry.camera import check_pose


def _discrete(sym: Mapping[str, Any]) -> list[np.ndarray]:
    out = []
    for i, s in enumerate(sym.get("symmetries_discrete", []) or []):
        m = np.asarray(s, dtype=np.float64).reshape(-1)
        KORNIA_CHECK(m.size == 16, f"symmetries_discrete[{i}]: expected 16 numbers (a row-major 4x4), got {m.size}")
        out.append(m.reshape(4, 4))
    return out


def _continuous(sym: Mapping[str, Any]) -> list[tuple[np.ndarray, np.ndarray]]:
    out = []
    for i, s in enumerate(sym.get("symmetries_continuous", []) or []):
        KORNIA_CHECK("axis" in s, f"symmetries_continuous[{i}]: missing 'axis'")
        axis = np.asarray(s["axis"], dtype=np.float64).reshape(3)
        n = np.linalg.norm(axis)
        KORNIA_CHECK(n > 0, f"symmetries_continuous[{i}]: 'axis' must be non-zero")
        offset = np.asarray(s.get("offset", [0.0, 0.0, 0.0]), dtype=np.float64).reshape(3)
        out.append((axis / n, offset))
    return out


def bop_symmetry_step_deg(max_sym_disc_step: float = 0.01) -> float:
    """The angular step bop_toolkit discretises continuous symmetries with, in degrees.

    ``bop_toolkit_lib.misc.get_symmetry_transformations(info, max_sym_disc_step)`` takes
    ``ceil(pi / max_sym_disc_step)`` steps per turn. No surface point is farther than half the diameter
    from a symmetry axis (its half-turn image is on the object too), so one step moves every point by
    at most ``max_sym_disc_step`` diameters: 1 % for BOP's MSSD and MSPD (315 steps, 1.14 degrees).

    Example:
        >>> round(bop_symmetry_step_deg(0.01), 4)
        1.1429
    """
    KORNIA_CHECK(max_sym_disc_step > 0, f"max_sym_disc_step must be > 0, got {max_sym_disc_step}")
    return 360.0 / math.ceil(math.pi / max_sym_disc_step)


def symmetry_transforms(
    sym: Mapping[str, Any] | None,
    max_step_deg: float = 5.0,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """All symmetry transforms of an object, continuous ones discretised, as bop_toolkit does.

    Mirrors ``bop_toolkit_lib.misc.get_symmetry_transformations``: the identity
    plus each discrete symmetry, each composed with every step of every
    continuous symmetry (``R = R_cont @ R_disc``, ``t = R_cont @ t_disc + t_cont``
    with ``t_cont = offset - R_cont @ offset``). The step here is an angle
    (:func:`bop_symmetry_step_deg` converts bop_toolkit's fraction of the diameter),
    and the continuous identity step is kept so that the identity is always the
    first transform.

    Args:
        sym: a ``models_info.json`` entry (keys ``symmetries_discrete``: list of
            row-major 4x4 with mm translations; ``symmetries_continuous``: list of
            ``{"axis": [3], "offset": [3]}``), or ``None`` for no symmetry.
        max_step_deg: largest angular step for continuous symmetries.

    Returns:
        R: (S, 3, 3), t: (S, 3) mm, model-frame transforms ``x -> R x + t``; ``R[0]`` is the identity.

    Example:
        >>> R, t = symmetry_transforms({"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}, 90.0)
        >>> R.shape
        torch.Size([4, 3, 3])
    """
    sym = sym or {}
    KORNIA_CHECK(max_step_deg > 0, f"max_step_deg must be > 0, got {max_step_deg}")
    disc = [np.eye(4)] + _discrete(sym)
    cont = [np.eye(4)]
    for axis, offset in _continuous(sym):
        steps = int(math.ceil(360.0 / max_step_deg - 1e-9))
        new = []
        for base in cont:
            for i in range(steps):
                Rc = axis_angle_to_rotation_matrix(torch.from_numpy(axis * (2.0 * math.pi * i / steps))[None])[0].numpy()
                T = np.eye(4)
                T[:3, :3] = Rc
                T[:3, 3] = offset - Rc @ offset
                new.append(T @ base)
        cont = new
    mats = [c @ d for d in disc for c in cont]
    M = torch.from_numpy(np.stack(mats)).to(dtype=dtype, device=device)
    return M[:, :3, :3].contiguous(), M[:, :3, 3].contiguous()


def _skew(a: torch.Tensor) -> torch.Tensor:
    z = torch.zeros_like(a[..., 0])
    return torch.stack([z, -a[..., 2], a[..., 1], a[..., 2], z, -a[..., 0], -a[..., 1], a[..., 0], z], -1).reshape(*a.shape[:-1], 3, 3)


def canonical_pose(
    R: torch.Tensor,
    t: torch.Tensor,
    sym: Mapping[str, Any] | None,
    max_step_deg: float = 1.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Map every symmetric equivalent of a pose to one representative.

    Among the poses ``(R S_R, R S_t + t)`` over the object's symmetry group the
    representative is the one whose rotation is closest to the identity
    (largest trace). The choice depends only on the equivalence class, so all
    symmetric views of an object share one rough-pose class. A single continuous
    axis is solved in closed form; more than one falls back to a discretised
    search with ``max_step_deg``.

    Convention:
        ``R, t`` object-to-camera (BOP), mm; symmetries in BOP form, model frame.

    Args:
        R: (B, 3, 3); t: (B, 3); sym: ``models_info`` entry or ``None``.

    Returns:
        R_c: (B, 3, 3), t_c: (B, 3).

    Example:
        >>> sym = {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}
        >>> Rz = torch.tensor([[[0., -1., 0.], [1., 0., 0.], [0., 0., 1.]]])
        >>> Rc, tc = canonical_pose(Rz, torch.zeros(1, 3), sym)
        >>> bool(torch.allclose(Rc, torch.eye(3)[None], atol=1e-6))
        True
    """
    check_pose(R, t)
    sym = sym or {}
    cont = _continuous(sym)
    if len(cont) == 1:
        disc = [np.eye(4)] + _discrete(sym)
        D = torch.from_numpy(np.stack(disc)).to(R)  # (D, 4, 4)
        axis = torch.from_numpy(cont[0][0]).to(R)
        offset = torch.from_numpy(cont[0][1]).to(R)
        Rd, td = D[:, :3, :3], D[:, :3, 3]
        # Candidate rotation R Rc(theta) Rd; maximise trace(Rd R Rc(theta)) in closed form.
        M = torch.einsum("dij,bjk->bdik", Rd, R)  # (B, D, 3, 3)
        aMa = torch.einsum("i,bdij,j->bd", axis, M, axis)
        trM = M.diagonal(dim1=-2, dim2=-1).sum(-1)
        sin_coef = torch.einsum("bdij,ji->bd", M, _skew(axis))
        theta = torch.atan2(sin_coef, trM - aMa)
        score = torch.sqrt((trM - aMa) ** 2 + sin_coef**2) + aMa
        best = score.argmax(dim=1)
        b = torch.arange(R.shape[0], device=R.device)
        th = theta[b, best]
        Rc = axis_angle_to_rotation_matrix(axis[None] * th[:, None])
        tc = offset[None] - torch.einsum("bij,j->bi", Rc, offset)
        Rsym = Rc @ Rd[best]
        tsym = torch.einsum("bij,bj->bi", Rc, td[best]) + tc
    else:
        Rs, ts = symmetry_transforms(sym, max_step_deg, dtype=R.dtype, device=R.device)
        cand = torch.einsum("bij,sjk->bsik", R, Rs)
        best = cand.diagonal(dim1=-2, dim2=-1).sum(-1).argmax(dim=1)
        Rsym, tsym = Rs[best], ts[best]
    R_c = R @ Rsym
    t_c = torch.einsum("bij,bj->bi", R, tsym) + t
    return R_c, t_c
