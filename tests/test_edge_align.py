"""EdgeAlignRefiner: training-free chamfer alignment of model edges to image edges."""

from __future__ import annotations

import math

import pytest
import torch
import trimesh
from kornia.contrib import distance_transform
from kornia.geometry.conversions import rotation_matrix_to_axis_angle
from refine_fakes import K_FULL, lambert_images, perturb, random_poses

from kspecpose.geometry import crop_and_resize, crop_box_from_pose, crop_intrinsics
from kspecpose.metrics import add
from kspecpose.models import RefineNet
from kspecpose.objects import ObjectModel, builtin
from kspecpose.refine import EdgeAlignRefiner, Refiner, RefinerResult
from kspecpose.edges import orientation_channel, oriented_distance_at, oriented_distance_maps, sample_binned, sample_map
from kspecpose.render import Renderer

S = 64


@pytest.fixture(scope="module")
def housing():
    return {2: builtin("housing")}


def _trials(models, obj_id: int, n: int, seed: int, rot=0.1, xy=3.0, z=10.0):
    gen = torch.Generator().manual_seed(seed)
    R, t = random_poses(n, gen)
    R0, t0 = perturb(R, t, gen, rot=rot, xy=xy, z=z)
    ids = torch.full((n,), obj_id)
    return R, t, R0, t0, ids, lambert_images(models, ids, R, t)


def test_sample_map_follows_the_pixel_centre_convention():
    edges = torch.zeros(1, 1, 32, 32)
    edges[0, 0, 20, 10] = 1.0  # pixel (u=10, v=20)
    dist = distance_transform(edges)
    d = sample_map(dist, torch.tensor([[[10.0, 20.0], [13.0, 24.0], [40.0, 5.0]]]), outside=-1.0)
    torch.testing.assert_close(d, torch.tensor([[0.0, 5.0, -1.0]]))


def test_binned_lookup_matches_grid_sample_and_gradchecks():
    gen = torch.Generator().manual_seed(0)
    d = torch.rand(2, 8, 12, 16, generator=gen, dtype=torch.float64)
    uv = torch.rand(2, 40, 2, generator=gen, dtype=torch.float64) * torch.tensor([15.0, 11.0], dtype=torch.float64)
    bins = torch.randint(0, 8, (2, 40), generator=gen)
    grid = torch.stack([(2 * uv[..., 0] + 1) / 16 - 1, (2 * uv[..., 1] + 1) / 12 - 1], dim=-1)
    ref = torch.nn.functional.grid_sample(d, grid[:, :, None], align_corners=False)[..., 0]
    torch.testing.assert_close(sample_binned(d, uv, bins, -1.0), ref.gather(1, bins[:, None])[:, 0])
    assert torch.autograd.gradcheck(lambda x: sample_binned(d, x, bins, -1.0), (uv.requires_grad_(True),))


def test_oriented_distance_maps():
    edges = torch.zeros(1, 1, 32, 32)
    edges[0, 0, 16, 4:28] = 1.0  # a horizontal line: its normal is vertical (pi / 2)
    dist = oriented_distance_maps(edges, None, 8, empty_distance=99.0)
    assert dist.shape == (1, 8, 32, 32)
    assert dist[0, 4, 20, 16] == 4.0  # the pi / 2 bin sees the line 4 px away
    assert (dist[0, 0] == 99.0).all()  # the horizontal-normal bin has no edges
    assert orientation_channel(torch.tensor([math.pi / 2, math.pi - 0.01, -0.01]), 8).tolist() == [4, 0, 0]


