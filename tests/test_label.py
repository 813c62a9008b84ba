"""`kspecpose board` / `kspecpose label` on synthetic photos of parts on a ChArUco board with known poses."""

import json
import math

import numpy as np
import pytest
import torch
from PIL import Image

from kspecpose.cli.main import main
from kspecpose.data.bop import BopDataset
from kspecpose.data.scenes import resolve_models
from kspecpose.label import (
    BoardError,
    BoardSpec,
    PartPoseError,
    estimate_board_pose,
    load_board,
    load_part_poses,
    part_aliases,
    part_on_board,
    parts_in_camera,
    write_board,
)
from kspecpose.label.synthetic import render_board_photos, part_resting_on_board
from kspecpose.render import Renderer

W, H = 640, 480
K = np.array([[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]])
SPEC = BoardSpec(7, 5, 30.0, 22.0, "DICT_5X5_100")
PARTS = ["housing", "pulley", "nut"]
# (distance mm, elevation deg, azimuth deg, roll deg); the last view is the hidden board.
VIEWS = [(380, 75, -90, 0), (400, 55, -60, 8), (360, 60, -125, -6), (420, 48, -80, 3), (390, 65, -105, 0), (380, 70, -90, 0)]
HIDDEN = 5


def _rot_deg(Ra, Rb):
    return math.degrees(math.acos(max(-1.0, min(1.0, (float(np.trace(Ra.T @ Rb)) - 1) / 2))))


def _check_mask(got, want, ious):
    """IoU >= 0.98 for masks of 1000 px or more; smaller ones (the 12 mm nut is ~200 px) may differ only on the
    truth's one-pixel boundary band, where a few hundredths of a pixel of pose error flip pixel centres."""
    from scipy.ndimage import binary_dilation, binary_erosion

    assert int(want.sum()) > 0
    if want.sum() >= 1000:
        ious.append(float((got & want).sum()) / float((got | want).sum()))
    else:
        band = binary_dilation(want) & ~binary_erosion(want)
        assert not ((got ^ want) & ~band).any()


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("label")
    models = resolve_models(PARTS)
    parts = [
        part_resting_on_board(models[2], 168.0, 108.0, yaw_deg=15.0),
        part_resting_on_board(models[1], 55.0, 45.0, yaw_deg=40.0),
        # Just behind the housing as the cameras see it: partly hidden in the lower views.
        part_resting_on_board(models[3], 160.0, 72.0, yaw_deg=10.0),
    ]
    photos = render_board_photos(SPEC, models, parts, K, W, H, VIEWS, hidden=[HIDDEN], seed=3)
    (root / "photos").mkdir()
    for i, im in enumerate(photos.images):
        Image.fromarray(im).save(root / "photos" / f"view_{i:02d}.png")
    board_yaml = write_board(SPEC, root / "board")
    names = {2: "housing", 1: "pulley", 3: "nut"}
    (root / "parts.json").write_text(json.dumps([p.to_json(names[p.obj_id]) for p in parts]))
    args = [f"images={root / 'photos'}", f"K=[{K[0, 0]},{K[1, 1]},{K[0, 2]},{K[1, 2]}]", f"board={board_yaml}", f"part_poses={root / 'parts.json'}", "progress=false"]
    return dict(root=root, models=models, parts=parts, photos=photos, board=board_yaml, args=args)


@pytest.fixture(scope="module")
def labelled(scene):
    out = scene["root"] / "out"
    assert main(["label", *scene["args"], f"parts=[{','.join(PARTS)}]", f"output_dir={out}"]) == 0
    return out


def test_board_files_and_yaml_round_trip(scene):
    d = scene["board"].parent
    assert load_board(scene["board"]) == SPEC
    png = Image.open(d / "board.png")
    # 300 dpi, 10 mm margins: the printed grid is 210 x 150 mm.
    assert abs(png.size[0] / 300 * 25.4 - 230) < 0.3 and abs(png.size[1] / 300 * 25.4 - 170) < 0.3
    assert (d / "board.pdf").read_bytes().startswith(b"%PDF")


def test_cli_board(tmp_path, capsys):
    assert main(["board", "squares_x=5", "squares_y=4", "square_mm=40", "marker_mm=30", "dictionary=DICT_4X4_50", "dpi=100", f"output_dir={tmp_path}"]) == 0
    assert load_board(tmp_path / "board.yaml") == BoardSpec(5, 4, 40.0, 30.0, "DICT_4X4_50")
    assert main(["board", "dictionary=DICT_NOPE", f"output_dir={tmp_path / 'x'}"]) == 2
    assert "dictionary" in capsys.readouterr().err and not (tmp_path / "x").exists()


def test_board_pose_accuracy(scene):
    ph = scene["photos"]
    for i in range(len(VIEWS)):
        bp = estimate_board_pose(ph.images[i], SPEC, K)
        if i == HIDDEN:
            assert not bp.found and bp.reason
            continue
        assert bp.found, bp.reason
        assert bp.rms_px < 0.5
        assert _rot_deg(bp.R, ph.R_b2c[i]) < 0.3
        assert np.abs(bp.t - ph.t_b2c[i]).max() < 1.0


