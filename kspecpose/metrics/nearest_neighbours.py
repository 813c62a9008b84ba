"""Exact nearest-neighbour distances between batched point sets (the core of ADD-S)."""

from __future__ import annotations

import numpy as np
import torch
from kornia.core.check import KORNIA_CHECK
from scipy.spatial import cKDTree

BACKENDS = ("auto", "torch", "kdtree")


def _torch_nearest(queries: torch.Tensor, reference: torch.Tensor, chunk_elements: int) -> torch.Tensor:
    B, M, _ = queries.shape
    N = reference.shape[1]
    ref_sq = (reference * reference).sum(-1)  # (Br, N)
    batch_step = max(1, chunk_elements // N) if reference.shape[0] > 1 else B
    out = []
    for b0 in range(0, B, batch_step):
        q_b = queries[b0 : b0 + batch_step]
        r_b = reference[b0 : b0 + batch_step] if reference.shape[0] > 1 else reference
        rs_b = ref_sq[b0 : b0 + batch_step] if reference.shape[0] > 1 else ref_sq
        rows = max(1, chunk_elements // (r_b.shape[0] * N))
        parts = []
        for m0 in range(0, M, rows):
            q = q_b[:, m0 : m0 + rows]
            with torch.no_grad():
                # |q|^2 is constant per row, so the argmin needs only |r|^2 - 2 q.r (one batched GEMM).
                score = torch.baddbmm(rs_b[:, None, :], q, r_b.transpose(1, 2), alpha=-2.0)
                idx = score.argmin(dim=-1)  # (b, rows)
            if r_b.shape[0] == 1:
                nearest = r_b[0][idx]
            else:
                nearest = torch.gather(r_b, 1, idx[..., None].expand(-1, -1, 3))
            # Recompute the winner's distance directly: the GEMM form loses precision by cancellation.
            parts.append(torch.linalg.vector_norm(q - nearest, dim=-1))
        out.append(torch.cat(parts, dim=1))
    return torch.cat(out, dim=0)


def _kdtree_nearest(queries: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
    workers = max(1, torch.get_num_threads())
    q = queries.detach().cpu().double().numpy()
    r = reference.detach().cpu().double().numpy()
    if r.shape[0] == 1:
        d, _ = cKDTree(r[0]).query(q.reshape(-1, 3), k=1, workers=workers)
        d = d.reshape(q.shape[:2])
    else:
        d = np.stack([cKDTree(r[b]).query(q[b], k=1, workers=workers)[0] for b in range(q.shape[0])])
    return torch.from_numpy(d).to(dtype=queries.dtype, device=queries.device)


def nearest_distances(
    queries: torch.Tensor,
    reference: torch.Tensor,
    backend: str = "auto",
    chunk_elements: int = 2**24,
) -> torch.Tensor:
    """Distance from every query point to its nearest reference point, exactly.

    Two exact backends:

    - ``"torch"``: brute force in chunks of at most ``chunk_elements`` query-reference
      pairs (memory bounded, any device, gradients flow through the chosen neighbour);
    - ``"kdtree"``: :class:`scipy.spatial.cKDTree` in float64 on the CPU with
      ``torch.get_num_threads()`` workers; one tree when the reference is shared. No gradients.

    ``"auto"`` picks ``"kdtree"`` for CPU tensors that need no gradient (about 40x faster there
    on 10k points), else ``"torch"`` (accelerators, autograd).

    Args:
        queries: (B, M, 3).
        reference: (N, 3) shared by the batch, or (B, N, 3).
        backend: ``"auto"``, ``"torch"`` or ``"kdtree"``.
        chunk_elements: largest number of pairs scored at once by the torch backend.

    Returns:
        (B, M) distances, in the queries' dtype and device.

    Example:
        >>> q = torch.tensor([[[0., 0., 1.], [3., 0., 0.]]])
        >>> d = nearest_distances(q, torch.zeros(1, 3), backend="torch")
        >>> torch.allclose(d, torch.tensor([[1., 3.]]), atol=1e-4)
        True
    """
    KORNIA_CHECK(backend in BACKENDS, f"backend: expected one of {BACKENDS}, got {backend!r}")
    KORNIA_CHECK(
        queries.dim() == 3 and queries.shape[-1] == 3, f"queries: expected (B, M, 3), got {tuple(queries.shape)}"
    )
    KORNIA_CHECK(
        reference.dim() in (2, 3) and reference.shape[-1] == 3 and reference.shape[-2] >= 1,
        f"reference: expected (N, 3) or (B, N, 3) with N >= 1, got {tuple(reference.shape)}",
    )
    KORNIA_CHECK(int(chunk_elements) >= 1, f"chunk_elements must be >= 1, got {chunk_elements}")
    if reference.dim() == 2:
        reference = reference[None]
    else:
        KORNIA_CHECK(
            reference.shape[0] == queries.shape[0],
            f"reference: batch size {reference.shape[0]} does not match the queries' {queries.shape[0]}",
        )
    reference = reference.to(queries)
    # Distances are translation invariant: centring both sets on the reference keeps
    # coordinates object-sized, which keeps the GEMM scores accurate.
    centre = reference.mean(dim=1, keepdim=True).detach()
    queries, reference = queries - centre, reference - centre
    if backend == "auto":
        needs_grad = torch.is_grad_enabled() and (queries.requires_grad or reference.requires_grad)
        backend = "kdtree" if queries.device.type == "cpu" and not needs_grad else "torch"
    if backend == "kdtree":
        return _kdtree_nearest(queries, reference)
    if reference.shape[0] == 1:
        # A shared reference lets the whole batch go through one GEMM per chunk.
        B, M, _ = queries.shape
        return _torch_nearest(queries.reshape(1, B * M, 3), reference, int(chunk_elements)).reshape(B, M)
    return _torch_nearest(queries, reference, int(chunk_elements))
