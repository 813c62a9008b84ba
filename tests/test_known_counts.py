"""An image's known contents (BOP19's targets): the detector's boxes named jointly to fit them, and the evaluation
that passes them."""

import json

import pytest
import torch
from omegaconf import OmegaConf

from kspecpose.known_counts import check_counts, fit_counts, read_targets, scene_counts
from kspecpose.pipeline import PoseEstimator, PoseEstimatorInputError
from test_pipeline import SMALL_TEMPLATES, AgnosticDetector, _two_parts_image


def test_check_counts_drops_zeros_and_names_what_is_wrong():
    assert check_counts({"4": 1, 2: 0, 3: 2.0}, [2, 3, 4]) == {3: 2, 4: 1}
    for bad, match in (([1], "mapping"), ({9: 1}, r"unknown obj_ids \[9\]"), ({2: -1}, r"counts\[2\].*whole number >= 0"),
                       ({2: 1.5}, r"counts\[2\]"), ({2: "x"}, "integer"), ({2: 0}, "no instance")):
        with pytest.raises(ValueError, match=match):
            check_counts(bad, [2, 3, 4])


def test_fit_counts_keeps_the_surest_and_renames_one_past_its_count():
    from types import SimpleNamespace as E

    a, b, c = E(obj_id=5, score=0.9), E(obj_id=5, score=0.8), E(obj_id=1, score=0.7)
    b_as_3, c_as_5 = E(obj_id=3, score=0.6), E(obj_id=5, score=0.65)
    # Two instances of 5: both kept, the uncounted object 1 dropped (its alternate as 5 finds no instance left).
    assert fit_counts([a, b, c], {5: 2}, [None, b_as_3, c_as_5]) == [a, b]
    # One of 5, one of 3: the box one past its count takes its alternate; the boxes' order is kept.
    assert fit_counts([a, b, c], {5: 1, 3: 1}, [None, b_as_3, c_as_5]) == [a, b_as_3]
    # The surer estimate keeps the instance whatever the boxes' order, and no alternates: dropped.
    assert fit_counts([b, a], {5: 1}) == [a]
    assert fit_counts([], {5: 1}) == []
    with pytest.raises(Exception, match="alternates"):
        fit_counts([a], {5: 1}, [])


def test_scene_counts_and_targets_file(tmp_path):
    assert scene_counts(torch.tensor([4, 2, 4, 7]), torch.tensor([0.5, 0.09, 0.1, 1.0]), [2, 4]) == {4: 2}
    assert scene_counts(torch.tensor([4, 2]), None, [2, 4]) == {2: 1, 4: 1}
    p = tmp_path / "test_targets_bop19.json"
    p.write_text(json.dumps([{"scene_id": 1, "im_id": 3, "obj_id": 4, "inst_count": 2}, {"scene_id": 1, "im_id": 3, "obj_id": 2, "inst_count": 1}]))
    assert read_targets(p) == {(1, 3): {4: 2, 2: 1}}
    p.write_text(json.dumps([{"scene_id": 1, "obj_id": 4}]))
    with pytest.raises(ValueError, match="test_targets_bop19.json.*inst_count"):
        read_targets(p)
    with pytest.raises(FileNotFoundError, match="no BOP targets file"):
        read_targets(tmp_path / "missing.json")


@pytest.fixture(scope="module")
def two_parts(tmp_path_factory):
    import os

    old = os.environ.get("KSPECPOSE_CACHE_DIR")
    os.environ["KSPECPOSE_CACHE_DIR"] = str(tmp_path_factory.mktemp("cache"))
    parts, image, boxes, Ki = _two_parts_image()
    det = AgnosticDetector(boxes, torch.tensor([0.9, 0.8]), torch.tensor([1, 1]))
    est = PoseEstimator(parts, detector=det, rough="template", device="cpu", template=SMALL_TEMPLATES)
    yield est, image, boxes, Ki
    if old is None:
        os.environ.pop("KSPECPOSE_CACHE_DIR")
    else:
        os.environ["KSPECPOSE_CACHE_DIR"] = old


