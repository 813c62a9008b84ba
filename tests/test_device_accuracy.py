"""The prepared GPU run (scripts/device_accuracy.sh) end to end in its tiny mode, on the CPU."""

import csv
import importlib.util
import math
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from omegaconf import OmegaConf

REPO = Path(__file__).resolve().parents[1]
STEPS = ["install", "generate", "train detect", "train rough", "train refine_pretrain", "train refine",
         "evaluate cascade", "overlay", "loss curves", "evaluate template"]


def _driver():
    spec = importlib.util.spec_from_file_location("device_accuracy", REPO / "scripts" / "device_accuracy.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # its dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


def test_stage_budget_shares_what_is_left():
    drv = _driver()
    cfg = OmegaConf.create({"budget_s": {"a": 60, "b": 120}, "deadline_s": 300, "reserve_s": 60, "min_stage_s": 15})
    assert drv.stage_budget(cfg, "a", 0.0, ["a", "b"]) == 60  # on time: the full budget
    # 90 s left for 180 s of budgets: each gets half of its own
    assert drv.stage_budget(cfg, "a", 150.0, ["a", "b"]) == 30
    assert drv.stage_budget(cfg, "b", 150.0, ["b"]) == 90
    assert drv.stage_budget(cfg, "b", 400.0, ["b"]) == 15  # past the deadline: the floor
    assert drv.max_time(90) == "00:00:01:30"


def test_check_out_dir_refuses_checkpoints_and_folders(tmp_path):
    drv = _driver()
    (tmp_path / "summary.md").write_text("x")
    assert drv.check_out_dir(tmp_path) == 0
    (tmp_path / "rough.ckpt").write_bytes(b"x")
    assert drv.check_out_dir(tmp_path) == 1
    (tmp_path / "rough.ckpt").unlink()
    (tmp_path / "runs").mkdir()
    assert drv.check_out_dir(tmp_path) == 1


@pytest.mark.slow
def test_tiny_run_writes_summary_tables_and_figures(tmp_path):
    out, work = tmp_path / "out", tmp_path / "work"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHON": sys.executable, "KSPECPOSE_CACHE_DIR": str(tmp_path / "cache")}
    # Its own session, so that a run past the time limit is killed with its children (the driver, the trainers),
    # not only the bash that started them.
    popen = subprocess.Popen(["bash", str(REPO / "scripts" / "device_accuracy.sh"), str(out), "--tiny", f"work_dir={work}"],
                             env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        stdout, stderr = popen.communicate(timeout=600)
    except subprocess.TimeoutExpired:
        os.killpg(popen.pid, signal.SIGKILL)
        stdout, stderr = popen.communicate()
        pytest.fail("the tiny device run took over 600 s:\n" + stdout[-4000:] + stderr[-4000:])
    proc = subprocess.CompletedProcess(popen.args, popen.returncode, stdout, stderr)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    assert "where the time went" in proc.stdout

    files = {p.name for p in out.iterdir()}
    assert files == {"summary.md", "timings.csv", "table_cascade.csv", "table_template.csv", "loss_curves.png",
                     "overlay.png", "log.txt"}
    assert all((out / f).stat().st_size < 16 * 2**20 for f in files)
    assert not list(out.rglob("*.ckpt")) and (work / "checkpoints" / "refine.ckpt").is_file()

    with open(out / "timings.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["step"] for r in rows] == [*STEPS, "total"]
    assert all(r["status"] == "ok" for r in rows[:-1])
    secs = [float(r["seconds"]) for r in rows]
    assert all(math.isfinite(s) and s >= 0 for s in secs) and secs[-1] >= sum(secs[1:-1])
    for name in ("cascade", "template"):
        with open(out / f"table_{name}.csv") as f:
            table = list(csv.DictReader(f))
        assert table[-1]["object"] == "mean" and int(table[-1]["instances"]) > 0
        assert all(0.0 <= float(r["ADD-S@0.1d"]) <= 100.0 for r in table)

    summary = (out / "summary.md").read_text()
    for heading in ("## Where the time went", "## Training", "## Evaluation: mode=cascade boxes=detector",
                    "## Evaluation: mode=template boxes=gt", "![loss_curves.png](loss_curves.png)"):
        assert heading in summary
    # every stage validated once: its last metrics are in the training table
    for stage, metric in (("detect", "val/map_50"), ("rough", "val/rot_err_median_deg"), ("refine", "val/mask_iou")):
        line = next(ln for ln in summary.splitlines() if ln.startswith(f"| {stage} |"))
        assert metric in line
    assert (out / "loss_curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_paper_stages_compose_and_build_their_trainers(tmp_path):
    """Each stage's overrides at the paper's sizes compose, and its trainer and callbacks instantiate (no GPU needed)."""
    import hydra

    from kspecpose.cli import demo
    from kspecpose.training import _instantiate_dict, compose_config

    drv = _driver()
    cfg = drv.compose([f"work_dir={tmp_path}", "render_backend=torch"], tiny=False)
    (tmp_path / "checkpoints").mkdir()
    (tmp_path / "checkpoints" / "refine_pretrain.ckpt").write_bytes(b"")
    for stage in cfg.stages:
        c = compose_config(demo.stage_overrides(cfg, stage, drv.train_extra(cfg, stage, 75)))
        assert c.stage_name == stage and c.data.crop_size == 240 and c.data.num_workers == 12
        assert c.trainer.max_time == "00:00:01:15" and c.data.root == str(tmp_path / "data")
        callbacks = _instantiate_dict(c.callbacks)
        trainer = hydra.utils.instantiate(c.trainer, callbacks=callbacks, logger=False)
        assert not trainer.progress_bar_callback
        if stage == "rough":
            assert c.model.net.backbone == "resnet34"
        if stage.startswith("refine"):
            assert c.model.net.width == 1.0 and c.model.gate_threshold == 0.85
        assert (c.model.get("init_checkpoint") == str(tmp_path / "checkpoints" / "refine_pretrain.ckpt")) == (stage == "refine")
