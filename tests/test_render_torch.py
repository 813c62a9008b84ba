"""Torch backend: agreement with the GL backend and with a ray cast; batching; device; edges."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh
from scipy.ndimage import distance_transform_edt
from test_render_gl import K, K_NP, H, W, boundary, poses, raycast

from kspecpose.objects import ObjectModel
from kspecpose.render import Renderer
from kspecpose.render.edges import silhouette_from_labels
from kspecpose.render.sample_meshes import box_model, pulley_model, stepped_block_mesh


@pytest.fixture(scope="module")
def models() -> dict[int, ObjectModel]:
    return {1: pulley_model(1300), 2: ObjectModel.from_trimesh(stepped_block_mesh(), obj_id=2)}


@pytest.fixture(scope="module")
def renders(models):
    R, t = poses()
    ids = [1, 2, 1, 2]
    gl = Renderer(H, W, backend="gl").render(models, ids, R, t, K)
    th = Renderer(H, W, backend="torch").render(models, ids, R, t, K)
    return gl, th


def test_shapes_and_dtypes(renders):
    _, th = renders
    assert th.mask.shape == (4, 1, H, W) and th.mask.dtype == torch.bool
    assert th.depth.dtype == torch.float32 and th.edges.dtype == torch.float32
    assert bool((th.depth[~th.mask] == 0).all())


def test_mask_iou_and_depth_match_gl(renders):
    gl, th = renders
    inter = (gl.mask & th.mask).sum((1, 2, 3)).double()
    union = (gl.mask | th.mask).sum((1, 2, 3)).double()
    assert bool((inter / union >= 0.99).all())
    both = gl.mask & th.mask
    assert float((gl.depth - th.depth).abs()[both].median()) < 1e-3


def test_edges_within_one_pixel_of_gl(renders):
    gl, th = renders
    for i in range(4):
        a = gl.edges[i, 0].numpy() > 0.5
        b = th.edges[i, 0].numpy() > 0.5
        assert a.sum() > 50 and b.sum() > 50
        # Every edge pixel of one backend lies within 1 px (8-neighbourhood) of the other's.
        da, db = distance_transform_edt(~a), distance_transform_edt(~b)
        assert (da[b] <= 1.5).mean() >= 0.99 and (db[a] <= 1.5).mean() >= 0.99


def test_matches_raycast(models):
    R, t = poses(2)
    th = Renderer(H, W, backend="torch").render(models, [1, 2], R, t, K)
    for i, model in enumerate([models[1], models[2]]):
        ref = raycast(model.mesh, R[i], t[i], K_NP, H, W)
        mask = th.mask[i, 0].numpy()
        assert not (mask ^ (ref > 0))[~boundary(ref > 0)].any()


def test_scene_and_open_mesh_silhouette(models):
    # An open mesh (one square) gets its outline from the mask: both backends agree.
    verts = np.array([[-10, -10, 0], [10, -10, 0], [10, 10, 0], [-10, 10, 0]], dtype=float)
    sq = ObjectModel.from_trimesh(trimesh.Trimesh(verts, [[0, 1, 2], [0, 2, 3]], process=False), obj_id=9)
    R, t = poses(2)
    scene_models = {1: models[1], 9: sq}
    t = torch.tensor([[0.0, 0.0, 150.0], [5.0, 0.0, 110.0]], dtype=torch.float64)
    outs = [Renderer(H, W, backend=b).render_scene(scene_models, [1, 9], R, t, K) for b in ("gl", "torch")]
    assert int((outs[0].instance_ids != outs[1].instance_ids).sum()) < 0.01 * H * W
    a, b = (o.edges[0, 0].numpy() > 0.5 for o in outs)
    assert (distance_transform_edt(~a)[b] <= 1.5).mean() > 0.98


def test_empty_and_behind_camera():
    r = Renderer(32, 32, backend="torch")
    K32 = torch.tensor([[40.0, 0.0, 15.5], [0.0, 40.0, 15.5], [0.0, 0.0, 1.0]])
    out = r.render([box_model()], [1, 1], torch.eye(3).expand(2, 3, 3), torch.tensor([[0.0, 0, -100], [500, 0, 100]]), K32)
    assert int(out.mask.sum()) == 0 and int(out.edges.sum()) == 0


def test_follows_input_device_and_dtype():
    r = Renderer(32, 32, backend="torch")
    K32 = torch.tensor([[40.0, 0.0, 15.5], [0.0, 40.0, 15.5], [0.0, 0.0, 1.0]])
    out = r.render([box_model()], torch.tensor([1]), torch.eye(3)[None], torch.tensor([[0.0, 0, 100]]), K32)
    assert out.mask.device == torch.device("cpu") and out.depth.dtype == torch.float32
    assert float(out.depth.max()) == pytest.approx(90.0, abs=1e-4)
    if torch.cuda.is_available():
        out = r.render([box_model()], [1], torch.eye(3)[None].cuda(), torch.tensor([[0.0, 0, 100]]).cuda(), K32.cuda())
        assert out.mask.is_cuda and out.edges.is_cuda


def test_silhouette_from_labels_ignores_farther_neighbours():
    lab = torch.zeros(1, 8, 8, dtype=torch.long)
    lab[0, 1:7, 1:7] = 1
    lab[0, 3:5, 3:5] = 2  # object 2 in front of object 1
    z = torch.where(lab == 2, torch.tensor(50.0), torch.tensor(80.0))
    sil = silhouette_from_labels(lab, z)[0]
    assert bool(sil[3:5, 3:5].all())  # the nearer object is outlined against the farther one
    assert not bool(sil[2, 3]) and not bool(sil[3, 2])  # the farther one is not, next to it
    assert bool(sil[1, 1:7].all()) and int(sil[lab[0] == 1].sum()) == 20  # its outer ring only
