"""Edge templates: in-plane bins by rotation agree with direct renders, symmetric dedup, edge-map helpers."""

import math

import pytest
import torch
from kornia.contrib import distance_transform
from kornia.core.check import BaseError

from kspecpose.coarse import (
    TemplateSettings,
    build_templates,
    deduplicate_bins,
    edge_orientation,
    farthest_point_sampling,
    image_edges,
    oriented_distance_maps,
    symmetric_rotation_error_deg,
    template_camera,
)
from kspecpose.geometry import ViewpointBins
from kspecpose.objects import builtin
from kspecpose.render import Renderer

SMALL = TemplateSettings(16, 12, template_size=64, n_points=48)


@pytest.fixture(scope="module")
def housing():
    return builtin("housing")


@pytest.fixture(scope="module")
def housing_templates(housing):
    return build_templates(housing, SMALL)


def template_pixels(tpl, j, settings, model):
    """Template j's points back in template-image pixels."""
    K, z0 = template_camera(model, settings)
    side = tpl.extent_mm[j] * K[0, 0].float() / z0
    centre = K[:2, 2].float() - tpl.center_offset[j] * side
    return centre + side * tpl.points[j]


def test_shapes_and_ranges(housing_templates):
    tpl = housing_templates
    T, P = tpl.num_templates, SMALL.n_points
    assert tpl.points.shape == (T, P, 2) and tpl.normals.shape == (T, P) and tpl.valid.shape == (T, P)
    assert tpl.R.shape == (T, 3, 3) and tpl.vp.shape == (T,) and tpl.bin_template.shape == (SMALL.num_bins,)
    assert tpl.valid.all(), "a 64 px housing view has far more than 48 edge pixels"
    assert bool(((tpl.normals >= 0) & (tpl.normals < math.pi)).all())
    assert torch.allclose(tpl.box_wh.amax(1), torch.ones(T))
    # Box-normalised points stay inside their box (half a pixel of the box margin aside).
    assert float(tpl.points.abs().max()) <= 0.5
    assert bool((tpl.extent_mm > 0).all())
    assert torch.allclose(tpl.R, ViewpointBins(16, 12).decode(tpl.vp, tpl.ipr), atol=1e-6)


