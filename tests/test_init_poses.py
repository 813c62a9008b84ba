"""The refiner's training starts: measured pose errors, the mixture, and their use by the datasets."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from kornia.geometry.conversions import axis_angle_to_rotation_matrix

from kspecpose.data import InitMixture, PoseDataModule, PoseErrorSamples, RefinePoseDataset, SyntheticScenes, resolve_models
from kspecpose.data.init_poses import load_init_errors, shipped_init_errors


def _angle_deg(R1: torch.Tensor, R2: torch.Tensor) -> torch.Tensor:
    tr = (R1.transpose(-1, -2) @ R2).diagonal(dim1=-2, dim2=-1).sum(-1)
    return torch.rad2deg(torch.arccos(((tr - 1) / 2).clamp(-1, 1)))


def test_measured_errors_reapply_at_another_pose_and_distance():
    torch.manual_seed(0)
    rv = torch.tensor([[0.0, 0.0, 0.3], [0.1, -0.2, 0.0]])
    dR = axis_angle_to_rotation_matrix(rv)
    R_gt = axis_angle_to_rotation_matrix(torch.tensor([[0.5, 0.1, -0.3], [1.0, 2.0, 0.5]]))
    t_gt = torch.tensor([[10.0, -5.0, 400.0], [0.0, 20.0, 800.0]])
    e = PoseErrorSamples.measure(dR @ R_gt, t_gt + torch.tensor([[4.0, 0.0, 8.0], [0.0, -8.0, 16.0]]), R_gt, t_gt)
    assert torch.allclose(e.rotvec, rv, atol=1e-5)
    assert torch.allclose(e.t_rel, torch.tensor([[0.01, 0.0, 0.02], [0.0, -0.01, 0.02]]), atol=1e-6)
    # One error to draw from: the start is exactly that error, applied at a new pose and half the distance.
    one = PoseErrorSamples(e.rotvec[:1], e.t_rel[:1])
    R = torch.eye(3)[None]
    R0, t0 = one.sample(R, torch.tensor([[0.0, 0.0, 200.0]]), np.random.default_rng(1))
    assert torch.allclose(R0, dR[:1], atol=1e-5)
    assert torch.allclose(t0, torch.tensor([[2.0, 0.0, 204.0]]), atol=1e-4)


def test_error_samples_round_trip_and_bad_files(tmp_path):
    e = PoseErrorSamples(torch.rand(5, 3) * 0.1, torch.rand(5, 3) * 0.01, "unit test")
    p = e.save(tmp_path / "sub" / "err.json")
    back = PoseErrorSamples.load(p)
    assert back.source == "unit test" and torch.allclose(back.rotvec, e.rotvec) and torch.allclose(back.t_rel, e.t_rel)
    assert not list((tmp_path / "sub").glob("*.tmp"))
    with pytest.raises(FileNotFoundError, match="nope.json"):
        PoseErrorSamples.load(tmp_path / "nope.json")
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"rotvec": [[0, 0]], "t_rel": [[0, 0, 0]]}))
    with pytest.raises(ValueError, match="bad.json"):
        PoseErrorSamples.load(bad)
    nan = tmp_path / "nan.json"
    nan.write_text(json.dumps({"rotvec": [[0, 0, float("nan")]], "t_rel": [[0, 0, 0]]}))
    with pytest.raises(ValueError, match="nan.json"):
        PoseErrorSamples.load(nan)


def test_shipped_template_errors_load():
    e = load_init_errors("template")
    assert shipped_init_errors("template").is_file() and len(e) >= 50
    # The training-free path finds the part: its translation errors are mostly under 2 % of the depth (its rotation
    # errors are often a near-symmetric twin, tens of degrees, and are kept: they are the starts the refiner gets).
    assert float(e.t_rel.norm(dim=1).median()) < 0.02 and "calib" in e.source


def test_mixture_checks():
    assert InitMixture(paper=0.0, small=1.0).kinds() == ("small",)
    assert np.allclose(InitMixture(paper=1, measured=1, small=2).probabilities(), [0.25, 0.25, 0.5])
    with pytest.raises(Exception, match="weights"):
        InitMixture(paper=0.0)
    with pytest.raises(Exception, match="weights"):
        InitMixture(paper=-1.0, small=2.0)


@pytest.fixture(scope="module")
def scenes():
    models = resolve_models(["pulley", "nut"])
    return models, SyntheticScenes(models, 3, seed=5, params={"width": 96, "height": 72})


def test_dataset_starts_follow_the_mixture(scenes):
    models, source = scenes
    paper = RefinePoseDataset(source, models, crop_size=32, render_backend="torch")
    same = RefinePoseDataset(source, models, crop_size=32, render_backend="torch", init_mixture=InitMixture())
    # The paper's protocol alone draws what it always drew.
    assert torch.equal(paper[0].R_init, same[0].R_init) and torch.equal(paper[0].t_init, same[0].t_init)
    small = RefinePoseDataset(source, models, crop_size=32, render_backend="torch", init_mixture=InitMixture(paper=0, small=1))
    for i in range(3):
        b = small[i]
        assert float(_angle_deg(b.R_init, b.R)[0]) < 10.0  # 0.02 rad sigma: 5 sigma is under 6 deg
        assert float((b.t_init - b.t).abs().max()) < 30.0
    with pytest.raises(Exception, match="init_errors"):
        RefinePoseDataset(source, models, init_mixture=InitMixture(paper=0, measured=1))
    err = PoseErrorSamples(torch.tensor([[0.0, 0.0, 0.5]]), torch.tensor([[0.0, 0.0, 0.01]]))
    measured = RefinePoseDataset(
        source, models, crop_size=32, render_backend="torch", init_mixture=InitMixture(paper=0, measured=1), init_errors=err
    )
    b = measured[1]
    assert float(_angle_deg(b.R_init, b.R)[0]) == pytest.approx(np.degrees(0.5), abs=0.01)
    assert float(b.t_init[0, 2] / b.t[0, 2]) == pytest.approx(1.01, abs=1e-5)


def test_datamodule_mixture_is_for_training_only():
    kw = dict(objects=["nut"], num_train=2, num_val=2, num_test=2, crop_size=32, image_size=(72, 96), render_backend="torch")
    dm = PoseDataModule("refine", init_mixture={"paper": 0.0, "measured": 1.0}, init_errors="template", **kw)
    dm.setup("fit")
    train, val = dm.datasets["train"], dm.datasets["val"]

    def base(ds):
        return getattr(ds, "dataset", ds)

    assert base(train).init_mixture is not None and base(train).init_errors is not None
    assert base(val).init_mixture is None
    with pytest.raises(ValueError, match="init_errors"):
        PoseDataModule("refine", init_mixture={"measured": 1.0}, **kw)