def test_oriented_distance_at_equals_the_full_maps_within_its_radius():
    g = torch.Generator().manual_seed(0)
    edges = (torch.rand(3, 1, 40, 40, generator=g) < 0.05).float()
    theta = torch.rand(3, 1, 40, 40, generator=g) * math.pi
    query = torch.rand(3, 1, 40, 40, generator=g) < 0.2
    q_theta = torch.rand(3, 1, 40, 40, generator=g) * math.pi
    full = torch.gather(oriented_distance_maps(edges, theta, 8), 1, orientation_channel(q_theta[:, 0], 8)[:, None])
    got = oriented_distance_at(edges, theta, query, q_theta, 8, 3.0)
    near = query & (full <= 3.0)
    assert near.sum() > 20 and (query & (full > 3.0)).sum() > 20  # both cases occur
    torch.testing.assert_close(got[near], full[near], atol=1e-5, rtol=0)
    assert bool((got[query & (full > 3.0)] > 3.0).all())
    assert float(got[~query].abs().max()) == 0.0
    with pytest.raises(Exception, match="query"):
        oriented_distance_at(edges, theta, query[:, :, :10], q_theta)


def test_reduces_add_from_a_noisy_start(housing):
    """The issue's acceptance test: median ADD improvement on rendered crops, most trials better."""
    R, t, R0, t0, ids, image = _trials(housing, 2, 12, seed=1)
    ea = EdgeAlignRefiner(housing, crop_size=S)
    res = ea(image, K_FULL, ids, R0, t0)
    pts = housing[2].sample_points(400)
    before, after = add(R0, t0, R, t, pts), add(res.R, res.t, R, t, pts)
    assert (before - after).median() > 1.0  # mm; the starts are ~8 mm off
    assert (after < before).float().mean() >= 0.75
    assert res.cost.shape == (ea.n_outer + 1, 12) and res.R_iters.shape == (ea.n_outer + 1, 12, 3, 3)
    # The returned pose is the lowest-cost one seen, so the final cost never exceeds the start's.
    best = res.cost.argmin(0)
    torch.testing.assert_close(res.R, res.R_iters[best, torch.arange(12)])
    assert (res.cost.min(0).values <= res.cost[0]).all()


def test_converges_on_a_clean_edge_map(housing):
    """Aligning to the renderer's own GT edge image (no shading noise) nearly recovers the pose."""
    R, t, R0, t0, ids, _ = _trials(housing, 2, 6, seed=2, rot=0.05, xy=2.0, z=5.0)
    K = K_FULL.expand(6, 3, 3)
    box = crop_box_from_pose(t0, K, housing[2].diameter, 1.5)
    K_crop = crop_intrinsics(K, box, 96)
    gt_edges = Renderer(96, 96, backend="torch").render(housing, ids, R, t, K_crop).edges
    ea = EdgeAlignRefiner(housing, crop_size=96)
    res = ea.refine_crop(torch.zeros(6, 3, 96, 96), K_crop, ids, R0, t0, edge_map=gt_edges)
    pts = housing[2].sample_points(400)
    before, after = add(R0, t0, R, t, pts), add(res.R, res.t, R, t, pts)
    assert after.median() < 0.5 * before.median()


def test_as_a_post_step_of_the_learned_refiner(housing):
    R, t, R0, t0, ids, image = _trials(housing, 2, 6, seed=3)
    net = RefineNet(width=0.125).eval()  # untrained: the identity delta
    refiner = Refiner(net, housing, n_iter=1, crop_size=S, post=EdgeAlignRefiner(housing, crop_size=S, n_outer=2))
    res = refiner(image, K_FULL, ids, R0, t0)
    assert res.R_iters.shape[0] == 3
    # The untrained net leaves the pose where it was, so what improves it is the edge-alignment post step.
    torch.testing.assert_close(res.t_iters[1], t0, atol=1e-3, rtol=0)
    pts = housing[2].sample_points(400)
    before, after = add(R0, t0, R, t, pts), add(res.R, res.t, R, t, pts)
    # ~8 mm -> ~1 mm median on these 6 trials (after / before 0.06 .. 0.56 each).
    assert after.median() < 0.4 * before.median()
    assert int((after < 0.7 * before).sum()) >= 5


