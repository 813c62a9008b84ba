"""OpenGL (moderngl, headless EGL) backend: mask, depth and edges of many poses per call.

Poses are tiled into one framebuffer and drawn with instancing (one draw call per
model per pass); the whole batch is read back once.

Passes, per batch:
1. triangles -> ``RG32F`` (camera z in mm, label), hardware depth test (back
   faces culled for closed meshes);
2. edges -> ``R8``: the vertex shader keeps sharp edges and this pose's occluding
   contours; they are drawn as native (wide) lines, or as quads from a geometry
   shader where wide lines are unavailable; each fragment is depth-tested against
   pass 1's z texture at its centreline pixel, so the depth output is untouched;
3. for open meshes only, a full-screen pass adds the silhouette from the labels
   (a closed mesh's silhouette is among its contours).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from kspecpose.render.edges import silhouette_radius
from kspecpose.render.gl_context import GLState, gl_session
from kspecpose.render.gl_shaders import (
    EDGE_FS,
    EDGE_GS,
    EDGE_LINE_FS,
    EDGE_LINE_VS,
    EDGE_VS,
    FULLSCREEN_VS,
    INSTANCE_ATTRS,
    INSTANCE_FLOATS,
    INSTANCE_FORMAT,
    MESH_FS,
    MESH_VS,
    SILHOUETTE_FS,
)
from kspecpose.render.instances import InstanceParams, group_by_mesh
from kspecpose.render.mesh_data import MeshData

_GL_CLIP_DISTANCE0 = 0x3000
# Tiles are stacked in one column, so a batch reads back straight into a (B, H, W) array.
_MAX_FB_SIDE = 16384
_MAX_GL_MODELS = 64


@dataclass
class _GLMesh:
    """GL objects for one model: vertex/index/edge buffers, a per-instance buffer and the VAOs."""

    key: tuple
    source: MeshData
    vbo: object
    ibo: object
    lvbo: object
    inst: object
    inst_capacity: int
    vao_mesh: object
    vao_edge: object
    vao_line: object
    num_edges: int

    def gl_objects(self) -> list:
        return [self.vao_mesh, self.vao_edge, self.vao_line, self.inst, self.lvbo, self.ibo, self.vbo]


def _programs(st: GLState) -> dict:
    def make() -> dict:
        ctx = st.ctx
        quad = ctx.buffer(np.array([-1, -1, 3, -1, -1, 3], dtype="f4").tobytes())
        sil = ctx.program(vertex_shader=FULLSCREEN_VS, fragment_shader=SILHOUETTE_FS)
        return {
            "mesh": ctx.program(vertex_shader=MESH_VS, fragment_shader=MESH_FS),
            "edge": ctx.program(vertex_shader=EDGE_VS, geometry_shader=EDGE_GS, fragment_shader=EDGE_FS),
            "line": ctx.program(vertex_shader=EDGE_LINE_VS, fragment_shader=EDGE_LINE_FS),
            "sil": sil,
            "quad": quad,
            "vao_sil": ctx.vertex_array(sil, [(quad, "2f", "in_xy")]),
        }

    return st.get_or_create("programs", "tiles", make)


def _instance_content(inst) -> tuple:
    return (inst, INSTANCE_FORMAT, *INSTANCE_ATTRS)


def _gl_mesh(st: GLState, mesh: MeshData, capacity: int) -> _GLMesh:
    """The cached GL buffers of a mesh, with an instance buffer of at least ``capacity`` poses."""
    cache = st.cache("meshes")
    key = (id(mesh), mesh.vertices.shape, mesh.faces.shape, mesh.edge_vertices.shape)
    g = cache.get(key)
    if g is not None and g.source is mesh and g.inst_capacity >= capacity:
        cache[key] = cache.pop(key)  # LRU order
        return g
    ctx = st.ctx
    progs = _programs(st)
    if g is not None and g.source is mesh:
        vbo, ibo, lvbo, num_edges = g.vbo, g.ibo, g.lvbo, g.num_edges
        for o in (g.vao_mesh, g.vao_edge, g.vao_line, g.inst):
            o.release()
    else:
        if g is not None:
            for o in g.gl_objects():
                o.release()
        vbo = ctx.buffer(np.ascontiguousarray(mesh.vertices, dtype="f4").tobytes())
        ibo = ctx.buffer(np.ascontiguousarray(mesh.faces, dtype="i4").tobytes())
        ev = mesh.edge_vertices
        pos = mesh.vertices[ev.reshape(-1)].reshape(-1, 2, 3)
        nrm = np.repeat(mesh.edge_normals[:, None], 2, axis=1)  # (E, 2 endpoints, 2 faces, 3)
        sharp = np.repeat(mesh.edge_sharp.astype("f4")[:, None, None], 2, axis=1)
        num_edges = len(ev)
        # Each line vertex also carries its edge's other endpoint (the native-line shader needs both).
        other = pos[:, ::-1]
        ldata = np.concatenate([pos, other, nrm[:, :, 0], nrm[:, :, 1], sharp], axis=2).astype("f4")
        lvbo = ctx.buffer(ldata.tobytes() if num_edges else np.zeros(13, "f4").tobytes())
    capacity = max(capacity, 16)
    inst = ctx.buffer(reserve=capacity * INSTANCE_FLOATS * 4, dynamic=True)
    vao_mesh = ctx.vertex_array(
        progs["mesh"], [(vbo, "3f", "in_pos"), _instance_content(inst)], index_buffer=ibo, index_element_size=4,
        skip_errors=True,
    )
    edge_content = [(lvbo, "3f 3f 3f 3f 1f", "in_pos", "in_other", "in_na", "in_nb", "in_sharp"), _instance_content(inst)]
    vao_edge, vao_line = (
        ctx.vertex_array(progs[name], edge_content, skip_errors=True, mode=ctx.LINES) for name in ("edge", "line")
    )
    g = _GLMesh(key, mesh, vbo, ibo, lvbo, inst, capacity, vao_mesh, vao_edge, vao_line, num_edges)
    cache[key] = g
    while len(cache) > _MAX_GL_MODELS:
        old_key = next(iter(cache))
        for o in cache.pop(old_key).gl_objects():
            o.release()
    return g


def _targets(st: GLState, fb_w: int, fb_h: int) -> dict:
    def make() -> dict:
        ctx = st.ctx
        z_tex = ctx.texture((fb_w, fb_h), 2, dtype="f4")
        z_tex.filter = (ctx.NEAREST, ctx.NEAREST)
        e_tex = ctx.texture((fb_w, fb_h), 1, dtype="f1")
        depth = ctx.depth_renderbuffer((fb_w, fb_h))
        return {
            "z_tex": z_tex,
            "e_tex": e_tex,
            "depth": depth,
            "fbo_z": ctx.framebuffer(color_attachments=[z_tex], depth_attachment=depth),
            "fbo_e": ctx.framebuffer(color_attachments=[e_tex]),
        }

    cache = st.cache("targets")
    if (fb_w, fb_h) not in cache and len(cache) >= 4:
        old = cache.pop(next(iter(cache)))  # the oldest size
        for o in old.values():
            o.release()
    return st.get_or_create("targets", (fb_w, fb_h), make)


def max_tiles(st: GLState, height: int, width: int) -> int:
    """How many ``height x width`` tiles fit in one framebuffer column on this GL implementation."""
    limit = min(int(st.ctx.info.get("GL_MAX_TEXTURE_SIZE", 8192)), _MAX_FB_SIDE)
    dims = st.ctx.info.get("GL_MAX_VIEWPORT_DIMS", (limit, limit))
    limit = min(limit, int(dims[1]) if isinstance(dims, (tuple, list)) else limit)
    if width > limit or height > limit:
        raise ValueError(f"image size {height}x{width} exceeds this GL implementation's limit of {limit} px")
    return max(1, limit // height)


def _inside_tile(meshes: list[MeshData], p: InstanceParams, height: int, width: int) -> np.ndarray:
    """(N,) bool: the bounding sphere projects strictly inside the image (conservatively)."""
    c = torch.from_numpy(np.array([m.center for m in meshes], dtype=np.float64).reshape(-1, 3)).to(p.R.device)
    r = torch.tensor([m.radius for m in meshes], dtype=torch.float64, device=p.R.device)
    cc = (p.R @ c[..., None])[..., 0] + p.t
    z = cc[:, 2]
    ok = z > 1.05 * r
    zs = torch.where(ok, z, torch.ones_like(z))
    fx, fy, s = p.K[:, 0, 0], p.K[:, 1, 1], p.K[:, 0, 1]
    u = fx * cc[:, 0] / zs + s * cc[:, 1] / zs + p.K[:, 0, 2]
    v = fy * cc[:, 1] / zs + p.K[:, 1, 2]
    # Off-axis spheres project to ellipses stretched radially by about 1 + tan^2 of the angle.
    stretch = 1.0 + (cc[:, 0] ** 2 + cc[:, 1] ** 2) / (zs * zs)
    rad = stretch * (torch.maximum(fx, fy) + s.abs()) * r / torch.sqrt((zs * zs - r * r).clamp_min(1e-12)) + 1.0
    ok &= (u - rad > -0.5) & (u + rad < width - 0.5) & (v - rad > -0.5) & (v + rad < height - 0.5)
    return ok.cpu().numpy()


def _pack(p: InstanceParams, idx: torch.Tensor, tile_xy: np.ndarray, height: int, width: int) -> np.ndarray:
    rt = torch.cat([p.R[idx], p.t[idx, :, None]], dim=2).cpu().numpy()  # (n, 3, 4)
    K = p.K[idx].cpu().numpy()
    n = len(idx)
    out = np.zeros((n, INSTANCE_FLOATS), dtype=np.float64)
    out[:, 0:12] = rt.reshape(n, 12)
    out[:, 12:16] = np.stack([K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2]], 1)
    out[:, 16] = K[:, 0, 1]
    out[:, 17] = p.near[idx].cpu().numpy()
    out[:, 18] = p.far[idx].cpu().numpy()
    out[:, 19] = p.label[idx].cpu().numpy()
    out[:, 20:22] = tile_xy
    out[:, 22] = width
    out[:, 23] = height
    out[:, 24] = p.tol[idx].cpu().numpy()
    return out.astype("f4")


def _wide_lines_work(st: GLState) -> bool:
    """Probe once whether ``glLineWidth > 1`` draws wide lines (not so in forward-compatible contexts)."""

    def probe() -> bool:
        ctx = st.ctx
        try:
            prog = ctx.program(
                vertex_shader="#version 330\nin vec2 p; void main() { gl_Position = vec4(p, 0.0, 1.0); }",
                fragment_shader="#version 330\nout float f; void main() { f = 1.0; }",
            )
            buf = ctx.buffer(np.array([-0.8, 0.0, 0.8, 0.0], dtype="f4").tobytes())
            vao = ctx.vertex_array(prog, [(buf, "2f", "p")], mode=ctx.LINES)
            tex = ctx.texture((16, 16), 1, dtype="f1")
            fbo = ctx.framebuffer(color_attachments=[tex])
            fbo.use()
            fbo.clear()
            ctx.line_width = 5.0
            vao.render()
            ctx.line_width = 1.0
            col = np.frombuffer(fbo.read(components=1), dtype=np.uint8).reshape(16, 16)[:, 8]
            ok = int((col > 127).sum()) >= 4
            for o in (fbo, tex, vao, buf, prog):
                o.release()
            return ok
        except Exception:
            return False

    return st.get_or_create("probes", "wide_lines", probe)


def gl_render(
    meshes: list[MeshData],
    p: InstanceParams,
    num_images: int,
    height: int,
    width: int,
    edge_width: float = 1.0,
    edges: bool = True,
    labels: bool = False,
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Rasterise instances into ``num_images`` tiles.

    Args:
        meshes: N mesh data (one per instance; repeated objects share buffers).
        p: instance parameters; ``p.tile`` says which image each instance is drawn into.
        num_images: number of output images.
        edge_width: line width in px.
        edges: whether to run the edge passes.
        labels: whether to read back the label channel.

    Returns:
        z (num_images, H, W) float32 camera depth (0 = empty); labels (num_images, H, W)
        float32 (0 = empty) or None; edges (num_images, H, W) bool or None.
    """
    z_out = np.zeros((num_images, height, width), dtype=np.float32)
    l_out = np.zeros((num_images, height, width), dtype=np.float32) if labels else None
    e_out = np.zeros((num_images, height, width), dtype=bool) if edges else None
    if num_images == 0:
        return z_out, l_out, e_out
    tiles = p.tile.cpu().numpy()
    with gl_session() as st:
        ctx = st.ctx
        progs = _programs(st)
        per_fb = min(num_images, max_tiles(st, height, width))
        # Capacity in powers of two, so that batch sizes that vary a little share a framebuffer.
        cap = min(max_tiles(st, height, width), 1 << max(0, math.ceil(math.log2(per_fb))))
        fb_w, fb_h = width, cap * height
        tg = _targets(st, fb_w, fb_h)
        # Native lines are cheaper than geometry-shader quads on llvmpipe; width 1 always works.
        use_lines = edge_width <= 1.0 or _wide_lines_work(st)
        inside = _inside_tile(meshes, p, height, width)
        for start in range(0, num_images, per_fb):
            stop = min(num_images, start + per_fb)
            n_img = stop - start
            vw, vh = width, n_img * height
            sel = np.nonzero((tiles >= start) & (tiles < stop))[0]
            draws = []
            for members in group_by_mesh(meshes, sel):
                idx = torch.as_tensor(members, dtype=torch.long, device=p.R.device)
                local = tiles[members] - start
                tile_xy = np.stack([np.zeros_like(local), local * height], 1)
                g = _gl_mesh(st, meshes[members[0]], len(members))
                g.inst.write(_pack(p, idx, tile_xy, height, width).tobytes())
                draws.append((g, len(members)))

            # Tile clipping costs ~15%; skip it when every object projects inside its own tile.
            clip = not bool(inside[sel].all())
            for i in range(4):
                (ctx.enable_direct if clip else ctx.disable_direct)(_GL_CLIP_DISTANCE0 + i)
            fbo_z = tg["fbo_z"]
            fbo_z.use()
            fbo_z.viewport = (0, 0, fb_w, fb_h)
            fbo_z.clear(0.0, 0.0, 0.0, 0.0, depth=1.0, viewport=(0, 0, vw, vh))
            ctx.enable(ctx.DEPTH_TEST)
            ctx.disable(ctx.BLEND)
            # y is not flipped, so faces turned to the camera wind clockwise in window coordinates.
            ctx.front_face = "cw"
            ctx.cull_face = "back"
            progs["mesh"]["fb_size"].value = (fb_w, fb_h)
            for g, n in draws:
                if g.source.closed:
                    ctx.enable(ctx.CULL_FACE)
                else:
                    ctx.disable(ctx.CULL_FACE)
                g.vao_mesh.render(instances=n)
            ctx.disable(ctx.CULL_FACE)

            if edges:
                _edge_passes(ctx, progs, tg, draws, fb_w, fb_h, vw, vh, width, height, edge_width, use_lines)

            # Window rows are image rows (no y flip) and tiles are stacked: read straight into (n, H, W).
            if labels:
                zl = np.empty((n_img, height, width, 2), dtype=np.float32)
                fbo_z.read_into(zl, viewport=(0, 0, vw, vh), components=2, dtype="f4")
                z_out[start:stop] = zl[..., 0]
                l_out[start:stop] = zl[..., 1]
            else:
                fbo_z.read_into(z_out[start:stop], viewport=(0, 0, vw, vh), components=1, dtype="f4")
            if edges:
                ed = np.empty((n_img, height, width), dtype=np.uint8)
                tg["fbo_e"].read_into(ed, viewport=(0, 0, vw, vh), components=1, dtype="f1")
                e_out[start:stop] = ed > 127
    return z_out, l_out, e_out


