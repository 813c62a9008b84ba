"""PoseEstimator end to end on a rendered crop, with tiny in-memory stages, and its input validation."""

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import pytest
import torch
import trimesh

from kspecpose.geometry import crop_box_from_pose
from kspecpose.lit import RoughPoseModule
from kspecpose.models import RefineNet, RoughPoseNet
from kspecpose.objects import ObjectModel
from kspecpose.pipeline import PoseEstimate, PoseEstimator, PoseEstimatorInputError, image_to_tensor, intrinsics_to_tensor
from kspecpose.refine import Refiner

K = torch.tensor([[300.0, 0.0, 63.5], [0.0, 300.0, 47.5], [0.0, 0.0, 1.0]])


@dataclass
class _Det:
    boxes: torch.Tensor
    scores: torch.Tensor
    labels: torch.Tensor


class FixedDetector:
    """Stands in for a trained detector: returns the given boxes."""

    def __init__(self, boxes, scores, labels):
        self.out = _Det(boxes, scores, labels)

    def detect(self, images):
        return [self.out for _ in images]


@pytest.fixture(scope="module")
def models():
    m = ObjectModel.from_trimesh(trimesh.creation.cylinder(radius=15.0, height=20.0, sections=24), obj_id=2, name="puck")
    return {2: m}


@pytest.fixture(scope="module")
def estimator(models):
    torch.manual_seed(0)
    rough = RoughPoseModule(RoughPoseNet("resnet18", crop_size=64), objects=models, crop_size=64, crop_pad=1.2)
    refiner = Refiner(RefineNet(width=0.125, pose_hidden=32), models, n_iter=2, crop_size=64)
    box = crop_box_from_pose(torch.tensor([[0.0, 0.0, 250.0]]), K[None], models[2].diameter, pad=1.0)
    det = FixedDetector(box, torch.tensor([0.9]), torch.tensor([2]))
    return PoseEstimator(models, detector=det, rough=rough, refiner=refiner, device="cpu")


def _image():
    rng = np.random.default_rng(0)
    return (rng.random((96, 128, 3)) * 255).astype(np.uint8)


def test_estimate_returns_well_formed_poses(estimator):
    out = estimator.estimate(_image(), K)
    assert len(out) == 1 and isinstance(out[0], PoseEstimate)
    e = out[0]
    assert e.obj_id == 2 and e.R.shape == (3, 3) and e.t.shape == (3,) and e.box.shape == (4,)
    assert torch.allclose(e.R @ e.R.T, torch.eye(3), atol=1e-4) and float(e.t[2]) > 0
    assert e.R_iters.shape == (3, 3, 3) and e.t_iters.shape == (3, 3)  # rough + 2 refiner iterations
    assert torch.isfinite(e.t).all() and 0.0 <= e.score <= 1.0
    js = e.to_json()
    assert len(js["cam_R_m2c"]) == 9 and len(js["cam_t_m2c"]) == 3


def test_external_boxes_replace_the_detector(estimator):
    boxes = torch.tensor([[30.0, 20.0, 90.0, 80.0], [10.0, 10.0, 50.0, 40.0]])
    out = estimator.estimate(torch.from_numpy(_image()).permute(2, 0, 1), K, boxes=boxes, obj_ids=[2, 2])
    assert [e.detection_score for e in out] == [1.0, 1.0]
    assert all(0.0 <= e.score <= 1.0 for e in out)  # the verification score of the pose
    with pytest.raises(PoseEstimatorInputError, match="obj_ids"):
        estimator.estimate(_image(), K, boxes=boxes)
    with pytest.raises(PoseEstimatorInputError, match="unknown object ids"):
        estimator.estimate(_image(), K, boxes=boxes, obj_ids=[2, 9])


