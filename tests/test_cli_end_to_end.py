"""The product path on tiny data: generate -> train every stage (fast_dev_run) -> evaluate and predict CLIs."""

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from kspecpose.cli.main import main as kspecpose_main
from kspecpose.training import compose_config, train

COMMON = ["debug=fast_dev_run", "data.num_val=2", "data.num_test=2", "data.batch_size=2", "data.num_workers=0"]
STAGE_TINY = {
    "detect": ["model.net.min_size=96", "model.net.max_size=128", "++data.composite={size_range: [10, 40], n_backgrounds: 1}"],
    "rough": ["model.net.backbone=resnet18", "data.crop_size=64", "model.n_metric_points=50"],
    "refine": ["model.net.width=0.125", "data.crop_size=64", "model.n_iter_test=2", "data.render_backend=torch", "model.n_metric_points=50"],
}


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("e2e")
    data = root / "data"
    for split, seed in (("train", 0), ("test", 1)):
        rc = kspecpose_main(
            ["generate", f"output_dir={data}", f"split={split}", "num_scenes=2", "images_per_scene=2", "width=128", "height=96",
             "objects=[nut,shaft]", f"seed={seed}", "progress=false", "scene.distance_range=[120,200]"]
        )
        assert rc == 0
    ckpt = root / "ckpt"
    # The detector's default recipe composites sprites: a handful of small ones, cached beside the test data.
    sprites = [f"++data.sprites={{n_views: 2, n_views_distractor: 0, size: 48, cache_dir: {root / 'sprites'}}}"]
    for stage, tiny in STAGE_TINY.items():
        cfg = compose_config([f"stage={stage}", "data=bop", f"data.root={data}", *COMMON, *tiny, *(sprites if stage == "detect" else []),
                              f"paths.output_dir={root / 'runs' / stage}", f"checkpoint_dir={ckpt}"])
        assert train(cfg).checkpoint == ckpt / f"{stage}.ckpt"
    return data, ckpt, root


def _rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_evaluate_cascade_writes_tables(trained):
    data, ckpt, root = trained
    out = root / "eval_cascade"
    rc = kspecpose_main(["evaluate", "mode=cascade", f"data_root={data}", "split=test", f"checkpoint_dir={ckpt}",
                         "boxes=gt", "num_points=100", f"output_dir={out}"])
    assert rc == 0
    table = _rows(out / "table.csv")
    assert table[-1]["object"] == "mean" and {r["object"] for r in table[:-1]} <= {"nut", "shaft"}
    for r in table:
        assert 0.0 <= float(r["ADD@0.1d"]) <= 100.0 and 0.0 <= float(r["MSSD_recall"]) <= 100.0
    bop = _rows(out / "results_bop19.csv")
    assert bop and all(len(r["R"].split()) == 9 for r in bop)
    steps = {int(r["step"]) for r in _rows(out / "iterations.csv")}
    assert steps == {0, 1, 2}  # rough pose + 2 refiner iterations
    assert (out / "table.md").read_text().startswith("# ")


def test_evaluate_noisy_init_refine(trained):
    data, ckpt, root = trained
    out = root / "eval_refine"
    rc = kspecpose_main(["evaluate", "mode=refine", f"data_root={data}", "split=test", f"checkpoint_dir={ckpt}",
                         "num_points=100", "n_iter=3", f"output_dir={out}", "min_visib_fract=0.0"])
    assert rc == 0
    assert {int(r["step"]) for r in _rows(out / "iterations.csv")} == {0, 1, 2, 3}


