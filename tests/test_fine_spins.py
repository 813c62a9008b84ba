"""Small spins of the answer about its near-symmetry axis after the last fine crop (``CascadeSettings.fine_spin_deg``)."""

import dataclasses
import math

import pytest
import torch

from kspecpose.coarse import CascadeSettings, TemplateCascade, TemplateMatcher, TemplateSettings, spin_poses
from kspecpose.coarse.clean_renders import shade_depth
from kspecpose.geometry import symmetry_transforms
from kspecpose.metrics import mssd
from kspecpose.objects import builtin
from kspecpose.render import Renderer

H = W = 256
F = 600.0
K = torch.tensor([[F, 0.0, 127.5], [0.0, F, 127.5], [0.0, 0.0, 1.0]])
TEMPLATES = TemplateSettings(32, 24, template_size=96, n_points=64)
CASCADE = CascadeSettings(n_templates=20, n_hypotheses=4, n_keep=2, spin_step_deg=30.0, coarse_crop=96, crop_sizes=(160, 256),
                          retry_below=0.0)


def rot_x(deg: float) -> torch.Tensor:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return torch.tensor([[[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]]])


@pytest.fixture(scope="module")
def housing(tmp_path_factory):
    model = builtin("housing")
    models = {model.obj_id: model}
    matcher = TemplateMatcher(models, TEMPLATES, cache_dir=tmp_path_factory.mktemp("templates"))
    # The flange towards the camera at 40 deg, about 150 px across: its four bolt holes show.
    R = rot_x(180.0 - 40.0)
    t = torch.tensor([[4.0, -3.0, F * model.diameter / 150.0]]) - R @ torch.as_tensor(model.center).float()
    out = Renderer(H, W).render([model], [model.obj_id], R, t, K[None])
    vv, uu = torch.nonzero(out.mask[0, 0], as_tuple=True)
    box = torch.tensor([[uu.min() - 0.5, vv.min() - 0.5, uu.max() + 0.5, vv.max() + 0.5]])
    img = shade_depth(out.depth, K[None]).expand(1, 3, H, W).clone()
    return model, models, matcher, img, box, R, t


def spin_error(model, R, t, R_gt, t_gt) -> float:
    sR, st = symmetry_transforms(model.symmetries, 1.0)
    pts = model.sample_points(400, seed=0)
    return float(mssd(R, t, R_gt.expand(len(R), 3, 3), t_gt.expand(len(R), 3), pts, sR, st).max()) / model.diameter


def test_a_pose_spun_off_its_bolt_holes_comes_back(housing):
    """The true pose spun 14 deg about the housing's axis (the holes off by more than their width, the outline the
    same): of it and its +-10 deg fine spins, aligned at the last crop, the verification picks the one on the holes."""
    model, models, matcher, img, box, R_gt, t_gt = housing
    cascade = TemplateCascade(models, matcher, CASCADE)
    axis, offset = cascade.near_axis(model.obj_id)
    R0, t0 = (x[:, 0] for x in spin_poses(R_gt, t_gt, axis, offset, torch.tensor([math.radians(14.0)])))
    assert spin_error(model, R0, t0, R_gt, t_gt) > 0.1  # MSSD counts the spin as wrong
    ids, owner = torch.tensor([model.obj_id]), torch.zeros(1, dtype=torch.long)
    view = cascade.verifier.view(img, K[None], box, exact=True)
    ver0 = cascade.verifier(view, owner, ids, R0, t0)
    spun = cascade._fine_spun(R0, t0, ver0, owner, ids, cascade.settings)
    assert spun is not None and len(spun[0]) == 2  # +-10 deg
    R1, t1 = cascade._align(cascade.fine[-1], img, K[None], box, ids, spun[1], spun[2], spun[0], exact=True)
    ver1 = cascade.verifier(view, spun[0], ids[spun[0]], R1, t1)
    best = int(ver1.raw.argmax())
    assert float(ver1.raw[best]) > float(ver0.raw[0])
    assert spin_error(model, R1[best : best + 1], t1[best : best + 1], R_gt, t_gt) < 0.05


def test_the_fine_spins_stage_replaces_the_answer_only_where_it_verifies_better(housing):
    """The whole cascade with and without the stage: the same search up to it, so the answer with it verifies at
    least as well, and the stage is reported with its pose."""
    model, models, matcher, img, box, R_gt, t_gt = housing
    ids = torch.tensor([model.obj_id])
    off = TemplateCascade(models, matcher, dataclasses.replace(CASCADE, fine_spin_deg=()))(img, K[None], box, ids, exact_boxes=True)
    on = TemplateCascade(models, matcher, CASCADE)(img, K[None], box, ids, exact_boxes=True)
    assert "fine_spins" not in off.stages and on.stages[-1] == "fine_spins"
    assert on.R_iters.shape[0] == len(on.stages) and len(on.stage_s) == len(on.stages)
    assert float(on.verification.raw[0]) >= float(off.verification.raw[0]) - 1e-6
    assert torch.isfinite(on.R).all() and torch.isfinite(on.t).all()
    assert spin_error(model, on.R, on.t, R_gt, t_gt) < 0.1


def test_a_part_without_a_near_symmetry_axis_gets_no_fine_spins(tmp_path):
    from conftest import bracket_model

    model = bracket_model()
    models = {model.obj_id: model}
    cascade = TemplateCascade(models, TemplateMatcher(models, TEMPLATES, cache_dir=tmp_path), CASCADE)
    assert cascade.near_axis(model.obj_id) is None
    R, t = torch.eye(3)[None], torch.tensor([[0.0, 0.0, 400.0]])
    ver = type("V", (), {"raw": torch.ones(1)})()
    assert cascade._fine_spun(R, t, ver, torch.zeros(1, dtype=torch.long), torch.tensor([model.obj_id]), cascade.settings) is None


@pytest.mark.parametrize("bad", [(0.0,), (-5.0,), (180.0,)])
def test_fine_spin_angles_are_checked(bad):
    with pytest.raises(Exception, match="fine_spin_deg"):
        CascadeSettings(fine_spin_deg=bad)
