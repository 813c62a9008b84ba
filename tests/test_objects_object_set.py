"""Checkpoints carry the objects they were trained on and refuse others (issue 17 item 3); mesh fingerprints."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import pytorch_lightning as pl
import torch
import trimesh

from kspecpose.lit import DetectorModule, RefinerModule, RoughPoseModule
from kspecpose.models import RefineNet, RoughPoseNet
from kspecpose.models.detector import build_detector
from kspecpose.objects import ObjectModel, ObjectSetMismatchError, builtin, mesh_hash
from kspecpose.objects.object_set import OBJECT_SET_KEY
from kspecpose.pipeline import PoseEstimator


def _part(radius: float = 15.0, obj_id: int = 6, name: str = "puck") -> ObjectModel:
    m = ObjectModel.from_trimesh(trimesh.creation.cylinder(radius=radius, height=20.0, sections=24), obj_id=obj_id, name=name)
    m.symmetries = {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}
    return m


def _save(module: pl.LightningModule, path) -> None:
    """Through Lightning's own checkpointing, so the module's on_save_checkpoint runs as in training."""
    trainer = pl.Trainer(logger=False, enable_checkpointing=False, accelerator="cpu", enable_progress_bar=False, enable_model_summary=False)
    trainer.strategy.connect(module)
    trainer.save_checkpoint(path)


def _rough(objects) -> RoughPoseModule:
    return RoughPoseModule(RoughPoseNet("resnet18", crop_size=64), objects=objects, crop_size=64)


@pytest.fixture(scope="module")
def user_ckpt(tmp_path_factory):
    """A rough checkpoint trained on a user's part with id 6 (not a built-in)."""
    path = tmp_path_factory.mktemp("ckpt") / "rough.ckpt"
    _save(_rough({6: _part()}), path)
    return path


def test_checkpoint_records_names_ids_hashes_symmetries(user_ckpt):
    entry = torch.load(user_ckpt, map_location="cpu", weights_only=True)[OBJECT_SET_KEY]
    (rec,) = entry["objects"]
    assert rec["obj_id"] == 6 and rec["name"] == "puck" and rec["mesh_sha256"] == mesh_hash(_part())
    assert rec["symmetries"]["symmetries_continuous"][0]["axis"] == [0.0, 0.0, 1.0]


def test_user_part_checkpoint_without_objects_asks_for_them(user_ckpt):
    """Before: the five built-ins were assumed and every detection of id 6 was dropped ('poses': [])."""
    with pytest.raises(ObjectSetMismatchError, match=r"rough\.ckpt.*'puck'.*not a built-in part.*objects="):
        PoseEstimator.from_checkpoints(rough=user_ckpt, device="cpu")


def test_mismatched_objects_are_refused(user_ckpt):
    with pytest.raises(ObjectSetMismatchError, match=r"rough\.ckpt.*object 3 'nut'.*not among the trained objects"):
        PoseEstimator.from_checkpoints(rough=user_ckpt, objects=["nut"], device="cpu")
    other = _part(radius=16.0)
    with pytest.raises(ObjectSetMismatchError, match=rf"object 6: given .*{mesh_hash(other)[:12]}.*{mesh_hash(_part())[:12]}.*meshes differ"):
        PoseEstimator.from_checkpoints(rough=user_ckpt, objects={6: other}, device="cpu")
    flat = _part()
    flat.symmetries = {}
    with pytest.raises(ObjectSetMismatchError, match=r"symmetries differ .*0 discrete, 0 continuous given.*detect_symmetries"):
        PoseEstimator.from_checkpoints(rough=user_ckpt, objects={6: flat}, device="cpu")
    # Loading the module directly (or resuming training) refuses too.
    with pytest.raises(ObjectSetMismatchError, match="RoughPoseModule checkpoint"):
        RoughPoseModule.load_from_checkpoint(user_ckpt, objects={6: other})


def test_matching_objects_load(user_ckpt):
    est = PoseEstimator.from_checkpoints(rough=user_ckpt, objects={6: _part()}, device="cpu")
    assert sorted(est.objects) == [6]


