import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from kspecpose.geometry import ViewpointBins, fibonacci_sphere
from kspecpose.geometry.viewpoints import look_rotation, rotation_about_z
from tests.conftest import random_rotations


def test_fibonacci_sphere_unit_and_spread():
    v = fibonacci_sphere(64, dtype=torch.float64)
    assert v.shape == (64, 3)
    assert torch.allclose(v.norm(dim=1), torch.ones(64, dtype=torch.float64))
    # Quasi-uniform: the centroid is near the origin and no two points coincide.
    assert v.mean(0).norm() < 0.05
    d = torch.cdist(v, v) + torch.eye(64, dtype=torch.float64) * 10
    assert d.min() > 0.2


def test_fibonacci_sphere_rejects_bad_n():
    with pytest.raises(Exception, match="positive int"):
        fibonacci_sphere(0)


def test_bins_cardinality():
    bins = ViewpointBins(64, 60)
    assert bins.num_viewpoints == 64 and bins.num_inplane == 60 and bins.num_classes == 3840


def test_decode_encode_identity_all_classes():
    bins = ViewpointBins(64, 60)
    vp = torch.arange(64).repeat_interleave(60)
    ipr = torch.arange(60).repeat(64)
    R = bins.decode(vp, ipr)
    assert torch.allclose(R @ R.transpose(1, 2), torch.eye(3).expand(len(vp), 3, 3), atol=1e-5)
    assert torch.allclose(torch.linalg.det(R), torch.ones(len(vp)), atol=1e-5)
    vp2, ipr2 = bins.encode(R)
    assert torch.equal(vp2, vp) and torch.equal(ipr2, ipr)


def test_viewpoint_is_camera_direction_toward_object():
    # The camera looks along +z; the object-frame direction of that ray is R^T e_z.
    R = look_rotation(torch.tensor([[0.0, 0.0, -1.0]]))
    assert torch.allclose(R.transpose(1, 2) @ torch.tensor([0.0, 0.0, 1.0]), torch.tensor([[0.0, 0.0, -1.0]]), atol=1e-6)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_encode_is_nearest_bin(seed):
    bins = ViewpointBins(64, 60)
    R = random_rotations(8, torch.Generator().manual_seed(seed)).float()
    vp, ipr = bins.encode(R)
    v = bins.view_direction(R)
    # No viewpoint is closer than the chosen one.
    sims = v @ bins.viewpoints.T
    assert torch.all(sims.gather(1, vp[:, None]).squeeze(1) >= sims.max(1).values - 1e-6)
    # The remaining error of the bin centre is bounded by viewpoint spacing + half an in-plane step.
    Rb = bins.decode(vp, ipr)
    cos = ((Rb.transpose(1, 2) @ R).diagonal(dim1=1, dim2=2).sum(-1) - 1) / 2
    ang = torch.rad2deg(torch.acos(cos.clamp(-1, 1)))
    assert ang.max() < 40.0


def test_inplane_angle_roundtrip():
    bins = ViewpointBins(16, 12)
    theta = torch.tensor([0.0, 0.49, 1.0, 3.0, 6.2])
    R = rotation_about_z(theta) @ bins.bin_rotations[torch.zeros(5, dtype=torch.long)]
    vp, th = bins.encode_continuous(R)
    assert torch.all(vp == 0)
    assert torch.allclose(th, torch.remainder(theta, 2 * math.pi), atol=1e-5)


def test_decode_rejects_out_of_range():
    bins = ViewpointBins(8, 6)
    with pytest.raises(Exception, match="vp out of range"):
        bins.decode(torch.tensor([8]), torch.tensor([0]))
    with pytest.raises(Exception):
        bins.encode(torch.eye(3))


def test_neighbours():
    bins = ViewpointBins(64, 60)
    nb = bins.viewpoint_neighbours(6)
    assert nb.shape == (64, 6)
    assert not (nb == torch.arange(64)[:, None]).any()
