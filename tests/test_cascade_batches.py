"""``CascadeSettings.max_boxes``: the cascade poses a busy image a few boxes at a time, with the poses of each box as
if it were posed alone, and ``concat_results`` joins results whose stage lists differ."""

import dataclasses

import pytest
import torch

from kspecpose.coarse import CascadeSettings, TemplateCascade, TemplateMatcher, TemplateSettings
from kspecpose.coarse.cascade_result import CascadeResult, concat_results, select_results
from kspecpose.coarse.clean_renders import shade_depth
from kspecpose.coarse.second_look import stage_steps
from kspecpose.coarse.verify import Verification
from kspecpose.objects import builtin
from kspecpose.render import Renderer

H, W = 160, 256
KC = torch.tensor([[420.0, 0.0, 127.5], [0.0, 420.0, 79.5], [0.0, 0.0, 1.0]])


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """A housing (look-alike turns) and a pulley (spins) side by side, and three boxes: each part, and the housing's
    box shifted (a detector's box)."""
    housing, pulley = builtin("housing"), builtin("pulley")
    models = {housing.obj_id: housing, pulley.obj_id: pulley}
    R = torch.tensor([[[1.0, 0.0, 0.0], [0.0, -0.6, -0.8], [0.0, 0.8, -0.6]], [[1.0, 0.0, 0.0], [0.0, 0.8, -0.6], [0.0, 0.6, 0.8]]])
    t = torch.stack([
        torch.tensor([-45.0, 0.0, 420.0 * housing.diameter / 70.0]) - R[0] @ torch.as_tensor(housing.center).float(),
        torch.tensor([40.0, 5.0, 420.0 * pulley.diameter / 60.0]) - R[1] @ torch.as_tensor(pulley.center).float(),
    ])
    ids = [housing.obj_id, pulley.obj_id]
    out = Renderer(H, W).render_scene(models, ids, R, t, KC)
    boxes = []
    for k in range(2):
        vv, uu = torch.nonzero(out.instance_ids[0, 0] == k, as_tuple=True)
        boxes.append(torch.stack([uu.min() - 0.5, vv.min() - 0.5, uu.max() + 0.5, vv.max() + 0.5]).float())
    boxes.append(boxes[0] + torch.tensor([3.0, -2.0, 4.0, 1.0]))
    img = shade_depth(out.depth, KC[None]).expand(1, 3, H, W).clone()
    matcher = TemplateMatcher(models, TemplateSettings(16, 12, template_size=64, n_points=48), cache_dir=tmp_path_factory.mktemp("tmpl"))
    return models, matcher, img, torch.stack(boxes), torch.tensor([ids[0], ids[1], ids[0]])


def cascade_of(scene, max_boxes):
    models, matcher = scene[0], scene[1]
    # retry_below 1: the wider look runs for every answer; rebox_below 1: the second look for every detector box.
    return TemplateCascade(models, matcher, CascadeSettings(n_templates=8, n_hypotheses=2, spin_step_deg=60.0, coarse_crop=64,
                                                            crop_sizes=(96,), retry_below=1.0, rebox_below=1.0, max_boxes=max_boxes))


def assert_rows_equal(joined: CascadeResult, rows: list[int], alone: list[CascadeResult]):
    for r, a in zip(rows, alone):
        assert torch.equal(joined.R[r], a.R[0]) and torch.equal(joined.t[r], a.t[0])
        for f in dataclasses.fields(Verification):
            assert torch.equal(getattr(joined.verification, f.name)[r], getattr(a.verification, f.name)[0])
        # Each of the joined stages holds the lone run's pose of that stage, or of the last one before it.
        idx = stage_steps(joined.stages, a.stages)
        assert torch.equal(joined.R_iters[:, r], a.R_iters[idx, 0]) and torch.equal(joined.t_iters[:, r], a.t_iters[idx, 0])
        assert int(joined.n_hypotheses[r]) == int(a.n_hypotheses[0])


@pytest.mark.parametrize("exact", [True, False])
def test_one_box_at_a_time_gives_each_box_its_lone_pose(scene, exact):
    _, _, img, boxes, ids = scene
    B = boxes.shape[0]
    x, K = img.expand(B, -1, -1, -1), KC[None].expand(B, 3, 3)
    alone = [cascade_of(scene, 0)(img, KC[None], boxes[i:i + 1], ids[i:i + 1], exact_boxes=exact) for i in range(B)]
    joined = cascade_of(scene, 1)(x, K, boxes, ids, exact_boxes=exact)
    assert joined.R.shape == (B, 3, 3) and joined.R_iters.shape[1] == B
    # The housing has turns, the pulley spins: the joined stages are every batch's, in the cascade's order.
    assert joined.stages == [n for n in cascade_of(scene, 0).stage_names() if any(n in a.stages for a in alone)]
    assert "turns" in joined.stages and "spins" in joined.stages
    assert_rows_equal(joined, list(range(B)), alone)
    assert torch.equal(joined.score, joined.verification.score)
    assert len(joined.stage_s) == len(joined.stages) and all(s >= 0 for s in joined.stage_s)


