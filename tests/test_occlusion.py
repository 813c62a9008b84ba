"""Poses of one image against each other (kspecpose.occlusion): visible shares, hidden poses, the estimator's filter."""

import pytest
import torch
import trimesh
from kornia.core.exceptions import BaseError, ShapeError

from kspecpose.objects import ObjectModel
from kspecpose.occlusion import OcclusionCheck, hidden_poses, occluder_pairs, visible_fractions
from kspecpose.pipeline import PoseEstimate, PoseEstimator

K = torch.tensor([[300.0, 0.0, 63.5], [0.0, 300.0, 47.5], [0.0, 0.0, 1.0]])


def _layer(shape, rows, cols, z):
    d = torch.zeros(shape)
    d[rows, cols] = z
    return d


@pytest.fixture(scope="module")
def part():
    return {1: ObjectModel.from_trimesh(trimesh.creation.box((20.0, 20.0, 20.0)), obj_id=1, name="cube")}


def test_visible_fractions_smoke_and_conventions():
    a = _layer((4, 10), slice(None), slice(0, 5), 100.0)  # left half, near
    b = _layer((4, 10), slice(None), slice(None), 300.0)  # everything, far: half behind a
    c = _layer((4, 10), slice(None), slice(5, 10), 300.0)  # right half, as far as b: equal depths hide nothing
    v = visible_fractions(torch.stack([a, b, c]))
    torch.testing.assert_close(v, torch.tensor([1.0, 0.5, 1.0]))
    # A pose not allowed to hide another hides nothing, but still gets its own share.
    allowed = torch.ones(3, 3, dtype=torch.bool)
    allowed[0] = False
    v = visible_fractions(torch.stack([a, b, c]), occluders=allowed)
    torch.testing.assert_close(v, torch.tensor([1.0, 1.0, 1.0]))
    # One pose alone, and a pose with no pixel at all, are fully visible.
    torch.testing.assert_close(visible_fractions(b[None]), torch.ones(1))
    torch.testing.assert_close(visible_fractions(torch.stack([a, torch.zeros(4, 10)])), torch.ones(2))


def test_hidden_poses_removes_the_least_visible_first():
    # C (near) hides most of A; A's one visible row lies over B. A goes first (5 % visible), and B, freed, stays.
    shape = (20, 10)
    b = _layer(shape, slice(0, 1), slice(None), 300.0)
    a = _layer(shape, slice(None), slice(0, 9), 100.0)
    c = _layer(shape, slice(1, None), slice(None), 50.0)
    hidden, vis = hidden_poses(torch.stack([a, b, c]), 0.15)
    assert hidden.tolist() == [True, False, False]
    torch.testing.assert_close(vis[1:], torch.ones(2))
    # Judged all at once, B (10 % visible behind A) would have gone too.
    assert float(visible_fractions(torch.stack([a, b, c]))[1]) == pytest.approx(0.1)
    # 0 hides nothing.
    assert not hidden_poses(torch.stack([a, b, c]), 0.0)[0].any()


def test_exceptions():
    with pytest.raises(ShapeError):
        visible_fractions(torch.zeros(3, 4))
    with pytest.raises(BaseError, match="occluders"):
        visible_fractions(torch.zeros(2, 3, 4), occluders=torch.ones(3, 3, dtype=torch.bool))
    with pytest.raises(BaseError, match="scores"):
        occluder_pairs(torch.tensor([1.0, 2.0]), torch.ones(2), torch.ones(3), 0.5, 0.1)
    with pytest.raises(BaseError, match="depth_margin"):
        OcclusionCheck(0.15, depth_margin=-1.0)
    with pytest.raises(BaseError, match="hidden_below"):
        hidden_poses(torch.zeros(2, 3, 4), 1.5)
    with pytest.raises(BaseError, match="hidden_below"):
        OcclusionCheck(-0.1)
    with pytest.raises(BaseError, match="max_side"):
        OcclusionCheck(0.15, max_side=4)


def test_only_a_nearer_better_verified_pose_hides_another():
    z, d = torch.tensor([300.0, 420.0, 305.0, 150.0]), torch.full((4,), 75.0)
    pairs = occluder_pairs(z, d, torch.tensor([0.83, 0.88, 0.80, 0.40]), 0.5, 0.1)
    # 0 hides 1 (120 mm nearer, 0.05 lower); 0 and 2 are one part posed twice (5 mm apart); 3 is near but verifies
    # 0.4, so it hides nothing it is in front of.
    assert pairs[0, 1] and not pairs[0, 2] and not pairs[2, 0] and not pairs[3].any()
    assert not pairs.diagonal().any()
    assert occluder_pairs(z, d, None, 0.5, 0.1)[3].tolist() == [True, True, True, False]


def test_occlusion_check_renders_at_a_reduced_size_with_the_same_shares(part):
    # A cube half behind a nearer one: the share is the same at the image's size and at a quarter of it.
    R = torch.eye(3).expand(2, 3, 3)
    t = torch.tensor([[-10.0, 0.0, 200.0], [0.0, 0.0, 400.0]])
    _, full = OcclusionCheck(0.15, max_side=128)(part, [1, 1], R, t, K, (96, 128))
    hidden, small = OcclusionCheck(0.15, max_side=32)(part, [1, 1], R, t, K, (96, 128))
    assert float(full[0]) == pytest.approx(1.0) and 0.2 < float(full[1]) < 0.8
    assert float(small[1]) == pytest.approx(float(full[1]), abs=0.1)
    assert not hidden.any()
    h, v = OcclusionCheck(0.15)(part, [], torch.zeros(0, 3, 3), torch.zeros(0, 3), K, (96, 128))
    assert h.numel() == 0 and v.numel() == 0


def test_the_estimator_drops_a_pose_hidden_behind_another(part):
    est = PoseEstimator(part, rough="template", device="cpu")
    R = torch.eye(3).expand(3, 3, 3)
    t = torch.tensor([[0.0, 0.0, 200.0], [0.0, 0.0, 500.0], [60.0, 0.0, 300.0]])  # the second wholly behind the first
    ests = [PoseEstimate(1, R[i], t[i], 0.9, torch.zeros(4)) for i in range(3)]
    kept = est._drop_hidden(ests, torch.ones(3, dtype=torch.long), R, t, K, (96, 128))
    assert [float(e.t[2]) for e in kept] == [200.0, 300.0]
    # The same pose in front verified far worse than the one behind it hides nothing.
    doubtful = [PoseEstimate(1, R[i], t[i], s, torch.zeros(4)) for i, s in enumerate([0.3, 0.9, 0.9])]
    assert len(est._drop_hidden(doubtful, torch.ones(3, dtype=torch.long), R, t, K, (96, 128))) == 3
    assert all(e.visible_fraction == pytest.approx(1.0) for e in kept)
    assert "visible_fraction" in kept[0].to_json()
    off = PoseEstimator(part, rough="template", device="cpu", hidden_below=0.0)
    assert off.occlusion is None
    with pytest.raises(BaseError, match="hidden_below"):
        PoseEstimator(part, rough="template", device="cpu", hidden_below=-0.1)
    assert len(off._drop_hidden([PoseEstimate(1, R[i], t[i], 0.9, torch.zeros(4)) for i in range(3)], torch.ones(3, dtype=torch.long), R, t, K, (96, 128))) == 3
