"""``FlowNetSimple``: the FlowNetS encoder-decoder (Dosovitskiy et al., 2015), the refiner's backbone.

Layout as in FlowNetS (and DeepIM, which uses it for refinement): ten stride-1/2 convolutions down
to 1/64 resolution, then four up-convolutions that concatenate the encoder features of the same
scale and the upsampled coarser flow, predicting flow at 1/64 ... 1/4. Only the number of input
channels (6 in FlowNetS, 5 here: RGB crop + rendered edges + rendered mask) and a width multiplier
(for tiny tests) are new.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from kornia.core.check import KORNIA_CHECK, KORNIA_CHECK_SHAPE
from torch import nn

# FlowNetS channel widths: conv1, conv2, conv3, conv4, conv5, conv6 and deconv5, deconv4, deconv3, deconv2.
_ENC = (64, 128, 256, 512, 512, 1024)
_DEC = (512, 256, 128, 64)


def _conv(c_in: int, c_out: int, k: int = 3, stride: int = 1, batch_norm: bool = False) -> nn.Sequential:
    layers: list[nn.Module] = [nn.Conv2d(c_in, c_out, k, stride, (k - 1) // 2, bias=not batch_norm)]
    if batch_norm:
        layers.append(nn.BatchNorm2d(c_out))
    layers.append(nn.LeakyReLU(0.1, inplace=True))
    return nn.Sequential(*layers)


def _deconv(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(nn.ConvTranspose2d(c_in, c_out, 4, 2, 1, bias=False), nn.LeakyReLU(0.1, inplace=True))


def _crop_like(x: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    # Up-convolutions double the size; odd encoder sizes (e.g. 15 at a 240 input) need the extra row cut.
    return x[:, :, : ref.shape[2], : ref.shape[3]]


@dataclass
class FlowNetOutput:
    """What :class:`FlowNetSimple` returns.

    Attributes:
        features: (B, C6, H/64, W/64) encoder bottleneck (``conv6_1``), the pose head's input.
        early: (B, C1, H/2, W/2) the first encoder features (``conv1``), for heads that need
            finer detail than the decoder's 1/4 (the refiner's skip mask head).
        decoder: (B, C2, H/4, W/4) the finest decoder features (``concat2``), the mask head's
            input; ``None`` when the decoder is off.
        flows: flow predictions, finest first: ``[(B, 2, H/4, W/4), (B, 2, H/8, W/8), ...,
            (B, 2, H/64, W/64)]``, in the network's units (FlowNetS: pixels / 20); ``None`` when
            ``predict_flow`` is off. Sizes are ceil-divided.
    """

    features: torch.Tensor
    early: torch.Tensor | None = None
    decoder: torch.Tensor | None = None
    flows: list[torch.Tensor] | None = None


class FlowNetSimple(nn.Module):
    """FlowNetS encoder-decoder with a configurable number of input channels.

    Args:
        in_channels: input channels (5 for RGB + edges + mask).
        width: channel multiplier (1.0 is FlowNetS; e.g. 0.125 for tests).
        batch_norm: batch normalisation after each encoder convolution (FlowNetS-BN).
        decoder: build the up-convolution decoder (needed for flow and for the mask head).
        predict_flow: predict flow at every decoder scale and feed it to the next one, as
            FlowNetS does; without it the decoder only concatenates features (an ablation).

    Example:
        >>> net = FlowNetSimple(in_channels=5, width=0.125)
        >>> out = net(torch.zeros(2, 5, 64, 64))
        >>> out.features.shape, out.decoder.shape, [f.shape[-1] for f in out.flows]
        (torch.Size([2, 128, 1, 1]), torch.Size([2, 26, 16, 16]), [16, 8, 4, 2, 1])
    """

    def __init__(
        self,
        in_channels: int = 5,
        width: float = 1.0,
        batch_norm: bool = False,
        decoder: bool = True,
        predict_flow: bool = True,
    ) -> None:
        super().__init__()
        KORNIA_CHECK(int(in_channels) >= 1, f"FlowNetSimple: in_channels must be >= 1, got {in_channels}")
        KORNIA_CHECK(float(width) > 0, f"FlowNetSimple: width must be > 0, got {width}")
        KORNIA_CHECK(decoder or not predict_flow, "FlowNetSimple: predict_flow needs the decoder")
        self.in_channels = int(in_channels)
        self.width = float(width)
        self.has_decoder = bool(decoder)
        self.predict_flow = bool(predict_flow)
        c1, c2, c3, c4, c5, c6 = (max(2, round(c * width)) for c in _ENC)
        d5, d4, d3, d2 = (max(2, round(c * width)) for c in _DEC)
        bn = batch_norm
        self.conv1 = _conv(self.in_channels, c1, 7, 2, bn)
        self.conv2 = _conv(c1, c2, 5, 2, bn)
        self.conv3 = _conv(c2, c3, 5, 2, bn)
        self.conv3_1 = _conv(c3, c3, 3, 1, bn)
        self.conv4 = _conv(c3, c4, 3, 2, bn)
        self.conv4_1 = _conv(c4, c4, 3, 1, bn)
        self.conv5 = _conv(c4, c5, 3, 2, bn)
        self.conv5_1 = _conv(c5, c5, 3, 1, bn)
        self.conv6 = _conv(c5, c6, 3, 2, bn)
        self.conv6_1 = _conv(c6, c6, 3, 1, bn)
        self.feature_channels = c6
        self.early_channels = c1
        self.decoder_channels = 0
        if self.has_decoder:
            self._build_decoder(c2, c3, c4, c5, c6, d5, d4, d3, d2)
        for m in self.modules():
            if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)):
                nn.init.kaiming_normal_(m.weight, a=0.1)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
        if self.predict_flow:
            # Start near zero flow: Kaiming-sized predictions are tens to hundreds of pixels once scaled,
            # which swamps the other losses for the first epochs.
            for name in ("predict_flow6", "predict_flow5", "predict_flow4", "predict_flow3", "predict_flow2"):
                nn.init.normal_(getattr(self, name).weight, std=1e-3)

    def _build_decoder(self, c2: int, c3: int, c4: int, c5: int, c6: int, d5: int, d4: int, d3: int, d2: int) -> None:
        f = 2 if self.predict_flow else 0
        self.deconv5 = _deconv(c6, d5)
        self.deconv4 = _deconv(c5 + d5 + f, d4)
        self.deconv3 = _deconv(c4 + d4 + f, d3)
        self.deconv2 = _deconv(c3 + d3 + f, d2)
        self.decoder_channels = c2 + d2 + f
        if self.predict_flow:
            self.predict_flow6 = nn.Conv2d(c6, 2, 3, 1, 1, bias=False)
            self.predict_flow5 = nn.Conv2d(c5 + d5 + f, 2, 3, 1, 1, bias=False)
            self.predict_flow4 = nn.Conv2d(c4 + d4 + f, 2, 3, 1, 1, bias=False)
            self.predict_flow3 = nn.Conv2d(c3 + d3 + f, 2, 3, 1, 1, bias=False)
            self.predict_flow2 = nn.Conv2d(self.decoder_channels, 2, 3, 1, 1, bias=False)
            self.up_flow6 = nn.ConvTranspose2d(2, 2, 4, 2, 1, bias=False)
            self.up_flow5 = nn.ConvTranspose2d(2, 2, 4, 2, 1, bias=False)
            self.up_flow4 = nn.ConvTranspose2d(2, 2, 4, 2, 1, bias=False)
            self.up_flow3 = nn.ConvTranspose2d(2, 2, 4, 2, 1, bias=False)

    def _level(
        self, enc: torch.Tensor, coarse: torch.Tensor, flow: torch.Tensor | None, deconv: nn.Module, up: nn.Module | None
    ) -> torch.Tensor:
        parts = [enc, _crop_like(deconv(coarse), enc)]
        if flow is not None and up is not None:
            parts.append(_crop_like(up(flow), enc))
        return torch.cat(parts, dim=1)

    def forward(self, x: torch.Tensor) -> FlowNetOutput:
        """Run the encoder (and decoder).

        Args:
            x: (B, in_channels, H, W), H and W >= 1 (any size; FlowNetS used multiples of 64).

        Returns:
            :class:`FlowNetOutput`.
        """
        KORNIA_CHECK_SHAPE(x, ["B", "C", "H", "W"])
        KORNIA_CHECK(
            x.shape[1] == self.in_channels, f"FlowNetSimple: expected {self.in_channels} input channels, got {x.shape[1]}"
        )
        out1 = self.conv1(x)
        out2 = self.conv2(out1)
        out3 = self.conv3_1(self.conv3(out2))
        out4 = self.conv4_1(self.conv4(out3))
        out5 = self.conv5_1(self.conv5(out4))
        out6 = self.conv6_1(self.conv6(out5))
        if not self.has_decoder:
            return FlowNetOutput(features=out6, early=out1)
        pf = self.predict_flow
        flow6 = self.predict_flow6(out6) if pf else None
        cat5 = self._level(out5, out6, flow6, self.deconv5, self.up_flow6 if pf else None)
        flow5 = self.predict_flow5(cat5) if pf else None
        cat4 = self._level(out4, cat5, flow5, self.deconv4, self.up_flow5 if pf else None)
        flow4 = self.predict_flow4(cat4) if pf else None
        cat3 = self._level(out3, cat4, flow4, self.deconv3, self.up_flow4 if pf else None)
        flow3 = self.predict_flow3(cat3) if pf else None
        cat2 = self._level(out2, cat3, flow3, self.deconv2, self.up_flow3 if pf else None)
        flows = [self.predict_flow2(cat2), flow3, flow4, flow5, flow6] if pf else None
        return FlowNetOutput(features=out6, early=out1, decoder=cat2, flows=flows)