def _edge_passes(ctx, progs, tg, draws, fb_w, fb_h, vw, vh, width, height, edge_width, use_lines) -> None:
    fbo_e = tg["fbo_e"]
    fbo_e.use()
    fbo_e.viewport = (0, 0, fb_w, fb_h)
    fbo_e.clear(0.0, 0.0, 0.0, 0.0, viewport=(0, 0, vw, vh))
    ctx.disable(ctx.DEPTH_TEST)
    tg["z_tex"].use(location=0)
    if use_lines:
        prog = progs["line"]
        ctx.line_width = float(edge_width)
    else:
        prog = progs["edge"]
        prog["half_width"].value = 0.5 * float(edge_width)
    prog["fb_size"].value = (fb_w, fb_h)
    prog["z_tex"].value = 0
    for g, n in draws:
        if g.num_edges:
            if use_lines:
                prog["closed"].value = int(g.source.closed)
            vao = g.vao_line if use_lines else g.vao_edge
            vao.render(mode=ctx.LINES, vertices=2 * g.num_edges, instances=n)
    ctx.line_width = 1.0
    # A closed mesh's silhouette is among its occluding contours, already drawn; open or
    # inconsistently wound meshes get it from the mask outline.
    if all(g.source.closed for g, _ in draws):
        return
    ps = progs["sil"]
    ps["z_tex"].value = 0
    ps["tile_size"].value = (width, height)
    r = silhouette_radius(edge_width)
    ps["radius"].value = int(r)
    ps["radius2"].value = r * r + 1e-6
    fbo_e.viewport = (0, 0, vw, vh)
    progs["vao_sil"].render(vertices=3)
