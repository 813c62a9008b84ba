"""Per-instance errors of estimated poses against ground truth, for every refinement iteration."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch

from kspecpose.geometry import bop_symmetry_step_deg, symmetry_transforms
from kspecpose.metrics import add, add_s, mspd, mssd, rotation_error_deg, translation_error


@dataclass
class InstanceErrors:
    """Errors of I estimates of one object (one row per GT instance), per iteration.

    Attributes:
        obj_id: the object.
        diameter: its diameter, mm.
        add, add_s, mssd: (T, I) mm, T = number of stage steps (index 0 the first pose, T-1 the final one).
        mspd: (T, I) pixels; image_width: (I,) width of each instance's image (BOP's MSPD threshold scaling).
        re_deg: (T, I) rotation error in degrees (not symmetry-aware); te: (T, I) translation error, mm.
        found: (I,) bool, False where there was no estimate (all errors are +inf there).
        scene_id, im_id: (I,) BOP ids; score: (I,); time_s: (I,).
        R: (I, 3, 3), t: (I, 3): the final estimates (for the BOP19 file).
        box_side: (I,) longer side of the GT visible box in px (NaN where unknown): accuracy by apparent size.
        symmetries: the object's BOP symmetry entry.
    """

    obj_id: int
    diameter: float
    add: torch.Tensor
    add_s: torch.Tensor
    mssd: torch.Tensor
    mspd: torch.Tensor
    re_deg: torch.Tensor
    te: torch.Tensor
    found: torch.Tensor
    scene_id: torch.Tensor
    im_id: torch.Tensor
    score: torch.Tensor
    time_s: torch.Tensor
    image_width: torch.Tensor
    R: torch.Tensor
    t: torch.Tensor
    box_side: torch.Tensor | None = None
    symmetries: dict | None = None

    @property
    def num_steps(self) -> int:
        return int(self.add.shape[0])

    @property
    def num_instances(self) -> int:
        return int(self.add.shape[1])

    @staticmethod
    def concat(parts: list["InstanceErrors"]) -> "InstanceErrors":
        """Join instances of one object; step counts are padded with the last step."""
        T = max(p.num_steps for p in parts)

        def pad(x: torch.Tensor) -> torch.Tensor:
            return torch.cat([x, x[-1:].expand(T - x.shape[0], *x.shape[1:])]) if x.shape[0] < T else x

        cat = lambda name, stepped: torch.cat([pad(getattr(p, name)) if stepped else getattr(p, name) for p in parts], dim=1 if stepped else 0)  # noqa: E731
        return InstanceErrors(
            obj_id=parts[0].obj_id,
            diameter=parts[0].diameter,
            **{k: cat(k, True) for k in ("add", "add_s", "mssd", "mspd", "re_deg", "te")},
            **{k: cat(k, False) for k in ("found", "scene_id", "im_id", "score", "time_s", "image_width", "R", "t")},
            box_side=torch.cat([p.sides() for p in parts]),
            symmetries=parts[0].symmetries,
        )

    def at_step(self, step: int) -> "InstanceErrors":
        """The errors as if the stages had stopped after ``step`` (0: the first pose; -1: the final one), e.g. to
        report a refiner's before and after from one run. ``R``, ``t`` stay the final estimates."""
        T = self.num_steps
        k = int(step) % T if -T <= int(step) < T else None
        if k is None:
            raise IndexError(f"InstanceErrors.at_step: step {step} out of range for {T} steps")
        return dataclasses.replace(self, **{n: getattr(self, n)[: k + 1] for n in ("add", "add_s", "mssd", "mspd", "re_deg", "te")})

    def sides(self) -> torch.Tensor:
        """(I,) :attr:`box_side`, NaN where it was not recorded."""
        return self.box_side if self.box_side is not None else torch.full((self.num_instances,), float("nan"))


ObjectErrorTables = dict[int, InstanceErrors]


