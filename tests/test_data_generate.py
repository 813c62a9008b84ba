"""Synthetic BOP generator: exact annotations, reproducibility, atomic resume after a kill, CLI."""

from __future__ import annotations

import filecmp
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from kspecpose.data.bop import BopDataset, BopFormatError, load_scene_gt_info, mask_bbox_xywh, read_mask
from kspecpose.data.generate import MANIFEST, generate_dataset
from kspecpose.render import Renderer

W, H = 128, 96
OBJECTS = ["pulley", "nut"]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("synth")
    res = generate_dataset(root, OBJECTS, num_scenes=2, images_per_scene=2, params={"width": W, "height": H}, image_format="png", progress=False)
    assert res.generated == 2 and res.images == 4 and res.images_per_second > 0
    return root


def test_layout_is_bop(tiny):
    assert sorted(p.name for p in (tiny / "models").iterdir()) == ["kspecpose_model_names.json", "models_info.json", "obj_000001.ply", "obj_000003.ply"]
    for s in ("000000", "000001"):
        d = tiny / "train" / s
        assert sorted(p.name for p in d.iterdir()) == ["depth", "mask", "mask_visib", "rgb", "scene_camera.json", "scene_gt.json", "scene_gt_info.json"]
        assert sorted(p.name for p in (d / "rgb").iterdir()) == ["000000.png", "000001.png"]
        n = len(load_scene_gt_info(d / "scene_gt_info.json")[0])
        assert sorted(p.name for p in (d / "mask_visib").iterdir())[:n] == [f"000000_{g:06d}.png" for g in range(n)]
    assert not [p for p in (tiny / "train").iterdir() if p.name.startswith(".")]  # no temp folders left


def test_masks_equal_fresh_render_and_info_consistent(tiny):
    ds = BopDataset(tiny, "train", load_depth=True, load_masks=True)
    assert len(ds) == 4
    models = ds.models
    assert sorted(models) == [1, 3] and models[3].symmetries["symmetries_discrete"]
    assert models[1].name == "pulley" and models[3].name == "nut"
    renderer = Renderer(H, W, backend="gl")
    seen_occlusion = False
    for i in range(len(ds)):
        s = ds[i]
        assert s.image.shape == (3, H, W) and s.num_instances >= 2
        fresh = renderer.render(models, s.obj_ids, s.R, s.t, s.K, edges=False)
        assert torch.equal(fresh.mask[:, 0], s.masks), f"image {i}: stored mask differs from a fresh render at the GT pose"
        info = load_scene_gt_info(ds.scene_dir(s.scene_id) / "scene_gt_info.json")[s.im_id]
        for g, row in enumerate(info):
            mv, m = s.masks_visib[g].numpy(), s.masks[g].numpy()
            assert not (mv & ~m).any(), "visible mask outside the silhouette"
            assert row["px_count_visib"] == mv.sum()
            assert row["px_count_all"] >= m.sum()
            assert row["visib_fract"] == pytest.approx(row["px_count_visib"] / max(row["px_count_all"], 1), abs=1e-6)
            if row["px_count_visib"] > 0:
                assert list(row["bbox_visib"]) == mask_bbox_xywh(mv)
                bo, bv = row["bbox_obj"], row["bbox_visib"]
                assert bo[0] <= bv[0] and bo[1] <= bv[1] and bo[0] + bo[2] >= bv[0] + bv[2] and bo[1] + bo[3] >= bv[1] + bv[3]
                if row["px_count_all"] == m.sum():  # not truncated: the box is the silhouette's
                    assert list(bo) == mask_bbox_xywh(m)
            else:
                assert list(row["bbox_visib"]) == [-1, -1, -1, -1] and row["visib_fract"] == 0.0
            seen_occlusion |= 0 < row["visib_fract"] < 0.999
        # Depth is the frontmost surface: where an instance is visible it equals that instance's render.
        vis_any = s.masks_visib.any(0)
        assert bool((s.depth[0][vis_any] > 0).all())
        for g in range(s.num_instances):
            mv = s.masks_visib[g]
            if mv.any():
                assert torch.allclose(s.depth[0][mv], fresh.depth[g, 0][mv], atol=0.051)
    assert seen_occlusion, "no partially occluded instance in the tiny dataset"


def test_corrupt_generated_json_names_file_and_key(tiny, tmp_path):
    import shutil

    root = tmp_path / "copy"
    shutil.copytree(tiny, root)
    p = root / "train" / "000001" / "scene_gt_info.json"
    p.write_text(p.read_text().replace('"visib_fract"', '"visib_frac"', 1))
    ds = BopDataset(root, "train")
    with pytest.raises(BopFormatError, match=re.escape(str(p)) + r": key \['0'\]\[0\]\['visib_fract'\]: missing"):
        ds[2]


def test_resume_refuses_other_settings(tiny):
    with pytest.raises(ValueError, match="images_per_scene differ"):
        generate_dataset(tiny, OBJECTS, num_scenes=3, images_per_scene=3, params={"width": W, "height": H}, image_format="png", progress=False)
    # Same settings: nothing to do for the existing scenes.
    res = generate_dataset(tiny, OBJECTS, num_scenes=2, images_per_scene=2, params={"width": W, "height": H}, image_format="png", progress=False)
    assert res.generated == 0 and res.skipped == 2


