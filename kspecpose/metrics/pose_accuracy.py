"""Per-object ADD / ADD-S success rates accumulated over an epoch, as a torchmetrics ``Metric``."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from kornia.core.check import KORNIA_CHECK
from torchmetrics import Metric

from kspecpose.metrics.input_checks import check_per_sample, check_pose_pair
from kspecpose.metrics.pose_errors import add, add_s

_STATES = ("count", "add_correct", "add_s_correct", "add_sum", "add_s_sum")
_PER_OBJECT_FIELDS = ("obj_ids", "count", "add", "add_s", "add_mm", "add_s_mm")


@dataclass
class PoseAccuracyResult:
    """What :meth:`PoseAccuracy.compute` returns; only objects that had samples are listed.

    Attributes:
        obj_ids: (O,) int64 object ids, ascending.
        count: (O,) int64 number of poses per object.
        add: (O,) fraction of poses with ADD < ``add_threshold`` x diameter.
        add_s: (O,) fraction of poses with ADD-S < ``add_s_threshold`` x diameter.
        add_mm: (O,) mean ADD per object, mm.
        add_s_mm: (O,) mean ADD-S per object, mm.
        add_all: () ADD success rate over all poses (each pose counts once).
        add_s_all: () ADD-S success rate over all poses.
    """

    obj_ids: torch.Tensor
    count: torch.Tensor
    add: torch.Tensor
    add_s: torch.Tensor
    add_mm: torch.Tensor
    add_s_mm: torch.Tensor
    add_all: torch.Tensor
    add_s_all: torch.Tensor

    def __setattr__(self, name: str, value: Any) -> None:
        # torchmetrics squeezes one-element tensors in compute() results (by setattr on a copy);
        # keep the per-object fields (O,) even when only one object was seen.
        if name in _PER_OBJECT_FIELDS and isinstance(value, torch.Tensor):
            value = torch.atleast_1d(value)
        super().__setattr__(name, value)

    def as_dict(self, prefix: str = "") -> dict[str, float]:
        """Flat ``{name: float}`` for ``LightningModule.log_dict``.

        Keys: ``{prefix}add``, ``{prefix}add_s`` (over all poses), and per object ``{prefix}add/obj_XX``,
        ``{prefix}add_s/obj_XX``, ``{prefix}add_mm/obj_XX``, ``{prefix}add_s_mm/obj_XX``.
        """
        out = {f"{prefix}add": float(self.add_all), f"{prefix}add_s": float(self.add_s_all)}
        for i, obj in enumerate(self.obj_ids.tolist()):
            for name in ("add", "add_s", "add_mm", "add_s_mm"):
                out[f"{prefix}{name}/obj_{obj:02d}"] = float(getattr(self, name)[i])
        return out


class PoseAccuracy(Metric):
    """Per-object ADD@``add_threshold``·d and ADD-S@``add_s_threshold``·d success rates (the paper's Table 1).

    The set of object ids is fixed at construction, so every state is a ``(O,)`` tensor summed across
    processes (``dist_reduce_fx="sum"``): the metric gives the same result under DDP as on one process.
    Model points and diameters are given per object at construction (usual case: one instance per split
    in a LightningModule) or per :meth:`update` call.

    Args:
        points: ``{obj_id: (N, 3) model points, mm}``.
        diameters: ``{obj_id: diameter, mm}``.
        obj_ids: the object ids to track; defaults to the keys of ``points`` (or of ``diameters``).
        add_threshold: ADD success threshold as a fraction of the diameter (paper: 0.1).
        add_s_threshold: ADD-S success threshold as a fraction of the diameter (paper: 0.01).
        add_s_backend: passed to :func:`add_s`.
        **kwargs: :class:`torchmetrics.Metric` options.

    In a LightningModule (one instance per split; it moves with the module, points follow lazily)::

        self.val_acc = PoseAccuracy.from_models(datamodule.models)          # in __init__ / setup
        self.val_acc.update(R, t, batch.R, batch.t, batch.obj_id)           # in validation_step
        self.log_dict(self.val_acc.compute().as_dict("val/"))               # in on_validation_epoch_end
        self.val_acc.reset()

    Example:
        >>> pts = {1: torch.randn(50, 3), 2: torch.randn(50, 3)}
        >>> acc = PoseAccuracy(pts, diameters={1: 10.0, 2: 10.0})
        >>> R = torch.eye(3).repeat(2, 1, 1); t = torch.zeros(2, 3)
        >>> acc.update(R, t + torch.tensor([[0.5, 0., 0.], [2., 0., 0.]]), R, t, obj_id=torch.tensor([1, 2]))
        >>> res = acc.compute()
        >>> [round(float(a), 4) for a in res.add], round(float(res.add_all), 4)
        ([1.0, 0.0], 0.5)
        >>> sorted(res.as_dict("val/"))[:3]
        ['val/add', 'val/add/obj_01', 'val/add/obj_02']
    """

    is_differentiable = False
    higher_is_better = True
    full_state_update = False

    def __init__(
        self,
        points: Mapping[int, torch.Tensor] | None = None,
        diameters: Mapping[int, float] | None = None,
        obj_ids: Sequence[int] | None = None,
        add_threshold: float = 0.1,
        add_s_threshold: float = 0.01,
        add_s_backend: str = "auto",
        **kwargs: Any,
    ) -> None:
        super().__init__(**kwargs)
        KORNIA_CHECK(add_threshold > 0 and add_s_threshold > 0, "add_threshold and add_s_threshold must be > 0")
        if obj_ids is None:
            obj_ids = list(points or diameters or [])
        ids = sorted({int(i) for i in obj_ids})
        KORNIA_CHECK(len(ids) > 0, "PoseAccuracy: give obj_ids, or points / diameters keyed by obj_id")
        self._points = {int(k): torch.as_tensor(v) for k, v in (points or {}).items()}
        self._diameters = {int(k): float(v) for k, v in (diameters or {}).items()}
        for name, table in (("points", self._points), ("diameters", self._diameters)):
            extra = sorted(set(table) - set(ids))
            KORNIA_CHECK(not extra, f"PoseAccuracy: {name} has obj_ids {extra} that are not in obj_ids {ids}")
        for k, v in self._diameters.items():
            KORNIA_CHECK(v > 0, f"PoseAccuracy: diameters[{k}] must be > 0, got {v}")
        self.obj_ids = ids
        self.add_threshold = float(add_threshold)
        self.add_s_threshold = float(add_s_threshold)
        self.add_s_backend = add_s_backend
        for name in _STATES:
            self.add_state(name, torch.zeros(len(ids), dtype=torch.float64), dist_reduce_fx="sum")

    @classmethod
    def from_models(cls, models: Mapping[int, Any], num_points: int = 1000, seed: int = 0, **kwargs: Any) -> PoseAccuracy:
        """Build from ``{obj_id: ObjectModel}`` (e.g. a DataModule's ``.models``) with ``num_points`` surface samples each."""
        points = {int(k): m.sample_points(num_points, seed=seed) for k, m in models.items()}
        return cls(points, {int(k): float(m.diameter) for k, m in models.items()}, **kwargs)

    def _positions(self, obj: torch.Tensor) -> torch.Tensor:
        ids = torch.tensor(self.obj_ids, dtype=torch.long, device=obj.device)
        pos = torch.searchsorted(ids, obj).clamp(max=len(self.obj_ids) - 1)
        unknown = ids[pos] != obj
        KORNIA_CHECK(
            not bool(unknown.any()),
            f"PoseAccuracy.update: obj_id {obj[unknown].unique().tolist()} not among the tracked {self.obj_ids}",
        )
        return pos

    def _object_points(self, obj: int, like: torch.Tensor) -> torch.Tensor:
        KORNIA_CHECK(obj in self._points, f"PoseAccuracy.update: no points for obj_id {obj}; pass points= or give them at construction")
        p = self._points[obj]
        if p.device != like.device:
            # Cache on the poses' device so each update does not copy the model again.
            p = self._points[obj] = p.to(like.device)
        return p

    def update(
        self,
        R_est: torch.Tensor,
        t_est: torch.Tensor,
        R_gt: torch.Tensor,
        t_gt: torch.Tensor,
        obj_id: torch.Tensor | int,
        points: torch.Tensor | None = None,
        diameter: torch.Tensor | float | None = None,
    ) -> None:
        """Accumulate a batch of estimates.

        Args:
            R_est: (B, 3, 3); t_est: (B, 3) mm; R_gt: (B, 3, 3); t_gt: (B, 3) mm.
            obj_id: (B,) int64 or one int for the whole batch.
            points: None (use the construction table), or (N, 3) / (B, N, 3) mm for this batch.
            diameter: None (use the construction table), or (B,) / a scalar, mm.
        """
        B = check_pose_pair(R_est, t_est, R_gt, t_gt)
        R_est, t_est, R_gt, t_gt = (x.detach() for x in (R_est, t_est, R_gt, t_gt))
        obj = torch.as_tensor(obj_id, device=R_est.device).long()
        obj = obj.expand(B).contiguous() if obj.dim() == 0 else obj.contiguous()
        KORNIA_CHECK(obj.shape == (B,), f"obj_id: expected shape ({B},) or an int, got {tuple(obj.shape)}")
        pos = self._positions(obj)
        if diameter is None:
            missing = sorted(set(obj.unique().tolist()) - set(self._diameters))
            KORNIA_CHECK(not missing, f"PoseAccuracy.update: no diameter for obj_id {missing}; pass diameter=")
            table = torch.tensor([self._diameters.get(i, 1.0) for i in self.obj_ids], dtype=R_est.dtype, device=R_est.device)
            d = table[pos]
        else:
            d = check_per_sample(diameter, B, R_est, "diameter")
        if points is not None:
            e_add = add(R_est, t_est, R_gt, t_gt, points)
            e_add_s = add_s(R_est, t_est, R_gt, t_gt, points, backend=self.add_s_backend)
        else:
            e_add, e_add_s = R_est.new_empty(B), R_est.new_empty(B)
            for o in obj.unique().tolist():
                m = obj == o
                p = self._object_points(o, R_est)
                e_add[m] = add(R_est[m], t_est[m], R_gt[m], t_gt[m], p)
                e_add_s[m] = add_s(R_est[m], t_est[m], R_gt[m], t_gt[m], p, backend=self.add_s_backend)
        values = {
            "count": torch.ones_like(e_add),
            "add_correct": (e_add < self.add_threshold * d).to(e_add.dtype),
            "add_s_correct": (e_add_s < self.add_s_threshold * d).to(e_add.dtype),
            "add_sum": e_add,
            "add_s_sum": e_add_s,
        }
        dev = self.count.device
        pos = pos.to(dev)
        for name, v in values.items():
            getattr(self, name).index_add_(0, pos, v.to(device=dev, dtype=torch.float64))

    def compute(self) -> PoseAccuracyResult:
        """Rates and mean errors per object seen so far; raises if :meth:`update` got no poses."""
        seen = self.count > 0
        KORNIA_CHECK(bool(seen.any()), "PoseAccuracy.compute: no poses were given to update()")
        n = self.count[seen]
        ids = torch.tensor(self.obj_ids, dtype=torch.long, device=n.device)[seen]
        return PoseAccuracyResult(
            obj_ids=ids,
            count=n.long(),
            add=self.add_correct[seen] / n,
            add_s=self.add_s_correct[seen] / n,
            add_mm=self.add_sum[seen] / n,
            add_s_mm=self.add_s_sum[seen] / n,
            add_all=self.add_correct.sum() / n.sum(),
            add_s_all=self.add_s_correct.sum() / n.sum(),
        )
