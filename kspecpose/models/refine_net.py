"""``RefineNet``: the paper's 5-channel refiner (RGB crop + rendered sharp edges + rendered mask).

A :class:`~kspecpose.models.flownet.FlowNetSimple` backbone with three branches (paper §III-D):
the pose delta (DeepIM-style decoupled rotation, image-plane shift and depth ratio), multi-scale
optical flow from the render at the current pose to the real object, and the object's mask in
the real crop. The flow and mask branches can be switched off for the Table II ablation.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from kornia.core.check import KORNIA_CHECK, KORNIA_CHECK_SHAPE
from kornia.geometry.conversions import axis_angle_to_rotation_matrix, quaternion_to_rotation_matrix
from torch import nn

from kspecpose.geometry import apply_pose_delta
from kspecpose.models.flownet import FlowNetSimple

ROT_REPRS = ("axis_angle", "quaternion")
Z_REPRS = ("log", "scale")
MASK_HEADS = ("quarter", "skip")


class SkipMaskHead(nn.Module):
    """Mask logits at the crop's own resolution: the decoder's 1/4 features, refined by the first
    encoder features (1/2) and then the input itself, U-Net style.

    The 1/4 head alone cannot place a boundary better than a few pixels, and a shaft 6 px wide is
    under two of its cells; the two skip levels give the boundary back the input's detail.

    Args:
        decoder_channels: channels of the 1/4 decoder features.
        early_channels: channels of the 1/2 encoder features.
        in_channels: channels of the network input.
        hidden: channels of each refinement level.

    Example:
        >>> head = SkipMaskHead(26, 8, 5, 8)
        >>> head(torch.rand(2, 26, 16, 16), torch.rand(2, 8, 32, 32), torch.rand(2, 5, 64, 64)).shape
        torch.Size([2, 1, 64, 64])
    """

    def __init__(self, decoder_channels: int, early_channels: int, in_channels: int, hidden: int) -> None:
        super().__init__()
        act = functools.partial(nn.LeakyReLU, 0.1, inplace=True)
        self.at_quarter = nn.Sequential(nn.Conv2d(decoder_channels, hidden, 3, 1, 1), act())
        self.at_half = nn.Sequential(nn.Conv2d(hidden + early_channels, hidden, 3, 1, 1), act())
        self.at_full = nn.Sequential(nn.Conv2d(hidden + in_channels, hidden, 3, 1, 1), act(), nn.Conv2d(hidden, 1, 1))

    def forward(self, decoder: torch.Tensor, early: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """(B, Cd, H/4, W/4), (B, Ce, H/2, W/2), (B, Cin, H, W) -> (B, 1, H, W) logits."""
        y = self.at_quarter(decoder)
        y = F.interpolate(y, size=early.shape[-2:], mode="bilinear", align_corners=False)
        y = self.at_half(torch.cat([y, early], dim=1))
        y = F.interpolate(y, size=x.shape[-2:], mode="bilinear", align_corners=False)
        return self.at_full(torch.cat([y, x], dim=1))


@dataclass
class RefineOutput:
    """The refiner's prediction for one iteration.

    Attributes:
        d_rot: (B, 3) axis-angle, or (B, 4) unit quaternion ``(w, x, y, z)`` when
            ``rot_repr == 'quaternion'``; camera frame, about the object centre.
        d_xy: (B, 2) shift of the projected object centre divided by the crop size
            (``(du / W, dv / H)``), so it does not depend on the crop resolution.
        d_z: (B,) depth ratio ``z_new / z_old`` (> 0).
        flow: flow from the rendered object to the real one, finest first,
            ``[(B, 2, H/4, W/4), ..., (B, 2, H/64, W/64)]`` in pixels of the full-size crop;
            ``None`` when the flow head is off.
        mask_logits: (B, 1, H, W) logits of the object's visible mask in the real crop;
            ``None`` when the mask head is off.
        crop_size: ``(H, W)`` of the input crop.
        rot_repr: ``'axis_angle'`` or ``'quaternion'``.
    """

    d_rot: torch.Tensor
    d_xy: torch.Tensor
    d_z: torch.Tensor
    flow: list[torch.Tensor] | None = None
    mask_logits: torch.Tensor | None = None
    crop_size: tuple[int, int] = (240, 240)
    rot_repr: str = "axis_angle"

    def rotation_matrix(self) -> torch.Tensor:
        """(B, 3, 3) the rotation delta as a matrix."""
        if self.rot_repr == "quaternion":
            return quaternion_to_rotation_matrix(self.d_rot)
        return axis_angle_to_rotation_matrix(self.d_rot)

    def pixel_shift(self) -> torch.Tensor:
        """(B, 2) the centre shift in crop pixels."""
        h, w = self.crop_size
        return self.d_xy * self.d_xy.new_tensor([w, h])

    def apply(self, R: torch.Tensor, t: torch.Tensor, K_crop: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Apply the delta to the pose the input was rendered at.

        Convention:
            ``R, t`` object-to-camera (mm); ``K_crop`` the intrinsics of the crop the
            network saw, so ``pixel_shift()`` is in its pixels.

        Args:
            R: (B, 3, 3); t: (B, 3); K_crop: (B, 3, 3).

        Returns:
            R_new: (B, 3, 3), t_new: (B, 3).
        """
        return apply_pose_delta(R, t, self.rotation_matrix(), self.pixel_shift(), self.d_z, K_crop)


