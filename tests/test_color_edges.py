"""Colour edges (kspecpose.edges.color): the grey Canny's result on grey images, an outline of hue alone found,
its sub-pixel position, and the settings that turn it on in the matcher, the alignment and the verification."""

import math

import pytest
import torch

from kspecpose.edges import image_edges, subpixel_edge_offsets
from kspecpose.edges.color import color_canny, color_gradient


def _isoluminant_step(size: int = 24, at: int = 12) -> torch.Tensor:
    # Left grey 0.5, right a red-blue pair with the same grey level (0.299 r + 0.587 g + 0.114 b = 0.5).
    img = torch.full((1, 3, size, size), 0.5)
    img[:, 0, :, at:] = 0.5 + 0.2
    img[:, 2, :, at:] = 0.5 - 0.2 * 0.299 / 0.114
    return img


def test_grey_image_gives_the_grey_canny():
    torch.manual_seed(0)
    img = torch.nn.functional.avg_pool2d(torch.rand(2, 1, 48, 48), 5, 1, 2).mul(3).clamp(0, 1)
    rgb = img.expand(-1, 3, -1, -1).contiguous()
    grey = image_edges(rgb)
    assert grey.sum() > 50
    # The same edges up to float rounding: the colour magnitude and direction are other float ops on the same numbers,
    # and a pixel at a threshold or a suppression tie may round the other way on another CPU (AMD against Intel).
    for colour in (image_edges(rgb, color=True), image_edges(img, color=True)):  # one channel: the same function
        assert float((colour != grey).sum()) <= 0.01 * float(grey.sum())


def test_isoluminant_outline_found_only_in_colour():
    img = _isoluminant_step()
    assert float(image_edges(img).sum()) == 0.0
    e = image_edges(img, color=True)
    cols = e[0, 0].sum(0)
    assert int(cols[11:13].sum()) == 24 and int(e.sum()) == 24  # one pixel wide, along the whole step


def test_colour_subpixel_offsets_put_the_step_between_its_pixels():
    img = _isoluminant_step()
    e = image_edges(img, color=True)
    off = subpixel_edge_offsets(img, e, color=True)
    u = torch.arange(24.0)[None, None, None].expand(1, 1, 24, 24) + off[:, :1]
    assert abs(float(u[e > 0.5].mean()) - 11.5) < 0.05
    assert float(off[:, 1:].abs().max()) < 1e-6


def test_gradient_direction_and_magnitude_convention():
    img = torch.zeros(1, 3, 16, 16)
    img[:, 1, 8:, :] = 1.0  # a horizontal green step: gradient along v
    mag, theta = color_gradient(img, sigma=0.0)
    assert math.isclose(float(theta[0, 0, 8, 8]), math.pi / 2, abs_tol=1e-5)
    assert math.isclose(float(mag[0, 0, 8, 8]), 4.0 / math.sqrt(3.0), rel_tol=1e-5)  # RMS over the three channels
    assert float(mag[0, 0, 2, 8]) == 0.0


def test_color_gradient_gradcheck():
    torch.manual_seed(1)
    img = torch.rand(1, 3, 8, 8, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: color_gradient(x, sigma=1.0)[0], (img,), eps=1e-6, atol=1e-5)


def test_errors_name_the_input():
    with pytest.raises(Exception, match="low_threshold"):
        color_canny(torch.rand(1, 3, 8, 8), 0.3, 0.2)
    with pytest.raises(Exception, match="float"):
        color_gradient(torch.zeros(1, 3, 8, 8, dtype=torch.uint8))


def test_settings_turn_it_on_everywhere():
    from kspecpose.coarse import CascadeSettings, MatchSettings, VerifySettings

    assert VerifySettings.from_dict({"color_edges": True}).color_edges
    assert MatchSettings(color_edges=True).color_edges
    assert CascadeSettings.from_dict({"align_color_edges": True}).align_color_edges


def test_edge_align_reads_colour_edges():
    import trimesh

    from kspecpose.objects import ObjectModel
    from kspecpose.refine import EdgeAlignRefiner

    cube = ObjectModel.from_trimesh(trimesh.creation.box((20.0, 20.0, 30.0)), obj_id=1)
    img = _isoluminant_step(32, 16)
    grey = EdgeAlignRefiner({1: cube}, crop_size=32).edge_map(img)
    colour = EdgeAlignRefiner({1: cube}, crop_size=32, color_edges=True).edge_map(img)
    assert float(grey.sum()) == 0.0 and float(colour.sum()) == 32.0