def test_symmetric_flag_freezes_the_rotation_about_a_continuous_axis():
    cyl = trimesh.creation.cylinder(radius=12.0, height=30.0, sections=48)
    sym = {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}
    model = ObjectModel.from_trimesh(cyl, obj_id=9, symmetries=sym)
    models = {9: model}
    R, t, R0, t0, ids, image = _trials(models, 9, 4, seed=4)
    for flag in (None, True):
        res = EdgeAlignRefiner(models, crop_size=S, n_outer=2, n_steps=10, symmetric=flag)(image, K_FULL, ids, R0, t0)
        d = rotation_matrix_to_axis_angle(res.R @ R0.transpose(-1, -2))  # camera-frame delta, about the centre
        axis_cam = R0 @ torch.tensor([0.0, 0.0, 1.0])
        # Frozen per outer iteration about the then-current axis; two iterations keep it near zero.
        assert (d * axis_cam).sum(-1).abs().max() < 2e-2
    res = EdgeAlignRefiner(models, crop_size=S, n_outer=1, n_steps=10, symmetric=False)(image, K_FULL, ids, R0, t0)
    assert isinstance(res, RefinerResult)


def test_no_edges_keep_the_start(housing):
    R, t, R0, t0, ids, _ = _trials(housing, 2, 2, seed=5)
    ea = EdgeAlignRefiner(housing, crop_size=S, n_outer=1, n_steps=5)
    res = ea(torch.zeros(2, 3, 128, 128), K_FULL, ids, R0, t0)
    torch.testing.assert_close(res.R, R0)
    torch.testing.assert_close(res.t, t0)


def test_zero_padding_border_is_not_an_edge(housing):
    ea = EdgeAlignRefiner(housing, crop_size=S)
    image = torch.full((1, 3, 128, 128), 0.5)
    box = torch.tensor([[-40.0, -40.0, 60.0, 60.0]])  # hangs over the top-left corner
    crop = crop_and_resize(image, box, S)
    assert ea.edge_map(crop).sum() > 0  # Canny sees the step into the padding ...
    R, t, R0, t0, ids, _ = _trials(housing, 2, 1, seed=6)
    K_crop = crop_intrinsics(K_FULL, box, S)
    valid = crop_and_resize(torch.ones(1, 1, 128, 128), box, S)
    res = ea.refine_crop(crop, K_crop, ids, R0, t0, valid=valid)
    torch.testing.assert_close(res.t, t0)  # ... which `valid` removes: nothing left to pull


def test_errors(housing):
    R, t, R0, t0, ids, image = _trials(housing, 2, 2, seed=7)
    ea = EdgeAlignRefiner(housing, crop_size=S)
    with pytest.raises(Exception, match="obj_ids"):
        ea(image, K_FULL, torch.tensor([5, 5]), R0, t0)
    with pytest.raises(Exception, match="in front of the camera"):
        ea.refine_crop(torch.zeros(2, 3, S, S), K_FULL.expand(2, 3, 3), ids, R0, -t0)
    with pytest.raises(Exception, match="valid"):
        ea.refine_crop(torch.zeros(2, 3, S, S), K_FULL.expand(2, 3, 3), ids, R0, t0, valid=torch.ones(2, 1, 8, 8))
    with pytest.raises(Exception, match="truncate"):
        EdgeAlignRefiner(housing, truncate=(0.1, 0.0))


def test_the_alignments_adam_step_is_torchs():
    from kspecpose.refine.edge_align import _adam_update

    g = torch.Generator().manual_seed(0)
    p_ref = torch.randn(4, 3, generator=g, requires_grad=True)
    p = p_ref.detach().clone()
    m, v = torch.zeros_like(p), torch.zeros_like(p)
    opt = torch.optim.Adam([p_ref], lr=0.1)
    for k in range(12):
        grad = torch.randn(4, 3, generator=g)
        lr = 0.1 * (1 + k) / 12  # the alignment changes the rate every step
        opt.param_groups[0]["lr"] = lr
        p_ref.grad = grad.clone()
        opt.step()
        _adam_update(p, grad, m, v, lr, k + 1)
    torch.testing.assert_close(p, p_ref.detach(), rtol=1e-6, atol=1e-7)


