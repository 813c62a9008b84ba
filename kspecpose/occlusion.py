"""Poses of one image against each other: how much of each silhouette lies in front of the others.

A detector finds a long part twice, whole and in pieces, and the template stage poses each box on its own: a piece
becomes the whole part placed farther away (the templates take their depth from the box), and in its own crop it
verifies as well as the whole. Set beside the image's other poses it cannot be what the image shows: its whole
silhouette lies behind the nearer pose of the same part. A pose that would be hidden behind the image's other
poses explains no pixel of the image, so :class:`~kspecpose.pipeline.PoseEstimator` drops it (``hidden_below``).

Not every nearer pose may hide another (:func:`occluder_pairs`): two poses of one part at about one depth are the
part posed twice, and a poorly verified pose placed near the camera (a small part stretched over a large box) is
the false one, not the well verified pose behind it. With both rules the check dropped no right pose on the
built-in test and held-out splits, and without them 7 (docs/accuracy.md, detector section, session 21).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from kornia.core.check import KORNIA_CHECK, KORNIA_CHECK_SHAPE

# The default share below which a pose counts as hidden (chosen on a held-out split, docs/accuracy.md session 21).
HIDDEN_BELOW = 0.15


def _occluder_mask(occluders: torch.Tensor | None, N: int, device: torch.device) -> torch.Tensor:
    """(N, N) bool ``[j, i]`` (j may hide i), the diagonal off: ``occluders``, checked, or every other pose."""
    eye = torch.eye(N, dtype=torch.bool, device=device)
    if occluders is None:
        return ~eye
    allowed = torch.as_tensor(occluders, dtype=torch.bool).to(device)
    KORNIA_CHECK(allowed.shape == (N, N), f"occluders must be ({N}, {N}), got {tuple(allowed.shape)}")
    return allowed & ~eye


def visible_fractions(depth: torch.Tensor, occluders: torch.Tensor | None = None) -> torch.Tensor:
    """Each rendered pose's share of its silhouette that no pose allowed to hide it is in front of.

    Args:
        depth: (N, H, W) camera z of each pose rendered alone, mm; 0 where its silhouette is not.
        occluders: optional (N, N) bool, ``occluders[j, i]``: pose j may hide pose i (default: every other pose; the
            diagonal is ignored).

    Returns:
        (N,) in [0, 1]; 1 for a pose with no pixel in the render (nothing of it can be hidden).

    Convention:
        A pixel is hidden where an allowed pose's depth is strictly smaller (nearer the camera).

    Example:
        >>> near = torch.zeros(1, 4, 4); near[0, :, :2] = 100.0   # the left half, 100 mm away
        >>> far = torch.full((1, 4, 4), 200.0)                      # the whole image, 200 mm away
        >>> visible_fractions(torch.cat([near, far])).tolist()
        [1.0, 0.5]
    """
    KORNIA_CHECK_SHAPE(depth, ["N", "H", "W"])
    N = depth.shape[0]
    allowed = _occluder_mask(occluders, N, depth.device)
    inf = torch.tensor(float("inf"), dtype=depth.dtype, device=depth.device)
    z = torch.where(depth > 0, depth, inf)
    area = (depth > 0).flatten(1).sum(1)
    out = torch.ones(N, dtype=torch.float32, device=depth.device)
    for i in range(N):
        if int(area[i]) == 0 or not bool(allowed[:, i].any()):
            continue
        front = torch.where(allowed[:, i, None, None], z, inf).amin(0)
        seen = (depth[i] > 0) & ~(front < z[i])
        out[i] = seen.sum().float() / area[i].float()
    return out


def hidden_poses(depth: torch.Tensor, hidden_below: float, occluders: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The poses hidden behind the others, removed one at a time, least visible first.

    A pose removed no longer hides anything, so a false pose in front cannot take a true one with it unless the
    true one is still hidden once every less visible pose is gone.

    Args:
        depth: (N, H, W) as :func:`visible_fractions`; occluders: (N, N) as there.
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
    allowed = _occluder_mask(occluders, N, depth.device)
    hidden = torch.zeros(N, dtype=torch.bool, device=depth.device)
    vis = visible_fractions(depth, allowed)
    while float(hidden_below) > 0 and int((~hidden).sum()) > 1:
        cand = torch.where(hidden, torch.full_like(vis, float("inf")), vis)
        j = int(cand.argmin())
        if float(cand[j]) >= float(hidden_below):
            break
        hidden[j] = True
        vis = torch.where(hidden, vis, visible_fractions(depth, allowed & ~hidden[:, None]))
    return hidden, vis


def occluder_pairs(z: torch.Tensor, diameters: torch.Tensor, scores: torch.Tensor | None, depth_margin: float, score_margin: float) -> torch.Tensor:
    """(N, N) bool, ``[j, i]``: pose j may hide pose i.

    j must lie nearer than i by ``depth_margin`` times the larger of their diameters (two poses of one part at
    about one depth are the part posed twice, not one in front of the other), and, with ``scores``, verify at most
    ``score_margin`` below i (a poorly verified pose placed near the camera, a small part stretched over a large
    box, does not take a well verified one with it).

    Args:
        z: (N,) the poses' depths (``t_z``), mm; diameters: (N,) their parts' diameters, mm; scores: (N,) or None.

    Example:
        >>> occluder_pairs(torch.tensor([300., 420.]), torch.tensor([75., 75.]), torch.tensor([0.83, 0.88]), 0.5, 0.1).tolist()
        [[False, True], [False, False]]
    """
    KORNIA_CHECK_SHAPE(z, ["N"])
    KORNIA_CHECK(diameters.shape == z.shape, f"occluder_pairs: diameters must be {tuple(z.shape)}, got {tuple(diameters.shape)}")
    d = torch.maximum(diameters[:, None], diameters[None, :])
    out = z[:, None] < z[None, :] - float(depth_margin) * d
    if scores is not None:
        s = torch.as_tensor(scores, dtype=torch.float32).reshape(-1).to(z.device)
        KORNIA_CHECK(s.shape == z.shape, f"occluder_pairs: scores must be {tuple(z.shape)}, got {tuple(s.shape)}")
        out = out & (s[:, None] >= s[None, :] - float(score_margin))
    return out & ~torch.eye(z.shape[0], dtype=torch.bool, device=z.device)


class OcclusionCheck:
    """Renders an image's poses at a reduced size and tells which of them the others hide.

    Args:
        hidden_below: a pose less than this share visible in front of the image's other poses is hidden (0: none).
        depth_margin, score_margin: which poses may hide which (:func:`occluder_pairs`): nearer by this many
            diameters, and verified at most this much lower.
        max_side: the renders' longer side, px (the image is rendered at this size or its own, whichever is
            smaller: a share of a silhouette needs no full resolution).
        render_backend: ``'torch'`` or ``'gl'``.

    Example:
        >>> import trimesh
        >>> from kspecpose.objects import ObjectModel
        >>> part = ObjectModel.from_trimesh(trimesh.creation.box((20., 20., 20.)), obj_id=1)
        >>> K = torch.tensor([[300., 0., 63.5], [0., 300., 63.5], [0., 0., 1.]])
        >>> R = torch.eye(3).expand(2, 3, 3); t = torch.tensor([[0., 0., 200.], [0., 0., 400.]])  # the second behind
        >>> hidden, vis = OcclusionCheck(0.15, max_side=64)({1: part}, [1, 1], R, t, K, (128, 128), scores=[0.8, 0.8])
        >>> hidden.tolist(), round(float(vis[0]), 2)
        ([False, True], 1.0)
    """

    def __init__(
        self, hidden_below: float = HIDDEN_BELOW, depth_margin: float = 0.5, score_margin: float = 0.1, max_side: int = 320, render_backend: str = "torch"
    ) -> None:
        KORNIA_CHECK(0.0 <= float(hidden_below) <= 1.0, f"OcclusionCheck: hidden_below must be in [0, 1], got {hidden_below}")
        KORNIA_CHECK(float(depth_margin) >= 0, f"OcclusionCheck: depth_margin must be >= 0 diameters, got {depth_margin}")
        KORNIA_CHECK(float(score_margin) >= 0, f"OcclusionCheck: score_margin must be >= 0, got {score_margin}")
        KORNIA_CHECK(int(max_side) >= 16, f"OcclusionCheck: max_side must be >= 16 px, got {max_side}")
        self.hidden_below = float(hidden_below)
        self.depth_margin = float(depth_margin)
        self.score_margin = float(score_margin)
        self.max_side = int(max_side)
        self.render_backend = render_backend
        self._renderers: dict[tuple[int, int], Any] = {}

    def __repr__(self) -> str:
        return (f"OcclusionCheck(hidden_below={self.hidden_below}, depth_margin={self.depth_margin}, score_margin={self.score_margin}, "
                f"max_side={self.max_side}, render_backend={self.render_backend!r})")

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
        self, models: Mapping[int, Any], obj_ids: Any, R: torch.Tensor, t: torch.Tensor, K: torch.Tensor, image_size: tuple[int, int],
        scores: Any = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(hidden (N,) bool, visible (N,) shares) of :func:`hidden_poses` for the N poses of one image, ``scores`` (N,)
        their verification scores (None: any nearer pose may hide)."""
        KORNIA_CHECK_SHAPE(R, ["N", "3", "3"])
        KORNIA_CHECK_SHAPE(t, ["N", "3"])
        if R.shape[0] <= 1:  # nothing to hide it, and no render needed
            return torch.zeros(R.shape[0], dtype=torch.bool), torch.ones(R.shape[0])
        ids = [int(i) for i in torch.as_tensor(obj_ids).reshape(-1).tolist()]
        diameters = torch.tensor([float(models[i].diameter) for i in ids], dtype=torch.float32)
        pairs = occluder_pairs(t[:, 2].float().cpu(), diameters, None if scores is None else torch.as_tensor(scores, dtype=torch.float32).cpu(),
                               self.depth_margin, self.score_margin)
        depth = self.depth(models, ids, R, t, K, image_size)
        hidden, vis = hidden_poses(depth, self.hidden_below, pairs.to(depth.device))
        return hidden.cpu(), vis.cpu()


__all__ = ["HIDDEN_BELOW", "OcclusionCheck", "hidden_poses", "occluder_pairs", "visible_fractions"]
