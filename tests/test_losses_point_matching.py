import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from kornia.geometry.conversions import axis_angle_to_rotation_matrix

from kspecpose.geometry import symmetry_transforms
from kspecpose.losses import (
    CosinePointMatchingLoss,
    PointMatchingL1Loss,
    cosine_point_matching_loss,
    pad_symmetries,
    point_matching_l1_loss,
)
from tests.conftest import random_rotations

LOSSES = [point_matching_l1_loss, cosine_point_matching_loss]
ZSYM = {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}


def _case(g, B=3, N=40, dtype=torch.float64):
    pts = torch.randn(N, 3, generator=g, dtype=dtype) * 20
    R_gt = random_rotations(B, g, dtype)
    t_gt = torch.randn(B, 3, generator=g, dtype=dtype) * 10 + torch.tensor([0.0, 0.0, 400.0], dtype=dtype)
    R_p = axis_angle_to_rotation_matrix(torch.randn(B, 3, generator=g, dtype=dtype) * 0.3) @ R_gt
    t_p = t_gt + torch.randn(B, 3, generator=g, dtype=dtype) * 5
    return R_p, t_p, R_gt, t_gt, pts


def _reference_cpm(R_p, t_p, R, t, pts, c):
    # The paper's formula, point by point.
    out = []
    for b in range(R.shape[0]):
        c_cam = R[b] @ c + t[b]
        total = 0.0
        for x in pts:
            V = (R[b] @ x + t[b]) - c_cam
            Vp = (R_p[b] @ x + t_p[b]) - c_cam
            total += -(V @ Vp) / (V.norm() * Vp.norm())
        out.append(total / len(pts))
    return torch.stack(out).mean()


def test_l1_hand_computed():
    R = torch.eye(3, dtype=torch.float64)[None]
    pts = torch.tensor([[1.0, 0, 0], [0, 2.0, 0]], dtype=torch.float64)
    # translation (1, -2, 3): L1 per point 6
    assert point_matching_l1_loss(R, torch.tensor([[1.0, -2, 3]], dtype=torch.float64), R, torch.zeros(1, 3, dtype=torch.float64), pts).item() == pytest.approx(6.0)
    # 180 deg about z: point (1,0,0) -> (-1,0,0): L1 2; (0,2,0) -> (0,-2,0): L1 4 -> mean 3
    flip = torch.diag(torch.tensor([-1.0, -1.0, 1.0], dtype=torch.float64))[None]
    assert point_matching_l1_loss(flip, torch.zeros(1, 3, dtype=torch.float64), R, torch.zeros(1, 3, dtype=torch.float64), pts).item() == pytest.approx(3.0)


def test_cosine_matches_paper_formula(rng):
    R_p, t_p, R, t, pts = _case(rng, B=2, N=15)
    c = torch.tensor([1.0, -2.0, 3.0], dtype=torch.float64)
    ref = _reference_cpm(R_p, t_p, R, t, pts, c)
    assert cosine_point_matching_loss(R_p, t_p, R, t, pts, c).item() == pytest.approx(ref.item(), rel=1e-10)
    ref0 = _reference_cpm(R_p, t_p, R, t, pts, torch.zeros(3, dtype=torch.float64))
    assert cosine_point_matching_loss(R_p, t_p, R, t, pts).item() == pytest.approx(ref0.item(), rel=1e-10)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_cosine_is_minus_one_at_gt_and_l1_zero(rng, dtype):
    _, _, R, t, pts = _case(rng, dtype=dtype)
    assert cosine_point_matching_loss(R, t, R, t, pts).item() == pytest.approx(-1.0, abs=1e-6)
    assert point_matching_l1_loss(R, t, R, t, pts).item() == pytest.approx(0.0, abs=1e-6)


def test_cosine_translation_only_changes_direction():
    # A pure translation along a point's direction from the centre keeps its cosine at -1.
    R = torch.eye(3, dtype=torch.float64)[None]
    t = torch.tensor([[0.0, 0, 500]], dtype=torch.float64)
    pts = torch.tensor([[10.0, 0, 0]], dtype=torch.float64)
    assert cosine_point_matching_loss(R, t + torch.tensor([[5.0, 0, 0]], dtype=torch.float64), R, t, pts).item() == pytest.approx(-1.0)
    # perpendicular shift equal to the radius: 45 deg
    val = cosine_point_matching_loss(R, t + torch.tensor([[0.0, 10.0, 0]], dtype=torch.float64), R, t, pts).item()
    assert val == pytest.approx(-math.cos(math.pi / 4))