def test_observed_crop_refiner_gets_the_boxes(models, estimator):
    # A refiner trained on crops that take in the part's box is given the boxes the poses were found in.
    seen = Refiner(RefineNet(width=0.125, pose_hidden=32).eval(), models, n_iter=1, crop_size=64, crop_box="observed")
    calls = []
    inner = seen.__call__

    class Spy:
        crop_box = "observed"
        n_iter = 1

        def __call__(self, *args, boxes=None, **kw):
            calls.append(boxes)
            return inner(*args, boxes=boxes, **kw)

    boxes = torch.tensor([[30.0, 20.0, 90.0, 80.0]])
    est = PoseEstimator(models, rough=estimator.rough, refiner=Spy(), device="cpu")
    out = est.estimate(_image(), K, boxes=boxes, obj_ids=[2])
    assert len(out) == 1 and len(calls) == 1
    torch.testing.assert_close(calls[0], boxes)


def test_no_detection_gives_empty_list(models, estimator):
    empty = FixedDetector(torch.zeros(0, 4), torch.zeros(0), torch.zeros(0, dtype=torch.long))
    est = PoseEstimator(models, detector=empty, rough=estimator.rough, refiner=estimator.refiner, device="cpu")
    assert est.estimate(_image(), K) == []
    low = FixedDetector(torch.tensor([[30.0, 20.0, 90.0, 80.0]]), torch.tensor([0.1]), torch.tensor([2]))
    assert PoseEstimator(models, detector=low, rough=estimator.rough, device="cpu").estimate(_image(), K) == []


@pytest.mark.parametrize(
    "image, match",
    [
        (np.zeros((96, 128, 3), np.uint8), "all black"),
        (np.full((96, 128, 3), 255, np.uint8), "flat value"),
        (np.ones((96, 128), np.uint8), "H x W x 3"),
        (np.ones((96, 128, 3), np.float32), "uint8"),
        (torch.full((3, 96, 128), 2.0), r"\[0, 1\]"),
        (torch.full((3, 96, 128), float("nan")), "NaN"),
        ("not an image", "numpy array or torch tensor"),
    ],
)
def test_bad_images(image, match):
    with pytest.raises(PoseEstimatorInputError, match=match):
        image_to_tensor(image)


@pytest.mark.parametrize(
    "K_bad, match",
    [
        (np.eye(4), r"shape \(3, 3\)"),
        (np.diag([0.0, 1.0, 1.0]), "focal"),
        (np.full((3, 3), np.nan), "non-finite|NaN"),
        (np.array([[300.0, 0, 60], [0, 300, 40], [0, 1, 1]]), "last row"),
    ],
)
def test_bad_K(K_bad, match):
    with pytest.raises(PoseEstimatorInputError, match=match):
        intrinsics_to_tensor(K_bad)


def test_training_free_path_with_templates(models, tmp_path):
    from kspecpose.coarse import TemplateMatcher
    from kspecpose.refine import EdgeAlignRefiner

    matcher = TemplateMatcher(models, settings={"n_viewpoints": 8, "n_inplane": 6, "template_size": 64}, cache_dir=tmp_path)
    est = PoseEstimator(models, rough=matcher, edge_refiner=EdgeAlignRefiner(models), device="cpu")
    out = est.estimate(_image(), K, boxes=torch.tensor([[30.0, 20.0, 90.0, 80.0]]), obj_ids=[2])
    assert len(out) == 1 and out[0].R_iters.shape[0] == 2  # template pose, then edge alignment
    assert torch.allclose(out[0].R @ out[0].R.T, torch.eye(3), atol=1e-4) and float(out[0].t[2]) > 0


