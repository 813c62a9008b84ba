"""render_rgb: specular metal images line up with the renderer, vary with environment/view, are seeded."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from kornia.core.exceptions import BaseError
from PIL import Image
from scipy.ndimage import binary_dilation, binary_erosion
from test_render_gl import rot

from kspecpose.render import Light, Material, Renderer, RGBRender, render_rgb
from kspecpose.render.environment import procedural_environment
from kspecpose.render.sample_meshes import box_model, pulley_model

H, W = 64, 80
K = torch.tensor([[110.0, 0.0, 39.5], [0.0, 110.0, 31.5], [0.0, 0.0, 1.0]], dtype=torch.float64)


@pytest.fixture(scope="module")
def scene():
    models = {1: pulley_model(600), 2: box_model((10.0, 10.0, 10.0), obj_id=2)}
    R = torch.stack([rot([1, 1, 0], 1.0), rot([0, 1, 1], 0.5)])
    t = torch.tensor([[2.0, 0.0, 130.0], [-12.0, 6.0, 100.0]], dtype=torch.float64)
    return models, [1, 2], R, t


def render(scene, **kw):
    models, ids, R, t = scene
    kw.setdefault("supersample", 2)
    return render_rgb(models, ids, R, t, K, H, W, **kw)


def test_output_and_alignment_with_renderer(scene):
    out = render(scene, seed=3)
    assert isinstance(out, RGBRender)
    assert out.image.shape == (3, H, W) and out.image.dtype == torch.float32
    assert out.depth.shape == (1, H, W) and out.instance_ids.shape == (1, H, W) and out.instance_ids.dtype == torch.int64
    assert float(out.image.min()) >= 0 and float(out.image.max()) <= 1
    models, ids, R, t = scene
    ref = Renderer(H, W).render_scene(models, ids, R, t, K)
    assert torch.equal(out.instance_ids, ref.instance_ids[0]) and torch.allclose(out.depth, ref.depth[0])
    assert set(out.instance_ids.unique().tolist()) == {-1, 0, 1}


def test_not_blank_and_composited_over_background(scene):
    bg = torch.full((3, H, W), 0.25)
    out = render(scene, seed=1, background=bg)
    obj = out.instance_ids[0].numpy() >= 0
    far = ~binary_dilation(obj, iterations=2)
    assert torch.equal(out.image[:, torch.from_numpy(far)], bg[:, torch.from_numpy(far)])
    inner = torch.from_numpy(binary_erosion(obj, iterations=1))
    px = out.image[:, inner]
    assert float(px.std()) > 0.03 and float((px - 0.25).abs().mean()) > 0.03
    # Anti-aliasing: some boundary pixels are blends, neither background nor object colour.
    edge = torch.from_numpy(obj & ~binary_erosion(obj))
    assert float(((out.image[:, edge] - 0.25).abs().sum(0) > 1e-3).float().mean()) > 0.5


def test_environment_changes_appearance(scene):
    lights = [Light("point", (50.0, -80.0, -100.0), (1.0, 1.0, 1.0), 3.0)]
    mats = Material((0.6, 0.6, 0.62), 0.1, 1.0)
    a = render(scene, seed=0, environment=procedural_environment(1, 64, 128), lights=lights, materials=mats)
    b = render(scene, seed=0, environment=procedural_environment(2, 64, 128), lights=lights, materials=mats)
    obj = a.instance_ids[0] >= 0
    assert float((a.image - b.image).abs()[:, obj].mean()) > 0.03


def test_viewpoint_changes_appearance(scene):
    models, ids, R, t = scene
    kw = dict(seed=0, materials=Material((0.6, 0.6, 0.62), 0.1, 1.0), supersample=2)
    a = render_rgb(models, [1], R[:1], t[:1], K, H, W, **kw)
    b = render_rgb(models, [1], rot([1, 0, 0], 0.35)[None] @ R[:1], t[:1], K, H, W, **kw)
    ma, mb = a.instance_ids[0] >= 0, b.instance_ids[0] >= 0
    both = ma & mb
    assert float((a.image - b.image).abs()[:, both].mean()) > 0.05


def test_seeded(scene):
    a, b, c = render(scene, seed=5), render(scene, seed=5), render(scene, seed=6)
    assert torch.equal(a.image, b.image)
    assert float((a.image - c.image).abs().mean()) > 0.02


def test_folder_inputs_and_bad_input(scene, tmp_path):
    rng = np.random.default_rng(0)
    for i in range(2):
        Image.fromarray((rng.random((32, 64, 3)) * 255).astype(np.uint8)).save(tmp_path / f"env{i}.png")
    out = render(scene, seed=0, environment=tmp_path, background=tmp_path / "env0.png")
    assert out.image.shape == (3, H, W)
    with pytest.raises(ValueError, match="not found"):
        render(scene, environment=tmp_path / "missing")
    with pytest.raises(ValueError, match="no environment images"):
        (tmp_path / "empty").mkdir()
        render(scene, environment=tmp_path / "empty")
    with pytest.raises(BaseError, match="materials"):
        render(scene, materials=[Material()])
    with pytest.raises(ValueError, match="roughness"):
        Material(roughness=2.0)
    with pytest.raises(ValueError, match="kind"):
        Light("spot")
    models, ids, R, t = scene
    with pytest.raises(BaseError, match="non-finite"):
        render_rgb(models, ids, R, t * float("nan"), K, H, W)
    # Nothing in view: just the background.
    empty = render_rgb(models, [1], R[:1], torch.tensor([[0.0, 0.0, -100.0]]), K, H, W, seed=2)
    assert int((empty.instance_ids >= 0).sum()) == 0
