import math

import pytest
import torch
import torch.nn.functional as F
import trimesh
from rough_fakes import K_FULL, fake_rough_batch, random_poses

from kspecpose.geometry import ViewpointBins, canonical_pose, fibonacci_sphere, symmetry_transforms
from kspecpose.metrics import rotation_error_deg
from kspecpose.models import RoughPoseOutput, decode_rough_pose
from kspecpose.models.rough_decode import rotation_from_logits, translation_from_rough
from kspecpose.objects import ObjectModel
from kspecpose.objects.builtin import builtin

BINS = ViewpointBins(64, 60)


def _bin_resolution_deg(bins: ViewpointBins) -> float:
    """Covering radius of the viewpoint bins plus half an in-plane step: the worst bin-centre error."""
    dirs = fibonacci_sphere(20000)
    cover = torch.rad2deg(torch.acos((dirs @ bins.viewpoints.T).amax(1).clamp(-1, 1))).max()
    return float(cover) + 0.5 * 360.0 / bins.num_inplane


@pytest.fixture(scope="module")
def block() -> ObjectModel:
    return ObjectModel.from_trimesh(trimesh.creation.box((40.0, 20.0, 10.0)), obj_id=7, name="block")


def _gt_output(batch, bins=BINS, scale=20.0):
    return RoughPoseOutput(
        F.one_hot(batch["vp"], bins.num_viewpoints).float() * scale,
        F.one_hot(batch["ipr"], bins.num_inplane).float() * scale,
        batch["offset"],
    )


def test_exact_rotation_gives_exact_translation(block):
    """The depth convention: GT rotation + GT offset + crop box made with pad -> the GT translation."""
    for pad in (1.0, 1.2, 1.5):
        b = fake_rough_batch(block, 16, pad=pad, seed=3)
        t = translation_from_rough(b["R_canon"], b["offset"], b["box"], b["K"], block.diameter,
                                   points=torch.as_tensor(block.mesh.convex_hull.vertices).float(), pad=pad)
        torch.testing.assert_close(t, b["t_canon"], atol=0.05, rtol=2e-4)
        # The diameter-only guess puts the object too far away (its box is smaller than its diameter).
        t0 = translation_from_rough(b["R_canon"], b["offset"], b["box"], b["K"], block.diameter, pad=pad)
        assert bool((t0[:, 2] >= b["t_canon"][:, 2] - 1e-3).all())


def test_gt_class_and_offset_reproduce_gt_pose_within_bin_resolution(block):
    b = fake_rough_batch(block, 64, pad=1.2, seed=4)
    R, t = decode_rough_pose(_gt_output(b), b["box"], b["K"], block, pad=1.2)
    err = rotation_error_deg(R, b["R_canon"])
    assert float(err.max()) <= _bin_resolution_deg(BINS)
    torch.testing.assert_close(R, BINS.decode(b["vp"], b["ipr"]))
    # x, y exact up to depth: the projected centre is where the offset says.
    uv_est = (t[:, :2] / t[:, 2:]) * 600.0
    uv_gt = (b["t_canon"][:, :2] / b["t_canon"][:, 2:]) * 600.0
    torch.testing.assert_close(uv_est, uv_gt, atol=1e-2, rtol=0)
    # Depth: from the bin-centre rotation's extent; bounded by how much the extent changes within a bin.
    rel = (t[:, 2] / b["t_canon"][:, 2] - 1).abs()
    assert float(rel.median()) < 0.05 and float(rel.max()) < 0.35
    # The refined depth beats the diameter-only depth on average.
    _, t0 = decode_rough_pose(_gt_output(b), b["box"], b["K"], block, pad=1.2, refine_depth=False)
    assert float(rel.mean()) < float((t0[:, 2] / b["t_canon"][:, 2] - 1).abs().mean())


