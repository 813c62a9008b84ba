"""BOP format I/O: validation errors name file and key; readers accept our, T-LESS and ITODD layouts."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh
from PIL import Image

from kspecpose.geometry import bop_bbox_to_box

from kspecpose.data.bop import (
    BopDataset,
    BopFormatError,
    load_models_info,
    load_scene_camera,
    load_scene_gt,
    load_scene_gt_info,
    mask_bbox_xywh,
    read_depth,
    read_image,
    read_image_uint8,
    save_json,
    scene_camera_entry,
    scene_gt_entry,
    write_depth,
)

K = [500.0, 0.0, 31.5, 0.0, 500.0, 23.5, 0.0, 0.0, 1.0]


def _write(path: Path, obj) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(obj if isinstance(obj, str) else json.dumps(obj))
    return path


def _fake_dataset(root: Path, split: str, image_dir: str = "rgb", ext: str = ".png", gray: bool = False, n_images: int = 2) -> None:
    """A tiny BOP dataset: one scene, one object (a box) at the image centre."""
    h, w = 48, 64
    models = root / "models"
    models.mkdir(parents=True, exist_ok=True)
    trimesh.creation.box(extents=(20, 20, 20)).export(models / "obj_000001.ply")
    save_json(models / "models_info.json", {1: {"diameter": 34.64, "symmetries_discrete": [np.eye(4).reshape(-1).tolist()]}})
    d = root / split / "000003"
    for sub in (image_dir, "depth", "mask", "mask_visib"):
        (d / sub).mkdir(parents=True, exist_ok=True)
    gt, cam, info = {}, {}, {}
    for im in range(n_images):
        arr = (np.random.default_rng(im).random((h, w) if gray else (h, w, 3)) * 255).astype(np.uint8)
        Image.fromarray(arr).save(d / image_dir / f"{im:06d}{ext}")
        write_depth(d / "depth" / f"{im:06d}.png", np.full((h, w), 300.0), 0.1)
        m = np.zeros((h, w), bool)
        m[10:20, 30:40] = True
        Image.fromarray(m.astype(np.uint8) * 255).save(d / "mask" / f"{im:06d}_000000.png")
        Image.fromarray(m.astype(np.uint8) * 255).save(d / "mask_visib" / f"{im:06d}_000000.png")
        gt[im] = [scene_gt_entry(1, np.eye(3), np.array([0.0, 0.0, 300.0]))]
        cam[im] = scene_camera_entry(np.array(K).reshape(3, 3), 0.1)
        info[im] = [{"bbox_obj": mask_bbox_xywh(m), "bbox_visib": mask_bbox_xywh(m), "px_count_all": 100,
                     "px_count_valid": 100, "px_count_visib": 100, "visib_fract": 1.0}]
    save_json(d / "scene_gt.json", gt)
    save_json(d / "scene_camera.json", cam)
    save_json(d / "scene_gt_info.json", info)


def test_bbox_convention_matches_bop_toolkit():
    m = np.zeros((6, 8), bool)
    m[2:5, 3:7] = True  # pixels x 3..6, y 2..4
    xywh = mask_bbox_xywh(m)
    assert xywh == [3, 2, 3, 2]  # bop_toolkit: w = x_max - x_min
    box = bop_bbox_to_box(torch.tensor([xywh], dtype=torch.float32))
    assert torch.allclose(box, torch.tensor([[2.5, 1.5, 6.5, 4.5]]))
    assert mask_bbox_xywh(np.zeros((3, 3), bool)) == [-1, -1, -1, -1]
    assert mask_bbox_xywh(m, offset=(-8, -6)) == [-5, -4, 3, 2]


@pytest.mark.parametrize(
    "content, expect",
    [
        ('{"0": [{"obj_id": 1, "cam_R_m2c": [1,0,0,0,1,0,0,0,1]}', "line 1"),  # truncated JSON
        ({"0": [{"obj_id": 1, "cam_R_m2c": [1, 0, 0, 0, 1, 0, 0, 0, 1]}]}, "['0'][0]['cam_t_m2c']: missing"),
        ({"0": [{"obj_id": 1, "cam_R_m2c": [1, 0, 0], "cam_t_m2c": [0, 0, 1]}]}, "['0'][0]['cam_R_m2c']: expected 9 numbers, got 3"),
        ({"0": [{"obj_id": "one", "cam_R_m2c": [1, 0, 0, 0, 1, 0, 0, 0, 1], "cam_t_m2c": [0, 0, 1]}]}, "['0'][0]['obj_id']: expected an integer"),
        ({"zero": []}, "['zero']: expected an integer id"),
        ({"0": {"obj_id": 1}}, "['0']: expected a JSON list"),
        ([1, 2], "expected a JSON object"),
    ],
)
def test_scene_gt_errors_name_file_and_key(tmp_path, content, expect):
    p = _write(tmp_path / "scene_gt.json", content)
    with pytest.raises(BopFormatError) as e:
        load_scene_gt(p)
    assert str(p) in str(e.value) and expect in str(e.value)


def test_other_json_errors(tmp_path):
    p = _write(tmp_path / "scene_camera.json", {"0": {"cam_K": K[:8], "depth_scale": 0.1}})
    with pytest.raises(BopFormatError, match=r"scene_camera.json: key \['0'\]\['cam_K'\]: expected 9 numbers, got 8"):
        load_scene_camera(p)
    p = _write(tmp_path / "scene_camera.json", {"0": {"cam_K": K, "depth_scale": -1}})
    with pytest.raises(BopFormatError, match=r"\['depth_scale'\]: must be > 0"):
        load_scene_camera(p)
    p = _write(tmp_path / "scene_gt_info.json", {"0": [{"bbox_obj": [0, 0, 1, 1], "bbox_visib": [0, 0, 1, 1], "px_count_all": 4, "px_count_visib": 2, "visib_fract": 2.0}]})
    with pytest.raises(BopFormatError, match=r"\['0'\]\[0\]\['visib_fract'\]: expected a fraction"):
        load_scene_gt_info(p)
    p = _write(tmp_path / "models_info.json", {"1": {"diameter": 10, "symmetries_continuous": [{"offset": [0, 0, 0]}]}})
    with pytest.raises(BopFormatError, match=r"\['1'\]\['symmetries_continuous'\]\[0\]\['axis'\]: missing"):
        load_models_info(p)
    with pytest.raises(BopFormatError, match="file not found"):
        load_scene_gt(tmp_path / "nope.json")


def test_json_round_trip_and_bop_style(tmp_path):
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    save_json(tmp_path / "scene_gt.json", {10: [scene_gt_entry(3, R, np.array([1.0, 2.0, 300.0]))], 2: []})
    text = (tmp_path / "scene_gt.json").read_text()
    assert text.index('"2"') < text.index('"10"')  # numeric key order, one key per line
    gt = load_scene_gt(tmp_path / "scene_gt.json")
    assert gt[2] == [] and gt[10][0]["obj_id"] == 3
    np.testing.assert_allclose(gt[10][0]["cam_R_m2c"], R)
    depth = np.array([[0.0, 123.4], [650.0, 6553.5]])
    write_depth(tmp_path / "d.png", depth, 0.1)
    np.testing.assert_allclose(read_depth(tmp_path / "d.png", 0.1), depth, atol=0.05)
    with pytest.raises(ValueError, match="does not fit uint16"):
        write_depth(tmp_path / "d.png", np.array([[7000.0]]), 0.1)


@pytest.mark.parametrize(
    "layout",
    [
        dict(split="train", image_dir="rgb", ext=".png"),  # ours / most BOP sets
        dict(split="test_primesense", image_dir="rgb", ext=".png", gray=False),  # T-LESS naming
        dict(split="train_pbr", image_dir="rgb", ext=".jpg"),  # PBR renders
        dict(split="test", image_dir="gray", ext=".tif", gray=True),  # ITODD
    ],
)
def test_bop_dataset_layouts(tmp_path, layout):
    _fake_dataset(tmp_path, **layout)
    ds = BopDataset(tmp_path, layout["split"], load_depth=True, load_masks=True)
    assert len(ds) == 2 and ds.scene_ids == [3]
    s = ds[1]
    assert s.image.shape == (3, 48, 64) and s.image.dtype == torch.float32 and float(s.image.max()) <= 1.0
    assert s.scene_id == 3 and s.im_id == 1
    assert s.obj_ids.tolist() == [1] and s.R.shape == (1, 3, 3) and s.t.shape == (1, 3)
    assert torch.allclose(s.depth, torch.full((1, 48, 64), 300.0))
    assert s.masks_visib.shape == (1, 48, 64) and s.masks_visib.dtype == torch.bool
    # The box hugs the mask pixels x 30..39, y 10..19.
    assert torch.allclose(s.bbox_visib, torch.tensor([[29.5, 9.5, 39.5, 19.5]]))
    assert ds.instances(0.5) == [(0, 0), (1, 0)]
    assert ds.instances(0.5, obj_ids=[2]) == []
    models = ds.models
    assert list(models) == [1] and abs(models[1].diameter - 34.64) < 0.1
    assert models[1].symmetries["symmetries_discrete"]
    if layout.get("gray"):
        assert torch.equal(s.image[0], s.image[1])
    # One instance's mask alone is the same as the loaded ones.
    assert torch.equal(ds.read_instance_mask(1, 0), s.masks_visib[0])
    assert torch.equal(ds.read_instance_mask(1, 0, visible=False), s.masks[0])
    with pytest.raises(IndexError, match="instance 1 out of range"):
        ds.read_instance_mask(1, 1)


def test_bop_dataset_errors(tmp_path):
    with pytest.raises(BopFormatError, match="split folder not found"):
        BopDataset(tmp_path, "train")
    _fake_dataset(tmp_path, "train")
    gt = tmp_path / "train" / "000003" / "scene_gt.json"
    gt.write_text(gt.read_text().replace('"obj_id": 1', '"obj_idx": 1', 1))
    ds = BopDataset(tmp_path, "train")
    with pytest.raises(BopFormatError, match=r"scene_gt.json: key \['0'\]\[0\]\['obj_id'\]: missing"):
        ds[0]
    (tmp_path / "train" / "000003" / "rgb" / "000001.png").unlink()
    gt.write_text(gt.read_text().replace('"obj_idx": 1', '"obj_id": 1', 1))
    ds = BopDataset(tmp_path, "train")
    with pytest.raises(BopFormatError, match="no image 000001"):
        ds[1]
    with pytest.raises(IndexError):
        ds[5]


@pytest.mark.parametrize(
    "pixels, expect",
    [
        (np.array([[0, 65535], [32768, 16384]], np.uint16), [[0, 255], [128, 64]]),  # a full 16-bit frame
        (np.array([[0, 4095], [2048, 1024]], np.uint16), [[0, 255], [128, 64]]),  # a 12-bit frame, low bits first
        (np.array([[0, 1023], [512, 256]], np.uint16), [[0, 255], [128, 64]]),  # 10 bits
        (np.array([[0, 255], [128, 64]], np.uint8), [[0, 255], [128, 64]]),
    ],
)
def test_read_image_scales_by_the_bits_in_use(tmp_path, pixels, expect):
    f = tmp_path / "frame.png"
    Image.fromarray(pixels).save(f)
    gray = read_image_uint8(f)
    assert gray.shape == (2, 2, 3) and gray.dtype == np.uint8
    assert np.abs(gray[..., 0].astype(int) - np.array(expect)).max() <= 1
    assert (gray[..., 0] == gray[..., 2]).all()
    assert np.allclose(read_image(f, bit_depth="auto")[..., 1], gray[..., 1] / 255.0, atol=1 / 255)
    if pixels.dtype == np.uint16:  # a dataset's frames are read alike, by 2^16 - 1
        assert np.allclose(read_image(f)[..., 0], pixels / 65535.0, atol=1e-6)


def test_read_image_names_the_file(tmp_path):
    f = tmp_path / "broken.png"
    f.write_bytes(b"not a png")
    with pytest.raises(ValueError, match="broken.png"):
        read_image_uint8(f)


def test_read_image_keeps_16_bit_colour_and_reads_palettes(tmp_path):
    """A 48-bit PNG is read at 16 bits (PIL alone would keep the high bytes); a palette PNG as its colours."""
    import cv2

    rgb = np.random.default_rng(0).integers(0, 4096, (6, 5, 3)).astype(np.uint16)  # a 12-bit colour frame
    f = tmp_path / "rgb48.png"
    cv2.imwrite(str(f), rgb[..., ::-1])  # OpenCV writes BGR
    assert np.allclose(read_image(f), rgb / 65535.0, atol=1e-6)  # a dataset's frame: by 2^16 - 1
    assert np.abs(read_image_uint8(f).astype(int) - np.round(rgb / 4095.0 * 255)).max() <= 1  # one photo: by its bits
    pal = Image.fromarray(np.random.default_rng(1).integers(0, 256, (6, 5, 3)).astype(np.uint8)).convert("P")
    pal.save(tmp_path / "pal.png")
    assert (read_image_uint8(tmp_path / "pal.png") == np.asarray(pal.convert("RGB"))).all()


def test_atomic_writes_get_the_mode_of_any_new_file(tmp_path):
    """Annotations written atomically are as readable as the images beside them (mkstemp alone makes them 0600)."""
    import os

    from kspecpose.atomic import atomic_write_text

    atomic_write_text(tmp_path / "scene_gt.json", "{}")
    (tmp_path / "plain.txt").write_text("x")
    assert (tmp_path / "scene_gt.json").stat().st_mode & 0o777 == (tmp_path / "plain.txt").stat().st_mode & 0o777
    assert os.access(tmp_path / "scene_gt.json", os.R_OK)
