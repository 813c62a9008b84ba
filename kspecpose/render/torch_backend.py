"""Pure-PyTorch z-buffer rasteriser: mask, depth and edges, batched on the poses' device.

Same conventions and edge rules as the GL backend (pixel centres at integers,
visibility at the centreline pixel against the 3x3 farthest surface, silhouette
from labels), so the two can be cross-checked. Faces with a vertex closer than
the near plane are skipped rather than clipped (an object crossing the camera
plane renders with holes there).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from kspecpose.render.edges import silhouette_from_labels
from kspecpose.render.instances import InstanceParams, group_by_mesh
from kspecpose.render.mesh_data import MeshData

# Pixel-face candidate pairs (or edge samples) processed per chunk: bounds peak memory.
_MAX_PAIRS = 1 << 22
# Edge samples every this many px along and across a line.
_SAMPLE_STEP = 0.5


def _tensor_cache(mesh: MeshData, device: torch.device) -> dict:
    cache = mesh.torch_cache
    key = str(device)
    if key not in cache:
        cache[key] = {
            "v": torch.from_numpy(mesh.vertices).to(device=device, dtype=torch.float64),
            "f": torch.from_numpy(mesh.faces.astype("int64")).to(device),
            "ev": torch.from_numpy(mesh.edge_vertices.astype("int64")).to(device),
            "en": torch.from_numpy(mesh.edge_normals).to(device=device, dtype=torch.float64),
            "es": torch.from_numpy(mesh.edge_sharp).to(device),
        }
    return cache[key]


def _project(pc: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """(n, M, 3) camera points, (n, 3, 3) K -> (n, M, 2) pixels (z assumed > 0)."""
    z = pc[..., 2]
    x, y = pc[..., 0] / z, pc[..., 1] / z
    u = K[:, None, 0, 0] * x + K[:, None, 0, 1] * y + K[:, None, 0, 2]
    v = K[:, None, 1, 1] * y + K[:, None, 1, 2]
    return torch.stack([u, v], -1)


def _rasterise_group(
    tm: dict, R: torch.Tensor, t: torch.Tensor, K: torch.Tensor, near: torch.Tensor, img: torch.Tensor,
    label: torch.Tensor, zbuf: torch.Tensor, lbuf: torch.Tensor, height: int, width: int, closed: bool = False,
) -> None:
    """Z-buffer one model at n poses into flat buffers ``zbuf``/``lbuf`` of (num_images * H * W,)."""
    pc = torch.einsum("nij,vj->nvi", R, tm["v"]) + t[:, None]  # (n, V, 3)
    f = tm["f"]
    tri = pc[:, f]  # (n, F, 3, 3)
    zt = tri[..., 2]
    front = (zt > near[:, None, None]).all(-1)
    safe = torch.cat([tri[..., :2], zt.clamp_min(1e-9)[..., None]], -1)
    uv = _project(safe.reshape(len(R), -1, 3), K).reshape(len(R), -1, 3, 2)
    uv = torch.where(front[..., None, None], uv, torch.zeros_like(uv))
    x0 = uv[..., 0].amin(-1).ceil().clamp(0, width - 1)
    x1 = uv[..., 0].amax(-1).floor().clamp(-1, width - 1)
    y0 = uv[..., 1].amin(-1).ceil().clamp(0, height - 1)
    y1 = uv[..., 1].amax(-1).floor().clamp(-1, height - 1)
    a = uv[..., 0, :], uv[..., 1, :], uv[..., 2, :]
    area = (a[1][..., 0] - a[0][..., 0]) * (a[2][..., 1] - a[0][..., 1]) - (a[1][..., 1] - a[0][..., 1]) * (
        a[2][..., 0] - a[0][..., 0]
    )
    bw = (x1 - x0 + 1).clamp_min(0)
    bh = (y1 - y0 + 1).clamp_min(0)
    ok = front & (area.abs() > 1e-12) & (bw > 0) & (bh > 0)
    if closed:
        # Faces turned to the camera have negative signed area in (u, v) (y down); the rest are hidden.
        ok &= area < 0
    ii, ff = torch.nonzero(ok, as_tuple=True)
    if len(ii) == 0:
        return
    # Scanline spans: one (face, row) pair per covered row, then only the pixels between the
    # triangle's edges on that row (bounding boxes of thin triangles are mostly empty).
    rows = bh[ii, ff].long()
    for rs, re_ in _chunks(rows, _MAX_PAIRS):
        rep = _expand(rows[rs:re_])
        fi, fj = ii[rs:re_][rep[0]], ff[rs:re_][rep[0]]
        py = y0[fi, fj] + rep[1].double()
        p = uv[fi, fj]  # (P, 3, 2)
        pa, pb = p, p.roll(-1, dims=1)
        dy = pb[..., 1] - pa[..., 1]
        tt = (py[:, None] - pa[..., 1]) / torch.where(dy == 0, torch.ones_like(dy), dy)
        cross = (dy != 0) & (tt >= 0) & (tt <= 1)
        xs = pa[..., 0] + tt * (pb[..., 0] - pa[..., 0])
        xl = torch.where(cross, xs, torch.full_like(xs, math.inf)).amin(1)
        xr = torch.where(cross, xs, torch.full_like(xs, -math.inf)).amax(1)
        sx0 = (xl - 1e-6).ceil().clamp(0, width - 1)
        sx1 = (xr + 1e-6).floor().clamp(-1, width - 1)
        span = (sx1 - sx0 + 1).clamp_min(0).long()
        for ps, pe in _chunks(span, _MAX_PAIRS):
            prep = _expand(span[ps:pe])
            k = ps + prep[0]
            px = sx0[k] + prep[1].double()
            qy = py[k]
            q = p[k]
            ar = area[fi[k], fj[k]]
            w0 = ((q[:, 1, 0] - px) * (q[:, 2, 1] - qy) - (q[:, 1, 1] - qy) * (q[:, 2, 0] - px)) / ar
            w1 = ((q[:, 2, 0] - px) * (q[:, 0, 1] - qy) - (q[:, 2, 1] - qy) * (q[:, 0, 0] - px)) / ar
            w2 = 1.0 - w0 - w1
            zz = zt[fi[k], fj[k]]
            # Perspective-correct depth: 1/z is affine in screen space.
            z = 1.0 / (w0 / zz[:, 0] + w1 / zz[:, 1] + w2 / zz[:, 2])
            inside = (w0 >= 0) & (w1 >= 0) & (w2 >= 0) & (z > 0)
            pose = fi[k]
            lin = (img[pose] * height + qy.long()) * width + px.long()
            lin, z, lab = lin[inside], z[inside], label[pose][inside]
            zbuf.scatter_reduce_(0, lin, z, reduce="amin", include_self=True)
            win = z <= zbuf[lin]
            lbuf[lin[win]] = lab[win]


def _chunks(counts: torch.Tensor, max_total: int) -> list[tuple[int, int]]:
    """Split ``counts`` into consecutive ranges whose sums stay under ``max_total`` (one item at least)."""
    if len(counts) == 0:
        return []
    csum = counts.cumsum(0)
    bounds = [0]
    while bounds[-1] < len(counts):
        base = csum[bounds[-1] - 1] if bounds[-1] > 0 else 0
        nxt = int(torch.searchsorted(csum, base + max_total, right=True))
        bounds.append(max(nxt, bounds[-1] + 1))
    return list(zip(bounds[:-1], bounds[1:]))


def _expand(counts: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """For counts c_i: (item index, 0..c_i-1 offset) of every one of the sum(c_i) elements."""
    item = torch.repeat_interleave(torch.arange(len(counts), device=counts.device), counts)
    start = torch.cumsum(counts, 0) - counts
    off = torch.arange(len(item), device=counts.device) - start[item]
    return item, off


def _edges_group(
    tm: dict, R: torch.Tensor, t: torch.Tensor, K: torch.Tensor, near: torch.Tensor, tol: torch.Tensor,
    img: torch.Tensor, zmax: torch.Tensor, ebuf: torch.Tensor, height: int, width: int, edge_width: float,
    closed: bool = False,
) -> None:
    """Draw the visible sharp edges and contours of one model at n poses into flat ``ebuf``."""
    if len(tm["ev"]) == 0:
        return
    n = len(R)
    ev = tm["ev"]
    pc = torch.einsum("nij,ej->nei", R, tm["v"][ev.reshape(-1)]).reshape(n, -1, 2, 3) + t[:, None, None]
    nc = torch.einsum("nij,ekj->neki", R, tm["en"])  # (n, E, 2, 3)
    facing = (nc * pc[:, :, :1]).sum(-1)  # (n, E, 2)
    sharp = tm["es"][None]
    if closed:
        # As in GL: on a closed mesh a sharp edge between two back faces is hidden anyway.
        sharp = sharp & ((facing[..., 0] < 0) | (facing[..., 1] < 0))
    draw = sharp | (facing[..., 0] * facing[..., 1] < 0)
    a, b = pc[:, :, 0], pc[:, :, 1]
    zn = near[:, None, None]
    draw &= (a[..., 2] >= zn[..., 0]) | (b[..., 2] >= zn[..., 0])
    ii, ee = torch.nonzero(draw, as_tuple=True)
    if len(ii) == 0:
        return
    a, b = a[ii, ee], b[ii, ee]
    znn = near[ii][:, None]
    # Clip to the near plane.
    ta = ((znn[:, 0] - a[:, 2]) / (b[:, 2] - a[:, 2])).clamp(0, 1)
    tb = ((znn[:, 0] - b[:, 2]) / (a[:, 2] - b[:, 2])).clamp(0, 1)
    a2 = torch.where((a[:, 2:] < znn), a + ta[:, None] * (b - a), a)
    b2 = torch.where((b[:, 2:] < znn), b + tb[:, None] * (a - b), b)
    Ki = K[ii]
    pa = _project(a2[:, None], Ki)[:, 0]
    pb = _project(b2[:, None], Ki)[:, 0]
    za, zb = a2[:, 2], b2[:, 2]
    d = pb - pa
    L = d.norm(dim=-1)
    dirv = torch.where(L[:, None] > 1e-6, d / L.clamp_min(1e-6)[:, None], torch.tensor([1.0, 0.0], device=d.device, dtype=d.dtype))
    nrm = torch.stack([-dirv[:, 1], dirv[:, 0]], -1)
    h = 0.5 * float(edge_width)
    # Keep only lines that can touch the image.
    lo = torch.minimum(pa, pb) - h - 1
    hi = torch.maximum(pa, pb) + h + 1
    vis = (hi[:, 0] >= 0) & (lo[:, 0] <= width - 1) & (hi[:, 1] >= 0) & (lo[:, 1] <= height - 1)
    keep = torch.nonzero(vis, as_tuple=True)[0]
    if len(keep) == 0:
        return
    ii, pa, pb, za, zb, L, dirv, nrm = ii[keep], pa[keep], pb[keep], za[keep], zb[keep], L[keep], dirv[keep], nrm[keep]
    # Along-line samples from -h to L + h (square caps, as the GL quads).
    n_along = ((L + 2 * h) / _SAMPLE_STEP).ceil().clamp(1, 8 * max(height, width)).long() + 1
    # Candidate pixels around each sample; a pixel is covered when its centre lies within h of the
    # centreline (GL's quad coverage) and in this sample's slab along the line.
    rad = math.ceil(h + _SAMPLE_STEP)
    rng = torch.arange(-rad, rad + 1, device=R.device, dtype=torch.float64)
    grid = torch.stack(torch.meshgrid(rng, rng, indexing="xy"), -1).reshape(-1, 2)
    tol_i = tol[ii]
    for s, e in _chunks(n_along, max(1, _MAX_PAIRS // len(grid))):
        cnt = n_along[s:e]
        item, k = _expand(cnt)
        rep = s + item
        step = (L[rep] + 2 * h) / (cnt[item] - 1).clamp_min(1).double()
        along = -h + k.double() * step
        sfrac = (along / L[rep].clamp_min(1e-9)).clamp(0, 1)
        z = 1.0 / ((1 - sfrac) / za[rep] + sfrac / zb[rep])
        c = pa[rep] + along[:, None] * dirv[rep]
        cu, cv = torch.round(c[:, 0]), torch.round(c[:, 1])
        cu_c, cv_c = cu.clamp(0, width - 1).long(), cv.clamp(0, height - 1).long()
        # Outside the image the GL pass clamps the neighbourhood to the border: same here.
        lin = (img[ii[rep]] * height + cv_c) * width + cu_c
        ok = z <= zmax[lin] + tol_i[rep]
        # Fragments of the widened line.
        base = torch.stack([cu, cv], -1)
        q = base[:, None, :] + grid[None]  # (P, G, 2) pixel centres
        rel = q - c[:, None, :]
        perp = (rel * nrm[rep][:, None, :]).sum(-1)
        al = (rel * dirv[rep][:, None, :]).sum(-1)
        qu, qv = q[..., 0], q[..., 1]
        qin = (
            ok[:, None] & (perp.abs() < h) & (al.abs() <= 0.5 * step[:, None] + 1e-9)
            & (qu >= 0) & (qu <= width - 1) & (qv >= 0) & (qv <= height - 1)
        )
        qlin = (img[ii[rep]][:, None] * height + qv.clamp(0, height - 1).long()) * width + qu.clamp(0, width - 1).long()
        ebuf[qlin[qin]] = 1.0


def torch_render(
    meshes: list[MeshData],
    p: InstanceParams,
    num_images: int,
    height: int,
    width: int,
    edge_width: float = 1.0,
    edges: bool = True,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """Rasterise instances into ``num_images`` images (same contract as ``gl_render``, torch tensors).

    Returns:
        z (num_images, H, W) float32 (0 = empty), labels (num_images, H, W) float32
        (0 = empty), edges (num_images, H, W) float32 in {0, 1} or None; on ``p.R``'s device.
    """
    dev = p.R.device
    n_pix = num_images * height * width
    zbuf = torch.full((n_pix,), math.inf, dtype=torch.float64, device=dev)
    lbuf = torch.zeros(n_pix, dtype=torch.float64, device=dev)
    groups = group_by_mesh(meshes)
    for members in groups:
        idx = torch.as_tensor(members, dtype=torch.long, device=dev)
        tm = _tensor_cache(meshes[members[0]], dev)
        _rasterise_group(
            tm, p.R[idx], p.t[idx], p.K[idx], p.near[idx], p.tile[idx], p.label[idx], zbuf, lbuf, height, width,
            closed=meshes[members[0]].closed,
        )
    empty = torch.isinf(zbuf)
    z = torch.where(empty, torch.zeros_like(zbuf), zbuf).view(num_images, height, width)
    lab = torch.where(empty, torch.zeros_like(lbuf), lbuf).view(num_images, height, width)
    e_img = None
    if edges:
        zinf = zbuf.view(num_images, 1, height, width)
        zmax = F.max_pool2d(F.pad(zinf, (1, 1, 1, 1), mode="replicate"), 3, stride=1).reshape(-1)
        ebuf = torch.zeros(n_pix, dtype=torch.float32, device=dev)
        for members in groups:
            idx = torch.as_tensor(members, dtype=torch.long, device=dev)
            tm = _tensor_cache(meshes[members[0]], dev)
            _edges_group(
                tm, p.R[idx], p.t[idx], p.K[idx], p.near[idx], p.tol[idx], p.tile[idx], zmax, ebuf, height, width, edge_width,
                closed=meshes[members[0]].closed,
            )
        e_img = ebuf.view(num_images, height, width)
        # As in GL: closed meshes' silhouettes are among their contours; others use the mask outline.
        if not all(m.closed for m in meshes):
            sil = silhouette_from_labels(lab.round().long(), z, edge_width)
            e_img = torch.where(sil, torch.ones_like(e_img), e_img)
    return z.float(), lab.float(), e_img
