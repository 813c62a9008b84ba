"""Data paths fail loudly on wrong input: issue 17 items 5, 6, 7 and issue 14's user mesh in metres."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest
import torch
import trimesh

from kspecpose.data.bop import BopDataset, load_bop_models, load_models_info, resolve_obj_ids
from kspecpose.data.generate import generate_dataset
from kspecpose.data.scenes import SceneParams, resolve_models, sample_layout, stable_poses
from kspecpose.objects import ObjectModel, ObjectModelError

W, H = 64, 48
TINY = {"width": W, "height": H, "num_objects": [1, 2], "num_distractors": [0, 0]}


def _mesh_file(path, radius=12.0, scale=1.0):
    m = trimesh.creation.cylinder(radius=radius, height=8.0, sections=16)
    m.apply_scale(scale)
    m.export(path)
    return path


def test_resume_with_another_mesh_under_the_same_id_is_refused(tmp_path):
    """Item 5: before, only the id set was compared, so a changed part resumed into the old dataset."""
    part = _mesh_file(tmp_path / "part.obj")
    out = tmp_path / "ds"
    generate_dataset(out, [str(part)], num_scenes=1, images_per_scene=1, params=TINY, progress=False, backend="torch")
    generate_dataset(out, [str(part)], num_scenes=2, images_per_scene=1, params=TINY, progress=False, backend="torch")  # same mesh resumes
    _mesh_file(part, radius=13.0)
    with pytest.raises(ValueError, match=r"meshes differ .* objects 6 \('part' from .*part\.obj: mesh [0-9a-f]{12}, the dataset's [0-9a-f]{12}\)"):
        generate_dataset(out, [str(part)], num_scenes=3, images_per_scene=1, params=TINY, progress=False, backend="torch")
    assert not (out / "train" / "000002").exists()


def test_user_mesh_in_metres_is_read_as_metres(tmp_path, caplog):
    """Issue 14: the paper's pulley OBJ is in metres; it used to give diameter 0.0335 and invisible instances."""
    part = _mesh_file(tmp_path / "pulley_m.obj", scale=0.001)
    with caplog.at_level(logging.WARNING):
        (m,) = resolve_models([str(part)]).values()
    assert m.diameter == pytest.approx(float(np.hypot(24.0, 8.0)), rel=1e-3)
    assert "pulley_m.obj" in caplog.text and "metres" in caplog.text
    out = tmp_path / "ds"
    res = generate_dataset(out, [str(part)], num_scenes=1, images_per_scene=2, params=TINY, progress=False, backend="torch")
    assert load_models_info(out / "models" / "models_info.json")[6]["diameter"] == pytest.approx(m.diameter, rel=1e-3)
    assert res.instances > 0 and res.invisible < res.instances


def test_metres_mesh_in_a_bop_models_folder_names_the_file(tmp_path):
    """Issue 14: a BOP models folder is mm by format; a mesh in metres there is an error naming the file and its extent."""
    d = tmp_path / "models"
    d.mkdir()
    _mesh_file(d / "obj_000001.ply", scale=0.001)
    (d / "models_info.json").write_text(json.dumps({"1": {"diameter": 0.0253}}))
    with pytest.raises(ObjectModelError, match=r"obj_000001\.ply: extent 0\.024 x 0\.024 x 0\.008 .*looks like metres"):
        load_bop_models(d)
    # A mesh in mm whose models_info disagrees (a metres models_info, or the wrong file) is refused too.
    _mesh_file(d / "obj_000001.ply")
    with pytest.raises(ObjectModelError, match=r"obj_000001\.ply: diameter 25\.29.*says 0\.0253 mm"):
        load_bop_models(d)


def test_invisible_generated_instances_are_reported(tmp_path, caplog):
    """Issue 14: a part too small to cover a pixel makes a training set of invisible instances; say so."""
    speck = ObjectModel.from_trimesh(trimesh.creation.box((0.03, 0.03, 0.03)), obj_id=6, name="speck")
    with caplog.at_level(logging.WARNING):
        res = generate_dataset(tmp_path, {6: speck}, num_scenes=1, images_per_scene=2, params=TINY, progress=False, backend="torch")
    assert res.instances > 0 and res.invisible == res.instances
    assert f"{res.invisible} of {res.instances} generated instances have no visible pixel" in caplog.text


