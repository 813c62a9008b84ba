"""Refiner plumbing: an oracle-delta net must bring the pose to GT through the crop / render / apply loop."""

from __future__ import annotations

import pytest
import torch
from refine_fakes import K_FULL, full_images, perturb, random_poses, refine_batch

from kspecpose.geometry import crop_and_resize, pose_delta
from kspecpose.losses import mask_iou
from kspecpose.metrics import add
from kspecpose.models import RefineNet, RefineOutput
from kspecpose.objects import builtin
from kspecpose.refine import Refiner, RefinerResult
from kspecpose.render import Renderer

S = 64


@pytest.fixture(scope="module")
def models():
    return {2: builtin("housing")}


class SpyRenderer:
    """The real torch renderer, remembering the pose and K of its last call (= the refiner's current state)."""

    def __init__(self, size: int) -> None:
        self.inner = Renderer(size, size, backend="torch")
        self.calls: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = []

    def render(self, models, obj_ids, R, t, K, edges=True):
        self.calls.append((R.clone(), t.clone(), K.clone()))
        return self.inner.render(models, obj_ids, R, t, K, edges=edges)


class OracleNet:
    """Returns ``fraction`` of the pose delta from the pose the input was rendered at to the GT.

    ``d_xy`` is returned normalised by the crop size, as RefineNet does, so the test also checks the
    refiner's pixel conversion in ``K_crop``.
    """

    def __init__(self, spy: SpyRenderer, R_gt: torch.Tensor, t_gt: torch.Tensor, fraction: float = 0.5) -> None:
        self.spy, self.R_gt, self.t_gt, self.fraction = spy, R_gt, t_gt, fraction
        self.inputs: list[torch.Tensor] = []

    def __call__(self, x: torch.Tensor) -> RefineOutput:
        self.inputs.append(x)
        R, t, K = self.spy.calls[-1]
        d_rot, d_xy, d_z = pose_delta(R, t, self.R_gt, self.t_gt, K)
        f = self.fraction
        H, W = x.shape[-2:]
        return RefineOutput(
            d_rot=d_rot * f, d_xy=d_xy * f / torch.tensor([W, H]), d_z=d_z**f, crop_size=(H, W)
        )


def _scene(models, seed: int, B: int = 2):
    gen = torch.Generator().manual_seed(seed)
    R, t = random_poses(B, gen)
    R0, t0 = perturb(R, t, gen, rot=0.25, xy=6.0, z=20.0)
    return R, t, R0, t0


def test_oracle_converges_in_full_images(models):
    R, t, R0, t0 = _scene(models, 0)
    ids = torch.tensor([2, 2])
    image = full_images(models, ids, R, t)
    spy = SpyRenderer(S)
    oracle = OracleNet(spy, R, t, fraction=0.5)
    refiner = Refiner(oracle, models, n_iter=4, crop_size=S, renderer=spy, keep_outputs=True)
    res = refiner(image, K_FULL[0], ids, R0, t0)
    assert isinstance(res, RefinerResult) and res.n_iter == 4
    assert res.R_iters.shape == (5, 2, 3, 3) and res.t_iters.shape == (5, 2, 3) and res.boxes.shape == (4, 2, 4)
    assert len(res.outputs) == 4 and len(oracle.inputs) == 4 and oracle.inputs[0].shape == (2, 5, S, S)
    pts = models[2].sample_points(300)
    errs = torch.stack([add(res.R_iters[k], res.t_iters[k], R, t, pts) for k in range(5)])
    # Half the remaining delta each iteration: the error halves (decoupled update, so exactly up to rounding).
    assert (errs[1:] < errs[:-1]).all()
    torch.testing.assert_close(errs[4], errs[0] / 16, rtol=0.05, atol=0.05)
    # Each iteration re-crops around the current pose: the boxes follow the estimate.
    assert not torch.allclose(res.boxes[0], res.boxes[-1])


