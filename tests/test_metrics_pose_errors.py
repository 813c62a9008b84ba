import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from kspecpose.geometry import symmetry_transforms
from kspecpose.metrics import (
    add,
    add_s,
    mspd,
    mssd,
    nearest_distances,
    pad_symmetries,
    rotation_error_deg,
    translation_error,
)
from tests.conftest import random_rotations

# --- bop_toolkit_lib.pose_error, written out in numpy as the reference --------------------------------


def _tr(pts, R, t):
    return pts @ R.T + t


def _proj(pts, K, R, t):
    x = _tr(pts, R, t) @ K.T
    return x[:, :2] / x[:, 2:]


def bop_adi(R_e, t_e, R_g, t_g, pts):
    d, _ = cKDTree(_tr(pts, R_e, t_e)).query(_tr(pts, R_g, t_g), k=1)
    return d.mean()


def bop_mssd(R_e, t_e, R_g, t_g, pts, syms):
    pe = _tr(pts, R_e, t_e)
    return min(np.linalg.norm(pe - _tr(pts, R_g @ sR, R_g @ st + t_g), axis=1).max() for sR, st in syms)


def bop_mspd(R_e, t_e, R_g, t_g, K, pts, syms):
    pe = _proj(pts, K, R_e, t_e)
    return min(np.linalg.norm(pe - _proj(pts, K, R_g @ sR, R_g @ st + t_g), axis=1).max() for sR, st in syms)


def bop_re(R_e, R_g):
    return math.degrees(math.acos(min(1.0, max(-1.0, 0.5 * (np.trace(R_e @ R_g.T) - 1.0)))))


def _rz(deg, dtype=torch.float64):
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=dtype)


def _random_case(g, B=4, N=300, dtype=torch.float64):
    pts = torch.randn(N, 3, generator=g, dtype=dtype) * torch.tensor([40.0, 25.0, 10.0], dtype=dtype)
    R_gt = random_rotations(B, g, dtype)
    t_gt = torch.randn(B, 3, generator=g, dtype=dtype) * 50 + torch.tensor([0.0, 0.0, 800.0], dtype=dtype)
    R_est = random_rotations(B, g, dtype)
    t_est = t_gt + torch.randn(B, 3, generator=g, dtype=dtype) * 5
    return R_est, t_est, R_gt, t_gt, pts


# --- ADD ----------------------------------------------------------------------------------------------


def test_add_translation_only_offset_is_offset_norm(rng):
    pts = torch.randn(200, 3, generator=rng)
    R = random_rotations(3, rng, torch.float32)
    t = torch.tensor([[0.0, 0.0, 500.0]]).repeat(3, 1)
    off = torch.tensor([[3.0, 4.0, 0.0], [0.0, 0.0, 2.0], [1.0, 2.0, 2.0]])
    assert torch.allclose(add(R, t + off, R, t, pts), torch.tensor([5.0, 2.0, 3.0]), atol=1e-4)


def test_add_rotation_about_axis_hand_computed():
    # Points on the unit circle in z=0, rotated 90 deg about z: each moves by sqrt(2).
    pts = torch.tensor([[1.0, 0, 0], [0, 1.0, 0], [-1.0, 0, 0], [0, -1.0, 0]], dtype=torch.float64)
    e = add(_rz(90)[None], torch.zeros(1, 3, dtype=torch.float64), torch.eye(3, dtype=torch.float64)[None],
            torch.zeros(1, 3, dtype=torch.float64), pts)
    assert torch.allclose(e, torch.tensor([math.sqrt(2)], dtype=torch.float64))


def test_add_per_sample_points_and_gradients(rng):
    R_e, t_e, R_g, t_g, pts = _random_case(rng, B=2, N=50)
    per_sample = torch.stack([pts, 2 * pts])
    e = add(R_e, t_e, R_g, t_g, per_sample)
    assert e.shape == (2,)
    assert torch.allclose(e[0], add(R_e[:1], t_e[:1], R_g[:1], t_g[:1], pts)[0])
    t = t_e.clone().requires_grad_(True)
    add(R_e, t, R_g, t_g, pts).sum().backward()
    assert torch.isfinite(t.grad).all()