class RefineNet(nn.Module):
    """FlowNetS refiner with pose, flow and mask heads.

    Args:
        in_channels: input channels (5: RGB, edges, mask).
        width: backbone channel multiplier (1.0 is FlowNetS).
        batch_norm: batch normalisation in the encoder.
        use_flow: build the flow head (Table II ablation switch).
        use_mask: build the segmentation head (Table II ablation switch).
        rot_repr: ``'axis_angle'`` (3 numbers) or ``'quaternion'`` (4, normalised).
        z_repr: ``'log'`` (``d_z = exp(out)``) or ``'scale'`` (``d_z = 1 + out``, floored at 0.1).
        flow_scale: the flow head's output unit in pixels. FlowNetS divides its (large) flows by 20;
            the refiner's flows are tens of pixels, and at 20 Adam's first steps throw the predictions
            to hundreds of pixels, so the default is 1.
        pose_hidden: width of the two fully connected pose layers (DeepIM: 256).
        mask_head: ``'quarter'`` (FlowNetS's finest decoder level, 1/4, upsampled bilinearly) or
            ``'skip'`` (:class:`SkipMaskHead`: refined at 1/2 and full resolution by skip connections).
        pose_pool: the bottleneck is average-pooled to ``pose_pool x pose_pool`` before the
            fully connected layers (4 x 4 is the bottleneck's own size at 240 x 240), so any crop
            size works.

    ``config`` holds the constructor arguments (``RefineNet(**net.config)`` rebuilds the architecture).

    The last pose layers start at zero, so an untrained network predicts the identity delta;
    phase 1 of training (flow + mask only) leaves the pose unchanged.

    Example:
        >>> net = RefineNet(width=0.125)
        >>> out = net(torch.rand(2, 5, 64, 64))
        >>> out.d_rot.shape, out.d_xy.shape, out.d_z.shape, out.mask_logits.shape, len(out.flow)
        (torch.Size([2, 3]), torch.Size([2, 2]), torch.Size([2]), torch.Size([2, 1, 64, 64]), 5)
        >>> bool(torch.allclose(out.d_z, torch.ones(2)))
        True
    """

    def __init__(
        self,
        in_channels: int = 5,
        width: float = 1.0,
        batch_norm: bool = True,
        use_flow: bool = True,
        use_mask: bool = True,
        rot_repr: str = "axis_angle",
        z_repr: str = "log",
        flow_scale: float = 1.0,
        pose_hidden: int = 256,
        pose_pool: int = 4,
        mask_head: str = "quarter",
    ) -> None:
        super().__init__()
        KORNIA_CHECK(rot_repr in ROT_REPRS, f"RefineNet: rot_repr must be one of {ROT_REPRS}, got {rot_repr!r}")
        KORNIA_CHECK(z_repr in Z_REPRS, f"RefineNet: z_repr must be one of {Z_REPRS}, got {z_repr!r}")
        KORNIA_CHECK(mask_head in MASK_HEADS, f"RefineNet: mask_head must be one of {MASK_HEADS}, got {mask_head!r}")
        KORNIA_CHECK(int(pose_pool) >= 1 and int(pose_hidden) >= 1, "RefineNet: pose_pool and pose_hidden must be >= 1")
        self.config = {
            "in_channels": int(in_channels),
            "width": float(width),
            "batch_norm": bool(batch_norm),
            "use_flow": bool(use_flow),
            "use_mask": bool(use_mask),
            "rot_repr": rot_repr,
            "z_repr": z_repr,
            "flow_scale": float(flow_scale),
            "pose_hidden": int(pose_hidden),
            "pose_pool": int(pose_pool),
            "mask_head": mask_head,
        }
        self.use_flow = bool(use_flow)
        self.use_mask = bool(use_mask)
        self.rot_repr = rot_repr
        self.z_repr = z_repr
        self.flow_scale = float(flow_scale)
        self.backbone = FlowNetSimple(
            in_channels, width, batch_norm, decoder=self.use_flow or self.use_mask, predict_flow=self.use_flow
        )
        c6 = self.backbone.feature_channels
        self.pose_pool = nn.AdaptiveAvgPool2d(int(pose_pool))
        self.pose_fc = nn.Sequential(
            nn.Linear(c6 * int(pose_pool) ** 2, pose_hidden),
            nn.LeakyReLU(0.1, inplace=True),
            nn.Linear(pose_hidden, pose_hidden),
            nn.LeakyReLU(0.1, inplace=True),
        )
        self.fc_rot = nn.Linear(pose_hidden, 4 if rot_repr == "quaternion" else 3)
        self.fc_trans = nn.Linear(pose_hidden, 3)
        for fc in (self.fc_rot, self.fc_trans):
            nn.init.zeros_(fc.weight)
            nn.init.zeros_(fc.bias)
        if rot_repr == "quaternion":
            with torch.no_grad():
                self.fc_rot.bias[0] = 1.0
        if self.use_mask:
            c2 = self.backbone.decoder_channels
            hidden = max(8, round(32 * width))
            self.mask_head_kind = mask_head
            if mask_head == "skip":
                self.mask_head: nn.Module = SkipMaskHead(c2, self.backbone.early_channels, int(in_channels), hidden)
            else:
                self.mask_head = nn.Sequential(
                    nn.Conv2d(c2, hidden, 3, 1, 1), nn.LeakyReLU(0.1, inplace=True), nn.Conv2d(hidden, 1, 1)
                )

    @staticmethod
    def make_input(image: torch.Tensor, edges: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Stack the network input.

        Args:
            image: (B, 3, H, W) RGB crop in [0, 1].
            edges: (B, 1, H, W) edges rendered at the current pose, in [0, 1].
            mask: (B, 1, H, W) mask rendered at the current pose (bool or float).

        Returns:
            (B, 5, H, W) float.
        """
        KORNIA_CHECK_SHAPE(image, ["B", "3", "H", "W"])
        KORNIA_CHECK_SHAPE(edges, ["B", "1", "H", "W"])
        KORNIA_CHECK_SHAPE(mask, ["B", "1", "H", "W"])
        KORNIA_CHECK(
            image.shape[-2:] == edges.shape[-2:] == mask.shape[-2:] and image.shape[0] == edges.shape[0] == mask.shape[0],
            f"RefineNet.make_input: image {tuple(image.shape)}, edges {tuple(edges.shape)} and mask "
            f"{tuple(mask.shape)} must share batch and size",
        )
        return torch.cat([image, edges.to(image.dtype), mask.to(image.dtype)], dim=1)

    def forward(self, x: torch.Tensor) -> RefineOutput:
        """Predict the pose delta (and flow, mask) for stacked inputs.

        Args:
            x: (B, 5, H, W) from :meth:`make_input`, values in [0, 1].

        Returns:
            :class:`RefineOutput`.
        """
        KORNIA_CHECK_SHAPE(x, ["B", "C", "H", "W"])
        h, w = int(x.shape[2]), int(x.shape[3])
        xc = x - 0.5
        feats = self.backbone(xc)
        z = self.pose_fc(self.pose_pool(feats.features).flatten(1))
        rot = self.fc_rot(z)
        if self.rot_repr == "quaternion":
            rot = F.normalize(rot, dim=1)
        trans = self.fc_trans(z)
        d_xy = trans[:, :2]
        if self.z_repr == "log":
            d_z = torch.exp(trans[:, 2].clamp(-math.log(10.0), math.log(10.0)))
        else:
            d_z = (1.0 + trans[:, 2]).clamp(min=0.1)
        flow = [f * self.flow_scale for f in feats.flows] if self.use_flow and feats.flows is not None else None
        mask_logits = None
        if self.use_mask:
            if self.mask_head_kind == "skip":
                mask_logits = self.mask_head(feats.decoder, feats.early, xc)
            else:
                mask_logits = F.interpolate(self.mask_head(feats.decoder), size=(h, w), mode="bilinear", align_corners=False)
        return RefineOutput(
            d_rot=rot, d_xy=d_xy, d_z=d_z, flow=flow, mask_logits=mask_logits, crop_size=(h, w), rot_repr=self.rot_repr
        )
