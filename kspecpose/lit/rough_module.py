"""``RoughPoseModule``: the rough stage (paper §III-C) as a self-contained LightningModule.

It trains :class:`~kspecpose.models.RoughPoseNet` with ``L_vp + L_ipr + L_2Doff`` and validates the decoded poses
with symmetric-aware metrics. It reads no files and writes none: what it needs comes in through the constructor
(the net, optimiser factories, object models) and the batches (``RoughBatch`` or anything with the same fields).
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence
from typing import Any

import pytorch_lightning as pl
import torch
import torchmetrics
from kornia.core.check import KORNIA_CHECK
from torch import nn

from kspecpose.geometry import ViewpointBins, canonical_pose
from kspecpose.lit.batch_fields import batch_field
from kspecpose.lit.checkpoint_objects import object_set_or_none, save_object_set, verify_object_set
from kspecpose.lit.object_tensors import ObjectTensors, as_object_models
from kspecpose.lit.optimizers import OptimizerFactory, SchedulerFactory, build_optimizers
from kspecpose.metrics import PoseAccuracy, rotation_error_deg
from kspecpose.models.rough_decode import (
    DECODE_MODES,
    allocentric_to_egocentric,
    centre_ray,
    egocentric_to_allocentric,
    rotation_from_logits,
    translation_from_rough,
)
from kspecpose.models.rough_loss import RoughLossOutput, RoughPoseLoss
from kspecpose.models.rough_net import RoughPoseNet, RoughPoseOutput
from kspecpose.objects import ObjectModel

_BATCH_FIELDS = ("image", "box", "K", "R", "t", "R_canon", "t_canon", "vp", "ipr", "offset", "obj_id", "diameter")


_field = functools.partial(batch_field, owner="RoughPoseModule", expected=f"a RoughBatch with {_BATCH_FIELDS}")


class _SplitMetrics(nn.Module):
    """One split's accumulators (separate objects per split, so val and test never mix)."""

    def __init__(self, pose: PoseAccuracy | None) -> None:
        super().__init__()
        self.vp_acc = torchmetrics.MeanMetric()
        self.ipr_acc = torchmetrics.MeanMetric()
        self.rot_err = torchmetrics.CatMetric()
        self.t_err = torchmetrics.CatMetric()
        self.pose = pose