def test_add_casts_points_to_pose_dtype(rng):
    R_e, t_e, R_g, t_g, pts = _random_case(rng)
    assert add(R_e, t_e, R_g, t_g, pts.float()).dtype == torch.float64


@pytest.mark.parametrize(
    "bad, match",
    [
        (dict(points=torch.zeros(10, 2)), "points: expected shape"),
        (dict(points=torch.zeros(3, 10, 3)), "batch size 3"),
        (dict(points=torch.zeros(0, 3)), "at least one point"),
        (dict(points=torch.full((4, 3), float("nan"))), "non-finite"),
        (dict(R_est=torch.eye(3)[None].repeat(2, 1, 1)), "batch size"),
        (dict(t_gt=torch.zeros(1, 4)), "Shape"),
        (dict(R_est=torch.eye(3, dtype=torch.long)[None]), "floating point"),
        (dict(R_est=np.eye(3)[None]), "torch.Tensor"),
    ],
)
def test_pose_error_input_errors(bad, match):
    args = dict(R_est=torch.eye(3)[None], t_est=torch.zeros(1, 3), R_gt=torch.eye(3)[None], t_gt=torch.zeros(1, 3),
                points=torch.zeros(5, 3))
    args.update(bad)
    for fn in (add, add_s, mssd):
        with pytest.raises(Exception, match=match):
            fn(**args)


# --- ADD-S --------------------------------------------------------------------------------------------


def test_add_s_symmetric_flip_is_zero_but_add_is_not():
    # A set symmetric under 180 deg about z: the flipped pose is indistinguishable for ADD-S only.
    half = torch.tensor([[30.0, 5.0, 2.0], [10.0, -20.0, 7.0], [3.0, 3.0, -9.0]], dtype=torch.float64)
    pts = torch.cat([half, half * torch.tensor([-1.0, -1.0, 1.0], dtype=torch.float64)])
    R_gt = random_rotations(1, torch.Generator().manual_seed(3))
    t = torch.tensor([[10.0, -5.0, 700.0]], dtype=torch.float64)
    R_est = R_gt @ _rz(180)
    assert add_s(R_est, t, R_gt, t, pts, backend="torch").item() < 1e-9
    assert add_s(R_est, t, R_gt, t, pts, backend="kdtree").item() < 1e-9
    assert add(R_est, t, R_gt, t, pts).item() > 10.0


@pytest.mark.parametrize("backend", ["torch", "kdtree", "auto"])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_add_s_matches_bop_ckdtree_reference(rng, backend, dtype):
    R_e, t_e, R_g, t_g, pts = _random_case(rng, B=5, N=400)
    ref = np.array([bop_adi(*(x[b].numpy() for x in (R_e, t_e, R_g, t_g)), pts.numpy()) for b in range(5)])
    got = add_s(R_e.to(dtype), t_e.to(dtype), R_g.to(dtype), t_g.to(dtype), pts.to(dtype), backend=backend)
    assert got.dtype == dtype and got.shape == (5,)
    tol = 1e-9 if dtype == torch.float64 else 2e-3
    np.testing.assert_allclose(got.double().numpy(), ref, rtol=tol, atol=tol)


def test_add_s_small_chunks_equal_one_chunk(rng):
    R_e, t_e, R_g, t_g, pts = _random_case(rng, B=3, N=257)
    one = add_s(R_e, t_e, R_g, t_g, pts, backend="torch", chunk_elements=10**9)
    tiny = add_s(R_e, t_e, R_g, t_g, pts, backend="torch", chunk_elements=1000)
    per_sample = add_s(R_e, t_e, R_g, t_g, pts.expand(3, -1, -1), backend="torch", chunk_elements=1000)
    assert torch.allclose(one, tiny) and torch.allclose(one, per_sample)


def test_add_s_non_orthonormal_rotation_uses_direct_form(rng):
    # bop_toolkit accepts any 3x3; the fast model-frame path must not be used for a scaled matrix.
    R_e, t_e, R_g, t_g, pts = _random_case(rng, B=2, N=200)
    R_scaled = R_e * 1.1
    ref = [bop_adi(R_scaled[b].numpy(), t_e[b].numpy(), R_g[b].numpy(), t_g[b].numpy(), pts.numpy()) for b in range(2)]
    for backend in ("torch", "kdtree"):
        np.testing.assert_allclose(add_s(R_scaled, t_e, R_g, t_g, pts, backend=backend).numpy(), ref, rtol=1e-9)


