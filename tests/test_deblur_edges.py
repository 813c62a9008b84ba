"""Deblurring of round blurs before Canny (kspecpose.edges.deconvolve_gaussian, estimate_blur_covariance, deblur_round,
``deblur_nsr``): a defocus is read as round and a motion as long, edges a defocus merged part again, a sharp or a
motion-blurred crop keeps the edges it had, and the setting reaches the matcher, EdgeAlign and the verification."""

import pytest
import torch
from kornia.filters import gaussian_blur2d, motion_blur

from kspecpose.edges import deblur_round, deconvolve_gaussian, estimate_blur, estimate_blur_covariance, image_edges


def _blurred(img: torch.Tensor, sigma: float) -> torch.Tensor:
    k = 2 * int(round(4 * sigma)) + 1
    return gaussian_blur2d(img, (k, k), (sigma, sigma), border_type="reflect")


def _staircase(gap: int = 4, size: int = 64) -> torch.Tensor:
    # Two steps of the same sign `gap` px apart: a blur of 2 px merges them into one.
    x = torch.zeros(1, 1, size, size)
    x[..., 28:] = 0.5
    x[..., 28 + gap :] = 1.0
    return 0.2 + 0.6 * x


def _disc(size: int = 96, radius: float = 30.0) -> torch.Tensor:
    v, u = torch.meshgrid(torch.arange(size, dtype=torch.float32), torch.arange(size, dtype=torch.float32), indexing="ij")
    c = (size - 1) / 2
    return (0.2 + 0.6 * (((u - c) ** 2 + (v - c) ** 2) < radius**2).float())[None, None]


def test_deconvolution_parts_the_edges_a_blur_merged():
    soft = _blurred(_staircase(), 2.0)
    assert int(image_edges(soft)[0, 0, 32].sum()) == 1  # one edge between the two steps
    sharp = deconvolve_gaussian(soft, 2.0, 1e-3)
    cols = image_edges(sharp)[0, 0, 32].nonzero().flatten().tolist()
    assert len(cols) == 2 and cols[0] in (27, 28, 29) and cols[1] in (31, 32, 33)
    assert 0.0 <= float(sharp.min()) and float(sharp.max()) <= 1.0


def test_deconvolution_per_image_and_by_covariance():
    a, b = _blurred(_disc(), 1.5), _blurred(_disc(), 2.5)
    both = deconvolve_gaussian(torch.cat([a, b]), torch.tensor([1.5, 2.5]), 1e-3)
    # The batch is padded for its widest blur, which moves the border's pixels a little: compare the inside.
    inside = (..., slice(8, -8), slice(8, -8))
    torch.testing.assert_close(both[:1][inside], deconvolve_gaussian(a, 1.5, 1e-3)[inside], atol=1e-4, rtol=0)
    torch.testing.assert_close(both[1:][inside], deconvolve_gaussian(b, 2.5, 1e-3)[inside], atol=1e-4, rtol=0)
    round_cov = torch.eye(2)[None] * 1.5**2
    torch.testing.assert_close(deconvolve_gaussian(a, round_cov, 1e-3), deconvolve_gaussian(a, 1.5, 1e-3), atol=1e-5, rtol=0)
    # No blur: the image comes back as it was, bit for bit (the filter would still divide by 1 + nsr).
    assert torch.equal(deconvolve_gaussian(a, 0.0, 1e-3), a)


def test_deconvolution_errors():
    x = _disc()
    with pytest.raises(Exception, match="nsr"):
        deconvolve_gaussian(x, 1.0, 0.0)
    with pytest.raises(Exception, match="sigma"):
        deconvolve_gaussian(x, torch.tensor([float("nan")]), 1e-3)
    with pytest.raises(Exception):
        deconvolve_gaussian(x[0], 1.0, 1e-3)


