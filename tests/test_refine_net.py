"""RefineNet: pose / flow / mask heads, the delta conventions, ablation switches."""

from __future__ import annotations

import pytest
import torch

from kspecpose.geometry import apply_pose_delta, pose_delta
from kspecpose.models import RefineNet, RefineOutput


def test_outputs_and_identity_start():
    net = RefineNet(width=0.125)
    out = net(torch.rand(3, 5, 64, 64))
    assert out.d_rot.shape == (3, 3) and out.d_xy.shape == (3, 2) and out.d_z.shape == (3,)
    assert out.mask_logits.shape == (3, 1, 64, 64) and [f.shape[1] for f in out.flow] == [2] * 5
    assert out.crop_size == (64, 64)
    # The last pose layers start at zero: an untrained net leaves the pose unchanged.
    torch.testing.assert_close(out.rotation_matrix(), torch.eye(3).expand(3, 3, 3))
    torch.testing.assert_close(out.d_z, torch.ones(3))
    torch.testing.assert_close(out.d_xy, torch.zeros(3, 2))


def test_quaternion_and_scale_options():
    net = RefineNet(width=0.125, rot_repr="quaternion", z_repr="scale")
    with torch.no_grad():
        net.fc_rot.bias.copy_(torch.tensor([2.0, 0.3, -0.1, 0.2]))
        net.fc_trans.bias.copy_(torch.tensor([0.0, 0.0, -5.0]))
    out = net(torch.rand(2, 5, 64, 64))
    assert out.d_rot.shape == (2, 4)
    torch.testing.assert_close(out.d_rot.norm(dim=1), torch.ones(2))
    R = out.rotation_matrix()
    torch.testing.assert_close(R @ R.mT, torch.eye(3).expand(2, 3, 3), atol=1e-5, rtol=0)
    assert (out.d_z == 0.1).all()  # 'scale' is floored so the depth stays positive


def test_ablation_switches():
    # Batches of 2: batch norm in training mode needs more than one value per channel at 1 x 1.
    out = RefineNet(width=0.125, use_flow=False)(torch.rand(2, 5, 64, 64))
    assert out.flow is None and out.mask_logits is not None
    out = RefineNet(width=0.125, use_mask=False)(torch.rand(2, 5, 64, 64))
    assert out.mask_logits is None and out.flow is not None
    net = RefineNet(width=0.125, use_flow=False, use_mask=False)
    out = net(torch.rand(2, 5, 64, 64))
    assert out.flow is None and out.mask_logits is None and not net.backbone.has_decoder
    assert RefineNet(**net.config).config == net.config


def test_d_xy_is_normalised_by_the_crop_size():
    K = torch.tensor([[[200.0, 0.0, 47.5], [0.0, 200.0, 47.5], [0.0, 0.0, 1.0]]], dtype=torch.float64)
    R, t = torch.eye(3, dtype=torch.float64)[None], torch.tensor([[0.0, 0.0, 300.0]], dtype=torch.float64)
    out = RefineOutput(
        d_rot=torch.zeros(1, 3, dtype=torch.float64),
        d_xy=torch.tensor([[0.25, -0.125]], dtype=torch.float64),
        d_z=torch.ones(1, dtype=torch.float64),
        crop_size=(96, 96),
    )
    torch.testing.assert_close(out.pixel_shift(), torch.tensor([[24.0, -12.0]], dtype=torch.float64))
    R2, t2 = out.apply(R, t, K)
    _, d_xy, _ = pose_delta(R, t, R2, t2, K)
    torch.testing.assert_close(d_xy, torch.tensor([[24.0, -12.0]], dtype=torch.float64))


def test_apply_gradcheck():
    K = torch.tensor([[[200.0, 0.0, 31.5], [0.0, 210.0, 30.5], [0.0, 0.0, 1.0]]], dtype=torch.float64)
    R, t = torch.eye(3, dtype=torch.float64)[None], torch.tensor([[5.0, -3.0, 300.0]], dtype=torch.float64)

    def f(d_rot, d_xy, d_z):
        out = RefineOutput(d_rot=d_rot, d_xy=d_xy, d_z=d_z, crop_size=(64, 64))
        R2, t2 = out.apply(R, t, K)
        return R2, t2

    args = (
        torch.tensor([[0.1, -0.2, 0.05]], dtype=torch.float64, requires_grad=True),
        torch.tensor([[0.02, 0.01]], dtype=torch.float64, requires_grad=True),
        torch.tensor([1.1], dtype=torch.float64, requires_grad=True),
    )
    assert torch.autograd.gradcheck(f, args)
    # apply == apply_pose_delta with the pixel shift
    R2, t2 = f(*args)
    R3, t3 = apply_pose_delta(R, t, args[0], args[1] * 64, args[2], K)
    torch.testing.assert_close(t2, t3)


def test_backward_reaches_every_head():
    net = RefineNet(width=0.125)
    out = net(torch.rand(2, 5, 64, 64))
    (out.d_rot.sum() + out.d_xy.sum() + out.d_z.sum() + out.mask_logits.mean() + out.flow[0].mean()).backward()
    for p in (net.fc_rot.weight, net.fc_trans.weight, net.mask_head[-1].weight, net.backbone.predict_flow2.weight):
        assert p.grad is not None and p.grad.abs().sum() > 0


def test_errors():
    with pytest.raises(Exception, match="rot_repr"):
        RefineNet(rot_repr="euler")
    with pytest.raises(Exception, match="z_repr"):
        RefineNet(z_repr="linear")
    with pytest.raises(Exception, match="must share batch and size"):
        RefineNet.make_input(torch.rand(1, 3, 64, 64), torch.rand(1, 1, 32, 32), torch.rand(1, 1, 64, 64))
    x = RefineNet.make_input(torch.rand(1, 3, 8, 8), torch.rand(1, 1, 8, 8), torch.ones(1, 1, 8, 8, dtype=torch.bool))
    assert x.shape == (1, 5, 8, 8) and x.dtype == torch.float32


def test_skip_mask_head_is_full_resolution_and_sees_the_input():
    net = RefineNet(width=0.125, mask_head="skip")
    assert net.config["mask_head"] == "skip" and RefineNet(**net.config).mask_head_kind == "skip"
    x = torch.rand(2, 5, 64, 48, requires_grad=True)
    out = net(x)
    assert out.mask_logits.shape == (2, 1, 64, 48)
    # One output pixel depends on the input pixel under it through the full-resolution skip, not only through the
    # 1/4 decoder: its gradient is largest at that pixel's neighbourhood.
    out.mask_logits[0, 0, 30, 20].backward()
    g = x.grad[0].abs().sum(0)
    assert g[29:32, 19:22].sum() > 0 and float(g[30, 20]) >= 0.05 * float(g.max())
    for p in (net.mask_head.at_quarter[0].weight, net.mask_head.at_half[0].weight, net.mask_head.at_full[-1].weight):
        assert p.grad is not None and p.grad.abs().sum() > 0
    with pytest.raises(Exception, match="mask_head"):
        RefineNet(mask_head="half")
