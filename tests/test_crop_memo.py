"""``CropMemo``: a crop's image side computed once per cascade call, and the same poses as without it."""

import contextlib

import pytest
import torch

from kspecpose.coarse import CascadeSettings, TemplateCascade, TemplateMatcher, TemplateSettings
from kspecpose.coarse.clean_renders import shade_depth
from kspecpose.coarse.crop_memo import CropMemo, crop_digest
from kspecpose.objects import builtin
from kspecpose.render import Renderer


def counting(crops):
    calls = []

    def compute(rows):
        calls.append(rows.tolist())
        return crops[rows].sum(dim=(1, 2, 3)), crops[rows] * 2

    return calls, compute


def test_inactive_memo_computes_every_row_and_keeps_nothing():
    crops = torch.rand(3, 1, 4, 4)
    calls, compute = counting(crops)
    memo = CropMemo()
    for _ in range(2):
        s, d = memo.rows("t", crops, compute)
        torch.testing.assert_close(d, crops * 2)
    assert calls == [[0, 1, 2], [0, 1, 2]] and not memo.is_active


def test_active_memo_reads_back_seen_crops_and_computes_new_ones():
    crops = torch.rand(3, 1, 4, 4)
    calls, compute = counting(crops)
    memo = CropMemo()
    with memo.active():
        memo.rows("t", crops, compute)
        both = torch.cat([crops[1:2], crops[1:2] + 1.0])
        calls2, compute2 = counting(both)
        s, d = memo.rows("t", both, compute2)
        # The seen crop is read back (row 0), the new one computed alone.
        assert calls2 == [[1]]
        torch.testing.assert_close(d, both * 2)
        torch.testing.assert_close(s, both.sum(dim=(1, 2, 3)))
        # The same pixels under another tag, or at another place (keys), are other results.
        memo.rows("u", crops[:1], compute)
        memo.rows("t", crops[:1], compute, keys=[(5,)])
        assert calls == [[0, 1, 2], [0], [0]]
    assert not memo.is_active
    # Nothing is kept after the outermost `with`.
    memo.rows("t", crops[:1], compute)
    assert calls[-1] == [0]


def test_a_batch_holding_one_crop_twice_computes_it_once():
    crops = torch.rand(1, 1, 4, 4).expand(3, 1, 4, 4)
    calls, compute = counting(crops)
    memo = CropMemo()
    with memo.active():
        s, d = memo.rows("t", crops, compute)
    assert calls == [[0]] and d.shape == (3, 1, 4, 4)
    torch.testing.assert_close(d, crops * 2)


def test_nested_active_shares_the_outer_memo():
    crops = torch.rand(2, 1, 4, 4)
    calls, compute = counting(crops)
    memo = CropMemo()
    with memo.active():
        with memo.active():
            memo.rows("t", crops, compute)
        assert memo.is_active
        memo.rows("t", crops, compute)
    assert calls == [[0, 1]]


def test_digest_tells_values_dtype_and_shape_apart():
    a = torch.zeros(2, 3)
    assert crop_digest(a) == crop_digest(torch.zeros(2, 3))
    assert crop_digest(a) != crop_digest(torch.zeros(3, 2))
    assert crop_digest(a) != crop_digest(torch.zeros(2, 3, dtype=torch.float64))
    assert crop_digest(torch.zeros(2, 3, dtype=torch.bfloat16)) != crop_digest(a)


def test_bad_keys_are_refused():
    memo = CropMemo()
    with pytest.raises(Exception, match="2 keys for 3 crops"):
        memo.rows("t", torch.zeros(3, 1, 2, 2), lambda r: (r,), keys=[(1,), (2,)])


