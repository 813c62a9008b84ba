"""Poses of one image against each other: how much of each silhouette lies in front of the others.

A detector finds a long part twice, whole and in pieces, and the template stage poses each box on its own: a piece
becomes the whole part placed farther away (the templates take their depth from the box), and in its own crop it
verifies as well as the whole. Set beside the image's other poses it cannot be what the image shows: its whole
silhouette lies behind the nearer pose of the same part. A pose that would be hidden behind the image's other
poses explains no pixel of the image, so :class:`~kspecpose.pipeline.PoseEstimator` drops it
(``hidden_below``; docs/accuracy.md, session 21: on the built-in splits every dropped pose was a false one).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from kornia.core.check import KORNIA_CHECK, KORNIA_CHECK_SHAPE


def visible_fractions(depth: torch.Tensor, keep: torch.Tensor | None = None) -> torch.Tensor:
    """Each rendered pose's share of its silhouette that no other kept pose is in front of.

    Args:
        depth: (N, H, W) camera z of each pose rendered alone, mm; 0 where its silhouette is not.
        keep: optional (N,) bool, the poses that can hide others (default: all). A pose not kept still gets its
            fraction (against the kept ones).

    Returns:
        (N,) in [0, 1]; 1 for a pose with no pixel in the render (nothing of it can be hidden).

    Convention:
        A pixel is hidden where another kept pose's depth is strictly smaller (nearer the camera); equal depths
        hide nothing, so a pose does not hide its own duplicate.

    Example:
        >>> near = torch.zeros(1, 4, 4); near[0, :, :2] = 100.0   # the left half, 100 mm away
        >>> far = torch.full((1, 4, 4), 200.0)                      # the whole image, 200 mm away
        >>> visible_fractions(torch.cat([near, far])).tolist()
        [1.0, 0.5]
    """
    KORNIA_CHECK_SHAPE(depth, ["N", "H", "W"])
    N = depth.shape[0]
    keep = torch.ones(N, dtype=torch.bool, device=depth.device) if keep is None else torch.as_tensor(keep, dtype=torch.bool).to(depth.device)
    KORNIA_CHECK(keep.shape == (N,), f"visible_fractions: keep must be ({N},), got {tuple(keep.shape)}")
    inf = torch.tensor(float("inf"), dtype=depth.dtype, device=depth.device)
    z = torch.where(depth > 0, depth, inf)
    area = (depth > 0).flatten(1).sum(1)
    if N == 1:
        return torch.ones(1, device=depth.device)
    # The nearest kept pose at each pixel other than pose i: the nearest, or the second nearest where i is the nearest.
    zk = torch.where(keep[:, None, None], z, inf)
    two, first = zk.topk(2, dim=0, largest=False)
    idx = torch.arange(N, device=depth.device)[:, None, None]
    others = torch.where(first[0][None] == idx, two[1][None], two[0][None])
    seen = ((depth > 0) & ~(others < z)).flatten(1).sum(1)
    # A pose with no pixel at this size has nothing that can be hidden.
    return torch.where(area > 0, seen.float() / area.clamp_min(1).float(), torch.ones(N, device=depth.device))


def hidden_poses(depth: torch.Tensor, hidden_below: float) -> tuple[torch.Tensor, torch.Tensor]:
    """The poses hidden behind the others, removed one at a time, least visible first.

    A pose removed no longer hides anything, so a false pose in front cannot take a true one with it unless the
    true one is still hidden once every less visible pose is gone.

    Args:
        depth: (N, H, W) as :func:`visible_fractions`.
        hidden_below: a pose less than this share visible is hidden; 0 hides none.

    Returns:
        hidden: (N,) bool; visible: (N,) each pose's visible share among the poses not hidden (its own last
        value for a hidden one).

    Example:
        >>> near = torch.zeros(1, 4, 4); near[0, :, :2] = 100.0
        >>> behind = torch.zeros(1, 4, 4); behind[0, 1:3, :2] = 300.0   # wholly behind `near`
        >>> hidden, vis = hidden_poses(torch.cat([near, behind]), 0.15)
        >>> hidden.tolist(), vis.tolist()
        ([False, True], [1.0, 0.0])
    """
    KORNIA_CHECK_SHAPE(depth, ["N", "H", "W"])
    KORNIA_CHECK(0.0 <= float(hidden_below) <= 1.0, f"hidden_poses: hidden_below must be in [0, 1], got {hidden_below}")
    N = depth.shape[0]
    hidden = torch.zeros(N, dtype=torch.bool, device=depth.device)
    vis = visible_fractions(depth)
    while float(hidden_below) > 0 and int((~hidden).sum()) > 1:
        cand = torch.where(hidden, torch.full_like(vis, float("inf")), vis)
        j = int(cand.argmin())
        if float(cand[j]) >= float(hidden_below):
            break
        hidden[j] = True
        vis = torch.where(hidden, vis, visible_fractions(depth, ~hidden))
    return hidden, vis


class OcclusionCheck:
    """Renders an image's poses at a reduced size and tells which of them the others hide.

    Args:
        hidden_below: a pose less than this share visible in front of the image's other poses is hidden (0: none).
        max_side: the renders' longer side, px (the image is rendered at this size or its own, whichever is
            smaller: a share of a silhouette needs no full resolution).
        render_backend: ``'torch'`` or ``'gl'``.

    Example:
        >>> import trimesh
        >>> from kspecpose.objects import ObjectModel
        >>> part = ObjectModel.from_trimesh(trimesh.creation.box((20., 20., 20.)), obj_id=1)
        >>> K = torch.tensor([[300., 0., 63.5], [0., 300., 63.5], [0., 0., 1.]])
        >>> R = torch.eye(3).expand(2, 3, 3); t = torch.tensor([[0., 0., 200.], [0., 0., 400.]])  # the second behind
        >>> hidden, vis = OcclusionCheck(0.15, max_side=64)({1: part}, [1, 1], R, t, K, (128, 128))
        >>> hidden.tolist(), round(float(vis[0]), 2)
        ([False, True], 1.0)
    """

    def __init__(self, hidden_below: float = 0.15, max_side: int = 320, render_backend: str = "torch") -> None:
        KORNIA_CHECK(0.0 <= float(hidden_below) <= 1.0, f"OcclusionCheck: hidden_below must be in [0, 1], got {hidden_below}")
        KORNIA_CHECK(int(max_side) >= 16, f"OcclusionCheck: max_side must be >= 16 px, got {max_side}")
        self.hidden_below = float(hidden_below)
        self.max_side = int(max_side)
        self.render_backend = render_backend
        self._renderers: dict[tuple[int, int], Any] = {}

    def __repr__(self) -> str:
        return f"OcclusionCheck(hidden_below={self.hidden_below}, max_side={self.max_side}, render_backend={self.render_backend!r})"

    def depth(self, models: Mapping[int, Any], obj_ids: Any, R: torch.Tensor, t: torch.Tensor, K: torch.Tensor, image_size: tuple[int, int]) -> torch.Tensor:
        """(N, h, w) depth of each pose rendered alone at the reduced size (``R`` (N, 3, 3), ``t`` (N, 3) mm, ``K`` (3, 3)
        of the ``image_size`` = (H, W) image)."""
        from kspecpose.render import Renderer

        H, W = int(image_size[0]), int(image_size[1])
        KORNIA_CHECK(H > 0 and W > 0, f"OcclusionCheck: image_size must be positive, got {image_size}")
        KORNIA_CHECK_SHAPE(K, ["3", "3"])
        s = min(1.0, self.max_side / max(H, W))
        h, w = max(1, round(H * s)), max(1, round(W * s))
        # Pixel centres at integers: scaling maps the image's pixel grid onto the smaller one.
        Ks = K.double().clone()
        Ks[0] = Ks[0] * (w / W)
        Ks[1] = Ks[1] * (h / H)
        Ks[0, 2] = (K[0, 2].double() + 0.5) * (w / W) - 0.5
        Ks[1, 2] = (K[1, 2].double() + 0.5) * (h / H) - 0.5
        key = (h, w)
        if key not in self._renderers:
            self._renderers[key] = Renderer(h, w, backend=self.render_backend)
        out = self._renderers[key].render(models, obj_ids, R, t, Ks.to(R.dtype), edges=False)
        return out.depth[:, 0]

    def __call__(
        self, models: Mapping[int, Any], obj_ids: Any, R: torch.Tensor, t: torch.Tensor, K: torch.Tensor, image_size: tuple[int, int]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(hidden (N,) bool, visible (N,) shares) of :func:`hidden_poses` for the N poses of one image."""
        KORNIA_CHECK_SHAPE(R, ["N", "3", "3"])
        KORNIA_CHECK_SHAPE(t, ["N", "3"])
        if R.shape[0] == 0:
            return torch.zeros(0, dtype=torch.bool), torch.zeros(0)
        hidden, vis = hidden_poses(self.depth(models, obj_ids, R, t, K, image_size), self.hidden_below)
        return hidden.cpu(), vis.cpu()


__all__ = ["OcclusionCheck", "hidden_poses", "visible_fractions"]