def test_dist_undistorts_the_image_and_the_boxes_before_the_poses(models, tmp_path, monkeypatch):
    from kspecpose.coarse import TemplateMatcher
    from kspecpose.geometry.distortion import undistort_boxes, undistort_image

    matcher = TemplateMatcher(models, settings={"n_viewpoints": 8, "n_inplane": 6, "template_size": 64}, cache_dir=tmp_path)
    est = PoseEstimator(models, rough=matcher, device="cpu")
    seen = {}
    match = matcher.match

    def spy(imgs, boxes, K_, ids, **kw):
        seen["image"], seen["box"] = imgs[0].clone(), boxes.clone()
        return match(imgs, boxes, K_, ids, **kw)

    monkeypatch.setattr(matcher, "match", spy)
    box, d = torch.tensor([[70.0, 50.0, 120.0, 90.0]]), [-0.3, 0.1, 0.0, 0.0]
    out = est.estimate(_image(), K, boxes=box, obj_ids=[2], dist=d)
    assert len(out) == 1 and torch.isfinite(out[0].t).all()
    want = undistort_image(image_to_tensor(_image())[None], K[None], torch.tensor([d]))[0].clamp(0, 1)
    assert torch.allclose(seen["image"], want, atol=1e-6)
    assert torch.allclose(seen["box"], undistort_boxes(box, K[None], torch.tensor([d])), atol=1e-4)
    assert (seen["box"] - box).abs().max() > 0.5  # a box near the corner moves (1 px at this focal length)
    est.estimate(_image(), K, boxes=box, obj_ids=[2], dist=[0.0] * 5)
    assert torch.allclose(seen["box"], box, atol=1e-4)  # no distortion: the box as given
    for bad, match_ in (([0.1, 0.0, 0.0], "3"), ([0.1, float("nan"), 0.0, 0.0], "NaN")):
        with pytest.raises(PoseEstimatorInputError, match=match_):
            est.estimate(_image(), K, boxes=box, obj_ids=[2], dist=bad)


class AgnosticDetector(FixedDetector):
    """A class-agnostic detector: every box is labelled 1 ("part")."""

    class_agnostic = True


def _two_parts_image():
    """A 240x320 specular render of the housing (left) and the shaft (right), their visible boxes, K."""
    from kspecpose.data.scenes import random_rotation
    from kspecpose.objects import builtin_models
    from kspecpose.render import render_rgb

    parts = builtin_models(["housing", "shaft"])
    Ki = torch.tensor([[400.0, 0.0, 159.5], [0.0, 400.0, 119.5], [0.0, 0.0, 1.0]])
    rng = np.random.default_rng(3)
    R = torch.from_numpy(np.stack([random_rotation(rng) for _ in range(2)])).float()
    t = torch.tensor([[-45.0, 0.0, 330.0], [50.0, 5.0, 380.0]])
    out = render_rgb(parts, [2, 4], R, t, Ki, 240, 320, seed=5, supersample=2)
    boxes = []
    for k in range(2):
        ys, xs = torch.nonzero(out.instance_ids[0] == k, as_tuple=True)
        boxes.append([float(xs.min()) - 0.5, float(ys.min()) - 0.5, float(xs.max()) + 0.5, float(ys.max()) + 0.5])
    return parts, out.image, torch.tensor(boxes), Ki


# The fake detectors below return the exact visible boxes, so no placement search around them: with these tiny
# templates (24 x 12 bins, 64 px) the search lets the housing explain the shaft's exact box. On boxes a few % off, as a
# detector's are, the search identifies more parts, not fewer (docs/accuracy.md, detector section, session 13).
SMALL_TEMPLATES = {
    "templates": {"n_viewpoints": 24, "n_inplane": 12, "template_size": 64},
    "cascade": {"crop_sizes": [128]},
    "match": {"search_shift": 0.0, "search_scale": 0.0},
}