def test_cosine_degenerate_points_no_nan_value_or_gradient():
    # A point at the centre (V = 0) and a prediction collapsing a point onto the centre (V' = 0).
    R = torch.eye(3, dtype=torch.float64)[None]
    t = torch.zeros(1, 3, dtype=torch.float64)
    pts = torch.tensor([[0.0, 0, 0], [1.0, 0, 0]], dtype=torch.float64)
    t_p = torch.tensor([[-1.0, 0, 0]], dtype=torch.float64, requires_grad=True)
    R_p = R.clone().requires_grad_(True)
    loss = cosine_point_matching_loss(R_p, t_p, R, t, pts)
    loss.backward()
    assert torch.isfinite(loss) and torch.isfinite(t_p.grad).all() and torch.isfinite(R_p.grad).all()


@pytest.mark.parametrize("fn", LOSSES)
@pytest.mark.parametrize("symmetric", [False, True])
def test_gradcheck_float64(rng, fn, symmetric):
    R_p, t_p, R, t, pts = _case(rng, B=2, N=8)
    kw = {}
    if symmetric:
        sR, st_ = symmetry_transforms(ZSYM, 60.0, dtype=torch.float64)
        kw = dict(sym_R=sR, sym_t=st_)
    R_p.requires_grad_(True)
    t_p.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a, b: fn(a, b, R, t, pts, **kw), (R_p, t_p), eps=1e-6, atol=1e-5)


def test_gradcheck_cosine_center_and_per_sample_points(rng):
    R_p, t_p, R, t, pts = _case(rng, B=2, N=6)
    per_sample = torch.stack([pts, pts.flip(0) * 0.5])
    c = torch.randn(2, 3, generator=rng, dtype=torch.float64).requires_grad_(True)
    R_p.requires_grad_(True)
    t_p.requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda a, b, cc: cosine_point_matching_loss(a, b, R, t, per_sample, cc), (R_p, t_p, c), eps=1e-6, atol=1e-5
    )


@pytest.mark.parametrize("fn", LOSSES)
def test_symmetric_loss_at_symmetric_equivalent(rng, fn):
    _, _, R, t, pts = _case(rng, B=2)
    sR, st_ = symmetry_transforms(ZSYM, 30.0, dtype=torch.float64)
    R_eq = R @ sR[[4, 9]]  # per sample a different equivalent pose
    best = -1.0 if fn is cosine_point_matching_loss else 0.0
    assert fn(R_eq, t, R, t, pts, sym_R=sR, sym_t=st_).item() == pytest.approx(best, abs=1e-9)
    assert fn(R_eq, t, R, t, pts).item() > best + 0.1  # the plain loss does see the difference


@pytest.mark.parametrize("fn", LOSSES)
def test_symmetric_loss_is_min_over_transforms(rng, fn):
    R_p, t_p, R, t, pts = _case(rng, B=3)
    sR, st_ = symmetry_transforms(ZSYM, 45.0, dtype=torch.float64)
    per_s = torch.stack(
        [torch.stack([fn(R_p[b : b + 1], t_p[b : b + 1], R[b : b + 1] @ sR[s], t[b : b + 1], pts) for s in range(len(sR))])
         for b in range(3)]
    )
    want = per_s.min(dim=1).values.mean()
    got = fn(R_p, t_p, R, t, pts, sym_R=sR, sym_t=st_, chunk_elements=500)  # several no-grad chunks
    assert got.item() == pytest.approx(want.item(), rel=1e-10)


def test_symmetric_loss_padded_per_sample_sets(rng):
    _, _, R, t, pts = _case(rng, B=2)
    sR, st_ = symmetry_transforms(ZSYM, 90.0, dtype=torch.float64)
    identity = (torch.eye(3, dtype=torch.float64)[None], torch.zeros(1, 3, dtype=torch.float64))
    pR, pt, mask = pad_symmetries([(sR, st_), identity])
    R_p = R @ sR[1]  # 90 deg about z: equivalent for sample 0 only
    per_sample = [
        point_matching_l1_loss(R_p[:1], t[:1], R[:1], t[:1], pts, sym_R=sR, sym_t=st_),
        point_matching_l1_loss(R_p[1:], t[1:], R[1:], t[1:], pts),
    ]
    got = point_matching_l1_loss(R_p, t, R, t, pts, sym_R=pR, sym_t=pt, sym_mask=mask)
    assert per_sample[0].item() == pytest.approx(0.0, abs=1e-9)
    assert got.item() == pytest.approx(0.5 * (per_sample[0] + per_sample[1]).item())


