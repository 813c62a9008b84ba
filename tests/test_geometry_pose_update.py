import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from kornia.geometry.conversions import axis_angle_to_rotation_matrix

from kspecpose.geometry import apply_pose_delta, pose_delta, project_points, transform_points
from tests.conftest import random_rotations

K = torch.tensor([[[600.0, 0.0, 320.0], [0.0, 610.0, 240.0], [0.0, 0.0, 1.0]]], dtype=torch.float64)


def _poses(n, seed):
    g = torch.Generator().manual_seed(seed)
    R = random_rotations(n, g)
    t = torch.cat([torch.randn(n, 2, generator=g, dtype=torch.float64) * 50, 300 + 200 * torch.rand(n, 1, generator=g, dtype=torch.float64)], 1)
    return R, t


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 100_000))
def test_pose_delta_round_trip(seed):
    R1, t1 = _poses(4, seed)
    R2, t2 = _poses(4, seed + 1)
    Kb = K.expand(4, 3, 3)
    d_rot, d_xy, d_z = pose_delta(R1, t1, R2, t2, Kb)
    R3, t3 = apply_pose_delta(R1, t1, d_rot, d_xy, d_z, Kb)
    assert torch.allclose(R3, R2, atol=1e-6)
    assert torch.allclose(t3, t2, atol=1e-6)


def test_rotation_is_about_object_centre_and_shift_is_in_pixels():
    R, t = _poses(2, 3)
    Kb = K.expand(2, 3, 3)
    dR = axis_angle_to_rotation_matrix(torch.tensor([[0.1, 0.2, 0.3], [0.0, 0.0, 1.0]], dtype=torch.float64))
    R2, t2 = apply_pose_delta(R, t, dR, torch.zeros(2, 2, dtype=torch.float64), torch.ones(2, dtype=torch.float64), Kb)
    assert torch.allclose(t2, t)  # the centre stays put
    assert torch.allclose(R2, dR @ R)
    _, t3 = apply_pose_delta(R, t, torch.zeros(2, 3, dtype=torch.float64), torch.tensor([[5.0, -3.0], [0.0, 0.0]], dtype=torch.float64), torch.tensor([1.0, 2.0], dtype=torch.float64), Kb)
    uv0 = project_points(transform_points(R, t, torch.zeros(1, 3, dtype=torch.float64)), Kb)
    uv1 = project_points(transform_points(R, t3, torch.zeros(1, 3, dtype=torch.float64)), Kb)
    assert torch.allclose(uv1 - uv0, torch.tensor([[[5.0, -3.0]], [[0.0, 0.0]]], dtype=torch.float64), atol=1e-8)
    assert torch.allclose(t3[:, 2], t[:, 2] * torch.tensor([1.0, 2.0], dtype=torch.float64))


def test_apply_pose_delta_gradcheck():
    R, t = _poses(2, 5)
    Kb = K.expand(2, 3, 3).clone()
    d_rot = torch.tensor([[0.1, -0.2, 0.05], [0.3, 0.1, -0.1]], dtype=torch.float64, requires_grad=True)
    d_xy = torch.tensor([[2.0, -1.0], [0.5, 3.0]], dtype=torch.float64, requires_grad=True)
    d_z = torch.tensor([1.1, 0.9], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, b, c: apply_pose_delta(R, t, a, b, c, Kb), (d_rot, d_xy, d_z))


def test_bad_inputs():
    R, t = _poses(2, 0)
    with pytest.raises(Exception):
        apply_pose_delta(R, t[:1], torch.zeros(2, 3), torch.zeros(2, 2), torch.ones(2), K.expand(2, 3, 3))
    with pytest.raises(Exception, match="non-finite"):
        apply_pose_delta(R, t * float("nan"), torch.zeros(2, 3), torch.zeros(2, 2), torch.ones(2), K.expand(2, 3, 3))
    with pytest.raises(Exception, match="d_z"):
        apply_pose_delta(R, t, torch.zeros(2, 3, dtype=torch.float64), torch.zeros(2, 2, dtype=torch.float64), torch.ones(3, dtype=torch.float64), K.expand(2, 3, 3))
