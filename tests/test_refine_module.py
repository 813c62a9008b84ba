"""RefinerModule and IoUGateCallback: losses per phase, the gate, per-iteration metrics, checkpoint resume."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import pytorch_lightning as pl
import torch
from refine_fakes import make_refine_batch, split_batch
from torch.utils.data import DataLoader

from kspecpose.data.samples import RefineBatch
from kspecpose.lit import IoUGateCallback, RefinerModule
from kspecpose.lit.refine_module import loss_settings
from kspecpose.models import RefineNet
from kspecpose.objects import builtin


@pytest.fixture(scope="module")
def models():
    return {2: builtin("housing")}


@pytest.fixture(scope="module")
def batch(models):
    return make_refine_batch(models, 2, 4, seed=0)


def _module(models, **kw) -> RefinerModule:
    net_kw = {k: kw.pop(k) for k in ("use_flow", "use_mask") if k in kw}
    return RefinerModule(RefineNet(width=0.125, **net_kw), objects=models, **kw)


def test_loss_settings():
    s = loss_settings(None)
    assert s["name"] == "cosine" and s["weights"] == {"pose": 1.0, "flow": 0.1, "mask": 1.0}
    assert loss_settings("l1")["name"] == "l1"
    with pytest.raises(Exception, match="unknown keys"):
        loss_settings({"name": "cosine", "wieghts": {}})
    with pytest.raises(Exception, match="loss.name"):
        loss_settings({"name": "l2"})
    with pytest.raises(Exception, match="loss.weights"):
        loss_settings({"weights": {"rot": 1.0}})


@pytest.mark.parametrize("loss", ["cosine", "l1", {"name": "cosine", "symmetric": True}, {"name": "l1", "symmetric": True}])
def test_losses_per_phase(models, batch, loss):
    module = _module(models, loss=loss, n_iter_train=2)
    assert module.phase == 1
    res, outs = module.compute_loss(batch)
    assert len(outs) == 1 and res.pose is None and res.flow is not None and res.mask is not None
    res.total.backward()
    # Phase 1: the pose head is in the graph (for DDP) but gets no signal.
    assert module.net.fc_trans.weight.grad is not None and module.net.fc_trans.weight.grad.abs().max() == 0
    module.zero_grad()
    module.set_phase(2)
    res, outs = module.compute_loss(batch)
    assert len(outs) == 2 and torch.isfinite(res.total) and res.pose is not None
    res.total.backward()
    assert module.net.fc_trans.weight.grad.abs().max() > 0
    if module.pose_loss_name == "cosine":
        assert -1.0 <= float(res.pose.detach()) <= 1.0


def test_symmetric_loss_ignores_a_symmetry_flip(models, batch):
    # The housing has a 4-fold symmetry about z: a GT rotated by 90 deg costs nothing with symmetric=True.
    module = _module(models, loss={"name": "l1", "symmetric": True})
    Rz = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    R_sym = batch.R @ Rz
    assert float(module._pose_loss(R_sym, batch.t, batch)) < 1e-4
    plain = _module(models, loss={"name": "l1"})
    assert float(plain._pose_loss(R_sym, batch.t, batch)) > 0.1


def test_nearest_symmetric_gt_picks_the_equivalent_and_its_translation(models, batch):
    # The housing's 90 deg turn about z is a symmetry: an estimate there is 0 deg from the GT's equivalent, and that
    # equivalent is (R_gt S_R, R_gt S_t + t_gt), so ADD against it is 0 as well.
    from kspecpose.lit.object_tensors import ObjectTensors
    from kspecpose.metrics import add

    objs = ObjectTensors(models, sym_step_deg=5.0)
    Rz = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    R_est = batch.R @ Rz
    err, R_ref, t_ref = objs.nearest_symmetric_gt(R_est, batch.R, batch.t, batch.obj_id)
    assert err.shape == (batch.R.shape[0],) and float(err.max()) < 1e-2
    torch.testing.assert_close(R_ref, R_est, atol=1e-4, rtol=0)
    pts = models[2].sample_points(200, seed=0)[None].expand(batch.R.shape[0], -1, -1)
    assert float(add(R_est, batch.t, R_ref, t_ref, pts).max()) < 1e-2
    with pytest.raises(KeyError, match="obj_id"):
        objs.nearest_symmetric_gt(R_est, batch.R, batch.t, batch.obj_id + 40)


def test_ablation_switches(models, batch):
    no_mask = _module(models, use_mask=False)
    assert no_mask.phase == 2  # the gate needs the mask head
    res, outs = no_mask.compute_loss(batch)
    assert res.mask is None and outs[0].mask_logits is None and res.pose is not None
    no_flow = _module(models, use_flow=False)
    res, outs = no_flow.compute_loss(batch)
    assert res.flow is None and outs[0].flow is None and res.mask is not None
    with pytest.raises(Exception, match="phase 1 needs the mask head"):
        no_mask.set_phase(1)


@pytest.mark.parametrize(("loss", "n_iter_train"), [("cosine", 1), ("l1", 1), ("l1", 2)])
def test_pose_head_learns_eight_crops(models, loss, n_iter_train):
    # Evidence that the pose branch learns at all: phase 2 alone on eight fixed crops must remove most of the
    # start's error after one iteration, measured in eval mode (the running BatchNorm statistics, as at test time).
    # Two unrolled iterations are what stage=refine trains with; on batch statistics they fitted the crops in
    # training mode and not in eval mode (docs/accuracy.md, convergence study, "Session 15").
    torch.manual_seed(0)
    crops = make_refine_batch(models, 2, 8, seed=3)
    module = RefinerModule(RefineNet(width=0.125, pose_hidden=64), objects=models, loss={"name": loss}, n_iter_train=n_iter_train)
    module.set_phase(2)
    opt = torch.optim.Adam(module.net.parameters(), lr=1e-3)

    def errors() -> tuple[float, float, float, float]:
        module.eval()
        res, _ = module.refine_batch(crops, n_iter=1)
        e0 = module.pose_errors(res.R_iters[0], res.t_iters[0], crops)
        e1 = module.pose_errors(res.R_iters[1], res.t_iters[1], crops)
        module.train()
        return tuple(float(e[k].mean()) for k in ("trans_err_mm", "rot_err_deg") for e in (e0, e1))

    t0, t_before, r0, r_before = errors()
    assert abs(t_before - t0) < 1e-3 and abs(r_before - r0) < 1e-3  # phase 2 starts from the identity delta
    for _ in range(60):
        res, _ = module.compute_loss(crops)
        opt.zero_grad()
        res.total.backward()
        opt.step()
    _, t1, _, r1 = errors()
    assert t1 < 0.4 * t0, (t0, t1)
    assert r1 < 0.5 * r0, (r0, r1)


def _batch_norms(module: RefinerModule) -> list[torch.nn.BatchNorm2d]:
    return [m for m in module.net.modules() if isinstance(m, torch.nn.BatchNorm2d)]


def test_phase2_trains_on_phase1_batch_norm_statistics(models, batch):
    module = _module(models, n_iter_train=2)
    bns = _batch_norms(module)
    assert bns and module.hparams.freeze_bn_in_phase2
    module.train()
    assert all(m.training for m in bns) and not module.batch_norm_frozen
    module.compute_loss(batch)
    after_phase1 = [m.running_mean.clone() for m in bns]
    assert any(float(v.abs().max()) > 0 for v in after_phase1)  # phase 1 updates the statistics
    module.set_phase(2)  # the gate's switch, mid-training
    assert module.batch_norm_frozen and not any(m.training for m in bns) and module.net.fc_rot.training
    res, _ = module.compute_loss(batch)
    res.total.backward()
    assert all(torch.equal(m.running_mean, v) for m, v in zip(bns, after_phase1))
    assert bns[0].weight.grad is not None  # the affine parameters still train
    module.eval()
    module.train()  # what Lightning does after each validation
    assert not any(m.training for m in bns) and module.net.fc_rot.training
    # Training and test now normalise alike: the same batch gives the same first-iteration pose in both modes.
    _, outs_train = module.compute_loss(batch)
    module.eval()
    res_eval, _ = module.refine_batch(batch, n_iter=1)
    R_train, _ = outs_train[0].apply(batch.R_init, batch.t_init, batch.K_crop)
    assert torch.allclose(R_train, res_eval.R_iters[1], atol=1e-5)

    on_batches = _module(models, freeze_bn_in_phase2=False)
    on_batches.set_phase(2)
    on_batches.train()
    assert all(m.training for m in _batch_norms(on_batches)) and not on_batches.batch_norm_frozen


def test_needs_objects(batch):
    module = RefinerModule(RefineNet(width=0.125))
    with pytest.raises(Exception, match="needs objects"):
        module.training_step(batch, 0)


def _fake_trainer(value: float | None, sanity: bool = False):
    metrics = {} if value is None else {"val/mask_iou": torch.tensor(value)}
    return SimpleNamespace(
        callback_metrics=metrics, sanity_checking=sanity, global_step=7, current_epoch=1, loggers=[], should_stop=False
    )


def test_gate_switches_at_the_threshold(models):
    module = _module(models)
    gate = IoUGateCallback(threshold=0.85)
    for value in (None, 0.5, 0.849):
        gate.on_validation_end(_fake_trainer(value), module)
        assert module.phase == 1
    gate.on_validation_end(_fake_trainer(0.9, sanity=True), module)  # the sanity check never counts
    assert module.phase == 1
    trainer = _fake_trainer(0.85)
    gate.on_validation_end(trainer, module)
    assert module.phase == 2 and gate.switched_at_step == 7 and not trainer.should_stop
    gate.on_validation_end(_fake_trainer(0.1), module)  # no way back
    assert module.phase == 2
    # The phase is module state: it travels with the state dict.
    fresh = _module(models)
    fresh.load_state_dict(module.state_dict())
    assert fresh.phase == 2


def test_pretrain_gate_stops_instead_of_switching(models):
    module = _module(models)
    gate = IoUGateCallback(threshold=0.85, switch=False, stop_when_reached=True)
    trainer = _fake_trainer(0.95)
    gate.on_validation_end(trainer, module)
    assert module.phase == 1 and trainer.should_stop
    with pytest.raises(Exception, match="threshold"):
        IoUGateCallback(threshold=0.0)


def test_gate_opens_on_a_step_budget_when_the_threshold_is_not_reached(models):
    module = _module(models)
    gate = IoUGateCallback(threshold=0.85, max_phase1_steps=8)
    gate.on_validation_end(_fake_trainer(0.3), module)  # step 7 < 8: still phase 1
    assert module.phase == 1
    trainer = _fake_trainer(0.3)
    trainer.global_step = 8
    gate.on_validation_end(trainer, module)
    assert module.phase == 2 and gate.switched_at_step == 8
    with pytest.raises(Exception, match="max_phase1_steps"):
        IoUGateCallback(max_phase1_steps=0)


class _PhaseProbe(pl.Callback):
    def __init__(self) -> None:
        self.phases: list[int] = []
        self.ious: list[float] = []

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        self.phases.append(pl_module.phase)

    def on_validation_end(self, trainer, pl_module) -> None:
        self.ious.append(float(trainer.callback_metrics["val/mask_iou"]))


def _loader(models) -> DataLoader:
    items = split_batch(make_refine_batch(models, 2, 4, seed=1))
    return DataLoader(items, batch_size=2, collate_fn=RefineBatch.collate)


def _trainer(tmp_path, **kw) -> pl.Trainer:
    return pl.Trainer(
        accelerator="cpu",
        devices=1,
        max_epochs=kw.pop("max_epochs", 1),
        limit_train_batches=1,
        limit_val_batches=1,
        num_sanity_val_steps=0,
        logger=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        default_root_dir=tmp_path,
        **kw,
    )


def test_fit_logs_per_iteration_metrics_and_resumes_in_phase(models, tmp_path):
    loader = _loader(models)
    module = _module(models, n_iter_train=2, n_iter_test=3)
    trainer = _trainer(tmp_path, enable_checkpointing=False)
    trainer.fit(module, train_dataloaders=loader, val_dataloaders=loader)
    m = trainer.callback_metrics
    for key in ("val/add_0.1d", "val/add_s_0.01d", "val/mask_iou", "val/flow_epe", "val/rot_err_deg", "val/trans_err_mm", "val/loss"):
        assert key in m, key
    # The loss terms apart, as in training (phase 1 has no pose term), so over-fitting shows in the logs.
    assert "val/loss_mask" in m and "val/loss_flow" in m and "val/loss_pose" not in m
    # Phase 1 validates one iteration: the untrained pose head predicts the identity, so more would repeat it.
    for k in range(2):
        assert f"val/add_0.1d_it{k}" in m and f"val/trans_err_mm_it{k}" in m
    assert "val/add_0.1d_it2" not in m
    assert "val/add_0.1d/obj_02" in m and "train/phase" in m and float(m["train/phase"]) == 1.0

    module.set_phase(2)
    ckpt = tmp_path / "phase2.ckpt"
    trainer.save_checkpoint(ckpt)
    loaded = RefinerModule.load_from_checkpoint(ckpt, objects=models)
    assert loaded.phase == 2 and loaded.net.config == module.net.config
    assert torch.load(ckpt, weights_only=False)["refine_phase"] == 2
    # The loaded module makes a full-image refiner (what PoseEstimator and `kspecpose evaluate` use).
    full = make_refine_batch(models, 2, 2, seed=3)
    refiner = loaded.make_refiner(n_iter=2, crop_size=64)
    image = torch.rand(2, 3, 128, 128)
    res = refiner(image, full.K, full.obj_id, full.R_init, full.t_init)
    assert res.R_iters.shape == (3, 2, 3, 3) and not loaded.net.training

    probe = _PhaseProbe()
    resumed = _module(models, n_iter_train=2, n_iter_test=1)
    trainer = _trainer(tmp_path, max_epochs=2, enable_checkpointing=False, callbacks=[probe])
    trainer.fit(resumed, train_dataloaders=loader, val_dataloaders=loader, ckpt_path=ckpt)
    assert probe.phases == [2]  # epoch 1 only: epoch 0 was done, and it resumed in phase 2


def test_gate_in_a_real_fit_switches_and_logs(models, tmp_path):
    torch.manual_seed(0)
    loader = _loader(models)
    module = _module(models)
    gate = IoUGateCallback(threshold=1e-6)  # any IoU above 0 opens it
    probe = _PhaseProbe()
    trainer = _trainer(tmp_path, max_epochs=2, enable_checkpointing=False, callbacks=[gate, probe])
    trainer.fit(module, train_dataloaders=loader, val_dataloaders=loader)
    assert len(probe.ious) == 2
    if probe.ious[0] >= gate.threshold:
        assert probe.phases == [1, 2] and module.phase == 2 and gate.switched_at_step == 1
    else:  # an untrained head may predict nothing: then the gate must stay shut
        assert probe.phases == [1, 1]
