"""`train.py stage=refine` end to end: fast_dev_run for both losses and each Table II ablation switch."""

from __future__ import annotations

import pytest

from kspecpose.training import compose_config, train

# Tiny and on the same code path as the paper's setting: 64 x 64 crops, an eighth-width FlowNetS.
TINY = [
    "debug=fast_dev_run",
    "data.crop_size=64",
    "data.num_train=4",
    "data.num_val=2",
    "data.num_test=2",
    "data.batch_size=2",
    "data.image_size=[120,160]",
    "data.objects=[housing]",
    "data.render_backend=torch",
    "model.net.width=0.125",
    "model.n_iter_test=2",
]


@pytest.mark.parametrize(
    "overrides",
    [
        ["stage=refine", "loss=cosine"],
        ["stage=refine", "loss=l1", "model.phase=2"],  # pose loss, two unrolled iterations, in-loop re-render
        ["stage=refine", "loss=cosine", "loss.symmetric=true", "model.phase=2", "model.net.use_flow=false"],
        ["stage=refine", "loss=l1", "model.net.use_mask=false"],  # no mask head: starts in phase 2
        ["stage=refine_pretrain", "model.net.use_flow=false", "model.net.use_mask=true"],
    ],
    ids=["cosine", "l1-phase2", "no-flow-symmetric", "no-mask", "pretrain"],
)
def test_fast_dev_run(overrides, tmp_path):
    cfg = compose_config(overrides + TINY + [f"paths.output_dir={tmp_path}"])
    result = train(cfg)
    m = result.metrics
    use_flow, use_mask = cfg.model.net.use_flow, cfg.model.net.use_mask
    phase2 = int(cfg.model.phase) == 2 or not use_mask
    assert "train/loss" in m and "val/add_0.1d" in m and "val/rot_err_deg" in m
    # Every test iteration is validated in phase 2; phase 1 validates one (its pose head predicts the identity).
    assert ("val/add_0.1d_it2" in m) == phase2 and "val/add_0.1d_it1" in m
    assert ("val/flow_epe" in m) == use_flow and ("train/loss_flow" in m) == use_flow
    assert ("val/mask_iou" in m) == use_mask and ("train/loss_mask" in m) == use_mask
    assert float(m["train/phase"]) == (2.0 if phase2 else 1.0)
    assert ("train/loss_pose" in m) == phase2


def test_last_checkpoint_follows_training_and_resume_keeps_the_phase(tmp_path):
    """Two real epochs through train(): last.ckpt is the latest epoch, and ckpt_path=last resumes in its phase."""
    import torch

    base = [o for o in TINY if o != "debug=fast_dev_run"] + [
        "stage=refine",
        "trainer.accelerator=cpu",
        "+trainer.limit_train_batches=1",
        "+trainer.limit_val_batches=1",
        "+trainer.num_sanity_val_steps=0",
        "logger=csv",
        f"paths.output_dir={tmp_path}",
        "model.phase=2",
        "data.num_workers=0",
    ]
    train(compose_config(base + ["trainer.max_epochs=2"]))
    last = torch.load(tmp_path / "checkpoints" / "last.ckpt", weights_only=False, map_location="cpu")
    assert last["epoch"] == 1 and last["refine_phase"] == 2
    result = train(compose_config(base + ["trainer.max_epochs=3", "ckpt_path=last"]))
    assert float(result.metrics["train/phase"]) == 2.0
    assert torch.load(tmp_path / "checkpoints" / "last.ckpt", weights_only=False, map_location="cpu")["epoch"] == 2
