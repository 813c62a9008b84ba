"""The verification's chance correction (VerifySettings.chance_correction): background edges that explain a pose by
chance are taken out of the forward and silhouette terms."""

import pytest
import torch
import trimesh

from kspecpose.coarse import PoseVerifier, VerifySettings
from kspecpose.coarse.verify import chance_rate
from kspecpose.objects import ObjectModel
from kspecpose.render import Renderer

K = torch.tensor([[500.0, 0.0, 63.5], [0.0, 500.0, 63.5], [0.0, 0.0, 1.0]])
R = torch.tensor([[[0.8, 0.0, 0.6], [0.0, 1.0, 0.0], [-0.6, 0.0, 0.8]]])
T = torch.tensor([[0.0, 0.0, 300.0]])
BOX = torch.tensor([[30.0, 30.0, 98.0, 98.0]])


@pytest.fixture(scope="module")
def scene():
    cube = ObjectModel.from_trimesh(trimesh.creation.box((20.0, 20.0, 30.0)), obj_id=1)
    mask = Renderer(128, 128, backend="torch").render([cube], [1], R, T, K).mask.float()
    clean = (0.2 + 0.6 * mask).expand(1, 3, -1, -1)
    # Clutter: a grid of lines at two orientations everywhere off the part.
    yy, xx = torch.meshgrid(torch.arange(128.0), torch.arange(128.0), indexing="ij")
    lines = (((xx + yy) % 7 < 1.5) | ((xx - 2 * yy) % 9 < 1.5)).float()
    clutter = torch.where(mask.bool(), clean, (0.2 + 0.5 * lines).expand(1, 3, -1, -1))
    return {1: cube}, clean, clutter


def _terms(models, image, correct, R_, t_):
    v = PoseVerifier(models, VerifySettings(crop_size=64, chance_correction=correct))
    view = v.view(image, K[None], BOX, exact=True)
    return view, v(view, torch.tensor([0]), torch.tensor([1]), R_, t_)


def test_chance_rate_reads_the_background_only():
    d = torch.full((1, 2, 32, 32), 9.0)
    d[0, 1, 10:22, 10:22] = 0.0  # edges of channel 1 inside the box only
    d[0, 0, :, ::4] = 0.0  # channel 0: a line every 4 px, everywhere
    valid = torch.ones(1, 1, 32, 32, dtype=torch.bool)
    p = chance_rate(d, valid, torch.tensor([[10.0, 10.0, 21.0, 21.0]]), 1.5)
    assert p.shape == (1, 2)
    assert float(p[0, 0]) == pytest.approx(0.25, abs=0.03)
    assert float(p[0, 1]) == 0.0
    # A box that fills the crop leaves no background: no estimate, no correction.
    assert float(chance_rate(d, valid, torch.tensor([[0.0, 0.0, 31.0, 31.0]]), 1.5).abs().max()) == 0.0


def test_clean_crop_is_unchanged_and_clutter_is_discounted(scene):
    models, clean, clutter = scene
    view, off = _terms(models, clean, False, R, T)
    _, on = _terms(models, clean, True, R, T)
    assert float(view.chance.max()) < 0.02  # a flat background explains nothing
    assert float(on.forward) == pytest.approx(float(off.forward), abs=0.02)
    view_c, off_c = _terms(models, clutter, False, R, T)
    _, on_c = _terms(models, clutter, True, R, T)
    assert float(view_c.chance.mean()) > 0.1
    assert float(on_c.forward) < float(off_c.forward) and float(on_c.silhouette) <= float(off_c.silhouette)


def test_correction_widens_the_margin_of_the_right_pose_in_clutter(scene):
    models, _, clutter = scene
    wrong_t = T + torch.tensor([[4.0, -3.0, 0.0]])
    margins = {}
    for correct in (False, True):
        _, right = _terms(models, clutter, correct, R, T)
        _, wrong = _terms(models, clutter, correct, R, wrong_t)
        assert float(right.raw) > float(wrong.raw)
        margins[correct] = float(right.forward * right.silhouette) / max(float(wrong.forward * wrong.silhouette), 1e-6)
    assert margins[True] > margins[False]
    for x in (right.raw, right.score, right.forward, right.silhouette):
        assert bool(torch.isfinite(x).all()) and 0.0 <= float(x) <= 1.0