def test_class_agnostic_boxes_are_identified_by_template_verification(tmp_path, monkeypatch):
    monkeypatch.setenv("KSPECPOSE_CACHE_DIR", str(tmp_path))
    parts, image, boxes, Ki = _two_parts_image()
    det = AgnosticDetector(boxes, torch.tensor([0.9, 0.8]), torch.tensor([1, 1]))
    est = PoseEstimator(parts, detector=det, rough="template", device="cpu", template=SMALL_TEMPLATES)
    out = est.estimate(image, Ki)
    assert [p.obj_id for p in out] == [2, 4]
    for p in out:
        assert p.runner_up_id is not None and p.runner_up_id != p.obj_id
        assert p.score > p.runner_up_score
        assert "runner_up_score" in p.to_json()
    # The learned path takes the identified id too (here a tiny untrained rough net over the same two parts).
    rough = RoughPoseModule(RoughPoseNet("resnet18", crop_size=64), objects=parts, crop_size=64, crop_pad=1.2)
    learned = PoseEstimator(parts, detector=det, rough=rough, device="cpu", template=SMALL_TEMPLATES)
    assert [p.obj_id for p in learned.estimate(image, Ki)] == [2, 4]
    # An image with no part: the detector finds nothing, and nothing comes out.
    empty = PoseEstimator(parts, detector=AgnosticDetector(torch.zeros(0, 4), torch.zeros(0), torch.zeros(0, dtype=torch.long)),
                          rough="template", device="cpu", template=SMALL_TEMPLATES)
    assert empty.estimate(_image(), K) == []


def test_identity_screens_by_the_coarse_stage_and_names_the_same_parts(tmp_path, monkeypatch):
    """With a third known part (the nut), identify_top=1 runs the whole cascade for one object per box only."""
    monkeypatch.setenv("KSPECPOSE_CACHE_DIR", str(tmp_path))
    from kspecpose.objects import builtin

    parts, image, boxes, Ki = _two_parts_image()
    known = {**parts, 3: builtin("nut")}
    named = {}
    for top in (0, 1):
        template = {**SMALL_TEMPLATES, "cascade": {**SMALL_TEMPLATES["cascade"], "identify_top": top}}
        est = PoseEstimator(known, rough="template", device="cpu", template=template)
        ident = est.identify(image, Ki, boxes)
        named[top] = ident.obj_ids.tolist()
        assert torch.isfinite(ident.scores).all() and ident.result.R.shape == (2, 3, 3)
        if top == 1:
            assert ident.runner_up_ids.tolist() == [-1, -1]  # one candidate per box: no runner-up
            coarse = est._identifier.coarse_scores(image[None].expand(3, -1, -1, -1), Ki[None].expand(3, 3, 3), boxes[:1].expand(3, 4),
                                                   torch.tensor([2, 3, 4]))
            assert coarse.shape == (3,) and bool(((coarse >= 0) & (coarse <= 1)).all()) and int(coarse.argmax()) == 0
    assert named[0] == named[1] == [2, 4]


@dataclass
class _LabelledDet(_Det):
    label_scores: torch.Tensor


class LabellingDetector(FixedDetector):
    """A detector with an identity head: each box's label probabilities (columns obj_id 1..C)."""

    def __init__(self, boxes, scores, label_scores):
        self.out = _LabelledDet(boxes, scores, label_scores.argmax(1) + 1, label_scores)


def _labelled_scene(tmp_path, monkeypatch, probs):
    """The two-part image (obj_ids 2 and 4, in this order) and a detector of its exact boxes with these label probabilities."""
    monkeypatch.setenv("KSPECPOSE_CACHE_DIR", str(tmp_path))
    parts, image, boxes, Ki = _two_parts_image()
    return parts, image, boxes, Ki, LabellingDetector(boxes, torch.tensor([0.9, 0.8]), probs)