def test_oracle_full_step_is_exact_and_render_matches_the_crop(models):
    R, t, R0, t0 = _scene(models, 1)
    ids = torch.tensor([2, 2])
    image = full_images(models, ids, R, t)
    spy = SpyRenderer(S)
    refiner = Refiner(OracleNet(spy, R, t, fraction=1.0), models, n_iter=2, crop_size=S, renderer=spy)
    res = refiner(image, K_FULL, ids, R0, t0)
    torch.testing.assert_close(res.R, R, atol=1e-4, rtol=0)
    torch.testing.assert_close(res.t, t, atol=1e-2, rtol=0)
    # The second iteration rendered at the GT pose in its crop: the render must overlay the image crop,
    # which checks crop_and_resize / crop_intrinsics / renderer conventions against each other.
    _, _, K_crop = spy.calls[-1]
    crop = crop_and_resize(image, res.boxes[-1], S)
    rendered = spy.inner.render(models, ids, R, t, K_crop)
    image_mask = (crop[:, :1] > 0.3).float()
    assert (mask_iou(rendered.mask, image_mask) > 0.9).all()


def test_oracle_on_fixed_crop(models):
    R, t, R0, t0 = _scene(models, 2)
    ids = torch.tensor([2, 2])
    batch = refine_batch(models, ids, R, t, R0, t0, crop_size=S)
    spy = SpyRenderer(S)
    oracle = OracleNet(spy, R, t, fraction=0.5)
    # The first render is given (as in the training batches); the oracle reads its pose from the spy.
    spy.calls.append((R0, t0, batch.K_crop))
    refiner = Refiner(oracle, models, n_iter=3, crop_size=S, renderer=spy)
    res = refiner.refine_crop(batch.image, batch.K_crop, ids, R0, t0, edges=batch.edges_init, mask=batch.mask_init)
    assert res.boxes is None and len(spy.calls) == 1 + 2  # re-rendered at iterations 2 and 3 only
    for _, _, K in spy.calls:
        torch.testing.assert_close(K, batch.K_crop)  # the crop never moves
    pts = models[2].sample_points(300)
    e0, e3 = add(R0, t0, R, t, pts), add(res.R, res.t, R, t, pts)
    torch.testing.assert_close(e3, e0 / 8, rtol=0.05, atol=0.05)


def test_refine_net_in_the_loop_and_post_step(models):
    R, t, R0, t0 = _scene(models, 3)
    ids = torch.tensor([2, 2])
    image = full_images(models, ids, R, t)
    net = RefineNet(width=0.125).eval()

    class Identity:
        def refine_crop(self, crop, K_crop, obj_ids, R, t, valid=None):
            assert valid is not None and valid.shape == (2, 1, S, S)
            assert crop.shape == (2, 3, S, S)
            return RefinerResult(R=R, t=t, R_iters=R[None], t_iters=t[None])

    refiner = Refiner(net, list(models.values()), n_iter=2, crop_size=S, post=Identity())
    res = refiner(image, K_FULL, ids, R0, t0)
    assert res.R_iters.shape == (4, 2, 3, 3)  # initial, 2 iterations, post-step
    # The untrained net starts at the identity delta.
    torch.testing.assert_close(res.R, R0, atol=1e-5, rtol=0)
    torch.testing.assert_close(res.t, t0, atol=1e-3, rtol=0)
    assert not res.R.requires_grad


def test_step_gradients_reach_the_net(models):
    R, t, R0, t0 = _scene(models, 4)
    net = RefineNet(width=0.125)
    refiner = Refiner(net, models, crop_size=S)
    out, R1, t1 = refiner.step(torch.rand(2, 3, S, S), K_FULL.expand(2, 3, 3), R0, t0, torch.rand(2, 1, S, S), torch.rand(2, 1, S, S))
    (R1.sum() + t1.sum()).backward()
    assert net.fc_trans.weight.grad is not None and net.fc_trans.weight.grad.abs().sum() > 0


