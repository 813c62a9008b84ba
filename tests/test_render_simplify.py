"""The render mesh of a large CAD mesh (kspecpose.render.simplify): decimated within its tolerance, drawn as the
original is, left alone under its budget, and the original kept (with a warning) where decimation fails."""

import logging
import sys

import numpy as np
import pytest
import torch
import trimesh

from kspecpose.objects import ObjectModel
from kspecpose.render import Renderer
from kspecpose.render.mesh_data import build_mesh_data, model_render_mesh
from kspecpose.render.simplify import render_mesh, surface_deviation


def _dense_pulley() -> trimesh.Trimesh:
    # A grooved disc by revolution, tessellated finely (about 30 000 faces), in mm.
    z = np.linspace(0.0, 10.0, 41)
    r = 15.0 - 2.0 * np.exp(-((z - 5.0) ** 2) / 4.0)
    prof = np.concatenate([[[0.0, 0.0]], np.stack([r, z], 1), [[0.0, 10.0]]])
    return trimesh.creation.revolve(prof, sections=360)


def test_small_mesh_is_left_alone():
    box = trimesh.creation.box((10.0, 20.0, 30.0))
    assert render_mesh(box, 37.4, max_faces=100) is box
    assert render_mesh(box, 37.4, max_faces=0) is box


def test_dense_mesh_is_decimated_within_tolerance():
    mesh = _dense_pulley()
    assert len(mesh.faces) > 20000
    light = render_mesh(mesh, 30.0, max_faces=4000, tolerance=2e-3)
    assert len(light.faces) < len(mesh.faces) and len(light.faces) <= 8000
    assert surface_deviation(mesh, light) <= 2e-3 * 30.0
    assert light.is_watertight


def test_decimated_render_matches_the_original():
    model = ObjectModel.from_trimesh(_dense_pulley(), obj_id=1)
    full = build_mesh_data(model, 40.0, max_faces=0)
    light = build_mesh_data(model, 40.0, max_faces=4000)
    assert light.num_faces < full.num_faces // 3
    assert int(light.edge_vertices.max()) < len(light.vertices)  # sharp edges are the decimated mesh's own
    K = torch.tensor([[400.0, 0.0, 63.5], [0.0, 400.0, 63.5], [0.0, 0.0, 1.0]])
    R = torch.tensor([[[1.0, 0.0, 0.0], [0.0, 0.6, -0.8], [0.0, 0.8, 0.6]]])
    t = torch.tensor([[0.0, 0.0, 150.0]])
    r = Renderer(128, 128, backend="torch")
    masks = []
    for data in (full, light):
        r.mesh_data = lambda m, d=data: d
        masks.append(r.render([model], [1], R, t, K[None]).mask[0, 0].bool())
    inter, union = (masks[0] & masks[1]).sum(), (masks[0] | masks[1]).sum()
    assert float(inter) / float(union) > 0.99


def test_missing_decimation_keeps_the_original(monkeypatch, caplog):
    monkeypatch.setitem(sys.modules, "fast_simplification", None)
    mesh = _dense_pulley()
    with caplog.at_level(logging.WARNING):
        assert render_mesh(mesh, 30.0, max_faces=4000) is mesh
    assert "fast_simplification is not installed" in caplog.text


def test_stalled_decimation_keeps_the_original(monkeypatch, caplog):
    import fast_simplification

    monkeypatch.setattr(fast_simplification, "simplify", lambda v, f, target_count: (v, f))
    mesh = _dense_pulley()
    with caplog.at_level(logging.WARNING):
        assert render_mesh(mesh, 30.0, max_faces=4000, name="part.obj") is mesh
    assert "part.obj" in caplog.text and "undecimated" in caplog.text


def test_empty_model_is_a_clear_error():
    from kspecpose.render.mesh_data import RenderInputError

    class Empty:
        obj_id, name, diameter = 7, "empty", 1.0
        mesh = trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))

    with pytest.raises(RenderInputError, match="obj_id=7"):
        model_render_mesh(Empty())


def test_one_mesh_is_decimated_once(monkeypatch):
    import fast_simplification

    calls = []
    real = fast_simplification.simplify
    monkeypatch.setattr(fast_simplification, "simplify", lambda v, f, target_count: calls.append(target_count) or real(v, f, target_count=target_count))
    mesh = _dense_pulley()
    first = render_mesh(mesh, 30.0, max_faces=4000, tolerance=2e-3)
    again = render_mesh(mesh, 31.0, max_faces=4000, tolerance=2e-3)  # a looser limit: the copy still holds
    assert again is first and len(calls) == 1
    render_mesh(mesh, 30.0, max_faces=8000, tolerance=2e-3)  # another budget is another copy
    assert len(calls) == 2
