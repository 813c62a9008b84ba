import functools

import pytest
import pytorch_lightning as pl
import torch
import trimesh
from rough_fakes import FakeRoughDataset, fake_rough_batch

from kspecpose.lit import RoughPoseModule
from kspecpose.models import RoughPoseNet, RoughPoseOutput
from kspecpose.objects import ObjectModel


@pytest.fixture(scope="module")
def block() -> ObjectModel:
    return ObjectModel.from_trimesh(trimesh.creation.box((40.0, 20.0, 10.0)), obj_id=3, name="block")


def _module(objects=None, **kw) -> RoughPoseModule:
    torch.manual_seed(0)
    net = RoughPoseNet("resnet18", crop_size=64)
    opt = functools.partial(torch.optim.Adam, lr=2e-3)
    return RoughPoseModule(net, optimizer=opt, objects=objects, crop_size=64, crop_pad=1.2, **kw)


def test_overfit_eight_crops_to_full_accuracy(block):
    """8 fixed crops of a tiny config: train-step updates reach 100 % vp and ipr accuracy within 150 steps."""
    module = _module({3: block})
    batch = fake_rough_batch(block, 8, pad=1.2, seed=21)
    vp, ipr = module.targets(batch)
    opt = module.configure_optimizers()
    acc = (0.0, 0.0)
    for step in range(150):
        module.train()
        _, loss = module.compute_loss(batch)
        opt.zero_grad()
        loss.loss.backward()
        opt.step()
        if step % 10 == 9:
            module.eval()
            with torch.no_grad():
                out, _ = module.compute_loss(batch)
            acc = (float((out.vp == vp).float().mean()), float((out.ipr == ipr).float().mean()))
            if acc == (1.0, 1.0):
                break
    assert acc == (1.0, 1.0), f"after {step + 1} steps vp/ipr accuracy is {acc}"
    # With the right classes the decoded pose is the bin-centre pose (egocentric: with the batch's own targets).
    ego = _module({3: block}, allocentric=False)
    ego.load_state_dict(module.state_dict())
    ego.eval()
    with torch.no_grad():
        out = ego(batch["image"])
    R, _ = ego.decode(out, batch["box"], batch["K"], batch["obj_id"])
    torch.testing.assert_close(R, ego.bins.decode(out.vp, out.ipr))


def _trainer(tmp_path, **kw) -> pl.Trainer:
    return pl.Trainer(
        accelerator="cpu", devices=1, logger=False, enable_progress_bar=False, enable_model_summary=False,
        default_root_dir=tmp_path, num_sanity_val_steps=0, **kw,
    )


def test_fit_logs_metrics_checkpoint_reload_and_resume(tmp_path, block):
    ds = FakeRoughDataset(block, 8, pad=1.2, seed=22)
    loader = functools.partial(torch.utils.data.DataLoader, ds, batch_size=4)
    module = _module({3: block}, scheduler=functools.partial(torch.optim.lr_scheduler.StepLR, step_size=1))
    ckpt_cb = pl.callbacks.ModelCheckpoint(dirpath=tmp_path / "ckpt", save_last=True, monitor="val/loss", mode="min")
    trainer = _trainer(tmp_path, max_epochs=1, callbacks=[ckpt_cb])
    trainer.fit(module, train_dataloaders=loader(shuffle=True), val_dataloaders=loader())
    m = trainer.callback_metrics
    for key in ("train/loss", "train/loss_vp", "val/loss", "val/vp_acc", "val/ipr_acc", "val/rot_err_median_deg",
                "val/add_0.1d", "val/add_s_0.01d", "val/add_0.1d/obj_03", "val/t_err_median_mm"):
        assert key in m, key
        assert torch.isfinite(m[key]).all(), key
    assert 0.0 <= float(m["val/vp_acc"]) <= 1.0

    # Reload: the net is rebuilt from the saved net_config; outputs match the trained module.
    path = ckpt_cb.last_model_path
    again = RoughPoseModule.load_from_checkpoint(path, objects={3: block})
    assert again.net.config == module.net.config and again.hparams.crop_pad == 1.2
    batch = fake_rough_batch(block, 2, pad=1.2, seed=23)
    module.eval(), again.eval()
    with torch.no_grad():
        torch.testing.assert_close(again(batch["image"]).vp_logits, module(batch["image"]).vp_logits)
        R1, t1 = module.predict_pose(batch)
        R2, t2 = again.predict_pose(batch)
    torch.testing.assert_close(t1, t2)
    # Or with a given net (and without objects: classification metrics only, diameter-only depth).
    given = RoughPoseModule.load_from_checkpoint(path, net=RoughPoseNet("resnet18", crop_size=64))
    torch.testing.assert_close(given.net.vp_head.weight, module.net.vp_head.weight)

    # Resume: the optimiser, scheduler and loop state come back and training continues.
    resumed = _module({3: block}, scheduler=functools.partial(torch.optim.lr_scheduler.StepLR, step_size=1))
    trainer2 = _trainer(tmp_path, max_epochs=2)
    trainer2.fit(resumed, train_dataloaders=loader(shuffle=True), val_dataloaders=loader(), ckpt_path=path)
    assert trainer2.current_epoch == 2 and trainer2.global_step == 4


