"""The tilts of a rod-like part (``tilt_poses``, ``TemplateCascade.rod_axis``, ``CascadeSettings.tilt_deg``)."""

import math

import pytest
import torch
from conftest import random_rotations

from kspecpose.coarse import CascadeSettings, TemplateCascade, TemplateMatcher, TemplateSettings
from kspecpose.coarse.clean_renders import shade_depth
from kspecpose.coarse import rod_axis, tilt_poses
from kspecpose.geometry import project_points
from kspecpose.objects import builtin
from kspecpose.render import Renderer

F = 600.0
K = torch.tensor([[F, 0.0, 127.5], [0.0, F, 127.5], [0.0, 0.0, 1.0]])


def ends(R, t, axis, centre, half):
    """(N, 2, 2) pixels of the rod's two ends and (N, 2) of its centre."""
    p = torch.stack([centre - half * axis, centre + half * axis, centre])  # (3, 3)
    cam = torch.einsum("nij,pj->npi", R, p) + t[:, None]
    uv = project_points(cam, K[None].expand(len(R), 3, 3))
    return uv[:, :2], uv[:, 2]


def phi(R, t, axis, centre):
    p = torch.einsum("nij,j->ni", R, centre) + t
    a = torch.einsum("nij,j->ni", R, axis)
    c = ((a * p).sum(1) / p.norm(dim=1)).abs().clamp(max=1)
    return torch.rad2deg(torch.acos(c))


def test_tilts_keep_the_centre_pixel_and_the_projected_length():
    """A 75 mm rod 500 mm away: tilted by +-20 deg its centre stays on its pixel, its angle to the ray moves by the
    tilt, and its projected length stays within the weak-perspective error (a few % at this size and distance)."""
    axis, centre, half = torch.tensor([0.0, 0.0, 1.0]), torch.tensor([1.0, 2.0, 3.0]), 37.5
    R = random_rotations(16, torch.Generator().manual_seed(3)).float()
    t = torch.tensor([30.0, -20.0, 500.0]).expand(16, 3) - torch.einsum("nij,j->ni", R, centre)
    keep = (phi(R, t, axis, centre) > 35.0) & (phi(R, t, axis, centre) < 90.0 - 1e-3)
    R, t = R[keep], t[keep]
    angles = torch.tensor([math.radians(20.0), -math.radians(20.0)])
    R2, t2 = tilt_poses(R, t, axis, centre, angles)
    assert R2.shape == (len(R), 2, 3, 3) and t2.shape == (len(R), 2, 3)
    e0, c0 = ends(R, t, axis, centre, half)
    len0 = (e0[:, 0] - e0[:, 1]).norm(dim=-1)
    phi0 = phi(R, t, axis, centre)
    for j, sign in enumerate((1.0, -1.0)):
        e1, c1 = ends(R2[:, j], t2[:, j], axis, centre, half)
        torch.testing.assert_close(c1, c0, atol=1e-2, rtol=0)
        len1 = (e1[:, 0] - e1[:, 1]).norm(dim=-1)
        assert float(((len1 / len0) - 1).abs().max()) < 0.05
        # phi is folded to [0, 90] deg: past the side-on pose a tilt comes back down.
        target = phi0 + sign * 20.0
        target = torch.where(target > 90.0, 180.0 - target, target)
        torch.testing.assert_close(phi(R2[:, j], t2[:, j], axis, centre), target, atol=0.05, rtol=0)
        torch.testing.assert_close(torch.det(R2[:, j]), torch.ones(len(R)), atol=1e-5, rtol=0)


def test_a_tilt_and_its_opposite_give_the_pose_back():
    axis, centre = torch.tensor([0.6, 0.0, 0.8]), torch.tensor([0.0, 5.0, 0.0])
    R = random_rotations(8, torch.Generator().manual_seed(4)).float()
    t = torch.tensor([0.0, 0.0, 400.0]).expand(8, 3).clone()
    keep = phi(R, t, axis / axis.norm(), centre) < 60.0  # room for +30 deg without folding past side-on
    R, t = R[keep], t[keep]
    R1, t1 = tilt_poses(R, t, axis, centre, torch.tensor([math.radians(30.0)]))
    R2, t2 = tilt_poses(R1[:, 0], t1[:, 0], axis, centre, torch.tensor([-math.radians(30.0)]))
    torch.testing.assert_close(R2[:, 0], R, atol=1e-4, rtol=0)
    torch.testing.assert_close(t2[:, 0], t, atol=1e-2, rtol=0)