class RoughPoseModule(pl.LightningModule):
    """Train and evaluate the rough pose net: viewpoint and in-plane classification plus 2D offset.

    Args:
        net: a :class:`RoughPoseNet`; ``None`` builds one from ``net_config`` (how checkpoints are reloaded).
        optimizer: a factory ``params -> Optimizer`` (Hydra ``_partial_: true``); default ``AdamW(lr=1e-3)``.
        scheduler: a factory ``optimizer -> LRScheduler`` (``_partial_``) or ``None``.
        objects: ``obj_id -> ObjectModel`` of the objects the batches hold. Needed for the pose metrics (ADD,
            ADD-S, symmetric rotation error) and the depth refinement in :meth:`decode`. Without it only the
            classification metrics, ``val/loss`` and a rotation error against the canonical GT are logged.
        n_viewpoints, n_inplane: the bin codec (must match the data's targets and the net's heads).
        crop_size: input side S (must match the net and the data).
        crop_pad: the factor the data's square crop box is enlarged by around the object's 2D box
            (``RoughBatch.box``); the depth decoding depends on it (see :mod:`kspecpose.models.rough_decode`).
        smoothing, n_vp_neighbours, ipr_radius, loss_weights, vp_class_weights, ipr_class_weights:
            :class:`~kspecpose.models.rough_loss.RoughPoseLoss` settings (neighbour label smoothing, class weights,
            ``(w_vp, w_ipr, w_off)``).
        allocentric: classify the allocentric rotation (what the crop shows, independent of where the object sits
            in the image; see :mod:`kspecpose.models.rough_decode`). The targets are then derived here from the
            batch's GT (``R``, ``t_canon``) instead of taken from ``batch.vp`` / ``batch.ipr`` (egocentric, the
            paper's choice: ``allocentric=False``). The default because a crop cannot show where it was cut from:
            egocentric labels of one appearance differ by the off-axis angle of the object (up to ~28 deg).
        decode_mode: ``'argmax'`` or ``'topk_blend'``; decode_k: candidates blended by ``'topk_blend'``.
        refine_depth: refine the box depth by the decoded rotation's projected extent.
        n_metric_points: surface samples per object for ADD / ADD-S.
        sym_step_deg: angular step of continuous symmetries in the symmetric metrics.
        add_threshold, add_s_threshold: success thresholds as fractions of the diameter (paper: 0.1 and 0.01).
        scheduler_interval: ``'epoch'`` or ``'step'``; scheduler_monitor: metric for ``ReduceLROnPlateau``.
        net_config: the net's constructor arguments; filled in from ``net`` and saved, so that
            ``RoughPoseModule.load_from_checkpoint(path)`` rebuilds the net without being given one.

    Metrics (``{split}`` is ``val`` or ``test``; each split has its own metric objects):
        ``train/loss`` (+ ``train/loss_vp``, ``_ipr``, ``_offset``, ``train/vp_acc``, ``train/ipr_acc``);
        ``{split}/loss`` (+ parts), ``{split}/vp_acc``, ``{split}/ipr_acc`` (against :meth:`targets`);
        ``{split}/rot_err_median_deg`` (to the GT's nearest symmetric equivalent), ``{split}/t_err_median_mm``;
        with ``objects``: ``{split}/add_0.1d`` (ADD against that nearest equivalent, i.e. symmetric-aware),
        ``{split}/add_s_0.01d`` and per object ``{split}/add_0.1d/obj_XX``, ``{split}/add_s_0.01d/obj_XX``
        (the thresholds in the names follow ``add_threshold`` / ``add_s_threshold``).

    Checkpoints:
        ``save_hyperparameters(ignore=['net', 'objects', 'optimizer', 'scheduler'])`` stores ``net_config`` and
        every other setting as plain Python values; the state dict holds the net's weights (the object tables
        are not stored: they are rebuilt from ``objects``). Reload for inference with
        ``RoughPoseModule.load_from_checkpoint(path, objects=models)``: the net is rebuilt from ``net_config``
        (``net=...`` may be given instead; it must have the saved architecture), and ``objects`` is optional
        (needed for the pose metrics and the extent-based depth). The optimiser and scheduler factories are
        left out because pickled callables would not load under ``torch.load(weights_only=True)``, which
        Lightning uses on resume; resuming (``trainer.fit(..., ckpt_path=...)``) builds the module from the
        config as usual and restores the optimiser and scheduler states from the checkpoint.

    Example:
        >>> import trimesh
        >>> from kspecpose.geometry import canonical_pose, crop_intrinsics
        >>> from kspecpose.objects import ObjectModel
        >>> cube = ObjectModel.from_trimesh(trimesh.creation.box((30.0, 30.0, 30.0)), obj_id=1)
        >>> module = RoughPoseModule(RoughPoseNet("resnet18", crop_size=64), objects={1: cube}, crop_size=64)
        >>> bins = ViewpointBins(64, 60)
        >>> B = 2; R = bins.decode(torch.tensor([3, 40]), torch.tensor([0, 17])); t = torch.tensor([[0., 0., 300.]] * B)
        >>> K = torch.tensor([[500., 0., 320.], [0., 500., 240.], [0., 0., 1.]]).expand(B, 3, 3)
        >>> box = torch.tensor([[270., 190., 370., 290.]] * B)
        >>> vp, ipr = bins.encode(R)
        >>> batch = dict(image=torch.rand(B, 3, 64, 64), box=box, K=K, K_crop=crop_intrinsics(K, box, 64), R=R, t=t,
        ...              R_canon=R, t_canon=t, vp=vp, ipr=ipr, offset=torch.zeros(B, 2),
        ...              obj_id=torch.ones(B, dtype=torch.long), diameter=torch.full((B,), cube.diameter))
        >>> out, loss = module.compute_loss(batch)   # what training_step optimises
        >>> loss.loss.backward(); float(loss.vp.detach()) > 0
        True
        >>> R_est, t_est = module.predict_pose(batch)
        >>> R_est.shape, t_est.shape
        (torch.Size([2, 3, 3]), torch.Size([2, 3]))
    """

    def __init__(
        self,
        net: RoughPoseNet | None = None,
        optimizer: OptimizerFactory | None = None,
        scheduler: SchedulerFactory | None = None,
        objects: Mapping[int, ObjectModel] | None = None,
        n_viewpoints: int = 64,
        n_inplane: int = 60,
        crop_size: int = 240,
        crop_pad: float = 1.0,
        smoothing: float = 0.0,
        n_vp_neighbours: int = 6,
        ipr_radius: int = 1,
        loss_weights: Sequence[float] = (1.0, 1.0, 1.0),
        vp_class_weights: Sequence[float] | None = None,
        ipr_class_weights: Sequence[float] | None = None,
        allocentric: bool = True,
        decode_mode: str = "argmax",
        decode_k: int = 4,
        refine_depth: bool = True,
        n_metric_points: int = 500,
        sym_step_deg: float = 1.0,
        add_threshold: float = 0.1,
        add_s_threshold: float = 0.01,
        scheduler_interval: str = "epoch",
        scheduler_monitor: str | None = None,
        net_config: dict[str, Any] | None = None,
    ) -> None:
        super().__init__()
        KORNIA_CHECK(decode_mode in DECODE_MODES, f"decode_mode must be one of {DECODE_MODES}, got {decode_mode!r}")
        KORNIA_CHECK(scheduler_interval in ("epoch", "step"), f"scheduler_interval must be 'epoch' or 'step', got {scheduler_interval!r}")
        KORNIA_CHECK(crop_pad > 0, f"crop_pad must be > 0, got {crop_pad}")
        if net is None:
            KORNIA_CHECK(net_config is not None, "RoughPoseModule: give a net or a net_config to build one")
            net = RoughPoseNet(**dict(net_config))
        KORNIA_CHECK(isinstance(net, RoughPoseNet), f"net: expected a RoughPoseNet, got {type(net).__name__}")
        for name, mine, its in (
            ("n_viewpoints", n_viewpoints, net.n_viewpoints),
            ("n_inplane", n_inplane, net.n_inplane),
            ("crop_size", crop_size, net.crop_size),
        ):
            KORNIA_CHECK(int(mine) == int(its), f"RoughPoseModule: {name}={mine} but the net has {name}={its}")
        # Plain Python values only (no ListConfig from Hydra, no factories): checkpoints must load under
        # torch.load(weights_only=True), which Lightning uses when resuming with ckpt_path.
        net_config = net.config
        loss_weights = tuple(float(w) for w in loss_weights)
        vp_class_weights = None if vp_class_weights is None else [float(w) for w in vp_class_weights]
        ipr_class_weights = None if ipr_class_weights is None else [float(w) for w in ipr_class_weights]
        self.save_hyperparameters(ignore=["net", "objects", "optimizer", "scheduler"])
        self.net = net
        self.optimizer_factory = optimizer
        self.scheduler_factory = scheduler
        self.bins = ViewpointBins(n_viewpoints, n_inplane)
        self.criterion = RoughPoseLoss(
            n_viewpoints,
            n_inplane,
            smoothing=smoothing,
            n_vp_neighbours=n_vp_neighbours,
            ipr_radius=ipr_radius,
            vp_weights=vp_class_weights,
            ipr_weights=ipr_class_weights,
            weights=tuple(loss_weights),
        )
        objects = as_object_models(objects)
        self.object_set = object_set_or_none(objects)
        self.objects: ObjectTensors | None = ObjectTensors(objects, sym_step_deg=sym_step_deg, owner="RoughPoseModule") if objects else None

        def pose_metric() -> PoseAccuracy | None:
            if not objects:
                return None
            return PoseAccuracy.from_models(
                objects, num_points=n_metric_points, add_threshold=add_threshold, add_s_threshold=add_s_threshold
            )

        self.split_metrics = nn.ModuleDict({"val": _SplitMetrics(pose_metric()), "test": _SplitMetrics(pose_metric())})

    # ------------------------------------------------------------------ inference
    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        save_object_set(checkpoint, self.object_set)

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        verify_object_set(checkpoint, self.object_set, "RoughPoseModule")

    def forward(self, image: torch.Tensor) -> RoughPoseOutput:
        """(B, 3, S, S) crops in ``[0, 1]`` -> :class:`RoughPoseOutput`."""
        return self.net(image)

    def decode(
        self, out: RoughPoseOutput, box: torch.Tensor, K: torch.Tensor, obj_id: torch.Tensor | None = None,
        diameter: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Poses from the net's output with this module's codec, crop pad and decode mode.

        Args:
            out: the net's output for B crops; box: (B, 4) the square crop boxes (``square_box(det_box, crop_pad)``);
            K: (B, 3, 3) or (3, 3) full-image intrinsics; obj_id: (B,) long; diameter: (B,) mm.

        Uses the object table for diameters and the projected-extent depth when ``objects`` were given, else
        ``diameter`` with the diameter-only depth.

        Returns:
            R: (B, 3, 3), t: (B, 3) mm.
        """
        hp = self.hparams
        if K.dim() == 2:
            K = K.expand(out.offset.shape[0], 3, 3)
        R = rotation_from_logits(out.vp_logits, out.ipr_logits, self.bins, hp.decode_mode, hp.decode_k)
        if hp.allocentric:
            R = allocentric_to_egocentric(R, centre_ray(box.float(), out.offset, K.float()))
        points = None
        if self.objects is not None and obj_id is not None:
            rows = self.objects.rows(obj_id)
            diameter = self.objects.diameter[rows]
            points = self.objects.extent[rows] if hp.refine_depth else None
        KORNIA_CHECK(diameter is not None, "RoughPoseModule.decode: needs obj_id (with objects) or diameter")
        t = translation_from_rough(R, out.offset, box.float(), K.float(), diameter.float(), points=points, pad=hp.crop_pad)
        return R, t

    @torch.no_grad()
    def predict_pose(self, batch: Any) -> tuple[torch.Tensor, torch.Tensor]:
        """Rough poses of a batch (fields ``image``, ``box``, ``K``, ``obj_id`` and/or ``diameter``)."""
        out = self(_field(batch, "image"))
        obj_id = batch.get("obj_id") if isinstance(batch, Mapping) else getattr(batch, "obj_id", None)
        diameter = batch.get("diameter") if isinstance(batch, Mapping) else getattr(batch, "diameter", None)
        return self.decode(out, _field(batch, "box"), _field(batch, "K"), obj_id, diameter)

    def predict_step(self, batch: Any, batch_idx: int, dataloader_idx: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
        return self.predict_pose(batch)

    # ------------------------------------------------------------------ training
    def targets(self, batch: Any) -> tuple[torch.Tensor, torch.Tensor]:
        """(B,) viewpoint and in-plane class targets of a batch, in this module's (ego- or allocentric) bins."""
        if not self.hparams.allocentric:
            return _field(batch, "vp"), _field(batch, "ipr")
        t_c = _field(batch, "t_canon").float()
        if self.objects is None:
            R_allo = egocentric_to_allocentric(_field(batch, "R_canon").float(), t_c)
        else:
            # Canonicalise in the allocentric frame, so that the symmetric representative is chosen by appearance.
            R_allo = egocentric_to_allocentric(_field(batch, "R").float(), t_c)
            obj_id = _field(batch, "obj_id")
            self.objects.rows(obj_id)  # unknown ids fail here with a clear message
            for oid in obj_id.unique().tolist():
                sel = obj_id == oid
                R_allo[sel] = canonical_pose(R_allo[sel], t_c[sel], self.objects.symmetries[int(oid)])[0]
        return self.bins.encode(R_allo)

    def _forward_loss(self, batch: Any) -> tuple[RoughPoseOutput, RoughLossOutput, torch.Tensor, torch.Tensor]:
        out = self(_field(batch, "image"))
        vp, ipr = self.targets(batch)
        return out, self.criterion(out, vp, ipr, _field(batch, "offset")), vp, ipr

    def compute_loss(self, batch: Any) -> tuple[RoughPoseOutput, RoughLossOutput]:
        """The net's output on ``batch.image`` and the loss against the batch's targets (no logging)."""
        out, loss, _, _ = self._forward_loss(batch)
        return out, loss

    def training_step(self, batch: Any, batch_idx: int) -> torch.Tensor:
        out, loss, vp, ipr = self._forward_loss(batch)
        B = out.offset.shape[0]
        self.log("train/loss", loss.loss, prog_bar=True, batch_size=B)
        self.log_dict(
            {
                "train/loss_vp": loss.vp,
                "train/loss_ipr": loss.ipr,
                "train/loss_offset": loss.offset,
                "train/vp_acc": (out.vp == vp).float().mean(),
                "train/ipr_acc": (out.ipr == ipr).float().mean(),
            },
            batch_size=B,
        )
        return loss.loss

    def _eval_step(self, batch: Any, split: str) -> torch.Tensor:
        out, loss, vp, ipr = self._forward_loss(batch)
        B = out.offset.shape[0]
        m = self.split_metrics[split]
        self.log(f"{split}/loss", loss.loss, prog_bar=True, batch_size=B, sync_dist=True)
        self.log_dict(
            {f"{split}/loss_vp": loss.vp, f"{split}/loss_ipr": loss.ipr, f"{split}/loss_offset": loss.offset},
            batch_size=B,
            sync_dist=True,
        )
        m.vp_acc.update((out.vp == vp).float())
        m.ipr_acc.update((out.ipr == ipr).float())
        self.log(f"{split}/vp_acc", m.vp_acc, batch_size=B)
        self.log(f"{split}/ipr_acc", m.ipr_acc, batch_size=B)

        obj_id = _field(batch, "obj_id")
        R_est, t_est = self.decode(out, _field(batch, "box"), _field(batch, "K"), obj_id, _field(batch, "diameter"))
        R_gt, t_gt = _field(batch, "R").to(R_est), _field(batch, "t").to(R_est)
        if self.objects is None:
            # No symmetry sets: the canonical GT is the one representative the classifier was trained on.
            rot_err = rotation_error_deg(R_est, _field(batch, "R_canon").to(R_est))
            t_ref = _field(batch, "t_canon").to(t_est)
        else:
            # The GT's symmetric equivalent nearest in rotation: ADD against it is the symmetric-aware ADD.
            rot_err, R_ref, t_ref = self.objects.nearest_symmetric_gt(R_est, R_gt, t_gt, obj_id)
            # ADD-S does not depend on which equivalent is the reference (up to the symmetry's discretisation).
            m.pose.update(R_est, t_est, R_ref, t_ref, obj_id)
        m.rot_err.update(rot_err)
        m.t_err.update(torch.linalg.vector_norm(t_est - t_ref, dim=-1))
        return loss.loss

    def _log_epoch_metrics(self, split: str) -> None:
        m = self.split_metrics[split]
        if m.rot_err.update_count == 0:
            return
        hp = self.hparams
        out = {
            f"{split}/rot_err_median_deg": torch.as_tensor(m.rot_err.compute()).float().median(),
            f"{split}/t_err_median_mm": torch.as_tensor(m.t_err.compute()).float().median(),
        }
        m.rot_err.reset()
        m.t_err.reset()
        if m.pose is not None and m.pose.update_count > 0:
            res = m.pose.compute()
            add_key, add_s_key = f"{split}/add_{hp.add_threshold:g}d", f"{split}/add_s_{hp.add_s_threshold:g}d"
            out[add_key], out[add_s_key] = res.add_all.float(), res.add_s_all.float()
            for i, oid in enumerate(res.obj_ids.tolist()):
                out[f"{add_key}/obj_{oid:02d}"] = res.add[i].float()
                out[f"{add_s_key}/obj_{oid:02d}"] = res.add_s[i].float()
            m.pose.reset()
        self.log_dict(out)

    def validation_step(self, batch: Any, batch_idx: int) -> torch.Tensor:
        return self._eval_step(batch, "val")

    def on_validation_epoch_end(self) -> None:
        self._log_epoch_metrics("val")

    def test_step(self, batch: Any, batch_idx: int) -> torch.Tensor:
        return self._eval_step(batch, "test")

    def on_test_epoch_end(self) -> None:
        self._log_epoch_metrics("test")

    def configure_optimizers(self) -> Any:
        return build_optimizers(
            self.net.parameters(),
            self.optimizer_factory or functools.partial(torch.optim.AdamW, lr=1e-3, weight_decay=1e-4),
            self.scheduler_factory,
            self.hparams.scheduler_interval,
            self.hparams.scheduler_monitor,
        )
