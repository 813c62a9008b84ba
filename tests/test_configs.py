"""Every stage config composes with every experiment and loss; the training order is wired as the paper says."""

import pytest

from kspecpose.training import CONFIG_DIR, compose_config

STAGES = sorted(p.stem for p in (CONFIG_DIR / "stage").glob("*.yaml"))
EXPERIMENTS = [None] + sorted(p.stem for p in (CONFIG_DIR / "experiment").glob("*.yaml"))


@pytest.mark.parametrize("stage", STAGES)
@pytest.mark.parametrize("experiment", EXPERIMENTS)
def test_stage_configs_compose(stage, experiment):
    over = [f"stage={stage}"] + ([f"experiment={experiment}"] if experiment else [])
    cfg = compose_config(over)
    assert cfg.stage_name == stage
    assert cfg.model._target_.startswith("kspecpose.lit.")
    assert cfg.data.stage == stage or cfg.data.stage in stage  # refine_pretrain trains on refine samples
    assert cfg.monitor and cfg.monitor_mode in ("min", "max")


def test_refine_runs_both_phases_with_the_iou_gate():
    cfg = compose_config(["stage=refine", "loss=cosine"])
    gate = cfg.callbacks.iou_gate
    assert gate.monitor == "val/mask_iou" and float(gate.threshold) == 0.85 and gate.switch
    assert cfg.model.loss.name == "cosine"
    assert compose_config(["stage=refine", "loss=l1"]).model.loss.name == "l1"
    pre = compose_config(["stage=refine_pretrain"])
    assert pre.callbacks.iou_gate.stop_when_reached and int(pre.model.phase) == 1


def test_the_l1_ablation_changes_only_the_pose_term():
    # Table III compares the pose losses: the flow and mask terms must be trained the same way in both.
    from omegaconf import OmegaConf

    cos = OmegaConf.to_container(compose_config(["stage=refine", "loss=cosine"]).loss)
    l1 = OmegaConf.to_container(compose_config(["stage=refine", "loss=l1"]).loss)
    differ = sorted(k for k in set(cos) | set(l1) if cos.get(k) != l1.get(k))
    assert differ == ["name"], differ


def test_paper_experiment_matches_the_paper():
    cfg = compose_config(["stage=rough", "experiment=paper"])
    assert cfg.data.crop_size == 240 and cfg.model.net.backbone == "resnet34"
    assert (cfg.model.n_viewpoints, cfg.model.n_inplane) == (64, 60)
    ref = compose_config(["stage=refine", "experiment=paper"])
    assert ref.model.loss.name == "cosine" and float(ref.model.gate_threshold) == 0.85 and ref.model.n_iter_test == 4


def test_ddp_trainer_config():
    cfg = compose_config(["stage=rough", "trainer=ddp", "trainer.devices=4", "trainer.num_nodes=2"])
    assert cfg.trainer.strategy == "ddp" and cfg.trainer.devices == 4 and cfg.trainer.num_nodes == 2
