"""Per-object tensors that the LightningModules' metrics, losses and decoders look up by ``obj_id``."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from kornia.core.check import KORNIA_CHECK
from omegaconf import OmegaConf
from torch import nn

from kspecpose.geometry import symmetry_transforms
from kspecpose.metrics import pad_symmetries, rotation_error_deg
from kspecpose.models.rough_decode import stack_extent_points
from kspecpose.objects import ObjectModel


def as_object_models(objects: Any) -> dict[int, ObjectModel] | None:
    """``{obj_id: ObjectModel}`` from a mapping whose values may be Hydra structured configs, or from built-in names,
    ids or mesh files (:func:`~kspecpose.data.scenes.resolve_models`); ``None`` when empty.

    Raises:
        TypeError: a mapping whose values are names or paths (``{6: "part.stl"}``): the object check of a
            checkpoint cannot read them.
    """
    if objects is None or (hasattr(objects, "__len__") and len(objects) == 0):
        return None
    if not isinstance(objects, Mapping):
        from kspecpose.data.scenes import resolve_models

        return resolve_models(objects)
    out = {}
    for k, m in objects.items():
        # hydra.utils.instantiate(cfg, objects=models) turns dataclass kwargs into structured configs.
        m = OmegaConf.to_object(m) if OmegaConf.is_config(m) else m
        if isinstance(m, (str, Path, int)):
            raise TypeError(f"objects: expected {{obj_id: ObjectModel}} (or a list of built-in names and mesh files), got "
                            f"{type(m).__name__} {m!r} for obj_id {k}")
        out[int(k)] = m
    return out


class ObjectTensors(nn.Module):
    """Per-object tensors the metrics and the decoder need, stacked by object and looked up by ``obj_id``.

    Buffers are non-persistent (rebuilt from the models, not stored in checkpoints) and follow the module's device.

    Attributes:
        extent: (O, M, 3) convex-hull vertices (padded by repetition) for the depth from box size, mm.
        sym_R: (O, S, 3, 3), sym_t: (O, S, 3), sym_mask: (O, S): each object's symmetry set, padded.
        diameter: (O,) mm.
        lut: (max_id + 1,) row of each obj_id, -1 where unknown.
    """

    extent: torch.Tensor
    sym_R: torch.Tensor
    sym_t: torch.Tensor
    sym_mask: torch.Tensor
    diameter: torch.Tensor
    lut: torch.Tensor

    def __init__(self, objects: Mapping[int, ObjectModel], sym_step_deg: float = 1.0, owner: str = "ObjectTensors") -> None:
        super().__init__()
        self.owner = owner
        KORNIA_CHECK(len(objects) > 0, "ObjectTensors: needs at least one object model")
        self.obj_ids = sorted(int(k) for k in objects)
        models = [objects[k] for k in sorted(objects, key=int)]
        self.symmetries = {oid: m.symmetries for oid, m in zip(self.obj_ids, models)}
        for oid, m in zip(self.obj_ids, models):
            KORNIA_CHECK(isinstance(m, ObjectModel), f"objects[{oid}]: expected an ObjectModel, got {type(m).__name__}")
        ext_t = stack_extent_points(models)
        sR, st, mask = pad_symmetries([symmetry_transforms(m.symmetries, sym_step_deg) for m in models])
        lut = torch.full((max(self.obj_ids) + 1,), -1, dtype=torch.long)
        lut[torch.tensor(self.obj_ids)] = torch.arange(len(models))
        for name, value in (
            ("extent", ext_t),
            ("sym_R", sR),
            ("sym_t", st),
            ("sym_mask", mask),
            ("diameter", torch.tensor([float(m.diameter) for m in models])),
            ("lut", lut),
        ):
            self.register_buffer(name, value, persistent=False)

    def rows(self, obj_id: torch.Tensor) -> torch.Tensor:
        """(B,) obj_ids -> (B,) row indices; unknown ids raise a clear error."""
        oid = obj_id.long().to(self.lut.device)
        known = (oid >= 0) & (oid < self.lut.shape[0])
        rows = torch.where(known, self.lut[oid.clamp(0, self.lut.shape[0] - 1)], torch.full_like(oid, -1))
        if bool((rows < 0).any()):
            bad = sorted(set(oid[rows < 0].tolist()))
            raise KeyError(f"{self.owner}: obj_id {bad} not among the module's objects {self.obj_ids}")
        return rows

    def nearest_symmetric_gt(
        self, R_est: torch.Tensor, R_gt: torch.Tensor, t_gt: torch.Tensor, obj_id: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The GT's symmetric equivalent nearest in rotation to each estimate, the reference of symmetric-aware ADD.

        Args:
            R_est: (B, 3, 3); R_gt: (B, 3, 3); t_gt: (B, 3) mm; obj_id: (B,).

        Returns:
            rot_err: (B,) degrees to that equivalent; R_ref: (B, 3, 3); t_ref: (B, 3).

        Convention:
            Object-to-camera poses; a symmetry ``(S_R, S_t)`` acts in the model frame, so the equivalent pose is
            ``(R_gt S_R, R_gt S_t + t_gt)`` (BOP ``models_info.json`` symmetries).
        """
        rows = self.rows(obj_id)
        sR, st = self.sym_R[rows].to(R_est), self.sym_t[rows].to(R_est)
        rot_err, best = symmetric_rotation_error_deg(R_est, R_gt, sR, self.sym_mask[rows])
        b = torch.arange(R_est.shape[0], device=R_est.device)
        R_ref = R_gt @ sR[b, best]
        t_ref = torch.einsum("bij,bj->bi", R_gt, st[b, best]) + t_gt
        return rot_err, R_ref, t_ref


def symmetric_rotation_error_deg(
    R_est: torch.Tensor, R_gt: torch.Tensor, sym_R: torch.Tensor, sym_mask: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Rotation error to the nearest symmetric equivalent of the GT, ``min_S angle(R_est, R_gt S_R)``.

    Args:
        R_est: (B, 3, 3); R_gt: (B, 3, 3); sym_R: (B, S, 3, 3) model-frame symmetry rotations;
        sym_mask: (B, S) bool, True on real transforms (padding excluded).

    Returns:
        err: (B,) degrees; best: (B,) index of the minimising transform.

    Example:
        >>> Rz180 = torch.diag(torch.tensor([-1., -1., 1.]))[None]
        >>> sym = torch.stack([torch.eye(3), Rz180[0]])[None]
        >>> err, best = symmetric_rotation_error_deg(Rz180, torch.eye(3)[None], sym)
        >>> float(err[0]) < 1e-3, int(best[0])
        (True, 1)
    """
    B, S = sym_R.shape[:2]
    R_s = (R_gt[:, None] @ sym_R).reshape(B * S, 3, 3)
    err = rotation_error_deg(R_est.repeat_interleave(S, dim=0), R_s).reshape(B, S)
    if sym_mask is not None:
        err = err.masked_fill(~sym_mask, float("inf"))
    best = err.argmin(dim=1)
    return err.gather(1, best[:, None])[:, 0], best


__all__ = ["ObjectTensors", "as_object_models", "symmetric_rotation_error_deg"]