def test_inplane_templates_match_direct_renders(housing, housing_templates):
    """Rotating a view's points about the principal point equals rendering the in-plane-rotated pose."""
    tpl, S = housing_templates, SMALL.template_size
    K, z0 = template_camera(housing, SMALL)
    rows = [j for j in range(tpl.num_templates) if int(tpl.ipr[j]) not in (0,)][:: max(1, tpl.num_templates // 12)][:12]
    j = torch.tensor(rows)
    R = tpl.R[j].double()
    t = torch.tensor([0.0, 0.0, z0], dtype=torch.float64) - R @ torch.as_tensor(housing.center)
    out = Renderer(S, S, edge_width=SMALL.edge_width, sharp_angle_deg=SMALL.sharp_angle_deg).render(
        [housing], [housing.obj_id] * len(rows), R, t, K
    )
    dist = distance_transform(out.edges)
    theta = edge_orientation(out.edges)
    for n, jj in enumerate(rows):
        uv = template_pixels(tpl, jj, SMALL, housing).round().long().clamp(0, S - 1)
        d = dist[n, 0, uv[:, 1], uv[:, 0]]
        assert float((d <= 1.5).float().mean()) > 0.9, f"template {jj}: points off the rendered edges"
        dth = torch.remainder(theta[n, 0, uv[:, 1], uv[:, 0]] - tpl.normals[jj] + math.pi / 2, math.pi) - math.pi / 2
        assert float((dth.abs() < math.radians(25)).float().mean()) > 0.75, f"template {jj}: orientations off"


def test_dedup_symmetric_bins():
    nut = builtin("nut")  # 12 symmetries
    bins = ViewpointBins(16, 12)
    reps, assign = deduplicate_bins(bins, nut.symmetries)
    assert len(reps) < bins.num_classes // 3
    assert bool((assign >= 0).all() and (assign < len(reps)).all())
    R_bins = bins.decode(torch.arange(16).repeat_interleave(12), torch.arange(12).repeat(16))
    R_tpl = bins.decode(reps[assign] // 12, reps[assign] % 12)
    err = symmetric_rotation_error_deg(R_tpl, R_bins, nut.symmetries)
    # Each bin is served by the bin of one of its symmetric equivalents: at most about one bin away.
    assert float(err.max()) < 60.0 and float(err.median()) < 25.0
    reps0, assign0 = deduplicate_bins(bins, None)
    assert torch.equal(reps0, torch.arange(192)) and torch.equal(assign0, torch.arange(192))


def test_settings_checks():
    with pytest.raises(BaseError, match="n_points"):
        TemplateSettings(n_points=1)
    with pytest.raises(BaseError, match="template_size"):
        TemplateSettings(template_size=4)
    with pytest.raises(BaseError, match="unknown"):
        TemplateSettings.from_dict({"n_viewpoints": 4, "bogus": 1})
    assert TemplateSettings.from_dict(SMALL.to_dict()) == SMALL


def test_no_dedup_keeps_every_bin(housing):
    tpl = build_templates(housing, TemplateSettings(4, 6, template_size=32, n_points=16, deduplicate=False))
    assert tpl.num_templates == 24 and torch.equal(tpl.bin_template, torch.arange(24))


def test_farthest_point_sampling_unique_and_spread():
    pts = torch.rand(200, 2, generator=torch.Generator().manual_seed(0))
    idx = farthest_point_sampling(pts, 20)
    assert len(set(idx.tolist())) == 20
    assert len(farthest_point_sampling(pts[:5], 20)) == 5


@pytest.mark.parametrize("angle_deg", [0.0, 30.0, 60.0, 90.0, 135.0])
def test_edge_orientation_of_lines(angle_deg):
    """A line whose normal is at ``angle`` (u right, v down) gets that angle, modulo pi."""
    H = W = 41
    a = math.radians(angle_deg)
    vv, uu = torch.meshgrid(torch.arange(H).float() - 20, torch.arange(W).float() - 20, indexing="ij")
    line = ((uu * math.cos(a) + vv * math.sin(a)).abs() < 0.5).float()[None, None]
    theta = edge_orientation(line)[0, 0, 20, 20]
    diff = (float(theta) - a + math.pi / 2) % math.pi - math.pi / 2
    assert abs(diff) < math.radians(3)


def test_oriented_distance_maps_channels_and_empty_fill():
    e = torch.zeros(1, 1, 20, 20)
    e[..., 10] = 1.0  # vertical line: normal along u, orientation 0
    d = oriented_distance_maps(e, edge_orientation(e), 4)
    assert d.shape == (1, 4, 20, 20)
    assert float(d[0, 0, 5, 4]) == 6.0
    # The channel at 90 deg has no pixels: filled with H + W, not kornia's zeros.
    assert float(d[0, 2].min()) == 40.0
    assert float(oriented_distance_maps(e, edge_orientation(e), 1)[0, 0, 5, 4]) == 6.0


def test_image_edges_checks():
    with pytest.raises(BaseError, match="channels"):
        image_edges(torch.zeros(1, 2, 8, 8))
    with pytest.raises(BaseError, match="float"):
        image_edges(torch.zeros(1, 3, 8, 8, dtype=torch.uint8))


def test_views_are_never_clipped_even_with_an_offset_origin():
    """The template camera frames the bounding sphere about the model centre, wherever the origin is."""
    import trimesh

    from kspecpose.objects import ObjectModel

    mesh = trimesh.creation.box((60.0, 8.0, 8.0))
    mesh.apply_translation([100.0, 0.0, 0.0])  # origin far outside the part
    model = ObjectModel.from_trimesh(mesh, obj_id=7)
    settings = TemplateSettings(8, 4, template_size=48, n_points=16)
    tpl = build_templates(model, settings)
    K, z0 = template_camera(model, settings)
    side_px = tpl.extent_mm * K[0, 0].float() / z0
    assert float(side_px.max()) < settings.template_size - 2
    for j in range(tpl.num_templates):
        uv = template_pixels(tpl, j, settings, model)
        assert float(uv.min()) > 0.0 and float(uv.max()) < settings.template_size - 1