def test_predict_cli_writes_json_and_overlay(trained, tmp_path):
    data, ckpt, _ = trained
    img = sorted((data / "test" / "000000" / "rgb").iterdir())[0]
    out = tmp_path / "overlay.png"
    cam = data / "test" / "000000" / "scene_camera.json"
    proc = subprocess.run(
        [sys.executable, "-m", "kspecpose.cli.main", "predict", str(img), "--K", f"{cam}:0", "--checkpoint-dir", str(ckpt),
         "--out", str(out), "--objects", "nut,shaft", "--score-threshold", "0.0"],
        capture_output=True, text=True, timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    poses = json.loads(proc.stdout)["poses"]
    for p in poses:
        assert len(p["cam_R_m2c"]) == 9 and len(p["cam_t_m2c"]) == 3 and p["obj_id"] in (3, 4)
    pic = np.asarray(Image.open(out))
    assert pic.shape == np.asarray(Image.open(img)).shape


@pytest.mark.parametrize(
    "args, message",
    [
        (["missing.png", "--K", "600,600,64,48"], "image not found"),
        (["BAD", "--K", "600,600,64,48"], "cannot read the image"),
        (["GOOD", "--K", "600,600"], "expected 4 or 9 numbers"),
        (["GOOD", "--K", "0,600,64,48"], "focal lengths"),
        (["GOOD", "--K", "600,600,64,48", "--working-range", "700,100"], "--working-range: expected ZMIN,ZMAX"),
        (["GOOD", "--K", "600,600,64,48", "--working-range", "near,far"], "--working-range: expected ZMIN,ZMAX"),
        (["GOOD", "--K", "600,600,64,48", "--hidden-below", "1.5"], "--hidden-below: expected a share in [0, 1]"),
        (["GOOD", "--K", "600,600,64,48", "--dist", "0.1,0.2"], "--dist: dist: expected 4, 5, 8, 12, 14 coefficients"),
        (["GOOD", "--K", "600,600,64,48", "--dist", "k1,k2,p1,p2"], "--dist: expected comma-separated numbers"),
    ],
)
def test_predict_cli_bad_input_is_one_line(args, message, tmp_path, trained):
    _, ckpt, _ = trained
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"not a png")
    good = tmp_path / "good.png"
    Image.fromarray((np.random.default_rng(0).random((96, 128, 3)) * 255).astype(np.uint8)).save(good)
    args = [str(bad) if a == "BAD" else str(good) if a == "GOOD" else a for a in args]
    proc = subprocess.run([sys.executable, "-m", "kspecpose.cli.main", "predict", *args, "--checkpoint-dir", str(ckpt)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0] and "Traceback" not in proc.stderr


def test_predict_training_free_with_a_box(trained, tmp_path):
    """`--rough template --box`: no checkpoint at all (template match -> edge alignment)."""
    data, _, _ = trained
    from kspecpose.data.bop import BopDataset

    scene = BopDataset(data, "test")[0]
    g = int(scene.visib_fract.argmax())
    box = ",".join(f"{v:.1f}" for v in scene.bbox_visib[g].tolist())
    img = sorted((data / "test" / "000000" / "rgb").iterdir())[0]
    cam = data / "test" / "000000" / "scene_camera.json"
    proc = subprocess.run(
        [sys.executable, "-m", "kspecpose.cli.main", "predict", str(img), "--K", f"{cam}:0", "--rough", "template",
         "--box", box, "--obj-id", str(int(scene.obj_ids[g])), "--objects", "nut,shaft", "--checkpoint-dir", str(tmp_path / "none"),
         "--out", str(tmp_path / "o.png"), "--dist", "0,0,0,0"],  # the undistortion path, a lens without distortion
        capture_output=True, text=True, timeout=600, env={**os.environ, "KSPECPOSE_CACHE_DIR": str(tmp_path / "cache")},
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout)
    poses = out["poses"]
    assert len(poses) == 1 and poses[0]["obj_id"] == int(scene.obj_ids[g]) and poses[0]["cam_t_m2c"][2] > 0
    assert out["undistorted"] is True and (tmp_path / "o.png").is_file()


def test_checkpoints_record_their_objects(trained):
    """Issue 17 item 3: trained on [nut, shaft], the checkpoints say so and the estimator rebuilds exactly those."""
    import torch

    from kspecpose.objects.object_set import OBJECT_SET_KEY
    from kspecpose.pipeline import PoseEstimator

    _, ckpt, _ = trained
    for stage in STAGE_TINY:
        entry = torch.load(ckpt / f"{stage}.ckpt", map_location="cpu", weights_only=True)[OBJECT_SET_KEY]
        assert [(r["obj_id"], r["name"]) for r in entry["objects"]] == [(3, "nut"), (4, "shaft")]
    assert sorted(PoseEstimator.from_checkpoint_dir(ckpt, device="cpu").objects) == [3, 4]


def test_evaluate_title_says_what_ran(trained, tmp_path, caplog):
    """Issue 17 item 4: a missing refine.ckpt and a phase-1 refiner show in the log and the table title."""
    import torch

    data, ckpt, _ = trained
    common = ["evaluate", "mode=cascade", f"data_root={data}", "split=test", "boxes=gt", "num_points=50"]
    phase1 = tmp_path / "phase1"
    phase1.mkdir()
    for stage in ("detect", "rough"):
        (phase1 / f"{stage}.ckpt").symlink_to(ckpt / f"{stage}.ckpt")
    ref = torch.load(ckpt / "refine.ckpt", map_location="cpu", weights_only=True)
    ref["refine_phase"] = 1
    ref["state_dict"]["phase_state"] = torch.tensor(1)
    torch.save(ref, phase1 / "refine.ckpt")
    assert kspecpose_main([*common, f"checkpoint_dir={phase1}", f"output_dir={tmp_path / 'a'}"]) == 0
    assert "refiner x2 (phase-1 checkpoint: pose head untrained)" in (tmp_path / "a" / "table.md").read_text().splitlines()[0]
    assert "saved in training phase 1" in caplog.text
    (phase1 / "refine.ckpt").unlink()
    assert kspecpose_main([*common, f"checkpoint_dir={phase1}", f"output_dir={tmp_path / 'b'}"]) == 0
    assert "[GT boxes -> rough net -> no refiner: refine.ckpt not found]" in (tmp_path / "b" / "table.md").read_text().splitlines()[0]
    assert "refine.ckpt not found: mode=cascade runs without a refiner" in caplog.text
    assert {int(r["step"]) for r in _rows(tmp_path / "b" / "iterations.csv")} == {0}


def test_evaluate_split_without_gt_fails_or_predicts_only(trained, tmp_path, capsys):
    """Issue 17 item 2: a split without scene_gt.json is an error (exit 2), or predict_only=true writes poses only."""
    import shutil

    data, ckpt, _ = trained
    root = tmp_path / "ds"
    shutil.copytree(data / "models", root / "models")
    shutil.copytree(data / "test", root / "test")
    for p in (root / "test").glob("*/scene_gt*.json"):
        p.unlink()
    common = ["evaluate", "mode=cascade", f"data_root={root}", "split=test", f"checkpoint_dir={ckpt}"]
    assert kspecpose_main([*common, f"output_dir={tmp_path / 'a'}"]) == 2
    assert "not found: no ground truth" in capsys.readouterr().err
    out = tmp_path / "b"
    assert kspecpose_main([*common, "predict_only=true", f"output_dir={out}"]) == 0
    assert (out / "results_bop19.csv").read_text().startswith("scene_id,im_id,obj_id,score,R,t,time")
    assert not (out / "table.md").exists()
    # A long challenge split resumes, and runs in workers, as the scored modes do; the poses are the same.
    import kspecpose.evaluation.runner as runner

    def poses(d):
        return [(r["scene_id"], r["im_id"], r["obj_id"], r["R"], r["t"]) for r in _rows(d / "results_bop19.csv")]

    real = runner._estimate_image
    calls = []

    def stop_after_one(*a, **k):
        if calls:
            raise RuntimeError("stopped")
        calls.append(1)
        return real(*a, **k)

    runner._estimate_image = stop_after_one
    try:
        with pytest.raises(RuntimeError, match="stopped"):
            kspecpose_main([*common, "predict_only=true", f"output_dir={tmp_path / 'c'}"])
    finally:
        runner._estimate_image = real
    assert len(list((tmp_path / "c" / ".journal").glob("image_*.pt"))) == 1
    assert kspecpose_main([*common, "predict_only=true", f"output_dir={tmp_path / 'c'}"]) == 0
    assert poses(tmp_path / "c") == poses(out) and not (tmp_path / "c" / ".journal").exists()
    assert kspecpose_main([*common, "predict_only=true", "workers=2", f"output_dir={tmp_path / 'd'}"]) == 0
    assert len(poses(tmp_path / "d")) == len(poses(out))


def test_evaluate_template_mode_needs_no_checkpoint(trained, tmp_path, monkeypatch):
    """`mode=template boxes=gt`: the training-free cascade scored like the other modes, steps = its stages."""
    data, _, _ = trained
    monkeypatch.setenv("KSPECPOSE_CACHE_DIR", str(tmp_path / "cache"))
    out = tmp_path / "eval_template"
    small = ["+template.templates.n_viewpoints=16", "+template.templates.n_inplane=12", "+template.templates.template_size=64",
             "template.cascade.crop_sizes=[96]", "template.cascade.spin_step_deg=90", "template.verify.crop_size=64"]
    rc = kspecpose_main(["evaluate", "mode=template", "boxes=gt", f"data_root={data}", "split=test", "checkpoint_dir=null",
                         "num_points=50", f"output_dir={out}", *small])
    assert rc == 0
    table = _rows(out / "table.csv")
    assert table[-1]["object"] == "mean" and {r["object"] for r in table[:-1]} <= {"nut", "shaft"}
    for r in table:
        assert 0.0 <= float(r["ADD-S@0.1d"]) <= 100.0 and 0.0 <= float(r["MSSD@0.1d"]) <= 100.0
    # template, coarse alignment, the shaft's tilts (a rod; with a shaft in the split), spins, one fine size
    rod = any(r["object"] == "shaft" for r in table[:-1])
    assert {int(r["step"]) for r in _rows(out / "iterations.csv")} == set(range(4 + rod))
    assert "training-free" in (out / "table.md").read_text().splitlines()[0]
    assert _rows(out / "table_by_size.csv")
    # The diagnostics read that run: depth / tilt errors of the shaft, and how observable each spin is.
    repo = Path(__file__).resolve().parents[1]
    r = subprocess.run([sys.executable, "scripts/depth_tilt_errors.py", str(data), "--results", str(out / "results_bop19.csv"),
                        "--object", "shaft"], capture_output=True, text=True, cwd=repo)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "long axis z" in r.stdout and "median abs dz" in r.stdout
    r = subprocess.run([sys.executable, "scripts/spin_observability.py", str(data), "--results", str(out / "results_bop19.csv"),
                        "--images", "2", "--step", "30", "--csv", str(tmp_path / "obs.csv")], capture_output=True, text=True, cwd=repo,
                       env={**os.environ, "KSPECPOSE_CACHE_DIR": str(tmp_path / "cache")})
    assert r.returncode == 0, r.stderr[-2000:]
    obs = _rows(tmp_path / "obs.csv")
    assert obs and all(int(o["observability_px"]) >= -1 and 0.0 < float(o["chance"]) <= 1.0 for o in obs)
    assert "ceiling if >= 5 px decide" in r.stdout
    rc = kspecpose_main(["evaluate", "mode=template", "boxes=detector", f"data_root={data}", "split=test",
                         f"checkpoint_dir={tmp_path / 'none'}", f"output_dir={tmp_path / 'x'}"])
    assert rc == 2


def test_refiner_after_the_template_path_and_from_its_poses(trained, tmp_path, monkeypatch):
    """`mode=template template_refiner=true`, and the convergence study's starts: the template path's own poses."""
    import torch

    from kspecpose.coarse import PoseVerifier, VerifySettings
    from kspecpose.data import BopDataset
    from kspecpose.evaluation.runner import evaluate_noisy_init
    from kspecpose.evaluation.starts import starts_from_results
    from kspecpose.lit import RefinerModule

    data, ckpt, _ = trained
    monkeypatch.setenv("KSPECPOSE_CACHE_DIR", str(tmp_path / "cache"))
    small = ["+template.templates.n_viewpoints=16", "+template.templates.n_inplane=12", "+template.templates.template_size=64",
             "template.cascade.crop_sizes=[96]", "template.cascade.spin_step_deg=90", "template.verify.crop_size=64"]
    out = tmp_path / "tr"
    rc = kspecpose_main(["evaluate", "mode=template", "boxes=gt", "template_refiner=true", "n_iter=2", f"data_root={data}",
                         "split=test", f"checkpoint_dir={ckpt}", "num_points=50", f"output_dir={out}", *small])
    assert rc == 0
    # the template's 4 stages (5 with the shaft's tilts), then 2 refiner iterations
    rod = any(r["object"] == "shaft" for r in _rows(out / "table.csv")[:-1])
    assert {int(r["step"]) for r in _rows(out / "iterations.csv")} == set(range(6 + rod))
    assert "refiner x2" in (out / "table.md").read_text().splitlines()[0]
    rc = kspecpose_main(["evaluate", "mode=template", "boxes=gt", "template_refiner=true", f"data_root={data}", "split=test",
                         f"checkpoint_dir={tmp_path / 'none'}", f"output_dir={tmp_path / 'y'}", *small])
    assert rc == 2

    ds = BopDataset(data, "test")
    module = RefinerModule.load_from_checkpoint(str(ckpt / "refine.ckpt"), map_location="cpu", objects=ds.models)
    refiner = module.make_refiner(n_iter=2, render_backend="torch")
    starts = starts_from_results(out / "results_bop19.csv")
    tables = evaluate_noisy_init(refiner, ds, ds.models, starts=starts, verifier=PoseVerifier(ds.models, VerifySettings(crop_size=64)),
                                 min_visib_fract=0.3, num_points=50, progress=False)
    per = {(int(r["obj_id"]), int(r["scene_id"]), int(r["im_id"])): r for r in _rows(out / "per_instance.csv") if int(r["step"]) == 0}
    n = 0
    for obj_id, e in tables.items():
        assert e.num_steps == 4  # the start, 2 iterations, the guarded pose
        assert e.at_step(0).num_steps == 1 and e.at_step(-1).num_steps == 4
        for i in range(e.num_instances):
            n += 1
            assert (obj_id, int(e.scene_id[i]), int(e.im_id[i])) in per
            assert torch.isfinite(e.add[:, i]).all()
    assert n > 0


def test_refine_convergence_script_reads_a_checkpoint(trained, tmp_path):
    data, ckpt, root = trained
    out = tmp_path / "conv"
    # The suite's refiner may still be in phase 1; a copy in phase 2 (the same weights) is scored from the noisy init.
    state = torch.load(ckpt / "refine.ckpt", map_location="cpu", weights_only=False)
    state["state_dict"]["phase_state"] = torch.tensor(2)
    torch.save(state, tmp_path / "refine_phase2.ckpt")
    r = subprocess.run([sys.executable, "scripts/refine_convergence.py", "--run_dir", str(root / "runs" / "refine"), "--checkpoints",
                        str(tmp_path / "refine_phase2.ckpt"), "--data_root", str(data), "--split", "test", "--out", str(out), "--mask_crops", "4",
                        "--post", "edge_align"],
                       capture_output=True, text=True, cwd=Path(__file__).resolve().parents[1])
    assert r.returncode == 0, r.stderr[-2000:]
    rows = _rows(out / "convergence.csv")
    assert rows and 0.0 <= float(rows[0]["mask_iou"]) <= 1.0
    # With the post-step, "after" is the pose after EdgeAlign, scored like every other step.
    assert {r["step"] for r in rows if r["start"] == "noisy_init"} == {"before", "after"}


def test_mask_iou_report_script(trained, tmp_path):
    data, ckpt, _ = trained
    pic = tmp_path / "rows.png"
    r = subprocess.run([sys.executable, "scripts/mask_iou_report.py", str(ckpt / "refine.ckpt"), "--data_root", str(data), "--split", "test",
                        "--crops", "6", "--rows", "2", "--picture", str(pic)],
                       capture_output=True, text=True, cwd=Path(__file__).resolve().parents[1])
    assert r.returncode == 0, r.stderr[-2000:]
    assert "mean IoU" in r.stdout and "| the start's own IoU |" in r.stdout and pic.stat().st_size > 0


def test_refine_overfit_plot_and_error_breakdown_scripts(trained, tmp_path):
    data, ckpt, _ = trained
    repo = Path(__file__).resolve().parents[1]
    curve = tmp_path / "overfit.csv"
    r = subprocess.run([sys.executable, "scripts/refine_overfit.py", "--data_root", str(data), "--split", "test", "--init",
                        str(ckpt / "refine.ckpt"), "--n_train", "2", "--n_held", "2", "--batch", "2", "--steps", "2", "--every", "1",
                        "--bn_batch_stats", "--out", str(curve)], capture_output=True, text=True, cwd=repo)
    assert r.returncode == 0, r.stderr[-2000:]
    rows = _rows(curve)
    assert [int(x["step"]) for x in rows] == [0, 1, 2]
    # Step 0 is the untrained pose head: one iteration leaves every start where it was.
    assert abs(float(rows[0]["train_rot1"]) - float(rows[0]["train_rot0"])) < 1e-3
    assert all(float(x["held_trans1"]) >= 0.0 for x in rows)
    pic = tmp_path / "overfit.png"
    r = subprocess.run([sys.executable, "scripts/plot_overfit.py", "--out", str(pic), f"a={curve}"], capture_output=True, text=True, cwd=repo)
    assert r.returncode == 0, r.stderr[-2000:]
    assert pic.stat().st_size > 0
    r = subprocess.run([sys.executable, "scripts/refine_error_breakdown.py", str(ckpt / "refine.ckpt"), "--data_root", str(data),
                        "--split", "test", "--crops", "4", "--n_iter", "1"], capture_output=True, text=True, cwd=repo)
    assert r.returncode == 0, r.stderr[-2000:]
    table = [line for line in r.stdout.splitlines() if line.startswith("| 0 |") or line.startswith("| 1 |")]
    assert len(table) == 2


def test_plot_mask_iou_reads_a_run(tmp_path):
    """scripts/plot_mask_iou.py: IoU from the CSV log, minutes from the timed checkpoints' save times."""
    import os

    run = tmp_path / "run"
    (run / ".hydra").mkdir(parents=True)
    (run / ".hydra" / "config.yaml").write_text("x: 1\n")
    start = (run / ".hydra" / "config.yaml").stat().st_mtime
    (run / "csv" / "version_0").mkdir(parents=True)
    (run / "csv" / "version_0" / "metrics.csv").write_text("epoch,step,val/mask_iou,train/loss\n0,99,0.4,\n0,100,,1.0\n1,199,0.6,\n")
    (run / "checkpoints" / "timed").mkdir(parents=True)
    for step, minutes in ((100, 3.0), (200, 5.0)):
        p = run / "checkpoints" / "timed" / f"step_{step:06d}.ckpt"
        p.write_bytes(b"")
        os.utime(p, (start + 60 * minutes, start + 60 * minutes))
    out = tmp_path / "iou.png"
    r = subprocess.run([sys.executable, "scripts/plot_mask_iou.py", "--out", str(out), f"a={run}"], capture_output=True, text=True,
                       cwd=Path(__file__).resolve().parents[1])
    assert r.returncode == 0, r.stderr[-2000:]
    assert out.stat().st_size > 0
    # 1 minute start + 50 steps per minute: step 99 at 2.98 min, 1 step every 1.2 s (compared as numbers, not digits).
    import re

    rate = float(re.search(r"a: ([\d.]+) steps/s", r.stdout).group(1))
    points = [(int(st), float(mi), float(v)) for st, mi, v in re.findall(r"step (\d+) ([\d.]+) min ([\d.]+)", r.stdout)]
    assert rate == pytest.approx(50 / 60, abs=0.006)
    assert [p[0] for p in points] == [99, 199]
    assert points[0][1:] == pytest.approx((2.98, 0.4), abs=0.051) and points[1][1:] == pytest.approx((4.98, 0.6), abs=0.051)


def test_plot_mask_iou_losses_panel(tmp_path):
    """--losses: the training mask loss as a running mean, beside the validation's."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("plot_mask_iou", Path(__file__).resolve().parents[1] / "scripts" / "plot_mask_iou.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    run = tmp_path / "run"
    (run / "csv" / "version_0").mkdir(parents=True)
    rows = "epoch,step,train/loss_mask,val/loss_mask\n0,1,1.0,\n0,2,0.5,\n0,3,0.0,\n0,3,,0.7\n"
    (run / "csv" / "version_0" / "metrics.csv").write_text(rows)
    train, val = mod.mask_losses(run, window=2)
    assert [s for s, _ in train] == [1, 2, 3]
    assert [v for _, v in train] == pytest.approx([1.0, 0.75, 0.25])
    assert val == [(3, pytest.approx(0.7))]


def test_predict_reads_a_16_bit_photo_as_its_8_bit_twin(tmp_path):
    """A mono camera's 16-bit PNG is read at its own bit depth, not clipped to a white frame by PIL's convert."""
    import numpy as np
    from PIL import Image

    from kspecpose.cli.predict import PredictError, read_image

    rng = np.random.default_rng(0)
    gray8 = rng.integers(0, 256, (24, 32)).astype(np.uint8)
    Image.fromarray(gray8).save(tmp_path / "g8.png")
    Image.fromarray(gray8.astype(np.uint16) * 257).save(tmp_path / "g16.png")
    Image.fromarray(gray8.astype(np.uint16) * 16).save(tmp_path / "g12.png")  # 12 bits, low bits first
    want = read_image(str(tmp_path / "g8.png"))
    assert want.shape == (24, 32, 3) and (want[..., 0] == gray8).all()
    for name in ("g16.png", "g12.png"):
        got = read_image(str(tmp_path / name))
        assert got.dtype == np.uint8 and np.abs(got.astype(int) - want.astype(int)).max() <= 1, name
    with pytest.raises(PredictError, match="not found"):
        read_image(str(tmp_path / "missing.png"))


@pytest.mark.parametrize("override, message", [("mode=[a", "no viable alternative"), ("no_such_key=3", "no_such_key")])
def test_a_bad_override_is_one_line(override, message, capsys):
    from kspecpose.cli.main import main

    assert main(["evaluate", override]) == 2
    err = capsys.readouterr().err
    assert err.startswith("kspecpose evaluate: ") and message in err and "Traceback" not in err


def test_predict_messages_for_a_bad_image_id_and_no_rough_net(tmp_path, capsys):
    """`--K FILE:abc` names --K; without rough.ckpt the message points at the training-free path."""
    from kspecpose.cli.predict import main as predict

    img = tmp_path / "good.png"
    Image.fromarray((np.random.default_rng(0).random((96, 128, 3)) * 255).astype(np.uint8)).save(img)
    cam = tmp_path / "scene_camera.json"
    cam.write_text(json.dumps({"0": {"cam_K": [600.0, 0.0, 64.0, 0.0, 600.0, 48.0, 0.0, 0.0, 1.0], "depth_scale": 1.0}}))
    assert predict([str(img), "--K", f"{cam}:abc", "--checkpoint-dir", str(tmp_path)]) == 2
    assert "--K: expected FILE.json:IM_ID" in capsys.readouterr().err
    assert predict([str(img), "--K", f"{cam}:0", "--box", "10,10,40,40", "--obj-id", "3", "--checkpoint-dir", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "rough.ckpt not found" in err and "--rough template" in err
    assert predict([str(img), "--K", f"{cam}:0", "--units", "in", "--checkpoint-dir", str(tmp_path)]) == 2
    assert "--units: applies to the mesh files" in capsys.readouterr().err


def test_ctrl_c_is_one_line_that_says_how_to_resume(monkeypatch, capsys):
    import kspecpose.cli.evaluate as evaluate_cli
    from kspecpose.cli.main import main

    def stop(argv):
        raise KeyboardInterrupt

    monkeypatch.setattr(evaluate_cli, "main", stop)
    monkeypatch.delenv("KSPECPOSE_DEBUG", raising=False)
    assert main(["evaluate", "mode=template"]) == 130
    err = capsys.readouterr().err
    assert err.strip() == "kspecpose evaluate: stopped (the same command again resumes where it stopped)"
