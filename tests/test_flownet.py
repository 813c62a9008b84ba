"""FlowNetSimple: the FlowNetS layout with configurable input channels and width."""

from __future__ import annotations

import pytest
import torch

from kspecpose.models import FlowNetSimple


@pytest.mark.parametrize("size", [64, 96, 100])
def test_shapes_at_any_size(size):
    net = FlowNetSimple(in_channels=5, width=0.125)
    out = net(torch.rand(2, 5, size, size))
    # Finest flow at 1/4, then halving (ceil) down to 1/64, as FlowNetS.
    sides = [out.flows[k].shape[-1] for k in range(5)]
    expected = [size]
    for _ in range(6):
        expected.append((expected[-1] + 1) // 2)
    assert sides == expected[2:]
    assert out.decoder.shape[-2:] == out.flows[0].shape[-2:] and out.decoder.shape[1] == net.decoder_channels
    assert out.features.shape[1] == net.feature_channels and out.features.shape[-1] == expected[6]


def test_full_width_is_flownet_s():
    net = FlowNetSimple(in_channels=6, width=1.0, decoder=True)
    # FlowNetS channel counts: conv6 1024, concat2 = 128 + 64 + 2.
    assert net.feature_channels == 1024 and net.decoder_channels == 194
    assert net.conv1[0].in_channels == 6 and net.conv1[0].kernel_size == (7, 7)


def test_switches():
    enc_only = FlowNetSimple(5, 0.125, decoder=False, predict_flow=False)
    out = enc_only(torch.rand(1, 5, 64, 64))
    assert out.decoder is None and out.flows is None
    no_flow = FlowNetSimple(5, 0.125, predict_flow=False)
    out = no_flow(torch.rand(1, 5, 64, 64))
    assert out.flows is None and out.decoder.shape[1] == no_flow.decoder_channels
    assert not any("flow" in n for n, _ in no_flow.named_parameters())


def test_flow_starts_near_zero_and_gradients_flow():
    net = FlowNetSimple(5, 0.125)
    out = net(torch.rand(2, 5, 64, 64))
    assert out.flows[0].abs().max() < 1.0  # x 20 px: no hundred-pixel flows before training
    sum(f.sum() for f in out.flows).backward()
    assert net.conv1[0].weight.grad is not None and net.conv1[0].weight.grad.abs().sum() > 0


def test_errors():
    with pytest.raises(Exception, match="in_channels"):
        FlowNetSimple(in_channels=0)
    with pytest.raises(Exception, match="width"):
        FlowNetSimple(width=0.0)
    with pytest.raises(Exception, match="predict_flow needs the decoder"):
        FlowNetSimple(decoder=False, predict_flow=True)
    with pytest.raises(Exception, match="expected 5 input channels"):
        FlowNetSimple(5, 0.125)(torch.rand(1, 3, 64, 64))