def test_the_alignments_rotation_is_kornias_axis_angle_and_differentiable_at_zero():
    from kornia.geometry.conversions import axis_angle_to_rotation_matrix

    from kspecpose.refine.edge_align import _rotation_from_axis_angle

    r = torch.cat([torch.zeros(1, 3), torch.randn(6, 3, generator=torch.Generator().manual_seed(1)) * 0.3,
                   torch.tensor([[2.5, -0.5, 0.1]])])
    torch.testing.assert_close(_rotation_from_axis_angle(r), axis_angle_to_rotation_matrix(r), atol=1e-6, rtol=0)
    torch.testing.assert_close(_rotation_from_axis_angle(torch.zeros(2, 3)), torch.eye(3).expand(2, 3, 3))
    r64 = r[1:].double().requires_grad_(True)
    assert torch.autograd.gradcheck(_rotation_from_axis_angle, (r64,))
    # At zero the derivative is the cross-product matrix, as the descent's first step needs.
    zero = torch.zeros(1, 3, dtype=torch.float64, requires_grad=True)
    J = torch.autograd.functional.jacobian(lambda x: _rotation_from_axis_angle(x)[0], zero)[:, :, 0, :]  # (3, 3, 3)
    J_k = torch.autograd.functional.jacobian(lambda x: axis_angle_to_rotation_matrix(x)[0], zero)[:, :, 0, :]
    torch.testing.assert_close(J, J_k)
    assert bool(torch.isfinite(J).all())


def test_an_exact_box_holds_the_depth_where_half_the_outline_is_hidden(housing):
    """Edges only on the left half of the part (a lit side as bright as the background hides the rest): from a
    start 6 % too far, the box of the true outline (``box_weight``) pulls the depth back, and a box the outline fills
    costs nothing."""
    R, t, _, _, ids, _ = _trials(housing, 2, 4, seed=4)
    K = K_FULL.expand(4, 3, 3)
    crop_box = crop_box_from_pose(t, K, housing[2].diameter, 1.5)
    K_crop = crop_intrinsics(K, crop_box, 96)
    out = Renderer(96, 96, backend="torch").render(housing, ids, R, t, K_crop)
    box = torch.stack([torch.tensor([float(uu.min()) - 0.5, float(vv.min()) - 0.5, float(uu.max()) + 0.5, float(vv.max()) + 0.5])
                       for vv, uu in (torch.nonzero(m[0], as_tuple=True) for m in out.mask)])
    edges = out.edges.clone()
    for i in range(4):
        edges[i, :, :, int((box[i, 0] + box[i, 2]) / 2) :] = 0.0
    t0 = t * 1.06
    plain = EdgeAlignRefiner(housing, crop_size=96).refine_crop(torch.zeros(4, 3, 96, 96), K_crop, ids, R, t0, edge_map=edges)
    boxed_ea = EdgeAlignRefiner(housing, crop_size=96, box_weight=0.3)
    boxed = boxed_ea.refine_crop(torch.zeros(4, 3, 96, 96), K_crop, ids, R, t0, edge_map=edges, box=box)
    dz_plain = (plain.t[:, 2] / t[:, 2] - 1).abs()
    dz_boxed = (boxed.t[:, 2] / t[:, 2] - 1).abs()
    # Measured: 3.2 % left by the edges alone, 0.4 % with the box.
    assert float(dz_boxed.mean()) < 0.02 and float(dz_boxed.mean()) < 0.5 * float(dz_plain.mean()), (dz_plain, dz_boxed)
    # At the true pose the outline fills the box: the box adds nothing to the cost.
    no_box = EdgeAlignRefiner(housing, crop_size=96).refine_crop(torch.zeros(4, 3, 96, 96), K_crop, ids, R, t, edge_map=edges)
    at_gt = boxed_ea.refine_crop(torch.zeros(4, 3, 96, 96), K_crop, ids, R, t, edge_map=edges, box=box)
    torch.testing.assert_close(at_gt.cost[0], no_box.cost[0], atol=1e-5, rtol=0.0)
    with pytest.raises(Exception, match="box_weight"):
        EdgeAlignRefiner(housing, box_weight=-1.0)