def test_detector_labels_are_trusted_when_sure_and_verified_when_not(tmp_path, monkeypatch):
    # Box 0: sure, and right. Box 1 (truly 4): the detector leans to 2, unsure; a column for obj_id 5, not known.
    probs = torch.tensor([[0.0, 0.95, 0.0, 0.03, 0.02], [0.0, 0.5, 0.0, 0.4, 0.1]])
    parts, image, boxes, Ki, det = _labelled_scene(tmp_path, monkeypatch, probs)
    est = PoseEstimator(parts, detector=det, rough="template", device="cpu", template=SMALL_TEMPLATES)
    b, s, ids, p = est._detections(image)
    assert ids.tolist() == [2, 2] and torch.allclose(p.sum(1), torch.ones(2)) and p.shape == (2, 2)
    out = est.estimate(image, Ki)
    assert [q.obj_id for q in out] == [2, 4]
    assert out[0].runner_up_id is None and out[1].runner_up_id == 2
    # The labels' probability of the returned id among the known parts, taken (0.95 / 0.98) or verified (0.4 / 0.9).
    assert abs(out[0].label_prob - 0.95 / 0.98) < 1e-4 and abs(out[1].label_prob - 0.4 / 0.9) < 1e-4
    assert abs(out[1].to_json()["label_prob"] - 0.4 / 0.9) < 1e-4
    assert est.estimate(image, Ki, boxes=boxes, obj_ids=[2, 4])[0].label_prob is None  # given boxes: no label probabilities
    # label_trust 0: every label is taken as it is (the unsure box stays wrong, nothing is verified for identity).
    trusting = {**SMALL_TEMPLATES, "cascade": {**SMALL_TEMPLATES["cascade"], "label_trust": 0.0}}
    est0 = PoseEstimator(parts, detector=det, rough="template", device="cpu", template=trusting)
    assert [q.obj_id for q in est0.estimate(image, Ki)] == [2, 2]
    # A learned rough stage: only the unsure box is verified, and it takes the verified id.
    rough = RoughPoseModule(RoughPoseNet("resnet18", crop_size=64), objects=parts, crop_size=64, crop_pad=1.2)
    learned = PoseEstimator(parts, detector=det, rough=rough, device="cpu", template=SMALL_TEMPLATES)
    calls = []
    real = learned._stage_identify  # what the estimator calls inside; identify() is its model-frame face
    monkeypatch.setattr(learned, "_stage_identify", lambda *a, **k: calls.append(a[2].shape[0]) or real(*a, **k))
    assert [q.obj_id for q in learned.estimate(image, Ki)] == [2, 4] and calls == [1]


def test_a_sure_wrong_label_that_verifies_poorly_is_tried_as_the_other_parts(tmp_path, monkeypatch):
    # The detector is sure of both labels, and wrong on box 1 (truly the shaft, 4): called the housing.
    probs = torch.tensor([[0.0, 0.95, 0.0, 0.05, 0.0], [0.0, 0.9, 0.0, 0.1, 0.0]])
    parts, image, boxes, Ki, det = _labelled_scene(tmp_path, monkeypatch, probs)
    off = PoseEstimator(parts, detector=det, rough="template", device="cpu", template=SMALL_TEMPLATES)
    first = off.estimate(image, Ki)
    assert [q.obj_id for q in first] == [2, 2]  # reidentify_below 0 (the default): the labels are kept
    cut = max(q.score for q in first) + 1e-3  # every answer counts as doubtful
    retry = {**SMALL_TEMPLATES, "cascade": {**SMALL_TEMPLATES["cascade"], "reidentify_below": min(cut, 1.0)}}
    on = PoseEstimator(parts, detector=det, rough="template", device="cpu", template=retry)
    out = on.estimate(image, Ki)
    assert [q.obj_id for q in out] == [2, 4]
    assert out[1].runner_up_id == 2 and out[1].score > out[1].runner_up_score
    assert out[0].runner_up_id == 4 and out[0].score >= out[0].runner_up_score  # tried as the shaft, kept
    with pytest.raises(Exception, match="reidentify_below"):
        PoseEstimator(parts, detector=det, rough="template", device="cpu",
                      template={**SMALL_TEMPLATES, "cascade": {"reidentify_below": 1.5}}).estimate(image, Ki)


