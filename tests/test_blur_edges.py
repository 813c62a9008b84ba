"""The blur gain of the image edges (kspecpose.edges.estimate_blur, blur_gain, ``blur_reference``): the blur of a
step is read whatever its height, a blurred crop's faint edges are found again as a sharp one's are, a sharp crop is
untouched, and the setting reaches the matcher, EdgeAlign and the verification."""

import pytest
import torch
from kornia.filters import gaussian_blur2d

from kspecpose.edges import MAX_BLUR_GAIN, MIN_BLUR_GAIN, binary_dilation, blur_gain, estimate_blur, image_edges
from kspecpose.geometry import crop_scale


def _blurred(img: torch.Tensor, sigma: float) -> torch.Tensor:
    k = 2 * int(round(4 * sigma)) + 1
    return gaussian_blur2d(img, (k, k), (sigma, sigma), border_type="replicate")


def _step(height: float = 1.0, size: int = 64, slope: float = 0.0) -> torch.Tensor:
    v, u = torch.meshgrid(torch.arange(size, dtype=torch.float32), torch.arange(size, dtype=torch.float32), indexing="ij")
    return (((u - size / 2) + slope * (v - size / 2)) > 0).float().mul(height).add(0.5 - height / 2)[None, None]


@pytest.mark.parametrize("sigma", [1.0, 1.5, 2.0, 3.0])
def test_the_blur_of_a_step_is_read_whatever_its_height_and_direction(sigma):
    for height, slope in ((1.0, 0.0), (0.3, 0.0), (0.6, 0.75)):
        img = _blurred(_step(height, slope=slope), sigma)
        edges = image_edges(img, 0.02, 0.04)
        assert float(edges.sum()) >= 20
        assert float(estimate_blur(img, edges)[0]) == pytest.approx(sigma, abs=0.15)


def test_no_edges_no_estimate():
    flat = torch.full((2, 3, 32, 32), 0.4)
    b = estimate_blur(flat, torch.zeros(2, 1, 32, 32))
    assert torch.equal(b, torch.zeros(2)) and bool(torch.isfinite(b).all())
    with pytest.raises(Exception, match="edges"):
        estimate_blur(flat, torch.zeros(2, 1, 16, 16))


def test_gain_restores_a_sharp_steps_peak_gradient():
    # Canny's gradient of a step blurred by b (with its own pre-blur) peaks at 1 / sqrt(b^2 + c); the gain is the ratio
    # of the blurred peak to the reference's, so the gained step peaks as the reference does.
    from kspecpose.edges.maps import _gaussian_blur, _sobel

    def peak(img):
        gu, gv = _sobel(_gaussian_blur(img, 1.0))
        return float(torch.sqrt(gu**2 + gv**2).max())

    sharp, soft = _blurred(_step(0.4), 0.6), _blurred(_step(0.4), 2.0)
    g = blur_gain(torch.tensor([2.0]), 1.0, 0.6)
    assert peak(soft * g) == pytest.approx(peak(sharp), rel=0.08)
    assert peak(soft) < 0.75 * peak(sharp)


def test_gain_is_one_at_the_reference_scales_with_the_crop_and_is_capped():
    g = blur_gain(torch.tensor([0.5, 1.0, 2.0, 50.0]), torch.tensor([1.0, 2.0, 2.0, 1.0]), 0.5).flatten()
    assert g[0].item() == 1.0 and g[1].item() == pytest.approx(1.0, abs=1e-6)  # the reference, at either scale
    assert g[2].item() > 1.2 and g[3].item() == MAX_BLUR_GAIN
    # A crop a little blurrier than the reference is left as it is: the gain would move a few pixels at a Canny's cost.
    assert blur_gain(torch.tensor([0.6]), 1.0, 0.5).item() == 1.0 < MIN_BLUR_GAIN
    # A crop enlarged twice reads twice its image's blur: the same image blur gains nothing there.
    assert blur_gain(torch.tensor([1.6]), 2.0, 0.8).item() == pytest.approx(1.0, abs=1e-6)
    assert blur_gain(torch.tensor([1.6]), 1.0, 0.8).item() > 1.3
    assert torch.equal(blur_gain(torch.tensor([3.0, 4.0]), 1.0, 0.0), torch.ones(2, 1, 1, 1))
    with pytest.raises(Exception, match="reference"):
        blur_gain(torch.tensor([1.0]), 1.0, -0.5)
    with pytest.raises(Exception, match="scale"):
        blur_gain(torch.tensor([1.0]), torch.tensor([0.0]), 0.5)
    box = torch.tensor([[10.0, 20.0, 50.0, 60.0]])
    assert crop_scale(box, 160).item() == pytest.approx(4.0)


def test_gain_gradcheck():
    blur = torch.tensor([1.2, 2.0], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda b: blur_gain(b, torch.tensor([1.0, 1.5], dtype=torch.float64), 0.5), (blur,))


def _two_steps(size: int = 64) -> torch.Tensor:
    # A strong outline and a faint inner step, as a part's silhouette and a chamfer on it.
    img = torch.full((1, 1, size, size), 0.2)
    img[..., 12:52, 12:52] = 0.8
    img[..., 12:52, 32:52] = 0.9
    return img.expand(1, 3, size, size).contiguous()