def test_errors(models):
    R, t, R0, t0 = _scene(models, 5)
    refiner = Refiner(RefineNet(width=0.125).eval(), models, n_iter=1, crop_size=S)
    image = torch.rand(2, 3, 96, 96)
    with pytest.raises(Exception, match="obj_ids"):
        refiner(image, K_FULL, torch.tensor([7, 7]), R0, t0)
    with pytest.raises(Exception, match="in front of the camera"):
        refiner(image, K_FULL, 2, R0, t0 * torch.tensor([1.0, 1.0, -1.0]))
    with pytest.raises(Exception, match="crop must be"):
        refiner.refine_crop(torch.rand(2, 3, 32, 32), K_FULL.expand(2, 3, 3), 2, R0, t0)
    with pytest.raises(Exception, match="n_iter"):
        Refiner(RefineNet(width=0.125), models, n_iter=-1)


def test_zero_iterations_return_the_start(models):
    R, t, R0, t0 = _scene(models, 6)
    refiner = Refiner(RefineNet(width=0.125).eval(), models, n_iter=0, crop_size=S)
    res = refiner(torch.rand(2, 3, 96, 96), K_FULL, 2, R0, t0)
    assert res.n_iter == 0 and res.boxes is None
    torch.testing.assert_close(res.R, R0)


def _boxed_scene(models, seed: int):
    # Two housings and a 24-px box around each one's projected centre.
    R, t, R0, t0 = _scene(models, seed)
    ids = torch.tensor([2, 2])
    c = torch.einsum("bij,bj->bi", K_FULL.expand(2, 3, 3), t)
    c = c[:, :2] / c[:, 2:]
    return full_images(models, ids, R, t), ids, R0, t0, torch.cat([c - 12.0, c + 12.0], dim=1)


def test_observed_crops_take_in_the_detection_box(models):
    image, ids, R0, t0, boxes = _boxed_scene(models, 6)
    net = RefineNet(width=0.125).eval()
    seen = Refiner(net, models, n_iter=2, crop_size=S, crop_box="observed")(image, K_FULL, ids, R0, t0, boxes=boxes)
    for box in seen.boxes:
        assert (box[:, :2] <= boxes[:, :2]).all() and (box[:, 2:] >= boxes[:, 2:]).all()
    # A 'pose' refiner ignores boxes: it crops as it was trained, around the pose alone.
    plain = Refiner(net, models, n_iter=2, crop_size=S)
    torch.testing.assert_close(plain(image, K_FULL, ids, R0, t0, boxes=boxes).boxes, plain(image, K_FULL, ids, R0, t0).boxes)
    with pytest.raises(Exception, match="crop_box"):
        Refiner(net, models, crop_box="union")
    with pytest.raises(Exception, match="boxes for"):
        Refiner(net, models, n_iter=1, crop_size=S, crop_box="observed")(image, K_FULL, ids, R0, t0, boxes=boxes[:1])


def test_refine_in_boxes_passes_boxes_only_to_refiners_that_crop_by_them(models):
    from kspecpose.refine import refine_in_boxes

    image, ids, R0, t0, boxes = _boxed_scene(models, 7)
    net = RefineNet(width=0.125).eval()
    observed = Refiner(net, models, n_iter=1, crop_size=S, crop_box="observed")
    torch.testing.assert_close(
        refine_in_boxes(observed, image, K_FULL.expand(2, 3, 3), ids, R0, t0, boxes).boxes,
        observed(image, K_FULL, ids, R0, t0, boxes=boxes).boxes,
    )
    # A plain callable (no boxes keyword) is called as before, so users' refiners keep working.
    calls = []
    refine_in_boxes(lambda *a: calls.append(len(a)), image, K_FULL, ids, R0, t0, boxes)
    assert calls == [5]
    with pytest.raises(Exception, match="no boxes were given"):
        refine_in_boxes(observed, image, K_FULL, ids, R0, t0, None)