def instance_errors(
    model: Any,
    R_iters: torch.Tensor,
    t_iters: torch.Tensor,
    R_gt: torch.Tensor,
    t_gt: torch.Tensor,
    K: torch.Tensor,
    *,
    found: torch.Tensor | None = None,
    scene_id: torch.Tensor | None = None,
    im_id: torch.Tensor | None = None,
    score: torch.Tensor | None = None,
    time_s: torch.Tensor | None = None,
    image_width: int | torch.Tensor = 640,
    points: torch.Tensor | None = None,
    num_points: int = 1000,
    sym_step_deg: float | None = None,
    box_side: torch.Tensor | None = None,
) -> InstanceErrors:
    """All errors of I instances of one object, for each of T pose steps.

    Args:
        model: the :class:`~kspecpose.objects.ObjectModel`.
        R_iters: (T, I, 3, 3), t_iters: (T, I, 3) estimates per step (mm).
        R_gt: (I, 3, 3), t_gt: (I, 3) ground truth; K: (I, 3, 3) or (3, 3).
        found: (I,) bool; instances without an estimate get infinite errors.
        points: (N, 3) model points (default: ``num_points`` seeded surface samples).
        sym_step_deg: discretisation of continuous symmetries for MSSD / MSPD; default bop_toolkit's
            (:func:`~kspecpose.geometry.bop_symmetry_step_deg`: no point moves more than 1 % of the diameter per step).
        box_side: (I,) longer side of each GT visible box, px.

    Returns:
        :class:`InstanceErrors`.
    """
    T, I = R_iters.shape[:2]
    pts = points if points is not None else model.sample_points(num_points, seed=0)
    sR, st = symmetry_transforms(model.symmetries, bop_symmetry_step_deg(0.01) if sym_step_deg is None else sym_step_deg)
    K = K.expand(I, 3, 3) if K.dim() == 3 and K.shape[0] == 1 else (K[None].expand(I, 3, 3) if K.dim() == 2 else K)
    found = torch.ones(I, dtype=torch.bool) if found is None else found.bool()
    out: dict[str, list[torch.Tensor]] = {k: [] for k in ("add", "add_s", "mssd", "mspd", "re_deg", "te")}
    for k in range(T):
        R, t = R_iters[k].float(), t_iters[k].float()
        # Missing estimates are scored at the GT pose and then set to +inf, so no metric sees garbage.
        R = torch.where(found[:, None, None], R, R_gt)
        t = torch.where(found[:, None], t, t_gt + 1.0)
        vals = {
            "add": add(R, t, R_gt, t_gt, pts),
            "add_s": add_s(R, t, R_gt, t_gt, pts),
            "mssd": mssd(R, t, R_gt, t_gt, pts, sR, st),
            "mspd": mspd(R, t, R_gt, t_gt, K, pts, sR, st),
            "re_deg": rotation_error_deg(R, R_gt),
            "te": translation_error(t, t_gt),
        }
        for name, v in vals.items():
            out[name].append(torch.where(found, v.float(), torch.full_like(v.float(), float("inf"))))
    z = lambda x, fill: (torch.as_tensor(x) if x is not None else torch.full((I,), fill)).reshape(I)  # noqa: E731
    width = torch.as_tensor(image_width, dtype=torch.float32).reshape(-1).expand(I)
    return InstanceErrors(
        obj_id=int(model.obj_id),
        diameter=float(model.diameter),
        **{name: torch.stack(v) for name, v in out.items()},
        found=found,
        scene_id=z(scene_id, 0).long(),
        im_id=z(im_id, 0).long(),
        score=z(score, 1.0).float(),
        time_s=z(time_s, 0.0).float(),
        image_width=width.clone(),
        R=R_iters[-1].float(),
        t=t_iters[-1].float(),
        box_side=None if box_side is None else torch.as_tensor(box_side, dtype=torch.float32).reshape(I),
        symmetries=getattr(model, "symmetries", None),
    )


def group_by_object(parts: Mapping[int, list[InstanceErrors]]) -> ObjectErrorTables:
    return {obj_id: InstanceErrors.concat(p) for obj_id, p in sorted(parts.items()) if p}
