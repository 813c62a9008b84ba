"""``RoughPoseNet``: a torchvision ResNet that classifies viewpoint and in-plane bins and regresses the 2D centre offset.

The rough stage of the paper (§III-C, after SSD-6D): a square crop around the detection goes through a ResNet34;
fully connected heads on the pooled feature give viewpoint logits (64 Fibonacci bins), in-plane logits (60 bins)
and the offset of the projected object centre from the crop centre. Depth is not predicted: it comes from the box
size at decoding (:func:`kspecpose.models.decode_rough_pose`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torchvision
from kornia.core.check import KORNIA_CHECK, KORNIA_CHECK_SHAPE
from kornia.enhance import Normalize
from torch import nn

BACKBONES = ("resnet18", "resnet34", "resnet50")

# torchvision's ImageNet statistics: pretrained ResNet weights expect inputs normalised with them.
_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass
class RoughPoseOutput:
    """What :class:`RoughPoseNet` predicts for a batch of crops.

    Attributes:
        vp_logits: (B, n_viewpoints) viewpoint-bin logits.
        ipr_logits: (B, n_inplane) in-plane-bin logits.
        offset: (B, 2) ``(du, dv)``: projected object centre minus crop centre, divided by the crop side
            (the same number as divided by the crop box side in the full image).
    """

    vp_logits: torch.Tensor
    ipr_logits: torch.Tensor
    offset: torch.Tensor

    @property
    def vp(self) -> torch.Tensor:
        """(B,) long: the most likely viewpoint bin."""
        return self.vp_logits.argmax(dim=1)

    @property
    def ipr(self) -> torch.Tensor:
        """(B,) long: the most likely in-plane bin."""
        return self.ipr_logits.argmax(dim=1)

    def __len__(self) -> int:
        return int(self.offset.shape[0])


def _load_state_dict(path: Path) -> dict[str, torch.Tensor]:
    if not path.is_file():
        raise FileNotFoundError(f"RoughPoseNet: weights file {path} not found (weights must be None or a local file path)")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # corrupt or not a torch file
        raise ValueError(f"RoughPoseNet: cannot read weights file {path}: {e}") from e
    if isinstance(state, dict) and "state_dict" in state and isinstance(state["state_dict"], dict):
        state = state["state_dict"]
    if not isinstance(state, dict) or not all(torch.is_tensor(v) for v in state.values()):
        raise ValueError(f"RoughPoseNet: weights file {path} does not hold a state dict of tensors")
    return state


class RoughPoseNet(nn.Module):
    """ResNet backbone with viewpoint, in-plane and offset heads.

    Args:
        backbone: ``'resnet18'``, ``'resnet34'`` (the paper's) or ``'resnet50'``.
        weights: ``None`` (random init) or a local file. The file may hold a torchvision ResNet state dict
            (ImageNet weights saved with ``torch.save(resnet.state_dict(), path)``; its ``fc.*`` is dropped)
            or a whole ``RoughPoseNet`` state dict. Nothing is ever downloaded.
        n_viewpoints: number of viewpoint bins (64 in the paper).
        n_inplane: number of in-plane bins (60 in the paper).
        crop_size: side ``S`` of the square input crop (240 in the paper); inputs of another size are rejected,
            so that data and net configs cannot silently disagree.
        hidden: width of one extra ReLU layer before the heads; ``0`` (the paper's) puts the heads directly
            on the pooled feature.
        dropout: dropout on the pooled feature before the heads.
        normalize: normalise ``[0, 1]`` RGB inputs with the ImageNet mean and std inside the net.

    Convention:
        Input ``image: (B, 3, S, S)`` float RGB in ``[0, 1]``. The offset is normalised by the crop side
        (see :class:`RoughPoseOutput`).

    Example:
        >>> net = RoughPoseNet("resnet18", crop_size=64).eval()
        >>> out = net(torch.rand(2, 3, 64, 64))
        >>> out.vp_logits.shape, out.ipr_logits.shape, out.offset.shape
        (torch.Size([2, 64]), torch.Size([2, 60]), torch.Size([2, 2]))
    """

    def __init__(
        self,
        backbone: str = "resnet34",
        weights: str | Path | None = None,
        n_viewpoints: int = 64,
        n_inplane: int = 60,
        crop_size: int = 240,
        hidden: int = 0,
        dropout: float = 0.0,
        normalize: bool = True,
    ) -> None:
        super().__init__()
        KORNIA_CHECK(backbone in BACKBONES, f"RoughPoseNet: backbone must be one of {BACKBONES}, got {backbone!r}")
        KORNIA_CHECK(int(n_viewpoints) >= 1 and int(n_inplane) >= 1, "RoughPoseNet: n_viewpoints and n_inplane must be >= 1")
        KORNIA_CHECK(int(crop_size) >= 32, f"RoughPoseNet: crop_size must be >= 32 (five stride-2 stages), got {crop_size}")
        KORNIA_CHECK(int(hidden) >= 0 and 0.0 <= float(dropout) < 1.0, "RoughPoseNet: hidden must be >= 0 and dropout in [0, 1)")
        if isinstance(weights, str) and weights.upper().startswith(("IMAGENET", "DEFAULT")):
            raise ValueError(
                f"RoughPoseNet: weights={weights!r} names torchvision weights, which would be downloaded; "
                "pass None or the path of a local state-dict file instead"
            )
        self.backbone_name = backbone
        self.n_viewpoints = int(n_viewpoints)
        self.n_inplane = int(n_inplane)
        self.crop_size = int(crop_size)
        self.hidden = int(hidden)
        self.dropout_p = float(dropout)
        self.normalize = bool(normalize)

        resnet = getattr(torchvision.models, backbone)(weights=None)
        feat_dim = resnet.fc.in_features
        resnet.fc = nn.Identity()
        self.backbone = resnet
        self.input_norm = Normalize(torch.tensor(_IMAGENET_MEAN), torch.tensor(_IMAGENET_STD)) if self.normalize else nn.Identity()
        layers: list[nn.Module] = [nn.Dropout(self.dropout_p)] if self.dropout_p > 0 else []
        if self.hidden:
            layers += [nn.Linear(feat_dim, self.hidden), nn.ReLU(inplace=True)]
            feat_dim = self.hidden
        self.neck = nn.Sequential(*layers)
        self.vp_head = nn.Linear(feat_dim, self.n_viewpoints)
        self.ipr_head = nn.Linear(feat_dim, self.n_inplane)
        self.offset_head = nn.Linear(feat_dim, 2)
        # A zero offset is the right first guess (crops are centred on the box), and a small start keeps MSE tame.
        nn.init.zeros_(self.offset_head.weight)
        nn.init.zeros_(self.offset_head.bias)
        if weights is not None:
            self.load_weights(weights)

    @property
    def config(self) -> dict[str, Any]:
        """Constructor arguments that rebuild this architecture (``weights`` left out: load the state dict instead)."""
        return {
            "backbone": self.backbone_name,
            "n_viewpoints": self.n_viewpoints,
            "n_inplane": self.n_inplane,
            "crop_size": self.crop_size,
            "hidden": self.hidden,
            "dropout": self.dropout_p,
            "normalize": self.normalize,
        }

    def load_weights(self, path: str | Path) -> None:
        """Load a local torchvision-ResNet or whole-``RoughPoseNet`` state dict (see the class docstring)."""
        path = Path(path)
        state = _load_state_dict(path)
        if any(k.startswith("backbone.") for k in state):
            missing, unexpected = self.load_state_dict(state, strict=False)
        else:
            state = {k: v for k, v in state.items() if not k.startswith("fc.")}
            missing, unexpected = self.backbone.load_state_dict(state, strict=False)
        if missing or unexpected:
            raise ValueError(
                f"RoughPoseNet: weights file {path} does not fit a {self.backbone_name} "
                f"(missing keys {list(missing)[:5]}, unexpected keys {list(unexpected)[:5]})"
            )

    def features(self, image: torch.Tensor) -> torch.Tensor:
        """(B, 3, S, S) crops -> (B, F) pooled features (after the neck)."""
        KORNIA_CHECK_SHAPE(image, ["B", "3", "H", "W"])
        KORNIA_CHECK(
            image.shape[-2:] == (self.crop_size, self.crop_size),
            f"RoughPoseNet: expected {self.crop_size}x{self.crop_size} crops (crop_size), got {tuple(image.shape[-2:])}",
        )
        KORNIA_CHECK(image.is_floating_point(), f"RoughPoseNet: image must be float RGB in [0, 1], got {image.dtype}")
        return self.neck(self.backbone(self.input_norm(image)))

    def forward(self, image: torch.Tensor) -> RoughPoseOutput:
        """Predict bins and offset.

        Args:
            image: (B, 3, S, S) float RGB crops in ``[0, 1]``.

        Returns:
            :class:`RoughPoseOutput`.
        """
        f = self.features(image)
        return RoughPoseOutput(vp_logits=self.vp_head(f), ipr_logits=self.ipr_head(f), offset=self.offset_head(f))