def test_label_recovers_poses_and_masks(scene, labelled):
    ds = BopDataset(labelled, "test", load_masks=True)
    assert sorted(ds.models) == [1, 2, 3]
    ph, parts, models = scene["photos"], scene["parts"], scene["models"]
    assert len(ds) == len(VIEWS) - 1
    renderer = Renderer(H, W, backend="torch")
    ious, fractions = [], []
    for item in ds:
        v = item.im_id  # im_id = index of the photo in sorted order
        assert v != HIDDEN
        R_true, t_true = parts_in_camera(ph.R_b2c[v], ph.t_b2c[v], parts)
        assert item.obj_ids.tolist() == [p.obj_id for p in parts]
        for g in range(len(parts)):
            assert _rot_deg(item.R[g].double().numpy(), R_true[g]) < 1.0
            assert np.abs(item.t[g].double().numpy() - t_true[g]).max() < 2.0
        truth = renderer.render(models, item.obj_ids, torch.from_numpy(R_true), torch.from_numpy(t_true), torch.from_numpy(K), edges=False).mask[:, 0]
        scene_ids = renderer.render_scene(models, item.obj_ids, torch.from_numpy(R_true), torch.from_numpy(t_true), torch.from_numpy(K), edges=False).instance_ids[0, 0]
        for g in range(len(parts)):
            for got, want in ((item.masks[g], truth[g]), (item.masks_visib[g], scene_ids == g)):
                _check_mask(got.numpy(), want.numpy(), ious)
        assert torch.allclose(item.image, torch.from_numpy(ph.images[v]).permute(2, 0, 1).float() / 255, atol=1e-6)
        fractions += item.visib_fract.tolist()
    assert len(ious) >= 10 and min(ious) >= 0.98, ious
    assert min(fractions) < 0.9 and max(fractions) > 0.99  # the nut is partly hidden in some views


def test_label_lists_hidden_board_and_writes_contact_sheet(labelled):
    scene_dir = labelled / "test" / "000001"
    report = json.loads((scene_dir / "kspecpose_label.json").read_text())
    assert [s["file"] for s in report["skipped"]] == [f"view_{HIDDEN:02d}.png"]
    assert "no markers" in report["skipped"][0]["reason"]
    sheet = Image.open(scene_dir / "contact_sheet.jpg")
    assert sheet.size[0] >= 4 * 320 and sheet.size[1] >= 2 * 240
    assert not list((labelled / "test").glob(".*"))  # no partial folder left


def test_label_rerun_is_a_no_op_and_resumes(scene, labelled, tmp_path, capsys):
    import shutil

    assert main(["label", *scene["args"], f"output_dir={labelled}"]) == 0
    assert "already labelled" in capsys.readouterr().out
    # An interrupted run: its partial folder holds image 0 finished (record written last) and nothing else.
    scene_dir = labelled / "test" / "000001"
    out = tmp_path / "resume"
    partial = out / "test" / ".000001.partial"
    shutil.copytree(scene_dir / "rgb", partial / "rgb")
    shutil.copytree(scene_dir / "mask", partial / "mask")
    shutil.copytree(scene_dir / "mask_visib", partial / "mask_visib")
    (partial / "done").mkdir()
    record = {k: json.loads((scene_dir / f"{k}.json").read_text())["0"] for k in ("scene_gt", "scene_camera", "scene_gt_info")}
    (partial / "done" / "000000.json").write_text(json.dumps(record))
    (partial / "settings_key").write_text(json.loads((scene_dir / "kspecpose_label.json").read_text())["settings_key"])
    assert main(["label", *scene["args"], f"output_dir={out}"]) == 0
    assert "1 resumed" in capsys.readouterr().out
    assert not partial.exists()
    for k in ("scene_gt", "scene_camera", "scene_gt_info"):
        assert json.loads((out / "test" / "000001" / f"{k}.json").read_text()) == json.loads((scene_dir / f"{k}.json").read_text())


def test_label_refuses_to_overwrite_another_labelling(scene, labelled, tmp_path, capsys):
    moved = json.loads((scene["root"] / "parts.json").read_text())
    moved[0]["t"][0] += 5.0
    (tmp_path / "moved.json").write_text(json.dumps(moved))
    before = (labelled / "test" / "000001" / "scene_gt.json").read_text()
    args = [a for a in scene["args"] if not a.startswith("part_poses=")]
    assert main(["label", *args, f"part_poses={tmp_path / 'moved.json'}", f"output_dir={labelled}"]) == 2
    assert "already holds a labelling" in capsys.readouterr().err
    assert (labelled / "test" / "000001" / "scene_gt.json").read_text() == before