def test_add_s_is_at_most_add_and_zero_at_gt(rng):
    R_e, t_e, R_g, t_g, pts = _random_case(rng)
    assert (add_s(R_e, t_e, R_g, t_g, pts) <= add(R_e, t_e, R_g, t_g, pts) + 1e-9).all()
    assert add_s(R_g, t_g, R_g, t_g, pts).abs().max() < 1e-9


def test_add_s_auto_keeps_gradients_on_cpu(rng):
    R_e, t_e, R_g, t_g, pts = _random_case(rng, B=2, N=60)
    t = t_e.clone().requires_grad_(True)
    e = add_s(R_e, t, R_g, t_g, pts)
    e.sum().backward()
    assert torch.isfinite(t.grad).all() and t.grad.abs().sum() > 0


def test_nearest_distances_rejects_bad_args():
    with pytest.raises(Exception, match="backend"):
        nearest_distances(torch.zeros(1, 2, 3), torch.zeros(3, 3), backend="faiss")
    with pytest.raises(Exception, match="queries"):
        nearest_distances(torch.zeros(2, 3), torch.zeros(3, 3))
    with pytest.raises(Exception, match="batch size"):
        nearest_distances(torch.zeros(2, 2, 3), torch.zeros(3, 3, 3))


# --- MSSD / MSPD --------------------------------------------------------------------------------------


def _cylinder_like(g, n=200, dtype=torch.float64):
    # Rings around z at heights -h, +h: continuous symmetry about z, plus the flip about x.
    a = torch.rand(n, generator=g, dtype=dtype) * 2 * math.pi
    z = torch.where(torch.arange(n) % 2 == 0, 10.0, -10.0).to(dtype)
    return torch.stack([30 * a.cos(), 30 * a.sin(), z], dim=1)


CYL_SYM = {
    "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}],
    "symmetries_discrete": [[1, 0, 0, 0, 0, -1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1]],
}


def test_mssd_zero_at_symmetric_equivalent_pose(rng):
    pts = _cylinder_like(rng)
    sR, st = symmetry_transforms(CYL_SYM, 10.0, dtype=torch.float64)
    R_gt = random_rotations(2, rng)
    t_gt = torch.tensor([[0.0, 0.0, 600.0], [20.0, 0.0, 900.0]], dtype=torch.float64)
    # Pick two of the discretised transforms so the equivalence is exact on the sampled points.
    R_est = torch.stack([R_gt[0] @ sR[7], R_gt[1] @ sR[40]])
    t_est = torch.stack([R_gt[0] @ st[7], R_gt[1] @ st[40]]) + t_gt
    assert mssd(R_est, t_est, R_gt, t_gt, pts, sR, st).abs().max() < 1e-9
    assert (mssd(R_est, t_est, R_gt, t_gt, pts) > 1.0).all()  # without symmetries it is not zero
    K = torch.tensor([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]], dtype=torch.float64)
    assert mspd(R_est, t_est, R_gt, t_gt, K, pts, sR, st).abs().max() < 1e-6


def test_mssd_mspd_match_bop_reference(rng):
    R_e, t_e, R_g, t_g, pts = _random_case(rng, B=3, N=100)
    sR, st = symmetry_transforms(CYL_SYM, 30.0, dtype=torch.float64)
    st = st + torch.randn(st.shape, generator=rng, dtype=torch.float64)  # exercise the translation part
    syms = list(zip(sR.numpy(), st.numpy()))
    K = torch.tensor([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1]], dtype=torch.float64)
    got_ssd = mssd(R_e, t_e, R_g, t_g, pts, sR, st, chunk_elements=5000)  # several chunks over S
    got_spd = mspd(R_e, t_e, R_g, t_g, K, pts, sR, st, chunk_elements=5000)
    for b in range(3):
        args = [x[b].numpy() for x in (R_e, t_e, R_g, t_g)]
        assert got_ssd[b].item() == pytest.approx(bop_mssd(*args, pts.numpy(), syms), rel=1e-10)
        assert got_spd[b].item() == pytest.approx(bop_mspd(*args[:4], K.numpy(), pts.numpy(), syms), rel=1e-9)


