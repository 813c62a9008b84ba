"""``duel_scores``: look-alike hypotheses compared on the edges where they differ, not on all their edges.

Two spins of a near-symmetric part share nearly every edge; they differ only where the deciding feature (a set-screw
hole, a flat, a housing's lug) is drawn. A whole-image verification averages that small difference with the noise of
everything else (the scores of a right and a 40°-wrong spin of the housing differ by 0.01), so it cannot choose.
Here each pair of hypotheses of one box is compared on its own difference:

- hypothesis A's *own* edges are its rendered visible edges more than ``separation`` px from any of B's;
- their *support* is the share of them that an image edge of the same orientation explains (the verifier's forward
  term, read in its distance maps), with one success and one failure added (a Beta(1, 1) prior), so a handful of
  own pixels says little and none at all says 0.5;
- A beats B by ``support(A's own) - support(B's own)``; a hypothesis' duel score is its mean margin over the others.

A spin that hides the feature has no own edges (support 0.5): it wins when the other spin's feature is not in the
image (support below 0.5) and loses when it is, which is the case a per-pixel reweighting of the whole verification
got wrong (a hypothesis that draws nothing is never contradicted there).
"""

from __future__ import annotations

import torch
from kornia.core.check import KORNIA_CHECK, KORNIA_CHECK_SHAPE

from kspecpose.coarse.verify import _read_oriented, edge_weight
from kspecpose.edges import edge_orientation, oriented_distance_at


@torch.no_grad()
def duel_scores(
    verifier: object,
    view: object,
    index: torch.Tensor,
    obj_ids: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
    separation: float = 2.0,
) -> torch.Tensor:
    """Each hypothesis' mean margin over the other hypotheses of its box, on the edges where they differ.

    Args:
        verifier: the :class:`~kspecpose.coarse.verify.PoseVerifier` whose renderer, crop and edge maps are used.
        view: its :meth:`~kspecpose.coarse.verify.PoseVerifier.view` of the boxes.
        index: (N,) long, the box of each hypothesis; obj_ids: (N,) long.
        R: (N, 3, 3), t: (N, 3) object-to-camera in the image's camera, mm.
        separation: px of the verification crop beyond which an edge pixel counts as the hypothesis' own.

    Returns:
        (N,) in [-1, 1]; 0 for a hypothesis alone in its box.

    Example:
        >>> import trimesh
        >>> from kspecpose.coarse.verify import PoseVerifier, VerifySettings
        >>> from kspecpose.objects import ObjectModel
        >>> from kspecpose.render import Renderer
        >>> part = ObjectModel.from_trimesh(trimesh.creation.box((30., 14., 8.)), obj_id=1)
        >>> K = torch.tensor([[500., 0., 63.5], [0., 500., 63.5], [0., 0., 1.]])
        >>> Rz = lambda a: torch.tensor([[[a.cos(), -a.sin(), 0.], [a.sin(), a.cos(), 0.], [0., 0., 1.]]])
        >>> R = torch.cat([Rz(torch.tensor(0.3)), Rz(torch.tensor(0.9))]); t = torch.tensor([[0., 0., 200.]] * 2)
        >>> img = Renderer(128, 128, backend="torch").render([part], [1], R[:1], t[:1], K).mask.float().expand(1, 3, -1, -1)
        >>> v = PoseVerifier({1: part}, VerifySettings(crop_size=64))
        >>> view = v.view(img, K[None], torch.tensor([[30., 40., 98., 88.]]))
        >>> s = duel_scores(v, view, torch.tensor([0, 0]), torch.tensor([1, 1]), R, t)
        >>> bool(s[0] > 0.2 and s[1] < -0.2)
        True
    """
    KORNIA_CHECK_SHAPE(R, ["N", "3", "3"])
    KORNIA_CHECK_SHAPE(t, ["N", "3"])
    N = R.shape[0]
    index = torch.as_tensor(index, dtype=torch.long).reshape(-1)
    obj_ids = torch.as_tensor(obj_ids, dtype=torch.long).reshape(-1)
    KORNIA_CHECK(index.numel() == N and obj_ids.numel() == N, f"duel_scores: {N} poses need {N} box indices and ids")
    KORNIA_CHECK(float(separation) > 0, f"duel_scores: separation must be > 0 px, got {separation}")
    # Pairs of hypotheses of the same box, both orders.
    same = (index[:, None] == index[None, :]) & ~torch.eye(N, dtype=torch.bool)
    if N < 2 or not bool(same.any()):
        return torch.zeros(N)
    ii, jj = same.nonzero(as_tuple=True)
    st = verifier.settings
    r = verifier.renderer.render(verifier.models, obj_ids, R.float(), t.float(), view.K_crop[index].float(), edges=True)
    edges = (r.edges > 0.5) & view.valid[index]  # (N, 1, S, S)
    theta = edge_orientation(edges.float(), where=edges)
    # Forward support of every rendered edge pixel, in its own orientation channel (the verifier's forward term).
    support = edge_weight(_read_oriented(view.dist, index, theta, edges[:, 0]), float(st.tolerance))[:, None] * edges  # (N, 1, S, S)
    # i's edge pixels within `separation` of any of j's edges (orientation-agnostic) are shared, the rest are i's own.
    zero = torch.zeros_like(theta[ii])
    d_pair = oriented_distance_at(edges[jj].float(), zero, edges[ii], zero, 1, float(separation))
    own = edges[ii] & (d_pair > float(separation))
    n_own = own.flatten(1).sum(1).float()
    hits = (support[ii] * own).flatten(1).sum(1)
    # p[i, j]: the support of i's own edges against j; i's margin over j is p[i, j] - p[j, i].
    p = torch.zeros(N, N)
    p[ii, jj] = ((hits + 1.0) / (n_own + 2.0)).cpu().float()
    margin = (p - p.T) * same
    return margin.sum(1) / same.sum(1).clamp_min(1)


__all__ = ["duel_scores"]