def test_blur_covariance_is_round_for_a_defocus_and_long_for_a_motion():
    disc = _disc()
    C = estimate_blur_covariance(_blurred(disc, 2.0), image_edges(_blurred(disc, 2.0), 0.03, 0.06))[0]
    ev = torch.linalg.eigvalsh(C)
    assert float(ev[1]) < 1.3 * float(ev[0]) and float(ev.mean()) == pytest.approx(4.0, rel=0.15)
    for angle in (0.0, 30.0, 90.0):
        x = motion_blur(disc, 9, angle, 0.0, border_type="replicate")
        ev = torch.linalg.eigvalsh(estimate_blur_covariance(x, image_edges(x, 0.03, 0.06))[0])
        assert float(ev[1]) > 10.0 * max(float(ev[0]), 0.05)
    # Too few edges: no estimate.
    assert torch.equal(estimate_blur_covariance(torch.full((1, 1, 32, 32), 0.5), torch.zeros(1, 1, 32, 32)), torch.zeros(1, 2, 2))


def test_deblur_round_leaves_a_long_blur_to_the_gain():
    disc = _disc()
    x = torch.cat([_blurred(disc, 2.0), motion_blur(disc, 9, 30.0, 0.0, border_type="replicate")])
    e = image_edges(x, 0.03, 0.06)
    out, is_round = deblur_round(x, e, estimate_blur(x, e), 1.0, 0.5, 1e-3)
    assert is_round.tolist() == [True, False]
    assert torch.equal(out[1], x[1]) and not torch.equal(out[0], x[0])


def test_image_edges_deblurs_a_defocus_and_keeps_sharp_and_motion_crops():
    soft = _blurred(_staircase(), 2.0)
    gained = image_edges(soft, blur_reference=0.5, scale=1.0)
    deblurred = image_edges(soft, blur_reference=0.5, scale=1.0, deblur_nsr=1e-3)
    # Between the steps (columns 24-36): farther out this noiseless synthetic rings past the thresholds, which the
    # end-to-end figures of docs/accuracy.md (session 32) weigh on real crops.
    assert int(gained[0, 0, 32, 24:37].sum()) == 1 and int(deblurred[0, 0, 32, 24:37].sum()) == 2
    # A sharp crop (no gain) and a motion-blurred one (a long blur: the gain) get the same edges as without deblurring.
    disc = _disc()
    moving = motion_blur(disc, 9, 30.0, 0.0, border_type="replicate")
    for img in (disc, moving):
        assert torch.equal(image_edges(img, blur_reference=0.5, scale=1.0, deblur_nsr=1e-3), image_edges(img, blur_reference=0.5, scale=1.0))
    # Without a scale there is no blur step at all, and without blur_reference no deblurring.
    assert torch.equal(image_edges(soft, deblur_nsr=1e-3), image_edges(soft))
    with pytest.raises(Exception, match="deblur_nsr"):
        image_edges(soft, deblur_nsr=-1.0)


def test_deblur_settings_reach_matcher_alignment_and_verification():
    import trimesh

    from kspecpose.coarse import CascadeSettings, MatchSettings, TemplateCascade, VerifySettings
    from kspecpose.objects import ObjectModel
    from kspecpose.refine import EdgeAlignRefiner

    cube = ObjectModel.from_trimesh(trimesh.creation.box((20.0, 20.0, 30.0)), obj_id=1)
    nsr = VerifySettings().deblur_nsr
    assert nsr == MatchSettings().deblur_nsr == CascadeSettings().align_deblur_nsr == EdgeAlignRefiner({1: cube}, crop_size=32).deblur_nsr
    for bad in (lambda: VerifySettings(deblur_nsr=-1.0), lambda: MatchSettings(deblur_nsr=-1.0),
                lambda: EdgeAlignRefiner({1: cube}, crop_size=32, deblur_nsr=-1.0)):
        with pytest.raises(Exception, match="deblur_nsr"):
            bad()
    cascade = TemplateCascade({1: cube}, settings=CascadeSettings.from_dict({"align_deblur_nsr": 0.002}), render_backend="torch")
    assert cascade.coarse.deblur_nsr == 0.002 and all(f.deblur_nsr == 0.002 for f in cascade.fine)
    soft = _blurred(_staircase(), 2.0).expand(1, 3, -1, -1)
    ea = EdgeAlignRefiner({1: cube}, crop_size=64, blur_reference=0.5, deblur_nsr=1e-3, min_brightness=0.0)
    assert torch.equal(ea.edge_map(soft, torch.tensor([1.0])), image_edges(soft, blur_reference=0.5, scale=1.0, deblur_nsr=1e-3))