def test_counts_name_the_boxes_and_keep_at_most_that_many(two_parts):
    est, image, boxes, Ki = two_parts  # the housing (2) left, the shaft (4) right
    free = est.estimate(image, Ki)
    assert [p.obj_id for p in free] == [2, 4]
    # The counts the image really has: the same names and poses as without them.
    both = est.estimate(image, Ki, counts={2: 1, 4: 1})
    assert [p.obj_id for p in both] == [2, 4]
    for a, b in zip(free, both):
        torch.testing.assert_close(a.R, b.R, atol=1e-5, rtol=0)
        torch.testing.assert_close(a.t, b.t, atol=1e-3, rtol=0)
    # Only a shaft: both boxes are posed as the shaft and the surer keeps the one instance (with these tiny
    # templates the housing's box explains a shaft's pose about as well as the shaft's own: which box wins is the
    # verification's call, as on any image).
    shaft = est.estimate(image, Ki, counts={4: 1})
    assert [p.obj_id for p in shaft] == [4]
    assert shaft[0].runner_up_id is None  # one candidate: nothing to be second to
    as_shaft = [p for p in est.estimate(image, Ki, counts={4: 2})]
    assert [p.obj_id for p in as_shaft] == [4, 4] and shaft[0].score == pytest.approx(max(p.score for p in as_shaft), abs=1e-6)
    # Two housings: both boxes named housing.
    housings = est.estimate(image, Ki, counts={2: 2})
    assert [p.obj_id for p in housings] == [2, 2] and all(0.0 <= p.score <= 1.0 for p in housings)
    # Its box's pose as the housing, within a few mm: the counted run has no look-alike stage for the shaft's box.
    torch.testing.assert_close(housings[0].t, free[0].t, atol=3.0, rtol=0)


def test_a_box_one_past_its_count_takes_its_runner_up_or_no_pose(two_parts):
    est, image, boxes, Ki = two_parts
    free = est.estimate(image, Ki)
    # The housing found twice (a second box 2 px off) beside the shaft: the duplicate, one past the housing's count,
    # would be a shaft, whose one instance the shaft's own box holds: no pose for it.
    dup = torch.cat([boxes, boxes[:1] + torch.tensor([2.0, 1.0, 2.0, 1.0])])
    est.detector.out = type(est.detector.out)(dup, torch.tensor([0.9, 0.8, 0.7]), torch.tensor([1, 1, 1]))
    try:
        out = est.estimate(image, Ki, counts={2: 1, 4: 1})
        assert sorted(p.obj_id for p in out) == [2, 4]
        assert len(est.estimate(image, Ki)) == 3  # without the counts, three poses
        # Only the two housing boxes: the less sure one is one past the housing's count and takes its runner-up,
        # the shaft, posed in its box by the identity.
        est.detector.out = type(est.detector.out)(dup[[0, 2]], torch.tensor([0.9, 0.7]), torch.tensor([1, 1]))
        two = est.estimate(image, Ki, counts={2: 1, 4: 1})
        assert sorted(p.obj_id for p in two) == [2, 4]
        renamed = next(p for p in two if p.obj_id == 4)
        assert renamed.runner_up_id == 2 and 0.0 <= renamed.score <= 1.0 and renamed.R_iters.shape[1:] == (3, 3)
        assert torch.isfinite(renamed.t).all()
    finally:
        est.detector.out = type(est.detector.out)(boxes, torch.tensor([0.9, 0.8]), torch.tensor([1, 1]))
    assert [p.obj_id for p in est.estimate(image, Ki)] == [p.obj_id for p in free]


def test_a_detectors_label_without_probabilities_stays_trusted_where_counted(two_parts):
    from test_pipeline import FixedDetector

    est, image, boxes, Ki = two_parts
    labelled = PoseEstimator(est.objects, detector=FixedDetector(boxes, torch.tensor([0.9, 0.8]), torch.tensor([2, 4])), rough="template",
                             device="cpu", template=SMALL_TEMPLATES)
    out = labelled.estimate(image, Ki, counts={2: 1, 4: 1})
    assert [p.obj_id for p in out] == [2, 4] and all(p.runner_up_id is None for p in out)  # trusted: not verified as another part
    # A label that is not counted is verified as the counted parts.
    assert [p.obj_id for p in labelled.estimate(image, Ki, counts={4: 2})] == [4, 4]


