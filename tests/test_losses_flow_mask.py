import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from kspecpose.losses import flow_epe_loss, mask_iou, mask_loss, upsample_flow


def test_flow_epe_hand_computed_and_valid_mask():
    gt = torch.zeros(2, 2, 8, 8)
    pred = torch.zeros(2, 2, 8, 8)
    pred[:, 0] = 3.0
    pred[:, 1] = 4.0
    valid = torch.zeros(2, 1, 8, 8, dtype=torch.bool)
    valid[0, :, :4] = True  # only these pixels count
    pred[1] = 100.0  # invalid everywhere in sample 1
    assert flow_epe_loss(pred, gt, valid).item() == pytest.approx(5.0)
    assert flow_epe_loss(pred[:1], gt[:1]).item() == pytest.approx(5.0)


def test_flow_epe_low_resolution_prediction_is_upsampled_and_rescaled():
    # A constant flow of (1, 1) px at quarter resolution is (4, 4) px at full resolution.
    pred = torch.ones(1, 2, 4, 4)
    gt = torch.full((1, 2, 16, 16), 4.0)
    assert flow_epe_loss(pred, gt).item() == pytest.approx(0.0, abs=1e-6)
    up = upsample_flow(torch.ones(1, 2, 4, 8), (8, 32))
    assert torch.allclose(up[:, 0], torch.full((1, 8, 32), 4.0)) and torch.allclose(up[:, 1], torch.full((1, 8, 32), 2.0))


def test_flow_epe_garbage_in_invalid_pixels_and_empty_valid():
    gt = torch.zeros(1, 2, 4, 4)
    gt[..., 0, 0] = float("nan")
    gt[..., 0, 1] = float("inf")
    valid = torch.ones(1, 1, 4, 4, dtype=torch.bool)
    valid[..., 0, :2] = False
    pred = torch.zeros(1, 2, 4, 4, requires_grad=True)
    loss = flow_epe_loss(pred, gt, valid)
    loss.backward()
    assert loss.item() == 0.0 and torch.isfinite(pred.grad).all()
    empty = flow_epe_loss(pred, gt, torch.zeros_like(valid))
    assert empty.item() == 0.0 and empty.requires_grad


def test_flow_epe_gradcheck():
    g = torch.Generator().manual_seed(0)
    pred = torch.randn(1, 2, 3, 3, generator=g, dtype=torch.float64, requires_grad=True)
    gt = torch.randn(1, 2, 6, 6, generator=g, dtype=torch.float64)
    valid = torch.rand(1, 1, 6, 6, generator=g) > 0.3
    assert torch.autograd.gradcheck(lambda p: flow_epe_loss(p, gt, valid), (pred,))


def test_flow_epe_shape_errors():
    with pytest.raises(Exception):
        flow_epe_loss(torch.zeros(1, 3, 4, 4), torch.zeros(1, 2, 4, 4))
    with pytest.raises(Exception, match="batch sizes"):
        flow_epe_loss(torch.zeros(2, 2, 4, 4), torch.zeros(1, 2, 4, 4))
    with pytest.raises(Exception, match="valid"):
        flow_epe_loss(torch.zeros(1, 2, 4, 4), torch.zeros(1, 2, 4, 4), torch.ones(1, 4, 4, dtype=torch.bool))


def _square_mask(B=2, S=16):
    m = torch.zeros(B, 1, S, S)
    m[..., 4:12, 4:12] = 1.0
    return m


@pytest.mark.parametrize("kind", ["bce", "dice", "bce+dice"])
def test_mask_loss_perfect_vs_wrong(kind):
    t = _square_mask()
    good = mask_loss(30 * (2 * t - 1), t, kind)
    bad = mask_loss(-30 * (2 * t - 1), t, kind)
    assert good.item() < 1e-6 and bad.item() > 0.9
    assert mask_loss(30 * (2 * t - 1), t.bool(), kind).item() == pytest.approx(good.item())


def test_mask_loss_values_and_sum():
    t = _square_mask()
    logits = torch.zeros_like(t)  # p = 0.5 everywhere
    assert mask_loss(logits, t, "bce").item() == pytest.approx(torch.log(torch.tensor(2.0)).item(), rel=1e-6)
    # dice = (2 * 0.5 * 64 + 1) / (128 + 64 + 1)
    assert mask_loss(logits, t, "dice").item() == pytest.approx(1 - 65 / 193, rel=1e-6)
    both = mask_loss(logits, t, "bce+dice").item()
    assert both == pytest.approx(mask_loss(logits, t, "bce").item() + mask_loss(logits, t, "dice").item())


def test_mask_loss_low_resolution_logits_and_gradcheck():
    t = _square_mask(1, 8).double()
    logits = torch.randn(1, 1, 4, 4, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: mask_loss(x, t, "bce+dice"), (logits,))


def test_mask_loss_errors():
    t = _square_mask()
    with pytest.raises(Exception, match="kind"):
        mask_loss(t, t, "focal")
    with pytest.raises(Exception, match="\\[0, 1\\]"):
        mask_loss(t, t * 2, "bce")
    with pytest.raises(Exception, match="batch sizes"):
        mask_loss(t[:1], t, "bce")
    with pytest.raises(Exception, match="floating point"):
        mask_loss(t.long(), t)


def test_mask_iou_cases():
    t = _square_mask().bool()
    assert torch.equal(mask_iou(t, t), torch.ones(2))
    empty = torch.zeros_like(t)
    assert torch.equal(mask_iou(empty, empty), torch.ones(2))  # both empty: perfect, not NaN
    assert torch.equal(mask_iou(empty, t), torch.zeros(2))
    half = t.clone()
    half[..., 8:, :] = False
    assert torch.allclose(mask_iou(half, t), torch.full((2,), 0.5))
    logits = 5.0 * (2 * t.float() - 1)
    assert torch.equal(mask_iou(logits, t.float()), torch.ones(2))
    assert torch.equal(mask_iou(logits[..., ::2, ::2], t), torch.ones(2))  # low-res logits upsampled
    with pytest.raises(Exception, match="shapes differ"):
        mask_iou(t[..., ::2, ::2], t)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_mask_iou_and_loss_properties(seed):
    g = torch.Generator().manual_seed(seed)
    a = torch.rand(2, 1, 8, 8, generator=g) > 0.5
    b = torch.rand(2, 1, 8, 8, generator=g) > 0.5
    iou = mask_iou(a, b)
    assert ((iou >= 0) & (iou <= 1)).all() and torch.equal(iou, mask_iou(b, a))
    logits = torch.randn(2, 1, 8, 8, generator=g)
    for kind in ("bce", "dice", "bce+dice"):
        assert mask_loss(logits, b, kind).item() >= 0