def test_a_rod_along_the_ray_is_left_alone_and_shapes_are_checked():
    R, t = torch.eye(3)[None], torch.tensor([[0.0, 0.0, 300.0]])
    R2, t2 = tilt_poses(R, t, torch.tensor([0.0, 0.0, 1.0]), torch.zeros(3), torch.tensor([0.3, -0.3]))
    assert torch.equal(R2[0, 0], R[0]) and torch.equal(t2[0, 1], t[0])
    assert torch.isfinite(R2).all() and torch.isfinite(t2).all()
    with pytest.raises(Exception, match="shape|Shape"):
        tilt_poses(R[0], t, torch.tensor([0.0, 0.0, 1.0]), torch.zeros(3), torch.tensor([0.3]))
    with pytest.raises(Exception, match="angles"):
        tilt_poses(R, t, torch.tensor([0.0, 0.0, 1.0]), torch.zeros(3), torch.tensor(0.3))


@pytest.mark.parametrize("bad", [{"tilt_deg": (0.0,)}, {"tilt_deg": (95.0,)}, {"tilt_elongation": 0.5}, {"tilt_top": 0}])
def test_tilt_settings_are_checked(bad):
    with pytest.raises(Exception, match="tilt"):
        CascadeSettings(**bad)


def test_the_shaft_is_a_rod_and_the_pulley_is_not(tmp_path):
    """The built-in shaft (75 mm long, 10 mm across) gets tilted hypotheses, the pulley (a disc) none: with
    ``tilt_deg`` (on by default; here one angle) a "tilts" stage joins the shaft's run with 2 x len(tilt_deg) hypotheses per kept one, and no
    pulley run changes."""
    shaft, pulley = builtin("shaft"), builtin("pulley_with_screw")
    models = {m.obj_id: m for m in (shaft, pulley)}
    cascade = TemplateCascade(models, matcher=object())
    axis, centre = cascade.rod_axis(shaft.obj_id)
    assert abs(float(axis @ torch.tensor([0.0, 0.0, 1.0]))) > 0.99
    assert cascade.rod_axis(pulley.obj_id) is None

    small = TemplateSettings(16, 12, template_size=64, n_points=48)
    matcher = TemplateMatcher(models, small, cache_dir=tmp_path)
    base = dict(n_templates=8, n_hypotheses=2, n_keep=2, spin_step_deg=90.0, coarse_crop=64, crop_sizes=(96,),
                retry_below=0.0, turn_orders=())
    plain = TemplateCascade(models, matcher, CascadeSettings(**base, tilt_deg=()))
    tilted = TemplateCascade(models, matcher, CascadeSettings(**base, tilt_deg=(25.0,)))
    top1 = TemplateCascade(models, matcher, CascadeSettings(**base, tilt_deg=(25.0,), tilt_top=1))
    assert CascadeSettings().tilt_deg == (15.0, 35.0)  # on by default
    R = random_rotations(1, torch.Generator().manual_seed(11)).float()
    for model, has in ((shaft, True), (pulley, False)):
        z = F * model.diameter / 90.0
        t = torch.tensor([[0.0, 0.0, z]]) - R @ torch.as_tensor(model.center).float()
        out = Renderer(256, 256).render([model], [model.obj_id], R, t, K[None])
        vv, uu = torch.nonzero(out.mask[0, 0], as_tuple=True)
        box = torch.tensor([[uu.min() - 0.5, vv.min() - 0.5, uu.max() + 0.5, vv.max() + 0.5]])
        img = shade_depth(out.depth, K[None]).expand(1, 3, 256, 256).clone()
        ids = torch.tensor([model.obj_id])
        r0 = plain(img, K[None], box, ids, exact_boxes=True)
        r1 = tilted(img, K[None], box, ids, exact_boxes=True)
        assert ("tilts" in r1.stages) == has and "tilts" not in r0.stages
        extra = 2 * base["n_keep"] if has else 0
        assert int(r1.n_hypotheses[0]) == int(r0.n_hypotheses[0]) + extra
        # tilt_top=1: only the best kept hypothesis of the box is tilted.
        assert int(top1(img, K[None], box, ids, exact_boxes=True).n_hypotheses[0]) == int(r0.n_hypotheses[0]) + extra // 2
        assert torch.isfinite(r1.t).all() and 0.0 <= float(r1.score[0]) <= 1.0


def test_rod_axis_of_points():
    """A box-shaped cloud 60 x 8 x 8 mm is a rod along its long side at 2x, not at 10x; bad input is named."""
    g = torch.Generator().manual_seed(0)
    pts = (torch.rand(500, 3, generator=g) - 0.5) * torch.tensor([8.0, 60.0, 8.0]) + torch.tensor([1.0, 2.0, 3.0])
    axis, middle = rod_axis(pts, 2.0)
    assert abs(float(axis[1])) > 0.99
    torch.testing.assert_close(middle, torch.tensor([1.0, 2.0, 3.0]), atol=1.0, rtol=0)
    assert rod_axis(pts, 10.0) is None
    with pytest.raises(Exception, match="elongation"):
        rod_axis(pts, 0.5)
