import pytest
import torch
import torch.nn.functional as F

from kspecpose.geometry import ViewpointBins
from kspecpose.models import RoughPoseOutput
from kspecpose.models.rough_loss import RoughPoseLoss, circular_neighbours, neighbour_soft_targets, rough_pose_loss


def _out(B=5, V=64, I=60, seed=0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    return RoughPoseOutput(
        torch.randn(B, V, generator=g, dtype=dtype), torch.randn(B, I, generator=g, dtype=dtype),
        torch.randn(B, 2, generator=g, dtype=dtype) * 0.1,
    )


def _targets(B=5, seed=1):
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 64, (B,), generator=g), torch.randint(0, 60, (B,), generator=g), torch.randn(B, 2, generator=g) * 0.1


def test_paper_loss_is_ce_plus_ce_plus_mse():
    out, (vp, ipr, off) = _out(), _targets()
    r = RoughPoseLoss(64, 60)(out, vp, ipr, off)
    ref_vp, ref_ipr = F.cross_entropy(out.vp_logits, vp), F.cross_entropy(out.ipr_logits, ipr)
    ref_off = F.mse_loss(out.offset, off)
    torch.testing.assert_close(r.vp, ref_vp)
    torch.testing.assert_close(r.ipr, ref_ipr)
    torch.testing.assert_close(r.offset, ref_off)
    torch.testing.assert_close(r.loss, ref_vp + ref_ipr + ref_off)


def test_class_weights_match_torch():
    out, (vp, ipr, off) = _out(), _targets()
    w_vp, w_ipr = torch.rand(64) + 0.1, torch.rand(60) + 0.1
    r = RoughPoseLoss(64, 60, vp_weights=w_vp, ipr_weights=w_ipr.tolist(), weights=(2.0, 0.5, 3.0))(out, vp, ipr, off)
    torch.testing.assert_close(r.vp, F.cross_entropy(out.vp_logits, vp, weight=w_vp))
    torch.testing.assert_close(r.ipr, F.cross_entropy(out.ipr_logits, ipr, weight=w_ipr))
    torch.testing.assert_close(r.loss, 2.0 * r.vp + 0.5 * r.ipr + 3.0 * r.offset)


def test_neighbour_smoothing_puts_mass_on_neighbours_only():
    bins = ViewpointBins(64, 60)
    nb = bins.viewpoint_neighbours(6)
    q = neighbour_soft_targets(torch.tensor([10]), 64, nb, 0.3)[0]
    torch.testing.assert_close(q.sum(), torch.tensor(1.0))
    assert q[10] == pytest.approx(0.7)
    assert torch.allclose(q[nb[10]], torch.full((6,), 0.05))
    assert int((q > 0).sum()) == 7
    ring = circular_neighbours(60, 2)
    assert sorted(ring[0].tolist()) == [1, 2, 58, 59]
    q = neighbour_soft_targets(torch.tensor([59]), 60, ring, 0.2)[0]
    assert q[0] == pytest.approx(0.05) and q[57] == pytest.approx(0.05) and q[59] == pytest.approx(0.8)


def test_smoothed_loss_prefers_near_misses():
    crit = RoughPoseLoss(64, 60, smoothing=0.2, n_vp_neighbours=6, ipr_radius=1)
    vp, ipr, off = torch.tensor([0]), torch.tensor([30]), torch.zeros(1, 2)

    def loss_for(vp_guess, ipr_guess):
        out = RoughPoseOutput(F.one_hot(torch.tensor([vp_guess]), 64).float() * 8, F.one_hot(torch.tensor([ipr_guess]), 60).float() * 8,
                              torch.zeros(1, 2))
        return crit(out, vp, ipr, off)

    near_vp = int(crit.vp_neighbours[0, 0])
    far_vp = int((ViewpointBins(64, 60).viewpoints @ ViewpointBins(64, 60).viewpoints[0]).argmin())
    assert loss_for(near_vp, 30).vp < loss_for(far_vp, 30).vp
    assert loss_for(0, 31).ipr < loss_for(0, 45).ipr
    # Without smoothing a near miss is as wrong as a far one.
    plain = RoughPoseLoss(64, 60)
    a = plain(RoughPoseOutput(torch.zeros(1, 64), F.one_hot(torch.tensor([31]), 60).float() * 8, torch.zeros(1, 2)), vp, ipr, off)
    b = plain(RoughPoseOutput(torch.zeros(1, 64), F.one_hot(torch.tensor([45]), 60).float() * 8, torch.zeros(1, 2)), vp, ipr, off)
    torch.testing.assert_close(a.ipr, b.ipr)


def test_gradcheck_float64():
    out = _out(B=3, V=8, I=6, dtype=torch.float64)
    vp, ipr, off = torch.tensor([0, 3, 7]), torch.tensor([5, 0, 2]), torch.randn(3, 2, dtype=torch.float64)
    ring_v, ring_i = circular_neighbours(8, 1), circular_neighbours(6, 1)
    w = torch.rand(8, dtype=torch.float64) + 0.5

    def f(a, b, c):
        return rough_pose_loss(RoughPoseOutput(a, b, c), vp, ipr, off, vp_weights=w, vp_neighbours=ring_v,
                               ipr_neighbours=ring_i, smoothing=0.1).loss

    assert torch.autograd.gradcheck(f, (out.vp_logits.requires_grad_(), out.ipr_logits.requires_grad_(), out.offset.requires_grad_()))


def test_bad_inputs_raise():
    out, (vp, ipr, off) = _out(), _targets()
    crit = RoughPoseLoss(64, 60)
    with pytest.raises(Exception):
        crit(out, vp[:3], ipr, off)
    with pytest.raises(Exception, match="out of range"):
        crit(out, vp + 64, ipr, off)
    with pytest.raises(Exception):
        crit(out, vp, ipr, off[:, :1])
    with pytest.raises(Exception, match="smoothing"):
        RoughPoseLoss(64, 60, smoothing=1.0)
    with pytest.raises(Exception, match="non-negative"):
        rough_pose_loss(out, vp, ipr, off, vp_weights=-torch.ones(64))