def test_counts_are_checked(two_parts):
    est, image, boxes, Ki = two_parts
    with pytest.raises(PoseEstimatorInputError, match="external boxes"):
        est.estimate(image, Ki, boxes=boxes, obj_ids=[2, 4], counts={2: 1})
    with pytest.raises(PoseEstimatorInputError, match=r"unknown obj_ids \[9\]"):
        est.estimate(image, Ki, counts={9: 1})


class _Recorder:
    """Stands in for a PoseEstimator: records the counts each image is estimated with."""

    def __init__(self):
        self.seen = []

    def estimate(self, image, K, counts=None):
        self.seen.append(counts)
        return []


def test_evaluate_passes_each_images_targets(tmp_path):
    from kspecpose.cli.evaluate import _counts_source
    from kspecpose.cli.main import main as kspecpose_main
    from kspecpose.data.bop import BopDataset
    from kspecpose.evaluation.runner import evaluate_cascade

    root = tmp_path / "data"
    assert kspecpose_main(["generate", f"output_dir={root}", "split=test", "num_scenes=2", "images_per_scene=2", "width=128", "height=96",
                           "objects=[nut,housing]", "seed=3", "progress=false", "scene.distance_range=[120,200]"]) == 0
    ds = BopDataset(root, "test")
    cfg = OmegaConf.create({"known_counts": True, "mode": "template", "boxes": "detector", "data_root": str(root), "predict_only": False})
    counts = _counts_source(cfg, ds.models)
    rec = _Recorder()
    evaluate_cascade(rec, ds, ds.models, boxes="detector", min_visib_fract=0.0, num_points=50, progress=False, counts=counts)
    want = [scene_counts(ds[i].obj_ids, ds[i].visib_fract, ds.models, 0.1) for i in range(len(ds))]
    assert [c for c in rec.seen if c] == [c for c in want if c] and sum(map(len, want)) > 0
    assert _counts_source(OmegaConf.create({"known_counts": False}), ds.models) is None
    with pytest.raises(ValueError, match="known_counts=true: names the detector's boxes"):
        _counts_source(OmegaConf.create({**cfg, "boxes": "gt"}), ds.models)
    with pytest.raises(ValueError, match="counts name the detector's boxes"):
        evaluate_cascade(rec, ds, ds.models, boxes="gt", progress=False, counts=counts)
    # A challenge split (predict_only) reads data_root/test_targets_bop19.json, known objects only.
    s0 = ds[0]
    (root / "test_targets_bop19.json").write_text(json.dumps(
        [{"scene_id": s0.scene_id, "im_id": s0.im_id, "obj_id": o, "inst_count": 1} for o in (*ds.models, 99)]))
    targets = _counts_source(OmegaConf.create({**cfg, "predict_only": True}), ds.models)
    assert targets(s0) == {o: 1 for o in sorted(ds.models)} and targets(ds[1]) == {}
    # Modes that start from GT poses or a results file refuse the counts rather than ignore them.
    assert kspecpose_main(["evaluate", "mode=refine", "known_counts=true", f"data_root={root}", f"output_dir={tmp_path / 'out'}"]) == 2


def test_predict_counts_by_name_or_id():
    from types import SimpleNamespace as M

    from kspecpose.cli.predict import PredictError, parse_counts

    objects = {1: M(name="pulley"), 5: M(name="pulley_with_screw")}
    assert parse_counts("pulley:1,5:2,pulley:1", objects) == {1: 2, 5: 2}
    for bad, match in (("pulley", "PART:N"), ("pulley:x", "PART:N"), ("pulley:\u00b2", "PART:N"), ("\u00b2:1", "unknown part"), ("bolt:1", "unknown part 'bolt'"), ("7:1", r"unknown obj_ids \[7\]"),
                       ("pulley:0", "no instance")):
        with pytest.raises(PredictError, match=match):
            parse_counts(bad, objects)