def test_topk_blend_interpolates_between_neighbouring_bins(block):
    b = fake_rough_batch(block, 4, seed=5)
    ipr_logits = torch.full((4, 60), -20.0)
    ipr_logits[torch.arange(4), b["ipr"]] = 5.0
    ipr_logits[torch.arange(4), (b["ipr"] + 1) % 60] = 5.0  # two equally likely adjacent bins
    vp_logits = F.one_hot(b["vp"], 64).float() * 20
    R = rotation_from_logits(vp_logits, ipr_logits, BINS, "topk_blend", k=4)
    R_a = BINS.decode(b["vp"], b["ipr"])
    R_b = BINS.decode(b["vp"], (b["ipr"] + 1) % 60)
    half = 0.5 * 360.0 / 60
    torch.testing.assert_close(rotation_error_deg(R, R_a), torch.full((4,), half), atol=1e-2, rtol=0)
    torch.testing.assert_close(rotation_error_deg(R, R_b), torch.full((4,), half), atol=1e-2, rtol=0)
    # A far second mode is not averaged in.
    ipr_logits = torch.full((4, 60), -20.0)
    ipr_logits[torch.arange(4), b["ipr"]] = 5.0
    ipr_logits[torch.arange(4), (b["ipr"] + 30) % 60] = 4.9
    R = rotation_from_logits(vp_logits, ipr_logits, BINS, "topk_blend", k=4, max_angle_deg=30)
    assert float(rotation_error_deg(R, R_a).max()) < 1e-2
    out = RoughPoseOutput(vp_logits, ipr_logits, b["offset"])
    R2, _ = decode_rough_pose(out, b["box"], b["K"], block, mode="topk_blend", pad=1.2)
    torch.testing.assert_close(R2, R)


def test_per_sample_models_and_shared_K():
    small = ObjectModel.from_trimesh(trimesh.creation.box((10.0, 10.0, 10.0)), obj_id=1)
    large = ObjectModel.from_trimesh(trimesh.creation.cylinder(radius=30.0, height=10.0), obj_id=2)
    b1, b2 = fake_rough_batch(small, 3, seed=6), fake_rough_batch(large, 3, seed=7)
    cat = {k: torch.cat([b1[k], b2[k]]) for k in b1}
    out = _gt_output(cat)
    R, t = decode_rough_pose(out, cat["box"], K_FULL, [small] * 3 + [large] * 3, pad=1.2)
    R1, t1 = decode_rough_pose(_gt_output(b1), b1["box"], b1["K"], small, pad=1.2)
    R2, t2 = decode_rough_pose(_gt_output(b2), b2["box"], b2["K"], large, pad=1.2)
    torch.testing.assert_close(t, torch.cat([t1, t2]))
    torch.testing.assert_close(R, torch.cat([R1, R2]))


def test_decode_errors(block):
    b = fake_rough_batch(block, 2, seed=8)
    out = _gt_output(b)
    with pytest.raises(Exception, match="2 models for a batch of"):
        decode_rough_pose(RoughPoseOutput(out.vp_logits.repeat(2, 1), out.ipr_logits.repeat(2, 1), out.offset.repeat(2, 1)),
                          b["box"].repeat(2, 1), b["K"].repeat(2, 1, 1), [block, block])
    with pytest.raises(Exception, match="decode mode"):
        decode_rough_pose(out, b["box"], b["K"], block, mode="mean")
    with pytest.raises(Exception):
        decode_rough_pose(out, b["box"][:, :3], b["K"], block)
    with pytest.raises(Exception, match="x2 > x1"):
        decode_rough_pose(out, b["box"].flip(1), b["K"], block)
    with pytest.raises(Exception):
        decode_rough_pose(out, b["box"], b["K"], block, bins=ViewpointBins(32, 60))