def test_look_again_in_batches_as_each_box_alone(scene):
    # The identity's path: a run without second looks, then look_again over every box (PoseEstimator.estimate).
    _, _, img, boxes, ids = scene
    B = boxes.shape[0]
    x, K = img.expand(B, -1, -1, -1), KC[None].expand(B, 3, 3)
    alone = [cascade_of(scene, 0)(img, KC[None], boxes[i:i + 1], ids[i:i + 1]) for i in range(B)]
    c = cascade_of(scene, 1)
    first = c(x, K, boxes, ids, second_look=False)
    again = c.look_again(first, x, K, boxes, ids, False)
    assert_rows_equal(again, list(range(B)), alone)
    assert torch.equal(again.score, again.verification.score)


def test_coarse_scores_in_batches_as_each_box_alone(scene):
    _, _, img, boxes, ids = scene
    B = boxes.shape[0]
    alone = torch.cat([cascade_of(scene, 0).coarse_scores(img, KC[None], boxes[i:i + 1], ids[i:i + 1]) for i in range(B)])
    joined = cascade_of(scene, 2).coarse_scores(img.expand(B, -1, -1, -1), KC[None].expand(B, 3, 3), boxes, ids)
    # Boxes 0 and 1 share a batch, so they are compared with a tolerance (a batched product rounds by its batch);
    # box 2 is a batch of its own.
    assert joined.shape == (B,)
    torch.testing.assert_close(joined, alone, atol=0.02, rtol=0.0)
    assert torch.equal(joined[2], alone[2])


def fake(n: int, names: list[str], value: float = 0.5) -> CascadeResult:
    v = Verification(*(torch.full((n,), value) for _ in dataclasses.fields(Verification)))
    T = len(names)
    R_iters = torch.eye(3).repeat(T, n, 1, 1) * torch.arange(1.0, T + 1)[:, None, None, None]
    return CascadeResult(torch.eye(3).repeat(n, 1, 1), torch.full((n, 3), value), v.score, v, R_iters, torch.zeros(T, n, 3),
                         list(names), [1.0] * T, torch.full((n,), 3, dtype=torch.long))


def test_concat_results_maps_a_skipped_stage_to_the_last_one_before_it():
    a = fake(2, ["template", "turns", "fine"], 0.25)
    b = fake(1, ["template", "fine"], 0.75)
    r = concat_results([a, b], ["template", "turns", "fine"])
    assert r.R.shape == (3, 3, 3) and r.stages == ["template", "turns", "fine"]
    torch.testing.assert_close(r.score, torch.tensor([0.25, 0.25, 0.75]))
    # b had no turns: its "turns" pose is its template's (scaled 1), its "fine" pose its second (scaled 2).
    torch.testing.assert_close(r.R_iters[:, 2, 0, 0], torch.tensor([1.0, 1.0, 2.0]))
    torch.testing.assert_close(r.R_iters[:, 0, 0, 0], torch.tensor([1.0, 2.0, 3.0]))
    assert r.stage_s == [2.0, 1.0, 2.0] and r.n_hypotheses.tolist() == [3, 3, 3]
    sel = select_results(r, torch.tensor([2]))
    assert sel.R.shape == (1, 3, 3) and float(sel.score) == 0.75 and sel.stage_s == r.stage_s and sel.stage_s is not r.stage_s


def test_concat_results_refuses_stages_out_of_order_or_missing():
    a = fake(1, ["template", "turns", "fine"])
    with pytest.raises(Exception, match="not among"):
        concat_results([a], ["template", "fine"])
    with pytest.raises(Exception, match="not among"):
        concat_results([a], ["template", "fine", "turns"])
    with pytest.raises(Exception, match="no results"):
        concat_results([], ["template"])


def test_max_boxes_is_checked():
    with pytest.raises(Exception, match="max_boxes"):
        CascadeSettings(max_boxes=-1)
    assert CascadeSettings().max_boxes == 8


def test_a_stage_name_that_comes_twice_is_matched_by_its_order():
    # A fine crop of the coarse crop's size records edge_align@96 twice (conf/device_accuracy_tiny.yaml).
    from kspecpose.coarse.second_look import add_stage_times

    names = ["template", "edge_align@96", "turns", "edge_align@96"]
    assert stage_steps(names, ["template", "edge_align@96", "edge_align@96"]) == [0, 1, 1, 2]
    s = [0.0] * 4
    add_stage_times(names, s, ["template", "edge_align@96", "edge_align@96"], [1.0, 2.0, 4.0])
    assert s == [1.0, 2.0, 0.0, 4.0]
    r = concat_results([fake(1, names), fake(2, ["template", "edge_align@96", "edge_align@96"])], names)
    assert r.stages == names and r.R_iters.shape[:2] == (4, 3)
    # The second part's last stage is its fine crop (scaled 3), not its coarse one (scaled 2).
    torch.testing.assert_close(r.R_iters[:, 1, 0, 0], torch.tensor([1.0, 2.0, 2.0, 3.0]))