@pytest.mark.parametrize(
    "override, match",
    [
        ("K=[600,600,639.5,479.5]", "K: principal point"),
        ("board=BOARD4", "no ChArUco board"),
        ("board=BOARD86", "no ChArUco board"),
        ("parts=[housing,/nonexistent/part.ply]", "part.ply: mesh file not found"),
        ("part_poses=BADJSON", "invalid JSON"),
        ("images=EMPTY", "no images"),
    ],
)
def test_bad_input_is_one_line_and_writes_nothing(scene, tmp_path, capsys, override, match):
    other = BoardSpec(7, 5, 30.0, 22.0, "DICT_4X4_50")
    subs = {"BOARD4": str(write_board(other, tmp_path / "b4")), "BOARD86": str(write_board(BoardSpec(8, 6, 30.0, 22.0), tmp_path / "b86")), "BADJSON": str(tmp_path / "bad.json"), "EMPTY": str(tmp_path / "empty")}
    (tmp_path / "bad.json").write_text('[{"obj": "housing", "R": [1,0,0,0,1,0,0,0,1], "t": [0, 0, 0]},')
    (tmp_path / "empty").mkdir()
    for k, v in subs.items():
        override = override.replace(k, v)
    out = tmp_path / "out"
    args = [a for a in scene["args"] if a.split("=")[0] != override.split("=")[0]]
    assert main(["label", *args, override, f"output_dir={out}"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and match in err, err
    assert not out.exists()


def test_part_pose_file_errors(tmp_path):
    models = resolve_models(["nut"])
    aliases = part_aliases(["nut"], models)
    p = tmp_path / "p.json"
    p.write_text(json.dumps([{"obj": "shaft", "R": list(np.eye(3).reshape(9)), "t": [0, 0, 0]}]))
    with pytest.raises(PartPoseError, match=r"p.json: entry \[0\]\['obj'\]: part 'shaft'"):
        load_part_poses(p, aliases)
    p.write_text(json.dumps([{"obj": "nut", "R": [2, 0, 0, 0, 1, 0, 0, 0, 1], "t": [0, 0, 0]}]))
    with pytest.raises(PartPoseError, match="not a rotation"):
        load_part_poses(p, aliases)
    p.write_text(json.dumps([{"obj": 3, "R": list(np.eye(3).reshape(9)), "t": [1, 2, 3]}]))
    assert load_part_poses(p, aliases)[0].t.tolist() == [1.0, 2.0, 3.0]


def test_part_on_board_inverts_parts_in_camera():
    rng = np.random.default_rng(0)
    from kspecpose.data.scenes import random_rotation

    R_b, t_b = random_rotation(rng), rng.normal(size=3) * 100
    part = part_on_board(R_b, t_b, 4, random_rotation(rng), rng.normal(size=3) * 50)
    R, t = parts_in_camera(R_b, t_b, [part])
    back = part_on_board(R_b, t_b, 4, R[0], t[0])
    assert np.allclose(back.R, part.R) and np.allclose(back.t, part.t)


def test_board_spec_errors(tmp_path):
    with pytest.raises(BoardError, match="marker_mm"):
        BoardSpec(7, 5, 30.0, 31.0)
    with pytest.raises(BoardError, match="needs"):
        BoardSpec(20, 20, 30.0, 22.0, "DICT_4X4_50")
    (tmp_path / "board.yaml").write_text("squares_x: 7\nsquares: 5\n")
    with pytest.raises(BoardError, match=r"board.yaml: unknown keys \['squares'\]"):
        load_board(tmp_path)


def test_label_without_part_poses_aligns_in_one_photo_then_confirms(scene, labelled, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("KSPECPOSE_CACHE_DIR", str(tmp_path / "cache"))
    box = BopDataset(labelled, "test")[1].bbox_obj[0].tolist()  # the housing in photo 1
    out = tmp_path / "aligned"
    args = [a for a in scene["args"] if not a.startswith("part_poses=")] + [
        "parts=[housing]",
        f"align.boxes=[[{','.join(f'{b:.1f}' for b in box)}]]",
        "align.image=view_01.png",
        "align.templates.n_viewpoints=8",
        "align.templates.n_inplane=6",
        "align.templates.template_size=64",
        f"output_dir={out}",
    ]
    assert main(["label", *args]) == 0
    assert "align.confirm=true" in capsys.readouterr().out
    assert (out / "align" / "overlay.png").is_file() and not (out / "test").exists()
    aligned = load_part_poses(out / "align" / "part_poses.json", {"housing": 2})
    assert main(["label", *args, "align.confirm=true"]) == 0
    item = BopDataset(out, "test")[1]
    bp = estimate_board_pose(scene["photos"].images[1], SPEC, K)
    R, t = parts_in_camera(bp.R, bp.t, aligned)
    # Whatever the template match found is what every photo gets, through the board poses.
    assert np.allclose(item.R[0].numpy(), R[0], atol=1e-5) and np.allclose(item.t[0].numpy(), t[0], atol=1e-3)
    assert float(item.t[0, 2]) > 0


def test_load_photos_undistorts_with_dist(scene):
    from kspecpose.label import load_photos

    plain = load_photos(scene["root"] / "photos", K)
    warped = load_photos(scene["root"] / "photos", K, dist=[0.1, 0.0, 0.0, 0.0, 0.0])
    assert not plain[0].undistorted and warped[0].undistorted
    assert np.array_equal(plain[0].image, np.asarray(Image.open(plain[0].path)))
    assert np.abs(warped[0].image.astype(int) - plain[0].image.astype(int)).mean() > 1.0