def test_a_blurred_crop_finds_the_faint_edge_again_and_a_sharp_one_is_untouched():
    sharp, soft = _blurred(_two_steps(), 0.5), _blurred(_two_steps(), 1.6)
    inner = torch.zeros(1, 1, 64, 64, dtype=torch.bool)
    inner[..., 18:46, 30:34] = True  # the faint step, away from the outline's corners
    ref = image_edges(sharp)
    assert float(ref[inner].sum()) >= 20  # found when sharp
    assert float(image_edges(soft)[inner].sum()) < 5  # lost when blurred
    gained = image_edges(soft, blur_reference=0.5, scale=1.0)
    assert float(gained[inner].sum()) >= 20
    near = binary_dilation(ref > 0.5, 1)
    assert float(gained[near].sum()) >= 0.9 * float(gained.sum())  # the same lines, not new clutter
    # Sharper than the reference: bit for bit the edges without the gain; no scale: no gain.
    assert torch.equal(image_edges(sharp, blur_reference=0.8, scale=1.0), ref)
    assert torch.equal(image_edges(soft, blur_reference=0.5), image_edges(soft))
    # Per crop of a batch: the sharp one is untouched beside the blurred one.
    pair = torch.cat([sharp, soft])
    both = image_edges(pair, blur_reference=0.8, scale=torch.tensor([1.0, 1.0]))
    assert torch.equal(both[:1], image_edges(pair)[:1]) and float(both[1:][inner].sum()) >= 20


def test_settings_reach_matcher_alignment_and_verification():
    import trimesh

    from kspecpose.coarse import CascadeSettings, MatchSettings, TemplateCascade, VerifySettings
    from kspecpose.objects import ObjectModel
    from kspecpose.refine import EdgeAlignRefiner

    cube = ObjectModel.from_trimesh(trimesh.creation.box((20.0, 20.0, 30.0)), obj_id=1)
    # The default everywhere, as conf/template.
    assert VerifySettings().blur_reference == MatchSettings().blur_reference == CascadeSettings().align_blur_reference == 0.5
    assert EdgeAlignRefiner({1: cube}, crop_size=32).blur_reference == 0.5
    assert VerifySettings.from_dict({"blur_reference": 0.5}).blur_reference == 0.5
    assert MatchSettings(blur_reference=0.5).blur_reference == 0.5
    for bad in (lambda: VerifySettings(blur_reference=-1.0), lambda: MatchSettings(blur_reference=-1.0),
                lambda: EdgeAlignRefiner({1: cube}, crop_size=32, blur_reference=-1.0)):
        with pytest.raises(Exception, match="blur_reference"):
            bad()
    cascade = TemplateCascade({1: cube}, settings=CascadeSettings.from_dict({"align_blur_reference": 0.4}), render_backend="torch")
    assert cascade.coarse.blur_reference == 0.4 and all(f.blur_reference == 0.4 for f in cascade.fine)
    soft = _blurred(_two_steps(), 1.6)
    ea = EdgeAlignRefiner({1: cube}, crop_size=64, blur_reference=0.5)
    assert torch.equal(ea.edge_map(soft, torch.tensor([1.0])), image_edges(soft, blur_reference=0.5, scale=1.0))
    assert torch.equal(ea.edge_map(soft), image_edges(soft, min_brightness=0.7))  # no scale, no gain


def test_the_learned_refiners_post_step_gets_the_crops_scale_where_it_takes_it():
    import trimesh

    from kspecpose.models import RefineNet
    from kspecpose.objects import ObjectModel
    from kspecpose.refine import Refiner
    from kspecpose.refine.refiner import RefinerResult

    cube = ObjectModel.from_trimesh(trimesh.creation.box((30.0, 30.0, 30.0)), obj_id=1)
    seen = {}

    class WithScale:
        def refine_crop(self, crop, K_crop, obj_ids, R, t, valid=None, scale=None):
            seen["scale"] = scale
            return RefinerResult(R=R, t=t, R_iters=R[None], t_iters=t[None])

    class Plain:  # a user's post-step of the documented form
        def refine_crop(self, crop, K_crop, obj_ids, R, t, valid=None):
            seen["plain"] = True
            return RefinerResult(R=R, t=t, R_iters=R[None], t_iters=t[None])

    K = torch.tensor([[300.0, 0.0, 63.5], [0.0, 300.0, 63.5], [0.0, 0.0, 1.0]])
    image, R, t = torch.rand(1, 3, 128, 128), torch.eye(3)[None], torch.tensor([[0.0, 0.0, 300.0]])
    for post in (WithScale(), Plain()):
        res = Refiner(RefineNet(width=0.125).eval(), {1: cube}, n_iter=1, crop_size=32, post=post)(image, K, [1], R, t)
        assert res.n_iter == 2
    from kspecpose.geometry import refine_crop_box

    # The post-step's crop is cut around the pose it is given (the last iteration's, which it returns unchanged).
    box = refine_crop_box(res.t, K[None], torch.tensor([float(cube.diameter)]), 1.5, None)
    assert seen["plain"] and seen["scale"] is not None
    assert torch.allclose(seen["scale"], 32.0 / (box[:, 2] - box[:, 0]))