@pytest.mark.parametrize("name", ["nut", "housing", "pulley"])
def test_symmetric_views_share_one_target_class(name):
    """Two views related by an object symmetry get the same (vp, ipr) class and the same offset target."""
    model = builtin(name)
    sR, st = symmetry_transforms(model.symmetries, 30.0)
    assert sR.shape[0] > 1, f"{name} should have declared symmetries"
    R, t = random_poses(8, seed=11)
    b = fake_rough_batch(model, 8, seed=11, R=R, t=t)
    for s in range(1, sR.shape[0]):
        R2 = R @ sR[s]
        t2 = torch.einsum("bij,j->bi", R, st[s]) + t
        b2 = fake_rough_batch(model, 8, seed=11, R=R2, t=t2)
        assert torch.equal(b2["vp"], b["vp"]) and torch.equal(b2["ipr"], b["ipr"]), f"{name}: symmetry {s}"
        torch.testing.assert_close(b2["offset"], b["offset"], atol=1e-4, rtol=0)
    # ...and the rotation error to the raw GT can be large while the canonical error is zero.
    Rc, _ = canonical_pose(R, t, model.symmetries)
    assert float(rotation_error_deg(Rc, R).max()) > 1.0


def test_continuous_symmetry_shares_class():
    cyl = ObjectModel.from_trimesh(trimesh.creation.cylinder(radius=10.0, height=30.0, sections=64),
                                   symmetries={"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]})
    R, t = random_poses(8, seed=12)
    b = fake_rough_batch(cyl, 8, R=R, t=t)
    for angle in (0.3, 1.7, 4.0):
        Rz = torch.tensor([[math.cos(angle), -math.sin(angle), 0.0], [math.sin(angle), math.cos(angle), 0.0], [0.0, 0.0, 1.0]])
        b2 = fake_rough_batch(cyl, 8, R=R @ Rz, t=t)
        assert torch.equal(b2["vp"], b["vp"]) and torch.equal(b2["ipr"], b["ipr"])


def test_ray_rotation_and_allocentric_round_trip():
    from kspecpose.models.rough_decode import allocentric_to_egocentric, egocentric_to_allocentric, ray_rotation

    R, t = random_poses(16, seed=13)
    t = torch.cat([t, torch.tensor([[0.0, 0.0, 500.0]])])  # on the optical axis
    R = torch.cat([R, torch.eye(3)[None]])
    Rr = ray_rotation(t)
    torch.testing.assert_close(Rr[:, :, 2], t / t.norm(dim=1, keepdim=True))
    torch.testing.assert_close(Rr @ Rr.transpose(1, 2), torch.eye(3).expand(17, 3, 3), atol=1e-6, rtol=0)
    torch.testing.assert_close(Rr[-1], torch.eye(3))
    # Smallest rotation: its angle is the off-axis angle of the ray.
    off_axis = torch.rad2deg(torch.atan2(t[:, :2].norm(dim=1), t[:, 2]))
    torch.testing.assert_close(rotation_error_deg(Rr, torch.eye(3).expand(17, 3, 3)), off_axis, atol=1e-3, rtol=0)
    torch.testing.assert_close(allocentric_to_egocentric(egocentric_to_allocentric(R, t), t), R, atol=1e-6, rtol=0)
    # The allocentric rotation of a pose is the camera-frame rotation the same view has when centred.
    R_allo = egocentric_to_allocentric(R, t)
    t_centred = (Rr.transpose(1, 2) @ t[:, :, None])[:, :, 0]
    torch.testing.assert_close(t_centred[:, :2], torch.zeros(17, 2), atol=1e-3, rtol=0)
    torch.testing.assert_close(R_allo, Rr.transpose(1, 2) @ R)


def test_allocentric_gt_class_and_offset_reproduce_gt_pose(block):
    from kspecpose.models.rough_decode import egocentric_to_allocentric

    b = fake_rough_batch(block, 64, pad=1.2, seed=14)
    vp, ipr = BINS.encode(egocentric_to_allocentric(b["R_canon"], b["t_canon"]))
    out = RoughPoseOutput(F.one_hot(vp, 64).float() * 20, F.one_hot(ipr, 60).float() * 20, b["offset"])
    R, t = decode_rough_pose(out, b["box"], b["K"], block, pad=1.2, allocentric=True)
    assert float(rotation_error_deg(R, b["R_canon"]).max()) <= _bin_resolution_deg(BINS)
    assert float((t[:, 2] / b["t_canon"][:, 2] - 1).abs().median()) < 0.05
