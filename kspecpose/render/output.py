"""Result dataclasses of the renderer."""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class RenderOutput:
    """Mask, depth and edge images of B renders.

    Attributes:
        mask: (B, 1, H, W) bool, object pixels.
        depth: (B, 1, H, W) float32 camera z in mm, 0 where empty.
        edges: (B, 1, H, W) float32 in [0, 1]: visible sharp edges, silhouette and
            occluding contours.
        instance_ids: (B, 1, H, W) int64 index into the scene's object list, -1 for
            background; only set by :meth:`Renderer.render_scene`.

    Convention:
        Pixel ``(u, v)`` is centred at integer coordinates of the K it was rendered with.
    """

    mask: torch.Tensor
    depth: torch.Tensor
    edges: torch.Tensor
    instance_ids: torch.Tensor | None = None

    def to(self, device: torch.device | str) -> "RenderOutput":
        return RenderOutput(
            self.mask.to(device),
            self.depth.to(device),
            self.edges.to(device),
            None if self.instance_ids is None else self.instance_ids.to(device),
        )


@dataclass
class RGBRender:
    """A shaded specular-metal scene image.

    Attributes:
        image: (3, H, W) float32 RGB in [0, 1], composited over the background.
        depth: (1, H, W) float32 camera z in mm, 0 where no object.
        instance_ids: (1, H, W) int64 index into the scene's object list, -1 for background.
    """

    image: torch.Tensor
    depth: torch.Tensor
    instance_ids: torch.Tensor


@dataclass
class FlowOutput:
    """Optical flow from a source render to a target pose.

    Attributes:
        flow: (B, 2, H, W) float32 pixels ``(du, dv)``: source pixel ``(u, v)`` moves to
            ``(u + du, v + dv)`` under the target pose; 0 where invalid.
        valid: (B, 1, H, W) bool, source pixel on the object, inside the image at the
            target and (with a target depth) not occluded there.
    """

    flow: torch.Tensor
    valid: torch.Tensor