def test_the_cascade_gives_the_same_poses_with_and_without_its_memo(tmp_path, monkeypatch):
    """One box per call (the memo's savings are the turns', the tilts' and the wider look's crops again): the poses
    and scores are the same to the bit. (Two copies of one box in one call are not compared: the descent amplifies
    the last bits that a batched product of another row's memory alignment rounds differently.)"""
    H = W = 192
    Kc = torch.tensor([[500.0, 0.0, 95.5], [0.0, 500.0, 95.5], [0.0, 0.0, 1.0]])
    model = builtin("housing")
    models = {model.obj_id: model}
    R = torch.tensor([[[1.0, 0.0, 0.0], [0.0, -0.6, -0.8], [0.0, 0.8, -0.6]]])
    t = torch.tensor([[3.0, -2.0, 500.0 * model.diameter / 90.0]]) - R @ torch.as_tensor(model.center).float()
    out = Renderer(H, W).render([model], [model.obj_id], R, t, Kc[None])
    vv, uu = torch.nonzero(out.mask[0, 0], as_tuple=True)
    box = torch.tensor([[uu.min() - 0.5, vv.min() - 0.5, uu.max() + 0.5, vv.max() + 0.5]])
    img = shade_depth(out.depth, Kc[None]).expand(1, 3, H, W).clone()
    matcher = TemplateMatcher(models, TemplateSettings(16, 12, template_size=64, n_points=48), cache_dir=tmp_path)
    # retry_below 1: the wider look runs for every answer, so its crops are the ones read back.
    cascade = TemplateCascade(models, matcher, CascadeSettings(n_templates=8, n_hypotheses=2, spin_step_deg=45.0,
                                                               coarse_crop=64, crop_sizes=(96,), retry_below=1.0))
    ids = torch.tensor([model.obj_id])
    seen = []
    real_rows = CropMemo.rows

    asked, computed = [0], [0]

    def rows(self, tag, crops, compute, keys=None):
        seen.append(self.is_active)
        asked[0] += crops.shape[0]

        def counted(r):
            computed[0] += len(r)
            return compute(r)

        return real_rows(self, tag, crops, counted, keys)

    monkeypatch.setattr(CropMemo, "rows", rows)
    a = cascade(img, Kc[None], box, ids, exact_boxes=True)
    assert seen and all(seen) and not cascade.memo.is_active
    assert 0 < computed[0] < asked[0]  # the wider look's crops were read back
    # The second looks after an identity's cascade (PoseEstimator's detector path) open the memo themselves.
    seen.clear()
    cascade.look_again(a, img, Kc[None], box, ids, True)
    assert seen and all(seen) and not cascade.memo.is_active
    monkeypatch.setattr(CropMemo, "active", lambda self: contextlib.nullcontext(self))
    b = cascade(img, Kc[None], box, ids, exact_boxes=True)
    assert torch.equal(a.R, b.R) and torch.equal(a.t, b.t) and torch.equal(a.score, b.score)


def test_an_exception_inside_resets_the_memo_and_stores_nothing_half_done():
    crops = torch.rand(2, 1, 4, 4)
    memo = CropMemo()

    def broken(rows):
        raise RuntimeError("boom")

    with pytest.raises(RuntimeError, match="boom"):
        with memo.active():
            memo.rows("t", crops, broken)
    assert not memo.is_active
    with memo.active():
        calls, compute = counting(crops)
        memo.rows("t", crops, compute)
    assert calls == [[0, 1]]
    with pytest.raises(Exception, match="compute gave"):
        with memo.active():
            memo.rows("t", crops, lambda r: (crops[:1],))


def test_a_verifier_with_other_settings_misses_the_memo():
    """The tag holds the settings the edges are computed with: the same crop under other Canny thresholds is new."""
    from kspecpose.coarse import PoseVerifier, VerifySettings

    model = builtin("housing")
    models = {model.obj_id: model}
    img = torch.rand(1, 3, 96, 96)
    K = torch.tensor([[[300.0, 0.0, 47.5], [0.0, 300.0, 47.5], [0.0, 0.0, 1.0]]])
    box = torch.tensor([[20.0, 20.0, 70.0, 70.0]])
    ver = PoseVerifier(models, VerifySettings(crop_size=64))
    memo = CropMemo()
    with memo.active():
        a = ver.view(img, K, box, memo=memo)
        ver.settings = VerifySettings(crop_size=64, canny_low=0.3, canny_high=0.5)
        b = ver.view(img, K, box, memo=memo)
    fresh = ver.view(img, K, box)
    assert torch.equal(b.edges, fresh.edges) and not torch.equal(a.edges, b.edges)

