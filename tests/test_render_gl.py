"""GL renderer: pixel convention, agreement with a trimesh ray cast, edges, batching, bad input."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest
import torch
import trimesh
from kornia.core.exceptions import BaseError
from scipy.ndimage import binary_dilation, binary_erosion, distance_transform_edt

from kspecpose.objects import ObjectModel
from kspecpose.render import Renderer, RenderInputError, RenderOutput
from kspecpose.render.sample_meshes import box_model, look_at_rotation, pulley_model, stepped_block_mesh

H, W = 96, 128
K_NP = np.array([[150.0, 0.0, 63.5], [0.0, 150.0, 47.5], [0.0, 0.0, 1.0]])
K = torch.from_numpy(K_NP)


def rot(axis, angle) -> torch.Tensor:
    a = torch.tensor(axis, dtype=torch.float64)
    a = a / a.norm()
    k = torch.tensor([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]], dtype=torch.float64)
    return torch.eye(3, dtype=torch.float64) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k


POSES = [
    (rot([1, 0, 0], 0.3), [0.0, 0.0, 120.0]),
    (rot([1, 1, 0], 1.0), [5.0, 3.0, 130.0]),
    (rot([0, 1, 0], 1.57), [0.0, 0.0, 110.0]),
    (rot([1, 0.3, 0.2], 2.2), [-8.0, 2.0, 140.0]),
]


@pytest.fixture(scope="module")
def pulley() -> ObjectModel:
    return pulley_model(1300)


@pytest.fixture(scope="module")
def block() -> ObjectModel:
    return ObjectModel.from_trimesh(stepped_block_mesh(), obj_id=2, name="block")


@pytest.fixture(scope="module")
def gl() -> Renderer:
    return Renderer(H, W, backend="gl")


def poses(n=len(POSES)):
    R = torch.stack([p[0] for p in POSES[:n]])
    t = torch.tensor([p[1] for p in POSES[:n]], dtype=torch.float64)
    return R, t


def raycast(mesh: trimesh.Trimesh, R, t, K_np, h, w) -> np.ndarray:
    """Depth (h, w) from rays through pixel centres; 0 where no hit."""
    m = mesh.copy()
    T = np.eye(4)
    T[:3, :3] = np.asarray(R)
    T[:3, 3] = np.asarray(t)
    m.apply_transform(T)
    v, u = np.mgrid[0:h, 0:w]
    d = (np.linalg.inv(K_np) @ np.stack([u.ravel(), v.ravel(), np.ones(h * w)])).T
    loc, ray, _ = m.ray.intersects_location(np.zeros_like(d), d, multiple_hits=False)
    depth = np.zeros(h * w)
    depth[ray] = loc[:, 2]
    return depth.reshape(h, w)


def boundary(mask: np.ndarray) -> np.ndarray:
    return binary_dilation(mask) & ~binary_erosion(mask)


def test_output_types_and_shapes(gl, pulley):
    R, t = poses()
    out = gl.render({1: pulley}, torch.tensor([1, 1, 1, 1]), R, t, K)
    assert isinstance(out, RenderOutput)
    assert out.mask.shape == (4, 1, H, W) and out.mask.dtype == torch.bool
    assert out.depth.shape == (4, 1, H, W) and out.depth.dtype == torch.float32
    assert out.edges.shape == (4, 1, H, W) and out.edges.dtype == torch.float32
    assert out.instance_ids is None
    assert float(out.edges.min()) >= 0 and float(out.edges.max()) <= 1
    assert bool((out.depth[~out.mask] == 0).all()) and bool((out.depth[out.mask] > 0).all())
    assert all(int(out.mask[i].sum()) > 100 for i in range(4))


@pytest.mark.parametrize("name", ["pulley", "block"])
def test_mask_and_depth_match_raycast(gl, request, name):
    model = request.getfixturevalue(name)
    R, t = poses()
    out = gl.render([model], [model.obj_id] * 4, R, t, K)
    for i in range(4):
        ref = raycast(model.mesh, R[i], t[i], K_NP, H, W)
        ref_mask = ref > 0
        mask = out.mask[i, 0].numpy()
        bnd = boundary(ref_mask)
        assert not (mask ^ ref_mask)[~bnd].any(), f"pose {i}: masks differ off the boundary"
        assert (mask ^ ref_mask).sum() <= 0.02 * ref_mask.sum() + 2
        inner = mask & ref_mask & ~bnd
        diff = np.abs(out.depth[i, 0].numpy()[inner] - ref[inner])
        # float32 z; a few pixel centres sit on a crease seen edge-on, hence the max bound.
        assert np.median(diff) < 1e-4 and diff.max() < 2e-2


def test_pixel_centre_convention(gl):
    # A fronto-parallel square whose projection spans u, v in [9.6, 20.4]: exactly pixels 10..20.
    z, f = 100.0, 150.0
    lo_u, hi_u = (9.6 - 63.5) * z / f, (20.4 - 63.5) * z / f
    lo_v, hi_v = (9.6 - 47.5) * z / f, (20.4 - 47.5) * z / f
    verts = np.array([[lo_u, lo_v, 0], [hi_u, lo_v, 0], [hi_u, hi_v, 0], [lo_u, hi_v, 0]])
    sq = ObjectModel.from_trimesh(trimesh.Trimesh(verts, [[0, 1, 2], [0, 2, 3]], process=False), obj_id=7)
    out = gl.render([sq], [7], torch.eye(3)[None], torch.tensor([[0.0, 0.0, z]]), K)
    ys, xs = np.nonzero(out.mask[0, 0].numpy())
    assert (xs.min(), xs.max(), ys.min(), ys.max()) == (10, 20, 10, 20)
    assert torch.allclose(out.depth[0, 0, 10:21, 10:21], torch.tensor(z))


def test_projected_vertex_lands_on_filled_pixel(gl):
    # A thin triangle from vertex p to just past the pixel centre c = round(p): the renderer must
    # fill c and nothing else (a half-pixel convention error would miss it).
    from kspecpose.geometry import project_points

    z = 200.0
    for p_uv in [(37.2, 21.7), (5.9, 80.4), (120.45, 3.3)]:
        p = np.array(p_uv)
        c = np.round(p)
        d = (c - p) / max(np.linalg.norm(c - p), 1e-9)
        n = np.array([-d[1], d[0]])
        uv = np.stack([p, c + 0.2 * d + 0.15 * n, c + 0.2 * d - 0.15 * n])
        xy = (uv - K_NP[:2, 2]) * z / 150.0
        verts = np.concatenate([xy, np.zeros((3, 1))], 1)
        tri = ObjectModel.from_trimesh(trimesh.Trimesh(verts, [[0, 1, 2]], process=False), obj_id=3)
        out = gl.render([tri], [3], torch.eye(3)[None], torch.tensor([[0.0, 0.0, z]]), K)
        proj = project_points(torch.tensor([[[xy[0, 0], xy[0, 1], z]]]), K[None])[0, 0]
        ys, xs = np.nonzero(out.mask[0, 0].numpy())
        assert list(zip(xs.tolist(), ys.tolist())) == [(round(float(proj[0])), round(float(proj[1])))]


def test_batched_equals_single_and_no_tile_bleed(gl, pulley, block):
    R, t = poses()
    t = t.clone()
    t[0, 0] = 45.0  # pose 0 hangs over the right image border
    models = {1: pulley, 2: block}
    ids = [1, 2, 1, 2]
    batch = gl.render(models, ids, R, t, K)
    for i in range(4):
        one = gl.render(models, [ids[i]], R[i : i + 1], t[i : i + 1], K)
        assert torch.equal(one.mask[0], batch.mask[i])
        assert torch.allclose(one.depth[0], batch.depth[i])
        assert torch.equal(one.edges[0], batch.edges[i])

def test_batch_larger_than_one_framebuffer(gl, pulley, block, monkeypatch):
    import kspecpose.render.gl_backend as gb

    R, t = poses()
    models = {1: pulley, 2: block}
    ids = [1, 2, 1, 2]
    ref = gl.render(models, ids, R, t, K)
    monkeypatch.setattr(gb, "_MAX_FB_SIDE", 3 * H)  # 3 tiles per framebuffer: 4 chunks for 10 images
    idx = [0, 1, 2, 3, 0, 1, 2, 3, 0, 1]
    big = gl.render(models, [ids[i] for i in idx], R[idx], t[idx], K)
    assert torch.equal(big.mask, ref.mask[idx]) and torch.equal(big.edges, ref.edges[idx])
    assert torch.allclose(big.depth, ref.depth[idx])


def test_edges_on_projected_edges_and_contours(gl, pulley):
    R, t = poses()
    out = gl.render([pulley], [1] * 4, R, t, K)
    md = gl.mesh_data(pulley)
    for i in range(4):
        Ri, ti = R[i].numpy(), t[i].numpy()
        v = md.vertices.astype(np.float64) @ Ri.T + ti
        ev = md.edge_vertices
        facing = np.einsum("ekj,ij,ei->ek", md.edge_normals, Ri, v[ev[:, 0]])
        keep = md.edge_sharp | (facing[:, 0] * facing[:, 1] < 0)
        a, b = v[ev[keep, 0]], v[ev[keep, 1]]
        s = np.linspace(0, 1, 64)[None, :, None]
        pts = (a[:, None] + s * (b - a)[:, None]).reshape(-1, 3)
        uv = pts @ K_NP.T
        uv = uv[:, :2] / uv[:, 2:]
        line_img = np.zeros((H, W), bool)
        ok = (uv[:, 0] > -0.5) & (uv[:, 0] < W - 0.5) & (uv[:, 1] > -0.5) & (uv[:, 1] < H - 0.5)
        r = np.round(uv[ok]).astype(int)
        line_img[r[:, 1], r[:, 0]] = True
        dist = distance_transform_edt(~line_img)
        e = out.edges[i, 0].numpy() > 0.5
        assert e.sum() > 100
        assert dist[e].max() <= 1.5, "edge pixels away from every projected sharp edge / contour"
        # The silhouette is drawn: nearly every outline pixel of the mask has an edge pixel within 1 px.
        outline = out.mask[i, 0].numpy() & ~binary_erosion(out.mask[i, 0].numpy())
        near_edge = distance_transform_edt(~e) <= 1.5
        assert near_edge[outline].mean() > 0.97


def test_hidden_edges_do_not_show(gl):
    box = box_model((20.0, 20.0, 20.0))
    # View from the (1, 1, 1) corner: the three edges at the (-1, -1, -1) corner are hidden.
    R = torch.from_numpy(look_at_rotation(np.array([1.0, 1.2, 0.8])))[None]
    t = torch.tensor([[0.0, 0.0, 120.0]], dtype=torch.float64)
    out = gl.render([box], [1], R, t, K)
    e = out.edges[0, 0].numpy() > 0.5
    corners = np.array([[x, y, z] for x in (-10, 10) for y in (-10, 10) for z in (-10, 10)], dtype=float)

    def seg_img(pairs):
        img = np.zeros((H, W), bool)
        for a, b in pairs:
            p = (np.linspace(0, 1, 200)[:, None] * (b - a) + a) @ R[0].numpy().T + t[0].numpy()
            uv = p @ K_NP.T
            uv = np.round(uv[:, :2] / uv[:, 2:]).astype(int)
            img[uv[:, 1], uv[:, 0]] = True
        return img

    hidden_corner = np.array([-10.0, -10.0, -10.0])
    hidden = [(hidden_corner, c) for c in corners if np.sum(c != hidden_corner) == 1]
    visible = [(a, b) for i, a in enumerate(corners) for b in corners[i + 1 :] if np.sum(a != b) == 1]
    visible = [(a, b) for a, b in visible if not (np.all(a == hidden_corner) or np.all(b == hidden_corner))]
    vis_img, hid_img = seg_img(visible), seg_img(hidden)
    far_from_visible = distance_transform_edt(~vis_img) > 2.5
    assert (hid_img & far_from_visible).sum() > 10  # the hidden edges project into view
    assert e[hid_img & far_from_visible].sum() == 0, "hidden edges drawn"
    assert (distance_transform_edt(~e) <= 1.0)[vis_img].mean() > 0.97, "visible edges missing"


@pytest.mark.parametrize("width", [1.0, 3.0])
def test_edge_width(pulley, width):
    R, t = poses(1)
    out = Renderer(H, W, edge_width=width).render([pulley], [1], R, t, K)
    thin = Renderer(H, W, edge_width=1.0).render([pulley], [1], R, t, K)
    ratio = float(out.edges.sum() / thin.edges.sum())
    assert ratio == pytest.approx(width, rel=0.35)
    # The depth output is untouched by the edge passes.
    assert torch.equal(out.depth, thin.depth)


def test_scene_occlusion_and_instance_ids(gl, pulley):
    box = box_model((14.0, 14.0, 14.0), obj_id=5)
    R = torch.stack([POSES[0][0], rot([0, 1, 1], 0.7)])
    t = torch.tensor([[0.0, 0.0, 140.0], [4.0, 2.0, 110.0]], dtype=torch.float64)
    scene = gl.render_scene({1: pulley, 5: box}, [1, 5], R, t, K)
    assert scene.mask.shape == (1, 1, H, W) and scene.instance_ids.shape == (1, 1, H, W)
    single = gl.render({1: pulley, 5: box}, [1, 5], R, t, K)
    ids = scene.instance_ids[0, 0]
    assert set(ids.unique().tolist()) == {-1, 0, 1}
    # The box (in front) keeps all its pixels; the pulley loses those behind the box.
    assert torch.equal(ids == 1, single.mask[1, 0])
    assert torch.equal(ids == 0, single.mask[0, 0] & ~single.mask[1, 0])
    assert torch.equal(scene.mask[0, 0], ids >= 0)
    z = torch.where(ids == 1, single.depth[1, 0], single.depth[0, 0])
    assert torch.allclose(scene.depth[0, 0], torch.where(ids >= 0, z, torch.zeros_like(z)), atol=1e-3)
    # Pulley edges hidden behind the box are gone (all but the box's outline band).
    inner_box = torch.from_numpy(binary_erosion(single.mask[1, 0].numpy(), iterations=2))
    pulley_only_edges = single.edges[0, 0] > 0.5
    box_edges = single.edges[1, 0] > 0.5
    hidden = pulley_only_edges & inner_box & ~torch.from_numpy(binary_dilation(box_edges.numpy(), iterations=1))
    assert int(hidden.sum()) > 0  # the test does cover hidden pulley edges
    assert int((scene.edges[0, 0].bool() & hidden).sum()) == 0


def test_behind_camera_and_out_of_view_give_empty(gl, pulley):
    R = torch.eye(3, dtype=torch.float64).expand(3, 3, 3)
    t = torch.tensor([[0.0, 0.0, -100.0], [1000.0, 0.0, 100.0], [0.0, 0.0, 5.0]], dtype=torch.float64)
    out = gl.render([pulley], [1, 1, 1], R, t, K)
    assert int(out.mask[:2].sum()) == 0 and int(out.edges[:2].sum()) == 0 and float(out.depth[:2].abs().sum()) == 0
    # Straddling the camera plane: clipped, no crash, finite depth.
    assert bool(torch.isfinite(out.depth).all())


def test_bad_input(gl, pulley):
    R, t = poses(1)
    with pytest.raises(BaseError, match="non-finite"):
        gl.render([pulley], [1], R, torch.tensor([[0.0, float("nan"), 100.0]]), K)
    Kbad = K.clone()
    Kbad[0, 0] = float("inf")
    with pytest.raises(BaseError, match="non-finite"):
        gl.render([pulley], [1], R, t, Kbad)
    with pytest.raises(RenderInputError, match="obj_id"):
        gl.render([pulley], [9], R, t, K)
    empty = ObjectModel(mesh=trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), int)), obj_id=4)
    with pytest.raises(RenderInputError, match="empty"):
        gl.render([empty], [4], R, t, K)
    with pytest.raises(BaseError, match="batch"):
        gl.render([pulley], [1, 1], R, t, K)
    with pytest.raises(BaseError):
        Renderer(H, W, backend="vulkan")


def test_logs_gl_renderer_and_no_context_at_import():
    code = (
        "import logging, kspecpose.render, kspecpose.render.gl_context as g;"
        "assert g._state is None;"
        "logging.basicConfig(level=logging.INFO);"
        "import torch; from kspecpose.render.sample_meshes import box_model;"
        "r = kspecpose.render.Renderer(16, 16);"
        "r.render([box_model()], [1], torch.eye(3)[None], torch.tensor([[0., 0., 100.]]), torch.tensor([[20., 0, 7.5], [0, 20., 7.5], [0, 0, 1]]))"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert "OpenGL renderer" in res.stderr


def test_geometry_shader_fallback_matches_native_lines(monkeypatch, pulley):
    # Forward-compatible GL contexts cannot draw wide lines: then quads come from a geometry shader.
    import kspecpose.render.gl_backend as gb

    R, t = poses(2)
    lines = Renderer(H, W, edge_width=2.0).render([pulley], [1, 1], R, t, K)
    monkeypatch.setattr(gb, "_wide_lines_work", lambda st: False)
    quads = Renderer(H, W, edge_width=2.0).render([pulley], [1, 1], R, t, K)
    for i in range(2):
        a, b = lines.edges[i, 0].numpy() > 0.5, quads.edges[i, 0].numpy() > 0.5
        assert (distance_transform_edt(~a)[b] <= 1.5).mean() > 0.98 and (distance_transform_edt(~b)[a] <= 1.5).mean() > 0.98
        assert 0.7 < b.sum() / a.sum() < 1.4


def test_contact_sheet(tmp_path, pulley, block):
    from kspecpose.render.contact_sheet import COLUMNS, contact_sheet

    sheet = contact_sheet([pulley, block], size=48)
    assert sheet.dtype == np.uint8 and sheet.shape[1] > len(COLUMNS) * 48 and sheet.shape[0] > 2 * 48
    assert sheet.std() > 20


def test_render_from_another_thread(gl, pulley):
    import threading

    R, t = poses(1)
    ref = gl.render([pulley], [1], R, t, K)
    got = {}
    th = threading.Thread(target=lambda: got.setdefault("out", gl.render([pulley], [1], R, t, K)))
    th.start()
    th.join(60)
    assert torch.equal(got["out"].mask, ref.mask) and torch.equal(got["out"].edges, ref.edges)
    assert torch.equal(gl.render([pulley], [1], R, t, K).mask, ref.mask)
