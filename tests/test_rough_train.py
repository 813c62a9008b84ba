"""``stage=rough`` through the real entry point: Hydra config -> PoseDataModule -> RoughPoseModule -> Trainer."""

from kspecpose.lit import RoughPoseModule
from kspecpose.training import compose_config, train

TINY = [
    "stage=rough",
    "debug=fast_dev_run",
    "model.net.backbone=resnet18",
    "data.crop_size=64",
    "data.image_size=[96,128]",
    "data.num_train=2",
    "data.num_val=2",
    "data.num_test=2",
    "data.batch_size=2",
    "data.objects=[nut,shaft]",
    "model.n_metric_points=100",
]


def test_fast_dev_run_stage_rough_and_reload_for_the_pipeline(tmp_path):
    """One train + val batch through train(cfg); `checkpoint_dir` gets rough.ckpt, which reloads without a net."""
    cfg = compose_config([*TINY, f"paths.output_dir={tmp_path}", f"checkpoint_dir={tmp_path / 'ckpt'}"])
    assert cfg.model.crop_size == 64 and cfg.model.net.crop_size == 64 and cfg.model.crop_pad == cfg.data.rough_crop_pad
    result = train(cfg)
    for key in ("train/loss", "val/loss", "val/vp_acc", "val/ipr_acc", "val/rot_err_median_deg", "val/add_0.1d", "val/add_s_0.01d"):
        assert key in result.metrics, key
    assert result.checkpoint is not None and result.checkpoint.name == "rough.ckpt"
    module = RoughPoseModule.load_from_checkpoint(result.checkpoint)
    assert module.net.config["backbone"] == "resnet18" and module.hparams.crop_size == 64


def test_train_py_reports_a_missing_split_in_one_line(tmp_path):
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    env = {k: v for k, v in os.environ.items() if k != "KSPECPOSE_DEBUG"}
    proc = subprocess.run([sys.executable, str(root / "train.py"), *TINY, "data=bop", f"data.root={tmp_path}",
                           f"paths.output_dir={tmp_path / 'out'}"], capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "train.py: " in proc.stderr and str(tmp_path) in proc.stderr and "Traceback" not in proc.stderr