def _cli_args(out: Path, n: int) -> list[str]:
    return [f"output_dir={out}", f"num_scenes={n}", "images_per_scene=1", "width=64", "height=48", "objects=[nut,pulley]", "progress=false", "image_format=jpg"]


def _cli_code(out: Path, n: int) -> str:
    return f"import sys; from kspecpose.cli.generate import main; sys.exit(main({_cli_args(out, n)!r}))"


def _complete_scenes(split: Path) -> list[str]:
    return sorted(p.name for p in split.iterdir() if p.is_dir() and p.name.isdigit())


def test_kill_and_resume_gives_identical_scenes(tmp_path):
    n = 8
    ref, run = tmp_path / "ref", tmp_path / "run"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-c", _cli_code(run, n)], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.time() + 120
        while time.time() < deadline and proc.poll() is None:
            if (run / "train").is_dir() and _complete_scenes(run / "train"):
                break
            time.sleep(0.01)
        assert proc.poll() is None, f"generator ended before it could be killed: {proc.stderr.read().decode()[-2000:]}"
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
    split = run / "train"
    done = _complete_scenes(split)
    assert 1 <= len(done) < n, f"expected a partial run, got {len(done)} of {n} scenes"
    for s in done:  # every scene folder that exists is complete
        assert (split / s / "scene_gt_info.json").is_file() and len(list((split / s / "rgb").iterdir())) == 1
    mtimes = {s: (split / s / "scene_gt.json").stat().st_mtime_ns for s in done}

    from kspecpose.cli.generate import main

    assert main(_cli_args(run, n)) == 0
    assert _complete_scenes(split) == [f"{s:06d}" for s in range(n)]
    assert not [p for p in split.iterdir() if p.name.startswith(".")]
    assert all((split / s / "scene_gt.json").stat().st_mtime_ns == t for s, t in mtimes.items()), "complete scenes were rewritten"

    assert main(_cli_args(ref, n)) == 0
    cmp = filecmp.dircmp(ref / "train", split)
    assert not cmp.left_only and not cmp.right_only
    for s in range(n):
        for sub in ("rgb", "depth", "mask", "mask_visib", "."):
            a, b = ref / "train" / f"{s:06d}" / sub, split / f"{s:06d}" / sub
            names = sorted(p.name for p in a.iterdir() if p.is_file())
            match, mismatch, errors = filecmp.cmpfiles(a, b, names, shallow=False)
            assert not mismatch and not errors, f"scene {s}/{sub}: {mismatch or errors} differ between the killed+resumed and the reference run"


def test_parallel_workers_match_serial(tmp_path):
    common = dict(objects=OBJECTS, num_scenes=3, images_per_scene=1, params={"width": 64, "height": 48}, image_format="png", progress=False)
    generate_dataset(tmp_path / "serial", **common)
    generate_dataset(tmp_path / "par", num_workers=2, **common)
    for s in range(3):
        for f in ("scene_gt.json", "scene_gt_info.json", "rgb/000000.png", "mask_visib/000000_000000.png"):
            assert filecmp.cmp(tmp_path / "serial" / "train" / f"{s:06d}" / f, tmp_path / "par" / "train" / f"{s:06d}" / f, shallow=False), f
    assert (tmp_path / "par" / MANIFEST).is_file()
    assert read_mask(tmp_path / "par" / "train" / "000000" / "mask" / "000000_000000.png").shape == (48, 64)


def test_working_range_of_a_generated_split(tiny, tmp_path):
    from omegaconf import OmegaConf

    from kspecpose.cli.evaluate import _template_settings
    from kspecpose.data import generated_working_range
    from kspecpose.data.scenes import SceneParams

    root, split = tiny, "train"
    lo, hi = SceneParams().distance_range
    got = generated_working_range(root, split)
    assert got is not None and abs(got[0] - lo / 1.5) < 1e-6 and abs(got[1] - hi * 1.5) < 1e-6
    # The split's parts all lie inside it (the rule is wide enough for what the generator places).
    ds = BopDataset(root, split)
    z = torch.cat([ds[i].t[:, 2] for i in range(len(ds))])
    assert bool(((z > got[0]) & (z < got[1])).all()), z.tolist()
    assert generated_working_range(root, "no_such_split") is None and generated_working_range(tmp_path, split) is None
    with pytest.raises(ValueError, match="margin"):
        generated_working_range(root, split, margin=1.0)
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / MANIFEST).write_text('{"test": {"scene_params": {"distance_range": [600, 200]}}}')
    with pytest.raises(ValueError, match=r"kspecpose_generate.json.*distance_range"):
        generated_working_range(bad, "test")
    # kspecpose evaluate resolves "auto" from the split it scores, and leaves a stated range as it is.
    cfg = OmegaConf.create({"data_root": str(root), "split": split, "template": {"verify": {"working_range": "auto"}}})
    assert _template_settings(cfg)["verify"]["working_range"] == pytest.approx(list(got))
    cfg.split = "no_such_split"
    assert _template_settings(cfg)["verify"]["working_range"] is None
    cfg.template.verify.working_range = [100.0, 700.0]
    assert _template_settings(cfg)["verify"]["working_range"] == [100.0, 700.0]