def test_modules_wrap_functions(rng):
    R_p, t_p, R, t, pts = _case(rng)
    sR, st_ = symmetry_transforms(ZSYM, 45.0, dtype=torch.float64)
    assert PointMatchingL1Loss()(R_p, t_p, R, t, pts, sR, st_) == point_matching_l1_loss(R_p, t_p, R, t, pts)
    assert PointMatchingL1Loss(symmetric=True)(R_p, t_p, R, t, pts, sR, st_) == point_matching_l1_loss(
        R_p, t_p, R, t, pts, sym_R=sR, sym_t=st_)
    c = torch.ones(3, dtype=torch.float64)
    assert CosinePointMatchingLoss(symmetric=True)(R_p, t_p, R, t, pts, c, sR, st_) == cosine_point_matching_loss(
        R_p, t_p, R, t, pts, c, sym_R=sR, sym_t=st_)
    assert "symmetric=True" in repr(CosinePointMatchingLoss(symmetric=True))
    with pytest.raises(Exception, match="needs sym_R"):
        CosinePointMatchingLoss(symmetric=True)(R_p, t_p, R, t, pts)


@pytest.mark.parametrize(
    "bad, match",
    [
        (dict(points=torch.zeros(5, 4)), "points: expected shape"),
        (dict(t_pred=torch.zeros(2, 3)), "batch size"),
        (dict(R_gt=torch.zeros(1, 3, 3, dtype=torch.int64)), "floating point"),
        (dict(sym_R=torch.eye(3)[None], sym_t=torch.zeros(2, 3)), "sym_t"),
        (dict(sym_R=torch.eye(3)), "sym_R: expected shape"),
        (dict(sym_t=torch.zeros(1, 3)), "without sym_R"),
        (dict(sym_R=torch.eye(3)[None], sym_mask=torch.ones(1, 1, dtype=torch.bool)), "per-sample"),
    ],
)
@pytest.mark.parametrize("fn", LOSSES)
def test_loss_input_errors(fn, bad, match):
    args = dict(R_pred=torch.eye(3)[None], t_pred=torch.zeros(1, 3), R_gt=torch.eye(3)[None], t_gt=torch.zeros(1, 3),
                points=torch.ones(5, 3))
    args.update(bad)
    with pytest.raises(Exception, match=match):
        fn(**args)


def test_cosine_center_shape_error():
    R, t = torch.eye(3)[None], torch.zeros(1, 3)
    with pytest.raises(Exception, match="center"):
        cosine_point_matching_loss(R, t, R, t, torch.ones(4, 3), torch.zeros(2))


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), scale=st.floats(0.01, 3.0))
def test_loss_properties(seed, scale):
    g = torch.Generator().manual_seed(seed)
    R_p, t_p, R, t, pts = _case(g, B=2, N=20)
    t_p = t + (t_p - t) * scale
    cpm = cosine_point_matching_loss(R_p, t_p, R, t, pts)
    l1 = point_matching_l1_loss(R_p, t_p, R, t, pts)
    assert -1.0 - 1e-12 <= cpm.item() <= 1.0 + 1e-12 and l1.item() >= 0.0
    # both are invariant to a common rigid motion of the camera
    Q = random_rotations(1, g)[0]
    s = torch.randn(3, generator=g, dtype=torch.float64) * 100
    moved = (Q @ R_p, t_p @ Q.T + s, Q @ R, t @ Q.T + s)
    assert cosine_point_matching_loss(*moved, pts).item() == pytest.approx(cpm.item(), abs=1e-9)
    # the L1 norm is not rotation invariant, but a common camera translation leaves it unchanged
    assert point_matching_l1_loss(R_p, t_p + s, R, t + s, pts).item() == pytest.approx(l1.item(), rel=1e-9)
    # symmetric never exceeds the plain loss (the identity is among the transforms)
    sR, st_ = symmetry_transforms(ZSYM, 60.0, dtype=torch.float64)
    assert cosine_point_matching_loss(R_p, t_p, R, t, pts, sym_R=sR, sym_t=st_) <= cpm + 1e-12
    assert point_matching_l1_loss(R_p, t_p, R, t, pts, sym_R=sR, sym_t=st_) <= l1 + 1e-12