def test_builtin_checkpoint_rebuilds_its_objects(tmp_path):
    nut = builtin("nut")
    path = tmp_path / "rough.ckpt"
    _save(_rough({3: nut}), path)
    est = PoseEstimator.from_checkpoints(rough=path, device="cpu")
    assert sorted(est.objects) == [3] and est.objects[3].name == "nut"


def test_detector_and_refiner_checkpoints_carry_the_set_too(tmp_path):
    part = _part()
    det = tmp_path / "detect.ckpt"
    _save(DetectorModule(build_detector(num_classes=7, min_size=64, max_size=96), objects={6: part}), det)
    ref = tmp_path / "refine.ckpt"
    _save(RefinerModule(RefineNet(width=0.125), objects={6: part}), ref)
    for p in (det, ref):
        assert [r["obj_id"] for r in torch.load(p, map_location="cpu", weights_only=True)[OBJECT_SET_KEY]["objects"]] == [6]
    with pytest.raises(ObjectSetMismatchError, match=r"detect\.ckpt"):
        PoseEstimator.from_checkpoints(detector=det, rough="template", objects=["nut"], device="cpu")
    with pytest.raises(ObjectSetMismatchError, match="RefinerModule checkpoint"):
        RefinerModule.load_from_checkpoint(ref, objects={6: _part(radius=16.0)})


def test_old_checkpoint_without_a_set_warns_and_assumes_builtins(tmp_path, caplog):
    path = tmp_path / "rough.ckpt"
    _save(_rough({3: builtin("nut")}), path)
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    del ckpt[OBJECT_SET_KEY]
    torch.save(ckpt, path)
    with caplog.at_level(logging.WARNING):
        est = PoseEstimator.from_checkpoints(rough=path, device="cpu")
    assert sorted(est.objects) == [1, 2, 3, 4, 5]
    assert "records no object set" in caplog.text


def test_mesh_hash_survives_a_ply_round_trip(tmp_path):
    """BOP PLY files store float32: the generator's copy of a part must hash like the part."""
    from kspecpose.data.bop import load_bop_models
    from kspecpose.data.generate import write_models

    models = {4: builtin("shaft"), 6: _part()}
    write_models(tmp_path / "models", models)
    loaded = load_bop_models(tmp_path / "models")
    assert {k: mesh_hash(m) for k, m in loaded.items()} == {k: mesh_hash(m) for k, m in models.items()}
    assert mesh_hash(_part()) != mesh_hash(_part(radius=15.001))


def test_rng_cloud_and_spiky_sphere_diameters_are_exact():
    """Item 7: the diameter feeds every ADD threshold; no subsampling of the hull, however large."""
    from scipy.spatial.distance import pdist

    from kspecpose.objects.model import bop_diameter

    rng = np.random.default_rng(0)
    cloud = rng.normal(size=(2000, 3)) * np.array([30.0, 10.0, 5.0])
    assert bop_diameter(cloud) == pytest.approx(float(pdist(cloud).max()), rel=1e-12)
    # 20000 points on a sphere (all on the hull) and two spikes: the old 4000-vertex sample missed a spike.
    v = rng.normal(size=(20000, 3))
    v = 50.0 * v / np.linalg.norm(v, axis=1, keepdims=True)
    v = np.concatenate([v, [[0.0, 0.0, 60.0], [0.0, 0.0, -61.0]]])
    assert bop_diameter(v) == pytest.approx(121.0, abs=1e-9)


def test_modules_take_names_and_refuse_a_mapping_of_paths():
    """A LightningModule's objects: {obj_id: ObjectModel} or built-in names / mesh files; {6: 'part.stl'} used to skip
    the checkpoint's object check."""
    from kspecpose.lit.object_tensors import as_object_models

    assert sorted(as_object_models(["nut", 4])) == [3, 4] and as_object_models(None) is None
    with pytest.raises(TypeError, match=r"got str 'part.stl' for obj_id 6"):
        as_object_models({6: "part.stl"})
    with pytest.raises(TypeError, match="obj_id 1"):
        as_object_models({1: "pulley"})