def test_a_sure_wrong_label_placed_outside_the_working_range_is_tried_as_the_other_parts(tmp_path, monkeypatch):
    from kspecpose.objects import builtin

    # The housing's box (truly at 330 mm) called the nut, sure: a 12-mm nut fills a 54-mm housing's box only a few
    # times closer to the camera. The shaft's box is called right.
    probs = torch.tensor([[0.0, 0.02, 0.95, 0.03, 0.0], [0.0, 0.05, 0.05, 0.9, 0.0]])
    parts, image, boxes, Ki, det = _labelled_scene(tmp_path, monkeypatch, probs)
    parts = {**parts, 3: builtin("nut")}
    first = PoseEstimator(parts, detector=det, rough="template", device="cpu", template=SMALL_TEMPLATES).estimate(image, Ki)
    assert [q.obj_id for q in first] == [3, 4]
    # Wide: both parts' true depths (330, 380 mm) inside, and the tiny templates' own depth errors (the shaft's answer
    # lies some 50 % too far); only a part several times too near or too far is outside.
    lo, hi = 150.0, 1000.0
    z_wrong = float(first[0].t[2])
    assert not lo <= z_wrong <= hi, f"precondition: the nut's answer in the housing's box lies at {z_wrong:.0f} mm"
    ranged = {**SMALL_TEMPLATES, "verify": {"working_range": [lo, hi]}}
    out = PoseEstimator(parts, detector=det, rough="template", device="cpu", template=ranged).estimate(image, Ki)
    # reidentify_below is 0: the range alone sends the voided answer through the other parts.
    assert [q.obj_id for q in out] == [2, 4]
    assert all(lo <= float(q.t[2]) <= hi and q.score > 0 for q in out)
    assert out[0].runner_up_id == 3 and out[0].runner_up_score == 0.0
    # A range that holds neither part: every answer verifies 0, none is returned as sure.
    nowhere = {**SMALL_TEMPLATES, "verify": {"working_range": [1000.0, 2000.0]}}
    void = PoseEstimator(parts, detector=det, rough="template", device="cpu", template=nowhere).estimate(image, Ki)
    assert len(void) == 2 and all(q.score == 0.0 and math.isfinite(float(q.t[2])) for q in void)


def test_merge_identity_keeps_the_better_answer_and_the_loser_as_runner_up():
    from kspecpose.coarse.cascade import CascadeResult
    from kspecpose.coarse.verify import Verification
    from kspecpose.estimates import Identity
    from kspecpose.reidentify import merge_identity

    def result(n, base, scores):
        ver = Verification(*(torch.as_tensor(scores, dtype=torch.float32).clone() for _ in dataclasses.fields(Verification)))
        R = torch.eye(3).expand(n, 3, 3).clone() * base
        t = torch.full((n, 3), float(base))
        return CascadeResult(R=R, t=t, score=ver.score, verification=ver, R_iters=R[None].repeat(2, 1, 1, 1), t_iters=t[None].repeat(2, 1, 1),
                             stages=["template", "edge_align@96"], stage_s=[0.1, 0.2], n_hypotheses=torch.full((n,), 6))

    old = Identity(torch.tensor([1, 2, 3]), torch.tensor([0.9, 0.3, 0.2]), torch.tensor([-1, 5, -1]), torch.tensor([0.0, 0.25, 0.0]),
                   result(3, 1.0, [0.9, 0.3, 0.2]))
    new = Identity(torch.tensor([4, 5]), torch.tensor([0.7, 0.1]), torch.tensor([-1, -1]), torch.tensor([0.0, 0.0]), result(2, 2.0, [0.7, 0.1]))
    m = merge_identity(old, torch.tensor([1, 2]), new)
    assert m.obj_ids.tolist() == [1, 4, 3]
    assert torch.allclose(m.scores, torch.tensor([0.9, 0.7, 0.2]))
    assert m.runner_up_ids.tolist() == [-1, 2, 5] and torch.allclose(m.runner_up_scores, torch.tensor([0.0, 0.3, 0.1]))
    assert torch.allclose(m.result.t[:, 0], torch.tensor([1.0, 2.0, 1.0])) and torch.allclose(m.result.score, m.scores)
    assert torch.allclose(m.result.t_iters[:, 1, 0], torch.tensor([2.0, 2.0]))
    assert m.result.n_hypotheses.tolist() == [6, 12, 12] and m.result.stage_s == pytest.approx([0.2, 0.4])
    assert old.obj_ids.tolist() == [1, 2, 3] and torch.allclose(old.result.t[:, 0], torch.ones(3))  # not modified