def test_mspd_translation_offset_in_pixels():
    K = torch.tensor([[[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]]])
    R = torch.eye(3)[None]
    pts = torch.randn(20, 3)
    e = mspd(R, torch.tensor([[2.0, 0, 1000]]), R, torch.tensor([[0.0, 0, 1000]]), K, pts * 1e-3)
    assert e.item() == pytest.approx(1.0, rel=1e-3)


def test_mssd_padded_per_sample_symmetries(rng):
    pts = _cylinder_like(rng, 64)
    sR, st = symmetry_transforms(CYL_SYM, 45.0, dtype=torch.float64)
    I = (torch.eye(3, dtype=torch.float64)[None], torch.zeros(1, 3, dtype=torch.float64))
    pR, pt, mask = pad_symmetries([(sR, st), I])
    R_gt = random_rotations(2, rng)
    t_gt = torch.zeros(2, 3, dtype=torch.float64)
    R_est = R_gt @ sR[3]
    e = mssd(R_est, t_gt, R_gt, t_gt, pts, pR, pt, sym_mask=mask)
    assert e[0] < 1e-9 and e[1] > 1.0  # sample 1 is not symmetric: padding must not count
    with pytest.raises(Exception, match="sym_mask"):
        mssd(R_est, t_gt, R_gt, t_gt, pts, pR, pt, sym_mask=torch.zeros_like(mask))
    with pytest.raises(Exception, match="sym_t"):
        mssd(R_est, t_gt, R_gt, t_gt, pts, sR, st[:2])


def test_mspd_rejects_bad_intrinsics():
    R, t = torch.eye(3)[None], torch.tensor([[0.0, 0, 100]])
    with pytest.raises(Exception, match="focal"):
        mspd(R, t, R, t, torch.zeros(3, 3), torch.zeros(2, 3))


# --- rotation / translation errors --------------------------------------------------------------------


@pytest.mark.parametrize("deg", [0.0, 1e-4, 0.5, 45.0, 90.0, 179.0, 180.0])
def test_rotation_error_hand_computed(deg):
    R_gt = random_rotations(1, torch.Generator().manual_seed(1))
    axis = torch.nn.functional.normalize(torch.tensor([[1.0, 2.0, -0.5]], dtype=torch.float64), dim=1)
    from kornia.geometry.conversions import axis_angle_to_rotation_matrix

    dR = axis_angle_to_rotation_matrix(axis * math.radians(deg))
    e = rotation_error_deg(dR @ R_gt, R_gt)
    assert e.item() == pytest.approx(deg, abs=1e-7)


def test_rotation_error_matches_bop_re(rng):
    R1, R2 = random_rotations(16, rng), random_rotations(16, rng)
    e = rotation_error_deg(R1, R2)
    ref = [bop_re(R1[i].numpy(), R2[i].numpy()) for i in range(16)]
    np.testing.assert_allclose(e.numpy(), ref, atol=1e-6)


def test_translation_error():
    assert torch.allclose(translation_error(torch.tensor([[1.0, 2, 2], [0, 0, 0]]), torch.zeros(2, 3)),
                          torch.tensor([3.0, 0.0]))
    with pytest.raises(Exception, match="t_gt"):
        translation_error(torch.zeros(2, 3), torch.zeros(2, 2))


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), shift=st.floats(-500, 500))
def test_errors_invariant_to_a_common_camera_motion(seed, shift):
    g = torch.Generator().manual_seed(seed)
    R_e, t_e, R_g, t_g, pts = _random_case(g, B=2, N=64)
    Q = random_rotations(1, g)[0]
    s = torch.tensor([shift, -shift, 0.5 * shift], dtype=torch.float64)
    moved = (Q @ R_e, t_e @ Q.T + s, Q @ R_g, t_g @ Q.T + s)
    for fn in (add, add_s):
        assert torch.allclose(fn(*moved, pts), fn(R_e, t_e, R_g, t_g, pts), atol=1e-8)
    assert torch.allclose(rotation_error_deg(moved[0], moved[2]), rotation_error_deg(R_e, R_g), atol=1e-6)
