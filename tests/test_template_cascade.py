"""The training-free cascade recovers known poses, verifies them, and fails loudly or scores low on bad input."""

import dataclasses
import math

import pytest
import torch
import trimesh
from conftest import bracket_model, random_rotations

from kspecpose.coarse import CascadeSettings, PoseVerifier, TemplateCascade, TemplateMatcher, TemplateSettings, VerifySettings, pose_nms
from kspecpose.coarse.clean_renders import shade_depth
from kspecpose.metrics import add, add_s, rotation_error_deg
from kspecpose.geometry import symmetry_transforms
from kspecpose.objects import ObjectModel, builtin, near_symmetries
from kspecpose.pipeline import PoseEstimator, PoseEstimatorInputError
from kspecpose.render import Renderer

H = W = 256
F = 600.0
K = torch.tensor([[F, 0.0, 127.5], [0.0, F, 127.5], [0.0, 0.0, 1.0]])
# A coarse grid keeps the test fast; the cascade's alignment and spins make up for it.
TEMPLATES = TemplateSettings(32, 24, template_size=96, n_points=64)
CASCADE = CascadeSettings(n_templates=20, n_hypotheses=4, n_keep=2, spin_step_deg=30.0, coarse_crop=96, crop_sizes=(160, 256),
                          retry_below=0.0)  # the wider look is tested on its own


def scene(model, R: torch.Tensor, side_px: float = 100.0):
    """One grey Lambertian render of ``model`` about ``side_px`` large, and its tight box."""
    z = F * model.diameter / side_px
    t = torch.tensor([[6.0, -4.0, z]]) - R @ torch.as_tensor(model.center).float()
    out = Renderer(H, W).render([model], [model.obj_id], R, t, K[None])
    vv, uu = torch.nonzero(out.mask[0, 0], as_tuple=True)
    box = torch.tensor([[uu.min() - 0.5, vv.min() - 0.5, uu.max() + 0.5, vv.max() + 0.5]])
    return shade_depth(out.depth, K[None]).expand(1, 3, H, W).clone(), box, t


@pytest.fixture(scope="module")
def parts(tmp_path_factory):
    models = {m.obj_id: m for m in (builtin("housing"), builtin("pulley_with_screw"))}
    matcher = TemplateMatcher(models, TEMPLATES, cache_dir=tmp_path_factory.mktemp("templates"))
    return models, TemplateCascade(models, matcher, CASCADE)


@pytest.mark.parametrize("name", ["housing", "pulley_with_screw"])
def test_recovers_known_poses(parts, name):
    """Rendered at known poses, the template path must find them: ADD-S < 0.1 d, depth within 2 % and the turning
    axis within 15 deg (the spin about it is what a hidden set screw cannot decide; see the twin test below)."""
    models, cascade = parts
    model = next(m for m in models.values() if m.name == name)
    R_gt = random_rotations(3, torch.Generator().manual_seed(7)).float()
    pts = model.sample_points(400)
    for i in range(3):
        img, box, t_gt = scene(model, R_gt[i : i + 1])
        res = cascade(img, K[None], box, torch.tensor([model.obj_id]))
        adds = float(add_s(res.R, res.t, R_gt[i : i + 1], t_gt, pts)) / model.diameter
        depth_err = abs(float(res.t[0, 2] - t_gt[0, 2])) / float(t_gt[0, 2])
        axis_err = math.degrees(math.acos(min(1.0, abs(float(res.R[0, :, 2] @ R_gt[i, :, 2])))))
        assert adds < 0.1 and depth_err < 0.02 and axis_err < 15.0, f"{name} pose {i}: ADD-S {adds:.3f} d, depth {depth_err:.3%}, axis {axis_err:.1f} deg"
        assert 0.0 <= float(res.score[0]) <= 1.0 and math.isfinite(float(res.score[0]))
        assert res.R_iters.shape[0] == len(res.stages) and res.stages[0] == "template"


