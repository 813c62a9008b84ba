"""`trainer=ddp` really trains on Lightning's DDP: two CPU processes (gloo), one fast_dev_run step each."""

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_fast_dev_run_with_ddp_on_two_cpu_processes(tmp_path):
    cmd = [
        sys.executable,
        str(ROOT / "train.py"),
        "stage=rough",
        "trainer=ddp",
        "debug=fast_dev_run",
        "trainer.accelerator=cpu",
        "trainer.devices=2",
        "model.net.backbone=resnet18",
        "data.crop_size=64",
        "data.image_size=[96,128]",
        "data.num_train=4",
        "data.num_val=4",
        "data.batch_size=2",
        "data.num_workers=0",
        "data.objects=[nut,shaft]",
        "model.n_metric_points=50",
        f"paths.output_dir={tmp_path}",
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    proc = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, log[-4000:]
    # Lightning reports the process group it initialised: two members, gloo on the CPU.
    assert "distributed_backend=gloo" in log and "All distributed processes registered. Starting with 2 processes" in log, log[-4000:]
    assert "val/vp_acc" in log