def test_identify_refuses_bad_candidates(tmp_path, monkeypatch):
    monkeypatch.setenv("KSPECPOSE_CACHE_DIR", str(tmp_path))
    parts, image, boxes, Ki = _two_parts_image()
    est = PoseEstimator(parts, rough="template", device="cpu", template=SMALL_TEMPLATES)
    with pytest.raises(Exception, match="unknown obj_ids"):
        est.identify(image, Ki, boxes, candidates=torch.tensor([[2], [9]]))
    with pytest.raises(Exception, match="at least one candidate"):
        est.identify(image, Ki, boxes, candidates=torch.tensor([[2, 4], [-1, -1]]))


class CuttingDetector(FixedDetector):
    """Like DetectorModule: its own default cut (0.5) unless the caller gives a score_threshold."""

    def detect(self, images, score_threshold=None):
        thr = 0.5 if score_threshold is None else score_threshold
        keep = self.out.scores >= thr
        return [_Det(self.out.boxes[keep], self.out.scores[keep], self.out.labels[keep]) for _ in images]


def test_the_estimators_threshold_decides_not_the_detectors_default(models):
    det = CuttingDetector(torch.tensor([[10.0, 10.0, 40.0, 40.0], [50.0, 20.0, 90.0, 60.0]]), torch.tensor([0.9, 0.35]), torch.tensor([2, 2]))
    low = PoseEstimator(models, detector=det, rough="template", device="cpu", score_threshold=0.3)
    image = image_to_tensor(_image())
    boxes, scores, _ = low.detect(image)
    assert scores.tolist() == pytest.approx([0.9, 0.35])
    high = PoseEstimator(models, detector=det, rough="template", device="cpu", score_threshold=0.6)
    assert high.detect(image)[1].tolist() == pytest.approx([0.9])


def test_objects_by_name_and_paths_that_are_not_meshes(tmp_path):
    """PoseEstimator takes what from_checkpoints takes; a path that is not a mesh says what is wrong with it."""
    from kspecpose.data.scenes import resolve_models

    est = PoseEstimator(["nut", 4], rough="template", device="cpu")
    assert sorted(est.objects) == [3, 4] and est.objects[3].name == "nut"
    with pytest.raises(PoseEstimatorInputError, match="integer object ids"):
        est.estimate(_image(), K, boxes=[[10.0, 10.0, 40.0, 40.0]], obj_ids=[3.7])
    (tmp_path / "part.glb").write_bytes(b"glTF")
    with pytest.raises(ValueError, match=r"part\.glb: unsupported mesh format '\.glb'"):
        resolve_models([str(tmp_path / "part.glb")])
    with pytest.raises(ValueError, match="no such file"):
        resolve_models([str(tmp_path / "missing.obj2")])
    with pytest.raises(ValueError, match="is a folder"):
        resolve_models([tmp_path])
    with pytest.raises(ValueError, match="unsupported mesh format"):
        resolve_models(tmp_path / "part.glb")  # a bare Path, as a bare name
    with pytest.raises(ValueError, match="units: expected one of"):
        resolve_models(["nut"], units="ft")
    with pytest.raises(ValueError, match="unknown builtin"):
        resolve_models(["no_such_part"])