def test_verification_prefers_the_true_pose_to_its_near_symmetric_twin(parts):
    """The screw head decides: the pose spun 90 deg about the pulley's axis must score below the true one."""
    models, cascade = parts
    model = next(m for m in models.values() if m.name == "pulley_with_screw")
    R_gt = torch.tensor([[[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]])  # axis across the view
    img, box, t_gt = scene(model, R_gt, 140.0)
    ver = cascade.verifier
    view = ver.view(img, K[None], box)
    axis, offset = cascade.near_axis(model.obj_id)
    from kspecpose.coarse import spin_poses

    Rs, ts = spin_poses(R_gt, t_gt, axis, offset, torch.tensor([0.0, math.pi / 2, math.pi, 3 * math.pi / 2]))
    v = ver(view, torch.zeros(4, dtype=torch.long), torch.full((4,), model.obj_id), Rs[0], ts[0])
    assert int(v.raw.argmax()) == 0
    assert float(v.score[0]) > 0.5


def test_a_pose_outside_the_working_range_verifies_zero(parts):
    models, cascade = parts
    model = next(m for m in models.values() if m.name == "housing")
    R_gt = random_rotations(1, torch.Generator().manual_seed(3)).float()
    img, box, t_gt = scene(model, R_gt)
    z = float(t_gt[0, 2])
    inside = PoseVerifier(models, dataclasses.replace(cascade.verifier.settings, working_range=[0.5 * z, 2.0 * z]))
    outside = PoseVerifier(models, dataclasses.replace(cascade.verifier.settings, working_range=(0.2 * z, 0.9 * z)))
    assert inside.settings.working_range == (0.5 * z, 2.0 * z)  # a config list becomes the frozen tuple
    args = (torch.zeros(1, dtype=torch.long), torch.tensor([model.obj_id]), R_gt, t_gt)
    plain = PoseVerifier(models, dataclasses.replace(cascade.verifier.settings, working_range=None))
    base = plain(plain.view(img, K[None], box), *args)
    got_in = inside(inside.view(img, K[None], box), *args)
    got_out = outside(outside.view(img, K[None], box), *args)
    assert float(base.score[0]) > 0.5
    torch.testing.assert_close(got_in.raw, base.raw, atol=1e-5, rtol=0.0)
    assert float(got_out.raw[0]) == 0.0 and float(got_out.score[0]) == 0.0
    # The terms are kept as measured: only the verdict knows the range.
    torch.testing.assert_close(got_out.forward, base.forward, atol=1e-5, rtol=0.0)


def test_an_exact_box_disfavours_a_pose_that_falls_short_of_it(parts):
    """A pose 8 % farther draws a smaller outline than the exact box: the box term lowers it, not the true pose."""
    models, cascade = parts
    model = next(m for m in models.values() if m.name == "housing")
    R_gt = random_rotations(1, torch.Generator().manual_seed(5)).float()
    img, box, t_gt = scene(model, R_gt)
    R2, t2 = torch.cat([R_gt, R_gt]), torch.cat([t_gt, t_gt * 1.08])
    args = (torch.zeros(2, dtype=torch.long), torch.full((2,), model.obj_id), R2, t2)
    ver = PoseVerifier(models, dataclasses.replace(cascade.verifier.settings, box_tolerance=0.05, found_box_tolerance=0.0))
    exact = ver(ver.view(img, K[None], box, exact=True), *args)
    found = ver(ver.view(img, K[None], box), *args)
    # The true outline fills its box: the term is 1 there, and a found box (no term) scores the same.
    torch.testing.assert_close(exact.raw[0], found.raw[0], atol=1e-6, rtol=0.0)
    assert float(exact.raw[1]) < 0.8 * float(found.raw[1])
    assert float(exact.raw[0]) > float(exact.raw[1])


def test_box_term_is_one_sided_and_finite():
    from kspecpose.coarse.verify import box_term

    m = torch.zeros(3, 40, 40, dtype=torch.bool)
    m[0, 10:30, 10:30] = True  # fills the box
    m[1, 14:26, 14:26] = True  # 4 px short on every side
    box = torch.tensor([[9.5, 9.5, 29.5, 29.5]]).expand(3, 4)  # m[2] is empty
    got = box_term(m, box, torch.full((3,), 0.1))
    torch.testing.assert_close(got, torch.tensor([1.0, math.exp(-4 * 3 / 2.0), 1.0]), atol=1e-5, rtol=0.0)
    # Larger than its box (occluded or truncated parts): no cost; tolerance 0: no term.
    assert float(box_term(m[:1], torch.tensor([[14.0, 14.0, 26.0, 26.0]]), torch.tensor([0.1]))) == 1.0
    assert float(box_term(m[1:2], box[:1], torch.tensor([0.0]))) == 1.0


@pytest.mark.parametrize("bad", [{"box_tolerance": -0.1}, {"found_box_tolerance": -1.0}])
def test_box_tolerances_are_checked(bad):
    with pytest.raises(Exception, match="box_tolerance"):
        VerifySettings(**bad)


@pytest.mark.parametrize("bad", [(300.0,), (500.0, 200.0), (0.0, 100.0), (float("nan"), 100.0), ("near", "far")])
def test_working_range_is_checked(bad):
    with pytest.raises(Exception, match="working_range"):
        VerifySettings(working_range=bad)


def test_near_symmetries_of_builtins():
    ns = near_symmetries(builtin("shaft"))
    assert ns and abs(ns[0].axis[2]) > 0.99 and not ns[0].exact
    assert 0.0 < ns[0].deviation_mm < 0.15 * builtin("shaft").diameter


def test_pose_nms_keeps_one_of_each_symmetric_pair():
    R = random_rotations(30, torch.Generator().manual_seed(1)).float()
    sym = builtin("housing").symmetries
    keep = pose_nms(R, torch.linspace(1, 0, 30), sym, 20.0, 30)
    sR, _ = symmetry_transforms(sym, 5.0)
    for a in keep.tolist():
        for b in keep.tolist():
            if a < b:
                eq = R[b] @ sR
                assert float(rotation_error_deg(R[a].expand_as(eq), eq).min()) >= 20.0


def test_pose_nms_leaves_out_what_was_taken_and_its_symmetric_twins():
    """taken: rotations already tried suppress their neighbourhood and their symmetric equivalents, and are never
    returned; what is left is what the suppression without them keeps after them."""
    R = random_rotations(30, torch.Generator().manual_seed(2)).float()
    sym = builtin("housing").symmetries
    scores = torch.linspace(1, 0, 30)
    plain = pose_nms(R, scores, sym, 20.0, 30)
    taken = R[plain[:3]]
    new = pose_nms(R, scores, sym, 20.0, 30, taken=taken)
    assert set(new.tolist()).isdisjoint(plain[:3].tolist())
    assert new.tolist() == plain[3:].tolist()
    sR, _ = symmetry_transforms(sym, 5.0)
    twin = taken[:1] @ sR[-1:]  # a symmetric equivalent of a taken rotation is the same hypothesis
    assert pose_nms(twin, torch.ones(1), sym, 20.0, 5, taken=taken).numel() == 0
    assert torch.equal(pose_nms(R, scores, sym, 20.0, 30, taken=torch.zeros(0, 3, 3)), plain)
    # A narrower radius around what was taken lets its farther neighbours back in, never the taken ones themselves.
    near = pose_nms(R, scores, sym, 20.0, 30, taken=taken, taken_deg=1.0)
    assert set(near.tolist()).isdisjoint(plain[:3].tolist()) and len(near) >= len(new)
    with pytest.raises(Exception, match="retry_taken_deg"):
        CascadeSettings(retry_taken_deg=-1.0)


def test_estimator_scores_every_pose_and_rejects_bad_boxes(parts):
    models, cascade = parts
    est = PoseEstimator(models, rough=cascade)
    model = next(m for m in models.values() if m.name == "housing")
    img, box, t_gt = scene(model, torch.eye(3)[None])
    image = (img[0].permute(1, 2, 0) * 255).round().to(torch.uint8).numpy()
    good = est.estimate(image, K, boxes=box, obj_ids=[model.obj_id])[0]
    assert good.score > 0.5 and good.detection_score == 1.0
    # A box far from the part: whatever pose comes out, the verification must not call it confident.
    off = est.estimate(image, K, boxes=[[2.0, 2.0, 40.0, 40.0]], obj_ids=[model.obj_id])[0]
    assert off.score < good.score and off.score < 0.5
    with pytest.raises(PoseEstimatorInputError, match="all black"):
        est.estimate(image * 0, K, boxes=box, obj_ids=[model.obj_id])


def test_verifier_scores_zero_without_edges_and_for_non_finite_poses():
    sphere = ObjectModel.from_trimesh(trimesh.creation.icosphere(subdivisions=3, radius=10.0), obj_id=3)
    v = PoseVerifier({3: sphere}, VerifySettings(crop_size=64))
    view = v.view(torch.zeros(2, 3, 64, 64), K[None].expand(2, 3, 3), torch.tensor([[10.0, 10.0, 50.0, 50.0]] * 2))
    R = torch.eye(3).expand(2, 3, 3).clone()
    t = torch.tensor([[0.0, 0.0, 300.0], [float("nan"), 0.0, 300.0]])
    out = v(view, torch.tensor([0, 1]), torch.tensor([3, 3]), R, t)
    assert torch.isfinite(out.score).all() and (out.raw < 1e-3).all() and (out.score < 0.1).all()


class _Worsen:
    """A refiner that moves every pose 15 mm sideways: the guard must hand back the pose it was given."""

    def __call__(self, image, K, obj_ids, R, t):
        from types import SimpleNamespace

        return SimpleNamespace(R=R, t=t + torch.tensor([15.0, 0.0, 0.0]))


def test_guard_drops_a_refinement_that_verifies_worse(parts):
    models, cascade = parts
    model = next(m for m in models.values() if m.name == "housing")
    img, box, t_gt = scene(model, torch.eye(3)[None])
    image = (img[0].permute(1, 2, 0) * 255).round().to(torch.uint8).numpy()
    plain = PoseEstimator(models, rough=cascade).estimate(image, K, boxes=box, obj_ids=[model.obj_id])[0]
    guarded = PoseEstimator(models, rough=cascade, edge_refiner=_Worsen()).estimate(image, K, boxes=box, obj_ids=[model.obj_id])[0]
    unguarded = PoseEstimator(models, rough=cascade, edge_refiner=_Worsen(), guard=False).estimate(image, K, boxes=box, obj_ids=[model.obj_id])[0]
    torch.testing.assert_close(guarded.t, plain.t)
    assert float((unguarded.t - plain.t).norm()) > 14.0 and unguarded.score < guarded.score
    assert guarded.t_iters.shape[0] == plain.t_iters.shape[0] + 1  # the rejected step is still reported


@pytest.mark.parametrize("box", [[100.0, 100.0, 105.0, 105.0], [-300.0, -300.0, 20.0, 20.0], [240.0, 240.0, 500.0, 500.0]])
def test_tiny_or_outside_boxes_give_a_finite_pose_with_a_low_score(parts, box):
    """A 5-px box, a box mostly off the image, a box on an empty corner: never NaN, never confident."""
    models, cascade = parts
    model = next(m for m in models.values() if m.name == "housing")
    img, _, _ = scene(model, torch.eye(3)[None])
    image = (img[0].permute(1, 2, 0) * 255).round().to(torch.uint8).numpy()
    p = PoseEstimator(models, rough=cascade).estimate(image, K, boxes=[box], obj_ids=[model.obj_id])[0]
    assert torch.isfinite(p.R).all() and torch.isfinite(p.t).all() and float(p.t[2]) > 0
    assert p.score < 0.3


def test_duel_picks_the_spin_that_shows_the_screw(parts):
    """On the edges where two spins differ, the spin whose screw head the image shows beats the others."""
    from kspecpose.coarse import spin_poses
    from kspecpose.coarse.duel import duel_scores

    models, cascade = parts
    model = next(m for m in models.values() if m.name == "pulley_with_screw")
    R_gt = torch.tensor([[[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]])
    img, box, t_gt = scene(model, R_gt, 140.0)
    view = cascade.verifier.view(img, K[None], box)
    axis, offset = cascade.near_axis(model.obj_id)
    Rs, ts = spin_poses(R_gt, t_gt, axis, offset, torch.tensor([0.0, math.pi / 2, math.pi, 3 * math.pi / 2]))
    d = duel_scores(cascade.verifier, view, torch.zeros(4, dtype=torch.long), torch.full((4,), model.obj_id), Rs[0], ts[0])
    assert int(d.argmax()) == 0 and float(d[0]) > 0.0 and torch.isfinite(d).all()
    # Hypotheses of other boxes never meet: one per box scores 0.
    two = cascade.verifier.view(img.expand(2, -1, -1, -1), K[None].expand(2, 3, 3), box.expand(2, 4))
    alone = duel_scores(cascade.verifier, two, torch.tensor([0, 1]), torch.full((2,), model.obj_id), Rs[0, :2], ts[0, :2])
    assert alone.abs().max() == 0.0
    with pytest.raises(Exception, match="box indices"):
        duel_scores(cascade.verifier, view, torch.zeros(3, dtype=torch.long), torch.full((4,), model.obj_id), Rs[0], ts[0])


def test_fine_guard_and_duel_settings_keep_the_cascade_accurate(parts):
    """With the duel, the fine guard or the verified template ranking on or off, the cascade still recovers a clean
    render (the settings are live)."""
    models, _ = parts
    model = next(m for m in models.values() if m.name == "housing")
    R_gt = random_rotations(1, torch.Generator().manual_seed(11)).float()
    img, box, t_gt = scene(model, R_gt)
    pts = model.sample_points(400)
    for extra in ({"duel_top": 0, "fine_guard": False}, {"duel_top": 4, "fine_guard": True}, {"verify_templates": True}):
        settings = CascadeSettings(**{**CASCADE.__dict__, **extra})
        cascade = TemplateCascade(models, parts[1].matcher, settings)
        res = cascade(img, K[None], box, torch.tensor([model.obj_id]))
        assert float(add_s(res.R, res.t, R_gt, t_gt, pts)) / model.diameter < 0.1, extra
    with pytest.raises(Exception, match="duel_top"):
        CascadeSettings(duel_top=-1)



def test_look_alike_turns_of_a_part_with_no_symmetry(tmp_path):
    """A part with no symmetry but a near half-turn look-alike (the L-bracket) gets that turn of each kept hypothesis
    as a stage of its own; the verification tells the truth from its turned look-alike once both are aligned; and
    ``turn_orders=()`` removes the stage."""
    from kspecpose.coarse import spin_poses

    model = bracket_model(obj_id=9)
    models = {model.obj_id: model}
    matcher = TemplateMatcher(models, TEMPLATES, cache_dir=tmp_path)
    cascade = TemplateCascade(models, matcher, CASCADE)
    turns = cascade.near_turns(model.obj_id)
    assert len(turns) == 1 and turns[0][2].tolist() == pytest.approx([math.pi])
    axis, offset, angles = turns[0]
    ids = torch.tensor([model.obj_id])
    R_gt = random_rotations(3, torch.Generator().manual_seed(5)).float()
    for i in range(3):
        img, box, t_gt = scene(model, R_gt[i : i + 1])
        Rs, ts = spin_poses(R_gt[i : i + 1], t_gt, axis, offset, angles)
        assert float(rotation_error_deg(Rs[0], R_gt[i : i + 1])) > 170.0
        R2, t2, owner = torch.cat([R_gt[i : i + 1], Rs[0]]), torch.cat([t_gt, ts[0]]), torch.zeros(2, dtype=torch.long)
        R2, t2 = cascade._align(cascade.coarse, img, K[None], box, ids, R2, t2, owner, limit=False)
        v = cascade.verifier(cascade.verifier.view(img, K[None], box), owner, ids.expand(2), R2, t2)
        assert float(v.raw[0]) > float(v.raw[1]), f"pose {i}: truth {float(v.raw[0]):.3f}, look-alike {float(v.raw[1]):.3f}"
        res = cascade(img, K[None], box, ids, exact_boxes=True)  # exact boxes: no second search to count below
        assert "turns" in res.stages and res.R_iters.shape[0] == len(res.stages)
    plain = TemplateCascade(models, matcher, CascadeSettings(**{**CASCADE.__dict__, "turn_orders": ()}))
    assert plain.near_turns(model.obj_id) == []
    res0 = plain(img, K[None], box, ids, exact_boxes=True)
    assert "turns" not in res0.stages
    # The turns are hypotheses verified on top of the others: n_keep of them for this box.
    assert int(res.n_hypotheses[0]) == int(res0.n_hypotheses[0]) + CASCADE.n_keep


def test_doubtful_answers_are_searched_again_from_their_own_box(parts):
    """rebox_below: an answer scored below the cut is searched for again from the box of its projection, and the
    better-verified answer is kept; exact boxes and a cut of 0 never do."""
    import dataclasses

    models, cascade = parts
    model = models[2]
    R_gt = random_rotations(1, torch.Generator().manual_seed(11)).float()
    img, box, t_gt = scene(model, R_gt)
    side = float((box[0, 2:] - box[0, :2]).max())
    off = box + torch.tensor([[0.12, -0.08, 0.2, -0.02]]) * side  # a detector's box: off-centre and too wide
    ids = torch.tensor([model.obj_id])
    always = TemplateCascade(models, cascade.matcher, dataclasses.replace(CASCADE, rebox_below=1.01))
    never = TemplateCascade(models, cascade.matcher, dataclasses.replace(CASCADE, rebox_below=0.0))
    once, twice = never(img, K[None], off, ids), always(img, K[None], off, ids)
    assert int(twice.n_hypotheses[0]) > int(once.n_hypotheses[0])
    assert float(twice.score[0]) >= float(once.score[0]) - 1e-6
    assert torch.isfinite(twice.R).all() and torch.isfinite(twice.t).all() and twice.R_iters.shape == once.R_iters.shape
    assert torch.allclose(twice.verification.score, twice.score)
    # The answer's box is the part's box: within a few px of the tight box when the pose is right.
    if float(add_s(twice.R, twice.t, R_gt, t_gt, model.sample_points(300))) < 0.05 * model.diameter:
        ab = always.answer_boxes(twice.R, twice.t, K[None], ids, H, W)
        assert float((ab - box).abs().max()) < 0.05 * side
    exact = always(img, K[None], box, ids, exact_boxes=True)
    assert int(exact.n_hypotheses[0]) == int(never(img, K[None], box, ids, exact_boxes=True).n_hypotheses[0])
    # A pose behind the camera has no box of its own: the fallback box is used.
    fb = always.answer_boxes(torch.eye(3)[None], torch.tensor([[0.0, 0.0, -50.0]]), K[None], ids, H, W, fallback=box)
    assert torch.equal(fb, box)


def test_second_look_of_a_box_whose_part_skips_a_stage(parts):
    """Only the pulley's box is searched again: its part has no look-alike turns, so the second run has fewer stages
    than the first (the housing's 'turns'); each stage still gets a pose, and the answer is verified in its own box."""
    import dataclasses

    models, cascade = parts
    R = random_rotations(2, torch.Generator().manual_seed(13)).float()
    (img_h, box_h, _), (img_p, box_p, _) = scene(models[2], R[:1]), scene(models[5], R[1:])
    img, box, ids = torch.cat([img_h, img_p]), torch.cat([box_h, box_p]), torch.tensor([2, 5])
    KK = K[None].expand(2, 3, 3)
    res = cascade(img, KK, box, ids, second_look=False)
    assert "turns" in res.stages
    res.score[0] = 1.0  # the housing's answer is sure; the pulley's is not
    res.score[1] = 0.0
    res.verification.score[:] = res.score
    R_before = res.R.clone()
    looked = TemplateCascade(models, cascade.matcher, dataclasses.replace(CASCADE, rebox_below=0.5)).second_look(res, img, KK, box, ids)
    assert torch.equal(looked.R[0], R_before[0])
    assert looked.R_iters.shape[0] == len(looked.stages) and torch.isfinite(looked.R_iters).all()
    if not torch.equal(looked.R[1], R_before[1]):  # taken: its score is the verification in the given box's view
        view = cascade.verifier.view(img[1:], KK[1:], box[1:])
        again = cascade.verifier(view, torch.arange(1), ids[1:], looked.R[1:], looked.t[1:])
        assert abs(float(again.score[0]) - float(looked.score[1])) < 1e-4


def test_unsearched_hypotheses_join_a_detector_box_and_not_an_exact_one(parts):
    """unsearched_hypotheses: a detector's box also gets the hypotheses of the templates placed in it as given, verified
    beside the searched ones (more are verified, and the answer is still right); an exact box has no
    search, so none are added; a negative count is refused."""
    import dataclasses

    models, cascade = parts
    model = models[2]
    R_gt = random_rotations(1, torch.Generator().manual_seed(17)).float()
    img, box, t_gt = scene(model, R_gt)
    side = float((box[0, 2:] - box[0, :2]).max())
    off = box + torch.tensor([[0.05, -0.04, 0.08, 0.02]]) * side
    ids = torch.tensor([model.obj_id])
    plain = TemplateCascade(models, cascade.matcher, dataclasses.replace(CASCADE, rebox_below=0.0, unsearched_hypotheses=0))
    both = TemplateCascade(models, cascade.matcher, dataclasses.replace(CASCADE, rebox_below=0.0, unsearched_hypotheses=3))
    a, b = plain(img, K[None], off, ids), both(img, K[None], off, ids)
    assert int(b.n_hypotheses[0]) > int(a.n_hypotheses[0])
    assert float(add_s(b.R, b.t, R_gt, t_gt, model.sample_points(300))) < 0.1 * model.diameter
    assert 0.0 <= float(b.score[0]) <= 1.0 and torch.isfinite(b.t).all()
    assert b.R_iters.shape == a.R_iters.shape and b.stages == a.stages
    ea, eb = plain(img, K[None], box, ids, exact_boxes=True), both(img, K[None], box, ids, exact_boxes=True)
    assert int(ea.n_hypotheses[0]) == int(eb.n_hypotheses[0]) and torch.equal(ea.R, eb.R)
    with pytest.raises(Exception, match="unsearched_hypotheses"):
        CascadeSettings(unsearched_hypotheses=-1)


def test_doubtful_answers_are_searched_again_with_a_wider_hypothesis_set(parts):
    """retry_below: an answer scored below the cut is searched for again in the same box with more template matches
    and hypotheses that the first run did not try; the better-verified answer is kept, so the score never falls.
    It applies to exact boxes too, a cut of 0 never retries, and bad settings are refused by name."""
    models, cascade = parts
    R_gt = random_rotations(2, torch.Generator().manual_seed(23)).float()
    imgs, boxes, ts, ids = [], [], [], []
    for i, oid in enumerate((2, 5)):
        img, box, t = scene(models[oid], R_gt[i : i + 1])
        imgs.append(img), boxes.append(box), ts.append(t), ids.append(oid)
    img, box, t_gt, ids = torch.cat(imgs), torch.cat(boxes), torch.cat(ts), torch.tensor(ids)
    Kb = K[None].expand(2, 3, 3)
    never = TemplateCascade(models, cascade.matcher, dataclasses.replace(CASCADE, retry_below=0.0))
    always = TemplateCascade(models, cascade.matcher, dataclasses.replace(CASCADE, retry_below=1.0, retry_templates=30,
                                                                          retry_hypotheses=6))
    once, twice = never(img, Kb, box, ids, exact_boxes=True), always(img, Kb, box, ids, exact_boxes=True)
    assert bool((twice.n_hypotheses > once.n_hypotheses).all())
    assert bool((twice.score >= once.score - 1e-6).all())
    assert torch.allclose(twice.verification.score, twice.score)
    assert twice.R_iters.shape == once.R_iters.shape and twice.stages == once.stages
    for i, oid in enumerate(ids.tolist()):
        m = models[oid]
        assert float(add_s(twice.R[i : i + 1], twice.t[i : i + 1], R_gt[i : i + 1], t_gt[i : i + 1], m.sample_points(300))) < 0.1 * m.diameter
    # A detector's box: after the second look, the same retry.
    side = float((box[0, 2:] - box[0, :2]).max())
    off = box[:1] + torch.tensor([[0.05, -0.04, 0.08, 0.02]]) * side
    d1, d2 = never(img[:1], Kb[:1], off, ids[:1]), always(img[:1], Kb[:1], off, ids[:1])
    assert int(d2.n_hypotheses[0]) > int(d1.n_hypotheses[0]) and float(d2.score[0]) >= float(d1.score[0]) - 1e-6
    with pytest.raises(Exception, match="retry_below"):
        CascadeSettings(retry_below=1.5)
    with pytest.raises(Exception, match="retry_hypotheses"):
        CascadeSettings(retry_hypotheses=0)
    with pytest.raises(Exception, match="retry_margin"):
        CascadeSettings(retry_margin=-0.1)


def test_the_wider_look_stops_after_its_coarse_stage_where_nothing_new_comes_near(parts):
    """retry_margin: a box whose new hypotheses all score well below its answer after the coarse stage is not taken
    further (its answer stays as it was), while the other box of the batch is retried to the end and verified in its
    own view; the coarse stage's hypotheses of both are counted."""
    from kspecpose.coarse.second_look import wider_look

    models, cascade = parts
    R_gt = random_rotations(2, torch.Generator().manual_seed(29)).float()
    (img_h, box_h, _), (img_p, box_p, _) = scene(models[2], R_gt[:1]), scene(models[5], R_gt[1:])
    img, box, ids = torch.cat([img_h, img_p]), torch.cat([box_h, box_p]), torch.tensor([2, 5])
    Kb = K[None].expand(2, 3, 3)
    retry = TemplateCascade(models, cascade.matcher, dataclasses.replace(CASCADE, retry_below=1.0, retry_templates=30,
                                                                         retry_hypotheses=3, retry_margin=0.0))
    res = retry(img, Kb, box, ids, exact_boxes=True, second_look=False)
    res.score[0] = 0.999  # nothing new can come within 0 of this after its coarse stage
    res.score[1] = 0.0  # and anything does here
    res.verification.score[:] = res.score
    R_before, n_before = res.R.clone(), res.n_hypotheses.clone()
    out = wider_look(retry, res, img, Kb, box, ids, exact_boxes=True)
    assert torch.equal(out.R[0], R_before[0]) and float(out.score[0]) == pytest.approx(0.999)
    assert bool((out.n_hypotheses > n_before).all())
    assert out.R_iters.shape[:2] == (len(out.stages), 2) and torch.isfinite(out.R_iters).all()
    view = retry.verifier.view(img[1:], Kb[1:], box[1:])
    again = retry.verifier(view, torch.arange(1), ids[1:], out.R[1:], out.t[1:])
    assert abs(float(again.score[0]) - float(out.score[1])) < 1e-4


def test_a_mesh_whose_origin_lies_far_from_the_part(tmp_path, monkeypatch):
    """CAD in assembly coordinates: the L-bracket with its origin 300 mm away is posed as well as the centred one
    (internally re-centred), and the poses come back in the mesh's own frame."""
    monkeypatch.setenv("KSPECPOSE_CACHE_DIR", str(tmp_path / "cache"))
    centred = bracket_model(obj_id=9)
    mesh = centred.mesh.copy()
    mesh.apply_translation([300.0, -120.0, 40.0])
    far = ObjectModel.from_trimesh(mesh, obj_id=9, name="bracket_far")
    settings = {"templates": dataclasses.asdict(TEMPLATES), "cascade": dataclasses.asdict(CASCADE)}
    est = PoseEstimator({9: far}, rough="template", template=settings, device="cpu")
    ref = PoseEstimator({9: centred}, rough="template", template=settings, device="cpu")
    assert est.objects[9] is far and est.stage_objects[9].center.tolist() == pytest.approx([0.0, 0.0, 0.0], abs=1e-6)
    assert ref.stage_objects[9] is centred
    shift = torch.as_tensor(far.center - centred.center, dtype=torch.float32)
    R_gt = random_rotations(2, torch.Generator().manual_seed(5)).float()
    errs = []
    for i in range(2):
        img, box, t_gt = scene(far, R_gt[i : i + 1])
        assert float(t_gt[0].norm()) > 250.0  # the origin's place, far from the part's
        p = est.estimate(img[0], K, boxes=box, obj_ids=[9], exact_boxes=True)[0]
        q = ref.estimate(img[0], K, boxes=box, obj_ids=[9], exact_boxes=True)[0]
        # The same answer as the centred mesh's, in the far mesh's frame: x_far = x_centred + shift.
        assert float(rotation_error_deg(p.R[None], q.R[None])) < 1.0
        assert torch.allclose(p.t, q.t - q.R @ shift, atol=1.0), (p.t, q.t - q.R @ shift)
        assert torch.allclose(p.t_iters[-1], p.t, atol=1e-3) and abs(p.score - q.score) < 0.02
        errs.append(float(add(p.R[None], p.t[None], R_gt[i : i + 1], t_gt, far.sample_points(300))) / far.diameter)
    # identify's poses are in the same frame as estimate's.
    a, b = est.identify(img[0], K, box, exact_boxes=True).result, ref.identify(img[0], K, box, exact_boxes=True).result
    assert torch.allclose(a.t, b.t - (b.R @ shift[:, None])[..., 0], atol=1.0)
    assert torch.allclose(a.t_iters[-1], a.t, atol=1e-3)
    assert min(errs) < 0.1, errs  # and it is right where the centred mesh is (the other view is the L's half turn)


def test_centred_copy_keeps_the_symmetries_true():
    """A box 100 mm off its origin, with its half turn about the box's own axis: the re-centred copy's symmetry still
    maps the copy onto itself, and a continuous axis's offset moves with the frame."""
    from kspecpose.geometry import symmetry_transforms

    mesh = trimesh.creation.box((10.0, 20.0, 30.0))
    mesh.apply_translation([100.0, 0.0, 5.0])
    m = ObjectModel.from_trimesh(mesh, obj_id=4)
    # The half turn about z through the box's centre (100, 0, 5), in the file's frame.
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = torch.diag(torch.tensor([-1.0, -1.0, 1.0], dtype=torch.float64))
    T[:3, 3] = torch.tensor([200.0, 0.0, 0.0], dtype=torch.float64)
    m.symmetries = {"symmetries_discrete": [T.reshape(-1).tolist()], "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [100.0, 0.0, 0.0]}]}
    c = m.centered()
    Rs, ts = symmetry_transforms({"symmetries_discrete": c.symmetries["symmetries_discrete"]})
    v = torch.as_tensor(c.vertices, dtype=torch.float64)
    for R, t in zip(Rs, ts):
        moved = v @ torch.as_tensor(R, dtype=torch.float64).T + torch.as_tensor(t, dtype=torch.float64)
        d = torch.cdist(moved, v).min(dim=1).values
        assert float(d.max()) < 1e-6
    assert c.symmetries["symmetries_continuous"][0]["offset"] == pytest.approx([0.0, 0.0, -5.0])
    assert m.symmetries["symmetries_continuous"][0]["offset"] == pytest.approx([100.0, 0.0, 0.0])  # the original's untouched
