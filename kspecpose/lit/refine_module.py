"""``RefinerModule``: the refinement stage (paper §III-D, §V) as a self-contained LightningModule.

Training follows the paper's order: phase 1 trains the flow and segmentation heads only, phase 2
(switched by :class:`~kspecpose.lit.IoUGateCallback` at a validation mask IoU of 85 %) adds the pose
loss (cosine or L1 point matching, optionally symmetric). Phase 2 unrolls ``n_iter_train``
DeepIM iterations, detaching the pose between them and re-rendering the edges and mask (and the
flow target) at each new pose in-loop. Validation and test run ``n_iter_test`` iterations and log
the accuracy after each one (the paper's iteration figure). The module reads no files: the object
models come in through the constructor, and it builds its own renderer on first use.
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Mapping, Sequence
from typing import Any

import pytorch_lightning as pl
import torch
from kornia.core.check import KORNIA_CHECK
from torch import nn

from kspecpose.geometry import CROP_BOXES
from kspecpose.lit.batch_fields import batch_field
from kspecpose.lit.checkpoint_objects import object_set_or_none, save_object_set, verify_object_set
from kspecpose.lit.object_tensors import ObjectTensors, as_object_models
from kspecpose.lit.optimizers import OptimizerFactory, SchedulerFactory, build_optimizers
from kspecpose.lit.refine_losses import FLOW_SCALE_WEIGHTS, POSE_LOSSES, RefineLossOutput, loss_settings
from kspecpose.lit.refine_losses import multiscale_flow_loss, pose_matching_loss
from kspecpose.losses import flow_epe_loss, mask_iou, mask_loss
from kspecpose.metrics import PoseAccuracy, add, add_s
from kspecpose.models.refine_net import RefineNet, RefineOutput
from kspecpose.objects import ObjectModel
from kspecpose.refine.refiner import Refiner, RefinerResult

log = logging.getLogger(__name__)


_field = functools.partial(batch_field, owner="RefinerModule", expected="a kspecpose.data.RefineBatch")


class RefinerModule(pl.LightningModule):
    """Train and evaluate the learned refiner.

    Args:
        net: a :class:`~kspecpose.models.RefineNet`; ``None`` builds one from ``net_config``.
        optimizer: factory ``params -> Optimizer`` (Hydra ``_partial_: true``); default ``Adam(lr=1e-4)``.
        scheduler: factory ``optimizer -> LRScheduler`` or ``None``.
        loss: the ``loss`` group (``conf/loss/cosine.yaml`` / ``l1.yaml``): ``name`` (``cosine`` | ``l1``),
            ``symmetric``, ``n_points``, ``weights`` (``pose``, ``flow``, ``mask``), ``mask_kind``
            (``bce`` | ``dice`` | ``bce+dice``), ``flow_scale_weights`` (finest first),
            ``normalize_by_diameter`` (L1 in diameters, so objects of different sizes weigh alike),
            ``sym_step_deg``, ``center`` (``origin`` | ``bbox``, the cosine loss's centre).
        objects: ``obj_id -> ObjectModel`` of the batches' objects (the datamodule's ``.models``).
        n_iter_train: DeepIM iterations unrolled per phase-2 training step (phase 1 uses one).
        n_iter_test: iterations in validation and test.
        phase: the starting phase, 1 (flow + mask) or 2 (pose + aux). Without a mask head the
            IoU gate cannot open, so such a module starts in phase 2.
        gate_threshold: the mask IoU that ends phase 1 (read by the stage config's gate callback).
        render_backend, edge_width, sharp_angle_deg: the in-loop renderer (match the data's).
        n_metric_points: surface samples per object for ADD / ADD-S.
        sym_step_deg: continuous-symmetry step of the symmetric-aware metrics.
        add_threshold, add_s_threshold: success thresholds as fractions of the diameter (0.1, 0.01).
        scheduler_interval: ``'epoch'`` or ``'step'``; scheduler_monitor: metric for ``ReduceLROnPlateau``.
        net_config: the net's constructor arguments (filled in from ``net``, saved in checkpoints).
        init_checkpoint: a checkpoint (e.g. ``refine_pretrain``'s) whose ``net.*`` weights start this run.
        crop_size, crop_pad, crop_box: the crops the data were made with (side ``S``, the box padding around the
            projected diameter, and ``'pose'`` or ``'observed'``: :func:`~kspecpose.geometry.refine_crop_box`), for
            :meth:`make_refiner`; training and validation take their crops from the batches.
        freeze_bn_in_phase2: in phase 2 the net's batch-norm layers normalise with their running statistics (from
            phase 1) in training too, and leave them unchanged. Phase 2 unrolls ``n_iter_train`` iterations whose
            inputs differ in kind (a start far off, then one nearly aligned); on batch statistics each iteration is
            normalised by its own batch, and the running statistics, a blend of both, then fit neither at test time.
            Measured (docs/accuracy.md, convergence study, "Session 15"): a net fitted to 16 crops to 1.5 deg and
            2.7 mm on batch statistics scored 5.8 deg and 32 mm on the same crops in eval mode. Frozen, training and
            test agree.

    Metrics (``{split}`` is ``val`` or ``test``; ``it{k}`` is after ``k`` iterations, ``it0`` the initial pose):
        ``{split}/add_0.1d``, ``{split}/add_s_0.01d``, ``{split}/rot_err_deg``, ``{split}/trans_err_mm`` after the
        last iteration and each with ``_it{k}``; ADD, rotation and translation errors are against the GT's
        symmetric equivalent nearest in rotation (as the rough stage logs them). ``{split}/mask_iou`` and
        ``{split}/flow_epe`` of the first iteration (against the batch's targets), ``{split}/loss`` and its terms
        ``{split}/loss_pose``, ``_flow``, ``_mask`` (as in training), and per object ``{split}/add_0.1d/obj_XX``.

    Checkpoints:
        The phase is a buffer (``phase_state``) in the state dict, so ``ckpt_path=last`` resumes in the phase
        the run had reached. Reload with ``RefinerModule.load_from_checkpoint(path, objects=models)``.

    Example:
        >>> import trimesh
        >>> cube = ObjectModel.from_trimesh(trimesh.creation.box((30.0, 30.0, 30.0)), obj_id=1)
        >>> module = RefinerModule(RefineNet(width=0.125), objects={1: cube}, loss={"name": "l1"})
        >>> module.phase, module.pose_loss_name
        (1, 'l1')
        >>> module.set_phase(2); module.phase
        2
    """

    phase_state: torch.Tensor

    def __init__(
        self,
        net: RefineNet | None = None,
        optimizer: OptimizerFactory | None = None,
        scheduler: SchedulerFactory | None = None,
        loss: Mapping[str, Any] | str | None = None,
        objects: Mapping[int, ObjectModel] | None = None,
        n_iter_train: int = 2,
        n_iter_test: int = 4,
        phase: int = 1,
        gate_threshold: float = 0.85,
        render_backend: str = "torch",
        edge_width: float = 1.0,
        sharp_angle_deg: float = 40.0,
        n_metric_points: int = 500,
        sym_step_deg: float = 1.0,
        add_threshold: float = 0.1,
        add_s_threshold: float = 0.01,
        scheduler_interval: str = "epoch",
        scheduler_monitor: str | None = None,
        net_config: dict[str, Any] | None = None,
        init_checkpoint: str | None = None,
        crop_size: int = 240,
        crop_pad: float = 1.5,
        crop_box: str = "pose",
        freeze_bn_in_phase2: bool = True,
    ) -> None:
        super().__init__()
        KORNIA_CHECK(crop_box in CROP_BOXES, f"RefinerModule: crop_box must be one of {CROP_BOXES}, got {crop_box!r}")
        KORNIA_CHECK(int(phase) in (1, 2), f"RefinerModule: phase must be 1 or 2, got {phase}")
        KORNIA_CHECK(int(n_iter_train) >= 1 and int(n_iter_test) >= 1, "RefinerModule: n_iter_train and n_iter_test must be >= 1")
        KORNIA_CHECK(scheduler_interval in ("epoch", "step"), f"scheduler_interval must be 'epoch' or 'step', got {scheduler_interval!r}")
        if net is None:
            KORNIA_CHECK(net_config is not None, "RefinerModule: give a net or a net_config to build one")
            net = RefineNet(**dict(net_config))
        KORNIA_CHECK(isinstance(net, RefineNet), f"net: expected a RefineNet, got {type(net).__name__}")
        net_config = dict(net.config)
        self.loss_cfg = loss_settings(loss)
        loss = self.loss_cfg
        # The optimiser / scheduler factories are Hydra partials: pickled into the hparams they would stop the
        # checkpoint loading under torch.load(weights_only=True), which Lightning and the pipeline use.
        self.save_hyperparameters(ignore=["net", "objects", "optimizer", "scheduler"])
        self.net = net
        self.optimizer_factory = optimizer
        self.scheduler_factory = scheduler
        if int(phase) == 1 and not net.use_mask:
            log.warning("RefinerModule: the net has no mask head, so the IoU gate cannot open; starting in phase 2")
            phase = 2
        self.register_buffer("phase_state", torch.tensor(int(phase), dtype=torch.long))
        self.models: dict[int, ObjectModel] = as_object_models(objects) or {}
        self.object_set = object_set_or_none(self.models)
        self._refiners: dict[int, Refiner] = {}
        if self.models:
            self.metric_objects: ObjectTensors | None = ObjectTensors(self.models, sym_step_deg=sym_step_deg, owner="RefinerModule")
            self.loss_objects: ObjectTensors | None = ObjectTensors(self.models, sym_step_deg=float(loss["sym_step_deg"]), owner="RefinerModule")
            ids = self.metric_objects.obj_ids
            n = int(loss["n_points"])
            self.register_buffer("loss_points", torch.stack([self.models[i].sample_points(n, seed=1) for i in ids]), persistent=False)
            self.register_buffer(
                "metric_points", torch.stack([self.models[i].sample_points(n_metric_points, seed=0) for i in ids]), persistent=False
            )
            self.register_buffer(
                "centers", torch.stack([torch.as_tensor(self.models[i].center, dtype=torch.float32) for i in ids]), persistent=False
            )

            def accuracy() -> PoseAccuracy:
                return PoseAccuracy(
                    {i: self.models[i].sample_points(n_metric_points, seed=0) for i in ids},
                    {i: float(self.models[i].diameter) for i in ids},
                    add_threshold=add_threshold,
                    add_s_threshold=add_s_threshold,
                )

            self.accuracy = nn.ModuleDict({"val": accuracy(), "test": accuracy()})
        else:
            self.metric_objects = self.loss_objects = None
        if init_checkpoint:
            self._load_net_weights(init_checkpoint)

    # ------------------------------------------------------------------ state
    @property
    def phase(self) -> int:
        """1: flow + mask only; 2: pose + auxiliary losses."""
        return int(self.phase_state.item())

    def set_phase(self, phase: int) -> None:
        """Switch the training phase (what :class:`~kspecpose.lit.IoUGateCallback` calls)."""
        KORNIA_CHECK(int(phase) in (1, 2), f"RefinerModule.set_phase: phase must be 1 or 2, got {phase}")
        if int(phase) == 1:
            KORNIA_CHECK(self.net.use_mask, "RefinerModule.set_phase(1): phase 1 needs the mask head")
        self.phase_state.fill_(int(phase))
        self.train(self.training)

    @property
    def batch_norm_frozen(self) -> bool:
        """Whether the net's batch-norm layers use (and keep) their running statistics in training now."""
        return bool(self.hparams.freeze_bn_in_phase2) and self.phase == 2

    def train(self, mode: bool = True) -> RefinerModule:
        # Lightning calls train() at every switch from validation back to training, so the frozen layers stay frozen.
        super().train(mode)
        if mode and self.batch_norm_frozen:
            for m in self.net.modules():
                if isinstance(m, nn.modules.batchnorm._BatchNorm):
                    m.eval()
        return self

    @property
    def pose_loss_name(self) -> str:
        return str(self.loss_cfg["name"])

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        # Also outside the state dict, so tools can read the phase without building the module.
        checkpoint["refine_phase"] = self.phase
        save_object_set(checkpoint, self.object_set)

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        verify_object_set(checkpoint, self.object_set, "RefinerModule")
        if "refine_phase" in checkpoint:
            state = checkpoint.get("state_dict", {})
            state.setdefault("phase_state", torch.tensor(int(checkpoint["refine_phase"])))

    def _load_net_weights(self, path: str) -> None:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
        state = {k[len("net.") :]: v for k, v in ckpt.get("state_dict", ckpt).items() if k.startswith("net.")}
        KORNIA_CHECK(len(state) > 0, f"init_checkpoint {path}: no 'net.*' weights in it")
        self.net.load_state_dict(state)
        log.info("RefinerModule: net weights from %s", path)

    def _need_objects(self) -> ObjectTensors:
        KORNIA_CHECK(
            self.metric_objects is not None,
            "RefinerModule: needs objects (obj_id -> ObjectModel) for rendering, the pose loss and the metrics",
        )
        return self.metric_objects

    def refiner(self, crop_size: int) -> Refiner:
        """The :class:`~kspecpose.refine.Refiner` (same net, in-loop renderer) for crops of this size."""
        self._need_objects()
        if crop_size not in self._refiners:
            self._refiners[crop_size] = self._new_refiner(self.hparams.n_iter_test, crop_size, self.hparams.render_backend)
        return self._refiners[crop_size]

    def _new_refiner(self, n_iter: int, crop_size: int, render_backend: str, renderer: Any = None, post: Any = None) -> Refiner:
        hp = self.hparams
        return Refiner(
            self.net,
            self.models,
            n_iter=int(n_iter),
            crop_size=int(crop_size),
            pad=float(hp.crop_pad),
            crop_box=hp.crop_box,
            renderer=renderer,
            render_backend=render_backend,
            edge_width=hp.edge_width,
            sharp_angle_deg=hp.sharp_angle_deg,
            post=post,
        )

    def make_refiner(
        self,
        n_iter: int | None = None,
        render_backend: str | None = None,
        post: Any | None = None,
        crop_size: int | None = None,
        renderer: Any | None = None,
    ) -> Refiner:
        """A stand-alone :class:`~kspecpose.refine.Refiner` for full images with this module's net (in eval mode).

        Args:
            n_iter: iterations (default ``n_iter_test``).
            render_backend: default the module's ``render_backend``.
            post: an optional post-step, e.g. :class:`~kspecpose.refine.EdgeAlignRefiner`.
            crop_size: default the training crops' ``crop_size``.
            renderer: a renderer to use instead of a new one.
        """
        self._need_objects()
        hp = self.hparams
        if self.phase == 1:
            log.warning(
                "RefinerModule: this refiner was saved in training phase 1 (flow and mask only): its pose head is "
                "untrained and returns the pose it was given; train on (stage=refine) until the IoU gate opens phase 2"
            )
        self.net.eval()
        return self._new_refiner(
            hp.n_iter_test if n_iter is None else n_iter,
            hp.crop_size if crop_size is None else crop_size,
            render_backend or hp.render_backend,
            renderer=renderer,
            post=post,
        )

    # ------------------------------------------------------------------ losses
    def _pose_loss(self, R: torch.Tensor, t: torch.Tensor, batch: Any) -> torch.Tensor:
        objs = self.loss_objects
        rows = objs.rows(_field(batch, "obj_id"))
        sym = None
        if self.loss_cfg["symmetric"]:
            sym = {"sym_R": objs.sym_R[rows].to(R), "sym_t": objs.sym_t[rows].to(R), "sym_mask": objs.sym_mask[rows]}
        R_gt, t_gt = _field(batch, "R").to(R), _field(batch, "t").to(t)
        pts, centers = self.loss_points[rows].to(R), self.centers[rows].to(R)
        return pose_matching_loss(self.loss_cfg, R, t, R_gt, t_gt, pts, objs.diameter[rows], centers, sym)

    def losses(
        self,
        out: RefineOutput,
        R_pred: torch.Tensor,
        t_pred: torch.Tensor,
        batch: Any,
        flow_gt: torch.Tensor,
        flow_valid: torch.Tensor,
        phase: int | None = None,
    ) -> RefineLossOutput:
        """The weighted losses of one iteration in the given (default: current) phase."""
        phase = self.phase if phase is None else int(phase)
        w = self.loss_cfg["weights"]
        # Zero-weighted outputs keep every head in the graph (DDP without find_unused_parameters).
        total = 0.0 * (out.d_rot.sum() + out.d_xy.sum() + out.d_z.sum())
        res = RefineLossOutput(total=total)
        if phase == 2:
            res.pose = self._pose_loss(R_pred, t_pred, batch)
            total = total + float(w["pose"]) * res.pose
        if out.flow is not None:
            res.flow = multiscale_flow_loss(out.flow, flow_gt, flow_valid, self.loss_cfg["flow_scale_weights"])
            total = total + float(w["flow"]) * res.flow
        if out.mask_logits is not None:
            res.mask = mask_loss(out.mask_logits, _field(batch, "mask_visib"), kind=self.loss_cfg["mask_kind"])
            total = total + float(w["mask"]) * res.mask
        res.total = total
        return res

    def compute_loss(self, batch: Any) -> tuple[RefineLossOutput, list[RefineOutput]]:
        """Unrolled training loss (mean over iterations) and each iteration's output; no logging."""
        from kspecpose.render import optical_flow

        image, K_crop, ids = _field(batch, "image"), _field(batch, "K_crop"), _field(batch, "obj_id")
        refiner = self.refiner(int(image.shape[-1]))
        R, t = _field(batch, "R_init"), _field(batch, "t_init")
        R_gt, t_gt = _field(batch, "R"), _field(batch, "t")
        edges, mask = _field(batch, "edges_init"), _field(batch, "mask_init")
        flow_gt, flow_valid = _field(batch, "flow"), _field(batch, "flow_valid")
        n_iter = int(self.hparams.n_iter_train) if self.phase == 2 else 1
        parts: list[RefineLossOutput] = []
        outs: list[RefineOutput] = []
        depth_gt = None
        for k in range(n_iter):
            if k > 0:
                with torch.no_grad():
                    B = R.shape[0]
                    if depth_gt is None:
                        r = refiner.render(torch.cat([ids, ids]), torch.cat([R, R_gt]), torch.cat([t, t_gt]), torch.cat([K_crop, K_crop]))
                        depth_gt = r.depth[B:]
                        edges, mask, depth = r.edges[:B], r.mask[:B], r.depth[:B]
                    else:
                        r = refiner.render(ids, R, t, K_crop)
                        edges, mask, depth = r.edges, r.mask, r.depth
                    if self.net.use_flow:
                        fo = optical_flow(depth.float(), R, t, R_gt, t_gt, K_crop, depth_tgt=depth_gt.float())
                        flow_gt, flow_valid = fo.flow, fo.valid
            out, R_new, t_new = refiner.step(image, K_crop, R, t, edges, mask)
            parts.append(self.losses(out, R_new, t_new, batch, flow_gt, flow_valid))
            outs.append(out)
            R, t = R_new.detach(), t_new.detach()

        def mean(name: str) -> torch.Tensor | None:
            vals = [getattr(p, name) for p in parts if getattr(p, name) is not None]
            return torch.stack(vals).mean() if vals else None

        return RefineLossOutput(total=mean("total"), pose=mean("pose"), flow=mean("flow"), mask=mean("mask")), outs

    # ------------------------------------------------------------------ training
    def training_step(self, batch: Any, batch_idx: int) -> torch.Tensor:
        self._need_objects()
        res, _ = self.compute_loss(batch)
        B = int(_field(batch, "image").shape[0])
        self.log("train/loss", res.total, prog_bar=True, batch_size=B)
        logs = {f"train/loss_{k}": getattr(res, k) for k in ("pose", "flow", "mask") if getattr(res, k) is not None}
        logs["train/phase"] = float(self.phase)
        self.log_dict(logs, batch_size=B)
        return res.total

    # ------------------------------------------------------------------ evaluation
    def pose_errors(self, R: torch.Tensor, t: torch.Tensor, batch: Any) -> dict[str, torch.Tensor]:
        """Per-sample errors of poses against the batch's GT: ``add``, ``add_s``, ``rot_err_deg``, ``trans_err_mm`` (B,).

        ADD, rotation and translation use the GT's symmetric equivalent nearest in rotation.
        """
        objs = self._need_objects()
        obj_id = _field(batch, "obj_id")
        R_gt, t_gt = _field(batch, "R").to(R), _field(batch, "t").to(t)
        rot_err, R_ref, t_ref = objs.nearest_symmetric_gt(R, R_gt, t_gt, obj_id)
        pts = self.metric_points[objs.rows(obj_id)].to(R)
        return {
            "add": add(R, t, R_ref, t_ref, pts),
            "add_s": add_s(R, t, R_gt, t_gt, pts),
            "rot_err_deg": rot_err,
            "trans_err_mm": torch.linalg.vector_norm(t - t_ref, dim=-1),
            "R_ref": R_ref,
            "t_ref": t_ref,
        }

    @torch.no_grad()
    def refine_batch(self, batch: Any, n_iter: int | None = None) -> tuple[RefinerResult, list[RefineOutput]]:
        """Run the refiner on a :class:`~kspecpose.data.RefineBatch` (fixed crop, starting from ``R_init``)."""
        image = _field(batch, "image")
        refiner = self.refiner(int(image.shape[-1]))
        refiner.keep_outputs = True
        try:
            res = refiner.refine_crop(
                image,
                _field(batch, "K_crop"),
                _field(batch, "obj_id"),
                _field(batch, "R_init"),
                _field(batch, "t_init"),
                n_iter=self.hparams.n_iter_test if n_iter is None else n_iter,
                edges=_field(batch, "edges_init"),
                mask=_field(batch, "mask_init"),
            )
        finally:
            refiner.keep_outputs = False
        return res, res.outputs

    def _eval_step(self, batch: Any, split: str) -> None:
        hp = self.hparams
        # In phase 1 the pose head is untrained (it predicts the identity), so iterating only re-renders the same
        # pose: one iteration gives the same figures, and validation no longer costs a quarter of the phase.
        res, outs = self.refine_batch(batch, n_iter=1 if self.phase == 1 else None)
        B = int(res.R.shape[0])
        diam = self._need_objects().diameter[self.metric_objects.rows(_field(batch, "obj_id"))]
        a_key, s_key = f"add_{hp.add_threshold:g}d", f"add_s_{hp.add_s_threshold:g}d"
        logs: dict[str, torch.Tensor] = {}
        n = res.n_iter
        for k in range(n + 1):
            e = self.pose_errors(res.R_iters[k], res.t_iters[k], batch)
            vals = {
                a_key: (e["add"] < hp.add_threshold * diam).float().mean(),
                s_key: (e["add_s"] < hp.add_s_threshold * diam).float().mean(),
                "rot_err_deg": e["rot_err_deg"].mean(),
                "trans_err_mm": e["trans_err_mm"].mean(),
            }
            for name, v in vals.items():
                logs[f"{split}/{name}_it{k}"] = v
                if k == n:
                    logs[f"{split}/{name}"] = v
            if k == n:
                self.accuracy[split].update(res.R_iters[k], res.t_iters[k], e["R_ref"], e["t_ref"], _field(batch, "obj_id"))
        out = outs[0]
        first = self.losses(out, res.R_iters[1], res.t_iters[1], batch, _field(batch, "flow"), _field(batch, "flow_valid"))
        logs[f"{split}/loss"] = first.total
        # Each term apart, beside train/loss_*: a mask loss that falls in training and not here is over-fitting.
        logs.update({f"{split}/loss_{k}": getattr(first, k) for k in ("pose", "flow", "mask") if getattr(first, k) is not None})
        if out.mask_logits is not None:
            logs[f"{split}/mask_iou"] = mask_iou(out.mask_logits, _field(batch, "mask_visib")).mean()
        if out.flow is not None:
            logs[f"{split}/flow_epe"] = flow_epe_loss(out.flow[0], _field(batch, "flow"), _field(batch, "flow_valid"))
        self.log(f"{split}/{a_key}", logs.pop(f"{split}/{a_key}"), prog_bar=True, batch_size=B, sync_dist=True)
        self.log_dict(logs, batch_size=B, sync_dist=True)

    def _log_per_object(self, split: str) -> None:
        acc = self.accuracy[split] if self.metric_objects is not None else None
        if acc is None or acc.update_count == 0:
            return
        r = acc.compute()
        hp = self.hparams
        out = {}
        for i, oid in enumerate(r.obj_ids.tolist()):
            out[f"{split}/add_{hp.add_threshold:g}d/obj_{oid:02d}"] = r.add[i].float()
            out[f"{split}/add_s_{hp.add_s_threshold:g}d/obj_{oid:02d}"] = r.add_s[i].float()
        acc.reset()
        self.log_dict(out)

    def validation_step(self, batch: Any, batch_idx: int) -> None:
        self._eval_step(batch, "val")

    def on_validation_epoch_end(self) -> None:
        self._log_per_object("val")

    def test_step(self, batch: Any, batch_idx: int) -> None:
        self._eval_step(batch, "test")

    def on_test_epoch_end(self) -> None:
        self._log_per_object("test")

    def predict_step(self, batch: Any, batch_idx: int, dataloader_idx: int = 0) -> RefinerResult:
        return self.refine_batch(batch)[0]

    def configure_optimizers(self) -> Any:
        return build_optimizers(
            self.net.parameters(),
            self.optimizer_factory or functools.partial(torch.optim.Adam, lr=1e-4),
            self.scheduler_factory,
            self.hparams.scheduler_interval,
            self.hparams.scheduler_monitor,
        )


__all__: Sequence[str] = ["FLOW_SCALE_WEIGHTS", "POSE_LOSSES", "RefineLossOutput", "RefinerModule", "loss_settings"]