def test_without_objects_logs_classification_metrics(tmp_path, block):
    ds = FakeRoughDataset(block, 4, pad=1.2, seed=24)
    module = _module(None)
    trainer = _trainer(tmp_path, max_steps=1, limit_val_batches=1)
    dl = torch.utils.data.DataLoader(ds, batch_size=4)
    trainer.fit(module, train_dataloaders=dl, val_dataloaders=dl)
    m = trainer.callback_metrics
    assert {"val/loss", "val/vp_acc", "val/ipr_acc", "val/rot_err_median_deg"} <= set(m)
    assert "val/add_0.1d" not in m
    trainer.test(module, dataloaders=dl, verbose=False)
    assert "test/vp_acc" in trainer.callback_metrics


def test_bad_configuration_is_rejected(block):
    net = RoughPoseNet("resnet18", crop_size=64)
    with pytest.raises(Exception, match="crop_size"):
        RoughPoseModule(net, crop_size=240)
    with pytest.raises(Exception, match="n_viewpoints"):
        RoughPoseModule(net, crop_size=64, n_viewpoints=32)
    with pytest.raises(Exception, match="decode_mode"):
        RoughPoseModule(net, crop_size=64, decode_mode="median")
    with pytest.raises(Exception, match="net or a net_config"):
        RoughPoseModule(None)
    module = RoughPoseModule(net, crop_size=64, objects={3: block})
    batch = fake_rough_batch(block, 2, seed=25)
    batch["obj_id"] = torch.tensor([3, 9])
    with pytest.raises(KeyError, match=r"obj_id \[9\]"):
        module.predict_pose(batch)
    batch["obj_id"] = torch.tensor([3, 3])
    del batch["offset"]
    with pytest.raises(KeyError, match="'offset'"):
        module.compute_loss(batch)


def test_allocentric_targets_shared_by_symmetric_views_and_decoded_back():
    from kspecpose.geometry import symmetry_transforms
    from kspecpose.models.rough_decode import egocentric_to_allocentric
    from kspecpose.objects.builtin import builtin

    nut = builtin("nut")
    module = RoughPoseModule(RoughPoseNet("resnet18", crop_size=64), objects={nut.obj_id: nut}, crop_size=64,
                             crop_pad=1.2, allocentric=True)
    b = fake_rough_batch(nut, 8, pad=1.2, seed=26)
    vp, ipr = module.targets(b)
    # The classes are those of the allocentric rotation of the canonical pose (up to the representative choice).
    R_allo = egocentric_to_allocentric(b["R"], b["t_canon"])
    min_err = None
    sR, _ = symmetry_transforms(nut.symmetries, 1.0)
    for R_s in sR:
        e = torch.linalg.matrix_norm(module.bins.decode(vp, ipr) - R_allo @ R_s)
        min_err = e if min_err is None else torch.minimum(min_err, e)
    assert float(min_err.max()) < 0.8  # within a bin (Frobenius distance of ~20 deg is ~0.5)
    for s in range(1, sR.shape[0], 7):
        b2 = dict(b, R=b["R"] @ sR[s])
        vp2, ipr2 = module.targets(b2)
        assert torch.equal(vp2, vp) and torch.equal(ipr2, ipr)
    # Decoding the allocentric GT classes lands within bin resolution of the GT (symmetric-aware).
    from kspecpose.lit.object_tensors import symmetric_rotation_error_deg

    out = RoughPoseOutput(torch.nn.functional.one_hot(vp, 64).float() * 20, torch.nn.functional.one_hot(ipr, 60).float() * 20,
                          b["offset"])
    R, _ = module.decode(out, b["box"], b["K"], b["obj_id"])
    err, _ = symmetric_rotation_error_deg(R, b["R"], sR.expand(8, -1, -1, -1))
    assert float(err.max()) < 23.0
