import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from kspecpose.geometry import canonical_pose, symmetry_transforms
from tests.conftest import random_rotations

CYL = {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}], "symmetries_discrete": [[1, 0, 0, 0, 0, -1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1]]}


def _hex_nut_sym():
    out = []
    for k in range(1, 6):
        a = 2 * math.pi * k / 6
        out.append([math.cos(a), -math.sin(a), 0, 0, math.sin(a), math.cos(a), 0, 0, 0, 0, 1, 0, 0, 0, 0, 1])
    for k in range(6):
        a = 2 * math.pi * k / 6
        # 180 degree flips about in-plane axes at angle a/2
        c, s = math.cos(a), math.sin(a)
        out.append([c, s, 0, 0, s, -c, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1])
    return {"symmetries_discrete": out}


OFFSET_CYL = {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [5.0, -2.0, 0.0]}]}


def test_symmetry_transforms_cardinality_and_identity():
    R, t = symmetry_transforms(CYL, max_step_deg=10)
    assert R.shape == (72, 3, 3) and t.shape == (72, 3)
    assert torch.allclose(R[0], torch.eye(3)) and torch.allclose(t[0], torch.zeros(3))
    R, t = symmetry_transforms(_hex_nut_sym())
    assert R.shape[0] == 12
    R, t = symmetry_transforms(None)
    assert R.shape[0] == 1


def test_offset_axis_keeps_offset_point_fixed():
    R, t = symmetry_transforms(OFFSET_CYL, max_step_deg=30)
    p = torch.tensor([5.0, -2.0, 7.0])
    assert torch.allclose(R @ p + t, p.expand(len(R), 3), atol=1e-5)


def test_bad_symmetry_entries():
    with pytest.raises(Exception, match="16 numbers"):
        symmetry_transforms({"symmetries_discrete": [[1, 0, 0]]})
    with pytest.raises(Exception, match="axis"):
        symmetry_transforms({"symmetries_continuous": [{"offset": [0, 0, 0]}]})


@pytest.mark.parametrize("sym", [CYL, _hex_nut_sym(), OFFSET_CYL])
@settings(max_examples=15, deadline=None, derandomize=True)
@given(seed=st.integers(0, 100_000))
def test_canonical_pose_invariant_under_symmetry(sym, seed):
    g = torch.Generator().manual_seed(seed)
    R = random_rotations(3, g)
    t = torch.randn(3, 3, generator=g, dtype=torch.float64) * 20 + torch.tensor([0, 0, 400.0], dtype=torch.float64)
    Rs, ts = symmetry_transforms(sym, max_step_deg=7.0, dtype=torch.float64)
    idx = torch.randint(len(Rs), (3,), generator=g)
    # An equivalent pose: the object first moved by one of its symmetries.
    R2 = R @ Rs[idx]
    t2 = torch.einsum("bij,bj->bi", R, ts[idx]) + t
    Rc1, tc1 = canonical_pose(R, t, sym)
    Rc2, tc2 = canonical_pose(R2, t2, sym)
    assert torch.allclose(Rc1, Rc2, atol=1e-6)
    assert torch.allclose(tc1, tc2, atol=1e-4)


def test_canonical_pose_multi_axis_fallback_is_close():
    # Two continuous axes (a sphere-like part) fall back to the discretised search over symmetry_transforms.
    sym = {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}, {"axis": [1, 0, 0], "offset": [0, 0, 0]}]}
    g = torch.Generator().manual_seed(4)
    R = random_rotations(4, g)
    t = torch.tensor([[0.0, 0.0, 300.0]] * 4, dtype=torch.float64)
    Rc, _ = canonical_pose(R, t, sym, max_step_deg=10.0)
    Rs, _ = symmetry_transforms(sym, max_step_deg=10.0, dtype=torch.float64)
    # The representative is R composed with one member of the discretised set, the one nearest the identity.
    cand = torch.einsum("bij,sjk->bsik", R, Rs)
    best = cand.diagonal(dim1=-2, dim2=-1).sum(-1).max(dim=1).values
    assert torch.allclose(Rc.diagonal(dim1=1, dim2=2).sum(-1), best)
    assert torch.all(best >= R.diagonal(dim1=1, dim2=2).sum(-1) - 1e-9)


def test_canonical_pose_is_an_equivalent_pose():
    g = torch.Generator().manual_seed(1)
    R = random_rotations(5, g)
    t = torch.tensor([[0.0, 0.0, 300.0]] * 5, dtype=torch.float64)
    Rc, tc = canonical_pose(R, t, OFFSET_CYL)
    # Points on the symmetry axis map to the same camera points.
    p = torch.tensor([5.0, -2.0, 3.0], dtype=torch.float64)
    assert torch.allclose(Rc @ p + tc, R @ p + t, atol=1e-6)
    # Canonical pose is closer to identity than the input.
    assert torch.all(Rc.diagonal(dim1=1, dim2=2).sum(-1) >= R.diagonal(dim1=1, dim2=2).sum(-1) - 1e-9)


def test_no_symmetry_is_identity():
    R = random_rotations(2, torch.Generator().manual_seed(2))
    t = torch.ones(2, 3, dtype=torch.float64)
    Rc, tc = canonical_pose(R, t, {})
    assert torch.allclose(Rc, R) and torch.allclose(tc, t)
