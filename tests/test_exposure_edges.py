"""The exposure floor of the image edges (kspecpose.edges.exposure_gain, ``min_brightness``): an underexposed
image gives a well-exposed one's edges, a bright one is untouched, a black one stays edgeless, and the setting reaches
the matcher, EdgeAlign and the verification."""

import pytest
import torch

from kspecpose.edges import MAX_EXPOSURE_GAIN, binary_dilation, exposure_gain, image_edges


def _scene(size: int = 48) -> torch.Tensor:
    # A grey disc and a square on a light background, smoothed so the edges are those of a lens, not of a grid.
    v, u = torch.meshgrid(torch.arange(size, dtype=torch.float32), torch.arange(size, dtype=torch.float32), indexing="ij")
    # Steps of 0.2 and 0.35 (Canny at these thresholds finds steps from about 0.07 up).
    s = size / 48
    img = torch.full((size, size), 0.85)
    img[(u - 16 * s) ** 2 + (v - 18 * s) ** 2 < (9 * s) ** 2] = 0.65
    img[int(30 * s) : int(42 * s), int(26 * s) : int(40 * s)] = 0.5
    img = torch.nn.functional.avg_pool2d(img[None, None], 3, 1, 1, count_include_pad=False)
    return img.expand(1, 3, size, size).contiguous()


def test_a_dark_image_gets_the_edges_of_the_bright_one():
    bright = _scene()
    dark = bright * 0.3
    ref = image_edges(bright)
    assert float(ref.sum()) > 60
    assert float(image_edges(dark).sum()) < 0.6 * float(ref.sum())  # the absolute thresholds lose the fainter outline
    # The same outlines: a pixel at a threshold or a suppression tie may round the other way, so compare within 1 px.
    for colour in (False, True):
        ref = image_edges(bright, color=colour)
        lifted = image_edges(dark, color=colour, min_brightness=0.85)
        assert abs(float(lifted.sum()) - float(ref.sum())) <= 0.1 * float(ref.sum())
        near = binary_dilation(ref > 0.5, 1)
        assert float(lifted[near].sum()) >= 0.95 * float(lifted.sum())


def test_a_bright_image_is_left_as_it_is():
    img = _scene()
    assert float(exposure_gain(img, 0.7)) == 1.0
    assert torch.equal(image_edges(img, min_brightness=0.7), image_edges(img))
    assert torch.equal(exposure_gain(img * 0.1, 0.0), torch.ones(1, 1, 1, 1))


def test_gain_is_per_image_and_capped():
    img = torch.cat([_scene() * 0.5, _scene(), torch.zeros(1, 3, 48, 48)])
    g = exposure_gain(img, 0.85).flatten()
    assert g[0].item() == pytest.approx(2.0, rel=1e-3)  # the bright end 0.85 * 0.5 is lifted back to 0.85
    assert g[1].item() == pytest.approx(1.0, abs=1e-5)  # already at the floor
    assert g[2].item() == MAX_EXPOSURE_GAIN
    # A black crop stays black: no edges, no NaN.
    e = image_edges(torch.zeros(1, 3, 32, 32), min_brightness=0.9)
    assert float(e.sum()) == 0.0 and bool(torch.isfinite(e).all())


def test_bad_floor_names_the_setting():
    with pytest.raises(Exception, match="min_brightness"):
        exposure_gain(_scene(), 1.5)
    from kspecpose.objects import ObjectModel
    from kspecpose.refine import EdgeAlignRefiner
    import trimesh

    cube = ObjectModel.from_trimesh(trimesh.creation.box((20.0, 20.0, 30.0)), obj_id=1)
    with pytest.raises(Exception, match="min_brightness"):
        EdgeAlignRefiner({1: cube}, crop_size=32, min_brightness=-0.1)


def test_settings_reach_matcher_alignment_and_verification():
    import trimesh

    from kspecpose.coarse import CascadeSettings, MatchSettings, TemplateCascade, VerifySettings
    from kspecpose.objects import ObjectModel
    from kspecpose.refine import EdgeAlignRefiner

    assert VerifySettings.from_dict({"min_brightness": 0.7}).min_brightness == 0.7
    assert MatchSettings(min_brightness=0.7).min_brightness == 0.7
    cube = ObjectModel.from_trimesh(trimesh.creation.box((20.0, 20.0, 30.0)), obj_id=1)
    assert VerifySettings().min_brightness == MatchSettings().min_brightness == CascadeSettings().align_min_brightness == 0.7
    assert EdgeAlignRefiner({1: cube}, crop_size=32).min_brightness == 0.7  # the default everywhere, as conf/template
    st = CascadeSettings.from_dict({"align_min_brightness": 0.5})
    cascade = TemplateCascade({1: cube}, settings=st, render_backend="torch")
    assert cascade.coarse.min_brightness == 0.5 and all(f.min_brightness == 0.5 for f in cascade.fine)
    dark = _scene(32) * 0.3
    plain = EdgeAlignRefiner({1: cube}, crop_size=32, min_brightness=0.0).edge_map(dark)
    lifted = EdgeAlignRefiner({1: cube}, crop_size=32, min_brightness=0.85).edge_map(dark)
    assert float(lifted.sum()) > 1.5 * float(plain.sum())