def test_names_resolve_against_the_datasets_own_models(tmp_path):
    """Item 6: on a dataset without kspecpose names (T-LESS), 'nut' used to select object 3."""
    generate_dataset(tmp_path, ["pulley", "nut"], num_scenes=1, images_per_scene=1, params=TINY, progress=False, backend="torch")
    mdir = tmp_path / "models"
    assert resolve_obj_ids(["nut", 1], mdir) == [3, 1]
    (mdir / "kspecpose_model_names.json").unlink()
    with pytest.raises(ValueError, match=r"'nut' is not a model of .*no kspecpose_model_names\.json.*obj_000003"):
        resolve_obj_ids(["nut"], mdir)
    assert resolve_obj_ids(["obj_000003", "1"], mdir) == [3, 1]
    from kspecpose.data.datamodules import PoseDataModule

    with pytest.raises(ValueError, match="'nut' is not a model"):
        PoseDataModule("rough", source="bop", root=str(tmp_path), objects=["nut"])


def test_evaluate_cli_resolves_names_against_the_dataset(tmp_path, capsys):
    from kspecpose.cli.main import main

    generate_dataset(tmp_path, ["pulley"], num_scenes=1, images_per_scene=1, params=TINY, progress=False, backend="torch")
    rc = main(["evaluate", "mode=edge_align", f"data_root={tmp_path}", "split=train", "objects=[nut]", f"output_dir={tmp_path / 'ev'}"])
    assert rc == 2 and "'nut' is not a model" in capsys.readouterr().err


def test_stable_pose_failure_draws_any_rotation(monkeypatch, caplog):
    """Item 7: the comment said 'any rotation' but the fallback was the identity (every part upright)."""
    from kspecpose.data import scenes

    def broken(*a, **k):
        raise ValueError("not watertight")

    monkeypatch.setattr(scenes.trimesh.poses, "compute_stable_poses", broken)
    monkeypatch.setattr(scenes, "_STABLE_POSES", {})
    m = ObjectModel.from_trimesh(trimesh.creation.box((10.0, 20.0, 30.0)), obj_id=6, name="brick")
    with caplog.at_level(logging.WARNING):
        R, p = stable_poses(m)
    assert R.shape == (0, 3, 3) and p.shape == (0,) and "brick: no stable poses" in caplog.text
    params = SceneParams(num_objects=(5, 5), num_distractors=(0, 0), stable_pose_prob=1.0)
    layout = sample_layout({6: m}, {}, np.random.default_rng(0), params)
    # Upright-only placements keep the z axis vertical; random rotations do not.
    assert (np.abs(layout.R_w[:, 2, 2]) < 0.99).any()


def test_instance_picker_never_lowers_min_visib_fract():
    """Item 7: an image with no instance at min_visib_fract used to hand out a 1 %-visible one."""
    from kspecpose.data.bop import SceneImage
    from kspecpose.data.samples import _pick_instance

    scene = SceneImage(
        image=torch.zeros(3, 8, 8), K=torch.eye(3), obj_ids=torch.tensor([3, 3]), R=torch.eye(3).expand(2, 3, 3), t=torch.zeros(2, 3),
        visib_fract=torch.tensor([0.01, 0.0]),
    )
    rng = np.random.default_rng(0)
    assert _pick_instance(scene, rng, 0.3, {3}) is None
    scene.visib_fract = torch.tensor([0.01, 0.5])
    assert _pick_instance(scene, rng, 0.3, {3}) == 1


def test_bop_training_split_without_scene_gt_is_refused(tmp_path):
    """Item 2 for training: data=bop on a split without scene_gt.json used to give an empty training set."""
    from kspecpose.data.bop import BopFormatError
    from kspecpose.data.datamodules import PoseDataModule

    generate_dataset(tmp_path, ["nut"], num_scenes=1, images_per_scene=1, params=TINY, progress=False, backend="torch")
    (tmp_path / "train" / "000000" / "scene_gt.json").unlink()
    assert BopDataset(tmp_path, "train")[0].num_instances == 0
    dm = PoseDataModule("rough", source="bop", root=str(tmp_path), objects=["nut"], crop_size=32, num_val=0)
    with pytest.raises(BopFormatError, match=r"scene_gt\.json not found"):
        dm.setup()
